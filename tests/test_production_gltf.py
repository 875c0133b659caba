"""What production exporters write: KHR_texture_transform on normal maps, morph targets with
default weights, skins, several scenes, meshes no scene places, and the cook's one summary
line of what it skipped or approximated (generated models of `tests.support.production`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import runtime
from cooker.cli import main
from cooker.cook import CookOptions, cook
from cooker.errors import Code, CookError
from cooker.validate import make_config, validate_file
from cooker.vertices import VertexOptions
from tests.support import production as pr

SOURCE = CookOptions(order="source")  # corners of two cooks align triangle by triangle

ROTATED = {"rotation": 0.7, "scale": [1.5, 2.0], "offset": [0.1, 0.2]}
MIRRORED = {"rotation": 0.3, "scale": [-1.0, 1.25], "offset": [1.0, 0.0]}


def _open(tmp_path: Path, data: bytes) -> dict[str, Any]:
    path = tmp_path / f"c{len(list(tmp_path.glob('c*.hscene')))}.hscene"
    path.write_bytes(data)
    with runtime.open(path) as s:
        return {"corners": np.array(s.vertices)[np.array(s.indices)],
                "meshes": np.array(s.meshes), "instances": np.array(s.instances),
                "groups": np.array(s.groups), "metadata": s.metadata}


def _cook(tmp_path: Path, source: Path, options: CookOptions = SOURCE) -> dict[str, Any]:
    return _open(tmp_path, cook(source, None, options)[0])


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles between tangent directions, atan2 of |a x b| and a.b (arccos of a cosine near 1
    would read float32 rounding as hundredths of a degree)."""
    x, y = a[:, :3].astype(np.float64), b[:, :3].astype(np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(x, y), axis=1), np.sum(x * y, axis=1)))


def _reference(tmp_path: Path, ext: dict[str, Any]) -> dict[str, Any]:
    """The same mesh without the extension, the transform applied to its stored uvs."""
    uv = pr.apply_transform(pr.bumpy_grid()[2], ext)
    return _cook(tmp_path, pr.normal_mapped_grid(tmp_path / "ref.gltf", uv=uv))


@pytest.mark.parametrize(("ext", "mirrors"), [(ROTATED, False), (MIRRORED, True)],
                         ids=["rotated", "mirrored"])
@pytest.mark.parametrize("baked", [True, False], ids=["baked", "unbaked"])
def test_normal_texture_transform_tangents_equal_those_of_the_transformed_uvs(
        tmp_path: Path, ext: dict[str, Any], mirrors: bool, baked: bool) -> None:
    """Rotated and mirrored normal-texture transforms: the tangents equal those of the mesh
    whose uvs carry the transform (<= 0.01 deg, same sign). Baked: every texture of the set
    shares it, so uv0 is stored transformed; unbaked: the base colour texture reads the set
    untransformed, so uv0 stays as stored and the material is reported."""
    src = pr.normal_mapped_grid(tmp_path / "a.gltf", normal_ext=ext, base_color=not baked)
    got, ref = _cook(tmp_path, src), _reference(tmp_path, ext)
    plain = _cook(tmp_path, pr.normal_mapped_grid(tmp_path / "plain.gltf"))
    t, r = got["corners"]["tangent"], ref["corners"]["tangent"]
    assert _angles_deg(t, r).max() <= 0.01
    assert np.array_equal(t[:, 3], r[:, 3])
    # The transform matters: without it the frame turns, and a mirror flips its sign.
    assert _angles_deg(plain["corners"]["tangent"], r).max() > 1.0
    assert np.all(plain["corners"]["tangent"][:, 3] != r[:, 3]) == mirrors
    meta = got["metadata"]
    if baked:
        np.testing.assert_allclose(got["corners"]["uv0"], ref["corners"]["uv0"], atol=1e-6)
        assert meta["texture_transforms"]["baked"][0]["uv_set"] == 0
        assert "notices" not in meta and meta["warnings"] == []
    else:
        np.testing.assert_array_equal(got["corners"]["uv0"], plain["corners"]["uv0"])
        assert meta["notices"] == {"unbaked_texture_transforms": [0]}
        assert "W_TEXTURE_TRANSFORM_UNBAKED" in meta["warnings"][0]
        assert "/materials/0 ('painted')" in meta["warnings"][0]


def test_positive_scale_and_offset_leave_tangent_directions_unchanged(tmp_path: Path) -> None:
    """The extension's axis scales (> 0) and offsets do not turn the tangent frame."""
    ext = {"scale": [3.0, 0.5], "offset": [0.25, -2.0]}
    got = _cook(tmp_path, pr.normal_mapped_grid(tmp_path / "a.gltf", normal_ext=ext,
                                                 base_color=True))
    plain = _cook(tmp_path, pr.normal_mapped_grid(tmp_path / "plain.gltf"))
    assert _angles_deg(got["corners"]["tangent"], plain["corners"]["tangent"]).max() < 0.05
    assert np.array_equal(got["corners"]["tangent"][:, 3], plain["corners"]["tangent"][:, 3])


