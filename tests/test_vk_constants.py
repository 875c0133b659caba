"""runtime.vk's constants equal the Vulkan headers' values, and the binding's Python layer is
still wrong where the runtime says it is (so the corrections are still needed, and only there)."""

from __future__ import annotations

import pytest

vulkan = pytest.importorskip("vulkan")

from runtime import vk  # noqa: E402


def _header_value(name: str) -> int | None:
    """The value from the binding's cffi declarations, which are generated from the headers."""
    try:
        return int(getattr(vk.lib, name))
    except (AttributeError, TypeError):
        return None


# Header #defines that are not enumerators, so cffi has no value for them: (name, header text).
_DEFINES = {"VK_SHADER_UNUSED_KHR": (~0) & 0xFFFFFFFF}  # (~0U)


@pytest.mark.parametrize("name", sorted(k for k in vk.constants()
                                        if not k.startswith("VK_API_VERSION")
                                        and k not in _DEFINES))
def test_constant_matches_the_vulkan_headers(name: str) -> None:
    expected = _header_value(name)
    assert expected is not None, f"{name} is not declared by the headers"
    assert vk.constants()[name] == expected


def test_defines_match_the_vulkan_headers() -> None:
    for name, value in _DEFINES.items():
        assert vk.constants()[name] == value


def test_api_version_follows_vk_make_api_version() -> None:
    assert vk.VK_API_VERSION_1_2 == 4202496
    assert vk.VK_MAKE_API_VERSION(0, 1, 3, 0) == 4206592


@pytest.mark.parametrize("name", vk.KNOWN_WRONG_IN_BINDING)
def test_binding_python_constant_is_still_wrong(name: str) -> None:
    assert getattr(vulkan, name) != vk.constants()[name]


@pytest.mark.parametrize("name", vk.MISSING_IN_BINDING)
def test_binding_python_constant_is_still_missing(name: str) -> None:
    assert getattr(vulkan, name, None) is None


def test_error_results_are_negative_and_named() -> None:
    errors = {k: v for k, v in vk.constants().items() if k.startswith("VK_ERROR_")}
    assert errors and all(v < 0 for v in errors.values())
    assert vk.RESULT_NAMES[vk.VK_ERROR_OUT_OF_DEVICE_MEMORY] == "VK_ERROR_OUT_OF_DEVICE_MEMORY"
    assert "VK_ERROR_DEVICE_LOST" in str(vk.VulkanError("vkQueueSubmit", -4))


def test_struct_sizes_match_the_file_format() -> None:
    """The TLAS instance record is uploaded as stored: its size must match the Vulkan struct."""
    from runtime import format as fmt

    assert vk.ffi.sizeof("VkAccelerationStructureInstanceKHR") == fmt.TLAS_INSTANCE_DTYPE.itemsize
    assert vk.ffi.sizeof("VkAccelerationStructureBuildRangeInfoKHR") == 16
