"""The cooker's whole-array kernels against a memory-bandwidth bound measured in the same run.

For each kernel (weld, row grouping, triangle and instance Morton order, world AABBs, TLAS
dedup) on 1M-element inputs: the compiled kernel's time, the cooker's numpy path it takes below
the thresholds (forced by tests/support/kernel_reference.py, timed in the same run), and the
bound: one pass that reads the kernel's input bytes and writes its output bytes (``np.copyto``
of the output size plus a read-only reduction over the rest of the input), best of several.
Those bytes are what each kernel must at least touch: the weld reads every packed vertex and
triangle and writes the welded vertices and triangles; row grouping reads the rows and writes
ids (N) and first rows (G), int64; Morton order reads the points (the triangles and 12 bytes
of position per vertex for triangles) and writes the int64 permutation; world AABBs read two
float32 boxes and a 4x4 float32 matrix and write two boxes. The destination is written
before the timing (no page faults), while the kernels return fresh arrays: the bound is the
stricter for it.
The chart is time / bound. Best of several: the repeats reuse memory the previous call freed,
so the page faults of fresh arrays, which a one-shot cook pays, mostly do not show; run with
``MALLOC_MMAP_THRESHOLD_=131072`` to make every large allocation fresh.
Also the compiler's cost: a fresh process's first call with an empty cache (compiles) and with
the cache that run wrote.

Timed in CPU seconds of this process on one core: numba runs these loops single-threaded and
OpenBLAS is pinned to one thread (`benchmarks.common.one_blas_thread`) while numpy is timed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from benchmarks.bench_tangents import mirrored_torus
from benchmarks.common import one_blas_thread, save_chart
from cooker import compile as compile_stage
from cooker import group_rows, kernels, order, weld
from runtime import format as fmt
from tests.support import kernel_reference as ref

TARGET_X_BOUND = 3.0


def _best(fn: Callable[[], object], repeat: int) -> float:
    """Best CPU seconds of this process (every timed call runs on one thread): on a shared
    machine wall time counts the other processes' turns on the core, CPU time does not."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def bandwidth_bound(in_bytes: int, out_bytes: int, repeat: int) -> float:
    """Seconds of one pass that reads `in_bytes` and writes `out_bytes` (each byte once)."""
    src = np.ones(max(in_bytes, out_bytes) // 8 + 1, np.uint64)
    dst = np.empty(out_bytes // 8 + 1, np.uint64)
    rest = src[dst.shape[0]:in_bytes // 8 + 1]

    def one_pass() -> None:
        np.copyto(dst, src[:dst.shape[0]])
        if rest.size:
            np.bitwise_or.reduce(rest)

    return _best(one_pass, repeat)


def _corners(n_tris: int) -> tuple[np.ndarray, np.ndarray]:
    """The weld's input in a tangent-generating cook: one packed vertex per corner of the 1M
    mirrored-uv torus (bench_tangents' mesh), triangles (T, 3) int64 over the corners."""
    pos, nrm, uv, tris = mirrored_torus(n_tris)
    t = tris.reshape(-1).astype(np.int64)
    v = np.zeros(t.shape[0], fmt.VERTEX_DTYPE)
    v["position"], v["normal"], v["uv0"] = pos[t], nrm[t], uv[t]
    if "tangent" in v.dtype.names:
        v["tangent"][:, 3] = np.where(uv[t][:, 0] > 4, 1.0, -1.0)  # two handedness seams
    return v, np.arange(t.shape[0], dtype=np.int64).reshape(-1, 3)


def _instances(n: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Local boxes, float32 (N, 4, 4) transforms and (group, transform) TLAS keys with 10%
    exact repeats, as a level of placed assets gives them."""
    lo = rng.normal(size=(n, 3)).astype(np.float32)
    hi = lo + rng.uniform(0.1, 2, (n, 3)).astype(np.float32)
    m = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    m[:, :3, :] = rng.normal(size=(n, 3, 4)) * [1, 1, 1, 500]
    repeat = rng.random(n) < 0.1
    m[repeat] = m[rng.integers(0, n, int(repeat.sum()))]
    key = np.zeros(n, dtype=[("group", "<u8"), ("m", "<f4", (3, 4))])
    key["group"] = rng.integers(0, 50, n)
    key["group"][repeat] = 0
    key["m"] = m[:, :3, :]
    return lo, hi, m, key


def _cases(n_tris: int, n_inst: int) -> list[dict]:
    rng = np.random.default_rng(0)
    v, tri = _corners(n_tris)
    wv, wt, _ = ref.weld(v, tri)
    pos = wv["position"]
    lo, hi, m, key = _instances(n_inst, rng)
    centres = (lo.astype(np.float64) + hi) * 0.5
    ordered = wt[order.triangle_order(pos, wt)]  # as the order stage hands them back
    # group_rows writes ids (N int64) and first (G int64): the bound writes those bytes.
    weld_groups = ref.group_rows(v)[0].shape[0]
    tlas_groups = ref.group_rows(key)[0].shape[0]
    return [
        dict(name="weld", fast=lambda: weld.weld(v, tri), slow=lambda: ref.weld(v, tri),
             n=tri.shape[0], in_bytes=v.nbytes + tri.nbytes, out_bytes=wv.nbytes + wt.nbytes),
        dict(name="group_rows (weld's vertices)", fast=lambda: group_rows.group_rows(v),
             slow=lambda: ref.group_rows(v), n=v.shape[0], in_bytes=v.nbytes,
             out_bytes=8 * (v.shape[0] + weld_groups)),
        dict(name="triangle Morton order", fast=lambda: order.triangle_order(pos, wt),
             slow=lambda: ref.triangle_order(pos, wt), n=wt.shape[0],
             in_bytes=wt.nbytes + pos.shape[0] * 12, out_bytes=8 * wt.shape[0]),
        dict(name="first-use renumber", fast=lambda: weld.compact_first_use(wv, ordered),
             slow=lambda: ref.compact_first_use(wv, ordered), n=wt.shape[0],
             in_bytes=wt.nbytes + wv.nbytes, out_bytes=wt.nbytes + wv.nbytes),
        dict(name="instance Morton order", fast=lambda: order.morton_order(centres),
             slow=lambda: ref.morton_order(centres), n=n_inst, in_bytes=centres.nbytes,
             out_bytes=8 * n_inst),
        dict(name="world AABBs", fast=lambda: compile_stage.world_aabbs(lo, hi, m),
             slow=lambda: ref.world_aabbs(lo, hi, m), n=n_inst,
             in_bytes=lo.nbytes + hi.nbytes + m.nbytes, out_bytes=lo.nbytes + hi.nbytes),
        dict(name="TLAS dedup", fast=lambda: group_rows.group_rows(key),
             slow=lambda: ref.group_rows(key), n=n_inst, in_bytes=key.nbytes,
             out_bytes=8 * (n_inst + tlas_groups)),
    ]


_FIRST_CALL = """
import json, sys, time
t0 = time.perf_counter()
import numpy as np
from cooker import compile as c, group_rows as g, order as o, weld as w
from runtime import culling
t1 = time.perf_counter()
g.COMPILED_MIN_ROWS = g.COLD_MIN_ROWS = 1  # every size compiled, the compiler not yet loaded
v = np.zeros(30, [("a", "<f4", 14)]); v["a"][:, 0] = np.arange(30) % 7
w.weld(v, np.arange(30).reshape(10, 3))
o.triangle_order(np.random.rand(30, 3).astype(np.float32), np.arange(30).reshape(10, 3))
c.world_aabbs(np.zeros((4, 3), np.float32), np.ones((4, 3), np.float32),
              np.tile(np.eye(4, dtype=np.float32), (4, 1, 1)))
t2 = time.perf_counter()
planes = culling.extract_frustum(np.eye(4))
b = np.zeros((4, 3), np.float32)
culling.cull(planes, b, b); culling.cull_spheres(planes, b, b[:, 0])
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "cooker_kernels_first_call_s": t2 - t1,
                  "culling_first_call_s": t3 - t2}))
"""


def first_and_cached_run() -> dict:
    """A fresh process's first calls with an empty compiler cache, then with the cache the
    first process wrote (what every later process pays)."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        runs = []
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, check=True,
                                 capture_output=True, text=True, timeout=600,
                                 cwd=Path(__file__).resolve().parent.parent)
            runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    return {"empty_cache": runs[0], "cached": runs[1]}


