"""The exact row-grouping kernel: byte equality, first-appearance ids, exact under collisions."""

from __future__ import annotations

import numpy as np
import pytest

from cooker import group_rows as kernel
from cooker.group_rows import group_rows
from cooker.vertices import _fold_source_ids, _unfold_tangents
from runtime import format as fmt


def _reference(*columns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The definition, the slow way: a lexicographic unique of the concatenated row bytes."""
    n = columns[0].shape[0]
    raw = np.concatenate([np.ascontiguousarray(c).view(np.uint8).reshape(n, -1)
                          for c in columns], axis=1)
    keys = np.ascontiguousarray(raw).view(np.dtype((np.void, raw.shape[1]))).reshape(n)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    by_appearance = np.argsort(first)
    rank = np.empty_like(by_appearance)
    rank[by_appearance] = np.arange(by_appearance.size)
    return np.sort(first), rank[inverse.reshape(-1)]


def _columns(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    """Few distinct values per column, so most rows repeat; widths not a multiple of 8."""
    return (rng.integers(0, 4, (n, 3)).astype(np.float32),
            rng.integers(0, 3, (n, 1)).astype(np.int16),
            rng.integers(0, 2, n).astype(np.uint8))


@pytest.mark.parametrize("seed", range(5))
def test_groups_are_byte_equal_rows_numbered_by_first_appearance(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cols = _columns(rng, int(rng.integers(1, 5000)))
    first, ids = group_rows(*cols)
    ref_first, ref_ids = _reference(*cols)
    assert np.array_equal(first, ref_first) and np.array_equal(ids, ref_ids)
    assert np.array_equal(ids[first], np.arange(first.size))


def test_a_structured_array_is_one_column() -> None:
    rng = np.random.default_rng(7)
    verts = np.zeros(2000, dtype=fmt.VERTEX_DTYPE)
    verts["position"] = rng.integers(0, 3, (2000, 3))
    verts["uv0"] = rng.integers(0, 2, (2000, 2))
    first, ids = group_rows(verts)
    assert np.array_equal(ids, _reference(verts)[1])
    assert np.array_equal(verts[first][ids].view(np.uint8), verts.view(np.uint8))


def test_bytes_not_float_semantics_decide() -> None:
    nan = np.float32(np.nan)
    rows = np.array([[0.0], [-0.0], [nan], [nan], [1.0]], dtype=np.float32)
    _, ids = group_rows(rows)
    assert ids.tolist() == [0, 1, 2, 2, 3]  # -0 apart from +0; one NaN pattern equals itself


@pytest.mark.parametrize("fake_hash", [
    lambda words: np.zeros(words.shape[0], dtype=np.uint64),  # every row collides
    lambda words: (words[:, 0] % np.uint64(3)) << np.uint64(62),  # a few large clashing runs
])
def test_exact_when_hashes_collide(monkeypatch: pytest.MonkeyPatch, fake_hash) -> None:
    cols = _columns(np.random.default_rng(11), 3000)
    expected = _reference(*cols)
    monkeypatch.setattr(kernel, "_hash", fake_hash)
    first, ids = group_rows(*cols)
    assert np.array_equal(first, expected[0]) and np.array_equal(ids, expected[1])


def test_empty_and_mismatched_input() -> None:
    first, ids = group_rows(np.zeros((0, 3), np.float32))
    assert first.shape == (0,) and ids.shape == (0,)
    with pytest.raises(ValueError, match="same number of rows"):
        group_rows(np.zeros((3, 3), np.float32), np.zeros((2, 1), np.float32))
    with pytest.raises(ValueError, match="at least one column"):
        group_rows()


@pytest.mark.parametrize("n", [3_000, 200_000])
def test_source_ids_folded_into_w_group_corners_as_the_separate_id_column(n: int) -> None:
    """The corner path's key (source vertex, tangent) with the id in w's bits: the same groups
    and numbering as the id as a column of its own, and the tangents come back bit for bit."""
    rng = np.random.default_rng(n)
    source_id = rng.integers(0, n // 6, n // 3)  # source vertices that repeat
    corners = rng.integers(0, source_id.size, n)
    tangents = rng.integers(0, 3, (n, 4)).astype(np.float32)
    tangents[:, 3] = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    tangents[::7, 1] = -0.0  # a signed zero is its own key, as in the 56-byte records
    want_first, want_ids = group_rows(source_id.astype(np.uint32)[corners], tangents)
    folded = tangents.copy()
    assert _fold_source_ids(folded, source_id, corners)
    first, ids = group_rows(folded)
    np.testing.assert_array_equal(first, want_first)
    np.testing.assert_array_equal(ids, want_ids)
    assert _unfold_tangents(folded[first]).tobytes() == tangents[first].tobytes()


def test_source_ids_are_not_folded_where_that_would_lose_information() -> None:
    rng = np.random.default_rng(3)
    corners = rng.integers(0, 50, 300)
    tangents = np.tile(np.float32([1, 0, 0, -1]), (300, 1))
    tangents[250, 3] = 0.5  # not +-1: w's bits are part of the key
    before = tangents.tobytes()
    assert not _fold_source_ids(tangents, np.arange(50), corners)
    assert tangents.tobytes() == before, "a refused fold leaves the tangents as they were"
    tangents[250, 3] = 1.0
    assert not _fold_source_ids(tangents, np.int64(1) << np.arange(50) % 32, corners)
    assert _fold_source_ids(tangents, np.arange(50), corners)
