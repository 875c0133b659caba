"""Mesh repair with pymeshlab, carrying every per-vertex attribute through by vertex id.

Why this shape: pymeshlab's cleaning filters know nothing of glTF attributes (they keep a
position, a normal, a quality), and some of them merge or split vertices. So each step is run on
a fresh pymeshlab mesh whose per-vertex *quality* holds the step input's vertex id and whose
per-face quality holds the face id; after the filter those two arrays say where every surviving
vertex and face came from, and positions and all attributes are gathered from the input through
them. The gathered values are bit-exact copies; pymeshlab's own (float64) output positions are
only checked against them.

A step is *refused* for a primitive (the primitive is left as it was before that step and the
reason recorded) when gathering would change what a triangle looks like: when some output face's
corners, compared as full vertices (position + every attribute), differ from its source face's
corners. That happens when duplicate-vertex removal, which compares positions only, would merge
two vertices with different UVs or normals (every texture seam). A filter that raises (coherent
re-orientation of a non-manifold mesh) is refused the same way.

Which steps change the set of non-degenerate world-space triangles (tested):

================================  ===========================================================
step                              effect on the non-degenerate triangles
================================  ===========================================================
duplicate_vertices                none: positions are equal by definition; MeshLab also drops
                                  faces with a repeated vertex index (zero area) here
duplicate_faces                   removes repeats: faces on the same three vertices, in *either*
                                  winding, so a reversed twin (a two-sided wall) goes too
null_faces                        none: removes only zero-area faces
non_manifold_edges                removes faces until no edge has more than two faces
non_manifold_vertices             none: splits a vertex (displacement 0), triangles keep positions
orient_coherently                 same unordered triangles; flips the winding of some
unreferenced_vertices             none
================================  ===========================================================

Invariants: output positions/attributes are rows of the input's (``vertex_map`` says which);
output faces are input faces (``face_map``), in their input order, possibly with corners rotated
or reversed; NaN/Inf positions raise ValueError; an empty primitive passes through with every step
skipped.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import pymeshlab

from .group_rows import group_rows
from .mesh_input import check_mesh

LEVELS = ("none", "basic", "full")

_FILTERS: dict[str, tuple[str, dict]] = {
    "duplicate_vertices": ("meshing_remove_duplicate_vertices", {}),
    "duplicate_faces": ("meshing_remove_duplicate_faces", {}),
    "null_faces": ("meshing_remove_null_faces", {}),
    "non_manifold_edges": ("meshing_repair_non_manifold_edges", {"method": "Remove Faces"}),
    "non_manifold_vertices": ("meshing_repair_non_manifold_vertices", {"vertdispratio": 0.0}),
    "orient_coherently": ("meshing_re_orient_faces_coherently", {}),
    "unreferenced_vertices": ("meshing_remove_unreferenced_vertices", {}),
}

STEPS = {
    "none": (),
    "basic": ("duplicate_vertices", "duplicate_faces", "null_faces", "unreferenced_vertices"),
    "full": (
        "duplicate_vertices",
        "duplicate_faces",
        "null_faces",
        "non_manifold_edges",
        "non_manifold_vertices",
        "orient_coherently",
        "unreferenced_vertices",
    ),
}
"""Unreferenced vertices go last: removing faces is what leaves vertices unreferenced."""

CHANGES_TRIANGLES = frozenset({"duplicate_faces", "non_manifold_edges", "orient_coherently"})
"""Steps whose purpose is to change the (oriented) set of non-degenerate triangles."""


@dataclass(frozen=True)
class RepairOptions:
    level: str = "none"

    def __post_init__(self) -> None:
        if self.level not in LEVELS:
            raise ValueError(f"repair level must be one of {LEVELS}, got {self.level!r}")


@dataclass(frozen=True)
class StepStats:
    name: str
    status: str  # "applied", "refused" or "skipped"
    reason: str = ""
    vertices_removed: int = 0
    vertices_added: int = 0
    faces_removed: int = 0
    faces_flipped: int = 0
    seconds: float = field(default=0.0, compare=False)


@dataclass(frozen=True)
class RepairStats:
    """Per-step counts for the metadata, plus provenance maps for the caller."""

    level: str
    steps: tuple[StepStats, ...]
    vertex_map: np.ndarray = field(compare=False, repr=False)  # (V',) output -> input vertex
    face_map: np.ndarray = field(compare=False, repr=False)  # (T',) output -> input triangle

    def to_dict(self) -> dict:
        """Deterministic summary for metadata (no timings, no arrays)."""
        steps = []
        for s in self.steps:
            d = dataclasses.asdict(s)
            del d["seconds"]
            steps.append(d)
        return {"level": self.level, "steps": steps}


def _run_filter(
    positions: np.ndarray, indices: np.ndarray, step: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One pymeshlab filter -> (vertex ids, face ids, faces in output vertex ids, out positions)."""
    mesh = pymeshlab.Mesh(
        vertex_matrix=positions.astype(np.float64),
        face_matrix=indices.astype(np.int32),
        v_scalar_array=np.arange(len(positions), dtype=np.float64),
        f_scalar_array=np.arange(len(indices), dtype=np.float64),
    )
    ms = pymeshlab.MeshSet()
    ms.add_mesh(mesh)
    name, kwargs = _FILTERS[step]
    getattr(ms, name)(**kwargs)
    out = ms.current_mesh()
    vids = out.vertex_scalar_array().astype(np.int64)
    fids = out.face_scalar_array().astype(np.int64)
    return vids, fids, out.face_matrix().astype(np.int64), out.vertex_matrix()


