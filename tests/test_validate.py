"""`himalaya-cook validate`: each check fires on the input it names, output formats and exit
codes are what CI parses, and verdicts agree with the cooker and with Khronos' glTF-Validator."""

from __future__ import annotations

import copy
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

import numpy as np
import pytest

import runtime
from cooker.cli import main as cli_main
from cooker.cook import cook
from cooker.errors import Code, CookError
from cooker.findings import CODES, Severity
from cooker.validate import ValidateConfig, validate_file
from runtime import format as fmt
from runtime.checks import SceneCode
from runtime.container import build_scene_bytes, pack, unpack
from tests.support.gltf import quad_gltf, write_gltf, write_quad
from tests.support.paths import REPO_ROOT


def codes(path: Path, **cfg: Any) -> dict[str, Any]:
    rep = validate_file(path, ValidateConfig(**cfg))
    return {f.code: f for f in rep.findings}


def with_buffer(g: dict, data: bytes, arrays: list[tuple[np.ndarray, dict]]) -> bytes:
    """Append arrays as new bufferViews + accessors; return the new buffer bytes."""
    for arr, acc in arrays:
        off = len(data)
        data += arr.tobytes()
        g["bufferViews"].append({"buffer": 0, "byteOffset": off, "byteLength": arr.nbytes})
        g["accessors"].append({"bufferView": len(g["bufferViews"]) - 1, **acc})
    g["buffers"][0]["byteLength"] = len(data)
    return data


# --------------------------------------------------------------------------- docs and registry


def test_every_code_is_documented_with_its_severity() -> None:
    doc = (REPO_ROOT / "docs" / "VALIDATION.md").read_text(encoding="utf-8")
    rows = dict(re.findall(r"^\| `([A-Z_0-9]+)` \| (error|warning|info) \|", doc, re.M))
    assert set(c.value for c in Code) <= set(CODES)
    assert rows == {c: s.label for c, (s, _) in CODES.items()}


# --------------------------------------------------------------------------- source checks


def test_a_clean_asset_has_no_findings(tmp_path: Path) -> None:
    assert codes(write_quad(tmp_path)) == {}


def test_non_unit_normals_are_one_aggregated_finding(tmp_path: Path) -> None:
    g, data = quad_gltf(n=30)  # 961 vertices
    nv = g["accessors"][0]["count"]
    nrm = np.tile(np.array([0, 0, 1.5], np.float32), (nv, 1))
    nrm[::2] = (0, 0, 1)
    start = g["bufferViews"][1]["byteOffset"]
    data = data[:start] + nrm.tobytes() + data[start + nrm.nbytes:]
    f = codes(write_gltf(tmp_path, g, data))["W_NON_UNIT_NORMAL"]
    assert f.count == nv // 2 and f.pointer == "/meshes/0/primitives/0/attributes/NORMAL"
    assert f.locations == [f"{f.pointer}/{i}" for i in (1, 3, 5, 7, 9)]


def test_tangent_w_other_than_plus_minus_one(tmp_path: Path) -> None:
    g, data = quad_gltf()
    tan = np.array([[1, 0, 0, 1], [1, 0, 0, -1], [1, 0, 0, 0.5], [1, 0, 0, 0]], np.float32)
    data = with_buffer(g, data, [(tan, {"componentType": 5126, "count": 4, "type": "VEC4"})])
    g["meshes"][0]["primitives"][0]["attributes"]["TANGENT"] = 3
    f = codes(write_gltf(tmp_path, g, data))["W_TANGENT_W"]
    assert f.count == 2 and f.locations[0].endswith("/TANGENT/2")


