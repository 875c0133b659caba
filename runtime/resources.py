"""GPU resource records: a buffer with its memory, and a scene loaded on a device.

Why a module of its own: the device creates buffers, the upload fills them, the acceleration
structure build makes a scene of them and the trace pipeline reads that scene. Records that all of
those pass around belong to none of them; kept here, in a module that imports no other GPU module,
every GPU module can import them and the runtime has no import cycle.

Invariants:

* A record creates no Vulkan object. It frees what it holds through the device that made it,
  which it names (anything with `device`, `procs`, `destroy_buffer` and `trace_pipeline`).
* `GpuScene.close` waits for the device to be idle before it destroys anything, and runs once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from . import vk

if TYPE_CHECKING:
    from .device import Device


@dataclass
class Buffer:
    """A VkBuffer with its own memory; `address` is its device address (0 without the usage)."""

    handle: Any
    memory: Any
    size: int
    address: int
    host_visible: bool
    device_local: bool
    host_cached: bool = False
    """Host reads of the mapped bytes are fast (not write-combined): a loader may check what
    it wrote there in place instead of in a bounce buffer."""
    mapped: Any = None  # cffi buffer of `size` bytes while mapped
    pointer: Any = None  # char* to the mapped bytes

    def view(self, dtype: Any = np.uint8) -> np.ndarray:
        """A writable numpy view of the mapped memory."""
        if self.mapped is None:
            raise RuntimeError("buffer is not host-visible")
        return np.frombuffer(self.mapped, dtype=dtype)

    def write(self, offset: int, data: Any, nbytes: int) -> None:
        """Copy `nbytes` of `data` (anything with the buffer protocol) at `offset`: one memmove,
        the fastest path into mapped memory measured here."""
        if nbytes:
            if offset + nbytes > self.size:
                raise ValueError("write past the end of a buffer")
            vk.ffi.memmove(self.pointer + offset, data, nbytes)


@dataclass
class GpuScene:
    """A scene on a device: the TLAS, the BLASes, the vertex/index/geometry-info buffers."""

    device: Device
    tlas: Any
    tlas_address: int
    blas: list[Any]
    buffers: dict[str, Buffer]
    geometry_count: int
    instance_count: int
    max_sbt_offset: int
    stats: dict[str, Any] = field(default_factory=dict)
    closed: bool = False

    def trace(self, origins: Any, directions: Any, tmin: Any = 0.0,
              tmax: Any = np.inf) -> np.ndarray:
        """Closest hit of each ray: a structured array of `rt_pipeline.HIT_DTYPE`, one dispatch
        for up to the device's launch limit (hundreds of millions of rays on both devices)."""
        if self.closed:
            raise RuntimeError("GpuScene is closed")
        return self.device.trace_pipeline().trace(self, origins, directions, tmin, tmax)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        d = self.device
        vk.lib.vkDeviceWaitIdle(d.device)
        destroy = d.procs.vkDestroyAccelerationStructureKHR
        for h in [*self.blas, self.tlas]:
            if h is not None:
                destroy(d.device, h, vk.ffi.NULL)
        for b in self.buffers.values():
            d.destroy_buffer(b)
        self.buffers.clear()
        self.blas.clear()
