"""Frustum culling: planes for every projection the renderer uses, and the p-vertex test proven
conservative against the separating-axis reference (itself checked by linear programming)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime import culling
from runtime import format as fmt

BOXES_PER_EXAMPLE = 2000
EXAMPLES = 60  # 120,000 random box/frustum cases per property


# ------------------------------------------------------------------ projections


def frustum_matrix(l, r, b, t, n, f, kind: str) -> np.ndarray:
    """Off-centre projections, camera looking down -z, in the conventions the renderer uses."""
    m = np.zeros((4, 4))
    if kind.startswith("ortho"):
        m[0, 0], m[0, 3] = 2 / (r - l), -(r + l) / (r - l)
        m[1, 1], m[1, 3] = 2 / (t - b), -(t + b) / (t - b)
        m[3, 3] = 1.0
        if kind == "ortho_vk":
            m[2, 2], m[2, 3] = -1 / (f - n), -n / (f - n)
        else:  # ortho_gl
            m[2, 2], m[2, 3] = -2 / (f - n), -(f + n) / (f - n)
        return m
    m[0, 0], m[0, 2] = 2 * n / (r - l), (r + l) / (r - l)
    m[1, 1], m[1, 2] = 2 * n / (t - b), (t + b) / (t - b)
    m[3, 2] = -1.0
    if kind == "vk":
        m[2, 2], m[2, 3] = f / (n - f), n * f / (n - f)
    elif kind == "gl":
        m[2, 2], m[2, 3] = -(f + n) / (f - n), -2 * f * n / (f - n)
    elif kind == "reversed":
        m[2, 2], m[2, 3] = n / (f - n), n * f / (f - n)
    elif kind == "reversed_infinite":
        m[2, 2], m[2, 3] = 0.0, n
    elif kind == "infinite":
        m[2, 2], m[2, 3] = -1.0, -n
    else:
        raise AssertionError(kind)
    return m


DEPTH = {"vk": "zero_to_one", "reversed": "zero_to_one", "reversed_infinite": "zero_to_one",
         "infinite": "zero_to_one", "ortho_vk": "zero_to_one", "gl": "minus_one_to_one",
         "ortho_gl": "minus_one_to_one"}


def view_matrix(rng: np.random.Generator, scale: float) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    v = np.eye(4)
    v[:3, :3] = q
    v[:3, 3] = -q @ rng.uniform(-scale, scale, 3)
    return v


def random_frustum(seed: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = float(10 ** rng.uniform(-2, 0.5))
    f = n * float(10 ** rng.uniform(0.5, 3))
    half = n * float(np.tan(rng.uniform(0.1, 1.3)))
    if kind.startswith("ortho"):
        half = float(10 ** rng.uniform(-0.5, 2))
    cx, cy = rng.uniform(-0.8, 0.8, 2) * half  # off-centre
    aspect = float(rng.uniform(0.5, 2.5))
    m = frustum_matrix(cx - half * aspect, cx + half * aspect, cy - half, cy + half, n, f, kind)
    m = m @ view_matrix(rng, scale=f)
    return m, culling.extract_frustum(m, DEPTH[kind])


def boxes_around(planes: np.ndarray, rng: np.random.Generator, count: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Float32 boxes clustered on the frustum, many of them straddling its planes and edges."""
    hull = culling.frustum_hull(planes)
    pts = hull.points
    size = float(np.ptp(pts, axis=0).max()) + 1e-3
    if len(hull.rays):
        far = pts[rng.integers(0, len(pts), 4)] + hull.rays * rng.uniform(0, 20 * size, (4, 1))
        pts = np.vstack([pts, far])
        size *= 20
    w = rng.dirichlet(np.full(len(pts), 0.3), count)
    centre = w @ pts + rng.normal(scale=0.3 * size, size=(count, 3)) * rng.uniform(0, 1, (count, 1))
    ext = size * 10 ** rng.uniform(-4, -0.5, (count, 3))
    ext[rng.random((count, 3)) < 0.05] = 0.0  # flat boxes
    return (centre - ext).astype(np.float32), (centre + ext).astype(np.float32)


