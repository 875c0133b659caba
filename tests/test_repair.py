"""cooker.repair: a dirty-mesh generator cleaned to the expected counts; triangle-set invariants."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymeshlab
import pytest

from cooker.repair import CHANGES_TRIANGLES, STEPS, RepairOptions, repair_primitive, run_steps
from tests.support.meshes import height_field

ALL_STEPS = STEPS["full"]


def grid(n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Height field z = sin(x): manifold, consistently wound (+z up), collinear along y."""
    return height_field(n, lambda x, y: 0.3 * np.sin(x))


@dataclass
class Dirty:
    positions: np.ndarray
    indices: np.ndarray
    attributes: dict[str, np.ndarray]
    duplicate_vertices: int
    duplicate_faces: int
    null_faces: int
    unreferenced: int
    fin_edge: tuple[int, int]


def dirty_mesh(n: int = 8, k_dup: int = 3, d_dup: int = 4, rng_seed: int = 0) -> Dirty:
    """Clean grid + known defects: k duplicated vertices, d repeated faces (half reversed),
    2 null faces, 3 unreferenced vertices, a fin on an interior edge (non-manifold edge) and a
    bow-tie triangle touching one corner (non-manifold vertex)."""
    rng = np.random.default_rng(rng_seed)
    pos, tri = grid(n)
    side = n + 1
    pos_l, tri_l = list(pos), list(tri)
    # duplicated vertices: copies of interior vertices, one incident face re-pointed to the copy
    interior = [x * side + y for x in range(2, n - 1) for y in range(2, n - 1)]
    for v in rng.choice(interior, k_dup, replace=False):
        f = int(np.flatnonzero((tri == v).any(axis=1))[0])
        tri_l[f] = np.where(tri_l[f] == v, len(pos_l), tri_l[f])
        pos_l.append(pos[v].copy())
    # repeated faces
    for j, f in enumerate(rng.choice(len(tri), d_dup, replace=False)):
        tri_l.append(tri[f][::-1].copy() if j % 2 else tri[f].copy())
    # null faces: a repeated index, and three collinear vertices along y (z depends on x only)
    tri_l.append(np.array([0, 0, 1]))
    tri_l.append(np.array([3 * side + 1, 3 * side + 2, 3 * side + 3]))
    # unreferenced vertices
    for _ in range(3):
        pos_l.append(rng.normal(size=3).astype(np.float32) + 100)
    # fin: third face on the interior edge (a, b)
    a, b = 4 * side + 4, 4 * side + 5
    pos_l.append((pos[a] + pos[b]) / 2 + np.array([0, 0, 1], np.float32))
    tri_l.append(np.array([a, b, len(pos_l) - 1]))
    # bow-tie at the grid's corner vertex 0 (outside the grid, x < 0 and y < 0)
    pos_l += [np.array([-1, 0, 0], np.float32), np.array([0, -1, 0], np.float32)]
    tri_l.append(np.array([0, len(pos_l) - 2, len(pos_l) - 1]))
    p = np.array(pos_l, np.float32)
    t = np.array(tri_l, np.int64)
    attrs = {"uv0": p[:, :2] * 0.1, "normal": np.tile(np.float32([0, 0, 1]), (len(p), 1))}
    return Dirty(p, t, attrs, k_dup, d_dup, 2, 3, (a, b))


def oriented_triangles(p: np.ndarray, t: np.ndarray) -> list[tuple]:
    """Non-degenerate triangles as position triples, rotated to a canonical first corner."""
    tri = p.astype(np.float64)[t]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    out = []
    for corners in tri[area > 0]:  # test-side bookkeeping over a few hundred triangles
        rows = [tuple(c) for c in corners]
        k = rows.index(min(rows))
        out.append(tuple(rows[k:] + rows[:k]))
    return sorted(out)


def unordered(tris: list[tuple]) -> list[tuple]:
    return sorted(tuple(sorted(t)) for t in tris)


def step(stats, name):
    (s,) = [s for s in stats.steps if s.name == name]
    return s


