"""The five load phases: upload, BLAS batch build (+ compaction), geometry info, TLAS instances,
TLAS build.

Why this shape: a driver builds many BLASes in one vkCmdBuildAccelerationStructuresKHR call far
faster than one call each (it can overlap them), and one scratch buffer reused by every batch
keeps peak memory at the budget instead of the sum of all scratch. The per-geometry and per-BLAS
Vulkan structs are filled as numpy records laid out with the cffi offsets of the real structs,
so nothing loops over geometries in Python; the only Python loops run once per BLAS (size query,
create, compact copy), never per triangle or instance.

Why the upload looks like this: one thread copying 170 MB out of the file mapping ran at
2.8-3.2 GiB/s on the H100 machine (50 ms against a 5 ms BLAS build). The copies now run on worker
threads that release the GIL (8 threads: ~10 GiB/s there) while the main thread does the BLAS
setup, which needs only buffer addresses, not their contents. A scene from `runtime.open` is read
with `os.preadv` from its file straight into the mapped buffer memory (no page faults, nothing
mapped into the process); per thread that measured the same as copying from the mapping (2.5 vs
2.8 GiB/s there), so the threads, not the syscall, are the win.

Invariants:

* Before any Vulkan object is created every index, range and cross-reference a GPU would follow
  is known to be in bounds (a bad index or address crashes the process, not an exception): by
  `validate` for any scene, or, for a scene whose views are still the ones `runtime.open`
  checked (`verified_file`), by that check plus the device limits (`validate_limits`).
* Bytes are read from a scene's file only when the open file is the one `runtime.open` checked
  (same device, inode, size and mtime); otherwise they are copied from the checked views.
* No worker thread is running when a buffer it writes is freed (`_Uploader.close` first).
* Each group with geometry_count > 0 gets one BLAS whose geometries are the group's rows of the
  geometry table, in table order, so gl_GeometryIndexEXT + the TLAS custom index (the group's
  first geometry) is the geometry-table row, which is also the geometry info record.
* A geometry's firstVertex is 0 and its vertex address is offset to the mesh's first vertex
  (lavapipe applies firstVertex twice; the cooked indices are local to the mesh anyway).
* Scratch base and every per-BLAS scratch offset are multiples of
  minAccelerationStructureScratchOffsetAlignment; AS storage offsets are multiples of 256.
"""

from __future__ import annotations

import mmap
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from . import format as fmt
from . import vk
from .checks import SceneCode, SceneFormatError, check_tables
from .scene import Scene

if TYPE_CHECKING:
    from .device import Buffer, Device, GpuScene

AS_STORAGE_ALIGNMENT = 256
DEFAULT_SCRATCH_BUDGET = 256 << 20
VERTEX_STRIDE = fmt.VERTEX_DTYPE.itemsize

GEOMETRY_INFO_DTYPE = np.dtype([("vertex_address", "<u8"), ("index_address", "<u8"),
                                ("material", "<u4"), ("pad", "<u4")])
"""The shader-side record of one BLAS geometry (24 bytes, std430-compatible)."""
assert GEOMETRY_INFO_DTYPE.itemsize == 24


@dataclass(frozen=True)
class BuildOptions:
    fast_build: bool = False
    """PREFER_FAST_BUILD instead of PREFER_FAST_TRACE for the BLASes (the TLAS is always
    fast-trace: it is small and traced by every ray)."""
    compact: bool = True
    """ALLOW_COMPACTION, then a compacted-size query and a COMPACT copy; originals are freed."""
    scratch_budget: int = DEFAULT_SCRATCH_BUDGET
    """Bytes of BLAS scratch per batch; BLASes build in as few sequential batches as fit."""
    compact_below: float = 0.97
    """Run the COMPACT copies only when compacted / original total storage is below this (a copy
    that frees under 3% is pure cost); values above 1 always copy."""
    upload: str = "auto"
    """"auto": read a verified scene's sections from its file; "mapping": copy them from the
    mapped views (the slower path, kept to measure against and as the fallback)."""
    upload_threads: int = 0
    """Worker threads for the host copies; 0 picks min(8, CPU count)."""

    def __post_init__(self) -> None:
        if self.upload not in ("auto", "mapping"):
            raise ValueError(f"upload={self.upload!r}: expected 'auto' or 'mapping'")


