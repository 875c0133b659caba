"""Orthonormal fallback tangents: a valid tangent frame from a normal alone.

Why: a vertex whose tangent nothing computes (no normal map, or a degenerate UV mapping) must
still carry a unit tangent orthogonal to its normal with w = +1, never zero and never NaN, since a
shader normalises it. The construction is Duff et al., "Building an Orthonormal Basis, Revisited"
(JCGT 2017): branch-free, continuous except across the z = 0 sign flip, and exact for unit input.

Invariants: input normals are unit length (the cooker normalises them first); output xyz is
unit length and orthogonal to the normal to float32 rounding; w is exactly +1.
"""

from __future__ import annotations

import numpy as np


def orthonormal_tangents(normals: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals -> (N, 4) float32 tangents (x, y, z, w=+1)."""
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    sign = np.where(z >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b = x * y * a
    t = np.empty((n.shape[0], 4), dtype=np.float64)
    t[:, 0] = 1.0 + sign * x * x * a
    t[:, 1] = sign * b
    t[:, 2] = -sign * x
    t[:, :3] /= np.linalg.norm(t[:, :3], axis=1, keepdims=True)
    t[:, 3] = 1.0
    return t.astype(np.float32)
