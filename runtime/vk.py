"""The one place this runtime talks to the `vulkan` binding: corrected constants, raw calls.

Why this module exists: the PyPI `vulkan` 1.3.275.1 binding's *Python* constants are wrong on
exactly the ray tracing path (VK_INDEX_TYPE_NONE_KHR, VK_PIPELINE_BIND_POINT_RAY_TRACING_KHR, the
ray tracing pipeline sTypes, the signs of several VK_ERROR_* values), some are missing
(VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT, VK_MEMORY_ALLOCATE_DEVICE_ADDRESS_BIT) and `_KHR`
aliases are None, which a struct constructor silently turns into 0. Its high-level wrappers also
return their input instead of a device address. So the runtime never uses the binding's Python
layer: it uses the binding's cffi `ffi`/`lib` (a faithful C declaration of the headers) directly,
with every constant it needs written out below with the value of the Vulkan headers.

Invariants:

* Every ``VK_*`` integer in this module equals the value in the Vulkan 1.3 headers;
  `tests/test_vk_constants.py` checks each one against the binding's cffi declarations (which
  were generated from the headers and, unlike its Python constants, are right).
* Every struct is made with `new`, which fills sType explicitly and keeps every nested allocation
  (strings, arrays, chained structs) referenced in a caller-owned list until the call returns.
* Extension entry points come from vkGetDeviceProcAddr / vkGetInstanceProcAddr cast to their PFN
  type; no Python wrapper of the binding is ever called.
"""

from __future__ import annotations

from typing import Any

import vulkan as _binding

ffi = _binding.ffi
lib = _binding.lib


def VK_MAKE_API_VERSION(variant: int, major: int, minor: int, patch: int) -> int:  # noqa: N802
    return (variant << 29) | (major << 22) | (minor << 12) | patch


VK_API_VERSION_1_2 = VK_MAKE_API_VERSION(0, 1, 2, 0)

# --- VkResult -------------------------------------------------------------------------------
VK_SUCCESS = 0
VK_NOT_READY = 1
VK_TIMEOUT = 2
VK_INCOMPLETE = 5
VK_ERROR_OUT_OF_HOST_MEMORY = -1
VK_ERROR_OUT_OF_DEVICE_MEMORY = -2
VK_ERROR_INITIALIZATION_FAILED = -3
VK_ERROR_DEVICE_LOST = -4
VK_ERROR_MEMORY_MAP_FAILED = -5
VK_ERROR_LAYER_NOT_PRESENT = -6
VK_ERROR_EXTENSION_NOT_PRESENT = -7
VK_ERROR_FEATURE_NOT_PRESENT = -8
VK_ERROR_INCOMPATIBLE_DRIVER = -9
VK_ERROR_TOO_MANY_OBJECTS = -10
VK_ERROR_FORMAT_NOT_SUPPORTED = -11
VK_ERROR_FRAGMENTED_POOL = -12
VK_ERROR_UNKNOWN = -13
VK_ERROR_OUT_OF_POOL_MEMORY = -1000069000
VK_ERROR_FRAGMENTATION = -1000161000
VK_ERROR_INVALID_OPAQUE_CAPTURE_ADDRESS = -1000257000
VK_THREAD_IDLE_KHR = 1000268000
VK_THREAD_DONE_KHR = 1000268001
VK_OPERATION_DEFERRED_KHR = 1000268002
VK_OPERATION_NOT_DEFERRED_KHR = 1000268003

