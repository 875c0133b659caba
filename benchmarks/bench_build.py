"""Batch builds over the public corpus, as a pipeline runs them, against per-file tool loops.

Measured in one run, each as a new user would (wall time of the whole command, start-up
included): a cold `build` with `--jobs 1` and with every `--jobs` up to the cores (the scaling
chart), a warm `build` where every asset is a cache hit, ninja over `build --ninja` (cold, and
the no-op run), a loop of one `himalaya-cook cook` process per file, and per-file loops of
`gltfpack -noq -gt` and `gltf-transform tangents` (npm packages installed into
build/npm when absent; their columns are left out when npm cannot install them), and the cold
build on a Dask `LocalCluster` of 2 worker processes (`build --scheduler`) against the local
`--jobs 2` (wall times; Dask's first build also pays the workers' first import of the cooker,
its second does not), with each executor's overhead per task: in process, on small synthetic
assets, the slope of (wall - cook time / 2 workers) over two build sizes, and the fixed cost
of a build (the pool's or the cluster check's start). The workload
is the cookable corpus (every positive, uncompressed main file), or synthetic assets without it.
Targets (issue 13): cold `--jobs 1` <= 0.5x the gltfpack loop, warm <= 1 s, ninja no-op <= 0.2 s.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import save_chart
from tests.support.builds import asset_tree
from tests.support.gltf_reference import compressed
from tests.support.paths import CORPUS_DIR, REPO_ROOT

NPM_DIR = REPO_ROOT / "build" / "npm"
COOK = [sys.executable, "-m", "cooker.cli"]


def _sources(work: Path, quick: bool) -> tuple[list[Path], str]:
    manifest = CORPUS_DIR / "manifest.json"
    if manifest.is_file():
        entries = json.loads(manifest.read_text(encoding="utf-8"))
        files = sorted(CORPUS_DIR / e["path"] for e in entries
                       if not e["negative"] and not compressed(e))
        return (files[:12] if quick else files), "corpus"
    return asset_tree(work / "synthetic", 12 if quick else 60), "synthetic"


def _timed(cmd: list[str], **kw: Any) -> tuple[float, subprocess.CompletedProcess[str]]:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO_ROOT, **kw)
    return time.perf_counter() - t0, proc


def _build(files: list[Path], out: Path, cache: Path, jobs: int) -> tuple[float, dict]:
    report = out.with_suffix(".json")
    seconds, proc = _timed([*COOK, "build", *map(str, files), "--out-dir", str(out),
                            "--cache-dir", str(cache), "-j", str(jobs), "-q",
                            "--report", str(report)])
    if proc.returncode not in (0, 1):
        raise RuntimeError(f"build failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return seconds, json.loads(report.read_text(encoding="utf-8"))["summary"]


def _npm_tools() -> dict[str, Path]:
    """gltfpack and gltf-transform from build/npm, installed there when absent."""
    bins = {"gltfpack": NPM_DIR / "node_modules" / ".bin" / "gltfpack",
            "gltf-transform": NPM_DIR / "node_modules" / ".bin" / "gltf-transform"}
    if not all(p.exists() for p in bins.values()) and shutil.which("npm"):
        subprocess.run(["npm", "install", "--prefix", str(NPM_DIR), "--no-audit", "--no-fund",
                        "gltfpack", "@gltf-transform/cli"], capture_output=True, timeout=600)
    return {name: p for name, p in bins.items() if p.exists()}


def _loop(make_cmd: Any, files: list[Path], out: Path) -> dict[str, Any]:
    """Wall time of one process per file; the files a tool refused are counted, not hidden."""
    out.mkdir(parents=True, exist_ok=True)
    failed = []
    t0 = time.perf_counter()
    for i, f in enumerate(files):
        proc = subprocess.run(make_cmd(f, out / f"{i}_{f.stem}.glb"), capture_output=True,
                              text=True, cwd=REPO_ROOT)
        if proc.returncode != 0:
            failed.append(f.name)
    return {"seconds": round(time.perf_counter() - t0, 3), "failed": len(failed),
            "failed_files": failed[:20]}


def _ninja(files: list[Path], work: Path) -> dict[str, Any]:
    ninja = Path(sys.executable).parent / "ninja"
    exe = str(ninja) if ninja.is_file() else shutil.which("ninja")
    if exe is None:
        return {"error": "ninja not installed"}
    folder = work / "ninja"
    folder.mkdir()
    _, proc = _timed([*COOK, "build", *map(str, files), "--out-dir", str(folder / "out"),
                      "--cache-dir", str(work / "ninja-cache"), "--ninja",
                      str(folder / "build.ninja"), "-q"])
    if proc.returncode != 0:
        return {"error": proc.stderr[-500:]}
    cold, _ = _timed([exe, "-C", str(folder), "-k", "0"])
    noop = min(_timed([exe, "-C", str(folder)])[0] for _ in range(5))
    return {"cold_seconds": round(cold, 3), "noop_seconds": round(noop, 4)}


def _overhead(seconds: float, report: Path, workers: int) -> dict[str, Any]:
    """Wall seconds of a CLI build, and the cook time its workers spent (from its report)."""
    assets = json.loads(report.read_text(encoding="utf-8"))["assets"]
    return {"seconds": round(seconds, 3),
            "cook_seconds_per_worker": round(sum(a["seconds"] for a in assets) / workers, 3)}


def _per_task(executor: Any, root: Path, sizes: tuple[int, int]) -> dict[str, float]:
    """The executor's cost per task and fixed cost per build, in process (no CLI start-up):
    the slope and intercept of (wall - cook time / 2 workers) over two build sizes."""
    from cooker.build import discover, run_jobs

    spent = []
    for n in sizes:
        best = float("inf")
        for rep in range(2):
            jobs = discover([root / f"n{n}"], root / f"out{n}-{rep}")
            t0 = time.perf_counter()
            results = run_jobs(jobs, executor, None)
            wall = time.perf_counter() - t0
            best = min(best, wall - sum(r.seconds for r in results) / 2)
        spent.append(best)
    slope = (spent[1] - spent[0]) / (sizes[1] - sizes[0])
    return {"overhead_ms_per_task": round(1e3 * slope, 3),
            "fixed_ms_per_build": round(1e3 * (spent[0] - slope * sizes[0]), 1)}


def _dask(files: list[Path], work: Path, quick: bool) -> dict[str, Any]:
    """A cold build on a LocalCluster (2 processes, 1 thread each) beside a local --jobs 2,
    and each executor's overhead per task on small synthetic assets."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        return {"error": "dask.distributed not installed (the 'cluster' extra)"}
    from cooker.build import LocalExecutor
    from cooker.cluster import DaskExecutor

    sizes = (10, 30) if quick else (20, 80)
    for n in sizes:
        asset_tree(work / "tiny" / f"n{n}", n)
    out: dict[str, Any] = {"workers": 2, "per_task_sizes": list(sizes)}
    seconds, _ = _build(files, work / "local-j2", work / "local-j2-cache", 2)
    out["local_jobs2"] = _overhead(seconds, work / "local-j2.json", 2)
    out["local_jobs2"] |= _per_task(LocalExecutor(2), work / "tiny", sizes)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=40) as cluster:
        for run_name in ("dask_cold_workers", "dask_warm_workers"):
            report = work / f"{run_name}.json"
            seconds, proc = _timed([*COOK, "build", *map(str, files), "--out-dir",
                                    str(work / run_name), "--cache-dir",
                                    str(work / f"{run_name}-cache"), "-q", "--report",
                                    str(report), "--scheduler", cluster.scheduler_address])
            if proc.returncode not in (0, 1):
                return {**out, "error": proc.stderr[-1000:]}
            out[run_name] = _overhead(seconds, report, 2)
        with Client(cluster, set_as_default=False) as client:
            out["dask_warm_workers"] |= _per_task(DaskExecutor(client), work / "tiny", sizes)
    out["dask_over_local_ms_per_task"] = round(
        out["dask_warm_workers"]["overhead_ms_per_task"]
        - out["local_jobs2"]["overhead_ms_per_task"], 3)
    return out


