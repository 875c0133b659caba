"""Read every mesh primitive's attributes and indices, checked, as plain arrays.

Why a stage: it turns the glTF's accessor indirections into one record per primitive that the
later stages can trust. Everything a GPU could trip on is refused here with a coded error naming
the primitive: counts that disagree with POSITION's, indices out of range or equal to the
primitive-restart value, NaN/Inf in any attribute the cooker stores, unknown modes and
materials. Point and line primitives are read and checked too (a restart value there is still
invalid glTF) but carry no triangles and are counted as skipped.

Before any accessor is decoded, what the cook of every primitive will hold is estimated from
the declared counts and charged to the document's memory budget (`plan_bytes`): a 340-byte file
whose POSITION declares 2^26 zero-filled vertices is refused at once with E_LIMIT, as are a
thousand primitives that each reuse one large accessor (decoded once, cooked a thousand times).
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .accessors import AccessorReader
from .draco_decode import decode_draco
from .errors import Code, CookError
from .gltf_io import Document
from .triangulate import TRIANGLE_MODES, TRIANGLES, triangle_list

ATTRIBUTE_WIDTHS = {"POSITION": 3, "NORMAL": 3, "TANGENT": 4, "TEXCOORD_0": 2, "TEXCOORD_1": 2}

# Peak resident bytes of one primitive's cook (decode, vertices, weld, order, its share of the
# tables and the file) above the interpreter's, from declared counts. Fitted on tori of 10^6 to
# 4x10^6 triangles (and 16x10^6 with MikkTSpace), indexed (a vertex per 2 triangles), as a
# triangle soup (3 vertices per triangle) and without normals, each term rounded up by 30% or
# more (the file's bytes are charged on their own): ~60 bytes per kept vertex; either tangent
# method over source normals ~30 per corner; unwelded corners with flat normals ~150 more.
# Summed over primitives: an upper bound that `tests/test_cook_memory.py` checks against the
# measured peak.
PLAN_VERTEX_BYTES = 120
TRIANGLE_BYTES = 150
CORNER_BYTES = 180
"""A corner of an unwelded cook whose corners carry their own normals (flat normals)."""
SHARED_NORMAL_CORNER_BYTES = 8
"""A corner of the corner path over source normals: its key and index (`cooker.vertices`)."""
TANGENT_CORNER_BYTES = {"mikktspace": 40, "fast": 40}
"""Bytes per corner over the corner's own that generating tangents adds, by method."""
VERTEX_BYTES = 300
"""A posed vertex and its share of triangles (`cooker.morph` charges each morph pose this)."""
PRIMITIVE_BYTES = 4096  # records, stats and array headers of a primitive of any size


@dataclass
class SourcePrimitive:
    """One glTF primitive as arrays; triangles is None for point and line modes."""

    mesh: int
    primitive: int
    mode: int
    material: int | None
    positions: np.ndarray  # (V, 3) float32
    normals: np.ndarray | None  # (V, 3) float32
    tangents: np.ndarray | None  # (V, 4) float32
    uv0: np.ndarray | None  # (V, 2) float32
    uv1: np.ndarray | None  # (V, 2) float32
    triangles: np.ndarray | None  # (T, 3) int64 into the V vertices

    @property
    def pointer(self) -> str:
        return primitive_pointer(self.mesh, self.primitive)

    @property
    def is_triangles(self) -> bool:
        return self.triangles is not None


@dataclass
class IngestStats:
    primitives: int = 0
    triangle_primitives: int = 0
    skipped_primitives: int = 0  # points and lines (and primitives without POSITION)
    skipped_point_primitives: int = 0
    skipped_line_primitives: int = 0
    skipped_no_position_primitives: int = 0
    source_triangles: int = 0
    incomplete_triangle_indices: int = 0  # trailing indices of a TRIANGLES list not a multiple of 3
    ignored_attributes: dict[str, int] = field(default_factory=dict)


PrimitiveErrorHandler = Callable[[str, CookError], None]
"""Called with a primitive's JSON pointer and the error that stopped reading it."""


