"""Walk the default scene and produce one world matrix per placed mesh copy.

Invariants:
* The default scene is `scene`, else scene 0; a file without scenes places nothing. A caller
  may choose another scene by index or name (`cook --scene`).
* Depth-first pre-order over each root in order, children in order; iterative (an explicit stack,
  no recursion limit). A node reached twice (a cycle, or a child with two parents) is an error.
* world = parent @ local, local = `matrix` (column-major in the JSON) or T @ R @ S, in float64.
* EXT_mesh_gpu_instancing: each copy k of a node is world @ (T_k @ R_k @ S_k), copies in
  accessor order, directly after the node in traversal order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pygltflib import Node

from .accessors import AccessorReader
from .errors import Code
from .gltf_io import Document, json_number

INSTANCING = "EXT_mesh_gpu_instancing"

# Peak bytes a cook holds per placement (world matrix, its float32 copy, the instancing TRS
# temporaries) and per mesh instance (placement x primitive: instance and TLAS rows, world
# boxes from 8 corners, Morton keys), measured on the resident size of cooks of 10^6 instances.
_IDENTITY = np.eye(4)
PLACEMENT_BYTES = 600
INSTANCE_BYTES = 700


@dataclass(frozen=True)
class Placements:
    """Every placed mesh copy, in traversal order."""

    node: np.ndarray  # (K,) int64 glTF node index
    mesh: np.ndarray  # (K,) int64 glTF mesh index
    world: np.ndarray  # (K, 4, 4) float64, column-vector convention
    scene: int | None  # the scene that was walked, None if the file has none


@dataclass(frozen=True)
class TraversalStats:
    nodes_visited: int
    instanced_copies: int
    scene: int | None


def quat_to_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (x, y, z, w) -> (N, 3, 3) rotation matrices, float64."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - z * w)
    r[:, 0, 2] = 2 * (x * z + y * w)
    r[:, 1, 0] = 2 * (x * y + z * w)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - x * w)
    r[:, 2, 0] = 2 * (x * z - y * w)
    r[:, 2, 1] = 2 * (y * z + x * w)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def trs_matrices(t: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(N,3) translations, (N,4) quaternions, (N,3) scales -> (N,4,4) T @ R @ S."""
    n = t.shape[0]
    m = np.zeros((n, 4, 4))
    m[:, :3, :3] = quat_to_matrices(r) * np.asarray(s, dtype=np.float64)[:, None, :]
    m[:, :3, 3] = t
    m[:, 3, 3] = 1.0
    return m


def choose_scene(doc: Document, choice: int | str | None = None) -> int | None:
    """The scene to walk: `choice` (an index, or a scene's name) when given, else `scene`,
    else scene 0; None for a file without scenes (and no choice).

    A choice that names no scene, or a name two scenes share, is E_REFERENCE (exit 1): the
    option asks for something the file does not have."""
    scenes = doc.gltf.scenes or []
    if choice is None:
        scene = doc.gltf.scene if doc.gltf.scene is not None else (0 if scenes else None)
        if scene is not None and (not isinstance(scene, int) or isinstance(scene, bool)
                                  or not 0 <= scene < len(scenes)):
            raise doc.error(Code.REFERENCE, "/scene", f"scene {scene!r} does not exist")
        return scene
    if isinstance(choice, int):
        if not 0 <= choice < len(scenes):
            raise doc.error(Code.REFERENCE, "/scenes", f"scene {choice} was asked for; the "
                            f"file has {len(scenes)} scene{'' if len(scenes) == 1 else 's'}")
        return choice
    named = [i for i, s in enumerate(scenes) if s.name == choice]
    if len(named) != 1:
        why = "no scene has" if not named else f"scenes {named} share"
        raise doc.error(Code.REFERENCE, "/scenes", f"scene {choice!r} was asked for; {why} "
                        "that name")
    return named[0]


