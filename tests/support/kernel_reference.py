"""The cooker's kernels as they were in numpy, before they were compiled: the yardstick.

Tests check that the compiled kernels (`cooker.weld`, `cooker.order`, `cooker.compile`'s
`world_aabbs`, `cooker.group_rows`) give byte-identical results to these on every input class,
and `benchmarks/bench_kernels.py` times both in one run. Plain numpy, kept verbatim.
"""

from __future__ import annotations

import numpy as np

from cooker.group_rows import group_rows_sorted as group_rows

BITS = 10


def weld(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(vertices (N,), triangles (T,3)) -> (welded (M,), triangles (T',3) int64, dropped)."""
    if triangles.shape[0] == 0:
        return vertices[:0], triangles.reshape(0, 3).astype(np.int64), 0
    first, inverse = group_rows(vertices)
    tri = inverse[triangles]
    keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    dropped = int(triangles.shape[0] - np.count_nonzero(keep))
    tri = tri[keep]
    welded, tri = compact_first_use(take_rows(vertices, first), tri)
    return welded, tri, dropped


def compact_first_use(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """Renumber vertices in order of first use by `triangles`, dropping unused ones.

    Why: the order is deterministic (it depends only on the triangle order) and it gives the
    vertex fetches of consecutive triangles good locality.
    """
    flat = triangles.reshape(-1)
    if flat.size == 0:
        return vertices[:0], triangles.reshape(0, 3).astype(np.int64)
    first_pos = np.full(vertices.shape[0], np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(first_pos, flat, np.arange(flat.size, dtype=np.int64))
    used = np.nonzero(first_pos != np.iinfo(np.int64).max)[0]
    order = used[np.argsort(first_pos[used])]  # first positions are distinct: a total order
    remap = np.empty(vertices.shape[0], dtype=np.int64)
    remap[order] = np.arange(order.shape[0])
    return take_rows(vertices, order), remap[triangles]


def take_rows(records: np.ndarray, index: np.ndarray) -> np.ndarray:
    """records[index] for a structured array, through an opaque-bytes view (6x faster)."""
    raw = np.ascontiguousarray(records).view(np.dtype((np.void, records.dtype.itemsize)))
    return raw[index].view(records.dtype)


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 10 bits of v (uint64)."""
    v = v.astype(np.uint64) & np.uint64(0x3FF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x030000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x0300F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x030C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x09249249)
    return v


def morton_codes(points: np.ndarray) -> np.ndarray:
    """(N, 3) points -> (N,) uint64 30-bit Morton codes relative to the points' bounds."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        return np.zeros(0, dtype=np.uint64)
    lo, hi = p.min(axis=0), p.max(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):  # float32-range extents can overflow
        extent = hi - lo
        finite = np.isfinite(extent) & (extent > 0)
        scale = np.where(finite, ((1 << BITS) - 1) / np.where(finite, extent, 1.0), 0.0)
        q = np.nan_to_num(np.floor((p - lo) * scale), nan=0.0, posinf=0.0, neginf=0.0)
    q = np.clip(q, 0, (1 << BITS) - 1).astype(np.uint64)
    return (_spread_bits(q[:, 0]) << np.uint64(2)) | (_spread_bits(q[:, 1]) << np.uint64(1)) \
        | _spread_bits(q[:, 2])


def morton_order(points: np.ndarray) -> np.ndarray:
    """Stable permutation that sorts `points` along the Morton curve.

    The sort key is (code << 34) | input position, unique per element, so numpy's fast
    unstable sort gives exactly the stable order (a stable sort is ~4x slower here).
    """
    n = np.asarray(points).reshape(-1, 3).shape[0]
    if n >= 1 << 34:
        return np.argsort(morton_codes(points), kind="stable")
    key = (morton_codes(points) << np.uint64(34)) | np.arange(n, dtype=np.uint64)
    return np.argsort(key)


def triangle_order(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Permutation of triangles by the Morton code of their centroids."""
    if triangles.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    centroids = positions.astype(np.float64)[triangles].mean(axis=1)
    return morton_order(centroids)


def world_aabbs(local_min: np.ndarray, local_max: np.ndarray, transforms: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """World boxes of local boxes under (N,4,4) transforms: 8 corners, float64, outward to f32."""
    lo = local_min.astype(np.float64)
    hi = local_max.astype(np.float64)
    m = transforms.astype(np.float64)
    # |M| trick (Arvo): centre transforms exactly, extent through |R|; same box as 8 corners.
    centre = (lo + hi) * 0.5
    half = (hi - lo) * 0.5
    wc = np.einsum("nij,nj->ni", m[:, :3, :3], centre) + m[:, :3, 3]
    we = np.einsum("nij,nj->ni", np.abs(m[:, :3, :3]), half)
    exact_lo, exact_hi = wc - we, wc + we
    out_lo = exact_lo.astype(np.float32)
    out_hi = exact_hi.astype(np.float32)
    # float32 rounding may land inside the exact box: step outward where it did.
    out_lo = np.where(out_lo > exact_lo, np.nextafter(out_lo, np.float32(-np.inf)), out_lo)
    out_hi = np.where(out_hi < exact_hi, np.nextafter(out_hi, np.float32(np.inf)), out_hi)
    return out_lo, out_hi
