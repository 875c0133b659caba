"""Build the packed 56-byte vertices of one triangle primitive.

Why a stage: it is where the glTF vertex defaults are applied, so that every vertex in the file is
complete and finite whatever the source left out:
* missing NORMAL -> flat normals per the glTF spec: the primitive is unwelded to corners, each
  corner takes its face's normal, and a provided TANGENT is ignored (the spec says so);
* non-unit normals are normalised (counted); a zero-length normal becomes +Z (counted);
* missing TEXCOORD_0/1 -> (0, 0);
* tangents: MikkTSpace (or the fast method) where the options ask for it, else the source TANGENT
  (xyz normalised, made orthogonal to the stored normal where it is not, w snapped to +-1), else
  the orthonormal fallback of `cooker.basis`; a source tangent with no usable direction off its
  normal (zero, NaN, parallel or antiparallel to it) takes that fallback too.
The output is unwelded or partly welded; `cooker.weld` merges bitwise-identical vertices next.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from runtime import format as fmt

from .basis import orthonormal_tangents
from .ingest import SourcePrimitive
from .materials import MaterialInfo
from .normals import flat_normals

TangentMode = Literal["auto", "always", "never"]
TangentMethod = Literal["mikktspace", "fast"]

_UNIT_TOLERANCE = 1e-5
_ORTHOGONAL_TOLERANCE = 1e-5
"""|cos| between a unit source tangent and its unit normal up to which the tangent is stored as
authored (docs/FORMAT.md promises orthogonality to this tolerance); past it, Gram-Schmidt."""
_MIN_PROJECTED = 1e-4
"""Shortest tangent component off the normal (of a unit tangent) that still has a direction: a
float32 tangent is exact to ~6e-8 per component, so at 1e-4 its projection is good to ~1e-3 rad;
below, the direction is rounding noise and the fallback is the honest answer."""


@dataclass(frozen=True)
class VertexOptions:
    tangents: TangentMode = "auto"
    """auto: generate where a normal map needs them and the source has none; always: for every
    primitive with the normal map's UV set; never: source tangents or the fallback only."""
    tangent_method: TangentMethod = "mikktspace"
    """mikktspace: the reference algorithm (what bakers use); fast: per-vertex accumulation."""


@dataclass
class VertexStats:
    flat_normal_primitives: int = 0
    normalized_normals: int = 0
    zero_normals_replaced: int = 0
    generated_tangent_primitives: int = 0
    source_tangent_primitives: int = 0
    fallback_tangent_primitives: int = 0
    tangent_fallback_corners: int = 0
    reorthogonalized_source_tangents: int = 0
    """Vertices whose authored tangent was not orthogonal to its normal: projected off it."""
    source_tangent_fallbacks: int = 0
    """Vertices whose authored tangent had no direction off its normal: the fallback instead."""
    records: list[dict[str, object]] = field(default_factory=list)

    def as_metadata(self) -> dict[str, int]:
        """The counts for the file's metadata and `-v`, without the per-primitive records.

        The two source-tangent repair counts appear only where a repair happened: a file of an
        asset whose tangents need none stays byte-identical to one cooked before they existed
        (build caches and reproducible builds compare bytes).
        """
        out = {k: v for k, v in dataclasses.asdict(self).items() if k != "records"}
        for key in ("reorthogonalized_source_tangents", "source_tangent_fallbacks"):
            if not out[key]:
                del out[key]
        return out


