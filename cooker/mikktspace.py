"""MikkTSpace per-corner tangent frames: Morten Mikkelsen's reference algorithm, compiled.

Why exactly this: the renderer's normal maps were baked in MikkTSpace, and a normal map decodes
correctly only with the very tangent frame its baker used. So this module re-derives the
reference implementation (mikktspace.c, default angular threshold 180 degrees, i.e.
``fThresCos = cos(pi) = -1``) step by step, on triangles. It was written from reading the
reference; no code was copied.

Why compiled: the reference's structure (per triangle, then vertex grouping, then per-group
accumulation) is loops over small, data-dependent neighbourhoods, which whole-array numpy can
only reach through sorts and scatters. The kernels below are those loops, compiled by numba
(``cache=True``: a new process loads them from ``__pycache__`` beside this file, or from
``NUMBA_CACHE_DIR``, instead of compiling again; where no cache location is writable they are
compiled once per process). numba is imported with this module, and this module only by the
stage that generates tangents, so a cook that generates none, and the CLI's start-up, never
load it. Better data structures than the reference's on the same algorithm: a hash weld
instead of its quicksort weld, edge pairing within each vertex's own short list of edges,
union-find over arrays instead of linked lists.

Input/output (arrays in, arrays out, no hidden state):
    positions, normals (C, 3) float32 and uvs (C, 2) float32 for C = 3 * T *unwelded* corners,
    triangle t = rows 3t, 3t+1, 3t+2, in source order; or those attributes per source vertex
    with (C,) indices naming each corner's rows (the result is the same as for the gathered
    rows: every kernel reads a corner's values through its index, none is copied per corner).
    `generate` returns a `MikkResult` whose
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
no pairs; a group's sum is computed once and serves every corner with no exclusion, and a
corner with exclusions gets that sum minus the excluded members' terms.

Summation order: a group's sum runs in float64 over its members in corner order, in the order
numpy's ``add.reduceat`` adds (the first term, plus the pairwise sum of the rest, see
`_pairwise`), and an excluded corner's sum is the group's minus its excluded terms added in
corner order. That is the order this module's earlier whole-array implementation used, so its
cooked output is reproduced byte for byte; the reference itself sums in float32, which no
implementation that gives it float64 sums reproduces exactly (the oracle bounds hold either way).

Invariants: output ``tangent`` rows are unit length where ``valid`` and are projected onto
the plane of that corner's normal; rows where ``valid`` is False carry the reference's default
(1, 0, 0) with orient False, i.e. "MikkTSpace produced nothing here" (the caller substitutes
its fallback). No Python loop runs per triangle or corner; the only Python loop (step 5 with
GWA triangles) runs per group adjacent to a GWA triangle.

Memory: the working set is what bounds a cook's peak, so it is kept to about 40 bytes a corner
(it was 122), beyond the input's 32 a corner where the caller gathers it, or 8 (the index)
where the caller passes source vertices and corner indices. Corner and vertex indices are
int32 below 2^30 corners (int64 beyond, `_index_dtype`); edge keys are sorted one vertex's
bucket at a time; the union-find forest becomes the group array in place; step 6's projected
derivatives are made one group at a time into scratch of the largest group's size, never as
(C, 3) arrays; the corner angles overwrite their cosines; and each step's inputs are released
as soon as no later step reads them.

Known deviation: the reference's edge sort leaves its last run of equal minimum vertex index
unsorted by the second index (a loop-bound quirk), which can in rare meshes miss a neighbour
pair among the edges of one vertex; this module pairs those edges. Measured against the oracle
in tests/test_tangent_oracle.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.jit import jit

FLT_MIN = np.float32(np.finfo(np.float32).tiny)
DEFAULT_ANGULAR_THRESHOLD_DEG = 180.0
_ANTIPODAL_THR = -0.999  # thresholds at or below this cosine allow the per-group bound
_F0 = np.float32(0.0)
_F1 = np.float32(1.0)
_SHORT = np.float32(1.002)  # the per-group bound's length limit (see _antipodal_free)
_HALF = np.float32(0.5)
_SIGN_BIT = np.uint32(0x80000000)
_ABS_MASK = np.uint32(0x7FFFFFFF)
_INF_BITS = np.uint32(0x7F800000)
_HASH_SEED = np.uint64(0xCBF29CE484222325)
_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)  # 2^64 / golden ratio: spreads every input bit
_HASH_SHIFT = np.uint64(29)
_RECENT_LOG2 = 14  # slots of the weld's table of recent vertices (128 KiB)
_SMALL_SORT = 32  # edge lists up to this length are insertion-sorted in place
_PW_BLOCK = 128  # numpy's pairwise-summation block (PW_BLOCKSIZE)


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


def generate(positions: np.ndarray, normals: np.ndarray, uvs: np.ndarray,
             angular_threshold_deg: float = DEFAULT_ANGULAR_THRESHOLD_DEG,
             corners: np.ndarray | None = None,
             normal_corners: np.ndarray | None = None) -> MikkResult:
    """Reference MikkTSpace frames for unwelded triangle corners (see the module docstring).

    Corner i reads positions[corners[i]], uvs[corners[i]] and normals[normal_corners[i]]
    (`normal_corners` defaults to `corners`; `corners` to the rows themselves, one per
    corner). Why indices: the caller's corners are a triangle list into shared source
    vertices, and gathering its attributes per corner first cost 32 bytes a corner (96 MB for
    a 1M-triangle mesh), more than this module's own working set at its peak.
    """
    p = np.ascontiguousarray(positions, dtype=np.float32).reshape(-1, 3)
    nrm = np.ascontiguousarray(normals, dtype=np.float32).reshape(-1, 3)
    uv = np.ascontiguousarray(uvs, dtype=np.float32).reshape(-1, 2)
    v = p.shape[0]
    if uv.shape[0] != v or (normal_corners is None and nrm.shape[0] != v):
        raise ValueError("positions, uvs (and normals, unless normal_corners index them) must "
                         "have the same rows")
    pi = _corner_index(corners, v, v)
    ni = pi if normal_corners is None else _corner_index(normal_corners, v, nrm.shape[0])
    if pi.shape[0] % 3 or ni.shape[0] != pi.shape[0]:
        raise ValueError("corners must be 3*T rows, and normal_corners as many")
    thr = _thres_cos(angular_threshold_deg)

    # Each step's inputs are dropped as soon as no later step reads them (`del`): the peak is
    # the largest set of per-corner arrays alive at once, not their sum.
    ids = _weld(p, nrm, uv, pi, ni)  # step 1
    deg = _degenerate(p, pi)  # step 2
    n_deg = int(deg.sum())
    os_n, ot_n, orient_t, gwa_t = _triangle_frames(p, uv, pi, deg)  # step 3
    lu, lv = _pair_edges(ids, deg)  # step 4: links between corners of one welded vertex
    if not n_deg:
        del ids  # only the degenerate copy (below) reads the weld again
    root = _components(lu, lv, orient_t, gwa_t, deg)  # step 5 without GWA triangles
    group, group_orient, ordered = _groups(root, orient_t, gwa_t, deg, lu, lv)
    del root, lu, lv
    # Step 6: per-corner angle weights, then sub-group sums of the projected derivatives.
    angle = _corner_cos(p, nrm, pi, ni)
    _arccos_in_place(angle)
    tangent, valid, orient, n_groups, split = _accumulate(
        group, group_orient, os_n, ot_n, nrm, ni, angle, gwa_t, thr, thr <= _ANTIPODAL_THR)
    del group, group_orient, os_n, ot_n, angle
    if n_deg:
        _copy_degenerate(ids, deg, tangent, orient, valid)
    return MikkResult(tangent=tangent, orient=orient, valid=valid,
                      degenerate_triangles=n_deg,
                      group_with_any_triangles=int(gwa_t.sum()), groups=int(n_groups),
                      ordered_groups=int(ordered), split_corners=int(split))


def _corner_index(index: np.ndarray | None, rows: int, limit: int) -> np.ndarray:
    """(C,) row per corner: `index` checked to lie in [0, limit) (the kernels read through it
    unchecked), or 0 .. rows - 1 where None. int32 indices stay int32: a widened copy, 8
    bytes a corner, would be alive under every step up to the accumulation, this module's
    peak; other dtypes become int64."""
    if index is None:
        return np.arange(rows, dtype=np.int64)
    index = np.asarray(index)
    keep = index.dtype if index.dtype in (np.int32, np.int64) else np.int64
    out = np.ascontiguousarray(index, dtype=keep).reshape(-1)
    if out.size and (int(out.min()) < 0 or int(out.max()) >= limit):
        raise ValueError("a corner index is out of range")
    return out


def _index_dtype(c: int) -> type[np.signedinteger]:
    """The dtype of corner and vertex indices for c corners: int32, half the memory of int64,
    where every index and every sum of two (n_comp + corner in `_replay_gwa_groups`) fits."""
    return np.int32 if c < 1 << 30 else np.int64


def _arccos_in_place(cos: np.ndarray) -> None:
    """cos (C,) float32 becomes the angle, arccos in float64 rounded to float32, a block at a
    time (no whole-mesh float64 copy). numpy's arccos, as before compilation: libm's and numpy's
    may differ in the last bit, and the weight's float64 bits reach the output."""
    block = 1 << 16
    for lo in range(0, cos.size, block):
        cos[lo:lo + block] = np.arccos(cos[lo:lo + block].astype(np.float64))


