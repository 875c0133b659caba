"""Compressed geometry: meshopt decode throughput against the reference decoder, and whole cooks
of compressed files against `gltf-transform copy` of the same files, in one run.

* Decode: every meshopt buffer view of the compressed corpus (`../shared/corpus-compressed`,
  the gltfpack and glTF-Transform variants), decoded by `cooker.meshopt_decode` (numba byte
  loops, numpy filters; compiled before timing) and by the npm `meshoptimizer` decoder (the
  reference library's WebAssembly build, SIMD where Node has it) through
  `benchmarks/meshopt_peer.cjs`, on the same bytes; best of N per view, MB/s of decoded data
  (count x byteStride) per file and per mode/filter. The npm package is installed into
  build/npm when absent; its column is left out when npm cannot install it.
* Cook: `himalaya-cook cook --no-cache` of each compressed variant (one process, start-up
  included, and the in-process cook beside it) against `gltf-transform copy` of the file (also
  one process: it decodes Draco or meshopt and re-encodes), wall seconds, best of 3. (The
  glTF-Transform 4.5 CLI does not read KHR_meshopt_compression: those rows have no peer.)

Writes compressed.json and compressed.png.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import save_chart
from tests.support.compressed import COMPRESSED_DIR
from tests.support.paths import REPO_ROOT

NPM_DIR = REPO_ROOT / "build" / "npm"
PEER = REPO_ROOT / "benchmarks" / "meshopt_peer.cjs"
VARIANTS = ("gltfpack_c", "gltfpack_cc", "gltfpack_cc_mi", "gltfpack_cc_khr",
            "gltf-transform_meshopt", "gltf-transform_draco")
QUICK_MODELS = ("Avocado", "DamagedHelmet", "Suzanne")


def _npm_package(name: str, binary: str | None = None) -> Path | None:
    """build/npm/node_modules/<name> (or its .bin/<binary>), installed when absent."""
    path = NPM_DIR / "node_modules" / (f".bin/{binary}" if binary else name)
    if not path.exists() and shutil.which("npm"):
        subprocess.run(["npm", "install", "--prefix", str(NPM_DIR), "--no-audit", "--no-fund",
                        name], capture_output=True, timeout=600)
    return path if path.exists() else None


def _views(path: Path) -> list[dict[str, Any]]:
    from cooker.gltf_io import load

    doc = load(path)
    out = []
    for i, mv in sorted(doc.meshopt.items()):
        data = bytes(doc.buffers[mv.buffer][mv.byte_offset:mv.byte_offset + mv.byte_length])
        version = data[0] & 15 if mv.mode == "ATTRIBUTES" else None
        out.append({"view": i, "data": data, "count": mv.count, "stride": mv.stride,
                    "mode": mv.mode, "filter": mv.filter,
                    "kind": mv.mode + (f" v{version}" if version is not None else "")
                    + ("" if mv.filter == "NONE" else f" {mv.filter}")})
    return out


def _ours(views: list[dict[str, Any]], repeats: int) -> list[float]:
    from cooker import meshopt_decode as md

    decoders = {"ATTRIBUTES": md.decode_attributes, "TRIANGLES": md.decode_triangles,
                "INDICES": md.decode_indices}
    seconds = []
    for v in views:
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = decoders[v["mode"]](v["data"], v["count"], v["stride"])
            md.unfilter(out, v["filter"], v["count"], v["stride"])
            best = min(best, time.perf_counter() - t0)
        seconds.append(best)
    return seconds


def _peer(views: list[dict[str, Any]], repeats: int, work: Path) -> list[float] | None:
    module = _npm_package("meshoptimizer")
    if module is None or not shutil.which("node"):
        return None
    jobs = []
    for k, v in enumerate(views):
        src = work / f"view{k}.bin"
        src.write_bytes(v["data"])
        jobs.append({"src": str(src), "count": v["count"], "stride": v["stride"],
                     "mode": v["mode"], "filter": v["filter"], "out": None})
    (work / "jobs.json").write_text(json.dumps(jobs))
    proc = subprocess.run(["node", str(PEER), str(module), str(work / "jobs.json"),
                           str(repeats)], capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        return None
    return json.loads(proc.stdout)["seconds"]


def _decode_rows(files: list[Path], repeats: int, work: Path) -> list[dict[str, Any]]:
    rows = []
    for path in files:
        views = _views(path)
        if not views:
            continue
        ours = _ours(views, repeats)
        peer = _peer(views, repeats, work)
        for k, v in enumerate(views):
            rows.append({"file": f"{path.parent.name}/{path.stem}", "kind": v["kind"],
                         "bytes": v["count"] * v["stride"], "ours_s": ours[k],
                         "peer_s": peer[k] if peer else None})
    return rows


def _throughput(rows: list[dict[str, Any]], key: str) -> dict[str, dict[str, float | None]]:
    """MB/s of decoded data per `key` value (file or kind), ours and the peer's."""
    out: dict[str, dict[str, float | None]] = {}
    for name in dict.fromkeys(r[key] for r in rows):
        sel = [r for r in rows if r[key] == name]
        total = sum(r["bytes"] for r in sel) / 1e6
        ours = sum(r["ours_s"] for r in sel)
        peer = None if any(r["peer_s"] is None for r in sel) else sum(r["peer_s"] for r in sel)
        out[name] = {"mb": round(total, 3), "ours_mb_s": round(total / ours, 1),
                     "peer_mb_s": round(total / peer, 1) if peer else None}
    return out


