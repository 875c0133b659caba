"""Fast per-vertex tangents (Lengyel 2001): accumulate on the welded mesh, Gram-Schmidt.

Why it exists: a cheap baseline to chart against the exact MikkTSpace method (cooker.mikktspace).
It ignores MikkTSpace's grouping: every triangle touching a welded vertex contributes its
uv-area-weighted tangent and bitangent, whatever its uv orientation, so mirrored seams that
share a welded vertex blend (they usually do not share one, since their uvs differ).

Input/output: unwelded corners, positions/normals (C, 3), uvs (C, 2) float32, C = 3T, or
rows of source vertices read through per-corner indices.
`lengyel_tangent_blocks` returns the corners a block at a time, each as (lo, hi, tangent
(hi - lo, 3) float64 unit or zero, w float64 in {-1, +1}, valid bool), with the number of welded
vertices. Sign convention glTF's: bitangent =
cross(normal, tangent) * w with glTF's top-left uv origin, which is the negated raw sign (as
the oracle's).

Invariants: corners are welded by the exact bit pattern of position + normal + uv; per welded
vertex the sum of per-triangle tangents is made orthogonal to that vertex's normal and
normalized; a vertex whose sum vanishes is reported invalid (the caller substitutes a fallback).
No loop per vertex, triangle or corner. Memory: the float64 work runs a block of triangles
or corners at a time (`_BLOCK`); whole-mesh arrays are the per-triangle derivatives (48 bytes
a triangle), the per-vertex sums and the weld's ids, never float64 copies of the inputs or of
the result.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from cooker.group_rows import group_rows

_BLOCK = 1 << 16
"""Triangles or corners per block of float64 temporaries: cache-sized, never whole-mesh. Every
step is elementwise or reduces along a row, so the blocks give the whole-array bits."""


def lengyel_tangent_blocks(positions: np.ndarray, normals: np.ndarray, uvs: np.ndarray,
                           corners: np.ndarray | None = None,
                           normal_corners: np.ndarray | None = None
                           ) -> tuple[Iterator[tuple[int, int, np.ndarray, np.ndarray,
                                                     np.ndarray]], int]:
    """Per-corner Lengyel tangents a block of corners at a time: (the blocks, as (lo, hi,
    tangent, w, valid) of corners lo:hi in order, and the welded vertex count); see the module
    docstring for shapes and convention. Why blocks: a caller that turns each into its own
    output right away never holds the whole-mesh float64 tangents (32 bytes a corner with w).

    With `corners` (C,), positions and uvs are per source vertex and corner i reads row
    corners[i] (normals row normal_corners[i], by default corners[i]): the same result as
    the per-corner rows gathered, without their 32 bytes a corner.
    """
    p = np.asarray(positions, dtype=np.float32).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
    uv = np.asarray(uvs, dtype=np.float32).reshape(-1, 2)
    if corners is None and normal_corners is not None:
        corners = np.arange(p.shape[0])
    ids, nv = _weld(p, n, uv, corners, normal_corners)
    rows = corners if corners is not None else np.arange(ids.shape[0])
    normal_rows = normal_corners if normal_corners is not None else rows
    sdir, tdir = _triangle_directions(p, uv, rows)
    tan = np.zeros((nv, 3))
    bit = np.zeros((nv, 3))
    for k in range(3):  # three corners of each triangle, not a loop over data
        for j in range(3):
            tan[:, j] += np.bincount(ids[k::3], weights=sdir[:, j], minlength=nv)
            bit[:, j] += np.bincount(ids[k::3], weights=tdir[:, j], minlength=nv)
    del sdir, tdir

    def blocks() -> Iterator[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]]:
        for lo in range(0, ids.shape[0], _BLOCK):
            hi = min(lo + _BLOCK, ids.shape[0])
            yield lo, hi, *_orthonormal(tan[ids[lo:hi]], bit[ids[lo:hi]],
                                        n[normal_rows[lo:hi]].astype(np.float64))

    return blocks(), _used(ids, nv)


def _weld(p: np.ndarray, n: np.ndarray, uv: np.ndarray, corners: np.ndarray | None,
          normal_corners: np.ndarray | None) -> tuple[np.ndarray, int]:
    """(C,) int32 welded vertex of each corner, equal exactly where the corners' position,
    normal and uv bytes are, and the id count (ids of unused source rows included). Through
    `corners`, the source rows are grouped instead of the corners (V rows, not C), and with
    `normal_corners` the corners are then grouped by (position + uv class, normal)."""
    if corners is None:
        _, ids = group_rows(p, n, uv, ids_dtype=np.int32)
        return ids, int(ids.max(initial=-1)) + 1
    corners = np.asarray(corners).reshape(-1)
    if normal_corners is None:
        _, source = group_rows(p, n, uv, ids_dtype=np.int32)
        return source[corners], int(source.max(initial=-1)) + 1
    _, source = group_rows(p, uv, ids_dtype=np.int32)
    _, ids = group_rows(source[corners], n[np.asarray(normal_corners).reshape(-1)],
                        ids_dtype=np.int32)
    return ids, int(ids.max(initial=-1)) + 1


def _used(ids: np.ndarray, nv: int) -> int:
    """How many of the nv welded vertices some corner uses."""
    return int(np.count_nonzero(np.bincount(ids, minlength=nv))) if ids.size else 0


def _triangle_directions(p: np.ndarray, uv: np.ndarray, rows: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) float64 uv-area-weighted tangent and bitangent directions of each triangle of
    corner rows `rows` (3T,), zero where the uv determinant is unusable or the result is not
    finite."""
    t = rows.shape[0] // 3
    sdir = np.empty((t, 3))
    tdir = np.empty((t, 3))
    for lo in range(0, t, _BLOCK):
        hi = min(lo + _BLOCK, t)
        at = rows[3 * lo:3 * hi]
        q = p[at].astype(np.float64)
        u = uv[at].astype(np.float64)
        e1 = q[1::3] - q[0::3]
        e2 = q[2::3] - q[0::3]
        s1 = u[1::3, 0] - u[0::3, 0]
        t1 = u[1::3, 1] - u[0::3, 1]
        s2 = u[2::3, 0] - u[0::3, 0]
        t2 = u[2::3, 1] - u[0::3, 1]
        det = s1 * t2 - s2 * t1
        usable = np.isfinite(det) & (np.abs(det) > 1e-20)
        r = np.where(usable, 1.0 / np.where(usable, det, 1.0), 0.0)
        sd = (t2[:, None] * e1 - t1[:, None] * e2) * r[:, None]
        td = (s1[:, None] * e2 - s2[:, None] * e1) * r[:, None]
        sd[~np.isfinite(sd)] = 0.0
        td[~np.isfinite(td)] = 0.0
        sdir[lo:hi], tdir[lo:hi] = sd, td
    return sdir, tdir


def _orthonormal(vt: np.ndarray, vb: np.ndarray, n: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A block of corners: (unit tangent or zero, w, valid) from the vertex's summed tangent
    `vt` and bitangent `vb` and the corner's normal `n`, float64."""
    vt = vt - n * np.sum(n * vt, axis=1, keepdims=True)
    length = np.linalg.norm(vt, axis=1)
    valid = np.isfinite(length) & (length > 1e-12)
    t_out = np.where(valid[:, None], vt / np.where(valid, length, 1.0)[:, None], 0.0)
    handed = np.sum(np.cross(n, t_out) * vb, axis=1)
    w = np.where(handed < 0.0, 1.0, -1.0)  # raw sign negated: glTF's top-left uv origin
    return t_out, w, valid