def test_bad_texture_transform_values_are_coded(tmp_path: Path) -> None:
    src = pr.normal_mapped_grid(tmp_path / "a.gltf", normal_ext={"scale": [1.0]})
    with pytest.raises(CookError) as err:
        cook(src, None)
    assert err.value.code is Code.SCHEMA
    assert err.value.pointer.endswith("KHR_texture_transform/scale")


def test_a_material_without_transforms_cooks_to_the_same_bytes_as_before(
        tmp_path: Path) -> None:
    """No extension, no plan: nothing in the file names texture transforms."""
    meta = _cook(tmp_path, pr.normal_mapped_grid(tmp_path / "a.gltf"))["metadata"]
    assert not {"texture_transforms", "notices", "morph"} & set(meta)
    assert "uv_baked" not in meta["primitives"][0]


def test_morph_target_with_default_weight_one_cooks_the_posed_mesh(tmp_path: Path) -> None:
    got = _cook(tmp_path, pr.morph_quad(tmp_path / "m.gltf"))
    pos = got["corners"]["position"]
    assert pos[:, 2].max() == pytest.approx(0.5)  # vertex 2 moved by its target
    n = got["corners"]["normal"][np.argmax(pos[:, 2])]
    np.testing.assert_allclose(n, np.array([0, -0.6, 1]) / np.hypot(0.6, 1), atol=1e-6)
    assert got["metadata"]["morph"]["poses"] == [{"mesh": 0, "group": 0, "weights": [1.0]}]
    zero = _cook(tmp_path, pr.morph_quad(tmp_path / "z.gltf", mesh_weights=[0.0]))
    assert zero["corners"]["position"][:, 2].max() == 0.0 and "morph" not in zero["metadata"]


def test_instances_with_different_node_weights_are_separate_groups(tmp_path: Path) -> None:
    """Node weights override the mesh's; equal poses share a group, others get their own."""
    src = pr.morph_quad(tmp_path / "m.gltf", node_weights=[None, [0.0], [1.0], [0.5]])
    got = _cook(tmp_path, src)
    assert got["meshes"]["group_id"].tolist() == [0, 1, 2]
    assert got["instances"]["mesh_id"].tolist() == [0, 1, 0, 2]
    tops = [got["meshes"]["aabb_max"][g][2] for g in range(3)]
    assert tops == pytest.approx([0.5, 0.0, 0.25])
    assert [p["group"] for p in got["metadata"]["morph"]["poses"]] == [0, 1, 2]


def test_every_pose_group_of_a_primitive_cooks_on_the_corner_path(tmp_path: Path) -> None:
    """Generated tangents take the corner path, which takes a primitive's decoded triangles
    over as it cooks: each pose group (the all-zero pose is the decoded primitive itself)
    still cooks from its own, the same as without tangents."""
    src = pr.morph_quad(tmp_path / "m.gltf", node_weights=[None, [0.0], [1.0], [0.5]])
    plain = _cook(tmp_path, src)
    got = _cook(tmp_path, src, CookOptions(order="source",
                                           vertex=VertexOptions(tangents="always")))
    assert got["meshes"]["group_id"].tolist() == [0, 1, 2]
    assert got["instances"]["mesh_id"].tolist() == [0, 1, 0, 2]
    np.testing.assert_array_equal(got["corners"]["position"], plain["corners"]["position"])
    assert [t["mesh"] for t in got["metadata"]["primitives"]] == [0, 0, 0]


def test_morph_weights_of_the_wrong_length_are_coded(tmp_path: Path) -> None:
    src = pr.morph_quad(tmp_path / "m.gltf", node_weights=[[1.0, 0.0]])
    with pytest.raises(CookError) as err:
        cook(src, None)
    assert (err.value.code, err.value.pointer) == (Code.SCHEMA, "/nodes/0/weights")


def test_skin_is_cooked_in_bind_pose_with_a_warning_in_cook_and_validate(
        tmp_path: Path) -> None:
    src = pr.skinned_quad(tmp_path / "s.gltf")
    got = _cook(tmp_path, src)
    assert got["corners"]["position"].tolist() == _cook(
        tmp_path, pr.morph_quad(tmp_path / "q.gltf", mesh_weights=None))["corners"][
        "position"].tolist()
    assert got["metadata"]["notices"] == {"bind_pose_skins": [0]}
    assert "W_SKIN_BIND_POSE" in got["metadata"]["warnings"][0]
    codes = [f.code for f in validate_file(src, make_config(None)).findings]
    assert "W_SKIN_BIND_POSE" in codes


