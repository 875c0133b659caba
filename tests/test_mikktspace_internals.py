"""The shortcuts inside cooker.mikktspace give exactly what the plain computation gives.

The module skips work the reference does (the per-pair angular test of most groups, stable
argsorts, whole-array passes); each shortcut is checked here against the brute-force
computation on inputs built to break it: antiparallel and near-antiparallel vectors, zero
vectors, NaN, subnormal components, groups of every size, and non-default thresholds.
"""

from __future__ import annotations

import numpy as np
import pytest

from cooker import mikktspace as mk


def _groups(rng: np.random.Generator, n_groups: int, max_size: int):
    """Random (3, N) unit vectors in contiguous groups, with the hard cases mixed in."""
    gsize = rng.integers(1, max_size + 1, n_groups)
    gstart = np.concatenate([[0], np.cumsum(gsize)[:-1]])
    n = int(gsize.sum())
    v = rng.normal(size=(3, n)).astype(np.float32)
    # Most groups are tight cones (as on smooth meshes), some spread over the sphere.
    tight = np.repeat(rng.random(n_groups) < 0.7, gsize)
    axis = np.repeat(rng.normal(size=(3, n_groups)), gsize, axis=1)
    v[:, tight] = (axis[:, tight] + 0.05 * v[:, tight]).astype(np.float32)
    v = mk._normalize_nz(v)
    kind = rng.random(n)
    flip = np.flatnonzero(kind < 0.05)  # the exact negation of the group's first member
    first = np.repeat(gstart, gsize)
    v[:, flip] = -v[:, first[flip]]
    near = np.flatnonzero((kind >= 0.05) & (kind < 0.08))  # antiparallel to a few ulps
    v[:, near] = np.nextafter(-v[:, first[near]], np.float32(0.0))
    v[:, (kind >= 0.08) & (kind < 0.1)] = 0.0
    v[:, (kind >= 0.1) & (kind < 0.11)] = np.nan
    v[:, (kind >= 0.11) & (kind < 0.12)] = np.float32(1e-20)  # squares underflow
    member_ok = rng.random(n) > 0.05
    return gstart, gsize, np.ascontiguousarray(v), member_ok


def _brute_force_exclusions(gstart, gsize, os_s, ot_s, member_ok, thr):
    pairs = set()
    for g0, k in zip(gstart.tolist(), gsize.tolist(), strict=True):
        for f in range(g0, g0 + k):
            for t in range(g0, g0 + k):
                if f == t or not (member_ok[f] and member_ok[t]):
                    continue
                cs = mk._dot3(os_s[:, f], os_s[:, t])
                ct = mk._dot3(ot_s[:, f], ot_s[:, t])
                if not (cs > thr and ct > thr):
                    pairs.add((f, t))
    return pairs


@pytest.mark.parametrize("angle_deg", [180.0, 179.9, 120.0, 90.0, 30.0, 0.0])
def test_excluded_pairs_equal_the_brute_force_pair_test(angle_deg):
    rng = np.random.default_rng(int(angle_deg * 10))
    gstart, gsize, os_s, member_ok = _groups(rng, 600, 30)  # sizes beyond _BUCKET_MAX too
    ot_s = np.ascontiguousarray(os_s[[1, 2, 0]])
    thr = mk._thres_cos(angle_deg)
    f, t = mk._excluded_pairs(gstart, gsize, os_s, ot_s, member_ok, thr)
    got = set(zip(f.tolist(), t.tolist(), strict=True))
    assert len(got) == f.size, "a pair was reported twice"
    assert got == _brute_force_exclusions(gstart, gsize, os_s, ot_s, member_ok, thr)


@pytest.mark.parametrize("safe_test", [mk._antipodal_free, mk._cone_safe])
def test_group_safety_tests_never_pass_a_group_with_a_failing_pair(safe_test):
    rng = np.random.default_rng(7)
    gstart, gsize, v, member_ok = _groups(rng, 4000, 12)
    thr = mk._thres_cos(180.0)
    safe = safe_test(v, gstart, gsize, member_ok, thr)
    failing = _brute_force_exclusions(gstart, gsize, v, v, member_ok, thr)
    group_of = np.repeat(np.arange(gstart.size), gsize)
    assert failing, "the generator must produce failing pairs for this test to mean anything"
    assert not any(safe[group_of[f]] for f, _ in failing)
    # And the shortcut is worth having: most tight, clean groups are recognised as safe.
    assert safe.mean() > 0.3


def test_stable_argsort_matches_numpy_on_both_paths():
    rng = np.random.default_rng(3)
    keys = rng.integers(0, 50, 10_000)
    assert np.array_equal(mk.stable_argsort(keys, 50), np.argsort(keys, kind="stable"))
    big = rng.integers(0, 1 << 62, 1000)  # does not pack with positions: plain stable argsort
    assert np.array_equal(mk.stable_argsort(big, 1 << 62), np.argsort(big, kind="stable"))
    assert mk.stable_argsort(np.zeros(0, dtype=np.int64), 1).size == 0


def test_zero_degree_threshold_leaves_each_corner_its_own_triangle_frame():
    # A fan of 6 triangles around one vertex, one uv chart, smooth normal: with a 0 degree
    # threshold no other corner passes the angular test, so the centre corners keep their own
    # triangle's projected vOs (the reference always keeps a corner's own triangle).
    ang = np.linspace(0, 2 * np.pi, 7)[:-1]
    ring = np.stack([np.cos(ang), np.sin(ang), 0.1 * np.sin(3 * ang)], 1)
    p, uv = [], []
    for i in range(6):
        j = (i + 1) % 6
        p += [[0, 0, 0], ring[i], ring[j]]
        uv += [[0.5, 0.5], 0.5 + 0.4 * ring[i, :2], 0.5 + 0.4 * ring[j, :2]]
    p = np.array(p, dtype=np.float32)
    uv = np.array(uv, dtype=np.float32)
    n = np.tile(np.float32([0, 0, 1]), (18, 1))
    r0 = mk.generate(p, n, uv, angular_threshold_deg=0.0)
    r180 = mk.generate(p, n, uv)
    assert r0.valid.all() and r180.valid.all()
    own = mk._project(np.repeat(mk._triangle_frames(
        np.ascontiguousarray(p.T), np.ascontiguousarray(uv.T))[0], 3, axis=1),
        np.ascontiguousarray(n.T)).T  # each corner's own triangle vOs, projected, normalised
    centre = np.arange(0, 18, 3)
    np.testing.assert_allclose(r0.tangent[centre], own[centre], atol=1e-6)
    assert r0.split_corners >= 6
    # At the default threshold the centre is one smooth vertex: one shared frame.
    assert np.ptp(r180.tangent[centre], axis=0).max() < 1e-6
    assert r180.split_corners == 0


def test_block_boundaries_do_not_change_the_result(monkeypatch):
    rng = np.random.default_rng(11)
    t = 5000
    p = rng.normal(size=(3 * t, 3)).astype(np.float32)
    n = rng.normal(size=(3 * t, 3)).astype(np.float32)
    uv = rng.random((3 * t, 2)).astype(np.float32)
    whole = mk.generate(p, n, uv)
    monkeypatch.setattr(mk, "_BLOCK_TRIS", 7)
    blocked = mk.generate(p, n, uv)
    assert np.array_equal(whole.tangent.view(np.uint32), blocked.tangent.view(np.uint32))
    assert np.array_equal(whole.orient, blocked.orient)
