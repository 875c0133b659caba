"""Parametric meshes for tests and benchmarks: arrays in the shapes the cooker's stages take.

Every generator returns `(positions, triangles)`: positions (V, 3), triangles (T, 3) indexing
them, wound counter-clockwise seen from outside (from +z for the flat ones). Positions are
float32 where the shape is final and float64 where callers derive more from them (the grids);
the dtype of each is stated. Vertex and triangle order are part of the contract: tests address
vertices by index (the quad grid's vertex y * (nx + 1) + x, the height field's x * (n + 1) + y).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def quad(z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A unit quad in the XY plane: 4 float32 positions, 2 CCW triangles as 6 u32 indices."""
    p = np.array([[0, 0, z], [1, 0, z], [1, 1, z], [0, 1, z]], np.float32)
    return p, np.array([0, 1, 2, 0, 2, 3], np.uint32)


def plane_grid(nx: int, ny: int | None = None,
               size: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """An nx x ny grid of quads on z = 0 over [0, size_x] x [0, size_y] (unit cells by default).

    Vertex y * (nx + 1) + x is float64 (x * size_x / nx, y * size_y / ny, 0); triangles are int64,
    two per cell, cell by cell in rows of x: (a, a + 1, a + nx + 2), (a, a + nx + 2, a + nx + 1).
    """
    ny = nx if ny is None else ny
    sx, sy = (nx, ny) if size is None else size
    xs, ys = np.meshgrid(np.linspace(0, sx, nx + 1), np.linspace(0, sy, ny + 1), indexing="xy")
    vertices = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    a = (np.arange(ny)[:, None] * (nx + 1) + np.arange(nx)[None, :]).ravel()
    k = nx + 1
    return vertices, np.stack([a, a + 1, a + k + 1, a, a + k + 1, a + k], axis=1).reshape(-1, 3)


def height_field(n: int, height: Callable[[np.ndarray, np.ndarray], np.ndarray],
                 spacing: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The surface z = height(x, y) over an n x n grid of cells `spacing` wide.

    Vertex x * (n + 1) + y (x-major); positions float32, triangles int64, per cell
    (x, y) (x + 1, y) (x, y + 1) and (x, y + 1) (x + 1, y) (x + 1, y + 1): manifold, wound +z up.
    """
    g = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1)
    g = g.reshape(-1, 2).astype(np.float64) * spacing
    pos = np.c_[g, height(g[:, 0], g[:, 1])].astype(np.float32)
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    return pos, np.r_[np.c_[i, i + n + 1, i + 1], np.c_[i + 1, i + n + 1, i + n + 2]]


def torus(n: int = 24, m: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Closed torus (major radius 1, minor 0.35): n segments around, m around the tube;
    float32 positions, u32 triangles. Genus one, so no unwrap can flatten it without seams."""
    u, v = np.meshgrid(np.arange(n) * 2 * np.pi / n, np.arange(m) * 2 * np.pi / m, indexing="ij")
    r = 1 + 0.35 * np.cos(v)
    pos = np.stack([r * np.cos(u), r * np.sin(u), 0.35 * np.sin(v)], -1).reshape(-1, 3)
    a = (np.arange(n)[:, None] * m + np.arange(m)[None, :]).ravel()
    b = ((np.arange(n)[:, None] + 1) % n * m + np.arange(m)[None, :]).ravel()
    c = (np.arange(n)[:, None] * m + (np.arange(m)[None, :] + 1) % m).ravel()
    d = ((np.arange(n)[:, None] + 1) % n * m + (np.arange(m)[None, :] + 1) % m).ravel()
    return pos.astype(np.float32), np.r_[np.c_[a, b, d], np.c_[a, d, c]].astype(np.uint32)


def uv_sphere(n_lat: int = 16, n_lon: int = 32,
              radius: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Welded UV sphere (one vertex per pole), outward winding; float32 positions, u32 triangles.

    `radius(theta, phi)` displaces the n_lat - 1 rings radially (theta from the north pole, phi
    around z); the poles stay at z = +1 and -1. Without it the sphere is the unit sphere.
    """
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    r = 1.0 if radius is None else radius(t, p)
    ring = np.stack([r * np.sin(t) * np.cos(p), r * np.sin(t) * np.sin(p), r * np.cos(t)], -1)
    pos = np.vstack([[0, 0, 1], ring.reshape(-1, 3), [0, 0, -1]]).astype(np.float32)
    row = 1 + np.arange(n_lat - 1)[:, None] * n_lon
    j = np.arange(n_lon)[None, :]
    a, b = row + j, row + (j + 1) % n_lon
    quads = [
        np.c_[a[:-1].ravel(), a[1:].ravel(), b[1:].ravel()],
        np.c_[a[:-1].ravel(), b[1:].ravel(), b[:-1].ravel()],
    ]
    top = np.c_[np.zeros(n_lon, int), a[0], b[0]]
    bottom = np.c_[np.full(n_lon, len(pos) - 1), b[-1], a[-1]]
    return pos, np.vstack([top, *quads, bottom]).astype(np.uint32)
