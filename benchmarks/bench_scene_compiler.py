"""Scene compiler: what content dedup and baked-instance recovery save, and what they cost.

Charted (JSON + PNG under build/bench/):

* accuracy against speed, per tolerance (off, exact, 1e-7, 1e-6, 1e-5, 1e-4 of the copy's
  diagonal): recovered instances, BLAS input bytes saved (vertex + index bytes no BLAS build
  reads), compile time and the largest accepted vertex deviation, on the generated level
  (1,000 placements of 20 assets plus 100 baked copies and 10 near misses; quick: 200 of 10)
  and on corpus models that repeat geometry (VirtualCity, SimpleInstancing, SimpleMeshes,
  NegativeScaleTest, MeshPrimitiveModes where present);
* memory and build time before and after: BLAS bytes after compaction and the BLAS build time
  from `device.load` stats, with no sharing, with dedup and with dedup + recovery at the
  default tolerance, where a Vulkan ray tracing device is present (lavapipe or a GPU).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import save_chart

TOLERANCES: list[tuple[str, float | None]] = [("off", None), ("exact", 0.0), ("1e-7", 1e-7),
                                              ("1e-6", 1e-6), ("1e-5", 1e-5), ("1e-4", 1e-4)]
CORPUS_MODELS = ["VirtualCity/VC.gltf", "SimpleInstancing/SimpleInstancing.gltf",
                 "SimpleMeshes/SimpleMeshes.gltf", "NegativeScaleTest/NegativeScaleTest.gltf",
                 "MeshPrimitiveModes/MeshPrimitiveModes.gltf"]


def _compile(source: Path, out: Path, dedup: bool, recover: float | None) -> dict[str, Any]:
    """One compile (a level) or cook (a glTF), timed; its share stats and group counts."""
    import runtime
    from cooker.cook import CookOptions, cook
    from cooker.dedup import ShareOptions
    from cooker.level import LevelOptions, compile_level

    share = ShareOptions(dedup=dedup, recover=recover)
    t0 = time.perf_counter()
    if source.suffix == ".toml":
        _, report = compile_level(source, out, LevelOptions(share=share))
        seconds = report.timings.get("compile", 0.0)
    else:
        _, report = cook(source, out, CookOptions(share=share))
        seconds = time.perf_counter() - t0
    with runtime.open(out) as s:
        blas = int((s.groups["geometry_count"] > 0).sum())
        tlas = int(len(s.tlas_instances))
    share_stats = report.stats.get("share", {})
    return {"seconds": seconds, "blas_groups": blas, "tlas_instances": tlas,
            "recovered_instances": int(share_stats.get("recovered_instances", 0)),
            "dedup_groups_merged": int(share_stats.get("dedup_groups_merged", 0)),
            "bytes_saved": int(share_stats.get("dedup_bytes_saved", 0))
            + int(share_stats.get("recovered_bytes_saved", 0)),
            "max_deviation": float(share_stats.get("max_recovered_deviation", 0.0)),
            "candidates": int(share_stats.get("recovery_candidates", 0))}


def _gpu_load(path: Path) -> dict[str, Any] | None:
    """BLAS bytes (after compaction) and build time of a load, or None without a device."""
    try:
        import runtime
        from runtime.device import Device, DeviceError
    except Exception:  # no Vulkan binding: the memory chart is left out
        return None
    try:
        device = Device()
    except DeviceError:
        return None
    try:
        with runtime.open(path) as scene:
            gpu = device.load(scene)
            st = gpu.stats
            gpu.close()
        return {"device": st["device"], "blas_count": st["blas_count"],
                "blas_bytes": st["blas_bytes"], "blas_bytes_uncompacted":
                st["blas_bytes_uncompacted"], "blas_build_s": st["times"]["blas_build_s"],
                "blas_s": st["times"]["blas_s"]}
    finally:
        device.close()


def run(out_dir: Path, quick: bool) -> dict[str, Any]:
    from tests.support.levels import generated_level
    from tests.support.paths import CORPUS_DIR

    work = Path(tempfile.mkdtemp(prefix="bench-scene-"))
    level = generated_level(work / "gen", assets=10 if quick else 20,
                            placements=200 if quick else 1000)
    cases = {"generated level": level.path}
    for rel in CORPUS_MODELS[:2] if quick else CORPUS_MODELS:
        if (CORPUS_DIR / rel).is_file():
            cases[rel.split("/")[0]] = CORPUS_DIR / rel
    accuracy: dict[str, dict[str, Any]] = {}
    for name, src in cases.items():
        rows = {}
        for label, tol in TOLERANCES:
            rows[label] = _compile(src, work / f"{name}-{label}.hscene".replace(" ", "_"),
                                   True, tol)
        rows["no dedup"] = _compile(src, work / f"{name}-plain.hscene".replace(" ", "_"),
                                    False, None)
        accuracy[name] = rows
    memory = {}
    for label, dedup, tol in (("plain", False, None), ("dedup", True, None),
                              ("dedup + recovery 1e-5", True, 1e-5)):
        out = work / f"mem-{label.replace(' ', '_')}.hscene"
        _compile(level.path, out, dedup, tol)
        memory[label] = _gpu_load(out)
    result = {"accuracy": accuracy, "memory": memory, "level": {
        "assets": level.assets, "placements": level.placements, "baked": level.baked,
        "near_misses": level.near_misses}}
    (out_dir / "scene_compiler.json").write_text(json.dumps(result, indent=2, sort_keys=True))
    _chart(accuracy, memory, out_dir / "scene_compiler.png")
    gen = accuracy["generated level"]
    return {"recovered_at_1e-5": gen["1e-5"]["recovered_instances"],
            "baked": level.baked, "compile_s_off": round(gen["off"]["seconds"], 3),
            "compile_s_1e-5": round(gen["1e-5"]["seconds"], 3),
            "blas_bytes": {k: (v or {}).get("blas_bytes") for k, v in memory.items()}}


def _chart(accuracy: dict[str, dict[str, Any]], memory: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [label for label, _ in TOLERANCES]
    fig, axes = plt.subplots(1, 5, figsize=(24, 4.5))
    for name, rows in accuracy.items():
        x = range(len(labels))
        for ax, key in zip(axes[:4], ("recovered_instances", "bytes_saved", "seconds",
                                      "max_deviation"), strict=True):
            ax.plot(x, [rows[lab][key] for lab in labels], marker="o", label=name)
    titles = ("recovered instances", "BLAS input bytes saved", "compile time (s)",
              "max vertex deviation / diagonal")
    for ax, title in zip(axes[:4], titles, strict=True):
        ax.set_xticks(range(len(labels)), labels)
        ax.set_xlabel("tolerance")
        ax.set_title(title)
    axes[2].set_yscale("log")
    axes[3].set_yscale("symlog", linthresh=1e-9)
    axes[0].legend(fontsize=7)
    done = {k: v for k, v in memory.items() if v}
    ax = axes[4]
    if done:
        names = list(done)
        ax.bar(range(len(names)), [done[n]["blas_bytes"] / 2**20 for n in names])
        ax.set_xticks(range(len(names)), names, fontsize=7)
        ax.set_ylabel("BLAS MiB after compaction")
        twin = ax.twinx()
        twin.plot(range(len(names)), [done[n]["blas_build_s"] * 1e3 for n in names], "r-o")
        twin.set_ylabel("BLAS build ms", color="r")
        ax.set_title(f"generated level on {next(iter(done.values()))['device']}")
    else:
        ax.set_title("no Vulkan device: memory not measured")
    save_chart(fig, path)