KINDS = st.sampled_from(sorted(DEPTH))


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), kind=KINDS)
def test_pvertex_and_sphere_never_reject_what_exact_keeps(seed: int, kind: str) -> None:
    _, planes = random_frustum(seed, kind)
    rng = np.random.default_rng(seed + 1)
    mn, mx = boxes_around(planes, rng, BOXES_PER_EXAMPLE)
    exact = culling.exact_mask(planes, mn, mx)
    pv = culling.visible_mask(planes, mn, mx)
    missed = np.flatnonzero(exact & ~pv)
    assert missed.size == 0, f"p-vertex rejected intersecting boxes {missed[:5]}"
    centres, radii = culling.bounding_spheres(mn, mx)
    sph = np.zeros(len(mn), bool)
    sph[culling.cull_spheres(planes, centres, radii)] = True
    assert not np.any(exact & ~sph)
    # The set is non-trivial: the generator straddles the frustum, so both outcomes occur.
    assert 0 < exact.sum() < len(mn)


@settings(max_examples=30, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), kind=KINDS)
def test_boxes_inside_are_kept_and_far_outside_rejected(seed: int, kind: str) -> None:
    _, planes = random_frustum(seed, kind)
    rng = np.random.default_rng(seed + 7)
    hull = culling.frustum_hull(planes)
    pts = hull.points
    if len(hull.rays):
        pts = np.vstack([pts, pts[:4] + hull.rays * np.ptp(pts, axis=0).max() * 5])
    # Strict convex combinations shrunk towards the centroid are inside; boxes tiny against
    # their distance to every plane stay inside.
    mid = pts.mean(axis=0)
    inner = mid + 0.8 * (rng.dirichlet(np.ones(len(pts)), 500) @ pts - mid)
    act = planes[np.any(planes[:, :3] != 0, axis=1)]
    dist = (inner @ act[:, :3].T + act[:, 3]).min(axis=1)
    ext = (0.3 * dist)[:, None] / np.sqrt(3) * rng.random((500, 3))
    mn, mx = (inner - ext).astype(np.float32), (inner + ext).astype(np.float32)
    assert len(culling.cull(planes, mn, mx)) == 500
    assert culling.exact_mask(planes, mn, mx).all()
    # Far outside: beyond a random active plane by many frustum sizes.
    size = float(np.ptp(pts, axis=0).max())
    p = act[rng.integers(0, len(act), 500)]
    out = inner - p[:, :3] * (size * rng.uniform(3, 10, (500, 1)) + dist[:, None])
    e = np.full((500, 3), 0.1 * size)
    omn, omx = (out - e).astype(np.float32), (out + e).astype(np.float32)
    assert len(culling.cull(planes, omn, omx)) == 0
    assert not culling.exact_mask(planes, omn, omx).any()


def test_exact_reference_agrees_with_linear_programming() -> None:
    """The reference itself: box and frustum intersect iff max_t {n.x + d >= t, x in box} >= 0."""
    from scipy.optimize import linprog

    checked = 0
    for seed, kind in enumerate(["vk", "gl", "reversed_infinite", "ortho_vk", "infinite"]):
        _, planes = random_frustum(seed, kind)
        act = planes[np.any(planes[:, :3] != 0, axis=1)]
        mn, mx = boxes_around(planes, np.random.default_rng(seed), 40)
        exact = culling.exact_mask(planes, mn, mx)
        for i in range(len(mn)):
            # variables x, y, z, t: maximise t subject to -(n.x) + t <= d
            a_ub = np.hstack([-act[:, :3], np.ones((len(act), 1))])
            bounds = [(float(lo), float(hi)) for lo, hi in zip(mn[i], mx[i], strict=True)]
            res = linprog([0, 0, 0, -1], A_ub=a_ub, b_ub=act[:, 3], bounds=bounds + [(None, 1e6)])
            assert res.status == 0
            t = -res.fun
            if abs(t) > 1e-7 * (1 + np.abs(mx[i]).max()):
                assert exact[i] == (t > 0), (kind, i, t)
                checked += 1
    assert checked > 150


