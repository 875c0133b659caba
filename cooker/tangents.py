"""Per-corner tangents for the cooker: method dispatch, the never-zero fallback, and stats.

Why a separate stage: the renderer needs a unit tangent orthogonal to the normal with w = +-1
on every vertex (a zero or NaN tangent becomes NaN in the shader), while the exact method
(cooker.mikktspace) legitimately yields nothing on some corners (no usable uv mapping around
them). This module runs the chosen method on unwelded corners, keeps its result wherever it is
usable, and substitutes cooker.basis.orthonormal_tangents (w = +1) elsewhere. The caller welds
the corners again on the whole vertex afterwards, so vertices split exactly where tangents
differ (mirrored uv seams).

Methods: "mikktspace" (exact reference algorithm, what the normal maps were baked with) and
"fast" (Lengyel per-vertex accumulation, cooker.tangents_lengyel; for charting).

Invariants of the output (C, 4) float32: xyz unit length (within 1e-6), orthogonal to the
corner's normal (within 1e-5 for unit normals), w exactly +1.0 or -1.0, never NaN or zero.
A last Gram-Schmidt step against the normalised normal runs in float64 on every result; on
exact-method output it is a no-op to float32 rounding (that output is already projected).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cooker import mikktspace
from cooker.basis import orthonormal_tangents
from cooker.tangents_lengyel import lengyel_tangents

METHODS = ("mikktspace", "fast")
_MIN_LEN = 1e-6  # a projected tangent shorter than this (relative) is treated as unusable
_BLOCK = 1 << 16  # corners per block of the final elementwise pass (keeps temporaries in cache)


@dataclass(frozen=True)
class TangentStats:
    """What ran for one primitive (the cooker records this in the scene metadata)."""

    method: str
    corners: int
    fallback_corners: int  # corners given the orthonormal fallback (w = +1)
    degenerate_triangles: int  # equal-position corners (exact method; 0 for fast)
    zero_uv_area_triangles: int  # reference "group with any" triangles (exact method)
    groups: int  # exact method: 4-rule groups; fast: welded vertices
    ordered_groups: int  # exact method: groups replayed in reference order (GWA neighbours)
    split_corners: int  # exact method: corners whose angular sub-group is not their group


def corner_tangents_with_stats(positions: np.ndarray, normals: np.ndarray, uvs: np.ndarray,
                               method: str = "mikktspace") -> tuple[np.ndarray, TangentStats]:
    """(C, 4) float32 tangents for unwelded triangle corners, plus what happened.

    positions, normals (C, 3), uvs (C, 2), C = 3T, triangle t = rows 3t..3t+2 in source order.
    Pass the normals as decoded from the source, before any renormalisation: MikkTSpace (and
    the baker, and the oracle) projects with the normal exactly as given; renormalising
    slightly off-unit authored or quantized normals first moved tangents by up to 0.26 deg
    against the oracle (CesiumMilkTruck) and turns zero normals into NaN. The output is made
    orthogonal to the normalised normal.
    """
    p = np.ascontiguousarray(positions, dtype=np.float32).reshape(-1, 3)
    n = np.ascontiguousarray(normals, dtype=np.float32).reshape(-1, 3)
    uv = np.ascontiguousarray(uvs, dtype=np.float32).reshape(-1, 2)
    c = p.shape[0]
    if c % 3 or n.shape[0] != c or uv.shape[0] != c:
        raise ValueError(f"need 3*T corners with matching normals and uvs, got {c}, "
                         f"{n.shape[0]}, {uv.shape[0]}")
    # Non-finite input is legal here (it falls back); keep numpy quiet about it.
    with np.errstate(all="ignore"):
        return _corner_tangents(p, n, uv, method)


def _corner_tangents(p: np.ndarray, n: np.ndarray, uv: np.ndarray,
                     method: str) -> tuple[np.ndarray, TangentStats]:
    c = p.shape[0]
    if method == "mikktspace":
        r = mikktspace.generate(p, n, uv)
        xyz = r.tangent
        w = np.where(r.orient, -1.0, 1.0)  # glTF's sign is the negated raw MikkTSpace sign
        ok = r.valid
        extra = dict(degenerate_triangles=r.degenerate_triangles,
                     zero_uv_area_triangles=r.group_with_any_triangles, groups=r.groups,
                     ordered_groups=r.ordered_groups, split_corners=r.split_corners)
    elif method == "fast":
        xyz, w, ok, n_vertices = lengyel_tangents(p, n, uv)
        extra = dict(degenerate_triangles=0, zero_uv_area_triangles=0, groups=n_vertices,
                     ordered_groups=0, split_corners=0)
    else:
        raise ValueError(f"unknown tangent method {method!r}; expected one of {METHODS}")

    out = np.empty((c, 4), dtype=np.float32)
    fallback = 0
    for lo in range(0, c, _BLOCK):  # elementwise, in cache-sized blocks of corners
        hi = min(lo + _BLOCK, c)
        out[lo:hi], fb = _finish(xyz[lo:hi], w[lo:hi], ok[lo:hi], n[lo:hi])
        fallback += fb
    stats = TangentStats(method=method, corners=c, fallback_corners=fallback, **extra)
    return out, stats


def corner_tangents(positions: np.ndarray, normals: np.ndarray, uvs: np.ndarray,
                    method: str = "mikktspace") -> np.ndarray:
    """(C, 4) float32 per-corner tangents; see `corner_tangents_with_stats`."""
    return corner_tangents_with_stats(positions, normals, uvs, method)[0]


def _finish(xyz: np.ndarray, w: np.ndarray, ok: np.ndarray,
            n: np.ndarray) -> tuple[np.ndarray, int]:
    """Gram-Schmidt against the normalised normal in float64, fallback where unusable.

    Returns the (B, 4) float32 tangents of one block and how many corners fell back.
    """
    nd = n.astype(np.float64)
    nlen = np.linalg.norm(nd, axis=1)
    nu = nd / np.where(nlen > 0, nlen, 1.0)[:, None]
    xyz = xyz.astype(np.float64)
    proj = xyz - nu * np.sum(nu * xyz, axis=1, keepdims=True)
    plen = np.linalg.norm(proj, axis=1)
    ok = ok & np.isfinite(plen) & (plen > _MIN_LEN) & np.isfinite(nlen) & (nlen > 0)
    out = np.empty((xyz.shape[0], 4), dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        out[:, :3] = proj / plen[:, None]
    out[:, 3] = w
    fb = ~ok
    if fb.any():
        safe_n = np.where((np.isfinite(nu).all(axis=1) & (nlen > 0))[:, None], nu,
                          np.array([0.0, 0.0, 1.0]))
        out[fb] = orthonormal_tangents(safe_n[fb]).astype(np.float64)
    return out.astype(np.float32), int(fb.sum())
