"""The one checker of scene tables: what every reader and the writer agree a valid scene is.

Why one: a cooked file passes through four hands (the writer before it writes, `runtime.open`,
`device.load` when a caller replaced arrays, and `himalaya-cook validate`). If each had its own
checks, the cooker could write a file the runtime rejects, or validate could pass one that the GPU
loader refuses. They all call `check_tables`, so "valid" means one thing, and every refusal
carries a stable `SceneCode` that CI can match on (docs/VALIDATION.md lists them).

Invariants established by `check_tables` (the cross-reference part of `runtime.format`'s):

* Meshes tile the vertex and index arrays in table order; index counts are multiples of 3.
* Every index is inside its own mesh's vertex range; every id (material, group, mesh, geometry)
  names an existing row; a geometry's mesh has triangles; a TLAS instance's group has geometry.
* A TLAS instance's custom index is its group's first geometry; its SBT record offset is 0.
* No unknown mesh, geometry or instance flag bit; a mesh is flagged DEGENERATE exactly when it
  has no triangle (a flagged mesh with triangles would be culled on the CPU, yet traced).
* Every float a reader or a GPU consumes is finite: each vertex attribute, the instance and TLAS
  transforms, the AABBs, the alpha cutoffs. Material enums are in range.

`decode_metadata` establishes, for the metadata section: a UTF-8 JSON object of at most
`MAX_METADATA_BYTES`, nested at most `MAX_METADATA_DEPTH` deep, whose integers are at most
`MAX_METADATA_INT` in magnitude and whose floats are finite, and whose known keys (`METADATA_KEYS`:
the ones `inspect` and other readers use) have the documented types. The bounds are checked
before anything of that size is built, and nothing recurses deeper than the bound.

Everything is vectorized over the tables: the cost is a few passes over the index array and one
float32 sum over the vertex array (see `_check_vertices`).
"""

from __future__ import annotations

import enum
import json
import math
import os
import re
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from . import format as fmt


class SceneCode(str, enum.Enum):
    """Why a scene was refused; the values are stable strings (never renamed once released)."""

    IO = "E_IO"
    MAGIC = "E_HSCENE_MAGIC"
    VERSION = "E_HSCENE_VERSION"
    STRUCTURE = "E_HSCENE_STRUCTURE"
    CHECKSUM = "E_HSCENE_CHECKSUM"
    RANGE = "E_HSCENE_RANGE"
    CUSTOM_INDEX = "E_HSCENE_CUSTOM_INDEX"
    FLAGS = "E_HSCENE_FLAGS"
    METADATA = "E_HSCENE_METADATA"
    CHANGED = "E_HSCENE_CHANGED"


class SceneFormatError(ValueError):
    """A scene file (or a set of tables) is not a valid `.hscene` of a version this runtime reads.

    `code` says which rule was broken, `reason` says how, in words for a person.
    """

    def __init__(self, path: str | os.PathLike[str], reason: str, code: SceneCode) -> None:
        self.path = str(path)
        self.reason = reason
        self.code = code
        super().__init__(f"{self.path}: {reason}")


TABLE_KINDS = tuple(k for k in fmt.SECTION_DTYPES if k != fmt.SectionKind.METADATA)
"""The sections `check_tables` reads: all but the metadata, which `decode_metadata` checks."""


def check_header_flags(flags: int, path: str | os.PathLike[str]) -> None:
    """Refuse header flag bits this version does not define (a newer writer's meaning)."""
    unknown = int(flags) & ~int(sum(fmt.HeaderFlags))
    if unknown:
        raise SceneFormatError(path, f"unknown header flags 0x{unknown:x}", SceneCode.FLAGS)


MAX_METADATA_BYTES = 64 << 20
"""Largest metadata section a reader decodes: decoded JSON takes about ten times its bytes, and a
cook writes about 100 bytes per triangle primitive (600 000 primitives fit)."""
MAX_METADATA_DEPTH = 32
"""Deepest nesting of arrays and objects; the cooker's own metadata is 5 deep."""
MAX_METADATA_INT = 2 ** 53
"""Largest integer magnitude: every reader, one that parses JSON numbers as doubles included,
reads it exactly."""

