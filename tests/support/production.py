"""Generated models of what production exporters write: KHR_texture_transform on normal maps,
morph targets with default weights, skins, several scenes and meshes no scene places.

Each writer puts one small `.gltf` (+ `.bin`) on disk through `GltfBuilder` and returns its
path; the arrays it was made from are returned where a test compares the cook against them.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from tests.support.gltf import GltfBuilder
from tests.support.meshes import plane_grid

TRANSFORM = "KHR_texture_transform"


def bumpy_grid(n: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(positions, normals, uvs, triangles) of a curved n x n grid with smooth analytic normals
    and uvs over [0, 1]^2: a surface whose tangents vary from vertex to vertex."""
    pos, tri = plane_grid(n, size=(2.0, 2.0))
    x, y = pos[:, 0], pos[:, 1]
    pos[:, 2] = 0.3 * np.sin(2 * x) * np.cos(1.5 * y)
    dzdx = 0.6 * np.cos(2 * x) * np.cos(1.5 * y)
    dzdy = -0.45 * np.sin(2 * x) * np.sin(1.5 * y)
    nrm = np.stack([-dzdx, -dzdy, np.ones_like(x)], axis=1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    uv = pos[:, :2] / 2.0
    return (pos.astype(np.float32), nrm.astype(np.float32), uv.astype(np.float32),
            tri.astype(np.uint32))


def apply_transform(uv: np.ndarray, ext: dict[str, Any]) -> np.ndarray:
    """The extension's T @ R @ S on float32 uvs (float64 arithmetic, one rounding), written
    from the specification independently of the cooker."""
    ox, oy = ext.get("offset", [0.0, 0.0])
    sx, sy = ext.get("scale", [1.0, 1.0])
    r = ext.get("rotation", 0.0)
    u, v = uv[:, 0].astype(np.float64) * sx, uv[:, 1].astype(np.float64) * sy
    return np.stack([math.cos(r) * u + math.sin(r) * v + ox,
                     -math.sin(r) * u + math.cos(r) * v + oy], axis=1).astype(np.float32)


def normal_mapped_grid(path: Path, *, normal_ext: dict[str, Any] | None = None,
                       base_ext: dict[str, Any] | None = None, base_color: bool = False,
                       uv: np.ndarray | None = None) -> Path:
    """The bumpy grid with a normal-mapped material: the normal texture carries `normal_ext`
    (KHR_texture_transform), a base colour texture (with `base_color`) carries `base_ext`;
    `uv` replaces the grid's uvs (a reference with the transform applied to its data)."""
    pos, nrm, grid_uv, tri = bumpy_grid()
    b = GltfBuilder()
    normal: dict[str, Any] = {"index": 0}
    if normal_ext is not None:
        normal["extensions"] = {TRANSFORM: normal_ext}
    props: dict[str, Any] = {"name": "painted", "normalTexture": normal}
    if base_color:
        base: dict[str, Any] = {"index": 0}
        if base_ext is not None:
            base["extensions"] = {TRANSFORM: base_ext}
        props["pbrMetallicRoughness"] = {"baseColorTexture": base}
    mat = b.material(**props)
    b.doc["textures"] = [{}]
    if normal_ext is not None or base_ext is not None:
        b.doc["extensionsUsed"] = [TRANSFORM]
    b.node(mesh=b.mesh([b.primitive(pos, tri, normals=nrm,
                                    uv0=grid_uv if uv is None else uv, material=mat)]))
    return b.write(path)


def morph_quad(path: Path, *, mesh_weights: list[float] | None = (1.0,),
               node_weights: list[list[float] | None] = (None,)) -> Path:
    """A unit quad with one POSITION + NORMAL morph target (z += 0.5 at vertex 2, normal
    tilted), `mesh.weights` and one node per entry of `node_weights` (None: no override),
    each moved 3 units along x."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    nrm = np.tile(np.float32([0, 0, 1]), (4, 1))
    b = GltfBuilder()
    prim = b.primitive(pos, np.array([0, 1, 2, 0, 2, 3]), normals=nrm)
    dpos = np.zeros((4, 3), np.float32)
    dpos[2, 2] = 0.5
    dnrm = np.zeros((4, 3), np.float32)
    dnrm[2] = (0.0, -0.6, 0.0)
    prim["targets"] = [{"POSITION": b.accessor(dpos), "NORMAL": b.accessor(dnrm)}]
    mesh = b.mesh([prim])
    if mesh_weights is not None:
        b.doc["meshes"][mesh]["weights"] = list(mesh_weights)
    for k, w in enumerate(node_weights):
        props: dict[str, Any] = {"translation": [3.0 * k, 0.0, 0.0]}
        if w is not None:
            props["weights"] = list(w)
        b.node(mesh=mesh, **props)
    return b.write(path)


def skinned_quad(path: Path) -> Path:
    """A quad bound to a two-joint skin (JOINTS_0/WEIGHTS_0, inverse bind matrices)."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    b = GltfBuilder()
    prim = b.primitive(pos, np.array([0, 1, 2, 0, 2, 3]),
                       normals=np.tile(np.float32([0, 0, 1]), (4, 1)))
    prim["attributes"]["JOINTS_0"] = b.accessor(np.array([[0, 1, 0, 0]] * 4, np.uint8))
    prim["attributes"]["WEIGHTS_0"] = b.accessor(np.array([[0.5, 0.5, 0, 0]] * 4, np.float32))
    ibm = b.accessor(np.tile(np.eye(4, dtype=np.float32).reshape(1, 16), (2, 1)))
    joint0 = b.node(root=False)
    joint1 = b.node(root=False, translation=[0.0, 1.0, 0.0])
    b.doc["nodes"][joint0]["children"] = [joint1]
    b.doc["skins"] = [{"joints": [joint0, joint1], "inverseBindMatrices": ibm}]
    b.node(mesh=b.mesh([prim]), skin=0)
    b.doc["scenes"][0]["nodes"].append(joint0)
    return b.write(path)


def scenes_and_spares(path: Path, *, default: int | None = 0) -> Path:
    """Three meshes (a quad of 2, 4 and 8 triangles... as 1x1, 2x1 and 2x2 grids): scene 0
    "day" places mesh 0, scene 1 "night" places mesh 1, mesh 2 no scene places. `default`
    is the `scene` property (None: absent)."""
    b = GltfBuilder()
    meshes = []
    for nx, ny in ((1, 1), (2, 1), (2, 2)):
        pos, tri = plane_grid(nx, ny)
        meshes.append(b.mesh([b.primitive(pos.astype(np.float32), tri,
                                          normals=np.tile(np.float32([0, 0, 1]),
                                                          (pos.shape[0], 1)))]))
    day = b.node(mesh=meshes[0], root=False)
    night = b.node(mesh=meshes[1], root=False)
    b.doc["scenes"] = [{"name": "day", "nodes": [day]}, {"name": "night", "nodes": [night]}]
    if default is None:
        del b.doc["scene"]
    else:
        b.doc["scene"] = default
    return b.write(path)
