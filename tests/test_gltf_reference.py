"""The independent glTF reader is itself checked: against hand-built files with known bytes, and
against the numbers the corpus states about its own models (README and SOURCE.json).

A yardstick that silently agreed with a wrong cooker would be worse than none, so each decoding
rule the corpus tests rely on (stride, normalisation, sparse, GLB, strips, fans, TRS order,
instancing) has a case here whose expected value is computed a different way.
"""

from __future__ import annotations

import base64
import json
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.support import gltf_reference as ref
from tests.support.gltf import glb_bytes

# ---------------------------------------------------------------------------------------------
# Hand-built files


def _synthetic(tmp_path: Path, container: str) -> Path:
    """A glTF whose accessors exercise stride, normalized ints, matrix padding and sparse."""
    blob = bytearray()
    # accessor 0: VEC3 float, interleaved with 4 junk bytes (byteStride 16)
    for i in range(3):
        blob += struct.pack("<3f", i, 10 + i, -i) + b"\xAA" * 4
    off1 = len(blob)
    blob += struct.pack("<4b", -128, 127, 0, -1)  # accessor 1: VEC2 i8 normalized, 2 elements
    off2 = len(blob)
    blob += struct.pack("<3H", 0, 65535, 32768) + b"\0\0"  # accessor 2: u16 normalized scalar
    off3 = len(blob)
    blob += bytes([1, 2, 0xEE, 0xEE, 3, 4, 0xEE, 0xEE])  # accessor 3: MAT2 u8, padded columns
    off4 = len(blob)
    blob += bytes([1, 3]) + b"\0\0" + struct.pack("<6f", 1, 2, 3, 4, 5, 6)  # sparse parts
    views = [
        {"buffer": 0, "byteOffset": 0, "byteLength": off1, "byteStride": 16},
        {"buffer": 0, "byteOffset": off1, "byteLength": 4},
        {"buffer": 0, "byteOffset": off2, "byteLength": 6},
        {"buffer": 0, "byteOffset": off3, "byteLength": 8},
        {"buffer": 0, "byteOffset": off4, "byteLength": 2},
        {"buffer": 0, "byteOffset": off4 + 4, "byteLength": 24},
    ]
    accessors = [
        {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"},
        {"bufferView": 1, "componentType": 5120, "normalized": True, "count": 2, "type": "VEC2"},
        {"bufferView": 2, "componentType": 5123, "normalized": True, "count": 3, "type": "SCALAR"},
        {"bufferView": 3, "componentType": 5121, "count": 1, "type": "MAT2"},
        {"componentType": 5126, "count": 4, "type": "VEC3",
         "sparse": {"count": 2, "indices": {"bufferView": 4, "componentType": 5121},
                    "values": {"bufferView": 5}}},
    ]
    gltf: dict[str, Any] = {"asset": {"version": "2.0"}, "bufferViews": views,
                            "accessors": accessors, "buffers": [{"byteLength": len(blob)}]}
    if container == "glb":
        path = tmp_path / "s.glb"
        path.write_bytes(glb_bytes(gltf, bytes(blob)))
        return path
    if container == "data-uri":
        gltf["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                     + base64.b64encode(bytes(blob)).decode())
    else:
        (tmp_path / "s data.bin").write_bytes(bytes(blob))
        gltf["buffers"][0]["uri"] = "s%20data.bin"  # URIs are percent-encoded
    path = tmp_path / "s.gltf"
    path.write_text(json.dumps(gltf))
    return path


@pytest.mark.parametrize("container", ["gltf", "data-uri", "glb"])
def test_accessors_decode_stride_normalization_matrix_padding_and_sparse(tmp_path: Path,
                                                                         container: str) -> None:
    doc = ref.load(_synthetic(tmp_path, container))
    np.testing.assert_array_equal(ref.accessor(doc, 0),
                                  np.array([[0, 10, 0], [1, 11, -1], [2, 12, -2]], np.float32))
    snorm = ref.accessor(doc, 1)
    assert snorm.dtype == np.float32
    np.testing.assert_array_equal(snorm, np.float32([[-1, 1], [0, -1 / 127]]))
    np.testing.assert_array_equal(ref.accessor(doc, 2), np.float32([0, 1, 32768 / 65535]))
    np.testing.assert_array_equal(ref.accessor(doc, 3), [[1, 2, 3, 4]])
    np.testing.assert_array_equal(ref.accessor(doc, 4),
                                  np.float32([[0, 0, 0], [1, 2, 3], [0, 0, 0], [4, 5, 6]]))


def test_strip_and_fan_expansion_follow_the_spec_corner_rules() -> None:
    e = np.array([10, 11, 12, 13, 14])
    np.testing.assert_array_equal(ref.expand_triangles(ref.TRIANGLE_STRIP, e),
                                  [[10, 11, 12], [11, 13, 12], [12, 13, 14]])
    np.testing.assert_array_equal(ref.expand_triangles(ref.TRIANGLE_FAN, e),
                                  [[10, 11, 12], [10, 12, 13], [10, 13, 14]])
    np.testing.assert_array_equal(ref.expand_triangles(ref.TRIANGLES, np.arange(7)),
                                  [[0, 1, 2], [3, 4, 5]])
    assert ref.expand_triangles(ref.TRIANGLE_STRIP, np.arange(2)).shape == (0, 3)


def test_world_matrices_are_parent_times_matrix_or_trs_in_preorder(tmp_path: Path) -> None:
    q = Rotation.from_euler("xyz", [30, -45, 70], degrees=True)
    child_matrix = np.array([[0, -2, 0, 1], [2, 0, 0, 2], [0, 0, 2, 3], [0, 0, 0, 1]], float)
    nodes = [
        {"children": [1, 3], "translation": [1, 2, 3], "rotation": q.as_quat().tolist(),
         "scale": [2, -1, 0.5]},
        {"children": [2], "matrix": child_matrix.T.ravel().tolist()},  # column-major on disk
        {"translation": [0, 0, -4]},
        {"scale": [3, 3, 3]},
        {"translation": [9, 9, 9]},  # not in the scene
    ]
    path = tmp_path / "h.gltf"
    path.write_text(json.dumps({"asset": {"version": "2.0"}, "nodes": nodes, "scene": 1,
                                "scenes": [{"nodes": [4]}, {"nodes": [0]}]}))
    order = ref.traverse(ref.load(path))
    assert [n for n, _, _ in order] == [0, 1, 2, 3]
    assert [d for _, _, d in order] == [1, 2, 3, 2]
    root = np.eye(4)
    root[:3, :3] = q.as_matrix() @ np.diag([2, -1, 0.5])
    root[:3, 3] = [1, 2, 3]
    grandchild = np.eye(4)
    grandchild[2, 3] = -4
    expected = [root, root @ child_matrix, root @ child_matrix @ grandchild,
                root @ np.diag([3, 3, 3, 1])]
    for (_, world, _), want in zip(order, expected, strict=True):
        np.testing.assert_allclose(world, want, atol=1e-12)


def test_gpu_instancing_copies_compose_after_the_node_world_matrix(corpus_dir: Path) -> None:
    doc = ref.load(corpus_dir / "SimpleInstancing" / "SimpleInstancing.gltf")
    pairs = ref.instance_pairs(doc)
    assert len(pairs) == 125
    attrs = doc.gltf["nodes"][0]["extensions"]["EXT_mesh_gpu_instancing"]["attributes"]
    t, r, s = (ref.accessor(doc, attrs[k]).astype(float) for k in ("TRANSLATION", "ROTATION",
                                                                     "SCALE"))
    node_world = ref.traverse(doc)[0][1]
    for i in (0, 61, 124):
        local = np.eye(4)
        local[:3, :3] = Rotation.from_quat(r[i]).as_matrix() * s[i]
        local[:3, 3] = t[i]
        np.testing.assert_allclose(pairs[i].world, node_world @ local, atol=1e-9)
    assert len({p.world.tobytes() for p in pairs}) == 125


# ---------------------------------------------------------------------------------------------
# The corpus's own numbers


def _features(entry: dict[str, Any]) -> dict[str, Any]:
    folder = Path(entry["file"]).parent
    while not (folder / "SOURCE.json").is_file():
        folder = folder.parent
    source = json.loads((folder / "SOURCE.json").read_text(encoding="utf-8"))
    name = Path(entry["file"]).relative_to(folder).as_posix()
    return next(m for m in source["mains"] if m["file"] == name)["features"]


def test_counts_match_the_corpus_feature_analysis(corpus_entry: dict[str, Any]) -> None:
    """Counts read from accessor metadata only, so compressed files are checked too."""
    f = _features(corpus_entry)
    doc = ref.load(corpus_entry["file"])
    stats = ref.primitive_stats(doc)
    prims = [p for m in doc.gltf.get("meshes", []) for p in m["primitives"]]
    assert ref.source_triangle_count(doc) == f["triangles_unique"]
    assert ref.scene_triangle_count(doc) == f["triangles_in_default_scene"]
    assert ref.source_vertex_count(doc) == f["vertices_unique"]
    assert len(prims) == f["primitives"]
    assert stats.primitives_without_indices == f["prims_without_indices"]
    assert ref.max_depth(doc) == f["max_depth"]
    assert ref.gpu_instance_count(doc) == f["gpu_instances"]
    assert ref.negative_determinant_nodes(doc) == f["negative_determinant_nodes"]
    modes = {0: "POINTS", 1: "LINES", 2: "LINE_LOOP", 3: "LINE_STRIP", 4: "TRIANGLES",
             5: "TRIANGLE_STRIP", 6: "TRIANGLE_FAN"}
    assert sorted({modes[p.get("mode", 4)] for p in prims}) == sorted(f["modes"])
    mats = doc.gltf.get("materials", [])
    assert len(mats) == f["materials"]
    assert sum(bool(m.get("doubleSided")) for m in mats) == f["double_sided_materials"]


def _readme_highlights(corpus_dir: Path) -> list[tuple[str, int]]:
    """(main file path, triangles) from the README summary rows naming exactly one file."""
    row = re.compile(r"^\| \[(?P<folder>[^\]]+)\]\(#[^)]*\) \| `(?P<file>[^`]+)` \|.*?"
                     r"(?P<tris>\d+) tris \|$")
    text = (corpus_dir / "README.md").read_text(encoding="utf-8")
    return [(f"{m['folder']}/{m['file']}", int(m["tris"]))
            for m in map(row.match, text.splitlines()) if m]


def test_triangle_counts_match_the_readme_summary_table(corpus_dir: Path) -> None:
    rows = _readme_highlights(corpus_dir)
    assert len(rows) >= 40  # the table has 43 single-file sample-model rows
    wrong = {path: (ref.source_triangle_count(ref.load(corpus_dir / path)), tris)
             for path, tris in rows
             if ref.source_triangle_count(ref.load(corpus_dir / path)) != tris}
    assert not wrong, f"reader vs README (got, stated): {wrong}"


@pytest.mark.parametrize(("path", "unique", "in_scene"), [
    ("Box/Box.gltf", 12, 12),
    ("Duck/Duck.gltf", 4212, 4212),
    ("DamagedHelmet/DamagedHelmet.gltf", 15452, 15452),
    ("AssetGenerator_Positive_Instancing/Instancing_06.gltf", 2, 4),
    ("SimpleInstancing/SimpleInstancing.gltf", 12, 1500),
    ("CesiumMilkTruck/CesiumMilkTruck.gltf", 2856, 3624),
    ("NegativeScaleTest/NegativeScaleTest.gltf", 3884, 7724),
    ("MeshPrimitiveModes/MeshPrimitiveModes.gltf", 16, 16),
])
def test_stated_triangle_counts_of_named_models(corpus_dir: Path, path: str, unique: int,
                                                in_scene: int) -> None:
    doc = ref.load(corpus_dir / path)
    assert ref.source_triangle_count(doc) == unique
    assert ref.scene_triangle_count(doc) == in_scene
    assert len(ref.world_triangles(doc)) == in_scene


def test_decoded_world_triangles_are_finite_and_complete(positive_entry: dict[str, Any]) -> None:
    doc = ref.load(positive_entry["file"])
    tris = ref.world_triangles(doc)
    assert tris.shape == (ref.scene_triangle_count(doc), 3, 3)
    assert np.isfinite(tris).all()


@pytest.mark.parametrize(("plain", "quantized"), [
    ("Duck/Duck.gltf", "Duck_Quantized/Duck.gltf"),
    ("Avocado/Avocado.gltf", "Avocado_Quantized/Avocado.gltf"),
    ("Lantern/Lantern.gltf", "Lantern_Quantized/Lantern.gltf"),
])
def test_quantized_variants_place_the_same_geometry(corpus_dir: Path, plain: str,
                                                    quantized: str) -> None:
    """KHR_mesh_quantization moves dequantisation into node transforms and normalized ints:
    a wrong normalisation formula or TRS order would move the model by a large fraction."""
    a = ref.world_triangles(ref.load(corpus_dir / plain)).astype(np.float64)
    b = ref.world_triangles(ref.load(corpus_dir / quantized)).astype(np.float64)
    assert a.shape == b.shape
    extent = np.ptp(a.reshape(-1, 3), axis=0).max()
    centroids_a = np.sort(a.mean(axis=1), axis=0)
    centroids_b = np.sort(b.mean(axis=1), axis=0)
    assert np.abs(centroids_a - centroids_b).max() < 1e-4 * extent


@pytest.mark.parametrize("other", ["Box_Binary/Box.glb", "Box_Embedded/Box.gltf",
                                   "BoxInterleaved/BoxInterleaved.gltf"])
def test_glb_embedded_and_interleaved_boxes_decode_bit_identically(corpus_dir: Path,
                                                                   other: str) -> None:
    a = ref.world_triangles(ref.load(corpus_dir / "Box/Box.gltf"))
    b = ref.world_triangles(ref.load(corpus_dir / other))
    assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize("strip_or_fan", [4, 5, 11, 12])
def test_strips_and_fans_face_the_same_way_as_the_triangle_list(corpus_dir: Path,
                                                                strip_or_fan: int) -> None:
    """Asset Generator draws the same front-facing quad in every mode; a wrong odd-triangle
    rule for strips would flip every second triangle."""
    folder = corpus_dir / "AssetGenerator_Positive_Mesh_PrimitiveMode"

    def normals(n: int) -> np.ndarray:
        t = ref.world_triangles(ref.load(folder / f"Mesh_PrimitiveMode_{n:02d}.gltf"))
        t = t.astype(np.float64)
        nrm = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        return nrm / np.linalg.norm(nrm, axis=1, keepdims=True)

    reference = normals(6)
    got = normals(strip_or_fan)
    assert len(got) == 2
    np.testing.assert_allclose(got, np.broadcast_to(reference[0], got.shape), atol=1e-6)
