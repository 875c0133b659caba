"""MikkTSpace tangents against the reference's own output, corner by corner, on the corpus.

The oracle (../shared/oracle/tangents, see its README) holds, per public corpus primitive, the
npm `mikktspace` 1.1.1 (a WebAssembly build of the reference) result on unwelded corners in
source order, glTF sign convention. Corners are decoded here by
tests/support/gltf_reference.py, an independent reader that imports nothing from `cooker`, with
normals exactly as the file stores them (the oracle was made that way), and fed to
cooker.tangents.corner_tangents.

Compared per corner whose reference tangent is non-degenerate (|xyz| > 0.5 and not the
reference's untouched default (1, 0, 0, +1)):
* handedness: identical on 100 % of corners;
* direction: angle between our xyz and the reference's xyz projected onto the plane of the
  normalised normal, 99.9th percentile <= 0.01 deg. The projection is needed because the
  reference projects with the normal as given, which is off unit length in quantized and some
  authored files (up to ~0.2 deg off-plane there); ours must be orthogonal to the unit normal,
  so no valid output can be closer than that. The raw angle is reported alongside.
* fallback only where the reference has nothing: no corner gets our orthonormal fallback where
  the reference produced a tangent.
Measured maxima are printed (pytest -s) per model.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cooker import mikktspace
from cooker.tangents import corner_tangents_with_stats
from tests.support import gltf_reference as gr
from tests.support.metrics import angle_deg
from tests.support.tangent_oracle import (
    ORACLE_DIR,
    P999_MAX_DEG,
    compare,
    corners,
    defined,
    model_path,
    oracle_files,
    primitive_keys,
)


@pytest.mark.skipif(not ORACLE_DIR.is_dir(), reason="../shared/oracle/tangents absent")
@pytest.mark.parametrize("npz", oracle_files(), ids=lambda p: str(p.relative_to(ORACLE_DIR)))
def test_mikktspace_matches_reference_per_corner(npz: Path) -> None:
    model = model_path(npz)
    assert model is not None, f"no corpus model for {npz}"
    doc = gr.load(model)
    data = np.load(npz)
    if not primitive_keys(data):
        pytest.skip("the oracle has no primitive with POSITION, NORMAL and TEXCOORD_0 here")
    angles, raws, compared, mismatched, fell_back_wrongly = [], [], 0, 0, 0
    for key, m, p in primitive_keys(data):
        pos, nrm, uv = (corners(doc, m, p, a) for a in ("POSITION", "NORMAL", "TEXCOORD_0"))
        ref = data[key]
        assert ref.shape == (pos.shape[0], 4), f"{key}: oracle has {ref.shape}, decoded {pos.shape}"
        tan, stats = corner_tangents_with_stats(pos, nrm, uv, "mikktspace")
        fig = compare(tan, ref, nrm)
        angles.append(fig["angles"])
        raws.append(fig["raw"])
        compared += fig["compared"]
        mismatched += fig["sign_mismatch"]
        # The stage falls back exactly where the algorithm produced nothing; a corner where the
        # reference produced a tangent must never be one of them.
        produced = mikktspace.generate(pos, nrm, uv).valid
        assert stats.fallback_corners == int(np.sum(~produced))
        fell_back_wrongly += int(np.sum(~produced & defined(ref)))
    ang = np.concatenate(angles) if angles else np.zeros(0)
    raw = np.concatenate(raws) if raws else np.zeros(0)
    p999 = float(np.percentile(ang, 99.9)) if ang.size else 0.0
    print(f"\n{npz.relative_to(ORACLE_DIR)}: corners compared {compared}, in-plane angle "
          f"p99.9 {p999:.2e} deg max {ang.max(initial=0):.2e} deg; raw angle p99.9 "
          f"{(np.percentile(raw, 99.9) if raw.size else 0):.2e} max {raw.max(initial=0):.2e}; "
          f"sign mismatches {mismatched}")
    assert mismatched == 0, f"{mismatched} corners with the wrong handedness"
    assert p999 <= P999_MAX_DEG, f"99.9th percentile angle {p999} deg > {P999_MAX_DEG}"
    assert fell_back_wrongly == 0, f"{fell_back_wrongly} corners fell back where the reference " \
                                   "has a tangent"


def _authored_cases() -> list[Path]:
    out = []
    for npz in oracle_files():
        model = model_path(npz)
        if model is None:
            continue
        gltf = gr.load(model).gltf
        if any("TANGENT" in prim.get("attributes", {})
               for mesh in gltf.get("meshes", []) for prim in mesh.get("primitives", [])):
            out.append(npz)
    return out


@pytest.mark.skipif(not ORACLE_DIR.is_dir(), reason="../shared/oracle/tangents absent")
@pytest.mark.parametrize("npz", _authored_cases(), ids=lambda p: str(p.relative_to(ORACLE_DIR)))
def test_authored_tangents_reported_against_reference(npz: Path) -> None:
    """Informs, does not judge: how far a model's shipped TANGENTs are from the reference.

    Fails only if the authored data cannot be lined up with the oracle corner for corner.
    """
    doc = gr.load(model_path(npz))
    data = np.load(npz)
    lines = []
    for key, m, p in primitive_keys(data):
        if "TANGENT" not in doc.gltf["meshes"][m]["primitives"][p]["attributes"]:
            continue
        authored = corners(doc, m, p, "TANGENT")
        ref = data[key]
        assert authored.shape == ref.shape, f"{key}: authored {authored.shape} vs {ref.shape}"
        ok = defined(ref)
        ang = angle_deg(authored[ok, :3], ref[ok, :3])
        same = float(np.mean(np.sign(authored[ok, 3]) == ref[ok, 3])) if ok.any() else 1.0
        lines.append(f"{key}: median {np.median(ang) if ang.size else 0:.3f} deg, p99 "
                     f"{np.percentile(ang, 99) if ang.size else 0:.3f} deg, max "
                     f"{ang.max(initial=0):.2f} deg, same sign {same:.2%}")
    print(f"\nauthored TANGENT vs reference, {npz.relative_to(ORACLE_DIR)}:\n  "
          + "\n  ".join(lines))
