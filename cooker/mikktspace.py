"""MikkTSpace per-corner tangent frames: Morten Mikkelsen's reference algorithm, vectorized.

Why exactly this: the renderer's normal maps were baked in MikkTSpace, and a normal map decodes
correctly only with the very tangent frame its baker used. So this module re-derives the
reference implementation (mikktspace.c, default angular threshold 180 degrees, i.e.
``fThresCos = cos(pi) = -1``) step by step, on triangles, as whole-array numpy/scipy passes. It
was written from reading the reference; no code was copied.

Input/output (arrays in, arrays out, no hidden state):
    positions, normals (C, 3) float32 and uvs (C, 2) float32 for C = 3 * T *unwelded* corners,
    triangle t = rows 3t, 3t+1, 3t+2, in source order. `generate` returns a `MikkResult` whose
    ``tangent`` (C, 3) float32 is the reference's ``vOs`` per corner and ``orient`` its
    ``bOrient`` (the raw MikkTSpace sign is ``+1 if orient else -1``; glTF's is the negation).

Steps, each mirroring the reference:
 1. Weld: corners whose position, normal and uv compare equal as floats (so -0 == +0, NaN never
    equal) are one vertex.
 2. Degenerate triangles: two corners with equal positions. They take no part in grouping and
    afterwards copy the frame of the first non-degenerate corner of the same welded vertex.
 3. Per triangle, in float32 with the reference's operation order (so every flag decision is
    bit-identical): first-order derivatives vOs/vOt (eqs. 18-19), signed uv area, orientation
    flag (area > 0), normalized vOs/vOt signed by orientation, magnitudes. A triangle whose uv
    area or either magnitude is not above FLT_MIN is "group with any" (GWA): it contributes
    nothing and adopts the orientation of the first group that reaches it.
 4. Neighbours: each undirected welded edge pairs its k-th forward use with its k-th reverse
    use, ordered by triangle (this is what the reference's sort-and-scan pairing yields, also on
    non-manifold edges).
 5. Groups: corners of one welded vertex connected through paired edges with equal orientation.
    Without GWA triangles these are plain connected components. GWA triangles make the result
    depend on group creation order (the reference calls this its only order dependency); that
    part is replayed in the reference's order over the small graph of GWA corners and the
    groups touching them only.
 6. Sub-groups: per corner f of a group, the members t whose projected vOs and vOt both have
    cosine > fThresCos with f's (or either is GWA, or t == f). The corner's frame is the
    angle-weighted sum of its sub-group's projected, normalized vOs, normalized.

Invariants: output ``tangent`` rows are unit length where ``valid`` and are projected onto
the plane of that corner's normal; rows where ``valid`` is False carry the reference's default
(1, 0, 0) with orient False, i.e. "MikkTSpace produced nothing here" (the caller substitutes
its fallback). No Python loop runs per triangle or corner; the only loop (step 5 with GWA
triangles) runs per group adjacent to a GWA triangle.

Known deviation: the reference's edge sort leaves its last run of equal minimum vertex index
unsorted by the second index (a loop-bound quirk), which can in rare meshes miss a neighbour
pair among the edges of one vertex; this module pairs those edges. Measured against the oracle
in tests/test_tangent_oracle.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

FLT_MIN = np.float32(np.finfo(np.float32).tiny)
DEFAULT_ANGULAR_THRESHOLD_DEG = 180.0
_PAIR_CHUNK = 1 << 22  # sub-group pair evaluations per chunk (bounds temporary memory)
_BUCKET_MAX = 24  # groups up to this size are evaluated as dense (k, k) blocks


@dataclass(frozen=True)
class MikkResult:
    """Per-corner reference frame plus what happened on the way (for metadata and tests)."""

    tangent: np.ndarray  # (C, 3) float32, vOs of the reference
    orient: np.ndarray  # (C,) bool, bOrient of the reference
    valid: np.ndarray  # (C,) bool, False where the reference leaves its default space
    degenerate_triangles: int  # equal-position corners (reference MARK_DEGENERATE)
    group_with_any_triangles: int  # non-degenerate, zero uv area or zero magnitude
    groups: int  # 4-rule groups built
    ordered_groups: int  # groups replayed in reference order because they touch GWA triangles
    split_corners: int  # corners whose sub-group is not their whole group


def _thres_cos(angular_threshold_deg: float) -> np.float32:
    # Mirrors the reference: the float angle converted to radians, cos in double, then float.
    rad = np.float32(angular_threshold_deg) * np.float32(np.pi) / np.float32(180.0)
    return np.float32(np.cos(np.float64(rad)))


def weld_ids(positions: np.ndarray, normals: np.ndarray, uvs: np.ndarray,
             float_equal: bool = True) -> np.ndarray:
    """(C,) int64 vertex id per corner; equal ids iff position, normal, uv compare equal.

    With ``float_equal`` (the reference's rule) +0.0 and -0.0 are one value (adding +0.0 maps
    -0 to +0) and a corner with any NaN is never equal to another; without it, equality is of
    the exact 32 key bytes. Sort by a 64-bit hash of the 32 key
    bytes, then compare neighbours exactly; a hash collision between different keys falls back
    to an exact lexicographic unique.
    """
    c = positions.shape[0]
    key = np.empty((c, 8), dtype=np.float32)
    key[:, 0:3] = positions
    key[:, 3:6] = normals
    key[:, 6:8] = uvs
    if float_equal:
        key += np.float32(0.0)
    words = key.view(np.uint64)  # (C, 4): two float32 per word
    h = words[:, 0].copy()
    mult = np.uint64(0x9E3779B97F4A7C15)
    with np.errstate(over="ignore"):
        for j in range(1, 5):  # four key words, then a final mix; not a loop over data
            h *= mult
            h ^= h >> np.uint64(31)
            if j < 4:
                h ^= words[:, j]
    order = np.argsort(h)
    ks = words[order]
    hs = h[order]
    diff = np.any(ks[1:] != ks[:-1], axis=1)
    if np.any(diff & (hs[1:] == hs[:-1])):
        _, inv = np.unique(words, axis=0, return_inverse=True)
        ids = inv.reshape(-1).astype(np.int64)
    else:
        new = np.empty(c, dtype=bool)
        new[:1] = True
        new[1:] = diff
        ids = np.empty(c, dtype=np.int64)
        ids[order] = np.cumsum(new) - 1
    nan = np.isnan(key).any(axis=1) if float_equal else np.zeros(c, dtype=bool)
    if nan.any():
        ids[nan] = ids.max(initial=-1) + 1 + np.arange(int(nan.sum()))
    return ids


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Reference vdot: x*x' + y*y' + z*z', left to right, in the arrays' precision."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _normalize_nz(v: np.ndarray) -> np.ndarray:
    """Reference `if (VNotZero(v)) v = Normalize(v)`: scale by 1/length, float32."""
    nz = np.any(np.abs(v) > FLT_MIN, axis=-1)
    length = np.sqrt(_dot3(v, v))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(nz, np.float32(1.0) / np.where(nz, length, np.float32(1.0)),
                       np.float32(1.0)).astype(np.float32)
    return v * inv[..., None]


def _project(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Reference `vsub(v, vscale(vdot(n, v), n))` then normalize-if-nonzero, float32."""
    d = _dot3(n, v)
    return _normalize_nz(v - d[..., None] * n)


