"""Geometry sharing: BLAS memory and build time follow the distinct geometry, not the placed.

Why a stage: exporters duplicate geometry (the same bolt as 300 meshes) and a level places
many assets that share parts. Without this stage every mesh gets its own BLAS. Two steps, both
deciding which BLAS group serves each group (`compile.Sharing`), before compile builds the
geometry and TLAS tables from that decision:

* content dedup (on by default): groups whose live meshes are bit-identical (vertex bytes,
  local index bytes and material, mesh by mesh) share the first such group's BLAS; found by a
  digest per mesh, grouped exactly by `group_rows`, then confirmed byte for byte, so a digest
  collision can never merge different meshes;
* baked-instance recovery (off by default, `cooker.instance_recovery`): groups that are another
  group under a rigid, uniformly scaled or mirrored transform become TLAS instances of it.
Mesh rows, vertices and indices stay in the file as they are (every mesh keeps its own record
and its instances); only the groups without a BLAS of their own lose their geometry rows.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from runtime import format as fmt

from .compile import Sharing
from .group_rows import group_rows
from .instance_recovery import recover_instances

DEFAULT_TOLERANCE = 1e-5
"""`--recover-instances on`: vertices within 1e-5 of the copy's bounding-box diagonal (the
float32 noise of a copy baked up to ~50 diagonals from its origin stays below it)."""


@dataclass(frozen=True)
class ShareOptions:
    dedup: bool = True
    """Bit-identical groups share one BLAS."""
    recover: float | None = None
    """None: no recovery; 0.0: exact (float32-rounded transformed positions equal the copy's);
    > 0: vertex tolerance as a fraction of the copy's bounding-box diagonal."""

    def canonical(self) -> dict[str, object]:
        """Recovery changes the output whenever it is on, so the file records it; dedup is
        recorded by the cook only where it merged something (see `cook.cook`)."""
        if self.recover is None:
            return {}
        return {"recover_instances": "exact" if self.recover == 0.0 else self.recover}


def parse_recover(text: str) -> float | None:
    """`--recover-instances`: off (None), exact (0.0), on (the default tolerance) or a
    tolerance >= 0 as a fraction of the diagonal; ValueError otherwise."""
    word = text.strip().lower()
    if word == "off":
        return None
    if word == "exact":
        return 0.0
    if word == "on":
        return DEFAULT_TOLERANCE
    value = float(word)
    if not np.isfinite(value) or value < 0.0:
        raise ValueError(f"tolerance {text!r} must be a finite number >= 0")
    return value


@dataclass
class ShareStats:
    """What sharing merged; lands in the file's metadata and in `inspect --json`."""

    dedup_groups_merged: int = 0
    dedup_bytes_saved: int = 0
    """Vertex and index bytes of merged groups that no BLAS build reads any more."""
    recovered_instances: int = 0
    """Groups drawn as a transformed instance of another group."""
    recovered_bytes_saved: int = 0
    recovery_candidates: int = 0
    """Candidate pairs that reached full verification."""
    max_recovered_deviation: float = 0.0
    """Largest accepted vertex deviation, as a fraction of the copy's diagonal."""


def share_groups(meshes: np.ndarray, n_groups: int, vertices: np.ndarray, indices: np.ndarray,
                 free_tangent: np.ndarray, options: ShareOptions
                 ) -> tuple[Sharing | None, ShareStats]:
    """Which group serves each group's BLAS, and under which transform (None: each its own).

    `free_tangent` (mesh rows,) marks meshes whose tangents are the fallback basis (no normal
    map needs them), which recovery does not compare.
    """
    stats = ShareStats()
    canonical = np.arange(n_groups, dtype=np.int64)
    transform = np.tile(np.eye(4), (n_groups, 1, 1))
    live = (meshes["flags"] & fmt.MeshFlags.DEGENERATE) == 0
    has_geometry = np.bincount(meshes["group_id"][live].astype(np.int64),
                               minlength=n_groups) > 0
    if options.dedup:
        canonical = _exact_duplicates(meshes, live, has_geometry, vertices, indices)
    merged = canonical != np.arange(n_groups)
    stats.dedup_groups_merged = int(np.count_nonzero(merged))
    stats.dedup_bytes_saved = _group_bytes(meshes, live, merged)
    if options.recover is not None:
        rec = recover_instances(vertices, indices, meshes, has_geometry & ~merged, free_tangent,
                                options.recover)
        recovered = rec.canonical != np.arange(n_groups)
        # A bit-identical duplicate of a recovered group follows it (its transform is the same).
        transform = rec.transform[canonical]
        canonical = rec.canonical[canonical]
        stats.recovered_instances = int(np.count_nonzero(recovered))
        stats.recovered_bytes_saved = _group_bytes(meshes, live, recovered)
        stats.recovery_candidates = rec.candidates
        stats.max_recovered_deviation = float(rec.deviation.max()) if n_groups else 0.0
    if not np.any(canonical != np.arange(n_groups)):
        return None, stats
    return Sharing(canonical=canonical, transform=transform), stats


def _group_bytes(meshes: np.ndarray, live: np.ndarray, groups: np.ndarray) -> int:
    """Vertex and index bytes of the live meshes of the marked groups."""
    rows = live & groups[meshes["group_id"].astype(np.int64)]
    return int(meshes["vertex_count"][rows].astype(np.int64).sum() * fmt.VERTEX_DTYPE.itemsize
               + meshes["index_count"][rows].astype(np.int64).sum()
               * fmt.INDEX_DTYPE.itemsize)


def _exact_duplicates(meshes: np.ndarray, live: np.ndarray, has_geometry: np.ndarray,
                      vertices: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """(G,) the first group with bit-identical live meshes, per group (itself if none)."""
    n_groups = has_geometry.shape[0]
    canonical = np.arange(n_groups, dtype=np.int64)
    groups = np.flatnonzero(has_geometry)
    if groups.size < 2:
        return canonical
    rows_of = _live_rows(meshes, live, n_groups)
    keys = np.zeros((groups.size, 32), np.uint8)
    for k, g in enumerate(groups):  # per group; the digests run over each mesh's bytes once
        h = hashlib.blake2b(digest_size=32)
        for r in rows_of[g]:
            h.update(_mesh_digest(meshes[r], vertices, indices))
        keys[k] = np.frombuffer(h.digest(), np.uint8)
    first, ids = group_rows(keys)
    for k in np.flatnonzero(first[ids] != np.arange(groups.size)):  # per merged group
        g, c = int(groups[k]), int(groups[first[ids[k]]])
        if _same_content(meshes, rows_of[c], rows_of[g], vertices, indices):
            canonical[g] = c
    return canonical


def _live_rows(meshes: np.ndarray, live: np.ndarray, n_groups: int) -> list[np.ndarray]:
    """Per group, its live mesh rows in table order (geometry order)."""
    rows = np.flatnonzero(live)
    gid = meshes["group_id"][rows].astype(np.int64)
    order = np.argsort(gid, kind="stable")
    bounds = np.searchsorted(gid[order], np.arange(n_groups + 1))
    return [rows[order[bounds[g]:bounds[g + 1]]] for g in range(n_groups)]


def _mesh_digest(m: np.void, vertices: np.ndarray, indices: np.ndarray) -> bytes:
    v, i = _mesh_bytes(m, vertices, indices)
    h = hashlib.blake2b(digest_size=32)
    h.update(int(m["material_id"]).to_bytes(4, "little"))
    h.update(len(v).to_bytes(8, "little"))
    h.update(v)
    h.update(i)
    return h.digest()


def _mesh_bytes(m: np.void, vertices: np.ndarray, indices: np.ndarray) -> tuple[bytes, bytes]:
    fv, vc = int(m["first_vertex"]), int(m["vertex_count"])
    fi, ic = int(m["first_index"]), int(m["index_count"])
    return vertices[fv:fv + vc].tobytes(), indices[fi:fi + ic].tobytes()


def _same_content(meshes: np.ndarray, a: np.ndarray, b: np.ndarray, vertices: np.ndarray,
                  indices: np.ndarray) -> bool:
    """Byte-for-byte: the same meshes, materials, vertices and local indices, in order."""
    if a.size != b.size:
        return False
    for ra, rb in zip(a, b, strict=True):  # per mesh of the group
        ma, mb = meshes[ra], meshes[rb]
        if int(ma["material_id"]) != int(mb["material_id"]):
            return False
        if _mesh_bytes(ma, vertices, indices) != _mesh_bytes(mb, vertices, indices):
            return False
    return True


__all__ = ["DEFAULT_TOLERANCE", "ShareOptions", "ShareStats", "parse_recover", "share_groups"]
