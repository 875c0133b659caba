"""KHR_texture_transform: which UV sets a material's textures read, through which transform.

Why a stage of its own: the extension changes the space a normal map is sampled in, and the
tangents must be generated in that space (a normal map baked against rotated or mirrored UVs
is read with those UVs). The extension defines the sampled coordinate as

    sample = T(offset) @ R(rotation) @ S(scale) @ (u, v, 1)

with R's columns (cos, -sin) and (sin, cos): u' = sx*u*cos + sy*v*sin + ox,
v' = -sx*u*sin + sy*v*cos + oy. Positive axis scales and offsets keep every tangent's
direction; a rotation turns the tangent frame, a negative scale mirrors it (and flips the
bitangent sign, w).

Policy, per material and UV set:
* baked: every texture of the material that reads the set carries the same non-identity
  transform (gltfpack writes exactly this to undo its UV quantization) and no `texCoord`
  override: the set is stored transformed, so a renderer without the extension samples
  correctly, and the tangents come from the stored set;
* unbaked: textures reading the set disagree (or one overrides `texCoord`): the set is stored
  as authored, tangents are generated from the normal texture's transformed coordinates, and
  the material is reported (W_TEXTURE_TRANSFORM_UNBAKED).
Tangents are generated from the stored set where the transform keeps every direction (no
rotation, scales > 0: gltfpack's dequantization), bit for bit what the set alone gives, and
from the set under the transform's linear part R @ S where it turns or mirrors the frame.
A material without the extension plans nothing: its cook is unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import Code
from .gltf_io import Document, json_number

EXTENSION = "KHR_texture_transform"
_CORE_TEXTURES = (("pbrMetallicRoughness", "baseColorTexture"),
                  ("pbrMetallicRoughness", "metallicRoughnessTexture"),
                  (None, "normalTexture"), (None, "occlusionTexture"), (None, "emissiveTexture"))
_MAX_SET = 1  # the cooked vertex stores uv0 and uv1
_MAX_TEXCOORD = 0x7FFFFFFF


@dataclass(frozen=True)
class UvTransform:
    """One texture's transform as the extension defines it (float64, from JSON numbers)."""

    offset: tuple[float, float] = (0.0, 0.0)
    rotation: float = 0.0
    scale: tuple[float, float] = (1.0, 1.0)

    @property
    def identity(self) -> bool:
        return self.offset == (0.0, 0.0) and self.rotation == 0.0 and self.scale == (1.0, 1.0)

    def matrix(self) -> np.ndarray:
        """(2, 3) float64: the affine map T @ R @ S on (u, v, 1)."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        sx, sy = self.scale
        return np.array([[sx * c, sy * s, self.offset[0]],
                         [-sx * s, sy * c, self.offset[1]]], dtype=np.float64)

    @property
    def keeps_tangents(self) -> bool:
        """No rotation and both scales > 0: every tangent direction and sign is unchanged."""
        return self.rotation == 0.0 and self.scale[0] > 0.0 and self.scale[1] > 0.0

    def tangent_uvs(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) float32 coordinates under R @ S only: the same tangent frames as the full
        transform (an offset changes no derivative) without the rounding a far offset adds."""
        out = uv.astype(np.float64) @ self.matrix()[:, :2].T
        return out.astype(np.float32)

    def apply(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) float32 coordinates mapped in float64, rounded once to float32."""
        m = self.matrix()
        out = uv.astype(np.float64) @ m[:, :2].T + m[:, 2]
        return out.astype(np.float32)

    def as_metadata(self) -> dict[str, Any]:
        return {"offset": list(self.offset), "rotation": self.rotation,
                "scale": list(self.scale)}


@dataclass(frozen=True)
class TextureRead:
    """How one texture of a material is sampled."""

    slot: str  # "normalTexture", "pbrMetallicRoughness/baseColorTexture", ...
    uv_set: int  # the set sampled (the extension's texCoord override, else texCoord)
    transform: UvTransform  # identity without the extension
    overridden: bool  # the extension's texCoord differs from the textureInfo's


@dataclass(frozen=True)
class UvPlan:
    """What the vertex stage does to one material's UVs (the default plan does nothing)."""

    bake: tuple[UvTransform | None, UvTransform | None] = (None, None)
    """Per stored set (uv0, uv1): the transform baked into it, None to keep it as authored."""
    normal_set: int = 0
    """The set the normal texture samples (the extension's texCoord override included)."""
    normal_transform: UvTransform | None = None
    """The normal texture's transform where its set is not baked: tangents are generated from
    the transformed coordinates while the set is stored as authored. None: the stored set is
    the normal map's space (no transform, or a baked one)."""

    @property
    def changes_uvs(self) -> bool:
        return any(t is not None for t in self.bake)