def traverse(doc: Document, reader: AccessorReader,
             choice: int | str | None = None) -> tuple[Placements, TraversalStats]:
    """Why: instances, TLAS entries and world AABBs all derive from these placements.

    `choice` picks a scene other than the default (`choose_scene`)."""
    g = doc.gltf
    nodes = g.nodes or []  # at most Limits.max_nodes: the loader checks the array before records
    scenes = g.scenes or []
    scene = choose_scene(doc, choice)
    empty = Placements(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4, 4)), None)
    if scene is None:
        return empty, TraversalStats(0, 0, None)
    roots = scenes[scene].nodes or []
    if not isinstance(roots, list):
        raise doc.error(Code.SCHEMA, f"/scenes/{scene}/nodes", "must be an array")
    n_meshes = len(g.meshes or [])

    locals_ = _local_matrices(doc)
    order = _walk(doc, roots, scene)
    _charge_placements(doc, reader, [i for i, _ in order], n_meshes)
    # Blocks of placements (one per mesh node; k copies for an instanced node), joined once at
    # the end: no Python work per instanced copy.
    out_node: list[np.ndarray] = []
    out_world: list[np.ndarray] = []
    copies = 0
    worlds = np.empty((len(order), 4, 4))
    for pos, (index, parent) in enumerate(order):  # pre-order: a parent's world comes first
        # a root's world is I @ local, not local itself: the product turns -0.0 into +0.0,
        # and the file stores the bits
        worlds[pos] = (_IDENTITY if parent < 0 else worlds[parent]) @ locals_[index]
        node = nodes[index]
        if node.mesh is not None:
            mats, instanced = _mesh_node_worlds(doc, reader, index, node, worlds[pos],
                                                n_meshes)
            copies += mats.shape[0] if instanced else 0
            out_node.append(np.full(mats.shape[0], index, dtype=np.int64))
            out_world.append(mats)

    node_arr = np.concatenate(out_node) if out_node else np.zeros(0, np.int64)
    # Per node, not per copy; nodes outside the scene may hold anything (never read then).
    node_mesh = np.array([n.mesh if type(n.mesh) is int else -1 for n in nodes], dtype=np.int64)
    mesh_arr = node_mesh[node_arr]
    world_arr = (np.concatenate(out_world) if out_world else np.zeros((0, 4, 4))).astype(
        np.float64)
    _check_worlds(doc, node_arr, world_arr)
    return (Placements(node_arr, mesh_arr, world_arr, scene),
            TraversalStats(len(order), copies, scene))


def _walk(doc: Document, roots: list[object], scene: int) -> list[tuple[int, int]]:
    """The scene's nodes depth-first in pre-order, each with its parent's position in the list
    (-1 for a root); a node reached twice, a missing node or a bad children array is refused."""
    nodes = doc.gltf.nodes or []
    visited = np.zeros(len(nodes), dtype=bool)
    order: list[tuple[int, int]] = []
    stack = [(root, -1, f"/scenes/{scene}/nodes/{i}") for i, root in enumerate(roots)][::-1]
    while stack:
        index, parent, ptr = stack.pop()
        if type(index) is not int or not 0 <= index < len(nodes):
            raise doc.error(Code.REFERENCE, ptr, f"node {index!r} does not exist")
        if visited[index]:
            raise doc.error(Code.NODE_GRAPH, f"/nodes/{index}", "node reached twice: a cycle or "
                            "a node with more than one parent")
        visited[index] = True
        order.append((index, parent))
        children = nodes[index].children or []
        if not isinstance(children, list):
            raise doc.error(Code.SCHEMA, f"/nodes/{index}/children", "must be an array")
        here = len(order) - 1
        for c in range(len(children) - 1, -1, -1):
            stack.append((children[c], here, f"/nodes/{index}/children/{c}"))
    return order


def _charge_placements(doc: Document, reader: AccessorReader, order: list[int],
                       n_meshes: int) -> None:
    """Every placement the walk will make, charged before any world matrix exists: 256 nodes
    sharing one 2^18-copy instancing accessor are 2^26 instances (tens of GB) and are refused
    here, in milliseconds, naming the node at which the budget runs out."""
    assert doc.budget is not None
    for index in order:
        node = (doc.gltf.nodes or [])[index]
        if node.mesh is None:
            continue
        if type(node.mesh) is not int or not 0 <= node.mesh < n_meshes:
            raise doc.error(Code.REFERENCE, f"/nodes/{index}/mesh",
                            f"mesh {node.mesh!r} does not exist")
        exts = node.extensions if isinstance(node.extensions, dict) else {}
        inst = exts.get(INSTANCING)
        copies = 1 if inst is None else _instance_count(doc, reader, index, inst)
        primitives = len(doc.gltf.meshes[node.mesh].primitives or [])
        doc.budget.charge(copies * (PLACEMENT_BYTES + INSTANCE_BYTES * primitives),
                          f"/nodes/{index}", f"placing {copies} "
                          f"{'copy' if copies == 1 else 'copies'} of a mesh of {primitives} "
                          f"primitive{'' if primitives == 1 else 's'}")


def _mesh_node_worlds(doc: Document, reader: AccessorReader, index: int, node: Node,
                      world: np.ndarray, n_meshes: int) -> tuple[np.ndarray, bool]:
    """(k, 4, 4) world matrices of a mesh node (k copies with EXT_mesh_gpu_instancing), and
    whether the node is instanced."""
    # node.mesh names an existing mesh: _charge_placements checked every mesh node first
    exts = node.extensions or {}
    if not isinstance(exts, dict):
        raise doc.error(Code.SCHEMA, f"/nodes/{index}/extensions", "must be an object")
    inst = exts.get(INSTANCING)
    if inst is None:
        return world[None], False
    return world @ _instancing_matrices(doc, reader, index, inst), True


def _instance_count(doc: Document, reader: AccessorReader, node: int, ext: object) -> int:
    """The declared copy count of an instanced node (its first attribute's accessor count),
    read without decoding; `_instancing_matrices` checks the rest."""
    attrs = ext.get("attributes") if isinstance(ext, dict) else None
    for name in ("TRANSLATION", "ROTATION", "SCALE"):
        if isinstance(attrs, dict) and name in attrs:
            ptr = f"/nodes/{node}/extensions/{INSTANCING}/attributes/{name}"
            return reader.count(attrs[name], ptr)
    return 1  # no usable attribute: _instancing_matrices refuses the node