def _struct_dtype(ctype: str, fields: dict[str, tuple[str, str]]) -> np.dtype:
    """A numpy record laid out exactly like the C struct: offsets come from cffi, not from us.
    `fields` maps a numpy name to (dotted C field path, numpy type)."""
    names, formats, offsets = [], [], []
    for name, (path, npt) in fields.items():
        off, t = 0, ctype
        for part in path.split("."):
            off += vk.ffi.offsetof(t, part)
            ftype = dict(vk.ffi.typeof(t).fields)[part].type
            t = ftype.cname
        names.append(name)
        formats.append(npt)
        offsets.append(off)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                     "itemsize": vk.ffi.sizeof(ctype)})


_G = "VkAccelerationStructureGeometryKHR"
GEOMETRY_STRUCT = _struct_dtype(_G, {
    "sType": ("sType", "<u4"), "geometryType": ("geometryType", "<u4"),
    "tri_sType": ("geometry.triangles.sType", "<u4"),
    "vertexFormat": ("geometry.triangles.vertexFormat", "<u4"),
    "vertexData": ("geometry.triangles.vertexData", "<u8"),
    "vertexStride": ("geometry.triangles.vertexStride", "<u8"),
    "maxVertex": ("geometry.triangles.maxVertex", "<u4"),
    "indexType": ("geometry.triangles.indexType", "<u4"),
    "indexData": ("geometry.triangles.indexData", "<u8"),
    "transformData": ("geometry.triangles.transformData", "<u8"),
    "flags": ("flags", "<u4"),
})
BUILD_INFO_STRUCT = _struct_dtype("VkAccelerationStructureBuildGeometryInfoKHR", {
    "sType": ("sType", "<u4"), "type": ("type", "<u4"), "flags": ("flags", "<u4"),
    "mode": ("mode", "<u4"), "src": ("srcAccelerationStructure", "<u8"),
    "dst": ("dstAccelerationStructure", "<u8"), "geometryCount": ("geometryCount", "<u4"),
    "pGeometries": ("pGeometries", "<u8"), "ppGeometries": ("ppGeometries", "<u8"),
    "scratchData": ("scratchData", "<u8"),
})
RANGE_STRUCT = np.dtype([("primitiveCount", "<u4"), ("primitiveOffset", "<u4"),
                         ("firstVertex", "<u4"), ("transformOffset", "<u4")])
assert RANGE_STRUCT.itemsize == vk.ffi.sizeof("VkAccelerationStructureBuildRangeInfoKHR")


def align_up(x: np.ndarray | int, a: int) -> Any:
    return (x + a - 1) // a * a


def _handle_int(h: Any) -> int:
    return int(vk.ffi.cast("uintptr_t", h))


def _ptr(ctype: str, arr: np.ndarray, byte_offset: int = 0) -> Any:
    return vk.ffi.cast(ctype, arr.ctypes.data + byte_offset)


_CHECKED_VIEWS = {fmt.SectionKind.VERTICES: "vertices", fmt.SectionKind.INDICES: "indices",
                  fmt.SectionKind.MESHES: "meshes", fmt.SectionKind.GROUPS: "groups",
                  fmt.SectionKind.GEOMETRIES: "geometries",
                  fmt.SectionKind.TLAS_INSTANCES: "tlas_instances",
                  fmt.SectionKind.MATERIALS: "materials"}


