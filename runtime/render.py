"""Render a picture of a cooked scene through `GpuScene.trace`: the quickest visual check that a
cook and a load did what they should.

Why trace and not a rasteriser: the picture then shows exactly what the renderer's rays see
(TLAS instances, BLAS geometries, the geometry-info indirection to shading normals), so a wrong
transform, a flipped mirror or a broken vertex fetch shows up in the image.

The camera looks at the centre of the world bounds of every instance from a fixed
three-quarter direction, at the distance where the bounding sphere fills the vertical field of
view. The framing is computed in float64 and refused with a code (`RenderError`,
E_RENDER_FRAMING) where float32 rays cannot express it. Rays are traced in tiles of whole rows
and the PNG (a few lines of zlib, so no imaging library) is compressed and written tile by
tile, atomically: memory is bounded by a tile, not by the picture.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .device import Device
from .files import FileId, check_output, identities, write_output
from .scene import Scene
from .scene import open as open_scene

Mode = Literal["normals", "ids"]
FOV_Y_DEG = 40.0
VIEW_DIR = np.array([0.55, 0.45, 0.7])  # from the target towards the eye; glTF is +Y up
UP = np.array([0.0, 1.0, 0.0])
BACKGROUND = np.array([24, 24, 28], np.uint8)


TILE_RAYS = 1 << 20
"""Rays per trace call, in whole image rows (at least one): what a render holds at a time (rays,
hits, colours: about 150 bytes a pixel) is bounded by this, whatever the image size."""
FRAMING = "E_RENDER_FRAMING"
"""The code of a scene whose bounds no float32 camera can frame (README, `render`)."""
EYE_LIMIT = 2.0 ** 100
"""Largest eye coordinate magnitude: far inside float32 (2^128), so that every difference a
ray traversal forms between the eye and the scene's boxes stays finite."""
PNG_COMPRESSION = 6
"""zlib level of the PNG stream."""
MIN_RELATIVE_RADIUS = 1e-3
"""A scene is framed as if it were at least this fraction of its distance from the origin in
size: float32 (spacing 2^-23 relative) still resolves the picture there."""


class RenderError(ValueError):
    """A valid scene this renderer cannot picture, with a stable `code` (exit 1, not 3)."""

    def __init__(self, path: str | os.PathLike[str], reason: str, code: str = FRAMING) -> None:
        self.path = str(path)
        self.reason = reason
        self.code = code
        super().__init__(f"{self.path}: {reason} [{code}]")


@dataclass(frozen=True)
class Camera:
    """A pinhole camera in float64; `rays` casts only the rows asked for to float32."""

    eye: np.ndarray
    forward: np.ndarray
    right: np.ndarray
    up: np.ndarray
    tan_half: float
    width: int
    height: int

    def rays(self, first_row: int, end_row: int) -> tuple[np.ndarray, np.ndarray]:
        """Origins and unit directions ((end_row - first_row) * width, 3) of those rows."""
        aspect = self.width / self.height
        ys = (1 - (np.arange(first_row, end_row) + 0.5) / self.height * 2) * self.tan_half
        xs = ((np.arange(self.width) + 0.5) / self.width * 2 - 1) * self.tan_half * aspect
        d = (self.forward + xs[None, :, None] * self.right
             + ys[:, None, None] * self.up).reshape(-1, 3)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.eye.astype(np.float32), d.shape), d.astype(np.float32)


