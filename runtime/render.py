"""Render a picture of a cooked scene through `GpuScene.trace`: the quickest visual check that a
cook and a load did what they should.

Why trace and not a rasteriser: the picture then shows exactly what the renderer's rays see
(TLAS instances, BLAS geometries, the geometry-info indirection to shading normals), so a wrong
transform, a flipped mirror or a broken vertex fetch shows up in the image.

The camera looks at the centre of the world bounds of every instance from a fixed
three-quarter direction, at the distance where the bounding sphere fills the vertical field of
view. The PNG writer is a few lines of zlib, so rendering needs no imaging library; the PNG is
written atomically.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Literal

import numpy as np

from .device import Device
from .files import write_atomic
from .scene import open as open_scene

Mode = Literal["normals", "ids"]
FOV_Y_DEG = 40.0
VIEW_DIR = np.array([0.55, 0.45, 0.7])  # from the target towards the eye; glTF is +Y up
UP = np.array([0.0, 1.0, 0.0])
BACKGROUND = np.array([24, 24, 28], np.uint8)


def fit_camera(lo: np.ndarray, hi: np.ndarray, width: int, height: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Origins and unit directions (H*W, 3) of a pinhole camera framing the box [lo, hi]."""
    center = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    half = np.radians(FOV_Y_DEG) / 2
    aspect = width / height
    dist = radius / np.sin(min(half, np.arctan(np.tan(half) * aspect)))
    back = VIEW_DIR / np.linalg.norm(VIEW_DIR)
    eye = center + back * dist
    fwd = -back
    right = np.cross(fwd, UP)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    ys = (1 - (np.arange(height) + 0.5) / height * 2) * np.tan(half)
    xs = ((np.arange(width) + 0.5) / width * 2 - 1) * np.tan(half) * aspect
    gx, gy = np.meshgrid(xs, ys)
    d = fwd + gx.reshape(-1, 1) * right + gy.reshape(-1, 1) * up
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(eye, d.shape).astype(np.float32), d.astype(np.float32)


def scene_bounds(scene: object) -> tuple[np.ndarray, np.ndarray]:
    inst = scene.instances  # type: ignore[attr-defined]
    if len(inst):
        return (inst["aabb_min"].min(0).astype(np.float64),
                inst["aabb_max"].max(0).astype(np.float64))
    return -np.ones(3), np.ones(3)


def shade(hits: np.ndarray, directions: np.ndarray, mode: Mode) -> np.ndarray:
    """(N, 3) uint8 colours: normals mapped to [0, 1], or a colour per (instance, geometry)
    dimmed by the facing ratio so shapes stay readable."""
    h = hits["hit"]
    rgb = np.tile(BACKGROUND, (len(hits), 1)).astype(np.float64) / 255
    n = hits["normal"].astype(np.float64)
    if mode == "normals":
        rgb[h] = 0.5 * (n[h] + 1)
    elif mode == "ids":
        key = (hits["instance"].astype(np.uint64) * np.uint64(0x9E3779B1)
               + hits["geometry"].astype(np.uint64) * np.uint64(0x85EBCA77)) & np.uint64(0xFFFFFF)
        base = np.stack([(key >> np.uint64(s)) & np.uint64(0xFF) for s in (0, 8, 16)], 1)
        base = 0.25 + 0.75 * base.astype(np.float64) / 255
        facing = np.abs(np.einsum("ij,ij->i", n, directions.astype(np.float64)))
        rgb[h] = base[h] * (0.3 + 0.7 * facing[h, None])
    else:
        raise ValueError(f"unknown render mode {mode!r}: expected 'normals' or 'ids'")
    return np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)


def write_png(path: str | os.PathLike[str], image: np.ndarray) -> None:
    """8-bit RGB PNG: signature, IHDR, one zlib IDAT (filter 0 per row), IEND."""
    h, w, _ = image.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), image.reshape(h, w * 3)], axis=1)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    png = (b"\x89PNG\r\n\x1a\n"
           + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)) + chunk(b"IEND", b""))
    write_atomic(path, png)


def render(scene_path: str | os.PathLike[str], out_png: str | os.PathLike[str],
           width: int = 640, height: int = 480, mode: Mode = "normals",
           prefer: str = "auto") -> dict[str, object]:
    """Load the cooked scene on a Vulkan device, trace one ray per pixel, write `out_png`.
    Returns what was done (device, hit fraction, load stats) for the CLI to print."""
    if width < 1 or height < 1:
        raise ValueError("width and height must be positive")
    scene = open_scene(Path(scene_path))
    lo, hi = scene_bounds(scene)
    origins, directions = fit_camera(lo, hi, width, height)
    with Device(prefer=prefer) as device:
        gpu = device.load(scene)
        hits = gpu.trace(origins, directions)
        stats = dict(gpu.stats)
        device_name = device.name
    image = shade(hits, directions, mode).reshape(height, width, 3)
    write_png(out_png, image)
    return {"device": device_name, "width": width, "height": height, "mode": mode,
            "hit_fraction": float(hits["hit"].mean()), "load": stats}
