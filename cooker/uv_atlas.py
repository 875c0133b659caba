"""Lightmap UVs (uv1) with xatlas: one atlas per glTF mesh, split vertices at chart seams.

Why one atlas per glTF mesh: every instance of the mesh shares one BLAS group and therefore one
lightmap layout; packing all primitives of the mesh together gives them disjoint texels in that
layout. Why offline: xatlas is slow (seconds per 50k triangles), so the cooker runs it only when
asked, over processes, and caches the result by content hash.

Invariants of `unwrap_group` (tested in tests/test_uv_atlas.py):

* Output triangle t of primitive i is input triangle t: ``vertex_map[indices] == input indices``
  elementwise, so positions (and any attribute gathered through vertex_map) are kept exactly.
* uv is float32 in [0, 1]; ``uv * (width, height)`` is in texels of a single atlas page.
* Charts do not overlap: no texel centre lies inside triangles of two different charts.
* Every triangle with non-zero area gets a chart id >= 0 and positive UV area. Zero-area
  triangles (xatlas ignores them) get chart -1 and uv (0, 0): they cover no pixel anyway.
* Deterministic: the same positions, indices and options give bit-identical arrays.
* Positions must be finite (ValueError otherwise); they are translated and scaled by a power of
  two before xatlas sees them so that huge or tiny coordinates do not hit xatlas's float area
  epsilon. texels_per_unit (in and out) is always in the caller's world units.
* If `resolution` > 0 the atlas fits in resolution x resolution: xatlas's own density estimate
  overshoots with padding, so the unwrap is retried at a lower density until it fits (the retry
  count is in the stats).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import hashlib
import io
import json
import math
import multiprocessing
import os
import pathlib
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import xatlas

from runtime.files import OutputError, write_atomic

from .mesh_input import check_mesh

ALGORITHM_VERSION = 1
"""Bump when this module's output changes for the same input: it is part of the cache key."""

_FIT_TARGET = 0.98
"""Aim a little below the resolution when shrinking density, so a retry usually fits at once."""

_MAX_FIT_RETRIES = 8

_FIRST_GUESS = 0.78

_MAX_SIDE = 16384
"""Largest atlas side accepted with resolution 0 and an explicit density (Vulkan's common max)."""

Primitive = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class AtlasOptions:
    """xatlas settings exposed to the CLI. Defaults suit a per-mesh lightmap."""

    resolution: int = 1024
    """Max atlas width/height in texels; 0 = no limit (the atlas grows to hold the density)."""
    padding: int = 2
    """Texels between charts: bilinear lightmap filtering must not bleed across charts."""
    texels_per_unit: float = 0.0
    """Texel density in world units; 0 = choose it so the charts fill `resolution`."""
    brute_force: bool = False
    """Try every packing position: tighter atlas (higher utilisation), much slower packing."""
    max_chart_iterations: int = 1
    """xatlas chart-growing iterations; more gives fewer, better-shaped charts, slower."""
    bilinear: bool = True
    """Reserve a texel border so bilinear sampling stays inside each chart."""
    block_align: bool = False
    """Align charts to 4x4 blocks (block-compressed lightmaps)."""
    rotate_charts: bool = True
    max_chart_area: float = 0.0
    """World-unit area cap per chart; 0 = none."""
    max_boundary_length: float = 0.0
    """World-unit boundary length cap per chart; 0 = none."""
    max_cost: float = 2.0
    """xatlas chart-growing cost limit: lower splits into more, flatter charts."""

    def __post_init__(self) -> None:
        if self.resolution < 0 or self.padding < 0 or self.max_chart_iterations < 1:
            raise ValueError(f"invalid atlas options: {self}")
        if not (self.texels_per_unit >= 0.0 and math.isfinite(self.texels_per_unit)):
            raise ValueError(f"texels_per_unit must be finite and >= 0: {self.texels_per_unit}")

    def canonical(self) -> str:
        """Stable text form: part of the cache key and of the cooked file's input hash."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True, separators=(",", ":"))


@dataclass(frozen=True)
class UnwrapResult:
    """One primitive after unwrapping; see the module invariants."""

    vertex_map: np.ndarray  # (V',) uint32: new vertex -> source vertex
    indices: np.ndarray  # (T, 3) uint32 into the new vertices, same triangle order
    uv: np.ndarray  # (V', 2) float32 in [0, 1]
    chart: np.ndarray  # (T,) int32 chart id within the group's atlas, -1 for zero-area triangles

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, UnwrapResult):
            return NotImplemented
        return all(
            np.array_equal(getattr(self, f), getattr(other, f))
            for f in ("vertex_map", "indices", "uv", "chart")
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class AtlasStats:
    """Per-mesh atlas statistics for the metadata section and `inspect`."""

    charts: int
    utilisation: float  # fraction of atlas texels covered by charts
    width: int
    height: int
    texels_per_unit: float  # world units
    vertices_in: int
    vertices_out: int
    triangles: int
    fit_retries: int  # extra xatlas runs needed to fit `resolution`
    cache_hit: bool = dataclasses.field(default=False, compare=False)

    def to_dict(self) -> dict:
        """Deterministic dict: excludes cache_hit so a cached cook writes identical metadata."""
        d = dataclasses.asdict(self)
        del d["cache_hit"]
        return d


def _checked(primitives: Sequence[Primitive]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each primitive as (positions (V, 3) float32, indices (T, 3) uint32), checked."""
    out = []
    for k, (positions, indices) in enumerate(primitives):
        p, t, _ = check_mesh(positions, indices, label=f"primitive {k}: ")
        out.append((p, t.astype(np.uint32)))
    return out


