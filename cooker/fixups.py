"""The optional source fix-ups, run only when asked: repair, generated normals, lightmap UVs.

Why a stage: these change the source primitives before vertices are packed, and each costs real
time (xatlas ~6.5 s per 50k triangles), so the cooker runs none of them by default (model no more
than a scene needs). Their counts land in the file's metadata under `stats.prepare`. Order, per
the invariants each relies on:
1. repair (pymeshlab, per primitive): attributes travel through its vertex map;
2. normals: `smooth` fills a missing NORMAL with angle-weighted normals instead of the spec's flat
   ones; `flat` discards authored normals (and so authored tangents, as the spec says);
3. uv1 (xatlas, per glTF mesh, all its primitives in one atlas so every instance of the mesh
   shares one lightmap layout): vertices split at chart seams, every attribute gathered through
   the vertex map, triangles keep their order and positions exactly.
Tangents are generated afterwards (in `cooker.vertices`) on the split vertices, so both chart seams
and tangent seams survive the bitwise weld.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from .ingest import SourcePrimitive
from .normals import smooth_normals
from .uv_atlas import AtlasOptions, unwrap_groups

Uv1Mode = Literal["source", "xatlas", "none"]
NormalsMode = Literal["source", "flat", "smooth"]
RepairLevel = Literal["none", "basic", "full"]

_ATTRS = ("normals", "tangents", "uv0", "uv1")


@dataclass(frozen=True)
class FixupOptions:
    """Which fix-ups run, and how; the defaults run none (the source as authored)."""

    repair: RepairLevel = "none"
    """basic: duplicate vertices/faces, null faces, unreferenced vertices; full adds non-manifold
    repair and coherent orientation (see cooker.repair for which steps change triangles)."""
    normals: NormalsMode = "source"
    """source: authored NORMAL, flat where missing (glTF spec); smooth: angle-weighted where
    missing; flat: flat everywhere."""
    uv1: Uv1Mode = "source"
    """source: authored TEXCOORD_1 or zeros; xatlas: unwrap meshes lacking it; none: zeros."""
    uv1_overwrite: bool = False
    """With uv1=xatlas, unwrap every mesh, replacing authored TEXCOORD_1."""
    atlas: AtlasOptions = field(default_factory=AtlasOptions)
    jobs: int = 1  # processes for xatlas; changes nothing written
    cache_dir: Path | None = None  # xatlas result cache; changes nothing written

    def canonical(self) -> dict[str, object]:
        out: dict[str, object] = {"repair": self.repair, "normals": self.normals,
                                  "uv1": self.uv1}
        if self.uv1 == "xatlas":
            out["uv1_overwrite"] = self.uv1_overwrite
            out["atlas"] = self.atlas.canonical()
        return out


@dataclass
class FixupStats:
    """What the fix-ups changed: counts, each repair's steps and each atlas's statistics."""

    repaired_primitives: int = 0
    repair_refused_steps: int = 0
    smooth_normal_primitives: int = 0
    unwrapped_meshes: int = 0
    unwrapped_primitives: int = 0
    atlas_vertices_added: int = 0
    repair: list[dict[str, object]] = field(default_factory=list)
    atlases: dict[str, dict[str, object]] = field(default_factory=dict)


def apply_fixups(meshes: list[list[SourcePrimitive]], options: FixupOptions,
                 progress: bool = False) -> FixupStats:
    """Apply the requested fix-ups to `meshes` in place; return what they changed.

    Why in place, on the source primitives: every later stage (vertices, tangents, weld) then
    sees repaired, normal-complete, unwrapped input as if the file had carried it.
    """
    stats = FixupStats()
    if options.repair != "none" or options.normals != "source":
        for prims in meshes:
            for src in prims:
                if src.is_triangles:
                    _repair_and_normals(src, options, stats)
    if options.uv1 == "none":
        for prims in meshes:
            for src in prims:
                src.uv1 = None
    elif options.uv1 == "xatlas":
        _unwrap(meshes, options, stats, progress)
    return stats


def _repair_and_normals(src: SourcePrimitive, options: FixupOptions,
                        stats: FixupStats) -> None:
    if options.repair != "none" and src.triangles is not None and src.triangles.shape[0]:
        # Imported when asked: loading pymeshlab takes ~0.2 s, more than cooking a small file.
        from .repair import RepairOptions, repair_primitive

        attrs = {a: getattr(src, a) for a in _ATTRS if getattr(src, a) is not None}
        pos, tri, attrs, rstats = repair_primitive(src.positions, src.triangles, attrs,
                                                   RepairOptions(level=options.repair))
        src.positions = pos
        src.triangles = tri.astype(np.int64)
        for a in _ATTRS:
            setattr(src, a, attrs.get(a))
        stats.repaired_primitives += 1
        summary = rstats.to_dict()
        stats.repair_refused_steps += sum(s["status"] == "refused" for s in summary["steps"])
        stats.repair.append({"mesh": src.mesh, "primitive": src.primitive, **summary})
    if options.normals == "flat":
        src.normals = None
        src.tangents = None
    elif options.normals == "smooth" and src.normals is None and src.triangles is not None:
        src.normals = smooth_normals(src.positions, src.triangles)
        src.tangents = None  # authored tangents belong to authored normals
        stats.smooth_normal_primitives += 1


def _unwrap(meshes: list[list[SourcePrimitive]], options: FixupOptions,
            stats: FixupStats, progress: bool) -> None:
    chosen: list[int] = []
    groups: list[list[tuple[np.ndarray, np.ndarray]]] = []
    members: list[list[SourcePrimitive]] = []
    for m, prims in enumerate(meshes):
        tri_prims = [p for p in prims if p.triangles is not None and p.triangles.shape[0]]
        if not tri_prims:
            continue
        # One atlas per mesh: unwrap all of it when any primitive lacks uv1, so generated and
        # authored layouts never overlap within one lightmap.
        if options.uv1_overwrite or any(p.uv1 is None for p in tri_prims):
            chosen.append(m)
            members.append(tri_prims)
            groups.append([(p.positions, p.triangles.astype(np.uint32)) for p in tri_prims])
    if not groups:
        return
    results = unwrap_groups(groups, options.atlas, jobs=options.jobs,
                            cache_dir=options.cache_dir, progress=progress)
    for m, prims, (unwrapped, atlas) in zip(chosen, members, results, strict=True):
        for src, r in zip(prims, unwrapped, strict=True):
            vmap = r.vertex_map.astype(np.int64)
            stats.atlas_vertices_added += int(vmap.shape[0] - src.positions.shape[0])
            src.positions = src.positions[vmap]
            for a in _ATTRS:
                arr = getattr(src, a)
                if arr is not None:
                    setattr(src, a, arr[vmap])
            src.uv1 = r.uv.astype(np.float32)
            src.triangles = r.indices.astype(np.int64)
            stats.unwrapped_primitives += 1
        stats.unwrapped_meshes += 1
        stats.atlases[str(m)] = atlas.to_dict()
