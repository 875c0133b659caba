"""Tangent generation: speed of the exact (MikkTSpace) and fast (Lengyel) methods vs accuracy.

Cases: the largest corpus primitives that have an oracle entry, and a synthetic grid of 1M
triangles (100k with --quick). Per case and method: corners/s (best of a few runs) and the
angle to the reference tangent (99.9th percentile, median, max; the reference's xyz projected
onto the plane of the unit normal, as tests/test_tangent_oracle.py asserts it, with the same
`tests.support.tangent_oracle.compare`) plus the fraction of
corners whose handedness differs. For the corpus the reference is the oracle; for the
synthetic mesh it is the peer run below.

Peer: where Node.js and the npm package `mikktspace` (WebAssembly build of the reference) are
installable, it is installed under build/bench/node (never into tracked files) and timed on the
very same corners in the same run, inside node around the generateTangents call only; the
report gives our exact method's corners/s over the peer's.

Writes tangents.json and tangents.png (time vs angular error) into out_dir.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from cooker.tangents import corner_tangents
from tests.support import gltf_reference as gr
from tests.support import tangent_oracle as oracle
from tests.support.meshes import plane_grid
from tests.support.paths import REPO_ROOT

NODE_DIR = REPO_ROOT / "build" / "bench" / "node"
PEER_VERSION = "1.1.1"

_PEER_JS = r"""
const fs = require('fs');
const { generateTangents } = require(process.argv[2]);
const dir = process.argv[3];
const reps = parseInt(process.argv[4]);
const f32 = (n) => { const b = fs.readFileSync(dir + '/' + n);
  return new Float32Array(b.buffer, b.byteOffset, b.byteLength / 4); };
const p = f32('p.bin'), n = f32('n.bin'), uv = f32('uv.bin');
let best = Infinity, out = null;
for (let r = 0; r < reps; r++) {
  const t0 = process.hrtime.bigint();
  out = generateTangents(p, n, uv);
  const dt = Number(process.hrtime.bigint() - t0) / 1e9;
  if (dt < best) best = dt;
}
fs.writeFileSync(dir + '/t.bin', Buffer.from(out.buffer, out.byteOffset, out.byteLength));
fs.writeFileSync(dir + '/time.json', JSON.stringify({ seconds: best }));
"""


def _peer_module() -> Path | None:
    """Path of the npm `mikktspace` CommonJS entry, installing it under build/ if needed."""
    entry = NODE_DIR / "node_modules" / "mikktspace"
    if not entry.is_dir():
        if not (shutil.which("node") and shutil.which("npm")):
            return None
        NODE_DIR.mkdir(parents=True, exist_ok=True)
        try:
            subprocess.run(["npm", "install", "--no-save", "--prefix", str(NODE_DIR),
                            f"mikktspace@{PEER_VERSION}"], check=True, timeout=180,
                           capture_output=True)
        except (subprocess.SubprocessError, OSError):
            return None
    return entry if entry.is_dir() and shutil.which("node") else None


def run_peer(module: Path, p, n, uv, reps: int) -> tuple[np.ndarray, float] | None:
    """Reference tangents (glTF sign: w negated) and its best time, or None if it failed."""
    with tempfile.TemporaryDirectory(dir=NODE_DIR) as tmp:
        for name, arr in (("p.bin", p), ("n.bin", n), ("uv.bin", uv)):
            np.ascontiguousarray(arr, dtype=np.float32).tofile(os.path.join(tmp, name))
        script = Path(tmp) / "peer.js"
        script.write_text(_PEER_JS)
        try:
            subprocess.run(["node", "--max-old-space-size=8192", str(script), str(module), tmp,
                            str(reps)], check=True, timeout=600, capture_output=True)
        except (subprocess.SubprocessError, OSError):
            return None
        t = np.fromfile(os.path.join(tmp, "t.bin"), dtype=np.float32).reshape(-1, 4).copy()
        seconds = json.loads(Path(tmp, "time.json").read_text())["seconds"]
    t[:, 3] = -t[:, 3]
    return t, float(seconds)


def _angles(tan: np.ndarray, ref: np.ndarray, normals: np.ndarray) -> dict:
    fig = oracle.compare(tan, ref, normals)
    ang = fig["angles"]
    if ang.size == 0:
        return dict(p999_deg=0.0, median_deg=0.0, max_deg=0.0, sign_mismatch=0.0)
    return dict(p999_deg=float(np.percentile(ang, 99.9)), median_deg=float(np.median(ang)),
                max_deg=float(ang.max()), sign_mismatch=fig["sign_mismatch"] / fig["compared"])


def _time(fn, reps: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _corpus_cases(limit: int) -> list[dict]:
    """The `limit` largest oracle primitives, decoded by the tests' independent reader."""
    sizes = []
    for npz in oracle.oracle_files():
        with np.load(npz) as d:
            for key, _, _ in oracle.primitive_keys(d):
                sizes.append((d[key].shape[0], npz, key))
    sizes.sort(key=lambda s: -s[0])
    cases = []
    for _, npz, key in sizes[:limit]:
        model = oracle.model_path(npz)
        if model is None:
            continue
        doc = gr.load(model)
        m, p = map(int, key[1:].split("_p"))
        pos, nrm, uv = (oracle.corners(doc, m, p, a) for a in ("POSITION", "NORMAL", "TEXCOORD_0"))
        with np.load(npz) as d:
            ref = d[key]
        rel = npz.relative_to(oracle.ORACLE_DIR)
        cases.append(dict(name=f"{rel.with_suffix('')}:{key}", p=pos, n=nrm, uv=uv, ref=ref))
    return cases


