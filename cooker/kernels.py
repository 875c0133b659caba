"""Compiled loops (numba) of the cooker's whole-array algorithms: exact row grouping, the weld's
triangle pass, Morton codes with a radix sort, and world boxes.

Why compiled: each of these is one pass over its input in a loop, where numpy needs a sort
(grouping, Morton order) or several float64 temporaries per element (world boxes). This module
imports numba; `cooker.group_rows`, `cooker.weld`, `cooker.order` and `cooker.compile` import it
on first use, and only for inputs large enough to repay loading the compiler.

Invariants (each caller's module states what its results mean; these are the loops' own):
* Every kernel gives bit for bit what its numpy counterpart gives (tests/support/
  kernel_reference.py holds those): same float operations in the same order, IEEE semantics
  (no fastmath), so cooked files do not change.
* `group_hashes` groups rows by their hash alone (a recent row of the same 64-bit hash, else
  a table entry of the same slot run and 32-bit tag); `rows_match` then proves every row equal
  to its group's first row, and the caller falls back to an exact sort where it does not (a
  collision) or where probing exceeded its budget (hostile hashes): exactness never rests on
  the hash.
* Outputs and temporaries of the input's size are allocated by the caller, in numpy: numpy
  asks the kernel for huge pages on large arrays and numba's allocator does not, and a fresh
  24 MB array of 4 KB pages costs ~15 ms of page faults on first touch (numpy's: ~2 ms). No
  kernel keeps state.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from runtime.jit import jit

_MIX_WORDS = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9,
                       0xD6E8FEB86659FD93, 0xFF51AFD7ED558CCD, 0xC4CEB9FE1A85EC53,
                       0x27D4EB2F165667C5, 0x94D049BB133111EB], dtype=np.uint64)
_M1 = np.uint64(0xD6E8FEB86659FD93)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_S29 = np.uint64(29)
_S32 = np.uint64(32)
_LOW32 = np.uint64(0xFFFFFFFF)
_RECENT_BITS = 12  # direct-mapped table of recently seen hashes: 2^12 x 8 B, in L1


_PREFETCH_AHEAD = 48
"""Rows between a table slot's prefetch and its probe: enough to cover a cache miss with the
probes of the rows between (measured: 32-64 alike, 8 too few)."""


@intrinsic
def _prefetch(typingctx: Any, array: Any, index: Any) -> Any:  # pragma: no cover - compiled
    """Ask the cache for ``array[index]`` without waiting for it (LLVM's ``llvm.prefetch``:
    read, high locality; a no-op on targets without one). A plain load would do the same
    but hold up every later instruction until the line came; the probe loop then keeps one
    miss in flight instead of dozens."""
    sig = types.void(array, index)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        array_type = signature.args[0]
        view = context.make_array(array_type)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, array_type, view, [args[1]],
                                       wraparound=False)
        byte_ptr = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn = builder.module.declare_intrinsic(
            "llvm.prefetch", [byte_ptr], ir.FunctionType(ir.VoidType(), [byte_ptr] + [i32] * 3))
        builder.call(fn, [builder.bitcast(ptr, byte_ptr), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return sig, codegen


# --------------------------------------------------------------------------- row grouping


@jit
def _hash_words(words: np.ndarray, mix: tuple, out: np.ndarray
                ) -> None:  # pragma: no cover - compiled
    """`row_hashes`' hash of each row, into `out`. The width is the tuple's length, a
    compile-time constant, and the words are read through the flat array: the word loop
    unrolls and the row loop vectorizes (a row per SIMD lane), which neither a run-time width
    nor 2-D indexing allows (measured: 3x slower)."""
    w = len(mix)
    flat = words.reshape(-1)
    for i in range(out.shape[0]):
        acc = np.uint64(w)
        for k in range(w):
            x = flat[i * w + k] + mix[k]
            x ^= x >> _S32
            x *= _M1
            acc += x ^ (x >> _S29)
        acc ^= acc >> _S32
        acc *= _M2
        acc ^= acc >> _S29
        out[i] = acc


@jit
def row_hashes(words: np.ndarray, mix: tuple, out: np.ndarray, earlier: np.ndarray
               ) -> int:  # pragma: no cover - compiled
    """64-bit hash of each row of C-contiguous (N, W) uint64 words, ``W == len(mix)``
    (`mix_words`): every word plus its constant mixed on its own (the multiplies are
    independent, so they overlap), summed, and the sum mixed again (`_hash_words`).

    A direct-mapped table of recent hashes and their rows then sets ``earlier[i]`` to an
    earlier row with row i's hash, or -1 where none is recent: a mesh's repeated corners come
    close together, and `group_hashes` gives such a row the earlier row's group without a
    probe. Returns the count of -1s: at least the number of distinct hashes, so the
    grouping's table can be sized once from it. Two loops rather than one: the hash loop
    vectorizes only on its own, and the second reads the hashes back at a few ms per 3M."""
    _hash_words(words, mix, out)
    recent_hash = np.zeros(1 << _RECENT_BITS, np.uint64)
    recent_row = np.full(1 << _RECENT_BITS, -1, np.int64)
    rmask = np.uint64((1 << _RECENT_BITS) - 1)
    misses = 0
    for i in range(out.shape[0]):
        h = out[i]
        r = np.int64(h & rmask)
        j = recent_row[r] if recent_hash[r] == h else -1  # a select: hits come at random
        earlier[i] = j
        misses += j < 0
        recent_hash[r] = h
        recent_row[r] = i
    return misses


def mix_words(width: int) -> tuple:
    """`row_hashes`' per-word constants for rows of `width` words (its tuple argument)."""
    return tuple(_MIX_WORDS[k & 7] for k in range(width))


