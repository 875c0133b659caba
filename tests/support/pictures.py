"""Pictures and the scenes they are taken of, for the `render` tests.

Why here: the render tests decode the PNGs `render` writes with a reader of their own (not the
writer under test) and build scenes whose pictures are predictable: planes at known distances,
a closed sphere facing in or out (a sky dome, a room, an object inside them).
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from runtime import synthetic as syn
from runtime.container import write_scene

from .meshes import uv_sphere


def decode_png(data: bytes) -> np.ndarray:
    """An independent minimal 8-bit RGB decoder (filter 0 only) over every IDAT chunk, checking
    every chunk's CRC: (H, W, 3) uint8."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, size = 8, b"", (0, 0)
    while pos < len(data):
        n = int.from_bytes(data[pos:pos + 4], "big")
        tag, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        assert zlib.crc32(tag + body) == int.from_bytes(data[pos + 8 + n:pos + 12 + n], "big")
        if tag == b"IHDR":
            size = (int.from_bytes(body[:4], "big"), int.from_bytes(body[4:8], "big"))
        elif tag == b"IDAT":
            idat += body
        pos += 12 + n
    w, h = size
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + 3 * w)
    assert not raw[:, 0].any()
    return raw[:, 1:].reshape(h, w, 3)


def translation(x: float, y: float, z: float, scale: float = 1.0) -> np.ndarray:
    """A 4x4 world matrix: uniform `scale`, then a move to (x, y, z)."""
    m = np.eye(4)
    m[:3, :3] *= scale
    m[:3, 3] = (x, y, z)
    return m


def sphere(facing: str = "out", n_lat: int = 24, n_lon: int = 48) -> syn.Primitive:
    """The unit UV sphere with its exact normals facing out, or in (a dome, a room's walls:
    seen from outside, every hit is the back of a surface)."""
    pos, tris = uv_sphere(n_lat, n_lon)
    normals = pos / np.linalg.norm(pos, axis=1, keepdims=True)
    if facing == "in":
        return syn.Primitive(pos, tris[:, ::-1].copy(), -normals)
    return syn.Primitive(pos, tris, normals)


def write_placed(path: Path, groups: list[list[syn.Primitive]],
                 placements: list[syn.Placement]) -> Path:
    """A valid scene file of `groups` placed as given; TLAS instance i is `placements[i]` (the
    file is in source order, not Morton order)."""
    write_scene(path, syn.scene_tables(groups, placements), flags=0, input_hash=bytes(32))
    return path