def topology(p: np.ndarray, t: np.ndarray) -> dict:
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(p.astype(np.float64), t.astype(np.int32)))
    return ms.get_topological_measures()


def test_basic_cleans_dirty_mesh_to_expected_counts():
    d = dirty_mesh()
    p, t, attrs, stats = repair_primitive(
        d.positions, d.indices, d.attributes, RepairOptions("basic")
    )
    assert [s.status for s in stats.steps] == ["applied"] * 4
    assert step(stats, "duplicate_vertices").vertices_removed == d.duplicate_vertices
    assert step(stats, "duplicate_faces").faces_removed == d.duplicate_faces
    # MeshLab's duplicate-vertex pass drops the face with a repeated index; the other is null
    assert step(stats, "duplicate_vertices").faces_removed == 1
    assert step(stats, "null_faces").faces_removed == d.null_faces - 1
    assert step(stats, "unreferenced_vertices").vertices_removed == d.unreferenced
    assert len(t) == len(d.indices) - d.duplicate_faces - d.null_faces
    assert len(p) == len(d.positions) - d.duplicate_vertices - d.unreferenced
    assert t.dtype == np.uint32 and p.dtype == np.float32
    assert stats.to_dict()["steps"][0] == {
        "name": "duplicate_vertices",
        "status": "applied",
        "reason": "",
        "vertices_removed": d.duplicate_vertices,
        "vertices_added": 0,
        "faces_removed": 1,
        "faces_flipped": 0,
    }


def test_full_leaves_a_two_manifold_coherently_oriented_mesh():
    d = dirty_mesh()
    before = topology(d.positions, d.indices)
    assert before["non_two_manifold_edges"] >= 1 and not before["is_mesh_two_manifold"]
    p, t, _, stats = repair_primitive(d.positions, d.indices, d.attributes, RepairOptions("full"))
    assert [s.status for s in stats.steps] == ["applied"] * len(ALL_STEPS)
    assert step(stats, "non_manifold_edges").faces_removed >= 1
    assert step(stats, "non_manifold_vertices").vertices_added == 1
    after = topology(p, t)
    assert after["is_mesh_two_manifold"] and after["unreferenced_vertices"] == 0
    # the grid (the component of face 0) is wound +z everywhere again
    tri = p.astype(np.float64)[t]
    nz = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
    on_grid = (tri[:, :, 0] >= 0).all(axis=1) & (tri[:, :, 1] >= 0).all(axis=1)
    on_grid &= (tri[:, :, 2] <= 0.31).all(axis=1)  # not the fin
    assert (nz[on_grid] > 0).all()
    # faces removed by non_manifold_edges all touched the fin's edge
    removed = np.setdiff1d(np.arange(len(d.indices)), stats.face_map)
    a, b = d.fin_edge
    nm_removed = [f for f in removed if (d.indices[f] == a).any() and (d.indices[f] == b).any()]
    assert len(nm_removed) >= step(stats, "non_manifold_edges").faces_removed


@pytest.mark.parametrize("name", ALL_STEPS)
def test_steps_change_triangles_only_by_their_purpose(name):
    d = dirty_mesh()
    before = oriented_triangles(d.positions, d.indices)
    p, t, _, stats = run_steps(d.positions, d.indices, d.attributes, (name,))
    after = oriented_triangles(p, t)
    if name not in CHANGES_TRIANGLES:
        assert after == before
    elif name == "duplicate_faces":
        assert sorted(set(unordered(after))) == sorted(set(unordered(before)))
        assert len(set(unordered(after))) == len(after)
    elif name == "non_manifold_edges":
        assert set(after) <= set(before) and len(after) < len(before)
    elif name == "orient_coherently":
        assert step(stats, name).status == "refused"  # the dirty mesh is not manifold
        assert "manifold" in step(stats, name).reason
        assert after == before


def test_orientation_flips_exactly_the_reversed_faces():
    pos, tri = grid(6)
    flipped = [5, 17, 30]
    tri[flipped] = tri[flipped][:, ::-1]
    before = oriented_triangles(pos, tri)
    p, t, _, stats = run_steps(pos, tri, {}, ("orient_coherently",))
    assert step(stats, "orient_coherently").faces_flipped == len(flipped)
    assert unordered(oriented_triangles(p, t)) == unordered(before)
    assert oriented_triangles(p, t) == oriented_triangles(*grid(6))