def run(out_dir: Path, quick: bool) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-build-") as tmp:
        work = Path(tmp)
        files, workload = _sources(work, quick)
        cores = os.cpu_count() or 1
        result: dict[str, Any] = {"workload": workload, "assets": len(files), "cores": cores}
        scaling = {}
        for jobs in sorted({1, 2, *range(4, cores + 1, 2)} | {cores}):
            seconds, summary = _build(files, work / f"cold{jobs}", work / f"cache{jobs}", jobs)
            scaling[jobs] = round(seconds, 3)
            result.setdefault("built_ok", summary["ok"])
            result.setdefault("build_failed", summary["failed"])
        result["cold_build_seconds_by_jobs"] = scaling
        warm = [_build(files, work / f"warm{i}", work / "cache2", 2) for i in range(3)]
        result["warm_build_seconds"] = round(min(s for s, _ in warm), 3)
        result["warm_cache_hits"] = warm[0][1]["cache_hits"]
        result["ninja"] = _ninja(files, work)
        result["dask"] = _dask(files, work, quick)
        result["cook_loop"] = _loop(lambda f, o: [*COOK, "cook", str(f), "-o",
                                                  str(o.with_suffix(".hscene")), "-q",
                                                  "--no-cache"], files, work / "cook-loop")
        tools = _npm_tools()
        if "gltfpack" in tools:
            result["gltfpack_loop"] = _loop(lambda f, o: [str(tools["gltfpack"]), "-i", str(f),
                                                          "-o", str(o), "-noq", "-gt"],
                                            files, work / "gltfpack")
        if "gltf-transform" in tools:
            result["gltf_transform_tangents_loop"] = _loop(
                lambda f, o: [str(tools["gltf-transform"]), "tangents", str(f), str(o)],
                files, work / "gltf-transform")
    _ratios(result)
    (out_dir / "build.json").write_text(json.dumps(result, indent=2, sort_keys=True))
    _chart(result, out_dir / "build.png")
    return result