def verified_file(scene: Any) -> tuple[int, int, int, int] | None:
    """The file identity `runtime.open` recorded, if every view a load reads is still the
    read-only view of the mapping it checked; else None (the scene gets the full `validate`).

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
        if kind not in _CHECKED_VIEWS:
            continue
        a = getattr(scene, _CHECKED_VIEWS[kind], None)
        count, offset = int(row["count"]), int(row["offset"])
        if (not isinstance(a, np.ndarray) or a.flags.writeable or a.ndim != 1
                or not a.flags.c_contiguous or a.dtype != fmt.SECTION_DTYPES[kind]
                or len(a) != count or (count and a.ctypes.data != base + offset)):
            return None
    return tuple(ident)  # type: ignore[return-value]


def validate(scene: Scene, limits: Any) -> None:
    """Every range a build or a shader follows, checked with numpy before any GPU work."""
    _validate_structure(scene)
    validate_limits(scene, limits)


def _fail(scene: Any, reason: str) -> SceneFormatError:
    return SceneFormatError(getattr(scene, "path", "<scene>"), reason, SceneCode.RANGE)


def _validate_structure(scene: Scene) -> None:
    """The cross-reference checks `runtime.open` runs, on the scene's arrays as they are now
    (a caller may have replaced any of them since the file was opened)."""
    K = fmt.SectionKind
    views = {kind: np.asarray(getattr(scene, name)) for kind, name in (
        (K.VERTICES, "vertices"), (K.INDICES, "indices"), (K.MESHES, "meshes"),
        (K.INSTANCES, "instances"), (K.GROUPS, "groups"), (K.GEOMETRIES, "geometries"),
        (K.TLAS_INSTANCES, "tlas_instances"), (K.MATERIALS, "materials"))}
    check_tables(views, getattr(scene, "path", "<scene>"))


def validate_limits(scene: Scene, limits: Any) -> None:
    """What only the device knows (its geometry, triangle and instance limits), and finite TLAS
    transforms (the file format does not promise them). Per group and instance, never per
    triangle: this is all a verified scene costs."""
    meshes, groups, geoms = scene.meshes, scene.groups, scene.geometries
    fg = groups["first_geometry"].astype(np.int64)
    gc = groups["geometry_count"].astype(np.int64)
    if np.any(gc > limits.max_geometry_count):
        raise _fail(scene, f"a group has more than the device's {limits.max_geometry_count} "
                    "geometries")
    if len(geoms):
        prim = meshes["index_count"][geoms["mesh_id"].astype(np.int64)].astype(np.int64) // 3
        csum = np.concatenate([[0], np.cumsum(prim)])
        per_group = csum[fg + gc] - csum[fg]
        if np.any(per_group > limits.max_primitive_count):
            raise _fail(scene, f"a group has more than the device's "
                        f"{limits.max_primitive_count} triangles")
    tlas = scene.tlas_instances
    if len(tlas) > limits.max_instance_count:
        raise _fail(scene, f"{len(tlas)} TLAS instances, the device takes "
                    f"{limits.max_instance_count}")
    if len(tlas) and not np.all(np.isfinite(tlas["transform"])):
        raise _fail(scene, "a TLAS instance transform is not finite")


# --- upload -----------------------------------------------------------------------------------

UPLOAD_CHUNK = 8 << 20
"""Bytes per worker task: large enough that a syscall costs nothing, small enough that every
worker gets several tasks of a 100 MiB section."""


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


class _Uploader:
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
        for a in range(0, len(dst), UPLOAD_CHUNK):
            b = min(a + UPLOAD_CHUNK, len(dst))
            self._tasks.setdefault(group, []).append(
                self._pool.submit(_copy_span, src[a:b], dst[a:b]))

    def wait(self, group: str) -> float:
        """Block until `group` is done (re-raising a worker's error); returns the seconds from
        its first task's start to its last one's end: the copy's own duration."""
        spans = [f.result() for f in self._tasks.pop(group, [])]
        self.fallbacks += sum(fell for _, _, fell in spans)
        return max(e for _, e, _ in spans) - min(s for s, _, _ in spans) if spans else 0.0

    def close(self) -> None:
        """Cancel what has not started, wait for what has: nothing writes into freed memory."""
        self._pool.shutdown(wait=True, cancel_futures=True)


class _Source:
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

    def fill(self, uploader: _Uploader, group: str, kind: fmt.SectionKind, view: np.ndarray,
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


def _input_buffer(device: Device, nbytes: int, usage: int) -> tuple[Buffer, Buffer | None]:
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


def _copy_staged(device: Device, pairs: list[tuple[Buffer, Buffer]]) -> float:
    """One submission copying each staging buffer into its device-local buffer."""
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


def _upload(device: Device, data: np.ndarray, usage: int) -> Buffer:
    """One buffer holding the small table `data` (geometry info): one memmove into mapped
    memory, or through a staging copy."""
    nbytes = int(data.nbytes)
    src = np.ascontiguousarray(data).reshape(-1).view(np.uint8) if nbytes else b""
    buf, stage = _input_buffer(device, nbytes, usage)
    if stage is None:
        buf.write(0, src, nbytes)
        return buf
    try:
        stage.write(0, src, nbytes)
        _copy_staged(device, [(stage, buf)])
    except BaseException:
        device.destroy_buffer(buf)
        raise
    finally:
        device.destroy_buffer(stage)
    return buf


def plan_batches(scratch_sizes: np.ndarray, budget: int) -> list[tuple[int, int]]:
    """Consecutive [start, end) runs whose aligned scratch fits `budget`; a BLAS bigger than the
    budget gets a batch of its own. Greedy in build order: the fewest batches for that order."""
    batches: list[tuple[int, int]] = []
    start, total = 0, 0
    for i, s in enumerate(scratch_sizes.tolist()):
        if i > start and total + s > budget:
            batches.append((start, i))
            start, total = i, 0
        total += s
    if len(scratch_sizes):
        batches.append((start, len(scratch_sizes)))
    return batches


def _create_as(device: Device, storage: Buffer, offsets: Any, sizes: Any, kind: int) -> list[Any]:
    """Acceleration structures at `offsets` in `storage`, one create-info struct reused (a
    fresh cffi struct per BLAS was a measurable share of the setup with many groups)."""
    keep: list[Any] = []
    info = vk.new("VkAccelerationStructureCreateInfoKHR", keep,
                  sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_CREATE_INFO_KHR,
                  buffer=storage.handle, type=kind)
    out = vk.ffi.new("VkAccelerationStructureKHR *")
    create = device.procs.vkCreateAccelerationStructureKHR
    handles: list[Any] = []
    try:
        for off, size in zip(np.asarray(offsets).tolist(), np.asarray(sizes).tolist(),
                             strict=True):
            info.offset = off
            info.size = size
            vk.check(create(device.device, info, vk.ffi.NULL, out),
                     "vkCreateAccelerationStructureKHR")
            handles.append(out[0])
    except BaseException:
        for h in handles:
            device.procs.vkDestroyAccelerationStructureKHR(device.device, h, vk.ffi.NULL)
        raise
    return handles


def _as_addresses(device: Device, handles: list[Any]) -> np.ndarray:
    """Device addresses of `handles` through the raw PFN, one info struct reused."""
    keep: list[Any] = []
    info = vk.new("VkAccelerationStructureDeviceAddressInfoKHR", keep,
                  sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_DEVICE_ADDRESS_INFO_KHR)
    get = device.procs.vkGetAccelerationStructureDeviceAddressKHR
    out = np.zeros(len(handles), np.uint64)
    for k, h in enumerate(handles):
        info.accelerationStructure = h
        out[k] = get(device.device, info)
    return out


def load(device: Device, scene: Scene, options: BuildOptions) -> GpuScene:
    """The five phases; every phase's wall time and every buffer's size go into `stats`."""
    from .device import GpuScene

    K = fmt.SectionKind
    t_start = time.perf_counter()
    times: dict[str, float] = {}
    counters0 = dict(device.counters)
    info = device.info
    ident = verified_file(scene)
    if ident is None:
        validate(scene, info)
    else:
        validate_limits(scene, info)
    times["validate_s"] = time.perf_counter() - t_start
    buffers: dict[str, Buffer] = {}
    blas_handles: list[Any] = []
    old_handles: list[Any] = []
    tlas_handle = None
    procs, dev = device.procs, device.device
    destroy_as = procs.vkDestroyAccelerationStructureKHR
    uploader = _Uploader(options.upload_threads)
    source = _Source(scene, ident, options.upload)
    try:
        # 1. upload: buffers now, bytes on the workers while the BLAS setup runs -----------
        t = time.perf_counter()
        input_usage = (vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT
                       | vk.VK_BUFFER_USAGE_ACCELERATION_STRUCTURE_BUILD_INPUT_READ_ONLY_BIT_KHR
                       | vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT)
        staged: list[tuple[Buffer, Buffer]] = []
        upload_bytes = 0
        for name, kind, extra in (("vertices", K.VERTICES, vk.VK_BUFFER_USAGE_VERTEX_BUFFER_BIT),
                                  ("indices", K.INDICES, vk.VK_BUFFER_USAGE_INDEX_BUFFER_BIT)):
            view = getattr(scene, name)
            nbytes = len(view) * fmt.SECTION_DTYPES[kind].itemsize
            buf, stage = _input_buffer(device, nbytes, input_usage | extra)
            buffers[name] = buf
            if stage is not None:
                buffers["staging_" + name] = stage
                staged.append((stage, buf))
            source.fill(uploader, "inputs", kind, view, (stage or buf).view()[:nbytes])
            upload_bytes += nbytes
        src = scene.tlas_instances
        ninst = len(src)
        inst = np.empty(ninst, fmt.TLAS_INSTANCE_DTYPE)
        source.fill(uploader, "instances", K.TLAS_INSTANCES, src, inst.view(np.uint8))
        times["upload_issue_s"] = time.perf_counter() - t

        # 2. BLAS setup ----------------------------------------------------------------------
        t = time.perf_counter()
        geoms, meshes, groups = scene.geometries, scene.meshes, scene.groups
        ngeom = len(geoms)
        gmesh = meshes[geoms["mesh_id"].astype(np.int64)]
        prim = (gmesh["index_count"] // 3).astype(np.uint32)
        vaddr = np.uint64(buffers["vertices"].address) \
            + gmesh["first_vertex"].astype(np.uint64) * np.uint64(VERTEX_STRIDE)
        iaddr = np.uint64(buffers["indices"].address) \
            + gmesh["first_index"].astype(np.uint64) * np.uint64(fmt.INDEX_DTYPE.itemsize)
        geo = np.zeros(max(ngeom, 1), GEOMETRY_STRUCT)
        if ngeom:
            geo["sType"] = vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_KHR
            geo["geometryType"] = vk.VK_GEOMETRY_TYPE_TRIANGLES_KHR
            geo["tri_sType"] = \
                vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_TRIANGLES_DATA_KHR
            geo["vertexFormat"] = vk.VK_FORMAT_R32G32B32_SFLOAT
            geo["vertexData"][:ngeom] = vaddr
            geo["vertexStride"] = VERTEX_STRIDE
            geo["maxVertex"][:ngeom] = np.maximum(gmesh["vertex_count"].astype(np.int64) - 1, 0)
            geo["indexType"] = vk.VK_INDEX_TYPE_UINT32
            geo["indexData"][:ngeom] = iaddr
            geo["flags"][:ngeom] = geoms["flags"]
        ranges = np.zeros(max(ngeom, 1), RANGE_STRUCT)
        ranges["primitiveCount"][:ngeom] = prim
        prim_counts = np.ascontiguousarray(ranges["primitiveCount"])

        bg = np.flatnonzero(groups["geometry_count"] > 0)
        nblas = len(bg)
        fg = groups["first_geometry"].astype(np.int64)[bg]
        gc = groups["geometry_count"].astype(np.int64)[bg]
        build_flags = (vk.VK_BUILD_ACCELERATION_STRUCTURE_PREFER_FAST_BUILD_BIT_KHR
                       if options.fast_build
                       else vk.VK_BUILD_ACCELERATION_STRUCTURE_PREFER_FAST_TRACE_BIT_KHR)
        if options.compact:
            build_flags |= vk.VK_BUILD_ACCELERATION_STRUCTURE_ALLOW_COMPACTION_BIT_KHR
        infos = np.zeros(max(nblas, 1), BUILD_INFO_STRUCT)
        infos["sType"] = vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_GEOMETRY_INFO_KHR
        infos["type"] = vk.VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR
        infos["flags"] = build_flags
        infos["mode"] = vk.VK_BUILD_ACCELERATION_STRUCTURE_MODE_BUILD_KHR
        infos["geometryCount"][:nblas] = gc
        infos["pGeometries"][:nblas] = np.uint64(geo.ctypes.data) \
            + fg.astype(np.uint64) * np.uint64(GEOMETRY_STRUCT.itemsize)
        range_ptrs = (np.uint64(ranges.ctypes.data)
                      + fg.astype(np.uint64) * np.uint64(RANGE_STRUCT.itemsize))
        range_ptrs = np.ascontiguousarray(range_ptrs, dtype=np.uint64)

        keep: list[Any] = []
        size_info = vk.new("VkAccelerationStructureBuildSizesInfoKHR", keep,
                           sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_SIZES_INFO_KHR)
        info_ptr = _ptr("VkAccelerationStructureBuildGeometryInfoKHR *", infos)
        prim_ptr = _ptr("uint32_t *", prim_counts)
        get_sizes = procs.vkGetAccelerationStructureBuildSizesKHR
        as_size = np.zeros(nblas, np.int64)
        scratch = np.zeros(nblas, np.int64)
        for b, first in enumerate(fg.tolist()):  # one query per BLAS (no batched form)
            get_sizes(dev, vk.VK_ACCELERATION_STRUCTURE_BUILD_TYPE_DEVICE_KHR, info_ptr + b,
                      prim_ptr + first, size_info)
            as_size[b] = size_info.accelerationStructureSize
            scratch[b] = size_info.buildScratchSize
        as_off = np.concatenate([[0], np.cumsum(align_up(as_size, AS_STORAGE_ALIGNMENT))])
        sa = info.scratch_alignment
        scratch_aligned = align_up(np.maximum(scratch, 1), sa)
        batches = plan_batches(scratch_aligned, options.scratch_budget)
        batch_scratch = max((int(scratch_aligned[s:e].sum()) for s, e in batches), default=0)

        # The TLAS sizes are known now too, so one pooled scratch serves both builds.
        tgeo = vk.new(_G, keep, sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_KHR,
                      geometryType=vk.VK_GEOMETRY_TYPE_INSTANCES_KHR)
        tgeo.geometry.instances.sType = \
            vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_INSTANCES_DATA_KHR
        tgeo.geometry.instances.arrayOfPointers = 0
        tinfo = vk.new("VkAccelerationStructureBuildGeometryInfoKHR", keep,
                       sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_GEOMETRY_INFO_KHR,
                       type=vk.VK_ACCELERATION_STRUCTURE_TYPE_TOP_LEVEL_KHR,
                       flags=vk.VK_BUILD_ACCELERATION_STRUCTURE_PREFER_FAST_TRACE_BIT_KHR,
                       mode=vk.VK_BUILD_ACCELERATION_STRUCTURE_MODE_BUILD_KHR,
                       geometryCount=1, pGeometries=tgeo)
        count = vk.ffi.new("uint32_t *", ninst)
        tsize_info = vk.new("VkAccelerationStructureBuildSizesInfoKHR", keep,
                            sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_SIZES_INFO_KHR)
        get_sizes(dev, vk.VK_ACCELERATION_STRUCTURE_BUILD_TYPE_DEVICE_KHR, tinfo, count,
                  tsize_info)
        tlas_size = int(tsize_info.accelerationStructureSize)
        tscratch = int(tsize_info.buildScratchSize)

        storage_usage = (vk.VK_BUFFER_USAGE_ACCELERATION_STRUCTURE_STORAGE_BIT_KHR
                         | vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT)
        scratch_usage = (vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT
                         | vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT)
        scratch_buf = device.transient_buffer("scratch", max(batch_scratch, tscratch) + sa,
                                              scratch_usage)
        scratch_base = align_up(scratch_buf.address, sa)
        query_pool = None
        blas_build_s = 0.0
        # With compaction on, the build storage is dead once the COMPACT copies ran: it comes
        # from the device's pool, and leaves the pool only if the copies are skipped.
        build_storage_pooled = bool(options.compact and nblas)
        if nblas:
            if build_storage_pooled:
                build_storage = device.transient_buffer("blas_build", int(as_off[-1]),
                                                        storage_usage)
            else:
                build_storage = buffers["blas"] = device.create_buffer(int(as_off[-1]),
                                                                       storage_usage)
            blas_handles[:] = _create_as(device, build_storage, as_off[:-1], as_size,
                                         vk.VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR)
            infos["dst"][:nblas] = [_handle_int(h) for h in blas_handles]
            for s, e in batches:
                offs = np.concatenate([[0], np.cumsum(scratch_aligned[s:e])[:-1]])
                infos["scratchData"][s:e] = np.uint64(scratch_base) + offs.astype(np.uint64)
            if options.compact:
                qp_info = vk.new("VkQueryPoolCreateInfo", keep,
                                 sType=vk.VK_STRUCTURE_TYPE_QUERY_POOL_CREATE_INFO,
                                 queryType=vk.VK_QUERY_TYPE_ACCELERATION_STRUCTURE_COMPACTED_SIZE_KHR,
                                 queryCount=nblas)
                qp = vk.ffi.new("VkQueryPool *")
                vk.check(vk.lib.vkCreateQueryPool(dev, qp_info, vk.ffi.NULL, qp),
                         "vkCreateQueryPool")
                query_pool = qp[0]
        times["blas_setup_s"] = time.perf_counter() - t

        # 1b. the upload finishes: wait for the workers (and the staging copy, if any) -------
        t = time.perf_counter()
        times["upload_copy_s"] = uploader.wait("inputs")
        times["upload_wait_s"] = time.perf_counter() - t
        times["upload_staging_s"] = _copy_staged(device, staged)
        for name in ("vertices", "indices"):
            device.destroy_buffer(buffers.pop("staging_" + name, None))
        times["upload_s"] = times["upload_issue_s"] + time.perf_counter() - t

        # 2. BLAS build --------------------------------------------------------------------
        t = time.perf_counter()
        if nblas:
            handles_arr = vk.ffi.new("VkAccelerationStructureKHR[]", blas_handles)
            build = procs.vkCmdBuildAccelerationStructuresKHR
            pp = vk.ffi.cast("VkAccelerationStructureBuildRangeInfoKHR **",
                             range_ptrs.ctypes.data)

            def record_blas(cmd: Any) -> None:
                # The pooled scratch was last written by an earlier load's builds.
                _as_barrier(device, cmd)
                if query_pool is not None:
                    vk.lib.vkCmdResetQueryPool(cmd, query_pool, 0, nblas)
                for k, (s, e) in enumerate(batches):
                    if k:  # the next batch reuses the scratch the previous one wrote
                        _as_barrier(device, cmd)
                    build(cmd, e - s, info_ptr + s, pp + s)
                if query_pool is not None:
                    _as_barrier(device, cmd)
                    procs.vkCmdWriteAccelerationStructuresPropertiesKHR(
                        cmd, nblas, handles_arr,
                        vk.VK_QUERY_TYPE_ACCELERATION_STRUCTURE_COMPACTED_SIZE_KHR,
                        query_pool, 0)

            blas_build_s = device.submit(record_blas)
        times["blas_build_s"] = blas_build_s
        times["blas_s"] = times["blas_setup_s"] + time.perf_counter() - t
        blas_bytes = int(as_off[-1])
        compacted_bytes = blas_bytes

        # 2b. compaction -------------------------------------------------------------------
        t = time.perf_counter()
        alloc0 = device.counters["alloc_s"]
        times["compaction_copy_s"] = 0.0
        compaction_skipped = False
        if query_pool is not None:
            sizes = np.zeros(nblas, np.uint64)
            try:
                vk.check(vk.lib.vkGetQueryPoolResults(
                    dev, query_pool, 0, nblas, sizes.nbytes, _ptr("void *", sizes), 8,
                    vk.VK_QUERY_RESULT_64_BIT | vk.VK_QUERY_RESULT_WAIT_BIT),
                    "vkGetQueryPoolResults")
            finally:
                vk.lib.vkDestroyQueryPool(dev, query_pool, vk.ffi.NULL)
            csize = sizes.astype(np.int64)
            if np.any(csize <= 0) or np.any(csize > as_size):
                raise RuntimeError("driver reported an impossible compacted size")
            c_off = np.concatenate([[0], np.cumsum(align_up(csize, AS_STORAGE_ALIGNMENT))])
            # A copy that frees (almost) nothing is pure cost: lavapipe reports compacted ==
            # original for every BLAS. The query still ran; the stats say it was skipped.
            compaction_skipped = bool(c_off[-1] >= options.compact_below * as_off[-1])
        if query_pool is not None and not compaction_skipped:
            buffers["blas"] = device.create_buffer(int(c_off[-1]), storage_usage)
            old_handles, blas_handles[:] = list(blas_handles), []
            blas_handles[:] = _create_as(device, buffers["blas"], c_off[:-1], csize,
                                         vk.VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR)
            copy_info = vk.new("VkCopyAccelerationStructureInfoKHR", keep,
                               sType=vk.VK_STRUCTURE_TYPE_COPY_ACCELERATION_STRUCTURE_INFO_KHR,
                               mode=vk.VK_COPY_ACCELERATION_STRUCTURE_MODE_COMPACT_KHR)
            copy = procs.vkCmdCopyAccelerationStructureKHR

            def record_compact(cmd: Any) -> None:
                for src_h, dst_h in zip(old_handles, blas_handles, strict=True):
                    copy_info.src = src_h
                    copy_info.dst = dst_h
                    copy(cmd, copy_info)

            times["compaction_copy_s"] = device.submit(record_compact)
            for h in old_handles:
                destroy_as(dev, h, vk.ffi.NULL)
            old_handles = []
            compacted_bytes = int(c_off[-1])
        elif build_storage_pooled:
            buffers["blas"] = device.take_transient("blas_build")  # the BLASes live there
        times["compaction_alloc_s"] = device.counters["alloc_s"] - alloc0
        times["compaction_s"] = time.perf_counter() - t

        blas_addr = np.zeros(len(groups), np.uint64)
        blas_addr[bg] = _as_addresses(device, blas_handles)

        # 3. geometry info -----------------------------------------------------------------
        t = time.perf_counter()
        ginfo = np.zeros(ngeom, GEOMETRY_INFO_DTYPE)
        ginfo["vertex_address"] = vaddr
        ginfo["index_address"] = iaddr
        ginfo["material"] = geoms["material_id"]
        buffers["geometry_info"] = _upload(device, ginfo,
                                           vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT
                                           | vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT)
        times["geometry_info_s"] = time.perf_counter() - t

        # 4. TLAS instances: the host copy was read during the BLAS phases; patch, write ------
        t = time.perf_counter()
        times["instances_read_s"] = uploader.wait("instances")
        words = inst.view(np.uint64).reshape(ninst, fmt.TLAS_INSTANCE_DTYPE.itemsize // 8)
        col = fmt.TLAS_INSTANCE_DTYPE.fields["group_id"][1] // 8
        gid = inst["group_id"].astype(np.int64)
        if ninst and (gid.max() >= len(groups)):  # the bytes read must be the bytes checked
            raise _fail(scene, "a TLAS instance names a group that does not exist")
        words[:, col] = blas_addr[gid]
        buf, stage = _input_buffer(device, inst.nbytes, input_usage)
        buffers["instances"] = buf
        if stage is not None:
            buffers["staging_instances"] = stage
        uploader.copy("instances", inst.view(np.uint8), (stage or buf).view()[:inst.nbytes])
        uploader.wait("instances")
        if stage is not None:
            _copy_staged(device, [(stage, buf)])
            device.destroy_buffer(buffers.pop("staging_instances"))
        max_sbt = int((inst["sbt_offset_flags"] & np.uint32(0xFFFFFF)).max()) if ninst else 0
        times["instances_s"] = time.perf_counter() - t

        # 5. TLAS build --------------------------------------------------------------------
        t = time.perf_counter()
        tgeo.geometry.instances.data.deviceAddress = buffers["instances"].address
        buffers["tlas"] = device.create_buffer(tlas_size, storage_usage)
        tlas_handle = _create_as(device, buffers["tlas"], [0], [tlas_size],
                                 vk.VK_ACCELERATION_STRUCTURE_TYPE_TOP_LEVEL_KHR)[0]
        tinfo.dstAccelerationStructure = tlas_handle
        tinfo.scratchData.deviceAddress = scratch_base
        trange = vk.new("VkAccelerationStructureBuildRangeInfoKHR", keep, primitiveCount=ninst)
        tranges = vk.ffi.new("VkAccelerationStructureBuildRangeInfoKHR *[]", [trange])

        def record_tlas(cmd: Any) -> None:
            # BLAS builds/copies (earlier submissions) -> TLAS build reads them; the BLAS
            # builds' scratch -> the TLAS build's scratch.
            _as_barrier(device, cmd)
            procs.vkCmdBuildAccelerationStructuresKHR(cmd, 1, tinfo, tranges)
            # TLAS build -> every later trace reads it.
            device.barrier(cmd, vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR,
                           vk.VK_ACCESS_ACCELERATION_STRUCTURE_WRITE_BIT_KHR,
                           vk.VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR,
                           vk.VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR)

        times["tlas_build_s"] = device.submit(record_tlas)
        times["tlas_s"] = time.perf_counter() - t
        tlas_address = int(_as_addresses(device, [tlas_handle])[0])
    except BaseException:
        uploader.close()
        vk.lib.vkDeviceWaitIdle(dev)
        for h in [*blas_handles, *old_handles]:
            destroy_as(dev, h, vk.ffi.NULL)
        if tlas_handle is not None:
            destroy_as(dev, tlas_handle, vk.ffi.NULL)
        for b in buffers.values():
            device.destroy_buffer(b)
        raise
    finally:
        uploader.close()
        source.close()
    times["total_s"] = time.perf_counter() - t_start
    times["raw_build_s"] = times["blas_build_s"] + times["tlas_build_s"]
    c1 = device.counters
    copy_s = times["upload_copy_s"]
    stats: dict[str, Any] = {
        "device": info.name,
        "triangles": int(prim.sum()) if ngeom else 0,
        "geometries": ngeom,
        "blas_count": nblas,
        "instances": ninst,
        "batches": len(batches),
        "build_flags": "fast_build" if options.fast_build else "fast_trace",
        "compacted": bool(options.compact and nblas and not compaction_skipped),
        "compaction_skipped": compaction_skipped,
        "validated": "limits" if ident is not None else "full",
        "upload_source": source.kind,
        "upload_threads": uploader.threads,
        "upload_read_fallbacks": uploader.fallbacks,
        "upload_gib_per_s": upload_bytes / copy_s / 2**30 if copy_s > 0 else None,
        "staged_upload": bool(staged),
        "alloc_s": c1["alloc_s"] - counters0["alloc_s"],
        "allocs": int(c1["allocs"] - counters0["allocs"]),
        "free_s": c1["free_s"] - counters0["free_s"],
        "vertex_bytes": int(scene.vertices.nbytes),
        "index_bytes": int(scene.indices.nbytes),
        "geometry_info_bytes": int(ginfo.nbytes),
        "instance_bytes": int(inst.nbytes),
        "blas_bytes_uncompacted": blas_bytes,
        "blas_bytes": compacted_bytes,
        "blas_bytes_compacted_query": int(c_off[-1]) if query_pool is not None else None,
        "blas_scratch_bytes": batch_scratch,
        "tlas_bytes": tlas_size,
        "tlas_scratch_bytes": tscratch,
        "times": times,
    }
    return GpuScene(device=device, tlas=tlas_handle, tlas_address=tlas_address,
                    blas=blas_handles, buffers=buffers, geometry_count=ngeom,
                    instance_count=ninst, max_sbt_offset=max_sbt, stats=stats)


def _as_barrier(device: Device, cmd: Any) -> None:
    access = (vk.VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR
              | vk.VK_ACCESS_ACCELERATION_STRUCTURE_WRITE_BIT_KHR)
    device.barrier(cmd, vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR, access,
                   vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR, access)