@dataclass
class TextureTransformStats:
    """Per material: what was baked, and where the extension could not be baked (a warning)."""

    baked: list[dict[str, Any]] = field(default_factory=list)
    unbaked: list[dict[str, Any]] = field(default_factory=list)

    def as_metadata(self) -> dict[str, Any]:
        """The metadata's record, empty without the extension (the file's bytes stay)."""
        out: dict[str, Any] = {}
        if self.baked:
            out["baked"] = self.baked
        if self.unbaked:
            out["unbaked"] = self.unbaked
        return out


def plan_material(doc: Document, index: int, stats: TextureTransformStats) -> UvPlan:
    """Material `index`'s UV plan, its transforms checked (E_SCHEMA naming the property)."""
    materials = doc.raw_json.get("materials")
    material = materials[index] if isinstance(materials, list) else None
    if not isinstance(material, dict):
        return UvPlan()
    reads = _texture_reads(doc, f"/materials/{index}", material)
    normal = next((r for r in reads if r.slot == "normalTexture"), None)
    normal_set = normal.uv_set if normal is not None else 0
    if not any(not r.transform.identity or r.overridden for r in reads):
        return UvPlan(normal_set=normal_set)
    bake: list[UvTransform | None] = [None, None]
    disagree: list[int] = []
    for uv_set in range(_MAX_SET + 1):
        on_set = [r for r in reads if r.uv_set == uv_set]
        if not on_set or all(r.transform.identity and not r.overridden for r in on_set):
            continue
        first = on_set[0].transform
        if all(r.transform == first and not r.overridden for r in on_set):
            bake[uv_set] = first
            stats.baked.append({"material": index, "uv_set": uv_set, **first.as_metadata()})
        else:
            disagree.append(uv_set)
    normal_transform = None
    if normal is not None and normal_set <= _MAX_SET and bake[normal_set] is None \
            and not normal.transform.identity:
        normal_transform = normal.transform
    if disagree:
        name = material.get("name")
        stats.unbaked.append({"material": index, **({"name": name} if isinstance(name, str)
                                                     else {}), "uv_sets": disagree})
    return UvPlan(bake=(bake[0], bake[1]), normal_set=normal_set,
                  normal_transform=normal_transform)


def _texture_reads(doc: Document, ptr: str, material: dict[str, Any]) -> list[TextureRead]:
    """Every textureInfo of the material: the core five, then those of material extensions
    (clearcoat, sheen, ...: any `...Texture` object with an index), in a stable order."""
    found: list[tuple[str, dict[str, Any]]] = []
    for parent, key in _CORE_TEXTURES:
        holder = material.get(parent) if parent else material
        info = holder.get(key) if isinstance(holder, dict) else None
        if isinstance(info, dict):
            found.append((f"{parent}/{key}" if parent else key, info))
    exts = material.get("extensions")
    for ext_name, ext in sorted(exts.items()) if isinstance(exts, dict) else ():
        if not isinstance(ext, dict):
            continue
        for key, info in sorted(ext.items()):
            if key.endswith("Texture") and isinstance(info, dict) and "index" in info:
                found.append((f"extensions/{ext_name}/{key}", info))
    return [_texture_read(doc, f"{ptr}/{slot}", slot, info) for slot, info in found]


def _texture_read(doc: Document, ptr: str, slot: str, info: dict[str, Any]) -> TextureRead:
    texcoord = _texcoord(doc, info.get("texCoord", 0), f"{ptr}/texCoord")
    exts = info.get("extensions")
    ext = exts.get(EXTENSION) if isinstance(exts, dict) else None
    if ext is None:
        return TextureRead(slot, texcoord, UvTransform(), False)
    eptr = f"{ptr}/extensions/{EXTENSION}"
    if not isinstance(ext, dict):
        raise doc.error(Code.SCHEMA, eptr, "must be an object")
    offset = _pair(doc, ext.get("offset", [0.0, 0.0]), f"{eptr}/offset")
    scale = _pair(doc, ext.get("scale", [1.0, 1.0]), f"{eptr}/scale")
    rotation = json_number(doc, ext.get("rotation", 0.0), f"{eptr}/rotation")
    override = ext.get("texCoord")
    uv_set = texcoord if override is None else _texcoord(doc, override, f"{eptr}/texCoord")
    return TextureRead(slot, uv_set, UvTransform(offset, float(rotation), scale),
                       uv_set != texcoord)


def _texcoord(doc: Document, value: object, ptr: str) -> int:
    if type(value) is not int or not 0 <= value <= _MAX_TEXCOORD:
        raise doc.error(Code.SCHEMA, ptr, f"must be an integer in [0, {_MAX_TEXCOORD}] (the "
                        f"material table's int32 field), got {value!r}")
    return value


def _pair(doc: Document, value: object, ptr: str) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise doc.error(Code.SCHEMA, ptr, "must be an array of 2 numbers")
    a, b = (float(json_number(doc, v, f"{ptr}/{k}")) for k, v in enumerate(value))
    return (a + 0.0, b + 0.0)  # -0.0 is the identity's 0.0
