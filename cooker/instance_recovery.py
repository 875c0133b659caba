"""Baked-instance recovery: find meshes that are one mesh under a similarity transform.

Exporters often bake copies: the same bolt stored 300 times, each with its vertices already
moved. This module finds, for BLAS groups (one or more meshes each), which group is another one
under one transform p_B = s Q p_A + t (s > 0, Q orthogonal, so rigid, uniformly scaled and
mirrored copies all qualify), so the copy can be drawn as a TLAS instance of the original.

Invariants:
* A merge is accepted only after full verification, never on a hash or a frame alone: the same
  number of meshes with the same materials, a vertex bijection per mesh under which the oriented
  triangles (winding kept) are the same multiset, UVs bit-identical, every position within
  ``tolerance * diagonal`` of the transformed original (``tolerance == 0``: the transformed
  position rounded to float32 equals the copy's bit for bit), normals (and tangents where they
  carry information) within `ANGLE_TOLERANCE` of the rotated original and tangent handedness
  flipped exactly when Q mirrors. Anything failing stays its own group.
* Candidates come from hashing: groups are bucketed by an exact, permutation-invariant signature
  (mesh count, materials, vertex and index counts, the multiset of UVs, the multiset of vertex
  degrees), then filtered by their scale-free covariance spectrum; verification runs only on
  those pairs. Within a bucket a group is compared with the bucket's representatives (groups
  not themselves recovered), never with every other group.
* Canonical frames: centroid plus principal axes with third-moment sign disambiguation; where
  the spectrum is degenerate (cylinders, cubes) or a sign is undecided, frames from matched
  anchor vertices (the farthest vertex from the centroid, then the farthest from that axis),
  at most `MAX_FRAME_CANDIDATES` tried. The frame only proposes a vertex correspondence (a
  nearest-neighbour match of positions, normals and UVs); the transform that is verified is the
  least-squares similarity over all matched vertices.
* Deterministic: the representative of a bucket is its first group in group order, candidates
  are tried in a fixed order, and the result depends on the data alone.
Per group and per candidate pair the work is whole-array numpy and scipy's k-d tree; the only
Python loops run over groups, meshes of a group and frame candidates.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from runtime import format as fmt

from .group_rows import group_rows

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

ANGLE_TOLERANCE = 1e-4
"""Radians: normals and tangents of a recovered copy within this of the rotated original."""
MAX_FRAME_CANDIDATES = 64
"""Frames tried per candidate pair before the pair is given up (symmetric meshes)."""
SPECTRUM_FILTER = 1e-3
"""Scale-free covariance eigenvalues of a candidate pair differ by at most this (plus 10x the
tolerance): a cheap filter before verification, far looser than any accepted copy."""

_MIX = np.uint64(0x9E3779B97F4A7C15)


@dataclass(frozen=True)
class Recovery:
    """Per group: the group it is a copy of (itself when none) and the transform
    (group-local = transform @ canonical-local, float64 4x4); the accepted deviation."""

    canonical: np.ndarray  # (G,) int64
    transform: np.ndarray  # (G, 4, 4) float64
    deviation: np.ndarray  # (G,) float64, max vertex deviation / the copy's diagonal
    candidates: int  # pairs that reached verification


@dataclass(frozen=True)
class _Group:
    """One group's live meshes as float64 arrays (positions, normals, tangents, UV bytes)."""

    rows: np.ndarray  # mesh rows, in order
    pos: list[np.ndarray]
    nrm: list[np.ndarray]
    tan: list[np.ndarray]
    uv: list[np.ndarray]  # (V, 4) float32: uv0 and uv1, compared bit for bit
    tri: list[np.ndarray]  # (T, 3) int64, local
    free_tangent: list[bool]
    centroid: np.ndarray
    diagonal: float