def ingest(doc: Document, reader: AccessorReader, on_error: PrimitiveErrorHandler | None = None,
           *, unweld_all: bool = False, meshes: Collection[int] | None = None,
           tangents: str = "auto", tangent_method: str | None = None
           ) -> tuple[list[list[SourcePrimitive]], IngestStats]:
    """All primitives of all meshes, grouped per glTF mesh, in source order.

    Without `on_error` the first bad primitive stops the cook (its `CookError` propagates). With
    it, each bad primitive is handed to `on_error` and left out, so that a validator reports
    every broken primitive, not only the first. `unweld_all` says that the cook's options
    unweld and generate tangents for every primitive (flat normals, `--tangents always`): the
    memory estimate then counts corners everywhere. `meshes` (None: all) names the meshes to
    read: the others are neither charged nor decoded and come back with no primitives (a mesh
    no node of the cooked scene places). `tangents` (the cook's `--tangents`) says where the
    estimate charges generated tangents, `tangent_method` (None: the costlier) at what cost.
    """
    stats = IngestStats()
    n_materials = len(doc.gltf.materials or [])
    wanted = None if meshes is None else frozenset(meshes)
    charge_plan(doc, reader, unweld_all, wanted, tangents, tangent_method)
    out: list[list[SourcePrimitive]] = []
    for m, mesh in enumerate(doc.gltf.meshes or []):
        prims: list[SourcePrimitive] = []
        for p, prim in enumerate(mesh.primitives or [] if wanted is None or m in wanted
                                 else []):
            stats.primitives += 1
            try:
                src = read_primitive(doc, reader, m, p, prim, n_materials, stats)
            except CookError as exc:
                if on_error is None:
                    raise
                on_error(primitive_pointer(m, p), exc)
                continue
            if src is None:
                stats.skipped_primitives += 1
                stats.skipped_no_position_primitives += 1
                continue
            prims.append(src)
            if src.triangles is None:
                stats.skipped_primitives += 1
                if src.mode == 0:
                    stats.skipped_point_primitives += 1
                else:
                    stats.skipped_line_primitives += 1
            else:
                stats.triangle_primitives += 1
                stats.source_triangles += int(src.triangles.shape[0])
        out.append(prims)
    return out, stats


def primitive_pointer(mesh: int, primitive: int) -> str:
    return f"/meshes/{mesh}/primitives/{primitive}"


def charge_plan(doc: Document, reader: AccessorReader, unweld_all: bool = False,
                meshes: Collection[int] | None = None, tangents: str = "auto",
                tangent_method: str | None = None) -> None:
    """Charge every primitive's estimated cook to the budget before anything is decoded.

    Once per document and primitive: `validate` charges it before decoding every accessor and
    then reads the primitives through `ingest`, which does not charge them again."""
    assert doc.budget is not None
    materials = doc.gltf.materials or []
    for m, mesh in enumerate(doc.gltf.meshes or []):
        if meshes is not None and m not in meshes:
            continue
        for p, prim in enumerate(mesh.primitives or []):
            try:
                cost = plan_bytes(reader, m, p, prim, materials, unweld_all, tangents,
                                  tangent_method)
            except CookError:
                continue  # an unreadable count: read_primitive reports it with its context
            doc.budget.charge_once(("primitive", m, p), cost, primitive_pointer(m, p),
                                   "cooking the primitive")


