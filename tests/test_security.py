"""Bad input cannot escape, exhaust or corrupt: URIs, limits, node graphs, cooked-file integrity,
and outputs that survive a SIGKILL or a failed cook.

Self-contained: every asset is written here (`tests.support.gltf`'s quad grid with normals, in
an external or embedded buffer), so these run without the shared corpus.
"""

from __future__ import annotations

import base64
import json
import multiprocessing as mp
import os
import random
import signal
import statistics
import time
from pathlib import Path
from typing import Any

import pytest

import runtime
from cooker.cli import main as cli_main
from cooker.cook import CookOptions, cook
from cooker.errors import Code, CookError
from cooker.gltf_io import Limits, load
from runtime.files import write_atomic
from tests.support.files import leftover_temporaries
from tests.support.gltf import glb_bytes, quad_buffer, quad_gltf, write_gltf, write_quad


def cook_error(path: Path, limits: Limits | None = None) -> CookError:
    with pytest.raises(CookError) as exc:
        cook(path, None, CookOptions(limits=limits or Limits()))
    return exc.value


# --------------------------------------------------------------------------- URIs


@pytest.mark.parametrize("uri", ["/etc/passwd", "../quad.bin", "sub/../../quad.bin",
                                 "..%2Fquad.bin", "file:///etc/passwd", "C:/quad.bin",
                                 "\\\\server\\share\\quad.bin", "quad.bin\x00.txt"])
def test_uris_that_leave_the_asset_folder_are_refused(tmp_path: Path, uri: str) -> None:
    (tmp_path / "quad.bin").write_bytes(quad_buffer()[0])  # a real target one level up
    path = write_quad(tmp_path / "asset", uri)
    assert cook_error(path).code == Code.URI_ESCAPE


def test_a_symlink_out_of_the_asset_folder_is_refused(tmp_path: Path) -> None:
    outside = tmp_path / "outside.bin"
    outside.write_bytes(quad_buffer()[0])
    path = write_quad(tmp_path / "asset", "link.bin")
    (tmp_path / "asset" / "link.bin").symlink_to(outside)
    err = cook_error(path)
    assert err.code == Code.URI_ESCAPE and err.pointer == "/buffers/0/uri"


def test_relative_uris_that_stay_inside_are_read(tmp_path: Path) -> None:
    path = write_quad(tmp_path / "asset", "sub/../quad.bin")
    (tmp_path / "asset" / "sub").mkdir()
    data, _ = cook(path, None)
    assert len(data) > 0
    inside_link = write_quad(tmp_path / "asset2", "alias.bin")
    (tmp_path / "asset2" / "alias.bin").symlink_to(tmp_path / "asset2" / "quad.bin")
    assert len(cook(inside_link, None)[0]) == len(data)


# --------------------------------------------------------------------------- limits