@jit
def group_hashes(hashes: np.ndarray, table: np.ndarray, first: np.ndarray, ids: np.ndarray,
                 probe_budget: int) -> int:  # pragma: no cover - compiled
    """Number rows by first appearance of their hash: ``ids[i]`` is the group of row i,
    ``first[g]`` the first row of group g; returns the group count, or -1 once the probes
    exceed `probe_budget` (many hashes on one slot run: hostile input) or the groups fill
    half the table (more distinct hashes than `row_hashes` counted: impossible unless the
    hashes were not its own).

    `ids` comes in as `row_hashes`'s ``earlier``: a row with an earlier row of its hash
    takes that row's group. The others probe `table`, zeroed, a power of two of uint64
    entries, ``low 32 hash bits << 32 | group + 1`` placed by the high hash bits (linear
    probing): 8 bytes a slot, allocated once, so the loop is a load, a compare and a store
    per row, and the slot is prefetched `_PREFETCH_AHEAD` rows before (the table is larger
    than the caches wherever most rows are distinct). A row joins the group whose entry
    carries its slot run and 32-bit tag; `rows_match` proves it."""
    n = hashes.shape[0]
    bits = 0
    while (1 << bits) < table.shape[0]:
        bits += 1
    mask = (1 << bits) - 1
    shift = np.uint64(64 - bits)
    capacity = table.shape[0] // 2
    groups = 0
    probes = 0
    for i in range(n):
        if i + _PREFETCH_AHEAD < n:  # the slot a later row probes first, on its way already
            _prefetch(table, np.int64(hashes[i + _PREFETCH_AHEAD] >> shift))
        j = ids[i]
        if j >= 0:
            ids[i] = ids[j]
            continue
        h = hashes[i]
        tag = h << _S32
        slot = np.int64(h >> shift)
        while True:
            probes += 1
            entry = table[slot]
            if entry == 0:
                if groups == capacity:
                    return -1
                g = groups
                table[slot] = tag | np.uint64(g + 1)
                first[g] = i
                groups += 1
                break
            if (entry ^ tag) <= _LOW32:
                g = np.int64(entry & _LOW32) - 1
                break
            slot = (slot + 1) & mask
        if probes > probe_budget:
            return -1
        ids[i] = g
    return groups