# ------------------------------------------------------------------ planes


def test_vulkan_near_plane_is_row_two_and_gl_is_row_three_plus_two() -> None:
    n, f = 0.5, 50.0
    vk = culling.extract_frustum(frustum_matrix(-1, 1, -1, 1, n, f, "vk"), "zero_to_one")
    gl = culling.extract_frustum(frustum_matrix(-1, 1, -1, 1, n, f, "gl"), "minus_one_to_one")
    for planes in (vk, gl):
        np.testing.assert_allclose(planes[4], [0, 0, -1, -n], atol=1e-12)
        np.testing.assert_allclose(planes[5], [0, 0, 1, f], atol=1e-9)
    # Reading a Vulkan matrix with OpenGL's rule misplaces the near plane.
    wrong = culling.extract_frustum(frustum_matrix(-1, 1, -1, 1, n, f, "vk"), "minus_one_to_one")
    assert not np.allclose(wrong[4], [0, 0, -1, -n], atol=1e-3)


def test_glm_column_major_matrix_is_passed_transposed() -> None:
    m = frustum_matrix(-1, 2, -1, 1, 1, 10, "vk") @ view_matrix(np.random.default_rng(3), 5)
    glm_memory = m.T.astype(np.float32).tobytes()  # column-major, as glm::mat4 stores it
    as_read = np.frombuffer(glm_memory, np.float32).reshape(4, 4)
    np.testing.assert_allclose(culling.extract_frustum(as_read.T), culling.extract_frustum(m),
                               atol=1e-5)


@pytest.mark.parametrize("kind", ["reversed_infinite", "infinite"])
def test_infinite_far_plane_becomes_always_pass(kind: str) -> None:
    planes = culling.extract_frustum(frustum_matrix(-1, 1, -1, 1, 0.1, 1, kind))
    assert np.isfinite(planes).all()
    assert sum(np.array_equal(p, culling.ALWAYS_PASS) for p in planes) == 1
    far = np.array([[-1e6, -1e6, -1e20]], np.float32)
    assert len(culling.cull(planes, far, far + np.float32(2e6))) == 1
    assert culling.exact_mask(planes, far, far + np.float32(2e6)).all()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_matrix_is_a_clear_error(bad: float) -> None:
    m = frustum_matrix(-1, 1, -1, 1, 0.1, 10, "vk")
    m[1, 2] = bad
    with pytest.raises(ValueError, match="NaN or Inf"):
        culling.extract_frustum(m)


def test_matrix_without_frustum_is_an_error() -> None:
    with pytest.raises(ValueError, match="bounds no frustum"):
        culling.extract_frustum(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="depth"):
        culling.extract_frustum(np.eye(4), "reverse")


# ------------------------------------------------------------------ hand cases

CAMERA = culling.extract_frustum(frustum_matrix(-0.1, 0.1, -0.1, 0.1, 0.1, 100, "vk"))


def _kept(mn, mx) -> tuple[bool, bool, bool]:
    mn, mx = np.atleast_2d(np.asarray(mn, np.float32)), np.atleast_2d(np.asarray(mx, np.float32))
    c, r = culling.bounding_spheres(mn, mx)
    return (len(culling.cull(CAMERA, mn, mx)) == 1, bool(culling.exact_mask(CAMERA, mn, mx)[0]),
            len(culling.cull_spheres(CAMERA, c, r)) == 1)


def test_box_straddling_the_near_plane_is_kept() -> None:
    assert _kept([-0.01, -0.01, -0.2], [0.01, 0.01, 0.05]) == (True, True, True)