def recover_instances(vertices: np.ndarray, indices: np.ndarray, meshes: np.ndarray,
                      eligible: np.ndarray, free_tangent: np.ndarray,
                      tolerance: float) -> Recovery:
    """Which eligible groups are copies of which (see the module invariants).

    `meshes` is the MESH_DTYPE table over `vertices`/`indices`; `eligible` (G,) marks the
    groups to consider (groups with geometry that content dedup left as their own);
    `free_tangent` (M,) marks mesh rows whose tangents carry no information (the fallback
    basis, a function of the normal alone), which verification then does not compare.
    """
    n_groups = eligible.shape[0]
    canonical = np.arange(n_groups, dtype=np.int64)
    transform = np.tile(np.eye(4), (n_groups, 1, 1))
    deviation = np.zeros(n_groups)
    live = (meshes["flags"] & fmt.MeshFlags.DEGENERATE) == 0
    live &= eligible[meshes["group_id"].astype(np.int64)]
    rows = np.flatnonzero(live)
    if rows.size == 0:
        return Recovery(canonical, transform, deviation, 0)
    gid = meshes["group_id"][rows].astype(np.int64)
    order = np.argsort(gid, kind="stable")
    rows, gid = rows[order], gid[order]
    groups, starts = np.unique(gid, return_index=True)
    bounds = np.append(starts, rows.size)
    bucket = _buckets(vertices, indices, meshes, rows, gid, groups, free_tangent)
    spectrum = _spectra(vertices, meshes, rows, gid, groups)
    limit = SPECTRUM_FILTER + 10.0 * tolerance
    cache: dict[int, _Group] = {}
    tried = 0
    for b in np.unique(bucket):  # per bucket, then per group of it
        members = np.flatnonzero(bucket == b)
        reps: list[int] = []
        for k in members:
            g = int(groups[k])
            near = [r for r in reps
                    if np.abs(spectrum[r] - spectrum[k]).max() <= limit]
            found = False
            for r in near:
                tried += 1
                a = _group(cache, int(groups[r]), rows[bounds[r]:bounds[r + 1]], vertices,
                           indices, meshes, free_tangent)
                c = _group(cache, g, rows[bounds[k]:bounds[k + 1]], vertices, indices, meshes,
                           free_tangent)
                match = match_groups(a, c, tolerance)
                if match is not None:
                    canonical[g] = int(groups[r])
                    transform[g], deviation[g] = match
                    found = True
                    break
            if not found:
                reps.append(int(k))
    return Recovery(canonical, transform, deviation, tried)


def _mix(words: np.ndarray) -> np.ndarray:
    """A multiply-xorshift hash per element (uint64 in, uint64 out)."""
    with np.errstate(over="ignore"):
        h = (words.astype(np.uint64) ^ np.uint64(0xCBF29CE484222325)) * _MIX
        h ^= h >> np.uint64(29)
        h *= _MIX
        return h ^ (h >> np.uint64(32))


def _buckets(vertices: np.ndarray, indices: np.ndarray, meshes: np.ndarray, rows: np.ndarray,
             gid: np.ndarray, groups: np.ndarray, free_tangent: np.ndarray) -> np.ndarray:
    """(len(groups),) bucket ids: equal for groups whose exact signatures agree.

    The signature of a mesh is invariant under any vertex and triangle permutation and any
    similarity transform: counts, material, the order-free sum of hashed UV rows and of hashed
    vertex degrees. A group's is the sequence of its meshes' (order matters: geometry k of the
    copy is drawn with geometry k's material).
    """
    m = meshes[rows]
    fv = m["first_vertex"].astype(np.int64)
    vc = m["vertex_count"].astype(np.int64)
    fi = m["first_index"].astype(np.int64)
    ic = m["index_count"].astype(np.int64)
    vert_rows = np.repeat(np.arange(rows.size), vc)
    vidx = np.repeat(fv, vc) + (np.arange(vc.sum()) - np.repeat(np.cumsum(vc) - vc, vc))
    uv = np.ascontiguousarray(np.concatenate(
        [vertices["uv0"][vidx], vertices["uv1"][vidx]], axis=1)).view(np.uint64)
    uv_hash = _mix(_mix(uv[:, 0]) ^ uv[:, 1])
    iidx = np.repeat(fi, ic) + (np.arange(ic.sum()) - np.repeat(np.cumsum(ic) - ic, ic))
    local = indices[iidx].astype(np.int64)
    degree = np.bincount(np.repeat(np.cumsum(vc) - vc, ic) + local, minlength=int(vc.sum()))
    deg_hash = _mix(degree.astype(np.uint64) + np.uint64(0x51))
    uv_sum = np.zeros(rows.size, np.uint64)  # sums wrap modulo 2^64: order-free multisets
    np.add.at(uv_sum, vert_rows, uv_hash)
    deg_sum = np.zeros(rows.size, np.uint64)
    np.add.at(deg_sum, vert_rows, deg_hash)
    key = np.zeros((rows.size, 6), np.uint64)
    key[:, 0] = m["material_id"]
    key[:, 1] = vc.astype(np.uint64)
    key[:, 2] = ic.astype(np.uint64)
    key[:, 3] = uv_sum
    key[:, 4] = deg_sum
    key[:, 5] = free_tangent[rows].astype(np.uint64)
    _, mesh_class = group_rows(key)
    # Per group: the sequence of its meshes' classes, hashed with their rank, and its length.
    start = np.flatnonzero(np.r_[True, gid[1:] != gid[:-1]])
    rank = np.arange(rows.size) - np.repeat(start, np.diff(np.r_[start, rows.size]))
    owner = np.searchsorted(groups, gid)
    with np.errstate(over="ignore"):
        term = _mix(mesh_class.astype(np.uint64) * np.uint64(0x100000001B3)
                    + rank.astype(np.uint64))
    seq = np.zeros(groups.size, np.uint64)
    np.add.at(seq, owner, term)
    count = np.bincount(owner, minlength=groups.size).astype(np.uint64)
    _, bucket = group_rows(np.stack([seq, count], axis=1))
    return bucket


