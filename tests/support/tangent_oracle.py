"""The tangent oracle: the reference MikkTSpace's output per corpus primitive, and how to line
it up with the corpus and compare tangents with it.

The oracle (../shared/oracle/tangents, see its README) holds one `.npz` per corpus model, named
after the model's main file; key `m<mesh>_p<primitive>` is the (C, 4) result of npm `mikktspace`
1.1.1 (a WebAssembly build of the reference) on that primitive's unwelded corners in source
order, glTF sign convention; keys ending `_seconds` are timings. Corners are decoded by the
independent reader, with normals exactly as the file stores them (the oracle was made that way).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tests.support import gltf_reference as gr
from tests.support.metrics import angle_deg, onto_plane
from tests.support.paths import CORPUS_DIR, TANGENT_ORACLE_DIR

ORACLE_DIR = TANGENT_ORACLE_DIR
# What the reference leaves in a corner it never reached: not a tangent to compare with.
UNTOUCHED = np.array([1.0, 0.0, 0.0, 1.0], dtype=np.float32)
# The bound on the 99.9th percentile in-plane angle (degrees) to the reference that MikkTSpace
# tangents must meet, generated directly or cooked.
P999_MAX_DEG = 0.01


def oracle_files() -> list[Path]:
    """Every oracle file, sorted; none when the shared folder is absent."""
    return sorted(ORACLE_DIR.rglob("*.npz")) if ORACLE_DIR.is_dir() else []


def model_path(npz: Path) -> Path | None:
    """The corpus main file (.gltf or .glb) an oracle file describes, or None if absent."""
    rel = npz.relative_to(ORACLE_DIR)
    for ext in (".gltf", ".glb"):
        cand = CORPUS_DIR / rel.with_suffix(ext)
        if cand.is_file():
            return cand
    return None


def primitive_keys(data: Any) -> list[tuple[str, int, int]]:
    """(key, mesh, primitive) of each tangent array in a loaded oracle file, in file order."""
    keys = []
    for k in data.files:
        if k.endswith("_seconds"):
            continue
        m, p = k[1:].split("_p")
        keys.append((k, int(m), int(p)))
    return keys


def corners(doc: gr.Document, mesh: int, prim: int, attr: str) -> np.ndarray:
    """Attribute `attr` of one primitive per unwelded triangle corner, in source order."""
    a = doc.gltf["meshes"][mesh]["primitives"][prim]["attributes"][attr]
    tri = gr.triangle_indices(doc, mesh, prim).reshape(-1)
    return gr.as_float32(doc, a)[tri]


def defined(ref: np.ndarray) -> np.ndarray:
    """Mask of the corners where the reference produced a tangent: |xyz| > 0.5 and not its
    untouched default."""
    return (np.linalg.norm(ref[:, :3], axis=1) > 0.5) & ~np.all(ref == UNTOUCHED, axis=1)


def compare(tan: np.ndarray, ref: np.ndarray, normals: np.ndarray) -> dict:
    """Our (C, 4) tangents against the reference's (C, 4) on the corners it defines.

    `angles`: to the reference's xyz projected onto the plane of the unit normal (the reference
    projects with the normal as given, which may be off unit length; ours is orthogonal to the
    unit normal, so no valid output can be closer than the projection); `raw`: to the reference's
    xyz as it is; `sign_mismatch`: corners of the other handedness.
    """
    ok = defined(ref)
    r_plane = onto_plane(ref[:, :3], normals)
    return dict(corners=int(ref.shape[0]), compared=int(ok.sum()),
                angles=angle_deg(tan[ok, :3], r_plane[ok]), raw=angle_deg(tan[ok, :3], ref[ok, :3]),
                sign_mismatch=int(np.sum(tan[ok, 3] != ref[ok, 3])))
