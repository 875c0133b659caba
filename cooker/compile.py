"""Scene compile: from cooked meshes and placements to every table of the scene file.

Why a stage: it is where the ray-tracing structure is decided, once, offline:
* one mesh row per cooked triangle primitive (`mesh_row`, `mesh_table`), grouped per glTF mesh,
  with consecutive vertex and index ranges and its local AABB; a primitive left without
  triangles is flagged DEGENERATE and gets no geometry;
* one mesh instance per (placement, triangle primitive), in traversal order, with its world AABB
  from the 8 transformed corners of the mesh's local AABB (float64, rounded outward to float32);
* one BLAS group per glTF mesh whose geometries are its non-degenerate primitives, in primitive
  order; groups with no geometry get no BLAS; with a `Sharing` (`cooker.dedup`), a group served
  by another group's BLAS has no geometry of its own and its placements become TLAS instances
  of the serving group under placement @ the sharing transform;
* geometry flags: OPAQUE for opaque materials, NO_DUPLICATE_ANY_HIT for MASK and BLEND;
* one TLAS instance per unique (group, float32 world transform), compared bit-exactly, ordered
  along a Morton curve of their world-box centres (or in traversal order); flags FLIP_FACING for a
  negative determinant (Vulkan decides facing in object space, glTF flips winding for mirrored
  nodes), FACING_CULL_DISABLE when every geometry of the group is double-sided.
Vectorized over placements and instances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime import format as fmt

from .group_rows import group_rows, use_compiled
from .order import morton_order
from .scene_graph import Placements


class SceneLimitError(ValueError):
    """The scene does not fit the format's fixed-width fields (u32 ranges, 24-bit indices)."""


@dataclass
class CompileStats:
    instances: int = 0
    blas_groups: int = 0
    geometries: int = 0
    tlas_instances: int = 0
    tlas_duplicates_dropped: int = 0
    mirrored_tlas_instances: int = 0
    degenerate_meshes: int = 0


@dataclass(frozen=True)
class Sharing:
    """Which group's BLAS draws each group: group g's local geometry is
    `transform[g] @` group `canonical[g]`'s (identity for bit-identical content). A serving
    group serves itself; chains are resolved by whoever builds this (`cooker.dedup`)."""

    canonical: np.ndarray  # (G,) int64
    transform: np.ndarray  # (G, 4, 4) float64, column vectors


@dataclass(frozen=True)
class CompiledTables:
    instances: np.ndarray
    groups: np.ndarray
    geometries: np.ndarray
    tlas_instances: np.ndarray


def compile_scene(meshes: np.ndarray, mesh_base: np.ndarray, placements: Placements,
                  materials: np.ndarray, *, morton: bool, sharing: Sharing | None = None
                  ) -> tuple[CompiledTables, CompileStats]:
    """Every table the runtime builds its acceleration structures from (see the module docstring).

    Why offline: the grouping, deduplication and ordering decided here are what lets the runtime
    build all BLAS in one batched call and the TLAS straight from the file's table.
    `meshes` is the MESH_DTYPE table (one row per triangle primitive, grouped per glTF mesh);
    `mesh_base[m]` is glTF mesh m's first row (len = glTF meshes + 1). `sharing` (None: every
    group draws itself) moves geometry and TLAS instances to the serving groups.
    """
    stats = CompileStats()
    n_groups = mesh_base.shape[0] - 1
    prim_counts = np.diff(mesh_base)
    stats.degenerate_meshes = int(np.count_nonzero(meshes["flags"] & fmt.MeshFlags.DEGENERATE))

    # Groups and the geometry table in BLAS build order.
    live = (meshes["flags"] & fmt.MeshFlags.DEGENERATE) == 0
    if sharing is not None:
        serves = sharing.canonical == np.arange(n_groups)
        live &= serves[meshes["group_id"].astype(np.int64)]
    geom_mesh = np.nonzero(live)[0]
    geometries = np.zeros(geom_mesh.shape[0], dtype=fmt.GEOMETRY_DTYPE)
    geometries["mesh_id"] = geom_mesh
    geometries["material_id"] = meshes["material_id"][geom_mesh]
    opaque = materials["alpha_mode"][geometries["material_id"]] == fmt.AlphaMode.OPAQUE
    geometries["flags"] = np.where(opaque, int(fmt.GeometryFlags.OPAQUE),
                                   int(fmt.GeometryFlags.NO_DUPLICATE_ANY_HIT_INVOCATION))
    group_of_geom = meshes["group_id"][geom_mesh].astype(np.int64)
    groups = np.zeros(n_groups, dtype=fmt.GROUP_DTYPE)
    groups["geometry_count"] = np.bincount(group_of_geom, minlength=n_groups)
    groups["first_geometry"] = np.cumsum(groups["geometry_count"]) - groups["geometry_count"]
    tri_per_geom = meshes["index_count"][geom_mesh].astype(np.int64) // 3
    groups["triangle_count"] = np.bincount(group_of_geom, weights=tri_per_geom,
                                           minlength=n_groups).astype(np.int64)
    if geometries.shape[0] > fmt.MAX_CUSTOM_INDEX:
        raise SceneLimitError(f"{geometries.shape[0]} geometries exceed the 24-bit TLAS custom "
                              "index")
    stats.blas_groups = int(np.count_nonzero(groups["geometry_count"]))
    stats.geometries = int(geometries.shape[0])

    # Mesh instances: every placement times every primitive of its mesh.
    world32 = placements.world.astype(np.float32)
    per_place = prim_counts[placements.mesh]
    place_of_inst = np.repeat(np.arange(placements.mesh.shape[0]), per_place)
    first_row = np.repeat(mesh_base[placements.mesh], per_place)
    within = np.arange(place_of_inst.shape[0]) - np.repeat(np.cumsum(per_place) - per_place,
                                                           per_place)
    mesh_id = (first_row + within).astype(np.int64)
    instances = np.zeros(mesh_id.shape[0], dtype=fmt.INSTANCE_DTYPE)
    instances["transform"] = world32[place_of_inst]
    instances["mesh_id"] = mesh_id
    instances["material_id"] = meshes["material_id"][mesh_id]
    lo, hi = world_aabbs(meshes["aabb_min"][mesh_id], meshes["aabb_max"][mesh_id],
                         world32[place_of_inst])
    instances["aabb_min"], instances["aabb_max"] = lo, hi
    stats.instances = int(instances.shape[0])

    tlas = _tlas_instances(placements, world32, groups, meshes, mesh_base, materials, morton,
                           stats, sharing)
    return CompiledTables(instances, groups, geometries, tlas), stats


