"""An independent, minimal glTF 2.0 reader: the yardstick the cooker is measured against.

It imports nothing from `cooker` on purpose. A test that compared the cooker with its own ingest
code would pass whatever that code does; this module re-derives every number a test checks from
the glTF specification alone, with plain `json` + `numpy`, so a shared misreading needs two
independent mistakes.

What it does (and deliberately no more):

* `.gltf` with external or base64 data-URI buffers, and `.glb` (JSON + BIN chunk).
* Accessors: every component type, ``normalized`` (spec formulas, computed in float64 and rounded
  once to float32, which is the correctly rounded value), ``byteStride``, matrix column padding,
  sparse substitution, accessors without a bufferView (zeros).
* The default scene (``scene``, else scene 0), depth-first pre-order, world matrices in float64 as
  ``parent @ (matrix or T @ R @ S)``; ``EXT_mesh_gpu_instancing`` copies as ``world @ T @ R @ S``
  of each copy, copy-major (all primitives of copy 0, then copy 1, ...).
* Strips and fans expanded per the spec: strip triangle i is (i, i+1, i+2) for even i and
  (i, i+2, i+1) for odd i; fan triangle i is (0, i+1, i+2).

Counting functions read accessor counts only, so they also work for Draco- or meshopt-compressed
primitives whose data this module cannot decode.
"""

from __future__ import annotations

import base64
import json
import struct
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN = 4, 5, 6
POINTS = 0
LINE_MODES = (1, 2, 3)  # LINES, LINE_LOOP, LINE_STRIP
TRIANGLE_MODES = (TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN)

