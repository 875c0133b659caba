"""Write a small procedural glTF 2.0 scene that exercises every path of the cooker.

Usage: ``python samples/make_sample_scene.py OUT.gltf`` (writes OUT.gltf and OUT.bin beside it).

The output is deterministic (no clock, no randomness, sorted JSON keys), so the cooked sample is
byte-identical across runs. What it contains, and why:

* a 10 x 5 grid of one box mesh (one mesh shared by many nodes);
* a two-primitive mesh with two materials (MASK and BLEND), and a mirrored (scale -1) copy;
* two nodes with the same mesh and the same world matrix (an exact TLAS duplicate);
* MASK, BLEND and double-sided materials, and a normal-mapped material (1x1 PNG data URI);
* a triangle strip stitched with repeated indices (3 degenerate triangles to drop), a triangle
  fan without normals or material (gets the default material), a non-indexed triangle list, and
  a points and a lines primitive (both skipped by the cooker and counted);
* a hierarchy four nodes deep mixing TRS and matrix transforms, ending in a UV sphere.
"""

from __future__ import annotations

import base64
import json
import struct
import sys
import zlib
from pathlib import Path

import numpy as np


def png_1x1(rgba: tuple[int, int, int, int]) -> bytes:
    """A valid 1x1 RGBA PNG, built with zlib so no imaging library is needed."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data)))
    header = struct.pack(">IIBBBBB", 1, 1, 8, 6, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(b"\x00" + bytes(rgba))) + chunk(b"IEND", b""))


def box() -> dict[str, np.ndarray]:
    """Unit cube centred on the origin: 24 vertices (flat faces), 36 u16 indices."""
    pos, nrm, uv, idx = [], [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            u, v = np.roll(np.eye(3), 2, axis=0)[axis], np.roll(np.eye(3), 1, axis=0)[axis]
            if sign < 0:
                u = -u
            base = len(pos)
            for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                pos.append(0.5 * (n + su * u + sv * v))
                nrm.append(n)
                uv.append(((su + 1) / 2, (1 - sv) / 2))
            idx += [base, base + 1, base + 2, base, base + 2, base + 3]
    return {"POSITION": np.float32(pos), "NORMAL": np.float32(nrm),
            "TEXCOORD_0": np.float32(uv), "indices": np.uint16(idx)}


def uv_sphere(rings: int = 16, segments: int = 32) -> dict[str, np.ndarray]:
    theta = np.linspace(0, np.pi, rings + 1)[:, None]
    phi = np.linspace(0, 2 * np.pi, segments + 1)[None, :]
    n = np.stack(np.broadcast_arrays(np.sin(theta) * np.cos(phi), np.cos(theta),
                                     -np.sin(theta) * np.sin(phi)), axis=-1).reshape(-1, 3)
    uv = np.stack(np.broadcast_arrays(phi / (2 * np.pi), theta / np.pi), axis=-1).reshape(-1, 2)
    r, s = np.meshgrid(np.arange(rings), np.arange(segments), indexing="ij")
    a = (r * (segments + 1) + s).ravel()
    b, c, d = a + segments + 1, a + 1, a + segments + 2
    r = r.ravel()  # the pole rows keep one triangle per quad: the other would have zero area
    tris = np.concatenate([np.stack([a, b, c], 1)[r > 0], np.stack([c, b, d], 1)[r < rings - 1]])
    return {"POSITION": np.float32(n), "NORMAL": np.float32(n), "TEXCOORD_0": np.float32(uv),
            "indices": np.uint16(tris.ravel())}


class Builder:
    """Accumulates one binary buffer plus the bufferViews and accessors that describe it."""

    COMPONENT = {np.dtype("float32"): 5126, np.dtype("uint16"): 5123, np.dtype("uint32"): 5125}
    TYPE = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4"}

    def __init__(self) -> None:
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def accessor(self, data: np.ndarray, target: int) -> int:
        self.blob += b"\0" * (-len(self.blob) % 4)
        self.views.append({"buffer": 0, "byteOffset": len(self.blob),
                           "byteLength": data.nbytes, "target": target})
        self.blob += data.astype(data.dtype.newbyteorder("<")).tobytes()
        width = 1 if data.ndim == 1 else data.shape[1]
        acc = {"bufferView": len(self.views) - 1, "componentType": self.COMPONENT[data.dtype],
               "count": len(data), "type": self.TYPE[width]}
        if width == 3 and data.dtype == np.float32:  # POSITION needs min/max; harmless elsewhere
            acc["min"] = data.min(axis=0).tolist()
            acc["max"] = data.max(axis=0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def primitive(self, geom: dict[str, np.ndarray], material: int | None = None,
                  mode: int = 4) -> dict:
        attrs = {k: self.accessor(v, 34962) for k, v in geom.items() if k != "indices"}
        prim: dict = {"attributes": attrs, "mode": mode}
        if "indices" in geom:
            prim["indices"] = self.accessor(geom["indices"], 34963)
        if material is not None:
            prim["material"] = material
        return prim


def build(bin_name: str) -> tuple[dict, bytes]:
    b = Builder()
    materials = [
        {"name": "opaque red", "pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.1, 0.1, 1]}},
        {"name": "mask leaves", "alphaMode": "MASK", "alphaCutoff": 0.3},
        {"name": "blend glass", "alphaMode": "BLEND",
         "pbrMetallicRoughness": {"baseColorFactor": [0.6, 0.8, 1.0, 0.35]}},
        {"name": "double-sided cloth", "doubleSided": True},
        {"name": "normal-mapped stone", "normalTexture": {"index": 0, "texCoord": 0}},
    ]
    cube, sphere = box(), uv_sphere()
    t = np.linspace(0, 4, 9, dtype=np.float32)
    ribbon = np.stack([np.repeat(t, 2), np.tile([1, 0], 9), np.zeros(18)], 1).astype(np.float32)
    ang = np.linspace(0, 2 * np.pi, 13)[:12]
    disc = np.vstack([[0, 0, 0], np.stack([np.cos(ang), np.sin(ang), 0 * ang], 1)])
    fan_idx = np.uint16(list(range(13)) + [1])  # centre, ring, back to the first ring vertex
    tri = np.float32([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    pts = np.float32(np.stack([np.arange(8), np.zeros(8), np.zeros(8)], 1))
    lines = np.float32([[0, 0, 0], [1, 1, 0], [1, 1, 0], [2, 0, 0]])
    meshes = [
        {"name": "box", "primitives": [b.primitive(cube, 0)]},
        {"name": "box and pane", "primitives": [
            b.primitive(cube, 1),
            b.primitive({"POSITION": tri + np.float32([0, 0, 0.6])}, 2)]},  # non-indexed
        {"name": "stitched strip", "primitives": [b.primitive(  # 9, 9: 3 index-degenerates
            {"POSITION": ribbon, "NORMAL": np.tile(np.float32([0, 0, 1]), (18, 1)),
             "indices": np.uint16([*range(10), 9, 9, *range(10, 18)])}, 3, mode=5)]},
        {"name": "fan without normals or material", "primitives": [b.primitive(
            {"POSITION": disc.astype(np.float32), "indices": fan_idx}, None, mode=6)]},
        {"name": "points and lines", "primitives": [b.primitive({"POSITION": pts}, mode=0),
                                                    b.primitive({"POSITION": lines}, mode=1)]},
        {"name": "sphere", "primitives": [b.primitive(sphere, 4)]},
    ]
    nodes: list[dict] = [{"name": "root", "children": []}]

    def add(node: dict, parent: int = 0) -> int:
        nodes.append(node)
        nodes[parent].setdefault("children", []).append(len(nodes) - 1)
        return len(nodes) - 1

    grid = add({"name": "grid", "translation": [-9.0, 0.0, -12.0]})
    for i in range(50):
        add({"name": f"box {i}", "mesh": 0, "translation": [2.0 * (i % 10), 0.5, 2.0 * (i // 10)]},
            grid)
    add({"name": "duo", "mesh": 1, "translation": [-3.0, 0.5, 2.0]})
    add({"name": "duo mirrored", "mesh": 1, "translation": [3.0, 0.5, 2.0], "scale": [-1, 1, 1]})
    add({"name": "twin a", "mesh": 0, "translation": [0.0, 0.5, 5.0]})
    add({"name": "twin b", "mesh": 0, "translation": [0.0, 0.5, 5.0]})
    add({"name": "ribbon", "mesh": 2, "translation": [-2.0, 0.0, 7.0]})
    add({"name": "disc", "mesh": 3, "translation": [4.0, 1.0, 7.0]})
    add({"name": "markers", "mesh": 4, "translation": [-4.0, 0.0, -3.0]})
    arm = add({"name": "arm", "translation": [0.0, 1.0, 0.0],
               "rotation": [0.0, 0.38268343, 0.0, 0.9238795]})
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    forearm = np.array([[c, -s, 0, 0], [s, c, 0, 1.5], [0, 0, 1, 0], [0, 0, 0, 1]])
    elbow = add({"name": "forearm", "matrix": forearm.T.ravel().round(7).tolist()}, arm)
    add({"name": "hand", "mesh": 5, "translation": [0.0, 1.5, 0.0], "scale": [0.75] * 3}, elbow)
    image = "data:image/png;base64," + base64.b64encode(png_1x1((128, 128, 255, 255))).decode()
    doc = {
        "asset": {"version": "2.0", "generator": "himalaya samples/make_sample_scene.py"},
        "scene": 0, "scenes": [{"name": "sample", "nodes": [0]}], "nodes": nodes,
        "meshes": meshes, "materials": materials, "accessors": b.accessors,
        "bufferViews": b.views, "buffers": [{"uri": bin_name, "byteLength": len(b.blob)}],
        "images": [{"uri": image}], "samplers": [{}], "textures": [{"source": 0, "sampler": 0}],
    }
    return doc, bytes(b.blob)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: make_sample_scene.py OUT.gltf", file=sys.stderr)
        return 2
    out = Path(argv[1])
    out.parent.mkdir(parents=True, exist_ok=True)
    doc, blob = build(out.with_suffix(".bin").name)
    out.with_suffix(".bin").write_bytes(blob)
    out.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