def test_repeated_index_and_zero_area_are_told_apart(tmp_path: Path) -> None:
    g, data = quad_gltf(n=2)  # 9 vertices in a 3x3 grid
    idx = np.array([0, 1, 4, 0, 0, 4, 0, 1, 2, 3, 3, 3], np.uint32)  # ok, repeat, collinear, rep
    data = with_buffer(g, data, [(idx, {"componentType": 5125, "count": 12, "type": "SCALAR"})])
    g["meshes"][0]["primitives"][0]["indices"] = 3
    found = codes(write_gltf(tmp_path, g, data))
    assert found["W_DEGENERATE_INDEX"].count == 2
    assert found["W_ZERO_AREA"].count == 1
    assert found["W_ZERO_AREA"].locations == ["/meshes/0/primitives/0/triangles/2"]


def test_points_lines_missing_normals_and_empty_groups(tmp_path: Path) -> None:
    g, data = quad_gltf()
    prim = g["meshes"][0]["primitives"][0]
    g["meshes"].append({"primitives": [dict(prim, mode=1)]})
    g["meshes"].append({"primitives": [{"attributes": {"POSITION": 0}, "indices": 2}]})
    g["nodes"] += [{"mesh": 1}, {"mesh": 2}]
    g["scenes"][0]["nodes"] += [1, 2]
    found = codes(write_gltf(tmp_path, g, data))
    assert found["W_NON_TRIANGLES"].pointer == "/meshes/1/primitives/0"
    assert found["W_EMPTY_GROUP"].pointer == "/meshes/1"
    assert found["I_FLAT_NORMALS"].pointer == "/meshes/2/primitives/0"
    assert not any(f.severity == Severity.ERROR for f in found.values())


def test_unused_meshes_and_accessors(tmp_path: Path) -> None:
    g, data = quad_gltf()
    g["meshes"].append(copy.deepcopy(g["meshes"][0]))
    data = with_buffer(g, data, [(np.zeros(3, np.float32), {"componentType": 5126,
                                                            "count": 3, "type": "SCALAR"})])
    found = codes(write_gltf(tmp_path, g, data))
    assert found["I_UNUSED_MESH"].pointer == "/meshes/1"
    assert found["I_UNUSED_ACCESSOR"].locations == ["/accessors/3"]


def test_mirrored_instances_and_mixed_sidedness(tmp_path: Path) -> None:
    g, data = quad_gltf()
    prim = g["meshes"][0]["primitives"][0]
    g["meshes"][0]["primitives"] = [dict(prim, material=0), dict(prim, material=1)]
    g["materials"] = [{"doubleSided": True}, {"doubleSided": False}]
    g["nodes"] = [{"mesh": 0}, {"mesh": 0, "scale": [-1, 1, 1]}]
    g["scenes"][0]["nodes"] = [0, 1]
    found = codes(write_gltf(tmp_path, g, data))
    assert found["I_MIRRORED_INSTANCE"].locations == ["/nodes/1"]
    assert found["W_MIXED_DOUBLE_SIDED"].pointer == "/meshes/0"


def test_extensions_required_lacking_and_used_but_ignored(tmp_path: Path) -> None:
    g, data = quad_gltf(extensionsUsed=["EXT_unknown_thing"])
    assert "W_EXTENSION_IGNORED" in codes(write_gltf(tmp_path / "a", g, data))
    g["extensionsRequired"] = ["EXT_unknown_thing"]
    f = codes(write_gltf(tmp_path / "b", g, data))["E_UNSUPPORTED_EXTENSION"]
    assert f.pointer == "/extensionsRequired/0"


def test_every_bad_primitive_is_reported_not_just_the_first(tmp_path: Path) -> None:
    g, data = quad_gltf()
    prim = g["meshes"][0]["primitives"][0]
    g["meshes"][0]["primitives"] = [dict(prim, indices=9), prim, dict(prim, mode=9)]
    found = validate_file(write_gltf(tmp_path, g, data)).findings
    assert {(f.code, f.pointer) for f in found if f.severity == Severity.ERROR} == {
        ("E_REFERENCE", "/meshes/0/primitives/0/indices"),
        ("E_SCHEMA", "/meshes/0/primitives/2/mode")}


