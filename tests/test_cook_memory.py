"""Peak resident memory of a cook against the size of the file it writes, and the estimate that
`--max-memory` charges against that peak.

The bound is a fixed allowance (the interpreter, numpy, numba and the compiled kernels: the peak
of a cook whose file is a few hundred KB, measured here in the same way and with the same
tangent option) plus a multiple of the output, near the goal of `TARGET_FACTOR` with or without
generated tangents.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.bench_tangents import mirrored_torus, write_torus_glb
from cooker.accessors import AccessorReader
from cooker.gltf_io import Limits, load
from cooker.ingest import charge_plan
from cooker.scene_graph import traverse
from tests.support.gltf import GltfBuilder
from tests.support.peak_memory import cook_measured

TARGET_FACTOR = 4
TANGENT_FACTOR = TARGET_FACTOR
"""Peak above the fixed allowance, in multiples of the output, of a cook generating MikkTSpace
tangents, at 1M triangles: ~4.1x, 3.7x at 4M and 16M (4.4x while the corners stayed int64 and
MikkTSpace and the tangent stage each widened a copy of them; 6.5x while the tangent stage
read per-corner copies of the positions, normals and uvs, and the corners' grouping key held
the source vertex's id in a column of its own; ~27x before the cook stopped building a 56-byte
record per corner and copying the geometry four times on the way to the file)."""
NO_TANGENT_FACTOR = 5
"""The same for a cook that generates no tangent, at 1M triangles: ~4.6x (7.8x while the asset's
bytes and every decoded accessor were held to the end of the cook)."""
MANY_PRIMITIVES_FACTOR = 3
"""The same for a cook of eight 250k-triangle primitives without tangents: ~2.1x, because each
primitive's arrays go as it is cooked (4.2x while every decoded primitive, its accessors and
the asset's bytes were held to the end)."""
NOISE_BYTES = 24 << 20
"""Allocator and page-granularity slack between two processes doing the same imports."""
OPTIONS = {"always": ("always", "mikktspace"), "never": ("never", "mikktspace"),
           "fast": ("always", "fast")}
"""A measured cook's name: its --tangents and --tangent-method."""


@pytest.fixture(scope="module")
def fixed_allowance(tmp_path_factory: pytest.TempPathFactory) -> dict[str, int]:
    """Peak of a 10k-triangle cook per `OPTIONS` entry: every library the big cook loads (the
    tangent methods bring numba's kernels)."""
    folder = tmp_path_factory.mktemp("small")
    src = write_torus_glb(folder / "small.glb", mirrored_torus(10_000))
    out = {}
    for name, (tangents, method) in OPTIONS.items():
        run, report = cook_measured(src, folder / "small.hscene", tangents, method=method)
        assert report["file_bytes"] < 1 << 20
        out[name] = run.peak_bytes
    return out


def _excess(tmp_path: Path, torus: tuple, name: str, allowance: dict[str, int]
            ) -> tuple[int, int, Path]:
    """(peak above the fixed allowance, file bytes, source) of one measured cook, `OPTIONS`
    entry `name`."""
    src = write_torus_glb(tmp_path / "torus.glb", torus)
    tangents, method = OPTIONS[name]
    run, report = cook_measured(src, tmp_path / "torus.hscene", tangents, method=method)
    out = report["file_bytes"]
    assert out == (tmp_path / "torus.hscene").stat().st_size
    return run.peak_bytes - allowance[name], out, src


def _assert_within(excess: int, out: int, factor: int) -> None:
    assert excess <= factor * out + NOISE_BYTES, (
        f"peak = allowance + {excess / out:.1f}x the {out >> 20} MiB file (bound {factor}x, "
        f"goal {TARGET_FACTOR}x)")


def test_generated_tangent_cook_peaks_near_four_times_its_output(
        tmp_path: Path, fixed_allowance: dict[str, int]) -> None:
    excess, out, _ = _excess(tmp_path, mirrored_torus(1_000_000), "always", fixed_allowance)
    _assert_within(excess, out, TANGENT_FACTOR)
    assert fixed_allowance["always"] <= 256 << 20, (
        f"fixed allowance {fixed_allowance['always'] >> 20} MiB")


def test_fast_method_tangent_cook_peaks_within_four_times_its_output(
        tmp_path: Path, fixed_allowance: dict[str, int]) -> None:
    """Measured ~3.3x at 1M triangles (~25x while the method gathered the corners' attributes
    and held whole-mesh float64 copies of them and of its result)."""
    excess, out, _ = _excess(tmp_path, mirrored_torus(1_000_000), "fast", fixed_allowance)
    _assert_within(excess, out, TARGET_FACTOR)


def test_cook_without_generated_tangents_peaks_near_four_times_its_output(
        tmp_path: Path, fixed_allowance: dict[str, int]) -> None:
    """The stages outside MikkTSpace: decode, vertices, weld, order, tables and the file."""
    excess, out, _ = _excess(tmp_path, mirrored_torus(1_000_000), "never", fixed_allowance)
    _assert_within(excess, out, NO_TANGENT_FACTOR)


