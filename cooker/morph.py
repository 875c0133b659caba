"""Morph targets: the static pose of every placed mesh, from its default weights.

Why a stage: a cooked scene is static, and the pose a viewer shows before any animation plays
is the one the default weights give: `mesh.weights`, overridden per node by `node.weights`
(zeros where neither is given). A mesh whose pose weights are non-zero cooks to its posed
attributes: base + sum_k w_k * target_k for POSITION, NORMAL, TANGENT (xyz; w is kept) and
TEXCOORD_0/1, accumulated in float64 and rounded once to float32. Normals and tangents are
renormalised by the vertex stage as any authored ones are; a primitive without NORMAL gets
flat normals of its posed positions.

Placements of one mesh with different node weights are different geometry: the first pose met
in traversal order keeps the mesh's own group (its index), every further pose becomes a group
appended after the glTF meshes, and those placements are moved to it. A mesh whose every pose
is all zeros is returned as it came (the file's bytes do not change), and target accessors of
zero weights are never decoded.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .accessors import AccessorReader
from .errors import Code
from .gltf_io import Document, json_number
from .ingest import ATTRIBUTE_WIDTHS, VERTEX_BYTES, SourcePrimitive
from .scene_graph import Placements

_MORPHED = {"POSITION": "positions", "NORMAL": "normals", "TANGENT": "tangents",
            "TEXCOORD_0": "uv0", "TEXCOORD_1": "uv1"}

Pose = tuple[float, ...]


@dataclass
class MorphStats:
    """What was posed; `poses` maps each posed group back to its glTF mesh and weights."""

    posed_meshes: int = 0
    pose_groups: int = 0  # groups appended for placements whose node weights differ
    poses: list[dict[str, Any]] = field(default_factory=list)

    def as_metadata(self) -> dict[str, Any]:
        """The metadata's record: empty where nothing was posed (the file's bytes stay)."""
        return dataclasses.asdict(self) if self.poses else {}


def pose_meshes(doc: Document, reader: AccessorReader, meshes: list[list[SourcePrimitive]],
                placements: Placements
                ) -> tuple[list[list[SourcePrimitive]], Placements, MorphStats]:
    """(primitives per group, placements moved to their pose's group, stats).

    `meshes` is the ingest's output (one list per glTF mesh); the result extends it with one
    group per extra pose. Malformed weights are E_SCHEMA, a target whose count differs from its
    primitive's POSITION E_COUNT_MISMATCH, naming the property.
    """
    stats = MorphStats()
    raw_meshes = doc.raw_json.get("meshes")
    raw_meshes = raw_meshes if isinstance(raw_meshes, list) else []
    node_poses = _node_poses(doc, raw_meshes, placements)
    out = list(meshes)
    slot_of: dict[tuple[int, Pose], int] = {}
    for m, prims in enumerate(meshes):
        n_targets = _target_count(doc, raw_meshes[m], m) if m < len(raw_meshes) else 0
        if n_targets == 0:
            continue
        default = _weights(doc, raw_meshes[m].get("weights"), n_targets, f"/meshes/{m}/weights")
        poses = node_poses.get(m) or [default]
        for k, pose in enumerate(dict.fromkeys(poses)):  # distinct, in traversal order
            slot = m if k == 0 else len(out)
            slot_of[(m, pose)] = slot
            posed = [_pose(doc, reader, raw_meshes[m], src, pose) for src in prims]
            if slot == m:
                out[m] = posed
            else:
                out.append(posed)
                stats.pose_groups += 1
            if any(pose) or slot != m:
                stats.poses.append({"mesh": m, "group": slot, "weights": list(pose)})
        stats.posed_meshes += int(any(any(p) for p in poses))
    if stats.pose_groups == 0:
        return out, placements, stats
    return out, _moved(doc, placements, raw_meshes, slot_of), stats


def _node_poses(doc: Document, raw_meshes: list[Any], placements: Placements
                ) -> dict[int, list[Pose]]:
    """Per glTF mesh, the pose of each placing node in traversal order (once per node)."""
    out: dict[int, list[Pose]] = {}
    nodes = doc.raw_json.get("nodes") or []
    seen: set[int] = set()
    for node, mesh in zip(placements.node.tolist(), placements.mesh.tolist(), strict=True):
        if node in seen or mesh >= len(raw_meshes):
            continue
        seen.add(node)
        n_targets = _target_count(doc, raw_meshes[mesh], mesh)
        if n_targets == 0:
            continue
        weights = nodes[node].get("weights") if isinstance(nodes[node], dict) else None
        if weights is None:
            weights = raw_meshes[mesh].get("weights")
            ptr = f"/meshes/{mesh}/weights"
        else:
            ptr = f"/nodes/{node}/weights"
        out.setdefault(mesh, []).append(_weights(doc, weights, n_targets, ptr))
    return out


def _moved(doc: Document, placements: Placements, raw_meshes: list[Any],
           slot_of: dict[tuple[int, Pose], int]) -> Placements:
    """The placements with each node's copies moved to its pose's group (per node, not per
    instanced copy)."""
    nodes = doc.raw_json.get("nodes") or []
    uniq, inverse = np.unique(placements.node, return_inverse=True)
    first = np.zeros(uniq.shape[0], dtype=np.int64)
    first[inverse[::-1]] = np.arange(inverse.shape[0])[::-1]  # a placement of each node
    group = placements.mesh[first].copy()
    for u, node in enumerate(uniq.tolist()):
        mesh = int(group[u])
        n_targets = _target_count(doc, raw_meshes[mesh], mesh)
        if n_targets == 0:
            continue
        weights = nodes[node].get("weights")
        ptr = f"/nodes/{node}/weights"
        if weights is None:
            weights, ptr = raw_meshes[mesh].get("weights"), f"/meshes/{mesh}/weights"
        group[u] = slot_of[(mesh, _weights(doc, weights, n_targets, ptr))]
    return dataclasses.replace(placements, mesh=group[inverse])


def _target_count(doc: Document, mesh: Any, m: int) -> int:
    """The mesh's number of morph targets: every primitive must have the same (glTF)."""
    prims = mesh.get("primitives") if isinstance(mesh, dict) else None
    counts = set()
    for p, prim in enumerate(prims if isinstance(prims, list) else []):
        targets = prim.get("targets") if isinstance(prim, dict) else None
        if targets is None:
            counts.add(0)
            continue
        if not isinstance(targets, list) or not all(isinstance(t, dict) for t in targets):
            raise doc.error(Code.SCHEMA, f"/meshes/{m}/primitives/{p}/targets",
                            "must be an array of objects")
        counts.add(len(targets))
    if len(counts) > 1:
        raise doc.error(Code.SCHEMA, f"/meshes/{m}/primitives", "primitives of one mesh have "
                        f"different numbers of morph targets ({sorted(counts)})")
    return counts.pop() if counts else 0


def _weights(doc: Document, value: object, n: int, ptr: str) -> Pose:
    """`n` finite weights (zeros when absent); -0.0 reads as 0.0 so equal poses compare equal."""
    if value is None:
        return (0.0,) * n
    if not isinstance(value, list) or len(value) != n:
        raise doc.error(Code.SCHEMA, ptr, f"must be an array of {n} numbers, one per morph "
                        "target")
    return tuple(float(json_number(doc, v, f"{ptr}/{k}")) + 0.0 for k, v in enumerate(value))


def _pose(doc: Document, reader: AccessorReader, mesh: dict[str, Any], src: SourcePrimitive,
          pose: Pose) -> SourcePrimitive:
    """`src` with its targets' deltas added at `pose`; `src` itself for an all-zero pose."""
    if not any(pose):
        return src
    ptr = f"/meshes/{src.mesh}/primitives/{src.primitive}"
    targets = mesh["primitives"][src.primitive].get("targets") or []
    n = src.positions.shape[0]
    assert doc.budget is not None
    doc.budget.charge(VERTEX_BYTES * n, ptr, "posing the primitive's morph targets")
    changes: dict[str, np.ndarray] = {}
    for name, attr in _MORPHED.items():
        base = getattr(src, attr)
        if base is None:
            continue
        width = 3 if name == "TANGENT" else ATTRIBUTE_WIDTHS[name]
        acc = np.zeros((n, width), dtype=np.float64)
        touched = False
        for k, (w, target) in enumerate(zip(pose, targets, strict=True)):
            if w == 0.0 or target.get(name) is None:
                continue
            tptr = f"{ptr}/targets/{k}/{name}"
            delta = reader.floats(target[name], tptr)
            if delta.shape != (n, width):
                code = Code.COUNT_MISMATCH if delta.shape[0] != n else Code.ACCESSOR
                raise doc.error(code, tptr, f"a {name} target must be {n} x {width} (POSITION's "
                                f"count), is {delta.shape[0]} x {delta.shape[1]}")
            if not np.all(np.isfinite(delta)):
                raise doc.error(Code.NON_FINITE, tptr, "NaN or Inf")
            acc += w * delta.astype(np.float64)
            touched = True
        if touched:
            posed = base.astype(np.float64)
            posed[:, :width] += acc
            with np.errstate(over="ignore"):
                out = posed.astype(np.float32)
            if not np.all(np.isfinite(out)):
                raise doc.error(Code.NON_FINITE, f"{ptr}/targets", f"the posed {name} leaves "
                                "float32's range")
            changes[attr] = out
    return dataclasses.replace(src, **changes) if changes else src