def test_structure_bounds_references_and_values(tmp_path: Path) -> None:
    cases = {
        "E_BUFFER_BOUNDS": lambda g: g["bufferViews"][2].update(byteLength=10_000),
        "E_COUNT_MISMATCH": lambda g: g["accessors"][1].update(count=3),
        "E_REFERENCE": lambda g: g["materials"].append({"normalTexture": {"index": 4}}),
        "E_NODE_GRAPH": lambda g: g["nodes"][0].update(children=[0]),
        "E_MIN_MAX": lambda g: g["accessors"][0].update(max=[1, 1, 1]),
        "E_VERSION": lambda g: g["asset"].update(version="3.0"),
    }
    for code, change in cases.items():
        g, data = quad_gltf(materials=[])
        change(g)
        assert code in codes(write_gltf(tmp_path / code, g, data)), code


def test_image_uris_may_not_escape_either(tmp_path: Path) -> None:
    g, data = quad_gltf(images=[{"uri": "../../secret.png"}, {"uri": "missing.png"}])
    found = validate_file(write_gltf(tmp_path, g, data)).findings
    assert {(f.code, f.pointer) for f in found} == {("E_URI_ESCAPE", "/images/0/uri"),
                                                    ("E_IO", "/images/1/uri")}


def test_late_cook_stage_refusals_are_findings(tmp_path: Path) -> None:
    g, data = quad_gltf(materials=[{"alphaMode": "SOMETIMES"}])
    g["meshes"][0]["primitives"][0]["material"] = 0
    path = write_gltf(tmp_path, g, data)
    assert "E_SCHEMA" in codes(path)
    assert "E_SCHEMA" not in codes(path, cook=False)


def test_validate_errors_exactly_where_the_cook_refuses(corpus_manifest: list[dict]) -> None:
    """On the whole corpus: 'no error findings' <=> 'the cook succeeds'."""
    disagree = []
    for e in corpus_manifest:
        rep = validate_file(e["file"])
        has_error = any(f.severity == Severity.ERROR for f in rep.findings)
        try:
            cook(e["file"], None)
            cooks = True
        except CookError:
            cooks = False
        if has_error == cooks:
            disagree.append(e["path"])
    assert disagree == []


# --------------------------------------------------------------------------- cooked files


def _tables(data: bytes) -> tuple[dict, int, bytes]:
    header, _, views = unpack("cooked", data)
    return ({k: v.copy() for k, v in views.items()}, int(header["flags"]),
            bytes(header["input_hash"]))


def test_cooked_file_checks(tmp_path: Path) -> None:
    data, _ = cook(write_quad(tmp_path / "src"), None)
    ok = tmp_path / "ok.hscene"
    ok.write_bytes(data)
    assert validate_file(ok).findings == []

    def verdict(name: str, blob: bytes) -> set[str]:
        p = tmp_path / name
        p.write_bytes(blob)
        return {f.code for f in validate_file(p).findings}

    assert verdict("magic.hscene", b"X" + data[1:]) == {"E_HSCENE_MAGIC"}
    flipped = bytearray(data)
    flipped[-3] ^= 4
    assert verdict("crc.hscene", bytes(flipped)) == {"E_HSCENE_CHECKSUM"}
    assert verdict("short.hscene", data[:-1]) == {"E_HSCENE_STRUCTURE"}
    tables, flags, ihash = _tables(data)
    tables[fmt.SectionKind.MESHES]["aabb_max"][0, 0] -= 0.5  # vertex x=1 now sticks out
    bad = build_scene_bytes(tables, flags=flags, input_hash=ihash)
    assert verdict("aabb.hscene", bad) == {"E_HSCENE_AABB"}  # both mesh and instance box


