"""Source geometry checks: accessor bounds, each primitive's elements, each BLAS group.

Why beside the cooker's reader rather than a reader of its own: the primitives come from
`ingest` itself (in its collecting mode, so every broken primitive is reported), and these checks
add what the cook repairs or tolerates silently (non-unit normals, tangent w, repeated-index and
zero-area triangles, incomplete triangles, mixed sidedness, empty groups).

Invariant: every element-level check is vectorized over the accessor or the triangle list; a
finding aggregates all occurrences in one primitive under one pointer.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

import numpy as np

from ..accessors import AccessorReader
from ..errors import Code, CookError
from ..findings import Findings, first_locations
from ..gltf_io import Document
from ..ingest import SourcePrimitive, ingest, primitive_pointer

UNIT_TOLERANCE = 0.00674
"""|length - 1| above this is a non-unit normal: glTF-Validator's threshold, slightly above the
largest error of signed 8-bit quantization (so KHR_mesh_quantization normals pass)."""
ZERO_AREA_RELATIVE = float(np.finfo(np.float32).eps)
"""|cross(e1, e2)| <= eps * longest_edge^2: collinear within float32 resolution."""


def check_accessors(doc: Document, reader: AccessorReader, out: Findings,
                    draco: Collection[int] = ()) -> None:
    """Decode every accessor; report decode errors (except type rules, which apply only where
    geometry uses the accessor) and declared min/max that differ from the data. `draco`:
    accessors whose data is a Draco blob's decode, checked through their primitive instead
    (see `draco_decode.predecode`)."""
    for i, acc in enumerate(doc.raw_json.get("accessors", [])):
        if i in draco:
            continue
        try:
            raw = reader.raw(i, f"/accessors/{i}")
        except CookError as exc:
            if exc.code != Code.ACCESSOR:
                out.add_error(exc)
            continue
        _check_bounds(acc, raw, f"/accessors/{i}", out)


def _check_bounds(acc: dict[str, Any], raw: np.ndarray, ptr: str, out: Findings) -> None:
    """Declared min/max must equal the data's (in the accessor's own component type, sparse
    values included): glTF requires it and renderers cull and quantize by these bounds."""
    data = raw.astype(np.float64)
    for key, actual in (("min", data.min(axis=0)), ("max", data.max(axis=0))):
        declared = acc.get(key)
        if declared is None:
            continue
        if not isinstance(declared, list) or len(declared) != raw.shape[1] or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in declared):
            out.add(Code.SCHEMA.value, f"{ptr}/{key}", f"must be {raw.shape[1]} numbers")
            continue
        want = np.asarray(declared, dtype=np.float64).astype(raw.dtype).astype(np.float64)
        bad = want != actual
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            out.add("E_MIN_MAX", f"{ptr}/{key}", f"declared {key} {declared[k]!r} of component "
                    f"{k} != the data's {actual[k]!r}", count=int(bad.sum()))


def read_primitives(doc: Document, reader: AccessorReader, out: Findings
                    ) -> list[list[SourcePrimitive]]:
    """The cook's own `ingest`, collecting: each unreadable primitive becomes a finding and is
    left out; each primitive without POSITION (which ingest skips) becomes W_NO_POSITION."""
    refused: set[str] = set()

    def on_error(pointer: str, exc: CookError) -> None:
        refused.add(pointer)
        out.add_error(exc)

    meshes, _ = ingest(doc, reader, on_error)
    for m, (mesh, read) in enumerate(zip(doc.gltf.meshes or [], meshes, strict=True)):
        kept = {src.primitive for src in read}
        for p in range(len(mesh.primitives or [])):
            if p not in kept and primitive_pointer(m, p) not in refused:
                out.add("W_NO_POSITION", primitive_pointer(m, p),
                        "no POSITION attribute: the cooker skips this primitive")
    return meshes


def check_primitive(doc: Document, reader: AccessorReader, src: SourcePrimitive,
                    out: Findings) -> None:
    """What the cook changes or drops in one primitive, each aggregated with its locations."""
    ptr = src.pointer
    if not src.is_triangles:
        kind = "points" if src.mode == 0 else "lines"
        out.add("W_NON_TRIANGLES", ptr, f"mode {src.mode} ({kind}): no triangles, the cooker "
                "skips this primitive")
    elif src.normals is None:
        out.add("I_FLAT_NORMALS", ptr, "no NORMAL: flat normals will be generated")
    _check_vectors(src, out)
    if src.triangles is None:
        return
    prim = doc.gltf.meshes[src.mesh].primitives[src.primitive]
    n_idx = reader.count(prim.indices, f"{ptr}/indices") if prim.indices is not None else (
        src.positions.shape[0])
    if src.mode == 4 and n_idx % 3 or src.mode in (5, 6) and n_idx < 3:
        out.add("W_INCOMPLETE_TRIANGLE", ptr, f"{n_idx} indices in mode {src.mode}: trailing "
                "indices form no triangle")
    if src.triangles.shape[0]:
        _check_triangles(src, out)


def _check_vectors(src: SourcePrimitive, out: Findings) -> None:
    ptr, k = src.pointer, out.max_locations
    if src.normals is not None:
        length = np.linalg.norm(src.normals.astype(np.float64), axis=1)
        bad = np.abs(length - 1.0) > UNIT_TOLERANCE
        if bad.any():
            where = f"{ptr}/attributes/NORMAL"
            out.add("W_NON_UNIT_NORMAL", where,
                    f"normal length off 1 by up to {float(np.abs(length - 1).max()):.3g}",
                    count=int(bad.sum()), locations=first_locations(bad, where, k))
    if src.tangents is not None:
        bad = ~np.isin(src.tangents[:, 3], (-1.0, 1.0))
        if bad.any():
            where = f"{ptr}/attributes/TANGENT"
            out.add("W_TANGENT_W", where, "tangent w is not +1 or -1",
                    count=int(bad.sum()), locations=first_locations(bad, where, k))


def _check_triangles(src: SourcePrimitive, out: Findings) -> None:
    ptr, k, tri = src.pointer, out.max_locations, src.triangles
    assert tri is not None
    repeated = _repeats_a_vertex(tri)
    if repeated.any():
        out.add("W_DEGENERATE_INDEX", ptr, "triangles repeat a vertex index (dropped)",
                count=int(repeated.sum()),
                locations=first_locations(repeated, f"{ptr}/triangles", k))
    p = src.positions.astype(np.float64)[tri]
    e1, e2, e3 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 2] - p[:, 1]
    cross = np.linalg.norm(np.cross(e1, e2), axis=1)
    longest = np.max(np.stack([(e * e).sum(axis=1) for e in (e1, e2, e3)]), axis=0)
    zero = ~repeated & (cross <= ZERO_AREA_RELATIVE * longest)
    if zero.any():
        out.add("W_ZERO_AREA", ptr, "triangles with distinct indices have zero area (kept)",
                count=int(zero.sum()), locations=first_locations(zero, f"{ptr}/triangles", k))


def _repeats_a_vertex(tri: np.ndarray) -> np.ndarray:
    return (tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 0] == tri[:, 2])


def check_groups(doc: Document, meshes: list[list[SourcePrimitive]], out: Findings) -> None:
    """BLAS groups are glTF meshes: mixed sidedness and empty groups change what is traced."""
    materials = doc.gltf.materials or []
    for m, prims in enumerate(meshes):
        tris = [s for s in prims if s.is_triangles]
        sides = {bool(materials[s.material].doubleSided) if s.material is not None else False
                 for s in tris}
        if len(sides) > 1:
            out.add("W_MIXED_DOUBLE_SIDED", f"/meshes/{m}", "mixes single- and double-sided "
                    "materials: its TLAS instances keep facing culling, so the double-sided "
                    "primitives are culled from behind when rays cull back faces")
        live = sum(int(np.count_nonzero(~_repeats_a_vertex(s.triangles))) for s in tris
                   if s.triangles is not None)
        if live == 0:
            out.add("W_EMPTY_GROUP", f"/meshes/{m}", "no triangles: this mesh gets no BLAS and "
                    "its instances are not traced")
