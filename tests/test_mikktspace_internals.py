"""The compiled kernels inside cooker.mikktspace give what the plain computation gives.

The module skips work the reference does (the per-pair angular test of most groups) and uses
its own data structures (a hash weld with a table of recent vertices, per-vertex edge lists,
union-find); each is checked here against a brute-force statement of the same rule, on inputs
built to break it: antiparallel and near-antiparallel vectors, zero vectors, NaN, subnormal
components, groups of every size, non-default thresholds, signed zeros, hash-table growth,
non-manifold edges. Then the whole kernel against the reference C (when a compiler and the
shared sources exist) on meshes of the classes that break kernels: mirrored, noisy and
zero-area uvs, degenerate triangles, NaN normals, huge coordinates; and on the edge cases of
size (no triangle, one triangle).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cooker import mikktspace as mk
from runtime.jit import jit
from tests.support import mikktspace_c
from tests.support.meshes import plane_grid
from tests.support.paths import REPO_ROOT


def _groups(rng: np.random.Generator, n_groups: int, max_size: int):
    """(group (C,), os_t (T, 3), ot_t (T, 3), normals (C, 3), gwa_t (T,)): one member corner per
    triangle (corner 3t; the other two unassigned), groups scattered over the triangles, each
    group's corners sharing one normal, random triangle derivatives with the hard cases mixed
    in (they stay hard once projected onto a shared normal: an exact negation stays exact)."""
    gsize = rng.integers(1, max_size + 1, n_groups)
    t_count = int(gsize.sum())
    tri_group = np.repeat(np.arange(n_groups), gsize)[rng.permutation(t_count)]
    group = np.full(3 * t_count, -1, dtype=np.int64)
    group[0::3] = tri_group
    axis_n = rng.normal(size=(n_groups, 3))
    normals = rng.normal(size=(3 * t_count, 3))
    normals[0::3] = axis_n[tri_group]
    normals = (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)
    v = rng.normal(size=(t_count, 3)).astype(np.float32)
    tight = rng.random(n_groups) < 0.7  # most groups are tight cones, as on smooth meshes
    axis = rng.normal(size=(n_groups, 3))
    sel = tight[tri_group]
    v[sel] = (axis[tri_group[sel]] + 0.05 * v[sel]).astype(np.float32)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    first = np.full(n_groups, -1)
    first[tri_group[::-1]] = np.arange(t_count)[::-1]
    kind = rng.random(t_count)
    flip = kind < 0.05  # the exact negation of the group's first member
    v[flip] = -v[first[tri_group[flip]]]
    near = (kind >= 0.05) & (kind < 0.08)  # antiparallel to a few ulps
    v[near] = np.nextafter(-v[first[tri_group[near]]], np.float32(0.0))
    v[(kind >= 0.08) & (kind < 0.1)] = 0.0
    v[(kind >= 0.1) & (kind < 0.11)] = np.nan
    v[(kind >= 0.11) & (kind < 0.12)] = np.float32(1e-20)  # squares underflow
    gwa_t = rng.random(t_count) < 0.05
    return group, np.ascontiguousarray(v), np.ascontiguousarray(v[:, [1, 2, 0]]), normals, gwa_t


@jit
def _project_corners(frame, normals, out):
    for i in range(normals.shape[0]):
        t = i // 3
        mk._project(frame[t, 0], frame[t, 1], frame[t, 2], normals[i, 0], normals[i, 1],
                    normals[i, 2], out, i)


def _fields(frame: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(C, 3) per corner: its triangle's frame projected onto its normal, by the kernels' own
    projection (so the brute force below sees the very floats the kernel decides on)."""
    out = np.empty((normals.shape[0], 3), np.float32)
    _project_corners(frame, normals, out)
    return out


def _brute_force_frames(group, proj_os, proj_ot, angle, gwa_t, thr):
    """Step 6 as stated: per corner, the angle-weighted sum over its sub-group, normalized
    (float64, summed in any order); which corners have a member outside their sub-group; and
    per corner whether its sum is well conditioned (not a cancellation to below 1e-6 of the
    group's term magnitudes, where the direction is rounding noise in any summation order:
    the kernel subtracts excluded terms from the group's sum)."""
    ok = ~np.repeat(gwa_t, 3)
    w = np.where(ok, angle, 0).astype(np.float64)
    tangent = np.tile(np.float64([1, 0, 0]), (group.size, 1))
    split = np.zeros(group.size, dtype=bool)
    conditioned = np.ones(group.size, dtype=bool)
    for g in np.unique(group[group >= 0]).tolist():
        members = np.flatnonzero(group == g)
        for f in members.tolist():
            keep = []
            for t in members.tolist():
                cs = (proj_os[f, 0] * proj_os[t, 0] + proj_os[f, 1] * proj_os[t, 1]
                      + proj_os[f, 2] * proj_os[t, 2])
                ct = (proj_ot[f, 0] * proj_ot[t, 0] + proj_ot[f, 1] * proj_ot[t, 1]
                      + proj_ot[f, 2] * proj_ot[t, 2])
                passes = t == f or not (ok[f] and ok[t]) or (cs > thr and ct > thr)
                keep.append(passes)
                split[f] |= not passes
            terms = proj_os[members].astype(np.float64) * w[members, None]
            s = terms[keep].sum(0)
            conditioned[f] = np.linalg.norm(s) > 1e-6 * np.abs(terms).sum()
            if (np.abs(s.astype(np.float32)) > mk.FLT_MIN).any():
                tangent[f] = s / np.linalg.norm(s)
    return tangent, split, conditioned