def plan_bytes(reader: AccessorReader, m: int, p: int, prim: Any, materials: list[Any],
               unweld_all: bool, tangents: str = "auto", tangent_method: str | None = None
               ) -> int:
    """Estimated peak bytes of one primitive's cook, from declared counts only (no decode).

    Tangents are charged where `tangents` (auto, always, never) may generate them: with
    "auto", for a normal-mapped material without TANGENT or on an unwelded cook; at what
    `tangent_method` needs per corner (None: the costlier method)."""
    ptr = primitive_pointer(m, p)
    attrs = prim.attributes if isinstance(prim.attributes, dict) else vars(prim.attributes)
    if attrs.get("POSITION") is None:
        return PRIMITIVE_BYTES
    vertices = reader.checked_count(attrs["POSITION"], f"{ptr}/attributes/POSITION")
    n_idx = vertices if prim.indices is None else reader.checked_count(prim.indices,
                                                                       f"{ptr}/indices")
    mode = 4 if prim.mode is None else prim.mode
    triangles = {TRIANGLES: n_idx // 3, 5: max(n_idx - 2, 0), 6: max(n_idx - 2, 0)}.get(mode, 0)
    material = materials[prim.material] if type(prim.material) is int and (
        0 <= prim.material < len(materials)) else None
    needs_tangents = {"always": True, "never": False}.get(tangents, unweld_all or (
        material is not None and material.normalTexture is not None
        and attrs.get("TANGENT") is None))
    cost = PRIMITIVE_BYTES + PLAN_VERTEX_BYTES * vertices
    if unweld_all or needs_tangents or attrs.get("NORMAL") is None:
        corners = 3 * triangles
        tangent = max(TANGENT_CORNER_BYTES.values()) if tangent_method is None else \
            TANGENT_CORNER_BYTES[tangent_method]
        own = CORNER_BYTES if attrs.get("NORMAL") is None else SHARED_NORMAL_CORNER_BYTES
        return cost + corners * (own + (tangent if needs_tangents else 0))
    return cost + TRIANGLE_BYTES * triangles


def read_primitive(doc: Document, reader: AccessorReader, m: int, p: int, prim: Any,
                   n_materials: int, stats: IngestStats) -> SourcePrimitive | None:
    """Primitive `p` of mesh `m` as arrays, checked; None when it has no POSITION (skipped)."""
    ptr = primitive_pointer(m, p)
    mode = 4 if prim.mode is None else prim.mode
    if not isinstance(mode, int) or isinstance(mode, bool) or not 0 <= mode <= 6:
        raise doc.error(Code.SCHEMA, f"{ptr}/mode", f"unknown primitive mode {mode!r}")
    material = prim.material
    if material is not None and (not isinstance(material, int) or isinstance(material, bool)
                                 or not 0 <= material < n_materials):
        raise doc.error(Code.REFERENCE, f"{ptr}/material", f"material {material!r} does not "
                        "exist")
    decode_draco(doc, reader, ptr, prim)  # a Draco primitive's accessor data is its blob's
    raw_attrs = prim.attributes if isinstance(prim.attributes, dict) else vars(prim.attributes)
    attrs = {k: v for k, v in raw_attrs.items() if v is not None}
    if "POSITION" not in attrs:
        return None
    vcount = reader.count(attrs["POSITION"], f"{ptr}/attributes/POSITION")
    for name, acc in sorted(attrs.items()):
        apt = f"{ptr}/attributes/{name}"
        if reader.count(acc, apt) != vcount:
            raise doc.error(Code.COUNT_MISMATCH, apt, f"{reader.count(acc, apt)} elements, "
                            f"POSITION has {vcount}")
        if name not in ATTRIBUTE_WIDTHS:
            stats.ignored_attributes[name] = stats.ignored_attributes.get(name, 0) + 1

    def read(name: str) -> np.ndarray | None:
        if name not in attrs:
            return None
        apt = f"{ptr}/attributes/{name}"
        arr = reader.floats(attrs[name], apt)
        if arr.shape[1] != ATTRIBUTE_WIDTHS[name]:
            raise doc.error(Code.ACCESSOR, apt, f"{name} must have {ATTRIBUTE_WIDTHS[name]} "
                            f"components, has {arr.shape[1]}")
        if not np.all(np.isfinite(arr)):
            bad = int(np.nonzero(~np.isfinite(arr).all(axis=1))[0][0])
            raise doc.error(Code.NON_FINITE, apt, f"element {bad} is NaN or Inf")
        return arr

    positions = read("POSITION")
    assert positions is not None
    if prim.indices is not None:
        iptr = f"{ptr}/indices"
        idx = reader.indices(prim.indices, iptr)
        comp = doc.gltf.accessors[prim.indices].componentType
        restart = {5121: 0xFF, 5123: 0xFFFF, 5125: 0xFFFFFFFF}[comp]
        if idx.size and int(idx.max()) == restart:
            raise doc.error(Code.PRIMITIVE_RESTART, iptr, f"index value {restart} is the "
                            "primitive-restart value, which glTF forbids")
        if idx.size and int(idx.max()) >= vcount:
            first = int(np.argmax(idx >= vcount))
            raise doc.error(Code.INDEX_RANGE, iptr, f"index {int(idx[first])} at position "
                            f"{first} >= vertex count {vcount}")
    else:
        idx = np.arange(vcount, dtype=np.int64)
    triangles = triangle_list(mode, idx) if mode in TRIANGLE_MODES else None
    if mode == TRIANGLES:
        stats.incomplete_triangle_indices += int(idx.shape[0] % 3)
    return SourcePrimitive(mesh=m, primitive=p, mode=mode, material=material,
                           positions=positions, normals=read("NORMAL"), tangents=read("TANGENT"),
                           uv0=read("TEXCOORD_0"), uv1=read("TEXCOORD_1"), triangles=triangles)
