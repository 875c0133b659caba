"""Himalaya runtime: read cooked `.hscene` files and (optionally) put them on a Vulkan device.

`runtime.open` and the vertex-layout helpers never import Vulkan; the GPU side (`runtime.device`
and the modules it uses) is imported on first use of `runtime.Device`. Every name here is
imported on first use: a program that only needs `runtime.files` (the cooker's command line
starting up) does not pay for numpy and the scene reader.
"""

from __future__ import annotations

from typing import Any

_CULLING = ("cull", "draw_groups", "extract_frustum")
_SCENE = ("Scene", "SceneFormatError", "VertexAttribute", "VertexBinding",
          "attribute_descriptions", "binding_description", "open")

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
    # Plain import statements, so the architecture test sees each edge this package has.
    if name == "format":  # `from . import format` here would ask this function again
        import runtime.format as value
    elif name in _CULLING:
        from . import culling

        value = getattr(culling, name)
    elif name in _SCENE:
        from . import scene

        value = getattr(scene, name)
    elif name in ("Device", "DeviceError"):  # the Vulkan side is heavy and optional
        from . import device

        value = getattr(device, name)
    elif name == "GpuScene":
        from . import resources

        value = resources.GpuScene
    else:
        raise AttributeError(f"module 'runtime' has no attribute {name!r}")
    globals()[name] = value
    return value
