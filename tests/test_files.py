"""Files a user names: inputs that are not regular files, reads without a bound, and outputs that
would destroy an input or a special file.

Generated over the kinds of entry (`tests.support.files.SPECIAL_ENTRIES`: FIFO, symlinks to
/dev/null and /dev/zero, a symlink loop, a directory, a socket, a dangling link) and over every
output that aliases an input (the .gltf, its .bin, a GLB, hard links and symlinks to them, the
scene a render reads, validate's files and config). The CLI runs in a subprocess with a timeout,
so a blocking open fails the test in seconds instead of hanging the suite.
"""

from __future__ import annotations

import errno
import json
import os
import stat
from pathlib import Path

import pytest

import runtime
from cooker.cli import main as cli_main
from cooker.cook import cook
from cooker.errors import Code, CookError
from runtime import files
from runtime.files import FileTooLarge, NotRegularFile, OutputError, read_regular
from tests.support.files import (
    SPECIAL_ENTRIES,
    fifo_reader,
    leftover_temporaries,
    run_cli,
    run_python,
)
from tests.support.gltf import glb_bytes, quad_gltf, write_quad

NOT_REGULAR = sorted(SPECIAL_ENTRIES)


def _snapshot(folder: Path) -> dict[str, bytes | str]:
    """Every entry under `folder`: a regular file's bytes, else its kind (a link's target)."""
    out: dict[str, bytes | str] = {}
    for p in sorted(folder.rglob("*")):
        key = str(p.relative_to(folder))
        if p.is_symlink():
            out[key] = "-> " + os.readlink(p)
        elif p.is_file():
            out[key] = p.read_bytes()
        else:
            out[key] = files.describe_mode(p.lstat().st_mode)
    return out


def _assert_refused(proc, code: str, folder: Path, before: dict[str, bytes | str]) -> None:
    assert proc.returncode == 1, proc.stderr
    assert code in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert _snapshot(folder) == before, "an input or special file was changed"
    assert not leftover_temporaries(folder)


# --------------------------------------------------------------------------- class: inputs


@pytest.mark.parametrize("kind", NOT_REGULAR)
def test_a_buffer_that_is_not_a_regular_file_is_a_coded_error(tmp_path: Path, kind: str) -> None:
    src = write_quad(tmp_path / "asset")
    (tmp_path / "asset" / "quad.bin").unlink()
    SPECIAL_ENTRIES[kind](tmp_path / "asset" / "quad.bin")
    before = _snapshot(tmp_path)
    proc = run_cli("cook", src, "-o", tmp_path / "out.hscene")
    # A link into /dev leaves the asset folder: confinement refuses it before any open.
    code = Code.URI_ESCAPE if kind.startswith("dev_") else Code.IO_ERROR
    _assert_refused(proc, code.value, tmp_path, before)
    assert "/buffers/0/uri" in proc.stderr


@pytest.mark.parametrize("kind", NOT_REGULAR)
def test_a_cook_source_that_is_not_a_regular_file_is_refused(tmp_path: Path, kind: str) -> None:
    src = tmp_path / "scene.gltf"
    SPECIAL_ENTRIES[kind](src)
    before = _snapshot(tmp_path)
    proc = run_cli("cook", src, "-o", tmp_path / "out.hscene")
    if kind == "directory":  # the CLI's own argument check: a usage error
        assert proc.returncode == 2 and "directory" in proc.stderr
    else:
        _assert_refused(proc, Code.IO_ERROR.value, tmp_path, before)


@pytest.mark.parametrize("kind", NOT_REGULAR)
def test_a_scene_that_is_not_a_regular_file_is_a_coded_error(tmp_path: Path, kind: str) -> None:
    scene = tmp_path / "scene.hscene"
    SPECIAL_ENTRIES[kind](scene)
    proc = run_python("import sys, runtime.scene\n"
                      "try:\n    runtime.scene.open(sys.argv[1])\n"
                      "except runtime.SceneFormatError as e:\n    print(e.code.value, e.reason)\n",
                      scene)
    assert proc.returncode == 0 and proc.stdout.startswith("E_IO "), proc.stdout + proc.stderr


