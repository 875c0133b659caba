"""Staging: checked bytes moved into device-local buffers by the GPU's copy commands (DMA).

Why: on a discrete GPU, writing device-local memory through a mapping (resizable BAR) is a CPU
copy across the bus into write-combined memory, at the CPU's speed, and the bytes must first be
checked in a cache-resident bounce buffer because reading write-combined memory back crawls.
Pinned host memory is host-cached instead: a worker thread reads a chunk of the file into a
slot of it, checks and CRCs the chunk in place, and submits a `vkCmdCopyBuffer` that moves the
slot into its device-local buffer at bus speed while the worker fills its next slot. The host
touches each byte once, in cache; the copy runs beside it.

Why the file's mapped pages are not imported (VK_EXT_external_memory_host) and copied from:
the mapping is shared with every writer of the file. A copy out of it after the checks could
hand a BLAS build an index that no check saw (`runtime.upload`'s rule: every byte a build
follows is checked in memory that only this process writes). The pinned slots are that memory.

A *lane* is what one worker task uses: its own command pool, and a few slots, each a pinned
buffer with a command buffer and a fence. Lanes are pooled in the ring, which the device keeps
between loads: pinning host memory is an allocation that costs about as much as the copies.

Invariants:

* A lane is used by one task at a time (`take` / `give`); a slot is refilled only after the
  copy out of it has completed (its fence).
* Every copy's command buffer ends with a barrier that makes its writes visible to
  acceleration-structure builds, shaders and transfers submitted later on the same queue.
* Every submission on the device's queue holds `device.queue_lock`.
* `drain` returns when no copy is in flight; `close` drains before it frees anything.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from . import vk
from .resources import Buffer

if TYPE_CHECKING:
    from .device import Device

SLOT_BYTES = 4 << 20
"""Bytes per slot: one copy command each. Large enough that a submission's cost is small
against the copy; small enough that a task's slots stay few MiB."""
SLOTS_PER_LANE = 2
"""Two slots per lane: the worker fills one while the GPU copies the other."""

COPY_DST_STAGES = (vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR
                   | vk.VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR
                   | vk.VK_PIPELINE_STAGE_TRANSFER_BIT)
COPY_DST_ACCESS = (vk.VK_ACCESS_SHADER_READ_BIT | vk.VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR
                   | vk.VK_ACCESS_TRANSFER_READ_BIT)


@dataclass
class Slot:
    """A pinned, host-cached buffer, its command buffer and the fence of its last copy."""

    buffer: Buffer
    view: np.ndarray
    cmd: Any
    fence: Any
    busy: bool = False