def test_box_behind_the_camera_is_rejected() -> None:
    # Wide enough that every side plane alone would pass it (behind the apex); near rejects.
    # Its bounding sphere (radius ~141) reaches back through the near plane: the looser test.
    assert _kept([-100, -100, 5], [100, 100, 6]) == (False, False, True)
    assert _kept([-1, -1, 5], [1, 1, 6]) == (False, False, False)


def test_flat_boxes_touching_or_inside_are_kept() -> None:
    assert _kept([0, 0, -5], [0, 0, -5])[:2] == (True, True)  # a point inside
    assert _kept([-1, -1, -0.1], [1, 1, -0.1])[:2] == (True, True)  # flat, on the near plane
    assert _kept([-1, -1, -100], [1, 1, -100])[:2] == (True, True)  # flat, on the far plane
    assert _kept([-1, -1, -100.5], [1, 1, -100.5])[:2] == (False, False)  # flat, beyond far


def test_flat_box_exactly_on_an_orthographic_side_plane_is_kept() -> None:
    planes = culling.extract_frustum(frustum_matrix(-3, 3, -2, 2, 1, 9, "ortho_vk"))
    mn = np.array([[3, -1, -5], [3.001, -1, -5]], np.float32)
    mx = np.array([[3, 1, -4], [3.002, 1, -4]], np.float32)
    assert culling.cull(planes, mn, mx).tolist() == [0]
    assert culling.exact_mask(planes, mn, mx).tolist() == [True, False]


def test_huge_coordinates_neither_overflow_nor_break_the_tests() -> None:
    mn = np.array([[-1e30] * 3, [1e30] * 3, [-1e30, -1, -10]], np.float32)
    mx = np.array([[1e30] * 3, [2e30] * 3, [1e30, 1, -9]], np.float32)
    with np.errstate(all="raise"):
        kept = culling.cull(CAMERA, mn, mx)
        exact = culling.cull_exact(CAMERA, mn, mx)
    assert kept.tolist() == exact.tolist() == [0, 2]


def test_nan_box_is_kept_not_silently_dropped() -> None:
    mn = np.array([[np.nan, 0, -5], [500, 500, 500]], np.float32)
    mx = np.array([[1, 1, -4], [501, 501, 501]], np.float32)
    assert culling.cull(CAMERA, mn, mx).tolist() == [0]


def test_strided_records_and_separate_arrays_give_the_same_indices() -> None:
    rng = np.random.default_rng(5)
    rec = np.zeros(50_000, fmt.INSTANCE_DTYPE)
    c = rng.uniform(-60, 60, (50_000, 3))
    rec["aabb_min"], rec["aabb_max"] = c - 1, c + 1
    a = culling.cull(CAMERA, rec["aabb_min"], rec["aabb_max"])
    b = culling.cull(CAMERA, np.ascontiguousarray(rec["aabb_min"]),
                     np.ascontiguousarray(rec["aabb_max"]))
    d = culling.cull(CAMERA, rec["aabb_min"].astype(np.float64), rec["aabb_max"])
    assert a.dtype == np.uint32 and np.all(np.diff(a.astype(np.int64)) > 0)
    assert np.array_equal(a, b)
    # float64 boxes are read as they are; float32 ones are exact in float64: the same test
    assert np.array_equal(a, d)
    assert np.all(np.isin(culling.cull_exact(CAMERA, rec["aabb_min"], rec["aabb_max"]), d))
    assert 0 < len(a) < 50_000


# ------------------------------------------------------------------ scene + draw groups