def _normalising_transform(prims: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, float]:
    """Centre and power-of-two scale that maps the group's referenced extent into [512, 1024)."""
    used = [p[np.unique(t)] for p, t in prims if t.size]
    pts = np.concatenate(used).astype(np.float64)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = float((hi - lo).max())
    centre = (lo + hi) * 0.5
    if extent == 0.0:
        return centre, 1.0
    return centre, 2.0 ** (9 - math.floor(math.log2(extent)))


def _surface_area(p: np.ndarray, t: np.ndarray) -> float:
    tri = p.astype(np.float64)[t]
    return float(
        0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    )


def _run_xatlas(
    prims: list[tuple[np.ndarray, np.ndarray]],
    live: list[int],
    options: AtlasOptions,
    tpu_norm: float,
    resolution: int,
    centre: np.ndarray,
    scale: float,
) -> xatlas.Atlas:
    chart = xatlas.ChartOptions()
    chart.max_iterations = options.max_chart_iterations
    chart.max_cost = options.max_cost
    pack = xatlas.PackOptions()
    pack.padding = options.padding
    pack.bruteForce = options.brute_force
    pack.bilinear = options.bilinear
    pack.blockAlign = options.block_align
    pack.rotate_charts = options.rotate_charts
    pack.resolution = resolution
    pack.texels_per_unit = tpu_norm
    chart.max_chart_area = options.max_chart_area * scale * scale
    chart.max_boundary_length = options.max_boundary_length * scale
    atlas = xatlas.Atlas()
    for k in live:
        p, t = prims[k]
        q = ((p.astype(np.float64) - centre) * scale).astype(np.float32)
        atlas.add_mesh(q, t)
    atlas.generate(chart, pack)
    return atlas


