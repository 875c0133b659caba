"""Valid scene tables built from plain arrays, without glTF: for tests, benchmarks and demos.

Why: the runtime's proofs need scenes with known geometry (mirrored instances, degenerate
groups, a million triangles, an empty scene) that a cook of a glTF file cannot produce on
demand. The tables follow every invariant of `runtime.format` (meshes tile the vertex and index
arrays, indices local to their mesh, the TLAS custom index is the group's first geometry), so
`runtime.container.write_scene` + `runtime.open` accept them like a cooked file.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import format as fmt


@dataclass
class Primitive:
    positions: np.ndarray  # (V, 3)
    indices: np.ndarray  # (T, 3), local to this primitive
    normals: np.ndarray | None = None  # (V, 3); default: per-vertex normals of the faces
    material: int = 0
    opaque: bool = True


@dataclass
class Placement:
    group: int
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))  # 4x4, column vectors
    flags: int = int(fmt.InstanceFlags.TRIANGLE_FACING_CULL_DISABLE)
    mask: int = 0xFF


def vertex_normals(positions: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (zero for vertices of degenerate triangles only)."""
    p = positions.astype(np.float64)
    n = np.zeros_like(p)
    if len(indices):
        f = np.cross(p[indices[:, 1]] - p[indices[:, 0]], p[indices[:, 2]] - p[indices[:, 0]])
        for k in range(3):
            np.add.at(n, indices[:, k], f)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.where(length > 0, length, 1), 0).astype(np.float32)


def scene_tables(groups: list[list[Primitive]], placements: list[Placement],
                 material_count: int = 1, double_sided: bool = True
                 ) -> dict[fmt.SectionKind, np.ndarray]:
    """Tables of a scene: group g is the BLAS of `groups[g]`'s non-empty primitives."""
    K = fmt.SectionKind
    prims = [(g, k, p) for g, plist in enumerate(groups) for k, p in enumerate(plist)]
    vcount = np.array([len(p.positions) for _, _, p in prims], np.int64)
    icount = np.array([3 * len(p.indices) for _, _, p in prims], np.int64)
    vertices = np.zeros(int(vcount.sum()), fmt.VERTEX_DTYPE)
    indices = np.zeros(int(icount.sum()), fmt.INDEX_DTYPE)
    meshes = np.zeros(len(prims), fmt.MESH_DTYPE)
    fv = np.concatenate([[0], np.cumsum(vcount)])
    fi = np.concatenate([[0], np.cumsum(icount)])
    for m, (g, k, p) in enumerate(prims):  # once per primitive, not per vertex
        pos = np.asarray(p.positions, np.float32).reshape(-1, 3)
        idx = np.asarray(p.indices, np.uint32).reshape(-1, 3)
        nrm = vertex_normals(pos, idx) if p.normals is None else np.asarray(p.normals, np.float32)
        sl = slice(int(fv[m]), int(fv[m + 1]))
        vertices["position"][sl] = pos
        vertices["normal"][sl] = nrm
        vertices["tangent"][sl] = (1, 0, 0, 1)
        indices[int(fi[m]):int(fi[m + 1])] = idx.reshape(-1)
        degenerate = len(pos) == 0 or len(idx) == 0
        meshes[m] = (fv[m], vcount[m], fi[m], icount[m], g, k, p.material,
                     int(fmt.MeshFlags.DEGENERATE) if degenerate else 0,
                     pos.min(0) if len(pos) else 0, pos.max(0) if len(pos) else 0)
    live = np.flatnonzero(meshes["index_count"] > 0)
    geometries = np.zeros(len(live), fmt.GEOMETRY_DTYPE)
    geometries["mesh_id"] = live
    geometries["material_id"] = meshes["material_id"][live]
    opaque = np.array([prims[m][2].opaque for m in live], bool)
    geometries["flags"] = np.where(opaque, int(fmt.GeometryFlags.OPAQUE), 0)
    group_of_geom = meshes["group_id"][live]
    grp = np.zeros(len(groups), fmt.GROUP_DTYPE)
    counts = np.bincount(group_of_geom, minlength=len(groups)) if len(live) else \
        np.zeros(len(groups), np.int64)
    grp["geometry_count"] = counts
    grp["first_geometry"] = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(groups) else []
    tri = np.bincount(group_of_geom, weights=meshes["index_count"][live] // 3,
                      minlength=len(groups)) if len(live) else np.zeros(len(groups))
    grp["triangle_count"] = tri.astype(np.uint32)

    live_pl = [pl for pl in placements if grp["geometry_count"][pl.group] > 0]
    tlas = np.zeros(len(live_pl), fmt.TLAS_INSTANCE_DTYPE)
    inst_rows = []
    for i, pl in enumerate(live_pl):  # once per placement; tests and demos place few
        t = np.asarray(pl.transform, np.float64)
        tlas[i]["transform"] = t[:3, :4]
        tlas[i]["custom_index_mask"], tlas[i]["sbt_offset_flags"] = fmt.pack_tlas_words(
            grp["first_geometry"][pl.group], pl.mask, 0, pl.flags)
        tlas[i]["group_id"] = pl.group
        for m in np.flatnonzero(meshes["group_id"] == pl.group):
            corners = np.array(np.meshgrid(*zip(meshes["aabb_min"][m], meshes["aabb_max"][m],
                                                strict=True))).reshape(3, -1).T
            w = corners @ t[:3, :3].T + t[:3, 3]
            inst_rows.append((t.astype(np.float32), np.nextafter(w.min(0).astype(np.float32),
                                                                 -np.inf),
                              np.nextafter(w.max(0).astype(np.float32), np.inf), m,
                              meshes["material_id"][m]))
    instances = np.array(inst_rows, fmt.INSTANCE_DTYPE) if inst_rows else \
        np.zeros(0, fmt.INSTANCE_DTYPE)
    materials = np.zeros(max(material_count, 1), fmt.MATERIAL_DTYPE)
    materials["double_sided"] = int(double_sided)
    materials["normal_texcoord"] = -1
    materials["alpha_cutoff"] = 0.5
    metadata = np.frombuffer(b'{"generator":"runtime.synthetic"}', np.uint8)
    return {K.VERTICES: vertices, K.INDICES: indices, K.MESHES: meshes, K.INSTANCES: instances,
            K.GROUPS: grp, K.GEOMETRIES: geometries, K.TLAS_INSTANCES: tlas,
            K.MATERIALS: materials, K.METADATA: metadata}


def grid_mesh(n: int, size: float = 1.0, z: float = 0.0) -> Primitive:
    """An n x n quad grid in the xy plane (2 n^2 triangles) in row (spatially coherent) order."""
    ax = np.linspace(-size / 2, size / 2, n + 1, dtype=np.float32)
    xx, yy = np.meshgrid(ax, ax)
    pos = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z, np.float32)], axis=1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    b, c, d = a + 1, a + n + 1, a + n + 2
    tris = np.stack([np.stack([a, b, d], 1), np.stack([a, d, c], 1)], axis=1).reshape(-1, 3)
    normals = np.tile(np.array([[0, 0, 1]], np.float32), (len(pos), 1))
    return Primitive(pos, tris.astype(np.uint32), normals)