def _timed(cmd: list[str], repeats: int = 3) -> float | None:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, timeout=600)
        if proc.returncode != 0:
            return None
        best = min(best, time.perf_counter() - t0)
    return best


def _cook_rows(files: list[Path], work: Path) -> list[dict[str, Any]]:
    from cooker.cook import CookOptions, cook

    transform = _npm_package("@gltf-transform/cli", "gltf-transform")
    rows = []
    for k, path in enumerate(files):
        out = work / f"cook{k}.hscene"
        cli = _timed([sys.executable, "-m", "cooker.cli", "cook", str(path), "-o", str(out),
                      "-q", "--no-cache"])
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            cook(path, None, CookOptions())
            best = min(best, time.perf_counter() - t0)
        copy = _timed([str(transform), "copy", str(path), str(work / f"copy{k}.glb")]) \
            if transform else None
        rows.append({"file": f"{path.parent.name}/{path.stem}", "cook_cli_s": cli,
                     "cook_in_process_s": round(best, 4), "gltf_transform_copy_s": copy})
    return rows


def run(out_dir: Path, quick: bool) -> dict[str, Any]:
    if not COMPRESSED_DIR.is_dir():
        return {"skipped": f"no compressed corpus at {COMPRESSED_DIR}"}
    models = QUICK_MODELS if quick else sorted(p.name for p in COMPRESSED_DIR.iterdir()
                                               if p.is_dir())
    files = [COMPRESSED_DIR / m / f"{v}.glb" for m in models for v in VARIANTS
             if (COMPRESSED_DIR / m / f"{v}.glb").is_file()]
    repeats = 3 if quick else 20
    with tempfile.TemporaryDirectory(prefix="hbench-compressed") as tmp:
        work = Path(tmp)
        _ours(_views(files[0])[:1], 1)  # compile the kernels (numba) before any timing
        decode = _decode_rows([f for f in files if "draco" not in f.stem], repeats, work)
        cooks = _cook_rows(files, work)
    result = {"decode_rows": decode, "decode_by_file": _throughput(decode, "file"),
              "decode_by_kind": _throughput(decode, "kind"),
              "decode_total": _throughput([dict(r, all="all") for r in decode], "all")["all"],
              "cook_rows": cooks, "repeats": repeats,
              "peer": "npm meshoptimizer (WebAssembly)", "cook_peer": "gltf-transform copy"}
    (out_dir / "compressed.json").write_text(json.dumps(result, indent=2))
    _chart(result, out_dir / "compressed.png")
    return {"decode_total": result["decode_total"],
            "files": len(files), "views": len(decode)}


def _chart(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(14, 5.5))
    kinds = result["decode_by_kind"]
    names = list(kinds)
    x = np.arange(len(names))
    ax = axes[0]
    ax.bar(x - 0.2, [kinds[n]["ours_mb_s"] for n in names], 0.4, label="cooker.meshopt_decode",
           color="tab:blue")
    ax.bar(x + 0.2, [kinds[n]["peer_mb_s"] or np.nan for n in names], 0.4,
           label=result["peer"], color="tab:olive")
    ax.set_yscale("log")
    ax.set_ylabel("MB/s of decoded data (log)")
    ax.set_title("meshopt decode, every view of the compressed corpus, by mode/filter")
    ax.set_xticks(x, names, rotation=25, ha="right", fontsize=8)
    ax.legend()
    rows = result["cook_rows"]
    x = np.arange(len(rows))
    ax = axes[1]
    for k, (key, label, color) in enumerate((
            ("cook_cli_s", "himalaya-cook cook (process)", "tab:blue"),
            ("cook_in_process_s", "cook() in process", "tab:cyan"),
            ("gltf_transform_copy_s", result["cook_peer"], "tab:olive"))):
        ax.bar(x + (k - 1) * 0.28, [r[key] or np.nan for r in rows], 0.28, label=label,
               color=color)
    ax.set_yscale("log")
    ax.set_ylabel("seconds (log)")
    ax.set_title("whole file: cook against gltf-transform copy")
    ax.set_xticks(x, [r["file"] for r in rows], rotation=60, ha="right", fontsize=6)
    ax.legend(fontsize=8)
    save_chart(fig, path)


if __name__ == "__main__":
    print(json.dumps(run(Path(sys.argv[1] if len(sys.argv) > 1 else "build/bench"),
                         "--quick" in sys.argv), indent=2))
