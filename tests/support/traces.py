"""Trace two scenes with the same rays and compare what they hit, in world space.

Why world space: a composed, deduplicated or recovered scene names different instances, groups
and triangle ids than the plain cook of the same geometry, so hits are compared by what a ray
sees: whether it hits, the distance t, and the world-space corners of the triangle it hits
(reached through the same instance -> custom index + geometry -> mesh -> local index path the
closest-hit shader takes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


def camera_rays(lo: np.ndarray, hi: np.ndarray, views: int = 6, res: int = 40
                ) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole cameras on a sphere around the bounds (Fibonacci directions, off the axes), each
    a res x res grid covering the bounds, pixel centres off the grid's symmetry."""
    center = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    k = np.arange(views) + 0.5
    phi = np.arccos(1 - 2 * k / views) + 0.1
    theta = np.pi * (1 + 5**0.5) * k + 0.3
    eyes = np.stack([np.sin(phi) * np.cos(theta), np.sin(phi) * np.sin(theta), np.cos(phi)], 1)
    s = (np.arange(res) + 0.5 + 0.1234) / res * 2 - 1
    sx, sy = np.meshgrid(s * 1.1, s * 1.1)
    origins, dirs = [], []
    for e in eyes:  # per camera
        fwd = -e
        up = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
        right = np.cross(fwd, up)
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        dd = fwd + (sx.reshape(-1, 1) * right + sy.reshape(-1, 1) * up) / 3 * 1.05
        dd /= np.linalg.norm(dd, axis=1, keepdims=True)
        origins.append(np.broadcast_to(center + e * radius * 3, dd.shape))
        dirs.append(dd)
    return np.concatenate(origins).astype(np.float32), np.concatenate(dirs).astype(np.float32)


def hit_triangles(scene: Any, hits: np.ndarray) -> np.ndarray:
    """World corners (H, 3, 3) of the triangle each hit record names."""
    inst = scene.tlas_instances[hits["instance"]]
    row = hits["custom_index"].astype(np.int64) + hits["geometry"]
    mesh = scene.meshes[scene.geometries["mesh_id"][row].astype(np.int64)]
    corner = mesh["first_index"].astype(np.int64)[:, None] + 3 * hits["primitive"][:, None] \
        + np.arange(3)
    local = scene.vertices["position"][mesh["first_vertex"].astype(np.int64)[:, None]
                                       + scene.indices[corner]].astype(np.float64)
    m = inst["transform"].astype(np.float64)
    return np.einsum("hij,hkj->hki", m[:, :, :3], local) + m[:, None, :, 3]


@dataclass(frozen=True)
class Trace:
    hit: np.ndarray  # (R,) bool
    t: np.ndarray  # (R,) float64, inf on a miss
    corners: np.ndarray  # (R, 3, 3) world corners of the hit triangle, NaN on a miss


def trace(device: Any, scene: Any, o: np.ndarray, d: np.ndarray) -> Trace:
    gpu = device.load(scene)
    try:
        r = gpu.trace(o, d)
    finally:
        gpu.close()
    hit = r["hit"].astype(bool)
    t = np.where(hit, r["t"].astype(np.float64), np.inf)
    corners = np.full((len(o), 3, 3), np.nan)
    if hit.any():
        corners[hit] = hit_triangles(scene, r[hit])
    return Trace(hit, t, corners)


def scene_diagonal(scene: Any) -> float:
    """The diagonal of the union of the instances' world boxes."""
    inst = scene.instances
    if len(inst) == 0:
        return 1.0
    lo, hi = inst["aabb_min"].min(axis=0), inst["aabb_max"].max(axis=0)
    return max(float(np.linalg.norm(hi.astype(np.float64) - lo)), 1e-6)


def same_triangle(a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    """(H,) whether the corner triples are one triangle (any corner order) within `tol`."""
    best = np.full(a.shape[0], np.inf)
    for perm in ((0, 1, 2), (1, 2, 0), (2, 0, 1), (0, 2, 1), (2, 1, 0), (1, 0, 2)):
        best = np.minimum(best, np.abs(a - b[:, perm]).max(axis=(1, 2)))
    return best <= tol


def mismatches(a: Trace, b: Trace, diag: float, rel: float = 1e-5) -> dict[str, float]:
    """Fractions of rays that disagree: on hit or miss, on t (by more than `rel` of the
    diagonal), on the world triangle hit (a corner further than `rel` of the diagonal)."""
    both = a.hit & b.hit
    far = np.abs(a.t[both] - b.t[both]) > rel * diag
    other = ~same_triangle(a.corners[both], b.corners[both], rel * diag)
    n = max(len(a.hit), 1)
    return {"hit": float(np.count_nonzero(a.hit != b.hit)) / n,
            "t": float(np.count_nonzero(far)) / n, "triangle": float(np.count_nonzero(other)) / n,
            "hits": float(np.count_nonzero(both)) / n}


__all__ = ["Trace", "camera_rays", "hit_triangles", "mismatches", "same_triangle",
           "scene_diagonal", "trace"]
