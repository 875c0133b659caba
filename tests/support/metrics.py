"""Error measures shared by tests (which bound them) and benchmarks (which chart them).

Computed in float64 whatever the input dtype, so the measure adds no error of its own at the
sizes asserted (hundredths of a degree).
"""

from __future__ import annotations

import numpy as np


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between row vectors, well conditioned near zero (atan2 of |a x b| and a . b)."""
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1),
                                 np.sum(a * b, axis=1)))


def onto_plane(vectors: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Each row of `vectors` projected onto the plane of its normal, normalised first (a zero
    normal leaves the vector as it is)."""
    n = normals.astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    v = vectors.astype(np.float64)
    return v - n * np.sum(n * v, axis=1, keepdims=True)
