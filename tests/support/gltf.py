"""Write small glTF files from numpy arrays, as `.gltf` + `.bin` or as `.glb`, for tests of
edge cases the corpus lacks.

Test code only: it writes whatever it is told (including invalid glTF, on purpose), so tests can
aim at one rule at a time. Three ways in, from the most to the least structured:

* `GltfBuilder`: accessors from arrays, one buffer, meshes, nodes, materials; `write()` or
  `write_glb()`.
* `quad_gltf` / `write_quad`: one hand-laid asset (an n x n quad grid with normals) whose JSON
  tests edit by index, with `write_gltf` to put an edited copy on disk.
* `glb_bytes` / `split_glb`: the GLB container itself (12-byte header, a JSON chunk padded with
  spaces, an optional BIN chunk padded with zeros), for tests and the fuzzer that rewrite one.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tests.support.meshes import plane_grid

GLB_MAGIC = 0x46546C67  # 'glTF'
GLB_VERSION = 2
CHUNK_JSON = 0x4E4F534A  # 'JSON'
CHUNK_BIN = 0x004E4942  # 'BIN\0'

_COMPONENT = {np.dtype("i1"): 5120, np.dtype("u1"): 5121, np.dtype("<i2"): 5122,
              np.dtype("<u2"): 5123, np.dtype("<u4"): 5125, np.dtype("<f4"): 5126}
_TYPE = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}


class GltfBuilder:
    """Accumulates accessors in one buffer; `write()` emits `.gltf` + `.bin`, `write_glb()` one
    `.glb` whose BIN chunk is that buffer."""

    def __init__(self) -> None:
        self.doc: dict[str, Any] = {"asset": {"version": "2.0"}, "accessors": [],
                                    "bufferViews": [], "meshes": [], "nodes": [],
                                    "scenes": [{"nodes": []}], "scene": 0}
        self.blob = bytearray()

    def accessor(self, array: np.ndarray, *, normalized: bool = False,
                 target: int | None = None) -> int:
        arr = np.ascontiguousarray(array)
        if arr.ndim == 1:
            arr = arr[:, None]
        while len(self.blob) % 4:
            self.blob.append(0)
        view: dict[str, Any] = {"buffer": 0, "byteOffset": len(self.blob),
                                "byteLength": int(arr.nbytes)}
        if target is not None:
            view["target"] = target
        self.blob += arr.tobytes()
        self.doc["bufferViews"].append(view)
        acc: dict[str, Any] = {"bufferView": len(self.doc["bufferViews"]) - 1,
                               "componentType": _COMPONENT[arr.dtype.newbyteorder("<")
                                                           if arr.dtype.byteorder == ">"
                                                           else arr.dtype],
                               "count": int(arr.shape[0]), "type": _TYPE[arr.shape[1]]}
        if normalized:
            acc["normalized"] = True
        if arr.dtype == np.float32 and arr.shape[1] <= 4 and arr.size:
            acc["min"] = arr.min(axis=0).tolist()
            acc["max"] = arr.max(axis=0).tolist()
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def mesh(self, primitives: list[dict[str, Any]]) -> int:
        self.doc["meshes"].append({"primitives": primitives})
        return len(self.doc["meshes"]) - 1

    def primitive(self, positions: np.ndarray, indices: np.ndarray | None = None, *,
                  normals: np.ndarray | None = None, uv0: np.ndarray | None = None,
                  tangents: np.ndarray | None = None, mode: int | None = None,
                  material: int | None = None) -> dict[str, Any]:
        prim: dict[str, Any] = {"attributes": {
            "POSITION": self.accessor(np.asarray(positions, np.float32))}}
        if normals is not None:
            prim["attributes"]["NORMAL"] = self.accessor(np.asarray(normals, np.float32))
        if uv0 is not None:
            prim["attributes"]["TEXCOORD_0"] = self.accessor(np.asarray(uv0, np.float32))
        if tangents is not None:
            prim["attributes"]["TANGENT"] = self.accessor(np.asarray(tangents, np.float32))
        if indices is not None:
            prim["indices"] = self.accessor(np.asarray(indices, np.uint32).reshape(-1))
        if mode is not None:
            prim["mode"] = mode
        if material is not None:
            prim["material"] = material
        return prim

    def node(self, *, mesh: int | None = None, root: bool = True, **props: Any) -> int:
        node = dict(props)
        if mesh is not None:
            node["mesh"] = mesh
        self.doc["nodes"].append(node)
        index = len(self.doc["nodes"]) - 1
        if root:
            self.doc["scenes"][0]["nodes"].append(index)
        return index

    def material(self, **props: Any) -> int:
        self.doc.setdefault("materials", []).append(props)
        return len(self.doc["materials"]) - 1

    def write(self, path: Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        bin_path = path.with_suffix(".bin")
        bin_path.write_bytes(bytes(self.blob))
        doc = dict(self.doc)
        doc["buffers"] = [{"uri": bin_path.name, "byteLength": max(len(self.blob), 1)}]
        if not self.blob:
            bin_path.write_bytes(b"\0")
        path.write_text(json.dumps(doc, indent=1))
        return path


    def write_glb(self, path: Path) -> Path:
        """One `.glb`: the document with buffer 0 as the BIN chunk (no uri)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = dict(self.doc, buffers=[{"byteLength": len(self.blob)}])
        path.write_bytes(glb_bytes(doc, bytes(self.blob)))
        return path