def test_validate_reports_bad_entries_of_a_folder_and_keeps_the_rest(tmp_path: Path) -> None:
    """Every entry that is not a regular file is a finding of its own; the good asset passes."""
    good = write_quad(tmp_path / "assets", name="good.gltf")
    kinds = [k for k in NOT_REGULAR if k != "directory"]  # a folder named x.gltf is walked
    for kind in kinds:
        SPECIAL_ENTRIES[kind](tmp_path / "assets" / f"{kind}.gltf")
        SPECIAL_ENTRIES[kind](tmp_path / "assets" / f"{kind}.hscene")
    proc = run_cli("validate", "--format", "json", tmp_path / "assets")
    assert proc.returncode == 1, proc.stderr
    report = {Path(f["file"]).name: f for f in json.loads(proc.stdout)["files"]}
    assert report[good.name]["status"] == "pass"
    for kind in kinds:
        for suffix in (".gltf", ".hscene"):
            entry = report[kind + suffix]
            assert entry["status"] == "fail"
            assert [f["code"] for f in entry["findings"]] == ["E_IO"], entry


@pytest.mark.parametrize("kind", NOT_REGULAR)
def test_validate_named_entries_and_unknown_suffixes_never_block(tmp_path: Path, kind: str
                                                                 ) -> None:
    """Named directly, under a name with no known suffix (so discovery sniffs the magic)."""
    entry = tmp_path / "entry"
    SPECIAL_ENTRIES[kind](entry)
    proc = run_cli("validate", entry)
    if kind == "directory":
        assert proc.returncode == 2 and "no .gltf" in proc.stderr
    else:
        assert proc.returncode == 1 and "E_IO" in proc.stdout, proc.stdout + proc.stderr


@pytest.mark.parametrize("kind", ["fifo", "dev_zero", "symlink_loop", "directory"])
def test_a_validate_config_that_is_not_a_regular_file_is_a_usage_error(tmp_path: Path,
                                                                       kind: str) -> None:
    write_quad(tmp_path)
    SPECIAL_ENTRIES[kind](tmp_path / "cfg.json")
    proc = run_cli("validate", tmp_path / "quad.gltf", "--config", tmp_path / "cfg.json")
    assert proc.returncode == 2 and "config" in proc.stderr, proc.stderr


def test_reads_stop_at_the_limit_whatever_stat_says(tmp_path: Path) -> None:
    """/proc files report size 0; a read still stops at limit + 1 bytes and refuses."""
    proc_file = Path("/proc/self/status")
    if not proc_file.exists() or proc_file.stat().st_size != 0:
        pytest.skip("needs a /proc file that reports size 0")
    with pytest.raises(FileTooLarge) as exc:
        read_regular(proc_file, 16)
    assert exc.value.size is None and exc.value.limit == 16
    assert len(read_regular(proc_file, 16, count=16)) == 16
    big = tmp_path / "big"
    big.write_bytes(b"x" * 100)
    with pytest.raises(FileTooLarge) as exc:
        read_regular(big, 99)
    assert exc.value.size == 100
    assert read_regular(big, 100) == b"x" * 100
    assert read_regular(big, 1 << 40) == b"x" * 100  # the limit is not an allocation size
    assert read_regular(big, 1 << 40, count=7) == b"x" * 7


