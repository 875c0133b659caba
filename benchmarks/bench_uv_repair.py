"""Speed vs quality of the optional geometry stages: xatlas presets, pymeshlab repair, normals.

Why: xatlas is the slowest stage the cooker can run (seconds per 50k triangles), and its options
trade time for atlas utilisation and texel stretch; the chart lets a user pick `--uv1` options
from measurements instead of folklore. Repair and smooth normals are timed per step on the same
meshes, and our vectorized smooth normals are compared with pymeshlab's angle-weighted ones.

Meshes: a few corpus meshes (read with the tests' independent glTF reader, each glTF mesh as one
atlas group, as the cooker does) and a synthetic lumpy sphere of 100k triangles (quick: 10k).
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

import numpy as np

from benchmarks.common import save_chart
from cooker import normals as nm
from cooker import repair, uv_atlas
from cooker.uv_atlas import AtlasOptions
from tests.support import gltf_reference as ref
from tests.support.meshes import uv_sphere
from tests.support.paths import CORPUS_DIR

PRESETS: dict[str, AtlasOptions] = {
    "default": AtlasOptions(),
    "tight (pad 1, no bilinear)": AtlasOptions(padding=1, bilinear=False),
    "brute force": AtlasOptions(brute_force=True),
    "4 chart iterations": AtlasOptions(max_chart_iterations=4),
    "quality (brute + 4 iter)": AtlasOptions(brute_force=True, max_chart_iterations=4),
}
QUICK_PRESETS = ("default", "brute force", "4 chart iterations")

CORPUS_MESHES = {  # name -> (main file, glTF mesh index)
    "Avocado": ("Avocado/Avocado.gltf", 0),
    "Duck": ("Duck/Duck.gltf", 0),
    "Suzanne": ("Suzanne/Suzanne.gltf", 0),
    "DamagedHelmet": ("DamagedHelmet/DamagedHelmet.gltf", 0),
}
QUICK_CORPUS = ("Avocado", "Duck")


def lumpy_sphere(triangles: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Closed genus-0 surface with low-frequency bumps: needs seams, charts of varied size."""
    n_lat = max(4, int(np.sqrt(triangles / 4)))
    rng = np.random.default_rng(seed)
    k = rng.integers(1, 6, size=(6, 2))

    def radius(t: np.ndarray, p: np.ndarray) -> np.ndarray:
        return 1.0 + sum(
            0.08 * np.sin(a * t) * np.cos(b * p + s) for (a, b), s in zip(k, range(6), strict=True)
        )

    return uv_sphere(n_lat, 2 * n_lat, radius)


