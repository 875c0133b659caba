"""End to end: `cook --tangents always` puts MikkTSpace's tangent on every corner's vertex.

The oracle (../shared/oracle/tangents) has the reference tangent of every unwelded corner in
source order. Cooking with `--order source` keeps triangle order, so corner k of source triangle t
maps to corner k of the cooked triangle that came from t; only triangles whose corners collapse in
the weld are missing, and those are exactly the triangles with two bitwise-identical corners
(position, normal, uv), which the test finds independently. Each cooked vertex's tangent must then
be the tangent of every corner that maps to it: this is what proves the unweld -> generate ->
reweld pipeline (a last-write-wins scatter, as the old renderer did, fails here on UV seams).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import runtime
from cooker.cook import CookOptions, cook
from cooker.vertices import VertexOptions
from tests.support import gltf_reference as gr
from tests.support.tangent_oracle import (
    P999_MAX_DEG,
    compare,
    corners,
    model_path,
    oracle_files,
    primitive_keys,
)

# Oracle files of models with no POSITION+NORMAL+TEXCOORD_0 primitive hold no key: nothing to cook.
CASES = [p for p in oracle_files() if primitive_keys(np.load(p))]


@pytest.mark.parametrize("npz", CASES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_cooked_vertices_carry_the_reference_tangent_of_each_corner(npz: Path,
                                                                     tmp_path: Path) -> None:
    model = model_path(npz)
    assert model is not None
    data = np.load(npz)
    keys = primitive_keys(data)
    out = tmp_path / "out.hscene"
    cook(model, out, CookOptions(order="source", vertex=VertexOptions(tangents="always")))
    scene = runtime.open(out)
    doc = gr.load(model)
    row_of = {(int(m["group_id"]), int(m["primitive"])): i for i, m in enumerate(scene.meshes)}
    angles, mismatched = [], 0
    for key, m, p in keys:
        pos, nrm, uv = (corners(doc, m, p, a) for a in ("POSITION", "NORMAL", "TEXCOORD_0"))
        ref = data[key]
        bits = np.concatenate([pos.view(np.uint32), nrm.view(np.uint32), uv.view(np.uint32)],
                              axis=1).reshape(-1, 3, 8)
        collapsed = ((bits[:, 0] == bits[:, 1]).all(1) | (bits[:, 1] == bits[:, 2]).all(1)
                     | (bits[:, 0] == bits[:, 2]).all(1))
        row = row_of[(m, p)]
        tris = scene.mesh_indices(row)
        assert tris.shape[0] == int(np.count_nonzero(~collapsed)), key
        kept = np.repeat(~collapsed, 3)
        cooked = scene.mesh_vertices(row)["tangent"][tris.reshape(-1)]
        # Positions prove the corner mapping before tangents are compared.
        assert np.array_equal(scene.mesh_vertices(row)["position"][tris.reshape(-1)], pos[kept])
        fig = compare(cooked, ref[kept], nrm[kept])
        angles.append(fig["angles"])
        mismatched += fig["sign_mismatch"]
        t = scene.mesh_vertices(row)["tangent"]
        assert np.isfinite(t).all() and set(np.unique(t[:, 3])) <= {-1.0, 1.0}
    ang = np.concatenate(angles)
    p999 = float(np.percentile(ang, 99.9)) if ang.size else 0.0
    print(f"\n{npz.parent.name}: cooked corners {ang.size}, p99.9 {p999:.2e} deg, "
          f"max {ang.max(initial=0):.2e} deg, sign mismatches {mismatched}")
    assert mismatched == 0
    assert p999 <= P999_MAX_DEG
