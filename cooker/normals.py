"""Vertex normals for sources without NORMAL: flat (the glTF default) and angle-weighted smooth.

Why: glTF 2.0 says a primitive without NORMAL MUST be shaded flat, so `flat_normals` is the
default; `smooth_normals` is for users who prefer smooth shading and ask for it. Smooth normals
are weighted by the corner angle (Thürmer & Wüthrich 1998) because that weight, unlike the plain
or area-weighted average, does not change when a face is re-triangulated: a quad split into two
triangles or five gives a vertex the same normal.

Welding decision: `smooth_normals` sums over every vertex at the *bit-identical* position
(after folding -0.0 into +0.0), not only over the vertex index. A source without NORMAL has no
authored shading seams, so vertices that were split only because their UVs differ (a texture
seam, or an xatlas chart seam added by the cooker) must not become shading seams. As a result
the normals are the same whether they are computed before or after any attribute-driven vertex
split, which makes the order of this stage and the uv1 unwrap irrelevant. Positions that are
merely close (not identical) are not merged: that would be a tolerance weld, which is repair's
job, not this stage's.

Invariants:

* Output is (V, 3) float32, unit length to float32 rounding, and never NaN or Inf.
* Every vertex at one position gets the same normal (bitwise).
* Degenerate triangles (zero area, including repeated indices) contribute nothing.
* Fallbacks, in order: the angle-weighted sum; if it vanishes (an isolated vertex, only
  degenerate incident faces, or opposite faces that cancel) the normal of the incident face with
  the largest area; if there is none, +Z. A fallback never yields zero.
* Positions must be finite: NaN or Inf raise ValueError, since no normal is defined there.
"""

from __future__ import annotations

import numpy as np

from .group_rows import group_rows
from .mesh_input import check_mesh

_FALLBACK = np.array([0.0, 0.0, 1.0])


def weld_by_position(positions: np.ndarray) -> tuple[np.ndarray, int]:
    """Map each vertex to a canonical id shared by all vertices at the bit-identical position.

    Returns (ids (V,) int64 in 0..U-1, U), ids in order of first appearance (`group_rows`'s
    numbering, so the mapping depends on the data alone). -0.0 is folded into +0.0 first.
    """
    p = np.asarray(positions, dtype=np.float32) + np.float32(0.0)
    first, ids = group_rows(p)
    return ids, int(first.size)


def face_normals(positions: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-triangle (T, 3) float64 unit normals and (T,) doubled areas; zero-area rows are zero."""
    p, t, _ = check_mesh(positions, indices, dtype=None)
    tri = p.astype(np.float64)[t]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(cross, axis=1)
    safe = np.where(length > 0.0, length, 1.0)
    n = np.where((length > 0.0)[:, None], cross / safe[:, None], 0.0)
    return n, length


def _corner_angles(tri: np.ndarray) -> np.ndarray:
    """(T, 3) interior angle at each corner; atan2 keeps thin triangles accurate (acos does not)."""
    angles = np.empty(tri.shape[:2])
    for k in range(3):  # three corners, not a per-triangle loop
        a = tri[:, (k + 1) % 3] - tri[:, k]
        b = tri[:, (k + 2) % 3] - tri[:, k]
        angles[:, k] = np.arctan2(
            np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b)
        )
    return angles


def smooth_normals(positions: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Angle-weighted vertex normals, summed over vertices sharing a position. (V, 3) float32."""
    p, t, _ = check_mesh(positions, indices, dtype=None)
    v = p.shape[0]
    if v == 0:
        return np.zeros((0, 3), dtype=np.float32)
    ids, u = weld_by_position(p)
    out = np.tile(_FALLBACK, (u, 1))
    if t.shape[0]:
        fn, area2 = face_normals(p, t)
        live = area2 > 0.0
        angles = _corner_angles(p.astype(np.float64)[t[live]])
        corner_ids = ids[t[live]].ravel()
        weights = (angles[:, :, None] * fn[live][:, None, :]).reshape(-1, 3)
        acc = np.stack(
            [np.bincount(corner_ids, weights=weights[:, c], minlength=u) for c in range(3)], axis=1
        )
        length = np.linalg.norm(acc, axis=1)
        # A sum shorter than this is cancellation noise, not a direction.
        ok = length > 1e-12
        out = np.where(ok[:, None], acc / np.where(ok, length, 1.0)[:, None], out)
        if not ok.all():
            # Fallback: the largest-area incident face, chosen deterministically by a sort; only
            # the (rare) vertices that need it pay for it.
            live_ids = ids[t[live]].ravel()
            need = ~ok[live_ids]
            corner_face = np.repeat(np.flatnonzero(live), 3)[need]
            corner_area = np.repeat(area2[live], 3)[need]
            vid = live_ids[need]
            order = np.lexsort((corner_face, -corner_area, vid))
            head = np.ones(order.size, dtype=bool)
            head[1:] = vid[order][1:] != vid[order][:-1]
            out[vid[order][head]] = fn[corner_face[order][head]]
    return out[ids].astype(np.float32)


def flat_normals(positions: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """glTF's default for a primitive without NORMAL: every corner takes its face's normal.

    Returns (normals (3T, 3) float32, one per corner in triangle order, i.e. for the unshared
    corners ``indices.reshape(-1)``; zero_area (T,) bool). Zero-area triangles get +Z (they
    cover no pixel). The caller unshares every other attribute the same way; a later exact weld
    merges the corners that ended up identical (coplanar neighbours), so no extra vertices
    survive.
    """
    fn, area2 = face_normals(positions, indices)
    zero_area = area2 <= 0.0
    fn[zero_area] = _FALLBACK
    return np.repeat(fn.astype(np.float32), 3, axis=0), zero_area