_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


def decode_metadata(raw: np.ndarray, path: str | os.PathLike[str]) -> dict[str, object]:
    """The metadata section as the JSON object it must be, bounded before it is built.

    Why the bounds come first: `json.loads` recurses once per nesting level (RecursionError past
    Python's limit), converts an integer of any length (ValueError past 4300 digits) and builds
    objects of ten times the text's size. The byte size and the depth are measured on the raw
    bytes (strings removed by one regex, then one running sum over the brackets), numbers are
    checked by the parser's own hooks as they are read, and then `METADATA_KEYS` are type-checked.
    """
    data = np.asarray(raw, dtype=np.uint8)
    if data.size > MAX_METADATA_BYTES:
        raise _fail(path, f"metadata section is {data.size} bytes, more than the "
                    f"{MAX_METADATA_BYTES} a reader decodes", SceneCode.METADATA)
    text = data.tobytes()
    depth = _max_depth(text)
    if depth > MAX_METADATA_DEPTH:
        raise _fail(path, f"metadata nests {depth} levels deep, more than "
                    f"{MAX_METADATA_DEPTH}", SceneCode.METADATA)
    try:
        value = json.loads(text.decode("utf-8"), parse_int=_number_hook(path, _parse_int),
                           parse_float=_number_hook(path, _parse_float),
                           parse_constant=_number_hook(path, _refuse_constant))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SceneFormatError(path, f"metadata section is not UTF-8 JSON: {exc}",
                               SceneCode.METADATA) from None
    if not isinstance(value, dict):
        raise SceneFormatError(path, "metadata section is not a JSON object", SceneCode.METADATA)
    _check_known_keys(value, path)
    return value


def _max_depth(text: bytes) -> int:
    """How deep arrays and objects nest in JSON `text`, without parsing (so without recursing).

    Strings go first (a bracket inside one is text); the unrolled regex matches each string from
    its opening quote as a parser would, so for every prefix a parser accepts the count is the
    parser's own depth. What is left of the text but its brackets is deleted, and the depth is
    the maximum of the running sum of +1 per opening and -1 per closing bracket.
    """
    brackets = _JSON_STRING.sub(b"", text).translate(None, _NOT_BRACKETS)
    if not brackets:
        return 0
    b = np.frombuffer(brackets, dtype=np.uint8)
    step = np.where((b == ord("[")) | (b == ord("{")), 1, -1).astype(np.int32)
    return int(np.cumsum(step).max())


class _NumberError(Exception):
    """A metadata number out of bounds; carries the reason to `decode_metadata`'s caller."""


def _number_hook(path: str | os.PathLike[str], parse: Callable[[str], Any]
                 ) -> Callable[[str], Any]:
    def hook(token: str) -> Any:
        try:
            return parse(token)
        except _NumberError as exc:
            raise SceneFormatError(path, f"metadata {exc}", SceneCode.METADATA) from None
    return hook


def _parse_int(token: str) -> int:
    # The digit count first: int() of a 5000-digit token raises ValueError by itself.
    if len(token.lstrip("-")) > len(str(MAX_METADATA_INT)) or abs(int(token)) > MAX_METADATA_INT:
        raise _NumberError(f"integer {token[:24]}{'...' if len(token) > 24 else ''} exceeds "
                           f"2^53 in magnitude")
    return int(token)


def _parse_float(token: str) -> float:
    value = float(token)
    if not math.isfinite(value):
        raise _NumberError(f"number {token[:24]}{'...' if len(token) > 24 else ''} overflows "
                           "a double")
    return value


def _refuse_constant(token: str) -> Any:
    raise _NumberError(f"holds {token}, which JSON does not allow")


