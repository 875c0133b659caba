"""Orthonormal fallback tangents: a valid tangent frame from a normal alone.

Why: a vertex whose tangent nothing computes (no normal map, or a degenerate UV mapping) must
still carry a unit tangent orthogonal to its normal with w = +1, never zero and never NaN, since a
shader normalises it. The construction is Duff et al., "Building an Orthonormal Basis, Revisited"
(JCGT 2017): branch-free, continuous except across the z = 0 sign flip, and exact for unit input.

The formula is written once, in `frame`, with operators only, so that the same text runs on
numpy columns here and, compiled, on one normal at a time inside cooker.tangents' final pass:
both give the same float64 bits, so the fallback is one definition whichever path takes it.

Invariants: input normals are unit length (the cooker normalises them first); output xyz is
unit length and orthogonal to the normal to float32 rounding; w is exactly +1. Work runs in
blocks of rows, so no float64 copy of a whole mesh is made.
"""

from __future__ import annotations

import numpy as np

_BLOCK = 1 << 16  # rows per block: float64 temporaries stay cache-sized, never whole-mesh
Float = np.ndarray | float  # float64 columns of normals, or one normal's float64 components


def frame(x: Float, y: Float, z: Float) -> tuple[Float, Float, Float]:
    """Unit tangent (tx, ty, tz) of the Duff et al. basis of the unit normal (x, y, z), float64.

    sign + z is never zero (at least 1 in magnitude, or NaN), so no division can fail; a NaN
    normal gives NaN, which the callers never pass.
    """
    sign = (z >= 0.0) * 2.0 - 1.0  # +1 / -1 exactly, and -1 for NaN, as np.where gave
    a = -1.0 / (sign + z)
    b = x * y * a
    t0 = 1.0 + sign * x * x * a
    t1 = sign * b
    t2 = -sign * x
    length = np.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    return t0 / length, t1 / length, t2 / length


def orthonormal_tangents(normals: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals -> (N, 4) float32 tangents (x, y, z, w=+1)."""
    n = np.asarray(normals).reshape(-1, 3)
    t = np.empty((n.shape[0], 4), dtype=np.float32)
    for lo in range(0, n.shape[0], _BLOCK):
        nd = n[lo:lo + _BLOCK].astype(np.float64)
        t0, t1, t2 = frame(nd[:, 0], nd[:, 1], nd[:, 2])
        t[lo:lo + _BLOCK, 0] = t0
        t[lo:lo + _BLOCK, 1] = t1
        t[lo:lo + _BLOCK, 2] = t2
    t[:, 3] = 1.0
    return t
