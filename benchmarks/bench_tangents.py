"""Tangent generation: speed of the exact (MikkTSpace) and fast (Lengyel) methods vs accuracy,
against the reference C, and whole cooks against the peer tools.

Cases: the largest corpus primitives that have an oracle entry, and a mirrored-uv torus of 1M
triangles (100k with --quick; grid cells in order, two triangles per cell, u mirrored across
two meridians). Per case and method: seconds (best of a few runs) and the angle to the
reference tangent (99.9th percentile, median, max; the reference's xyz projected onto the
plane of the unit normal, as tests/test_tangent_oracle.py asserts it, with the same
`tests.support.tangent_oracle.compare`) plus the fraction of corners whose handedness differs.
For the corpus the reference is the oracle; for the torus it is the C reference below.

Peers, each timed on the very same corners in the same run:
* the reference C (../shared/peers/mikktspace-c, `genTangSpaceDefault` alone), built with the
  system compiler into build/bench/ (column skipped without one): ``c_over_kernel`` is its time
  over `cooker.mikktspace.generate`'s, ``c_over_stage`` over the whole tangent stage's
  (`cooker.tangents.corner_tangents`, with the fallback and the last Gram-Schmidt);
* npm `mikktspace` (WebAssembly build of the reference), where Node.js and npm are there.
Compiled kernels: the first run in a fresh process with an empty cache (compiling) and the
next one (loading the cache), each the import plus one small mesh.
Whole cooks of the 1M torus (`himalaya-cook cook --tangents always`) against
`gltf-transform tangents` and `gltfpack -noq -gt`, each a fresh process as a user runs it; the
npm packages are installed under build/bench/node (never into tracked files) and their columns
skipped where npm fails.

Writes tangents.json and tangents.png (time vs angular error, and the cook times) into out_dir.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

from benchmarks.common import save_chart
from cooker import mikktspace
from cooker.tangents import corner_tangents
from tests.support import gltf_reference as gr
from tests.support import mikktspace_c
from tests.support import tangent_oracle as oracle
from tests.support.gltf import GltfBuilder
from tests.support.paths import REPO_ROOT

NODE_DIR = REPO_ROOT / "build" / "bench" / "node"
SMALL_CASE_CORNERS = 1 << 18
SMALL_CASE_REPEATS = 5
PEER_VERSION = "1.1.1"
COOK_PEERS = {"gltf-transform": ("@gltf-transform/cli", "4.5.1"), "gltfpack": ("gltfpack", "1.3.0")}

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


def _npm_package(name: str, version: str) -> Path | None:
    """build/bench/node/node_modules/<name>, installed there by npm if absent; None if it fails.

    Saved to that folder's package.json (exact version): an unsaved package is extraneous,
    and npm removes it when it installs the next one, so each bench reinstalled its peer over
    the previous bench's, and the report could not name their versions."""
    entry = NODE_DIR / "node_modules" / name
    if not entry.is_dir():
        if not (shutil.which("node") and shutil.which("npm")):
            return None
        NODE_DIR.mkdir(parents=True, exist_ok=True)
        try:
            subprocess.run(["npm", "install", "--save-exact", "--prefix", str(NODE_DIR),
                            f"{name}@{version}"], check=True, timeout=300, capture_output=True)
        except (subprocess.SubprocessError, OSError):
            return None
    return entry if entry.is_dir() and shutil.which("node") else None


def _peer_module() -> Path | None:
    """Path of the npm `mikktspace` CommonJS entry (installed under build/ if needed)."""
    return _npm_package("mikktspace", PEER_VERSION)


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