# --- VkStructureType ------------------------------------------------------------------------
VK_STRUCTURE_TYPE_APPLICATION_INFO = 0
VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO = 1
VK_STRUCTURE_TYPE_DEVICE_QUEUE_CREATE_INFO = 2
VK_STRUCTURE_TYPE_DEVICE_CREATE_INFO = 3
VK_STRUCTURE_TYPE_SUBMIT_INFO = 4
VK_STRUCTURE_TYPE_MEMORY_ALLOCATE_INFO = 5
VK_STRUCTURE_TYPE_FENCE_CREATE_INFO = 8
VK_STRUCTURE_TYPE_QUERY_POOL_CREATE_INFO = 11
VK_STRUCTURE_TYPE_BUFFER_CREATE_INFO = 12
VK_STRUCTURE_TYPE_SHADER_MODULE_CREATE_INFO = 16
VK_STRUCTURE_TYPE_COMPUTE_PIPELINE_CREATE_INFO = 29
VK_STRUCTURE_TYPE_PIPELINE_SHADER_STAGE_CREATE_INFO = 18
VK_STRUCTURE_TYPE_PIPELINE_LAYOUT_CREATE_INFO = 30
VK_STRUCTURE_TYPE_DESCRIPTOR_SET_LAYOUT_CREATE_INFO = 32
VK_STRUCTURE_TYPE_DESCRIPTOR_POOL_CREATE_INFO = 33
VK_STRUCTURE_TYPE_DESCRIPTOR_SET_ALLOCATE_INFO = 34
VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET = 35
VK_STRUCTURE_TYPE_COMMAND_POOL_CREATE_INFO = 39
VK_STRUCTURE_TYPE_COMMAND_BUFFER_ALLOCATE_INFO = 40
VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO = 42
VK_STRUCTURE_TYPE_MEMORY_BARRIER = 46
VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_1_2_FEATURES = 51
VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_FEATURES_2 = 1000059000
VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_PROPERTIES_2 = 1000059001
VK_STRUCTURE_TYPE_MEMORY_ALLOCATE_FLAGS_INFO = 1000060000
VK_STRUCTURE_TYPE_DEBUG_UTILS_MESSENGER_CREATE_INFO_EXT = 1000128004
VK_STRUCTURE_TYPE_WRITE_DESCRIPTOR_SET_ACCELERATION_STRUCTURE_KHR = 1000150007
VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_GEOMETRY_INFO_KHR = 1000150000
VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_DEVICE_ADDRESS_INFO_KHR = 1000150002
VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_INSTANCES_DATA_KHR = 1000150004
VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_TRIANGLES_DATA_KHR = 1000150005
VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_GEOMETRY_KHR = 1000150006
VK_STRUCTURE_TYPE_COPY_ACCELERATION_STRUCTURE_INFO_KHR = 1000150010
VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_ACCELERATION_STRUCTURE_FEATURES_KHR = 1000150013
VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_ACCELERATION_STRUCTURE_PROPERTIES_KHR = 1000150014
VK_STRUCTURE_TYPE_RAY_TRACING_PIPELINE_CREATE_INFO_KHR = 1000150015
VK_STRUCTURE_TYPE_RAY_TRACING_SHADER_GROUP_CREATE_INFO_KHR = 1000150016
VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_CREATE_INFO_KHR = 1000150017
VK_STRUCTURE_TYPE_RAY_TRACING_PIPELINE_INTERFACE_CREATE_INFO_KHR = 1000150018
VK_STRUCTURE_TYPE_ACCELERATION_STRUCTURE_BUILD_SIZES_INFO_KHR = 1000150020
VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_DRIVER_PROPERTIES = 1000196000
VK_STRUCTURE_TYPE_BUFFER_DEVICE_ADDRESS_INFO = 1000244001
VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_TRACING_PIPELINE_FEATURES_KHR = 1000347000
VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_TRACING_PIPELINE_PROPERTIES_KHR = 1000347001
VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_QUERY_FEATURES_KHR = 1000348013

# --- devices, queues, memory ----------------------------------------------------------------
VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU = 1
VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU = 2
VK_PHYSICAL_DEVICE_TYPE_VIRTUAL_GPU = 3
VK_PHYSICAL_DEVICE_TYPE_CPU = 4
VK_DRIVER_ID_MESA_LLVMPIPE = 13
VK_QUEUE_COMPUTE_BIT = 0x2
VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT = 0x1
VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT = 0x2
VK_MEMORY_PROPERTY_HOST_COHERENT_BIT = 0x4
VK_MEMORY_PROPERTY_HOST_CACHED_BIT = 0x8
VK_MEMORY_ALLOCATE_DEVICE_ADDRESS_BIT = 0x2
VK_SHARING_MODE_EXCLUSIVE = 0