class Lane:
    """One task's slots and the command pool they record from (pools are single-threaded)."""

    def __init__(self, device: Device, slot_bytes: int, slots: int) -> None:
        self.device = device
        self.slots: list[Slot] = []
        self._next = 0
        self.waited_s = 0.0
        """Seconds this lane's tasks waited for a copy to free a slot: the bus was the limit."""
        self.pool = vk.create_command_pool(device.device, device.queue_family)
        try:
            for _ in range(slots):
                self.slots.append(self._slot(slot_bytes))
        except BaseException:
            self.close()
            raise

    def _slot(self, nbytes: int) -> Slot:
        d = self.device
        cmd = vk.allocate_command_buffer(d.device, self.pool)
        fence = vk.create_fence(d.device)
        try:
            buf = d.create_buffer(nbytes, vk.VK_BUFFER_USAGE_TRANSFER_SRC_BIT, host="pinned",
                                  device_address=False)
        except BaseException:
            vk.lib.vkDestroyFence(d.device, fence, vk.ffi.NULL)
            raise
        return Slot(buffer=buf, view=buf.view(), cmd=cmd, fence=fence)

    @property
    def slot_bytes(self) -> int:
        return self.slots[0].buffer.size

    def acquire(self) -> Slot:
        """The next slot, once the copy out of it (if any) has completed."""
        slot = self.slots[self._next]
        self._next = (self._next + 1) % len(self.slots)
        if slot.busy:
            t = time.perf_counter()
            self._retire(slot)
            self.waited_s += time.perf_counter() - t
        return slot

    def submit(self, slot: Slot, nbytes: int, dst: Buffer, dst_offset: int) -> None:
        """Copy the first `nbytes` of `slot` to `dst` at `dst_offset`, then a barrier for
        whatever reads `dst` later on the queue. Returns once submitted, not completed."""
        d = self.device
        keep: list[Any] = []
        begin = vk.new("VkCommandBufferBeginInfo", keep,
                       sType=vk.VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO,
                       flags=vk.VK_COMMAND_BUFFER_USAGE_ONE_TIME_SUBMIT_BIT)
        region = vk.ffi.new("VkBufferCopy *", {"srcOffset": 0, "dstOffset": dst_offset,
                                               "size": nbytes})
        cmd = slot.cmd
        vk.check(vk.lib.vkResetCommandBuffer(cmd, 0), "vkResetCommandBuffer")
        vk.check(vk.lib.vkBeginCommandBuffer(cmd, begin), "vkBeginCommandBuffer")
        vk.lib.vkCmdCopyBuffer(cmd, slot.buffer.handle, dst.handle, 1, region)
        d.barrier(cmd, vk.VK_PIPELINE_STAGE_TRANSFER_BIT, vk.VK_ACCESS_TRANSFER_WRITE_BIT,
                  COPY_DST_STAGES, COPY_DST_ACCESS)
        vk.check(vk.lib.vkEndCommandBuffer(cmd), "vkEndCommandBuffer")
        cmds = vk.ffi.new("VkCommandBuffer[]", [cmd])
        info = vk.new("VkSubmitInfo", keep, sType=vk.VK_STRUCTURE_TYPE_SUBMIT_INFO,
                      commandBufferCount=1, pCommandBuffers=cmds)
        with d.queue_lock:
            vk.check(vk.lib.vkQueueSubmit(d.queue, 1, info, slot.fence), "vkQueueSubmit")
        slot.busy = True

    def drain(self) -> None:
        for slot in self.slots:
            if slot.busy:
                self._retire(slot)

    def close(self) -> None:
        self.drain()
        d = self.device
        for slot in self.slots:
            vk.lib.vkDestroyFence(d.device, slot.fence, vk.ffi.NULL)
            d.destroy_buffer(slot.buffer)
        self.slots.clear()
        vk.lib.vkDestroyCommandPool(d.device, self.pool, vk.ffi.NULL)  # frees its buffers

    def _retire(self, slot: Slot) -> None:
        fences = vk.ffi.new("VkFence[]", [slot.fence])
        d = self.device
        vk.check(vk.lib.vkWaitForFences(d.device, 1, fences, 1, 2**63 - 1), "vkWaitForFences")
        vk.check(vk.lib.vkResetFences(d.device, 1, fences), "vkResetFences")
        slot.busy = False


class StagingRing:
    """The device's pool of lanes: a task takes one, fills and submits its slots, gives it back."""

    def __init__(self, device: Device, slot_bytes: int | None = None,
                 slots_per_lane: int | None = None) -> None:
        self.device = device
        self.slot_bytes = slot_bytes or SLOT_BYTES
        self.slots_per_lane = slots_per_lane or SLOTS_PER_LANE
        self._lanes: list[Lane] = []
        self._free: list[Lane] = []
        self._lock = threading.Lock()

    @property
    def pinned_bytes(self) -> int:
        """Host memory the ring holds pinned now."""
        return len(self._lanes) * self.slots_per_lane * self.slot_bytes

    def take(self) -> Lane:
        with self._lock:
            if self._free:
                return self._free.pop()
        lane = Lane(self.device, self.slot_bytes, self.slots_per_lane)
        with self._lock:
            self._lanes.append(lane)
        return lane

    def give(self, lane: Lane) -> None:
        with self._lock:
            self._free.append(lane)

    def waited_s(self) -> float:
        """Seconds tasks have waited on copies, over every lane so far."""
        return sum(lane.waited_s for lane in self._lanes)

    def drain(self) -> float:
        """Wait for every copy in flight; returns the seconds waited."""
        t = time.perf_counter()
        for lane in list(self._lanes):
            lane.drain()
        return time.perf_counter() - t

    def close(self) -> None:
        for lane in self._lanes:
            lane.close()
        self._lanes.clear()
        self._free.clear()


@dataclass(frozen=True)
class DmaTarget:
    """A byte range of a device-local buffer that a task fills through a ring's slots; sliced
    like the numpy array a mapped upload fills, so the worker code splits both alike."""

    ring: StagingRing
    buffer: Buffer
    offset: int
    nbytes: int

    def __len__(self) -> int:
        return self.nbytes

    def __getitem__(self, s: slice) -> DmaTarget:
        start, stop, step = s.indices(self.nbytes)
        if step != 1:
            raise ValueError("a DMA target is sliced contiguously")
        return DmaTarget(self.ring, self.buffer, self.offset + start, max(stop - start, 0))