def mirrored_torus(n_tris: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Indexed torus of about n_tris triangles: (positions, normals, uvs, triangles (T, 3)).

    n segments around, m around the tube (n ~ 2.1 m); cells in grid order, two triangles per
    cell, as exporters write quads. u = 8 |2i/n - 1| mirrors the texture across the meridians
    i = 0 and i = n/2, whose vertices are shared by both sides (so only the handedness tells
    the sides apart); v runs once around the tube.
    """
    m = max(3, int(round(np.sqrt(n_tris / 4.25))))
    n = max(4, int(round(n_tris / (2 * m))) // 2 * 2)
    u, v = np.meshgrid(np.arange(n) * 2 * np.pi / n, np.arange(m) * 2 * np.pi / m, indexing="ij")
    r = 1 + 0.35 * np.cos(v)
    pos = np.stack([r * np.cos(u), r * np.sin(u), 0.35 * np.sin(v)], -1).reshape(-1, 3)
    nrm = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    uv = np.stack([np.abs(2 * i / n - 1) * 8, j / m * 2], -1).reshape(-1, 2)
    ia, ja = np.arange(n)[:, None], np.arange(m)[None, :]
    a = (ia * m + ja).ravel()
    b = ((ia + 1) % n * m + ja).ravel()
    c = (ia * m + (ja + 1) % m).ravel()
    d = ((ia + 1) % n * m + (ja + 1) % m).ravel()
    tris = np.stack([a, b, d, a, d, c], 1).reshape(-1, 3)
    return (pos.astype(np.float32), nrm.astype(np.float32), uv.astype(np.float32),
            tris.astype(np.uint32))


def _torus_case(n_tris: int) -> dict:
    pos, nrm, uv, tris = mirrored_torus(n_tris)
    t = tris.reshape(-1)
    return dict(name=f"mirrored-uv torus {tris.shape[0]} triangles", p=pos[t], n=nrm[t],
                uv=uv[t], ref=None, torus=(pos, nrm, uv, tris))


def _png_1x1() -> bytes:
    """A 1x1 RGB PNG (a flat normal map), so that every peer sees a normal-mapped material."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (len(data).to_bytes(4, "big") + kind + data
                + zlib.crc32(kind + data).to_bytes(4, "big"))
    ihdr = (1).to_bytes(4, "big") * 2 + bytes([8, 2, 0, 0, 0])
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(bytes([0, 128, 128, 255]))) + chunk(b"IEND", b""))


def write_torus_glb(path: Path, torus: tuple) -> Path:
    """The torus as one normal-mapped primitive in a .glb (the image beside it)."""
    pos, nrm, uv, tris = torus
    g = GltfBuilder()
    (path.parent / "flat_normal.png").write_bytes(_png_1x1())
    g.doc["images"] = [{"uri": "flat_normal.png"}]
    g.doc["textures"] = [{"source": 0}]
    mat = g.material(normalTexture={"index": 0})
    g.node(mesh=g.mesh([g.primitive(pos, tris, normals=nrm, uv0=uv, material=mat)]))
    return g.write_glb(path)


def _wall(cmd: list[str], reps: int, **kw) -> float | None:
    """Best wall time of a command run `reps` times; None if it fails."""
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        try:
            subprocess.run(cmd, check=True, capture_output=True, timeout=900, **kw)
        except (subprocess.SubprocessError, OSError):
            return None
        best = min(best, time.perf_counter() - t0)
    return best


def _cook_comparison(torus: tuple, out_dir: Path, reps: int) -> dict:
    """Whole-cook seconds of ours and of each peer tool on the torus, and the ratios."""
    work = out_dir / "cook_torus"
    work.mkdir(parents=True, exist_ok=True)
    src = write_torus_glb(work / "torus.glb", torus)
    cmd = [sys.executable, "-m", "cooker.cli", "cook", str(src), "-o", str(work / "torus.hscene"),
           "-q", "--tangents", "always"]
    helptext = subprocess.run([*cmd[:4], "--help"], capture_output=True, text=True, cwd=REPO_ROOT)
    if "--no-cache" in helptext.stdout:  # every repetition cooks, none reads a cached result
        cmd.append("--no-cache")
    ours = _wall(cmd, reps, cwd=REPO_ROOT)
    row: dict = dict(triangles=int(torus[3].shape[0]), ours_seconds=ours)
    args = {"gltf-transform": ["tangents", str(src), str(work / "gt.glb")],
            "gltfpack": ["-i", str(src), "-o", str(work / "gp.glb"), "-noq", "-gt"]}
    for tool, (package, version) in COOK_PEERS.items():
        if _npm_package(package, version) is None:
            continue
        seconds = _wall([str(NODE_DIR / "node_modules" / ".bin" / tool), *args[tool]], reps)
        if seconds is not None:
            row[f"{tool}_seconds"] = seconds
            if ours is not None:
                row[f"ours_over_{tool}"] = ours / seconds
    return row


