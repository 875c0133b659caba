"""Cooked-file checks: `runtime.open`'s own verdict, then bounds that the runtime trusts.

Why so little here: structure, CRCs and every cross-reference are `runtime.checks`' job, the
one checker the writer and every loader also run, and its `SceneFormatError` carries the stable
code reported as it is (finite vertices and transforms, DEGENERATE flags that match the
triangle counts, metadata bounds and types included, so open, validate and inspect agree). What
remains is what a reader does not re-derive and so never checks: that each mesh AABB contains
its vertices and each instance AABB its transformed mesh box (culling and BVH builds rely on
both), a min/max reduction per mesh and eight transformed corners per instance.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime import format as fmt
from runtime.checks import SceneFormatError
from runtime.scene import open as open_scene

from ..compile import world_aabbs
from ..findings import Findings, first_locations
from .config import ValidateConfig


def validate_scene(path: Path, config: ValidateConfig) -> Findings:
    out = Findings(str(path), config.max_locations)
    try:
        with open_scene(path) as s:
            check_bounds(s.vertices, s.meshes, s.instances, out)
    except SceneFormatError as exc:
        out.add(exc.code.value, "", exc.reason)
    return out


def check_bounds(vertices: np.ndarray, meshes: np.ndarray, instances: np.ndarray,
                 out: Findings) -> None:
    """E_HSCENE_AABB for mesh boxes that miss a vertex and instance boxes that miss their
    transformed mesh box; degenerate meshes have no geometry to bound and are skipped."""
    k = out.max_locations
    nonempty = meshes["vertex_count"] > 0
    live = nonempty & ((meshes["flags"] & fmt.MeshFlags.DEGENERATE) == 0)
    if live.any():
        # Meshes tile the vertex array in order (runtime.open checked it), so reduceat over the
        # starts of the non-empty meshes yields exactly each one's own vertex range.
        first = meshes["first_vertex"][nonempty].astype(np.int64)
        pos = vertices["position"]
        bad_mesh = np.zeros(meshes.shape[0], dtype=bool)
        bad_mesh[nonempty] = (np.any(meshes["aabb_min"][nonempty]
                                     > np.minimum.reduceat(pos, first, axis=0), axis=1)
                              | np.any(meshes["aabb_max"][nonempty]
                                       < np.maximum.reduceat(pos, first, axis=0), axis=1))
        bad_mesh &= live
        if bad_mesh.any():
            out.add("E_HSCENE_AABB", "/sections/MESHES", "mesh AABBs do not contain their "
                    "vertices", count=int(bad_mesh.sum()),
                    locations=first_locations(bad_mesh, "/sections/MESHES", k))
    if instances.shape[0]:
        mid = instances["mesh_id"].astype(np.int64)
        with np.errstate(over="ignore", invalid="ignore"):  # a box past float32: a finding
            lo, hi = world_aabbs(meshes["aabb_min"][mid], meshes["aabb_max"][mid],
                                 instances["transform"].astype(np.float64))
        bad = live[mid] & (np.any(instances["aabb_min"] > lo, axis=1)
                           | np.any(instances["aabb_max"] < hi, axis=1))
        if bad.any():
            out.add("E_HSCENE_AABB", "/sections/INSTANCES", "instance world AABBs do not "
                    "contain their transformed mesh box", count=int(bad.sum()),
                    locations=first_locations(bad, "/sections/INSTANCES", k))