@pytest.mark.parametrize("angle_deg", [180.0, 179.9, 120.0, 90.0, 30.0, 0.0])
def test_sub_group_frames_equal_the_brute_force_statement(angle_deg):
    rng = np.random.default_rng(int(angle_deg * 10))
    group, os_t, ot_t, normals, gwa_t = _groups(rng, 300, 30)
    angle = rng.uniform(0.1, 3.0, group.size).astype(np.float32)
    thr = mk._thres_cos(angle_deg)
    tangent, valid, _, n_groups, split = mk._accumulate(
        group, np.zeros(group.size, bool), os_t, ot_t, normals,
        np.arange(group.size, dtype=np.int64), angle, gwa_t, thr,
        thr <= mk._ANTIPODAL_THR)
    want, want_split, conditioned = _brute_force_frames(
        group, _fields(os_t, normals), _fields(ot_t, normals), angle, gwa_t, thr)
    assert n_groups == 300
    assert split == int(want_split.sum())
    fin = np.isfinite(want).all(1) & valid & conditioned
    assert fin.sum() > 0.6 * np.count_nonzero(group >= 0), "most corners must be compared"
    np.testing.assert_allclose(tangent[fin], want[fin], atol=2e-6)
    assert (tangent[~valid] == np.float32([1, 0, 0])).all()


def test_antipodal_bound_never_passes_a_group_with_a_failing_pair():
    rng = np.random.default_rng(7)
    group, os_t, _, normals, _ = _groups(rng, 3000, 12)
    v = _fields(os_t, normals)
    ok = rng.random(group.size) > 0.05
    thr = mk._thres_cos(180.0)
    start, members = mk._group_members(group)
    failing = safe = 0
    for g in range(start.size - 1):
        lo, hi = start[g], start[g + 1]
        m = members[lo:hi][ok[members[lo:hi]]]
        d = v[m, 0][:, None] * v[m, 0] + v[m, 1][:, None] * v[m, 1] + v[m, 2][:, None] * v[m, 2]
        fails = bool((~(d > thr) & ~np.eye(m.size, dtype=bool)).any())
        is_safe = mk._antipodal_free(np.ascontiguousarray(v[members[lo:hi]]),
                                     ok[members[lo:hi]], hi - lo)
        assert not (fails and is_safe), f"group {g} passed with an antiparallel pair"
        failing += fails
        safe += is_safe
    assert failing > 100, "the generator must produce failing pairs for this to mean anything"
    assert safe > 0.3 * (start.size - 1), "the bound must recognise most tight, clean groups"


@pytest.mark.parametrize("n", [*range(0, 20), 127, 128, 129, 130, 255, 256, 257, 1000, 5003])
def test_pairwise_sum_is_numpy_reduceat_bit_for_bit(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=n + 1) * 10.0 ** rng.integers(-8, 8, n + 1)
    want = np.add.reduceat(a, [0])[0]
    assert mk._pairwise(a, 1, n) + a[0] == want


def _groups_of(ids: np.ndarray) -> set[frozenset[int]]:
    out: dict[int, set[int]] = {}
    for i, g in enumerate(ids.tolist()):
        out.setdefault(g, set()).add(i)
    return {frozenset(s) for s in out.values()}


def test_weld_is_float_equality_of_all_eight_values():
    rng = np.random.default_rng(2)
    c = 60_000  # far more vertices than the first table and the recent table hold
    vals = np.float32([0.0, -0.0, 1.0, np.nan, 1e-45, -1e-45, np.inf, 2.5])
    p = vals[rng.integers(0, 8, (c, 3))]
    n = vals[rng.integers(0, 8, (c, 3))]
    uv = vals[rng.integers(0, 3, (c, 2))]
    rows = np.arange(c, dtype=np.int64)
    ids = mk._weld(p, n, uv, rows, rows)
    key = np.concatenate([p, n, uv], 1) + np.float32(0.0)  # -0 == +0 as floats
    nan = np.isnan(key).any(1)
    _, want = np.unique(key[~nan], axis=0, return_inverse=True)
    assert _groups_of(ids[~nan]) == _groups_of(want.reshape(-1))
    assert np.unique(ids[nan]).size == nan.sum(), "a NaN corner equals nothing"
    assert not np.isin(ids[nan], ids[~nan]).any()
    first = np.unique(ids[~nan], return_index=True)[1]
    assert (np.diff(first) > 0).all(), "ids count in order of first appearance"