def test_the_descriptor_is_checked_not_only_the_name(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """A FIFO that a stale `stat` took for a regular file is still refused, without blocking."""
    fifo = tmp_path / "f"
    os.mkfifo(fifo)
    regular = os.stat(__file__)
    monkeypatch.setattr(files.os, "stat", lambda *a, **k: regular)
    with pytest.raises(NotRegularFile, match="FIFO"):
        read_regular(fifo, 100)


def test_a_symlink_loop_in_a_uri_is_a_coded_error(tmp_path: Path) -> None:
    src = write_quad(tmp_path, uri="loop/quad.bin")
    SPECIAL_ENTRIES["symlink_loop"](tmp_path / "loop")
    with pytest.raises(CookError) as exc:
        cook(src, None)
    assert exc.value.code == Code.IO_ERROR and exc.value.pointer == "/buffers/0/uri"


# --------------------------------------------------------------------------- class: outputs


def _glb(folder: Path) -> Path:
    g, data = quad_gltf(None)
    g["buffers"] = [{"byteLength": len(data)}]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "quad.glb").write_bytes(glb_bytes(g, data))
    return folder / "quad.glb"


def _alias(kind: str, folder: Path) -> tuple[Path, Path]:
    """(source to cook, output path) where the output is one of the files the cook reads."""
    if kind == "glb":
        src = _glb(folder)
        return src, src
    src = write_quad(folder)
    target = {"gltf": src, "bin": folder / "quad.bin"}.get(kind)
    if target is not None:
        return src, target
    base = src if kind.endswith("gltf") else folder / "quad.bin"
    out = folder / "alias.hscene"
    if kind.startswith("hardlink"):
        os.link(base, out)
    else:
        out.symlink_to(base.name)
    return src, out


@pytest.mark.parametrize("kind", ["gltf", "bin", "glb", "hardlink_gltf", "hardlink_bin",
                                  "symlink_gltf", "symlink_bin"])
def test_a_cook_output_that_is_an_input_is_refused(tmp_path: Path, kind: str) -> None:
    src, out = _alias(kind, tmp_path)
    before = _snapshot(tmp_path)
    proc = run_cli("cook", src, "-o", out)
    _assert_refused(proc, Code.OUTPUT_IS_INPUT.value, tmp_path, before)


@pytest.mark.parametrize("kind", ["gltf", "bin", "glb", "hardlink_gltf", "config", "scene"])
def test_a_validate_report_over_an_input_is_refused(tmp_path: Path, kind: str) -> None:
    if kind == "scene":
        src = write_quad(tmp_path / "a")
        cook(src, tmp_path / "a" / "quad.hscene")
        src = out = tmp_path / "a" / "quad.hscene"
        args = [tmp_path / "a"]  # found by the walk, not named
    elif kind == "config":
        src = write_quad(tmp_path)
        out = tmp_path / "cfg.json"
        out.write_text("{}")
        args = [src, "--config", out]
    else:
        src, out = _alias(kind, tmp_path)
        args = [src]
    before = _snapshot(tmp_path)
    proc = run_cli("validate", *args, "-o", out)
    _assert_refused(proc, Code.OUTPUT_IS_INPUT.value, tmp_path, before)


def test_a_render_over_its_own_scene_is_refused_before_the_device(tmp_path: Path) -> None:
    scene = tmp_path / "quad.hscene"
    cook(write_quad(tmp_path), scene)
    before = _snapshot(tmp_path)
    proc = run_cli("render", scene, "-o", scene)
    _assert_refused(proc, Code.OUTPUT_IS_INPUT.value, tmp_path, before)


def test_outputs_write_through_character_devices(tmp_path: Path) -> None:
    src = write_quad(tmp_path)
    (tmp_path / "null").symlink_to("/dev/null")
    before = _snapshot(tmp_path)
    for args in (["cook", src, "-o", tmp_path / "null"],
                 ["validate", src, "-o", tmp_path / "null"]):
        proc = run_cli(*args)
        assert proc.returncode == 0, proc.stderr
    assert _snapshot(tmp_path) == before and stat.S_ISCHR(os.stat(tmp_path / "null").st_mode)


