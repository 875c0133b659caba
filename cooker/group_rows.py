"""Exact row grouping: which rows of one or more arrays are the same bytes.

The one kernel behind every exact weld of the cooker: packed vertices (`cooker.weld`), TLAS
keys (`cooker.compile`), MikkTSpace and Lengyel corner welds, smooth normals' shared positions
and repair's full-vertex classes. Each caller decides what "equal" means by the bytes it hands
in (folding -0.0 into +0.0 first, say); the kernel itself compares bytes and nothing else.

Invariants:
* Rows i and j get one id iff all their bytes are equal (every column's row, concatenated).
  No tolerance, no float semantics: -0.0 and +0.0 differ, and so do two NaN bit patterns,
  while one NaN pattern equals itself.
* Groups are numbered in order of first appearance: ``first`` is ascending, ``first[g]`` is
  the smallest row index of group g and ``ids[first] == arange(G)``. The numbering depends on
  the data alone, never on a sort's tie order or on the hash.
* Exact whatever the hash does: rows are sorted by a hash, rows that share a hash are compared
  in full, and the rows of any run of equal hashes that holds different rows (a collision) are
  grouped by an exact sort of their bytes instead.
Two implementations, one result: for large inputs (`use_compiled`) the compiled kernels of
`cooker.kernels` hash every row (noting a recent row of the same hash, and counting an upper
bound of the distinct hashes on the way), group the rows in one pass (a row with such a recent
row takes its group; the others probe an 8-byte-slot table sized once from that bound), and
prove every row equal to its group's first row (a hash collision or a hostile input that
exhausts the probe budget falls back to the sort below, so the result never rests on the hash).
`group_records` also returns the distinct records, copied by that proving pass.
Below that, and as that fallback, `group_rows_sorted`: a handful of whole-array numpy passes
plus one sort of the hashes; its only Python loop runs over the row's 8-byte words.
"""

from __future__ import annotations

import sys

import numpy as np

_SEED = np.uint64(0xCBF29CE484222325)
_MULTIPLIER = np.uint64(0x9E3779B97F4A7C15)  # 2^64 / golden ratio: spreads every input bit
_SHIFT = np.uint64(29)
COMPILED_MIN_ROWS = 1 << 16
"""From this many rows the compiled kernels run once the compiler is loaded (a cook that
generates tangents loads it): below, numpy takes a few milliseconds."""
COLD_MIN_ROWS = 1 << 23
"""From this many rows the compiled kernels run even where the compiler is not loaded yet:
loading it and its cache costs a fresh process 1-2 s (benchmarks/bench_kernels.py measures
it), which the kernels win back only on inputs this large (numpy: ~130 ns a row, the kernels
a fifth of that)."""


def use_compiled(n: int) -> bool:
    """Whether `n` elements go to `cooker.kernels` (the results are the same either way)."""
    return n >= COMPILED_MIN_ROWS and (n >= COLD_MIN_ROWS or "numba" in sys.modules)
PROBE_BUDGET_PER_ROW = 8
"""Table probes allowed per row before the compiled grouping gives up for the sort (a well
spread hash averages under 1.5 at the table's load of at most 1/2)."""


def group_rows(*columns: np.ndarray, ids_dtype: type[np.signedinteger] = np.int64
               ) -> tuple[np.ndarray, np.ndarray]:
    """(first (G,) int64, ids (N,) `ids_dtype`) of the rows of `columns`; see the module
    invariants.

    Each column is an array whose first axis is the row (a structured array, or (N, k) numbers
    of any dtype); a row's key is its bytes in every column, in order. ``ids_dtype=np.int32``
    halves the ids where N fits it (int64 beyond): for a caller whose peak is the grouping of
    millions of rows.
    """
    if not columns:
        raise ValueError("group_rows needs at least one column")
    n = columns[0].shape[0]
    ids_dtype = ids_dtype if n <= np.iinfo(ids_dtype).max else np.int64
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=ids_dtype)
    words = _row_words(columns)
    if use_compiled(n):
        found = _group_compiled(words, None, ids_dtype)
        if found is not None:
            return found[0], found[1]
    first, ids = _group_sorted(words)
    return first, ids.astype(ids_dtype, copy=False)


