"""Cooker core behaviour on hand-made glTF files: each test aims at one rule."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import runtime
from cooker import cli
from cooker.cook import CookOptions, cook
from cooker.dedup import ShareOptions
from cooker.errors import Code, CookError
from runtime import format as fmt
from tests.support.gltf import GltfBuilder
from tests.support.meshes import quad
from tests.support.paths import REPO_ROOT


def _cook(tmp_path: Path, builder: GltfBuilder, **opts) -> runtime.Scene:
    src = builder.write(tmp_path / "in.gltf")
    out = tmp_path / "out.hscene"
    cook(src, out, CookOptions(**opts))
    return runtime.open(out)


def _quad_scene(**node_props) -> GltfBuilder:
    b = GltfBuilder()
    p, i = quad()
    m = b.mesh([b.primitive(p, i, normals=np.tile([0, 0, 1], (4, 1)))])
    b.node(mesh=m, **node_props)
    return b


def test_a_quad_round_trips_through_the_file(tmp_path: Path) -> None:
    s = _cook(tmp_path, _quad_scene(translation=[1.0, 2.0, 3.0]))
    assert s.triangle_count == 2 and s.vertices.shape == (4,)
    assert s.instances["transform"][0][:3, 3].tolist() == [1.0, 2.0, 3.0]
    assert s.instances["aabb_min"][0].tolist() == [1.0, 2.0, 3.0]
    assert s.instances["aabb_max"][0].tolist() == [2.0, 3.0, 3.0]
    assert s.groups["geometry_count"].tolist() == [1]
    assert s.tlas_instances["transform"][0].tolist() == [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3]]
    assert fmt.unpack_tlas_words(s.tlas_instances)[1].tolist() == [0xFF]  # the mask
    assert s.materials.shape == (1,)  # the glTF default material, made explicit
    assert s.geometries["flags"][0] == fmt.GeometryFlags.OPAQUE


def test_fallback_tangents_are_unit_orthogonal_and_positive(tmp_path: Path) -> None:
    s = _cook(tmp_path, _quad_scene())
    t = s.vertices["tangent"]
    assert np.allclose(np.linalg.norm(t[:, :3], axis=1), 1.0, atol=1e-6)
    assert np.allclose((t[:, :3] * s.vertices["normal"]).sum(axis=1), 0.0, atol=1e-6)
    assert (t[:, 3] == 1.0).all()


def test_cooking_twice_gives_identical_bytes_even_under_another_hash_seed(tmp_path: Path) -> None:
    sample = REPO_ROOT / "samples" / "make_sample_scene.py"
    src = tmp_path / "sample.gltf"
    subprocess.run([sys.executable, str(sample), str(src)], check=True)
    outs = []
    for seed in ("0", "12345"):
        out = tmp_path / f"out{seed}.hscene"
        env = dict(os.environ, PYTHONHASHSEED=seed)
        subprocess.run([sys.executable, "-m", "cooker.cli", "cook", str(src), "-o", str(out),
                        "-q"], check=True, env=env, cwd=REPO_ROOT)
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    assert outs[0] == cook(src, None)[0]


def test_a_failed_write_leaves_the_previous_output_and_no_temp_file(tmp_path: Path,
                                                                    monkeypatch) -> None:
    src = _quad_scene().write(tmp_path / "in.gltf")
    out = tmp_path / "out.hscene"
    out.write_bytes(b"previous")

    def boom(*args, **kwargs):
        raise OSError("injected rename failure")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(CookError, match="injected") as exc:  # a coded error, not a traceback
        cook(src, out)
    assert exc.value.code == Code.IO_ERROR
    assert out.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.bin", "in.gltf", "out.hscene"]


def test_strips_and_fans_become_lists_with_the_spec_winding(tmp_path: Path) -> None:
    b = GltfBuilder()
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 0, 0]], np.float32)
    n = np.tile([0, 0, 1], (5, 1))
    strip = b.mesh([b.primitive(p[:4], normals=n[:4], mode=5)])
    fan = b.mesh([b.primitive(p, normals=n, mode=6)])
    b.node(mesh=strip)
    b.node(mesh=fan)
    s = _cook(tmp_path, b, order="source")
    strip_tris = s.mesh_vertices(0)["position"][s.mesh_indices(0)]
    assert strip_tris.tolist() == [p[[0, 1, 2]].tolist(), p[[1, 3, 2]].tolist()]
    fan_tris = s.mesh_vertices(1)["position"][s.mesh_indices(1)]
    assert fan_tris.tolist() == [p[[0, 1, 2]].tolist(), p[[0, 2, 3]].tolist(),
                                 p[[0, 3, 4]].tolist()]
    # Every triangle faces +Z (counter-clockwise seen from +Z) except the strip's spec order
    # keeps that too: winding is what the spec's index rule gives.
    e = np.cross(strip_tris[:, 1] - strip_tris[:, 0], strip_tris[:, 2] - strip_tris[:, 0])
    assert (e[:, 2] > 0).all()


def test_repeated_index_triangles_are_dropped_but_zero_area_ones_survive(tmp_path: Path) -> None:
    b = GltfBuilder()
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]], np.float32)
    idx = [0, 1, 2, 0, 0, 1, 0, 1, 3]  # good, repeated index, collinear (zero area)
    m = b.mesh([b.primitive(p, idx, normals=np.tile([0, 0, 1], (4, 1)))])
    b.node(mesh=m)
    s = _cook(tmp_path, b)
    assert s.triangle_count == 2
    assert s.metadata["stats"]["weld"]["dropped_degenerate_triangles"] == 1


def test_missing_normals_become_flat_and_a_provided_tangent_is_ignored(tmp_path: Path) -> None:
    b = GltfBuilder()
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    idx = [0, 2, 1, 0, 1, 3]  # faces -Z and -Y, sharing an edge
    tangents = np.tile([0, 0, 5, 1], (4, 1)).astype(np.float32)
    m = b.mesh([b.primitive(p, idx, tangents=tangents)])
    b.node(mesh=m)
    s = _cook(tmp_path, b, order="source")
    assert s.metadata["stats"]["vertices"]["flat_normal_primitives"] == 1
    tris = s.mesh_indices(0)
    normals = s.vertices["normal"][tris]
    assert s.vertices.shape[0] == 6  # shared corners split per face
    assert normals[0].tolist() == [[0, 0, -1]] * 3 and normals[1].tolist() == [[0, -1, 0]] * 3
    assert not np.any(s.vertices["tangent"][:, 2] == 1.0)  # the authored (0,0,1) was not used


def test_two_nodes_with_the_same_mesh_and_matrix_share_one_tlas_instance(tmp_path: Path) -> None:
    b = _quad_scene(translation=[0, 0, 5])
    b.node(mesh=0, translation=[0, 0, 5])
    b.node(mesh=0, translation=[0, 0, 6])
    s = _cook(tmp_path, b)
    assert s.instances.shape == (3,)
    assert s.tlas_instances.shape == (2,)
    assert s.metadata["stats"]["compile"]["tlas_duplicates_dropped"] == 1


def test_mirrored_and_double_sided_instances_get_their_vulkan_flags(tmp_path: Path) -> None:
    b = GltfBuilder()
    p, i = quad()
    ds = b.material(doubleSided=True)
    one = b.material()
    m0 = b.mesh([b.primitive(p, i, normals=np.tile([0, 0, 1], (4, 1)), material=ds)])
    m1 = b.mesh([b.primitive(p, i, normals=np.tile([0, 0, 1], (4, 1)), material=one),
                 b.primitive(p, i, normals=np.tile([0, 0, 1], (4, 1)), material=ds)])
    b.node(mesh=m0, scale=[-1, 1, 1])
    b.node(mesh=m1, translation=[3, 0, 0])
    s = _cook(tmp_path, b, order="source")
    custom, _, _, flags = fmt.unpack_tlas_words(s.tlas_instances)
    assert flags.tolist() == [fmt.InstanceFlags.TRIANGLE_FLIP_FACING
                     | fmt.InstanceFlags.TRIANGLE_FACING_CULL_DISABLE, 0]
    assert s.groups["geometry_count"].tolist() == [1, 2]
    assert custom.tolist() == [0, 1]


def test_mask_and_blend_geometries_allow_any_hit_once(tmp_path: Path) -> None:
    b = GltfBuilder()
    p, i = quad()
    mats = [b.material(alphaMode=m) for m in ("OPAQUE", "MASK", "BLEND")]
    m = b.mesh([b.primitive(p, i, normals=np.tile([0, 0, 1], (4, 1)), material=k) for k in mats])
    b.node(mesh=m)
    s = _cook(tmp_path, b)
    assert s.geometries["flags"].tolist() == [1, 2, 2]
    assert s.materials["alpha_mode"].tolist() == [0, 1, 2]
    assert s.materials["alpha_cutoff"].tolist() == [0.5] * 3


def test_a_degenerate_primitive_keeps_its_slot_but_gets_no_geometry(tmp_path: Path) -> None:
    b = GltfBuilder()
    p, i = quad()
    n = np.tile([0, 0, 1], (4, 1))
    m = b.mesh([b.primitive(p, [0, 0, 1], normals=n), b.primitive(p, i, normals=n)])
    only_degenerate = b.mesh([b.primitive(p, [1, 1, 1], normals=n)])
    b.node(mesh=m)
    b.node(mesh=only_degenerate)
    s = _cook(tmp_path, b)
    assert s.meshes.shape == (3,) and s.instances.shape == (3,)
    assert (s.meshes["flags"] & fmt.MeshFlags.DEGENERATE).tolist() == [1, 0, 1]
    assert s.geometries["mesh_id"].tolist() == [1]
    assert s.groups["geometry_count"].tolist() == [1, 0]
    assert s.tlas_instances.shape == (1,)  # the all-degenerate group has no BLAS


def test_world_boxes_contain_every_transformed_vertex(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    b = GltfBuilder()
    p = rng.normal(size=(60, 3)).astype(np.float32) * 100
    m = b.mesh([b.primitive(p, np.arange(60), normals=np.tile([0, 1, 0], (60, 1)))])
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    b.node(mesh=m, rotation=q.tolist(), translation=[1e4, -3.5, 0.1], scale=[0.3, 7, -2])
    s = _cook(tmp_path, b)
    inst = s.instances[0]
    v = s.vertices["position"].astype(np.float64)
    w = v @ inst["transform"][:3, :3].astype(np.float64).T + inst["transform"][:3, 3]
    assert (w >= inst["aabb_min"]).all() and (w <= inst["aabb_max"]).all()


def test_morton_order_permutes_triangles_without_changing_them(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    b = GltfBuilder()
    p = rng.random((300, 3)).astype(np.float32)
    m = b.mesh([b.primitive(p, rng.permutation(300), normals=np.tile([0, 1, 0], (300, 1)))])
    b.node(mesh=m)

    def triangles(order: str) -> np.ndarray:
        s = _cook(tmp_path / order, b, order=order)
        t = s.vertices["position"][s.indices.reshape(-1, 3)].reshape(-1, 9)
        return t[np.lexsort(t.T[::-1])]

    assert np.array_equal(triangles("morton"), triangles("source"))


def test_a_file_without_a_scene_cooks_its_meshes_with_zero_instances(tmp_path: Path) -> None:
    b = _quad_scene()
    del b.doc["scene"], b.doc["scenes"]
    src = b.write(tmp_path / "in.gltf")
    _, report = cook(src, tmp_path / "out.hscene")
    s = runtime.open(tmp_path / "out.hscene")
    assert s.meshes.shape == (1,) and s.instances.shape == (0,) and s.tlas_instances.shape == (0,)
    assert any("no scene" in w for w in report.warnings)


def _expect_error(tmp_path: Path, builder: GltfBuilder, code: Code, pointer: str) -> None:
    src = builder.write(tmp_path / "in.gltf")
    out = tmp_path / "out.hscene"
    with pytest.raises(CookError) as info:
        cook(src, out)
    assert info.value.code == code
    assert info.value.pointer == pointer
    assert info.value.file == str(src)
    assert not out.exists()


def test_an_index_out_of_range_is_a_coded_error(tmp_path: Path) -> None:
    b = GltfBuilder()
    p, _ = quad()
    b.node(mesh=b.mesh([b.primitive(p, [0, 1, 4])]))
    _expect_error(tmp_path, b, Code.INDEX_RANGE, "/meshes/0/primitives/0/indices")


def test_counts_that_disagree_with_position_are_a_coded_error(tmp_path: Path) -> None:
    b = GltfBuilder()
    p, i = quad()
    b.node(mesh=b.mesh([b.primitive(p, i, normals=np.tile([0, 0, 1], (3, 1)))]))
    _expect_error(tmp_path, b, Code.COUNT_MISMATCH, "/meshes/0/primitives/0/attributes/NORMAL")


def test_nan_positions_are_a_coded_error(tmp_path: Path) -> None:
    b = GltfBuilder()
    p, i = quad()
    p[2, 1] = np.nan
    b.node(mesh=b.mesh([b.primitive(p, i)]))
    _expect_error(tmp_path, b, Code.NON_FINITE, "/meshes/0/primitives/0/attributes/POSITION")


def test_a_node_cycle_is_a_coded_error(tmp_path: Path) -> None:
    b = _quad_scene()
    b.node(root=False, children=[0])
    b.doc["nodes"][0]["children"] = [1]
    _expect_error(tmp_path, b, Code.NODE_GRAPH, "/nodes/0")


def test_a_required_extension_we_lack_is_named(tmp_path: Path) -> None:
    b = _quad_scene()
    b.doc["extensionsRequired"] = ["EXT_lights_image_based"]
    b.doc["extensionsUsed"] = ["EXT_lights_image_based"]
    _expect_error(tmp_path, b, Code.UNSUPPORTED_EXTENSION, "/extensionsRequired/0")


def test_a_buffer_uri_escaping_the_asset_folder_is_refused(tmp_path: Path) -> None:
    (tmp_path / "secret.bin").write_bytes(b"\0" * 64)
    b = _quad_scene()
    src = b.write(tmp_path / "asset" / "in.gltf")
    doc = json.loads(src.read_text())
    doc["buffers"][0]["uri"] = "../secret.bin"
    src.write_text(json.dumps(doc))
    with pytest.raises(CookError) as info:
        cook(src, tmp_path / "out.hscene")
    assert info.value.code == Code.URI_ESCAPE and info.value.pointer == "/buffers/0/uri"


def test_cli_exit_codes_and_no_output_on_invalid_input(tmp_path: Path, capsys) -> None:
    b = GltfBuilder()
    p, _ = quad()
    b.node(mesh=b.mesh([b.primitive(p, [0, 1, 9])]))
    src = b.write(tmp_path / "bad.gltf")
    out = tmp_path / "bad.hscene"
    assert cli.main(["cook", str(src), "-o", str(out)]) == cli.EXIT_INVALID
    assert "E_INDEX_RANGE" in capsys.readouterr().err and not out.exists()
    assert cli.main(["cook", str(src)]) == cli.EXIT_USAGE  # -o missing
    assert cli.main(["--version"]) == cli.EXIT_OK
    good = _quad_scene().write(tmp_path / "good.gltf")
    assert cli.main(["cook", str(good), "-o", str(out), "-q"]) == cli.EXIT_OK
    assert cli.main(["inspect", str(out), "--json"]) == cli.EXIT_OK
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["triangles"] == 2 and summary["tlas_instances"] == 1


def test_tlas_dedup_keeps_first_occurrences_in_traversal_order(tmp_path: Path) -> None:
    # 40 meshes placed 2000 times at the identity: one TLAS instance per mesh, in the order each
    # mesh was first reached (with --order source), whatever order the hash sort left them in.
    rng = np.random.default_rng(5)
    b = GltfBuilder()
    p, i = quad()
    for _ in range(40):
        b.mesh([b.primitive(p, i, normals=np.tile([0, 0, 1], (4, 1)))])
    order = rng.integers(0, 40, 2000)
    for m in order:
        b.node(mesh=int(m))
    # Content dedup off: the 40 meshes are bit-identical and would share one group.
    s = _cook(tmp_path, b, order="source", share=ShareOptions(dedup=False))
    _, first = np.unique(order, return_index=True)
    assert s.tlas_instances["group_id"].tolist() == order[np.sort(first)].tolist()
    assert s.metadata["stats"]["compile"]["tlas_duplicates_dropped"] == 2000 - 40


def test_cooked_files_are_readable_by_others_per_the_umask(tmp_path: Path) -> None:
    src = _quad_scene().write(tmp_path / "in.gltf")
    old = os.umask(0o022)
    try:
        cook(src, tmp_path / "out.hscene")
    finally:
        os.umask(old)
    assert (tmp_path / "out.hscene").stat().st_mode & 0o777 == 0o644


def test_instanced_copies_follow_their_node_in_copy_order(tmp_path: Path) -> None:
    b = _quad_scene()
    t = np.arange(30, dtype=np.float32).reshape(10, 3)
    b.doc["nodes"][0]["extensions"] = {"EXT_mesh_gpu_instancing": {
        "attributes": {"TRANSLATION": b.accessor(t)}}}
    b.doc["extensionsUsed"] = ["EXT_mesh_gpu_instancing"]
    s = _cook(tmp_path, b, order="source")
    assert s.instances.shape == (10,)
    assert np.array_equal(s.instances["transform"][:, :3, 3], t)


def test_input_hash_covers_each_input_byte_once(tmp_path: Path) -> None:
    """The GLB BIN chunk and data: URIs are bytes of the main file; only own files are added."""
    import base64
    import hashlib

    from cooker import gltf_io
    from cooker.cook import input_hash

    b = GltfBuilder()
    b.node(mesh=b.mesh([b.primitive(*quad())]))
    blob = bytes(b.blob)
    options = CookOptions()
    canon = json.dumps(options.canonical(), sort_keys=True).encode()

    def recipe(*parts: bytes) -> bytes:
        h = hashlib.sha256(b"himalaya-cook input v1\0")
        for part in parts:
            h.update(len(part).to_bytes(8, "little") + part)
        h.update(canon)
        return h.digest()

    glb = tmp_path / "a.glb"
    b.write_glb(glb)
    assert input_hash(gltf_io.load(glb), options) == recipe(glb.read_bytes())

    data = tmp_path / "b.gltf"
    uri = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    data.write_text(json.dumps(dict(b.doc, buffers=[{"uri": uri, "byteLength": len(blob)}])))
    assert input_hash(gltf_io.load(data), options) == recipe(data.read_bytes())

    ext = b.write(tmp_path / "c.gltf")
    assert input_hash(gltf_io.load(ext), options) == recipe(ext.read_bytes(), blob)
    # A changed buffer byte changes the hash, wherever the buffer lives.
    (tmp_path / "c.bin").write_bytes(blob[:-1] + bytes([blob[-1] ^ 1]))
    assert input_hash(gltf_io.load(ext), options) != recipe(ext.read_bytes(), blob)
