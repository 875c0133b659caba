"""Upload: a scene's section bytes into device buffers, on worker threads, from the checked file.

Why it looks like this: one thread copying 170 MB out of the file mapping ran at 2.8-3.2 GiB/s on
an H100 machine (50 ms against a 5 ms BLAS build). The copies run on worker threads that release
the GIL (8 threads: ~10 GiB/s there) while the main thread does the BLAS setup, which needs only
buffer addresses, not their contents. A scene from `runtime.open` is read with `os.preadv` from
its file straight into the mapped buffer memory (no page faults, nothing mapped into the process);
per thread that measured the same as copying from the mapping (2.5 vs 2.8 GiB/s there), so the
threads, not the syscall, are the win.

Invariants:

* Bytes are read from a scene's file only when the open file is the one `runtime.open` checked
  (same device, inode, size and mtime) and every view a load reads is still a view of the mapping
  it checked (`verified_file`); otherwise they are copied from the scene's views.
* When `Uploader.wait` returns or raises, no task of that group is running; after
  `Uploader.close` no task at all is: a buffer a worker writes is freed only after one of them.
* A buffer the host fills is host-visible device-local memory where the device has it; else the
  host fills a staging buffer and one submission copies it into device-local memory.
"""

from __future__ import annotations

import mmap
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_all
from typing import TYPE_CHECKING, Any

import numpy as np

from . import format as fmt
from . import vk
from .resources import Buffer

if TYPE_CHECKING:
    from .device import Device

UPLOAD_CHUNK = 8 << 20
"""Bytes per worker task: large enough that a syscall costs nothing, small enough that every
worker gets several tasks of a 100 MiB section."""

INPUT_USAGE = (vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT
               | vk.VK_BUFFER_USAGE_ACCELERATION_STRUCTURE_BUILD_INPUT_READ_ONLY_BIT_KHR
               | vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT)
"""Usage of every buffer a build reads (vertices, indices, TLAS instances)."""

LOAD_SECTIONS = (fmt.SectionKind.VERTICES, fmt.SectionKind.INDICES, fmt.SectionKind.MESHES,
                 fmt.SectionKind.GROUPS, fmt.SectionKind.GEOMETRIES,
                 fmt.SectionKind.TLAS_INSTANCES, fmt.SectionKind.MATERIALS)
"""The sections a load reads (and so the views `verified_file` must find unchanged)."""


def verified_file(scene: Any) -> tuple[int, int, int, int] | None:
    """The file identity `runtime.open` recorded, if every view a load reads is still the
    read-only view of the mapping it checked; else None (the scene gets the full checks).

    Why the pointer test: a caller may replace a Scene's arrays (a test plants a bad index that
    way); views of a read-only mapping cannot be written in place, so same address, dtype and
    length means same checked bytes.
    """
    ident = getattr(scene, "verified", None)
    sections = getattr(scene, "sections", None)
    if ident is None or not isinstance(sections, np.ndarray) or sections.flags.writeable \
            or sections.dtype != fmt.SECTION_DTYPE:
        return None
    base = sections.ctypes.data - fmt.HEADER_DTYPE.itemsize
    for row in sections:  # one row per section kind, not per element
        kind = int(row["kind"])
        if kind not in LOAD_SECTIONS:
            continue
        a = getattr(scene, fmt.SECTION_ATTRIBUTES[fmt.SectionKind(kind)], None)
        count, offset = int(row["count"]), int(row["offset"])
        if (not isinstance(a, np.ndarray) or a.flags.writeable or a.ndim != 1
                or not a.flags.c_contiguous or a.dtype != fmt.SECTION_DTYPES[kind]
                or len(a) != count or (count and a.ctypes.data != base + offset)):
            return None
    return tuple(ident)  # type: ignore[return-value]


class Uploader:
    """Host copies on worker threads, in named groups so a phase waits only for its own inputs.

    `os.preadv` and numpy's byte copies release the GIL, so the copies overlap each other and the
    main thread's BLAS setup.
    """

    def __init__(self, threads: int) -> None:
        threads = threads or max(1, min(8, os.cpu_count() or 1))
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="himalaya-upload")
        self._tasks: dict[str, list[Future]] = {}
        self.threads = threads
        self.fallbacks = 0
        """Read tasks that copied from the mapping because the file read failed."""

    def read(self, group: str, fd: int, offset: int, dst: np.ndarray,
             fallback: np.ndarray) -> None:
        """File bytes [offset, offset + len(dst)) into the uint8 array `dst` (`fallback`: the
        same bytes, checked, in the mapping)."""
        for a in range(0, len(dst), UPLOAD_CHUNK):
            b = min(a + UPLOAD_CHUNK, len(dst))
            self._tasks.setdefault(group, []).append(
                self._pool.submit(_pread_exact, fd, offset + a, dst[a:b], fallback[a:b]))

    def copy(self, group: str, src: np.ndarray, dst: np.ndarray) -> None:
        """The uint8 array `src` into `dst`, of the same length."""
        for a in range(0, len(dst), UPLOAD_CHUNK):
            b = min(a + UPLOAD_CHUNK, len(dst))
            self._tasks.setdefault(group, []).append(
                self._pool.submit(_copy_span, src[a:b], dst[a:b]))

    def wait(self, group: str) -> float:
        """Block until every task of `group` has ended, then re-raise the first error; returns
        the seconds from its first task's start to its last one's end: the copy's own span."""
        tasks = self._tasks.pop(group, [])
        try:
            spans = [f.result() for f in tasks]
        except BaseException:
            wait_all(tasks)  # the others may still be writing: let them end first
            raise
        self.fallbacks += sum(fell for _, _, fell in spans)
        return max(e for _, e, _ in spans) - min(s for s, _, _ in spans) if spans else 0.0

    def close(self) -> None:
        """Cancel what has not started, wait for what has: nothing writes into freed memory."""
        self._pool.shutdown(wait=True, cancel_futures=True)