def _is_count(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


_ATLAS_FIELDS = {"width": _is_count, "height": _is_count, "charts": _is_count,
                 "utilisation": _is_number}


def _kind_problem(kind: str, key: str, v: object) -> str | None:
    """Why `v` (under `key`) is not of `kind`, or None when it is."""
    if kind == "object":
        return None if isinstance(v, dict) else "is not an object"
    if kind == "array":
        return None if isinstance(v, list) else "is not an array"
    if kind == "string":
        return None if isinstance(v, str) else "is not a string"
    if kind == "count":
        return None if _is_count(v) else "is not a non-negative integer"
    assert kind == "atlas", kind
    if not (key.isascii() and key.isdigit() and len(key) <= 10):
        return "is not keyed by a mesh index"
    if not isinstance(v, dict):
        return "is not an object"
    bad = [f for f, ok in _ATLAS_FIELDS.items() if not ok(v.get(f))]
    return f"lacks a valid {', '.join(bad)}" if bad else None


METADATA_KEYS: tuple[tuple[str, str], ...] = (
    ("/source", "string"),
    ("/cooker", "object"),
    ("/options", "object"),
    ("/options/order", "string"),
    ("/stats", "object"),
    ("/stats/*", "object"),
    ("/stats/compile/tlas_duplicates_dropped", "count"),
    ("/stats/ingest/skipped_primitives", "count"),
    ("/stats/weld/dropped_degenerate_triangles", "count"),
    ("/stats/vertices/flat_normal_primitives", "count"),
    ("/stats/share/dedup_groups_merged", "count"),
    ("/stats/share/dedup_bytes_saved", "count"),
    ("/stats/share/recovered_instances", "count"),
    ("/stats/prepare/atlases", "object"),
    ("/stats/prepare/atlases/*", "atlas"),
    ("/primitives", "array"),
    ("/primitives/*", "object"),
    ("/primitives/*/tangents", "string"),
    ("/warnings", "array"),
    ("/warnings/*", "string"),
)
"""(pointer, kind) of every metadata key a reader uses; ``*`` is any key or index. A key may be
absent; present, it must have its kind. Rules come parents first, so a rule's parent is known to
be a container when the rule is checked. Kinds: object, array, string, count (an integer >= 0,
not a boolean) and atlas (an object keyed by a decimal mesh index whose value holds the counts
width, height and charts and the number utilisation)."""


def _check_known_keys(meta: dict[str, object], path: str | os.PathLike[str]) -> None:
    for pattern, kind in METADATA_KEYS:
        for pointer, key, value in _matches(meta, pattern):
            problem = _kind_problem(kind, key, value)
            if problem:
                raise SceneFormatError(path, f"metadata {pointer} {problem}",
                                       SceneCode.METADATA)


def _matches(root: object, pattern: str) -> list[tuple[str, str, object]]:
    """(JSON pointer, last key, value) of every node `pattern` names (a loop per level, never a
    recursion; the nodes are at most the decoded document's)."""
    nodes: list[tuple[str, str, object]] = [("", "", root)]
    for part in pattern.split("/")[1:]:
        found: list[tuple[str, str, object]] = []
        for pointer, _, node in nodes:
            if isinstance(node, dict):
                items = node.items() if part == "*" else (
                    [(part, node[part])] if part in node else [])
            elif isinstance(node, list) and part == "*":
                items = ((str(i), v) for i, v in enumerate(node))
            else:
                continue
            for k, v in items:
                found.append((f"{pointer}/{_escape(k)}", k, v))
        nodes = found
    return nodes


def _escape(key: str) -> str:
    """A key as a JSON pointer token (RFC 6901)."""
    return key.replace("~", "~0").replace("/", "~1")


def check_tables(views: Mapping[fmt.SectionKind, np.ndarray],
                 path: str | os.PathLike[str], *, elements: bool = True) -> None:
    """Raise `SceneFormatError` unless every cross-reference of the tables is in range.

    `views` maps at least the `TABLE_KINDS` to arrays of their `runtime.format` dtypes (file
    views, or arrays a caller built or replaced); this is what keeps a GPU from reading outside
    a buffer, so it runs before any table reaches a device or a file.

    `elements=False` skips the passes over the vertex and index values (their counts are still
    checked): a GPU loader runs `check_vertex_span` and `check_index_span` on those bytes as it
    copies them, so that what it uploads is what was checked.
    """
    _check_meshes(views, path, elements)
    _check_groups_and_geometries(views, path)
    _check_instances(views, path)
    _check_tlas(views, path)
    _check_values(views, path)
    if elements:
        _check_vertices(views[fmt.SectionKind.VERTICES], views[fmt.SectionKind.MESHES], path)


def check_index_span(meshes: np.ndarray, indices: np.ndarray, start: int,
                     path: str | os.PathLike[str]) -> None:
    """Every index of `indices`, the run of the index array that begins at element `start`, is
    inside its own mesh's vertex range. `meshes` must already be known to tile the index array.

    Why per span: a loader checks each chunk as it copies it. One maximum per mesh segment
    (`np.maximum.reduceat`) instead of a per-index bound array: no temporary as large as the
    indices.
    """
    n = len(indices)
    if not n:
        return
    fi = meshes["first_index"].astype(np.int64)
    ic = meshes["index_count"].astype(np.int64)
    lo = int(np.searchsorted(fi + ic, start, side="right"))  # first mesh ending after start
    hi = int(np.searchsorted(fi, start + n, side="left"))  # first mesh starting past the span
    keep = ic[lo:hi] > 0
    first = np.maximum(fi[lo:hi][keep] - start, 0)
    bound = meshes["vertex_count"][lo:hi][keep]
    if not len(first) or first[0]:
        raise _fail(path, "indices that no mesh's index range covers")
    if np.any(np.maximum.reduceat(indices, first) >= bound):
        raise _fail(path, "an index is outside its mesh's vertex range")


def check_vertex_span(meshes: np.ndarray, vertices: np.ndarray, start: int,
                      path: str | os.PathLike[str]) -> None:
    """`check_tables`' vertex rule on `vertices`, the run of the vertex array that begins at
    vertex `start` (a loader checks each chunk as it copies it)."""
    _check_vertices(vertices, meshes, path, start)


def _fail(path: str | os.PathLike[str], reason: str, code: SceneCode = SceneCode.RANGE
          ) -> SceneFormatError:
    return SceneFormatError(path, reason, code)


def _check_meshes(v: Mapping[fmt.SectionKind, np.ndarray], path: str | os.PathLike[str],
                  elements: bool = True) -> None:
    K = fmt.SectionKind
    meshes = v[K.MESHES]
    nv, ni = len(v[K.VERTICES]), len(v[K.INDICES])
    fv = meshes["first_vertex"].astype(np.int64)
    vc = meshes["vertex_count"].astype(np.int64)
    fi = meshes["first_index"].astype(np.int64)
    ic = meshes["index_count"].astype(np.int64)
    # Meshes tile the vertex and index arrays in order, without gaps or overlap.
    if (np.any(fv != np.cumsum(vc) - vc) or np.any(fi != np.cumsum(ic) - ic)
            or int(vc.sum()) != nv or int(ic.sum()) != ni or np.any(ic % 3)):
        raise _fail(path, "mesh vertex and index ranges do not tile the vertex and index arrays")
    if np.any(meshes["material_id"] >= len(v[K.MATERIALS])):
        raise _fail(path, "a mesh names a material that does not exist")
    if len(meshes) and np.any(meshes["group_id"] >= len(v[K.GROUPS])):
        raise _fail(path, "a mesh names a group that does not exist")
    if elements:
        check_index_span(meshes, v[K.INDICES], 0, path)
    flags = meshes["flags"]
    if np.any(flags & ~np.uint32(int(sum(fmt.MeshFlags)))):
        raise _fail(path, "unknown mesh flags", SceneCode.FLAGS)
    flagged = (flags & np.uint32(fmt.MeshFlags.DEGENERATE)) != 0
    if np.any(flagged != (ic == 0)):
        # Culling and validate skip a DEGENERATE mesh, a BLAS build traces its triangles: the
        # flag must say what the ranges say.
        bad = int(np.flatnonzero(flagged != (ic == 0))[0])
        raise _fail(path, f"mesh {bad} is {'' if flagged[bad] else 'not '}flagged DEGENERATE "
                    f"but has {int(ic[bad]) // 3} triangles (the flag is set exactly when a "
                    "mesh has none)", SceneCode.FLAGS)


def _check_groups_and_geometries(v: Mapping[fmt.SectionKind, np.ndarray],
                                 path: str | os.PathLike[str]) -> None:
    K = fmt.SectionKind
    meshes, groups, geoms = v[K.MESHES], v[K.GROUPS], v[K.GEOMETRIES]
    fg = groups["first_geometry"].astype(np.int64)
    gc = groups["geometry_count"].astype(np.int64)
    if np.any(fg + gc > len(geoms)):
        raise _fail(path, "a group's geometry range lies outside the geometry table")
    if np.any(geoms["mesh_id"] >= len(meshes)) or np.any(geoms["material_id"]
                                                         >= len(v[K.MATERIALS])):
        raise _fail(path, "a geometry names a mesh or material that does not exist")
    if len(geoms) and np.any(meshes["index_count"][geoms["mesh_id"]] == 0):
        raise _fail(path, "a geometry names a mesh without triangles")
    if np.any(geoms["flags"] & ~np.uint32(int(sum(fmt.GeometryFlags)))):
        raise _fail(path, "unknown geometry flags", SceneCode.FLAGS)


def _check_instances(v: Mapping[fmt.SectionKind, np.ndarray],
                     path: str | os.PathLike[str]) -> None:
    K = fmt.SectionKind
    inst = v[K.INSTANCES]
    if np.any(inst["mesh_id"] >= len(v[K.MESHES])) or np.any(inst["material_id"]
                                                             >= len(v[K.MATERIALS])):
        raise _fail(path, "an instance names a mesh or material that does not exist")


def check_tlas_span(groups: np.ndarray, tlas: np.ndarray, start: int,
                    path: str | os.PathLike[str]) -> None:
    """`check_tables`' TLAS rules on `tlas`, the run of the TLAS instance table that begins at
    row `start`, against the (already checked) group table: group ids, custom indices, flags,
    SBT offsets and finite transforms, with the messages and codes `check_tables` gives.

    Why per span: a loader checks a million instances (64 MiB) chunk by chunk on its upload
    workers as they read them, in parallel and in cache, instead of in one pass after the read.
    """
    _check_tlas({fmt.SectionKind.TLAS_INSTANCES: tlas, fmt.SectionKind.GROUPS: groups}, path)
    _check_finite("TLAS instance", tlas, ("transform",), path, start)


def _check_tlas(v: Mapping[fmt.SectionKind, np.ndarray], path: str | os.PathLike[str]) -> None:
    K = fmt.SectionKind
    tlas, groups = v[K.TLAS_INSTANCES], v[K.GROUPS]
    if not len(tlas):
        return
    gid = tlas["group_id"]
    if np.any(gid >= len(groups)):
        raise _fail(path, "a TLAS instance names a group that does not exist")
    gid = gid.astype(np.int64)
    if np.any(groups["geometry_count"][gid] == 0):
        raise _fail(path, "a TLAS instance names a group without geometry")
    custom, _, sbt_offset, flags = fmt.unpack_tlas_words(tlas)
    if np.any(custom.astype(np.int64) != groups["first_geometry"][gid].astype(np.int64)):
        raise _fail(path, "a TLAS instance's custom index is not its group's first geometry",
                    SceneCode.CUSTOM_INDEX)
    if np.any(flags & ~np.uint32(int(sum(fmt.InstanceFlags)))):
        raise _fail(path, "unknown TLAS instance flags", SceneCode.FLAGS)
    if np.any(sbt_offset):
        # Version 1 has one hit group: a non-zero SBT offset would make a loader size its
        # shader binding table from untrusted data (up to 2^24 records).
        raise _fail(path, "a TLAS instance has a non-zero SBT record offset",
                    SceneCode.STRUCTURE)


def _check_values(v: Mapping[fmt.SectionKind, np.ndarray], path: str | os.PathLike[str]) -> None:
    """Values a reader trusts without a reference: finite boxes (culling) and transforms (the
    BVH build, culling, any shader), material enums and cutoffs."""
    K = fmt.SectionKind
    for name, table, fields in (("mesh", v[K.MESHES], ("aabb_min", "aabb_max")),
                                ("instance", v[K.INSTANCES], ("aabb_min", "aabb_max",
                                                              "transform")),
                                ("TLAS instance", v[K.TLAS_INSTANCES], ("transform",))):
        _check_finite(name, table, fields, path)
    mats = v[K.MATERIALS]
    if np.any(mats["alpha_mode"] > max(fmt.AlphaMode)) or np.any(mats["double_sided"] > 1):
        raise _fail(path, "a material has an invalid alpha mode or double-sided value")
    if not np.all(np.isfinite(mats["alpha_cutoff"])):
        raise _fail(path, "a material's alpha cutoff is not finite")


def _check_finite(name: str, table: np.ndarray, fields: tuple[str, ...],
                  path: str | os.PathLike[str], start: int = 0) -> None:
    """Every float of `fields` of every row is finite; the message names the first bad row
    (counted from `start`, where `table` is a span of a larger table)."""
    for name_of_field in fields:
        values = table[name_of_field]
        finite = np.isfinite(values).all(axis=tuple(range(1, values.ndim)))
        if not finite.all():
            row = start + int(np.flatnonzero(~finite)[0])
            what = "AABB" if name_of_field.startswith("aabb") else "transform"
            raise _fail(path, f"{name} {row}'s {what} is not finite")


_VERTEX_FLOATS = fmt.VERTEX_DTYPE.itemsize // 4
assert all(fmt.VERTEX_DTYPE.fields[f][0].base == np.dtype("<f4")
           for f in fmt.VERTEX_DTYPE.names) and sum(
    fmt.VERTEX_DTYPE.fields[f][0].itemsize for f in fmt.VERTEX_DTYPE.names
) == fmt.VERTEX_DTYPE.itemsize, "_check_vertices reads a vertex as packed float32s"
_VERTEX_BLOCK = 1 << 16


def _check_vertices(vertices: np.ndarray, meshes: np.ndarray,
                    path: str | os.PathLike[str], start: int = 0) -> None:
    """Every float of every vertex is finite (a NaN position reaches a BVH build, a NaN normal
    or tangent every shaded hit).

    Why a float32 sum: a NaN or infinity can never leave a running sum (inf + finite = inf,
    inf - inf = NaN), so a finite sum of all 14 floats of all vertices proves them finite, in
    one contiguous pass at memory speed (about a tenth of the CRC pass). Only a non-finite sum,
    which finite values of huge magnitude also give by overflow, pays for the exact
    per-element test, in blocks so that its temporaries stay small.
    """
    if not len(vertices):
        return
    flat = np.ascontiguousarray(vertices).view(np.float32).reshape(-1)
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(flat.sum()):
            return
    rows = flat.reshape(-1, _VERTEX_FLOATS)
    for lo in range(0, rows.shape[0], _VERTEX_BLOCK):  # a block per 65 536 vertices
        finite = np.isfinite(rows[lo:lo + _VERTEX_BLOCK]).all(axis=1)
        if not finite.all():
            row = lo + int(np.flatnonzero(~finite)[0])
            vertex = start + row
            record = np.ascontiguousarray(vertices[row:row + 1])
            attribute = next(n for n in fmt.VERTEX_DTYPE.names
                             if not np.isfinite(record[n]).all())
            first = meshes["first_vertex"].astype(np.int64)
            mesh = int(np.searchsorted(first, vertex, side="right")) - 1
            raise _fail(path, f"vertex {vertex} (mesh {mesh}) has a non-finite {attribute}")
