"""`himalaya-cook build`, the cook cache and depfiles: what a build pipeline relies on.

Every test cooks small synthetic trees (`tests.support.builds`); each runs with its own empty
$XDG_CACHE_HOME (tests/conftest.py), so the default cache is the test's own.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

import runtime
from cooker import cache
from cooker.build import (
    E_WORKER,
    BuildConfigError,
    Job,
    LocalExecutor,
    discover,
    load_manifest,
    run_job,
    run_jobs,
)
from cooker.cli import main
from cooker.cook import cook
from tests.support.builds import asset_tree, crash_or_run, tree_bytes, without_times
from tests.support.gltf import write_quad
from tests.support.paths import REPO_ROOT


def _build(*args: object) -> int:
    return main(["build", *map(str, args)])


def _report(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


# --------------------------------------------------------------------------- discovery


def test_outputs_mirror_the_source_tree_for_folders_files_and_globs(tmp_path: Path) -> None:
    src = tmp_path / "src"
    asset_tree(src, 4)
    (src / "set0" / "notes.txt").write_text("not an asset")
    os.mkfifo(src / "set0" / "pipe.glb")  # not a regular file: never opened, never a job
    by_folder = discover([src], tmp_path / "out")
    assert [j.name for j in by_folder] == ["set0/a0/a0.gltf", "set0/a2/a2.gltf",
                                           "set1/a1/a1.gltf", "set1/a3/a3.gltf"]
    assert [Path(j.output) for j in by_folder] == [
        tmp_path / "out" / n.replace(".gltf", ".hscene") for n in (
            "set0/a0/a0.gltf", "set0/a2/a2.gltf", "set1/a1/a1.gltf", "set1/a3/a3.gltf")]
    by_glob = discover([str(src / "set1" / "**" / "*.gltf")], tmp_path / "out")
    assert [j.name for j in by_glob] == ["a1/a1.gltf", "a3/a3.gltf"]
    by_file = discover([src / "set0" / "a2" / "a2.gltf"], tmp_path / "out")
    assert [(j.name, Path(j.output).name) for j in by_file] == [("a2.gltf", "a2.hscene")]
    by_files = discover([src / "set0" / "a2" / "a2.gltf", src / "set1" / "a3" / "a3.gltf"],
                        tmp_path / "out")
    assert [j.name for j in by_files] == ["set0/a2/a2.gltf", "set1/a3/a3.gltf"]


def test_two_sources_mapping_to_one_output_are_a_usage_error(tmp_path: Path) -> None:
    write_quad(tmp_path / "src", name="x.gltf")
    write_quad(tmp_path / "src", name="x.glb")  # a .glb beside a .gltf of the same stem
    with pytest.raises(BuildConfigError, match="would both be cooked to"):
        discover([tmp_path / "src"], tmp_path / "out")
    assert _build(tmp_path / "src", "--out-dir", tmp_path / "out") == 2
    assert _build(tmp_path / "absent", "--out-dir", tmp_path / "out") == 2


def test_a_manifest_gives_globs_their_options_out_dir_and_naming(tmp_path: Path) -> None:
    asset_tree(tmp_path / "assets", 4)
    manifest = tmp_path / "himalaya.toml"
    manifest.write_text('out_dir = "cooked"\nnaming = "{dir}/{stem}.hscene"\n'
                        '[options]\ntangents = "never"\n'
                        '[[assets]]\nglob = "assets/**/*.gltf"\n'
                        '[[assets]]\nglob = "assets/set1/**/*.gltf"\n'
                        'options = { order = "source" }\n', encoding="utf-8")
    jobs = load_manifest(manifest).jobs()
    orders = {j.name: (j.options["order"], j.options["tangents"]) for j in jobs}
    morton, source = ("morton", "never"), ("source", "never")
    assert orders == {"set0/a0/a0.gltf": morton, "set0/a2/a2.gltf": morton,
                      "set1/a1/a1.gltf": source, "set1/a3/a3.gltf": source}
    assert _build("--manifest", manifest, "-q") == 0
    with runtime.open(tmp_path / "cooked" / "set1" / "a1" / "a1.hscene") as s:
        assert s.metadata["options"]["order"] == "source"
    with runtime.open(tmp_path / "cooked" / "set0" / "a0" / "a0.hscene") as s:
        assert s.metadata["options"]["order"] == "morton"


@pytest.mark.parametrize("text, message", [
    ('[[assets]]\nglob = "*.gltf"\noptions = { order = "zigzag" }\n', "must be one of"),
    ('[[assets]]\nglob = "*.gltf"\noptions = { colour = 1 }\n', "unknown cook option"),
    ('[[assets]]\nglob = "*.gltf"\noptions = { recover_instances = "maybe" }\n',
     "recover_instances"),
    ('[options]\nmax_memory = "4"\n[[assets]]\nglob = "*.gltf"\n', "max_memory"),
    ('out_dir = "o"\n', "at least one entry"),
    ('[[assets]]\nglob = 3\n', "glob string"),
    ('[[assets]]\nglob = "*.gltf"\nspeed = 1\n', "unknown keys"),
    ('naming = "../{stem}.hscene"\n[[assets]]\nglob = "*.gltf"\n', "inside the output"),
    ("[[assets]\n", "line 1"),
])
def test_manifest_mistakes_are_usage_errors_naming_the_key(tmp_path: Path, text: str,
                                                           message: str) -> None:
    write_quad(tmp_path)
    manifest = tmp_path / "m.toml"
    manifest.write_text(text, encoding="utf-8")
    with pytest.raises(BuildConfigError, match=message):
        load_manifest(manifest).jobs(tmp_path / "out")
    assert _build("--manifest", manifest, "--out-dir", tmp_path / "out") == 2


# --------------------------------------------------------------------------- failures and reports


def test_a_bad_asset_is_reported_with_its_code_and_the_others_build(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "src"
    asset_tree(src, 3)
    (src / "set0" / "broken.gltf").write_text("{not json", encoding="utf-8")
    rc = _build(src, "--out-dir", tmp_path / "out", "-j", "1", "--report", tmp_path / "r.json",
                "--junit", tmp_path / "r.xml")
    assert rc == 1
    err = capsys.readouterr().err
    assert "FAILED E_JSON set0/broken.gltf" in err
    report = _report(tmp_path / "r.json")
    assert report["summary"] | {"seconds": 0} == {
        "assets": 4, "ok": 3, "failed": 1, "skipped": 0, "cache_hits": 0, "cache_misses": 4,
        "seconds": 0}
    broken = next(a for a in report["assets"] if a["asset"] == "set0/broken.gltf")
    assert broken["status"] == "failed" and broken["code"] == "E_JSON"
    assert not (tmp_path / "out" / "set0" / "broken.hscene").exists()
    good = [a for a in report["assets"] if a["status"] == "ok"]
    for a in good:
        with runtime.open(tmp_path / "out" / a["output"]) as s:
            assert s.triangle_count == a["triangles"] and s.file_size == a["output_bytes"]
    cases = ET.parse(tmp_path / "r.xml").getroot().iter("testcase")
    assert {c.get("name"): [f.get("type") for f in c.iter("failure")] for c in cases} == {
        "set0/a0/a0.gltf": [], "set0/a2/a2.gltf": [], "set0/broken.gltf": ["E_JSON"],
        "set1/a1/a1.gltf": []}


def test_fail_fast_stops_at_the_first_failure_and_reports_the_rest_skipped(
        tmp_path: Path) -> None:
    src = tmp_path / "src"
    (src / "a").mkdir(parents=True)
    (src / "a" / "bad.gltf").write_text("[]", encoding="utf-8")  # sorts first
    asset_tree(src / "b", 3)
    rc = _build(src, "--out-dir", tmp_path / "out", "-j", "1", "--fail-fast", "-q",
                "--report", tmp_path / "r.json", "--junit", tmp_path / "r.xml")
    assert rc == 1
    statuses = [a["status"] for a in _report(tmp_path / "r.json")["assets"]]
    assert statuses == ["failed", "skipped", "skipped", "skipped"]
    assert not (tmp_path / "out" / "b").exists()
    assert len(list(ET.parse(tmp_path / "r.xml").getroot().iter("skipped"))) == 3


def test_reports_escape_control_characters_in_names_and_messages(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    hostile = "bad\x1b[31m\x07name.gltf"
    (src / hostile).write_text("{", encoding="utf-8")
    rc = _build(src, "--out-dir", tmp_path / "out", "-j", "1", "-q",
                "--report", tmp_path / "r.json", "--junit", tmp_path / "r.xml")
    assert rc == 1
    case = next(ET.parse(tmp_path / "r.xml").getroot().iter("testcase"))  # parses at all
    assert case.get("name") == "bad\\x1b[31m\\x07name.gltf"
    assert "\x1b" not in (tmp_path / "r.xml").read_text(encoding="utf-8")
    assert _report(tmp_path / "r.json")["assets"][0]["asset"] == hostile


def test_an_internal_error_is_reported_per_asset_and_exits_3(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import cooker.cook

    asset_tree(tmp_path / "src", 2)

    def broken(*args: object, **kwargs: object) -> None:
        raise KeyError("a cooker bug")

    monkeypatch.setattr(cooker.cook, "cook", broken)
    rc = _build(tmp_path / "src", "--out-dir", tmp_path / "out", "-j", "1", "-q",
                "--report", tmp_path / "r.json")
    assert rc == 3
    assets = _report(tmp_path / "r.json")["assets"]
    assert [(a["status"], a["code"]) for a in assets] == [("error", "E_INTERNAL")] * 2
    assert "a cooker bug" in assets[0]["message"]


def test_run_job_never_raises_for_unreadable_or_unwritable_jobs(tmp_path: Path) -> None:
    src = write_quad(tmp_path / "src")
    (tmp_path / "file").write_text("x")
    cases = [Job(str(tmp_path / "absent.gltf"), str(tmp_path / "o.hscene"), "absent.gltf"),
             Job(str(src), str(tmp_path / "file" / "o.hscene"), "under-a-file"),
             Job(str(src), str(src.parent / "quad.bin"), "onto-its-buffer")]
    run_job(Job(str(src), str(tmp_path / "fine.hscene"), "fine"), str(tmp_path / "cache"))
    for cache_dir in (None, str(tmp_path / "cache")):  # with the cache: the hit path refuses
        results = [run_job(j, cache_dir) for j in cases]
        assert [(r.status, r.code) for r in results] == [
            ("failed", "E_IO"), ("failed", "E_IO"), ("failed", "E_OUTPUT_IS_INPUT")]
    assert (src.parent / "quad.bin").stat().st_size > 0
    assert main(["cook", str(src), "-o", str(src.parent / "quad.bin"), "-q", "--cache-dir",
                 str(tmp_path / "cache")]) == 1  # the hit path of `cook` refuses it too
    assert (src.parent / "quad.bin").stat().st_size > 0


# --------------------------------------------------------------------------- workers


def test_jobs_1_and_jobs_n_write_identical_outputs_and_reports(tmp_path: Path) -> None:
    src = tmp_path / "src"
    asset_tree(src, 5)
    (src / "set0" / "broken.gltf").write_text("{", encoding="utf-8")
    reports = []
    for jobs in (1, 3):
        out = tmp_path / f"out{jobs}"
        _build(src, "--out-dir", out, "-j", jobs, "--no-cache", "-q",
               "--report", tmp_path / f"r{jobs}.json")
        reports.append(without_times(_report(tmp_path / f"r{jobs}.json")))
    assert tree_bytes(tmp_path / "out1") == tree_bytes(tmp_path / "out3")
    assert reports[0] == reports[1] and reports[0]["summary"]["ok"] == 5


def test_an_asset_that_kills_its_worker_fails_and_the_others_complete(tmp_path: Path) -> None:
    src = tmp_path / "src"
    asset_tree(src, 4)
    write_quad(src / "crash", name="crash.gltf")
    jobs = discover([src], tmp_path / "out")
    results = run_jobs(jobs, LocalExecutor(2, fn=crash_or_run), None)
    by_name = {r.name: (r.status, r.code) for r in results}
    assert by_name.pop("crash/crash.gltf") == ("failed", E_WORKER)
    assert set(by_name.values()) == {("ok", None)} and len(by_name) == 4
    assert not (tmp_path / "out" / "crash").exists()
    assert not [p for p in (tmp_path / "out").rglob("*") if p.name.startswith(".")]


# --------------------------------------------------------------------------- cache


def test_a_second_build_is_served_from_the_cache_with_identical_bytes(tmp_path: Path) -> None:
    src = tmp_path / "src"
    asset_tree(src, 4)
    assert _build(src, "--out-dir", tmp_path / "cold", "-j", "2", "-q",
                  "--report", tmp_path / "cold.json") == 0
    assert _build(src, "--out-dir", tmp_path / "warm", "-j", "2", "-q",
                  "--report", tmp_path / "warm.json") == 0
    assert {a["cache"] for a in _report(tmp_path / "cold.json")["assets"]} == {"miss"}
    assert {a["cache"] for a in _report(tmp_path / "warm.json")["assets"]} == {"hit"}
    assert tree_bytes(tmp_path / "cold") == tree_bytes(tmp_path / "warm")
    fresh = {n: cook(src / n.replace(".hscene", ".gltf"), None)[0]
             for n in tree_bytes(tmp_path / "warm")}
    assert tree_bytes(tmp_path / "warm") == fresh


def test_the_key_covers_buffers_options_name_and_the_cooker(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src = write_quad(tmp_path / "src")
    options = {"order": "morton"}

    def key(path: Path = src, opts: dict = options) -> str:
        return cache.cache_key(cache.read_inputs(path), opts)

    base = key()
    assert key() == base
    assert key(opts={"order": "source"}) != base
    shutil.copy(src, src.parent / "renamed.gltf")  # the metadata records the source's name
    assert key(src.parent / "renamed.gltf") != base
    buf = src.parent / "quad.bin"
    data = bytearray(buf.read_bytes())
    data[0] ^= 1
    buf.write_bytes(bytes(data))
    assert key() != base
    data[0] ^= 1
    buf.write_bytes(bytes(data))
    assert key() == base
    monkeypatch.setattr(cache, "cooker_identity", lambda: "another cooker")
    assert key() != base
    assert cache.read_inputs(src).files == (src, buf.resolve())


def _corrupt_entries(cache_dir: Path) -> list[str]:
    keys = sorted(cache.iter_keys(cache_dir))
    blob = lambda k: cache_dir / "objects" / k[:2] / f"{k}.hscene"  # noqa: E731
    record = lambda k: cache_dir / "objects" / k[:2] / f"{k}.json"  # noqa: E731
    data = bytearray(blob(keys[0]).read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte, size unchanged
    blob(keys[0]).write_bytes(bytes(data))
    with open(blob(keys[1]), "r+b") as f:  # truncated
        f.truncate(100)
    record(keys[2]).write_text('{"bytes": "many"', encoding="utf-8")  # a torn record
    return keys[:3]


def test_corrupted_or_truncated_entries_are_dropped_and_rebuilt_never_served(
        tmp_path: Path) -> None:
    src = tmp_path / "src"
    asset_tree(src, 5)
    cache_dir = tmp_path / "cache"
    _build(src, "--out-dir", tmp_path / "ref", "--no-cache", "-q", "-j", "1")
    _build(src, "--out-dir", tmp_path / "a", "--cache-dir", cache_dir, "-q", "-j", "1")
    broken = _corrupt_entries(cache_dir)
    assert _build(src, "--out-dir", tmp_path / "b", "--cache-dir", cache_dir, "-q", "-j", "1",
                  "--report", tmp_path / "b.json") == 0
    uses = [a["cache"] for a in _report(tmp_path / "b.json")["assets"]]
    assert sorted(uses) == ["hit", "hit", "miss", "miss", "miss"]
    assert tree_bytes(tmp_path / "b") == tree_bytes(tmp_path / "ref")
    for key in broken:  # rebuilt in place: sound entries again
        assert cache.lookup(cache_dir, key) is not None


def test_an_output_edited_in_place_does_not_poison_the_cache(tmp_path: Path) -> None:
    """Hits are hard links: writing into an output in place writes into the entry too, and the
    next read of the entry must notice."""
    src = tmp_path / "src"
    asset_tree(src, 2)
    _build(src, "--out-dir", tmp_path / "a", "-q", "-j", "1")
    _build(src, "--out-dir", tmp_path / "b", "-q", "-j", "1")  # hits: linked
    reference = tree_bytes(tmp_path / "a")
    target = tmp_path / "b" / "set0" / "a0" / "a0.hscene"
    with open(target, "r+b") as f:
        f.seek(200)
        f.write(b"\xff" * 16)
    assert _build(src, "--out-dir", tmp_path / "c", "-q", "-j", "1",
                  "--report", tmp_path / "c.json") == 0
    assert tree_bytes(tmp_path / "c") == reference
    assert sorted(a["cache"] for a in _report(tmp_path / "c.json")["assets"]) == ["hit", "miss"]


def test_two_builds_at_once_sharing_a_cache_never_see_a_half_written_entry(
        tmp_path: Path) -> None:
    src = tmp_path / "src"
    asset_tree(src, 8)
    cache_dir = tmp_path / "cache"
    _build(src, "--out-dir", tmp_path / "ref", "--no-cache", "-q", "-j", "1")
    procs = [subprocess.Popen([sys.executable, "-m", "cooker.cli", "build", str(src),
                               "--out-dir", str(tmp_path / f"out{i}"), "--cache-dir",
                               str(cache_dir), "-j", "2", "-q"], cwd=REPO_ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    reference = tree_bytes(tmp_path / "ref")
    assert tree_bytes(tmp_path / "out0") == reference == tree_bytes(tmp_path / "out1")
    keys = list(cache.iter_keys(cache_dir))
    assert len(keys) == 8 and all(cache.lookup(cache_dir, k) is not None for k in keys)
    assert not [p for p in cache_dir.rglob("*") if p.name.startswith(".")]


def test_cook_shares_the_build_cache(tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    src = write_quad(tmp_path / "src")
    _build(src.parent, "--out-dir", tmp_path / "built", "-q", "-j", "1")
    capsys.readouterr()
    assert main(["cook", str(src), "-o", str(tmp_path / "c.hscene"), "-v"]) == 0
    stages = capsys.readouterr().out
    assert "cache" in stages and "ingest" not in stages  # served, not cooked
    assert (tmp_path / "c.hscene").read_bytes() == (tmp_path / "built" / "quad.hscene").read_bytes()
    assert main(["cook", str(src), "-o", str(tmp_path / "d.hscene"), "-v", "--no-cache"]) == 0
    assert "ingest" in capsys.readouterr().out


def test_prune_evicts_least_recently_used_entries_by_the_recorded_use(tmp_path: Path) -> None:
    src = tmp_path / "src"
    paths = asset_tree(src, 3)
    cache_dir = tmp_path / "cache"
    _build(src, "--out-dir", tmp_path / "out", "--cache-dir", cache_dir, "-q", "-j", "1")
    keys = {p.name: cache.cache_key(cache.read_inputs(p), {"order": "morton", "tangents": "auto",
            "tangent_method": "mikktspace", "repair": "none", "normals": "source",
            "uv1": "source"}) for p in paths}
    assert set(keys.values()) == set(cache.iter_keys(cache_dir))
    for i, key in enumerate(keys.values()):  # last used long ago, a0 the oldest
        os.utime(cache_dir / "objects" / key[:2] / f"{key}.json", (1e9 + i, 1e9 + i))
    # a0 is used again: now the most recent, though written first
    assert main(["cook", str(paths[0]), "-o", str(tmp_path / "again.hscene"), "--cache-dir",
                 str(cache_dir), "-q"]) == 0
    one = cache.stats(cache_dir).bytes // 3
    r = cache.prune(cache_dir, one + 10)
    assert r.removed_entries == 2 and r.kept_entries == 1
    assert list(cache.iter_keys(cache_dir)) == [keys["a0.gltf"]]
    assert main(["cache", "prune", "--max-size", "0", "--cache-dir", str(cache_dir)]) == 0
    assert cache.stats(cache_dir).entries == 0
    assert main(["cache", "prune", "--max-size", "lots", "--cache-dir", str(cache_dir)]) == 2


def test_cache_stats_reports_entries_and_bytes(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    asset_tree(tmp_path / "src", 2)
    _build(tmp_path / "src", "--out-dir", tmp_path / "out", "-q", "-j", "1")
    capsys.readouterr()
    assert main(["cache", "stats", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    cooked = sum(p.stat().st_size for p in (tmp_path / "out").rglob("*.hscene"))
    assert s["entries"] == 2 and s["bytes"] > cooked and s["stale_entries"] == 0
    assert s["path"] == str(Path(os.environ["XDG_CACHE_HOME"]) / "himalaya" / "cook")


@pytest.mark.parametrize("text, size", [("2G", 2 << 30), ("512M", 512 << 20), ("100k", 102400),
                                        ("1.5GiB", 3 << 29), ("4096", 4096), ("0", 0)])
def test_sizes_parse_in_binary_units(text: str, size: int) -> None:
    assert cache.parse_size(text) == size


# --------------------------------------------------------------------------- depfiles, make, ninja


def test_the_depfile_lists_every_file_the_cook_reads_escaped(tmp_path: Path) -> None:
    folder = tmp_path / "a dir #1 $x"
    src = write_quad(folder, uri="my%20buf.bin", name="the asset.gltf")
    (folder / "quad.bin").rename(folder / "my buf.bin")
    out = tmp_path / "o.hscene"
    assert main(["cook", str(src), "-o", str(out), "--depfile", str(tmp_path / "o.d"),
                 "-q"]) == 0
    text = (tmp_path / "o.d").read_text(encoding="utf-8")
    esc = lambda p: str(p).replace(" ", "\\ ").replace("#", "\\#").replace("$", "$$")  # noqa
    assert text == f"{esc(out)}: \\\n  {esc(src)} \\\n  {esc((folder / 'my buf.bin').resolve())}\n"


def _makefile(tmp_path: Path, sources: list[Path]) -> Path:
    rules = []
    for s in sources:
        out = tmp_path / "out" / f"{s.stem}.hscene"
        rules.append(f"{out}: {s}\n\t{sys.executable} -m cooker.cli cook $< -o $@ "
                     f"--depfile $@.d -q\n-include {out}.d\n")
    outs = " ".join(str(tmp_path / "out" / f"{s.stem}.hscene") for s in sources)
    path = tmp_path / "Makefile"
    path.write_text(f"all: {outs}\n" + "\n".join(rules), encoding="utf-8")
    return path


def _mtimes(folder: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in folder.glob("*.hscene")}


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_make_with_depfiles_rebuilds_exactly_what_changed(tmp_path: Path) -> None:
    sources = asset_tree(tmp_path / "src", 3)
    makefile = _makefile(tmp_path, sources)
    make = ["make", "-f", str(makefile)]
    subprocess.run(make, check=True, capture_output=True, cwd=REPO_ROOT)
    assert subprocess.run([*make, "-q"], cwd=REPO_ROOT).returncode == 0  # up to date
    before = _mtimes(tmp_path / "out")
    os.utime(sources[1].parent / "quad.bin")  # a buffer only the depfile names
    assert subprocess.run([*make, "-q"], cwd=REPO_ROOT).returncode == 1
    subprocess.run(make, check=True, capture_output=True, cwd=REPO_ROOT)
    after = _mtimes(tmp_path / "out")
    assert {n for n in after if after[n] != before[n]} == {"a1.hscene"}
    (tmp_path / "out" / "a2.hscene").unlink()
    subprocess.run(make, check=True, capture_output=True, cwd=REPO_ROOT)
    assert (tmp_path / "out" / "a2.hscene").is_file()
    assert subprocess.run([*make, "-q"], cwd=REPO_ROOT).returncode == 0


def _ninja() -> str | None:
    beside = Path(sys.executable).parent / "ninja"
    return str(beside) if beside.is_file() else shutil.which("ninja")


def _ninja_cooks(ninja: str, folder: Path) -> set[str]:
    proc = subprocess.run([ninja, "-C", str(folder)], capture_output=True, text=True,
                          check=True)
    return {Path(line.rsplit(" ", 1)[-1]).name for line in proc.stdout.splitlines()
            if " COOK " in line}


@pytest.mark.skipif(_ninja() is None, reason="ninja is not installed (the dev extra has it)")
def test_build_ninja_writes_edges_with_depfiles_that_ninja_follows(tmp_path: Path) -> None:
    ninja = _ninja()
    assert ninja is not None
    sources = asset_tree(tmp_path / "src", 3)
    write_quad(tmp_path / "src" / "src-order", name="z.gltf")
    manifest = tmp_path / "m.toml"
    manifest.write_text('[[assets]]\nglob = "src/**/*.gltf"\n[[assets]]\n'
                        'glob = "src/src-order/*.gltf"\noptions = { order = "source" }\n',
                        encoding="utf-8")
    assert _build("--manifest", manifest, "--out-dir", tmp_path / "out",
                  "--ninja", tmp_path / "build.ninja", "-q") == 0
    assert not (tmp_path / "out").exists()  # written, not built
    assert _ninja_cooks(ninja, tmp_path) == {"a0.hscene", "a1.hscene", "a2.hscene", "z.hscene"}
    with runtime.open(tmp_path / "out" / "src-order" / "z.hscene") as s:
        assert s.metadata["options"]["order"] == "source"
    assert _ninja_cooks(ninja, tmp_path) == set()  # a second run does nothing
    os.utime(sources[2].parent / "quad.bin")
    assert _ninja_cooks(ninja, tmp_path) == {"a2.hscene"}
    (tmp_path / "out" / "set1" / "a1" / "a1.hscene").unlink()
    assert _ninja_cooks(ninja, tmp_path) == {"a1.hscene"}
    proc = subprocess.run([ninja, "-C", str(tmp_path)], capture_output=True, text=True)
    assert "no work to do" in proc.stdout


# --------------------------------------------------------------------------- start-up


def test_the_cli_module_imports_no_stage_numpy_or_validator() -> None:
    """`--help` and the cache's fast paths pay only for what they use."""
    code = ("import sys, cooker.cli; heavy = ('numpy', 'pygltflib', 'scipy', 'cooker.cook', "
            "'cooker.validate', 'runtime.scene', 'tqdm', 'vulkan'); "
            "print([m for m in heavy if m in sys.modules])")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=REPO_ROOT, check=True)
    assert proc.stdout.strip() == "[]"