def _doubled_normals(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    tri = p.astype(np.float64)[t]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def repair_primitive(
    positions: np.ndarray,
    indices: np.ndarray,
    attributes: dict[str, np.ndarray],
    options: RepairOptions = RepairOptions(),
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], RepairStats]:
    """Run the level's steps in order; see the module docstring for what each may change.

    attributes: any per-vertex arrays (normal, uv0, uv1, tangent, colour, ...), first axis V;
    they come back gathered through the same vertex map as positions.
    Returns (positions (V',3) float32, indices (T',3) uint32, attributes, stats).
    """
    return run_steps(positions, indices, attributes, STEPS[options.level], options.level)


def run_steps(
    positions: np.ndarray,
    indices: np.ndarray,
    attributes: dict[str, np.ndarray],
    steps_to_run: tuple[str, ...],
    level: str = "custom",
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], RepairStats]:
    """`repair_primitive` for an explicit step list (tests and the bench run steps one by one)."""
    unknown = set(steps_to_run) - set(_FILTERS)
    if unknown:
        raise ValueError(f"unknown repair steps {sorted(unknown)}; known: {sorted(_FILTERS)}")
    p, t, attrs = check_mesh(positions, indices, attributes)
    vmap = np.arange(len(p), dtype=np.int64)
    fmap = np.arange(len(t), dtype=np.int64)
    # Classes of the *input* vertices (vmap indexes them): equal iff position and every
    # attribute are bit-equal, which is what a refused step must not merge.
    _, classes = group_rows(p, *attrs.values())
    steps: list[StepStats] = []
    for step in steps_to_run:
        if len(t) == 0:
            if step == "unreferenced_vertices" and len(vmap):  # with no face, none is referenced
                steps.append(StepStats(step, "applied", vertices_removed=len(vmap)))
                vmap = vmap[:0]
            else:
                steps.append(StepStats(step, "skipped", "no triangles"))
            continue
        cur_p = p[vmap]
        t0 = time.perf_counter()
        try:
            vids, fids, faces, out_pos = _run_filter(cur_p, t, step)
        except pymeshlab.PyMeshLabException as exc:
            reason = str(exc).strip().splitlines()[-1]
            steps.append(StepStats(step, "refused", reason, seconds=time.perf_counter() - t0))
            continue
        seconds = time.perf_counter() - t0
        new_vmap = vmap[vids]
        new_t = faces
        # Refuse when a surviving face would show different full vertices than its source face.
        before = np.sort(classes[vmap[t[fids]]], axis=1)
        after = np.sort(classes[new_vmap[new_t]], axis=1)
        moved = not np.array_equal(out_pos, p[new_vmap].astype(np.float64))
        if moved or not np.array_equal(before, after):
            bad = int((before != after).any(axis=1).sum())
            reason = (
                "pymeshlab moved vertices"
                if moved
                else f"would change the attributes of {bad} faces (merges vertices that differ "
                "in UV/normal/other attributes, e.g. at texture seams)"
            )
            steps.append(StepStats(step, "refused", reason, seconds=seconds))
            continue
        n_before = _doubled_normals(p[vmap], t[fids])
        n_after = _doubled_normals(p[new_vmap], new_t)
        flipped = int((np.einsum("ij,ij->i", n_before, n_after) < 0.0).sum())
        kept_v = np.unique(vids).size
        steps.append(
            StepStats(
                step,
                "applied",
                vertices_removed=len(vmap) - kept_v,
                vertices_added=len(vids) - kept_v,
                faces_removed=len(t) - len(fids),
                faces_flipped=flipped,
                seconds=seconds,
            )
        )
        vmap, t, fmap = new_vmap, new_t, fmap[fids]
    out_attrs = {k: v[vmap] for k, v in attrs.items()}
    stats = RepairStats(level, tuple(steps), vmap, fmap)
    return p[vmap], t.astype(np.uint32), out_attrs, stats
