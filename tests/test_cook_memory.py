"""Peak resident memory of a cook against the size of the file it writes.

The bound is a fixed allowance (the interpreter, numpy, numba and the compiled kernels: the peak
of a cook whose file is a few hundred KB, measured here in the same way) plus a multiple of the
output. The factor is the one the cook meets today with room for noise; the streaming goal is
`TARGET_FACTOR` (the remaining gap is the MikkTSpace stage's own per-corner working set).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.bench_tangents import mirrored_torus, write_torus_glb
from tests.support.peak_memory import cook_measured

GUARD_FACTOR = 16
"""Peak above the fixed allowance, in multiples of the output: today ~12.5x at 200k triangles
(it was ~27x before the cook stopped building a 56-byte record per corner and copying the
geometry four times on the way to the file)."""
TARGET_FACTOR = 4
NOISE_BYTES = 24 << 20
"""Allocator and page-granularity slack between two processes doing the same imports."""


@pytest.fixture(scope="module")
def fixed_allowance(tmp_path_factory: pytest.TempPathFactory) -> int:
    """Peak of a 10k-triangle cook with generated tangents: every library the big cook loads."""
    folder = tmp_path_factory.mktemp("small")
    src = write_torus_glb(folder / "small.glb", mirrored_torus(10_000))
    run, report = cook_measured(src, folder / "small.hscene")
    assert report["file_bytes"] < 1 << 20
    return run.peak_bytes


def test_generated_tangent_cook_peak_stays_within_a_multiple_of_its_output(
        tmp_path: Path, fixed_allowance: int) -> None:
    src = write_torus_glb(tmp_path / "torus.glb", mirrored_torus(200_000))
    run, report = cook_measured(src, tmp_path / "torus.hscene")
    out = report["file_bytes"]
    assert out == (tmp_path / "torus.hscene").stat().st_size
    excess = run.peak_bytes - fixed_allowance
    assert excess <= GUARD_FACTOR * out + NOISE_BYTES, (
        f"peak {run.peak_bytes >> 20} MiB = allowance {fixed_allowance >> 20} MiB + "
        f"{excess / out:.1f}x the {out >> 20} MiB file (guard {GUARD_FACTOR}x, "
        f"goal {TARGET_FACTOR}x)")
    assert fixed_allowance <= 256 << 20, f"fixed allowance {fixed_allowance >> 20} MiB"


def test_memory_probe_sees_the_peak_of_the_cook_process_not_its_own(tmp_path: Path) -> None:
    """A stage peak is the cook's own: the wrapper's peak is not mixed in, and the last
    stage's reading is the process's peak (what RUSAGE_CHILDREN reports) to the page."""
    src = write_torus_glb(tmp_path / "t.glb", mirrored_torus(20_000))
    run, report = cook_measured(src, tmp_path / "t.hscene")
    peaks = report["peak_bytes"]
    assert list(peaks.values()) == sorted(peaks.values())  # ru_maxrss never decreases
    assert abs(run.peak_bytes - peaks["write"]) <= 8 << 20