def _check_worlds(doc: Document, node_arr: np.ndarray, world_arr: np.ndarray) -> None:
    """Every world matrix finite and within float32, the precision the file stores."""
    if not np.all(np.isfinite(world_arr)):
        bad = int(node_arr[np.nonzero(~np.isfinite(world_arr).all(axis=(1, 2)))[0][0]])
        raise doc.error(Code.NON_FINITE, f"/nodes/{bad}", "world transform is not finite")
    if world_arr.size and float(np.abs(world_arr).max()) > float(np.finfo(np.float32).max):
        bad = int(node_arr[np.nonzero(np.abs(world_arr).max(axis=(1, 2))
                                      > np.finfo(np.float32).max)[0][0]])
        raise doc.error(Code.NON_FINITE, f"/nodes/{bad}", "world transform overflows float32, "
                        "the precision the scene file stores")


def _local_matrices(doc: Document) -> np.ndarray:
    """(N, 4, 4) local matrices of every node: `matrix` (column-major in the JSON) or T @ R @ S.

    The JSON values are read per node (they are Python objects), the matrices computed in one
    vectorized pass: per node, numpy's call overhead made 4M nodes take minutes."""
    nodes = doc.gltf.nodes or []
    n = len(nodes)
    t, r, s = np.zeros((n, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), np.ones((n, 3))
    given: list[int] = []
    matrices: list[np.ndarray] = []
    for i, node in enumerate(nodes):  # per node, not per vertex
        ptr = f"/nodes/{i}"
        if node.matrix is not None:
            given.append(i)
            matrices.append(_floats(doc, node.matrix, 16, f"{ptr}/matrix"))
            continue
        if node.translation is not None:
            t[i] = _floats(doc, node.translation, 3, f"{ptr}/translation")
        if node.rotation is not None:  # the spec's range of a unit quaternion's components
            r[i] = _floats(doc, node.rotation, 4, f"{ptr}/rotation", bound=1.0)
        if node.scale is not None:
            s[i] = _floats(doc, node.scale, 3, f"{ptr}/scale")
    out = trs_matrices(t, r, s)
    if given:
        out[given] = np.stack(matrices).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    return out


def _floats(doc: Document, value: object, n: int, ptr: str,
            bound: float = float(np.finfo(np.float32).max)) -> np.ndarray:
    """`n` JSON numbers, each finite (E_NON_FINITE) and within [-bound, bound] (E_SCHEMA; the
    default bound is float32's range: an integer of 400 digits must not reach numpy)."""
    if not isinstance(value, list | tuple) or len(value) != n:
        raise doc.error(Code.SCHEMA, ptr, f"must be an array of {n} numbers")
    if all(type(v) is float or type(v) is int for v in value):
        try:  # the common case, checked as a whole; the element loop below names the culprit
            arr = np.array(value, dtype=np.float64)
        except OverflowError:  # an integer past float64
            arr = None
        if arr is not None and bool(np.all(np.abs(arr) <= bound)):  # NaN compares False
            return arr
    return np.array([json_number(doc, v, f"{ptr}/{k}", -bound, bound)
                     for k, v in enumerate(value)], dtype=np.float64)


def _instancing_matrices(doc: Document, reader: AccessorReader, node: int,
                         ext: object) -> np.ndarray:
    ptr = f"/nodes/{node}/extensions/{INSTANCING}"
    attrs = ext.get("attributes") if isinstance(ext, dict) else None
    if not isinstance(attrs, dict) or not attrs:
        raise doc.error(Code.SCHEMA, ptr, "needs a non-empty attributes object")
    arrays: dict[str, np.ndarray] = {}
    for name, width in (("TRANSLATION", 3), ("ROTATION", 4), ("SCALE", 3)):
        if name in attrs:
            arr = reader.floats(attrs[name], f"{ptr}/attributes/{name}").astype(np.float64)
            if arr.shape[1] != width:
                raise doc.error(Code.ACCESSOR, f"{ptr}/attributes/{name}",
                                f"must have {width} components")
            if not np.all(np.isfinite(arr)):
                raise doc.error(Code.NON_FINITE, f"{ptr}/attributes/{name}", "NaN or Inf")
            arrays[name] = arr
    if not arrays:
        raise doc.error(Code.SCHEMA, ptr, "no TRANSLATION, ROTATION or SCALE attribute")
    counts = {a.shape[0] for a in arrays.values()}
    if len(counts) != 1:
        raise doc.error(Code.COUNT_MISMATCH, ptr, "instancing attributes have different counts")
    n = counts.pop()
    t = arrays.get("TRANSLATION", np.zeros((n, 3)))
    r = arrays.get("ROTATION", np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))
    s = arrays.get("SCALE", np.ones((n, 3)))
    return trs_matrices(t, r, s)
