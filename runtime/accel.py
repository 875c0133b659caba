"""Acceleration-structure build: a checked scene's BLASes and TLAS, in the phases of a load.

`load` reads the scene's tables into private memory and checks them there, starts the checked
upload of its vertices and indices (`runtime.upload`) and runs, while the bytes are in flight,
the phases below, each a function whose docstring states what it needs and promises:

1. `group_geometries`: one BLAS per group with geometry, its geometries' Vulkan structs;
2. `plan_builds`, `allocate_blas`, `build_blas`: one batched BLAS build with one scratch
   buffer (`compact_blas` then copies them into compacted storage where that pays);
3. `write_geometry_info`: the record per geometry the closest-hit shader reads;
4. `write_tlas_instances`: the file's TLAS instances with each BLAS address patched in (on
   the host; a DMA load copies the table while the BLASes build and patches it on the device
   instead, `patch_on_device`);
5. `build_tlas`.

A DMA load (`BuildOptions.upload`) overlaps phase 2's build with the upload: waves of BLASes
(`plan_waves`) are submitted as the bytes they read land (`build_blas_waves`).

Why this shape: a driver builds many BLASes in one vkCmdBuildAccelerationStructuresKHR call far
faster than one call each (it can overlap them), and one scratch buffer reused by every batch
keeps peak memory at the budget instead of the sum of all scratch. The per-geometry and per-BLAS
Vulkan structs are filled as numpy records laid out with the cffi offsets of the real structs,
so nothing loops over geometries in Python; the only Python loops run once per BLAS (size query,
create, compact copy), never per triangle or instance.

Invariants:

* What reaches the GPU is what was checked (a bad index or address crashes the process, not
  an exception): the build reads only the load's private, checked copies of the tables
  (`upload.Tables`, checked before any Vulkan object is created, with the device limits:
  `check_limits`), and every vertex and index chunk is checked as it is copied, before the
  build submission that reads it. Nothing is taken from the scene's mapping on trust: a file
  rewritten in place after `runtime.open` is refused with a `SceneFormatError`.
* Each group with geometry_count > 0 gets one BLAS whose geometries are the group's rows of the
  geometry table, in table order, so gl_GeometryIndexEXT + the TLAS custom index (the group's
  first geometry) is the geometry-table row, which is also the geometry info record.
* A geometry's firstVertex is 0 and its vertex address is offset to the mesh's first vertex
  (lavapipe applies firstVertex twice; the cooked indices are local to the mesh anyway).
* Scratch base and every per-BLAS scratch offset are multiples of
  minAccelerationStructureScratchOffsetAlignment; AS storage offsets are multiples of 256.
* Everything a load creates is in its `Owned` record until the `GpuScene` takes it; a failure
  in any phase frees all of it (after the upload workers have stopped).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from . import format as fmt
from . import vk
from .checks import SceneCode, SceneFormatError
from .resources import Buffer, GpuScene
from .scene import Scene
from .staging import StagingRing
from .upload import (
    Source,
    Tables,
    Uploader,
    finish_inputs,
    finish_tlas_table,
    read_tables,
    start_inputs,
    tlas_table_memory,
    upload_table,
)

if TYPE_CHECKING:
    from .device import Device, DeviceInfo, Submission

AS_STORAGE_ALIGNMENT = 256
DEFAULT_SCRATCH_BUDGET = 256 << 20
VERTEX_STRIDE = fmt.VERTEX_DTYPE.itemsize
STORAGE_USAGE = (vk.VK_BUFFER_USAGE_ACCELERATION_STRUCTURE_STORAGE_BIT_KHR
                 | vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT)
SCRATCH_USAGE = vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT | vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT
COMPACTED_SIZE_QUERY = vk.VK_QUERY_TYPE_ACCELERATION_STRUCTURE_COMPACTED_SIZE_KHR
UPLOAD_MODES = ("auto", "dma", "mapped")
WAVES_PER_BATCH = 4
"""BLAS runs per build batch in a DMA load: the first run builds while the rest uploads."""
K = fmt.SectionKind


@dataclass(frozen=True)
class BuildOptions:
    """What `Device.load` takes as keyword options."""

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
    upload_threads: int = 0
    """Worker threads for the host copies; 0 picks min(8, CPU count)."""
    upload: str = "auto"
    """How vertex and index bytes reach the device: "dma" (worker threads check each chunk in
    a pinned host slot, a copy command moves it into device-local memory while the next chunk
    is read: `runtime.staging`), "mapped" (the host writes the device's buffers through a
    mapping, through a bounce buffer where that memory is write-combined), or "auto": "dma"
    where device-local memory is apart from host memory (a discrete GPU), else "mapped"."""

    def __post_init__(self) -> None:
        if self.upload not in UPLOAD_MODES:
            raise ValueError(f"upload={self.upload!r}: expected one of {', '.join(UPLOAD_MODES)}")


# --- Vulkan structs as numpy records ----------------------------------------------------------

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


# --- phase records ----------------------------------------------------------------------------

@dataclass
class Owned:
    """What a load has created so far; `release` frees it all (the pooled transient buffers
    stay with the device)."""

    buffers: dict[str, Buffer] = field(default_factory=dict)
    blas: list[Any] = field(default_factory=list)
    tlas: Any = None
    query_pool: Any = None
    submissions: list[Submission] = field(default_factory=list)
    """Submitted without waiting (`Device.submit_async`), not finished yet."""

    def release(self, device: Device) -> None:
        vk.lib.vkDeviceWaitIdle(device.device)
        device.finish(self.submissions)
        destroy = device.procs.vkDestroyAccelerationStructureKHR
        for h in [*self.blas, self.tlas]:
            if h is not None:
                destroy(device.device, h, vk.ffi.NULL)
        if self.query_pool is not None:
            vk.lib.vkDestroyQueryPool(device.device, self.query_pool, vk.ffi.NULL)
        for b in self.buffers.values():
            device.destroy_buffer(b)
        self.buffers.clear()
        self.blas.clear()
        self.tlas = self.query_pool = None


@dataclass
class BlasInputs:
    """Phase 1: the build structs of every BLAS, as numpy records the driver reads in place."""

    geometries: np.ndarray
    """GEOMETRY_STRUCT per geometry-table row (one zeroed record when there is none)."""
    ranges: np.ndarray
    """RANGE_STRUCT per geometry-table row: its triangle count, firstVertex 0."""
    primitive_counts: np.ndarray
    """u32 triangles per geometry-table row, contiguous (the size query's input)."""
    infos: np.ndarray
    """BUILD_INFO_STRUCT per BLAS; `dst` and `scratchData` are filled by `allocate_blas`."""
    range_pointers: np.ndarray
    """u64 address of each BLAS's first RANGE_STRUCT."""
    groups: np.ndarray
    """The group of each BLAS: the groups with geometry_count > 0, in group order."""
    first_geometry: np.ndarray
    vertex_address: np.ndarray
    """u64 per geometry: the vertex buffer's address of its mesh's first vertex."""
    index_address: np.ndarray
    triangles: int

    @property
    def count(self) -> int:
        return len(self.groups)

    def info_pointer(self) -> Any:
        return _ptr("VkAccelerationStructureBuildGeometryInfoKHR *", self.infos)


@dataclass
class TlasInputs:
    """The TLAS build structs (kept alive by `keep`) and the sizes the driver asked for."""

    geometry: Any
    info: Any
    instance_count: int
    size: int
    scratch: int
    keep: list[Any]


@dataclass
class BuildPlan:
    """Phase 2's sizes: BLAS storage offsets, scratch per BLAS, batches, the TLAS's needs."""

    storage_sizes: np.ndarray
    storage_offsets: np.ndarray
    """len(BLAS) + 1 offsets; the last is the storage's total size."""
    scratch_sizes: np.ndarray
    """Per BLAS, rounded up to the device's scratch offset alignment."""
    batches: list[tuple[int, int]]
    batch_scratch: int
    """Scratch bytes of the largest batch."""
    tlas: TlasInputs


@dataclass
class BlasStorage:
    """Phase 2's allocations: where the BLASes live and the scratch both builds use."""

    scratch_base: int
    pooled: bool
    """The build storage is the device's pooled "blas_build" buffer (compaction is on)."""


@dataclass
class Compaction:
    skipped: bool = False
    bytes: int = 0
    query_bytes: int | None = None
    copy_s: float = 0.0


# --- checks -----------------------------------------------------------------------------------

def _fail(tables: Tables, reason: str) -> SceneFormatError:
    return SceneFormatError(tables.path, reason, SceneCode.RANGE)


def check_limits(tables: Tables, limits: DeviceInfo) -> None:
    """What only the device knows (its geometry, triangle and instance limits), on the load's
    checked private tables. Per group, never per triangle or instance."""
    meshes, groups, geoms = tables.meshes, tables.groups, tables.geometries
    fg = groups["first_geometry"].astype(np.int64)
    gc = groups["geometry_count"].astype(np.int64)
    if np.any(gc > limits.max_geometry_count):
        raise _fail(tables, f"a group has more than the device's {limits.max_geometry_count} "
                    "geometries")
    if len(geoms):
        prim = meshes["index_count"][geoms["mesh_id"].astype(np.int64)].astype(np.int64) // 3
        csum = np.concatenate([[0], np.cumsum(prim)])
        per_group = csum[fg + gc] - csum[fg]
        if np.any(per_group > limits.max_primitive_count):
            raise _fail(tables, f"a group has more than the device's "
                        f"{limits.max_primitive_count} triangles")
    tlas = tables.tlas_instances
    if len(tlas) > limits.max_instance_count:
        raise _fail(tables, f"{len(tlas)} TLAS instances, the device takes "
                    f"{limits.max_instance_count}")


# --- the load ---------------------------------------------------------------------------------

def load(device: Device, scene: Scene, options: BuildOptions) -> GpuScene:
    """Check, upload and build `scene` on `device`; every phase's wall time and every buffer's
    size go into the returned scene's `stats`."""
    t_start = time.perf_counter()
    counters0 = dict(device.counters)
    owned = Owned()
    uploader = Uploader(options.upload_threads)
    source = Source(scene)
    ring = _ring(device, options)
    waited0 = ring.waited_s() if ring is not None else 0.0
    try:
        tables = read_tables(source, uploader,
                             tlas_table_memory(device, owned.buffers, dma=ring is not None))
        check_limits(tables, device.info)
        times = {"validate_s": time.perf_counter() - t_start}
        facts = _run_phases(device, tables, options, owned, uploader, source, times, ring)
    except BaseException:
        uploader.close()
        owned.release(device)
        raise
    finally:
        uploader.close()
        source.close()
    device.destroy_buffer(owned.buffers.pop("staging_instances", None))
    times["total_s"] = time.perf_counter() - t_start
    times["raw_build_s"] = times["blas_build_s"] + times["tlas_build_s"]
    facts.update(checksums=source.checksums, upload_source=source.kind,
                 upload_threads=uploader.threads, upload_bounced_steps=uploader.bounced,
                 upload_mode="dma" if ring is not None else "mapped",
                 upload_slot_wait_s=(ring.waited_s() - waited0) if ring is not None else 0.0,
                 pinned_bytes=ring.pinned_bytes if ring is not None else 0)
    stats = _stats(device, tables, options, facts, counters0, times)
    return GpuScene(device=device, tlas=owned.tlas, tlas_address=facts["tlas_address"],
                    blas=owned.blas, buffers=owned.buffers,
                    geometry_count=len(tables.geometries),
                    instance_count=len(tables.tlas_instances),
                    max_sbt_offset=facts["max_sbt_offset"], stats=stats)


def _ring(device: Device, options: BuildOptions) -> StagingRing | None:
    """The staging ring a "dma" upload copies through, or None for a mapped upload."""
    dma = options.upload == "dma" or (options.upload == "auto" and device.has_separate_memory)
    return device.staging_ring() if dma else None


def _run_phases(device: Device, tables: Tables, options: BuildOptions, owned: Owned,
                uploader: Uploader, source: Source, times: dict[str, float],
                ring: StagingRing | None) -> dict[str, Any]:
    """The phases in order, the checked upload overlapping phases 1 and 2's host setup."""
    buffers = owned.buffers
    instances = tables.tlas_instances
    t = time.perf_counter()
    staged, upload_bytes = start_inputs(device, tables, source, uploader, buffers, ring)
    # A DMA load's checked TLAS table goes to the device now, beside the BLAS builds; its BLAS
    # addresses are patched in there later (`runtime.tlas_patch`).
    table_copy = ring is not None and "staging_instances" in buffers
    if table_copy:
        owned.submissions.append(
            device.submit_async(lambda cmd: copy_for_patch(device, cmd, buffers)))
    times["upload_issue_s"] = time.perf_counter() - t

    t = time.perf_counter()
    inputs = group_geometries(tables, buffers["vertices"].address, buffers["indices"].address,
                              options)
    plan = plan_builds(device, inputs, len(instances), options)
    storage = allocate_blas(device, inputs, plan, options, owned)
    times["blas_setup_s"] = time.perf_counter() - t

    waves = len(plan.batches)
    if ring is not None and inputs.count:
        waves = _upload_and_build(device, inputs, plan, owned, uploader, source, ring, times)
    else:
        t = time.perf_counter()
        times["upload_copy_s"], times["upload_wait_s"], times["upload_staging_s"] = \
            finish_inputs(device, uploader, source, staged, buffers, ring)
        times["upload_s"] = times["upload_issue_s"] + time.perf_counter() - t
        t = time.perf_counter()
        times["blas_build_s"] = build_blas(device, inputs, plan, owned)
        times["blas_s"] = times["blas_setup_s"] + time.perf_counter() - t

    t = time.perf_counter()
    alloc0 = device.counters["alloc_s"]
    compaction = compact_blas(device, plan, storage, options, owned)
    times["compaction_copy_s"] = compaction.copy_s
    times["compaction_alloc_s"] = device.counters["alloc_s"] - alloc0
    times["compaction_s"] = time.perf_counter() - t
    blas_address = np.zeros(len(tables.groups), np.uint64)
    blas_address[inputs.groups] = _as_addresses(device, owned.blas)

    t = time.perf_counter()
    buffers["geometry_info"] = write_geometry_info(device, tables, inputs)
    times["geometry_info_s"] = time.perf_counter() - t

    t = time.perf_counter()
    prelude = None
    if table_copy:
        # submitted before the BLAS builds: what is left of it to wait for, not its length
        t_wait = time.perf_counter()
        device.finish(owned.submissions)
        times["instances_copy_s"] = time.perf_counter() - t_wait
        max_sbt, prelude = patch_on_device(device, instances, blas_address, buffers)
    else:
        max_sbt, times["instances_copy_s"] = write_tlas_instances(device, tables, instances,
                                                                  blas_address, buffers)
    times["instances_s"] = time.perf_counter() - t

    t = time.perf_counter()
    try:
        tlas_address, times["tlas_build_s"] = build_tlas(device, plan.tlas,
                                                         storage.scratch_base, owned, prelude)
    finally:
        device.destroy_buffer(buffers.pop("blas_addresses", None))
    times["tlas_s"] = time.perf_counter() - t
    return {"inputs": inputs, "plan": plan, "compaction": compaction,
            "upload_bytes": upload_bytes, "staged": bool(staged), "tlas_address": tlas_address,
            "max_sbt_offset": max_sbt, "instance_bytes": int(instances.nbytes),
            "build_waves": waves}


def _upload_and_build(device: Device, inputs: BlasInputs, plan: BuildPlan, owned: Owned,
                      uploader: Uploader, source: Source, ring: StagingRing,
                      times: dict[str, float]) -> int:
    """A DMA load's upload and BLAS build, overlapped: waves of BLASes are submitted as their
    bytes land (`build_blas_waves`), then the rest of the upload is waited for and its CRCs
    verified, then the builds. `blas_build_s` runs from the first wave's submission to the last
    one's end, so it includes the upload's tail."""
    buffers = owned.buffers
    v_lo, v_hi, i_lo, i_hi = wave_bytes(inputs, buffers["vertices"].address,
                                        buffers["indices"].address)

    def ready(s: int, e: int) -> None:
        uploader.ready("inputs", K.VERTICES, int(v_lo[s:e].min()), int(v_hi[s:e].max()))
        uploader.ready("inputs", K.INDICES, int(i_lo[s:e].min()), int(i_hi[s:e].max()))

    t = time.perf_counter()
    waves = plan_waves(inputs, plan.batches, WAVES_PER_BATCH)
    subs = build_blas_waves(device, inputs, owned, waves, ready)
    try:
        times["upload_copy_s"], times["upload_wait_s"], times["upload_staging_s"] = \
            finish_inputs(device, uploader, source, [], buffers, ring)
        times["upload_s"] = times["upload_issue_s"] + time.perf_counter() - t
    finally:
        times["blas_build_s"] = device.finish(subs)
    times["blas_s"] = times["blas_setup_s"] + time.perf_counter() - t
    return len(waves)


def group_geometries(tables: Tables, vertex_address: int, index_address: int,
                     options: BuildOptions) -> BlasInputs:
    """Phase 1 (group): the build structs of one BLAS per group with geometry_count > 0.

    Needs: the load's checked tables and the (final) addresses of its vertex and index buffers; no
    contents. Promises: BLAS b's geometries are rows first_geometry[b] .. + geometry_count of
    the geometry table, in table order; each geometry reads its mesh's vertices (stride 56,
    R32G32B32 positions, maxVertex = vertex count - 1) and u32 indices at addresses offset to
    the mesh's first vertex and index, with firstVertex 0 and the geometry's flags.
    """
    geoms, meshes, groups = tables.geometries, tables.meshes, tables.groups
    ngeom = len(geoms)
    gmesh = meshes[geoms["mesh_id"].astype(np.int64)]
    prim = (gmesh["index_count"] // 3).astype(np.uint32)
    vaddr = np.uint64(vertex_address) \
        + gmesh["first_vertex"].astype(np.uint64) * np.uint64(VERTEX_STRIDE)
    iaddr = np.uint64(index_address) \
        + gmesh["first_index"].astype(np.uint64) * np.uint64(fmt.INDEX_DTYPE.itemsize)
    geo = np.zeros(max(ngeom, 1), GEOMETRY_STRUCT)
    if ngeom:
        geo["sType"] = vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_KHR
        geo["geometryType"] = vk.VK_GEOMETRY_TYPE_TRIANGLES_KHR
        geo["tri_sType"] = vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_TRIANGLES_DATA_KHR
        geo["vertexFormat"] = vk.VK_FORMAT_R32G32B32_SFLOAT
        geo["vertexData"][:ngeom] = vaddr
        geo["vertexStride"] = VERTEX_STRIDE
        geo["maxVertex"][:ngeom] = np.maximum(gmesh["vertex_count"].astype(np.int64) - 1, 0)
        geo["indexType"] = vk.VK_INDEX_TYPE_UINT32
        geo["indexData"][:ngeom] = iaddr
        geo["flags"][:ngeom] = geoms["flags"]
    ranges = np.zeros(max(ngeom, 1), RANGE_STRUCT)
    ranges["primitiveCount"][:ngeom] = prim

    bg = np.flatnonzero(groups["geometry_count"] > 0)
    fg = groups["first_geometry"].astype(np.int64)[bg]
    flags = (vk.VK_BUILD_ACCELERATION_STRUCTURE_PREFER_FAST_BUILD_BIT_KHR if options.fast_build
             else vk.VK_BUILD_ACCELERATION_STRUCTURE_PREFER_FAST_TRACE_BIT_KHR)
    if options.compact:
        flags |= vk.VK_BUILD_ACCELERATION_STRUCTURE_ALLOW_COMPACTION_BIT_KHR
    infos = np.zeros(max(len(bg), 1), BUILD_INFO_STRUCT)
    infos["sType"] = vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_GEOMETRY_INFO_KHR
    infos["type"] = vk.VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR
    infos["flags"] = flags
    infos["mode"] = vk.VK_BUILD_ACCELERATION_STRUCTURE_MODE_BUILD_KHR
    infos["geometryCount"][:len(bg)] = groups["geometry_count"][bg]
    infos["pGeometries"][:len(bg)] = np.uint64(geo.ctypes.data) \
        + fg.astype(np.uint64) * np.uint64(GEOMETRY_STRUCT.itemsize)
    range_ptrs = np.ascontiguousarray(
        np.uint64(ranges.ctypes.data) + fg.astype(np.uint64) * np.uint64(RANGE_STRUCT.itemsize),
        dtype=np.uint64)
    return BlasInputs(geometries=geo, ranges=ranges,
                      primitive_counts=np.ascontiguousarray(ranges["primitiveCount"]),
                      infos=infos, range_pointers=range_ptrs, groups=bg, first_geometry=fg,
                      vertex_address=vaddr, index_address=iaddr,
                      triangles=int(prim.sum()) if ngeom else 0)


def plan_builds(device: Device, inputs: BlasInputs, instance_count: int,
                options: BuildOptions) -> BuildPlan:
    """Phase 2a: what the driver needs for every BLAS and for the TLAS, and the batches.

    Promises: storage offsets are multiples of 256; per-BLAS scratch sizes are rounded up to the
    device's scratch offset alignment; the batches are consecutive BLAS runs whose scratch fits
    `options.scratch_budget` (`plan_batches`). The TLAS sizes are known now too, so one scratch
    buffer serves both builds.
    """
    dev, procs = device.device, device.procs
    get_sizes = procs.vkGetAccelerationStructureBuildSizesKHR
    keep: list[Any] = []
    size_info = vk.new("VkAccelerationStructureBuildSizesInfoKHR", keep,
                       sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_SIZES_INFO_KHR)
    info_ptr = inputs.info_pointer()
    prim_ptr = _ptr("uint32_t *", inputs.primitive_counts)
    as_size = np.zeros(inputs.count, np.int64)
    scratch = np.zeros(inputs.count, np.int64)
    for b, first in enumerate(inputs.first_geometry.tolist()):  # no batched size query exists
        get_sizes(dev, vk.VK_ACCELERATION_STRUCTURE_BUILD_TYPE_DEVICE_KHR, info_ptr + b,
                  prim_ptr + first, size_info)
        as_size[b] = size_info.accelerationStructureSize
        scratch[b] = size_info.buildScratchSize
    as_off = np.concatenate([[0], np.cumsum(fmt.align_up(as_size, AS_STORAGE_ALIGNMENT))])
    scratch_aligned = fmt.align_up(np.maximum(scratch, 1), device.info.scratch_alignment)
    batches = plan_batches(scratch_aligned, options.scratch_budget)
    batch_scratch = max((int(scratch_aligned[s:e].sum()) for s, e in batches), default=0)
    return BuildPlan(storage_sizes=as_size, storage_offsets=as_off,
                     scratch_sizes=scratch_aligned, batches=batches,
                     batch_scratch=batch_scratch, tlas=_tlas_inputs(device, instance_count))


def _tlas_inputs(device: Device, instance_count: int) -> TlasInputs:
    keep: list[Any] = []
    geo = vk.new(_G, keep, sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_KHR,
                 geometryType=vk.VK_GEOMETRY_TYPE_INSTANCES_KHR)
    geo.geometry.instances.sType = \
        vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_INSTANCES_DATA_KHR
    geo.geometry.instances.arrayOfPointers = 0
    info = vk.new("VkAccelerationStructureBuildGeometryInfoKHR", keep,
                  sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_GEOMETRY_INFO_KHR,
                  type=vk.VK_ACCELERATION_STRUCTURE_TYPE_TOP_LEVEL_KHR,
                  flags=vk.VK_BUILD_ACCELERATION_STRUCTURE_PREFER_FAST_TRACE_BIT_KHR,
                  mode=vk.VK_BUILD_ACCELERATION_STRUCTURE_MODE_BUILD_KHR,
                  geometryCount=1, pGeometries=geo)
    count = vk.ffi.new("uint32_t *", instance_count)
    sizes = vk.new("VkAccelerationStructureBuildSizesInfoKHR", keep,
                   sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_SIZES_INFO_KHR)
    device.procs.vkGetAccelerationStructureBuildSizesKHR(
        device.device, vk.VK_ACCELERATION_STRUCTURE_BUILD_TYPE_DEVICE_KHR, info, count, sizes)
    return TlasInputs(geometry=geo, info=info, instance_count=instance_count,
                      size=int(sizes.accelerationStructureSize),
                      scratch=int(sizes.buildScratchSize), keep=keep)


def allocate_blas(device: Device, inputs: BlasInputs, plan: BuildPlan, options: BuildOptions,
                  owned: Owned) -> BlasStorage:
    """Phase 2b: the one scratch buffer, the BLAS storage and handles, the compaction query.

    Promises: `owned.blas` holds one handle per BLAS at its storage offset; every build info's
    `dst` and `scratchData` are set, batch by batch from the one aligned scratch base (each
    batch reuses the scratch from its start); with compaction on, the build storage is the
    device's pooled buffer (dead once the COMPACT copies ran) and `owned.query_pool` exists.
    """
    sa = device.info.scratch_alignment
    scratch_buf = device.transient_buffer(
        "scratch", max(plan.batch_scratch, plan.tlas.scratch) + sa, SCRATCH_USAGE)
    scratch_base = fmt.align_up(scratch_buf.address, sa)
    nblas = inputs.count
    pooled = bool(options.compact and nblas)
    if not nblas:
        return BlasStorage(scratch_base=scratch_base, pooled=pooled)
    total = int(plan.storage_offsets[-1])
    if pooled:
        storage = device.transient_buffer("blas_build", total, STORAGE_USAGE)
    else:
        storage = owned.buffers["blas"] = device.create_buffer(total, STORAGE_USAGE)
    owned.blas[:] = _create_as(device, storage, plan.storage_offsets[:-1], plan.storage_sizes,
                               vk.VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR)
    inputs.infos["dst"][:nblas] = [_handle_int(h) for h in owned.blas]
    for s, e in plan.batches:
        offs = np.concatenate([[0], np.cumsum(plan.scratch_sizes[s:e])[:-1]])
        inputs.infos["scratchData"][s:e] = np.uint64(scratch_base) + offs.astype(np.uint64)
    if options.compact:
        keep: list[Any] = []
        qp_info = vk.new("VkQueryPoolCreateInfo", keep,
                         sType=vk.VK_STRUCTURE_TYPE_QUERY_POOL_CREATE_INFO,
                         queryType=COMPACTED_SIZE_QUERY, queryCount=nblas)
        qp = vk.ffi.new("VkQueryPool *")
        vk.check(vk.lib.vkCreateQueryPool(device.device, qp_info, vk.ffi.NULL, qp),
                 "vkCreateQueryPool")
        owned.query_pool = qp[0]
    return BlasStorage(scratch_base=scratch_base, pooled=pooled)


def build_blas(device: Device, inputs: BlasInputs, plan: BuildPlan, owned: Owned) -> float:
    """Phase 2c: every BLAS in one submission, one vkCmdBuildAccelerationStructuresKHR per batch,
    then the compacted-size query if there is a query pool. Needs: the vertex and index bytes on
    the device. Returns the submission's seconds (0 without BLAS)."""
    if not inputs.count:
        return 0.0
    waves = [(s, e, k) for k, (s, e) in enumerate(plan.batches)]

    def record(cmd: Any) -> None:
        for w in range(len(waves)):
            _record_wave(device, inputs, owned, waves, w, cmd)

    return device.submit(record)


def build_blas_waves(device: Device, inputs: BlasInputs, owned: Owned,
                     waves: list[tuple[int, int, int]], ready: Callable[[int, int], None]
                     ) -> list[Submission]:
    """Phase 2c, overlapped with the upload: each wave (a run of BLASes of one batch,
    `plan_waves`) is submitted as soon as `ready(start, end)` says the bytes it reads have been
    checked and their copies submitted, while later bytes are still being read. Returns the
    submissions, for `Device.finish`.

    Why it is sound: a wave's command buffer is submitted after the copies it reads, on the same
    queue, and each copy ends with a barrier to acceleration-structure builds; waves of one
    batch use disjoint scratch, and the first wave of a batch starts with a barrier after every
    build before it (the scratch is reused)."""
    subs: list[Submission] = []
    try:
        for w, (s, e, _) in enumerate(waves):
            ready(s, e)
            subs.append(device.submit_async(
                lambda cmd, w=w: _record_wave(device, inputs, owned, waves, w, cmd)))
    except BaseException:
        device.finish(subs)
        raise
    return subs


def _record_wave(device: Device, inputs: BlasInputs, owned: Owned,
                 waves: list[tuple[int, int, int]], w: int, cmd: Any) -> None:
    """Record wave `w` of `waves` ((start, end, batch) runs in build order): a barrier where a
    batch begins (the pooled scratch was last written by an earlier build), the query pool's
    reset before the first, the build, and after the last the compacted-size query."""
    s, e, batch = waves[w]
    procs = device.procs
    query_pool = owned.query_pool
    nblas = inputs.count
    if w == 0 or waves[w - 1][2] != batch:
        _as_barrier(device, cmd)
    if w == 0 and query_pool is not None:
        vk.lib.vkCmdResetQueryPool(cmd, query_pool, 0, nblas)
    pp = vk.ffi.cast("VkAccelerationStructureBuildRangeInfoKHR **",
                     inputs.range_pointers.ctypes.data)
    procs.vkCmdBuildAccelerationStructuresKHR(cmd, e - s, inputs.info_pointer() + s, pp + s)
    if w == len(waves) - 1 and query_pool is not None:
        _as_barrier(device, cmd)
        handles = vk.ffi.new("VkAccelerationStructureKHR[]", owned.blas)
        procs.vkCmdWriteAccelerationStructuresPropertiesKHR(
            cmd, nblas, handles, COMPACTED_SIZE_QUERY, query_pool, 0)


def plan_waves(inputs: BlasInputs, batches: list[tuple[int, int]], per_batch: int
               ) -> list[tuple[int, int, int]]:
    """(start, end, batch) runs of BLASes in build order: each batch cut into at most
    `per_batch` runs of about equal triangle counts, so that a build starts on the first run
    while the others' bytes upload."""
    tri = _blas_triangles(inputs)
    waves: list[tuple[int, int, int]] = []
    for k, (s, e) in enumerate(batches):
        csum = np.cumsum(tri[s:e])
        goal = csum[-1] * np.arange(1, per_batch) / per_batch
        cuts = s + 1 + np.searchsorted(csum, goal, side="left")
        bounds = np.unique(np.concatenate([[s], np.clip(cuts, s + 1, e), [e]]))
        waves += [(int(a), int(b), k) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    return waves


def wave_bytes(inputs: BlasInputs, vertex_address: int, index_address: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per BLAS, the [lo, hi) byte ranges of the vertex and of the index buffer its geometries
    read (vertex lo, vertex hi, index lo, index hi): what a wave waits for."""
    gc = inputs.infos["geometryCount"][:inputs.count].astype(np.int64)
    first = np.cumsum(gc) - gc
    rows = np.arange(int(gc.sum())) - np.repeat(first, gc) + np.repeat(inputs.first_geometry, gc)
    geo = inputs.geometries[rows]
    v_lo = (inputs.vertex_address[rows] - np.uint64(vertex_address)).astype(np.int64)
    v_hi = v_lo + (geo["maxVertex"].astype(np.int64) + 1) * VERTEX_STRIDE
    i_lo = (inputs.index_address[rows] - np.uint64(index_address)).astype(np.int64)
    i_hi = i_lo + inputs.ranges["primitiveCount"][rows].astype(np.int64) * 3 \
        * fmt.INDEX_DTYPE.itemsize
    return (np.minimum.reduceat(v_lo, first), np.maximum.reduceat(v_hi, first),
            np.minimum.reduceat(i_lo, first), np.maximum.reduceat(i_hi, first))


def _blas_triangles(inputs: BlasInputs) -> np.ndarray:
    gc = inputs.infos["geometryCount"][:inputs.count].astype(np.int64)
    csum = np.concatenate([[0], np.cumsum(inputs.primitive_counts.astype(np.int64))])
    return csum[inputs.first_geometry + gc] - csum[inputs.first_geometry]


def compact_blas(device: Device, plan: BuildPlan, storage: BlasStorage, options: BuildOptions,
                 owned: Owned) -> Compaction:
    """Phase 2d: read the compacted sizes and, where they free at least `1 - compact_below` of
    the storage, COMPACT-copy every BLAS into a right-sized buffer and destroy the originals.

    Promises: afterwards `owned.blas` are the BLASes to keep, `owned.buffers["blas"]` their
    storage (the pooled build storage leaves the pool when the copies are skipped) and the
    query pool is gone. A copy that frees (almost) nothing is pure cost: lavapipe reports
    compacted == original for every BLAS; the stats then say it was skipped.
    """
    result = Compaction(bytes=int(plan.storage_offsets[-1]))
    if owned.query_pool is None:
        return result
    nblas = len(owned.blas)
    sizes = np.zeros(nblas, np.uint64)
    try:
        vk.check(vk.lib.vkGetQueryPoolResults(
            device.device, owned.query_pool, 0, nblas, sizes.nbytes, _ptr("void *", sizes), 8,
            vk.VK_QUERY_RESULT_64_BIT | vk.VK_QUERY_RESULT_WAIT_BIT), "vkGetQueryPoolResults")
    finally:
        vk.lib.vkDestroyQueryPool(device.device, owned.query_pool, vk.ffi.NULL)
        owned.query_pool = None
    csize = sizes.astype(np.int64)
    if np.any(csize <= 0) or np.any(csize > plan.storage_sizes):
        raise RuntimeError("driver reported an impossible compacted size")
    c_off = np.concatenate([[0], np.cumsum(fmt.align_up(csize, AS_STORAGE_ALIGNMENT))])
    result.query_bytes = int(c_off[-1])
    result.skipped = bool(c_off[-1] >= options.compact_below * plan.storage_offsets[-1])
    if result.skipped:
        if storage.pooled:
            owned.buffers["blas"] = device.take_transient("blas_build")  # the BLASes live there
        return result
    owned.buffers["blas"] = device.create_buffer(int(c_off[-1]), STORAGE_USAGE)
    originals = list(owned.blas)
    compacted = _create_as(device, owned.buffers["blas"], c_off[:-1], csize,
                           vk.VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR)
    owned.blas[:] = originals + compacted  # a failed copy frees both
    keep: list[Any] = []
    copy_info = vk.new("VkCopyAccelerationStructureInfoKHR", keep,
                       sType=vk.VK_STRUCTURE_TYPE_COPY_ACCELERATION_STRUCTURE_INFO_KHR,
                       mode=vk.VK_COPY_ACCELERATION_STRUCTURE_MODE_COMPACT_KHR)
    copy = device.procs.vkCmdCopyAccelerationStructureKHR

    def record(cmd: Any) -> None:
        for src_h, dst_h in zip(originals, compacted, strict=True):
            copy_info.src = src_h
            copy_info.dst = dst_h
            copy(cmd, copy_info)

    result.copy_s = device.submit(record)
    owned.blas[:] = compacted
    destroy = device.procs.vkDestroyAccelerationStructureKHR
    for h in originals:
        destroy(device.device, h, vk.ffi.NULL)
    result.bytes = int(c_off[-1])
    return result


def write_geometry_info(device: Device, tables: Tables, inputs: BlasInputs) -> Buffer:
    """Phase 3: the `fmt.GEOMETRY_INFO_DTYPE` record of every geometry-table row, in table order
    (row = TLAS custom index + gl_GeometryIndexEXT), with the same vertex and index addresses
    the BLAS build read, in a storage buffer the closest-hit shader reads by address."""
    ginfo = np.zeros(len(tables.geometries), fmt.GEOMETRY_INFO_DTYPE)
    ginfo["vertex_address"] = inputs.vertex_address
    ginfo["index_address"] = inputs.index_address
    ginfo["material"] = tables.geometries["material_id"]
    return upload_table(device, ginfo, vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT
                        | vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT)


def write_tlas_instances(device: Device, tables: Tables, instances: np.ndarray,
                         blas_address: np.ndarray, buffers: dict[str, Buffer]
                         ) -> tuple[int, float]:
    """Phase 4: the TLAS instance table on the device, each group id replaced by its BLAS's
    address (the field `fmt.TLAS_INSTANCE_DTYPE` keeps where Vulkan reads it).

    Needs: `instances`, the load's checked copy of the table, read where `tlas_table_memory`
    put it (the ``instances`` buffer itself, or its pinned staging buffer), and the device
    address of each group's BLAS. The table is patched there in one vectorized pass, as the
    file stores it otherwise (its records are `VkAccelerationStructureInstanceKHR`), then
    copied to the device where it was staged. Returns the largest SBT record offset an
    instance selects (the trace pipeline sizes its hit region from it) and the copy's seconds.
    """
    n = len(instances)
    words = instances.view(np.uint64).reshape(n, fmt.TLAS_INSTANCE_DTYPE.itemsize // 8)
    col = fmt.TLAS_INSTANCE_DTYPE.fields["group_id"][1] // 8
    gid = instances["group_id"].astype(np.intp)
    if n and gid.max() >= len(blas_address):  # checked in `read_tables`; kept as a guard
        raise _fail(tables, "a TLAS instance names a group that does not exist")
    max_sbt = _max_sbt_offset(instances)
    words[:, col] = blas_address[gid]
    return max_sbt, finish_tlas_table(device, buffers)


def _max_sbt_offset(instances: np.ndarray) -> int:
    """The largest SBT record offset a TLAS instance selects (the trace pipeline sizes its hit
    region from it). The SBT offset field alone: `fmt.unpack_tlas_words` splits all four
    fields, which cost 1.6 ms per 100k instances against 0.1 ms for this masked maximum."""
    if not len(instances):
        return 0
    return int((instances["sbt_offset_flags"] & np.uint32(fmt.MAX_SBT_OFFSET)).max())


def copy_for_patch(device: Device, cmd: Any, buffers: dict[str, Buffer]) -> None:
    """Record the copy of the checked TLAS table from its pinned staging buffer into the
    ``instances`` buffer, then a barrier to the patch shader that rewrites it."""
    src, dst = buffers["staging_instances"], buffers["instances"]
    region = vk.ffi.new("VkBufferCopy *", {"srcOffset": 0, "dstOffset": 0, "size": dst.size})
    vk.lib.vkCmdCopyBuffer(cmd, src.handle, dst.handle, 1, region)
    device.barrier(cmd, vk.VK_PIPELINE_STAGE_TRANSFER_BIT, vk.VK_ACCESS_TRANSFER_WRITE_BIT,
                   vk.VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT,
                   vk.VK_ACCESS_SHADER_READ_BIT | vk.VK_ACCESS_SHADER_WRITE_BIT)


def patch_on_device(device: Device, instances: np.ndarray, blas_address: np.ndarray,
                    buffers: dict[str, Buffer]) -> tuple[int, Callable[[Any], None]]:
    """Phase 4 of a DMA load: the group → BLAS address table in a ``blas_addresses`` buffer
    (freed after the TLAS build), and the recording of the patch dispatch that
    `build_tlas` runs first. The table on the device is the checked one (`copy_for_patch`).
    Returns the largest SBT record offset (read from the checked host copy) and the prelude."""
    n = len(instances)
    max_sbt = _max_sbt_offset(instances)
    table = np.ascontiguousarray(blas_address if len(blas_address) else np.zeros(1, np.uint64))
    addresses = buffers["blas_addresses"] = upload_table(
        device, table, vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT
        | vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT)
    patch = device.tlas_patch()
    target = buffers["instances"].address
    return max_sbt, lambda cmd: patch.record(cmd, target, addresses.address, n)


def build_tlas(device: Device, tlas: TlasInputs, scratch_base: int, owned: Owned,
               prelude: Callable[[Any], None] | None = None) -> tuple[int, float]:
    """Phase 5: the TLAS over `owned.buffers["instances"]`, in its own buffer, built with the
    scratch the BLASes used (after a barrier). Needs: every BLAS built (and compacted) and the
    instance buffer written, or written by `prelude`, recorded first in the same submission
    (the TLAS patch). Promises: traces recorded later see the finished TLAS. Returns its device
    address and the build submission's seconds."""
    procs = device.procs
    tlas.geometry.geometry.instances.data.deviceAddress = owned.buffers["instances"].address
    owned.buffers["tlas"] = device.create_buffer(tlas.size, STORAGE_USAGE)
    owned.tlas = _create_as(device, owned.buffers["tlas"], [0], [tlas.size],
                            vk.VK_ACCELERATION_STRUCTURE_TYPE_TOP_LEVEL_KHR)[0]
    tlas.info.dstAccelerationStructure = owned.tlas
    tlas.info.scratchData.deviceAddress = scratch_base
    keep: list[Any] = []
    trange = vk.new("VkAccelerationStructureBuildRangeInfoKHR", keep,
                    primitiveCount=tlas.instance_count)
    tranges = vk.ffi.new("VkAccelerationStructureBuildRangeInfoKHR *[]", [trange])

    def record(cmd: Any) -> None:
        if prelude is not None:
            prelude(cmd)
        # BLAS builds/copies (earlier submissions) -> TLAS build reads them; the BLAS
        # builds' scratch -> the TLAS build's scratch.
        _as_barrier(device, cmd)
        procs.vkCmdBuildAccelerationStructuresKHR(cmd, 1, tlas.info, tranges)
        # TLAS build -> every later trace reads it.
        device.barrier(cmd, vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR,
                       vk.VK_ACCESS_ACCELERATION_STRUCTURE_WRITE_BIT_KHR,
                       vk.VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR,
                       vk.VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR)

    build_s = device.submit(record)
    return int(_as_addresses(device, [owned.tlas])[0]), build_s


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


# --- helpers ----------------------------------------------------------------------------------

def _stats(device: Device, tables: Tables, options: BuildOptions, facts: dict[str, Any],
           counters0: dict[str, float], times: dict[str, float]) -> dict[str, Any]:
    inputs: BlasInputs = facts["inputs"]
    plan: BuildPlan = facts["plan"]
    compaction: Compaction = facts["compaction"]
    c1 = device.counters
    copy_s = times["upload_copy_s"]
    return {
        "device": device.info.name,
        "triangles": inputs.triangles,
        "geometries": len(tables.geometries),
        "blas_count": inputs.count,
        "instances": len(tables.tlas_instances),
        "batches": len(plan.batches),
        "build_waves": facts["build_waves"],
        "build_flags": "fast_build" if options.fast_build else "fast_trace",
        "compacted": bool(options.compact and inputs.count and not compaction.skipped),
        "compaction_skipped": compaction.skipped,
        "checksums": facts["checksums"],
        "upload_source": facts["upload_source"],
        "upload_threads": facts["upload_threads"],
        "upload_bounced_steps": facts["upload_bounced_steps"],
        "upload_gib_per_s": facts["upload_bytes"] / copy_s / 2**30 if copy_s > 0 else None,
        "staged_upload": facts["staged"],
        "upload_mode": facts["upload_mode"],
        "upload_slot_wait_s": facts["upload_slot_wait_s"],
        "pinned_bytes": facts["pinned_bytes"],
        "alloc_s": c1["alloc_s"] - counters0["alloc_s"],
        "allocs": int(c1["allocs"] - counters0["allocs"]),
        "free_s": c1["free_s"] - counters0["free_s"],
        "vertex_bytes": tables.vertex_count * fmt.VERTEX_DTYPE.itemsize,
        "index_bytes": tables.index_count * fmt.INDEX_DTYPE.itemsize,
        "geometry_info_bytes": len(tables.geometries) * fmt.GEOMETRY_INFO_DTYPE.itemsize,
        "instance_bytes": facts["instance_bytes"],
        "blas_bytes_uncompacted": int(plan.storage_offsets[-1]),
        "blas_bytes": compaction.bytes,
        "blas_bytes_compacted_query": compaction.query_bytes,
        "blas_scratch_bytes": plan.batch_scratch,
        "tlas_bytes": plan.tlas.size,
        "tlas_scratch_bytes": plan.tlas.scratch,
        "scratch_peak_bytes": max(plan.batch_scratch, plan.tlas.scratch),
        "compaction_saved_bytes": int(plan.storage_offsets[-1]) - compaction.bytes,
        "times": times,
    }


def _handle_int(h: Any) -> int:
    return int(vk.ffi.cast("uintptr_t", h))


def _ptr(ctype: str, arr: np.ndarray, byte_offset: int = 0) -> Any:
    return vk.ffi.cast(ctype, arr.ctypes.data + byte_offset)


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


def _as_barrier(device: Device, cmd: Any) -> None:
    access = (vk.VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR
              | vk.VK_ACCESS_ACCELERATION_STRUCTURE_WRITE_BIT_KHR)
    device.barrier(cmd, vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR, access,
                   vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR, access)