def _brute_force_links(ids: np.ndarray, deg: np.ndarray) -> list[tuple[int, int]]:
    uses: dict[tuple[int, int], list[tuple[bool, int]]] = {}
    for e in range(ids.size):
        if deg[e // 3]:
            continue
        nxt = e + 1 if e % 3 < 2 else e - 2
        a, b = int(ids[e]), int(ids[nxt])
        uses.setdefault((min(a, b), max(a, b)), []).append((a < b, e))
    links = []
    for lst in uses.values():
        rev = [e for fwd, e in lst if not fwd]
        fwd = [e for f, e in lst if f]
        for r, f in zip(rev, fwd, strict=False):  # k-th reverse with k-th forward use
            links.append((r, f + 1 if f % 3 < 2 else f - 2))
            links.append((r + 1 if r % 3 < 2 else r - 2, f))
    return sorted(links)


@pytest.mark.parametrize("seed", range(4))
def test_edge_pairing_is_kth_reverse_with_kth_forward_use(seed):
    rng = np.random.default_rng(seed)
    nv = [6, 12, 40, 3][seed]  # few vertices: many non-manifold edges, long edge lists
    tri = rng.integers(0, nv, (400, 3))
    ids = tri.reshape(-1).astype(np.int64)
    deg = (tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 0] == tri[:, 2])
    lu, lv = mk._pair_edges(ids, deg)
    # A list, not a set: two triangles sharing two edges link the same corners twice.
    assert sorted(zip(lu.tolist(), lv.tolist(), strict=True)) == _brute_force_links(ids, deg)


def test_zero_degree_threshold_leaves_each_corner_its_own_triangle_frame():
    # A fan of 6 triangles around one vertex, one uv chart, normal +z: with a 0 degree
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
    os_n = mk._triangle_frames(p, uv, np.arange(18, dtype=np.int64),
                               np.zeros(6, bool))[0].astype(np.float64)
    own = os_n.copy()
    own[:, 2] = 0.0  # projected onto the plane of the normal +z, then normalized
    own /= np.linalg.norm(own, axis=1, keepdims=True)
    centre = np.arange(0, 18, 3)
    np.testing.assert_allclose(r0.tangent[centre], own, atol=1e-6)
    assert r0.split_corners >= 6
    # At the default threshold the centre is one smooth vertex: one shared frame.
    assert np.ptp(r180.tangent[centre], axis=0).max() < 1e-6
    assert r180.split_corners == 0


@pytest.mark.parametrize("t_count", [0, 1])
def test_no_triangle_and_one_triangle(t_count):
    p = np.float32([[0, 0, 0], [1, 0, 0], [0, 1, 0]])[: 3 * t_count]
    n = np.float32([[0, 0, 1]] * 3)[: 3 * t_count]
    uv = np.float32([[0, 0], [1, 0], [0, 1]])[: 3 * t_count]
    r = mk.generate(p, n, uv)
    assert r.tangent.shape == (3 * t_count, 3) and r.valid.all()
    assert r.groups == 3 * t_count
    np.testing.assert_array_equal(r.tangent, np.float32([[1, 0, 0]] * 3 * t_count).reshape(-1, 3))
    assert r.orient.all()  # counter-clockwise uvs: positive area


def _mesh(rng: np.random.Generator, kind: str):
    """Unwelded corners of a bumpy, randomly sized grid of one of the classes named above."""
    v, n, uv, t = _indexed_mesh(rng, kind)
    return v[t], n[t], uv[t]