def mesh_row(mesh: int, primitive: int, material: int, vertices: np.ndarray,
             triangles: np.ndarray) -> tuple:
    """One cooked primitive's MESH_DTYPE fields but its ranges (`mesh_table` adds those).

    A primitive left without triangles (all degenerate) is flagged DEGENERATE with a zero box:
    it keeps its row, so mesh ids still follow the glTF, but gets no BLAS geometry.
    """
    if triangles.shape[0] == 0:
        zero = np.zeros(3, np.float32)
        return (mesh, primitive, material, int(fmt.MeshFlags.DEGENERATE), zero, zero)
    pos = vertices["position"]
    return (mesh, primitive, material, 0, pos.min(axis=0), pos.max(axis=0))


def mesh_table(rows: list[tuple], vertex_parts: list[np.ndarray],
               index_parts: list[np.ndarray]) -> np.ndarray:
    """The MESH_DTYPE table: `mesh_row` rows plus each primitive's vertex and index range.

    Ranges are consecutive in row order, the order the vertex and index sections concatenate.
    """
    meshes = np.zeros(len(rows), dtype=fmt.MESH_DTYPE)
    if not rows:
        return meshes
    vcount = np.array([v.shape[0] for v in vertex_parts], dtype=np.int64)
    icount = np.array([i.shape[0] for i in index_parts], dtype=np.int64)
    if vcount.sum() >= 1 << 32 or icount.sum() >= 1 << 32:
        raise SceneLimitError("the scene has 2^32 or more vertices or indices (u32 ranges)")
    meshes["vertex_count"] = vcount
    meshes["first_vertex"] = np.cumsum(vcount) - vcount
    meshes["index_count"] = icount
    meshes["first_index"] = np.cumsum(icount) - icount
    meshes["group_id"] = [r[0] for r in rows]
    meshes["primitive"] = [r[1] for r in rows]
    meshes["material_id"] = [r[2] for r in rows]
    meshes["flags"] = [r[3] for r in rows]
    meshes["aabb_min"] = np.array([r[4] for r in rows], dtype=np.float32)
    meshes["aabb_max"] = np.array([r[5] for r in rows], dtype=np.float32)
    return meshes


