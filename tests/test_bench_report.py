"""`benchmarks.report` makes one well-formed page of whatever bench results a folder holds.

Fabricated bench JSON and PNGs (no bench runs): the page parses as XML, links every PNG by a
relative path that exists, puts each chart in the section of the JSON it is named after (the
longest such name), shows each JSON's values as tables, escapes markup from files and from the
machine, and notes a JSON it cannot read instead of failing.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path
from urllib.parse import unquote

from benchmarks import report

PNG = b"\x89PNG\r\n\x1a\n" + b"\0" * 16
HOSTILE = "<script>alert('x')</script> & \"quoted\""
ENV = {"machine": {"CPU": HOSTILE, "cores": "2", "Vulkan device": None},
       "peers": {"npm <tool>": "1.0 & up", "C reference": None}}


def _fabricate(folder: Path) -> None:
    (folder / "alpha.json").write_text(json.dumps({
        "device": HOSTILE, "speed": 1.23456789,
        "rows": [{"model": "Duck", "tris": 4212}, {"model": HOSTILE, "tris": 2, "extra": [1, 2]}],
        "nested": {"deeper": {"value": 7}}}), encoding="utf-8")
    (folder / "alpha_beta.json").write_text(json.dumps([{"k": 1}]), encoding="utf-8")
    (folder / "broken.json").write_text("{not json", encoding="utf-8")
    (folder / "summary.json").write_text(json.dumps(
        {"quick": True, "benches": {"bench_alpha": {"seconds": 1.5, "result": {}}}}),
        encoding="utf-8")
    for name in ("alpha.png", "alpha_speed.png", "alpha_beta_x.png", "lonely chart&.png"):
        (folder / name).write_bytes(PNG)


def _page(folder: Path) -> tuple[str, ET.Element]:
    path = report.write_report(folder, ENV)
    text = path.read_text(encoding="utf-8")
    return text, ET.fromstring(text.split("\n", 1)[1])  # past the doctype


def _section(root: ET.Element, name: str) -> ET.Element:
    (found,) = [s for s in root.iter("section") if s.get("id") == f"bench-{name}"]
    return found


def test_every_png_is_linked_relatively_and_exists(tmp_path: Path) -> None:
    _fabricate(tmp_path)
    _, root = _page(tmp_path)
    linked = {unquote(img.get("src", "")) for img in root.iter("img")}
    assert linked == {p.name for p in tmp_path.glob("*.png")}
    assert all((tmp_path / name).is_file() and "/" not in name for name in linked)


def test_charts_sit_in_the_section_of_the_longest_json_name(tmp_path: Path) -> None:
    _fabricate(tmp_path)
    _, root = _page(tmp_path)

    def charts(el: ET.Element) -> set[str]:
        return {unquote(i.get("src", "")) for i in el.iter("img")}

    assert charts(_section(root, "alpha")) == {"alpha.png", "alpha_speed.png"}
    assert charts(_section(root, "alpha_beta")) == {"alpha_beta_x.png"}
    (other,) = [s for s in root.iter("section") if s.get("id") == "other-charts"]
    assert charts(other) == {"lonely chart&.png"}


def test_the_json_values_become_tables(tmp_path: Path) -> None:
    _fabricate(tmp_path)
    _, root = _page(tmp_path)
    alpha = _section(root, "alpha")
    cells = ["".join(c.itertext()) for c in alpha.iter() if c.tag in ("td", "th")]
    assert {"speed", "1.235", "model", "tris", "Duck", "4212", "extra", "[1, 2]", "value",
            "7"} <= set(cells)
    assert "bench_alpha: 1.5 s" in "".join(alpha.itertext())


def test_markup_from_files_and_the_machine_is_escaped(tmp_path: Path) -> None:
    _fabricate(tmp_path)
    text, root = _page(tmp_path)
    assert "<script>" not in text and not list(root.iter("script"))
    assert text.count("&lt;script&gt;") >= 3  # the machine, a JSON value, a table cell
    assert HOSTILE in "".join(root.itertext())
    assert "npm <tool>" in "".join(root.itertext())


def test_an_unreadable_json_is_noted_and_the_rest_still_shown(tmp_path: Path) -> None:
    _fabricate(tmp_path)
    _, root = _page(tmp_path)
    broken = _section(root, "broken")
    assert "cannot be read" in "".join(broken.itertext())
    assert {s.get("id") for s in root.iter("section")} == {
        "bench-alpha", "bench-alpha_beta", "bench-broken", "other-charts"}


def test_an_empty_folder_gives_a_page_that_says_so(tmp_path: Path) -> None:
    text, root = _page(tmp_path)
    assert "No bench results" in "".join(root.itertext())
    assert not list(root.iter("img"))


def test_environment_names_the_machine_without_a_vulkan_probe() -> None:
    env = report.environment(probe_vulkan=False)
    assert {"CPU", "cores", "memory", "OS", "Python", "numpy", "Vulkan device"} <= set(
        env["machine"])
    assert env["machine"]["Python"] and env["machine"]["numpy"]
    assert {"node", "C reference", "C compiler", "embree (embreex)"} <= set(env["peers"])