def test_data_uri_larger_than_the_limit_is_refused_before_decoding(tmp_path: Path) -> None:
    g, data = quad_gltf(None)
    g["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(
        data).decode()
    path = tmp_path / "embedded.gltf"
    path.write_text(json.dumps(g))
    assert len(cook(path, None)[0]) > 0
    err = cook_error(path, Limits(max_data_uri_bytes=len(data) // 2))
    assert err.code == Code.LIMIT and err.pointer == "/buffers/0/uri"


def test_data_uri_longer_than_byte_length_is_refused(tmp_path: Path) -> None:
    g, data = quad_gltf(None)
    payload = base64.b64encode(data * 64).decode()  # 64x what byteLength declares
    g["buffers"][0]["uri"] = "data:application/octet-stream;base64," + payload
    path = tmp_path / "padded.gltf"
    path.write_text(json.dumps(g))
    assert cook_error(path).code == Code.LIMIT


def test_buffer_byte_length_over_the_limit_is_refused_before_reading(tmp_path: Path) -> None:
    g, data = quad_gltf()
    g["buffers"][0]["byteLength"] = 1 << 40  # a terabyte, declared
    path = write_gltf(tmp_path, g, data, "huge.gltf")
    err = cook_error(path)
    assert err.code == Code.LIMIT and err.pointer == "/buffers/0/byteLength"


def test_declared_sizes_larger_than_the_data_are_refused(tmp_path: Path) -> None:
    g, data = quad_gltf()
    for acc in g["accessors"][:2]:
        acc["count"] = 1 << 25  # under the element limit, far over the view
    path = write_gltf(tmp_path, g, data, "count.gltf")
    err = cook_error(path)
    assert err.code == Code.BUFFER_BOUNDS and err.pointer == "/accessors/0"


def test_glb_chunk_length_past_the_file_end_is_refused(tmp_path: Path) -> None:
    g, data = quad_gltf(None)
    path = tmp_path / "bad.glb"
    path.write_bytes(glb_bytes(g, data, bin_chunk_length=len(data) + 1024))
    assert cook_error(path).code == Code.GLB_INVALID


def test_file_size_limit(tmp_path: Path) -> None:
    path = write_quad(tmp_path)
    assert cook_error(path, Limits(max_file_bytes=16)).code == Code.LIMIT


def test_accessor_count_limit_and_the_flag_that_raises_it(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    path = write_quad(tmp_path, n=4)  # 25 vertices, 96 indices
    err = cook_error(path, Limits(max_accessor_elements=24))
    assert err.code == Code.LIMIT and err.pointer.endswith("/count")
    out = tmp_path / "out.hscene"
    assert cli_main(["cook", str(path), "-o", str(out), "--max-elements", "24", "-q"]) == 1
    assert "E_LIMIT" in capsys.readouterr().err and not out.exists()
    assert cli_main(["cook", str(path), "-o", str(out), "--max-elements", "96", "-q"]) == 0
    assert out.exists()
    assert cli_main(["validate", str(path), "--max-elements", "24"]) == 1
    assert cli_main(["validate", str(path), "--max-elements", "96"]) == 0


def test_zero_filled_accessor_is_bounded_by_the_element_limit(tmp_path: Path) -> None:
    """No bufferView means zeros of `count` elements: the limit is what bounds the allocation."""
    g, data = quad_gltf()
    for acc in g["accessors"][:2]:
        del acc["bufferView"]
        acc["count"] = 1 << 30
    path = write_gltf(tmp_path, g, data, "zeros.gltf")
    err = cook_error(path)
    assert err.code == Code.LIMIT and err.pointer == "/accessors/0/count"


# --------------------------------------------------------------------------- node graphs


@pytest.mark.parametrize("nodes,code", [
    ([{"children": [1]}, {"children": [0], "mesh": 0}], Code.NODE_GRAPH),  # cycle
    ([{"children": [0], "mesh": 0}], Code.NODE_GRAPH),  # self loop
    ([{"children": [1, 2]}, {"mesh": 0, "children": [2]}, {"mesh": 0}], Code.NODE_GRAPH),
    ([{"children": [5]}], Code.REFERENCE),
])
def test_node_cycles_and_shared_children_are_refused(tmp_path: Path, nodes: list,
                                                     code: Code) -> None:
    path = write_quad(tmp_path, nodes=nodes)
    assert cook_error(path).code == code


def test_a_deep_node_chain_does_not_recurse(tmp_path: Path) -> None:
    depth = 20_000  # far past Python's recursion limit
    nodes: list[dict[str, Any]] = [{"children": [i + 1]} for i in range(depth - 1)]
    nodes.append({"mesh": 0, "translation": [1.0, 0.0, 0.0]})
    path = write_quad(tmp_path, nodes=nodes)
    data, report = cook(path, None)
    assert report.stats["traverse"]["nodes_visited"] == depth


def test_deeply_nested_json_is_a_coded_error(tmp_path: Path) -> None:
    path = tmp_path / "nested.gltf"
    path.write_text('{"asset": {"version": "2.0"}, "extras": ' + "[" * 200_000
                    + "]" * 200_000 + "}")
    assert cook_error(path).code == Code.JSON_INVALID


# --------------------------------------------------------------------------- cooked files


def _flip_all_bits(data: bytes, folder: Path) -> tuple[int, list[int]]:
    """Open every single-bit corruption of `data`; return (cases, bit positions undetected)."""
    path = folder / "flip.hscene"
    buf = bytearray(data)
    missed = []
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
        for byte in range(len(buf)):
            orig = buf[byte]
            for bit in range(8):
                os.pwrite(fd, bytes([orig ^ (1 << bit)]), byte)
                try:
                    runtime.open(path).close()
                except runtime.SceneFormatError:
                    pass
                else:
                    missed.append(byte * 8 + bit)
            os.pwrite(fd, bytes([orig]), byte)
    finally:
        os.close(fd)
    return len(buf) * 8, missed


@pytest.mark.slow
def test_every_single_bit_flip_of_a_cooked_file_is_detected(tmp_path: Path) -> None:
    """Exhaustive, not sampled: header, section table, padding, every section's bytes."""
    data, _ = cook(write_quad(tmp_path / "src"), None)
    with runtime.open(_write(tmp_path / "ok.hscene", data)) as s:
        assert s.triangle_count == 2
    t0 = time.perf_counter()
    cases, missed = _flip_all_bits(data, tmp_path)
    seconds = time.perf_counter() - t0
    print(f"{cases} single-bit corruptions of a {len(data)}-byte file in {seconds:.1f} s: "
          f"{cases - len(missed)} detected")
    assert cases == len(data) * 8 and missed == []


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def test_checksum_verification_cost_is_a_measured_fraction_of_open(tmp_path: Path) -> None:
    """Data bytes are protected only by the CRC pass; structure is checked either way."""
    data, _ = cook(write_quad(tmp_path / "src", n=300), None)  # 180k triangles, ~7 MB
    path = _write(tmp_path / "big.hscene", data)

    def best(verify: bool) -> float:
        times = []
        for _ in range(7):
            t0 = time.perf_counter()
            runtime.open(path, verify_checksums=verify).close()
            times.append(time.perf_counter() - t0)
        return statistics.median(times)

    t_verify, t_plain = best(True), best(False)
    fraction = max(t_verify - t_plain, 0.0) / t_verify
    print(f"open {len(data) / 1e6:.1f} MB: {t_verify * 1e3:.2f} ms with CRCs, "
          f"{t_plain * 1e3:.2f} ms without; verification is {fraction:.0%} of open")
    assert t_verify > 0 and 0.0 <= fraction < 1.0
    with runtime.open(path) as s:  # the flip below lands in vertex data, not structure
        vert = s.sections[0]
        at = int(vert["offset"]) + 5
    flipped = bytearray(data)
    flipped[at] ^= 0x01
    _write(path, bytes(flipped))
    runtime.open(path, verify_checksums=False).close()  # structure alone cannot see it
    with pytest.raises(runtime.SceneFormatError, match="checksum"):
        runtime.open(path)


# --------------------------------------------------------------------------- nothing lost


def _cook_forever(sources: list[str], out: str, ready: Any) -> None:
    k = 0
    while True:
        cook(sources[k % 2], out)
        if k == 1:
            ready.set()
        k += 1


def _write_forever(payloads: list[bytes], out: str, ready: Any) -> None:
    k = 0
    while True:
        write_atomic(out, payloads[k % 2])
        if k == 1:
            ready.set()
        k += 1


def _kill_trials(target: Any, args: tuple, out: Path, allowed: set[bytes], trials: int,
                 rng: random.Random, window: float) -> int:
    ctx = mp.get_context("fork")
    partial = 0
    for _ in range(trials):
        ready = ctx.Event()
        proc = ctx.Process(target=target, args=(*args, ready), daemon=True)
        proc.start()
        assert ready.wait(30), "child never finished two writes"
        time.sleep(rng.uniform(0.0, window))
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(10)
        assert proc.exitcode == -signal.SIGKILL
        if out.read_bytes() not in allowed:
            partial += 1
    return partial


@pytest.mark.slow
def test_sigkill_at_random_moments_leaves_a_whole_output(tmp_path: Path) -> None:
    """A killed cook leaves the previous output or the complete new one, never a partial file.

    Two loops: the real cook alternating two sources into one output, and write_atomic alone
    with 16 MiB payloads, so that many kills land in the middle of a write."""
    rng = random.Random(6)
    a = write_quad(tmp_path / "a", n=2)
    b = write_quad(tmp_path / "b", n=40)
    out = tmp_path / "out" / "scene.hscene"
    whole = {bytes(cook(a, None)[0]), bytes(cook(b, None)[0])}
    bad = _kill_trials(_cook_forever, ([str(a), str(b)], str(out)), out, whole, 20, rng, 0.15)
    assert bad == 0
    with runtime.open(out):
        pass
    payloads = [bytes([1]) * (16 << 20), bytes([2]) * ((16 << 20) + 4096)]
    big = tmp_path / "big" / "blob"
    bad = _kill_trials(_write_forever, (payloads, str(big)), big, set(payloads), 12, rng, 0.3)
    assert bad == 0
    leftovers = leftover_temporaries(big.parent)
    print(f"SIGKILL: 32 trials, whole outputs every time; {len(leftovers)} temp files left "
          "behind by killed writes (a kill cannot clean up)")


def test_a_failed_cook_keeps_the_existing_output(tmp_path: Path) -> None:
    good = write_quad(tmp_path / "good")
    out = tmp_path / "out.hscene"
    assert cli_main(["cook", str(good), "-o", str(out), "-q"]) == 0
    before = out.read_bytes()
    bad = write_quad(tmp_path / "bad", nodes=[{"children": [0], "mesh": 0}])
    assert cli_main(["cook", str(bad), "-o", str(out), "-q"]) == 1
    with pytest.raises(CookError):
        cook(bad, out)
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad", "good", "out.hscene"]


def test_load_reads_only_declared_buffer_bytes(tmp_path: Path) -> None:
    """A buffer file longer than byteLength is read up to byteLength (no unbounded read)."""
    path = write_quad(tmp_path)
    with (tmp_path / "quad.bin").open("ab") as f:
        f.write(b"\0" * (1 << 20))
    doc = load(path)
    assert len(doc.buffers[0]) == quad_buffer()[0].__len__()