def test_cooked_table_refusals_carry_the_runtime_checkers_code(tmp_path: Path) -> None:
    # validate reports runtime.checks' own SceneCode: one checker, no matching of messages.
    data, _ = cook(write_quad(tmp_path / "src"), None)
    K = fmt.SectionKind

    def tlas_words(t: dict, **field: int) -> None:
        words = dict(zip(("custom_index", "mask", "sbt_offset", "flags"),
                         fmt.unpack_tlas_words(t[K.TLAS_INSTANCES]), strict=True))
        tlas = t[K.TLAS_INSTANCES]
        tlas["custom_index_mask"], tlas["sbt_offset_flags"] = fmt.pack_tlas_words(
            **{**words, **field})

    def geometry_flags(t: dict) -> None:
        t[K.GEOMETRIES]["flags"] |= np.uint32(0x100)

    def index(t: dict) -> None:
        t[K.INDICES][-1] = 10 ** 6

    def metadata(t: dict) -> None:
        t[K.METADATA] = np.frombuffer(b"[1]", np.uint8)

    cases = {"custom": (lambda t: tlas_words(t, custom_index=7), SceneCode.CUSTOM_INDEX),
             "tlas_flags": (lambda t: tlas_words(t, flags=0x80), SceneCode.FLAGS),
             "sbt": (lambda t: tlas_words(t, sbt_offset=1), SceneCode.STRUCTURE),
             "geometry_flags": (geometry_flags, SceneCode.FLAGS),
             "index": (index, SceneCode.RANGE), "metadata": (metadata, SceneCode.METADATA)}
    for name, (mutate, code) in cases.items():
        t, flags, ihash = _tables(data)
        mutate(t)
        with pytest.raises(runtime.SceneFormatError) as refused:
            build_scene_bytes(t, flags=flags, input_hash=ihash)  # the writer refuses it too
        assert refused.value.code == code, name
        p = tmp_path / f"{name}.hscene"
        p.write_bytes(pack(t, flags=flags, input_hash=ihash))
        found = validate_file(p).findings
        assert [(f.code, f.message) for f in found] == [(code.value, refused.value.reason)], name


def test_every_scene_code_is_a_validation_code() -> None:
    assert {c.value for c in SceneCode} <= set(CODES)


# --------------------------------------------------------------------------- CLI contract


@pytest.fixture()
def assets(tmp_path: Path) -> dict[str, Path]:
    good = write_quad(tmp_path / "set" / "good")
    g, data = quad_gltf()
    g["meshes"][0]["primitives"][0]["mode"] = 1  # warning only
    warn = write_gltf(tmp_path / "set" / "warn", g, data, "lines.gltf")
    g, data = quad_gltf()
    g["nodes"][0]["children"] = [0]
    bad = write_gltf(tmp_path / "set" / "deep" / "bad", g, data, "bad.gltf")
    cooked = tmp_path / "set" / "good.hscene"
    cooked.write_bytes(cook(good, None)[0])
    (tmp_path / "set" / "notes.txt").write_text("not an asset")
    return {"good": good, "warn": warn, "bad": bad, "cooked": cooked, "root": tmp_path / "set"}


def test_exit_codes(assets: dict[str, Path], tmp_path: Path) -> None:
    assert cli_main(["validate", str(assets["good"]), str(assets["cooked"])]) == 0
    assert cli_main(["validate", str(assets["warn"])]) == 0
    assert cli_main(["validate", str(assets["warn"]), "--fail-on", "warning"]) == 1
    assert cli_main(["validate", str(assets["bad"])]) == 1
    assert cli_main(["validate", str(assets["bad"]), "--ignore", "E_NODE_GRAPH",
                     "--ignore", "W_EMPTY_GROUP"]) == 0
    assert cli_main(["validate", str(tmp_path / "nope.gltf")]) == 2
    assert cli_main(["validate", str(assets["good"]), "--ignore", "E_TYPO"]) == 2
    assert cli_main(["validate", str(assets["good"]), "--format", "xml"]) == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli_main(["validate", str(empty)]) == 2


