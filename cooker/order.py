"""Spatial order along a Morton (Z-order) curve, for triangles and for TLAS instances.

Why: lavapipe's BVH builder follows input order with no spatial sort of its own; tracing a
shuffled 1M-triangle mesh was measured ~1000x slower than the same mesh in spatial order, and a
shuffled 100k-instance TLAS ~700x slower. Sorting by the Morton code of each element's centre
makes neighbours in memory neighbours in space for every builder.

Invariants: 10 bits per axis (30-bit codes) over the set's own bounding box; ties keep input order
(stable sort), so the permutation depends only on the input; a flat or empty box is handled (an
axis of zero extent maps to code 0). For many elements (`cooker.group_rows.use_compiled`) the
codes, centroids and a stable radix sort are compiled loops (`cooker.kernels`) giving the same
permutation as numpy.
"""

from __future__ import annotations

import numpy as np

from .group_rows import use_compiled

BITS = 10


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 10 bits of v (uint64)."""
    v = v.astype(np.uint64) & np.uint64(0x3FF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x030000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x0300F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x030C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x09249249)
    return v


def _quantisation(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, scale) per axis: code = floor((x - lo) * scale), 0 on an axis of no finite extent."""
    lo, hi = p.min(axis=0), p.max(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):  # float32-range extents can overflow
        extent = hi - lo
        finite = np.isfinite(extent) & (extent > 0)
        scale = np.where(finite, ((1 << BITS) - 1) / np.where(finite, extent, 1.0), 0.0)
    return lo, scale


def morton_codes(points: np.ndarray) -> np.ndarray:
    """(N, 3) points -> (N,) uint64 30-bit Morton codes relative to the points' bounds."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        return np.zeros(0, dtype=np.uint64)
    if use_compiled(p.shape[0]):
        from . import kernels

        p = np.ascontiguousarray(p)
        codes = np.empty(p.shape[0], np.uint32)
        kernels.morton_keys(p, *kernels.quantisation(p), codes)
        return codes.astype(np.uint64)
    lo, scale = _quantisation(p)
    with np.errstate(over="ignore", invalid="ignore"):
        q = np.nan_to_num(np.floor((p - lo) * scale), nan=0.0, posinf=0.0, neginf=0.0)
    q = np.clip(q, 0, (1 << BITS) - 1).astype(np.uint64)
    return (_spread_bits(q[:, 0]) << np.uint64(2)) | (_spread_bits(q[:, 1]) << np.uint64(1)) \
        | _spread_bits(q[:, 2])


def morton_order(points: np.ndarray) -> np.ndarray:
    """Stable permutation that sorts `points` along the Morton curve.

    Both sort the key (code << 34) | input position, unique per element, so an unstable order
    of keys is exactly the stable order of codes. Compiled: the codes and keys in one pass, then
    LSD radix passes of 10 bits moving one uint64 each (`cooker.kernels.morton_permutation`).
    numpy: its fast unstable sort (a stable sort is ~4x slower here).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = p.shape[0]
    if n >= 1 << 34:
        return np.argsort(morton_codes(p), kind="stable")
    if use_compiled(n):
        from . import kernels

        p = np.ascontiguousarray(p)
        out = np.empty(n, np.int64)
        kernels.morton_permutation(p, *kernels.quantisation(p), np.empty(n, np.uint64),
                                   np.empty(n, np.uint64), out)
        return out
    key = (morton_codes(p) << np.uint64(34)) | np.arange(n, dtype=np.uint64)
    return np.argsort(key)


def triangle_order(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Permutation of triangles by the Morton code of their centroids."""
    if triangles.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    if use_compiled(triangles.shape[0]):
        from . import kernels

        centres = np.empty((triangles.shape[0], 3), np.float64)
        kernels.centroids(np.asarray(positions), np.ascontiguousarray(triangles), centres)
        return morton_order(centres)
    centroids = positions.astype(np.float64)[triangles].mean(axis=1)
    return morton_order(centroids)