COMPONENT_DTYPES = {
    5120: np.dtype("<i1"),
    5121: np.dtype("<u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
TYPE_SHAPES = {
    "SCALAR": (1, 1),
    "VEC2": (1, 2),
    "VEC3": (1, 3),
    "VEC4": (1, 4),
    "MAT2": (2, 2),
    "MAT3": (3, 3),
    "MAT4": (4, 4),
}  # (columns, rows)

_GLB_MAGIC = 0x46546C67
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942


@dataclass
class Document:
    path: Path
    gltf: dict[str, Any]
    buffers: list[bytes]


@dataclass(frozen=True)
class InstancePair:
    """One (node, triangle primitive) placement, one per instanced copy."""

    node: int
    mesh: int
    primitive: int
    world: np.ndarray  # (4, 4) float64, column vectors


@dataclass(frozen=True)
class PrimitiveStats:
    """Per-primitive counts over every mesh of the file (each mesh once)."""

    triangle_primitives: int
    points_primitives: int
    lines_primitives: int
    triangle_primitives_without_normal: int
    primitives_without_indices: int


# ---------------------------------------------------------------------------------------------
# Loading


def load(path: str | Path) -> Document:
    """Parse a `.gltf` or `.glb` and read every buffer it references."""
    path = Path(path)
    raw = path.read_bytes()
    bin_chunk: bytes | None = None
    if raw[:4] == b"glTF":
        magic, version, length = struct.unpack_from("<III", raw, 0)
        assert magic == _GLB_MAGIC and version == 2 and length <= len(raw), "bad GLB header"
        at, gltf = 12, None
        while at + 8 <= length:
            chunk_len, chunk_type = struct.unpack_from("<II", raw, at)
            body = raw[at + 8:at + 8 + chunk_len]
            if chunk_type == _CHUNK_JSON:
                gltf = json.loads(body.decode("utf-8"))
            elif chunk_type == _CHUNK_BIN and bin_chunk is None:
                bin_chunk = body
            at += 8 + chunk_len
        assert gltf is not None, "GLB without a JSON chunk"
    else:
        gltf = json.loads(raw.decode("utf-8"))
    buffers = []
    for i, buf in enumerate(gltf.get("buffers", [])):
        uri = buf.get("uri")
        if uri is None and buf.get("extensions", {}).get("EXT_meshopt_compression", {}).get(
                "fallback"):
            data = bytes(buf["byteLength"])  # meshopt fallback: no data; never decoded here
        elif uri is None:
            assert i == 0 and bin_chunk is not None, f"buffer {i} has no uri and no GLB BIN chunk"
            data = bin_chunk
        elif uri.startswith("data:"):
            data = base64.b64decode(uri.split(",", 1)[1])
        else:
            data = (path.parent / urllib.parse.unquote(uri)).read_bytes()
        assert len(data) >= buf["byteLength"], f"buffer {i} shorter than its byteLength"
        buffers.append(data[:buf["byteLength"]])
    return Document(path=path, gltf=gltf, buffers=buffers)


def _view_bytes(doc: Document, view_index: int) -> tuple[bytes, int, int, int | None]:
    view = doc.gltf["bufferViews"][view_index]
    return (doc.buffers[view["buffer"]], view.get("byteOffset", 0), view["byteLength"],
            view.get("byteStride"))


def _read_packed(doc: Document, view_index: int, offset: int, count: int, comp: np.dtype,
                 ncomp: int) -> np.ndarray:
    """Tightly packed elements (sparse indices/values), shape (count, ncomp)."""
    data, view_off, _, _ = _view_bytes(doc, view_index)
    return np.frombuffer(data, dtype=comp, count=count * ncomp,
                         offset=view_off + offset).reshape(count, ncomp)


def accessor_raw(doc: Document, index: int) -> np.ndarray:
    """An accessor's stored components, shape (count, columns * rows), column-major for matrices.

    Matrix columns are 4-byte aligned in the buffer (MAT2 of bytes, MAT3 of bytes or shorts carry
    padding); that padding is skipped. Sparse substitution is applied. No normalisation.
    """
    acc = doc.gltf["accessors"][index]
    comp = COMPONENT_DTYPES[acc["componentType"]]
    cols, rows = TYPE_SHAPES[acc["type"]]
    count = acc["count"]
    col_stride = (rows * comp.itemsize + 3) // 4 * 4 if cols > 1 else rows * comp.itemsize
    elem_size = col_stride * cols
    if "bufferView" in acc:
        data, view_off, view_len, stride = _view_bytes(doc, acc["bufferView"])
        stride = stride or elem_size
        start = view_off + acc.get("byteOffset", 0)
        if count:
            assert start + (count - 1) * stride + elem_size <= view_off + view_len, \
                f"accessor {index} reads past its bufferView"
        out = np.ndarray(shape=(count, cols, rows), dtype=comp, buffer=data, offset=start,
                         strides=(stride, col_stride, comp.itemsize)).reshape(count, cols * rows)
        out = out.copy()
    else:
        out = np.zeros((count, cols * rows), dtype=comp)
    sparse = acc.get("sparse")
    if sparse:
        n = sparse["count"]
        si, sv = sparse["indices"], sparse["values"]
        idx = _read_packed(doc, si["bufferView"], si.get("byteOffset", 0), n,
                           COMPONENT_DTYPES[si["componentType"]], 1)[:, 0]
        vals = _read_packed(doc, sv["bufferView"], sv.get("byteOffset", 0), n, comp,
                            cols * rows)
        out[idx.astype(np.int64)] = vals
    return out


def accessor(doc: Document, index: int) -> np.ndarray:
    """Decoded values: float32 for float and normalized accessors, the integer type otherwise.

    Shape (count,) for SCALAR, else (count, components). Normalized integers use the spec's
    formulas (signed: max(c / (2^(b-1) - 1), -1); unsigned: c / (2^b - 1)).
    """
    acc = doc.gltf["accessors"][index]
    raw = accessor_raw(doc, index)
    if acc.get("normalized") and raw.dtype.kind in "iu":
        info = np.iinfo(raw.dtype)
        values = raw.astype(np.float64) / float(info.max)
        if raw.dtype.kind == "i":
            values = np.maximum(values, -1.0)
        raw = values.astype(np.float32)
    return raw[:, 0] if acc["type"] == "SCALAR" else raw


def as_float32(doc: Document, index: int) -> np.ndarray:
    """An accessor's values as float32 (what a POSITION becomes after KHR_mesh_quantization)."""
    values = accessor(doc, index)
    return values if values.dtype == np.float32 else values.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Scene graph


def default_scene(doc: Document) -> int | None:
    scenes = doc.gltf.get("scenes", [])
    if "scene" in doc.gltf:
        return int(doc.gltf["scene"])
    return 0 if scenes else None


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (x, y, z, w) -> (..., 4, 4) rotation matrices, float64."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.zeros(q.shape[:-1] + (4, 4))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    m[..., 3, 3] = 1
    return m


def trs_matrix(t: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(..., 3), (..., 4), (..., 3) -> (..., 4, 4) T @ R @ S in float64."""
    m = quaternion_matrix(r)
    m[..., :3, :3] *= np.asarray(s, dtype=np.float64)[..., None, :]
    m[..., :3, 3] = t
    return m


def node_local_matrix(node: dict[str, Any]) -> np.ndarray:
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major
    return trs_matrix(np.array(node.get("translation", [0, 0, 0]), dtype=np.float64),
                      np.array(node.get("rotation", [0, 0, 0, 1]), dtype=np.float64),
                      np.array(node.get("scale", [1, 1, 1]), dtype=np.float64))


def traverse(doc: Document) -> list[tuple[int, np.ndarray, int]]:
    """(node, world matrix, depth starting at 1) of the default scene, depth-first pre-order."""
    scene = default_scene(doc)
    if scene is None:
        return []
    nodes = doc.gltf.get("nodes", [])
    roots = doc.gltf["scenes"][scene].get("nodes", [])
    stack = [(r, np.eye(4), 1) for r in reversed(roots)]
    out = []
    while stack:
        n, parent, depth = stack.pop()
        world = parent @ node_local_matrix(nodes[n])
        out.append((n, world, depth))
        stack.extend((c, world, depth + 1) for c in reversed(nodes[n].get("children", [])))
    return out


def instance_copies(doc: Document, node_index: int, world: np.ndarray) -> np.ndarray:
    """(K, 4, 4) world matrices of a node's EXT_mesh_gpu_instancing copies; (1, 4, 4) without."""
    ext = doc.gltf["nodes"][node_index].get("extensions", {}).get("EXT_mesh_gpu_instancing")
    if not ext:
        return world[None]
    attrs = ext.get("attributes", {})
    count = doc.gltf["accessors"][next(iter(attrs.values()))]["count"]

    def get(name: str, default: list[float]) -> np.ndarray:
        if name in attrs:
            return accessor(doc, attrs[name]).astype(np.float64)
        return np.tile(np.array(default, dtype=np.float64), (count, 1))

    local = trs_matrix(get("TRANSLATION", [0, 0, 0]), get("ROTATION", [0, 0, 0, 1]),
                       get("SCALE", [1, 1, 1]))
    return world[None] @ local


def gpu_instance_count(doc: Document) -> int:
    """Copies over all nodes that carry EXT_mesh_gpu_instancing (a property of the file)."""
    total = 0
    for node in doc.gltf.get("nodes", []):
        ext = node.get("extensions", {}).get("EXT_mesh_gpu_instancing")
        if ext and ext.get("attributes"):
            total += doc.gltf["accessors"][next(iter(ext["attributes"].values()))]["count"]
    return total


def instance_pairs(doc: Document) -> list[InstancePair]:
    """Every placement of a triangle primitive in the default scene, in traversal order."""
    meshes = doc.gltf.get("meshes", [])
    out = []
    for n, world, _ in traverse(doc):
        m = doc.gltf["nodes"][n].get("mesh")
        if m is None:
            continue
        prims = [p for p, prim in enumerate(meshes[m]["primitives"])
                 if prim.get("mode", TRIANGLES) in TRIANGLE_MODES]
        for copy in instance_copies(doc, n, world):
            out.extend(InstancePair(n, m, p, copy) for p in prims)
    return out


def max_depth(doc: Document) -> int:
    return max((d for _, _, d in traverse(doc)), default=0)


# ---------------------------------------------------------------------------------------------
# Geometry


def _primitive(doc: Document, mesh: int, prim: int) -> dict[str, Any]:
    return doc.gltf["meshes"][mesh]["primitives"][prim]


def _element_count(doc: Document, p: dict[str, Any]) -> int:
    if "indices" in p:
        return doc.gltf["accessors"][p["indices"]]["count"]
    return doc.gltf["accessors"][p["attributes"]["POSITION"]]["count"]


def triangles_of_count(mode: int, n: int) -> int:
    if mode == TRIANGLES:
        return n // 3
    if mode in (TRIANGLE_STRIP, TRIANGLE_FAN):
        return max(n - 2, 0)
    return 0


def primitive_triangle_count(doc: Document, mesh: int, prim: int) -> int:
    p = _primitive(doc, mesh, prim)
    return triangles_of_count(p.get("mode", TRIANGLES), _element_count(doc, p))


def expand_triangles(mode: int, elements: np.ndarray) -> np.ndarray:
    """Element sequence -> (T, 3) triangle corner sequence per the glTF spec's mode rules."""
    elements = np.asarray(elements, dtype=np.int64)
    t = triangles_of_count(mode, len(elements))
    if mode == TRIANGLES:
        return elements[:3 * t].reshape(t, 3)
    i = np.arange(t)
    if mode == TRIANGLE_STRIP:
        odd = i % 2
        corners = np.stack([i, i + 1 + odd, i + 2 - odd], axis=1)
    elif mode == TRIANGLE_FAN:
        corners = np.stack([np.zeros_like(i), i + 1, i + 2], axis=1)
    else:
        raise ValueError(f"mode {mode} has no triangles")
    return elements[corners]


def triangle_indices(doc: Document, mesh: int, prim: int) -> np.ndarray:
    """(T, 3) vertex indices into the primitive's attributes, spec corner order."""
    p = _primitive(doc, mesh, prim)
    if "indices" in p:
        elements = accessor(doc, p["indices"]).astype(np.int64)
    else:
        elements = np.arange(doc.gltf["accessors"][p["attributes"]["POSITION"]]["count"])
    return expand_triangles(p.get("mode", TRIANGLES), elements)


def local_triangles(doc: Document, mesh: int, prim: int) -> np.ndarray:
    """(T, 3, 3) float32 corner positions of a triangle primitive in its mesh's local space."""
    positions = as_float32(doc, _primitive(doc, mesh, prim)["attributes"]["POSITION"])
    return positions[triangle_indices(doc, mesh, prim)]


def world_triangles(doc: Document, pairs: list[InstancePair] | None = None) -> np.ndarray:
    """(N, 3, 3) float32 world-space corners over `pairs` (default: every instance pair)."""
    pairs = instance_pairs(doc) if pairs is None else pairs
    parts = []
    for pair in pairs:
        local = local_triangles(doc, pair.mesh, pair.primitive).astype(np.float64)
        world = local @ pair.world[:3, :3].T + pair.world[:3, 3]
        parts.append(world.astype(np.float32))
    return np.concatenate(parts) if parts else np.zeros((0, 3, 3), np.float32)


# ---------------------------------------------------------------------------------------------
# Counts


def source_triangle_count(doc: Document) -> int:
    """Triangles of every triangle primitive of every mesh, each glTF mesh counted once."""
    return sum(primitive_triangle_count(doc, m, p)
               for m, mesh in enumerate(doc.gltf.get("meshes", []))
               for p in range(len(mesh["primitives"])))


def scene_triangle_count(doc: Document) -> int:
    """Triangles as placed in the default scene (instanced copies included)."""
    return sum(primitive_triangle_count(doc, pair.mesh, pair.primitive)
               for pair in instance_pairs(doc))


def primitive_stats(doc: Document) -> PrimitiveStats:
    tri = points = lines = no_normal = no_indices = 0
    for mesh in doc.gltf.get("meshes", []):
        for p in mesh["primitives"]:
            mode = p.get("mode", TRIANGLES)
            no_indices += "indices" not in p
            if mode in TRIANGLE_MODES:
                tri += 1
                no_normal += "NORMAL" not in p["attributes"]
            elif mode == POINTS:
                points += 1
            elif mode in LINE_MODES:
                lines += 1
    return PrimitiveStats(tri, points, lines, no_normal, no_indices)


def expected_material_count(doc: Document) -> int:
    """glTF materials plus one default material when some triangle primitive names none."""
    needs_default = any("material" not in p for mesh in doc.gltf.get("meshes", [])
                        for p in mesh["primitives"] if p.get("mode", TRIANGLES) in TRIANGLE_MODES)
    return len(doc.gltf.get("materials", [])) + int(needs_default)


def negative_determinant_nodes(doc: Document) -> int:
    """Nodes whose own local transform mirrors (winding flips); over all nodes of the file."""
    return sum(int(np.linalg.det(node_local_matrix(n)[:3, :3]) < 0)
               for n in doc.gltf.get("nodes", []))


def source_vertex_count(doc: Document) -> int:
    """POSITION counts of every primitive of every mesh, each mesh once (shared accessors
    count once per primitive that uses them)."""
    return sum(doc.gltf["accessors"][p["attributes"]["POSITION"]]["count"]
               for mesh in doc.gltf.get("meshes", []) for p in mesh["primitives"])


def compressed(doc_or_entry: Document | dict[str, Any]) -> bool:
    """Whether primitives are Draco- or meshopt-compressed (data this module cannot decode)."""
    if isinstance(doc_or_entry, Document):
        names = set(doc_or_entry.gltf.get("extensionsUsed", [])) | set(
            doc_or_entry.gltf.get("extensionsRequired", []))
    else:
        names = set(doc_or_entry.get("extensions_used", [])) | set(
            doc_or_entry.get("extensions_required", []))
    return bool(names & {"KHR_draco_mesh_compression", "EXT_meshopt_compression"})