def unwrap_group(
    primitives: Sequence[Primitive], options: AtlasOptions = AtlasOptions()
) -> tuple[list[UnwrapResult], AtlasStats]:
    """Unwrap all primitives of one glTF mesh into one atlas. See module invariants."""
    prims = _checked(primitives)
    live = [k for k, (_, t) in enumerate(prims) if t.shape[0] > 0]
    results: list[UnwrapResult | None] = [None] * len(prims)
    for k, (p, t) in enumerate(prims):
        if t.shape[0] == 0:  # nothing to chart: keep the vertices, uv 0
            results[k] = UnwrapResult(
                np.arange(p.shape[0], dtype=np.uint32),
                t.reshape(0, 3),
                np.zeros((p.shape[0], 2), np.float32),
                np.zeros(0, np.int32),
            )
    if not live:
        stats = AtlasStats(0, 0.0, 0, 0, options.texels_per_unit, 0, 0, 0, 0)
        return [r for r in results if r is not None], stats

    centre, scale = _normalising_transform(prims)
    res = options.resolution
    if options.texels_per_unit > 0.0:
        tpu_norm, xa_res = options.texels_per_unit / scale, 0
    else:
        # xatlas's own estimate for `resolution` overshoots by ~1.2-1.3x (padding), so ask less.
        tpu_norm, xa_res = 0.0, (max(1, int(res * _FIRST_GUESS)) if res else 0)
    # Guard before xatlas: an explicit density on a big mesh would ask it for a gigantic
    # bitmap (it allocates width x height and can crash). Estimate the side from the area.
    area = sum(_surface_area(p, t) for p, t in prims)
    if options.texels_per_unit > 0.0 and area > 0.0:
        est_side = math.sqrt(area) * options.texels_per_unit
        if res and est_side > res:
            tpu_norm = res / math.sqrt(area) * _FIT_TARGET / scale
        elif not res and est_side > _MAX_SIDE:
            raise ValueError(
                f"texels_per_unit={options.texels_per_unit} needs an atlas of about "
                f"{est_side:.0f} texels per side (> {_MAX_SIDE}); lower it or set a resolution"
            )
    retries = 0
    while True:
        atlas = _run_xatlas(prims, live, options, tpu_norm, xa_res, centre, scale)
        side = max(atlas.width, atlas.height)
        fits = atlas.atlas_count == 1 and (res == 0 or side <= res)
        if fits or retries >= _MAX_FIT_RETRIES or atlas.texels_per_unit <= 0.0:
            break
        # Shrink density by the linear overshoot; resolution 0 keeps xatlas on one page.
        # Per-chart padding does not shrink with density, so later retries shrink harder.
        over = side / res if atlas.atlas_count == 1 else math.sqrt(atlas.atlas_count) * 1.1
        shrink = (_FIT_TARGET / over) ** (1.0 + 0.5 * retries)
        tpu_norm, xa_res = atlas.texels_per_unit * shrink, 0
        retries += 1
    if atlas.atlas_count != 1 or (res and max(atlas.width, atlas.height) > res):
        raise RuntimeError(
            f"xatlas could not fit the mesh in one {res}x{res} atlas after {retries} retries "
            f"(got {atlas.atlas_count} pages of {atlas.width}x{atlas.height})"
        )

    chart_base = 0
    for mesh_index, k in enumerate(live):
        p, t = prims[k]
        vmap, idx, uv = atlas.get_mesh(mesh_index)
        idx = np.ascontiguousarray(idx, dtype=np.uint32).reshape(-1, 3)
        vmap = np.ascontiguousarray(vmap, dtype=np.uint32)
        if idx.shape != t.shape or not np.array_equal(vmap[idx], t):
            raise RuntimeError("xatlas changed the triangle order or corners: cannot map back")
        chart = np.full(t.shape[0], -1, dtype=np.int32)
        n_charts = atlas.get_mesh_chart_count(mesh_index)
        for c in range(n_charts):  # per chart, not per triangle
            chart[np.asarray(atlas.get_mesh_chart(mesh_index, c).faces)] = chart_base + c
        chart_base += n_charts
        uv = np.asarray(uv, dtype=np.float32)
        if uv.size and (uv.min() < -1e-6 or uv.max() > 1.0 + 1e-6):
            raise RuntimeError(f"xatlas returned uv outside [0, 1]: {uv.min()}..{uv.max()}")
        uv = np.clip(uv, 0.0, 1.0)  # only float rounding is clipped, checked above
        results[k] = UnwrapResult(vmap, idx, uv, chart)

    out = [r for r in results if r is not None]
    stats = AtlasStats(
        charts=chart_base,
        utilisation=float(atlas.get_utilization(0)),
        width=int(atlas.width),
        height=int(atlas.height),
        texels_per_unit=float(atlas.texels_per_unit) * scale,
        vertices_in=int(sum(p.shape[0] for p, _ in prims)),
        vertices_out=int(sum(r.vertex_map.size for r in out)),
        triangles=int(sum(t.shape[0] for _, t in prims)),
        fit_retries=retries,
    )
    return out, stats


# --- quality metric -------------------------------------------------------------------------


