"""Turn any triangle topology into a triangle list, by the glTF 2.0 specification's rules.

Invariants: output is (T, 3) int64 indices into the primitive's vertices; triangle order follows
the source; winding follows the spec (strip triangle i is (i, i+1, i+2) for even i and
(i, i+2, i+1) for odd i; fan triangle i is (0, i+1, i+2), the spec's (i+1, i+2, 0) rotated so
corner order matches the reference tangent data). Points and lines yield None.
"""

from __future__ import annotations

import numpy as np

POINTS, LINES, LINE_LOOP, LINE_STRIP, TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN = range(7)
TRIANGLE_MODES = (TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN)


def triangle_list(mode: int, indices: np.ndarray) -> np.ndarray | None:
    """`indices` (N,) int64 in source order -> (T, 3) int64, or None for point/line modes."""
    n = indices.shape[0]
    if mode == TRIANGLES:
        return indices[: n - n % 3].reshape(-1, 3)
    if mode == TRIANGLE_STRIP:
        t = max(n - 2, 0)
        i = np.arange(t)
        odd = i & 1
        return np.stack([indices[i], indices[i + 1 + odd], indices[i + 2 - odd]], axis=1)
    if mode == TRIANGLE_FAN:
        t = max(n - 2, 0)
        i = np.arange(t)
        return np.stack([np.broadcast_to(indices[0] if n else 0, t), indices[i + 1],
                         indices[i + 2]], axis=1).astype(np.int64)
    return None