def _tiny_scene(tmp_path):
    from runtime.container import write_scene

    K = fmt.SectionKind
    verts = np.zeros(3, fmt.VERTEX_DTYPE)
    meshes = np.zeros(2, fmt.MESH_DTYPE)
    meshes[0] = (0, 3, 0, 3, 0, 0, 0, 0, (0, 0, 0), (1, 1, 0))
    meshes[1] = (3, 0, 3, 0, 0, 1, 0, int(fmt.MeshFlags.DEGENERATE), (0, 0, 0), (0, 0, 0))
    mats = np.zeros(3, fmt.MATERIAL_DTYPE)
    mats["alpha_mode"] = [fmt.AlphaMode.OPAQUE, fmt.AlphaMode.MASK, fmt.AlphaMode.BLEND]
    # instance: (z centre, mesh, material); camera at origin looking down -z
    spec = [(-5, 0, 0), (-6, 0, 0), (-7, 0, 1), (-8, 0, 2), (-20, 0, 2), (-9, 0, 2),
            (-5, 1, 0), (50, 0, 0), (-10, 0, 0)]
    inst = np.zeros(len(spec), fmt.INSTANCE_DTYPE)
    for i, (z, mesh, mat) in enumerate(spec):
        inst[i]["transform"] = np.eye(4)
        inst[i]["aabb_min"], inst[i]["aabb_max"] = (-0.1, -0.1, z - 0.1), (0.1, 0.1, z + 0.1)
        inst[i]["mesh_id"], inst[i]["material_id"] = mesh, mat
    groups = np.zeros(1, fmt.GROUP_DTYPE)
    groups[0] = (0, 1, 1)
    geoms = np.zeros(1, fmt.GEOMETRY_DTYPE)
    tables = {K.VERTICES: verts, K.INDICES: np.array([0, 1, 2], fmt.INDEX_DTYPE),
              K.MESHES: meshes, K.INSTANCES: inst, K.GROUPS: groups, K.GEOMETRIES: geoms,
              K.TLAS_INSTANCES: np.zeros(0, fmt.TLAS_INSTANCE_DTYPE), K.MATERIALS: mats,
              K.METADATA: np.frombuffer(b"{}", np.uint8)}
    path = tmp_path / "tiny.hscene"
    write_scene(path, tables, flags=0, input_hash=hashlib.sha256(b"tiny").digest())
    return path


def test_scene_cull_reads_the_mapped_records_and_draw_groups_split_and_sort(tmp_path) -> None:
    import runtime

    m = frustum_matrix(-0.1, 0.1, -0.1, 0.1, 0.1, 100, "vk")
    with runtime.open(_tiny_scene(tmp_path)) as scene:
        visible = scene.cull(m)
        assert visible.tolist() == [0, 1, 2, 3, 4, 5, 6, 8]  # instance 7 is behind the camera
        groups = runtime.draw_groups(scene, visible, camera_position=(0, 0, 0))
    op, bl = groups.opaque, groups.blend
    # Opaque: material 0 (instances 0, 1, 8) then the mask material (2); mesh 1 has no triangles.
    assert op.draws["material_id"].tolist() == [0, 1]
    assert op.draws["instance_count"].tolist() == [3, 1]
    assert op.instances.tolist() == [0, 1, 8, 2]
    assert op.draws["first_instance"].tolist() == [0, 3]
    assert op.draws["index_count"].tolist() == [3, 3]
    # Blend, back to front: z = -20 (4), -9 (5), -8 (3); one (mesh, material) run of three.
    assert bl.instances.tolist() == [4, 5, 3]
    assert bl.draws["instance_count"].tolist() == [3]


def test_blend_runs_split_when_the_material_changes_between_depths() -> None:
    class Tables:
        meshes = np.zeros(1, fmt.MESH_DTYPE)
        materials = np.zeros(2, fmt.MATERIAL_DTYPE)
        instances = np.zeros(4, fmt.INSTANCE_DTYPE)

    t = Tables()
    t.meshes["index_count"] = 6
    t.materials["alpha_mode"] = fmt.AlphaMode.BLEND
    t.instances["material_id"] = [0, 1, 0, 0]
    z = np.array([-1.0, -2.0, -3.0, -4.0])
    t.instances["aabb_min"][:, 2], t.instances["aabb_max"][:, 2] = z, z
    g = culling.draw_groups(t, np.arange(4), camera_position=[0, 0, 0])
    assert g.blend.instances.tolist() == [3, 2, 1, 0]
    assert g.blend.draws["material_id"].tolist() == [0, 1, 0]
    assert g.blend.draws["instance_count"].tolist() == [2, 1, 1]
    assert len(g.opaque.draws) == 0


