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
That step and the fallback are one compiled pass (`_finish`) holding each corner's float64
values in registers: numpy's whole-array form of the same arithmetic made eight float64
temporaries of the mesh's size and took a third of the stage's time. Its operations run in
numpy's order (sums of three terms left to right, as ``add.reduce`` along a row adds), so the
output is the same bits.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from cooker import mikktspace
from cooker.basis import frame
from cooker.tangents_lengyel import lengyel_tangent_blocks
from runtime.jit import jit

METHODS = ("mikktspace", "fast")
_MIN_LEN = 1e-6  # a projected tangent shorter than this (relative) is treated as unusable
_frame = jit(frame)  # cooker.basis's fallback formula, compiled for one normal at a time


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
                               method: str = "mikktspace", corners: np.ndarray | None = None,
                               normal_corners: np.ndarray | None = None
                               ) -> tuple[np.ndarray, TangentStats]:
    """(C, 4) float32 tangents for unwelded triangle corners, plus what happened.

    positions, normals (C, 3), uvs (C, 2), C = 3T, triangle t = rows 3t..3t+2 in source order;
    or, with `corners` (C,), positions and uvs per source vertex, corner i reading row
    corners[i] (and normals row normal_corners[i], by default corners[i]): the same result
    without a per-corner copy of the attributes (the exact method reads through the indices;
    the fast one gathers them).
    Pass the normals as decoded from the source, before any renormalisation: MikkTSpace (and
    the baker, and the oracle) projects with the normal exactly as given; renormalising
    slightly off-unit authored or quantized normals first moved tangents by up to 0.26 deg
    against the oracle (CesiumMilkTruck) and turns zero normals into NaN. The output is made
    orthogonal to the normalised normal.
    """
    p = np.ascontiguousarray(positions, dtype=np.float32).reshape(-1, 3)
    n = np.ascontiguousarray(normals, dtype=np.float32).reshape(-1, 3)
    uv = np.ascontiguousarray(uvs, dtype=np.float32).reshape(-1, 2)
    if corners is None and normal_corners is None:
        c = p.shape[0]
        if c % 3 or n.shape[0] != c or uv.shape[0] != c:
            raise ValueError(f"need 3*T corners with matching normals and uvs, got {c}, "
                             f"{n.shape[0]}, {uv.shape[0]}")
    # Non-finite input is legal here (it falls back); keep numpy quiet about it.
    with np.errstate(all="ignore"):
        return _corner_tangents(p, n, uv, method, corners, normal_corners)


def _corner_tangents(p: np.ndarray, n: np.ndarray, uv: np.ndarray, method: str,
                     corners: np.ndarray | None, normal_corners: np.ndarray | None
                     ) -> tuple[np.ndarray, TangentStats]:
    normal_rows = corners if normal_corners is None else normal_corners
    c = np.asarray(p).reshape(-1, 3).shape[0] if corners is None else np.asarray(corners).size
    if method == "mikktspace":
        r = mikktspace.generate(p, n, uv, corners=corners, normal_corners=normal_corners)
        # glTF's w is the negated raw sign
        blocks: Iterable[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]] = [
            (0, c, r.tangent, r.orient, r.valid)]
        extra = dict(degenerate_triangles=r.degenerate_triangles,
                     zero_uv_area_triangles=r.group_with_any_triangles, groups=r.groups,
                     ordered_groups=r.ordered_groups, split_corners=r.split_corners)
    elif method == "fast":
        # A block at a time into `out`: the float64 tangents are never whole-mesh.
        lengyel, n_vertices = lengyel_tangent_blocks(p, n, uv, corners, normal_corners)
        blocks = ((lo, hi, xyz, w < 0.0, ok) for lo, hi, xyz, w, ok in lengyel)
        extra = dict(degenerate_triangles=0, zero_uv_area_triangles=0, groups=n_vertices,
                     ordered_groups=0, split_corners=0)
    else:
        raise ValueError(f"unknown tangent method {method!r}; expected one of {METHODS}")

    # The caller's index dtype where it is an integer one (int32 corners are half the bytes,
    # and a widened copy would sit under `out`, this stage's peak).
    ni = (np.arange(c, dtype=np.int64) if normal_rows is None
          else np.ascontiguousarray(normal_rows).reshape(-1))
    if ni.dtype.kind not in "iu":
        ni = ni.astype(np.int64)
    out = np.empty((c, 4), dtype=np.float32)
    fallback = 0
    for lo, hi, xyz, negative, ok in blocks:
        fallback += _finish(xyz, negative, ok, n, ni[lo:hi], out[lo:hi])
    stats = TangentStats(method=method, corners=c, fallback_corners=int(fallback), **extra)
    return out, stats


def corner_tangents(positions: np.ndarray, normals: np.ndarray, uvs: np.ndarray,
                    method: str = "mikktspace") -> np.ndarray:
    """(C, 4) float32 per-corner tangents; see `corner_tangents_with_stats`."""
    return corner_tangents_with_stats(positions, normals, uvs, method)[0]


@jit
def _finish(xyz, negative, ok, n, ni, out):
    """Gram-Schmidt of xyz against the normalised normal in float64, the fallback where the
    result is unusable; writes out (C, 4) float32 (w = -1 where `negative`, else +1; +1 on the
    fallback) and returns how many corners fell back.

    A corner is usable where `ok`, the normal has a finite nonzero length and the projection is
    finite and longer than _MIN_LEN. The fallback is `frame` of the normalised normal, or of +Z
    where that is not finite. Divisions run only where they are defined (numba raises on a
    division by zero, numpy gave inf or NaN that the fallback then replaced).
    """
    fallback = 0
    for i in range(xyz.shape[0]):
        r = ni[i]  # corner i's normal row
        n0, n1, n2 = np.float64(n[r, 0]), np.float64(n[r, 1]), np.float64(n[r, 2])
        nlen = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        den = nlen if nlen > 0.0 else 1.0
        u0, u1, u2 = n0 / den, n1 / den, n2 / den
        x0, x1, x2 = np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), np.float64(xyz[i, 2])
        d = u0 * x0 + u1 * x1 + u2 * x2
        p0, p1, p2 = x0 - u0 * d, x1 - u1 * d, x2 - u2 * d
        plen = np.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
        if (ok[i] and math.isfinite(plen) and plen > _MIN_LEN and math.isfinite(nlen)
                and nlen > 0.0):
            out[i, 0], out[i, 1], out[i, 2] = p0 / plen, p1 / plen, p2 / plen
            out[i, 3] = -1.0 if negative[i] else 1.0
            continue
        if not (nlen > 0.0 and math.isfinite(u0) and math.isfinite(u1) and math.isfinite(u2)):
            u0, u1, u2 = 0.0, 0.0, 1.0
        out[i, 0], out[i, 1], out[i, 2] = _frame(u0, u1, u2)
        out[i, 3] = 1.0
        fallback += 1
    return fallback