def _ratios(r: dict[str, Any]) -> None:
    cold1 = r["cold_build_seconds_by_jobs"][1]
    ratios: dict[str, float] = {}
    for key in ("gltfpack_loop", "gltf_transform_tangents_loop", "cook_loop"):
        if key in r and r[key]["seconds"] > 0:
            ratios[f"cold_jobs1_over_{key}"] = round(cold1 / r[key]["seconds"], 3)
    if 2 in r["cold_build_seconds_by_jobs"]:
        ratios["cold_jobs2_speedup"] = round(cold1 / r["cold_build_seconds_by_jobs"][2], 3)
    r["ratios"] = ratios
    r["targets"] = {
        "cold_jobs1_le_half_gltfpack": (ratios["cold_jobs1_over_gltfpack_loop"] <= 0.5
                                        if "cold_jobs1_over_gltfpack_loop" in ratios else None),
        "warm_le_1s": r["warm_build_seconds"] <= 1.0,
        "ninja_noop_le_0.2s": (r["ninja"]["noop_seconds"] <= 0.2
                               if "noop_seconds" in r["ninja"] else None)}


def _chart(r: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (bars, scale) = plt.subplots(1, 2, figsize=(12, 4.5))
    rows = [("build cold -j1", r["cold_build_seconds_by_jobs"][1])]
    if 2 in r["cold_build_seconds_by_jobs"]:
        rows.append(("build cold -j2", r["cold_build_seconds_by_jobs"][2]))
    rows.append(("build warm", r["warm_build_seconds"]))
    if "noop_seconds" in r["ninja"]:
        rows += [("ninja cold", r["ninja"]["cold_seconds"]),
                 ("ninja no-op", r["ninja"]["noop_seconds"])]
    dask = r.get("dask", {})
    for key, label in (("local_jobs2", "-j2 (again)"), ("dask_cold_workers", "Dask, 2 workers"),
                       ("dask_warm_workers", "Dask, 2 warm workers")):
        if key in dask:
            per_task = dask[key].get("overhead_ms_per_task")
            rows.append((f"build cold {label}" + (f" ({per_task:.1f} ms/task)"
                                                   if per_task is not None else ""),
                         dask[key]["seconds"]))
    for key, label in (("cook_loop", "cook per file"), ("gltfpack_loop", "gltfpack per file"),
                       ("gltf_transform_tangents_loop", "gltf-transform per file")):
        if key in r:
            rows.append((label, r[key]["seconds"]))
    bars.barh([n for n, _ in rows][::-1], [v for _, v in rows][::-1], color="tab:blue")
    bars.set_xscale("log")
    bars.set_xlabel("wall seconds (log)")
    bars.set_title(f"{r['assets']} {r['workload']} assets")
    for i, (_, v) in enumerate(rows[::-1]):
        bars.text(v, i, f" {v:.3g} s", va="center", fontsize=8)
    jobs = sorted(r["cold_build_seconds_by_jobs"])
    scale.plot(jobs, [r["cold_build_seconds_by_jobs"][j] for j in jobs], "o-")
    scale.set_xlabel("--jobs")
    scale.set_ylabel("cold build wall seconds")
    scale.set_title(f"scaling with --jobs ({r['cores']} cores)")
    scale.set_xticks(jobs)
    save_chart(fig, path)