@jit
def rows_match(words: np.ndarray, width: tuple, first: np.ndarray, ids: np.ndarray,
               distinct: np.ndarray) -> bool:  # pragma: no cover - compiled
    """True iff every row's words equal those of its group's first row, for C-contiguous
    (N, W) words, ``W == len(width)`` (`row_width`: unrolled word loops). A row that is its
    group's first has nothing to compare (most rows, where few repeat); it is copied to
    ``distinct[group]`` instead where `distinct` has rows (G, W), so a caller that wants the
    distinct rows gets them from this pass over the words rather than from a gather of
    scattered rows. Pass a (0, W) `distinct` to copy nothing.

    The first differing row returns at once: besides ending a collision's pass early, the
    early exit keeps LLVM from turning the compare into a vector loop of gathers of both
    rows (measured 4x slower than this scalar loop)."""
    w = len(width)
    flat = words.reshape(-1)
    out = distinct.reshape(-1)
    copy = distinct.shape[0] > 0
    for i in range(ids.shape[0]):
        g = ids[i]
        r = first[g]
        if r == i:
            if copy:
                for k in range(w):
                    out[g * w + k] = flat[i * w + k]
            continue
        differ = np.uint64(0)
        for k in range(w):
            differ |= flat[i * w + k] ^ flat[r * w + k]
        if differ != 0:
            return False
    return True


def row_width(width: int) -> tuple:
    """A tuple of `width` zeros: a kernel's row width as a compile-time constant (its length),
    so the word loops unroll. Each width compiles once."""
    return (0,) * width


# --------------------------------------------------------------------------- weld


@jit
def first_use(ids: np.ndarray, triangles: np.ndarray, drop_collapsed: bool, remap: np.ndarray,
              order: np.ndarray, out: np.ndarray
              ) -> tuple[int, int, bool]:  # pragma: no cover - compiled
    """One pass over the triangles: corners mapped through `ids`, a triangle dropped when two
    of its corners land on one group (if `drop_collapsed`), survivors renumbered in order of
    first use into `out` (T, 3). `remap` (G,) is all -1; ``order[v]`` becomes the group of
    output vertex v. Returns (vertices used, triangles kept, whether ``order[:used]`` is
    ``arange(G)``: the triangles first use the groups in their own order, as a mesh's
    corners listed triangle by triangle do, and the caller's rows need no gather)."""
    t = triangles.shape[0]
    groups = remap.shape[0]
    used = 0
    kept = 0
    in_order = True
    for i in range(t):
        a = ids[triangles[i, 0]]
        b = ids[triangles[i, 1]]
        c = ids[triangles[i, 2]]
        if drop_collapsed and (a == b or b == c or a == c):
            continue
        for j, g in enumerate((a, b, c)):
            v = remap[g]
            if v < 0:
                v = used
                remap[g] = v
                order[v] = g
                in_order &= g == v
                used += 1
            out[kept, j] = v
        kept += 1
    return used, kept, in_order and used == groups


@jit
def gather_rows(words: np.ndarray, width: tuple, index: np.ndarray, out: np.ndarray
                ) -> None:  # pragma: no cover - compiled
    """``out[j] = words[index[j]]`` for C-contiguous (N, W) uint64 rows, ``W == len(width)``
    (`row_width`: the word loop unrolls, 2x faster than a run-time width), each source row
    prefetched `_PREFETCH_AHEAD` rows before it is copied: a renumbering's index is a
    permutation, and numpy's gather waits for one missing row at a time."""
    w = len(width)
    flat = words.reshape(-1)
    dst = out.reshape(-1)
    n = index.shape[0]
    for j in range(n):
        if j + _PREFETCH_AHEAD < n:
            _prefetch(flat, index[j + _PREFETCH_AHEAD] * w)
        r = index[j]
        for k in range(w):
            dst[j * w + k] = flat[r * w + k]