def run(out_dir: Path, quick: bool) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    with one_blas_thread() as threads_before:
        return _run(out_dir, quick, threads_before is not None)


def _run(out_dir: Path, quick: bool, pinned: bool) -> dict:
    n = 10**5 if quick else 10**6
    assert kernels.row_hashes is not None  # imported: numba is loaded, so 1M rows compile
    # (a fresh cook loads it with the tangent kernels; `group_rows.use_compiled` says when)
    repeat = 3 if quick else 5
    compile_cost = first_and_cached_run()
    rows = []
    for case in _cases(n, n):
        case["fast"]()  # load the compiled code before timing
        fast = _best(case["fast"], repeat)
        slow = _best(case["slow"], max(1, repeat // 2))
        bound = bandwidth_bound(case["in_bytes"], case["out_bytes"], repeat)
        row = {"kernel": case["name"], "n": case["n"], "in_MB": case["in_bytes"] / 1e6,
               "out_MB": case["out_bytes"] / 1e6, "compiled_s": fast, "numpy_s": slow,
               "bound_s": bound, "compiled_x_bound": fast / bound, "numpy_x_bound": slow / bound,
               "speedup": slow / fast,
               "bound_GBps": (case["in_bytes"] + case["out_bytes"]) / bound / 1e9}
        rows.append(row)
        print(f"  {row['kernel']:<30} compiled {fast * 1e3:8.2f} ms  numpy {slow * 1e3:8.2f} ms"
              f"  bound {bound * 1e3:6.2f} ms  ({row['compiled_x_bound']:.1f}x bound)",
              flush=True)
    result = {"n": n, "rows": rows, "target_x_bound": TARGET_X_BOUND,
              "compile": compile_cost, "openblas_pinned_to_one_thread": pinned,
              "bound": "one pass reading the input bytes and writing the output bytes: "
                       "np.copyto of the output size plus np.bitwise_or.reduce of the rest"}
    (out_dir / "kernels.json").write_text(json.dumps(result, indent=2))
    _chart(out_dir / "kernels.png", rows)
    summary = {r["kernel"]: round(r["compiled_x_bound"], 2) for r in rows}
    summary["first_call_empty_cache_s"] = round(
        compile_cost["empty_cache"]["cooker_kernels_first_call_s"], 3)
    summary["first_call_cached_s"] = round(
        compile_cost["cached"]["cooker_kernels_first_call_s"], 3)
    return summary


def _chart(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4.8))
    y = np.arange(len(rows))
    ax.barh(y + 0.2, [r["numpy_x_bound"] for r in rows], height=0.4, label="numpy (before)",
            color="#bbb")
    ax.barh(y - 0.2, [r["compiled_x_bound"] for r in rows], height=0.4,
            label="compiled (numba)", color="#2a7")
    ax.axvline(TARGET_X_BOUND, color="k", ls=":", label=f"target: {TARGET_X_BOUND:g}x bound")
    ax.axvline(1.0, color="gray", lw=0.8)
    ax.set_yticks(y, [f"{r['kernel']} (n={r['n']:,})" for r in rows])
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("time / memory-bandwidth bound (one pass reading the input, writing the "
                  "output), one core")
    ax.grid(True, which="both", axis="x", alpha=0.3)
    ax.legend(loc="lower right")
    save_chart(fig, path)
