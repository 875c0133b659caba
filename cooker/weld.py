"""Exact weld: merge bitwise-identical packed vertices, drop triangles that collapse.

Invariants:
* Two vertices merge iff all 56 bytes are equal (so -0.0 and +0.0 stay apart, and a UV or tangent
  seam always splits): welding never moves a position, normal, UV or tangent.
* A triangle is dropped iff, after the weld, two of its corners are the same vertex. Triangles with
  distinct vertices survive even when their area is zero: the weld has no tolerance to hide behind.
* Triangle order and each triangle's corner order are kept. Output vertices are in first-use
  order of the surviving triangles, and vertices no triangle uses are not kept.
"""

from __future__ import annotations

import numpy as np


def weld(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(vertices (N,), triangles (T,3)) -> (welded (M,), triangles (T',3) int64, dropped)."""
    if triangles.shape[0] == 0:
        return vertices[:0], triangles.reshape(0, 3).astype(np.int64), 0
    first, inverse = unique_rows(vertices)
    tri = inverse[triangles]
    keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    dropped = int(triangles.shape[0] - np.count_nonzero(keep))
    tri = tri[keep]
    welded, tri = compact_first_use(take_rows(vertices, first), tri)
    return welded, tri, dropped


def unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Group bitwise-identical records: (first index of each group, group id of each row).

    A 64-bit hash of each row is sorted (much faster than sorting 56-byte keys); rows that share a
    hash are then compared in full, and should two different rows ever collide the function falls
    back to sorting the raw bytes, so the result is exact either way. `first[g]` is the smallest
    row index of group g (a true first occurrence, whatever order the sort left equal keys in);
    group ids follow the hash order, and callers renumber (`compact_first_use`, or sorting
    `first`) for an order that depends on the data alone.
    """
    n = rows.shape[0]
    raw = np.ascontiguousarray(rows).view(np.uint8).reshape(n, -1)
    width = raw.shape[1]
    if width % 8 == 0:
        words = raw.view(np.uint64)
    else:
        words = np.zeros((n, (width + 7) // 8 * 8), dtype=np.uint8)
        words[:, :width] = raw
        words = words.view(np.uint64)
    h = np.full(n, 0xCBF29CE484222325, dtype=np.uint64)
    with np.errstate(over="ignore"):
        for k in range(words.shape[1]):  # per 8-byte column, not per row
            h ^= words[:, k]
            h *= np.uint64(0x100000001B3)
            h ^= h >> np.uint64(29)
    order = np.argsort(h)
    hs = h[order]
    new_group = np.empty(n, dtype=bool)
    new_group[:1] = True
    np.not_equal(hs[1:], hs[:-1], out=new_group[1:])
    same_hash = np.nonzero(~new_group)[0]
    if same_hash.size and not np.array_equal(words[order[same_hash]],
                                             words[order[same_hash - 1]]):
        keys = raw.view(np.dtype((np.void, width))).reshape(n)
        _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        return first, inverse.reshape(-1)
    gid_sorted = np.cumsum(new_group) - 1
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = gid_sorted
    first = np.full(int(np.count_nonzero(new_group)), n, dtype=np.int64)
    np.minimum.at(first, inverse, np.arange(n, dtype=np.int64))
    return first, inverse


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