# --------------------------------------------------------------------------- Morton order


def _spread_table() -> np.ndarray:
    """(1024,) uint32: each 10-bit value with two zero bits inserted between its bits."""
    v = np.arange(1 << 10, dtype=np.uint32)
    out = np.zeros(1 << 10, np.uint32)
    for b in range(10):  # per bit, at import
        out |= ((v >> b) & 1) << (3 * b)
    return out


_SPREAD = _spread_table()  # 4 KB, stays in L1: one load per axis instead of 8 shifts and masks
_RADIX_BITS = 10
_INDEX_BITS = 34
"""A sort item is ``code << 34 | position``: one uint64 moves per element and pass (the code
above the position, so an unstable compare of items is the stable order of codes), for up
to 2^34 elements."""


@jit
def _quantise(x: float, lo: float, scale: float) -> np.int64:  # pragma: no cover - compiled
    """numpy's ``clip(nan_to_num(floor((x - lo) * scale), 0, 0, 0), 0, 1023)``, one value."""
    q = np.floor((x - lo) * scale)
    if not (q > 0.0):  # NaN and -inf map to 0 (nan_to_num), as do negatives (clip)
        return np.int64(0)
    if q >= 1023.0:  # +inf maps to 0 (nan_to_num's posinf=0) ...
        return np.int64(0) if q == np.inf else np.int64(1023)
    return np.int64(q)


@jit
def _code(points: np.ndarray, i: int, lo: np.ndarray, scale: np.ndarray, spread: np.ndarray
          ) -> np.uint64:  # pragma: no cover - compiled
    """The 30-bit Morton code of point i: x's bits above y's above z's, per level."""
    return ((np.uint64(spread[_quantise(points[i, 0], lo[0], scale[0])]) << np.uint64(2))
            | (np.uint64(spread[_quantise(points[i, 1], lo[1], scale[1])]) << np.uint64(1))
            | np.uint64(spread[_quantise(points[i, 2], lo[2], scale[2])]))


@jit
def morton_keys(points: np.ndarray, lo: np.ndarray, scale: np.ndarray, out: np.ndarray
                ) -> None:  # pragma: no cover - compiled
    """(N,) uint32 30-bit codes of (N, 3) float64 points, quantised as `cooker.order` does."""
    spread = _SPREAD
    for i in range(points.shape[0]):
        out[i] = np.uint32(_code(points, i, lo, scale, spread))


@jit
def centroids(positions: np.ndarray, triangles: np.ndarray, out: np.ndarray
              ) -> None:  # pragma: no cover - compiled
    """(T, 3) float64 centroids into `out`, as numpy's
    ``positions.astype(f64)[tri].mean(axis=1)``: ((p0 + p1) + p2) / 3 per coordinate."""
    for i in range(triangles.shape[0]):
        a, b, c = triangles[i, 0], triangles[i, 1], triangles[i, 2]
        for j in range(3):
            out[i, j] = ((np.float64(positions[a, j]) + np.float64(positions[b, j]))
                         + np.float64(positions[c, j])) / 3.0