def fit_camera(lo: np.ndarray, hi: np.ndarray, width: int, height: int,
               where: str | os.PathLike[str] = "<scene>") -> Camera:
    """A camera framing the box [lo, hi], computed in float64; `RenderError` (E_RENDER_FRAMING)
    where no float32 ray can: bounds that are not finite, or an eye past `EYE_LIMIT` (a scene
    spanning most of the float32 range, as one with vertices at +-3e38)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise RenderError(where, "the scene's bounds are not finite: it cannot be framed")
    center = lo / 2 + hi / 2  # no overflow even for bounds near the float64 range
    # A floor on the radius: a point-like scene far from the origin is framed as a small box
    # float32 can still resolve there.
    radius = max(float(np.linalg.norm(hi / 2 - lo / 2)), 1e-6,
                 MIN_RELATIVE_RADIUS * float(np.abs(center).max()))
    half = np.radians(FOV_Y_DEG) / 2
    aspect = width / height
    dist = radius / np.sin(min(half, np.arctan(np.tan(half) * aspect)))
    back = VIEW_DIR / np.linalg.norm(VIEW_DIR)
    eye = center + back * dist
    reach = float(np.abs(eye).max())
    if not np.isfinite(reach) or reach > EYE_LIMIT:
        raise RenderError(where, f"the scene's bounds [{_vec(lo)}, {_vec(hi)}] need a camera at "
                          f"{reach:.3g}, past the {EYE_LIMIT:.3g} a float32 ray can start from")
    fwd = -back
    right = np.cross(fwd, UP)
    right /= np.linalg.norm(right)
    return Camera(eye=eye, forward=fwd, right=right, up=np.cross(right, fwd),
                  tan_half=float(np.tan(half)), width=width, height=height)


def _vec(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.3g}" for x in v) + ")"


def scene_bounds(scene: object) -> tuple[np.ndarray, np.ndarray]:
    inst = scene.instances  # type: ignore[attr-defined]
    if len(inst):
        return (inst["aabb_min"].min(0).astype(np.float64),
                inst["aabb_max"].max(0).astype(np.float64))
    return -np.ones(3), np.ones(3)


def shade(hits: np.ndarray, directions: np.ndarray, mode: Mode) -> np.ndarray:
    """(N, 3) uint8 colours: normals mapped to [0, 1], or a colour per (instance, geometry)
    dimmed by the facing ratio so shapes stay readable; the background elsewhere. Only the hit
    rows are computed in float64 (a tile of sky costs a fill)."""
    if mode not in ("normals", "ids"):
        raise ValueError(f"unknown render mode {mode!r}: expected 'normals' or 'ids'")
    out = np.empty((len(hits), 3), np.uint8)
    out[:] = BACKGROUND
    h = np.flatnonzero(hits["hit"])
    if not len(h):
        return out
    hit = hits[h]
    n = hit["normal"].astype(np.float64)
    if mode == "normals":
        rgb = 0.5 * (n + 1)
    else:
        key = (hit["instance"].astype(np.uint64) * np.uint64(0x9E3779B1)
               + hit["geometry"].astype(np.uint64) * np.uint64(0x85EBCA77)) & np.uint64(0xFFFFFF)
        base = np.stack([(key >> np.uint64(s)) & np.uint64(0xFF) for s in (0, 8, 16)], 1)
        base = 0.25 + 0.75 * base.astype(np.float64) / 255
        facing = np.abs(np.einsum("ij,ij->i", n, directions[h].astype(np.float64)))
        rgb = base * (0.3 + 0.7 * facing[:, None])
    out[h] = np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
    return out


def png_chunks(width: int, height: int, row_blocks: Iterable[np.ndarray]) -> Iterator[bytes]:
    """An 8-bit RGB PNG, streamed: signature, IHDR, one IDAT per block of (rows, width, 3)
    uint8 rows (filter 0 per row, one zlib stream across them), IEND. Holds one block at a
    time, so a 16384 x 16384 picture never exists in memory whole."""
    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    yield b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0,
                                                          0, 0))
    stream = zlib.compressobj(PNG_COMPRESSION)
    rows = 0
    for block in row_blocks:
        n = block.shape[0]
        raw = np.zeros((n, 1 + width * 3), np.uint8)
        raw[:, 1:] = block.reshape(n, width * 3)
        rows += n
        data = stream.compress(raw.tobytes())
        if data:
            yield chunk(b"IDAT", data)
    if rows != height:
        raise ValueError(f"{rows} image rows for a {height}-row PNG")
    yield chunk(b"IDAT", stream.flush()) + chunk(b"IEND", b"")


def write_png(path: str | os.PathLike[str], image: np.ndarray, *,
              protect: frozenset[FileId] = frozenset()) -> None:
    """An (H, W, 3) uint8 image as a PNG; never over a file in `protect` (the scene it shows)."""
    h, w, _ = image.shape
    write_output(path, png_chunks(w, h, [image]), protect=protect)


def tile_rows(width: int) -> int:
    """Image rows per trace call: `TILE_RAYS` rays, at least one row."""
    return max(1, TILE_RAYS // width)


def render(scene_path: str | os.PathLike[str], out_png: str | os.PathLike[str],
           width: int = 640, height: int = 480, mode: Mode = "normals",
           prefer: str = "auto") -> dict[str, object]:
    """Load the cooked scene on a Vulkan device, trace one ray per pixel, write `out_png`.
    Returns what was done (device, hit fraction, load stats) for the CLI to print.

    Rays are made, traced, shaded and compressed `tile_rows` rows at a time while the PNG is
    written (atomically), so memory is bounded by a tile, not by the picture."""
    if width < 1 or height < 1:
        raise ValueError("width and height must be positive")
    protect = frozenset(identities([scene_path]))
    check_output(out_png, protect)  # an unusable output fails before the device work, not after
    scene = open_scene(Path(scene_path))
    try:
        camera = fit_camera(*scene_bounds(scene), width, height, where=scene_path)
        return _render(scene, camera, out_png, mode, prefer, protect)
    finally:
        scene.close()


def _render(scene: Scene, camera: Camera, out_png: str | os.PathLike[str], mode: Mode,
            prefer: str, protect: frozenset[FileId]) -> dict[str, object]:
    """The device part of `render`: the trace of each tile runs while the PNG is written, so
    the output's temporary file is open for as long as the device works (and is removed if
    it fails)."""
    width, height = camera.width, camera.height
    hit_count = 0
    with Device(prefer=prefer) as device:
        gpu = device.load(scene)

        def blocks() -> Iterator[np.ndarray]:
            nonlocal hit_count
            step = tile_rows(width)
            for first in range(0, height, step):
                end = min(height, first + step)
                origins, directions = camera.rays(first, end)
                hits = gpu.trace(origins, directions)
                hit_count += int(np.count_nonzero(hits["hit"]))
                yield shade(hits, directions, mode).reshape(end - first, width, 3)

        write_output(out_png, png_chunks(width, height, blocks()), protect=protect)
        stats = dict(gpu.stats)
        device_name = device.name
    return {"device": device_name, "width": width, "height": height, "mode": mode,
            "hit_fraction": hit_count / (width * height), "load": stats}
