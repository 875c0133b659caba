"""The trace pipeline: SPIR-V of `runtime/shaders/`, a raygen/miss/closest-hit ray tracing
pipeline, its shader binding table, and batched `trace`.

Which SPIR-V file serves a stage, and compiling it with `glslangValidator --target-env vulkan1.2`
when none does, is `runtime.spirv`: files are named by the SHA-256 of the sources, so an edited
shader is never served stale and nothing compiled is committed; a wheel carries them, so glslang
is needed only where shaders are edited. ``python -m runtime.rt_pipeline [DIR]`` compiles them
ahead of time (for machines without glslang: point ``$HIMALAYA_SPV_DIR`` at DIR there).

Invariants:

* The records the shaders read and write (rays, hits, geometry info, push constants) are the
  GPU-side dtypes of `runtime.format`; ray i is launch (i % width, i // width).
* A SPIR-V cache file is written atomically: a parallel process never reads a half-written one.
* The hit region holds max(TLAS SBT offset) + 1 copies of the one hit group, so any SBT offset a
  file stores selects a valid record; the record stride is the aligned handle size.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from . import format as fmt
from . import vk
from .spirv import (  # noqa: F401  (the names this module has always offered)
    ENV_SPV_DIR,
    GLSLANG_ARGS,
    INCLUDES,
    SHADER_DIR,
    STAGES,
    TRACE_STAGES,
    ShaderBuildError,
    compile_all,
    spirv,
    spirv_dir,
)
from .spirv import main as spirv_main

if TYPE_CHECKING:
    from .device import Device
    from .resources import Buffer, GpuScene

STAGE_BITS = (vk.VK_SHADER_STAGE_RAYGEN_BIT_KHR, vk.VK_SHADER_STAGE_MISS_BIT_KHR,
              vk.VK_SHADER_STAGE_CLOSEST_HIT_BIT_KHR)
"""The stage of each of TRACE_STAGES."""
ALL_STAGES = sum(STAGE_BITS)
SHADER_GROUPS = (
    (vk.VK_RAY_TRACING_SHADER_GROUP_TYPE_GENERAL_KHR, 0, vk.VK_SHADER_UNUSED_KHR),
    (vk.VK_RAY_TRACING_SHADER_GROUP_TYPE_GENERAL_KHR, 1, vk.VK_SHADER_UNUSED_KHR),
    (vk.VK_RAY_TRACING_SHADER_GROUP_TYPE_TRIANGLES_HIT_GROUP_KHR, vk.VK_SHADER_UNUSED_KHR, 2),
)
"""(type, general stage, closest-hit stage) of the raygen, miss and hit groups, in SBT order."""

HIT_DTYPE = np.dtype([
    ("hit", "?"), ("instance", "<i4"), ("custom_index", "<i4"), ("geometry", "<i4"),
    ("primitive", "<i4"), ("t", "<f4"), ("u", "<f4"), ("v", "<f4"), ("normal", "<f4", 3),
])
"""What `GpuScene.trace` returns (built from `fmt.HIT_RECORD_DTYPE`). Misses: hit False, ids
-1, t inf, u v normal 0. `normal` is the interpolated shading normal in world space (unit
length)."""

FLT_MAX = float(np.finfo(np.float32).max)


class TracePipeline:
    """Pipeline, layout, descriptor set layout and SBT handles of one device."""

    def __init__(self, device: Device) -> None:
        self.device = device
        self._keep: list[Any] = []
        self._modules = self._create_modules()
        self.set_layout, self.layout = self._create_layouts()
        self.pipeline = self._create_pipeline()
        info = device.info
        hs = info.shader_group_handle_size
        handles = vk.ffi.new("uint8_t[]", hs * len(SHADER_GROUPS))
        vk.check(device.procs.vkGetRayTracingShaderGroupHandlesKHR(
            device.device, self.pipeline, 0, len(SHADER_GROUPS), hs * len(SHADER_GROUPS),
            handles), "vkGetRayTracingShaderGroupHandlesKHR")
        self.handles = bytes(vk.ffi.buffer(handles))
        self.handle_stride = fmt.align_up(hs, info.shader_group_handle_alignment)
        self.pool, self.descriptor_set = self._create_descriptor_set()
        self._bound_tlas: Any = None
        self._sbt: Buffer | None = None
        self._sbt_hit_records = 0
        self._rays: Buffer | None = None
        self._hits: Buffer | None = None

    def _create_modules(self) -> list[Any]:
        """One shader module per stage, from the (cached) SPIR-V."""
        return [shader_module(self.device, stage) for stage in TRACE_STAGES]

    def _create_layouts(self) -> tuple[Any, Any]:
        """The descriptor set layout (binding 0: the TLAS, for raygen) and the pipeline layout
        with the push constants every stage reads."""
        d, keep = self.device.device, self._keep
        binding = vk.new("VkDescriptorSetLayoutBinding", keep, binding=0,
                         descriptorType=vk.VK_DESCRIPTOR_TYPE_ACCELERATION_STRUCTURE_KHR,
                         descriptorCount=1, stageFlags=vk.VK_SHADER_STAGE_RAYGEN_BIT_KHR)
        dsl_info = vk.new("VkDescriptorSetLayoutCreateInfo", keep,
                          sType=vk.VK_STRUCTURE_TYPE_DESCRIPTOR_SET_LAYOUT_CREATE_INFO,
                          bindingCount=1, pBindings=binding)
        dsl = vk.ffi.new("VkDescriptorSetLayout *")
        vk.check(vk.lib.vkCreateDescriptorSetLayout(d, dsl_info, vk.ffi.NULL, dsl),
                 "vkCreateDescriptorSetLayout")
        push = vk.new("VkPushConstantRange", keep, stageFlags=ALL_STAGES, offset=0,
                      size=fmt.PUSH_CONSTANTS_DTYPE.itemsize)
        layouts = vk.ffi.new("VkDescriptorSetLayout[]", [dsl[0]])
        keep.append(layouts)
        pl_info = vk.new("VkPipelineLayoutCreateInfo", keep,
                         sType=vk.VK_STRUCTURE_TYPE_PIPELINE_LAYOUT_CREATE_INFO,
                         setLayoutCount=1, pSetLayouts=layouts, pushConstantRangeCount=1,
                         pPushConstantRanges=push)
        pl = vk.ffi.new("VkPipelineLayout *")
        vk.check(vk.lib.vkCreatePipelineLayout(d, pl_info, vk.ffi.NULL, pl),
                 "vkCreatePipelineLayout")
        return dsl[0], pl[0]

    def _create_pipeline(self) -> Any:
        """The ray tracing pipeline: raygen, miss and one triangles hit group (SHADER_GROUPS)."""
        keep = self._keep
        stages = [vk.new("VkPipelineShaderStageCreateInfo", keep,
                         sType=vk.VK_STRUCTURE_TYPE_PIPELINE_SHADER_STAGE_CREATE_INFO,
                         stage=bit, module=module, pName="main")
                  for module, bit in zip(self._modules, STAGE_BITS, strict=True)]
        unused = vk.VK_SHADER_UNUSED_KHR
        groups = [vk.new("VkRayTracingShaderGroupCreateInfoKHR", keep,
                         sType=vk.VK_STRUCTURE_TYPE_RAY_TRACING_SHADER_GROUP_CREATE_INFO_KHR,
                         type=gtype, generalShader=gen, closestHitShader=chit,
                         anyHitShader=unused, intersectionShader=unused)
                  for gtype, gen, chit in SHADER_GROUPS]
        rt_info = vk.new("VkRayTracingPipelineCreateInfoKHR", keep,
                         sType=vk.VK_STRUCTURE_TYPE_RAY_TRACING_PIPELINE_CREATE_INFO_KHR,
                         stageCount=len(stages),
                         pStages=vk.structs("VkPipelineShaderStageCreateInfo", stages, keep),
                         groupCount=len(groups),
                         pGroups=vk.structs("VkRayTracingShaderGroupCreateInfoKHR", groups,
                                            keep),
                         maxPipelineRayRecursionDepth=1, layout=self.layout)
        pipe = vk.ffi.new("VkPipeline *")
        vk.check(self.device.procs.vkCreateRayTracingPipelinesKHR(
            self.device.device, vk.ffi.NULL, vk.ffi.NULL, 1, rt_info, vk.ffi.NULL, pipe),
            "vkCreateRayTracingPipelinesKHR")
        return pipe[0]

    def _create_descriptor_set(self) -> tuple[Any, Any]:
        """A pool with room for one set, and that set (its TLAS is bound per trace)."""
        d, keep = self.device.device, self._keep
        pool_size = vk.new("VkDescriptorPoolSize", keep,
                           type=vk.VK_DESCRIPTOR_TYPE_ACCELERATION_STRUCTURE_KHR,
                           descriptorCount=1)
        pool_info = vk.new("VkDescriptorPoolCreateInfo", keep,
                           sType=vk.VK_STRUCTURE_TYPE_DESCRIPTOR_POOL_CREATE_INFO,
                           maxSets=1, poolSizeCount=1, pPoolSizes=pool_size)
        pool = vk.ffi.new("VkDescriptorPool *")
        vk.check(vk.lib.vkCreateDescriptorPool(d, pool_info, vk.ffi.NULL, pool),
                 "vkCreateDescriptorPool")
        layouts = vk.ffi.new("VkDescriptorSetLayout[]", [self.set_layout])
        keep.append(layouts)
        alloc = vk.new("VkDescriptorSetAllocateInfo", keep,
                       sType=vk.VK_STRUCTURE_TYPE_DESCRIPTOR_SET_ALLOCATE_INFO,
                       descriptorPool=pool[0], descriptorSetCount=1, pSetLayouts=layouts)
        ds = vk.ffi.new("VkDescriptorSet *")
        vk.check(vk.lib.vkAllocateDescriptorSets(d, alloc, ds), "vkAllocateDescriptorSets")
        return pool[0], ds[0]

    # --- resources sized to the request ----------------------------------------------------
    def _ensure_sbt(self, hit_records: int) -> tuple[Any, Any, Any, Any]:
        info = self.device.info
        base = info.shader_group_base_alignment
        stride = self.handle_stride
        hs = info.shader_group_handle_size
        rgen_size = fmt.align_up(stride, base)
        miss_off, miss_size = rgen_size, fmt.align_up(stride, base)
        hit_off, hit_size = miss_off + miss_size, fmt.align_up(stride * hit_records, base)
        if self._sbt is None or self._sbt_hit_records < hit_records:
            self.device.destroy_buffer(self._sbt)
            self._sbt = self.device.create_buffer(
                hit_off + hit_size + base,
                vk.VK_BUFFER_USAGE_SHADER_BINDING_TABLE_BIT_KHR, host="write")
            self._sbt_hit_records = hit_records
            start = fmt.align_up(self._sbt.address, base) - self._sbt.address
            table = bytearray(hit_off + hit_size)
            h = self.handles
            table[0:hs] = h[0:hs]
            table[miss_off:miss_off + hs] = h[hs:2 * hs]
            for k in range(hit_records):
                table[hit_off + k * stride:hit_off + k * stride + hs] = h[2 * hs:3 * hs]
            self._sbt.write(start, bytes(table), len(table))
        sbt_base = fmt.align_up(self._sbt.address, base)
        regions = []
        for off, st, size in ((0, rgen_size, rgen_size), (miss_off, stride, miss_size),
                              (hit_off, stride, hit_size)):
            regions.append(vk.ffi.new("VkStridedDeviceAddressRegionKHR *",
                                      {"deviceAddress": sbt_base + off, "stride": st,
                                       "size": size}))
        regions.append(vk.ffi.new("VkStridedDeviceAddressRegionKHR *"))  # no callables
        return tuple(regions)  # type: ignore[return-value]

    def _ensure_io(self, n: int) -> tuple[Buffer, Buffer]:
        usage = vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT | vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT
        ray_bytes = n * fmt.RAY_RECORD_DTYPE.itemsize
        if self._rays is None or self._rays.size < ray_bytes:
            self.device.destroy_buffer(self._rays)
            self.device.destroy_buffer(self._hits)
            self._rays = self._hits = None
            self._rays = self.device.create_buffer(ray_bytes, usage, host="write")
            self._hits = self.device.create_buffer(n * fmt.HIT_RECORD_DTYPE.itemsize, usage,
                                                   host="read")
        assert self._hits is not None
        return self._rays, self._hits

    def _bind_tlas(self, gpu: GpuScene) -> None:
        if self._bound_tlas is gpu.tlas:
            return
        keep: list[Any] = []
        handles = vk.ffi.new("VkAccelerationStructureKHR[]", [gpu.tlas])
        keep.append(handles)
        as_write = vk.new(
            "VkWriteDescriptorSetAccelerationStructureKHR", keep,
            sType=vk.VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET_ACCELERATION_STRUCTURE_KHR,
            accelerationStructureCount=1, pAccelerationStructures=handles)
        write = vk.new("VkWriteDescriptorSet", keep,
                       sType=vk.VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET,
                       pNext=as_write, dstSet=self.descriptor_set, dstBinding=0,
                       descriptorCount=1,
                       descriptorType=vk.VK_DESCRIPTOR_TYPE_ACCELERATION_STRUCTURE_KHR)
        vk.lib.vkDeviceWaitIdle(self.device.device)  # the set may be in use by nothing now
        vk.lib.vkUpdateDescriptorSets(self.device.device, 1, write, 0, vk.ffi.NULL)
        self._bound_tlas = gpu.tlas

    # --- tracing ----------------------------------------------------------------------------
    def trace(self, gpu: GpuScene, origins: Any, directions: Any, tmin: Any,
              tmax: Any) -> np.ndarray:
        o = np.asarray(origins, dtype=np.float32).reshape(-1, 3)
        dirs = np.asarray(directions, dtype=np.float32).reshape(-1, 3)
        n = len(o)
        if dirs.shape != o.shape:
            raise ValueError(f"{n} origins but {len(dirs)} directions")
        lo = np.broadcast_to(np.asarray(tmin, dtype=np.float32), (n,))
        hi = np.minimum(np.broadcast_to(np.asarray(tmax, dtype=np.float32), (n,)), FLT_MAX)
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(dirs))
                and np.all(np.isfinite(lo)) and not np.any(np.isnan(hi))):
            raise ValueError("ray origins, directions and tmin must be finite (tmax may be inf)")
        if np.any(lo < 0) or np.any(hi < lo):
            raise ValueError("need 0 <= tmin <= tmax for every ray")
        out = np.zeros(n, HIT_DTYPE)
        if n == 0:
            return out
        info = self.device.info
        max_w = max(1, min(info.max_compute_work_group_count[0] * 1, 1 << 16))
        chunk = max(1, min(n, info.max_ray_dispatch_invocation_count or n,
                           max_w * max(1, info.max_compute_work_group_count[1])))
        rays, hits = self._ensure_io(min(n, chunk))
        regions = self._ensure_sbt(gpu.max_sbt_offset + 1)
        self._bind_tlas(gpu)
        ginfo = gpu.buffers["geometry_info"].address
        procs = self.device.procs
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            m = e - s
            packed = np.empty(m, fmt.RAY_RECORD_DTYPE)
            packed["origin"] = o[s:e]
            packed["tmin"] = lo[s:e]
            packed["direction"] = dirs[s:e]
            packed["tmax"] = hi[s:e]
            rays.write(0, packed, packed.nbytes)
            width = min(m, max_w)
            height = -(-m // width)
            push = np.zeros(1, fmt.PUSH_CONSTANTS_DTYPE)
            push[0] = (rays.address, hits.address, ginfo, m, width)
            push_c = vk.ffi.new("uint8_t[]", push.tobytes())

            def record(cmd: Any, width: int = width, height: int = height,
                       push_c: Any = push_c) -> None:
                vk.lib.vkCmdBindPipeline(cmd, vk.VK_PIPELINE_BIND_POINT_RAY_TRACING_KHR,
                                         self.pipeline)
                sets = vk.ffi.new("VkDescriptorSet[]", [self.descriptor_set])
                vk.lib.vkCmdBindDescriptorSets(cmd, vk.VK_PIPELINE_BIND_POINT_RAY_TRACING_KHR,
                                               self.layout, 0, 1, sets, 0, vk.ffi.NULL)
                vk.lib.vkCmdPushConstants(cmd, self.layout, ALL_STAGES, 0,
                                          fmt.PUSH_CONSTANTS_DTYPE.itemsize, push_c)
                procs.vkCmdTraceRaysKHR(cmd, *regions, width, height, 1)
                self.device.barrier(cmd, vk.VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR,
                                    vk.VK_ACCESS_SHADER_WRITE_BIT, vk.VK_PIPELINE_STAGE_HOST_BIT,
                                    vk.VK_ACCESS_HOST_READ_BIT)

            self.last_trace_s = self.device.submit(record)
            raw = hits.view(fmt.HIT_RECORD_DTYPE)[:m]
            dst = out[s:e]
            hit = raw["hit"] != 0
            dst["hit"] = hit
            for name in ("instance", "custom_index", "geometry", "primitive"):
                dst[name] = np.where(hit, raw[name].astype(np.int64), -1)
            dst["t"] = np.where(hit, raw["t"], np.float32(np.inf))
            dst["u"] = np.where(hit, raw["u"], 0)
            dst["v"] = np.where(hit, raw["v"], 0)
            dst["normal"] = np.where(hit[:, None], raw["normal"], 0)
        return out

    def close(self) -> None:
        d = self.device.device
        vk.lib.vkDeviceWaitIdle(d)
        for b in (self._sbt, self._rays, self._hits):
            self.device.destroy_buffer(b)
        vk.lib.vkDestroyPipeline(d, self.pipeline, vk.ffi.NULL)
        vk.lib.vkDestroyDescriptorPool(d, self.pool, vk.ffi.NULL)
        vk.lib.vkDestroyPipelineLayout(d, self.layout, vk.ffi.NULL)
        vk.lib.vkDestroyDescriptorSetLayout(d, self.set_layout, vk.ffi.NULL)
        for m in self._modules:
            vk.lib.vkDestroyShaderModule(d, m, vk.ffi.NULL)


def shader_module(device: Device, stage: str) -> Any:
    """A VkShaderModule of `stage`'s (cached) SPIR-V; the caller destroys it."""
    keep: list[Any] = []
    code = spirv(stage)
    words = vk.ffi.new("uint32_t[]", len(code) // 4)
    vk.ffi.memmove(words, code, len(code))
    info = vk.new("VkShaderModuleCreateInfo", keep,
                  sType=vk.VK_STRUCTURE_TYPE_SHADER_MODULE_CREATE_INFO,
                  codeSize=len(code), pCode=words)
    m = vk.ffi.new("VkShaderModule *")
    vk.check(vk.lib.vkCreateShaderModule(device.device, info, vk.ffi.NULL, m),
             "vkCreateShaderModule")
    return m[0]


def main(argv: list[str] | None = None) -> int:
    """``python -m runtime.rt_pipeline [OUT_DIR]``: compile every stage (`runtime.spirv.main`)."""
    return spirv_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
