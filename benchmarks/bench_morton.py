"""Morton against source order: what the cook's `--order` costs or saves at trace and BLAS build.

Each scene is cooked twice, `--order morton` (triangles within each mesh and TLAS instances along
a Z-curve) and `--order source` (the glTF's order), loaded on whatever `runtime.Device()` picks
(HIMALAYA_DEVICE=lavapipe|gpu overrides) and traced with one camera's rays over its bounds:

* trace ms: one dispatch (submit to fence) of res x res rays, after a warm-up trace, best of 3;
* BLAS build ms: the one batched BLAS build submission of `device.load`, best of 3 loads; TLAS
  build ms beside it.

Scenes: a grid whose triangles an exporter wrote in random order (one mesh), a field of boxes
whose nodes come in random order (instances), and the corpus' largest models when ../shared is
there. Builders that follow input order (lavapipe's) are where the order shows; a GPU driver's
builder sorts for itself. Writes morton.json and morton.png.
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

CORPUS_MODELS = ("VirtualCity", "BrainStem", "AntiqueCamera", "Lantern")
ORDERS = ("source", "morton")
TRACE_REPEAT_BELOW_S = 2.0


def shuffled_grid(path: Path, n: int, seed: int = 0) -> Path:
    """An n x n grid of 2 n^2 triangles written in a random order (one mesh, one node)."""
    p, tri = plane_grid(n)
    tri = tri[np.random.default_rng(seed).permutation(len(tri))]
    b = GltfBuilder()
    mesh = b.mesh([b.primitive(p.astype(np.float32), tri.astype(np.uint32))])
    b.node(mesh=mesh)
    return b.write(path)


def scattered_boxes(path: Path, count: int, seed: int = 1) -> Path:
    """`count` nodes of one 12-triangle box at random places, the nodes in random order."""
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float32)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
                     np.uint32)
    b = GltfBuilder()
    mesh = b.mesh([b.primitive(corners * 0.8, faces)])
    side = int(np.ceil(count ** (1 / 3)))
    places = np.random.default_rng(seed).uniform(0, side * 2, (count, 3))
    for t in places:
        b.node(mesh=mesh, translation=[float(v) for v in t])
    return b.write(path)


def _corpus_files() -> list[tuple[str, Path]]:
    manifest = CORPUS_DIR / "manifest.json"
    if not manifest.is_file():
        return []
    entries = {e["name"]: e for e in json.loads(manifest.read_text(encoding="utf-8"))}
    return [(name, CORPUS_DIR / entries[name]["path"]) for name in CORPUS_MODELS
            if name in entries and (CORPUS_DIR / entries[name]["path"]).is_file()]


def camera_rays(lo: np.ndarray, hi: np.ndarray, res: int) -> tuple[np.ndarray, np.ndarray]:
    """res x res rays from outside the box [lo, hi], along its diagonal, spanning a 50 degree
    field of view centred on the box."""
    center = (lo + hi) / 2
    extent = float(np.linalg.norm(hi - lo)) or 1.0
    forward = -np.array([0.6, 0.8, 1.0]) / np.linalg.norm([0.6, 0.8, 1.0])
    eye = center - forward * extent * 1.2
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    s = np.tan(np.radians(25)) * ((np.arange(res) + 0.5) / res * 2 - 1)
    gx, gy = np.meshgrid(s, s)
    d = forward + gx.reshape(-1, 1) * right + gy.reshape(-1, 1) * up
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(eye, d.shape).astype(np.float32), d.astype(np.float32)


def measure(device: Any, cooked: Path, res: int, repeat: int = 3) -> dict[str, Any]:
    """The best of `repeat` loads (BLAS and TLAS build) and of up to `repeat` trace dispatches
    (one when a dispatch takes over TRACE_REPEAT_BELOW_S): a shared machine's noise is upward."""
    import runtime

    scene = runtime.open(cooked)
    try:
        lo = scene.instances["aabb_min"].min(0).astype(np.float64)
        hi = scene.instances["aabb_max"].max(0).astype(np.float64)
        rays = camera_rays(lo, hi, res)
        blas, tlas = [], []
        for _ in range(repeat - 1):
            gpu = device.load(scene)
            blas.append(gpu.stats["times"]["blas_build_s"])
            tlas.append(gpu.stats["times"]["tlas_build_s"])
            gpu.close()
        gpu = device.load(scene)
        try:
            blas.append(gpu.stats["times"]["blas_build_s"])
            tlas.append(gpu.stats["times"]["tlas_build_s"])
            gpu.trace(rays[0][:1024], rays[1][:1024])  # pipeline and SBT outside the timing
            traces, walls = [], []
            while len(traces) < repeat and (not traces or traces[0] < TRACE_REPEAT_BELOW_S):
                t0 = time.perf_counter()
                hits = gpu.trace(*rays)
                walls.append(time.perf_counter() - t0)
                traces.append(device.trace_pipeline().last_trace_s)
            return {"triangles": int(gpu.stats["triangles"]), "rays": len(rays[0]),
                    "trace_ms": min(traces) * 1e3, "trace_call_ms": min(walls) * 1e3,
                    "blas_build_ms": min(blas) * 1e3, "tlas_build_ms": min(tlas) * 1e3,
                    "hit_fraction": float(hits["hit"].mean())}
        finally:
            gpu.close()
    finally:
        scene.close()


