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
from typing import Literal, NamedTuple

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
_BLOCK = 1 << 16
"""Rows per block of a float64 temporary: no float64 copy of a whole mesh is ever made."""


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


class PrimitiveVertices(NamedTuple):
    """One primitive's packed vertices and its triangles into them, before the exact weld."""

    vertices: np.ndarray  # (N,) VERTEX_DTYPE
    triangles: np.ndarray  # (T, 3) int64, or int32 from the corner path, into `vertices`
    input_vertices: int
    """Vertices the weld starts from: the source's, or one per corner on the corner path."""
    grouped: bool
    """The vertices are already bitwise distinct, in first use by `triangles` of the corners
    they stand for: `cooker.weld` has only collapsed triangles left to drop."""


def build_vertices(src: SourcePrimitive, material: MaterialInfo, options: VertexOptions,
                   stats: VertexStats) -> PrimitiveVertices:
    """One primitive's complete vertices (see `PrimitiveVertices`).

    Why per primitive and complete: every vertex of the file has all five attributes, finite,
    so no consumer needs a per-attribute presence flag or a default of its own. The corner
    path (flat normals, generated tangents) takes `src.triangles` over and leaves it None.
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
        del tri  # the corner path takes the triangles over from `src` (`_take_corners`)
        return _corner_vertices(src, record, stats, options, generate=generate, uv=(uv0, uv1),
                                tangent_uv=tangent_uv, uv_set=uv_set)
    normals = _unit_normals(normals, stats)
    if tangents is not None:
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
    vertices = _pack(positions.shape[0], positions, normals, uv0, out_tangents, uv1)
    return PrimitiveVertices(vertices, tri, int(vertices.shape[0]), grouped=False)


def _corner_vertices(src: SourcePrimitive, record: dict[str, object], stats: VertexStats,
                     options: VertexOptions, *, generate: bool,
                     uv: tuple[np.ndarray | None, np.ndarray | None],
                     tangent_uv: np.ndarray | None, uv_set: int) -> PrimitiveVertices:
    """The corner path (flat normals, generated tangents), grouped without unwelding.

    Flat normals and MikkTSpace work per corner, and the file's vertices are the corners
    merged where all 56 bytes agree. Built literally, that is a 56-byte record per corner
    before the weld (168 MB for a 1M-triangle mesh, and the weld's sort copies it again).
    Instead each corner is keyed by (the source vertex's id among bitwise-distinct source
    vertices, the corner's own bytes: its tangent, and its normal where flat), which is equal
    exactly where the 56-byte records would be; only the groups' first corners are packed.
    `group_rows` numbers groups by first corner either way, so the result is the same bytes.
    """
    from .group_rows import group_rows

    corners = _take_corners(src)
    uv0, uv1 = uv
    n_src = src.positions.shape[0]
    flat = src.normals is None
    if flat:
        corner_normals, zero_area = flat_normals(src.positions, corners.reshape(-1, 3))
        stats.zero_normals_replaced += 3 * int(np.count_nonzero(zero_area))
        stats.flat_normal_primitives += 1  # glTF: a provided TANGENT is ignored here
        decoded = corner_normals
        corner_normals = _unit_normals(corner_normals, stats)
        source_normals = None
    else:
        uses = np.bincount(corners, minlength=n_src)
        source_normals = _unit_normals(src.normals, stats, uses)
        del uses  # 8 bytes a source vertex, not to be alive at the tangent stage's peak
        corner_normals = None
        decoded = None

    if generate:
        # Imported when needed: the tangent methods load numba and their compiled kernels
        # (~0.5 s), which a cook that generates no tangent never pays for.
        from .tangents import corner_tangents_with_stats

        assert tangent_uv is not None
        # The source's vertices and the corner indices, never per-corner copies (32 bytes a
        # corner); flat normals are per corner already.
        out_tangents, tstats = corner_tangents_with_stats(
            src.positions, src.normals if decoded is None else decoded, tangent_uv,
            method=options.tangent_method, corners=corners,
            normal_corners=None if decoded is None else np.arange(corners.size))
        stats.generated_tangent_primitives += 1
        stats.tangent_fallback_corners += int(tstats.fallback_corners)
        record.update(tangents=options.tangent_method, uv_set=uv_set,
                      fallback_corners=int(tstats.fallback_corners))
    else:
        assert corner_normals is not None
        out_tangents = orthonormal_tangents(corner_normals)
        stats.fallback_tangent_primitives += 1
        record["tangents"] = "fallback"
    stats.records.append(record)
    del decoded

    zeros = np.zeros((n_src, 2), np.float32)
    shared = [src.positions, *([] if source_normals is None else [source_normals]),
              zeros if uv0 is None else uv0, zeros if uv1 is None else uv1]
    source_id = group_rows(*shared)[1]
    del zeros, shared
    own = [] if corner_normals is None else [corner_normals]
    if _fold_source_ids(out_tangents, source_id, corners):
        # Each corner's key is its tangent row with the source vertex's id in w's place.
        del source_id  # in the key now: not alive during the grouping
        first, ids = group_rows(out_tangents, *own, ids_dtype=np.int32)
        corner_tangents = _unfold_tangents(out_tangents[first])
    else:
        id_type = np.uint32 if n_src < 1 << 32 else np.int64
        first, ids = group_rows(source_id.astype(id_type)[corners], out_tangents, *own,
                                ids_dtype=np.int32)
        del source_id
        corner_tangents = out_tangents[first]
    del out_tangents
    at = corners[first]
    vertices = _pack(first.shape[0], src.positions[at],
                     corner_normals[first] if source_normals is None else source_normals[at],
                     None if uv0 is None else uv0[at], corner_tangents,
                     None if uv1 is None else uv1[at])
    return PrimitiveVertices(vertices, ids.reshape(-1, 3), int(corners.shape[0]), grouped=True)


def _take_corners(src: SourcePrimitive) -> np.ndarray:
    """The primitive's corners, (3T,) int32 where every vertex index fits (int64 beyond), taken
    from `src`, whose `triangles` becomes None: the corner path consumes the primitive.

    Why: the decoded triangles are int64, 24 bytes a triangle. The corner path's peaks (the
    tangent stage's accumulation, the corner grouping) sat over them, where they were 11% of a
    4M-triangle cook's peak; half of them is all it needs.
    """
    assert src.triangles is not None
    triangles, src.triangles = src.triangles, None
    if src.positions.shape[0] <= np.iinfo(np.int32).max:
        return triangles.reshape(-1).astype(np.int32)
    return triangles.reshape(-1)


_SIGN = np.uint32(0x80000000)
_ONE_BITS = np.uint32(0x3F800000)  # 1.0f


def _fold_source_ids(tangents: np.ndarray, source_id: np.ndarray, corners: np.ndarray) -> bool:
    """Put each corner's source vertex id into its tangent's w bits, keeping w's sign bit, in
    place, where that loses nothing: every w is exactly +-1.0 (the tangent stage's invariant)
    and every id fits 31 bits. Returns whether it did (else `tangents` is untouched).

    Why: the corners' key is (source vertex, tangent); as a separate id column it made the
    key 20 bytes, copied to 24 per corner by the grouping (72 MB for a 1M-triangle mesh) next
    to the tangents themselves. Folded, the tangent array is the key, copied by no one, and
    two keys are equal exactly where (id, tangent) are.
    """
    if source_id.shape[0] and int(source_id.max()) >= 1 << 31:
        return False
    w = tangents.view(np.uint32)[:, 3]
    for lo in range(0, w.shape[0], _BLOCK):  # check every w first: the fold is in place
        if np.any((w[lo:lo + _BLOCK] & ~_SIGN) != _ONE_BITS):
            return False
    ids = source_id.astype(np.uint32)
    for lo in range(0, w.shape[0], _BLOCK):  # blocks: no corner-sized temporaries
        block = w[lo:lo + _BLOCK]
        np.bitwise_or(block & _SIGN, ids[corners[lo:lo + _BLOCK]], out=block)
    return True


def _unfold_tangents(folded: np.ndarray) -> np.ndarray:
    """The tangent rows `_fold_source_ids` folded, with w restored to +-1.0."""
    w = folded.view(np.uint32)[:, 3]
    w &= _SIGN
    w |= _ONE_BITS
    return folded


def _pack(n: int, positions: np.ndarray, normals: np.ndarray, uv0: np.ndarray | None,
          tangents: np.ndarray, uv1: np.ndarray | None) -> np.ndarray:
    """(n,) VERTEX_DTYPE records; a missing uv set is (0, 0)."""
    vertices = np.zeros(n, dtype=fmt.VERTEX_DTYPE)
    vertices["position"] = positions
    vertices["normal"] = normals
    if uv0 is not None:
        vertices["uv0"] = uv0
    vertices["tangent"] = tangents
    if uv1 is not None:
        vertices["uv1"] = uv1
    return vertices


def _unit_normals(normals: np.ndarray, stats: VertexStats,
                  uses: np.ndarray | None = None) -> np.ndarray:
    """Unit normals (+Z for zero ones), counting each fixed row `uses[row]` times (once each
    without `uses`): the counts are per stored corner, whether the rows are corners or the
    source vertices the corners use. Lengths in float64, a block of rows at a time."""
    length = np.empty(normals.shape[0], dtype=np.float64)
    for lo in range(0, normals.shape[0], _BLOCK):
        length[lo:lo + _BLOCK] = np.linalg.norm(normals[lo:lo + _BLOCK].astype(np.float64),
                                                axis=1)
    off = np.abs(length - 1.0) > _UNIT_TOLERANCE
    if not np.any(off):
        return normals
    out = normals.copy()
    zero = length == 0.0
    fix = off & ~zero
    out[fix] = (normals[fix] / length[fix, None]).astype(np.float32)
    out[zero] = (0.0, 0.0, 1.0)
    if uses is None:
        stats.normalized_normals += int(fix.sum())
        stats.zero_normals_replaced += int(zero.sum())
    else:
        stats.normalized_normals += int(uses[fix].sum())
        stats.zero_normals_replaced += int(uses[zero].sum())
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
    out = np.empty((tangents.shape[0], 4), dtype=np.float32)
    projected = fell_back = 0
    for lo in range(0, tangents.shape[0], _BLOCK):  # float64 a block of rows at a time
        block = slice(lo, lo + _BLOCK)
        p, f = _source_tangent_block(tangents[block], normals[block], out[block])
        projected += p
        fell_back += f
    return out, projected, fell_back


def _source_tangent_block(tangents: np.ndarray, normals: np.ndarray, out: np.ndarray
                          ) -> tuple[int, int]:
    """`_source_tangents` of a block of rows, written into `out`: (projected, fell back)."""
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
    out[:, :3] = unit.astype(np.float32)
    out[:, 3] = np.where(tangents[:, 3] < 0.0, -1.0, 1.0)
    if fallback.any():
        out[fallback] = orthonormal_tangents(normals[fallback])
    return int(np.count_nonzero(skewed & ~fallback)), int(np.count_nonzero(fallback))
