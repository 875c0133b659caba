"""Exact weld: merge bitwise-identical packed vertices, drop triangles that collapse.

Invariants:
* Two vertices merge iff all 56 bytes are equal (so -0.0 and +0.0 stay apart, and a UV or tangent
  seam always splits): welding never moves a position, normal, UV or tangent.
* A triangle is dropped iff, after the weld, two of its corners are the same vertex. Triangles with
  distinct vertices survive even when their area is zero: the weld has no tolerance to hide behind.
* Triangle order and each triangle's corner order are kept. Output vertices are in first-use
  order of the surviving triangles, and vertices no triangle uses are not kept.
* For many corners (`cooker.group_rows.use_compiled`) the triangle pass is one compiled loop
  (`cooker.kernels`); below, numpy. Both give the same arrays (tests/test_kernels.py).
"""

from __future__ import annotations

import numpy as np

from .group_rows import group_records, group_rows, use_compiled


def weld(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(vertices (N,), triangles (T,3)) -> (welded (M,), triangles (T',3) int64, dropped)."""
    if triangles.shape[0] == 0:
        return vertices[:0], triangles.reshape(0, 3).astype(np.int64), 0
    if use_compiled(triangles.size):
        first, inverse, distinct = group_records(vertices)
        # One pass: corners through the groups, collapsed triangles dropped, first-use order
        # (the groups' own order, where corners come triangle by triangle: no gather).
        order, tri, kept, in_order = _first_use(inverse, triangles, first.shape[0], True)
        welded = distinct if in_order else take_rows(distinct, order)
        return welded, tri, int(triangles.shape[0] - kept)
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
    if use_compiled(flat.size):
        ids = np.arange(vertices.shape[0], dtype=np.int64)
        order, tri, _, _ = _first_use(ids, triangles.reshape(-1, 3), vertices.shape[0], False)
        return take_rows(vertices, order), tri
    first_pos = np.full(vertices.shape[0], np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(first_pos, flat, np.arange(flat.size, dtype=np.int64))
    used = np.nonzero(first_pos != np.iinfo(np.int64).max)[0]
    order = used[np.argsort(first_pos[used])]  # first positions are distinct: a total order
    remap = np.empty(vertices.shape[0], dtype=np.int64)
    remap[order] = np.arange(order.shape[0])
    return take_rows(vertices, order), remap[triangles]


def _first_use(ids: np.ndarray, triangles: np.ndarray, groups: int, drop_collapsed: bool
               ) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """`cooker.kernels.first_use` on arrays allocated here: (group of each output vertex,
    (T', 3) int64 triangles, T', whether the groups are used in their own order)."""
    from . import kernels

    remap = np.full(groups, -1, dtype=np.int64)
    order = np.empty(groups, dtype=np.int64)
    out = np.empty((triangles.shape[0], 3), dtype=np.int64)
    used, kept, in_order = kernels.first_use(ids, np.ascontiguousarray(triangles), drop_collapsed,
                                             remap, order, out)
    return order[:used], out[:kept], kept, in_order


def take_rows(records: np.ndarray, index: np.ndarray) -> np.ndarray:
    """records[index] for a structured array: for many records of whole 8-byte words a
    compiled copy that prefetches the rows it will need (`cooker.kernels.gather_rows`, 2x
    faster on a permutation), else through an opaque-bytes view (6x faster than numpy's
    structured gather)."""
    records = np.ascontiguousarray(records)
    size = records.dtype.itemsize
    if size % 8 == 0 and use_compiled(index.shape[0]):
        from . import kernels

        out = np.empty(index.shape[0], records.dtype)
        kernels.gather_rows(records.view(np.uint64).reshape(-1, size // 8),
                            kernels.row_width(size // 8),
                            np.ascontiguousarray(index, dtype=np.int64),
                            out.view(np.uint64).reshape(-1, size // 8))
        return out
    raw = records.view(np.dtype((np.void, size)))
    return raw[index].view(records.dtype)