def _scenes(work: Path, quick: bool) -> list[tuple[str, Path]]:
    n, boxes = (96, 2000) if quick else (192, 20000)
    return [(f"shuffled grid ({2 * n * n} tris)", shuffled_grid(work / "grid.gltf", n)),
            (f"{boxes} boxes, nodes shuffled", scattered_boxes(work / "boxes.gltf", boxes)),
            *(_corpus_files() if not quick else _corpus_files()[:1])]


def run(out_dir: Path, quick: bool) -> dict[str, Any]:
    import runtime
    from cooker.cook import CookOptions, cook

    out_dir.mkdir(parents=True, exist_ok=True)
    res = 128 if quick else 256
    device = runtime.Device()
    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix="bench-morton-") as tmp:
            work = Path(tmp)
            for name, source in _scenes(work, quick):
                for order in ORDERS:
                    cooked = work / f"{len(rows)}.hscene"
                    cook(source, cooked, CookOptions(order=order))  # type: ignore[arg-type]
                    rows.append({"scene": name, "order": order,
                                 **measure(device, cooked, res)})
                    print(f"  {name:40s} {order:6s} trace {rows[-1]['trace_ms']:9.2f} ms  "
                          f"BLAS {rows[-1]['blas_build_ms']:8.2f} ms", flush=True)
    finally:
        device_name = device.name
        device.close()
    result = {"device": device_name, "rays_per_trace": res * res, "quick": quick, "rows": rows,
              "source_over_morton": _ratios(rows)}
    (out_dir / "morton.json").write_text(json.dumps(result, indent=2))
    _chart(result, out_dir / "morton.png")
    return {"device": device_name, "source_over_morton": result["source_over_morton"]}


def _ratios(rows: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per scene: source-order time over Morton-order time (above 1: Morton is faster)."""
    by = {(r["scene"], r["order"]): r for r in rows}
    out = {}
    for scene in dict.fromkeys(r["scene"] for r in rows):
        m, s = by.get((scene, "morton")), by.get((scene, "source"))
        if m and s:
            out[scene] = {k: round(s[k] / max(m[k], 1e-9), 3)
                          for k in ("trace_ms", "blas_build_ms")}
    return out


def _chart(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    by = {(r["scene"], r["order"]): r for r in rows}
    x = np.arange(len(scenes))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for ax, key, title in ((axes[0], "trace_ms", f"trace, {result['rays_per_trace']} rays"),
                           (axes[1], "blas_build_ms", "BLAS build")):
        for k, (order, color) in enumerate((("source", "tab:red"), ("morton", "tab:blue"))):
            vals = [by[(s, order)][key] if (s, order) in by else np.nan for s in scenes]
            ax.bar(x + (k - 0.5) * 0.38, vals, 0.38, label=f"--order {order}", color=color)
        ax.set_yscale("log")
        ax.set_ylabel("ms (log)")
        ax.set_title(title)
        ax.set_xticks(x, scenes, rotation=20, ha="right", fontsize=8)
        ax.legend()
    fig.suptitle(f"Morton against source order on {result['device']}")
    save_chart(fig, path)


if __name__ == "__main__":
    print_quick_run(run)
