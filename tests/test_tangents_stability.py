"""Tangent generation on the meshes where tangent methods break, both methods.

Every case asserts the stage's output contract: no NaN, |xyz| = 1 within 1e-5, orthogonal to
the (unit) normal within 1e-4, w exactly -1 or +1. Some cases also pin behaviour: the mirrored
seam must give the two sides different w (so the later weld splits those vertices), a single
triangle pins the glTF sign convention, and a closed seamed mesh must need no fallback.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from cooker import tangents
from cooker.basis import orthonormal_tangents
from cooker.tangents import corner_tangents, corner_tangents_with_stats
from tests.support.meshes import plane_grid

METHODS = ("mikktspace", "fast")


def assert_contract(tan: np.ndarray, normals: np.ndarray) -> None:
    assert tan.dtype == np.float32 and tan.shape == (normals.shape[0], 4)
    assert np.isfinite(tan).all(), "NaN or Inf tangent"
    xyz = tan[:, :3].astype(np.float64)
    assert np.abs(np.linalg.norm(xyz, axis=1) - 1.0).max(initial=0) <= 1e-5
    n = normals.astype(np.float64)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.abs(np.sum(n * xyz, axis=1)).max(initial=0) <= 1e-4
    assert np.isin(tan[:, 3], (-1.0, 1.0)).all()


def grid(nx: int, ny: int, uv_fn=None):
    """Unwelded corners of an nx * ny quad grid on z = 0 over [0,1]^2, normal +z."""
    v, tris = plane_grid(nx, ny, size=(1.0, 1.0))
    p = v[tris.reshape(-1)].astype(np.float32)
    uv = (uv_fn(p) if uv_fn else p[:, :2]).astype(np.float32)
    n = np.tile(np.float32([0, 0, 1]), (p.shape[0], 1))
    return p, n, uv


@pytest.mark.parametrize("method", METHODS)
def test_single_triangle_gives_u_direction_and_gltf_sign(method):
    p = np.float32([[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    n = np.float32([[0, 0, 1]] * 3)
    uv = np.float32([[0, 0], [1, 0], [0, 1]])
    tan = corner_tangents(p, n, uv, method)
    assert_contract(tan, n)
    np.testing.assert_allclose(tan[:, :3], [[1, 0, 0]] * 3, atol=1e-6)
    # glTF: bitangent = cross(n, t) * w points to decreasing v (top-left uv origin), so a
    # counter-clockwise uv triangle with v along +y gets w = -1 (the oracle's convention).
    assert (tan[:, 3] == -1).all()


@pytest.mark.parametrize("method", METHODS)
def test_zero_area_triangles_fall_back_cleanly(method):
    p = np.float32([[0, 0, 0], [0, 0, 0], [1, 0, 0],  # repeated vertex
                    [0, 0, 0], [1, 0, 0], [2, 0, 0],  # collinear positions
                    [3, 3, 3], [3, 3, 3], [3, 3, 3]])  # a point
    n = np.float32([[0, 0, 1]] * 9)
    uv = np.float32([[0, 0], [1, 0], [0, 1]] * 3)
    tan, stats = corner_tangents_with_stats(p, n, uv, method)
    assert_contract(tan, n)
    if method == "mikktspace":
        assert stats.degenerate_triangles == 2


@pytest.mark.parametrize("method", METHODS)
def test_all_corners_same_uv_falls_back_everywhere(method):
    p, n, uv = grid(8, 8)
    uv[:] = (0.25, 0.75)
    tan, stats = corner_tangents_with_stats(p, n, uv, method)
    assert_contract(tan, n)
    assert stats.fallback_corners == p.shape[0]
    assert (tan[:, 3] == 1).all()


@pytest.mark.parametrize("method", METHODS)
def test_collinear_uvs_fall_back(method):
    p, n, uv = grid(6, 6, uv_fn=lambda q: np.stack([q[:, 0] + q[:, 1], 2 * (q[:, 0] + q[:, 1])], 1))
    tan, stats = corner_tangents_with_stats(p, n, uv, method)
    assert_contract(tan, n)
    assert stats.fallback_corners == p.shape[0]


def test_mirrored_uvs_split_the_seam_by_handedness():
    # u = |x - 0.5| mirrors the texture across x = 0.5; seam corners share position, normal
    # and uv, so only the handedness can tell the two sides apart.
    p, n, uv = grid(8, 4, uv_fn=lambda q: np.stack([np.abs(q[:, 0] - 0.5), q[:, 1]], 1))
    tan = corner_tangents(p, n, uv, "mikktspace")
    assert_contract(tan, n)
    cx = p.reshape(-1, 3, 3)[:, :, 0].mean(axis=1)
    left = np.repeat(cx < 0.5, 3)
    seam = np.isclose(p[:, 0], 0.5)
    assert seam[left].any() and seam[~left].any()
    assert set(tan[seam & left, 3].tolist()) == {1.0}
    assert set(tan[seam & ~left, 3].tolist()) == {-1.0}
    # Tangents follow +u on each side: -x on the left, +x on the right.
    assert (tan[left, 0] < -0.99).all() and (tan[~left, 0] > 0.99).all()


def uv_sphere(n_lon: int, n_lat: int):
    """Closed lat-long sphere with a u seam at longitude 0 and fan-degenerate poles."""
    lon = np.linspace(0, 2 * np.pi, n_lon + 1)
    lat = np.linspace(0, np.pi, n_lat + 1)
    lo, la = np.meshgrid(lon, lat, indexing="xy")
    v = np.stack([np.sin(la) * np.cos(lo), np.sin(la) * np.sin(lo), np.cos(la)], -1).reshape(-1, 3)
    v[np.isclose(lo.ravel(), 2 * np.pi)] = v[np.isclose(lo.ravel(), 0)]  # exact seam positions
    v[la.ravel() == 0] = (0, 0, 1)  # exact poles: each pole row collapses to one point
    v[la.ravel() == np.pi] = (0, 0, -1)
    uvs = np.stack([lo / (2 * np.pi), la / np.pi], -1).reshape(-1, 2)
    i = (np.arange(n_lon)[None, :] + (n_lon + 1) * np.arange(n_lat)[:, None]).ravel()
    tris = np.concatenate([np.stack([i, i + n_lon + 1, i + 1], 1),
                           np.stack([i + 1, i + n_lon + 1, i + n_lon + 2], 1)]).reshape(-1)
    p = v[tris].astype(np.float32)
    nrm = (v[tris] / np.linalg.norm(v[tris], axis=1, keepdims=True)).astype(np.float32)
    return p, nrm, uvs[tris].astype(np.float32)


@pytest.mark.parametrize("method", METHODS)
def test_closed_mesh_with_uv_seam(method):
    p, n, uv = uv_sphere(24, 12)
    tan, stats = corner_tangents_with_stats(p, n, uv, method)
    assert_contract(tan, n)
    if method == "mikktspace":
        # Pole triangles are degenerate; every corner still gets a MikkTSpace frame through
        # the reference's copy from a good corner of the same vertex, except the exact poles
        # whose seam copies are not shared by any good corner.
        assert stats.degenerate_triangles == 2 * 24
        assert stats.fallback_corners <= 4 * 24
    # Away from the poles the tangent follows +u, i.e. the direction of increasing longitude.
    band = np.abs(p[:, 2]) < 0.9
    east = np.stack([-p[:, 1], p[:, 0], np.zeros(len(p))], 1)
    east /= np.maximum(np.linalg.norm(east, axis=1, keepdims=True), 1e-12)
    assert np.sum(tan[band, :3] * east[band], axis=1).min() > 0.9


@pytest.mark.parametrize("method", METHODS)
def test_non_manifold_fans(method):
    # Five "book pages" share the edge (0,0,0)-(0,0,1); a bow-tie shares one vertex.
    pages = []
    for k in range(5):
        a = 2 * np.pi * k / 5
        pages.append([[0, 0, 0], [np.cos(a), np.sin(a), 0.5], [0, 0, 1]])
    bow = [[0, 0, 2], [1, 0, 2], [1, 1, 2], [0, 0, 2], [-1, 0, 2], [-1, -1, 2]]
    p = np.float32(np.concatenate([np.reshape(pages, (-1, 3)), bow]))
    tri = p.reshape(-1, 3, 3)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    n = np.repeat(fn, 3, axis=0).astype(np.float32)
    uv = np.float32([[0, 0], [1, 0.5], [0, 1]] * 5 + [[0, 0], [1, 0], [1, 1]] * 2)
    tan = corner_tangents(p, n, uv, method)
    assert_contract(tan, n)


@pytest.mark.parametrize("method", METHODS)
def test_non_finite_input_never_leaks(method):
    p, n, uv = grid(2, 2)
    p[0] = np.nan
    uv[5] = np.inf
    tan = corner_tangents(p, n, uv, method)
    assert_contract(tan, n)


def _finish_as_arrays(xyz, negative, ok, n):
    """The final pass as whole-array float64 numpy, the statement the compiled pass follows."""
    nd = n.astype(np.float64)
    nlen = np.linalg.norm(nd, axis=1)
    nu = nd / np.where(nlen > 0, nlen, 1.0)[:, None]
    x = xyz.astype(np.float64)
    proj = x - nu * np.sum(nu * x, axis=1, keepdims=True)
    plen = np.linalg.norm(proj, axis=1)
    ok = ok & np.isfinite(plen) & (plen > 1e-6) & np.isfinite(nlen) & (nlen > 0)
    out = np.empty((x.shape[0], 4), dtype=np.float64)
    out[:, :3] = proj / plen[:, None]
    out[:, 3] = np.where(negative, -1.0, 1.0)
    safe = np.where((np.isfinite(nu).all(axis=1) & (nlen > 0))[:, None], nu, [0.0, 0.0, 1.0])
    out[~ok] = orthonormal_tangents(safe[~ok])
    return out.astype(np.float32), int((~ok).sum())


@pytest.mark.parametrize("dtype", [np.float32, np.float64])  # exact method's xyz, fast's
def test_final_pass_is_the_float64_array_statement_bit_for_bit(dtype):
    rng = np.random.default_rng(3)
    c = 20_000
    n = (rng.normal(size=(c, 3)) * rng.choice([1e-3, 1.0, 1e3], (c, 1))).astype(np.float32)
    # Half the tangents lie almost along their normal (1e4 along, 1e-5 to 1e-3 off it), so
    # the projection cancels and the last bit of every float64 step shows in the float32 result.
    unit = n / np.linalg.norm(n.astype(np.float64), axis=1, keepdims=True)
    off = np.cross(unit, rng.normal(size=(c, 3)))
    off /= np.linalg.norm(off, axis=1, keepdims=True)
    x = np.where((np.arange(c) < c // 2)[:, None],
                 1e4 * unit + 10.0 ** rng.uniform(-5, -3, (c, 1)) * off, rng.normal(size=(c, 3)))
    hostile = np.float32([0.0, -0.0, np.nan, np.inf, -np.inf, 1e-30, 1e-45, 3e38])
    for a in (n, x):
        hit = rng.random(a.shape) < 0.03
        a[hit] = rng.choice(hostile, int(hit.sum()))
    x = x.astype(dtype)
    x[rng.random(c) < 0.02] *= dtype(1e-7)  # projections around the usable length
    negative, ok = rng.random(c) < 0.5, rng.random(c) < 0.9
    out = np.empty((c, 4), np.float32)
    fallback = tangents._finish(x, negative, ok, n, np.arange(n.shape[0]), out)
    with np.errstate(all="ignore"):
        want, want_fallback = _finish_as_arrays(x, negative, ok, n)
    assert want_fallback > 0.1 * c, "the fallback must be exercised for this to mean anything"
    assert fallback == want_fallback
    assert out.tobytes() == want.tobytes()


@pytest.mark.parametrize("method", METHODS)
def test_one_million_triangles(method):
    p, n, uv = grid(1000, 500, uv_fn=lambda q: np.stack([q[:, 0] * 3, q[:, 1] * 2], 1))
    assert p.shape[0] == 3_000_000
    # A smooth normal field of the position, so corners of one grid vertex still weld.
    n = np.stack([0.1 * np.sin(7 * p[:, 0]), 0.1 * np.cos(5 * p[:, 1]), np.ones(len(p))], 1)
    n = (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)
    t0 = time.perf_counter()
    tan, stats = corner_tangents_with_stats(p, n, uv, method)
    elapsed = time.perf_counter() - t0
    assert_contract(tan, n)
    assert stats.fallback_corners == 0
    print(f"\n{method}: 1M triangles in {elapsed:.2f} s")


@pytest.mark.parametrize("method", METHODS)
def test_corners_indexing_source_vertices_give_the_gathered_tangents(method):
    """The stage on source vertices plus corner indices is the stage on the gathered corners,
    bit for bit, with the normals indexed by the corners or per corner (flat normals)."""
    rng = np.random.default_rng(31)
    v, tris = plane_grid(9, 7, size=(1.0, 1.0))
    p = v.astype(np.float32)
    p[:, 2] = rng.normal(size=p.shape[0]).astype(np.float32) * 0.2
    n = (rng.normal(size=p.shape) * 0.3 + [0, 0, 1]).astype(np.float32)
    n[3] = 0.0  # a zero normal: the fallback, read through the index
    uv = np.abs(p[:, :2] - 0.5).astype(np.float32)  # mirrored seams: w differs across
    c = tris.reshape(-1)
    want, want_stats = corner_tangents_with_stats(p[c], n[c], uv[c], method)
    assert set(want[:, 3].tolist()) == {-1.0, 1.0}
    got, stats = corner_tangents_with_stats(p, n, uv, method, corners=c)
    assert got.tobytes() == want.tobytes() and stats == want_stats
    got, stats = corner_tangents_with_stats(p, n[c], uv, method, corners=c,
                                            normal_corners=np.arange(c.size))
    assert got.tobytes() == want.tobytes() and stats == want_stats
