"""Build small glTF files from numpy arrays, for tests of edge cases the corpus lacks.

Test code only: it writes whatever it is told (including invalid glTF, on purpose), so tests can
aim at one rule at a time.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

_COMPONENT = {np.dtype("i1"): 5120, np.dtype("u1"): 5121, np.dtype("<i2"): 5122,
              np.dtype("<u2"): 5123, np.dtype("<u4"): 5125, np.dtype("<f4"): 5126}
_TYPE = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}


class GltfBuilder:
    """Accumulates accessors in one buffer; `write()` emits `.gltf` + `.bin`."""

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


def quad(z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A unit quad in the XY plane: 4 positions, 2 CCW triangles."""
    p = np.array([[0, 0, z], [1, 0, z], [1, 1, z], [0, 1, z]], np.float32)
    return p, np.array([0, 1, 2, 0, 2, 3], np.uint32)
