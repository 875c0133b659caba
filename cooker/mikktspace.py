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

Work the reference does that this module provably skips (tests/test_mikktspace_internals.py
checks each against the plain computation): step 6's pairwise test runs only on groups not
shown safe by a per-group bound (at the default threshold, a group whose members span no
component from -0.5 to 0.5 cannot hold an antiparallel pair), so a smooth mesh evaluates almost
no pairs; a group's sum is computed once and serves every corner with no exclusion; stable sorts
of bounded keys are plain sorts of (key, position) packed in 64 bits; elementwise passes run on
cache-sized blocks; vectors are stored component-first (3, N).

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

from .group_rows import group_rows

FLT_MIN = np.float32(np.finfo(np.float32).tiny)
DEFAULT_ANGULAR_THRESHOLD_DEG = 180.0
_PAIR_CHUNK = 1 << 22  # sub-group pair evaluations per chunk (bounds temporary memory)
_BUCKET_MAX = 24  # groups up to this size are evaluated as dense (k, k) blocks
_BLOCK_TRIS = 1 << 14  # elementwise passes run on blocks of this many triangles (cache-sized)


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


def weld_ids(positions: np.ndarray, normals: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """(C,) int64 vertex id per corner: equal iff position, normal and uv compare equal as floats.

    The reference's rule, on the exact bytes that `cooker.group_rows` compares: adding +0.0
    maps -0.0 to +0.0 so the two are one value, and a corner with any NaN is never equal to
    another (it gets an id of its own, past the others).
    """
    c = positions.shape[0]
    key = np.empty((c, 8), dtype=np.float32)
    key[:, 0:3] = positions
    key[:, 3:6] = normals
    key[:, 6:8] = uvs
    key += np.float32(0.0)
    ids = group_rows(key)[1]
    # Any NaN among a row's 8 floats: the row's 8 isnan bytes read as one u64 are non-zero.
    nan = np.isnan(key).view(np.uint64).reshape(-1) != 0
    if nan.any():
        ids[nan] = ids.max(initial=-1) + 1 + np.arange(int(nan.sum()))
    return ids


def stable_argsort(keys: np.ndarray, bound: int) -> np.ndarray:
    """``np.argsort(keys, kind="stable")`` for int64 keys in [0, bound).

    When (key, position) packs into 63 bits, one plain sort of the packed values gives the
    same order (positions break ties in order) at a fraction of the cost of a stable argsort.
    """
    m = keys.size
    pos_bits = max(1, int(m).bit_length())
    if m == 0 or int(bound) >= (1 << (63 - pos_bits)):
        return np.argsort(keys, kind="stable")
    packed = np.sort((keys.astype(np.int64) << pos_bits) | np.arange(m, dtype=np.int64))
    return packed & ((1 << pos_bits) - 1)


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Reference vdot: x*x' + y*y' + z*z', left to right, in the arrays' precision.

    Vectors are laid out component-first, (3, ...): each product then runs over contiguous
    memory, which is what makes these passes bandwidth-bound rather than stride-bound.
    """
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _normalize_nz(v: np.ndarray) -> np.ndarray:
    """Reference `if (VNotZero(v)) v = Normalize(v)`: scale by 1/length, float32, (3, N)."""
    nz = (np.abs(v[0]) > FLT_MIN) | (np.abs(v[1]) > FLT_MIN) | (np.abs(v[2]) > FLT_MIN)
    length = np.sqrt(_dot3(v, v))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.float32(1.0) / np.where(nz, length, np.float32(1.0))
    inv[~nz] = np.float32(1.0)
    return v * inv


def _project(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Reference `vsub(v, vscale(vdot(n, v), n))` then normalize-if-nonzero, float32, (3, N)."""
    return _normalize_nz(v - _dot3(n, v) * n)


def _triangle_frames(p: np.ndarray, uv: np.ndarray):
    """Step 3 on all triangles: (vOs, vOt, orient, gwa) in the reference's float32 arithmetic.

    p (3, C) and uv (2, C) component-first; vOs and vOt come back as (3, T).
    """
    p0, p1, p2 = p[:, 0::3], p[:, 1::3], p[:, 2::3]
    t0, t1, t2 = uv[:, 0::3], uv[:, 1::3], uv[:, 2::3]
    t21x = t1[0] - t0[0]
    t21y = t1[1] - t0[1]
    t31x = t2[0] - t0[0]
    t31y = t2[1] - t0[1]
    d1 = p1 - p0
    d2 = p2 - p0
    area = t21x * t31y - t21y * t31x
    v_os = t31y * d1 - t21y * d2
    v_ot = (-t31x) * d1 + t21x * d2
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
    os_n = v_os * sc_s
    ot_n = v_ot * sc_t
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
    wg = w[g]
    a = wg.reshape(-1)
    b = np.roll(wg, -1, axis=1).reshape(-1)  # edge e runs corner e -> corner e + 1
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    fwd = a < b
    key = lo * np.int64(n_ids) + hi
    # Entries are in triangle order, so a stable sort by (edge, direction) keeps that order.
    m = a.size
    s = stable_argsort(key * 2 + fwd, 2 * int(n_ids) ** 2)
    ks = key[s]
    fw = fwd[s]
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
    return g[ia // 3], ia % 3, g[ib // 3], ib % 3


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

    Returns (comp_group (n_comp,), gwa_group (C,) with -1 where unassigned, number of groups
    replayed). Only nodes on links that touch a GWA corner are visited.
    """
    c_total = gwa_corner.size
    comp_group = np.arange(n_comp, dtype=np.int64)
    gwa_group = np.full(c_total, -1, dtype=np.int64)
    gwa_u = gwa_corner[u]
    gwa_v = gwa_corner[v]
    keep = gwa_u | gwa_v
    if not keep.any():
        return comp_group, gwa_group, 0
    uk, vk = u[keep], v[keep]
    node_u = np.where(gwa_u[keep], n_comp + uk, comp[uk])
    node_v = np.where(gwa_v[keep], n_comp + vk, comp[vk])
    # Only nodes on a link touching a GWA corner take part; number them compactly (labels
    # ascending, so components keep their order and come before GWA corners).
    labels, inv = np.unique(np.concatenate([node_u, node_v]), return_inverse=True)
    inv = inv.reshape(-1)
    k = node_u.size
    a = np.concatenate([inv[:k], inv[k:]])
    b = np.concatenate([inv[k:], inv[:k]])
    order = np.argsort(a, kind="stable")
    a, b = a[order], b[order]
    starts_l = np.searchsorted(a, np.arange(labels.size + 1)).tolist()
    b_l = b.tolist()
    n_comp_nodes = int(np.searchsorted(labels, n_comp))
    comp_labels = labels[:n_comp_nodes]
    frontier = np.argsort(comp_seed[comp_labels], kind="stable")  # compact ids, creation order
    orient_l = comp_orient[comp_labels].tolist()
    gwa_tri = (labels[n_comp_nodes:] - n_comp) // 3
    tri_l, tri_inv = np.unique(gwa_tri, return_inverse=True)
    tri_of_l = [0] * n_comp_nodes + tri_inv.reshape(-1).tolist()
    tri_orient = [-1] * tri_l.size  # -1 unset, else the orientation a group gave it
    group_of = [-1] * labels.size  # compact root per node; -1 unabsorbed / unassigned
    replayed = 0
    for root in frontier.tolist():
        if group_of[root] >= 0:
            continue
        replayed += 1
        group_of[root] = root
        o = orient_l[root]
        stack = [root]
        while stack:
            x = stack.pop()
            for y in b_l[starts_l[x]:starts_l[x + 1]]:
                if group_of[y] >= 0:
                    continue
                if y < n_comp_nodes:
                    if orient_l[y] != o:
                        continue
                else:
                    t = tri_of_l[y]
                    if tri_orient[t] < 0:
                        tri_orient[t] = o
                    elif tri_orient[t] != o:
                        continue
                group_of[y] = root
                stack.append(y)
    group_of = np.array(group_of, dtype=np.int64)
    root_label = np.where(group_of >= 0, labels[np.maximum(group_of, 0)], -1)
    comp_group[comp_labels] = np.where(root_label[:n_comp_nodes] >= 0,
                                       root_label[:n_comp_nodes], comp_labels)
    gwa_group[labels[n_comp_nodes:] - n_comp] = root_label[n_comp_nodes:]
    return comp_group, gwa_group, replayed


def _corner_angles(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Angle at each corner between its two edges projected onto the corner normal (float32).

    p, n (3, C) component-first.
    """
    pr = p.reshape(3, -1, 3)
    prev = np.roll(pr, 1, axis=2).reshape(3, -1)  # corner order 2, 0, 1
    nxt = np.roll(pr, -1, axis=2).reshape(3, -1)  # corner order 1, 2, 0
    v1 = _project(prev - p, n)
    v2 = _project(nxt - p, n)
    cos = np.clip(_dot3(v1, v2), np.float32(-1.0), np.float32(1.0))
    return np.arccos(cos.astype(np.float64)).astype(np.float32)


def _corner_terms(os_n: np.ndarray, ot_n: np.ndarray, p: np.ndarray, n: np.ndarray):
    """Step 6's per-corner inputs: vOs, vOt of the corner's triangle projected onto the corner
    normal and normalized, (3, C) each, and the corner angle (C,).

    Pure elementwise work, run over blocks of _BLOCK_TRIS triangles so that its many float32
    temporaries stay in cache (about twice as fast as whole-array passes at 1M triangles).
    """
    c = p.shape[1]
    proj_os = np.empty((3, c), dtype=np.float32)
    proj_ot = np.empty((3, c), dtype=np.float32)
    angle = np.empty(c, dtype=np.float32)
    step = 3 * _BLOCK_TRIS
    for lo in range(0, c, step):  # one iteration per block of triangles
        hi = min(lo + step, c)
        nb = n[:, lo:hi]
        proj_os[:, lo:hi] = _project(np.repeat(os_n[:, lo // 3:hi // 3], 3, axis=1), nb)
        proj_ot[:, lo:hi] = _project(np.repeat(ot_n[:, lo // 3:hi // 3], 3, axis=1), nb)
        angle[lo:hi] = _corner_angles(p[:, lo:hi], nb)
    return proj_os, proj_ot, angle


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

    # Step 3: per-triangle frames, component-first from here on (see _dot3).
    p_t = np.ascontiguousarray(p.T)
    n_t = np.ascontiguousarray(nrm.T)
    os_n, ot_n, orient_t, gwa_t = _triangle_frames(p_t, np.ascontiguousarray(uv.T))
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
        comp_group, gwa_group, ordered = _replay_gwa_groups(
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
    proj_os, proj_ot, angle = _corner_terms(os_n, ot_n, p_t, n_t)
    contrib_w = np.where(gwa_corner, np.float32(0.0), angle).astype(np.float64)

    tangent = np.zeros((3, c), dtype=np.float32)
    valid = np.zeros(c, dtype=bool)
    split = 0
    acc_idx = np.flatnonzero(assigned)
    if acc_idx.size:
        gsort = acc_idx[stable_argsort(group[acc_idx], c)]
        gl = group[gsort]
        newg = np.empty(gsort.size, dtype=bool)
        newg[0] = True
        newg[1:] = gl[1:] != gl[:-1]
        gstart = np.flatnonzero(newg)
        gsize = np.diff(np.append(gstart, gsort.size))
        gid = np.cumsum(newg) - 1
        corner_gid = np.full(c, -1, dtype=np.int64)
        corner_gid[gsort] = gid
        # Group members made contiguous once; every per-group pass below reads these.
        os_s = proj_os[:, gsort]
        ot_s = proj_ot[:, gsort]
        w_s = contrib_w[gsort]
        # A group's sum (every member in its sub-group) serves all corners without exclusions.
        gsum = np.add.reduceat(os_s * w_s, gstart, axis=1)
        gsum += 0.0  # the reference sums onto (0, 0, 0): an all -0 sum is +0
        g_tan, g_ok = _normalize_sum(gsum)
        # Gather per corner (from the small per-group table) rather than scatter per member.
        tangent = g_tan[:, corner_gid]
        valid = assigned & g_ok[corner_gid]
        # Exclusions: pairs (f, t) of one group, neither GWA, with cosine <= threshold; each
        # such f gets its own sum, the group's minus the excluded members' contributions.
        excl_f, excl_t = _excluded_pairs(gstart, gsize, os_s, ot_s, ~gwa_corner[gsort], thr)
        if excl_f.size:
            f_pos, f_inv = np.unique(excl_f, return_inverse=True)
            f_ids = gsort[f_pos]
            wt = w_s[excl_t]
            sub = np.stack([np.bincount(f_inv, weights=os_s[k, excl_t] * wt,
                                        minlength=f_ids.size) for k in range(3)])
            f_tan, f_ok = _normalize_sum(gsum[:, corner_gid[f_ids]] - sub)
            tangent[:, f_ids] = f_tan
            valid[f_ids] = f_ok
            split = int(f_ids.size)

    # Degenerate triangles: copy from the first non-degenerate corner with the same vertex id.
    deg_c = np.flatnonzero(~good_corner)
    if deg_c.size:
        good_idx = np.flatnonzero(good_corner)
        first_good = np.full(n_ids, -1, dtype=np.int64)
        # Reverse assignment so the smallest corner index wins.
        first_good[ids[good_idx[::-1]]] = good_idx[::-1]
        src = first_good[ids[deg_c]]
        has = src >= 0
        tangent[:, deg_c[has]] = tangent[:, src[has]]
        orient_out[deg_c[has]] = orient_out[src[has]]
        valid[deg_c[has]] = valid[src[has]]
        valid[deg_c[~has]] = False
        orient_out[deg_c[~has]] = False

    tangent[:, ~valid] = np.array([[1.0], [0.0], [0.0]], dtype=np.float32)
    orient_out[~valid] = False
    return MikkResult(
        tangent=np.ascontiguousarray(tangent.T),
        orient=orient_out,
        valid=valid,
        degenerate_triangles=int(deg.sum()),
        group_with_any_triangles=int(gwa_t.sum()),
        groups=n_groups,
        ordered_groups=int(ordered),
        split_corners=split,
    )


def _normalize_sum(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference normalize-if-nonzero of a float64 (3, N) sum: (unit float32 (3, N), nonzero).

    The zero test is on the float32 value, as the reference accumulates in float32.
    """
    v32 = v.astype(np.float32)
    nz = (np.abs(v32[0]) > FLT_MIN) | (np.abs(v32[1]) > FLT_MIN) | (np.abs(v32[2]) > FLT_MIN)
    length = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (v / np.where(nz, length, 1.0)).astype(np.float32)
    out[:, ~nz] = 0.0
    return out, nz


def _excluded_pairs(gstart, gsize, os_s, ot_s, member_ok, thr):
    """Sub-group exclusions: (f, t) pairs of one group that fail the angular test.

    Arrays are in group order: group g is positions gstart[g] .. gstart[g] + gsize[g] of the
    (3, N) projected vOs/vOt ``os_s``/``ot_s``; ``member_ok`` marks non-GWA members. Returns
    positions (f, t) in that order. Only pairs of distinct non-GWA members in groups of two
    or more can fail, and only in groups whose members are not provably within the threshold
    of each other (_antipodal_free, _cone_safe): at the default 180 degree threshold a pair
    fails only when its vectors are antiparallel to float32 rounding, so almost every group
    is skipped without evaluating its pairs. The rest are bucketed by size: each size up to
    _BUCKET_MAX is one dense (groups, k, k) float32 evaluation; larger groups enumerate their
    k * k pairs in bounded chunks. Dots use the reference's operation order, and are
    symmetric, so the decision is the reference's bit for bit.
    """
    empty = np.zeros(0, dtype=np.int64)
    cand = np.add.reduceat(member_ok.astype(np.int64), gstart) >= 2
    if cand.any():
        safe = _antipodal_free if thr <= _ANTIPODAL_THR else _cone_safe
        cand &= ~(safe(os_s, gstart, gsize, member_ok, thr)
                  & safe(ot_s, gstart, gsize, member_ok, thr))
    out_f, out_t = [], []
    sizes = np.unique(gsize[cand])
    for k in sizes[sizes <= _BUCKET_MAX].tolist():
        gs = np.flatnonzero(cand & (gsize == k))
        idx = gstart[gs][:, None] + np.arange(k)  # (G, k) positions
        ok = member_ok[idx]
        a_s = os_s[:, idx]  # (3, G, k)
        a_t = ot_s[:, idx]
        cs = _dot3(a_s[:, :, :, None], a_s[:, :, None, :])
        ct = _dot3(a_t[:, :, :, None], a_t[:, :, None, :])
        bad = (~((cs > thr) & (ct > thr)) & ok[:, :, None] & ok[:, None, :]
               & ~np.eye(k, dtype=bool))
        if bad.any():
            g_i, i, j = np.nonzero(bad)
            out_f.append(idx[g_i, i])
            out_t.append(idx[g_i, j])
    big = np.flatnonzero(cand & (gsize > _BUCKET_MAX))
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
            pf = base + off // kr
            pt = base + off % kr
            m = member_ok[pf] & member_ok[pt] & (pf != pt)
            pf, pt = pf[m], pt[m]
            bad = ~((_dot3(os_s[:, pf], os_s[:, pt]) > thr)
                    & (_dot3(ot_s[:, pf], ot_s[:, pt]) > thr))
            if bad.any():
                out_f.append(pf[bad])
                out_t.append(pt[bad])
    if not out_f:
        return empty, empty
    return np.concatenate(out_f), np.concatenate(out_t)


_CONE_TOL = 1e-5  # length tolerance of members, and the margin for float32 rounding
_ANTIPODAL_THR = -0.999  # thresholds at or below this cosine use _antipodal_free


def _antipodal_free(field: np.ndarray, gstart: np.ndarray, gsize: np.ndarray,
                    member_ok: np.ndarray, thr: np.float32) -> np.ndarray:
    """Per group: True when no two non-GWA members can have a float32 cosine <= thr, for
    thr <= _ANTIPODAL_THR (the default 180 degree threshold has thr = -1).

    Why it is sound: such a pair needs |a|, |b| >= 0.998 (every member is checked to have
    |a|^2 <= 1.002) and a + b within 0.07 of zero. Some component k of a has |a_k| >= 0.576,
    so the group would hold values >= 0.5 and <= -0.5 in component k. A group where no
    component spans [-0.5, 0.5] is therefore safe. NaN members fail every comparison and are
    not safe. Six min/max reductions, no per-pair work. ``gsize`` and ``member_ok`` are unused
    (the signature is _cone_safe's): counting GWA members too only makes a group less safe.
    """
    with np.errstate(invalid="ignore", over="ignore"):
        lo = np.minimum.reduceat(field, gstart, axis=1)
        hi = np.maximum.reduceat(field, gstart, axis=1)
        short = np.maximum.reduceat(_dot3(field, field), gstart) <= np.float32(1.002)
    spans = (lo <= np.float32(-0.5)) & (hi >= np.float32(0.5))
    # A NaN anywhere in a group makes lo/hi NaN there: neither comparison holds, so force it.
    bad = np.isnan(lo) | np.isnan(hi)
    return short & ~(spans | bad).any(axis=0)


def _cone_safe(field: np.ndarray, gstart: np.ndarray, gsize: np.ndarray,
               member_ok: np.ndarray, thr: np.float32) -> np.ndarray:
    """Per group: True when no two of its non-GWA members can have a float32 cosine <= thr.

    Why it is sound: if every member a (|a| = 1 within _CONE_TOL) has cos(a, c) >= m > 0 for
    one unit axis c (here the members' normalised mean), any two members are at most
    2 acos(m) apart, so their true dot is at least |a||b| (2 m^2 - 1). Every float32 rounding
    on the way (the axis, the dots, the lengths) is a few 1e-7, well inside the _CONE_TOL
    margins taken at each step. Anything that breaks the premise (zero or NaN members, a
    spread wider than a hemisphere) is not safe and goes to the exact pairwise test.
    """
    tol = np.float32(_CONE_TOL)
    a = np.where(member_ok, field, np.float32(0.0))
    s = np.add.reduceat(a, gstart, axis=1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        axis = np.repeat(_normalize_nz(s), gsize, axis=1)
        d = np.where(member_ok, _dot3(a, axis), np.inf)
        dev = np.where(member_ok, np.abs(np.sqrt(_dot3(a, a)) - 1), np.float32(0.0))
        m = (np.minimum.reduceat(d, gstart).astype(np.float64) - _CONE_TOL) \
            / (1.0 + _CONE_TOL) ** 2
        cos_pair = 2.0 * m * m - 1.0
        low = np.where(cos_pair < 0, cos_pair * (1 + _CONE_TOL) ** 2,
                       cos_pair * (1 - _CONE_TOL) ** 2)
        return (m > 0) & (np.maximum.reduceat(dev, gstart) <= tol) & \
            (low - _CONE_TOL > float(thr))
