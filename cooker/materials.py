"""Materials: the glTF materials as the file's material table, and what the vertex stage needs.

Why a stage: a material decides three things the cooked scene depends on, and each is checked
here with a coded error naming the material: its alpha mode (OPAQUE geometry skips any-hit
shaders, MASK and BLEND do not; with MASK's cutoff), whether it is double-sided (a TLAS instance
whose geometries all are disables facing culling), and which UV set its normal texture reads
(the set tangents are generated from). A triangle primitive without a material uses the glTF
spec's default material, appended after the file's own only when some primitive needs it.
Names are stored UTF-8, NULs removed, truncated on a character boundary to the fixed field.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pygltflib import NormalMaterialTexture

from runtime import format as fmt

from .errors import Code
from .gltf_io import Document, json_number
from .ingest import SourcePrimitive
from .texture_transform import TextureTransformStats, UvPlan, plan_material

_ALPHA_MODES = {"OPAQUE": fmt.AlphaMode.OPAQUE, "MASK": fmt.AlphaMode.MASK,
                "BLEND": fmt.AlphaMode.BLEND}
_DEFAULT_CUTOFF = 0.5  # glTF's alphaCutoff default
_MAX_TEXCOORD = int(np.iinfo(fmt.MATERIAL_DTYPE["normal_texcoord"]).max)


@dataclass(frozen=True)
class MaterialInfo:
    """What the vertex stage needs to know of a primitive's material."""

    has_normal_texture: bool = False
    normal_texcoord: int = 0
    uv: UvPlan = field(default_factory=UvPlan)
    """KHR_texture_transform: the transforms baked into the stored UVs, and the normal
    texture's sampling space where its set is not baked (`cooker.texture_transform`)."""


@dataclass(frozen=True)
class Materials:
    """The material table (MATERIAL_DTYPE, glTF order, then the default material if added)."""

    table: np.ndarray
    infos: list[MaterialInfo]  # one per table row
    default: int | None  # the default material's row, None when no primitive needs it
    transforms: TextureTransformStats = field(default_factory=TextureTransformStats)

    def index(self, material: int | None) -> int:
        """The table row of a primitive's glTF material (None: the default material)."""
        if material is None:
            assert self.default is not None, "a primitive without material needs the default"
            return self.default
        return material


@dataclass
class MaterialStats:
    count: int = 0
    default_material_added: bool = False


def read_materials(doc: Document, source_meshes: list[list[SourcePrimitive]]
                   ) -> tuple[Materials, MaterialStats]:
    """The scene's materials, checked, with the default material where a primitive needs it.

    Why before the vertices: the vertex stage generates tangents only where a material's normal
    texture needs them, on that texture's UV set.
    """
    gl = doc.gltf.materials or []
    needs_default = any(p.material is None and p.is_triangles for ps in source_meshes for p in ps)
    table = np.zeros(len(gl) + (1 if needs_default else 0), dtype=fmt.MATERIAL_DTYPE)
    infos: list[MaterialInfo] = []
    transforms = TextureTransformStats()
    for i, m in enumerate(gl):
        ptr = f"/materials/{i}"
        # The loader checked each value's JSON type (alphaMode a string, doubleSided a
        # boolean: "false" is E_SCHEMA, not true); the ranges are checked here.
        mode = "OPAQUE" if m.alphaMode is None else m.alphaMode
        if not isinstance(mode, str) or mode not in _ALPHA_MODES:
            raise doc.error(Code.SCHEMA, f"{ptr}/alphaMode", f"unknown alpha mode {mode!r}")
        cutoff = _DEFAULT_CUTOFF if m.alphaCutoff is None else json_number(
            doc, m.alphaCutoff, f"{ptr}/alphaCutoff", lo=0.0)
        if not isinstance(m.doubleSided, bool | None):
            raise doc.error(Code.SCHEMA, f"{ptr}/doubleSided", "must be true or false")
        texcoord = _normal_texcoord(doc, ptr, m.normalTexture)
        uv = plan_material(doc, i, transforms)
        if texcoord >= 0:  # the set the normal map samples: the extension may override it
            texcoord = uv.normal_set
        table[i] = (_ALPHA_MODES[mode], cutoff, 1 if m.doubleSided is True else 0, texcoord,
                    _name_bytes(m.name))
        infos.append(MaterialInfo(has_normal_texture=m.normalTexture is not None,
                                  normal_texcoord=max(texcoord, 0), uv=uv))
    default = None
    if needs_default:
        default = len(gl)
        table[default] = (fmt.AlphaMode.OPAQUE, _DEFAULT_CUTOFF, 0, -1, b"(default)")
        infos.append(MaterialInfo())
    stats = MaterialStats(count=int(table.shape[0]), default_material_added=needs_default)
    return Materials(table, infos, default, transforms), stats


def _normal_texcoord(doc: Document, ptr: str,
                     normal_texture: NormalMaterialTexture | None) -> int:
    """The normal texture's UV set, or -1 without a normal texture (the table's "none")."""
    if normal_texture is None:
        return -1
    texcoord = 0 if normal_texture.texCoord is None else normal_texture.texCoord
    if type(texcoord) is not int or not 0 <= texcoord <= _MAX_TEXCOORD:
        raise doc.error(Code.SCHEMA, f"{ptr}/normalTexture/texCoord", f"must be an integer in "
                        f"[0, {_MAX_TEXCOORD}] (the table's int32 field), got {texcoord!r}")
    return texcoord


def _name_bytes(name: object) -> bytes:
    """UTF-8, NULs removed, truncated on a character boundary to fit the fixed field.

    A lone UTF-16 surrogate (legal in JSON's escapes, not in UTF-8) becomes U+FFFD.
    """
    if not isinstance(name, str):
        return b""
    name = name.encode("utf-16", "surrogatepass").decode("utf-16", "replace")
    raw = name.replace("\x00", "").encode("utf-8")[: fmt.MATERIAL_NAME_BYTES]
    return raw.decode("utf-8", errors="ignore").encode("utf-8")