def _spectra(vertices: np.ndarray, meshes: np.ndarray, rows: np.ndarray, gid: np.ndarray,
             groups: np.ndarray) -> np.ndarray:
    """(len(groups), 3) covariance eigenvalues over the trace, ascending: scale, rotation and
    mirror invariant, so a copy's agree with its original's up to its noise."""
    m = meshes[rows]
    fv = m["first_vertex"].astype(np.int64)
    vc = m["vertex_count"].astype(np.int64)
    vidx = np.repeat(fv, vc) + (np.arange(vc.sum()) - np.repeat(np.cumsum(vc) - vc, vc))
    owner = np.repeat(np.searchsorted(groups, gid), vc)
    p = vertices["position"][vidx].astype(np.float64)
    n = np.bincount(owner, minlength=groups.size).astype(np.float64)
    mean = np.stack([np.bincount(owner, p[:, k], groups.size) for k in range(3)], 1) / n[:, None]
    x = p - mean[owner]
    cov = np.empty((groups.size, 3, 3))
    for i in range(3):  # per covariance entry, not per vertex
        for j in range(i, 3):
            cov[:, i, j] = cov[:, j, i] = np.bincount(owner, x[:, i] * x[:, j], groups.size)
    ev = np.linalg.eigvalsh(cov)
    trace = ev.sum(axis=1, keepdims=True)
    return np.where(trace > 0, ev / np.where(trace > 0, trace, 1.0), 0.0)


def _group(cache: dict[int, _Group], g: int, rows: np.ndarray, vertices: np.ndarray,
           indices: np.ndarray, meshes: np.ndarray, free_tangent: np.ndarray) -> _Group:
    if g in cache:
        return cache[g]
    pos, nrm, tan, uv, tri = [], [], [], [], []
    for r in rows:  # per mesh of the group
        m = meshes[r]
        v = vertices[int(m["first_vertex"]):int(m["first_vertex"]) + int(m["vertex_count"])]
        i = indices[int(m["first_index"]):int(m["first_index"]) + int(m["index_count"])]
        pos.append(v["position"].astype(np.float64))
        nrm.append(v["normal"].astype(np.float64))
        tan.append(v["tangent"].astype(np.float64))
        uv.append(np.ascontiguousarray(np.concatenate([v["uv0"], v["uv1"]], axis=1)))
        tri.append(i.astype(np.int64).reshape(-1, 3))
    allp = np.concatenate(pos)
    out = _Group(rows=rows, pos=pos, nrm=nrm, tan=tan, uv=uv, tri=tri,
                 free_tangent=[bool(free_tangent[r]) for r in rows],
                 centroid=allp.mean(axis=0),
                 diagonal=float(np.linalg.norm(allp.max(axis=0) - allp.min(axis=0))))
    cache[g] = out
    return out


def match_groups(a: _Group, b: _Group, tolerance: float
                 ) -> tuple[np.ndarray, float] | None:
    """(4x4 transform with b = T a, deviation / b's diagonal), or None when b is not a.

    Tries frame candidates until one yields a vertex bijection per mesh; that correspondence
    is then final (accepted or refused by `_verify`), so a near-miss costs one full check.
    """
    if len(a.pos) != len(b.pos) or any(p.shape != q.shape for p, q in zip(a.pos, b.pos,
                                                                          strict=True)):
        return None
    if any(s.shape != t.shape for s, t in zip(a.tri, b.tri, strict=True)):
        return None
    xa = np.concatenate(a.pos) - a.centroid
    xb = np.concatenate(b.pos) - b.centroid
    ssa, ssb = float((xa * xa).sum()), float((xb * xb).sum())
    if ssa <= 0.0 or ssb <= 0.0 or not np.isfinite(ssa + ssb):
        return None
    scale = np.sqrt(ssb / ssa)
    diag = max(b.diagonal, np.finfo(np.float64).tiny)
    from scipy.spatial import cKDTree  # 0.3 s to import: only when groups are matched

    trees = [cKDTree(_features(p, n, uv, diag)) for p, n, uv in zip(b.pos, b.nrm, b.uv,
                                                                   strict=True)]
    for k, q in enumerate(_frames(xa, xb / scale, tolerance)):
        if k >= MAX_FRAME_CANDIDATES:
            break
        lin = scale * q
        match = _correspondence(a, b, lin, trees, diag)
        if match is not None:
            return _verify(a, b, match, tolerance)
    return None