def world_aabbs(local_min: np.ndarray, local_max: np.ndarray, transforms: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """World boxes of local boxes under (N,4,4) transforms: 8 corners, float64, outward to f32.

    For many boxes (`cooker.group_rows.use_compiled`) one compiled loop
    (`cooker.kernels.world_boxes`) does the same float64 operations in the same order, with no
    (N, 3, 3) temporaries: the same bytes.
    """
    if use_compiled(local_min.shape[0]):
        from . import kernels

        out_lo = np.empty((local_min.shape[0], 3), np.float32)
        out_hi = np.empty((local_min.shape[0], 3), np.float32)
        kernels.world_boxes(local_min, local_max, transforms, out_lo, out_hi)
        return out_lo, out_hi
    lo = local_min.astype(np.float64)
    hi = local_max.astype(np.float64)
    m = transforms.astype(np.float64)
    # |M| trick (Arvo): centre transforms exactly, extent through |R|; same box as 8 corners.
    centre = (lo + hi) * 0.5
    half = (hi - lo) * 0.5
    wc = np.einsum("nij,nj->ni", m[:, :3, :3], centre) + m[:, :3, 3]
    we = np.einsum("nij,nj->ni", np.abs(m[:, :3, :3]), half)
    exact_lo, exact_hi = wc - we, wc + we
    out_lo = exact_lo.astype(np.float32)
    out_hi = exact_hi.astype(np.float32)
    # float32 rounding may land inside the exact box: step outward where it did.
    out_lo = np.where(out_lo > exact_lo, np.nextafter(out_lo, np.float32(-np.inf)), out_lo)
    out_hi = np.where(out_hi < exact_hi, np.nextafter(out_hi, np.float32(np.inf)), out_hi)
    return out_lo, out_hi


def _tlas_instances(placements: Placements, world32: np.ndarray, groups: np.ndarray,
                    meshes: np.ndarray, mesh_base: np.ndarray, materials: np.ndarray,
                    morton: bool, stats: CompileStats, sharing: Sharing | None) -> np.ndarray:
    group = placements.mesh
    if sharing is not None:
        group, world32 = _served(placements, world32, sharing)
    has_blas = groups["geometry_count"][group] > 0
    cand = np.nonzero(has_blas)[0]
    if cand.size == 0:
        return np.zeros(0, dtype=fmt.TLAS_INSTANCE_DTYPE)
    key = np.zeros(cand.shape[0], dtype=[("group", "<u8"), ("m", "<f4", (3, 4))])
    key["group"] = group[cand]
    key["m"] = world32[cand, :3, :]
    first, _ = group_rows(key)
    keep = cand[first]  # first occurrence of each (group, transform), traversal order
    stats.tlas_duplicates_dropped = int(cand.shape[0] - keep.shape[0])

    g = group[keep]
    m = world32[keep]
    if morton and keep.shape[0] > 1:
        glo, ghi = _group_local_boxes(meshes, mesh_base)
        wlo, whi = world_aabbs(glo[g], ghi[g], m)
        order = morton_order((wlo.astype(np.float64) + whi) * 0.5)
        g, m = g[order], m[order]

    # Facing: det < 0 mirrors; all-double-sided groups disable facing culling.
    det = np.linalg.det(m[:, :3, :3].astype(np.float64))
    flags = np.where(det < 0, int(fmt.InstanceFlags.TRIANGLE_FLIP_FACING), 0)
    ds = _group_all_double_sided(meshes, mesh_base, materials)
    flags = flags | np.where(ds[g], int(fmt.InstanceFlags.TRIANGLE_FACING_CULL_DISABLE), 0)
    stats.mirrored_tlas_instances = int(np.count_nonzero(det < 0))

    tlas = np.zeros(g.shape[0], dtype=fmt.TLAS_INSTANCE_DTYPE)
    tlas["transform"] = m[:, :3, :]
    tlas["custom_index_mask"], tlas["sbt_offset_flags"] = fmt.pack_tlas_words(
        groups["first_geometry"][g], fmt.MAX_BYTE_FIELD, 0, flags)
    tlas["group_id"] = g
    stats.tlas_instances = int(tlas.shape[0])
    return tlas


def _served(placements: Placements, world32: np.ndarray, sharing: Sharing
            ) -> tuple[np.ndarray, np.ndarray]:
    """Each placement's serving group and its float32 TLAS transform: placement @ the sharing
    transform, computed in float64 where that transform is not the identity (elsewhere the
    placement's own float32 matrix, bit for bit)."""
    own = placements.mesh
    moved = ~np.all(sharing.transform[own] == np.eye(4), axis=(1, 2))
    world = world32.copy()
    if np.any(moved):
        with np.errstate(over="ignore"):
            world[moved] = (placements.world[moved] @ sharing.transform[own[moved]]).astype(
                np.float32)
        if not np.all(np.isfinite(world[moved])):
            raise SceneLimitError("a recovered instance's transform overflows float32")
    return sharing.canonical[own], world


def _group_local_boxes(meshes: np.ndarray, mesh_base: np.ndarray) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """Union of each group's live mesh boxes (zeros for groups without geometry)."""
    n = mesh_base.shape[0] - 1
    live = (meshes["flags"] & fmt.MeshFlags.DEGENERATE) == 0
    gid = meshes["group_id"].astype(np.int64)
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    np.minimum.at(lo, gid[live], meshes["aabb_min"][live].astype(np.float64))
    np.maximum.at(hi, gid[live], meshes["aabb_max"][live].astype(np.float64))
    empty = ~np.isfinite(lo[:, 0])
    lo[empty] = 0.0
    hi[empty] = 0.0
    return lo, hi


def _group_all_double_sided(meshes: np.ndarray, mesh_base: np.ndarray,
                            materials: np.ndarray) -> np.ndarray:
    n = mesh_base.shape[0] - 1
    live = (meshes["flags"] & fmt.MeshFlags.DEGENERATE) == 0
    single = materials["double_sided"][meshes["material_id"]] == 0
    gid = meshes["group_id"].astype(np.int64)
    any_single = np.bincount(gid[live & single], minlength=n) > 0
    return ~any_single
