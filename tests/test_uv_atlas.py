"""cooker.uv_atlas: xatlas unwrap invariants, caching and the process pool.

Meshes stay under 2k triangles: xatlas takes seconds per 50k.
"""

from __future__ import annotations

import numpy as np
import pytest

from cooker import uv_atlas
from cooker.uv_atlas import AtlasOptions, UnwrapResult, unwrap_group, unwrap_groups
from tests.support.files import leftover_temporaries
from tests.support.meshes import height_field, torus

SMALL = AtlasOptions(resolution=256, padding=2)


def bumpy_grid(n: int = 16, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An open, wavy n x n height field (a disc topologically: one chart may cover it)."""
    pos, tri = height_field(n, lambda x, y: np.sin(2 * x + seed) * np.cos(3 * y), spacing=0.25)
    return pos, tri.astype(np.uint32)


@pytest.fixture(scope="module")
def group():
    prims = [bumpy_grid(), torus()]
    results, stats = unwrap_group(prims, SMALL)
    return prims, results, stats


def texel_owners(results: list[UnwrapResult], width: int, height: int) -> np.ndarray:
    """(K, 2) array of (texel id, chart id) for every texel centre strictly inside a triangle."""
    uv = np.concatenate([r.uv[r.indices] for r in results]) * (width, height)  # (T, 3, 2)
    chart = np.concatenate([r.chart for r in results])
    keep = chart >= 0
    uv, chart = uv[keep].astype(np.float64), chart[keep]
    lo = np.floor(uv.min(axis=1) - 0.5).astype(np.int64).clip(0)
    hi = np.ceil(uv.max(axis=1) - 0.5).astype(np.int64)
    nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    count = nx * ny
    tri = np.repeat(np.arange(len(uv)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    x = lo[tri, 0] + local % nx[tri]
    y = lo[tri, 1] + local // nx[tri]
    c = np.c_[x + 0.5, y + 0.5]
    a, b, d = uv[tri, 0], uv[tri, 1], uv[tri, 2]

    def edge(p, q):
        return (q[:, 0] - p[:, 0]) * (c[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (c[:, 0] - p[:, 0])

    e = np.stack([edge(a, b), edge(b, d), edge(d, a)], 1)
    inside = (e > 1e-9).all(axis=1) | (e < -1e-9).all(axis=1)
    return np.unique(np.c_[y[inside] * width + x[inside], chart[tri[inside]]], axis=0)


def overlapping_texels(results: list[UnwrapResult], width: int, height: int) -> int:
    owners = texel_owners(results, width, height)
    _, per_texel = np.unique(owners[:, 0], return_counts=True)
    return int((per_texel > 1).sum())


def uv_area(r: UnwrapResult) -> np.ndarray:
    t = r.uv.astype(np.float64)[r.indices]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def test_uv_in_unit_square_and_atlas_fits_resolution(group):
    _, results, stats = group
    for r in results:
        assert r.uv.dtype == np.float32 and r.indices.dtype == np.uint32
        assert r.uv.min() >= 0.0 and r.uv.max() <= 1.0
    assert 0 < stats.width <= 256 and 0 < stats.height <= 256
    assert stats.charts == len(np.unique(np.concatenate([r.chart for r in results])))
    assert 0.0 < stats.utilisation <= 1.0


def test_triangles_keep_their_source_corners_exactly(group):
    prims, results, _ = group
    for (pos, tri), r in zip(prims, results, strict=True):
        assert np.array_equal(r.vertex_map[r.indices], tri)
        assert np.array_equal(pos[r.vertex_map][r.indices], pos[tri])
        assert r.vertex_map.size >= np.unique(tri).size  # only ever split, never merged


def test_every_triangle_has_a_chart_and_positive_uv_area(group):
    _, results, _ = group
    for r in results:
        assert (r.chart >= 0).all()
        assert (uv_area(r) > 0).all()


def test_no_texel_is_covered_by_two_charts(group):
    _, results, stats = group
    assert len(texel_owners(results, stats.width, stats.height)) > 1000  # the check sees texels
    assert overlapping_texels(results, stats.width, stats.height) == 0


def test_overlap_check_detects_a_chart_moved_onto_another(group):
    _, results, stats = group
    r = results[0]
    charts = np.unique(r.chart)
    a, b = charts[0], charts[1]
    va = np.unique(r.indices[r.chart == a])
    vb = np.unique(r.indices[r.chart == b])
    uv = r.uv.copy()
    uv[vb] += uv[va].mean(axis=0) - uv[vb].mean(axis=0)  # put chart b on top of chart a
    moved = UnwrapResult(r.vertex_map, r.indices, uv, r.chart)
    assert overlapping_texels([moved], stats.width, stats.height) > 0


def test_seams_split_vertices_and_charts_are_disjoint_in_vertices(group):
    _, results, _ = group
    r = results[1]  # a torus cannot be flattened in one piece: there must be seams
    assert r.vertex_map.size > np.unique(r.vertex_map).size
    chart_of_vertex = np.full(r.vertex_map.size, -1)
    chart_of_vertex[r.indices.ravel()] = np.repeat(r.chart, 3)
    assert (chart_of_vertex[r.indices] == r.chart[:, None]).all()


def test_deterministic(group):
    prims, results, stats = group
    again, stats2 = unwrap_group(prims, SMALL)
    assert again == results and stats2 == stats


def test_zero_area_triangles_get_no_chart():
    pos, tri = bumpy_grid(6)
    degenerate = np.array([[0, 0, 1], [0, 1, 2]], np.uint32)  # repeated index; collinear row
    pos[2] = pos[0] + 2 * (pos[1] - pos[0])  # make 0, 1, 2 exactly collinear
    tri = np.vstack([tri, degenerate])
    (r,), _ = unwrap_group([(pos, tri)], SMALL)
    assert np.array_equal(r.vertex_map[r.indices], tri)
    p = pos.astype(np.float64)[tri]
    area = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    assert ((r.chart >= 0) == (area > 0)).all()
    assert (uv_area(r)[area > 0] > 0).all()


def test_empty_primitives_and_groups():
    pos, tri = bumpy_grid(4)
    empty = (np.zeros((3, 3), np.float32), np.zeros((0, 3), np.uint32))
    results, stats = unwrap_group([empty, (pos, tri)], SMALL)
    assert results[0].indices.shape == (0, 3) and results[0].uv.shape == (3, 2)
    assert np.array_equal(results[1].vertex_map[results[1].indices], tri)
    results, stats = unwrap_group([empty], SMALL)
    assert stats.charts == 0 and stats.width == 0 and len(results) == 1


def test_single_triangle():
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    (r,), stats = unwrap_group([(pos, np.array([[0, 1, 2]], np.uint32))], SMALL)
    assert stats.charts == 1 and uv_area(r)[0] > 0


def test_nan_and_bad_indices_are_rejected():
    pos, tri = bumpy_grid(4)
    pos[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        unwrap_group([(pos, tri)], SMALL)
    with pytest.raises(ValueError, match="out of range"):
        unwrap_group([(pos[:3], tri)], SMALL)


def test_huge_and_tiny_coordinates_unwrap_like_unit_ones():
    pos, tri = torus(16, 8)
    _, base = unwrap_group([(pos, tri)], SMALL)
    for scale, offset in ((1e6, 1e9), (1e-6, 0.0)):
        q = (pos.astype(np.float64) * scale + offset).astype(np.float32)
        (r,), stats = unwrap_group([(q, tri)], SMALL)
        assert (r.chart >= 0).all() and (uv_area(r) > 0).all()
        assert stats.charts == pytest.approx(base.charts, rel=0.3)
        assert stats.texels_per_unit == pytest.approx(base.texels_per_unit / scale, rel=0.3)


def test_explicit_density_is_honoured_or_refused():
    pos, tri = torus(16, 8)
    _, stats = unwrap_group([(pos, tri)], AtlasOptions(resolution=0, texels_per_unit=20.0))
    assert stats.texels_per_unit == pytest.approx(20.0, rel=1e-4)
    with pytest.raises(ValueError, match="texels per side"):
        unwrap_group([(pos, tri)], AtlasOptions(resolution=0, texels_per_unit=1e6))


def test_cache_hit_skips_xatlas(tmp_path, monkeypatch):
    groups = [[bumpy_grid(6)], [torus(12, 6)]]
    first = unwrap_groups(groups, SMALL, cache_dir=tmp_path)
    assert not any(s.cache_hit for _, s in first)
    assert len(list(tmp_path.rglob("*.npz"))) == 2

    def boom(*_a, **_k):
        raise AssertionError("unwrap_group called on a cache hit")

    monkeypatch.setattr(uv_atlas, "unwrap_group", boom)
    second = unwrap_groups(groups, SMALL, cache_dir=tmp_path)
    assert all(s.cache_hit for _, s in second)
    assert second == first
    assert [s.to_dict() for _, s in second] == [s.to_dict() for _, s in first]
    with pytest.raises(AssertionError, match="cache hit"):  # other options: a different key
        unwrap_groups(groups, AtlasOptions(resolution=128), cache_dir=tmp_path)


def test_corrupt_cache_entry_is_recomputed(tmp_path):
    groups = [[bumpy_grid(6)]]
    first = unwrap_groups(groups, SMALL, cache_dir=tmp_path)
    (entry,) = tmp_path.rglob("*.npz")
    entry.write_bytes(b"not an npz")
    again = unwrap_groups(groups, SMALL, cache_dir=tmp_path)
    assert not again[0][1].cache_hit and again == first
    assert not leftover_temporaries(tmp_path)  # atomic writes leave no temporary behind


def test_parallel_equals_inline():
    groups = [[bumpy_grid(8, seed=s)] for s in range(3)] + [[torus(12, 6), bumpy_grid(5)]]
    progress: list[tuple[int, int]] = []
    inline = unwrap_groups(groups, SMALL, jobs=1)
    parallel = unwrap_groups(groups, SMALL, jobs=2, progress=lambda d, t: progress.append((d, t)))
    assert parallel == inline
    assert progress[-1] == (4, 4) and len(progress) == 5


def test_texel_stretch_is_small_for_a_developable_surface():
    pos, tri = bumpy_grid(8)
    pos[:, 2] = 0.0  # flat: xatlas should find a near-isometric map
    (r,), stats = unwrap_group([(pos, tri)], SMALL)
    aniso, spread = uv_atlas.texel_stretch(pos, r, stats)
    assert 1.0 <= aniso < 1.05 and spread < 0.05