_COMPILE_PROBE = ("import time; t = time.perf_counter(); import numpy as np; "
                  "from cooker import mikktspace as m; "
                  "p = np.float32([[0, 0, 0], [1, 0, 0], [0, 1, 0]]); "
                  "m.generate(p, np.float32([[0, 0, 1]] * 3), p[:, :2]); "
                  "print(time.perf_counter() - t)")


def _compile_times() -> dict:
    """Seconds to import the kernels and run them once, in a fresh process: with an empty
    cache (numba compiles) and again with the cache the first run wrote."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        out = {}
        for name in ("first_run_seconds", "cached_run_seconds"):
            r = subprocess.run([sys.executable, "-c", _COMPILE_PROBE], capture_output=True,
                               text=True, env=env, cwd=REPO_ROOT, timeout=600)
            out[name] = float(r.stdout.split()[-1]) if r.returncode == 0 else None
    return out


def _case_row(case: dict, peer: Path | None, c_exe: Path | None, reps: int) -> dict:
    p, n, uv = case["p"], case["n"], case["uv"]
    row: dict = dict(case=case["name"], corners=int(p.shape[0]))
    peer_out = run_peer(peer, p, n, uv, reps) if peer is not None else None
    if peer_out is not None:
        row["peer_seconds"] = peer_out[1]
    c_out = None
    if c_exe is not None:
        runs = [mikktspace_c.run(c_exe, p, n, uv) for _ in range(reps)]
        c_out = (runs[0][0], min(r[1] for r in runs))
        row["c_seconds"] = c_out[1]
    ref = case["ref"]
    row["reference"] = "oracle" if ref is not None else "reference C" if c_out else None
    if ref is None and c_out is not None:
        ref = c_out[0]
    row["kernel_seconds"] = _time(lambda: mikktspace.generate(p, n, uv), reps)[0]
    for method in ("mikktspace", "fast"):
        seconds, tan = _time(lambda m=method: corner_tangents(p, n, uv, m), reps)
        entry = dict(seconds=seconds, corners_per_s=row["corners"] / seconds)
        if ref is not None:
            entry.update(_angles(tan, ref, n))
        row[method] = entry
    if "c_seconds" in row:
        row["c_over_kernel"] = row["c_seconds"] / row["kernel_seconds"]
        row["c_over_stage"] = row["c_seconds"] / row["mikktspace"]["seconds"]
    if "peer_seconds" in row:
        row["peer_over_stage"] = row["peer_seconds"] / row["mikktspace"]["seconds"]
    return row


def run(out_dir: Path, quick: bool) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    reps = 1 if quick else 3
    compile_times = _compile_times()  # first: it must find no cache this process wrote
    warm = _torus_case(64)
    mikktspace.generate(warm["p"], warm["n"], warm["uv"])  # cache loaded before any timing
    torus = _torus_case(100_000 if quick else 1_000_000)
    cases = _corpus_cases(2 if quick else 4) + [torus]
    peer = _peer_module()
    c_exe = mikktspace_c.build(out_dir / "mikktspace-c")
    rows = []
    for case in cases:
        # A corpus mesh takes ~10 ms: best of 3 of that is one scheduler hiccup from the
        # truth on a shared machine, so small cases repeat more (same count for every side).
        small = case["p"].shape[0] < SMALL_CASE_CORNERS
        row = _case_row(case, peer, c_exe, reps * SMALL_CASE_REPEATS if small else reps)
        rows.append(row)
        print(f"  {row['case']}: kernel {row['kernel_seconds']:.3f} s, stage "
              f"{row['mikktspace']['seconds']:.3f} s"
              + (f", C {row['c_seconds']:.3f} s ({row['c_over_kernel']:.2f}x kernel)"
                 if "c_seconds" in row else ""), flush=True)
    cook = _cook_comparison(torus["torus"], out_dir, 1 if quick else 2)
    print(f"  cook {cook}", flush=True)
    result = dict(cases=rows, compile=compile_times, cook=cook, quick=quick,
                  peer=f"npm mikktspace {PEER_VERSION}" if peer else None,
                  reference_c=str(c_exe) if c_exe else None)
    ratios = [r["c_over_kernel"] for r in rows if "c_over_kernel" in r]
    if ratios:
        result["c_over_kernel_min"] = min(ratios)
    (out_dir / "tangents.json").write_text(json.dumps(result, indent=2))
    _chart(rows, cook, out_dir / "tangents.png")
    keys = ("case", "corners", "c_over_kernel", "c_over_stage")
    return {k: v for k, v in result.items() if k != "cases"} | {
        "cases": [{k: r[k] for k in r if k in keys} for r in rows]}


def _chart(rows: list[dict], cook: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    floor = 1e-7  # the plot's floor for "equal to the reference within float32"
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5.5), width_ratios=(3, 2))
    styles = {"mikktspace": ("o", "tab:blue", "exact (MikkTSpace) stage"),
              "fast": ("s", "tab:orange", "fast (Lengyel) stage")}
    for method, (marker, color, label) in styles.items():
        pts = [(r[method]["seconds"], max(r[method]["p999_deg"], floor), r["case"])
               for r in rows if "p999_deg" in r[method]]
        ax.scatter([x for x, _, _ in pts], [y for _, y, _ in pts], marker=marker, color=color,
                   label=label, s=50)
        for i, (x, y, name) in enumerate(pts):  # labels staggered: points sit close together
            ax.annotate(name.split(":")[0].split("/")[0][:18], (x, y), fontsize=7,
                        xytext=(4, 3 - 9 * (i % 3)), textcoords="offset points")
    for key, marker, color, label in (("c_seconds", "^", "tab:green", "reference C (cc -O2)"),
                                      ("peer_seconds", "v", "tab:olive", "npm mikktspace (wasm)"),
                                      ("kernel_seconds", "x", "tab:blue", "mikktspace kernel")):
        xs = [r[key] for r in rows if key in r]
        if xs:
            ax.scatter(xs, [floor] * len(xs), marker=marker, color=color, label=label, s=50)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("time per primitive (s, best of runs)")
    ax.set_ylabel("angle to reference tangent, 99.9th percentile (deg)")
    ax.set_title("Tangent generation: time vs angular error")
    ax.axhline(0.01, color="grey", lw=0.8, ls="--")
    ax.text(ax.get_xlim()[0], 0.012, " 0.01 deg target", fontsize=8, color="grey")
    ax.legend(loc="upper right", fontsize=8)
    bars = [(k.removesuffix("_seconds"), v) for k, v in cook.items()
            if k.endswith("_seconds") and v is not None]
    bx.barh([b[0] for b in bars], [b[1] for b in bars], color="tab:gray")
    for y, (_, v) in enumerate(bars):
        bx.text(v, y, f" {v:.2f} s", va="center", fontsize=8)
    bx.set_xlabel("seconds, whole process")
    bx.set_title(f"Cook of the torus ({cook.get('triangles', 0)} triangles)")
    save_chart(fig, path)
