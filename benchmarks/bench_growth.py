"""Growth: time and peak memory of a cook against triangle count, per stage, with the peers.

Cases: the mirrored-uv torus of `bench_tangents` (one normal-mapped primitive) at 10k, 100k,
1M, 4M and 16M triangles (10k and 100k with --quick; 16M only in the full run), cooked with
generated tangents (`--tangents always`) in a fresh child process per size
(`tests.support.peak_memory`): per-stage seconds, the process's peak resident bytes at the end
of each stage (ru_maxrss is monotonic, so a stage's number is the peak up to it) and the whole
child's peak as RUSAGE_CHILDREN reports it; and the same torus cooked with `--tangents never`
(every stage but MikkTSpace: the streaming target of at most 4x the output plus a fixed
allowance is charted against it). The peers, `gltf-transform tangents` and `gltfpack
-noq -gt` (npm packages installed under build/ when absent; skipped where npm fails), are run
on the same files and measured the same way. The fitted exponent is the slope of log(seconds)
and log(peak bytes above the 10k cook's) against log(triangles), over 100k and up.
Writes growth.json and growth.png (log-log).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench_tangents import (
    COOK_PEERS,
    NODE_DIR,
    REPO_ROOT,
    _npm_package,
    mirrored_torus,
    write_torus_glb,
)
from benchmarks.common import save_chart
from tests.support.peak_memory import cook_measured, run_measured

SIZES = (10_000, 100_000, 1_000_000, 4_000_000, 16_000_000)
QUICK_SIZES = (10_000, 100_000)
PEER_TIMEOUT = 1800


def _peer_args(tool: str, src: Path, work: Path) -> list[str]:
    return {"gltf-transform": ["tangents", str(src), str(work / "gt.glb")],
            "gltfpack": ["-i", str(src), "-o", str(work / "gp.glb"), "-noq", "-gt"]}[tool]


def _row(n: int, work: Path, peers: dict[str, Path]) -> dict[str, Any]:
    src = write_torus_glb(work / f"torus{n}.glb", mirrored_torus(n))
    run, probe = cook_measured(src, work / f"torus{n}.hscene", cwd=REPO_ROOT)
    row: dict[str, Any] = dict(triangles=n, file_bytes=probe["file_bytes"],
                               seconds=run.seconds, peak_bytes=run.peak_bytes,
                               stage_seconds=probe["seconds"], stage_peak_bytes=probe["peak_bytes"],
                               peak_over_output=run.peak_bytes / probe["file_bytes"])
    run, probe = cook_measured(src, work / f"torus{n}.hscene", tangents="never", cwd=REPO_ROOT)
    row["no_tangents"] = dict(seconds=run.seconds, peak_bytes=run.peak_bytes,
                              file_bytes=probe["file_bytes"],
                              peak_over_output=run.peak_bytes / probe["file_bytes"])
    for tool, exe in peers.items():
        try:
            r = run_measured([str(exe), *_peer_args(tool, src, work)], timeout=PEER_TIMEOUT)
        except Exception:  # a peer that times out or dies is left out of its size
            continue
        if r.returncode == 0:
            row[tool] = dict(seconds=r.seconds, peak_bytes=r.peak_bytes)
    for f in work.glob("*"):  # a 16M torus and its outputs take gigabytes
        if f.is_file() and f.suffix in (".glb", ".hscene"):
            f.unlink()
    return row


def _exponent(rows: list[dict[str, Any]], value: Any) -> float | None:
    pts = [(r["triangles"], value(r)) for r in rows if r["triangles"] >= 100_000]
    pts = [(n, v) for n, v in pts if v is not None and v > 0]
    if len(pts) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def _exponents(rows: list[dict[str, Any]], peers: list[str]) -> dict[str, Any]:
    base = rows[0]["peak_bytes"] if rows else 0
    out: dict[str, Any] = {
        "ours_seconds": _exponent(rows, lambda r: r["seconds"]),
        "ours_peak_above_fixed": _exponent(rows, lambda r: r["peak_bytes"] - base),
        "no_tangents_seconds": _exponent(rows, lambda r: r["no_tangents"]["seconds"]),
        "no_tangents_peak_above_fixed": _exponent(
            rows, lambda r: r["no_tangents"]["peak_bytes"] - rows[0]["no_tangents"]["peak_bytes"]),
        "stages_seconds": {s: _exponent(rows, lambda r, s=s: r["stage_seconds"].get(s))
                           for s in rows[0]["stage_seconds"]} if rows else {},
    }
    for tool in peers:
        out[f"{tool}_seconds"] = _exponent(rows, lambda r, t=tool: r.get(t, {}).get("seconds"))
        out[f"{tool}_peak"] = _exponent(rows, lambda r, t=tool: r.get(t, {}).get("peak_bytes"))
    return out


def _chart(rows: list[dict[str, Any]], peers: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(12, 5))
    n = [r["triangles"] for r in rows]
    stages = [s for s in rows[0]["stage_seconds"] if max(r["stage_seconds"][s] for r in rows)
              > 1e-3]
    for s in stages:
        ax_t.plot(n, [max(r["stage_seconds"][s], 1e-4) for r in rows], "--", marker=".",
                  label=f"stage {s}")
        ax_m.plot(n, [r["stage_peak_bytes"][s] / 2**20 for r in rows], "--", marker=".",
                  alpha=0.5, label=f"peak by end of {s}")
    ax_t.plot(n, [r["seconds"] for r in rows], "k-o", label="whole cook (child wall)")
    ax_m.plot(n, [r["peak_bytes"] / 2**20 for r in rows], "k-o", label="whole cook")
    ax_m.plot(n, [r["file_bytes"] / 2**20 for r in rows], "k:", label="output file")
    ax_t.plot(n, [r["no_tangents"]["seconds"] for r in rows], "b-D", label="--tangents never")
    ax_m.plot(n, [r["no_tangents"]["peak_bytes"] / 2**20 for r in rows], "b-D",
              label="--tangents never")
    for tool, style in zip(peers, ("r-s", "g-^"), strict=False):
        pts = [(r["triangles"], r[tool]) for r in rows if tool in r]
        if pts:
            ax_t.plot([p[0] for p in pts], [p[1]["seconds"] for p in pts], style, label=tool)
            ax_m.plot([p[0] for p in pts], [p[1]["peak_bytes"] / 2**20 for p in pts], style,
                      label=tool)
    for ax, label in ((ax_t, "seconds"), (ax_m, "peak resident MiB")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("triangles (mirrored-uv torus, --tangents always unless named)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    save_chart(fig, path)


def run(out_dir: Path, quick: bool) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    work = out_dir / "growth_work"
    work.mkdir(parents=True, exist_ok=True)
    peers = {}
    for tool, (package, version) in COOK_PEERS.items():
        if _npm_package(package, version) is not None:
            peers[tool] = NODE_DIR / "node_modules" / ".bin" / tool
    rows = []
    for n in QUICK_SIZES if quick else SIZES:
        rows.append(_row(n, work, peers))
        print(f"  {n} triangles: {rows[-1]['seconds']:.1f} s, "
              f"{rows[-1]['peak_bytes'] >> 20} MiB; --tangents never "
              f"{rows[-1]['no_tangents']['seconds']:.1f} s, "
              f"{rows[-1]['no_tangents']['peak_bytes'] >> 20} MiB", flush=True)
    shutil.rmtree(work, ignore_errors=True)
    result = dict(case="mirrored-uv torus, --tangents always", rows=rows,
                  exponents=_exponents(rows, list(peers)), peers=list(peers))
    (out_dir / "growth.json").write_text(json.dumps(result, indent=2, sort_keys=True))
    if rows:
        _chart(rows, list(peers), out_dir / "growth.png")
    return dict(exponents=result["exponents"],
                largest=dict(triangles=rows[-1]["triangles"], seconds=rows[-1]["seconds"],
                             peak_over_output=rows[-1]["peak_over_output"],
                             no_tangents=rows[-1]["no_tangents"]) if rows else None)
