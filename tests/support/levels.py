"""Generated assets and level files for the scene-compiler tests and benchmarks.

* `blob`: an asymmetric closed mesh (a lumpy, squashed sphere) with area-weighted normals, a
  different shape per seed, so every generated asset is its own geometry;
* `similarity` / `bake`: a random rigid, uniformly scaled and optionally mirrored transform,
  and a mesh's positions and normals baked under one (float64, rounded once to float32), as an
  exporter that copies a mesh stores it;
* `write_asset` / `write_level`: a `.gltf` of meshes at given node matrices, and a TOML level;
* `generated_level`: the 1,000-placement level of 20 assets with baked copies (and optional
  near misses) in one extra asset, with the counts a compile of it must report.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.synthetic import vertex_normals
from tests.support.gltf import GltfBuilder
from tests.support.meshes import uv_sphere


@dataclass(frozen=True)
class Mesh:
    positions: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (T, 3) uint32, CCW from outside
    normals: np.ndarray  # (V, 3) float32


def blob(seed: int, n_lat: int = 8, n_lon: int = 12) -> Mesh:
    """A lumpy ellipsoid: radii (1, 0.7, 0.45) with 15% radial noise per vertex."""
    rng = np.random.default_rng(seed)
    pos, tri = uv_sphere(n_lat, n_lon)
    pos = np.asarray(pos, np.float64)
    pos = pos * (1.0 + 0.15 * rng.random((pos.shape[0], 1))) * (1.0, 0.7, 0.45)
    pos32 = pos.astype(np.float32)
    tri = np.asarray(tri, np.uint32).reshape(-1, 3)
    return Mesh(pos32, tri, vertex_normals(pos32, tri))


def similarity(rng: np.random.Generator, *, mirror: bool = False, scale: tuple[float, float]
               = (0.5, 2.0), reach: float = 20.0) -> np.ndarray:
    """A 4x4 float64 s Q + t: Q a random rotation (times a reflection when `mirror`)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    if mirror:
        q = q @ np.diag([1.0, 1.0, -1.0])
    m = np.eye(4)
    m[:3, :3] = rng.uniform(*scale) * q
    m[:3, 3] = rng.uniform(-reach, reach, 3)
    return m


def bake(mesh: Mesh, transform: np.ndarray) -> Mesh:
    """`mesh` with its positions moved by `transform` and its normals rotated with it."""
    lin = transform[:3, :3]
    pos = mesh.positions.astype(np.float64) @ lin.T + transform[:3, 3]
    nrm = mesh.normals.astype(np.float64) @ np.linalg.inv(lin)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return Mesh(pos.astype(np.float32), mesh.triangles.copy(), nrm.astype(np.float32))


def write_asset(path: Path, meshes: list[Mesh],
                placements: list[tuple[int, np.ndarray]] | None = None) -> Path:
    """A `.gltf` (+ `.bin`) with one glTF mesh per `meshes` entry, each placed by one root node
    per (mesh index, 4x4 matrix) of `placements` (default: each mesh once, at the identity)."""
    b = GltfBuilder()
    for m in meshes:
        b.mesh([b.primitive(m.positions, m.triangles, normals=m.normals)])
    for mesh, matrix in placements if placements is not None else [
            (i, np.eye(4)) for i in range(len(meshes))]:
        if np.array_equal(matrix, np.eye(4)):
            b.node(mesh=mesh)
        else:
            b.node(mesh=mesh, matrix=np.asarray(matrix, np.float64).T.reshape(-1).tolist())
    return b.write(path)


def write_level(path: Path, assets: dict[str, str],
                places: list[tuple[str, list[np.ndarray]]]) -> Path:
    """A TOML level: `assets` maps names to sources; each place is (asset, 4x4 matrices)."""
    lines = ["[assets]"]
    lines += [f"{json.dumps(name)} = {{ source = {json.dumps(src)} }}"
              for name, src in assets.items()]
    for name, mats in places:
        cols = [", ".join(repr(float(x)) for x in np.asarray(m, np.float64).T.reshape(-1))
                for m in mats]
        lines += ["", "[[place]]", f"asset = {json.dumps(name)}",
                  "matrices = [" + ", ".join(f"[{c}]" for c in cols) + "]"]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@dataclass(frozen=True)
class GeneratedLevel:
    path: Path
    assets: int
    placements: int  # [[place]] matrices of the base assets
    baked: int  # baked copies (recoverable), all in the asset "baked"
    near_misses: int  # copies that must never merge, in the asset "near"
    tolerance: float


def generated_level(folder: Path, *, assets: int = 20, placements: int = 1000,
                    baked_fraction: float = 0.1, near_misses: bool = True,
                    tolerance: float = 1e-5, seed: int = 0) -> GeneratedLevel:
    """`placements` random placements of `assets` blobs, plus one asset holding
    `baked_fraction * placements` baked copies of them under random similarities (every third
    one mirrored) and, with `near_misses`, one asset of copies that are not copies: per base
    mesh, one with a vertex moved by 10x `tolerance` of its diagonal and one with a triangle's
    winding reversed."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    bases = [blob(seed * 1000 + i) for i in range(assets)]
    sources = {f"a{i}": write_asset(folder / f"a{i}.gltf", [m]).name
               for i, m in enumerate(bases)}
    which = rng.integers(0, assets, placements)
    places = [(f"a{i}", [similarity(rng, mirror=bool(k % 7 == 0))])
              for k, i in enumerate(which)]
    n_baked = int(round(baked_fraction * placements))
    copies = [bake(bases[int(rng.integers(0, assets))], similarity(rng, mirror=k % 3 == 0))
              for k in range(n_baked)]
    sources["baked"] = write_asset(folder / "baked.gltf", copies).name
    places.append(("baked", [np.eye(4)]))
    n_near = 0
    if near_misses:
        near = []
        for m in bases[:5]:
            moved = bake(m, similarity(rng))
            pos = moved.positions.astype(np.float64)
            diag = float(np.linalg.norm(pos.max(0) - pos.min(0)))
            pos[3] += 10 * tolerance * diag * np.array([0.6, 0.0, 0.8])
            near.append(Mesh(pos.astype(np.float32), moved.triangles, moved.normals))
            flipped = bake(m, similarity(rng))
            tri = flipped.triangles.copy()
            tri[5] = tri[5][[0, 2, 1]]
            near.append(Mesh(flipped.positions, tri, flipped.normals))
        sources["near"] = write_asset(folder / "near.gltf", near).name
        places.append(("near", [np.eye(4)]))
        n_near = len(near)
    path = write_level(folder / "level.toml", sources, places)
    return GeneratedLevel(path, assets, placements, n_baked, n_near, tolerance)
