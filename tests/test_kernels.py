"""The compiled kernels (`cooker.kernels`) give byte for byte what the cooker's own numpy path
gives (forced by `tests/support/kernel_reference.py`), on every input class: empty, one element,
NaN, infinities, huge, signed zeros, degenerate, collapsed, duplicated, and hostile hashes."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cooker import compile as compile_stage
from cooker import group_rows as gr
from cooker import kernels, order, weld  # kernels: numba is loaded for the compiled path
from runtime import format as fmt
from tests.support import kernel_reference as ref


@pytest.fixture
def path(monkeypatch) -> str:
    """Run the code under test on the compiled kernels at every size (threshold 1;
    `cooker.kernels` is imported, so numba is loaded); `ref` runs the same stage on numpy."""
    monkeypatch.setattr(gr, "COMPILED_MIN_ROWS", 1)
    monkeypatch.setattr(gr, "COLD_MIN_ROWS", 1 << 62)
    return "compiled"


def _vertices(rng: np.random.Generator, n: int, distinct: int) -> np.ndarray:
    """Packed vertices drawn from `distinct` prototypes with hostile floats among them."""
    proto = np.zeros(distinct, fmt.VERTEX_DTYPE)
    raw = proto.view(np.uint8).reshape(distinct, -1)
    raw[:] = rng.integers(0, 256, raw.shape, dtype=np.uint8)
    pos = proto["position"]
    special = np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 3e38, -3e38, 1e-45], np.float32)
    pick = rng.random(pos.shape) < 0.3
    pos[pick] = special[rng.integers(0, len(special), pick.sum())]
    return proto[rng.integers(0, distinct, n)]


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


CASES = settings(max_examples=25, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow,
                                        HealthCheck.function_scoped_fixture])


# ------------------------------------------------------------------ group_rows, weld


@CASES
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 3000), distinct=st.integers(1, 400))
def test_group_rows_equals_the_sort_on_duplicated_rows(path: str, seed: int, n: int,
                                                       distinct: int) -> None:
    rng = np.random.default_rng(seed)
    v = _vertices(rng, n, distinct)
    small = v["uv0"].view(np.uint8)[:, :3]  # a 3-byte key: padded to one word
    for cols in ((v,), (v["position"], v["uv0"]), (small,)):
        got, want = gr.group_rows(*cols), ref.group_rows(*cols)
        assert _same(got[0], want[0]) and _same(got[1], want[1])


def _one_hash_for_all(earlier_of: Callable[[int], np.ndarray]) -> Callable[..., int]:
    """A stand-in for `kernels.row_hashes` giving every row hash 7 and, as each row's recent
    row of that hash, ``earlier_of(N)``."""
    def row_hashes(words: np.ndarray, mix: tuple, out: np.ndarray, earlier: np.ndarray) -> int:
        out.fill(7)
        earlier[:] = earlier_of(len(earlier))
        return 1
    return row_hashes


def test_group_rows_exactness_never_rests_on_the_hash(monkeypatch) -> None:
    """Every row hashing alike (a collision on every pair, met through the table or through
    the recent rows), two different rows built to one real hash, or a probe budget of 0 (the
    guard against hostile hashes piling onto one slot): the compiled path must notice and
    sort."""
    monkeypatch.setattr(gr, "COMPILED_MIN_ROWS", 1)
    v = _vertices(np.random.default_rng(3), 5000, 300)
    want = ref.group_rows(v)
    for earlier_of in (lambda n: np.full(n, -1), lambda n: np.arange(-1, n - 1)):
        monkeypatch.setattr(kernels, "row_hashes", _one_hash_for_all(earlier_of))
        got = gr.group_rows(v)
        assert _same(got[0], want[0]) and _same(got[1], want[1])
    monkeypatch.undo()
    monkeypatch.setattr(gr, "COMPILED_MIN_ROWS", 1)
    # A real collision of the row hash, in consecutive rows: the recent-row shortcut and the
    # table both see one hash for two different rows.
    a = np.arange(1, 8, dtype=np.uint64)
    rows = np.stack([a, _colliding_row(a)] * 40)
    hashes, earlier = np.empty(len(rows), np.uint64), np.empty(len(rows), np.int64)
    kernels.row_hashes(rows, kernels.mix_words(rows.shape[1]), hashes, earlier)
    assert hashes[0] == hashes[1] and not np.array_equal(rows[0], rows[1])
    assert earlier[1] == 0  # the shortcut points at a different row: the proof must catch it
    got = gr.group_rows(rows)
    assert got[0].tolist() == [0, 1] and got[1].tolist() == [0, 1] * 40
    monkeypatch.undo()
    monkeypatch.setattr(gr, "COMPILED_MIN_ROWS", 1)
    monkeypatch.setattr(gr, "PROBE_BUDGET_PER_ROW", 0)
    got = gr.group_rows(v)
    assert _same(got[0], want[0]) and _same(got[1], want[1])
    # The kernel itself gives up past its budget rather than probing on.
    words = gr._row_words((v,))
    hashes = np.zeros(len(v), np.uint64)
    i = np.arange(len(v), dtype=np.uint64)
    hashes[:] = (i << np.uint64(40)) | i  # distinct hashes and tags, a few long slot runs
    first, ids = np.empty(len(v), np.int64), np.full(len(v), -1, np.int64)
    table = np.zeros(1 << 14, np.uint64)
    assert kernels.group_hashes(hashes, table, first, ids, 8 * len(v)) == -1
    # More distinct hashes than the table was sized for (half its slots): it gives up too.
    table = np.zeros(1 << 10, np.uint64)
    ids.fill(-1)
    spread = np.arange(len(v), dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)
    assert kernels.group_hashes(spread, table, first, ids, 8 * len(v)) == -1
    assert kernels.rows_match(words, kernels.row_width(words.shape[1]), np.arange(len(v)),
                              np.arange(len(v)), words[:0])


_MASK = (1 << 64) - 1


def _word_mix(x: int, k: int) -> int:
    """Word k's term of `kernels.row_hashes`' sum, in Python integers."""
    x = (x + int(kernels._MIX_WORDS[k])) & _MASK
    x ^= x >> 32
    x = (x * int(kernels._M1)) & _MASK
    return x ^ (x >> 29)


def _word_unmix(y: int, k: int) -> int:
    """The word whose term is y (each step of the term is a bijection)."""
    x = y
    for _ in range(3):  # x ^ (x >> 29) undone: three rounds cover 64 bits
        x = y ^ (x >> 29)
    x = (x * pow(int(kernels._M1), -1, 1 << 64)) & _MASK
    x ^= x >> 32
    return (x - int(kernels._MIX_WORDS[k])) & _MASK


def test_row_hash_is_the_sum_of_the_word_terms_at_every_width() -> None:
    """The hash loop is compiled once per width (the word loop unrolled, rows in SIMD lanes):
    at every width, including past the eight word constants, each row's hash is the mixed
    sum of its words' terms, and the recent-row links point at earlier rows of that hash."""
    rng = np.random.default_rng(5)
    for w in (1, 2, 3, 7, 8, 9, 13):
        rows = rng.integers(0, 1 << 63, (203, w), dtype=np.uint64)
        rows[100:] = rows[rng.integers(0, 100, 103)]  # repeats: recent rows to find
        hashes, earlier = np.empty(len(rows), np.uint64), np.empty(len(rows), np.int64)
        misses = kernels.row_hashes(rows, kernels.mix_words(w), hashes, earlier)
        for i, row in enumerate(rows.tolist()):
            acc = (w + sum(_word_mix(x, k & 7) for k, x in enumerate(row))) & _MASK
            acc ^= acc >> 32
            acc = (acc * int(kernels._M2)) & _MASK
            assert int(hashes[i]) == acc ^ (acc >> 29)
        linked = earlier >= 0
        assert misses == np.count_nonzero(~linked) and np.count_nonzero(linked) >= 50
        assert (earlier[linked] < np.flatnonzero(linked)).all()
        assert (hashes[earlier[linked]] == hashes[linked]).all()