# ------------------------------------------------------------------ per-box rounding slack


def _textbook_pvertex(planes: np.ndarray, mn: np.ndarray, mx: np.ndarray) -> np.ndarray:
    """Float64 p-vertex distances (N, P) of the active planes, no slack: numpy's reference."""
    act = planes[np.any(planes[:, :3] != 0, axis=1)]
    lo, hi = mn.astype(np.float64), mx.astype(np.float64)
    return np.stack([np.where(p[:3] > 0, hi, lo) @ p[:3] + p[3] for p in act], axis=1)


def test_one_far_box_no_longer_lets_boxes_behind_the_camera_through() -> None:
    """The old per-block slack grew with a block's largest distance: one box at z = 1e6 made
    every other box of its 8192 survive, boxes just behind the camera included."""
    rng = np.random.default_rng(1)
    c = rng.uniform(-3, 3, (8192, 3))
    c[:, 2] = rng.uniform(0.001, 0.2, 8192)  # behind the near plane (camera looks down -z)
    mn, mx = (c - 5e-4).astype(np.float32), (c + 5e-4).astype(np.float32)
    mn[0], mx[0] = (0, 0, 1e6), (1, 1, 1e6 + 1)
    assert not culling.exact_mask(CAMERA, mn, mx).any()
    assert culling.cull(CAMERA, mn, mx).size == 0
    centres, radii = culling.bounding_spheres(mn, mx)
    assert culling.cull_spheres(CAMERA, centres, radii).size == 0


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), kind=KINDS, far=st.floats(1e4, 1e37))
def test_whether_a_box_is_kept_never_depends_on_its_neighbours(seed: int, kind: str,
                                                               far: float) -> None:
    """Far boxes (any magnitude up to float32's range) inserted anywhere and a shuffle of the
    rest change nothing about which of the other boxes are kept: the false-positive rate is a
    property of each box alone."""
    _, planes = random_frustum(seed, kind)
    rng = np.random.default_rng(seed + 3)
    mn, mx = boxes_around(planes, rng, 3000)
    alone = culling.visible_mask(planes, mn, mx)
    c, r = culling.bounding_spheres(mn, mx)
    alone_s = np.zeros(len(mn), bool)
    alone_s[culling.cull_spheres(planes, c, r)] = True
    k = 40
    fmn = (rng.uniform(-1, 1, (k, 3)) * far).astype(np.float32)
    fmx = fmn + np.float32(far * 1e-3)
    order = rng.permutation(len(mn) + k)  # the far boxes land in every position
    amn, amx = np.vstack([mn, fmn])[order], np.vstack([mx, fmx])[order]
    mixed = culling.visible_mask(planes, amn, amx)
    is_old = order < len(mn)
    assert np.array_equal(mixed[is_old], alone[order[is_old]])
    ac, ar = culling.bounding_spheres(amn, amx)
    mixed_s = np.zeros(len(amn), bool)
    mixed_s[culling.cull_spheres(planes, ac, ar)] = True
    assert np.array_equal(mixed_s[is_old], alone_s[order[is_old]])


@settings(max_examples=30, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), kind=KINDS)
def test_kernel_agrees_with_the_float64_textbook_test_outside_its_slack(seed: int,
                                                                       kind: str) -> None:
    """The compiled test is numpy's float64 p-vertex test but for boxes within the rounding
    slack (~1e-14 of their own coordinates) of a plane: those, and only those, may differ."""
    _, planes = random_frustum(seed, kind)
    mn, mx = boxes_around(planes, np.random.default_rng(seed + 5), 3000)
    dist = _textbook_pvertex(planes, mn, mx)
    textbook = (dist >= 0).all(axis=1)
    kept = culling.visible_mask(planes, mn, mx)
    m = np.maximum(np.abs(mn), np.abs(mx)).max(axis=1).astype(np.float64)
    near = (np.abs(dist) <= 1e-12 * (m[:, None] + np.abs(planes[:4, 3]).max())).any(axis=1)
    assert np.array_equal(kept[~near], textbook[~near])
    assert np.all(kept | ~textbook)  # never tighter than the textbook test