# --------------------------------------------------------------------------- progress


def test_a_log_gets_one_line_per_asset_and_quiet_prints_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    asset_tree(tmp_path / "src", 3)
    assert _build(tmp_path / "src", "--out-dir", tmp_path / "a", "-j", "1") == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and all(" ok miss " in line for line in lines[:3])
    assert lines[3].startswith("built 3/3 assets")
    assert _build(tmp_path / "src", "--out-dir", tmp_path / "b", "-j", "1", "-q") == 0
    assert capsys.readouterr() == ("", "")


def test_a_terminal_gets_a_live_bar_with_counts_throughput_and_eta(tmp_path: Path) -> None:
    import pty

    asset_tree(tmp_path / "src", 3)
    master, slave = pty.openpty()  # reports no size, as some ptys do
    proc = subprocess.run([sys.executable, "-m", "cooker.cli", "build", str(tmp_path / "src"),
                           "--out-dir", str(tmp_path / "out"), "-j", "1"], cwd=REPO_ROOT,
                          stdout=subprocess.PIPE, stderr=slave, timeout=120)
    os.close(slave)
    shown = b""
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:
            break
        if not chunk:
            break
        shown += chunk
    os.close(master)
    assert proc.returncode == 0
    text = shown.decode("utf-8", "replace")
    assert "3/3" in text and "asset/s" in text and "ok=3" in text and "<00:00" in text
    assert b"ok miss" not in proc.stdout  # the bar replaces the per-asset lines


def test_every_cook_option_is_a_build_option() -> None:
    """A manifest or `--set` can say whatever `cook` can; ninja edges pass it back as flags."""
    from cooker.build import OPTIONS, cook_flags, normalize_options
    from cooker.cli import cook_cmd

    not_output = {"source", "output", "jobs", "cache_dir", "no_cache", "depfile", "verbose",
                  "quiet"}
    renamed = {"no_dedup": "dedup", "recover": "recover_instances"}
    params = {renamed.get(p.name, p.name) for p in cook_cmd.params} - not_output
    assert params == set(OPTIONS)
    flags = {f for f in cook_flags(normalize_options(
        {"order": "source", "dedup": False, "uv1_overwrite": True})) if f.startswith("--")}
    assert flags <= {o for p in cook_cmd.params for o in p.opts}