def _colliding_row(row: np.ndarray) -> np.ndarray:
    """A different row of uint64 words with `row`'s hash: word 0 changed, word 1 chosen so
    that the sum of the words' terms (all the hash depends on) stays the same."""
    w0, w1 = int(row[0]), int(row[1])
    new0 = (w0 + 1) & _MASK
    term1 = (_word_mix(w0, 0) + _word_mix(w1, 1) - _word_mix(new0, 0)) & _MASK
    out = row.copy()
    out[0], out[1] = new0, _word_unmix(term1, 1)
    return out


@CASES
@given(seed=st.integers(0, 2**32 - 1), t=st.integers(0, 2000), distinct=st.integers(1, 300))
def test_weld_equals_the_numpy_weld(path: str, seed: int, t: int, distinct: int) -> None:
    """Collapsed triangles (two corners one vertex), unused vertices, one-vertex meshes."""
    rng = np.random.default_rng(seed)
    v = _vertices(rng, 3 * t + 5, distinct)
    tri = rng.integers(0, len(v), (t, 3))
    collapse = rng.random(t) < 0.1
    tri[collapse, 1] = tri[collapse, 0]
    got, want = weld.weld(v, tri), ref.weld(v, tri)
    assert _same(got[0], want[0]) and _same(got[1], want[1]) and got[2] == want[2]
    corners = np.arange(3 * t).reshape(t, 3)  # listed triangle by triangle: first use in order
    got, want_c = weld.weld(v, corners), ref.weld(v, corners)
    assert _same(got[0], want_c[0]) and _same(got[1], want_c[1]) and got[2] == want_c[2]
    shuffled = want[1][rng.permutation(len(want[1]))]  # as the order stage hands it back
    a, b = weld.compact_first_use(want[0], shuffled), ref.compact_first_use(want[0], shuffled)
    assert _same(a[0], b[0]) and _same(a[1], b[1])


def test_weld_of_a_mesh_whose_every_triangle_collapses(path: str) -> None:
    v = _vertices(np.random.default_rng(1), 9, 1)  # one distinct vertex
    tri = np.arange(9).reshape(3, 3)
    got, want = weld.weld(v, tri), ref.weld(v, tri)
    assert got[1].shape == (0, 3) and got[2] == 3
    assert _same(got[0], want[0]) and _same(got[1], want[1])


