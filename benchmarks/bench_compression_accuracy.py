"""Tangent accuracy against compression: cooked tangents of compressed and quantized files
against those of the uncompressed original, and the angle as a function of quantization bits.

Every file is cooked in process with `--tangents always` (MikkTSpace on every primitive with a
UV set), so the tangents compared are the ones the cooker derives from what each file stores:
the compressed file's quantized positions, normals and UVs against the original's floats.

* Corpus variants: each model of `../shared/corpus-compressed` (its `SOURCE.json` names the
  uncompressed source in `../shared/corpus`) and each of its six variants (gltfpack `-c`,
  `-cc`, `-cc -mi`, `-cc -ce khr`, glTF-Transform `draco` and `meshopt`). A variant that fails
  to cook is a row with its error, not a missing row.
* Bits: `gltfpack -vp B -vn B -vt B` of each source model at B = 8, 10, 12, 14, 16, and `-noq`
  (no quantization: what gltfpack's re-packing alone changes) as the anchor. npm `gltfpack` is
  installed into build/bench/node when absent (`bench_tangents._npm_package`); the section is
  skipped where npm cannot install it.

Compressed files merge, split and reorder meshes and triangles, and quantize positions, so
corners are matched in world space, not by index: every triangle corner of the variant's cook
goes to the nearest corner of the original's cook in (position, uv0, normal) space, each part
scaled by its tolerance (one quantization step of the model's world extent and of its UV
range; a fixed 0.25 on unit normals, which only keeps the two sides of a hard edge apart), in
the Chebyshev norm, and counts as matched when that distance is at most 1 (every part within
its tolerance). The angle of a matched corner is the in-plane one: both tangents projected onto
the plane of the original's world normal (`tests.support.metrics`); a sign mismatch is a
corner whose world bitangent sign (w times the sign of the instance matrix's determinant)
differs. Reported per row: p50, p99 and max angle over matched corners, sign mismatches, the
matched fraction of the variant's corners. Corners of triangles with no UV area in the
original (collinear UVs: MikkTSpace has nothing to follow, both cooks hold the fallback frame,
which depends on each file's local axes) are counted apart with their own max, not in the
angle statistics. Unmatched corners are mostly UV sets a tool dropped: gltfpack removes the
texture coordinates of untextured materials, so those corners have no UV to match, and their
tangents are the fallback.

Writes compression_accuracy.json, compression_accuracy_bits.png (p50/p99/max against bits,
log-scale y, one line per model) and compression_accuracy_variants.png.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench_tangents import COOK_PEERS, NODE_DIR, _npm_package
from tests.support.compressed import COMPRESSED_DIR
from tests.support.metrics import angle_deg, onto_plane
from tests.support.paths import CORPUS_DIR

VARIANTS = ("gltfpack_c", "gltfpack_cc", "gltfpack_cc_mi", "gltfpack_cc_khr",
            "gltf-transform_meshopt", "gltf-transform_draco")
VARIANT_BITS = {"position": 14, "uv": 12}
"""What every corpus variant was written with (gltfpack's and glTF-Transform's defaults): the
matcher's position and UV tolerances are one step at these bits."""
BITS = (8, 10, 12, 14, 16)
QUICK_BITS = (8, 16)
QUICK_MODELS = ("Avocado", "DamagedHelmet")
NORMAL_TOLERANCE = 0.25
"""Per component, on unit normals: wide enough for 8-bit normals (a step is 1/127), narrow
enough that the two faces of a hard edge (normals tens of degrees apart) are never matched."""
UV_DEGENERATE = 1e-10
"""A triangle's UV area at most this times the squared UV range counts as none (exactly
collinear UVs stored as floats land a few ulps off zero)."""
PLOT_FLOOR_DEG = 1e-4
"""Angles below this are drawn at it (a log axis has no zero)."""


@dataclass(frozen=True)
class Corners:
    """Every placed triangle corner of a cooked scene, in world space, float64."""

    position: np.ndarray  # (C, 3)
    uv: np.ndarray  # (C, 2) uv0
    normal: np.ndarray  # (C, 3) unit
    tangent: np.ndarray  # (C, 3)
    sign: np.ndarray  # (C,) world bitangent sign, +-1

    def __len__(self) -> int:
        return int(self.position.shape[0])


