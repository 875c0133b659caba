"""Amplification: small files that declare huge work are refused fast, coded, in bounded memory.

Each case runs the CLI in a child process under a ~1.5 GB address-space cap and a timeout
(`tests.support.hostile.run_bounded`): a blow-up fails the test instead of swapping. The cases
run under `--max-memory 1G` (a budget the cap can honour: whatever the budget admits must fit
under the cap) and the issue's own examples under the default 4 GiB too. Every refusal must be
E_LIMIT (exit 1) naming the object, from a process whose peak resident memory stays far below
the cap, within seconds. The estimates are also checked from the other side: a cook that fits
a budget stays under it in practice.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cooker.cook import CookOptions, cook
from cooker.errors import Code, CookError
from cooker.gltf_io import Limits, json_parse_bytes
from tests.support import hostile
from tests.support.gltf import GltfBuilder
from tests.support.meshes import plane_grid

PEAK_LIMIT = 400 << 20  # the interpreter and its imports take ~75 MB; a refusal adds little
SECONDS = 30.0


def _refused(path: Path, *extra: str, pointer: str | None = None, command: str = "cook",
             budget: str | None = "1G") -> hostile.BoundedRun:
    args = [command, str(path), *extra, *(["--max-memory", budget] if budget else [])]
    if command == "cook":
        args += ["-o", str(path.with_suffix(".hscene"))]
    run = hostile.run_bounded(args, timeout=SECONDS)
    out = run.stderr + run.stdout
    assert run.returncode == 1, out
    assert "E_LIMIT" in out and "Traceback" not in out, out
    if pointer is not None:
        assert pointer in out, out
    assert run.peak_rss_bytes < PEAK_LIMIT, (run.peak_rss_bytes >> 20, out)
    assert not path.with_suffix(".hscene").exists()
    return run


CASES = {
    # a 2^26-element POSITION with no bufferView: zeros by the spec, 15 GB before the budget
    "zero_filled_positions": (hostile.zero_filled_positions(), "/meshes/0/primitives/0"),
    # 256 nodes x one 2^18-copy instancing accessor = 2^26 instances
    "shared_instancing": (hostile.shared_instancing(), "/nodes/"),
    # one 2^20-vertex accessor reused by 1000 primitives: decoded once, cooked 1000 times
    "many_primitives_one_accessor": (hostile.many_primitives_one_accessor(),
                                     "/meshes/0/primitives/"),
    # 2^25 strip and fan indices over 3 vertices: 2^25 triangles
    "triangle_strip": (hostile.expanding_indices(5), "/meshes/0/primitives/0"),
    "triangle_fan": (hostile.expanding_indices(6), "/meshes/0/primitives/0"),
    # no NORMAL: flat normals unweld to 3 corners per triangle
    "flat_normal_corners": (hostile.expanding_indices(4, 1 << 24, normals=False),
                            "/meshes/0/primitives/0"),
    # a normal map without tangents: MikkTSpace temporaries per corner (~50 bytes each over
    # source normals: 2^25 corners declare 1.6 GB)
    "tangent_generation": (hostile.expanding_indices(4, 1 << 25, normal_texture=True),
                           "/meshes/0/primitives/0"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_declared_work_past_the_budget_is_refused_fast_in_bounded_memory(
        tmp_path: Path, name: str) -> None:
    doc, pointer = CASES[name]
    path = hostile.write(tmp_path / f"{name}.gltf", doc)
    assert path.stat().st_size < 40_000  # small files, each declaring gigabytes of work
    _refused(path, pointer=pointer)


@pytest.mark.parametrize("name", ["zero_filled_positions", "shared_instancing"])
def test_the_issues_examples_are_refused_under_the_default_budget(tmp_path: Path,
                                                                   name: str) -> None:
    path = hostile.write(tmp_path / f"{name}.gltf", CASES[name][0])
    _refused(path, pointer=CASES[name][1], budget=None)


@pytest.mark.parametrize("name", sorted(CASES))
def test_validate_refuses_the_same_work_with_a_finding(tmp_path: Path, name: str) -> None:
    path = hostile.write(tmp_path / f"{name}.gltf", CASES[name][0])
    _refused(path, command="validate")


def test_ten_million_empty_nodes_are_refused_before_the_json_is_parsed(tmp_path: Path) -> None:
    path = hostile.write(tmp_path / "nodes.gltf", hostile.empty_objects_text("nodes", 10**7))
    run = _refused(path, pointer="parsing the JSON", budget=None)
    assert run.seconds < SECONDS


def test_a_file_larger_than_the_budget_is_not_read(tmp_path: Path) -> None:
    path = hostile.write(tmp_path / "big.gltf", hostile.empty_objects_text("scenes", 2 * 10**6))
    _refused(path, budget="4M")


def test_array_sizes_are_checked_before_records_are_built(tmp_path: Path) -> None:
    """Under a budget large enough to parse, the count limits still refuse before records."""
    path = hostile.write(tmp_path / "meshes.gltf", hostile.empty_objects_text("materials", 5000))
    with pytest.raises(CookError) as exc:
        cook(path, None, CookOptions(limits=Limits(max_objects=4096)))
    assert exc.value.code == Code.LIMIT and exc.value.pointer == "/materials"


def test_the_json_estimate_bounds_what_parsing_takes() -> None:
    """The estimate must not undercount the constructs that cost the most per byte."""
    import tracemalloc

    from pygltflib import GLTF2

    from cooker.gltf_io import _build

    for body in (b'{}', b'{"name":"n1","translation":[1.5,2.5,3.5],"children":[1]}', b'[]',
                 b'1.5', b'{"a":{"b":{}}}'):
        key = b"nodes" if body.startswith(b"{") else b"extensionsUsed"
        text = b'{"asset":{"version":"2.0"},"' + key + b'":[' + b",".join([body] * 20000) + b"]}"
        tracemalloc.start()
        obj = json.loads(text)
        if key == b"nodes":
            obj["extensionsUsed"] = []
            _build(GLTF2, obj, "")
        used = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert used <= json_parse_bytes(text), (body, used, json_parse_bytes(text))


INTERPRETER_ALLOWANCE = 200 << 20


@pytest.mark.parametrize("tangents", ["auto", "always"])
def test_a_cook_within_the_budget_is_accepted_and_stays_under_it(tmp_path: Path,
                                                                   tangents: str) -> None:
    """The other side of the estimates: a 2*10^5-triangle mesh fits a 256 MiB budget."""
    pos, tri = plane_grid(300)
    b = GltfBuilder()
    b.node(mesh=b.mesh([b.primitive(pos.astype(np.float32), tri.reshape(-1),
                                    uv0=pos[:, :2].astype(np.float32))]))
    path = b.write(tmp_path / "grid.gltf")
    run = hostile.run_bounded(["cook", str(path), "-o", str(tmp_path / "grid.hscene"),
                               "--max-memory", "256M", "--tangents", tangents, "--no-cache"],
                              timeout=120)
    assert run.returncode == 0, run.stderr
    # The budget covers the cook's arrays, not the interpreter: 200 MiB is the fixed allowance for
    # Python, numpy, scipy and the compiled tangent kernels (numba and llvmlite alone are ~100 MiB).
    assert run.peak_rss_bytes < (256 << 20) + INTERPRETER_ALLOWANCE, run.peak_rss_bytes >> 20


def test_the_budget_option_is_a_usage_error_when_malformed(tmp_path: Path) -> None:
    from cooker.cli import main

    path = hostile.write(tmp_path / "z.gltf", hostile.zero_filled_positions(3))
    for bad in ("4", "lots", "-1G"):
        assert main(["cook", str(path), "-o", str(tmp_path / "o.hscene"),
                     "--max-memory", bad]) == 2
    assert main(["validate", str(path), "--max-memory", "64M"]) in (0, 1)