def _triangle_frames(p: np.ndarray, uv: np.ndarray):
    """Step 3 on all triangles: (vOs, vOt, orient, gwa) in the reference's float32 arithmetic."""
    p0, p1, p2 = p[0::3], p[1::3], p[2::3]
    t0, t1, t2 = uv[0::3], uv[1::3], uv[2::3]
    t21x = t1[:, 0] - t0[:, 0]
    t21y = t1[:, 1] - t0[:, 1]
    t31x = t2[:, 0] - t0[:, 0]
    t31y = t2[:, 1] - t0[:, 1]
    d1 = p1 - p0
    d2 = p2 - p0
    area = t21x * t31y - t21y * t31x
    v_os = t31y[:, None] * d1 - t21y[:, None] * d2
    v_ot = (-t31x)[:, None] * d1 + t21x[:, None] * d2
    orient = area > 0
    nz_area = np.abs(area) > FLT_MIN
    len_os = np.sqrt(_dot3(v_os, v_os))
    len_ot = np.sqrt(_dot3(v_ot, v_ot))
    f_s = np.where(orient, np.float32(1.0), np.float32(-1.0)).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ok_s = nz_area & (len_os > FLT_MIN)
        ok_t = nz_area & (len_ot > FLT_MIN)
        sc_s = np.where(ok_s, f_s / np.where(ok_s, len_os, 1), 0).astype(np.float32)
        sc_t = np.where(ok_t, f_s / np.where(ok_t, len_ot, 1), 0).astype(np.float32)
        abs_area = np.where(nz_area, np.abs(area), np.float32(1.0))
        mag_s = np.where(nz_area, len_os / abs_area, 0)
        mag_t = np.where(nz_area, len_ot / abs_area, 0)
    os_n = v_os * sc_s[:, None]
    ot_n = v_ot * sc_t[:, None]
    good = nz_area & (mag_s > FLT_MIN) & (mag_t > FLT_MIN)
    return os_n.astype(np.float32), ot_n.astype(np.float32), orient, ~good