def _synthetic(n_tris: int) -> dict:
    """A wavy height-field grid with smooth normals and a mirrored-u seam, n_tris triangles."""
    nx = int(np.sqrt(n_tris / 2) * 1.414)
    ny = max(1, n_tris // (2 * nx))
    grid, tris = plane_grid(nx, ny, size=(1.0, 1.0))
    x, y = grid[:, 0], grid[:, 1]
    z = 0.05 * np.sin(9 * x) * np.cos(7 * y)
    v = np.stack([x, y, z], 1)
    dzdx = 0.45 * np.cos(9 * x) * np.cos(7 * y)
    dzdy = -0.35 * np.sin(9 * x) * np.sin(7 * y)
    nrm = np.stack([-dzdx, -dzdy, np.ones_like(x)], 1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    uvs = np.stack([np.abs(x - 0.5) * 4, y * 2], 1)
    tris = tris.reshape(-1)
    return dict(name=f"synthetic grid {len(tris) // 3} triangles", p=v[tris].astype(np.float32),
                n=nrm[tris].astype(np.float32), uv=uvs[tris].astype(np.float32), ref=None)


def run(out_dir: Path, quick: bool) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    reps = 1 if quick else 3
    cases = _corpus_cases(2 if quick else 4) + [_synthetic(100_000 if quick else 1_000_000)]
    peer = _peer_module()
    rows = []
    for case in cases:
        p, n, uv = case["p"], case["n"], case["uv"]
        corners = int(p.shape[0])
        row: dict = dict(case=case["name"], corners=corners)
        peer_out = run_peer(peer, p, n, uv, reps) if peer is not None else None
        if peer_out is not None:
            row["peer_seconds"] = peer_out[1]
            row["peer_corners_per_s"] = corners / peer_out[1]
        ref = case["ref"] if case["ref"] is not None else (peer_out[0] if peer_out else None)
        row["reference"] = "oracle" if case["ref"] is not None else ("peer" if ref is not None
                                                                     else None)
        for method in ("mikktspace", "fast"):
            seconds, tan = _time(lambda m=method, p=p, n=n, uv=uv: corner_tangents(p, n, uv, m),
                                 reps)
            entry = dict(seconds=seconds, corners_per_s=corners / seconds)
            if ref is not None:
                entry.update(_angles(tan, ref, n))
            row[method] = entry
        if "peer_seconds" in row:
            row["exact_vs_peer_ratio"] = row["mikktspace"]["corners_per_s"] / \
                row["peer_corners_per_s"]
        rows.append(row)
        print(f"  {row['case']}: exact {row['mikktspace']['corners_per_s']:.3g} c/s, fast "
              f"{row['fast']['corners_per_s']:.3g} c/s"
              + (f", peer {row['peer_corners_per_s']:.3g} c/s, ratio "
                 f"{row['exact_vs_peer_ratio']:.2f}x" if "peer_seconds" in row else ""),
              flush=True)
    result = dict(cases=rows, peer=f"npm mikktspace {PEER_VERSION}" if peer else None,
                  quick=quick)
    ratios = [r["exact_vs_peer_ratio"] for r in rows if "exact_vs_peer_ratio" in r]
    if ratios:
        result["exact_vs_peer_ratio_min"] = min(ratios)
        result["exact_vs_peer_ratio_geomean"] = float(np.exp(np.mean(np.log(ratios))))
    (out_dir / "tangents.json").write_text(json.dumps(result, indent=2))
    _chart(rows, out_dir / "tangents.png")
    return {k: v for k, v in result.items() if k != "cases"} | {
        "cases": [{k: r[k] for k in r if k in ("case", "corners", "exact_vs_peer_ratio")}
                  for r in rows]}


def _chart(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    floor = 1e-7  # the plot's floor for "equal to the reference within float32"
    fig, ax = plt.subplots(figsize=(8, 5.5))
    styles = {"mikktspace": ("o", "tab:blue", "exact (MikkTSpace)"),
              "fast": ("s", "tab:orange", "fast (Lengyel)")}
    for method, (marker, color, label) in styles.items():
        xs = [r[method]["seconds"] for r in rows if "p999_deg" in r[method]]
        ys = [max(r[method]["p999_deg"], floor) for r in rows if "p999_deg" in r[method]]
        ax.scatter(xs, ys, marker=marker, color=color, label=label, s=50)
        for i, r in enumerate(rows):  # labels staggered: corpus points sit close together
            if "p999_deg" in r[method]:
                ax.annotate(r["case"].split(":")[0].split("/")[0][:18],
                            (r[method]["seconds"], max(r[method]["p999_deg"], floor)),
                            fontsize=7, xytext=(4, 3 - 9 * (i % 3)), textcoords="offset points")
    px = [r["peer_seconds"] for r in rows if "peer_seconds" in r]
    if px:
        ax.scatter(px, [floor] * len(px), marker="^", color="tab:green",
                   label="reference (npm mikktspace, wasm)", s=50)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("time per primitive (s, best of runs)")
    ax.set_ylabel("angle to reference tangent, 99.9th percentile (deg)")
    ax.set_title("Tangent generation: time vs angular error")
    ax.axhline(0.01, color="grey", lw=0.8, ls="--")
    ax.text(ax.get_xlim()[0], 0.012, " 0.01 deg target", fontsize=8, color="grey")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