def texel_stretch(
    positions: np.ndarray, result: UnwrapResult, stats: AtlasStats
) -> tuple[float, float]:
    """Area-weighted (mean anisotropy, density spread) of the 3D -> texel map per triangle.

    Anisotropy is sigma_max / sigma_min of the triangle's Jacobian (1 = no shear or squash; it is
    what makes a lightmap texel elongated). Density spread is the area-weighted relative standard
    deviation of sqrt(sigma_max * sigma_min) (0 = every triangle at one texel density). Zero-area
    triangles are skipped.
    """
    p = np.asarray(positions, dtype=np.float64)[result.vertex_map[result.indices]]
    uv = result.uv.astype(np.float64)[result.indices] * (stats.width, stats.height)
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    l1 = np.linalg.norm(e1, axis=1)
    n = np.cross(e1, e2)
    area2 = np.linalg.norm(n, axis=1)
    ok = (area2 > 0) & (l1 > 0)
    e1, e2, uv, l1, n, area2 = e1[ok], e2[ok], uv[ok], l1[ok], n[ok], area2[ok]
    if not ok.any():
        return 1.0, 0.0
    # Local 2D frame of each triangle: x along e1, y in-plane orthogonal.
    x = e1 / l1[:, None]
    y = np.cross(n / area2[:, None], x)
    s = np.stack([np.einsum("ij,ij->i", e, a) for e in (e1, e2) for a in (x, y)], 1).reshape(
        -1, 2, 2
    )
    d = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], axis=1)  # (T, 2, 2)
    # J maps local (x, y) to texels: d = s @ J^T  ->  J^T = s^-1 d
    jt = np.linalg.solve(s, d)
    sv = np.linalg.svd(jt, compute_uv=False)
    smax, smin = sv[:, 0], sv[:, 1]
    w = area2 / area2.sum()
    aniso = np.where(smin > 0, smax / np.where(smin > 0, smin, 1.0), np.inf)
    finite = np.isfinite(aniso)
    mean_aniso = float((aniso[finite] * w[finite]).sum() / max(w[finite].sum(), 1e-300))
    dens = np.sqrt(smax * smin)
    mu = float((dens * w).sum())
    spread = float(np.sqrt(((dens - mu) ** 2 * w).sum()) / mu) if mu > 0 else 0.0
    return mean_aniso, spread


# --- cache and parallel driver --------------------------------------------------------------


def default_cache_dir() -> pathlib.Path:
    """$XDG_CACHE_HOME/himalaya/xatlas when set, else build/cache/xatlas under the cwd."""
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        return pathlib.Path(xdg) / "himalaya" / "xatlas"
    return pathlib.Path("build") / "cache" / "xatlas"


def cache_key(primitives: Sequence[Primitive], options: AtlasOptions) -> str:
    """sha256 over algorithm + xatlas version, options and every primitive's exact bytes."""
    h = hashlib.sha256()
    h.update(f"himalaya-xatlas/{ALGORITHM_VERSION}/{xatlas.__version__}\n".encode())
    h.update(options.canonical().encode())
    for p, t in _checked(primitives):
        h.update(np.array([p.shape[0], t.shape[0]], dtype="<u8").tobytes())
        h.update(p.astype("<f4").tobytes())
        h.update(t.astype("<u4").tobytes())
    return h.hexdigest()


def _cache_path(cache_dir: pathlib.Path, key: str) -> pathlib.Path:
    return cache_dir / key[:2] / f"{key}.npz"


def _cache_load(path: pathlib.Path, count: int,
                primitives: Sequence[Primitive] | None = None
                ) -> tuple[list[UnwrapResult], AtlasStats] | None:
    """A cached group, or None when absent, unreadable or inconsistent (then we recompute).

    A cache file is untrusted: a truncated or stale entry must never crash a cook or change its
    output, so every loaded array is checked against the primitives it claims to unwrap.
    """
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(z["stats"].tobytes().decode())
            results = [
                UnwrapResult(z[f"vm{k}"], z[f"ix{k}"], z[f"uv{k}"], z[f"ch{k}"])
                for k in range(count)
            ]
        stats = AtlasStats(**meta, cache_hit=True)
    except Exception:  # noqa: BLE001 - any unreadable entry (EOFError, BadZipFile, ...) = miss
        return None
    if primitives is not None and not all(
            _consistent(r, p) for r, p in zip(results, primitives, strict=True)):
        return None
    return results, stats


