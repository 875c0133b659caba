"""TLAS patch: each TLAS instance's group id replaced by its BLAS's address, on the device.

Why on the device: the file's TLAS records are `VkAccelerationStructureInstanceKHR` except the
reference field, which holds the group id (a file cannot know device addresses). A discrete
GPU's load copies the checked table to the device while its BLASes build, then this compute
shader (`shaders/patch_tlas.comp`, one invocation per instance) writes every address from a
group → address table: a million instances cost one dispatch instead of a host pass over
64 MiB and a copy after it. The push constants are `format.TLAS_PATCH_PUSH_DTYPE`.

Invariants:

* Every group id in the table was checked against the group table before the table reached
  the device (`checks.check_tlas_span`); the address table has one entry per group.
* `record` leaves a barrier after the dispatch: the TLAS build and shaders recorded after it
  read the patched records.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from . import format as fmt
from . import vk
from .rt_pipeline import shader_module
from .spirv import PATCH_STAGE

if TYPE_CHECKING:
    from .device import Device

LOCAL_SIZE = 256
"""Invocations per workgroup (`local_size_x` in the shader)."""
PATCHED_STAGES = (vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR
                  | vk.VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR)
PATCHED_ACCESS = vk.VK_ACCESS_SHADER_READ_BIT | vk.VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR


class TlasPatch:
    """The compute pipeline of one device, created on first use and kept with it."""

    def __init__(self, device: Device) -> None:
        self.device = device
        keep: list[Any] = []
        self.module = shader_module(device, PATCH_STAGE)
        push = vk.new("VkPushConstantRange", keep, stageFlags=vk.VK_SHADER_STAGE_COMPUTE_BIT,
                      offset=0, size=fmt.TLAS_PATCH_PUSH_DTYPE.itemsize)
        layout_info = vk.new("VkPipelineLayoutCreateInfo", keep,
                             sType=vk.VK_STRUCTURE_TYPE_PIPELINE_LAYOUT_CREATE_INFO,
                             pushConstantRangeCount=1, pPushConstantRanges=push)
        layout = vk.ffi.new("VkPipelineLayout *")
        vk.check(vk.lib.vkCreatePipelineLayout(device.device, layout_info, vk.ffi.NULL, layout),
                 "vkCreatePipelineLayout")
        self.layout = layout[0]
        stage = vk.new("VkPipelineShaderStageCreateInfo", keep,
                       sType=vk.VK_STRUCTURE_TYPE_PIPELINE_SHADER_STAGE_CREATE_INFO,
                       stage=vk.VK_SHADER_STAGE_COMPUTE_BIT, module=self.module, pName="main")
        info = vk.new("VkComputePipelineCreateInfo", keep,
                      sType=vk.VK_STRUCTURE_TYPE_COMPUTE_PIPELINE_CREATE_INFO,
                      stage=stage[0], layout=self.layout)
        pipe = vk.ffi.new("VkPipeline *")
        vk.check(vk.lib.vkCreateComputePipelines(device.device, vk.ffi.NULL, 1, info,
                                                 vk.ffi.NULL, pipe), "vkCreateComputePipelines")
        self.pipeline = pipe[0]

    def record(self, cmd: Any, instances_address: int, addresses_address: int,
               count: int) -> None:
        """Patch `count` records at `instances_address` from the u64 per-group table at
        `addresses_address`, then a barrier to the TLAS build and to shaders. The caller has
        made the table's copy visible to compute shaders."""
        if not count:
            return
        push = np.zeros(1, fmt.TLAS_PATCH_PUSH_DTYPE)
        push["instances"] = instances_address
        push["addresses"] = addresses_address
        push["instance_count"] = count
        push["stride_words"] = fmt.TLAS_INSTANCE_DTYPE.itemsize // 4
        push["field_word"] = fmt.TLAS_INSTANCE_DTYPE.fields["group_id"][1] // 4
        groups = -(-count // LOCAL_SIZE)
        limit = self.device.info.max_compute_work_group_count[0]
        gx = min(groups, limit)
        gy = -(-groups // gx)
        vk.lib.vkCmdBindPipeline(cmd, vk.VK_PIPELINE_BIND_POINT_COMPUTE, self.pipeline)
        data = vk.ffi.from_buffer(push)
        vk.lib.vkCmdPushConstants(cmd, self.layout, vk.VK_SHADER_STAGE_COMPUTE_BIT, 0,
                                  push.nbytes, data)
        vk.lib.vkCmdDispatch(cmd, gx, gy, 1)
        self.device.barrier(cmd, vk.VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT,
                            vk.VK_ACCESS_SHADER_WRITE_BIT, PATCHED_STAGES, PATCHED_ACCESS)

    def close(self) -> None:
        d = self.device.device
        vk.lib.vkDestroyPipeline(d, self.pipeline, vk.ffi.NULL)
        vk.lib.vkDestroyPipelineLayout(d, self.layout, vk.ffi.NULL)
        vk.lib.vkDestroyShaderModule(d, self.module, vk.ffi.NULL)
