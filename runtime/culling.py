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
  `cull_exact` (the separating-axis reference, in float64) keeps. The float32 fast paths add a
  rigorous rounding slack per plane, derived in `_rounding_slack`, instead of trusting luck.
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

DEFAULT_CHUNK = 8192
"""Instances per block: 8192 x 96-byte records (768 KiB) plus the (8192, 8) float32 plane
distances stay in a 2 MiB L2 while BLAS, the compare and the compaction pass over them."""

_ALL_PASS_BYTES = np.uint64(0)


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


def _kappa(normals: np.ndarray) -> float:
    """Smallest ||N^-1||_inf over triples of plane normals: turns plane distances into a bound
    on coordinates (|q|_inf <= kappa * max_p |n_p . q|). Infinite when the normals span < 3D."""
    return _kappa_cached(np.ascontiguousarray(normals, dtype=np.float64).tobytes())


@functools.lru_cache(maxsize=256)
def _kappa_cached(key: bytes) -> float:
    normals = np.frombuffer(key, dtype=np.float64).reshape(-1, 3)
    best = np.inf
    for tri in itertools.combinations(range(len(normals)), 3):
        n3 = normals[list(tri)]
        if abs(np.linalg.det(n3)) < 1e-9:
            continue
        best = min(best, float(np.abs(np.linalg.inv(n3)).sum(axis=1).max()))
    return best


# --------------------------------------------------------------------------- fast tests


def _rounding_slack(planes: np.ndarray, kappa: float, magnitude: float, eps: float) -> np.ndarray:
    """Per-plane bound on |computed - exact| for the p-vertex (or sphere-centre) distance.

    Float error analysis: the computed ``D_p = fl(sum_j w_pj x_j)`` over <= 6 terms, with the
    weights rounded to the working precision, is off by at most ``7 eps sum_j |n_pj x_pj|``, and
    the threshold ``-d`` by ``eps |d|``. To bound the coordinates without reading them again we
    use what the matrix product already gives: ``magnitude`` >= max |D_p| and >= the box's L1
    size E over a block. Three independent unit normals give the box's min corner
    ``|q|_inf <= kappa (M + E)``, and every corner is within E of it, so every coordinate is at
    most ``(2 kappa + 1) M``. The factor 2 below covers the rounding of M and E themselves.
    """
    coord = 2.0 * (2.0 * kappa + 1.0) * magnitude
    return 8.0 * eps * (np.abs(planes[:, :3]).sum(axis=1) * coord + np.abs(planes[:, 3]))


def _pow2_ceil(x: float) -> float:
    """Round a block magnitude up to a power of two so thresholds are rebuilt only rarely."""
    if not np.isfinite(x):
        return np.inf
    if x <= 0.0:
        return 0.0
    return float(2.0 ** np.ceil(np.log2(x)))


def _paired_view(aabb_min: np.ndarray, aabb_max: np.ndarray) -> np.ndarray | None:
    """A zero-copy (N, 6) view [min | max] when max follows min in memory with equal strides,
    as in an INSTANCE_DTYPE record; None otherwise. BLAS reads it with a leading dimension of
    24 floats, so the 96-byte records are never repacked by numpy."""
    if (aabb_min.dtype != aabb_max.dtype or aabb_min.shape != aabb_max.shape
            or aabb_min.strides != aabb_max.strides or aabb_min.ndim != 2):
        return None
    size = aabb_min.dtype.itemsize
    lo = aabb_min.__array_interface__["data"][0]
    hi = aabb_max.__array_interface__["data"][0]
    if hi - lo != 3 * size or aabb_min.strides[1] != size or aabb_min.strides[0] % size:
        return None
    base = aabb_min
    return np.lib.stride_tricks.as_strided(base, shape=(aabb_min.shape[0], 6),
                                           strides=(aabb_min.strides[0], size), writeable=False)


def _prepare_boxes(aabb_min: Any, aabb_max: Any) -> tuple[np.ndarray, np.ndarray, np.dtype]:
    mn, mx = np.asarray(aabb_min), np.asarray(aabb_max)
    if mn.shape != mx.shape or mn.ndim != 2 or mn.shape[1] != 3:
        raise ValueError(f"aabb_min/aabb_max must both be (N, 3), got {mn.shape} and {mx.shape}")
    work = np.dtype(np.float32) if (mn.dtype == np.float32 and mx.dtype == np.float32) \
        else np.dtype(np.float64)
    return mn.astype(work, copy=False), mx.astype(work, copy=False), work