VK_BUFFER_USAGE_TRANSFER_SRC_BIT = 0x1
VK_BUFFER_USAGE_TRANSFER_DST_BIT = 0x2
VK_BUFFER_USAGE_STORAGE_BUFFER_BIT = 0x20
VK_BUFFER_USAGE_INDEX_BUFFER_BIT = 0x40
VK_BUFFER_USAGE_VERTEX_BUFFER_BIT = 0x80
VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT = 0x20000
VK_BUFFER_USAGE_ACCELERATION_STRUCTURE_BUILD_INPUT_READ_ONLY_BIT_KHR = 0x80000
VK_BUFFER_USAGE_ACCELERATION_STRUCTURE_STORAGE_BIT_KHR = 0x100000
VK_BUFFER_USAGE_SHADER_BINDING_TABLE_BIT_KHR = 0x400

# --- commands, sync, queries ----------------------------------------------------------------
VK_COMMAND_POOL_CREATE_RESET_COMMAND_BUFFER_BIT = 0x2
VK_COMMAND_BUFFER_LEVEL_PRIMARY = 0
VK_COMMAND_BUFFER_USAGE_ONE_TIME_SUBMIT_BIT = 0x1
VK_PIPELINE_STAGE_COMPUTE_SHADER_BIT = 0x800
VK_PIPELINE_STAGE_TRANSFER_BIT = 0x1000
VK_PIPELINE_STAGE_HOST_BIT = 0x4000
VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR = 0x2000000
VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR = 0x200000
VK_ACCESS_SHADER_READ_BIT = 0x20
VK_ACCESS_SHADER_WRITE_BIT = 0x40
VK_ACCESS_TRANSFER_READ_BIT = 0x800
VK_ACCESS_TRANSFER_WRITE_BIT = 0x1000
VK_ACCESS_HOST_READ_BIT = 0x2000
VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR = 0x200000
VK_ACCESS_ACCELERATION_STRUCTURE_WRITE_BIT_KHR = 0x400000
VK_QUERY_TYPE_ACCELERATION_STRUCTURE_COMPACTED_SIZE_KHR = 1000150000
VK_QUERY_RESULT_64_BIT = 0x1
VK_QUERY_RESULT_WAIT_BIT = 0x2

# --- acceleration structures ----------------------------------------------------------------
VK_ACCELERATION_STRUCTURE_TYPE_TOP_LEVEL_KHR = 0
VK_ACCELERATION_STRUCTURE_TYPE_BOTTOM_LEVEL_KHR = 1
VK_GEOMETRY_TYPE_TRIANGLES_KHR = 0
VK_GEOMETRY_TYPE_INSTANCES_KHR = 2
VK_BUILD_ACCELERATION_STRUCTURE_ALLOW_COMPACTION_BIT_KHR = 0x2
VK_BUILD_ACCELERATION_STRUCTURE_PREFER_FAST_TRACE_BIT_KHR = 0x4
VK_BUILD_ACCELERATION_STRUCTURE_PREFER_FAST_BUILD_BIT_KHR = 0x8
VK_BUILD_ACCELERATION_STRUCTURE_MODE_BUILD_KHR = 0
VK_ACCELERATION_STRUCTURE_BUILD_TYPE_DEVICE_KHR = 1
VK_COPY_ACCELERATION_STRUCTURE_MODE_COMPACT_KHR = 1
VK_FORMAT_R32G32B32_SFLOAT = 106
VK_INDEX_TYPE_UINT32 = 1
VK_INDEX_TYPE_NONE_KHR = 1000165000

# --- pipelines, descriptors -----------------------------------------------------------------
VK_PIPELINE_BIND_POINT_COMPUTE = 1
VK_PIPELINE_BIND_POINT_RAY_TRACING_KHR = 1000165000
VK_SHADER_STAGE_COMPUTE_BIT = 0x20
VK_SHADER_STAGE_RAYGEN_BIT_KHR = 0x100
VK_SHADER_STAGE_CLOSEST_HIT_BIT_KHR = 0x400
VK_SHADER_STAGE_MISS_BIT_KHR = 0x800
VK_RAY_TRACING_SHADER_GROUP_TYPE_GENERAL_KHR = 0
VK_RAY_TRACING_SHADER_GROUP_TYPE_TRIANGLES_HIT_GROUP_KHR = 1
VK_SHADER_UNUSED_KHR = 0xFFFFFFFF
VK_DESCRIPTOR_TYPE_ACCELERATION_STRUCTURE_KHR = 1000150000

