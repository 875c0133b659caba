"""Cook throughput: source triangles per second against model size.

Every corpus model that cooks (not negative, no required extension the cooker lacks; the
largest ones only in a quick run) and synthetic grids of 2^10 to 2^20 triangles with normals and
UVs (2^17 in a quick run) are cooked in process with the default options (`cooker.cook.cook`,
Morton order, no output file), best of 3 below 100k triangles, once above. Triangles are the
source's (`ingest.source_triangles`); the time is the whole cook (load, ingest, vertices, weld,
order, compile, the file's bytes). Writes cook_throughput.json and cook_throughput.png.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import print_quick_run, save_chart
from tests.support.gltf import GltfBuilder
from tests.support.meshes import plane_grid
from tests.support.paths import CORPUS_DIR

REPEAT_BELOW = 100_000
QUICK_CORPUS = 12


def grid_gltf(path: Path, triangles: int) -> Path:
    """A square grid of about `triangles` triangles with normals and UVs, one mesh, one node."""
    n = max(1, int(round(np.sqrt(triangles / 2))))
    p, tri = plane_grid(n)
    b = GltfBuilder()
    normals = np.tile(np.array([0, 0, 1], np.float32), (len(p), 1))
    prim = b.primitive(p.astype(np.float32), tri.astype(np.uint32), normals=normals,
                       uv0=(p[:, :2] / n).astype(np.float32))
    b.node(mesh=b.mesh([prim]))
    return b.write(path)


def corpus_models(quick: bool) -> list[tuple[str, Path]]:
    manifest = CORPUS_DIR / "manifest.json"
    if not manifest.is_file():
        return []
    entries = [e for e in json.loads(manifest.read_text(encoding="utf-8"))
               if not e.get("negative") and not e.get("extensions_required")
               and (CORPUS_DIR / e["path"]).is_file()]
    entries.sort(key=lambda e: -int(e.get("bytes", 0)))
    return [(e["name"], CORPUS_DIR / e["path"]) for e in entries[:QUICK_CORPUS if quick else None]]


def time_cook(source: Path) -> dict[str, Any] | None:
    """Best seconds of the cook and the source's triangles; None if the model does not cook."""
    from cooker.cook import cook
    from cooker.errors import CookError

    best, triangles, repeat = float("inf"), 0, 1
    k = 0
    while k < repeat:
        t0 = time.perf_counter()
        try:
            _, report = cook(source, None)
        except CookError:
            return None
        best = min(best, time.perf_counter() - t0)
        triangles = int(report.stats["ingest"]["source_triangles"])
        repeat = 3 if triangles < REPEAT_BELOW else 1
        k += 1
    if triangles == 0:
        return None
    return {"triangles": triangles, "seconds": best, "triangles_per_s": triangles / best}


def run(out_dir: Path, quick: bool) -> dict[str, Any]:
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, source in corpus_models(quick):
        row = time_cook(source)
        if row is not None:
            rows.append({"model": name, "kind": "corpus", **row})
    top = 17 if quick else 20
    with tempfile.TemporaryDirectory(prefix="bench-cook-") as tmp:
        for k in range(10, top + 1):
            row = time_cook(grid_gltf(Path(tmp) / f"grid{k}.gltf", 2 ** k))
            if row is not None:
                rows.append({"model": f"grid 2^{k}", "kind": "synthetic", **row})
    for r in rows:
        print(f"  {r['model']:40s} {r['triangles']:9d} tris  {r['triangles_per_s'] / 1e6:7.3f} "
              "M tris/s", flush=True)
    synthetic = [r for r in rows if r["kind"] == "synthetic"]
    result = {"quick": quick, "rows": rows, "headline": {
        "largest_synthetic_mtris_per_s": synthetic[-1]["triangles_per_s"] / 1e6
        if synthetic else None,
        "corpus_models": sum(r["kind"] == "corpus" for r in rows)}}
    (out_dir / "cook_throughput.json").write_text(json.dumps(result, indent=2))
    _chart(rows, out_dir / "cook_throughput.png")
    return result["headline"]


def _chart(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5.5))
    corpus = [r for r in rows if r["kind"] == "corpus"]
    synthetic = [r for r in rows if r["kind"] == "synthetic"]
    if corpus:
        ax.scatter([r["triangles"] for r in corpus], [r["triangles_per_s"] for r in corpus],
                   color="tab:blue", label="corpus models", zorder=3)
        for r in sorted(corpus, key=lambda r: -r["triangles"])[:6]:
            ax.annotate(r["model"], (r["triangles"], r["triangles_per_s"]), fontsize=7,
                        xytext=(4, 4), textcoords="offset points")
    if synthetic:
        ax.plot([r["triangles"] for r in synthetic], [r["triangles_per_s"] for r in synthetic],
                "o-", color="tab:orange", label="synthetic grids (normals, UVs)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("source triangles")
    ax.set_ylabel("triangles per second (whole cook)")
    ax.set_title("Cook throughput against model size")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    save_chart(fig, path)


if __name__ == "__main__":
    print_quick_run(run)
