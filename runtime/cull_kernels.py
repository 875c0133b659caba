"""Compiled loops of `runtime.culling`: one pass over the boxes (or spheres), six planes per
box, in float64, with a rounding slack of each box's own.

Invariants (`runtime.culling._rounding_slack` says why they make the tests conservative):
* Inputs are read where they lie (any strides, float32 or float64): the file's 96-byte
  instance records are never repacked by numpy. Each block of `BLOCK` boxes is copied into a
  small float64 structure-of-arrays scratch (a float32 converts exactly), which lets the plane
  loop run in SIMD lanes; the scratch stays in L1.
* Exactly 6 planes of weights per call (callers pad with always-pass rows, weights 0 and
  offset 1): a fixed count is what lets the compiler unroll the planes and vectorise the boxes.
* Box i is rejected only when, for some plane p, ``D < -(a_p m + b_p)``, with D the float64
  distance of the p-vertex (sphere: of the centre, plus the radius) and m the largest absolute
  value among box i's own coordinates (and radius). A NaN anywhere makes every D NaN (its
  weight is 0 or not, 0 * NaN is NaN), which never compares below: the box is kept. A box
  whose m exceeds `limit` (or is NaN) is kept.
* Output: ascending indices of the kept boxes in ``out[:k]``; k is returned.
"""

from __future__ import annotations

import numpy as np

from .jit import jit

BLOCK = 256
"""Boxes per scratch block: 6 x 256 float64 (12 KiB) plus 256 flags sit in L1."""


@jit
def pvertex_indices(mn: np.ndarray, mx: np.ndarray, w: np.ndarray, d: np.ndarray,
                    slack_a: np.ndarray, slack_b: np.ndarray, limit: float,
                    out: np.ndarray) -> int:  # pragma: no cover - compiled
    """`w` (6, 6): plane p's weights over [x0 y0 z0 x1 y1 z1]; its normal component sits in
    the max slot where positive and in the min slot otherwise (that picks the p-vertex)."""
    n = mn.shape[0]
    s = np.empty((6, BLOCK), np.float64)
    keep = np.empty(BLOCK, np.bool_)
    k = 0
    for start in range(0, n, BLOCK):
        c = min(n - start, BLOCK)
        for i in range(c):
            s[0, i] = mn[start + i, 0]
            s[1, i] = mn[start + i, 1]
            s[2, i] = mn[start + i, 2]
            s[3, i] = mx[start + i, 0]
            s[4, i] = mx[start + i, 1]
            s[5, i] = mx[start + i, 2]
        for i in range(c):
            x0, y0, z0, x1, y1, z1 = s[0, i], s[1, i], s[2, i], s[3, i], s[4, i], s[5, i]
            m = max(max(max(abs(x0), abs(y0)), max(abs(z0), abs(x1))), max(abs(y1), abs(z1)))
            rejected = False
            for p in range(6):
                dist = ((w[p, 0] * x0 + w[p, 1] * y0 + w[p, 2] * z0)
                        + (w[p, 3] * x1 + w[p, 4] * y1 + w[p, 5] * z1)) + d[p]
                rejected |= dist < -(slack_a[p] * m + slack_b[p])
            keep[i] = (not rejected) or not (m <= limit)
        for i in range(c):  # branch-free compaction
            out[k] = start + i
            k += keep[i]
    return k


@jit
def sphere_indices(centres: np.ndarray, radii: np.ndarray, w: np.ndarray, d: np.ndarray,
                   slack_a: np.ndarray, slack_b: np.ndarray, limit: float,
                   out: np.ndarray) -> int:  # pragma: no cover - compiled
    """`w` (6, 3): plane normals; the distance is ``n . c + d + r``."""
    n = centres.shape[0]
    s = np.empty((4, BLOCK), np.float64)
    keep = np.empty(BLOCK, np.bool_)
    k = 0
    for start in range(0, n, BLOCK):
        c = min(n - start, BLOCK)
        for i in range(c):
            s[0, i] = centres[start + i, 0]
            s[1, i] = centres[start + i, 1]
            s[2, i] = centres[start + i, 2]
            s[3, i] = radii[start + i]
        for i in range(c):
            cx, cy, cz, r = s[0, i], s[1, i], s[2, i], s[3, i]
            m = max(max(abs(cx), abs(cy)), max(abs(cz), abs(r)))
            rejected = False
            for p in range(6):
                dist = (w[p, 0] * cx + w[p, 1] * cy + w[p, 2] * cz) + (d[p] + r)
                rejected |= dist < -(slack_a[p] * m + slack_b[p])
            keep[i] = (not rejected) or not (m <= limit)
        for i in range(c):
            out[k] = start + i
            k += keep[i]
    return k
