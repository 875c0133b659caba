"""Device lifetime: the Vulkan instance, the physical and logical device, memory, submissions.

`Device` picks a physical device that has everything the renderer needs (acceleration
structures, deferred host operations, the ray tracing pipeline, buffer device addresses), or
raises `DeviceError` naming what is missing on each device it saw. It owns the memory types,
buffers, a pool of transient build buffers and the one command buffer every submission uses.
`Device.load(scene)` hands the scene to the acceleration-structure build (`runtime.accel`) and
returns its `GpuScene`, whose `trace` goes through this device's ray tracing pipeline
(`runtime.rt_pipeline`, created on first use); both receive the device, neither imports it.

Invariants:

* Only `runtime.vk` is used to reach Vulkan (header-checked constants, raw cffi calls).
* Every buffer has its own VkDeviceMemory allocated with DEVICE_ADDRESS; buffers the host writes
  are placed in DEVICE_LOCAL|HOST_VISIBLE memory when the device has it (lavapipe: its only type;
  NVIDIA: resizable BAR), else in host memory with a staging copy into device-local memory.
  Buffers the host reads back prefer HOST_CACHED memory (reads of write-combined memory crawl).
* Every command buffer is submitted and waited for before its resources are freed.
* Transient buffers (build scratch, the build storage compaction empties) belong to the Device,
  not to a scene: a load reuses them only after the previous load's submissions were waited for,
  and `release_transient` / `close` free them. A scene that keeps one takes it out of the pool.
* With ``validation=True`` (or HIMALAYA_VALIDATION=1) the Khronos validation layer is enabled and
  every warning or error message it sends is kept in `Device.messages`.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from . import accel, rt_pipeline, vk
from .resources import Buffer, GpuScene
from .scene import Scene
from .staging import StagingRing
from .tlas_patch import TlasPatch

ENV_DEVICE = "HIMALAYA_DEVICE"
ENV_VALIDATION = "HIMALAYA_VALIDATION"
REQUIRED_EXTENSIONS = (
    vk.VK_KHR_ACCELERATION_STRUCTURE_EXTENSION_NAME,
    vk.VK_KHR_DEFERRED_HOST_OPERATIONS_EXTENSION_NAME,
    vk.VK_KHR_RAY_TRACING_PIPELINE_EXTENSION_NAME,
)
PREFERENCES = ("auto", "lavapipe", "gpu")


@dataclass
class Submission:
    """A command buffer submitted by `Device.submit_async`, and its fence."""

    cmd: Any
    fence: Any
    submitted_at: float = 0.0
    pending: bool = False


class DeviceError(RuntimeError):
    """No Vulkan device qualifies, or the Vulkan loader itself is missing."""


@dataclass(frozen=True)
class DeviceInfo:
    """What the build and the trace pipeline need to know of the chosen physical device: its
    identity and the limits they size their work by (alignments are at least 1)."""

    name: str
    device_type: int
    driver_id: int
    api_version: int
    ray_query: bool
    scratch_alignment: int
    max_geometry_count: int
    max_instance_count: int
    max_primitive_count: int
    shader_group_handle_size: int
    shader_group_base_alignment: int
    shader_group_handle_alignment: int
    max_ray_dispatch_invocation_count: int
    max_compute_work_group_count: tuple[int, int, int]

    @property
    def is_lavapipe(self) -> bool:
        return (self.driver_id == vk.VK_DRIVER_ID_MESA_LLVMPIPE
                or "llvmpipe" in self.name.lower())


@dataclass
class _Candidate:
    handle: Any
    name: str
    device_type: int
    driver_id: int
    api_version: int
    missing: list[str]
    queue_family: int
    ray_query: bool


class Device:
    """A logical Vulkan device with ray tracing, one compute-capable queue and a command pool.

    `prefer`: "auto" (a GPU when one qualifies, else lavapipe), "lavapipe" or "gpu"; the
    HIMALAYA_DEVICE environment variable overrides it, so a test or a user picks the device
    without touching code.
    """

    def __init__(self, prefer: str = "auto", *, validation: bool | None = None) -> None:
        prefer = os.environ.get(ENV_DEVICE, prefer).strip().lower() or "auto"
        if prefer not in PREFERENCES:
            raise DeviceError(f"unknown device preference {prefer!r} (from {ENV_DEVICE} or "
                              f"prefer=): expected one of {', '.join(PREFERENCES)}")
        if validation is None:
            validation = os.environ.get(ENV_VALIDATION, "") not in ("", "0")
        self.prefer = prefer
        self.messages: list[str] = []
        self._keep: list[Any] = []
        self._closed = False
        self._scenes: list[GpuScene] = []
        self._pipeline: rt_pipeline.TracePipeline | None = None
        self._patch: TlasPatch | None = None
        self.timings: dict[str, float] = {}
        self.counters: dict[str, float] = {"alloc_s": 0.0, "allocs": 0, "free_s": 0.0,
                                           "frees": 0}
        """Cumulative buffer allocation / free wall time and counts: a load's stats report its
        share, because on NVIDIA allocating hundreds of MiB costs as much as a BLAS build."""
        self._transient: dict[str, tuple[int, Buffer]] = {}
        self._ring: StagingRing | None = None
        self.queue_lock = threading.Lock()
        """Held around every vkQueueSubmit: upload workers submit their copies on this queue
        while the loading thread submits its builds (a queue is externally synchronized)."""
        t0 = time.perf_counter()
        self._create_instance(validation)
        self.timings["instance_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        try:
            self._create_device()
        except BaseException:
            self._destroy_instance()
            raise
        self.timings["device_s"] = time.perf_counter() - t1

    # --- instance ---------------------------------------------------------------------------
    def _create_instance(self, validation: bool) -> None:
        try:
            lib = vk.lib
            lib.vkEnumerateInstanceVersion  # noqa: B018 - resolves the loader symbol
        except (OSError, AttributeError) as exc:  # pragma: no cover - no loader at all
            raise DeviceError(f"the Vulkan loader (libvulkan.so.1) is missing: {exc}") from None
        keep = self._keep
        layers: list[str] = []
        extensions: list[str] = []
        self.validation = False
        if validation:
            if vk.VALIDATION_LAYER_NAME not in _instance_layers():
                raise DeviceError(f"validation requested but {vk.VALIDATION_LAYER_NAME} is not "
                                  "installed (Debian: vulkan-validationlayers)")
            layers.append(vk.VALIDATION_LAYER_NAME)
            extensions.append(vk.VK_EXT_DEBUG_UTILS_EXTENSION_NAME)
            self.validation = True
        app = vk.new("VkApplicationInfo", keep, sType=vk.VK_STRUCTURE_TYPE_APPLICATION_INFO,
                     pApplicationName="himalaya-runtime", applicationVersion=1,
                     pEngineName="himalaya", engineVersion=1, apiVersion=vk.VK_API_VERSION_1_2)
        messenger_info = None
        if self.validation:
            self._callback = vk.ffi.callback("PFN_vkDebugUtilsMessengerCallbackEXT",
                                             self._on_message)
            messenger_info = vk.new(
                "VkDebugUtilsMessengerCreateInfoEXT", keep,
                sType=vk.VK_STRUCTURE_TYPE_DEBUG_UTILS_MESSENGER_CREATE_INFO_EXT,
                messageSeverity=(vk.VK_DEBUG_UTILS_MESSAGE_SEVERITY_WARNING_BIT_EXT
                                 | vk.VK_DEBUG_UTILS_MESSAGE_SEVERITY_ERROR_BIT_EXT),
                messageType=(vk.VK_DEBUG_UTILS_MESSAGE_TYPE_GENERAL_BIT_EXT
                             | vk.VK_DEBUG_UTILS_MESSAGE_TYPE_VALIDATION_BIT_EXT
                             | vk.VK_DEBUG_UTILS_MESSAGE_TYPE_PERFORMANCE_BIT_EXT),
                pfnUserCallback=self._callback)
        info = vk.new("VkInstanceCreateInfo", keep, sType=vk.VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO,
                      pNext=messenger_info if messenger_info is not None else vk.ffi.NULL,
                      pApplicationInfo=app,
                      enabledLayerCount=len(layers), ppEnabledLayerNames=vk.strings(layers, keep),
                      enabledExtensionCount=len(extensions),
                      ppEnabledExtensionNames=vk.strings(extensions, keep))
        out = vk.ffi.new("VkInstance *")
        result = vk.lib.vkCreateInstance(info, vk.ffi.NULL, out)
        if result < 0:
            raise DeviceError(f"vkCreateInstance failed: {vk.RESULT_NAMES.get(result, result)}")
        self.instance = out[0]
        self._messenger = None
        if self.validation:
            create = vk.instance_proc(self.instance, "vkCreateDebugUtilsMessengerEXT")
            m = vk.ffi.new("VkDebugUtilsMessengerEXT *")
            vk.check(create(self.instance, messenger_info, vk.ffi.NULL, m),
                     "vkCreateDebugUtilsMessengerEXT")
            self._messenger = m[0]

    def _on_message(self, severity: int, types: int, data: Any, user: Any) -> int:
        text = vk.ffi.string(data.pMessage).decode("utf-8", "replace") if data.pMessage else ""
        self.messages.append(text)
        return 0

    def _destroy_instance(self) -> None:
        if self._messenger is not None:
            destroy = vk.instance_proc(self.instance, "vkDestroyDebugUtilsMessengerEXT")
            destroy(self.instance, self._messenger, vk.ffi.NULL)
            self._messenger = None
        vk.lib.vkDestroyInstance(self.instance, vk.ffi.NULL)

    # --- physical + logical device ---------------------------------------------------------
    def _candidates(self) -> list[_Candidate]:
        count = vk.ffi.new("uint32_t *")
        vk.check(vk.lib.vkEnumeratePhysicalDevices(self.instance, count, vk.ffi.NULL),
                 "vkEnumeratePhysicalDevices")
        handles = vk.ffi.new("VkPhysicalDevice[]", max(count[0], 1))
        vk.check(vk.lib.vkEnumeratePhysicalDevices(self.instance, count, handles),
                 "vkEnumeratePhysicalDevices")
        out = []
        for i in range(count[0]):
            out.append(_inspect(handles[i]))
        return out

    def _create_device(self) -> None:
        candidates = self._candidates()
        qualified = [c for c in candidates if not c.missing]

        def is_cpu(c: _Candidate) -> bool:
            return (c.device_type == vk.VK_PHYSICAL_DEVICE_TYPE_CPU
                    or c.driver_id == vk.VK_DRIVER_ID_MESA_LLVMPIPE)

        if self.prefer == "lavapipe":
            pool = [c for c in qualified if is_cpu(c)]
        elif self.prefer == "gpu":
            pool = [c for c in qualified if not is_cpu(c)]
        else:
            rank = {vk.VK_PHYSICAL_DEVICE_TYPE_DISCRETE_GPU: 0,
                    vk.VK_PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU: 1,
                    vk.VK_PHYSICAL_DEVICE_TYPE_VIRTUAL_GPU: 2}
            pool = sorted(qualified, key=lambda c: 9 if is_cpu(c) else rank.get(c.device_type, 5))
        if not pool:
            seen = "; ".join(f"{c.name}: missing {', '.join(c.missing)}" if c.missing
                             else f"{c.name}: qualifies but is not a {self.prefer} device"
                             for c in candidates) or "no Vulkan physical device at all"
            raise DeviceError(f"no Vulkan device with ray tracing for prefer={self.prefer!r} "
                              f"({seen})")
        chosen = pool[0]
        self.physical = chosen.handle
        keep = self._keep
        prio = vk.ffi.new("float *", 1.0)
        keep.append(prio)
        queue_info = vk.new("VkDeviceQueueCreateInfo", keep,
                            sType=vk.VK_STRUCTURE_TYPE_DEVICE_QUEUE_CREATE_INFO,
                            queueFamilyIndex=chosen.queue_family, queueCount=1,
                            pQueuePriorities=prio)
        ray_query = vk.new("VkPhysicalDeviceRayQueryFeaturesKHR", keep,
                           sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_QUERY_FEATURES_KHR,
                           rayQuery=1)
        rt = vk.new("VkPhysicalDeviceRayTracingPipelineFeaturesKHR", keep,
                    sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_TRACING_PIPELINE_FEATURES_KHR,
                    pNext=ray_query if chosen.ray_query else vk.ffi.NULL, rayTracingPipeline=1)
        as_struct = vk.new(
            "VkPhysicalDeviceAccelerationStructureFeaturesKHR", keep,
            sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_ACCELERATION_STRUCTURE_FEATURES_KHR,
            pNext=rt, accelerationStructure=1)
        v12 = vk.new("VkPhysicalDeviceVulkan12Features", keep,
                     sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_1_2_FEATURES,
                     pNext=as_struct, bufferDeviceAddress=1)
        exts = list(REQUIRED_EXTENSIONS)
        if chosen.ray_query:
            exts.append(vk.VK_KHR_RAY_QUERY_EXTENSION_NAME)
        info = vk.new("VkDeviceCreateInfo", keep, sType=vk.VK_STRUCTURE_TYPE_DEVICE_CREATE_INFO,
                      pNext=v12, queueCreateInfoCount=1, pQueueCreateInfos=queue_info,
                      enabledExtensionCount=len(exts),
                      ppEnabledExtensionNames=vk.strings(exts, keep))
        out = vk.ffi.new("VkDevice *")
        result = vk.lib.vkCreateDevice(self.physical, info, vk.ffi.NULL, out)
        if result < 0:
            raise DeviceError(f"vkCreateDevice on {chosen.name} failed: "
                              f"{vk.RESULT_NAMES.get(result, result)}")
        self.device = out[0]
        self.procs = vk.DeviceProcs(self.device)
        q = vk.ffi.new("VkQueue *")
        vk.lib.vkGetDeviceQueue(self.device, chosen.queue_family, 0, q)
        self.queue = q[0]
        self.queue_family = chosen.queue_family
        self.info = _device_info(self.physical, chosen)
        self._memory_types = _memory_types(self.physical)
        self.command_pool = vk.create_command_pool(self.device, chosen.queue_family)
        self.cmd = vk.allocate_command_buffer(self.device, self.command_pool)
        self.fence = vk.create_fence(self.device)

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def has_device_local_memory(self) -> bool:
        return any(props & vk.VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT
                   for props, _ in self._memory_types)

    @property
    def has_separate_memory(self) -> bool:
        """Device-local memory apart from host memory (a discrete GPU): uploads then go by
        copy commands out of pinned host memory (`runtime.staging`). False on lavapipe and on
        integrated GPUs, where every memory type is host memory the host writes directly."""
        dl = vk.VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT
        hv = vk.VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT
        types = [props for props, _ in self._memory_types]
        return any(p & dl for p in types) and any(p & hv and not p & dl for p in types)

    def staging_ring(self) -> StagingRing:
        """The pinned staging slots uploads copy through, kept between loads (pinning host
        memory costs about as much as the copies it serves); freed by `release_transient`."""
        if self._ring is None:
            self._ring = StagingRing(self)
        return self._ring

    # --- memory -----------------------------------------------------------------------------
    def create_buffer(self, size: int, usage: int, *, host: str = "none",
                      device_address: bool = True) -> Buffer:
        """A buffer of `size` bytes (at least 16: Vulkan has no empty buffers).

        `host`: "none" (device-local if possible), "write" (mapped; device-local when the device
        can map it, for inputs the GPU reads many times), "read" (mapped, host-cached preferred,
        for results), "staging" (mapped host memory) or "pinned" (mapped host memory, not
        device-local, host-cached preferred: what the host fills, checks in place, and copy
        commands read).
        """
        t_alloc = time.perf_counter()
        size = max(int(size), 16)
        keep: list[Any] = []
        if device_address:
            usage |= vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT
        info = vk.new("VkBufferCreateInfo", keep, sType=vk.VK_STRUCTURE_TYPE_BUFFER_CREATE_INFO,
                      size=size, usage=usage, sharingMode=vk.VK_SHARING_MODE_EXCLUSIVE)
        out = vk.ffi.new("VkBuffer *")
        vk.check(vk.lib.vkCreateBuffer(self.device, info, vk.ffi.NULL, out), "vkCreateBuffer")
        handle = out[0]
        req = vk.ffi.new("VkMemoryRequirements *")
        vk.lib.vkGetBufferMemoryRequirements(self.device, handle, req)
        try:
            type_index, props = self._pick_memory(req.memoryTypeBits, host, req.size)
        except DeviceError:
            vk.lib.vkDestroyBuffer(self.device, handle, vk.ffi.NULL)
            raise
        flags = vk.new("VkMemoryAllocateFlagsInfo", keep,
                       sType=vk.VK_STRUCTURE_TYPE_MEMORY_ALLOCATE_FLAGS_INFO,
                       flags=vk.VK_MEMORY_ALLOCATE_DEVICE_ADDRESS_BIT)
        alloc = vk.new("VkMemoryAllocateInfo", keep,
                       sType=vk.VK_STRUCTURE_TYPE_MEMORY_ALLOCATE_INFO,
                       pNext=flags if device_address else vk.ffi.NULL,
                       allocationSize=req.size, memoryTypeIndex=type_index)
        mem = vk.ffi.new("VkDeviceMemory *")
        result = vk.lib.vkAllocateMemory(self.device, alloc, vk.ffi.NULL, mem)
        if result < 0:
            vk.lib.vkDestroyBuffer(self.device, handle, vk.ffi.NULL)
            raise vk.VulkanError(f"vkAllocateMemory({size} bytes)", result)
        vk.check(vk.lib.vkBindBufferMemory(self.device, handle, mem[0], 0), "vkBindBufferMemory")
        host_visible = bool(props & vk.VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT)
        buf = Buffer(handle=handle, memory=mem[0], size=size,
                     address=vk.buffer_device_address(self.device, handle) if device_address
                     else 0, host_visible=host_visible,
                     device_local=bool(props & vk.VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT),
                     host_cached=bool(props & vk.VK_MEMORY_PROPERTY_HOST_CACHED_BIT))
        if host_visible and host != "none":
            ptr = vk.ffi.new("void **")
            vk.check(vk.lib.vkMapMemory(self.device, buf.memory, 0, size, 0, ptr), "vkMapMemory")
            buf.mapped = vk.ffi.buffer(ptr[0], size)
            buf.pointer = vk.ffi.cast("char *", ptr[0])
        c = self.counters
        c["alloc_s"] += time.perf_counter() - t_alloc
        c["allocs"] += 1
        return buf

    def transient_buffer(self, role: str, size: int, usage: int) -> Buffer:
        """A device-local buffer of at least `size` bytes for `role`, kept for the next load.

        Why: build scratch and the storage that compaction copies out of are dead after a load,
        and allocating then freeing them per load (hundreds of MiB on NVIDIA) cost more wall time
        than the build itself. The caller must have waited for every earlier submission that used
        the buffer (`submit` always waits) and must barrier GPU-side reuse.
        """
        size = max(int(size), 16)
        held = self._transient.get(role)
        if held is not None:
            held_usage, buf = held
            if held_usage == usage and buf.size >= size:
                return buf
            del self._transient[role]
            self.destroy_buffer(buf)
        buf = self.create_buffer(size, usage)
        self._transient[role] = (usage, buf)
        return buf

    def take_transient(self, role: str) -> Buffer:
        """Remove `role`'s buffer from the pool: its contents now belong to a scene."""
        return self._transient.pop(role)[1]

    def release_transient(self) -> None:
        """Free every pooled buffer and the staging ring (the next load allocates afresh)."""
        vk.lib.vkDeviceWaitIdle(self.device)
        if self._ring is not None:
            self._ring.close()
            self._ring = None
        for _, buf in self._transient.values():
            self.destroy_buffer(buf)
        self._transient.clear()

    def _pick_memory(self, type_bits: int, host: str, size: int) -> tuple[int, int]:
        dl = vk.VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT
        hv = vk.VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT | vk.VK_MEMORY_PROPERTY_HOST_COHERENT_BIT
        hc = vk.VK_MEMORY_PROPERTY_HOST_CACHED_BIT
        # (required, avoided) in order of preference
        prefs = {
            "none": [(dl, 0), (0, 0)],
            "write": [(dl | hv, 0), (hv, 0)],
            "read": [(hv | hc, dl), (hv | hc, 0), (hv, 0)],
            "staging": [(hv, dl), (hv, 0)],
            "pinned": [(hv | hc, dl), (hv, dl), (hv | hc, 0), (hv, 0)],
        }[host]
        for required, avoided in prefs:
            for i, (props, heap_size) in enumerate(self._memory_types):
                if (type_bits >> i) & 1 and props & required == required \
                        and not props & avoided and size <= heap_size:
                    return i, props
        raise DeviceError(f"no memory type for a {size}-byte buffer ({host} access)")

    def destroy_buffer(self, buf: Buffer | None) -> None:
        if buf is None or buf.handle is None:
            return
        t_free = time.perf_counter()
        if buf.mapped is not None:
            vk.lib.vkUnmapMemory(self.device, buf.memory)
            buf.mapped = buf.pointer = None
        vk.lib.vkDestroyBuffer(self.device, buf.handle, vk.ffi.NULL)
        vk.lib.vkFreeMemory(self.device, buf.memory, vk.ffi.NULL)
        buf.handle = None
        self.counters["free_s"] += time.perf_counter() - t_free
        self.counters["frees"] += 1

    # --- commands ---------------------------------------------------------------------------
    def submit(self, record: Callable[[Any], None]) -> float:
        """Record into the device's command buffer, submit, wait; returns the wall seconds from
        submit to fence (the GPU's share of a phase)."""
        keep: list[Any] = []
        begin = vk.new("VkCommandBufferBeginInfo", keep,
                       sType=vk.VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO,
                       flags=vk.VK_COMMAND_BUFFER_USAGE_ONE_TIME_SUBMIT_BIT)
        vk.check(vk.lib.vkResetCommandBuffer(self.cmd, 0), "vkResetCommandBuffer")
        vk.check(vk.lib.vkBeginCommandBuffer(self.cmd, begin), "vkBeginCommandBuffer")
        record(self.cmd)
        vk.check(vk.lib.vkEndCommandBuffer(self.cmd), "vkEndCommandBuffer")
        cmds = vk.ffi.new("VkCommandBuffer[]", [self.cmd])
        fences = vk.ffi.new("VkFence[]", [self.fence])
        submit = vk.new("VkSubmitInfo", keep, sType=vk.VK_STRUCTURE_TYPE_SUBMIT_INFO,
                        commandBufferCount=1, pCommandBuffers=cmds)
        t0 = time.perf_counter()
        with self.queue_lock:
            vk.check(vk.lib.vkQueueSubmit(self.queue, 1, submit, self.fence), "vkQueueSubmit")
        vk.check(vk.lib.vkWaitForFences(self.device, 1, fences, 1, 2**63 - 1), "vkWaitForFences")
        elapsed = time.perf_counter() - t0
        vk.check(vk.lib.vkResetFences(self.device, 1, fences), "vkResetFences")
        return elapsed

    def submit_async(self, record: Callable[[Any], None]) -> Submission:
        """Record into a command buffer of its own and submit it, without waiting: the caller
        goes on (queueing the next build while copies land) and ends it with `finish`."""
        keep: list[Any] = []
        cmd = vk.ffi.new("VkCommandBuffer[]", [vk.allocate_command_buffer(self.device,
                                                                         self.command_pool)])
        fence = vk.ffi.new("VkFence[]", [vk.create_fence(self.device)])
        sub = Submission(cmd=cmd, fence=fence)
        try:
            begin = vk.new("VkCommandBufferBeginInfo", keep,
                           sType=vk.VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO,
                           flags=vk.VK_COMMAND_BUFFER_USAGE_ONE_TIME_SUBMIT_BIT)
            vk.check(vk.lib.vkBeginCommandBuffer(cmd[0], begin), "vkBeginCommandBuffer")
            record(cmd[0])
            vk.check(vk.lib.vkEndCommandBuffer(cmd[0]), "vkEndCommandBuffer")
            info = vk.new("VkSubmitInfo", keep, sType=vk.VK_STRUCTURE_TYPE_SUBMIT_INFO,
                          commandBufferCount=1, pCommandBuffers=cmd)
            sub.submitted_at = time.perf_counter()
            with self.queue_lock:
                vk.check(vk.lib.vkQueueSubmit(self.queue, 1, info, fence[0]), "vkQueueSubmit")
            sub.pending = True
        except BaseException:
            self.finish([sub])
            raise
        return sub

    def finish(self, submissions: list[Submission]) -> float:
        """Wait for `submissions` (from `submit_async`) and free their command buffers and
        fences; returns the seconds from the first submit to the moment the last was seen
        done (0 without any)."""
        t_first = min((s.submitted_at for s in submissions if s.pending), default=None)
        for s in submissions:
            if s.pending:
                vk.check(vk.lib.vkWaitForFences(self.device, 1, s.fence, 1, 2**63 - 1),
                         "vkWaitForFences")
                s.pending = False
        done = time.perf_counter()
        for s in submissions:
            vk.lib.vkDestroyFence(self.device, s.fence[0], vk.ffi.NULL)
            vk.lib.vkFreeCommandBuffers(self.device, self.command_pool, 1, s.cmd)
        submissions.clear()
        return done - t_first if t_first is not None else 0.0

    def barrier(self, cmd: Any, src_stage: int, src_access: int, dst_stage: int,
                dst_access: int) -> None:
        keep: list[Any] = []
        mb = vk.new("VkMemoryBarrier", keep, sType=vk.VK_STRUCTURE_TYPE_MEMORY_BARRIER,
                    srcAccessMask=src_access, dstAccessMask=dst_access)
        vk.lib.vkCmdPipelineBarrier(cmd, src_stage, dst_stage, 0, 1, mb, 0, vk.ffi.NULL, 0,
                                    vk.ffi.NULL)

    # --- scenes -----------------------------------------------------------------------------
    def load(self, scene: Scene, **options: Any) -> GpuScene:
        """Upload `scene`, build every BLAS and the TLAS, and return the loaded `GpuScene`.

        Options (see `runtime.accel.BuildOptions`): ``fast_build`` (PREFER_FAST_BUILD instead of
        PREFER_FAST_TRACE), ``compact`` (default True), ``scratch_budget`` (bytes, default
        256 MiB), ``upload_threads`` (0: a few per core), ``upload`` ("auto", "dma" or
        "mapped": how the bytes reach device memory). Whatever the scene, every table, index
        and vertex it uploads is checked as it is copied (`runtime.upload`), in memory only
        this process writes, before the device reads it.
        """
        if self._closed:
            raise DeviceError("device is closed")
        gpu = accel.load(self, scene, accel.BuildOptions(**options))
        self._scenes.append(gpu)
        return gpu

    def tlas_patch(self) -> TlasPatch:
        """The TLAS patch compute pipeline, created on first use (a DMA load's phase 4)."""
        if self._patch is None:
            self._patch = TlasPatch(self)
        return self._patch

    def trace_pipeline(self) -> rt_pipeline.TracePipeline:
        """The ray tracing pipeline, created on first use and shared by this device's scenes."""
        if self._pipeline is None:
            self._pipeline = rt_pipeline.TracePipeline(self)
        return self._pipeline

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        vk.lib.vkDeviceWaitIdle(self.device)
        for s in self._scenes:
            s.close()
        self.release_transient()
        if self._pipeline is not None:
            self._pipeline.close()
        if self._patch is not None:
            self._patch.close()
        vk.lib.vkDestroyFence(self.device, self.fence, vk.ffi.NULL)
        vk.lib.vkDestroyCommandPool(self.device, self.command_pool, vk.ffi.NULL)
        vk.lib.vkDestroyDevice(self.device, vk.ffi.NULL)
        self._destroy_instance()

    def __enter__(self) -> Device:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- helpers over physical devices --------------------------------------------------------