def _consistent(r: UnwrapResult, prim: Primitive) -> bool:
    positions, indices = prim
    tri = np.asarray(indices).reshape(-1, 3)
    vm, ix, uv = r.vertex_map, r.indices, r.uv
    if (vm.ndim != 1 or ix.shape != tri.shape or uv.shape != (vm.shape[0], 2)
            or r.chart.shape != (tri.shape[0],)):
        return False
    if vm.size and (int(vm.max()) >= len(positions)) or ix.size and int(ix.max()) >= vm.size:
        return False
    return bool(np.array_equal(vm[ix], tri) and np.all((uv >= 0) & (uv <= 1)))


def _cache_store(path: pathlib.Path, results: list[UnwrapResult], stats: AtlasStats) -> None:
    """Write one cache entry atomically: a reader (another cook) never sees a torn file.

    A cache folder that cannot take it (read-only, full, a file in its place) costs only the
    next cook's time, so that failure does not fail this cook: the entry is simply not kept."""
    arrays = {"stats": np.frombuffer(json.dumps(stats.to_dict()).encode(), dtype=np.uint8)}
    for k, r in enumerate(results):
        arrays.update(
            {f"vm{k}": r.vertex_map, f"ix{k}": r.indices, f"uv{k}": r.uv, f"ch{k}": r.chart}
        )
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    with contextlib.suppress(OutputError):
        write_atomic(path, buffer.getbuffer())


def _stderr_progress(done: int, total: int) -> None:
    sys.stderr.write(f"\rxatlas: {done}/{total} meshes")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def unwrap_groups(
    groups: Sequence[Sequence[Primitive]],
    options: AtlasOptions = AtlasOptions(),
    jobs: int = 1,
    cache_dir: pathlib.Path | None = None,
    progress: bool | Callable[[int, int], None] = False,
) -> list[tuple[list[UnwrapResult], AtlasStats]]:
    """Unwrap many glTF meshes; results in input order, identical for any `jobs`.

    Cache hits are resolved first in this process; only misses go to the pool (jobs > 1) or run
    inline (jobs == 1). Workers are spawned, not forked, because xatlas runs its own threads and
    a fork of a threaded process may inherit a held lock. The parent writes the cache, so there
    is one writer per key. `cache_dir=None` disables the cache (the CLI passes
    `default_cache_dir()`).
    """
    report = _stderr_progress if progress is True else (progress or None)
    total = len(groups)
    out: list[tuple[list[UnwrapResult], AtlasStats] | None] = [None] * total
    keys: list[str | None] = [None] * total
    done = 0
    if cache_dir is not None:
        for g, prims in enumerate(groups):
            keys[g] = cache_key(prims, options)
            out[g] = _cache_load(_cache_path(cache_dir, keys[g]), len(prims), prims)
            done += out[g] is not None
    misses = [g for g in range(total) if out[g] is None]
    if report:
        report(done, total)

    def finish(g: int, value: tuple[list[UnwrapResult], AtlasStats]) -> None:
        nonlocal done
        out[g] = value
        if cache_dir is not None:
            _cache_store(_cache_path(cache_dir, keys[g]), *value)
        done += 1
        if report:
            report(done, total)

    if jobs <= 1 or len(misses) <= 1:
        for g in misses:
            finish(g, unwrap_group(groups[g], options))
    else:
        ctx = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=min(jobs, len(misses)), mp_context=ctx) as pool:
            futures = {pool.submit(unwrap_group, list(groups[g]), options): g for g in misses}
            for fut in cf.as_completed(futures):
                finish(futures[fut], fut.result())
    return [o for o in out if o is not None]


def timed_unwrap_group(
    primitives: Sequence[Primitive], options: AtlasOptions = AtlasOptions()
) -> tuple[list[UnwrapResult], AtlasStats, float]:
    """unwrap_group plus wall seconds: for the bench (timings stay out of AtlasStats)."""
    t0 = time.perf_counter()
    results, stats = unwrap_group(primitives, options)
    return results, stats, time.perf_counter() - t0
