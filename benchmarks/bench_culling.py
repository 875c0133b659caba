"""Frustum culling: instances/s for the p-vertex, sphere and exact (SAT) tests, the p-vertex test
on the file's strided 96-byte records vs contiguous (N, 3) arrays, the memory-bandwidth bound for
24 bytes per instance, and time vs false-positive rate (against exact) per method.

The peer, timed in the same run on the same arrays: a textbook numpy p-vertex loop (6 planes,
``np.where`` per plane to pick the p-vertex, a matrix-vector product and a compare each). The
ratio ours / textbook is stated for the records and for contiguous arrays; the goal is <= 0.1.

Single core: OpenBLAS (which runs the p-vertex and sphere matrix products) is pinned to one
thread for the measurement when its control symbol can be found, and the thread count used is
recorded in the JSON.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from benchmarks.common import one_blas_thread, save_chart
from runtime import culling
from runtime import format as fmt


def _best(fn: Callable[..., object], args: tuple, repeat: int) -> float:
    """Best CPU seconds of this process: every timed call runs on one thread (BLAS pinned,
    numba single-threaded), and on a shared machine wall time would count the other
    processes' turns on the core."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        fn(*args)
        best = min(best, time.process_time() - t0)
    return best


def _scene(n: int, rng: np.random.Generator) -> np.ndarray:
    """Instance records in a 1 km cube, sizes log-uniform 0.1..10 m (a city-block mix)."""
    rec = np.zeros(n, fmt.INSTANCE_DTYPE)
    c = rng.uniform(-500, 500, (n, 3)).astype(np.float32)
    e = (10 ** rng.uniform(-1, 1, (n, 3))).astype(np.float32) * 0.5
    rec["aabb_min"], rec["aabb_max"] = c - e, c + e
    return rec


def _view_proj() -> np.ndarray:
    """Vulkan reversed-Z perspective, 70 degrees, 0.1..1000 m, at the cube centre looking +x."""
    n, f, t = 0.1, 1000.0, 1 / np.tan(np.radians(35))
    p = np.zeros((4, 4))
    p[0, 0], p[1, 1], p[3, 2] = t / (16 / 9), -t, -1.0
    p[2, 2], p[2, 3] = n / (f - n), n * f / (f - n)
    view = np.array([[0, -1, 0, 0], [0, 0, 1, 0], [-1, 0, 0, 0], [0, 0, 0, 1.0]])  # eye at 0
    return p @ view


def textbook_cull(planes: np.ndarray, aabb_min: np.ndarray, aabb_max: np.ndarray) -> np.ndarray:
    """The p-vertex test as a numpy tutorial writes it: per plane, the corner farthest along
    the normal by ``np.where``, its distance, and the boxes still inside every plane."""
    visible = np.ones(aabb_min.shape[0], dtype=bool)
    for plane in planes:
        normal, d = plane[:3], plane[3]
        p_vertex = np.where(normal > 0, aabb_max, aabb_min)
        visible &= p_vertex @ normal + d >= 0
    return np.flatnonzero(visible).astype(np.uint32)