def group_records(records: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`group_rows(records)` and the distinct records, ``records[first]``.

    Compiled, for records of whole 8-byte words, the pass that proves the groups copies each
    group's first record as it reads it: one pass over the records instead of a second,
    scattered read of the first ones."""
    n = records.shape[0]
    if n and records.dtype.itemsize % 8 == 0 and use_compiled(n):
        words = _row_words((records,))
        found = _group_compiled(words, records.dtype)
        if found is not None:
            return found
        first, ids = _group_sorted(words)  # unproven: sort, as group_rows does
    else:
        first, ids = group_rows(records)
    raw = np.ascontiguousarray(records).view(np.dtype((np.void, records.dtype.itemsize)))
    return first, ids, raw[first].view(records.dtype)


def group_rows_sorted(*columns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`group_rows` by the numpy sort alone, whatever the size (the compiled path's fallback and
    its yardstick in tests and benchmarks)."""
    if not columns:
        raise ValueError("group_rows needs at least one column")
    if columns[0].shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return _group_sorted(_row_words(columns))


def _group_compiled(words: np.ndarray, dtype: np.dtype | None,
                    ids_dtype: type[np.signedinteger] = np.int64
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The compiled grouping, or None where it cannot prove its result (then sort); with a
    `dtype` (whole words), the distinct rows as records of it, else an empty third array.
    `ids_dtype` must hold every row index (the ids hold earlier rows first)."""
    from . import kernels

    n, w = words.shape
    if n >= 1 << 32:  # a table entry holds the group + 1 in 32 bits
        return None
    hashes = np.empty(n, dtype=np.uint64)
    ids = np.empty(n, dtype=ids_dtype)
    distinct_at_most = kernels.row_hashes(words, kernels.mix_words(w), hashes, ids)
    # Load at most 1/2 whatever the data: one probe and one cache miss a row, mostly.
    table = np.zeros(1 << max(10, (2 * distinct_at_most - 1).bit_length()), dtype=np.uint64)
    first = np.empty(table.shape[0] // 2, dtype=np.int64)
    groups = kernels.group_hashes(hashes, table, first, ids, PROBE_BUDGET_PER_ROW * n)
    del hashes, table
    if groups < 0:
        return None
    first = first[:groups].copy()
    distinct = np.empty((groups if dtype is not None else 0, w), dtype=np.uint64)
    if not kernels.rows_match(words, kernels.row_width(w), first, ids, distinct):
        return None
    if dtype is None:
        return first, ids, distinct
    return first, ids, distinct.view(dtype).reshape(groups)


def _group_sorted(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The numpy grouping of (N > 0, W) words: sort by hash, compare neighbours, regroup clashes."""
    n = words.shape[0]
    # Sort (hash, row) packed in one u64: the row index takes the low bits, the hash the rest.
    # A plain sort of values is ~3x faster than an argsort, and rows come out in index order
    # within each run of equal hashes, so a run's first row is its smallest.
    index_bits = max(1, (n - 1).bit_length())
    low = np.uint64((1 << index_bits) - 1)
    packed = np.sort((_hash(words) & ~low) | np.arange(n, dtype=np.uint64))
    order = (packed & low).astype(np.int64)
    run_start = np.empty(n, dtype=bool)
    run_start[0] = True
    np.not_equal(packed[1:] >> np.uint64(index_bits), packed[:-1] >> np.uint64(index_bits),
                 out=run_start[1:])
    rep = order[run_start][np.cumsum(run_start) - 1]  # per sorted row: its run's first row
    # Exactness: every row must equal the one before it within a run; a run holding different
    # rows (a hash collision) is regrouped by its bytes alone.
    clash = _differs_from_previous(words, order) & ~run_start[1:]
    if clash.any():
        _regroup_clashing_runs(words, order, run_start, rep, clash)
    is_first = np.zeros(n, dtype=bool)
    is_first[rep] = True
    rank = np.cumsum(is_first) - 1
    ids = np.empty(n, dtype=np.int64)
    ids[order] = rank[rep]
    return np.flatnonzero(is_first), ids


def _row_words(columns: tuple[np.ndarray, ...]) -> np.ndarray:
    """Each row's key (N > 0 rows) as contiguous (N, W) uint64 words, zero-padded."""
    n = columns[0].shape[0]
    if any(c.shape[0] != n for c in columns):
        raise ValueError("every column of group_rows needs the same number of rows")
    parts = [np.ascontiguousarray(c).view(np.uint8).reshape(n, -1) for c in columns]
    width = sum(p.shape[1] for p in parts)
    if len(parts) == 1 and width % 8 == 0:
        return parts[0].view(np.uint64)
    padded = np.zeros((n, -(-width // 8) * 8), dtype=np.uint8)
    at = 0
    for p in parts:  # per column, not per row
        padded[:, at:at + p.shape[1]] = p
        at += p.shape[1]
    return padded.view(np.uint64)


def _hash(words: np.ndarray) -> np.ndarray:
    """(N,) uint64 multiply-xorshift hash of each row's words; its high bits are well mixed."""
    h = np.full(words.shape[0], _SEED, dtype=np.uint64)
    with np.errstate(over="ignore"):
        for k in range(words.shape[1]):  # per 8-byte word of the key, not per row
            h ^= words[:, k]
            h *= _MULTIPLIER
            h ^= h >> _SHIFT
    return h


def _differs_from_previous(words: np.ndarray, order: np.ndarray) -> np.ndarray:
    """(N-1,) bool: sorted row k+1 differs from sorted row k in some byte."""
    n, w = words.shape
    # Gather whole rows as opaque items: a fraction of the cost of a (N, W) fancy gather.
    ks = words.view(np.dtype((np.void, 8 * w))).reshape(n)[order].view(np.uint64).reshape(n, w)
    differ = ks[1:, 0] != ks[:-1, 0]
    for k in range(1, w):  # per word, not per row
        differ |= ks[1:, k] != ks[:-1, k]
    return differ


def _regroup_clashing_runs(words: np.ndarray, order: np.ndarray, run_start: np.ndarray,
                           rep: np.ndarray, clash: np.ndarray) -> None:
    """Set `rep` (per sorted row, its group's smallest row) right inside runs that clash.

    Equal rows always share a hash, so grouping the rows of the clashing runs by their bytes
    (an exact lexicographic sort, on those few rows only) finds every group they hold.
    """
    run_id = np.cumsum(run_start) - 1
    members = np.flatnonzero(np.isin(run_id, run_id[1:][clash]))
    rows = order[members]
    keys = words[rows].view(np.dtype((np.void, 8 * words.shape[1]))).reshape(-1)
    _, inverse = np.unique(keys, return_inverse=True)
    smallest = np.full(int(inverse.max()) + 1, order.shape[0], dtype=np.int64)
    np.minimum.at(smallest, inverse.reshape(-1), rows)
    rep[members] = smallest[inverse.reshape(-1)]