def test_outputs_write_through_a_fifo_with_a_reader(tmp_path: Path) -> None:
    src = write_quad(tmp_path / "asset")
    with fifo_reader(tmp_path / "pipe") as drain:
        proc = run_cli("cook", src, "-o", tmp_path / "pipe", "-q")
        assert proc.returncode == 0, proc.stderr
        assert drain() == cook(src, None)[0]
        proc = run_cli("validate", src, "--format", "json", "-o", tmp_path / "pipe")
        assert proc.returncode == 0, proc.stderr
        assert json.loads(drain()[len(cook(src, None)[0]):])["summary"]["files"] == 1
    assert stat.S_ISFIFO((tmp_path / "pipe").lstat().st_mode)
    assert not leftover_temporaries(tmp_path)


@pytest.mark.parametrize("command", ["cook", "validate"])
def test_a_fifo_without_a_reader_fails_at_once(tmp_path: Path, command: str) -> None:
    src = write_quad(tmp_path / "asset")
    os.mkfifo(tmp_path / "pipe")
    before = _snapshot(tmp_path)
    proc = run_cli(command, src, "-o", tmp_path / "pipe")
    _assert_refused(proc, "E_IO", tmp_path, before)
    assert "no process is reading" in proc.stderr


@pytest.mark.parametrize("kind", ["directory", "socket", "parent_is_a_file", "trailing_slash",
                                  "dangling_parent_link"])
def test_outputs_that_cannot_be_a_file_are_a_coded_error_before_the_work(
        tmp_path: Path, kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    src = write_quad(tmp_path / "asset")
    out = {"directory": tmp_path / "d", "socket": tmp_path / "s",
           "parent_is_a_file": tmp_path / "asset" / "quad.bin" / "out.hscene",
           "trailing_slash": str(tmp_path / "new") + "/",
           "dangling_parent_link": tmp_path / "dangling" / "out.hscene"}[kind]
    if kind in ("directory", "socket"):
        SPECIAL_ENTRIES[kind](Path(out))
    if kind == "dangling_parent_link":
        SPECIAL_ENTRIES["dangling_symlink"](tmp_path / "dangling")
    before = _snapshot(tmp_path)
    monkeypatch.setattr("cooker.cook.ingest", _never)  # refused right after the load
    with pytest.raises(CookError) as exc:
        cook(src, out)
    assert exc.value.code == Code.IO_ERROR and exc.value.file == os.fspath(out)
    assert _snapshot(tmp_path) == before and not leftover_temporaries(tmp_path)


def _never(*args: object, **kwargs: object) -> None:
    raise AssertionError("the cook ran on though its output was refused")


def test_a_block_device_output_is_refused_unopened(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    fake = os.stat_result((stat.S_IFBLK | 0o660, 1, 1, 1, 0, 0, 0, 0, 0, 0))
    monkeypatch.setattr(files.os, "stat", lambda *a, **k: fake)
    monkeypatch.setattr(files.os, "open", _never)
    with pytest.raises(OutputError, match="block device"):
        files.write_output(tmp_path / "disk", b"scene")


@pytest.mark.parametrize("failing,cached", [("write", False), ("fsync", False),
                                            ("mkstemp", False), ("replace", False),
                                            ("replace", True)])
@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS, errno.EACCES])
def test_a_failed_write_is_coded_keeps_the_old_output_and_leaves_no_temporary(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        failing: str, cached: bool, err: int) -> None:
    """A full or read-only file system, simulated where the write meets it (a fresh cook's
    write, or a cook cache hit's link or copy)."""
    src = write_quad(tmp_path / "asset")
    out = tmp_path / "out" / "scene.hscene"
    args = ["cook", str(src), "-o", str(out), "-q", *([] if cached else ["--no-cache"])]
    assert cli_main(args) == 0
    if cached:  # the second cook is a hit: the cached file is linked or copied to the output
        assert cli_main(args) == 0
    before = _snapshot(tmp_path)

    def fail(*args: object, **kwargs: object) -> None:
        raise OSError(err, os.strerror(err))

    if failing == "write":  # every write of the temporary's file object
        real_fdopen = files.os.fdopen
        monkeypatch.setattr(files.os, "fdopen", lambda *a, **k: _FailingWrites(
            real_fdopen(*a, **k), fail))
    elif failing == "mkstemp":
        monkeypatch.setattr(files.tempfile, "mkstemp", fail)
    else:
        monkeypatch.setattr(files.os, failing, fail)
    assert cli_main(args) == 1
    stderr = capsys.readouterr().err
    assert "E_IO" in stderr and os.strerror(err) in stderr and "Traceback" not in stderr
    assert _snapshot(tmp_path) == before and not leftover_temporaries(tmp_path)