def _instance_layers() -> set[str]:
    count = vk.ffi.new("uint32_t *")
    vk.check(vk.lib.vkEnumerateInstanceLayerProperties(count, vk.ffi.NULL),
             "vkEnumerateInstanceLayerProperties")
    props = vk.ffi.new("VkLayerProperties[]", max(count[0], 1))
    vk.check(vk.lib.vkEnumerateInstanceLayerProperties(count, props),
             "vkEnumerateInstanceLayerProperties")
    return {vk.ffi.string(props[i].layerName).decode() for i in range(count[0])}


def _device_extensions(phys: Any) -> set[str]:
    count = vk.ffi.new("uint32_t *")
    vk.check(vk.lib.vkEnumerateDeviceExtensionProperties(phys, vk.ffi.NULL, count, vk.ffi.NULL),
             "vkEnumerateDeviceExtensionProperties")
    props = vk.ffi.new("VkExtensionProperties[]", max(count[0], 1))
    vk.check(vk.lib.vkEnumerateDeviceExtensionProperties(phys, vk.ffi.NULL, count, props),
             "vkEnumerateDeviceExtensionProperties")
    return {vk.ffi.string(props[i].extensionName).decode() for i in range(count[0])}


def _inspect(phys: Any) -> _Candidate:
    keep: list[Any] = []
    driver = vk.new("VkPhysicalDeviceDriverProperties", keep,
                    sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_DRIVER_PROPERTIES)
    props2 = vk.new("VkPhysicalDeviceProperties2", keep,
                    sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_PROPERTIES_2, pNext=driver)
    vk.lib.vkGetPhysicalDeviceProperties2(phys, props2)
    p = props2.properties
    name = vk.ffi.string(p.deviceName).decode("utf-8", "replace")
    missing: list[str] = []
    if p.apiVersion < vk.VK_API_VERSION_1_2:
        missing.append("Vulkan 1.2")
    exts = _device_extensions(phys)
    missing += [e for e in REQUIRED_EXTENSIONS if e not in exts]
    ray_query = vk.VK_KHR_RAY_QUERY_EXTENSION_NAME in exts
    if not missing:
        rt = vk.new("VkPhysicalDeviceRayTracingPipelineFeaturesKHR", keep,
                    sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_TRACING_PIPELINE_FEATURES_KHR)
        as_struct = vk.new(
            "VkPhysicalDeviceAccelerationStructureFeaturesKHR", keep,
            sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_ACCELERATION_STRUCTURE_FEATURES_KHR,
            pNext=rt)
        v12 = vk.new("VkPhysicalDeviceVulkan12Features", keep,
                     sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_1_2_FEATURES,
                     pNext=as_struct)
        f2 = vk.new("VkPhysicalDeviceFeatures2", keep,
                    sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_FEATURES_2, pNext=v12)
        vk.lib.vkGetPhysicalDeviceFeatures2(phys, f2)
        if not v12.bufferDeviceAddress:
            missing.append("bufferDeviceAddress feature")
        if not as_struct.accelerationStructure:
            missing.append("accelerationStructure feature")
        if not rt.rayTracingPipeline:
            missing.append("rayTracingPipeline feature")
    count = vk.ffi.new("uint32_t *")
    vk.lib.vkGetPhysicalDeviceQueueFamilyProperties(phys, count, vk.ffi.NULL)
    qprops = vk.ffi.new("VkQueueFamilyProperties[]", max(count[0], 1))
    vk.lib.vkGetPhysicalDeviceQueueFamilyProperties(phys, count, qprops)
    family = next((i for i in range(count[0])
                   if qprops[i].queueFlags & vk.VK_QUEUE_COMPUTE_BIT), -1)
    if family < 0:
        missing.append("a compute queue")
    return _Candidate(handle=phys, name=name, device_type=int(p.deviceType),
                      driver_id=int(driver.driverID), api_version=int(p.apiVersion),
                      missing=missing, queue_family=family, ray_query=ray_query)