def test_empty_inputs_give_empty_uint32_indices() -> None:
    e = np.zeros((0, 3), np.float32)
    for got in (culling.cull(CAMERA, e, e), culling.cull_spheres(CAMERA, e, e[:, 0])):
        assert got.dtype == np.uint32 and got.shape == (0,)
    assert culling.visible_mask(CAMERA, e, e).shape == (0,)


def test_non_finite_and_beyond_limit_boxes_are_kept_by_both_tests() -> None:
    """NaN or Inf in any coordinate, or a float64 coordinate past COORDINATE_LIMIT (where the
    float64 sums could overflow): kept, never silently dropped. The last box is plainly
    behind the camera and is rejected, so the test has something to reject."""
    behind = [(-1.0, -1, 5), (1.0, 1, 6)]
    bad = [np.nan, np.inf, -np.inf, 1e301, -1e308]
    mn = np.array([[v, 0, 5] for v in bad] + [behind[0]], np.float64)
    mx = np.array([[1, 1, 6]] * len(bad) + [behind[1]], np.float64)
    with np.errstate(all="raise"):
        assert culling.cull(CAMERA, mn, mx).tolist() == list(range(len(bad)))
        c = np.array([[v, 0, 5.5] for v in bad] + [[0, 0, 5.5]])
        r = np.ones(len(c))
        r[0] = np.nan
        assert culling.cull_spheres(CAMERA, c, r).tolist() == list(range(len(bad)))


def test_more_than_six_planes_and_no_planes_that_can_reject() -> None:
    """The kernels take 6 planes; a seventh (a user clip plane) runs on the survivors."""
    rng = np.random.default_rng(9)
    c = rng.uniform(-5, 5, (5000, 3))
    c[:, 2] -= 5
    mn, mx = (c - 0.2).astype(np.float32), (c + 0.2).astype(np.float32)
    clip = np.array([[1.0, 0, 0, 0.5]])  # x >= -0.5
    planes = np.vstack([CAMERA, clip, -clip + [0, 0, 0, 1.0]])  # and x <= 0.5 + ...
    planes[-1] = [-1.0, 0, 0, 0.5]
    textbook = np.flatnonzero((_textbook_pvertex(planes, mn, mx) >= 0).all(axis=1))
    assert np.array_equal(culling.cull(planes, mn, mx), textbook)
    assert 0 < len(textbook) < len(culling.cull(CAMERA, mn, mx))
    assert len(culling.cull(np.tile(culling.ALWAYS_PASS, (6, 1)), mn, mx)) == 5000


def test_boxes_of_any_dtype_layout_and_byte_order_give_the_same_indices() -> None:
    """float32 converts exactly to float64, so every layout of the same values agrees."""
    rng = np.random.default_rng(4)
    c = np.round(rng.uniform(-3, 3, (1000, 3)) * 64) / 64
    c[:, 2] -= 3
    mn, mx = c - 0.125, c + 0.125
    want = culling.cull(CAMERA, mn.astype(np.float32), mx.astype(np.float32))
    assert 0 < len(want) < 1000
    for dtype in (np.float64, ">f4", "<f8", ">f8"):
        assert np.array_equal(culling.cull(CAMERA, mn.astype(dtype), mx.astype(dtype)), want)
    assert np.array_equal(culling.cull(CAMERA, np.asfortranarray(mn), np.asfortranarray(mx)),
                          want)
    ints = (np.round(c) - 1).astype(np.int32), (np.round(c) + 1).astype(np.int32)
    assert np.array_equal(culling.cull(CAMERA, *ints),
                          culling.cull(CAMERA, *(a.astype(np.float32) for a in ints)))