def _features(pos: np.ndarray, nrm: np.ndarray, uv: np.ndarray, diag: float) -> np.ndarray:
    """What the nearest-neighbour match compares: positions over the diagonal, unit normals,
    UVs (seam vertices at one position differ in a normal or a UV)."""
    return np.concatenate([pos / diag, nrm, uv.astype(np.float64)], axis=1)


def _correspondence(a: _Group, b: _Group, lin: np.ndarray, trees: list[cKDTree],
                    diag: float) -> list[np.ndarray] | None:
    """Per mesh, the vertex of b matching each vertex of a under x -> lin (x - ca) + cb, if
    that is a bijection that maps a's oriented triangles onto b's; else None."""
    rot = lin / np.cbrt(abs(np.linalg.det(lin)))
    out = []
    for pa, na, uva, ta, tb, tree in zip(a.pos, a.nrm, a.uv, a.tri, b.tri, trees, strict=True):
        moved = (pa - a.centroid) @ lin.T + b.centroid
        _, idx = tree.query(_features(moved, na @ rot.T, uva, diag), k=1)
        idx = np.asarray(idx, dtype=np.int64)
        if np.bincount(idx, minlength=pa.shape[0]).max() != 1:
            return None
        if not np.array_equal(_oriented(idx[ta]), _oriented(tb)):
            return None
        out.append(idx)
    return out


def _oriented(tri: np.ndarray) -> np.ndarray:
    """Triangles as a sorted set of rows, each rotated to start at its smallest index (the
    winding is kept: (0,1,2) and (0,2,1) stay different)."""
    k = np.argmin(tri, axis=1)
    rolled = np.stack([tri[np.arange(tri.shape[0]), (k + j) % 3] for j in range(3)], axis=1)
    return rolled[np.lexsort(rolled.T[::-1])]


def _verify(a: _Group, b: _Group, match: list[np.ndarray], tolerance: float
            ) -> tuple[np.ndarray, float] | None:
    """Fit the similarity over every matched vertex and check every attribute against it."""
    pa = np.concatenate(a.pos)
    pb = np.concatenate([p[idx] for p, idx in zip(b.pos, match, strict=True)])
    ca, cb = pa.mean(axis=0), pb.mean(axis=0)
    x, y = pa - ca, pb - cb
    u, s, vt = np.linalg.svd(x.T @ y)
    q = vt.T @ u.T  # orthogonal, det +1 or -1: mirrored copies fit too
    scale = s.sum() / float((x * x).sum())
    lin = scale * q
    t = cb - lin @ ca
    diag = max(b.diagonal, np.finfo(np.float64).tiny)
    if tolerance == 0.0:
        exact = _exact_fit(pa, pb, lin, t, scale, diag)
        if exact is None:
            return None
        lin, t = exact
    pred = pa @ lin.T + t
    err = float(np.linalg.norm(pred - pb, axis=1).max())
    if tolerance > 0.0 and err > tolerance * diag:
        return None
    mirror = np.linalg.det(q) < 0
    for k, idx in enumerate(match):  # per mesh of the group
        if not np.array_equal(a.uv[k].view(np.uint32), b.uv[k][idx].view(np.uint32)):
            return None
        if np.linalg.norm(a.nrm[k] @ q.T - b.nrm[k][idx], axis=1).max() > ANGLE_TOLERANCE:
            return None
        if a.free_tangent[k]:
            continue
        ta, tb = a.tan[k], b.tan[k][idx]
        if np.linalg.norm(ta[:, :3] @ q.T - tb[:, :3], axis=1).max() > ANGLE_TOLERANCE:
            return None
        if not np.array_equal(np.where(mirror, -ta[:, 3], ta[:, 3]), tb[:, 3]):
            return None
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = lin, t
    return out, err / diag