def scene_corners(scene: Any) -> Corners:
    """A cooked scene's corners through each instance's matrix: positions and tangents by M,
    normals by M's inverse transpose, and the sign flipped where M mirrors (det < 0), since a
    mirrored frame's cross(N, T) turns the other way."""
    parts: list[tuple[np.ndarray, ...]] = []
    for inst in scene.instances:
        k = int(inst["mesh_id"])
        idx = scene.mesh_indices(k)
        if idx.size == 0:
            continue
        v = scene.mesh_vertices(k)[idx.ravel()]
        t = inst["transform"].astype(np.float64)
        m = t[:3, :3]
        normal = v["normal"].astype(np.float64) @ np.linalg.inv(m)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
        tangent = v["tangent"].astype(np.float64)
        parts.append((v["position"].astype(np.float64) @ m.T + t[:3, 3],
                      v["uv0"].astype(np.float64), normal, tangent[:, :3] @ m.T,
                      np.where(tangent[:, 3] < 0, -1.0, 1.0) * math.copysign(1.0,
                                                                            np.linalg.det(m))))
    if not parts:
        return Corners(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 3)),
                       np.zeros(0))
    return Corners(*(np.concatenate(p) for p in zip(*parts, strict=True)))


def tolerances(ref: Corners, position_bits: int, uv_bits: int) -> tuple[float, float]:
    """One quantization step at the given bits: of the reference's largest world extent for
    positions, of its largest UV range for UVs (a quantizer's grid spans at most that much)."""
    def step(values: np.ndarray, bits: int) -> float:
        extent = float(np.max(values.max(axis=0) - values.min(axis=0))) if len(values) else 0.0
        return max(extent, 1e-12) / (2 ** bits - 1)

    return step(ref.position, position_bits), step(ref.uv, uv_bits)


def _per_triangle_mean(values: np.ndarray) -> np.ndarray:
    """Each corner's triangle's mean of `values` (corners come in triangles of three, in any
    rotation: the mean is the same for all three and for every rotation)."""
    mean = values.reshape(-1, 3, values.shape[1]).mean(axis=1)
    return np.repeat(mean, 3, axis=0)


def match_corners(got: Corners, ref: Corners, position_tol: float, uv_tol: float,
                  normal_tol: float = NORMAL_TOLERANCE) -> np.ndarray:
    """For each corner of `got`, the index of its nearest corner of `ref` in (position, uv,
    normal) scaled by the tolerances, Chebyshev norm; -1 where none lies within them all."""
    from scipy.spatial import cKDTree

    def features(c: Corners) -> np.ndarray:
        return np.hstack([c.position / position_tol, c.uv / uv_tol, c.normal / normal_tol,
                          _per_triangle_mean(c.position) / position_tol,
                          _per_triangle_mean(c.uv) / uv_tol])

    if len(got) == 0 or len(ref) == 0:
        return np.full(len(got), -1, np.int64)
    dist, index = cKDTree(features(ref)).query(features(got), k=1, p=np.inf,
                                               distance_upper_bound=1.0 + 1e-9)
    return np.where(np.isfinite(dist), index, -1).astype(np.int64)


def uv_degenerate(c: Corners) -> np.ndarray:
    """Corners whose triangle has no UV area (collinear or coincident UVs, relative to the
    UV range): MikkTSpace has no UV gradient there, so the tangent is the cooker's fallback,
    an arbitrary frame that no UV data defines, on either side of a comparison."""
    if len(c) == 0:
        return np.zeros(0, bool)
    uv = c.uv.reshape(-1, 3, 2)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    extent = float(np.max(c.uv.max(axis=0) - c.uv.min(axis=0)))
    return np.repeat(area <= UV_DEGENERATE * max(extent, 1e-300) ** 2, 3)


def tangent_statistics(got: Corners, ref: Corners, match: np.ndarray) -> dict[str, Any]:
    """In-plane angle (degrees) and sign agreement of the matched corners: both tangents onto
    the plane of the reference's normal. Corners whose projected tangent vanishes on either
    side have no direction to compare (`undefined`); corners whose original triangle has no UV
    area compare two fallback frames (`uv_degenerate`, their own max beside): both are left
    out of p50/p99/max and the sign count, which measure what compression does to tangents
    that the UVs define."""
    ok = match >= 0
    r = match[ok]
    a = onto_plane(got.tangent[ok], ref.normal[r])
    b = onto_plane(ref.tangent[r], ref.normal[r])
    defined = (np.linalg.norm(a, axis=1) > 1e-12) & (np.linalg.norm(b, axis=1) > 1e-12)
    flat = uv_degenerate(ref)[r]
    angles = angle_deg(a[defined & ~flat], b[defined & ~flat])
    flat_angles = angle_deg(a[defined & flat], b[defined & flat])
    mismatched = int(np.count_nonzero((got.sign[ok] != ref.sign[r]) & ~flat))
    out: dict[str, Any] = {
        "corners": len(got), "reference_corners": len(ref), "matched": int(ok.sum()),
        "matched_fraction": float(ok.mean()) if len(got) else 0.0,
        "compared": int(angles.size), "undefined": int((~defined).sum()),
        "uv_degenerate": int(flat.sum()),
        "uv_degenerate_max_deg": float(flat_angles.max()) if flat_angles.size else None,
        "sign_mismatches": mismatched,
        "sign_mismatch_fraction": mismatched / angles.size if angles.size else 0.0}
    if angles.size:
        out |= {"p50_deg": float(np.percentile(angles, 50)),
                "p99_deg": float(np.percentile(angles, 99)), "max_deg": float(angles.max())}
    else:
        out |= {"p50_deg": None, "p99_deg": None, "max_deg": None}
    return out


