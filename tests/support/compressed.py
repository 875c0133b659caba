"""Compressed-geometry test data: the compressed corpus, its reference decodes, and what a
cooked scene's world-space triangles are.

`../shared/corpus-compressed/<model>/<variant>.glb` beside `<variant>.ref.glb` (README there):
EXT meshopt and Draco variants' references keep every accessor exactly as decoded, so their
cooks must give the same triangles bit for bit; the KHR meshopt reference was re-packed by
gltfpack, so only its triangle count is comparable.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from tests.support.paths import CORPUS_DIR, SHARED_DIR

COMPRESSED_DIR = SHARED_DIR / "corpus-compressed"
EXACT_VARIANTS = ("gltfpack_c", "gltfpack_cc", "gltfpack_cc_mi", "gltf-transform_meshopt",
                  "gltf-transform_draco")
KHR_VARIANTS = ("gltfpack_cc_khr",)
COMPRESSION_EXTENSIONS = frozenset({"KHR_draco_mesh_compression", "EXT_meshopt_compression",
                                    "KHR_meshopt_compression"})


def compressed_files(variants: tuple[str, ...]) -> list[Path]:
    """The compressed corpus's files of `variants` (empty when the folder is absent)."""
    if not COMPRESSED_DIR.is_dir():
        return []
    return sorted(p for p in COMPRESSED_DIR.glob("*/*.glb")
                  if not p.name.endswith(".ref.glb") and p.stem in variants)


def reference_of(path: Path) -> Path:
    return path.with_name(path.stem + ".ref.glb")


def uses_compression(entry: dict[str, Any]) -> bool:
    """Whether a corpus manifest entry's geometry is Draco- or meshopt-compressed."""
    names = set(entry.get("extensions_used", [])) | set(entry.get("extensions_required", []))
    return bool(names & COMPRESSION_EXTENSIONS)


def twin_of(entry: dict[str, Any]) -> Path:
    """The uncompressed corpus file that a compressed corpus file was made from: the same
    model folder without the `_Draco` suffix (BoxMeshopt is a copy of Box)."""
    folder = entry["path"].split("/")[0]
    name = "Box" if folder == "BoxMeshopt" else folder.removesuffix("_Draco")
    manifest = json.loads((CORPUS_DIR / "manifest.json").read_text(encoding="utf-8"))
    return CORPUS_DIR / next(e["path"] for e in manifest if e["path"].split("/")[0] == name)


def world_triangles(scene: Any) -> np.ndarray:
    """Every placed triangle as one row of 15 float32 (per corner: world x, y, z, then uv0),
    rows sorted: a multiset that two cooks of the same triangles share bit for bit. World
    positions are the cooked local positions through each instance's matrix, in float64."""
    rows = []
    for inst in scene.instances:
        k = int(inst["mesh_id"])
        v, idx = scene.mesh_vertices(k), scene.mesh_indices(k)
        if idx.size == 0:
            continue
        t = inst["transform"].astype(np.float64)
        world = (v["position"][idx].astype(np.float64) @ t[:3, :3].T + t[:3, 3])
        corners = np.concatenate([world.astype(np.float32), v["uv0"][idx]], axis=2)
        rows.append(corners.reshape(-1, 15))
    if not rows:
        return np.zeros((0, 15), np.float32)
    out = np.concatenate(rows)
    bits = out.view(np.uint32)
    return out[np.lexsort(bits.T[::-1])]