def build_vertices(src: SourcePrimitive, material: MaterialInfo, options: VertexOptions,
                   stats: VertexStats) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N,) VERTEX_DTYPE, triangles (T, 3) int64 into them) for one primitive.

    Why per primitive and complete: every vertex of the file has all five attributes, finite,
    so no consumer needs a per-attribute presence flag or a default of its own.
    """
    assert src.triangles is not None
    tri = src.triangles
    positions, normals, tangents = src.positions, src.normals, src.tangents
    uv0, uv1 = src.uv0, src.uv1
    flat = normals is None
    record: dict[str, object] = {"mesh": src.mesh, "primitive": src.primitive,
                                 "normals": "flat" if flat else "source"}

    uv_set = material.normal_texcoord if material.normal_texcoord in (0, 1) else 0
    tangent_uv = (uv0, uv1)[uv_set]
    plan = material.uv
    if plan.changes_uvs:  # KHR_texture_transform shared by every texture of a set: baked
        uv0, uv1 = (uv if t is None or uv is None else t.apply(uv)
                    for uv, t in zip((uv0, uv1), plan.bake, strict=True))
        record["uv_baked"] = [k for k, t in enumerate(plan.bake) if t is not None]
    space = plan.bake[uv_set] or plan.normal_transform
    if space is not None and tangent_uv is not None and not space.keeps_tangents:
        # The normal map's sampling space turns or mirrors the frame: MikkTSpace runs there
        # (the linear part; an offset moves no derivative). Axis scales > 0 and offsets keep
        # every direction, so those run on the stored set, exact (quantized uvs stay ints).
        tangent_uv = space.tangent_uvs(tangent_uv)
        record["tangent_space"] = "texture_transform"
    wants = {
        "auto": material.has_normal_texture and (tangents is None or flat),
        "always": True,
        "never": False,
    }[options.tangents]
    generate = wants and tangent_uv is not None and tri.shape[0] > 0

    if flat or generate:
        # Unweld to corners: flat normals and MikkTSpace both work per corner.
        corners = tri.reshape(-1)
        positions = positions[corners]
        uv0 = None if uv0 is None else uv0[corners]
        uv1 = None if uv1 is None else uv1[corners]
        tangent_uv = None if tangent_uv is None else tangent_uv[corners]
        if flat:
            normals, zero_area = flat_normals(src.positions, src.triangles)
            stats.zero_normals_replaced += 3 * int(np.count_nonzero(zero_area))
            tangents = None  # glTF: a provided TANGENT is ignored when normals are generated
            stats.flat_normal_primitives += 1
        else:
            normals = normals[corners]
            tangents = None if tangents is None else tangents[corners]
        tri = np.arange(corners.shape[0], dtype=np.int64).reshape(-1, 3)
    # MikkTSpace projects onto the normals as the file stores them (so did the baker of the
    # normal map): it gets the decoded normals; the vertex stores the normalised ones.
    decoded_normals = normals
    normals = _unit_normals(normals, stats)

    if generate:
        # Imported when needed: the tangent methods load scipy.sparse (~0.4 s), which a cook
        # that generates no tangent never pays for.
        from .tangents import corner_tangents_with_stats

        out_tangents, tstats = corner_tangents_with_stats(positions, decoded_normals, tangent_uv,
                                                          method=options.tangent_method)
        stats.generated_tangent_primitives += 1
        stats.tangent_fallback_corners += int(tstats.fallback_corners)
        record.update(tangents=options.tangent_method, uv_set=uv_set,
                      fallback_corners=int(tstats.fallback_corners))
    elif tangents is not None:
        out_tangents, projected, fell_back = _source_tangents(tangents, normals)
        stats.source_tangent_primitives += 1
        stats.reorthogonalized_source_tangents += projected
        stats.source_tangent_fallbacks += fell_back
        record["tangents"] = "source"
        if projected or fell_back:
            record.update(reorthogonalized=projected, fallback_corners=fell_back)
    else:
        out_tangents = orthonormal_tangents(normals)
        stats.fallback_tangent_primitives += 1
        record["tangents"] = "fallback"
    stats.records.append(record)

    n = positions.shape[0]
    vertices = np.zeros(n, dtype=fmt.VERTEX_DTYPE)
    vertices["position"] = positions
    vertices["normal"] = normals
    if uv0 is not None:
        vertices["uv0"] = uv0
    vertices["tangent"] = out_tangents
    if uv1 is not None:
        vertices["uv1"] = uv1
    return vertices, tri


def _unit_normals(normals: np.ndarray, stats: VertexStats) -> np.ndarray:
    length = np.linalg.norm(normals.astype(np.float64), axis=1)
    off = np.abs(length - 1.0) > _UNIT_TOLERANCE
    if not np.any(off):
        return normals
    out = normals.copy()
    zero = length == 0.0
    fix = off & ~zero
    out[fix] = (normals[fix] / length[fix, None]).astype(np.float32)
    out[zero] = (0.0, 0.0, 1.0)
    stats.normalized_normals += int(fix.sum())
    stats.zero_normals_replaced += int(zero.sum())
    return out


def _source_tangents(tangents: np.ndarray, normals: np.ndarray
                     ) -> tuple[np.ndarray, int, int]:
    """Authored tangents as docs/FORMAT.md promises them: (tangents, projected, fell back).

    Why: glTF asks for tangents orthogonal to the normal but does not enforce it, and exporters
    write tangents computed against other normals (before smoothing, before quantisation, or
    none at all: a tangent equal to the normal). A shader builds its TBN frame from the stored
    pair, so a non-orthogonal one skews every normal-mapped texel.

    xyz is normalised in float64 (float32 input cannot overflow it) and kept as it is where
    already orthogonal to the stored unit normal (|cos| <= `_ORTHOGONAL_TOLERANCE`), so such
    files are unchanged; past the tolerance it is projected off the normal (one Gram-Schmidt
    step) and renormalised, keeping w. Where nothing usable is left (zero, NaN, parallel or
    antiparallel to the normal, or off it by less than `_MIN_PROJECTED`) the vertex takes the
    orthonormal fallback of `cooker.basis` (w = +1), as a zero tangent always did. w is
    snapped to its sign (NaN: +1).
    """
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        xyz = tangents[:, :3].astype(np.float64)
        length = np.linalg.norm(xyz, axis=1)
        ok = np.isfinite(length) & (length > 0.0)
        unit = xyz / np.where(ok, length, 1.0)[:, None]
        n = normals.astype(np.float64)
        n /= np.linalg.norm(n, axis=1, keepdims=True)  # stored normals are unit, to float32
        cos = np.sum(unit * n, axis=1)
        skewed = ok & (np.abs(cos) > _ORTHOGONAL_TOLERANCE)
        projected = unit[skewed] - n[skewed] * cos[skewed, None]
        plen = np.linalg.norm(projected, axis=1)
        usable = plen > _MIN_PROJECTED
        unit[skewed] = projected / np.where(usable, plen, 1.0)[:, None]
    fallback = ~ok
    fallback[np.flatnonzero(skewed)[~usable]] = True
    out = np.empty((tangents.shape[0], 4), dtype=np.float32)
    out[:, :3] = unit.astype(np.float32)
    out[:, 3] = np.where(tangents[:, 3] < 0.0, -1.0, 1.0)
    if fallback.any():
        out[fallback] = orthonormal_tangents(normals[fallback])
    return out, int(np.count_nonzero(skewed & ~fallback)), int(np.count_nonzero(fallback))