def compare(got: Corners, ref: Corners, position_bits: int, uv_bits: int) -> dict[str, Any]:
    """Match `got` to `ref` within one step at the given bits, then the tangent statistics."""
    ptol, utol = tolerances(ref, position_bits, uv_bits)
    stats = tangent_statistics(got, ref, match_corners(got, ref, ptol, utol))
    return stats | {"position_tolerance": ptol, "uv_tolerance": utol}


# --- cooking --------------------------------------------------------------------------------

def cook_corners(path: Path, work: Path) -> tuple[Corners, float]:
    """`path` cooked with `--tangents always` (in process, written under `work`), its corners,
    and the cook's seconds."""
    import runtime
    from cooker.cook import CookOptions, cook
    from cooker.vertices import VertexOptions

    out = work / f"{path.parent.name}-{path.stem}.hscene"
    t0 = time.perf_counter()
    cook(path, out, CookOptions(vertex=VertexOptions(tangents="always")))
    seconds = time.perf_counter() - t0
    with runtime.open(out) as scene:
        corners = scene_corners(scene)
    out.unlink()
    return corners, seconds


def _row(name: str, path: Path, ref: Corners, work: Path, bits: tuple[int, int]) -> dict[str, Any]:
    """One compared file: its statistics, or the error that stopped its cook."""
    try:
        corners, seconds = cook_corners(path, work)
    except Exception as exc:  # a variant that fails to cook is a result, not a crash
        return {"file": name, "error": f"{type(exc).__name__}: {exc}"[:500]}
    return {"file": name, "cook_s": round(seconds, 4)} | compare(corners, ref, *bits)


def _models(quick: bool) -> list[tuple[str, Path]]:
    models = []
    for folder in sorted(p for p in COMPRESSED_DIR.iterdir() if p.is_dir()):
        if quick and folder.name not in QUICK_MODELS:
            continue
        source = json.loads((folder / "SOURCE.json").read_text(encoding="utf-8"))["source"]
        models.append((folder.name, CORPUS_DIR / source))
    return models


def _variant_rows(model: str, ref: Corners, work: Path) -> list[dict[str, Any]]:
    bits = (VARIANT_BITS["position"], VARIANT_BITS["uv"])
    rows = []
    for variant in VARIANTS:
        path = COMPRESSED_DIR / model / f"{variant}.glb"
        if path.is_file():
            rows.append({"model": model, "variant": variant}
                        | _row(f"{model}/{variant}", path, ref, work, bits))
    return rows


def _gltfpack() -> Path | None:
    package, version = COOK_PEERS["gltfpack"]
    if _npm_package(package, version) is None:
        return None
    exe = NODE_DIR / "node_modules" / ".bin" / "gltfpack"
    return exe if exe.exists() else None


def _bits_rows(model: str, source: Path, ref: Corners, exe: Path, bits: tuple[int, ...],
               work: Path) -> list[dict[str, Any]]:
    """gltfpack of the source at each bit depth (and -noq), each compared to the original."""
    rows = []
    for b in (*bits, None):
        flags = ["-noq"] if b is None else ["-vp", str(b), "-vn", str(b), "-vt", str(b)]
        out = work / model / f"{model}_{'noq' if b is None else b}.glb"
        out.parent.mkdir(parents=True, exist_ok=True)
        row: dict[str, Any] = {"model": model, "bits": b, "flags": " ".join(flags)}
        proc = subprocess.run([str(exe), "-i", str(source), "-o", str(out), *flags],
                              capture_output=True, text=True, timeout=600)
        if proc.returncode != 0 or not out.is_file():
            rows.append(row | {"error": f"gltfpack exited {proc.returncode}: "
                                        f"{proc.stderr.strip()[-400:]}"})
            continue
        row["gltfpack_warnings"] = [ln for ln in proc.stderr.splitlines() if "Warning" in ln]
        # the matcher's step is the one gltfpack quantized with; -noq: the 16-bit step
        rows.append(row | _row(f"{model}/{out.stem}", out, ref, work, (b or 16, b or 16)))
    return rows


