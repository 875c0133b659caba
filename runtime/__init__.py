"""Himalaya runtime: read cooked `.hscene` files and (optionally) put them on a Vulkan device.

`runtime.open` and the vertex-layout helpers never import Vulkan; the GPU side (`runtime.device`
and the modules it uses) is imported on first use of `runtime.Device`.
"""

from __future__ import annotations

from typing import Any

from . import format
from .culling import cull, draw_groups, extract_frustum
from .scene import (
    Scene,
    SceneFormatError,
    VertexAttribute,
    VertexBinding,
    attribute_descriptions,
    binding_description,
    open,
)

__all__ = [
    "Scene",
    "SceneFormatError",
    "VertexAttribute",
    "VertexBinding",
    "attribute_descriptions",
    "binding_description",
    "cull",
    "draw_groups",
    "extract_frustum",
    "format",
    "open",
]


def __getattr__(name: str) -> Any:
    # The Vulkan side is heavy and optional: import it only when asked for.
    if name in ("Device", "DeviceError"):
        from . import device

        return getattr(device, name)
    if name == "GpuScene":
        from . import resources

        return resources.GpuScene
    raise AttributeError(f"module 'runtime' has no attribute {name!r}")
