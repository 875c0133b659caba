"""cooker.normals: angle-weighted smooth normals and flat normals."""

from __future__ import annotations

import numpy as np
import pymeshlab
import pytest

from cooker.normals import flat_normals, smooth_normals, weld_by_position
from tests.support.meshes import plane_grid, uv_sphere


def cube_corner(split_x: int) -> tuple[np.ndarray, np.ndarray]:
    """Three unit faces meeting at the origin; the x = 0 face is a fan of `split_x` triangles.

    Each face spans a right angle at the origin however it is cut, so the angle-weighted normal
    there is (1,1,1)/sqrt(3) for any split; a uniform or area-weighted average depends on it.
    """
    pos = [[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1], [1, 0, 0], [1, 0, 1], [1, 1, 0]]
    tris = [[0, 5, 4], [0, 3, 5], [0, 4, 6], [0, 6, 1]]  # y = 0 face and z = 0 face, +y / +z
    # x = 0 face: fan around the origin over the polyline (0,1,0) -> (0,1,1) -> (0,0,1)
    s = np.linspace(0.0, 2.0, split_x + 1)
    fan = np.c_[np.zeros_like(s), np.clip(2.0 - s, 0, 1), np.clip(s, 0, 1)]
    base = len(pos)
    pos += fan.tolist()
    tris += [[0, base + k, base + k + 1] for k in range(split_x)]
    return np.array(pos, np.float32), np.array(tris, np.uint32)


def test_flat_plane_gets_face_normal():
    vertices, triangles = plane_grid(3)
    pos, tri = vertices.astype(np.float32), triangles.astype(np.uint32)
    n = smooth_normals(pos, tri)
    assert n.dtype == np.float32 and n.shape == (16, 3)
    np.testing.assert_allclose(n, np.tile([0, 0, 1], (16, 1)), atol=1e-7)


def test_sphere_normals_point_radially():
    pos, tri = uv_sphere()
    n = smooth_normals(pos, tri)
    cos = np.einsum("ij,ij->i", n, pos / np.linalg.norm(pos, axis=1, keepdims=True))
    assert cos.min() > 0.999


@pytest.mark.parametrize("split", [1, 2, 5])
def test_angle_weighting_is_independent_of_triangulation(split):
    pos, tri = cube_corner(split)
    n = smooth_normals(pos, tri)[0]
    np.testing.assert_allclose(n, np.ones(3) / np.sqrt(3), atol=1e-6)


def test_vertices_at_one_position_share_the_normal():
    pos, tri = uv_sphere(8, 12)
    # split vertex 5 into a copy used by half its faces (a UV seam)
    users = np.flatnonzero((tri == 5).any(axis=1))
    pos2 = np.vstack([pos, pos[5:6]])
    tri2 = tri.copy()
    for f in users[: len(users) // 2]:
        tri2[f][tri2[f] == 5] = len(pos)
    n_split = smooth_normals(pos2, tri2)
    n_welded = smooth_normals(pos, tri)
    assert np.array_equal(n_split[5], n_split[-1])
    np.testing.assert_allclose(n_split[:-1], n_welded, atol=1e-6)


def test_weld_by_position_folds_negative_zero():
    ids, count = weld_by_position(np.array([[0, 0, 0], [-0.0, 0, 0], [1, 0, 0]], np.float32))
    assert count == 2 and ids.tolist() == [0, 0, 1]


def test_degenerate_isolated_and_cancelling_vertices_get_unit_fallbacks():
    pos = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5], [2, 0, 0], [3, 0, 0], [4, 0, 0]], np.float32
    )
    # face 0 and its reversed twin cancel; face 2 is degenerate (collinear); vertex 3 isolated
    tri = np.array([[0, 1, 2], [0, 2, 1], [4, 5, 6]], np.uint32)
    n = smooth_normals(pos, tri)
    assert np.isfinite(n).all()
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(n[3], [0, 0, 1])  # isolated: +Z
    np.testing.assert_allclose(n[4], [0, 0, 1])  # only degenerate faces: +Z
    assert abs(n[0][2]) == pytest.approx(1.0)  # cancelled: one incident face's normal


def test_empty_and_invalid_inputs():
    assert smooth_normals(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)).shape == (0, 3)
    assert smooth_normals(np.zeros((2, 3), np.float32), np.zeros((0, 3), np.uint32)).shape == (2, 3)
    bad = np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]], np.float32)
    with pytest.raises(ValueError, match="NaN"):
        smooth_normals(bad, np.array([[0, 1, 2]], np.uint32))
    with pytest.raises(ValueError, match="out of range"):
        smooth_normals(np.zeros((2, 3), np.float32), np.array([[0, 1, 2]], np.uint32))


def test_huge_coordinates_stay_finite():
    pos, tri = uv_sphere(6, 8)
    n = smooth_normals(pos * np.float32(1e37), tri)
    assert np.isfinite(n).all()
    np.testing.assert_allclose(n, smooth_normals(pos, tri), atol=1e-5)


def test_flat_normals_give_each_corner_its_face_normal():
    pos, tri = uv_sphere(6, 8)
    n, zero_area = flat_normals(pos, tri)
    assert n.shape == (3 * len(tri), 3) and n.dtype == np.float32
    p = pos[tri].astype(np.float64)
    face = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area = np.linalg.norm(face, axis=1)
    assert np.array_equal(zero_area, area == 0.0)
    live = ~zero_area
    face[live] /= area[live, None]
    corners = n.reshape(-1, 3, 3)
    np.testing.assert_allclose(corners[live], np.repeat(face[live][:, None], 3, axis=1),
                               atol=1e-6)
    assert (corners[zero_area] == (0.0, 0.0, 1.0)).all()


def test_flat_normals_of_a_zero_area_triangle_are_plus_z():
    pos = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], np.float32)
    n, zero_area = flat_normals(pos, np.array([[0, 1, 2], [0, 3, 1]], np.uint32))
    assert zero_area.tolist() == [True, False]
    assert (n[:3] == (0.0, 0.0, 1.0)).all()
    assert (n[3:] == (0.0, 0.0, -1.0)).all()  # the live triangle keeps its own normal


def test_matches_pymeshlab_angle_weighted_normals():
    pos, tri = uv_sphere(12, 20)
    rng = np.random.default_rng(3)
    pos = (pos * (1 + 0.2 * rng.random((len(pos), 1)))).astype(np.float32)  # lumpy, irregular
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(pos.astype(np.float64), tri.astype(np.int32)))
    ms.compute_normal_per_vertex(weightmode="By Angle")
    ref = ms.current_mesh().vertex_normal_matrix()
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(smooth_normals(pos, tri), ref, atol=1e-5)