@jit
def quantisation(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
    """`cooker.order._quantisation` in one pass: per axis the bounds (NaN where the axis holds a
    NaN, as numpy's min and max give) and ``1023 / extent``, 0 without a finite extent.

    Bounds and NaN flags live in scalars and update by selects, not branches: the loop
    streams at memory speed whatever order the values come in."""
    lo0 = lo1 = lo2 = np.inf
    hi0 = hi1 = hi2 = -np.inf
    nan0 = nan1 = nan2 = False
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        lo0 = x if x < lo0 else lo0
        hi0 = x if x > hi0 else hi0
        nan0 |= x != x
        lo1 = y if y < lo1 else lo1
        hi1 = y if y > hi1 else hi1
        nan1 |= y != y
        lo2 = z if z < lo2 else lo2
        hi2 = z if z > hi2 else hi2
        nan2 |= z != z
    lo = np.array([lo0, lo1, lo2])
    hi = np.array([hi0, hi1, hi2])
    nan = np.array([nan0, nan1, nan2])
    scale = np.zeros(3)
    for j in range(3):
        if nan[j]:
            lo[j] = np.nan
            hi[j] = np.nan
        extent = hi[j] - lo[j]
        if np.isfinite(extent) and extent > 0.0:
            scale[j] = 1023.0 / extent
    return lo, scale


@jit
def _radix_items(items: np.ndarray, count: np.ndarray, spare: np.ndarray, out: np.ndarray
                 ) -> None:  # pragma: no cover - compiled
    """The positions of `items` (``code << 34 | position``) in stable code order, into the
    int64 `out`, by LSD passes of 10 bits over the codes, given each pass's digit histogram
    (3, 1024); `spare` is scratch of the items' size (both it and `items` are overwritten).

    LSD passes are stable, and each moves one uint64 per element. A pass whose digit is the
    same for every element moves nothing and is skipped; the last pass writes the positions
    straight into the result."""
    n = items.shape[0]
    digit_mask = np.uint64((1 << _RADIX_BITS) - 1)
    index_mask = np.uint64((1 << _INDEX_BITS) - 1)
    passes = [d for d in range(count.shape[0]) if count[d].max() != n]
    if not passes:
        for i in range(n):
            out[i] = np.int64(items[i] & index_mask)
        return
    for d in passes:
        at = 0
        for b in range(count.shape[1]):
            c = count[d, b]
            count[d, b] = at
            at += c
        shift = np.uint64(_INDEX_BITS + _RADIX_BITS * d)
        if d == passes[-1]:
            for i in range(n):
                x = items[i]
                b = (x >> shift) & digit_mask
                dst = count[d, b]
                count[d, b] = dst + 1
                out[dst] = np.int64(x & index_mask)
            break
        for i in range(n):
            x = items[i]
            b = (x >> shift) & digit_mask
            dst = count[d, b]
            count[d, b] = dst + 1
            spare[dst] = x
        items, spare = spare, items


@jit
def _add_digits(count: np.ndarray, code: np.uint64) -> None:  # pragma: no cover - compiled
    """Count a 30-bit code's three 10-bit digits in the (3, 1024) histogram."""
    count[0, code & np.uint64(1023)] += 1
    count[1, (code >> np.uint64(10)) & np.uint64(1023)] += 1
    count[2, code >> np.uint64(20)] += 1


@jit
def stable_radix_order(keys: np.ndarray, items: np.ndarray, spare: np.ndarray, out: np.ndarray
                       ) -> None:  # pragma: no cover - compiled
    """The stable argsort of (N,) uint32 keys below 2^30 into the int64 `out`, exactly
    ``argsort(kind="stable")`` (`_radix_items`: ties keep input order); `items` and `spare`
    are (N,) uint64 scratch."""
    count = np.zeros((3, 1 << _RADIX_BITS), np.int64)
    for i in range(keys.shape[0]):
        k = np.uint64(keys[i])
        items[i] = (k << np.uint64(_INDEX_BITS)) | np.uint64(i)
        _add_digits(count, k)
    _radix_items(items, count, spare, out)


@jit
def morton_permutation(points: np.ndarray, lo: np.ndarray, scale: np.ndarray,
                       items: np.ndarray, spare: np.ndarray, out: np.ndarray
                       ) -> None:  # pragma: no cover - compiled
    """`stable_radix_order` of `morton_keys`, with the codes, the sort items and the digit
    histograms made in one pass over the points."""
    count = np.zeros((3, 1 << _RADIX_BITS), np.int64)
    spread = _SPREAD
    for i in range(points.shape[0]):
        k = _code(points, i, lo, scale, spread)
        items[i] = (k << np.uint64(_INDEX_BITS)) | np.uint64(i)
        _add_digits(count, k)
    _radix_items(items, count, spare, out)


# --------------------------------------------------------------------------- world boxes


@intrinsic
def _f32_bits(typingctx: Any, value: Any) -> Any:  # pragma: no cover - compiled
    """A float32's bits as an int32 (LLVM's ``bitcast``: no instruction, no memory): the
    outward step is integer arithmetic on the bits, and a store of the float followed by a
    load of its bits through a uint32 view of the output made a round trip through memory."""
    sig = types.int32(types.float32)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.bitcast(args[0], ir.IntType(32))

    return sig, codegen


@jit
def _outward(value: np.float32, down: bool, inward: bool) -> np.uint32:  # pragma: no cover
    """The bits of float32 `value`, moved one ulp toward -inf (`down`) or +inf where it
    rounded `inward`, as ``nextafter``: a negative float's bits grow toward -inf and shrink
    toward +inf, a positive one's the other way (a select on the sign, not a branch: half
    the values step, at random). -0 stepping down becomes the smallest negative subnormal and
    +0 stepping up the smallest positive one, as `nextafter` does; +0 never steps down nor -0
    up (where the sign rule alone would be wrong), because `value` is the float64 bound
    rounded to nearest, which keeps its sign: +0 comes from a bound >= 0, so it is not above
    it, and -0 from one <= 0. Infinities step to the largest finite float; NaN never rounds
    inward (its compares are false)."""
    b = _f32_bits(value)
    s = np.int32(inward)
    grow = np.int32(b < 0) if down else np.int32(b >= 0)
    return np.uint32(b + (s if grow else -s))


@jit
def world_boxes(lo: np.ndarray, hi: np.ndarray, m: np.ndarray, out_lo: np.ndarray,
                out_hi: np.ndarray) -> None:  # pragma: no cover - compiled
    """Arvo's |M| box transform per instance in float64, rounded outward to float32, with the
    exact operation order of `cooker.compile.world_aabbs`'s numpy form: numpy's einsum sums a
    3-term contraction in two accumulators (even and odd terms) onto a zeroed output,
    ``((0 + a0 b0) + a2 b2) + a1 b1``, bit for bit (signed zeros included; the test pins
    it). `out_lo`/`out_hi` are C-contiguous (N, 3) float32; a float32 that rounded inward
    steps one ulp outward on its bits (`_outward`), and each is stored once, as its bits."""
    lo_bits = out_lo.view(np.uint32)
    hi_bits = out_hi.view(np.uint32)
    n = lo.shape[0]
    for i in range(n):
        c0 = (np.float64(lo[i, 0]) + np.float64(hi[i, 0])) * 0.5
        c1 = (np.float64(lo[i, 1]) + np.float64(hi[i, 1])) * 0.5
        c2 = (np.float64(lo[i, 2]) + np.float64(hi[i, 2])) * 0.5
        h0 = (np.float64(hi[i, 0]) - np.float64(lo[i, 0])) * 0.5
        h1 = (np.float64(hi[i, 1]) - np.float64(lo[i, 1])) * 0.5
        h2 = (np.float64(hi[i, 2]) - np.float64(lo[i, 2])) * 0.5
        for r in range(3):
            m0 = np.float64(m[i, r, 0])
            m1 = np.float64(m[i, r, 1])
            m2 = np.float64(m[i, r, 2])
            wc = ((0.0 + m0 * c0) + m2 * c2) + m1 * c1
            wc = wc + np.float64(m[i, r, 3])
            we = ((0.0 + abs(m0) * h0) + abs(m2) * h2) + abs(m1) * h1
            e_lo = wc - we
            e_hi = wc + we
            f_lo = np.float32(e_lo)
            f_hi = np.float32(e_hi)
            lo_bits[i, r] = _outward(f_lo, True, np.float64(f_lo) > e_lo)
            hi_bits[i, r] = _outward(f_hi, False, np.float64(f_hi) < e_hi)