def test_cook_of_many_primitives_frees_each_one_when_it_is_cooked(
        tmp_path: Path, fixed_allowance: dict[str, int]) -> None:
    g = GltfBuilder()
    pos, nrm, uv, tris = mirrored_torus(250_000)
    g.node(mesh=g.mesh([g.primitive(pos + np.float32(3 * k), tris, normals=nrm, uv0=uv)
                        for k in range(8)]))
    src = g.write_glb(tmp_path / "tori.glb")
    run, report = cook_measured(src, tmp_path / "tori.hscene", "never")
    _assert_within(run.peak_bytes - fixed_allowance["never"], report["file_bytes"],
                   MANY_PRIMITIVES_FACTOR)


def _estimate(source: Path, tangents: str, method: str = "mikktspace") -> int:
    """What a default cook of `source` charges to `--max-memory` before decoding anything: the
    file, the JSON parse, the buffers, the placements and every primitive's planned cook."""
    doc = load(source, Limits(max_memory=1 << 50))
    reader = AccessorReader(doc)
    traverse(doc, reader, None)
    charge_plan(doc, reader, unweld_all=tangents == "always", tangents=tangents,
                tangent_method=method)
    assert doc.budget is not None
    return doc.budget.used


def _soup(torus: tuple) -> tuple:
    """The torus with a vertex per corner: the per-vertex terms of the estimate at their worst."""
    pos, nrm, uv, tris = torus
    t = tris.reshape(-1)
    return pos[t], nrm[t], uv[t], np.arange(t.size, dtype=np.uint32).reshape(-1, 3)


@pytest.mark.parametrize(("triangles", "shape", "name"), [
    (200_000, "indexed", "always"), (200_000, "soup", "always"), (1_000_000, "indexed", "never"),
    (200_000, "soup", "fast"),
])
def test_memory_estimate_is_never_below_the_measured_peak(
        tmp_path: Path, fixed_allowance: dict[str, int], triangles: int, shape: str,
        name: str) -> None:
    torus = mirrored_torus(triangles)
    excess, _, src = _excess(tmp_path, _soup(torus) if shape == "soup" else torus, name,
                             fixed_allowance)
    estimate = _estimate(src, *OPTIONS[name])
    assert estimate >= excess, f"estimate {estimate >> 20} MiB < measured {excess >> 20} MiB"


def test_default_memory_budget_admits_a_4m_triangle_tangent_cook(tmp_path: Path) -> None:
    """Measured: ~0.8 GiB resident for a 153 MiB file (~2.0 GiB before the tangent stage read
    the source vertices through the corners); the estimate once came to 2x that 2.0 GiB, over
    the default 4 GiB."""
    src = write_torus_glb(tmp_path / "torus.glb", mirrored_torus(4_000_000))
    assert _estimate(src, "always") <= Limits().max_memory


def test_default_memory_budget_admits_a_16m_triangle_tangent_cook(tmp_path: Path) -> None:
    """The 16M-triangle torus's declared counts (accessors without data: nothing to write or
    decode) plus its 448 MB of buffers, which a real file charges once: measured ~2.4 GiB
    resident for a 611 MiB file; the estimate came to 11 GiB while it charged 220 bytes a
    corner over source normals."""
    vertices, triangles = 8_000_000, 16_000_000
    acc = [{"componentType": 5126, "count": vertices, "type": t} for t in ("VEC3", "VEC3", "VEC2")]
    acc[0].update(min=[0.0] * 3, max=[0.0] * 3)
    acc.append({"componentType": 5125, "count": 3 * triangles, "type": "SCALAR"})
    g = GltfBuilder()
    g.doc.update(accessors=acc, images=[{"uri": "n.png"}], textures=[{"source": 0}],
                 materials=[{"normalTexture": {"index": 0}}],
                 meshes=[{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1,
                                                         "TEXCOORD_0": 2},
                                          "indices": 3, "material": 0}]}])
    g.node(mesh=0)
    buffers = vertices * 32 + triangles * 12
    assert _estimate(g.write(tmp_path / "counts.gltf"), "always") + buffers <= \
        Limits().max_memory


def test_memory_probe_sees_the_peak_of_the_cook_process_not_its_own(tmp_path: Path) -> None:
    """A stage peak is the cook's own: the wrapper's peak is not mixed in, and the last
    stage's reading is the process's peak (what RUSAGE_CHILDREN reports) to the page."""
    src = write_torus_glb(tmp_path / "t.glb", mirrored_torus(20_000))
    run, report = cook_measured(src, tmp_path / "t.hscene")
    peaks = report["peak_bytes"]
    assert list(peaks.values()) == sorted(peaks.values())  # ru_maxrss never decreases
    assert abs(run.peak_bytes - peaks["write"]) <= 8 << 20
