"""JSON that parses but is not what the code assumes: every value type- and range-checked where
it is read (E_SCHEMA/E_JSON at its pointer, never exit 3), and reports that print any input.

The cases are generated: every scalar the cooker reads, in a document that uses them all, is
replaced by each wrong type and each out-of-range number; names, URIs and extension names get
lone surrogates and control characters; file names are not UTF-8.
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

import pytest

import runtime
from cooker.cli import main as cli_main
from cooker.cook import cook
from cooker.errors import Code, CookError
from cooker.terminal import printable
from cooker.validate import ValidateConfig, render_junit, render_text, validate_file
from cooker.validate.reports import xml_safe
from tests.support.gltf import quad_gltf, write_gltf

HUGE = 10 ** 400


def _document() -> tuple[dict[str, Any], bytes]:
    """The quad with a material, a textured normal map and a node TRS: every scalar read."""
    g, data = quad_gltf()
    g["materials"] = [{"name": "m", "alphaMode": "MASK", "alphaCutoff": 0.25,
                       "doubleSided": True, "normalTexture": {"index": 0, "texCoord": 0}}]
    g["textures"] = [{}]
    g["meshes"][0]["primitives"][0].update(material=0, mode=4)
    g["nodes"][0].update(translation=[1.0, 2.0, 3.0], rotation=[0.0, 0.0, 0.0, 1.0],
                         scale=[1.0, 1.0, 1.0], name="n")
    g["accessors"][0]["normalized"] = False
    return g, data


# (pointer, kind) of the scalars the cooker reads
SCALARS = [
    ("/materials/0/alphaMode", "str"), ("/materials/0/alphaCutoff", "float"),
    ("/materials/0/doubleSided", "bool"), ("/materials/0/normalTexture/texCoord", "int"),
    ("/meshes/0/primitives/0/mode", "int"), ("/meshes/0/primitives/0/material", "int"),
    ("/meshes/0/primitives/0/indices", "int"), ("/nodes/0/mesh", "int"),
    ("/nodes/0/translation/0", "float"), ("/nodes/0/rotation/3", "float"),
    ("/nodes/0/scale/1", "float"), ("/accessors/0/count", "int"),
    ("/accessors/0/componentType", "int"), ("/accessors/0/type", "str"),
    ("/accessors/0/normalized", "bool"), ("/accessors/0/min/0", "float"),
    ("/accessors/2/byteOffset", "int"), ("/bufferViews/0/byteLength", "int"),
    ("/bufferViews/0/buffer", "int"), ("/buffers/0/byteLength", "int"), ("/scene", "int"),
    ("/scenes/0/nodes/0", "int"),
]
WRONG = {
    "list": [], "object": {}, "string": "false", "true": True, "int": 1, "float": 0.5,
    "huge int": HUGE, "2^40": 2 ** 40, "past float32": 1e39,
}
OK_KINDS = {"str": ("string",), "float": ("int", "float", "2^40"), "bool": ("true",),
            "int": ("int", "2^40")}


def _set(g: dict[str, Any], pointer: str, value: Any) -> None:
    *parents, last = pointer.strip("/").split("/")
    node: Any = g
    for key in parents:
        node = node[int(key)] if isinstance(node, list) else node[key]
    node[int(last) if isinstance(node, list) else last] = value


def _cook_error(tmp_path: Path, g: dict[str, Any], data: bytes) -> CookError | None:
    path = write_gltf(tmp_path, g, data, "case.gltf")
    try:
        cook(path, None)
    except CookError as exc:
        return exc
    return None


@pytest.mark.parametrize("pointer,kind", SCALARS)
def test_every_read_scalar_of_a_wrong_type_or_size_is_a_coded_error(
        tmp_path: Path, pointer: str, kind: str) -> None:
    g, data = _document()
    for label, value in WRONG.items():
        if label in OK_KINDS[kind]:
            continue
        case = copy.deepcopy(g)
        _set(case, pointer, value)
        err = _cook_error(tmp_path, case, data)
        assert err is not None, (pointer, label)
        assert err.code in (Code.SCHEMA, Code.REFERENCE, Code.LIMIT, Code.BUFFER_BOUNDS,
                            Code.ACCESSOR, Code.INDEX_RANGE, Code.COUNT_MISMATCH), (pointer,
                                                                                      label, err)
        if err.code == Code.SCHEMA:  # the type check names the value itself
            assert err.pointer.startswith(pointer.rsplit("/", 1)[0]), (pointer, label, err)


@pytest.mark.parametrize("pointer,value,code", [
    ("/materials/0/doubleSided", "false", Code.SCHEMA),  # stored as double-sided before
    ("/materials/0/alphaMode", ["MASK"], Code.SCHEMA),
    ("/materials/0/alphaCutoff", 1e39, Code.SCHEMA),  # stored as inf before
    ("/materials/0/alphaCutoff", -0.5, Code.SCHEMA),
    ("/materials/0/normalTexture/texCoord", 2 ** 40, Code.SCHEMA),
    ("/nodes/0/translation", [HUGE, 0, 0], Code.SCHEMA),
    ("/nodes/0/rotation", [0, 0, 2, 1], Code.SCHEMA),  # the spec's [-1, 1]
    ("/nodes/0/matrix", [HUGE] + [0] * 15, Code.SCHEMA),
    ("/accessors/0/min", [HUGE, 0, 0], Code.SCHEMA),
    ("/accessors/0/normalized", "false", Code.SCHEMA),
])
def test_the_issues_value_examples_are_refused_at_their_pointer(
        tmp_path: Path, pointer: str, value: Any, code: Code) -> None:
    g, data = _document()
    _set(g, pointer, value)
    err = _cook_error(tmp_path, g, data)
    assert err is not None and err.code == code and err.pointer.startswith(pointer), err


def test_an_integer_past_the_parsers_digit_limit_is_e_json(tmp_path: Path) -> None:
    g, data = _document()
    g["asset"]["extras"] = {"big": "PLACEHOLDER"}
    text = json.dumps(g).replace('"PLACEHOLDER"', "9" * 5000)
    (tmp_path / "quad.bin").write_bytes(data)
    path = tmp_path / "digits.gltf"
    path.write_text(text)
    with pytest.raises(CookError) as exc:
        cook(path, None)
    assert exc.value.code == Code.JSON_INVALID
    assert cli_main(["cook", str(path), "-o", str(tmp_path / "o.hscene")]) == 1
    # 400 digits in extras: the cooker never reads extras, so the cook succeeds
    path.write_text(json.dumps(g).replace('"PLACEHOLDER"', "9" * 400))
    cook(path, None)


HOSTILE_TEXT = ["\ud800", "a\udcffb", "\x1b[31mred\x07", "\u202eevil", "tab\there", "nul\x00"]


@pytest.mark.parametrize("text", HOSTILE_TEXT)
def test_names_uris_and_extension_names_with_hostile_text_never_crash(
        tmp_path: Path, text: str, capsys: pytest.CaptureFixture) -> None:
    g, data = _document()
    g["nodes"][0]["name"] = g["materials"][0]["name"] = g["meshes"][0]["name"] = text
    g["extensionsUsed"] = [f"EXT_{text}"]
    g["images"] = [{"uri": f"{text}.png"}]
    path = write_gltf(tmp_path, g, data, "names.gltf")
    scene, _ = cook(path, None)
    (tmp_path / "names.hscene").write_bytes(scene)
    with runtime.open(tmp_path / "names.hscene") as s:
        name = bytes(s.materials["name"][0]).decode("utf-8")  # always valid UTF-8
        assert "\x00" not in name
    g["extensionsRequired"] = [f"EXT_{text}"]
    path = write_gltf(tmp_path, g, data, "required.gltf")
    for fmt in ("text", "json", "junit"):
        assert cli_main(["validate", str(tmp_path), "--format", fmt]) == 1
        out = capsys.readouterr()
        out.out.encode("utf-8")
        if fmt == "junit":
            ET.fromstring(out.out.encode("utf-8"))
        if fmt != "json":
            assert "\x1b" not in out.out and "\x07" not in out.out
    assert cli_main(["cook", str(path), "-o", str(tmp_path / "o.hscene")]) == 1
    err = capsys.readouterr().err
    assert "E_UNSUPPORTED_EXTENSION" in err and "\x1b" not in err


def test_a_lone_surrogate_in_a_buffer_uri_is_a_coded_error(tmp_path: Path) -> None:
    g, data = _document()
    g["buffers"][0]["uri"] = "qu\ud800ad.bin"
    err = _cook_error(tmp_path, g, data)
    assert err is not None and err.code == Code.URI_UNSUPPORTED
    assert err.pointer == "/buffers/0/uri"


def test_file_names_that_are_not_utf8_cook_and_validate(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    folder = Path(os.fsdecode(bytes(tmp_path) + b"/d\xff"))
    g, data = _document()
    path = write_gltf(folder, g, data, os.fsdecode(b"x\xfe\x1b.gltf"))
    out = Path(os.fsdecode(bytes(tmp_path) + b"/o\xff.hscene"))
    assert cli_main(["cook", str(path), "-o", str(out)]) == 0
    capsys.readouterr()
    with runtime.open(out) as s:
        assert s.metadata["source"] == "x\ufffd\x1b.gltf"
    for fmt in ("text", "json", "junit"):
        assert cli_main(["validate", str(folder), "--format", fmt]) == 0
        printed = capsys.readouterr().out
        printed.encode("utf-8")
        if fmt == "text":
            assert "d\\xff" in printed and "\\x1b" in printed
        if fmt == "junit":
            ET.fromstring(printed.encode("utf-8"))
    report = Path(os.fsdecode(bytes(tmp_path) + b"/r\xff.xml"))
    assert cli_main(["validate", str(folder), "--format", "junit", "-o", str(report)]) == 0
    ET.fromstring(report.read_bytes())


@pytest.mark.parametrize("code", list(range(0x00, 0x20)) + [0x7F, 0x85, 0x9B, 0xD800, 0xDCFF,
                                                           0xFFFE, 0xFFFF, 0x202E])
def test_reports_escape_every_character_a_terminal_or_xml_cannot_take(code: int) -> None:
    text = f"a{chr(code)}b"
    shown = printable(text)
    shown.encode("utf-8")
    assert shown == text or "\\" in shown
    assert all(c.isprintable() for c in shown)
    ET.fromstring(f"<r a=\"{xml_safe(text).replace('&', '&amp;').replace('<', '&lt;')}\"/>"
                  .replace("\n", "&#10;").replace("\r", "&#13;").replace("\t", "&#9;")
                  .encode("utf-8"))


def test_junit_and_text_reports_stay_well_formed_for_any_finding(tmp_path: Path) -> None:
    g, data = _document()
    g["extensionsUsed"] = ["".join(chr(c) for c in range(0x20)) + "\ud800\ufffe<&>\""]
    path = write_gltf(tmp_path, g, data, "all.gltf")
    rep = validate_file(path, ValidateConfig(cook=False))
    assert any(f.code == "W_EXTENSION_IGNORED" for f in rep.findings)
    for fail_on in (ValidateConfig().fail_on, type(ValidateConfig().fail_on).WARNING):
        xml = render_junit([rep], fail_on)
        ET.fromstring(xml.encode("utf-8"))
        text = render_text([rep], fail_on)
        text.encode("utf-8")
        assert not any(ord(c) < 0x20 for c in text.replace("\n", ""))