class Source:
    """Where a load takes a scene's section bytes from: "file" (preadv from the file
    `runtime.open` checked), "mapping" (copy from the checked views, with madvise hints) or
    "arrays" (copy from a scene that did not come from `runtime.open`)."""

    def __init__(self, scene: Any, ident: tuple[int, int, int, int] | None, mode: str) -> None:
        self.scene = scene
        self.fd: int | None = None
        if ident is not None and mode == "auto":
            self.fd = _open_same_file(scene.path, ident)
        self.kind = "file" if self.fd is not None else "mapping" if ident is not None \
            else "arrays"

    def fill(self, uploader: Uploader, group: str, kind: fmt.SectionKind, view: np.ndarray,
             dst: np.ndarray) -> None:
        """Queue the copy of section `kind` (whose checked view is `view`) into `dst`."""
        if self.fd is not None:
            offset, nbytes = _section_range(self.scene, kind)
            if nbytes != len(dst):
                raise RuntimeError(f"section {kind.name}: {nbytes} bytes for a {len(dst)}-byte "
                                   "buffer")
            uploader.read(group, self.fd, offset, dst, view.view(np.uint8))
            return
        src = np.ascontiguousarray(view, dtype=fmt.SECTION_DTYPES[kind]).reshape(-1)
        if self.kind == "mapping":
            _advise(self.scene, *_section_range(self.scene, kind))
        uploader.copy(group, src.view(np.uint8), dst)

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def start_inputs(device: Device, scene: Any, source: Source, uploader: Uploader,
                 buffers: dict[str, Buffer]) -> tuple[list[tuple[Buffer, Buffer]], int]:
    """Create the ``vertices`` and ``indices`` buffers (and their staging buffers, named
    ``staging_*``) in `buffers` and queue their bytes on the workers as group "inputs".

    The buffers' addresses are valid on return, their contents only after `finish_inputs`.
    Returns the (staging, destination) pairs and the bytes queued.
    """
    staged: list[tuple[Buffer, Buffer]] = []
    nbytes_total = 0
    for name, kind, extra in (
            ("vertices", fmt.SectionKind.VERTICES, vk.VK_BUFFER_USAGE_VERTEX_BUFFER_BIT),
            ("indices", fmt.SectionKind.INDICES, vk.VK_BUFFER_USAGE_INDEX_BUFFER_BIT)):
        view = getattr(scene, name)
        nbytes = len(view) * fmt.SECTION_DTYPES[kind].itemsize
        buf, stage = input_buffer(device, nbytes, INPUT_USAGE | extra)
        buffers[name] = buf
        if stage is not None:
            buffers["staging_" + name] = stage
            staged.append((stage, buf))
        source.fill(uploader, "inputs", kind, view, (stage or buf).view()[:nbytes])
        nbytes_total += nbytes
    return staged, nbytes_total


def finish_inputs(device: Device, uploader: Uploader, staged: list[tuple[Buffer, Buffer]],
                  buffers: dict[str, Buffer]) -> tuple[float, float, float]:
    """Wait for group "inputs", run the staging copies and free the staging buffers.

    Returns (the copy's own span, the wall time waited for it, the staging submission's time).
    """
    t = time.perf_counter()
    copy_s = uploader.wait("inputs")
    wait_s = time.perf_counter() - t
    staging_s = copy_staged(device, staged)
    for name in ("vertices", "indices"):
        device.destroy_buffer(buffers.pop("staging_" + name, None))
    return copy_s, wait_s, staging_s


def read_instances(scene: Any, source: Source, uploader: Uploader) -> np.ndarray:
    """A host array the TLAS instance table is being read into on the workers (group
    "instances"): the build patches BLAS addresses into it before it goes to the device."""
    inst = np.empty(len(scene.tlas_instances), fmt.TLAS_INSTANCE_DTYPE)
    source.fill(uploader, "instances", fmt.SectionKind.TLAS_INSTANCES, scene.tlas_instances,
                inst.view(np.uint8))
    return inst