# ------------------------------------------------------------------ Morton order


def _points(rng: np.random.Generator, n: int, flavour: str) -> np.ndarray:
    p = rng.normal(size=(n, 3)) * 10 ** rng.uniform(-3, 3)
    if flavour == "hostile":
        special = np.array([np.nan, np.inf, -np.inf, 1e308, -1e308, 0.0, -0.0])
        pick = rng.random(p.shape) < 0.05
        p[pick] = special[rng.integers(0, len(special), pick.sum())]
    elif flavour == "flat":
        p[:, rng.integers(0, 3)] = 1.5  # an axis of zero extent
    elif flavour == "ties" and n:
        p = np.round(p / np.abs(p).max() * 3)  # many equal codes: stability decides
    elif flavour == "float32-range":
        p = p.astype(np.float32).astype(np.float64) * 1e35
    return p


@CASES
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 3000),
       flavour=st.sampled_from(["plain", "hostile", "flat", "ties", "float32-range"]))
def test_morton_codes_and_order_equal_numpy(path: str, seed: int, n: int, flavour: str) -> None:
    p = _points(np.random.default_rng(seed), n, flavour)
    with np.errstate(all="ignore"):
        assert _same(order.morton_codes(p), ref.morton_codes(p))
        got, want = order.morton_order(p), ref.morton_order(p)
    assert np.array_equal(got, want) and got.dtype == np.int64


@CASES
@given(seed=st.integers(0, 2**32 - 1), t=st.integers(0, 2000))
def test_triangle_order_equals_numpy(path: str, seed: int, t: int) -> None:
    rng = np.random.default_rng(seed)
    v = _vertices(rng, max(t, 1), 50)
    tri = rng.integers(0, len(v), (t, 3))
    with np.errstate(all="ignore"):
        assert np.array_equal(order.triangle_order(v["position"], tri),
                              ref.triangle_order(v["position"], tri))


def test_radix_order_is_the_stable_argsort_at_every_digit() -> None:
    rng = np.random.default_rng(2)
    for keys in (rng.integers(0, 1 << 30, 100_000), rng.integers(0, 4, 100_000) << 20,
                 np.full(1000, (1 << 30) - 1), np.zeros(0, np.int64), np.array([5])):
        k = keys.astype(np.uint32)
        got = np.empty(len(k), np.int64)
        kernels.stable_radix_order(k, np.empty(len(k), np.uint64), np.empty(len(k), np.uint64),
                                   got)
        assert np.array_equal(got, np.argsort(k, kind="stable"))


# ------------------------------------------------------------------ world boxes


@CASES
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 2000))
def test_world_aabbs_equal_numpy_bit_for_bit(path: str, seed: int, n: int) -> None:
    """Signed zeros, boxes that round inward (every outward step), overflow past float32,
    degenerate (point) boxes, zero and mirrored transforms, NaN and Inf entries."""
    rng = np.random.default_rng(seed)
    lo = (rng.normal(size=(n, 3)) * 10 ** rng.uniform(-40, 38, (n, 1))).astype(np.float32)
    hi = lo + np.abs(rng.normal(size=(n, 3))).astype(np.float32) * (rng.random((n, 1)) < 0.8)
    m = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    m[:, :3, :] = (rng.normal(size=(n, 3, 4)) * 10 ** rng.uniform(-3, 3, (n, 1, 1)))
    zero = rng.random((n, 3, 4)) < 0.2
    m[:, :3, :][zero] = np.where(rng.random(zero.sum()) < 0.5, 0.0, -0.0)
    lo[rng.random((n, 3)) < 0.05] = -0.0
    if n:
        m[rng.integers(0, n), 0, 0] = np.nan
        lo[rng.integers(0, n), 1] = np.inf
        m[rng.integers(0, n), 2, 3] = 3e38
    with np.errstate(all="ignore"):
        got, want = compile_stage.world_aabbs(lo, hi, m), ref.world_aabbs(lo, hi, m)
    assert _same(got[0], want[0]) and _same(got[1], want[1])


def test_the_compiler_is_loaded_neither_by_the_cli_nor_for_inputs_it_would_not_repay() -> None:
    """Loading numba and its cache costs a fresh process 1-2 s: neither the CLI's start-up nor
    a cook's arrays below COLD_MIN_ROWS load it (with numba loaded, they use it)."""
    import subprocess
    import sys

    code = ("import sys, numpy as np, cooker.cli; from cooker import weld, order, compile;"
            "v = np.zeros(90000, [('a', '<f4', 4)]); v['a'][:, 0] = np.arange(90000) % 999;"
            "weld.weld(v, np.arange(90000).reshape(-1, 3));"
            "order.morton_order(np.random.rand(70000, 3));"
            "sys.exit(('numba' in sys.modules) + 2 * ('cooker.kernels' in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
    assert gr.use_compiled(gr.COLD_MIN_ROWS) and not gr.use_compiled(gr.COMPILED_MIN_ROWS - 1)