def run(out_dir: Path, quick: bool) -> dict[str, Any]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not COMPRESSED_DIR.is_dir():
        return {"skipped": f"no compressed corpus at {COMPRESSED_DIR}"}
    bits = QUICK_BITS if quick else BITS
    exe = _gltfpack()
    variants: list[dict[str, Any]] = []
    by_bits: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="hbench-compression-accuracy") as tmp:
        work = Path(tmp)
        for model, source in _models(quick):
            try:
                ref, _ = cook_corners(source, work)
            except Exception as exc:  # the original itself: every row of the model fails
                variants.append({"model": model, "variant": "(original)",
                                 "error": f"{type(exc).__name__}: {exc}"[:500]})
                continue
            mine = _variant_rows(model, ref, work)
            packed = _bits_rows(model, source, ref, exe, bits, work) if exe else []
            for r in mine + packed:
                print(f"  {_line(r)}", flush=True)
            variants += mine
            by_bits += packed
    result = {"variants": variants, "bits": by_bits, "bit_depths": list(bits), "quick": quick,
              "variant_tolerance_bits": VARIANT_BITS, "normal_tolerance": NORMAL_TOLERANCE,
              "gltfpack": f"npm gltfpack {COOK_PEERS['gltfpack'][1]}" if exe else None}
    if exe is None:
        result["bits_skipped"] = "npm could not install gltfpack"
    (out_dir / "compression_accuracy.json").write_text(json.dumps(result, indent=2))
    _chart_bits(by_bits, list(bits), out_dir / "compression_accuracy_bits.png")
    _chart_variants(variants, out_dir / "compression_accuracy_variants.png")
    failures = [r["file"] if "file" in r else r["model"] for r in variants + by_bits
                if "error" in r]
    worst = max((r["max_deg"] for r in variants if r.get("max_deg") is not None), default=None)
    return {"variant_rows": len(variants), "bits_rows": len(by_bits), "failures": failures,
            "variants_worst_max_deg": worst,
            "min_matched_fraction": min((r["matched_fraction"] for r in variants + by_bits
                                         if "matched_fraction" in r), default=None)}


def _line(r: dict[str, Any]) -> str:
    name = r.get("file", r.get("model"))
    if "error" in r:
        return f"{name}: FAILED {r['error'][:160]}"
    fmt = (lambda v: "-" if v is None else f"{v:.3g}")  # noqa: E731
    return (f"{name}: p50 {fmt(r['p50_deg'])} p99 {fmt(r['p99_deg'])} max {fmt(r['max_deg'])} "
            f"deg, sign {r['sign_mismatches']}, matched {r['matched_fraction']:.4f}")


# --- charts ---------------------------------------------------------------------------------

STATS = (("p50_deg", "p50"), ("p99_deg", "p99"), ("max_deg", "max"))


def _plotted(v: float | None) -> float:
    return np.nan if v is None else max(v, PLOT_FLOOR_DEG)


def _chart_bits(rows: list[dict[str, Any]], bits: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2), sharey=True)
    anchor = max(bits) + 2
    models = sorted({r["model"] for r in rows})
    for ax, (key, label) in zip(axes, STATS, strict=True):
        for k, model in enumerate(models):
            mine = {r["bits"]: r for r in rows if r["model"] == model}
            color = plt.cm.tab10(k % 10)
            blank = all(r.get(key) is None for r in mine.values())
            ax.plot(bits, [_plotted(mine.get(b, {}).get(key)) for b in bits], "o-",
                    color=color, label=model + (" (no UV area: not compared)" if blank else ""))
            ax.plot([anchor], [_plotted(mine.get(None, {}).get(key))], "s", color=color)
        ax.set_yscale("log")
        ax.set_xticks([*bits, anchor], [*map(str, bits), "-noq"])
        ax.set_xlabel("gltfpack -vp/-vn/-vt bits")
        ax.set_title(f"{label} tangent angle to the original's cook")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel(f"degrees, in-plane (log; < {PLOT_FLOOR_DEG:g} drawn at it)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=8)
    if not rows:
        fig.suptitle("no gltfpack rows (npm could not install gltfpack)")
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _chart_variants(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = sorted({r["model"] for r in rows})
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2), sharey=True)
    width = 0.8 / len(VARIANTS)
    x = np.arange(len(models))
    for ax, (key, label) in zip(axes, STATS, strict=True):
        for k, variant in enumerate(VARIANTS):
            mine = {r["model"]: r for r in rows if r["variant"] == variant}
            ax.bar(x + (k - (len(VARIANTS) - 1) / 2) * width,
                   [_plotted(mine.get(m, {}).get(key)) for m in models], width, label=variant,
                   color=plt.cm.tab10(k))
        ax.set_yscale("log")
        ax.set_xticks(x, models, rotation=40, ha="right", fontsize=8)
        ax.set_title(f"{label} tangent angle, compressed corpus")
        ax.grid(True, axis="y", which="both", alpha=0.3)
    axes[0].set_ylabel(f"degrees, in-plane (log; < {PLOT_FLOOR_DEG:g} drawn at it)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=6, fontsize=8)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    print(json.dumps(run(Path(sys.argv[1] if len(sys.argv) > 1 else "build/bench"),
                         "--quick" in sys.argv), indent=2))