class _BlockTester:
    """Runs ``fail_p = D_p < thr_p`` on blocks of D (chunk, 8) with a contiguous compare.

    Columns 0..k-1 of D are plane distances; the others carry values that only feed the
    rounding bound (threshold -inf, they never reject). A (chunk, 8) vs (8,) broadcast compare
    runs numpy's inner loop 8 elements at a time (~5x slower than the flat loop), so the
    thresholds are tiled once to chunk*8 and rebuilt only when a block's power-of-two magnitude
    changes. The 8 bool lanes of a row are read as one uint64: zero means no plane rejected.
    """

    def __init__(self, planes: np.ndarray, chunk: int, work: np.dtype) -> None:
        self.planes = planes
        self.kappa = _kappa(planes[:, :3])
        self.eps = float(np.finfo(work).eps) / 2.0  # unit roundoff
        self.work = work
        self.d = np.empty((chunk, 8), work)
        self.fail = np.empty((chunk, 8), np.bool_)
        self.keep = np.empty(chunk, np.bool_)
        self.tile = np.empty(chunk * 8, work)
        self.magnitude = -1.0

    def _thresholds(self, magnitude: float) -> None:
        slack = _rounding_slack(self.planes, self.kappa, magnitude, self.eps)
        thr64 = np.full(8, -np.inf)
        thr64[:len(self.planes)] = -self.planes[:, 3] - slack
        if np.any(np.isnan(thr64)):
            thr64[:] = -np.inf  # no finite error bound (overflow, NaN): reject nothing
        thr = thr64.astype(self.work)
        # Round toward -inf so the cast never moves a threshold inward.
        thr = np.where(thr.astype(np.float64) > thr64,
                       np.nextafter(thr, self.work.type(-np.inf)), thr)
        self.tile.reshape(-1, 8)[:] = thr
        self.magnitude = magnitude

    def keep_rows(self, d: np.ndarray) -> np.ndarray:
        n = d.shape[0]
        flat = d.reshape(-1)
        # fmax/fmin skip NaN (those rows are kept anyway); an Inf makes the bound infinite.
        mag = _pow2_ceil(max(float(np.fmax.reduce(flat)), -float(np.fmin.reduce(flat))))
        if mag != self.magnitude:
            self._thresholds(mag)
        fail = self.fail[:n]
        np.less(flat, self.tile[:8 * n], out=fail.reshape(-1))
        keep = self.keep[:n]
        np.equal(fail.view(np.uint64).reshape(-1), _ALL_PASS_BYTES, out=keep)
        return keep


def _weights(planes: np.ndarray, work: np.dtype) -> np.ndarray:
    """(6, 8) weights over [min xyz | max xyz]: column p holds plane p's normal in the min slot
    (n_j <= 0) or the max slot (n_j > 0), which selects the p-vertex with no per-instance
    branch; column 7 sums the extents (x1 - x0 + y1 - y0 + z1 - z0) for the rounding bound."""
    w = np.zeros((6, 8))
    for p, n in enumerate(planes[:, :3]):
        for j in range(3):
            w[j + 3 * int(n[j] > 0), p] = n[j]
    w[:3, 7] = -1.0
    w[3:, 7] = 1.0
    return w.astype(work)


def visible_mask(planes: Any, aabb_min: Any, aabb_max: Any, *,
                 chunk: int = DEFAULT_CHUNK) -> np.ndarray:
    """Boolean mask of boxes the p-vertex test keeps (see `cull`)."""
    p = _active(_check_planes(planes))
    if len(p) > 7:
        raise ValueError("at most 7 planes that can reject (one uint64 of lanes per box)")
    mn, mx, work = _prepare_boxes(aabb_min, aabb_max)
    n = mn.shape[0]
    out = np.ones(n, np.bool_)
    if n == 0 or len(p) == 0:
        return out
    w = _weights(p, work)
    chunk = max(1, min(chunk, n))
    tester = _BlockTester(p, chunk, work)
    paired = _paired_view(mn, mx)
    w_min, w_max = w[:3], w[3:]
    tmp = None if paired is not None else np.empty((chunk, 8), work)
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        d = tester.d[:e - s]
        if paired is not None:
            np.matmul(paired[s:e], w, out=d)
        else:  # two (C, 3) x (3, 8) products; BLAS takes any row stride
            np.matmul(mn[s:e], w_min, out=d)
            t = tmp[:e - s]
            np.matmul(mx[s:e], w_max, out=t)
            d += t
        out[s:e] = tester.keep_rows(d)
    return out