def _bandwidth(nbytes: int, repeat: int) -> float:
    a = np.ones(nbytes // 4, np.float32)
    return a.nbytes / _best(a.max, (), repeat) / 1e9


def run(out_dir: Path, quick: bool) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    with one_blas_thread() as threads_before:
        return _run(out_dir, quick, threads_before is not None, threads_before)


def _run(out_dir: Path, quick: bool, pinned: bool, threads_before: int | None) -> dict:
    sizes = [10**3, 10**4, 10**5, 10**6] + ([] if quick else [10**7])
    exact_max = 10**6 if quick else 10**7
    repeat = 5 if quick else 9
    rng = np.random.default_rng(0)
    planes = culling.extract_frustum(_view_proj())
    rows = []
    for n in sizes:
        rec = _scene(n, rng)
        mn_s, mx_s = rec["aabb_min"], rec["aabb_max"]
        packed = np.ascontiguousarray(np.hstack([mn_s, mx_s]))  # 24 B/instance [min | max]
        mn_c, mx_c = packed[:, :3], packed[:, 3:]
        centres, radii = culling.bounding_spheres(mn_c, mx_c)
        r = max(1, repeat if n < 10**7 else 3)
        row: dict[str, float | int | None] = {"n": n}
        row["pvertex_strided_s"] = _best(culling.cull, (planes, mn_s, mx_s), r)
        row["pvertex_contiguous_s"] = _best(culling.cull, (planes, mn_c, mx_c), r)
        row["sphere_s"] = _best(culling.cull_spheres, (planes, centres, radii), r)
        tr = max(1, r // 2)
        row["textbook_strided_s"] = _best(textbook_cull, (planes, mn_s, mx_s), tr)
        row["textbook_contiguous_s"] = _best(textbook_cull, (planes, mn_c, mx_c), tr)
        row["ratio_strided"] = row["pvertex_strided_s"] / row["textbook_strided_s"]
        row["ratio_contiguous"] = row["pvertex_contiguous_s"] / row["textbook_contiguous_s"]
        tb = textbook_cull(planes, mn_c, mx_c)
        pv = culling.cull(planes, mn_s, mx_s)
        sp = culling.cull_spheres(planes, centres, radii)
        if n <= exact_max:
            row["exact_s"] = _best(culling.cull_exact, (planes, mn_c, mx_c),
                                   1 if n >= 10**6 else 3)
            ex = culling.cull_exact(planes, mn_c, mx_c)
            outside = n - len(ex)
            assert np.isin(ex, pv).all() and np.isin(ex, sp).all()  # conservative, as tested
            row["visible_exact"] = len(ex)
            row["fp_rate_pvertex"] = (len(pv) - len(ex)) / max(outside, 1)
            row["fp_rate_sphere"] = (len(sp) - len(ex)) / max(outside, 1)
        else:
            row["exact_s"] = None
        row["visible_pvertex"], row["visible_sphere"] = len(pv), len(sp)
        row["visible_textbook"] = len(tb)
        rows.append(row)
        print(f"  n={n:>9,}: p-vertex strided {row['pvertex_strided_s'] * 1e3:8.2f} ms, "
              f"contiguous {row['pvertex_contiguous_s'] * 1e3:8.2f} ms, sphere "
              f"{row['sphere_s'] * 1e3:8.2f} ms, exact "
              + (f"{row['exact_s'] * 1e3:9.1f} ms" if row["exact_s"] else "-")
              + f"; textbook {row['textbook_contiguous_s'] * 1e3:8.2f} ms (ratio strided "
              f"{row['ratio_strided']:.3f}, contiguous {row['ratio_contiguous']:.3f})",
              flush=True)

    big = 1 << 30 if not quick else 1 << 28
    bw_dram = _bandwidth(big, 3)
    bw_cache = _bandwidth(24 * 10**6, repeat)
    one_m = next(r for r in rows if r["n"] == 10**6)
    bound = {
        "read_bandwidth_dram_GBps": bw_dram,
        "read_bandwidth_24MB_GBps": bw_cache,
        "contiguous_24B_bound_ms_per_1M": 24e6 / (bw_cache * 1e9) * 1e3,
        "strided_96B_bound_ms_per_1M": 96e6 / (bw_cache * 1e9) * 1e3,
        "pvertex_contiguous_ms_per_1M": one_m["pvertex_contiguous_s"] * 1e3,
        "pvertex_strided_ms_per_1M": one_m["pvertex_strided_s"] * 1e3,
    }
    bound["contiguous_fraction_of_bound"] = (bound["contiguous_24B_bound_ms_per_1M"]
                                             / bound["pvertex_contiguous_ms_per_1M"])
    bound["strided_fraction_of_bound"] = (bound["strided_96B_bound_ms_per_1M"]
                                          / bound["pvertex_strided_ms_per_1M"])
    result = {"sizes": sizes, "rows": rows, "bandwidth": bound, "goal_ratio_to_textbook": 0.1,
              "ratio_to_textbook_1M": {"strided": one_m["ratio_strided"],
                                       "contiguous": one_m["ratio_contiguous"]},
              "openblas_pinned_to_one_thread": pinned, "openblas_threads_default": threads_before,
              "goal_1M_pvertex_ms": 10.0}
    (out_dir / "culling.json").write_text(json.dumps(result, indent=2))
    _chart(out_dir / "culling.png", rows, bound)
    return {"pvertex_strided_ms_1M": bound["pvertex_strided_ms_per_1M"],
            "pvertex_contiguous_ms_1M": bound["pvertex_contiguous_ms_per_1M"],
            "sphere_ms_1M": one_m["sphere_s"] * 1e3,
            "exact_ms_1M": (one_m["exact_s"] or float("nan")) * 1e3,
            "fp_rate_pvertex": one_m.get("fp_rate_pvertex"),
            "fp_rate_sphere": one_m.get("fp_rate_sphere"),
            "contiguous_fraction_of_bandwidth_bound": bound["contiguous_fraction_of_bound"],
            "textbook_ms_1M": one_m["textbook_contiguous_s"] * 1e3,
            "ratio_to_textbook_strided_1M": one_m["ratio_strided"],
            "ratio_to_textbook_contiguous_1M": one_m["ratio_contiguous"]}


def _chart(path: Path, rows: list[dict], bound: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.8))
    n = np.array([r["n"] for r in rows], float)
    for key, label in (("pvertex_strided_s", "p-vertex, 96 B records"),
                       ("pvertex_contiguous_s", "p-vertex, contiguous"),
                       ("sphere_s", "sphere (precomputed)"), ("exact_s", "exact SAT"),
                       ("textbook_contiguous_s", "textbook numpy loop, contiguous"),
                       ("textbook_strided_s", "textbook numpy loop, 96 B records")):
        t = np.array([np.nan if r[key] is None else r[key] for r in rows], float)
        a.loglog(n, n / t, "o-", label=label)
    a.set_xlabel("instances")
    a.set_ylabel("instances culled per second (one core)")
    a.grid(True, which="both", alpha=0.3)
    a.legend()
    a.set_title("throughput")
    with_fp = [r for r in rows if r.get("fp_rate_pvertex") is not None]
    for key, fpk, label, mk in (("pvertex_strided_s", "fp_rate_pvertex", "p-vertex (records)", "o"),
                                ("pvertex_contiguous_s", "fp_rate_pvertex", "p-vertex (contig)",
                                 "s"),
                                ("sphere_s", "fp_rate_sphere", "sphere", "^"),
                                ("exact_s", None, "exact", "D")):
        ms = [r[key] / r["n"] * 1e9 for r in with_fp]  # ns per instance
        fp = [0.0 if fpk is None else r[fpk] * 100 for r in with_fp]
        b.scatter(ms, fp, marker=mk, label=label)
    b.set_xscale("log")
    b.set_xlabel("ns per instance (all sizes)")
    b.set_ylabel("false positives, % of truly invisible instances")
    b.axvline(bound["contiguous_24B_bound_ms_per_1M"], color="gray", ls=":",
              label="24 B/instance read bound")
    b.grid(True, which="both", alpha=0.3)
    b.legend()
    b.set_title("time vs false-positive rate (vs exact)")
    save_chart(fig, path)
