"""The five load phases: upload, BLAS batch build (+ compaction), geometry info, TLAS instances,
TLAS build.

Why this shape: a driver builds many BLASes in one vkCmdBuildAccelerationStructuresKHR call far
faster than one call each (it can overlap them), and one scratch buffer reused by every batch
keeps peak memory at the budget instead of the sum of all scratch. The per-geometry and per-BLAS
Vulkan structs are filled as numpy records laid out with the cffi offsets of the real structs,
so nothing loops over geometries in Python; the only Python loops run once per BLAS (size query,
create, compact copy), never per triangle or instance.

Invariants:

* `validate` runs before any Vulkan object is created: every index, range and cross-reference a
  GPU would follow is in bounds (a bad index or address crashes the process, not an exception).
* Each group with geometry_count > 0 gets one BLAS whose geometries are the group's rows of the
  geometry table, in table order, so gl_GeometryIndexEXT + the TLAS custom index (the group's
  first geometry) is the geometry-table row, which is also the geometry info record.
* A geometry's firstVertex is 0 and its vertex address is offset to the mesh's first vertex
  (lavapipe applies firstVertex twice; the cooked indices are local to the mesh anyway).
* Scratch base and every per-BLAS scratch offset are multiples of
  minAccelerationStructureScratchOffsetAlignment; AS storage offsets are multiples of 256.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from . import format as fmt
from . import vk
from .scene import Scene, SceneFormatError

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


def validate(scene: Scene, limits: Any) -> None:
    """Every range a build or a shader follows, checked with numpy before any GPU work."""

    def fail(reason: str) -> SceneFormatError:
        return SceneFormatError(getattr(scene, "path", "<scene>"), reason)

    nv, ni = len(scene.vertices), len(scene.indices)
    meshes, groups, geoms = scene.meshes, scene.groups, scene.geometries
    fv = meshes["first_vertex"].astype(np.int64)
    vc = meshes["vertex_count"].astype(np.int64)
    fi = meshes["first_index"].astype(np.int64)
    ic = meshes["index_count"].astype(np.int64)
    if np.any(fv + vc > nv) or np.any(fi + ic > ni) or np.any(ic % 3):
        raise fail("a mesh's vertex or index range lies outside the vertex or index array")
    has = ic > 0
    if ni and np.any(has):
        if np.any(vc[has] == 0):
            raise fail("a mesh has indices but no vertices")
        # reduceat over interleaved [start_k, end_k] boundaries: even entries are exactly each
        # mesh's index range, whatever the meshes' order (a sentinel keeps every end in range).
        padded = np.append(scene.indices, np.uint32(0))
        bounds = np.stack([fi[has], fi[has] + ic[has]], axis=1).reshape(-1)
        mx = np.maximum.reduceat(padded, bounds)[0::2]
        if np.any(mx.astype(np.int64) >= vc[has]):
            raise fail("an index is outside its mesh's vertex range")
    ng = len(geoms)
    if ng:
        mid = geoms["mesh_id"].astype(np.int64)
        if np.any(mid >= len(meshes)):
            raise fail("a geometry names a mesh that does not exist")
        if np.any(ic[mid] == 0):
            raise fail("a geometry names a mesh without triangles")
        if np.any(geoms["material_id"] >= max(len(scene.materials), 1)):
            raise fail("a geometry names a material that does not exist")
        if np.any(geoms["flags"] & ~np.uint32(int(sum(fmt.GeometryFlags)))):
            raise fail("unknown geometry flags")
    fg = groups["first_geometry"].astype(np.int64)
    gc = groups["geometry_count"].astype(np.int64)
    if np.any(fg + gc > ng):
        raise fail("a group's geometry range lies outside the geometry table")
    if np.any(gc > limits.max_geometry_count):
        raise fail(f"a group has more than the device's {limits.max_geometry_count} geometries")
    if ng:
        prim = ic[geoms["mesh_id"].astype(np.int64)] // 3
        csum = np.concatenate([[0], np.cumsum(prim)])
        per_group = csum[fg + gc] - csum[fg]
        if np.any(per_group > limits.max_primitive_count):
            raise fail(f"a group has more than the device's {limits.max_primitive_count} "
                       "triangles")
    tlas = scene.tlas_instances
    if len(tlas) > limits.max_instance_count:
        raise fail(f"{len(tlas)} TLAS instances, the device takes {limits.max_instance_count}")
    if len(tlas):
        gid = tlas["group_id"]
        if np.any(gid >= len(groups)):
            raise fail("a TLAS instance names a group that does not exist")
        gid = gid.astype(np.int64)
        if np.any(gc[gid] == 0):
            raise fail("a TLAS instance names a group without geometry")
        custom = (tlas["custom_index_mask"] & np.uint32(fmt.MAX_CUSTOM_INDEX)).astype(np.int64)
        if np.any(custom != fg[gid]):
            raise fail("a TLAS instance's custom index is not its group's first geometry")
        if not np.all(np.isfinite(tlas["transform"])):
            raise fail("a TLAS instance transform is not finite")


def _upload(device: Device, data: np.ndarray, usage: int) -> tuple[Buffer, bool]:
    """One buffer holding `data`'s bytes: written straight into mapped memory when that memory is
    device-local (or when the device has no other), else through a staging copy."""
    nbytes = int(data.nbytes)
    src = np.ascontiguousarray(data).reshape(-1).view(np.uint8) if nbytes else b""
    buf = device.create_buffer(nbytes, usage | vk.VK_BUFFER_USAGE_TRANSFER_DST_BIT, host="write")
    if buf.device_local or not device.has_device_local_memory:
        buf.write(0, src, nbytes)
        return buf, False
    device.destroy_buffer(buf)
    buf = device.create_buffer(nbytes, usage | vk.VK_BUFFER_USAGE_TRANSFER_DST_BIT, host="none")
    stage = device.create_buffer(nbytes, vk.VK_BUFFER_USAGE_TRANSFER_SRC_BIT, host="staging",
                                 device_address=False)
    try:
        stage.write(0, src, nbytes)
        region = vk.ffi.new("VkBufferCopy *", {"srcOffset": 0, "dstOffset": 0, "size": buf.size})

        def record(cmd: Any) -> None:
            vk.lib.vkCmdCopyBuffer(cmd, stage.handle, buf.handle, 1, region)
            device.barrier(cmd, vk.VK_PIPELINE_STAGE_TRANSFER_BIT,
                           vk.VK_ACCESS_TRANSFER_WRITE_BIT,
                           vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR
                           | vk.VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR,
                           vk.VK_ACCESS_SHADER_READ_BIT
                           | vk.VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR)

        device.submit(record)
    finally:
        device.destroy_buffer(stage)
    return buf, True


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


def _create_as(device: Device, storage: Buffer, offset: int, size: int, kind: int) -> Any:
    keep: list[Any] = []
    info = vk.new("VkAccelerationStructureCreateInfoKHR", keep,
                  sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_CREATE_INFO_KHR,
                  buffer=storage.handle, offset=offset, size=size, type=kind)
    out = vk.ffi.new("VkAccelerationStructureKHR *")
    vk.check(device.procs.vkCreateAccelerationStructureKHR(device.device, info, vk.ffi.NULL, out),
             "vkCreateAccelerationStructureKHR")
    return out[0]


def load(device: Device, scene: Scene, options: BuildOptions) -> GpuScene:
    """The five phases; every phase's wall time and every buffer's size go into `stats`."""
    from .device import GpuScene

    t_start = time.perf_counter()
    times: dict[str, float] = {}
    info = device.info
    validate(scene, info)
    times["validate_s"] = time.perf_counter() - t_start
    buffers: dict[str, Buffer] = {}
    blas_handles: list[Any] = []
    tlas_handle = None
    procs, dev = device.procs, device.device
    destroy_as = procs.vkDestroyAccelerationStructureKHR
    try:
        # 1. upload ----------------------------------------------------------------------
        t = time.perf_counter()
        input_usage = (vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT
                       | vk.VK_BUFFER_USAGE_ACCELERATION_STRUCTURE_BUILD_INPUT_READ_ONLY_BIT_KHR
                       | vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT)
        buffers["vertices"], staged_v = _upload(
            device, scene.vertices, input_usage | vk.VK_BUFFER_USAGE_VERTEX_BUFFER_BIT)
        buffers["indices"], staged_i = _upload(
            device, scene.indices, input_usage | vk.VK_BUFFER_USAGE_INDEX_BUFFER_BIT)
        times["upload_s"] = time.perf_counter() - t

        # 2. BLAS ------------------------------------------------------------------------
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
        for b in range(nblas):  # one driver query per BLAS (there is no batched form)
            get_sizes(dev, vk.VK_ACCELERATION_STRUCTURE_BUILD_TYPE_DEVICE_KHR, info_ptr + b,
                      prim_ptr + int(fg[b]), size_info)
            as_size[b] = size_info.accelerationStructureSize
            scratch[b] = size_info.buildScratchSize
        as_off = np.concatenate([[0], np.cumsum(align_up(as_size, AS_STORAGE_ALIGNMENT))])
        sa = info.scratch_alignment
        scratch_aligned = align_up(np.maximum(scratch, 1), sa)
        batches = plan_batches(scratch_aligned, options.scratch_budget)
        batch_scratch = max((int(scratch_aligned[s:e].sum()) for s, e in batches), default=0)
        storage_usage = (vk.VK_BUFFER_USAGE_ACCELERATION_STRUCTURE_STORAGE_BIT_KHR
                         | vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT)
        scratch_usage = (vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT
                         | vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT)
        query_pool = None
        blas_build_s = 0.0
        if nblas:
            buffers["blas"] = device.create_buffer(int(as_off[-1]), storage_usage)
            buffers["scratch"] = device.create_buffer(batch_scratch + sa, scratch_usage)
            base = align_up(buffers["scratch"].address, sa)
            for b in range(nblas):
                blas_handles.append(_create_as(device, buffers["blas"], int(as_off[b]),
                                               int(as_size[b]),
                                               vk.VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR))
            infos["dst"][:nblas] = [_handle_int(h) for h in blas_handles]
            for s, e in batches:
                offs = np.concatenate([[0], np.cumsum(scratch_aligned[s:e])[:-1]])
                infos["scratchData"][s:e] = np.uint64(base) + offs.astype(np.uint64)
            if options.compact:
                qp_info = vk.new("VkQueryPoolCreateInfo", keep,
                                 sType=vk.VK_STRUCTURE_TYPE_QUERY_POOL_CREATE_INFO,
                                 queryType=vk.VK_QUERY_TYPE_ACCELERATION_STRUCTURE_COMPACTED_SIZE_KHR,
                                 queryCount=nblas)
                qp = vk.ffi.new("VkQueryPool *")
                vk.check(vk.lib.vkCreateQueryPool(dev, qp_info, vk.ffi.NULL, qp),
                         "vkCreateQueryPool")
                query_pool = qp[0]
            handles_arr = vk.ffi.new("VkAccelerationStructureKHR[]", blas_handles)
            build = procs.vkCmdBuildAccelerationStructuresKHR
            pp = vk.ffi.cast("VkAccelerationStructureBuildRangeInfoKHR **",
                             range_ptrs.ctypes.data)

            def record_blas(cmd: Any) -> None:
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

            setup_s = time.perf_counter() - t
            blas_build_s = device.submit(record_blas)
            device.destroy_buffer(buffers.pop("scratch"))
        else:
            setup_s = time.perf_counter() - t
        times["blas_setup_s"] = setup_s
        times["blas_build_s"] = blas_build_s
        times["blas_s"] = time.perf_counter() - t
        blas_bytes = int(as_off[-1])
        compacted_bytes = blas_bytes

        # 2b. compaction -----------------------------------------------------------------
        t = time.perf_counter()
        times["compaction_copy_s"] = 0.0
        compaction_skipped = False
        if query_pool is not None:
            sizes = np.zeros(nblas, np.uint64)
            vk.check(vk.lib.vkGetQueryPoolResults(
                dev, query_pool, 0, nblas, sizes.nbytes, _ptr("void *", sizes), 8,
                vk.VK_QUERY_RESULT_64_BIT | vk.VK_QUERY_RESULT_WAIT_BIT),
                "vkGetQueryPoolResults")
            vk.lib.vkDestroyQueryPool(dev, query_pool, vk.ffi.NULL)
            csize = sizes.astype(np.int64)
            if np.any(csize <= 0) or np.any(csize > as_size):
                raise RuntimeError("driver reported an impossible compacted size")
            c_off = np.concatenate([[0], np.cumsum(align_up(csize, AS_STORAGE_ALIGNMENT))])
            # A copy that frees (almost) nothing is pure cost: lavapipe reports compacted ==
            # original for every BLAS. The query still ran; the stats say it was skipped.
            compaction_skipped = bool(c_off[-1] >= options.compact_below * as_off[-1])
        if query_pool is not None and not compaction_skipped:
            compact_buf = device.create_buffer(int(c_off[-1]), storage_usage)
            compacted = [_create_as(device, compact_buf, int(c_off[b]), int(csize[b]),
                                    vk.VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR)
                         for b in range(nblas)]
            copy_info = vk.new("VkCopyAccelerationStructureInfoKHR", keep,
                               sType=vk.VK_STRUCTURE_TYPE_COPY_ACCELERATION_STRUCTURE_INFO_KHR,
                               mode=vk.VK_COPY_ACCELERATION_STRUCTURE_MODE_COMPACT_KHR)
            copy = procs.vkCmdCopyAccelerationStructureKHR

            def record_compact(cmd: Any) -> None:
                for src, dst in zip(blas_handles, compacted, strict=True):
                    copy_info.src = src
                    copy_info.dst = dst
                    copy(cmd, copy_info)

            times["compaction_copy_s"] = device.submit(record_compact)
            for h in blas_handles:
                destroy_as(dev, h, vk.ffi.NULL)
            blas_handles[:] = compacted
            device.destroy_buffer(buffers.pop("blas"))
            buffers["blas"] = compact_buf
            compacted_bytes = int(c_off[-1])
        times["compaction_s"] = time.perf_counter() - t

        blas_addr = np.zeros(len(groups), np.uint64)
        if nblas:
            blas_addr[bg] = [vk.acceleration_structure_address(procs, dev, h)
                             for h in blas_handles]

        # 3. geometry info ---------------------------------------------------------------
        t = time.perf_counter()
        ginfo = np.zeros(ngeom, GEOMETRY_INFO_DTYPE)
        ginfo["vertex_address"] = vaddr
        ginfo["index_address"] = iaddr
        ginfo["material"] = geoms["material_id"]
        buffers["geometry_info"], _ = _upload(device, ginfo,
                                              vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT
                                              | vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT)
        times["geometry_info_s"] = time.perf_counter() - t

        # 4. TLAS instances --------------------------------------------------------------
        t = time.perf_counter()
        src = scene.tlas_instances
        ninst = len(src)
        inst = np.array(src, dtype=fmt.TLAS_INSTANCE_DTYPE, copy=True)
        words = inst.view(np.uint64).reshape(ninst, fmt.TLAS_INSTANCE_DTYPE.itemsize // 8)
        words[:, fmt.TLAS_INSTANCE_DTYPE.fields["group_id"][1] // 8] = \
            blas_addr[src["group_id"].astype(np.int64)]
        buffers["instances"], _ = _upload(device, inst, input_usage)
        max_sbt = int((src["sbt_offset_flags"] & np.uint32(0xFFFFFF)).max()) if ninst else 0
        times["instances_s"] = time.perf_counter() - t

        # 5. TLAS build ------------------------------------------------------------------
        t = time.perf_counter()
        tgeo = vk.new(_G, keep, sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_KHR,
                      geometryType=vk.VK_GEOMETRY_TYPE_INSTANCES_KHR)
        tgeo.geometry.instances.sType = \
            vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_INSTANCES_DATA_KHR
        tgeo.geometry.instances.arrayOfPointers = 0
        tgeo.geometry.instances.data.deviceAddress = buffers["instances"].address
        tinfo = vk.new("VkAccelerationStructureBuildGeometryInfoKHR", keep,
                       sType=vk.VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_GEOMETRY_INFO_KHR,
                       type=vk.VK_ACCELERATION_STRUCTURE_TYPE_TOP_LEVEL_KHR,
                       flags=vk.VK_BUILD_ACCELERATION_STRUCTURE_PREFER_FAST_TRACE_BIT_KHR,
                       mode=vk.VK_BUILD_ACCELERATION_STRUCTURE_MODE_BUILD_KHR,
                       geometryCount=1, pGeometries=tgeo)
        count = vk.ffi.new("uint32_t *", ninst)
        procs.vkGetAccelerationStructureBuildSizesKHR(
            dev, vk.VK_ACCELERATION_STRUCTURE_BUILD_TYPE_DEVICE_KHR, tinfo, count, size_info)
        tlas_size = int(size_info.accelerationStructureSize)
        tscratch = int(size_info.buildScratchSize)
        buffers["tlas"] = device.create_buffer(tlas_size, storage_usage)
        tlas_handle = _create_as(device, buffers["tlas"], 0, tlas_size,
                                 vk.VK_ACCELERATION_STRUCTURE_TYPE_TOP_LEVEL_KHR)
        tinfo.dstAccelerationStructure = tlas_handle
        tscratch_buf = device.create_buffer(tscratch + sa, scratch_usage)
        tinfo.scratchData.deviceAddress = align_up(tscratch_buf.address, sa)
        trange = vk.new("VkAccelerationStructureBuildRangeInfoKHR", keep, primitiveCount=ninst)
        tranges = vk.ffi.new("VkAccelerationStructureBuildRangeInfoKHR *[]", [trange])

        def record_tlas(cmd: Any) -> None:
            # BLAS builds/copies (earlier submissions) -> TLAS build reads them.
            _as_barrier(device, cmd)
            procs.vkCmdBuildAccelerationStructuresKHR(cmd, 1, tinfo, tranges)
            # TLAS build -> every later trace reads it.
            device.barrier(cmd, vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR,
                           vk.VK_ACCESS_ACCELERATION_STRUCTURE_WRITE_BIT_KHR,
                           vk.VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR,
                           vk.VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR)

        try:
            times["tlas_build_s"] = device.submit(record_tlas)
        finally:
            device.destroy_buffer(tscratch_buf)
        times["tlas_s"] = time.perf_counter() - t
        tlas_address = vk.acceleration_structure_address(procs, dev, tlas_handle)
    except BaseException:
        vk.lib.vkDeviceWaitIdle(dev)
        for h in blas_handles:
            destroy_as(dev, h, vk.ffi.NULL)
        if tlas_handle is not None:
            destroy_as(dev, tlas_handle, vk.ffi.NULL)
        for b in buffers.values():
            device.destroy_buffer(b)
        raise
    times["total_s"] = time.perf_counter() - t_start
    times["raw_build_s"] = times["blas_build_s"] + times["tlas_build_s"]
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
        "staged_upload": bool(staged_v or staged_i),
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