def _exact_fit(pa: np.ndarray, pb: np.ndarray, lin: np.ndarray, t: np.ndarray, scale: float,
               diag: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The transform under which the float32-rounded positions equal the copy's bit for bit:
    the least-squares fit snapped to a dyadic grid first (a quarter turn, a translation by 8:
    the transforms exporters bake exactly, which the fit only approximates through the copy's
    own rounding), then the fit itself; None when neither reproduces every position."""
    step = 2.0 ** (np.floor(np.log2(scale)) - 20)
    tstep = 2.0 ** (np.floor(np.log2(max(float(np.abs(t).max()), diag))) - 20)
    for cand_lin, cand_t in ((np.round(lin / step) * step, np.round(t / tstep) * tstep),
                             (lin, t)):
        pred = pa @ cand_lin.T + cand_t
        if np.array_equal(pred.astype(np.float32), pb.astype(np.float32)):
            return cand_lin, cand_t
    return None


def _frames(xa: np.ndarray, yb: np.ndarray, tolerance: float) -> Iterator[np.ndarray]:
    """Orthogonal 3x3 candidates Q with yb ~ xa @ Q.T (both centred, yb at a's scale):
    principal axes first, anchor vertices after."""
    yield from _pca_frames(xa, yb)
    yield from _anchor_frames(xa, yb, tolerance)


def _pca_frames(xa: np.ndarray, yb: np.ndarray) -> Iterator[np.ndarray]:
    ea, va = np.linalg.eigh(xa.T @ xa)
    eb, vb = np.linalg.eigh(yb.T @ yb)
    top = max(ea[-1], eb[-1])
    if top <= 0 or min(np.diff(ea).min(), np.diff(eb).min()) <= 1e-6 * top:
        return  # a degenerate spectrum: the axes are not defined, anchors decide
    sa, amb_a = _moment_signs(xa @ va, ea)
    sb, amb_b = _moment_signs(yb @ vb, eb)
    fa, fb = va * sa, vb * sb
    free = np.flatnonzero(amb_a | amb_b)
    for combo in range(1 << free.size):  # at most 8
        d = np.ones(3)
        for bit, axis in enumerate(free):
            if combo >> bit & 1:
                d[axis] = -1.0
        yield (fb * d) @ fa.T


def _moment_signs(proj: np.ndarray, ev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per principal axis the sign that makes the third moment positive, and whether the
    moment is too small to decide (a symmetric extent along that axis)."""
    n = proj.shape[0]
    sigma = np.sqrt(np.maximum(ev / n, 0.0))
    m3 = (proj ** 3).mean(axis=0)
    ambiguous = np.abs(m3) <= 1e-3 * np.maximum(sigma, np.finfo(np.float64).tiny) ** 3
    return np.where(m3 < 0, -1.0, 1.0), ambiguous


def _anchor_frames(xa: np.ndarray, yb: np.ndarray, tolerance: float) -> Iterator[np.ndarray]:
    """Frames from a matched pair of anchors: a1 the vertex farthest from the centroid, a2 the
    one farthest from the axis through a1; every b vertex with the same distances (within the
    noise a tolerance allows) is a candidate for each, both handednesses."""
    ra = np.linalg.norm(xa, axis=1)
    a1 = int(np.argmax(ra))
    r1 = ra[a1]
    if r1 <= 0:
        return
    u = xa[a1] / r1
    along_a = xa @ u
    perp_a = np.linalg.norm(xa - along_a[:, None] * u, axis=1)
    a2 = int(np.argmax(perp_a))
    if perp_a[a2] <= 1e-9 * r1:
        return  # every vertex on one line: no frame
    fa = _frame(u, xa[a2])
    window = (8.0 * tolerance + 1e-6) * r1
    rb = np.linalg.norm(yb, axis=1)
    for b1 in np.flatnonzero(np.abs(rb - r1) <= window)[:MAX_FRAME_CANDIDATES]:
        v = yb[b1] / rb[b1]
        along_b = yb @ v
        perp_b = np.linalg.norm(yb - along_b[:, None] * v, axis=1)
        ok = (np.abs(perp_b - perp_a[a2]) <= window) & (np.abs(along_b - along_a[a2]) <= window)
        for b2 in np.flatnonzero(ok)[:MAX_FRAME_CANDIDATES]:
            fb = _frame(v, yb[b2])
            for hand in (1.0, -1.0):
                yield (fb * np.array([1.0, 1.0, hand])) @ fa.T


def _frame(axis: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Orthonormal columns: the unit axis, the unit part of `point` across it, their cross."""
    e2 = point - (point @ axis) * axis
    e2 = e2 / np.linalg.norm(e2)
    return np.stack([axis, e2, np.cross(axis, e2)], axis=1)


__all__ = ["ANGLE_TOLERANCE", "Recovery", "match_groups", "recover_instances"]
