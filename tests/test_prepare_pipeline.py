"""Optional stages wired into the cook: xatlas uv1, smooth/flat normals, repair, and their order.

The invariant that matters most: tangents are generated after the unwrap, so a vertex splits at
an atlas chart seam AND at a UV-mirror tangent seam, and the bitwise weld keeps both.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import runtime
from cooker.cook import CookOptions, cook
from cooker.fixups import FixupOptions
from cooker.uv_atlas import AtlasOptions
from cooker.vertices import VertexOptions
from tests.support.gltf import GltfBuilder

SMALL_ATLAS = AtlasOptions(resolution=256)


def _mirrored_cylinder() -> GltfBuilder:
    """A closed cylinder band whose uv0.u runs 0 -> 1 -> 0 around it (mirrored halves), with a
    normal-mapped material and no TANGENT: MikkTSpace must flip w across the mirror line."""
    n_seg, rings = 24, 4
    a = np.linspace(0, 2 * np.pi, n_seg, endpoint=False)
    z = np.linspace(0, 1, rings)
    ang, zz = np.meshgrid(a, z)
    pos = np.stack([np.cos(ang), np.sin(ang), zz], -1).reshape(-1, 3).astype(np.float32)
    nrm = np.stack([np.cos(ang), np.sin(ang), 0 * zz], -1).reshape(-1, 3).astype(np.float32)
    u = 1 - np.abs(ang / np.pi - 1)
    uv = np.stack([u, zz], -1).reshape(-1, 2).astype(np.float32)
    tris = []
    for r in range(rings - 1):
        for s in range(n_seg):
            i0, i1 = r * n_seg + s, r * n_seg + (s + 1) % n_seg
            j0, j1 = i0 + n_seg, i1 + n_seg
            tris += [i0, i1, j1, i0, j1, j0]
    b = GltfBuilder()
    b.doc["textures"] = [{"source": 0}]
    b.doc["images"] = [{"uri": "n.png"}]
    mat = b.material(normalTexture={"index": 0})
    b.node(mesh=b.mesh([b.primitive(pos, tris, normals=nrm, uv0=uv, material=mat)]))
    return b


def _cook(tmp_path: Path, b: GltfBuilder, name: str, **prep) -> runtime.Scene:
    src = b.write(tmp_path / "in.gltf")
    out = tmp_path / f"{name}.hscene"
    cook(src, out, CookOptions(fixups=FixupOptions(atlas=SMALL_ATLAS, **prep)))
    return runtime.open(out)


def _sorted_world_triangles(s: runtime.Scene) -> np.ndarray:
    t = s.vertices["position"][s.indices.reshape(-1, 3)].reshape(-1, 9)
    return t[np.lexsort(t.T[::-1])]


def test_xatlas_uv1_keeps_triangles_and_splits_both_chart_and_tangent_seams(tmp_path) -> None:
    b = _mirrored_cylinder()
    plain = _cook(tmp_path, b, "plain")
    atlas = _cook(tmp_path, b, "atlas", uv1="xatlas")
    assert np.array_equal(_sorted_world_triangles(plain), _sorted_world_triangles(atlas))
    v = atlas.vertices
    assert (v["uv1"] >= 0).all() and (v["uv1"] <= 1).all() and np.ptp(v["uv1"]) > 0.5
    tri = atlas.indices.reshape(-1, 3)
    e1, e2 = v["uv1"][tri[:, 1]] - v["uv1"][tri[:, 0]], v["uv1"][tri[:, 2]] - v["uv1"][tri[:, 0]]
    assert (np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 0).all()
    # Tangent seam: some position carries both handedness signs, in both cooks (split, kept).
    for s in (plain, atlas):
        _, inv = np.unique(s.vertices["position"], axis=0, return_inverse=True)
        signs = np.zeros(inv.max() + 1, int)
        np.bitwise_or.at(signs, inv.reshape(-1), np.where(s.vertices["tangent"][:, 3] > 0, 1, 2))
        assert (signs == 3).any()
    # ... and chart seams add vertices at positions already present with another uv1.
    assert atlas.vertices.shape[0] > plain.vertices.shape[0]
    assert atlas.metadata["stats"]["prepare"]["unwrapped_meshes"] == 1
    assert atlas.metadata["stats"]["prepare"]["atlases"]["0"]["charts"] >= 1


def test_uv1_none_discards_authored_texcoord_1(tmp_path) -> None:
    b = _mirrored_cylinder()
    prim = b.doc["meshes"][0]["primitives"][0]
    prim["attributes"]["TEXCOORD_1"] = prim["attributes"]["TEXCOORD_0"]
    assert np.ptp(_cook(tmp_path, b, "src").vertices["uv1"]) > 0
    assert not _cook(tmp_path, b, "none", uv1="none").vertices["uv1"].any()


def test_smooth_normals_replace_flat_ones_where_normal_is_missing(tmp_path) -> None:
    b = _mirrored_cylinder()
    del b.doc["meshes"][0]["primitives"][0]["attributes"]["NORMAL"]
    flat = _cook(tmp_path, b, "flat")
    smooth = _cook(tmp_path, b, "smooth", normals="smooth")
    assert flat.metadata["stats"]["vertices"]["flat_normal_primitives"] == 1
    assert smooth.metadata["stats"]["vertices"]["flat_normal_primitives"] == 0
    assert smooth.metadata["stats"]["prepare"]["smooth_normal_primitives"] == 1
    n = smooth.vertices["normal"]
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-6)
    assert smooth.vertices.shape[0] < flat.vertices.shape[0]  # no per-face split
    assert np.abs(n[:, 2]).max() < 0.75  # side normals point outward, not up


def test_repair_basic_records_each_step_and_keeps_live_triangles(tmp_path) -> None:
    b = _mirrored_cylinder()
    prim = b.doc["meshes"][0]["primitives"][0]
    plain = _cook(tmp_path, b, "plain")
    repaired = _cook(tmp_path, b, "rep", repair="basic")
    rec = repaired.metadata["stats"]["prepare"]["repair"][0]
    assert rec["level"] == "basic" and [s["name"] for s in rec["steps"]]
    assert np.array_equal(_sorted_world_triangles(plain), _sorted_world_triangles(repaired))
    assert prim["attributes"]


def test_the_xatlas_cache_gives_byte_identical_output(tmp_path) -> None:
    b = _mirrored_cylinder()
    src = b.write(tmp_path / "in.gltf")
    opts = CookOptions(fixups=FixupOptions(uv1="xatlas", atlas=SMALL_ATLAS,
                                              cache_dir=tmp_path / "cache"),
                       vertex=VertexOptions(tangents="auto"))
    first, _ = cook(src, None, opts)
    assert any((tmp_path / "cache").rglob("*"))
    second, _ = cook(src, None, opts)
    assert first == second


def test_a_corrupt_or_stale_cache_entry_is_recomputed_not_trusted(tmp_path) -> None:
    b = _mirrored_cylinder()
    src = b.write(tmp_path / "in.gltf")
    opts = CookOptions(fixups=FixupOptions(uv1="xatlas", atlas=SMALL_ATLAS,
                                              cache_dir=tmp_path / "cache"))
    reference, _ = cook(src, None, opts)
    entries = [p for p in (tmp_path / "cache").rglob("*") if p.is_file()]
    assert entries
    for damage in (b"", b"PK\x03\x04 truncated"):
        for p in entries:
            p.write_bytes(damage)
        again, _ = cook(src, None, opts)
        assert again == reference
