"""Fast per-vertex tangents (Lengyel 2001): accumulate on the welded mesh, Gram-Schmidt.

Why it exists: a cheap baseline to chart against the exact MikkTSpace method (cooker.mikktspace).
It ignores MikkTSpace's grouping: every triangle touching a welded vertex contributes its
uv-area-weighted tangent and bitangent, whatever its uv orientation, so mirrored seams that
share a welded vertex blend (they usually do not share one, since their uvs differ).

Input/output: unwelded corners, positions/normals (C, 3), uvs (C, 2) float32, C = 3T.
`lengyel_tangents` returns (tangent (C, 3) float64 unit or zero, w (C,) float64 in {-1, +1},
valid (C,) bool, number of welded vertices). Sign convention glTF's: bitangent =
cross(normal, tangent) * w with glTF's top-left uv origin, which is the negated raw sign (as
the oracle's).

Invariants: corners are welded by the exact bit pattern of position + normal + uv; per welded
vertex the sum of per-triangle tangents is made orthogonal to that vertex's normal and
normalized; a vertex whose sum vanishes is reported invalid (the caller substitutes a fallback).
No loop per vertex, triangle or corner.
"""

from __future__ import annotations

import numpy as np

from cooker.group_rows import group_rows


def lengyel_tangents(positions: np.ndarray, normals: np.ndarray, uvs: np.ndarray):
    """Per-corner Lengyel tangents; see the module docstring for shapes and convention."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    uv = np.asarray(uvs, dtype=np.float64).reshape(-1, 2)
    # Welded by the exact 32 bytes of position + normal + uv (see the module invariants).
    _, ids = group_rows(np.asarray(positions, np.float32).reshape(-1, 3),
                        np.asarray(normals, np.float32).reshape(-1, 3),
                        np.asarray(uvs, np.float32).reshape(-1, 2))
    nv = int(ids.max(initial=-1)) + 1
    e1 = p[1::3] - p[0::3]
    e2 = p[2::3] - p[0::3]
    s1 = uv[1::3, 0] - uv[0::3, 0]
    t1 = uv[1::3, 1] - uv[0::3, 1]
    s2 = uv[2::3, 0] - uv[0::3, 0]
    t2 = uv[2::3, 1] - uv[0::3, 1]
    det = s1 * t2 - s2 * t1
    usable = np.isfinite(det) & (np.abs(det) > 1e-20)
    r = np.where(usable, 1.0 / np.where(usable, det, 1.0), 0.0)
    sdir = (t2[:, None] * e1 - t1[:, None] * e2) * r[:, None]
    tdir = (s1[:, None] * e2 - s2[:, None] * e1) * r[:, None]
    sdir[~np.isfinite(sdir)] = 0.0
    tdir[~np.isfinite(tdir)] = 0.0
    tan = np.zeros((nv, 3))
    bit = np.zeros((nv, 3))
    for k in range(3):  # three corners of each triangle, not a loop over data
        for j in range(3):
            tan[:, j] += np.bincount(ids[k::3], weights=sdir[:, j], minlength=nv)
            bit[:, j] += np.bincount(ids[k::3], weights=tdir[:, j], minlength=nv)
    vt = tan[ids]
    vb = bit[ids]
    vt = vt - n * np.sum(n * vt, axis=1, keepdims=True)
    length = np.linalg.norm(vt, axis=1)
    valid = np.isfinite(length) & (length > 1e-12)
    t_out = np.where(valid[:, None], vt / np.where(valid, length, 1.0)[:, None], 0.0)
    handed = np.sum(np.cross(n, t_out) * vb, axis=1)
    w = np.where(handed < 0.0, 1.0, -1.0)  # raw sign negated: glTF's top-left uv origin
    return t_out, w, valid, nv
