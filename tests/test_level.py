"""The scene compiler: level files, content dedup, baked-instance recovery, their records.

What is proved: a level's placements compose with each asset's own scene (TRS and matrices,
TOML and JSON alike) and each asset is cooked once; bad level files are coded errors that name
the entry and write nothing; bit-identical meshes share one BLAS group with `cook` (and
`--no-dedup` keeps them apart, while a file without duplicates is the same bytes either way);
the generated level's baked copies (rigid, scaled, mirrored) are all recovered at the default
tolerance while near misses never merge; the exact mode accepts only bit-exact copies; the
metadata and `inspect --json` record what was shared.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

import runtime
from cooker import cli
from cooker.cook import CookOptions, cook
from cooker.dedup import DEFAULT_TOLERANCE, ShareOptions, parse_recover
from cooker.level import LevelOptions, compile_level
from runtime import format as fmt
from tests.support.levels import bake, blob, generated_level, similarity, write_asset, write_level


def _world_vertices(scene: runtime.Scene, instance: np.void) -> np.ndarray:
    pos = scene.mesh_vertices(int(instance["mesh_id"]))["position"].astype(np.float64)
    m = instance["transform"].astype(np.float64)
    return pos @ m[:3, :3].T + m[:3, 3]


# --- level files ----------------------------------------------------------------------------


def test_placements_compose_with_each_assets_own_scene(tmp_path: Path) -> None:
    inner = np.eye(4)
    inner[:3, 3] = (1.0, 2.0, 3.0)
    write_asset(tmp_path / "a.gltf", [blob(1)], [(0, inner)])
    write_asset(tmp_path / "b.gltf", [blob(2), blob(3)])
    (tmp_path / "level.toml").write_text(
        '[assets]\na = { source = "a.gltf" }\nb = { source = "b.gltf" }\n\n'
        '[[place]]\nasset = "a"\ntranslation = [10, 0, 0]\nrotation = [0, 0, 0.7071067811865476,'
        ' 0.7071067811865476]\nscale = [2, 2, 2]\n\n'
        '[[place]]\nasset = "b"\nmatrices = [[1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,5,1], '
        '[-1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]]\n', encoding="utf-8")
    data, report = compile_level(tmp_path / "level.toml", tmp_path / "level.hscene")
    s = runtime.open(tmp_path / "level.hscene")
    assert report.stats["level"]["assets"] == 2 and report.stats["level"]["mesh_placements"] == 5
    assert s.instances.shape[0] == 5 and s.tlas_instances.shape[0] == 5
    rot = np.array([[0.0, -2.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    expect_a = np.eye(4)
    expect_a[:3, :3], expect_a[:3, 3] = rot, rot @ (1.0, 2.0, 3.0) + (10.0, 0.0, 0.0)
    np.testing.assert_allclose(s.instances["transform"][0], expect_a, atol=1e-5)
    np.testing.assert_array_equal(s.instances["mesh_id"], [0, 1, 2, 1, 2])
    assert s.instances["transform"][3][0, 0] == -1.0  # the mirrored placement of b
    det = np.linalg.det(s.tlas_instances["transform"][:, :, :3].astype(np.float64))
    flip = fmt.unpack_tlas_words(s.tlas_instances)[3] & fmt.InstanceFlags.TRIANGLE_FLIP_FACING
    np.testing.assert_array_equal(flip != 0, det < 0)
    assert s.metadata["assets"][1]["first_group"] == 1 and s.metadata["source"] == "level.toml"


def test_json_and_toml_levels_give_the_same_tables(tmp_path: Path) -> None:
    write_asset(tmp_path / "a.gltf", [blob(1)])
    mats = [similarity(np.random.default_rng(0)) for _ in range(3)]
    toml = write_level(tmp_path / "l.toml", {"a": "a.gltf"}, [("a", mats)])
    (tmp_path / "l.json").write_text(json.dumps({
        "assets": {"a": {"source": "a.gltf"}},
        "place": [{"asset": "a", "matrices": [m.T.reshape(-1).tolist() for m in mats]}]}))
    st, sj = runtime.open(_compiled(toml)), runtime.open(_compiled(tmp_path / "l.json"))
    for kind in fmt.SECTION_ATTRIBUTES.values():
        if kind != "metadata":
            assert getattr(st, kind).tobytes() == getattr(sj, kind).tobytes(), kind


def _compiled(level: Path) -> Path:
    out = level.with_suffix(".hscene")
    compile_level(level, out)
    return out


def test_an_asset_is_cooked_once_and_the_cache_serves_it_next_time(tmp_path: Path) -> None:
    write_asset(tmp_path / "a.gltf", [blob(1)])
    level = write_level(tmp_path / "l.toml", {"a": "a.gltf", "same": "a.gltf"},
                        [("a", [np.eye(4)] * 1), ("same", [similarity(np.random.default_rng(1))]),
                         ("a", [similarity(np.random.default_rng(2))] * 2)])
    options = LevelOptions(cache_dir=tmp_path / "cache")
    first, r1 = compile_level(level, tmp_path / "1.hscene", options)
    second, r2 = compile_level(level, tmp_path / "2.hscene", options)
    plain, _ = compile_level(level, None)
    assert r1.stats["level"]["assets"] == 1 and r1.stats["level"]["cache_misses"] == 1
    assert r2.stats["level"]["cache_hits"] == 1 and r2.stats["level"]["cache_misses"] == 0
    assert first == second == plain  # where the assets came from changes no byte
    assert r1.stats["level"]["mesh_placements"] == 4


def test_a_level_placed_as_an_asset_composes_its_placements(tmp_path: Path) -> None:
    write_asset(tmp_path / "a.gltf", [blob(1)])
    shift = np.eye(4)
    shift[:3, 3] = (0.0, 7.0, 0.0)
    write_level(tmp_path / "inner.toml", {"a": "a.gltf"}, [("a", [np.eye(4), shift])])
    outer = write_level(tmp_path / "outer.toml", {"block": "inner.toml"},
                        [("block", [np.diag([2.0, 2.0, 2.0, 1.0])])])
    _, report = compile_level(outer, tmp_path / "o.hscene")
    s = runtime.open(tmp_path / "o.hscene")
    assert report.stats["level"]["levels"] == 2
    np.testing.assert_allclose(s.instances["transform"][1][:3, 3], (0.0, 14.0, 0.0))


BAD_LEVELS = {
    "syntax": ("[assets\n", "E_LEVEL_SYNTAX", "/"),
    "unknown_top_key": ('[assets]\na = { source = "a.gltf" }\n[extra]\n', "E_LEVEL_SCHEMA",
                        "/extra"),
    "no_assets": ("place = []\n", "E_LEVEL_SCHEMA", "/assets"),
    "asset_not_a_table": ('[assets]\na = "a.gltf"\n', "E_LEVEL_SCHEMA", "/assets/a"),
    "missing_file": ('[assets]\na = { source = "nope.gltf" }\n', "E_IO", "/assets/a/source"),
    "bad_asset_option": ('[assets]\na = { source = "a.gltf", options = { tangents = "x" } }\n',
                         "E_LEVEL_SCHEMA", "/assets/a/options"),
    "unknown_asset": ('[assets]\na = { source = "a.gltf" }\n[[place]]\nasset = "b"\n',
                      "E_LEVEL_ASSET", "/place/0/asset"),
    "nan": ('[assets]\na = { source = "a.gltf" }\n[[place]]\nasset = "a"\n'
            'translation = [0, nan, 0]\n', "E_LEVEL_TRANSFORM", "/place/0/translation"),
    "zero_scale": ('[assets]\na = { source = "a.gltf" }\n[[place]]\nasset = "a"\n'
                   'scale = [1, 0, 1]\n', "E_LEVEL_TRANSFORM", "/place/0"),
    "non_unit_rotation": ('[assets]\na = { source = "a.gltf" }\n[[place]]\nasset = "a"\n'
                          'rotation = [0, 0, 0, 2]\n', "E_LEVEL_TRANSFORM", "/place/0/rotation"),
    "singular_matrix": ('[assets]\na = { source = "a.gltf" }\n[[place]]\nasset = "a"\n'
                        'matrices = [[1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1], '
                        '[1,0,0,0, 1,0,0,0, 0,0,1,0, 0,0,0,1]]\n', "E_LEVEL_TRANSFORM",
                        "/place/0/matrices/1"),
    "projective_matrix": ('[assets]\na = { source = "a.gltf" }\n[[place]]\nasset = "a"\n'
                          'matrices = [[1,0,0,0.5, 0,1,0,0, 0,0,1,0, 0,0,0,1]]\n',
                          "E_LEVEL_TRANSFORM", "/place/0/matrices/0"),
    "short_matrix": ('[assets]\na = { source = "a.gltf" }\n[[place]]\nasset = "a"\n'
                     'matrices = [[1,0,0]]\n', "E_LEVEL_SCHEMA", "/place/0/matrices"),
    "matrices_and_trs": ('[assets]\na = { source = "a.gltf" }\n[[place]]\nasset = "a"\n'
                         'translation = [1, 2, 3]\nmatrices = [[1,0,0,0, 0,1,0,0, 0,0,1,0, '
                         '0,0,0,1]]\n', "E_LEVEL_SCHEMA", "/place/0"),
    "string_number": ('[assets]\na = { source = "a.gltf" }\n[[place]]\nasset = "a"\n'
                      'translation = [1, "2", 3]\n', "E_LEVEL_SCHEMA", "/place/0/translation"),
    "unknown_place_key": ('[assets]\na = { source = "a.gltf" }\n[[place]]\nasset = "a"\n'
                          'colour = 1\n', "E_LEVEL_SCHEMA", "/place/0/colour"),
    "self_cycle": ('[assets]\nme = { source = "level.toml" }\n[[place]]\nasset = "me"\n',
                   "E_LEVEL_CYCLE", "/assets/me/source"),
}


@pytest.mark.parametrize("case", sorted(BAD_LEVELS))
def test_bad_level_files_are_coded_errors_and_write_nothing(
        tmp_path: Path, case: str, capsys: pytest.CaptureFixture[str]) -> None:
    text, code, pointer = BAD_LEVELS[case]
    write_asset(tmp_path / "a.gltf", [blob(1)])
    level = tmp_path / "level.toml"
    level.write_text(text, encoding="utf-8")
    out = tmp_path / "out.hscene"
    assert cli.main(["compile", str(level), "-o", str(out), "--no-cache"]) == cli.EXIT_INVALID
    err = capsys.readouterr().err
    assert f"{code} at {pointer}:" in err, err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == [
        "a.bin", "a.gltf", "level.toml"]


def test_a_cycle_through_another_level_is_refused_before_any_cook(tmp_path: Path) -> None:
    write_asset(tmp_path / "a.gltf", [blob(1)])
    write_level(tmp_path / "x.toml", {"y": "y.toml", "a": "a.gltf"}, [("a", [np.eye(4)]),
                                                                      ("y", [np.eye(4)])])
    write_level(tmp_path / "y.toml", {"x": "x.toml"}, [("x", [np.eye(4)])])
    with pytest.raises(Exception) as info:
        compile_level(tmp_path / "x.toml", tmp_path / "out.hscene")
    assert getattr(info.value, "code", None) is not None
    assert info.value.code.value == "E_LEVEL_CYCLE" and info.value.pointer == "/assets/x/source"
    assert not (tmp_path / "out.hscene").exists()


# --- content dedup --------------------------------------------------------------------------


def _dup_asset(tmp_path: Path) -> Path:
    m = blob(5)
    rng = np.random.default_rng(0)
    return write_asset(tmp_path / "dup.gltf", [m, blob(6), m, m],
                       [(k, similarity(rng)) for k in (0, 1, 2, 3, 2)])


def test_bit_identical_meshes_share_one_group(tmp_path: Path) -> None:
    src = _dup_asset(tmp_path)
    cook(src, tmp_path / "d.hscene", CookOptions())
    s = runtime.open(tmp_path / "d.hscene")
    share = s.metadata["stats"]["share"]
    assert share["dedup_groups_merged"] == 2
    mesh = s.meshes[2]
    assert share["dedup_bytes_saved"] == 2 * (int(mesh["vertex_count"]) * 56
                                              + int(mesh["index_count"]) * 4)
    np.testing.assert_array_equal(s.groups["geometry_count"], [1, 1, 0, 0])
    np.testing.assert_array_equal(np.sort(s.tlas_instances["group_id"]), [0, 0, 0, 0, 1])
    assert s.metadata["options"]["dedup"] is True
    summary = cli.inspect_summary(tmp_path / "d.hscene")
    assert summary["dedup_groups_merged"] == 2 and summary["blas_groups"] == 2
    assert summary["dedup_bytes_saved"] == share["dedup_bytes_saved"]


def test_no_dedup_keeps_a_group_per_mesh_and_records_nothing(tmp_path: Path) -> None:
    src = _dup_asset(tmp_path)
    cook(src, tmp_path / "p.hscene", CookOptions(share=ShareOptions(dedup=False)))
    s = runtime.open(tmp_path / "p.hscene")
    assert "share" not in s.metadata["stats"] and "dedup" not in s.metadata["options"]
    np.testing.assert_array_equal(s.groups["geometry_count"], [1, 1, 1, 1])


def test_a_file_without_duplicates_is_the_same_bytes_with_dedup_on_or_off(tmp_path: Path
                                                                         ) -> None:
    src = write_asset(tmp_path / "u.gltf", [blob(1), blob(2)])
    on, _ = cook(src, None, CookOptions())
    off, _ = cook(src, None, CookOptions(share=ShareOptions(dedup=False)))
    assert on == off


def test_cache_keys_tell_dedup_and_recovery_settings_apart() -> None:
    keys = {json.dumps(CookOptions(share=s).canonical(), sort_keys=True) for s in (
        ShareOptions(), ShareOptions(dedup=False), ShareOptions(recover=0.0),
        ShareOptions(recover=1e-5))}
    assert len(keys) == 4


def test_recover_option_values() -> None:
    assert parse_recover("off") is None and parse_recover("exact") == 0.0
    assert parse_recover("on") == DEFAULT_TOLERANCE and parse_recover("1e-6") == 1e-6
    for bad in ("-1", "nan", "inf", "fast"):
        with pytest.raises(ValueError):
            parse_recover(bad)


# --- baked-instance recovery ----------------------------------------------------------------


def test_generated_level_recovers_every_baked_copy_and_no_near_miss(tmp_path: Path) -> None:
    g = generated_level(tmp_path / "gen")
    _, report = compile_level(g.path, tmp_path / "gen.hscene",
                              LevelOptions(share=ShareOptions(recover=DEFAULT_TOLERANCE)))
    s = runtime.open(tmp_path / "gen.hscene")
    share = s.metadata["stats"]["share"]
    assert share["recovered_instances"] == g.baked
    assert share["max_recovered_deviation"] <= g.tolerance
    # The 20 assets plus every near miss keep a BLAS; each baked copy is an instance.
    assert int(np.count_nonzero(s.groups["geometry_count"])) == g.assets + g.near_misses
    assert s.tlas_instances.shape[0] == g.placements + g.baked + g.near_misses
    assert cli.inspect_summary(tmp_path / "gen.hscene")["recovered_instances"] == g.baked
    # Every recovered copy has a TLAS instance that puts its serving group's vertices on the
    # copy's: found by the world centroid (transforms are affine, so centroids map exactly).
    tlas = s.tlas_instances
    m = tlas["transform"].astype(np.float64)
    first = {int(g): _first_mesh(s, int(g)) for g in np.unique(tlas["group_id"])}
    local = {g: s.mesh_vertices(k)["position"].astype(np.float64) for g, k in first.items()}
    centre = np.array([local[int(g)].mean(0) for g in tlas["group_id"]])
    world_centre = np.einsum("nij,nj->ni", m[:, :, :3], centre) + m[:, :, 3]
    tree = cKDTree(world_centre)
    baked = [i for i in s.instances
             if g.assets <= int(s.meshes[int(i["mesh_id"])]["group_id"]) < g.assets + g.baked]
    assert len(baked) == g.baked
    for inst in baked:
        want = _world_vertices(s, inst)
        _, k = tree.query(want.mean(0))
        got = local[int(tlas["group_id"][k])] @ m[k, :, :3].T + m[k, :, 3]
        diag = float(np.linalg.norm(want.max(0) - want.min(0)))
        assert float(cKDTree(got).query(want)[0].max()) <= 2 * g.tolerance * diag


def _first_mesh(s: runtime.Scene, group: int) -> int:
    return int(np.flatnonzero(s.meshes["group_id"] == group)[0])


def test_baked_copies_without_recovery_keep_their_own_groups(tmp_path: Path) -> None:
    base = blob(3)
    rng = np.random.default_rng(9)
    src = write_asset(tmp_path / "b.gltf", [base, bake(base, similarity(rng, mirror=True))])
    cook(src, tmp_path / "b.hscene")
    s = runtime.open(tmp_path / "b.hscene")
    assert int(np.count_nonzero(s.groups["geometry_count"])) == 2
    assert "share" not in s.metadata["stats"]


def test_a_mirrored_recovered_copy_flips_facing(tmp_path: Path) -> None:
    base = blob(3)
    rng = np.random.default_rng(9)
    src = write_asset(tmp_path / "b.gltf", [base, bake(base, similarity(rng, mirror=True))])
    cook(src, tmp_path / "b.hscene", CookOptions(share=ShareOptions(recover=DEFAULT_TOLERANCE)))
    s = runtime.open(tmp_path / "b.hscene")
    assert s.metadata["stats"]["share"]["recovered_instances"] == 1
    det = np.linalg.det(s.tlas_instances["transform"][:, :, :3].astype(np.float64))
    flip = fmt.unpack_tlas_words(s.tlas_instances)[3] & fmt.InstanceFlags.TRIANGLE_FLIP_FACING
    assert sorted(det < 0) == [False, True] and np.array_equal(flip != 0, det < 0)
    assert s.metadata["options"]["recover_instances"] == DEFAULT_TOLERANCE


def test_exact_mode_takes_only_bit_exact_copies(tmp_path: Path) -> None:
    base = blob(4)
    # A quarter turn about z and a translation by 8: exact in float32.
    exact = np.array([[0.0, -1.0, 0.0, 8.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                      [0.0, 0.0, 0.0, 1.0]])
    rounded = similarity(np.random.default_rng(2))
    src = write_asset(tmp_path / "e.gltf", [base, bake(base, exact), bake(base, rounded)])
    for mode, recovered in ((0.0, 1), (DEFAULT_TOLERANCE, 2)):
        cook(src, tmp_path / "e.hscene", CookOptions(share=ShareOptions(recover=mode)))
        s = runtime.open(tmp_path / "e.hscene")
        assert s.metadata["stats"]["share"]["recovered_instances"] == recovered, mode
    assert s.metadata["options"]["recover_instances"] == DEFAULT_TOLERANCE


def test_copies_that_differ_in_normals_uvs_or_material_stay_apart(tmp_path: Path) -> None:
    from tests.support.gltf import GltfBuilder

    base = blob(6)
    copy = bake(base, similarity(np.random.default_rng(3)))
    b = GltfBuilder()
    mat = b.material(name="other", doubleSided=True)
    bent = copy.normals.copy()
    bent[0] = bent[1]
    uv = np.zeros((base.positions.shape[0], 2), np.float32)
    b.mesh([b.primitive(base.positions, base.triangles, normals=base.normals)])
    b.mesh([b.primitive(copy.positions, copy.triangles, normals=bent)])
    b.mesh([b.primitive(copy.positions, copy.triangles, normals=copy.normals, uv0=uv + 0.5)])
    b.mesh([b.primitive(copy.positions, copy.triangles, normals=copy.normals, material=mat)])
    b.mesh([b.primitive(copy.positions, copy.triangles, normals=copy.normals)])
    for k in range(5):
        b.node(mesh=k)
    src = b.write(tmp_path / "m.gltf")
    cook(src, tmp_path / "m.hscene", CookOptions(share=ShareOptions(recover=1e-4)))
    s = runtime.open(tmp_path / "m.hscene")
    # Only the last (an exact copy in every attribute but position) is recovered.
    assert s.metadata["stats"]["share"]["recovered_instances"] == 1
    np.testing.assert_array_equal(s.groups["geometry_count"], [1, 1, 1, 1, 0])