class _FailingWrites:
    """A binary file whose `write` fails: the disk filled up under the writer."""

    def __init__(self, f, fail) -> None:
        self._f, self.write = f, fail

    def __getattr__(self, name: str):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self._f.close()


def test_every_name_the_file_system_allows_works(tmp_path: Path) -> None:
    """The temporary name does not grow with the output's: a name of NAME_MAX bytes works."""
    src = write_quad(tmp_path / "asset")
    longest = os.pathconf(tmp_path, "PC_NAME_MAX")
    for n in (247, longest):
        out = tmp_path / ("n" * (n - len(".hscene")) + ".hscene")
        proc = run_cli("cook", src, "-o", out, "-q")
        assert proc.returncode == 0, proc.stderr
        with runtime.open(out) as s:
            assert s.triangle_count == 2
    too_long = tmp_path / ("n" * (longest + 1))
    proc = run_cli("cook", src, "-o", too_long)
    assert proc.returncode == 1 and "E_IO" in proc.stderr and "Traceback" not in proc.stderr
    assert not leftover_temporaries(tmp_path)


@pytest.mark.parametrize("kind", ["fifo", "dev_zero", "symlink_loop"])
def test_a_build_manifest_that_is_not_a_regular_file_is_a_usage_error(tmp_path: Path,
                                                                      kind: str) -> None:
    SPECIAL_ENTRIES[kind](tmp_path / "assets.toml")
    proc = run_cli("build", "--manifest", tmp_path / "assets.toml")
    assert proc.returncode == 2 and "assets.toml" in proc.stderr, proc.stderr


@pytest.mark.parametrize("part", ["*.json", "*.hscene"])
@pytest.mark.parametrize("kind", ["fifo", "dev_zero", "directory"])
def test_a_cook_cache_entry_that_is_not_a_regular_file_is_a_miss(tmp_path: Path, part: str,
                                                                 kind: str) -> None:
    """A cache folder is read like any user path: a FIFO or device in it is not waited on."""
    src = write_quad(tmp_path / "asset")
    out = tmp_path / "out.hscene"
    args = ("cook", src, "-o", out, "-q", "--cache-dir", tmp_path / "cache")
    assert run_cli(*args).returncode == 0
    (entry,) = (tmp_path / "cache").rglob(part)
    entry.unlink()
    SPECIAL_ENTRIES[kind](entry)
    out.unlink()
    proc = run_cli(*args)
    assert proc.returncode == 0, proc.stderr
    assert out.read_bytes() == cook(src, None)[0]


def test_temporaries_of_dead_writers_are_removed_and_live_ones_kept(tmp_path: Path) -> None:
    """A killed worker cannot remove the temporary it was writing; its pool's parent can, by the
    pid in the name, without touching what a live writer (this process) is writing."""
    dead = 2 ** 22 + 12345  # above the default pid_max: never a live process here
    ours = tmp_path / f"{files.temp_prefix()}abcd1234{files.TEMP_SUFFIX}"
    left = tmp_path / f"{files.temp_prefix(dead)}abcd1234{files.TEMP_SUFFIX}"
    other = tmp_path / f"{files.temp_prefix(dead)}x.hscene"
    for p in (ours, left, other):
        p.write_bytes(b"partial")
    assert files.remove_temporaries(tmp_path, {dead}) == 1
    assert ours.exists() and other.exists() and not left.exists()