# --- debug utils ----------------------------------------------------------------------------
VK_DEBUG_UTILS_MESSAGE_SEVERITY_WARNING_BIT_EXT = 0x100
VK_DEBUG_UTILS_MESSAGE_SEVERITY_ERROR_BIT_EXT = 0x1000
VK_DEBUG_UTILS_MESSAGE_TYPE_GENERAL_BIT_EXT = 0x1
VK_DEBUG_UTILS_MESSAGE_TYPE_VALIDATION_BIT_EXT = 0x2
VK_DEBUG_UTILS_MESSAGE_TYPE_PERFORMANCE_BIT_EXT = 0x4

VK_KHR_ACCELERATION_STRUCTURE_EXTENSION_NAME = "VK_KHR_acceleration_structure"
VK_KHR_DEFERRED_HOST_OPERATIONS_EXTENSION_NAME = "VK_KHR_deferred_host_operations"
VK_KHR_RAY_TRACING_PIPELINE_EXTENSION_NAME = "VK_KHR_ray_tracing_pipeline"
VK_KHR_RAY_QUERY_EXTENSION_NAME = "VK_KHR_ray_query"
VK_EXT_DEBUG_UTILS_EXTENSION_NAME = "VK_EXT_debug_utils"
VALIDATION_LAYER_NAME = "VK_LAYER_KHRONOS_validation"

# The binding's Python constants that differ from the Vulkan 1.3 headers (vulkan 1.3.275.1 from
# PyPI, each value compared with the header's; tests/test_vk_constants.py repeats that
# comparison). Kept as data so the test shows the binding is still wrong and this module is still
# needed.
KNOWN_WRONG_IN_BINDING = (
    "VK_INDEX_TYPE_NONE_KHR",
    "VK_PIPELINE_BIND_POINT_RAY_TRACING_KHR",
    "VK_STRUCTURE_TYPE_RAY_TRACING_PIPELINE_CREATE_INFO_KHR",
    "VK_STRUCTURE_TYPE_RAY_TRACING_SHADER_GROUP_CREATE_INFO_KHR",
    "VK_STRUCTURE_TYPE_RAY_TRACING_PIPELINE_INTERFACE_CREATE_INFO_KHR",
)
MISSING_IN_BINDING = (
    "VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT",
    "VK_MEMORY_ALLOCATE_DEVICE_ADDRESS_BIT",
)


def constants() -> dict[str, int]:
    """Every ``VK_*`` integer constant defined above, by name."""
    return {k: v for k, v in globals().items()
            if k.startswith("VK_") and isinstance(v, int) and not callable(v)}


RESULT_NAMES: dict[int, str] = {v: k for k, v in constants().items()
                                if k.startswith(("VK_ERROR_", "VK_SUCCESS", "VK_NOT_READY",
                                                 "VK_TIMEOUT", "VK_INCOMPLETE", "VK_THREAD_",
                                                 "VK_OPERATION_"))}


class VulkanError(RuntimeError):
    """A Vulkan call returned an error code; the message names the call and the code."""

    def __init__(self, what: str, result: int) -> None:
        self.result = result
        super().__init__(f"{what} failed: {RESULT_NAMES.get(result, str(result))}")


def check(result: int, what: str) -> int:
    if result < 0:
        raise VulkanError(what, result)
    return result


def new(ctype: str, keep: list[Any], **fields: Any) -> Any:
    """A zeroed ``ctype*`` with `fields` set. Bytes and str become NUL-terminated char arrays;
    every allocation is appended to `keep`, which the caller holds until the Vulkan call returns
    (cffi frees an object as soon as its last Python reference goes)."""
    p = ffi.new(ctype + " *")
    keep.append(p)
    for name, value in fields.items():
        setattr(p, name, _keep_value(value, keep))
    return p