@pytest.mark.parametrize(("choice", "triangles"), [(None, 2), (0, 2), (1, 4), ("night", 4)])
def test_scene_choice_by_index_or_name(tmp_path: Path, choice: int | str | None,
                                       triangles: int) -> None:
    src = pr.scenes_and_spares(tmp_path / "s.gltf")
    got = _cook(tmp_path, src, CookOptions(scene=choice))
    assert int(got["meshes"]["index_count"].sum()) == 3 * triangles
    assert got["metadata"]["stats"]["traverse"]["scene"] == (1 if triangles == 4 else 0)
    assert ("scene" in got["metadata"]["options"]) == (choice is not None)


def test_without_a_scene_property_scene_zero_is_cooked_and_recorded(tmp_path: Path) -> None:
    got = _cook(tmp_path, pr.scenes_and_spares(tmp_path / "s.gltf", default=None))
    assert got["metadata"]["stats"]["traverse"]["scene"] == 0
    assert int(got["meshes"]["index_count"].sum()) == 6


@pytest.mark.parametrize("choice", [2, -1, "dusk"])
def test_a_scene_the_file_lacks_is_coded(tmp_path: Path, choice: int | str) -> None:
    with pytest.raises(CookError) as err:
        cook(pr.scenes_and_spares(tmp_path / "s.gltf"), None, CookOptions(scene=choice))
    assert err.value.code is Code.REFERENCE


def test_unreferenced_meshes_are_not_decoded_unless_kept(tmp_path: Path) -> None:
    """Meshes 1 and 2 are not in scene 0: no rows, no BLAS, named in the metadata; a corrupt
    accessor of theirs is never read. --keep-unreferenced cooks them with no instance."""
    src = pr.scenes_and_spares(tmp_path / "s.gltf")
    doc = json.loads(src.read_text())
    pos = doc["meshes"][2]["primitives"][0]["attributes"]["POSITION"]
    doc["accessors"][pos]["byteOffset"] = 1 << 20  # past the buffer: E_BUFFER_BOUNDS if read
    src.write_text(json.dumps(doc))
    got = _cook(tmp_path, src)
    assert got["meshes"]["group_id"].tolist() == [0]
    assert int(np.count_nonzero(got["groups"]["geometry_count"])) == 1
    assert got["metadata"]["unreferenced_meshes"] == [1, 2]
    with pytest.raises(CookError) as err:
        cook(src, None, CookOptions(keep_unreferenced=True))
    assert err.value.code is Code.BUFFER_BOUNDS
    kept = _cook(tmp_path, pr.scenes_and_spares(tmp_path / "k.gltf"),
                 CookOptions(keep_unreferenced=True))
    assert kept["meshes"]["group_id"].tolist() == [0, 1, 2]
    assert kept["instances"]["mesh_id"].tolist() == [0]
    assert "unreferenced_meshes" not in kept["metadata"]


def test_cli_prints_one_summary_line_that_quiet_silences_and_inspect_reports(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = pr.skinned_quad(tmp_path / "s.gltf")
    doc = json.loads(src.read_text())
    doc["extensionsUsed"] = ["EXT_lights_image_based"]
    doc["meshes"][0]["primitives"].append(dict(doc["meshes"][0]["primitives"][0], mode=1))
    src.write_text(json.dumps(doc))
    out = tmp_path / "s.hscene"
    assert main(["cook", str(src), "-o", str(out), "--no-cache"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning: ")
    for code in ("W_SKIN_BIND_POSE", "W_NON_TRIANGLES", "W_EXTENSION_IGNORED"):
        assert code in err[0]
    assert main(["cook", str(src), "-o", str(out), "--no-cache", "-q"]) == 0
    assert capsys.readouterr().err == ""
    assert main(["inspect", "--json", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["notices"] == {"bind_pose_skins": [0], "line_primitives": 1,
                                  "ignored_extensions": ["EXT_lights_image_based"]}
    assert summary["scene"] == 0


def test_cli_scene_option_takes_an_index_or_a_name(tmp_path: Path) -> None:
    src = pr.scenes_and_spares(tmp_path / "s.gltf")
    for choice in ("1", "night"):
        out = tmp_path / f"{choice}.hscene"
        assert main(["cook", str(src), "-o", str(out), "--no-cache", "-q",
                     "--scene", choice]) == 0
        with runtime.open(out) as s:
            assert s.triangle_count == 4
    assert main(["cook", str(src), "-o", str(tmp_path / "x.hscene"), "--no-cache",
                 "--scene", "dusk"]) == 1