def test_attributes_travel_with_their_vertices():
    d = dirty_mesh()
    # a 4-wide attribute that, like uv0 and normal, is equal on the duplicated copies
    d.attributes["tangent"] = np.c_[np.sin(d.positions), np.ones(len(d.positions))].astype("f4")
    p, t, attrs, stats = repair_primitive(
        d.positions, d.indices, d.attributes, RepairOptions("full")
    )
    assert np.array_equal(p, d.positions[stats.vertex_map])
    for k, v in d.attributes.items():
        assert np.array_equal(attrs[k], v[stats.vertex_map])
    # every output face shows the same full vertices as its source face
    src = d.indices[stats.face_map]
    for k, v in {"position": d.positions, **d.attributes}.items():
        out = {"position": p, **attrs}[k]
        a = np.sort(out[t].reshape(len(t), 3, -1).view(np.void), axis=1)
        b = np.sort(v[src].reshape(len(t), 3, -1).view(np.void), axis=1)
        assert np.array_equal(a, b), k


def test_merging_vertices_across_a_uv_seam_is_refused():
    d = dirty_mesh()
    d.attributes["uv0"][9 * 9] += 0.5  # the first duplicated copy now differs in uv: a seam
    seam = d.attributes["uv0"].copy()
    p, t, attrs, stats = repair_primitive(
        d.positions, d.indices, d.attributes, RepairOptions("basic")
    )
    dv = step(stats, "duplicate_vertices")
    assert dv.status == "refused" and "attributes" in dv.reason and dv.vertices_removed == 0
    assert step(stats, "null_faces").status == "applied"
    assert np.array_equal(attrs["uv0"], seam[stats.vertex_map])
    assert len(p) == len(d.positions) - d.unreferenced  # nothing merged


def test_empty_single_and_invalid_inputs():
    empty = np.zeros((0, 3), np.float32)
    p, t, _, stats = repair_primitive(empty, np.zeros((0, 3)), {}, RepairOptions("full"))
    assert len(p) == 0 and len(t) == 0
    assert all(s.status == "skipped" for s in stats.steps)
    lone = np.ones((2, 3), np.float32)
    p, t, _, stats = repair_primitive(lone, np.zeros((0, 3)), {}, RepairOptions("basic"))
    assert len(p) == 0 and step(stats, "unreferenced_vertices").vertices_removed == 2
    one = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    p, t, _, stats = repair_primitive(one, np.array([[0, 1, 2]]), {}, RepairOptions("full"))
    assert t.tolist() == [[0, 1, 2]] and np.array_equal(p, one)
    assert all(s.status == "applied" for s in stats.steps)
    zero = np.zeros((3, 3), np.float32)
    p, t, _, stats = repair_primitive(zero, np.array([[0, 1, 2]]), {}, RepairOptions("basic"))
    assert len(t) == 0 and len(p) == 0  # only a zero-area face: nothing survives
    nan = one.copy()
    nan[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        repair_primitive(nan, np.array([[0, 1, 2]]), {}, RepairOptions("basic"))
    with pytest.raises(ValueError, match="rows"):
        repair_primitive(one, np.array([[0, 1, 2]]), {"uv0": np.zeros((2, 2))})
    with pytest.raises(ValueError, match="level"):
        RepairOptions("aggressive")


def test_huge_coordinates_are_kept_exactly():
    d = dirty_mesh()
    huge = (d.positions.astype(np.float64) * 1e30).astype(np.float32)
    p, t, _, stats = repair_primitive(huge, d.indices, {}, RepairOptions("basic"))
    assert np.array_equal(p, huge[stats.vertex_map])
    null = step(stats, "duplicate_vertices").faces_removed + step(stats, "null_faces").faces_removed
    assert null == d.null_faces
    assert step(stats, "duplicate_faces").faces_removed == d.duplicate_faces