def glb_bytes(json_chunk: bytes | Mapping[str, Any], bin_chunk: bytes | None = None, *,
              bin_chunk_length: int | None = None) -> bytes:
    """A GLB container: header, the JSON chunk (a document is dumped first) padded with spaces
    to 4 bytes, then the BIN chunk padded with zeros, if any.

    `bin_chunk_length` declares another BIN chunk length than the data's, to write a container
    that lies about its size on purpose.
    """
    js = json.dumps(json_chunk).encode() if isinstance(json_chunk, Mapping) else bytes(json_chunk)
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), CHUNK_JSON) + js
    if bin_chunk is not None:
        data = bytes(bin_chunk) + b"\0" * (-len(bin_chunk) % 4)
        declared = len(data) if bin_chunk_length is None else bin_chunk_length
        body += struct.pack("<II", declared, CHUNK_BIN) + data
    return struct.pack("<III", GLB_MAGIC, GLB_VERSION, 12 + len(body)) + body


def split_glb(raw: bytes) -> tuple[bytes, bytes | None]:
    """(JSON chunk, BIN chunk or None) of a well-formed GLB, read by the declared lengths."""
    json_length = struct.unpack_from("<I", raw, 12)[0]
    json_chunk = raw[20:20 + json_length]
    rest = 20 + json_length + (-json_length % 4)
    if rest + 8 <= len(raw):
        bin_length = struct.unpack_from("<I", raw, rest)[0]
        return json_chunk, raw[rest + 8:rest + 8 + bin_length]
    return json_chunk, None


def quad_buffer(n: int = 1) -> tuple[bytes, int, int]:
    """n x n grid of quads in the z=0 plane: (bytes, vertex count, index count).

    The bytes are float32 positions, float32 normals (+z), then u32 indices, back to back.
    """
    vertices, triangles = plane_grid(n)
    pos = vertices.astype(np.float32)
    nrm = np.tile(np.array([0, 0, 1], np.float32), (len(pos), 1))
    tri = triangles.astype(np.uint32)
    return pos.tobytes() + nrm.tobytes() + tri.tobytes(), len(pos), tri.size


def quad_gltf(uri: str | None = "quad.bin", n: int = 1, **extra: Any) -> tuple[dict, bytes]:
    """The quad grid as a glTF document laid out by hand (accessors 0, 1, 2: POSITION, NORMAL,
    indices; one buffer view each) and its buffer. `uri=None` leaves the buffer without a uri,
    as in a GLB or a data-URI test; `extra` sets top-level properties."""
    data, nv, ni = quad_buffer(n)
    g: dict[str, Any] = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1}, "indices": 2}]}],
        "buffers": [{"byteLength": len(data)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": nv * 12},
                        {"buffer": 0, "byteOffset": nv * 12, "byteLength": nv * 12},
                        {"buffer": 0, "byteOffset": nv * 24, "byteLength": ni * 4}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": nv, "type": "VEC3",
             "min": [0, 0, 0], "max": [n, n, 0]},
            {"bufferView": 1, "componentType": 5126, "count": nv, "type": "VEC3"},
            {"bufferView": 2, "componentType": 5125, "count": ni, "type": "SCALAR"}],
    }
    if uri is not None:
        g["buffers"][0]["uri"] = uri
    g.update(extra)
    return g, data


def write_gltf(folder: Path, g: dict, data: bytes, name: str = "a.gltf") -> Path:
    """`g` as `folder/name` beside its buffer `folder/quad.bin` (the uri `quad_gltf` gives)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "quad.bin").write_bytes(data)
    (folder / name).write_text(json.dumps(g))
    return folder / name


def write_quad(folder: Path, uri: str = "quad.bin", name: str = "quad.gltf", n: int = 1,
               **extra: Any) -> Path:
    """`quad_gltf(uri, n, **extra)` written into `folder` as `name`."""
    g, data = quad_gltf(uri, n, **extra)
    return write_gltf(folder, g, data, name)