def dirty(pos: np.ndarray, tri: np.ndarray, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Add 1% repeated faces, 0.5% null faces and 0.5% unreferenced vertices (for repair)."""
    rng = np.random.default_rng(seed)
    n = len(tri)
    dup = tri[rng.choice(n, n // 100, replace=False)]
    null = np.repeat(tri[rng.choice(n, n // 200, replace=False)][:, :1], 3, axis=1)
    extra = rng.normal(size=(len(pos) // 200, 3)).astype(np.float32) + 10
    return np.vstack([pos, extra]), np.vstack([tri, dup, null]).astype(np.uint32)


def load_corpus_mesh(name: str) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """All triangle primitives of one glTF mesh as (positions, indices), or None if absent."""
    main, mesh = CORPUS_MESHES[name]
    path = CORPUS_DIR / main
    if not path.is_file():
        return None
    doc = ref.load(path)
    prims = []
    for k, prim in enumerate(doc.gltf["meshes"][mesh]["primitives"]):
        if prim.get("mode", ref.TRIANGLES) not in ref.TRIANGLE_MODES:
            continue
        pos = ref.as_float32(doc, prim["attributes"]["POSITION"])
        prims.append((pos, ref.triangle_indices(doc, mesh, k).astype(np.uint32)))
    return prims


def bench_atlas(meshes: dict, presets: list[str]) -> list[dict]:
    rows = []
    for mesh_name, prims in meshes.items():
        for preset in presets:
            results, stats, seconds = uv_atlas.timed_unwrap_group(prims, PRESETS[preset])
            stretch = [
                uv_atlas.texel_stretch(p, r, stats)
                for (p, _), r in zip(prims, results, strict=True)
            ]
            tris = np.array([t.shape[0] for _, t in prims], float)
            w = tris / tris.sum()
            rows.append(
                {
                    "mesh": mesh_name,
                    "preset": preset,
                    "triangles": int(tris.sum()),
                    "seconds": seconds,
                    "mean_texel_anisotropy": float(
                        sum(wi * s[0] for wi, s in zip(w, stretch, strict=True))
                    ),
                    "texel_density_spread": float(
                        sum(wi * s[1] for wi, s in zip(w, stretch, strict=True))
                    ),
                    **stats.to_dict(),
                }
            )
            print(f"  xatlas {mesh_name:14s} {preset:28s} {seconds:7.2f} s", file=sys.stderr)
    return rows


def bench_repair(meshes: dict) -> list[dict]:
    rows = []
    for mesh_name, prims in meshes.items():
        per_step: dict[str, float] = {}
        counts: dict[str, dict] = {}
        for pos, tri in prims:
            t0 = time.perf_counter()
            _, _, _, stats = repair.repair_primitive(pos, tri, {}, repair.RepairOptions("full"))
            total = time.perf_counter() - t0
            for s in stats.steps:
                per_step[s.name] = per_step.get(s.name, 0.0) + s.seconds
                c = counts.setdefault(s.name, {"faces_removed": 0, "vertices_removed": 0})
                c["faces_removed"] += s.faces_removed
                c["vertices_removed"] += s.vertices_removed
                c["status"] = s.status
            per_step["total (incl. mapping)"] = per_step.get("total (incl. mapping)", 0) + total
        rows.append({"mesh": mesh_name, "seconds_per_step": per_step, "counts": counts})
    return rows


def bench_normals(meshes: dict) -> list[dict]:
    import pymeshlab

    rows = []
    for mesh_name, prims in meshes.items():
        pos, tri = max(prims, key=lambda pt: pt[1].shape[0])
        # Compare on the position-welded mesh: pymeshlab averages per vertex index only.
        ids, u = nm.weld_by_position(pos)
        first = np.zeros(u, np.int64)
        first[ids[::-1]] = np.arange(len(ids))[::-1]
        wpos, wtri = pos[first], ids[tri].astype(np.uint32)
        t0 = time.perf_counter()
        ours = nm.smooth_normals(wpos, wtri)
        t_ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(wpos.astype(np.float64), wtri.astype(np.int32)))
        ms.compute_normal_per_vertex(weightmode="By Angle")
        ref = ms.current_mesh().vertex_normal_matrix()
        t_ref = time.perf_counter() - t0
        used = np.unique(wtri)
        ref = ref[used] / np.maximum(np.linalg.norm(ref[used], axis=1, keepdims=True), 1e-300)
        cos = np.clip(np.einsum("ij,ij->i", ours[used].astype(np.float64), ref), -1, 1)
        angle = np.degrees(np.arccos(cos))
        rows.append(
            {
                "mesh": mesh_name,
                "triangles": int(len(tri)),
                "ours_seconds": t_ours,
                "pymeshlab_seconds": t_ref,
                "max_angle_deg": float(angle.max()),
                "p99_angle_deg": float(np.percentile(angle, 99)),
            }
        )
    return rows


def plot(result: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17, 5.2))
    atlas = result["atlas"]
    meshes = sorted({r["mesh"] for r in atlas})
    presets = list(dict.fromkeys(r["preset"] for r in atlas))
    markers = "os^Dv<>"
    for mi, mesh in enumerate(meshes):
        for pi, preset in enumerate(presets):
            rs = [r for r in atlas if r["mesh"] == mesh and r["preset"] == preset]
            for r in rs:
                kw = {"marker": markers[pi % len(markers)], "color": f"C{mi}", "s": 45}
                label = f"{mesh}" if pi == 0 else None
                axes[0].scatter(r["seconds"], r["utilisation"], label=label, **kw)
                axes[1].scatter(r["seconds"], r["mean_texel_anisotropy"], **kw)
    for pi, preset in enumerate(presets):
        axes[1].scatter([], [], marker=markers[pi % len(markers)], color="gray", label=preset)
    axes[0].set(xscale="log", xlabel="xatlas seconds (log)", ylabel="atlas utilisation")
    axes[0].set_title("xatlas time vs utilisation (colour = mesh)")
    axes[0].legend(fontsize=8)
    axes[1].set(
        xscale="log", xlabel="xatlas seconds (log)", ylabel="mean texel anisotropy (1 = ideal)"
    )
    axes[1].set_title("xatlas time vs texel stretch (marker = preset)")
    axes[1].legend(fontsize=7)
    rep = result["repair"]
    steps = [s for s in repair.STEPS["full"]]
    width = 0.8 / max(len(rep), 1)
    for k, row in enumerate(rep):
        vals = [row["seconds_per_step"].get(s, 0.0) * 1e3 for s in steps]
        axes[2].bar(np.arange(len(steps)) + k * width, vals, width, label=row["mesh"])
    axes[2].set_xticks(np.arange(len(steps)) + 0.4 - width / 2)
    axes[2].set_xticklabels(steps, rotation=35, ha="right", fontsize=8)
    axes[2].set(ylabel="ms (log)", yscale="log", title="repair --repair full: time per step")
    axes[2].legend(fontsize=8)
    save_chart(fig, path)


def run(out_dir: pathlib.Path, quick: bool) -> dict:
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    synth_tris = 10_000 if quick else 100_000
    meshes: dict[str, list] = {}
    for name in QUICK_CORPUS if quick else CORPUS_MESHES:
        prims = load_corpus_mesh(name)
        if prims:
            meshes[name] = prims
    synth_name = f"lumpy sphere {synth_tris // 1000}k"
    meshes[synth_name] = [lumpy_sphere(synth_tris)]
    presets = list(QUICK_PRESETS if quick else PRESETS)
    atlas_meshes = dict(meshes)
    if not quick:  # one xatlas run on the smooth 100k sphere takes ~1.5 min here: default only
        big = {synth_name: atlas_meshes.pop(synth_name)}
    result = {
        "quick": quick,
        "atlas": bench_atlas(atlas_meshes, presets),
        "repair": bench_repair({k: [dirty(*p) for p in v] for k, v in meshes.items()}),
        "normals": bench_normals(meshes),
    }
    if not quick:
        result["atlas"] += bench_atlas(big, ["default"])
    (out_dir / "uv_repair.json").write_text(json.dumps(result, indent=2))
    plot(result, out_dir / "uv_repair.png")
    return result


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("out_dir", type=pathlib.Path, nargs="?", default=pathlib.Path("build/bench"))
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    res = run(args.out_dir, args.quick)
    print(json.dumps({k: v for k, v in res.items() if k != "atlas"}, indent=1))
