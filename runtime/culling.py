"""Frustum culling of instance AABBs: planes from a view-projection, three tests, draw grouping.

Conventions and invariants (everything below relies on them):

* Column vectors: ``clip = M @ [x, y, z, 1]`` with ``M`` a (4, 4) numpy array indexed
  ``M[row, col]``. A GLM ``mat4`` is column-major, so ``np.frombuffer(glm_bytes).reshape(4, 4)``
  gives ``M.T``: pass its transpose (`extract_frustum` cannot tell the two apart).
* A plane is a row ``(nx, ny, nz, d)``; a point is inside when ``n . x + d >= 0``. Planes come
  in clip-space order: x >= -w, x <= w, y >= -w, y <= w, then the two depth planes ``z >= 0``
  (or ``z >= -w`` for OpenGL depth) and ``z <= w``. With reversed-Z the first depth plane is the
  far one; the tests do not care which is which.
* Every plane is normalised (``|n| = 1``) or is the always-pass plane ``(0, 0, 0, 1)``: a plane
  whose normal is (near) zero, as the far plane of an infinite projection is, never divides.
* Touching counts as intersecting (closed sets), so a flat box lying on a plane is visible.
* Every test is conservative: `cull` and `cull_spheres` keep at least every box that
  `cull_exact` (the separating-axis reference, in float64) keeps. The fast paths (compiled,
  `runtime.cull_kernels`) add a rigorous rounding slack per box and plane, derived in
  `_rounding_slack` from that box's own coordinates, instead of trusting luck: whether a box
  is kept never depends on the other boxes of the call.
* NaN in a box keeps it (a comparison with NaN never rejects); NaN or Inf in a matrix raises.
* Results are ascending ``uint32`` instance indices.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from . import format as fmt

Depth = Literal["zero_to_one", "minus_one_to_one"]

PLANE_NAMES = ("left", "right", "bottom", "top", "depth_low", "depth_high")
ALWAYS_PASS = np.array([0.0, 0.0, 0.0, 1.0])
DEGENERATE_RTOL = 1e-6
"""A plane whose normal is shorter than this times the longest one is treated as absent: it is at
least ~1e6 frustum sizes away (an infinite or nearly infinite far plane). Dropping a plane only
keeps more boxes, so this is always safe."""


# --------------------------------------------------------------------------- planes


def extract_frustum(view_proj: Any, depth: Depth = "zero_to_one") -> np.ndarray:
    """The six frustum planes of `view_proj` (Gribb-Hartmann), shape (6, 4), float64.

    Each clip-space inequality is a linear form in the rows r0..r3 of M: x >= -w is
    ``(r3 + r0) . X >= 0`` and so on. Vulkan's depth range is ``0 <= z <= w``, so its first
    depth plane is ``r2`` alone; OpenGL's ``-w <= z <= w`` gives ``r3 + r2``. Reversed-Z,
    infinite far, orthographic and off-centre projections need nothing special: they only change
    the rows. Raises ValueError for a non-finite matrix or one that bounds no frustum.
    """
    m = np.asarray(view_proj, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"view_proj must be a 4x4 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("view_proj contains NaN or Inf; no frustum can be extracted")
    if depth == "zero_to_one":
        z_low = m[2]
    elif depth == "minus_one_to_one":
        z_low = m[3] + m[2]
    else:
        raise ValueError(f"depth must be 'zero_to_one' or 'minus_one_to_one', got {depth!r}")
    raw = np.stack([m[3] + m[0], m[3] - m[0], m[3] + m[1], m[3] - m[1], z_low, m[3] - m[2]])
    norms = np.linalg.norm(raw[:, :3], axis=1)
    longest = float(norms.max())
    degenerate = norms <= DEGENERATE_RTOL * longest
    if longest == 0.0 or degenerate[:4].any() or degenerate[4:].all():
        raise ValueError("view_proj bounds no frustum (a side plane or both depth planes vanish)")
    planes = np.empty((6, 4))
    planes[~degenerate] = raw[~degenerate] / norms[~degenerate, None]
    planes[degenerate] = ALWAYS_PASS
    return planes


def _check_planes(planes: Any) -> np.ndarray:
    p = np.asarray(planes, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 4 or p.shape[0] == 0:
        raise ValueError(f"planes must have shape (P, 4), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("planes contain NaN or Inf")
    return p


def _active(planes: np.ndarray) -> np.ndarray:
    """Planes that can reject something (always-pass rows removed)."""
    return planes[np.any(planes[:, :3] != 0.0, axis=1)]


# --------------------------------------------------------------------------- fast tests

_UNIT_ROUNDOFF = 2.0 ** -53
SLACK_UNITS = 32.0
"""The slack is this many float64 unit roundoffs of each term's magnitude. Four would bound the
kernel's own rounding (a sum of 4 products, `_rounding_slack`); the rest covers the float64
rounding of `exact_mask` (6 products) and of the slack's own arithmetic, with room to spare."""