def test_folders_recurse_and_json_report(assets: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    assert cli_main(["validate", str(assets["root"]), "--format", "json", "-o", str(out)]) == 1
    rep = json.loads(out.read_text())
    files = {Path(f["file"]).name: f for f in rep["files"]}
    assert set(files) == {"quad.gltf", "lines.gltf", "bad.gltf", "good.hscene"}
    assert files["bad.gltf"]["status"] == "fail" and files["lines.gltf"]["status"] == "pass"
    assert files["good.hscene"]["kind"] == "scene"
    f = files["bad.gltf"]["findings"][0]
    assert (f["code"], f["severity"], f["pointer"]) == ("E_NODE_GRAPH", "error", "/nodes/0")
    assert rep["summary"]["files"] == 4 and rep["summary"]["failed"] == 1


def test_junit_has_one_testcase_per_file(assets: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "report.xml"
    cli_main(["validate", str(assets["root"]), "--format", "junit", "-o", str(out),
              "--fail-on", "warning"])
    root = ET.parse(out).getroot()
    cases = {Path(c.get("name")).name: c for c in root.iter("testcase")}
    assert len(cases) == 4
    assert cases["quad.gltf"].find("failure") is None
    fails = {f.get("type") for f in cases["lines.gltf"].iter("failure")}
    assert fails == {"W_NON_TRIANGLES", "W_EMPTY_GROUP"}
    assert root.find("testsuite").get("failures") == "2"


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_config_file(assets: dict[str, Path], tmp_path: Path, suffix: str) -> None:
    if suffix == ".toml" and sys.version_info < (3, 11):
        pytest.skip("tomllib needs Python 3.11")
    cfg = tmp_path / f"cfg{suffix}"
    if suffix == ".json":
        cfg.write_text(json.dumps({"fail_on": "warning", "ignore": ["W_EMPTY_GROUP"],
                                   "limits": {"max_accessor_elements": 4}}))
    else:
        cfg.write_text('fail_on = "warning"\nignore = ["W_EMPTY_GROUP"]\n'
                       '[limits]\nmax_accessor_elements = 4\n')
    out = tmp_path / "r.json"
    assert cli_main(["validate", str(assets["good"]), "--config", str(cfg), "--format", "json",
                     "-o", str(out)]) == 1
    found = {f["code"] for f in json.loads(out.read_text())["files"][0]["findings"]}
    assert "E_LIMIT" in found
    # the CLI's --max-elements and --fail-on win over the file
    assert cli_main(["validate", str(assets["good"]), "--config", str(cfg),
                     "--max-elements", "100"]) == 0
    assert cli_main(["validate", str(assets["warn"]), "--config", str(cfg),
                     "--max-elements", "100"]) == 1  # warnings fail under the file's fail_on
    assert cli_main(["validate", str(assets["warn"]), "--config", str(cfg), "--fail-on",
                     "error", "--max-elements", "100"]) == 0
    bad_cfg = tmp_path / f"bad{suffix}"
    bad_cfg.write_text('{"fail_onn": "error"}' if suffix == ".json" else 'fail_onn = "x"\n')
    assert cli_main(["validate", str(assets["good"]), "--config", str(bad_cfg)]) == 2


# --------------------------------------------------------------------------- glTF-Validator


GV_SCRIPT = r"""
const fs = require('fs'); const path = require('path');
const validator = require(process.argv[2]);
(async () => {
  const out = {};
  for (const file of process.argv.slice(3)) {
    try {
      const r = await validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {
        uri: path.basename(file), maxIssues: 500,
        externalResourceFunction: (uri) => new Promise((res, rej) => fs.readFile(
          path.resolve(path.dirname(file), decodeURIComponent(uri)),
          (e, d) => e ? rej(e.toString()) : res(new Uint8Array(d))))});
      out[file] = [...new Set(r.issues.messages.filter(m => m.severity === 0)
                                                .map(m => m.code))];
    } catch (e) { out[file] = ['EXCEPTION: ' + e]; }
  }
  console.log(JSON.stringify(out));
})();
"""


def _gltf_validator() -> Path:
    override = os.environ.get("HIMALAYA_GLTF_VALIDATOR")
    pkg = Path(override) if override else REPO_ROOT / "build" / "gltf-validator" / "node_modules" \
        / "gltf-validator"
    if shutil.which("node") is None:
        pytest.skip("node is not installed")
    if not (pkg / "package.json").is_file() and not override and shutil.which("npm"):
        try:
            subprocess.run(["npm", "install", "--no-audit", "--no-fund", "--prefix",
                            str(REPO_ROOT / "build" / "gltf-validator"), "gltf-validator"],
                           check=True, capture_output=True, timeout=180)
        except (subprocess.SubprocessError, OSError):
            pass
    if not (pkg / "package.json").is_file():
        pytest.skip("npm package gltf-validator is not available")
    return pkg


def _mutants(corpus_dir: Path, folder: Path) -> list[Path]:
    """Box.gltf made invalid in the ways both tools check, one way per file."""
    src = json.loads((corpus_dir / "Box" / "Box.gltf").read_text())
    shutil.copy(corpus_dir / "Box" / "Box0.bin", folder / "Box0.bin")
    changes = {
        "count_past_view": lambda g: g["accessors"][0].update(count=40),
        "view_past_buffer": lambda g: g["bufferViews"][0].update(byteLength=10_000),
        "index_reference": lambda g: g["meshes"][0]["primitives"][0].update(indices=99),
        "node_cycle": lambda g: g["nodes"][1].update(children=[0]),
        "component_type": lambda g: g["accessors"][1].update(componentType=5124),
        "min_max": lambda g: g["accessors"][2]["max"].__setitem__(0, 7.0),
        "missing_buffer": lambda g: g["buffers"][0].update(uri="missing.bin"),
        "version": lambda g: g["asset"].update(version="3.0"),
        "alpha_mode": lambda g: g["materials"][0].update(alphaMode="SOMETIMES"),
        "mode": lambda g: g["meshes"][0]["primitives"][0].update(mode=9),
        "mesh_reference": lambda g: g["nodes"][1].update(mesh=5),
        "required_unknown": lambda g: g.update(extensionsRequired=["EXT_nothing"]),
    }
    out = []
    for name, change in changes.items():
        g = copy.deepcopy(src)
        change(g)
        (folder / f"{name}.gltf").write_text(json.dumps(g))
        out.append(folder / f"{name}.gltf")
    return out


def test_every_asset_gltf_validator_rejects_is_an_error_here(corpus_dir: Path,
                                                            corpus_manifest: list[dict],
                                                            tmp_path: Path) -> None:
    pkg = _gltf_validator()
    files = [Path(e["file"]) for e in corpus_manifest] + _mutants(corpus_dir, tmp_path)
    script = tmp_path / "gv.js"
    script.write_text(GV_SCRIPT)
    run = subprocess.run(["node", str(script), str(pkg), *map(str, files)], check=True,
                         capture_output=True, text=True, timeout=300)
    theirs: dict[str, list[str]] = json.loads(run.stdout)
    ours = {str(f): sorted({x.code for x in validate_file(f).findings
                            if x.severity == Severity.ERROR}) for f in files}
    missed = {f: theirs[f] for f in theirs if theirs[f] and not ours[f]}
    stricter = {f: ours[f] for f in ours if ours[f] and not theirs[f]}
    print("\nglTF-Validator errors / ours:")
    for f in sorted(set(theirs) | set(ours)):
        if theirs[f] or ours[f]:
            print(f"  {Path(f).parent.name}/{Path(f).name}: {theirs[f]} / {ours[f]}")
    print(f"stricter here (errors only we report): {sorted(Path(f).name for f in stricter)}")
    assert missed == {}
    assert sum(bool(v) for v in theirs.values()) >= 8 + 10  # corpus negatives + mutants
