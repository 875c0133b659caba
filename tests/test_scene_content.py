"""Cooked files whose structure is right but whose content is wrong (issue class 6).

Each case is written behind valid CRCs (`runtime.container.pack`), so it reaches the checker of
what the tables mean, `runtime.checks`; the writer must refuse the same tables with the same
code, and `runtime.open`, `validate` and `inspect` must agree on it (`tests.support.scenes`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import runtime.checks as checks
from runtime import format as fmt
from runtime.checks import METADATA_KEYS, SceneCode, SceneFormatError
from runtime.container import build_scene_bytes, encode_metadata
from tests.support.scenes import (
    COOKER_LIKE_METADATA,
    Tables,
    scene_bytes,
    synthetic_tables,
    verdicts,
)

K = fmt.SectionKind


def refused_everywhere(tmp_path: Path, name: str, tables: Tables, code: SceneCode) -> str:
    """Assert the writer refuses `tables` with `code` and every reader agrees; return the
    reason."""
    with pytest.raises(SceneFormatError) as by_writer:
        build_scene_bytes(tables, flags=0, input_hash=bytes(32))
    assert by_writer.value.code == code, (name, by_writer.value)
    path = tmp_path / f"{name}.hscene"
    path.write_bytes(scene_bytes(tables))
    v = verdicts(path)
    assert v.open == code.value, (name, v)
    assert v.disagreement() is None, (name, v.disagreement())
    return by_writer.value.reason


def with_metadata(raw: bytes) -> Tables:
    t = synthetic_tables()
    t[K.METADATA] = np.frombuffer(raw, np.uint8)
    return t


def test_the_seed_scene_is_accepted_by_every_reader(tmp_path: Path) -> None:
    path = tmp_path / "ok.hscene"
    path.write_bytes(build_scene_bytes(synthetic_tables(), flags=0, input_hash=bytes(32)))
    v = verdicts(path)
    assert (v.open, v.validate, v.inspect_exit) == (None, frozenset(), 0)


# --------------------------------------------------------------------------- metadata


@pytest.mark.parametrize("depth", [checks.MAX_METADATA_DEPTH + 1, 1000, 200_000])
@pytest.mark.parametrize("brackets", ["[]", "{}"])
def test_metadata_nested_past_the_bound_is_refused_without_recursing(
        tmp_path: Path, depth: int, brackets: str) -> None:
    o, c = brackets
    inner = (f'{o}"k":' * (depth - 1) + "1" + c * (depth - 1)) if o == "{" else \
        o * (depth - 1) + c * (depth - 1)
    raw = f'{{"deep":{inner}}}'.encode()
    reason = refused_everywhere(tmp_path, f"deep{depth}{o}", with_metadata(raw),
                                SceneCode.METADATA)
    assert f"nests {depth} levels" in reason


def test_metadata_at_the_depth_bound_and_brackets_inside_strings_are_accepted(
        tmp_path: Path) -> None:
    depth = checks.MAX_METADATA_DEPTH
    meta = {**COOKER_LIKE_METADATA, "deep": json.loads("[" * (depth - 1) + "]" * (depth - 1)),
            "text": "[[[[{{{{" * 1000 + '\\"[[[' + "\\\\"}
    path = tmp_path / "ok.hscene"
    t = synthetic_tables()
    t[K.METADATA] = encode_metadata(meta)
    path.write_bytes(build_scene_bytes(t, flags=0, input_hash=bytes(32)))
    v = verdicts(path)
    assert v.open is None and v.disagreement() is None


@pytest.mark.parametrize("token", [
    "9007199254740993", "-9007199254740993", "1" + "0" * 20, "9" * 5000, "-" + "9" * 100_000,
    "1e400", "-1e400", "1" + "0" * 400 + ".0", "NaN", "Infinity", "-Infinity",
])
@pytest.mark.parametrize("where", ["top", "count", "list"])
def test_metadata_numbers_past_their_bounds_are_refused(tmp_path: Path, token: str,
                                                        where: str) -> None:
    raw = {"top": f'{{"n":{token}}}',
           "count": f'{{"stats":{{"compile":{{"tlas_duplicates_dropped":{token}}}}}}}',
           "list": f'{{"warnings":[],"x":[1,2,{token},3]}}'}[where].encode()
    reason = refused_everywhere(tmp_path, f"num{len(token)}{where}", with_metadata(raw),
                                SceneCode.METADATA)
    assert len(reason) < 200  # the token is quoted, not printed whole


def test_metadata_numbers_at_their_bounds_are_accepted(tmp_path: Path) -> None:
    t = with_metadata(b'{"a":9007199254740992,"b":-9007199254740992,"c":1.7976931348623157e308}')
    path = tmp_path / "ok.hscene"
    path.write_bytes(build_scene_bytes(t, flags=0, input_hash=bytes(32)))
    assert verdicts(path).open is None


def test_metadata_larger_than_the_bound_is_refused_before_decoding(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(checks, "MAX_METADATA_BYTES", 1000)
    raw = json.dumps({"pad": "x" * 1000}).encode()
    reason = refused_everywhere(tmp_path, "big", with_metadata(raw), SceneCode.METADATA)
    assert "more than the 1000" in reason


WRONG_VALUES: list[object] = ["text", 3, -1, 1.5, True, None, [], {}, [1], {"a": 1}]


def _wrong_for(kind: str) -> list[object]:
    ok = {"object": lambda v: isinstance(v, dict), "array": lambda v: isinstance(v, list),
          "string": lambda v: isinstance(v, str),
          "count": lambda v: type(v) is int and v >= 0, "atlas": lambda v: False}[kind]
    return [v for v in WRONG_VALUES if not ok(v)]


def _set(meta: dict, pointer: str, value: object) -> None:
    """Put `value` at `pointer`, ``*`` being the first element of the seed's container; a
    missing object on the way is created."""
    node: object = meta
    parts = pointer.split("/")[1:]
    for part in parts[:-1]:
        node = node[0] if isinstance(node, list) else (
            node[next(iter(node))] if part == "*" else node.setdefault(part, {}))
    last = parts[-1]
    if isinstance(node, list):
        node[0] = value
    else:
        node[next(iter(node)) if last == "*" else last] = value


@pytest.mark.parametrize(("pointer", "kind"), METADATA_KEYS)
def test_every_known_metadata_key_of_the_wrong_type_is_refused(tmp_path: Path, pointer: str,
                                                               kind: str) -> None:
    """Generated: each key `inspect` reads, given each JSON type it must not have."""
    for i, value in enumerate(_wrong_for(kind)):
        meta = json.loads(json.dumps(COOKER_LIKE_METADATA))
        _set(meta, pointer, value)
        t = synthetic_tables()
        t[K.METADATA] = encode_metadata(meta)
        name = pointer.strip("/").replace("/", "_").replace("*", "any") + str(i)
        reason = refused_everywhere(tmp_path, name, t, SceneCode.METADATA)
        assert reason.startswith("metadata /"), reason


@pytest.mark.parametrize("atlas", [
    {"x": {"width": 1, "height": 1, "charts": 1, "utilisation": 0.5}},  # not a mesh index
    {"0": {"width": 1, "height": 1, "charts": 1}},  # a field missing
    {"0": {"width": 1, "height": 1, "charts": 1, "utilisation": "0.5"}},
    {"0": {"width": -1, "height": 1, "charts": 1, "utilisation": 0.5}},
    {"99999999999": {"width": 1, "height": 1, "charts": 1, "utilisation": 0.5}},
])
def test_atlas_records_that_inspect_could_not_print_are_refused(tmp_path: Path,
                                                               atlas: dict) -> None:
    meta = json.loads(json.dumps(COOKER_LIKE_METADATA))
    meta["stats"]["prepare"]["atlases"] = atlas
    t = synthetic_tables()
    t[K.METADATA] = encode_metadata(meta)
    refused_everywhere(tmp_path, "atlas", t, SceneCode.METADATA)


@pytest.mark.parametrize("raw", [b"[1]", b'"x"', b"", b"\xff{}", b'{"a":1', b'{"a":1}x',
                                 b'{"a":"\\ud800"', b"{'a':1}"])
def test_metadata_that_is_not_a_json_object_is_refused(tmp_path: Path, raw: bytes) -> None:
    refused_everywhere(tmp_path, "notobj", with_metadata(raw), SceneCode.METADATA)


def test_inspect_prints_control_characters_and_lone_surrogates_escaped(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cooker.cli import main

    t = with_metadata(b'{"source":"a\\u001b[31mred\\ud800\\n"}')
    path = tmp_path / "esc.hscene"
    path.write_bytes(build_scene_bytes(t, flags=0, input_hash=bytes(32)))
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\\x1b[31mred\\ud800\\n" in out


# --------------------------------------------------------------------------- non-finite values


def _poison(table: str, field: str) -> Callable[[Tables, float], None]:
    def mutate(t: Tables, value: float) -> None:
        arr = t[getattr(K, table)][field]
        arr.reshape(arr.shape[0], -1)[-1, -1] = value
    return mutate


NON_FINITE_CASES = {
    **{f"vertex_{name}": _poison("VERTICES", name) for name in fmt.VERTEX_DTYPE.names},
    "instance_transform": _poison("INSTANCES", "transform"),
    "tlas_transform": _poison("TLAS_INSTANCES", "transform"),
    "mesh_aabb": _poison("MESHES", "aabb_max"),
    "instance_aabb": _poison("INSTANCES", "aabb_min"),
    "alpha_cutoff": _poison("MATERIALS", "alpha_cutoff"),
}


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("case", sorted(NON_FINITE_CASES))
def test_a_non_finite_value_anywhere_a_reader_trusts_is_refused(tmp_path: Path, case: str,
                                                                value: float) -> None:
    t = synthetic_tables()
    NON_FINITE_CASES[case](t, value)
    reason = refused_everywhere(tmp_path, f"{case}{value}", t, SceneCode.RANGE)
    assert "finite" in reason


def test_a_non_finite_vertex_is_named_with_its_mesh_and_attribute() -> None:
    t = synthetic_tables()
    first = t[K.MESHES]["first_vertex"]
    t[K.VERTICES]["tangent"][int(first[1]) + 1, 2] = np.nan  # mesh 1's second vertex
    with pytest.raises(SceneFormatError) as exc:
        build_scene_bytes(t, flags=0, input_hash=bytes(32))
    assert exc.value.reason == (f"vertex {int(first[1]) + 1} (mesh 1) has a non-finite tangent")


def test_huge_finite_vertices_whose_sum_overflows_are_accepted(tmp_path: Path) -> None:
    """The float32 sum overflows for them: the exact test must then accept what is finite."""
    t = synthetic_tables()
    v = t[K.VERTICES]
    v["uv1"][:] = np.finfo(np.float32).max  # uv1 bounds no box, so the AABBs stay right
    path = tmp_path / "huge.hscene"
    path.write_bytes(build_scene_bytes(t, flags=0, input_hash=bytes(32)))
    assert verdicts(path).disagreement() is None and verdicts(path).open is None


def test_non_finite_vertices_in_a_large_scene_are_found_in_every_block() -> None:
    """The exact pass runs in blocks: a NaN in the last vertex of a later block is found."""
    from runtime import synthetic as syn

    grid = syn.grid_mesh(300)  # 90 601 vertices: two blocks of 65 536
    t = syn.scene_tables([[grid]], [syn.Placement(0)])
    t[K.VERTICES]["position"][1] = np.finfo(np.float32).max  # the sum overflows first
    t[K.VERTICES]["normal"][-1, 0] = np.nan
    with pytest.raises(SceneFormatError, match=f"vertex {len(t[K.VERTICES]) - 1} .* normal"):
        checks.check_tables(t, "x")


# --------------------------------------------------------------------------- mesh flags


def test_a_live_mesh_flagged_degenerate_is_refused(tmp_path: Path) -> None:
    t = synthetic_tables()
    t[K.MESHES]["flags"][0] |= np.uint32(fmt.MeshFlags.DEGENERATE)  # triangles, a geometry
    reason = refused_everywhere(tmp_path, "live", t, SceneCode.FLAGS)
    assert "mesh 0 is flagged DEGENERATE but has 2 triangles" in reason


def test_an_empty_mesh_not_flagged_degenerate_is_refused(tmp_path: Path) -> None:
    t = synthetic_tables()
    empty = int(np.flatnonzero(t[K.MESHES]["index_count"] == 0)[0])
    t[K.MESHES]["flags"][empty] = 0
    reason = refused_everywhere(tmp_path, "dead", t, SceneCode.FLAGS)
    assert f"mesh {empty} is not flagged DEGENERATE" in reason


@pytest.mark.parametrize("bit", [1, 2, 8, 31])
def test_unknown_mesh_flag_bits_are_refused(tmp_path: Path, bit: int) -> None:
    t = synthetic_tables()
    t[K.MESHES]["flags"][-1] |= np.uint32(1 << bit)
    refused_everywhere(tmp_path, f"bit{bit}", t, SceneCode.FLAGS)


# --------------------------------------------------------------------------- exit codes


def test_a_refusal_of_the_cooks_own_tables_is_an_internal_error(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """A cooker bug that writes bad tables: exit 3 (E_INTERNAL), never 1, and no output."""
    import cooker.cook
    from cooker.cli import EXIT_INTERNAL, main
    from tests.support.gltf import write_quad

    source = write_quad(tmp_path / "src")
    out = tmp_path / "out.hscene"
    monkeypatch.setattr(cooker.cook, "encode_metadata",
                        lambda meta: np.frombuffer(b"[" * 100 + b"]" * 100, np.uint8))
    assert main(["cook", str(source), "-o", str(out), "-q"]) == EXIT_INTERNAL
    err = capsys.readouterr().err
    assert "E_INTERNAL" in err and "E_HSCENE_METADATA" in err and not out.exists()


def test_a_malformed_scene_exits_1_from_inspect_and_render_with_its_code(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cooker.cli import EXIT_INVALID, main

    t = synthetic_tables()
    t[K.TLAS_INSTANCES]["transform"][0, 0, 0] = np.nan
    path = tmp_path / "bad.hscene"
    path.write_bytes(scene_bytes(t))
    for argv in (["inspect", str(path)], ["inspect", "--json", str(path)],
                 ["render", str(path), "-o", str(tmp_path / "x.png")]):
        assert main(argv) == EXIT_INVALID, argv
        assert "E_HSCENE_RANGE" in capsys.readouterr().err, argv


def test_a_cook_whose_metadata_a_reader_would_refuse_is_a_limit_not_a_bug(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """The metadata grows with the asset: past the readers' bound it is E_LIMIT, exit 1."""
    from cooker.cli import EXIT_INVALID, main
    from tests.support.gltf import write_quad

    monkeypatch.setattr(checks, "MAX_METADATA_BYTES", 200)
    out = tmp_path / "out.hscene"
    assert main(["cook", str(write_quad(tmp_path / "src")), "-o", str(out), "-q"]) == EXIT_INVALID
    assert "E_LIMIT" in capsys.readouterr().err and not out.exists()