def _keep_value(value: Any, keep: list[Any]) -> Any:
    if isinstance(value, str):
        value = value.encode("utf-8")
    if isinstance(value, bytes):
        s = ffi.new("char[]", value)
        keep.append(s)
        return s
    if isinstance(value, ffi.CData):
        keep.append(value)
    return value


def structs(ctype: str, items: list[Any], keep: list[Any]) -> Any:
    """A C array holding copies of the structs `items` point to (their own pointers stay valid
    because the pointees are in `keep` already)."""
    arr = ffi.new(f"{ctype}[]", max(len(items), 1))
    keep.append(arr)
    for i, item in enumerate(items):
        arr[i] = item[0]
    return arr


def strings(names: list[str], keep: list[Any]) -> Any:
    """``const char* const*`` of `names`, every string kept alive."""
    ptrs = ffi.new("char *[]", max(len(names), 1))
    keep.append(ptrs)
    for i, name in enumerate(names):
        ptrs[i] = _keep_value(name, keep)
    return ptrs


def instance_proc(instance: Any, name: str) -> Any:
    """An instance-level extension entry point cast to its PFN type."""
    fn = lib.vkGetInstanceProcAddr(instance, name.encode())
    if fn == ffi.NULL:
        raise VulkanError(f"vkGetInstanceProcAddr({name})", VK_ERROR_EXTENSION_NOT_PRESENT)
    return ffi.cast(f"PFN_{name}", fn)


class DeviceProcs:
    """Device-level entry points, looked up once by name and cast to their PFN type."""

    def __init__(self, device: Any) -> None:
        self._device = device

    def __getattr__(self, name: str) -> Any:
        if not name.startswith("vk"):
            raise AttributeError(name)
        fn = lib.vkGetDeviceProcAddr(self._device, name.encode())
        if fn == ffi.NULL:
            raise VulkanError(f"vkGetDeviceProcAddr({name})", VK_ERROR_EXTENSION_NOT_PRESENT)
        pfn = ffi.cast(f"PFN_{name}", fn)
        setattr(self, name, pfn)
        return pfn


def create_command_pool(device: Any, family: int) -> Any:
    """A command pool of queue family `family` whose buffers can be reset one by one."""
    keep: list[Any] = []
    info = new("VkCommandPoolCreateInfo", keep, sType=VK_STRUCTURE_TYPE_COMMAND_POOL_CREATE_INFO,
               flags=VK_COMMAND_POOL_CREATE_RESET_COMMAND_BUFFER_BIT, queueFamilyIndex=family)
    pool = ffi.new("VkCommandPool *")
    check(lib.vkCreateCommandPool(device, info, ffi.NULL, pool), "vkCreateCommandPool")
    return pool[0]


def allocate_command_buffer(device: Any, pool: Any) -> Any:
    """One primary command buffer from `pool` (freed with the pool, or vkFreeCommandBuffers)."""
    keep: list[Any] = []
    info = new("VkCommandBufferAllocateInfo", keep,
               sType=VK_STRUCTURE_TYPE_COMMAND_BUFFER_ALLOCATE_INFO, commandPool=pool,
               level=VK_COMMAND_BUFFER_LEVEL_PRIMARY, commandBufferCount=1)
    cmd = ffi.new("VkCommandBuffer *")
    check(lib.vkAllocateCommandBuffers(device, info, cmd), "vkAllocateCommandBuffers")
    return cmd[0]


def create_fence(device: Any) -> Any:
    """An unsignaled fence."""
    keep: list[Any] = []
    info = new("VkFenceCreateInfo", keep, sType=VK_STRUCTURE_TYPE_FENCE_CREATE_INFO)
    fence = ffi.new("VkFence *")
    check(lib.vkCreateFence(device, info, ffi.NULL, fence), "vkCreateFence")
    return fence[0]


def buffer_device_address(device: Any, buffer: Any) -> int:
    """vkGetBufferDeviceAddress through the raw function: the binding's wrapper returns its input
    struct instead of the address."""
    keep: list[Any] = []
    info = new("VkBufferDeviceAddressInfo", keep,
               sType=VK_STRUCTURE_TYPE_BUFFER_DEVICE_ADDRESS_INFO, buffer=buffer)
    return int(lib.vkGetBufferDeviceAddress(device, info))