def _device_info(phys: Any, c: _Candidate) -> DeviceInfo:
    keep: list[Any] = []
    rt = vk.new("VkPhysicalDeviceRayTracingPipelinePropertiesKHR", keep,
                sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_RAY_TRACING_PIPELINE_PROPERTIES_KHR)
    as_struct = vk.new(
        "VkPhysicalDeviceAccelerationStructurePropertiesKHR", keep,
        sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_ACCELERATION_STRUCTURE_PROPERTIES_KHR,
        pNext=rt)
    props2 = vk.new("VkPhysicalDeviceProperties2", keep,
                    sType=vk.VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_PROPERTIES_2, pNext=as_struct)
    vk.lib.vkGetPhysicalDeviceProperties2(phys, props2)
    limits = props2.properties.limits
    return DeviceInfo(
        name=c.name, device_type=c.device_type, driver_id=c.driver_id, api_version=c.api_version,
        ray_query=c.ray_query,
        scratch_alignment=max(int(as_struct.minAccelerationStructureScratchOffsetAlignment), 1),
        max_geometry_count=int(as_struct.maxGeometryCount),
        max_instance_count=int(as_struct.maxInstanceCount),
        max_primitive_count=int(as_struct.maxPrimitiveCount),
        shader_group_handle_size=int(rt.shaderGroupHandleSize),
        shader_group_base_alignment=max(int(rt.shaderGroupBaseAlignment), 1),
        shader_group_handle_alignment=max(int(rt.shaderGroupHandleAlignment), 1),
        max_ray_dispatch_invocation_count=int(rt.maxRayDispatchInvocationCount),
        max_compute_work_group_count=tuple(int(limits.maxComputeWorkGroupCount[i])
                                           for i in range(3)))


def _memory_types(phys: Any) -> list[tuple[int, int]]:
    """(property flags, heap size) of each memory type."""
    mp = vk.ffi.new("VkPhysicalDeviceMemoryProperties *")
    vk.lib.vkGetPhysicalDeviceMemoryProperties(phys, mp)
    return [(int(mp.memoryTypes[i].propertyFlags),
             int(mp.memoryHeaps[mp.memoryTypes[i].heapIndex].size))
            for i in range(mp.memoryTypeCount)]