def upload_table(device: Device, data: np.ndarray, usage: int,
                 uploader: Uploader | None = None) -> Buffer:
    """One buffer holding `data`: one memmove into mapped memory, or with `uploader` a copy on
    its workers (a table of tens of MiB, as a million TLAS instances are); through a staging
    copy where the device needs one. On failure nothing it created is left."""
    nbytes = int(data.nbytes)
    src = np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    buf, stage = input_buffer(device, nbytes, usage)
    try:
        target = stage or buf
        if uploader is None:
            target.write(0, src, nbytes)
        else:
            uploader.copy("table", src, target.view()[:nbytes])
            uploader.wait("table")
        if stage is not None:
            copy_staged(device, [(stage, buf)])
    except BaseException:
        device.destroy_buffer(buf)
        raise
    finally:
        device.destroy_buffer(stage)
    return buf


def input_buffer(device: Device, nbytes: int, usage: int) -> tuple[Buffer, Buffer | None]:
    """The buffer the GPU reads, and the staging buffer the host fills where that buffer is not
    host-visible device-local memory but the device has device-local memory (else None: the
    host writes the buffer itself)."""
    usage |= vk.VK_BUFFER_USAGE_TRANSFER_DST_BIT
    buf = device.create_buffer(nbytes, usage, host="write")
    if buf.device_local or not device.has_device_local_memory:
        return buf, None
    device.destroy_buffer(buf)
    buf = device.create_buffer(nbytes, usage, host="none")
    try:
        stage = device.create_buffer(nbytes, vk.VK_BUFFER_USAGE_TRANSFER_SRC_BIT,
                                     host="staging", device_address=False)
    except BaseException:
        device.destroy_buffer(buf)
        raise
    return buf, stage


def copy_staged(device: Device, pairs: list[tuple[Buffer, Buffer]]) -> float:
    """One submission copying each staging buffer into its device-local buffer; returns its
    submit-to-fence seconds (0 without pairs)."""
    if not pairs:
        return 0.0
    regions = [vk.ffi.new("VkBufferCopy *", {"srcOffset": 0, "dstOffset": 0, "size": dst.size})
               for _, dst in pairs]

    def record(cmd: Any) -> None:
        for (stage, dst), region in zip(pairs, regions, strict=True):
            vk.lib.vkCmdCopyBuffer(cmd, stage.handle, dst.handle, 1, region)
        device.barrier(cmd, vk.VK_PIPELINE_STAGE_TRANSFER_BIT, vk.VK_ACCESS_TRANSFER_WRITE_BIT,
                       vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR
                       | vk.VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR,
                       vk.VK_ACCESS_SHADER_READ_BIT
                       | vk.VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR)

    return device.submit(record)


# --- helpers ----------------------------------------------------------------------------------

def _pread_exact(fd: int, offset: int, dst: np.ndarray, fallback: np.ndarray
                 ) -> tuple[float, float, bool]:
    """Read `len(dst)` file bytes at `offset` into `dst`; if the kernel refuses (a sandbox may
    not read into a device mapping), copy the same checked bytes from `fallback` instead."""
    t0 = time.perf_counter()
    view = memoryview(dst)
    done = 0
    try:
        while done < len(view):
            n = os.preadv(fd, [view[done:]], offset + done)
            if n <= 0:
                raise OSError(f"file ended {len(view) - done} bytes early at {offset + done}")
            done += n
    except OSError:
        np.copyto(dst, fallback)
        return t0, time.perf_counter(), True
    return t0, time.perf_counter(), False


def _copy_span(src: np.ndarray, dst: np.ndarray) -> tuple[float, float, bool]:
    t0 = time.perf_counter()
    np.copyto(dst, src)  # releases the GIL for a plain byte copy
    return t0, time.perf_counter(), False


def _open_same_file(path: Any, ident: tuple[int, int, int, int]) -> int | None:
    """A read-only descriptor of `path` if it is still the file `runtime.open` checked (a cook
    that replaced it by rename, or an edit, voids the check: the mapping still holds the old
    bytes, so the caller copies from there instead)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except (OSError, TypeError):
        return None
    st = os.fstat(fd)
    if (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns) != tuple(ident):
        os.close(fd)
        return None
    return fd


def _section_range(scene: Any, kind: fmt.SectionKind) -> tuple[int, int]:
    row = scene.sections[scene.sections["kind"] == int(kind)][0]
    return int(row["offset"]), int(row["byte_size"])


def _advise(scene: Any, offset: int, nbytes: int) -> None:
    """Sequential read-ahead hints for a copy out of the mapping (advice only: failure is fine)."""
    buf = getattr(scene, "_buffer", None)
    if not isinstance(buf, mmap.mmap) or nbytes <= 0:
        return
    start = offset - offset % mmap.PAGESIZE
    for advice in (mmap.MADV_SEQUENTIAL, mmap.MADV_WILLNEED):
        try:
            buf.madvise(advice, start, offset + nbytes - start)
        except (OSError, ValueError):
            return