def _pair_edges(w: np.ndarray, good_tris: np.ndarray, n_ids: int):
    """Step 4: matched edge uses among non-degenerate triangles.

    Returns (fa, ea, fb, eb): triangle fa's edge ea (corner ea -> ea+1) is shared, reversed,
    with triangle fb's edge eb. The reference sorts edge uses by (min id, max id, triangle) and
    pairs each unpaired use with the first later unpaired use running the other way; that is
    the k-th forward use with the k-th reverse use, in triangle order.
    """
    g = good_tris
    f = np.repeat(g, 3)
    e = np.tile(np.arange(3, dtype=np.int64), g.size)
    a = w[g].reshape(-1)
    b = w[g][:, [1, 2, 0]].reshape(-1)
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    fwd = a < b
    key = lo * np.int64(n_ids) + hi
    # Entries are in triangle order, so a stable sort by (edge, direction) keeps that order.
    s = np.argsort(key * 2 + fwd, kind="stable")
    ks = key[s]
    fw = fwd[s]
    m = s.size
    if m == 0:
        z = np.zeros(0, dtype=np.int64)
        return z, z, z, z
    newk = np.empty(m, dtype=bool)
    newk[0] = True
    newk[1:] = ks[1:] != ks[:-1]
    kid = np.cumsum(newk) - 1
    kstart = np.flatnonzero(newk)
    ntot = np.diff(np.append(kstart, m))
    n0 = np.bincount(kid, weights=~fw, minlength=kstart.size).astype(np.int64)
    n1 = ntot - n0
    pos = np.arange(m)
    rank = pos - kstart[kid] - np.where(fw, n0[kid], 0)
    sel = (~fw) & (rank < n1[kid])
    ia = s[pos[sel]]
    ib = s[kstart[kid[sel]] + n0[kid[sel]] + rank[sel]]
    return f[ia], e[ia], f[ib], e[ib]