def _indexed_mesh(rng: np.random.Generator, kind: str):
    """`_mesh` before unwelding: (positions, normals, uvs per grid vertex, corners (C,))."""
    nx, ny = (int(k) for k in rng.integers(2, 12, 2))
    v, tri = plane_grid(nx, ny)
    v = v.astype(np.float32)
    v[:, 2] = rng.normal(size=len(v)) * 0.3
    n = rng.normal(size=(len(v), 3)).astype(np.float32) * 0.2 + np.float32([0, 0, 1])
    uv = v[:, :2].copy()
    if kind == "mirrored":
        uv[:, 0] = np.abs(uv[:, 0] - nx / 2)
    elif kind == "noisy uv":
        uv = rng.normal(size=uv.shape).astype(np.float32)
    elif kind == "zero uv area":
        uv = np.round(uv / 2) * 2
    elif kind == "degenerate":
        tri = tri.copy()
        k = rng.integers(0, len(tri), size=len(tri) // 5)
        tri[k, 1] = tri[k, 0]
    elif kind == "nan normal":
        n[rng.integers(len(n), size=2)] = np.nan
    elif kind == "huge":
        v *= np.float32(1e19)  # squared lengths overflow float32
    return v, n, uv.astype(np.float32), tri.reshape(-1)


_KINDS = ["plain", "mirrored", "noisy uv", "zero uv area", "degenerate", "nan normal", "huge"]


def _same_result(got: mk.MikkResult, want: mk.MikkResult) -> None:
    assert got.tangent.tobytes() == want.tangent.tobytes()
    np.testing.assert_array_equal(got.orient, want.orient)
    np.testing.assert_array_equal(got.valid, want.valid)
    assert (got.degenerate_triangles, got.group_with_any_triangles, got.groups,
            got.ordered_groups, got.split_corners) == (
        want.degenerate_triangles, want.group_with_any_triangles, want.groups,
        want.ordered_groups, want.split_corners)


@pytest.mark.parametrize("kind", _KINDS)
def test_corners_indexing_source_vertices_give_the_gathered_corners_result(kind):
    """Every kernel reads a corner's attributes through its index: the same bits as on the
    gathered rows, with normals indexed by the corners or given per corner."""
    rng = np.random.default_rng(100 + len(kind))
    for _ in range(8):
        v, n, uv, t = _indexed_mesh(rng, kind)
        want = mk.generate(v[t], n[t], uv[t])
        _same_result(mk.generate(v, n, uv, corners=t), want)
        _same_result(mk.generate(v, n[t], uv, corners=t.astype(np.uint32),
                                 normal_corners=np.arange(t.size)), want)


def test_a_corner_index_out_of_range_is_refused():
    v, n, uv, t = _indexed_mesh(np.random.default_rng(5), "plain")
    for bad in (v.shape[0], -1):
        corners = t.copy()
        corners[4] = bad
        with pytest.raises(ValueError, match="out of range"):
            mk.generate(v, n, uv, corners=corners)
    with pytest.raises(ValueError, match="out of range"):
        mk.generate(v, n[:3], uv, corners=t, normal_corners=t)
    with pytest.raises(ValueError, match="3\\*T"):
        mk.generate(v, n, uv, corners=t[:-1])


@pytest.fixture(scope="module")
def reference_c(tmp_path_factory):
    exe = mikktspace_c.build(tmp_path_factory.mktemp("mikktspace-c"))
    if exe is None:
        pytest.skip("no C compiler or no ../shared/peers/mikktspace-c")
    return exe


@pytest.mark.parametrize("kind", _KINDS)
def test_kernel_matches_the_reference_c_corner_by_corner(kind, reference_c):
    rng = np.random.default_rng(len(kind))
    for _ in range(12):
        p, n, uv = _mesh(rng, kind)
        ref, _ = mikktspace_c.run(reference_c, p, n, uv)
        r = mk.generate(p, n, uv)
        ours = np.c_[r.tangent, np.where(r.orient, -1.0, 1.0)].astype(np.float32)
        both = np.isfinite(ref).all(1)
        np.testing.assert_array_equal(ours[both, 3], ref[both, 3])
        np.testing.assert_allclose(ours[both, :3], ref[both, :3], atol=1e-5)
        # Where the reference's frame is NaN (NaN normals), ours reports nothing.
        assert not r.valid[~both].any()


def test_jit_without_a_cache_location_still_compiles():
    # A function with no source file has no cache location, as a read-only install has none.
    ns: dict = {}
    exec("def add_one(x):\n    return x + 1\n", ns)  # noqa: S102
    assert jit(ns["add_one"])(41) == 42


def test_cli_start_up_does_not_load_numba():
    code = "import sys, cooker.cli; sys.exit('numba' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], cwd=Path(REPO_ROOT)).returncode == 0


def test_a_kernel_first_use_does_not_import_scipy():
    # numba's BLAS probe would import scipy.linalg (0.2 s a cook) on the first kernel load.
    code = ("import sys, numpy as np; from cooker.tangents import corner_tangents; "
            "p = np.float32([[0, 0, 0], [1, 0, 0], [0, 1, 0]]); "
            "corner_tangents(p, np.float32([[0, 0, 1]] * 3), p[:, :2]); "
            "loaded = 'scipy.linalg' in sys.modules; "
            "import scipy.linalg; "  # and a later import of it still works
            "sys.exit(2 if loaded else int(not hasattr(scipy.linalg, 'solve')))")
    assert subprocess.run([sys.executable, "-c", code], cwd=Path(REPO_ROOT)).returncode == 0