COORDINATE_LIMIT = 1e300
"""Boxes with a coordinate beyond this are kept untested: float64 sums of such terms could
overflow, and no float32 box (|x| < 3.5e38) comes near it."""


def _rounding_slack(planes: np.ndarray, extra_terms: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-plane ``(a, b)``: a box whose largest absolute coordinate is m is rejected by plane p
    only when its computed distance is below ``-(a_p m + b_p)``.

    Float error analysis, per box and per plane (nothing is shared with another box, so the
    test of a box never depends on its neighbours): the kernel computes
    ``D = fl(n_x x + n_y y + n_z z + d)`` in float64 from exact float64 coordinates (a float32
    is exact in float64), a dot product of 4 terms, so ``|D - exact| <= g_4 T`` with
    ``g_4 = 4u / (1 - 4u)`` and ``T = sum_j |n_j x_j| + |d| <= |n|_1 m + |d|``. `extra_terms` is
    the number of further terms of magnitude <= m (a sphere's radius: 1). The threshold
    ``SLACK_UNITS u (( |n|_1 + extra) m + |d|)``, itself computed with two roundings, exceeds
    that bound plus the error of `exact_mask`'s own float64 arithmetic, so every box the
    reference keeps is kept; `tiny` covers underflow (each of the few operations can lose at
    most 2^-1075 absolutely).
    """
    units = SLACK_UNITS * _UNIT_ROUNDOFF
    a = units * (np.abs(planes[:, :3]).sum(axis=1) + extra_terms)
    b = units * np.abs(planes[:, 3]) + float(np.finfo(np.float64).tiny)
    return np.ascontiguousarray(a), np.ascontiguousarray(b)


@functools.cache
def _kernels() -> Any:
    """The compiled loops, imported on the first cull: numba loads only when culling runs."""
    from . import cull_kernels

    return cull_kernels


def _float_array(a: Any) -> np.ndarray:
    """`a` as it lies when float32 or float64 (the kernel takes any strides), else float64."""
    arr = np.asarray(a)
    if arr.dtype not in (np.float32, np.float64) or arr.dtype.byteorder not in "=|":
        arr = arr.astype(np.float64)
    return arr


def _prepare_boxes(aabb_min: Any, aabb_max: Any) -> tuple[np.ndarray, np.ndarray]:
    mn, mx = _float_array(aabb_min), _float_array(aabb_max)
    if mn.shape != mx.shape or mn.ndim != 2 or mn.shape[1] != 3:
        raise ValueError(f"aabb_min/aabb_max must both be (N, 3), got {mn.shape} and {mx.shape}")
    return mn, mx


def _plane_groups(planes: Any, extra_terms: float) -> list[tuple[np.ndarray, ...]]:
    """The active planes in groups of 6 (the kernels' fixed count), each as ``(normals, d, a,
    b)`` with (6, 3) normals; a short group is padded with always-pass rows (normal 0, d 1)."""
    p = _active(_check_planes(planes))
    groups = []
    for s in range(0, max(len(p), 1), 6):
        g = np.tile(ALWAYS_PASS, (6, 1))
        g[:len(p[s:s + 6])] = p[s:s + 6]
        a, b = _rounding_slack(g, extra_terms)
        groups.append((np.ascontiguousarray(g[:, :3]), np.ascontiguousarray(g[:, 3]), a, b))
    return groups


def _pvertex_weights(normals: np.ndarray) -> np.ndarray:
    """(6, 6) weights over [min xyz | max xyz]: plane p's normal component j sits in the max
    slot where positive, else in the min slot, which selects the p-vertex with no per-box
    branch; the other slot is 0 (an exact 0 in the sum for finite coordinates)."""
    w = np.zeros((6, 6))
    for p, n in enumerate(normals):
        for j in range(3):
            w[p, j + 3 * int(n[j] > 0)] = n[j]
    return w


def _run_groups(kernel: Any, arrays: tuple[np.ndarray, ...], groups: list[tuple[np.ndarray, ...]],
                weights: Any) -> np.ndarray:
    """Indices kept by every plane group: the first group reads all boxes, a later one (more
    than 6 planes, not a frustum) only the survivors of the ones before."""
    n = arrays[0].shape[0]
    if n > 1 << 32:
        raise ValueError("at most 2^32 boxes (uint32 indices)")
    kept: np.ndarray | None = None
    for normals, d, a, b in groups:
        part = arrays if kept is None else tuple(x[kept] for x in arrays)
        out = np.empty(part[0].shape[0], np.uint32)
        if out.shape[0]:
            out = out[:kernel(*part, weights(normals), d, a, b, COORDINATE_LIMIT, out)]
        kept = out if kept is None else kept[out]
    assert kept is not None
    return kept


def cull(planes: Any, aabb_min: Any, aabb_max: Any) -> np.ndarray:
    """Indices (ascending uint32) of boxes not entirely outside any plane: the p-vertex test.

    For each plane the box corner farthest along the normal (the p-vertex) is tested; if even it
    is outside, the whole box is. One compiled pass (`runtime.cull_kernels`) reads each box
    where it lies (the file's 96-byte records are read in place), tests every plane in float64
    and writes the kept indices. Conservative: a box is rejected only when it is outside by
    more than its own rounding bound (`_rounding_slack`).
    """
    mn, mx = _prepare_boxes(aabb_min, aabb_max)
    return _run_groups(_kernels().pvertex_indices, (mn, mx), _plane_groups(planes, 0.0),
                       _pvertex_weights)


def visible_mask(planes: Any, aabb_min: Any, aabb_max: Any) -> np.ndarray:
    """Boolean mask of boxes the p-vertex test keeps (see `cull`)."""
    kept = cull(planes, aabb_min, aabb_max)
    mask = np.zeros(np.shape(aabb_min)[0], np.bool_)
    mask[kept] = True
    return mask


def bounding_spheres(aabb_min: Any, aabb_max: Any) -> tuple[np.ndarray, np.ndarray]:
    """Centre (N, 3) and radius (N,) of each box's circumscribed sphere, float32, radius rounded
    up so the sphere contains the float32 box. Engines store these once per instance."""
    mn = np.asarray(aabb_min, dtype=np.float64)
    mx = np.asarray(aabb_max, dtype=np.float64)
    centre = 0.5 * (mn + mx)
    radius = 0.5 * np.linalg.norm(mx - mn, axis=1)
    packed = np.empty((len(centre), 4), np.float32)  # [cx cy cz r]: 16 bytes per instance
    c32 = packed[:, :3]
    c32[:] = centre
    # The float32 centre moved by up to |c - c32|: grow the radius by that, then round up.
    r = radius + np.linalg.norm(centre - c32.astype(np.float64), axis=1)
    r32 = r.astype(np.float32)
    packed[:, 3] = np.where(r32.astype(np.float64) < r, np.nextafter(r32, np.float32(np.inf)),
                            r32)
    return c32, packed[:, 3]


def cull_spheres(planes: Any, centres: Any, radii: Any) -> np.ndarray:
    """Indices of spheres not entirely outside any plane: ``n . c + d >= -r`` for all planes.

    Cheaper per instance than the box (3 multiply-adds per plane, 16 bytes read) but looser: the
    sphere around a long thin box sticks far out of it. Same per-sphere rounding slack as `cull`.
    """
    c, r = _float_array(centres), _float_array(radii)
    if c.ndim != 2 or c.shape[1] != 3 or r.shape != (c.shape[0],):
        raise ValueError(f"centres must be (N, 3) and radii (N,), got {c.shape} and {r.shape}")
    return _run_groups(_kernels().sphere_indices, (c, r), _plane_groups(planes, 1.0),
                       lambda normals: normals)


# --------------------------------------------------------------------------- exact reference


@dataclass(frozen=True)
class FrustumHull:
    """The frustum as a convex polyhedron: ``conv(points) + cone(rays)``.

    A finite frustum has 8 corner points and no rays; with an always-pass depth plane (infinite
    far) the 4 corners on it are replaced by the 4 side edges' directions, which is exact: the
    infinite frustum is the near face swept along those edges. `edges` are the direction vectors
    of all 12 (or 8) edges, for the separating-axis cross products.
    """

    points: np.ndarray  # (k, 3)
    rays: np.ndarray  # (r, 3) unit directions
    edges: np.ndarray  # (e, 3)


def frustum_hull(planes: Any) -> FrustumHull:
    """Corners of a frustum given as 6 planes in `extract_frustum` order."""
    p = _check_planes(planes)
    if p.shape[0] != 6:
        raise ValueError("frustum_hull needs the 6 planes of extract_frustum")
    live = np.any(p[:, :3] != 0.0, axis=1)
    if not live[:4].all() or not live[4:].any():
        raise ValueError("frustum has a missing side plane or no depth plane")
    points, rays, corner = [], [], {}
    for ix, iy, iz in itertools.product((0, 1), (2, 3), (4, 5)):
        if live[iz]:
            a = p[[ix, iy, iz], :3]
            if abs(np.linalg.det(a)) < 1e-12:
                raise ValueError("frustum planes do not meet in a corner")
            corner[ix, iy, iz] = ("p", len(points))
            points.append(np.linalg.solve(a, -p[[ix, iy, iz], 3]))
        else:
            r = np.cross(p[ix, :3], p[iy, :3])
            other = p[9 - iz, :3]  # the depth plane that exists: rays leave it inwards
            r = r if r @ other > 0 else -r
            corner[ix, iy, iz] = ("r", len(rays))
            rays.append(r / np.linalg.norm(r))
    pts = np.array(points).reshape(-1, 3)
    rys = np.array(rays).reshape(-1, 3)
    edges = []
    for a, b in itertools.combinations(corner, 2):
        if sum(x != y for x, y in zip(a, b, strict=True)) != 1:
            continue  # corners that differ in one plane choice share an edge
        (ka, ia), (kb, ib) = corner[a], corner[b]
        if ka == "p" and kb == "p":
            edges.append(pts[ib] - pts[ia])
        elif ka == "p" or kb == "p":
            edges.append(rys[ib] if kb == "r" else rys[ia])
        # two rays: an edge at infinity, no direction of its own (both rays are edges already)
    return FrustumHull(points=pts, rays=rys, edges=np.array(edges).reshape(-1, 3))


def _sat_axes(hull: FrustumHull) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Separating-axis candidates besides the planes: the 3 box axes and every frustum edge x box
    axis, with the frustum's projection interval [lo, hi] on each (+-inf along a ray)."""
    axes = [np.eye(3)]
    for e in hull.edges:
        cr = np.cross(e, np.eye(3))
        keep = np.linalg.norm(cr, axis=1) > 1e-12 * np.linalg.norm(e)
        axes.append(cr[keep])
    ax = np.vstack(axes)
    proj = ax @ hull.points.T
    lo, hi = proj.min(axis=1), proj.max(axis=1)
    if len(hull.rays):
        # An axis perpendicular to a ray (it is one of the edge x axis products) must not read
        # the ray's rounding noise as a direction that leaves to infinity.
        rp = ax @ hull.rays.T
        tol = 1e-12 * np.linalg.norm(ax, axis=1)[:, None]
        lo = np.where((rp < -tol).any(axis=1), -np.inf, lo)
        hi = np.where((rp > tol).any(axis=1), np.inf, hi)
    return ax, lo, hi


def exact_mask(planes: Any, aabb_min: Any, aabb_max: Any, *, chunk: int = 65536) -> np.ndarray:
    """Boolean mask of boxes that intersect the frustum, by the separating-axis theorem.

    Two convex polyhedra are disjoint iff some axis separates their projections, and it
    suffices to try both sets of face normals and the cross products of their edge directions:
    the 6 planes (the p-vertex test, in float64), the box axes, and frustum edges x box axes.
    Float64 throughout; touching counts as intersecting. The reference for tests and charts.
    """
    p = _check_planes(planes)
    hull = frustum_hull(p)
    act = _active(p)
    ax, lo, hi = _sat_axes(hull)
    mn = np.asarray(aabb_min, dtype=np.float64)
    mx = np.asarray(aabb_max, dtype=np.float64)
    n = mn.shape[0]
    out = np.empty(n, np.bool_)
    pos = act[:, :3] > 0
    abs_ax = np.abs(ax)
    for s in range(0, n, chunk):
        a, b = mn[s:s + chunk], mx[s:s + chunk]
        pv = a @ np.where(pos, 0.0, act[:, :3]).T + b @ np.where(pos, act[:, :3], 0.0).T
        inside = ~np.any(pv + act[:, 3] < 0, axis=1)
        c, e = 0.5 * (a + b), 0.5 * (b - a)
        cp, ep = c @ ax.T, e @ abs_ax.T
        inside &= ~np.any((cp + ep < lo) | (cp - ep > hi), axis=1)
        out[s:s + chunk] = inside
    return out


def cull_exact(planes: Any, aabb_min: Any, aabb_max: Any) -> np.ndarray:
    """Indices (ascending uint32) of boxes that truly intersect the frustum (`exact_mask`)."""
    return np.flatnonzero(exact_mask(planes, aabb_min, aabb_max)).astype(np.uint32)


# --------------------------------------------------------------------------- draw groups

DRAW_DTYPE = np.dtype(
    [
        ("index_count", "<u4"),  # VkDrawIndexedIndirectCommand starts here ...
        ("instance_count", "<u4"),
        ("first_index", "<u4"),
        ("vertex_offset", "<i4"),
        ("first_instance", "<u4"),  # ... and ends here (20 bytes): into DrawList.instances
        ("mesh_id", "<u4"),
        ("material_id", "<u4"),
    ]
)
"""One instanced draw. The first 20 bytes are a VkDrawIndexedIndirectCommand, so
``draws[list(DRAW_DTYPE.names[:5])]`` packed contiguously is an indirect buffer, with
``first_instance`` indexing the per-draw instance list uploaded beside it."""


@dataclass(frozen=True)
class DrawList:
    """Instanced draws for one pass. ``instances[d.first_instance : + d.instance_count]`` are
    the scene instance indices of draw d, ascending within an opaque draw."""

    draws: np.ndarray  # DRAW_DTYPE
    instances: np.ndarray  # uint32 scene instance indices, in draw order


@dataclass(frozen=True)
class DrawGroups:
    """Opaque and alpha-tested draws (any order: the depth test sorts them; they are ordered
    by alpha mode, material, mesh to keep pipeline and descriptor changes few), and blended
    draws back to front, where only consecutive runs of one (mesh, material) are instanced."""

    opaque: DrawList
    blend: DrawList


def _draw_list(meshes: np.ndarray, inst: np.ndarray, mesh_id: np.ndarray,
               material_id: np.ndarray, run_start: np.ndarray) -> DrawList:
    first = np.flatnonzero(run_start)
    count = np.diff(np.append(first, len(inst)))
    draws = np.zeros(len(first), DRAW_DTYPE)
    m = mesh_id[first]
    draws["index_count"] = meshes["index_count"][m]
    draws["instance_count"] = count
    draws["first_index"] = meshes["first_index"][m]
    draws["vertex_offset"] = meshes["first_vertex"][m].astype(np.int64)
    draws["first_instance"] = first
    draws["mesh_id"] = m
    draws["material_id"] = material_id[first]
    return DrawList(draws=draws, instances=inst.astype(np.uint32))


def draw_groups(scene: Any, visible: Any, camera_position: Any) -> DrawGroups:
    """Group visible instances into instanced draws (see `DrawGroups`).

    `scene` is a `runtime.Scene` (anything with `instances`, `meshes`, `materials` tables);
    `visible` the indices from `cull`; `camera_position` the world-space eye. Instances of
    meshes without triangles are dropped. Blend order is by squared distance from the eye to the
    AABB centre, farthest first, ties by instance index, so the order is deterministic.
    """
    vis = np.asarray(visible, dtype=np.int64).reshape(-1)
    inst = scene.instances
    meshes, materials = scene.meshes, scene.materials
    mesh_id = inst["mesh_id"][vis].astype(np.int64)
    keep = meshes["index_count"][mesh_id] > 0
    vis, mesh_id = vis[keep], mesh_id[keep]
    material_id = inst["material_id"][vis].astype(np.int64)
    alpha = materials["alpha_mode"][material_id].astype(np.int64)
    blend = alpha == int(fmt.AlphaMode.BLEND)

    o = ~blend
    ov, om, omat, oa = vis[o], mesh_id[o], material_id[o], alpha[o]
    order = np.lexsort((ov, om, omat, oa))  # last key first: alpha mode, material, mesh, index
    ov, om, omat = ov[order], om[order], omat[order]
    new = np.ones(len(ov), np.bool_)
    new[1:] = (om[1:] != om[:-1]) | (omat[1:] != omat[:-1])
    opaque = _draw_list(meshes, ov, om, omat, new)

    bv, bm, bmat = vis[blend], mesh_id[blend], material_id[blend]
    centre = 0.5 * (inst["aabb_min"][bv].astype(np.float64) + inst["aabb_max"][bv])
    eye = np.asarray(camera_position, dtype=np.float64).reshape(3)
    dist2 = ((centre - eye) ** 2).sum(axis=1)
    order = np.lexsort((bv, -dist2))
    bv, bm, bmat = bv[order], bm[order], bmat[order]
    new = np.ones(len(bv), np.bool_)
    new[1:] = (bm[1:] != bm[:-1]) | (bmat[1:] != bmat[:-1])
    return DrawGroups(opaque=opaque, blend=_draw_list(meshes, bv, bm, bmat, new))
