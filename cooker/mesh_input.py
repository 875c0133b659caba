"""The input check of the optional fix-ups: repair, generated normals and the lightmap unwrap.

Why one check: all three hand a primitive to code that has no answer for a NaN position or an
index past the vertices (pymeshlab, xatlas, cross products), so each refuses such input in the
same words, with a ValueError, before any work. The cooker's own primitives always pass (ingest
refused the rest with a coded error); the check guards direct callers: tests, benches, tools.

Invariants: positions come back as a contiguous (V, 3) array (float32 unless asked to keep
their dtype), finite; indices as (T, 3) int64 in [0, V); attributes as arrays of V rows.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def check_mesh(positions: np.ndarray, indices: np.ndarray,
               attributes: Mapping[str, np.ndarray] | None = None, *,
               dtype: type[np.floating] | None = np.float32, label: str = ""
               ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(positions, indices (T, 3) int64, attributes) checked; ValueError names what is wrong.

    `dtype=None` keeps the positions' dtype (smooth normals of float64 input stay float64);
    `label` prefixes every message (e.g. "primitive 2: " when a group of primitives is checked).
    """
    p = np.ascontiguousarray(positions, dtype=dtype)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{label}positions must be (V, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{label}positions contain NaN or Inf: nothing is defined there")
    t = np.asarray(indices).reshape(-1, 3).astype(np.int64, copy=False)
    if t.size and (t.min() < 0 or t.max() >= p.shape[0]):
        raise ValueError(f"{label}indices out of range for {p.shape[0]} vertices")
    attrs = {k: np.asarray(v) for k, v in (attributes or {}).items()}
    for k, v in attrs.items():
        if v.shape[0] != p.shape[0]:
            raise ValueError(f"{label}attribute {k!r} has {v.shape[0]} rows for "
                             f"{p.shape[0]} vertices")
    return p, t, attrs