def _groups(root: np.ndarray, orient_t: np.ndarray, gwa_t: np.ndarray, deg: np.ndarray,
            lu: np.ndarray, lv: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Step 5: (group (C,) with -1 unassigned, each group id's orientation, groups replayed).

    Without GWA triangles a group is a base component, named by its smallest corner. With
    them, the base components are numbered compactly in creation order (their smallest
    corner) and `_replay_gwa_groups` merges them with the GWA corners as the reference does.
    """
    c = root.size
    orient_c = np.repeat(orient_t, 3)
    if not gwa_t.any():
        return root, orient_c, 0
    comp_seed = np.flatnonzero(root == np.arange(c, dtype=root.dtype))  # smallest corner each
    n_comp = comp_seed.size
    if n_comp == 0:
        return root, orient_c, 0
    gwa_c = np.repeat(gwa_t, 3)
    seeded = root >= 0
    relabel = np.full(c, -1, dtype=root.dtype)
    relabel[comp_seed] = np.arange(n_comp)
    comp = np.full(c, -1, dtype=root.dtype)
    comp[seeded] = relabel[root[seeded]]
    del relabel
    comp_orient = orient_c[comp_seed]
    del orient_c
    comp_group, gwa_group, ordered = _replay_gwa_groups(
        comp, n_comp, comp_orient, comp_seed, gwa_c & ~np.repeat(deg, 3), lu, lv)
    group = np.full(c, -1, dtype=root.dtype)
    group[seeded] = comp_group[comp[seeded]]
    group[gwa_c] = gwa_group[gwa_c]
    return group, comp_orient, ordered


# ---- Step 1: weld --------------------------------------------------------------------------


@jit
def _key(pb, nb, ub, rp, rn, k):
    """Word k of a corner's weld key: the bits of its k-th float (position and uv of row rp,
    normal of row rn), with -0.0 folded into +0.0."""
    if k < 3:
        b = pb[rp, k]
    elif k < 6:
        b = nb[rn, k - 3]
    else:
        b = ub[rp, k - 6]
    return np.uint32(0) if b == _SIGN_BIT else b


@jit
def _mix(h, b):
    h = (h ^ np.uint64(b)) * _HASH_MUL
    return h ^ (h >> _HASH_SHIFT)


@jit
def _hash_key(pb, nb, ub, rp, rn):
    """(hash, has NaN) of a corner's weld key (rows rp, rn as in `_key`)."""
    h = _HASH_SEED
    nan = False
    for k in range(8):
        b = _key(pb, nb, ub, rp, rn, k)
        nan |= (b & _ABS_MASK) > _INF_BITS
        h = _mix(h, b)
    return h, nan


@jit
def _hash_words(words):
    """The hash of a stored key (the same as `_hash_key` of the corner it came from)."""
    h = _HASH_SEED
    for k in range(8):
        h = _mix(h, words[k])
    return h


@jit
def _same_key(vkey, u, pb, nb, ub, rp, rn):
    """Vertex u's stored key equals a corner's (rows rp, rn as in `_key`)."""
    for k in range(8):
        if vkey[u, k] != _key(pb, nb, ub, rp, rn, k):
            return False
    return True


@jit
def _probe(table, log2, h):
    """First slot of hash h in a table of 2^log2 slots (its high bits are the best mixed)."""
    return np.int64(h >> np.uint64(64 - log2))


def _weld(p: np.ndarray, n: np.ndarray, uv: np.ndarray, pi: np.ndarray, ni: np.ndarray
          ) -> np.ndarray:
    """(C,) vertex id per corner (`_index_dtype`): equal iff position, normal and uv compare
    equal (corner i's are p[pi[i]], n[ni[i]], uv[pi[i]]).

    The reference's float compare, on bits: -0.0 is folded into +0.0 (so the two are one
    value), and a corner with any NaN is never equal to another (it gets an id of its own,
    past the others). Ids count from 0 in order of first appearance.
    """
    ids = np.empty(pi.shape[0], _index_dtype(pi.shape[0]))
    _weld_bits(p.view(np.uint32), n.view(np.uint32), uv.view(np.uint32), pi, ni, ids)
    return ids


@jit
def _lookup(table, mask, s, h, pb, nb, ub, rp, rn, vkey):
    """(vertex id of a corner's key (rows rp, rn as in `_key`) or -1, the slot where the probe
    stopped), probing from slot s of a table of `_weld_bits`' layout."""
    high = np.uint64(0xFFFFFFFF00000000)
    while table[s] != 0:
        e = table[s]
        if (e & high) == (h & high):
            u = np.int64(e & ~high) - 1
            if _same_key(vkey, u, pb, nb, ub, rp, rn):
                return u, s
        s = (s + 1) & mask
    return -1, s


@jit
def _weld_bits(pb, nb, ub, pi, ni, ids):
    """`_weld` on the floats' bits, into ids: an open-addressing table (linear probing) whose
    slots hold a vertex's hash in the high 32 bits and its id + 1 in the low 32 (0: empty), so
    a probe reads one word; kept at most half full (doubled past that).

    The whole table is too large for the cache, and each probe there is a cache miss. But a
    mesh's corners of one vertex usually lie near each other in corner order, so a small
    direct-mapped table of recently seen vertices (`_RECENT_LOG2` slots, indexed by the
    hash's low bits) answers most look-ups first; only its misses probe the whole table.

    Each vertex keeps a copy of its key (32 bytes a vertex, one cache line's half per
    comparison): reading the key back from its first corner instead (three arrays) saved
    that memory but made the weld 1.2x slower, and the weld's working set is below step 6's.
    """
    c = pi.shape[0]
    vkey = np.empty((c, 8), np.uint32)  # per vertex id: its key (pages touched as filled)
    log2 = 10
    while (2 << log2) < c:
        log2 += 1
    table = np.zeros(1 << log2, np.uint64)
    recent = np.zeros(1 << _RECENT_LOG2, np.uint64)
    recent_mask = np.uint64(recent.size - 1)
    high = np.uint64(0xFFFFFFFF00000000)
    n_v = 0
    nan_rows = 0
    for i in range(c):
        rp, rn = pi[i], ni[i]
        h, nan = _hash_key(pb, nb, ub, rp, rn)
        if nan:
            ids[i] = -1
            nan_rows += 1
            continue
        r = np.int64(h & recent_mask)
        e = recent[r]
        if e != 0 and (e & high) == (h & high):
            u = np.int64(e & ~high) - 1
            if _same_key(vkey, u, pb, nb, ub, rp, rn):
                ids[i] = u
                continue
        u, s = _lookup(table, table.size - 1, _probe(table, log2, h), h, pb, nb, ub, rp, rn,
                       vkey)
        if u < 0:
            u = n_v
            for k in range(8):
                vkey[u, k] = _key(pb, nb, ub, rp, rn, k)
            table[s] = (h & high) | np.uint64(u + 1)
            n_v += 1
            if 2 * n_v > table.size:
                log2 += 1
                table = _rehash(vkey, n_v, log2)
        recent[r] = (h & high) | np.uint64(u + 1)
        ids[i] = u
    if nan_rows:
        for i in range(c):
            if ids[i] < 0:
                ids[i] = n_v
                n_v += 1


@jit
def _rehash(vkey, n_v, log2):
    """A table of 2^log2 slots holding vertices 0 .. n_v - 1 (hashes recomputed)."""
    table = np.zeros(1 << log2, np.uint64)
    high = np.uint64(0xFFFFFFFF00000000)
    mask = table.size - 1
    for u in range(n_v):
        h = _hash_words(vkey[u])
        s = _probe(table, log2, h)
        while table[s] != 0:
            s = (s + 1) & mask
        table[s] = (h & high) | np.uint64(u + 1)
    return table


# ---- Steps 2 and 3: per triangle -----------------------------------------------------------


@jit
def _degenerate(p, pi):
    """(T,) bool: two corners of the triangle have equal positions (float compare)."""
    t_count = pi.shape[0] // 3
    deg = np.zeros(t_count, np.bool_)
    for t in range(t_count):
        a, b, c = pi[3 * t], pi[3 * t + 1], pi[3 * t + 2]
        deg[t] = ((p[a, 0] == p[b, 0] and p[a, 1] == p[b, 1] and p[a, 2] == p[b, 2])
                  or (p[a, 0] == p[c, 0] and p[a, 1] == p[c, 1] and p[a, 2] == p[c, 2])
                  or (p[b, 0] == p[c, 0] and p[b, 1] == p[c, 1] and p[b, 2] == p[c, 2]))
    return deg


@jit
def _triangle_frames(p, uv, pi, deg):
    """Step 3: (vOs (T, 3), vOt (T, 3), orient (T,), gwa (T,)) in the reference's float32
    arithmetic and operation order; gwa is False on degenerate triangles."""
    t_count = pi.shape[0] // 3
    os_n = np.empty((t_count, 3), np.float32)
    ot_n = np.empty((t_count, 3), np.float32)
    orient = np.empty(t_count, np.bool_)
    gwa = np.empty(t_count, np.bool_)
    v_os = np.empty(3, np.float32)
    v_ot = np.empty(3, np.float32)
    for t in range(t_count):
        i0, i1, i2 = pi[3 * t], pi[3 * t + 1], pi[3 * t + 2]
        t21x = uv[i1, 0] - uv[i0, 0]
        t21y = uv[i1, 1] - uv[i0, 1]
        t31x = uv[i2, 0] - uv[i0, 0]
        t31y = uv[i2, 1] - uv[i0, 1]
        for k in range(3):
            d1 = p[i1, k] - p[i0, k]
            d2 = p[i2, k] - p[i0, k]
            v_os[k] = t31y * d1 - t21y * d2
            v_ot[k] = (-t31x) * d1 + t21x * d2
        area = t21x * t31y - t21y * t31x
        orient[t] = area > _F0
        nz_area = abs(area) > FLT_MIN
        len_os = np.sqrt(v_os[0] * v_os[0] + v_os[1] * v_os[1] + v_os[2] * v_os[2])
        len_ot = np.sqrt(v_ot[0] * v_ot[0] + v_ot[1] * v_ot[1] + v_ot[2] * v_ot[2])
        f_s = _F1 if area > _F0 else -_F1
        sc_s = f_s / len_os if nz_area and len_os > FLT_MIN else _F0
        sc_t = f_s / len_ot if nz_area and len_ot > FLT_MIN else _F0
        mag_s = len_os / abs(area) if nz_area else _F0
        mag_t = len_ot / abs(area) if nz_area else _F0
        for k in range(3):
            os_n[t, k] = v_os[k] * sc_s
            ot_n[t, k] = v_ot[k] * sc_t
        good = nz_area and mag_s > FLT_MIN and mag_t > FLT_MIN
        gwa[t] = not good and not deg[t]
    return os_n, ot_n, orient, gwa


# ---- Step 4: neighbours --------------------------------------------------------------------


@jit
def _sort_small(keys, lo, hi):
    """Sort keys[lo:hi] ascending in place: insertion sort when short, numpy's otherwise."""
    if hi - lo > _SMALL_SORT:
        keys[lo:hi].sort()
        return
    for i in range(lo + 1, hi):
        x = keys[i]
        j = i - 1
        while j >= lo and keys[j] > x:
            keys[j + 1] = keys[j]
            j -= 1
        keys[j + 1] = x


@jit
def _edge_lists(ids, deg):
    """Edge uses of non-degenerate triangles bucketed by their smaller vertex id.

    Returns (start (V + 1,), use (E,)): bucket v = use[start[v]:start[v + 1]], the corners e
    whose edge e -> next(e) has min id v, in corner order.
    """
    c = ids.size
    n_v = 0
    for i in range(c):
        n_v = max(n_v, ids[i] + 1)
    start = np.zeros(n_v + 1, ids.dtype)
    for e in range(c):
        if not deg[e // 3]:
            nxt = e + 1 if e % 3 < 2 else e - 2
            start[min(ids[e], ids[nxt]) + 1] += 1
    for v in range(n_v):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    use = np.empty(start[n_v], ids.dtype)
    for e in range(c):
        if not deg[e // 3]:
            nxt = e + 1 if e % 3 < 2 else e - 2
            lo = min(ids[e], ids[nxt])
            use[fill[lo]] = e
            fill[lo] += 1
    return start, use


@jit
def _pair_edges(ids, deg):
    """Step 4 as links: (lu, lv) corner pairs of one welded vertex joined by a paired edge.

    Within a bucket of `_edge_lists`, uses are ordered by (other id, direction, corner): the
    reference's pairing of the k-th reverse use of an edge (id a > id b) with its k-th forward
    use. Reverse use r and forward use f link r with next(f) and next(r) with f. Each bucket
    is sorted and paired in turn, in a scratch array of the largest bucket's size.
    """
    start, use = _edge_lists(ids, deg)
    m = use.size
    largest = 0
    for v in range(start.size - 1):
        largest = max(largest, start[v + 1] - start[v])
    keys = np.empty(largest, np.int64)
    lu = np.empty(m, ids.dtype)
    lv = np.empty(m, ids.dtype)
    n_links = 0
    for v in range(start.size - 1):
        lo, hi = start[v], start[v + 1]
        k = hi - lo
        for j in range(lo, hi):
            e = use[j]
            nxt = e + 1 if e % 3 < 2 else e - 2
            other = np.int64(max(ids[e], ids[nxt]))
            fwd = 1 if ids[e] < ids[nxt] else 0
            keys[j - lo] = (2 * other + fwd) * k + (j - lo)
        _sort_small(keys, 0, k)
        j = 0
        while j < k:  # one run per (other id): reverse uses first, then forward
            run = keys[j] // (2 * k)
            n_rev = 0
            while j + n_rev < k and keys[j + n_rev] // k == 2 * run:
                n_rev += 1
            n_fwd = 0
            while j + n_rev + n_fwd < k and keys[j + n_rev + n_fwd] // k == 2 * run + 1:
                n_fwd += 1
            for q in range(min(n_rev, n_fwd)):
                r = use[lo + keys[j + q] % k]
                f = use[lo + keys[j + n_rev + q] % k]
                lu[n_links] = r
                lv[n_links] = f + 1 if f % 3 < 2 else f - 2
                lu[n_links + 1] = r + 1 if r % 3 < 2 else r - 2
                lv[n_links + 1] = f
                n_links += 2
            j += n_rev + n_fwd
    return lu[:n_links], lv[:n_links]


# ---- Step 5: groups ------------------------------------------------------------------------


@jit
def _find(parent, x):
    while parent[x] != x:
        parent[x] = parent[parent[x]]  # path halving
        x = parent[x]
    return x


@jit
def _components(lu, lv, orient_t, gwa_t, deg):
    """(C,) of lu's dtype: per corner of a non-degenerate, non-GWA triangle, the smallest corner
    of its component under links of equal orientation; -1 elsewhere (the reference's base
    groups).

    The union-find forest becomes the result in place: every union hangs the larger root
    under the smaller and path halving only shortens paths, so parent[x] <= x throughout, and
    in ascending x each parent is already resolved to its root when x reads it. Corners of
    degenerate and GWA triangles are never linked (singletons no corner points to), so marking
    them -1 on the way disturbs no other corner's root.
    """
    c = 3 * orient_t.size
    parent = np.empty(c, lu.dtype)
    for x in range(c):
        parent[x] = x
    for i in range(lu.size):
        ta, tb = lu[i] // 3, lv[i] // 3
        if gwa_t[ta] or gwa_t[tb] or orient_t[ta] != orient_t[tb]:
            continue
        a, b = _find(parent, lu[i]), _find(parent, lv[i])
        if a < b:
            parent[b] = a
        elif b < a:
            parent[a] = b
    for x in range(c):
        t = x // 3
        parent[x] = -1 if deg[t] or gwa_t[t] else parent[parent[x]]
    return parent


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
    comp_group = np.arange(n_comp, dtype=comp.dtype)
    gwa_group = np.full(c_total, -1, dtype=comp.dtype)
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


# ---- Step 6: frames ------------------------------------------------------------------------


@jit
def _project(v0, v1, v2, n0, n1, n2, out, row):
    """Reference `vsub(v, vscale(vdot(n, v), n))` then normalize-if-nonzero, float32."""
    d = n0 * v0 + n1 * v1 + n2 * v2
    r0 = v0 - d * n0
    r1 = v1 - d * n1
    r2 = v2 - d * n2
    if abs(r0) > FLT_MIN or abs(r1) > FLT_MIN or abs(r2) > FLT_MIN:
        inv = _F1 / np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        r0, r1, r2 = r0 * inv, r1 * inv, r2 * inv
    out[row, 0] = r0
    out[row, 1] = r1
    out[row, 2] = r2


@jit
def _project_members(members, lo, hi, frame, n, ni, out):
    """out[j - lo] = the frame (vOs or vOt) of member j's triangle projected onto its corner
    normal and normalized, for the members of one group: step 6's per-corner fields, made
    one group at a time (never (C, 3) arrays) and the same bits as made all at once."""
    for j in range(lo, hi):
        m = members[j]
        t = m // 3
        r = ni[m]
        _project(frame[t, 0], frame[t, 1], frame[t, 2], n[r, 0], n[r, 1], n[r, 2], out, j - lo)


@jit
def _corner_cos(p, n, pi, ni):
    """Step 6's corner angles, as cosines (C,) float32: the corner's two edges projected onto
    its normal and normalized, dotted, clipped to [-1, 1] (NaN stays NaN)."""
    c = pi.shape[0]
    cos = np.empty(c, np.float32)
    edges = np.empty((2, 3), np.float32)
    for i in range(c):
        r = ni[i]
        n0, n1, n2 = n[r, 0], n[r, 1], n[r, 2]
        a = pi[i]
        prev = pi[i - 1 if i % 3 > 0 else i + 2]
        nxt = pi[i + 1 if i % 3 < 2 else i - 2]
        _project(p[prev, 0] - p[a, 0], p[prev, 1] - p[a, 1], p[prev, 2] - p[a, 2],
                 n0, n1, n2, edges, 0)
        _project(p[nxt, 0] - p[a, 0], p[nxt, 1] - p[a, 1], p[nxt, 2] - p[a, 2],
                 n0, n1, n2, edges, 1)
        x = edges[0, 0] * edges[1, 0] + edges[0, 1] * edges[1, 1] + edges[0, 2] * edges[1, 2]
        cos[i] = _F1 if x > _F1 else (-_F1 if x < -_F1 else x)
    return cos


@jit
def _pairwise_block(a, lo, n):
    """numpy's pairwise sum of a[lo:lo + n] for n <= _PW_BLOCK: sequential below 8 terms,
    else 8 accumulators combined as a tree, then the remainder."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - (n % 8):
        j = lo + i
        r0, r1, r2, r3 = r0 + a[j], r1 + a[j + 1], r2 + a[j + 2], r3 + a[j + 3]
        r4, r5, r6, r7 = r4 + a[j + 4], r5 + a[j + 5], r6 + a[j + 6], r7 + a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@jit
def _pairwise(a, lo, n):
    """Sum of a[lo:lo + n] in numpy's pairwise order, the order of ``np.add.reduceat``:
    above _PW_BLOCK terms, the sum of the halves split at a multiple of 8. The recursion runs
    on an explicit stack (numba's on-disk cache does not hold recursive functions)."""
    if n <= _PW_BLOCK:
        return _pairwise_block(a, lo, n)
    node_lo = np.empty(128, np.int64)
    node_n = np.empty(128, np.int64)
    node_state = np.zeros(128, np.int64)  # 0: left half next, 1: right half next, 2: add
    vals = np.empty(128, np.float64)
    node_lo[0], node_n[0] = lo, n
    sp, vp = 1, 0
    while sp:
        i = sp - 1
        m = node_n[i]
        if m <= _PW_BLOCK:
            vals[vp] = _pairwise_block(a, node_lo[i], m)
            vp += 1
            sp -= 1
            continue
        half = m // 2 - (m // 2) % 8
        if node_state[i] < 2:
            node_lo[sp] = node_lo[i] + (half if node_state[i] else 0)
            node_n[sp] = m - half if node_state[i] else half
            node_state[sp] = 0
            node_state[i] += 1
            sp += 1
        else:
            vals[vp - 2] = vals[vp - 2] + vals[vp - 1]
            vp -= 1
            sp -= 1
    return vals[0]


@jit
def _normalize_sum(s0, s1, s2, tangent, row):
    """Reference normalize-if-nonzero of a float64 sum into tangent[row] (float32); the zero
    test is on the float32 value, as the reference accumulates in float32. True if nonzero."""
    nz = (abs(np.float32(s0)) > FLT_MIN or abs(np.float32(s1)) > FLT_MIN
          or abs(np.float32(s2)) > FLT_MIN)
    if nz:
        length = np.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
        tangent[row, 0] = s0 / length
        tangent[row, 1] = s1 / length
        tangent[row, 2] = s2 / length
    return nz


@jit
def _antipodal_free(field, ok, size):
    """True when no two of one group's fields field[:size] flagged ok[:size] can have a float32
    cosine <= thr, for thr <= _ANTIPODAL_THR (the default 180 degree threshold has thr = -1).

    Why it is sound: such a pair needs |a|, |b| >= 0.998 (every member is checked to have
    |a|^2 <= 1.002) and |a + b| <= 0.078. Then for the components of a at or above 0.5 in
    magnitude (there is one, |a|^2 >= 0.996), b must stay within 0.078 of their negation;
    a component of b not reaching 0.5 in magnitude needs a deviation |a_k| - 0.5, and the
    deviations that length allows (0.078 in all) fall short of that for every split of a's
    length into components. So some component holds values >= 0.5 and <= -0.5 in the group,
    and a group where none does is safe. NaN members fail every comparison: not safe.
    """
    lo0 = lo1 = lo2 = np.float32(np.inf)
    hi0 = hi1 = hi2 = np.float32(-np.inf)
    for m in range(size):
        if not ok[m]:
            continue
        a0, a1, a2 = field[m, 0], field[m, 1], field[m, 2]
        if not (a0 * a0 + a1 * a1 + a2 * a2 <= _SHORT):  # also catches NaN
            return False
        lo0, lo1, lo2 = min(lo0, a0), min(lo1, a1), min(lo2, a2)
        hi0, hi1, hi2 = max(hi0, a0), max(hi1, a1), max(hi2, a2)
    return not ((lo0 <= -_HALF and hi0 >= _HALF) or (lo1 <= -_HALF and hi1 >= _HALF)
                or (lo2 <= -_HALF and hi2 >= _HALF))


@jit
def _group_members(group):
    """Assigned corners grouped: (start (G + 1,), members) with members ascending per group.

    A counting sort whose counts sit two slots up, so that start[g + 1] serves as group g's
    fill cursor and ends as its end: no second array of cursors.
    """
    c = group.size
    n_slots = 0
    for i in range(c):
        n_slots = max(n_slots, group[i] + 1)
    start = np.zeros(n_slots + 2, group.dtype)
    for i in range(c):
        if group[i] >= 0:
            start[group[i] + 2] += 1
    for g in range(n_slots):
        start[g + 2] += start[g + 1]
    members = np.empty(start[n_slots + 1], group.dtype)
    for i in range(c):
        g = group[i]
        if g >= 0:
            members[start[g + 1]] = i
            start[g + 1] += 1
    return start[:n_slots + 1], members


@jit
def _exclusions(members, lo, proj_os, proj_ot, angle, ok, size, thr, sums, tangent, valid):
    """Corners of one group with a member outside their angular sub-group: each gets the
    group's sum (sums[0]) minus the excluded members' terms, added in corner order. Pairs of
    distinct `ok` (non-GWA) members are tested with the reference's float32 dots; the test is
    symmetric, so the decision is the reference's bit for bit. Returns how many corners.

    proj_os, proj_ot, ok: the group's members' fields and flags, by position in the group
    (members[lo + j] is member j); angle, tangent and valid: per corner."""
    split = 0
    for jf in range(size):
        if not ok[jf]:
            continue
        sub0, sub1, sub2 = 0.0, 0.0, 0.0
        hit = False
        for jt in range(size):
            if jt == jf or not ok[jt]:
                continue
            cs = (proj_os[jf, 0] * proj_os[jt, 0] + proj_os[jf, 1] * proj_os[jt, 1]
                  + proj_os[jf, 2] * proj_os[jt, 2])
            ct = (proj_ot[jf, 0] * proj_ot[jt, 0] + proj_ot[jf, 1] * proj_ot[jt, 1]
                  + proj_ot[jf, 2] * proj_ot[jt, 2])
            if not (cs > thr and ct > thr):
                hit = True
                w = np.float64(angle[members[lo + jt]])  # jt is ok: its weight is its angle
                sub0 += np.float64(proj_os[jt, 0]) * w
                sub1 += np.float64(proj_os[jt, 1]) * w
                sub2 += np.float64(proj_os[jt, 2]) * w
        if hit:
            f = members[lo + jf]
            valid[f] = _normalize_sum(sums[0, 0] - sub0, sums[1, 0] - sub1, sums[2, 0] - sub2,
                                      tangent, f)
            if not valid[f]:
                tangent[f, 0], tangent[f, 1], tangent[f, 2] = _F0, _F0, _F0
            split += 1
    return split


@jit
def _accumulate(group, group_orient, os_n, ot_n, nrm, ni, angle, gwa_t, thr, bounded):
    """Step 6 per group: (tangent (C, 3), valid, orient, groups, corners split).

    A member's term is its triangle's vOs projected onto its normal and normalized
    (`_project_members`, into scratch of the largest group's size) times its angle (zero for
    GWA corners), in float64. The group's sum (numpy reduceat order: the first term plus the
    pairwise sum of the rest, then + 0.0 so an all -0 sum is +0) serves every corner with no
    exclusion; `_exclusions` handles the rest, skipped where `bounded` (thr <= _ANTIPODAL_THR)
    and `_antipodal_free` holds for both fields. Unassigned and zero-sum corners get
    (1, 0, 0), orient False.
    """
    c = group.size
    tangent = np.empty((c, 3), np.float32)  # valid rows written per group, the rest below
    valid = np.zeros(c, np.bool_)
    orient = np.zeros(c, np.bool_)
    start, members = _group_members(group)
    largest = 0
    for g in range(start.size - 1):
        largest = max(largest, start[g + 1] - start[g])
    proj_os = np.empty((largest, 3), np.float32)  # one group's fields, flags and terms
    proj_ot = np.empty((largest, 3), np.float32)
    ok = np.empty(largest, np.bool_)
    terms = np.empty((3, largest), np.float64)
    sums = np.empty((3, 1), np.float64)
    n_groups = 0
    split = 0
    for g in range(start.size - 1):
        lo, hi = start[g], start[g + 1]
        if hi == lo:
            continue
        n_groups += 1
        size = hi - lo
        _project_members(members, lo, hi, os_n, nrm, ni, proj_os)
        n_ok = 0
        for j in range(size):
            m = members[lo + j]
            ok[j] = not gwa_t[m // 3]
            n_ok += ok[j]
            w = np.float64(angle[m]) if ok[j] else 0.0
            for k in range(3):
                terms[k, j] = np.float64(proj_os[j, k]) * w
        for k in range(3):
            sums[k, 0] = terms[k, 0] + _pairwise(terms[k], 1, size - 1) + 0.0
        row = members[lo]
        nz = _normalize_sum(sums[0, 0], sums[1, 0], sums[2, 0], tangent, row)
        for j in range(lo, hi):
            m = members[j]
            valid[m] = nz
            if nz:
                tangent[m, 0], tangent[m, 1], tangent[m, 2] = (
                    tangent[row, 0], tangent[row, 1], tangent[row, 2])
        if n_ok < 2:
            continue
        _project_members(members, lo, hi, ot_n, nrm, ni, proj_ot)
        if bounded and _antipodal_free(proj_os, ok, size) and _antipodal_free(proj_ot, ok, size):
            continue
        split += _exclusions(members, lo, proj_os, proj_ot, angle, ok, size, thr, sums, tangent,
                             valid)
    for i in range(c):
        if not valid[i]:
            tangent[i, 0], tangent[i, 1], tangent[i, 2] = _F1, _F0, _F0
            orient[i] = False
        elif group[i] >= 0:
            orient[i] = group_orient[group[i]]
    return tangent, valid, orient, n_groups, split


@jit
def _copy_degenerate(ids, deg, tangent, orient, valid):
    """Corners of degenerate triangles take the frame of the first non-degenerate corner with
    the same vertex id, or the reference's default (1, 0, 0), orient False, invalid."""
    n_v = 0
    for i in range(ids.size):
        n_v = max(n_v, ids[i] + 1)
    first_good = np.full(n_v, -1, ids.dtype)
    for i in range(ids.size):
        if not deg[i // 3] and first_good[ids[i]] < 0:
            first_good[ids[i]] = i
    for i in range(ids.size):
        if not deg[i // 3]:
            continue
        s = first_good[ids[i]]
        if s >= 0:
            for k in range(3):
                tangent[i, k] = tangent[s, k]
            orient[i] = orient[s]
            valid[i] = valid[s]
        else:
            tangent[i, 0], tangent[i, 1], tangent[i, 2] = _F1, _F0, _F0
            orient[i] = False
            valid[i] = False