def cull(planes: Any, aabb_min: Any, aabb_max: Any, *, chunk: int = DEFAULT_CHUNK) -> np.ndarray:
    """Indices (ascending uint32) of boxes not entirely outside any plane: the p-vertex test.

    For each plane the box corner farthest along the normal (the p-vertex) is tested; if even it
    is outside, the whole box is. The p-vertex choice depends only on the plane's normal signs,
    so all planes become one (N, 6) x (6, 8) float32 matrix product per block (`_weights`), read
    straight from strided record views (`_paired_view`). Conservative: a box is rejected only
    when it is outside by more than the rounding bound of `_rounding_slack`.
    """
    return np.flatnonzero(visible_mask(planes, aabb_min, aabb_max, chunk=chunk)).astype(np.uint32)


def bounding_spheres(aabb_min: Any, aabb_max: Any) -> tuple[np.ndarray, np.ndarray]:
    """Centre (N, 3) and radius (N,) of each box's circumscribed sphere, float32, radius rounded
    up so the sphere contains the float32 box. Engines store these once per instance."""
    mn = np.asarray(aabb_min, dtype=np.float64)
    mx = np.asarray(aabb_max, dtype=np.float64)
    centre = 0.5 * (mn + mx)
    radius = 0.5 * np.linalg.norm(mx - mn, axis=1)
    packed = np.empty((len(centre), 4), np.float32)  # [cx cy cz r]: one BLAS operand
    c32 = packed[:, :3]
    c32[:] = centre
    # The float32 centre moved by up to |c - c32|: grow the radius by that, then round up.
    r = radius + np.linalg.norm(centre - c32.astype(np.float64), axis=1)
    r32 = r.astype(np.float32)
    packed[:, 3] = np.where(r32.astype(np.float64) < r, np.nextafter(r32, np.float32(np.inf)),
                            r32)
    return c32, packed[:, 3]


def cull_spheres(planes: Any, centres: Any, radii: Any, *, chunk: int = DEFAULT_CHUNK
                 ) -> np.ndarray:
    """Indices of spheres not entirely outside any plane: ``n . c + d >= -r`` for all planes.

    Cheaper per instance than the box (3 multiply-adds per plane, 16 bytes read) but looser: the
    sphere around a long thin box sticks far out of it. Same rounding slack as `cull`.
    """
    p = _active(_check_planes(planes))
    c = np.asarray(centres)
    r = np.asarray(radii)
    work = np.dtype(np.float32) if c.dtype == np.float32 and r.dtype == np.float32 \
        else np.dtype(np.float64)
    c, r = c.astype(work, copy=False), r.astype(work, copy=False)
    n = c.shape[0]
    if n == 0 or len(p) == 0:
        return np.arange(n, dtype=np.uint32)
    w = np.zeros((4, 8))
    w[:3, :len(p)] = p[:, :3].T
    w[3, :] = 1.0  # + r on every plane; column 7 (no plane) becomes r for the rounding bound
    w = w.astype(work)
    packed = None
    if (c.ndim == 2 and r.ndim == 1 and c.strides[1] == work.itemsize
            and r.strides[0] == c.strides[0]
            and r.__array_interface__["data"][0] - c.__array_interface__["data"][0]
            == 3 * work.itemsize):
        # radius follows the centre in memory (as `bounding_spheres` lays them out)
        packed = np.lib.stride_tricks.as_strided(c, shape=(n, 4), strides=(c.strides[0],
                                                 work.itemsize), writeable=False)
    if len(p) > 7:
        raise ValueError("at most 7 planes that can reject")
    chunk = max(1, min(chunk, n))
    tester = _BlockTester(p, chunk, work)
    mask = np.empty(n, np.bool_)
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        d = tester.d[:e - s]
        # The sphere's farthest point along every unit normal: n . c + r.
        if packed is not None:
            np.matmul(packed[s:e], w, out=d)
        else:
            np.matmul(c[s:e], w[:3], out=d)
            d += r[s:e, None]
        mask[s:e] = tester.keep_rows(d)
    return np.flatnonzero(mask).astype(np.uint32)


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