def _replay_gwa_groups(comp: np.ndarray, n_comp: int, comp_orient: np.ndarray,
                       comp_seed: np.ndarray, gwa_corner: np.ndarray, u: np.ndarray,
                       v: np.ndarray):
    """Step 5's order-dependent part, in the reference's group creation order.

    Nodes: base components (non-GWA corners joined through equal-orientation links; atomic in
    the reference) and GWA corners. A group is created for each base component not yet
    absorbed, in order of its first corner; it floods through links into unassigned GWA corners
    whose triangle is unset (the triangle then takes the group's orientation) or already has the
    group's orientation, and into unabsorbed base components of its orientation. Flood order
    within one group does not change its result, only group order does.

    Returns (comp_group (n_comp,), gwa_group (C,) with -1 where unassigned, tri orientation of
    GWA triangles as int8 (-1 unset), number of groups replayed).
    """
    c_total = gwa_corner.size
    node_u = np.where(gwa_corner[u], n_comp + u, comp[u])
    node_v = np.where(gwa_corner[v], n_comp + v, comp[v])
    keep = gwa_corner[u] | gwa_corner[v]
    a = np.concatenate([node_u[keep], node_v[keep]])
    b = np.concatenate([node_v[keep], node_u[keep]])
    comp_group = np.arange(n_comp, dtype=np.int64)
    gwa_group = np.full(c_total, -1, dtype=np.int64)
    tri_orient = np.full(c_total // 3, -1, dtype=np.int8)
    if a.size == 0:
        return comp_group, gwa_group, tri_orient, 0
    order = np.argsort(a, kind="stable")
    a, b = a[order], b[order]
    starts = np.searchsorted(a, np.arange(n_comp + c_total + 1))
    frontier = np.unique(a[a < n_comp])
    frontier = frontier[np.argsort(comp_seed[frontier], kind="stable")]
    absorbed = np.zeros(n_comp, dtype=bool)
    starts_l = starts.tolist()
    b_l = b.tolist()
    orient_l = comp_orient.tolist()
    replayed = 0
    for root in frontier.tolist():
        if absorbed[root]:
            continue
        replayed += 1
        absorbed[root] = True
        o = orient_l[root]
        stack = [root]
        while stack:
            x = stack.pop()
            for y in b_l[starts_l[x]:starts_l[x + 1]]:
                if y < n_comp:
                    if absorbed[y] or orient_l[y] != o:
                        continue
                    absorbed[y] = True
                    comp_group[y] = root
                    stack.append(y)
                else:
                    cy = y - n_comp
                    if gwa_group[cy] >= 0:
                        continue
                    t = cy // 3
                    if tri_orient[t] < 0:
                        tri_orient[t] = o
                    elif tri_orient[t] != o:
                        continue
                    gwa_group[cy] = root
                    stack.append(y)
    return comp_group, gwa_group, tri_orient, replayed


def _corner_angles(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Angle at each corner between its two edges projected onto the corner normal (float32)."""
    pr = p.reshape(-1, 3, 3)
    prev = pr[:, [2, 0, 1]].reshape(-1, 3)
    nxt = pr[:, [1, 2, 0]].reshape(-1, 3)
    v1 = _project(prev - p, n)
    v2 = _project(nxt - p, n)
    cos = np.clip(_dot3(v1, v2), np.float32(-1.0), np.float32(1.0))
    return np.arccos(cos.astype(np.float64)).astype(np.float32)


def generate(positions: np.ndarray, normals: np.ndarray, uvs: np.ndarray,
             angular_threshold_deg: float = DEFAULT_ANGULAR_THRESHOLD_DEG) -> MikkResult:
    """Reference MikkTSpace frames for unwelded triangle corners (see the module docstring)."""
    p = np.ascontiguousarray(positions, dtype=np.float32).reshape(-1, 3)
    nrm = np.ascontiguousarray(normals, dtype=np.float32).reshape(-1, 3)
    uv = np.ascontiguousarray(uvs, dtype=np.float32).reshape(-1, 2)
    c = p.shape[0]
    if c % 3 or nrm.shape[0] != c or uv.shape[0] != c:
        raise ValueError("positions, normals, uvs must have the same 3*T rows")
    t_count = c // 3
    thr = _thres_cos(angular_threshold_deg)

    ids = weld_ids(p, nrm, uv)
    n_ids = int(ids.max(initial=-1)) + 1
    w = ids.reshape(t_count, 3)

    # Step 2: degenerate triangles (equal positions; float compare).
    pt = p.reshape(t_count, 3, 3)
    deg = (np.all(pt[:, 0] == pt[:, 1], axis=1) | np.all(pt[:, 0] == pt[:, 2], axis=1)
           | np.all(pt[:, 1] == pt[:, 2], axis=1))
    good_tris = np.flatnonzero(~deg)

    # Step 3: per-triangle frames.
    os_n, ot_n, orient_t, gwa_t = _triangle_frames(p, uv)
    gwa_t &= ~deg
    good_corner = np.repeat(~deg, 3)
    gwa_corner = np.repeat(gwa_t, 3)

    # Step 4: neighbours; each matched edge links two corner pairs around the same vertices.
    fa, ea, fb, eb = _pair_edges(w, good_tris, n_ids)
    u = np.concatenate([3 * fa + ea, 3 * fa + (ea + 1) % 3])
    v = np.concatenate([3 * fb + (eb + 1) % 3, 3 * fb + eb])

    # Step 5: base components over non-GWA corners with equal orientation.
    orient_c = np.repeat(orient_t, 3)
    base = (~gwa_corner[u]) & (~gwa_corner[v]) & (orient_c[u] == orient_c[v])
    graph = coo_matrix((np.ones(int(base.sum()), dtype=np.int8), (u[base], v[base])),
                       shape=(c, c)).tocsr()
    _, comp_all = connected_components(graph, directed=False)
    seeded = good_corner & ~gwa_corner
    # Compact labels 0..n_comp-1 for components of seeded corners; the reference's creation
    # order is each component's first corner (comp_seed), used by the GWA replay.
    comp_ids = comp_all[seeded]
    used = np.zeros(int(comp_all.max(initial=-1)) + 1, dtype=bool)
    used[comp_ids] = True
    relabel = np.cumsum(used) - 1
    comp = np.full(c, -1, dtype=np.int64)
    comp[seeded] = relabel[comp_ids]
    n_comp = int(used.sum())
    seeded_idx = np.flatnonzero(seeded)
    comp_seed = np.full(n_comp, c, dtype=np.int64)
    np.minimum.at(comp_seed, comp[seeded_idx], seeded_idx)
    comp_orient = np.zeros(n_comp, dtype=bool)
    comp_orient[comp[seeded_idx]] = orient_c[seeded_idx]

    group = np.full(c, -1, dtype=np.int64)
    ordered = 0
    if gwa_corner.any() and n_comp:
        comp_group, gwa_group, tri_orient, ordered = _replay_gwa_groups(
            comp, n_comp, comp_orient, comp_seed, gwa_corner & good_corner, u, v)
        group[seeded] = comp_group[comp[seeded]]
        group[gwa_corner] = gwa_group[gwa_corner]
    else:
        group[seeded] = comp[seeded]
    assigned = group >= 0
    n_groups = int(np.count_nonzero(np.bincount(group[assigned], minlength=1)))
    orient_out = np.zeros(c, dtype=bool)
    orient_out[assigned] = comp_orient[group[assigned]]

    # Step 6: projected per-corner derivatives and angle weights, then sub-group sums.
    tri_of = np.arange(c) // 3
    proj_os = _project(os_n[tri_of], nrm)
    proj_ot = _project(ot_n[tri_of], nrm)
    angle = _corner_angles(p, nrm)
    contrib_w = np.where(gwa_corner, np.float32(0.0), angle).astype(np.float64)

    acc_idx = np.flatnonzero(assigned)
    gsort = acc_idx[np.argsort(group[acc_idx], kind="stable")]
    gl = group[gsort]
    tangent = np.zeros((c, 3), dtype=np.float64)
    split = 0
    if gsort.size:
        newg = np.empty(gsort.size, dtype=bool)
        newg[0] = True
        newg[1:] = gl[1:] != gl[:-1]
        gstart = np.flatnonzero(newg)
        gsize = np.diff(np.append(gstart, gsort.size))
        gid = np.cumsum(newg) - 1
        wvec = proj_os[gsort].astype(np.float64) * contrib_w[gsort, None]
        gsum = np.zeros((gstart.size, 3), dtype=np.float64)
        np.add.at(gsum, gid, wvec)
        tangent[gsort] = gsum[gid]
        # Exclusions: pairs (f, t) of one group, neither GWA, with cosine <= threshold.
        excl_f, excl_t = _excluded_pairs(gsort, gstart, gsize, proj_os, proj_ot, gwa_corner,
                                         thr)
        if excl_f.size:
            np.subtract.at(tangent, excl_f, proj_os[excl_t].astype(np.float64)
                           * contrib_w[excl_t, None])
            split = int(np.unique(excl_f).size)

    # Normalize (reference: only if not zero).
    tan32 = tangent.astype(np.float32)
    nz = np.any(np.abs(tan32) > FLT_MIN, axis=1)
    norm = np.linalg.norm(tangent, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        tangent = np.where(nz[:, None], tangent / np.where(nz, norm, 1.0)[:, None], 0.0)
    valid = assigned & nz

    # Degenerate triangles: copy from the first non-degenerate corner with the same vertex id.
    deg_c = np.flatnonzero(~good_corner)
    if deg_c.size:
        good_idx = np.flatnonzero(good_corner)
        first_good = np.full(n_ids, -1, dtype=np.int64)
        # Reverse assignment so the smallest corner index wins.
        first_good[ids[good_idx[::-1]]] = good_idx[::-1]
        src = first_good[ids[deg_c]]
        has = src >= 0
        tangent[deg_c[has]] = tangent[src[has]]
        orient_out[deg_c[has]] = orient_out[src[has]]
        valid[deg_c[has]] = valid[src[has]]
        valid[deg_c[~has]] = False
        orient_out[deg_c[~has]] = False

    tangent[~valid] = (1.0, 0.0, 0.0)
    orient_out[~valid] = False
    return MikkResult(
        tangent=tangent.astype(np.float32),
        orient=orient_out,
        valid=valid,
        degenerate_triangles=int(deg.sum()),
        group_with_any_triangles=int(gwa_t.sum()),
        groups=n_groups,
        ordered_groups=int(ordered),
        split_corners=split,
    )


def _excluded_pairs(gsort, gstart, gsize, proj_os, proj_ot, gwa_corner, thr):
    """Sub-group exclusions: (f, t) corner pairs of one group that fail the angular test.

    Only pairs of non-GWA corners in groups of two or more can fail. Groups are bucketed by
    size: each size up to _BUCKET_MAX is one dense (groups, k, k) float32 evaluation; larger
    groups enumerate their k * k pairs in bounded chunks. Dots use the reference's operation
    order, and are symmetric, so the decision is the reference's bit for bit.
    """
    empty = np.zeros(0, dtype=np.int64)
    out_f, out_t = [], []
    sizes = np.unique(gsize[gsize >= 2])
    for k in sizes[sizes <= _BUCKET_MAX].tolist():
        gs = np.flatnonzero(gsize == k)
        idx = gsort[gstart[gs][:, None] + np.arange(k)]  # (G, k) corner ids
        ok = ~gwa_corner[idx]
        a_s = proj_os[idx]
        a_t = proj_ot[idx]
        cs = _dot3(a_s[:, :, None, :], a_s[:, None, :, :])
        ct = _dot3(a_t[:, :, None, :], a_t[:, None, :, :])
        bad = ~((cs > thr) & (ct > thr)) & ok[:, :, None] & ok[:, None, :]
        if bad.any():
            g_i, i, j = np.nonzero(bad)
            out_f.append(idx[g_i, i])
            out_t.append(idx[g_i, j])
    big = np.flatnonzero(gsize > _BUCKET_MAX)
    if big.size:
        pair_counts = gsize[big] ** 2
        cuts = np.searchsorted(np.cumsum(pair_counts),
                               np.arange(_PAIR_CHUNK, int(pair_counts.sum()), _PAIR_CHUNK))
        for gs in np.split(big, cuts):
            if gs.size == 0:
                continue
            k = gsize[gs]
            kk = k * k
            off = np.arange(int(kk.sum())) - np.repeat(np.cumsum(kk) - kk, kk)
            kr = np.repeat(k, kk)
            base = np.repeat(gstart[gs], kk)
            cf = gsort[base + off // kr]
            ct_ = gsort[base + off % kr]
            m = (~gwa_corner[cf]) & (~gwa_corner[ct_]) & (cf != ct_)
            cf, ct_ = cf[m], ct_[m]
            bad = ~((_dot3(proj_os[cf], proj_os[ct_]) > thr)
                    & (_dot3(proj_ot[cf], proj_ot[ct_]) > thr))
            if bad.any():
                out_f.append(cf[bad])
                out_t.append(ct_[bad])
    if not out_f:
        return empty, empty
    return np.concatenate(out_f), np.concatenate(out_t)
