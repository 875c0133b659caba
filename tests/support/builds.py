"""Source trees for the batch-build tests and benchmarks, and a job runner that kills its worker.

Why here: the build tests, the make/ninja tests and `benchmarks/bench_build.py` cook the same
kind of tree (assets in nested folders, each beside its own buffer), and the crash runner must
be importable by name from a worker process, which a test module's function is not.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from .gltf import write_quad


def asset_tree(root: Path, count: int = 6) -> list[Path]:
    """`count` small, distinct assets under `root`: `set{k}/a{i}/a{i}.gltf` with `quad.bin`.

    Grids of different sizes, so every output differs; two levels of folders, so the mirrored
    output tree is visible.
    """
    out = []
    for i in range(count):
        folder = root / f"set{i % 2}" / f"a{i}"
        out.append(write_quad(folder, name=f"a{i}.gltf", n=i + 1))
    return out


def crash_or_run(job: Any, cache_dir: str | None) -> Any:
    """`run_job`, except that a job whose name contains "crash" kills its process at once
    (as a segfault or the OOM killer would): the executor must report it and finish the rest."""
    from cooker.build import run_job

    if "crash" in job.name:
        os._exit(17)
    return run_job(job, cache_dir)


def tree_bytes(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` by its '/'-separated relative path (outputs to compare)."""
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def without_times(report: dict[str, Any]) -> dict[str, Any]:
    """A JSON build report with its times removed: what equal builds must agree on."""
    summary = {k: v for k, v in report["summary"].items() if k != "seconds"}
    assets = [{k: v for k, v in a.items() if k != "seconds"} for a in report["assets"]]
    return {"summary": summary, "assets": assets}
