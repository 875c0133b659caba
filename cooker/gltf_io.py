"""Read a glTF 2.0 asset (.gltf or .glb) and every buffer it references, within limits.

Why this is its own stage: it is the trust boundary. Everything after it may assume that the JSON
parsed, that each buffer is in memory with at least its declared `byteLength`, and that no URI
left the asset's folder. Sizes are checked before anything is allocated: a GLB chunk length and
a data URI's decoded length are compared with the configured limits first; the asset and its
buffer files are read through `runtime.files` (regular files only, never more than the limit or
the buffer's byteLength), so a FIFO, a device or a symlink loop is a coded error, not a hang.
pygltflib turns the JSON into typed records; the GLB container is parsed here so that its chunk
lengths are bounds-checked before any slice is taken.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import functools
import json
import math
import os
import re
import struct
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import unquote

from pygltflib import GLTF2, Attributes

from runtime.files import FileId, FileTooLarge, read_regular, reason

from .errors import Code, CookError

GLB_MAGIC = 0x46546C67  # 'glTF'
GLB_CHUNK_JSON = 0x4E4F534A
GLB_CHUNK_BIN = 0x004E4942

SUPPORTED_EXTENSIONS = frozenset({
    "KHR_mesh_quantization",
    "EXT_mesh_gpu_instancing",
    # Compressed geometry: meshopt buffer views are decoded as accessors read them
    # (cooker/accessors.py), Draco primitives by the ingest stage (cooker/draco_decode.py).
    "EXT_meshopt_compression",
    "KHR_meshopt_compression",
    "KHR_draco_mesh_compression",
    # Extensions that change nothing the cooker stores (shading-only): safe to accept if required.
    "KHR_materials_unlit",
    "KHR_materials_emissive_strength",
    "KHR_materials_ior",
    "KHR_materials_specular",
    "KHR_materials_transmission",
    "KHR_materials_volume",
    "KHR_materials_clearcoat",
    "KHR_materials_sheen",
    "KHR_materials_pbrSpecularGlossiness",
    "KHR_texture_transform",
    "KHR_texture_basisu",
    "EXT_texture_webp",
    "KHR_lights_punctual",
})


@dataclass(frozen=True)
class Limits:
    """Upper bounds on untrusted sizes; each can be raised from the CLI or a validate config.

    `max_memory` is the budget that the work a file declares is charged to before it is
    allocated (`MemoryBudget`): the file, the JSON text and the Python objects it parses into,
    the buffers, each primitive's cook and each placed instance. The default suits a machine
    with 24 GB: a 340-byte file declaring 2^26 zero-filled vertices, or 2^26 instances, is
    refused in milliseconds instead of taking 15 GB. The counts below bound what the budget
    cannot see coming (objects per top-level array, nodes, elements per accessor).
    """

    max_memory: int = 4 << 30  # --max-memory
    max_file_bytes: int = 4 << 30
    max_buffer_bytes: int = 4 << 30
    max_data_uri_bytes: int = 512 << 20
    max_accessor_elements: int = 1 << 26  # 1 GiB of VEC4 floats; --max-elements raises it
    max_nodes: int = 1 << 22
    max_objects: int = 1 << 22  # entries of any other top-level array; primitives in total


class MemoryBudget:
    """Bytes committed against `Limits.max_memory` by one document's load and cook.

    Why estimates and not measurements: a refusal must come before the allocation it stands
    for, so each stage charges what its declared counts will cost (per-element constants
    measured on the cook's peak resident memory) and only then allocates.
    """

    def __init__(self, limit: int, file: str) -> None:
        self.limit = limit
        self.file = file
        self.used = 0
        self._charged: set[object] = set()

    def charge(self, nbytes: int, pointer: str, what: str) -> None:
        """Commit `nbytes` for `what`; E_LIMIT (naming the object) when the budget is spent."""
        if nbytes > self.limit - self.used:
            raise CookError(Code.LIMIT, self.file, pointer,
                            f"{what} needs ~{format_bytes(nbytes)}, more than the "
                            f"{format_bytes(self.limit - self.used)} left of the memory budget "
                            f"{format_bytes(self.limit)} (raise with --max-memory)")
        self.used += nbytes

    def charge_once(self, key: object, nbytes: int, pointer: str, what: str) -> None:
        """`charge`, unless `key` was charged already (a stage that two callers run)."""
        if key not in self._charged:
            self.charge(nbytes, pointer, what)
            self._charged.add(key)


def format_bytes(n: int) -> str:
    """A byte count for messages: 1536 -> '1.5 KiB'."""
    value = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if value < 1024 or unit == "TiB":
            return f"{int(value)} B" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")


@dataclass
class Document:
    """A parsed asset: typed JSON plus the raw bytes of every buffer, in buffer order."""

    path: Path
    gltf: GLTF2
    buffers: list[memoryview]
    source_bytes: bytes  # the .gltf text or the whole .glb, for the input hash
    raw_json: dict[str, Any]
    """The JSON object as parsed, with what pygltflib does not model (validate reads it)."""
    limits: Limits = field(default_factory=Limits)
    inputs: list[FileId] = field(default_factory=list)
    """(st_dev, st_ino) of every file read: the asset and each external buffer. An output must
    not be one of them (the cook refuses `-o` onto its own source or buffer)."""
    budget: MemoryBudget | None = None
    """What the load and the cook's stages have committed of `limits.max_memory`."""
    meshopt: dict[int, MeshoptView] = field(default_factory=dict)
    """The meshopt-compressed buffer views by index, their extension objects checked."""
    fallback_buffers: frozenset[int] = frozenset()
    """Buffers that only meshopt-compressed views fill: never read, they may hold nothing."""

    def __post_init__(self) -> None:
        if self.budget is None:
            self.budget = MemoryBudget(self.limits.max_memory, str(self.path))

    @property
    def name(self) -> str:
        """The file's name as UTF-8 text (the metadata stores it): bytes of a name that is not
        UTF-8 become U+FFFD instead of surrogates no encoder accepts."""
        return os.fsencode(self.path.name).decode("utf-8", "replace")

    def error(self, code: Code, pointer: str, reason: str) -> CookError:
        return CookError(code, str(self.path), pointer, reason)


def load(path: str | os.PathLike[str], limits: Limits | None = None) -> Document:
    """Parse `path` and load its buffers; raise `CookError` for anything unreadable or unsafe."""
    limits = limits or Limits()
    path = Path(path)
    where = str(path)
    inputs: list[FileId] = []
    budget = MemoryBudget(limits.max_memory, where)
    try:  # a regular file only (a FIFO or device would block or never end), within the limit
        raw = read_regular(path, min(limits.max_file_bytes, limits.max_memory), ids=inputs)
    except FileTooLarge as exc:
        raise CookError(Code.LIMIT, where, "", reason(exc)) from None
    except OSError as exc:
        raise CookError(Code.IO_ERROR, where, "", reason(exc)) from None

    bin_chunk: memoryview | None = None
    if raw[:4] == struct.pack("<I", GLB_MAGIC):
        json_bytes, bin_chunk = _split_glb(raw, where)
    else:
        json_bytes = raw
    budget.charge(len(raw), "", "the file")
    obj, gltf = _parse_json(json_bytes, where, limits, budget)
    doc = Document(path=path, gltf=gltf, buffers=[], source_bytes=raw, raw_json=obj,
                   limits=limits, inputs=inputs, budget=budget)
    _check_asset(doc)
    doc.meshopt, doc.fallback_buffers = meshopt_views(doc)
    _charge_buffers(doc)
    doc.buffers = _load_buffers(doc, bin_chunk)
    return doc


def _split_glb(raw: bytes, where: str) -> tuple[bytes, memoryview | None]:
    def bad(reason: str) -> CookError:
        return CookError(Code.GLB_INVALID, where, "", reason)

    if len(raw) < 20:
        raise bad("GLB shorter than its 12-byte header and first chunk header")
    _, version, length = struct.unpack_from("<III", raw, 0)
    if version != 2:
        raise bad(f"GLB container version {version}, expected 2")
    if length != len(raw):
        raise bad(f"GLB header length {length} != file size {len(raw)}")
    chunks: list[tuple[int, memoryview]] = []
    offset = 12
    view = memoryview(raw)
    while offset < length:
        if offset + 8 > length:
            raise bad(f"truncated chunk header at byte {offset}")
        chunk_len, chunk_type = struct.unpack_from("<II", raw, offset)
        start = offset + 8
        if chunk_len > length - start:
            raise bad(f"chunk at byte {offset} declares {chunk_len} bytes, {length - start} remain")
        chunks.append((chunk_type, view[start:start + chunk_len]))
        offset = start + ((chunk_len + 3) & ~3)
    if not chunks or chunks[0][0] != GLB_CHUNK_JSON:
        raise bad("the first GLB chunk is not JSON")
    bins = [c for t, c in chunks[1:] if t == GLB_CHUNK_BIN]
    if len(bins) > 1 or (bins and chunks[1][0] != GLB_CHUNK_BIN):
        raise bad("a GLB has at most one BIN chunk, directly after the JSON chunk")
    return bytes(chunks[0][1]), (bins[0] if bins else None)


# Bytes the parse costs per JSON token: measured with tracemalloc on json.loads plus the records
# built from it (an empty object with its record ~430 B, a node with three keys ~800 B, a number
# in a list ~32 B, an empty list ~64 B).
_OBJECT_BYTES = 450
_ARRAY_BYTES = 64
_MEMBER_BYTES = 40
_INT_FIELD_RANGE = (-(1 << 63), 1 << 63)  # what numpy's int64 holds; glTF needs far less
_FLOAT32_MAX = 3.4028234663852886e38


class _Invalid(Exception):
    """A JSON value of the wrong type or range, found while building the records."""

    def __init__(self, code: Code, pointer: str, reason: str) -> None:
        super().__init__(reason)
        self.code, self.pointer, self.reason = code, pointer, reason


def json_parse_bytes(text: bytes) -> int:
    """An upper estimate of what parsing `text` and building its records holds in memory.

    Why before parsing: `json.loads` materialises every value, so 30 MB of `{},` are 10^7 dicts
    and, as records, 4 GB. Counting the structural characters is a C-speed pass over the bytes
    (characters inside strings count too, which can only over-estimate). The text itself is
    held twice (the decoded document, then its string values), wider when it is not ASCII.
    """
    width = 1 if text.isascii() else (4 if re.search(rb"[\xf0-\xf4]", text) else 2)
    members = text.count(b",") + text.count(b":")
    return (len(text) * (1 + width) + _OBJECT_BYTES * text.count(b"{")
            + _ARRAY_BYTES * text.count(b"[") + _MEMBER_BYTES * members)


def _parse_json(json_bytes: bytes, where: str, limits: Limits, budget: MemoryBudget
                ) -> tuple[dict[str, Any], GLTF2]:
    budget.charge(json_parse_bytes(json_bytes), "", "parsing the JSON")
    try:
        text = json_bytes.decode("utf-8-sig")
        obj = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise CookError(Code.JSON_INVALID, where, "", f"not UTF-8 JSON: {exc}") from None
    except ValueError as exc:  # an integer longer than sys.get_int_max_str_digits() digits
        raise CookError(Code.JSON_INVALID, where, "", f"a number the JSON parser refuses: "
                        f"{exc}") from None
    if not isinstance(obj, dict):
        raise CookError(Code.JSON_INVALID, where, "", "top-level JSON value is not an object")
    _check_json_shape(obj, where, limits)
    try:
        return obj, _build(GLTF2, obj, "")
    except _Invalid as exc:
        raise CookError(exc.code, where, exc.pointer, exc.reason) from None


def _build(cls: type, value: Any, ptr: str) -> Any:
    """pygltflib's record classes built straight from the JSON values, each value type-checked.

    Why not `GLTF2.from_dict`: its dataclasses_json path costs ~2 ms per object (1.2 s of a
    1.45 s BrainStem cook went there); constructing the same dataclasses from their type hints
    is ~100x faster and yields identical objects. Unknown keys are dropped, as pygltflib does;
    `null` is an absent value. Every other value must have its hint's JSON type (so
    `doubleSided: "false"` or `alphaMode: []` is E_SCHEMA at its pointer, never truthy or a
    crash later), integers must fit int64 and numbers float32 (all glTF numbers are float32:
    `alphaCutoff: 1e39` must not become inf); ranges the spec adds are checked where read.
    """
    if not isinstance(value, dict):
        raise _Invalid(Code.SCHEMA, ptr, f"must be a JSON object, got {_json_type(value)}")
    kwargs = {}
    for name, (kind, inner) in _record_fields(cls).items():
        if name not in value:
            continue
        v = value[name]
        if v is None or kind == "any" or _plain_ok(kind, v):
            pass
        elif kind == "record":
            v = _build(inner, v, f"{ptr}/{name}")
        elif kind == "list":
            if not isinstance(v, list):
                raise _Invalid(Code.SCHEMA, f"{ptr}/{name}", f"must be an array, got "
                               f"{_json_type(v)}")
            v = [_build(inner, item, f"{ptr}/{name}/{i}") for i, item in enumerate(v)]
        else:
            _check_value(kind, v, f"{ptr}/{name}")  # raises: _plain_ok said no
        kwargs[name] = v
    return cls(**kwargs)


def _plain_ok(kind: str, v: Any) -> bool:
    """The common case of `_check_value`, without building a pointer: a value of its kind."""
    t = type(v)
    if kind == "int":
        return t is int and _INT_FIELD_RANGE[0] <= v < _INT_FIELD_RANGE[1]
    if kind == "float":
        return (t is float or t is int) and -_FLOAT32_MAX <= v <= _FLOAT32_MAX
    if kind == "str":
        return t is str
    if kind == "bool":
        return t is bool
    if kind == "object":
        return t is dict
    if kind == "float[]":
        return t is list and all((type(x) is float or type(x) is int)
                                 and -_FLOAT32_MAX <= x <= _FLOAT32_MAX for x in v)
    if kind == "int[]":
        return t is list and all(type(x) is int and _INT_FIELD_RANGE[0] <= x
                                 < _INT_FIELD_RANGE[1] for x in v)
    if kind == "str[]":
        return t is list and all(type(x) is str for x in v)
    return False  # records and lists of records: built, not checked here


def _check_value(kind: str, v: Any, ptr: str) -> None:
    """`v` has the JSON type of `kind` ('int', 'float', 'str', 'bool', 'object', 'any', or a
    list of one of them: 'int[]', ...)."""
    if kind.endswith("[]"):
        if not isinstance(v, list):
            raise _Invalid(Code.SCHEMA, ptr, f"must be an array, got {_json_type(v)}")
        for i, item in enumerate(v):
            _check_value(kind[:-2], item, f"{ptr}/{i}")
        return
    if kind == "int":
        if type(v) is not int:
            raise _Invalid(Code.SCHEMA, ptr, f"must be an integer, got {_json_type(v)}")
        if not _INT_FIELD_RANGE[0] <= v < _INT_FIELD_RANGE[1]:
            raise _Invalid(Code.SCHEMA, ptr, f"integer of {len(str(abs(v)))} digits is out of "
                           "range")
    elif kind == "float":
        # NaN and Infinity (a Python json extension) are E_NON_FINITE where a stage reads them
        if not (isinstance(v, float) and not math.isfinite(v)):
            check_json_number(v, ptr)
    elif kind == "str" and not isinstance(v, str):
        raise _Invalid(Code.SCHEMA, ptr, f"must be a string, got {_json_type(v)}")
    elif kind == "bool" and not isinstance(v, bool):
        raise _Invalid(Code.SCHEMA, ptr, f"must be true or false, got {_json_type(v)}")
    elif kind == "object" and not isinstance(v, dict):
        raise _Invalid(Code.SCHEMA, ptr, f"must be a JSON object, got {_json_type(v)}")


def check_json_number(v: Any, ptr: str) -> float:
    """`v` as a float if it is a JSON number that float32 holds; raises `_Invalid` otherwise.

    Why float32: the scene file stores every number the cooker reads from JSON at that
    precision, and an integer of 400 digits would overflow numpy's float64 conversion.
    """
    if type(v) is not int and type(v) is not float:
        raise _Invalid(Code.SCHEMA, ptr, f"must be a number, got {_json_type(v)}")
    if isinstance(v, float) and not math.isfinite(v):
        raise _Invalid(Code.NON_FINITE, ptr, f"{v!r} is not a finite number")
    if not -_FLOAT32_MAX <= v <= _FLOAT32_MAX:
        raise _Invalid(Code.SCHEMA, ptr, f"{_short(v)} does not fit a 32-bit float")
    return float(v)


def json_number(doc: Document, v: Any, ptr: str, lo: float = -_FLOAT32_MAX,
                hi: float = _FLOAT32_MAX) -> float:
    """A JSON number read by a stage: float32-representable and within the spec's [lo, hi]."""
    try:
        x = check_json_number(v, ptr)
    except _Invalid as exc:
        raise doc.error(exc.code, exc.pointer, exc.reason) from None
    if not lo <= x <= hi:
        raise doc.error(Code.SCHEMA, ptr, f"{_short(v)} is outside [{lo:g}, {hi:g}]")
    return x


def _short(v: int | float) -> str:
    """A number for a message: huge integers by their digit count, not their digits."""
    text = repr(v) if isinstance(v, float) or abs(v) < 10 ** 30 else None
    return text or f"an integer of {len(str(abs(v)))} digits"


def _json_type(v: Any) -> str:
    """The JSON name of a parsed value's type, for messages."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"the boolean {str(v).lower()}"
    if isinstance(v, int | float):
        return f"the number {_short(v)}"
    if isinstance(v, str):
        return f"the string {v[:40]!r}"
    return "an array" if isinstance(v, list) else "an object"


@functools.cache
def _record_fields(cls: type) -> dict[str, tuple[str, type | None]]:
    """Per field: ('record', cls) for a nested record, ('list', cls) for a list of records,
    otherwise the JSON kind `_check_value` checks, with None. Primitive attributes stay a
    plain dict (custom names allowed); `extras` may hold any JSON value."""
    out: dict[str, tuple[str, type | None]] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        origin = typing.get_origin(hint)
        target = hint if origin is None else (args[0] if args else None)
        if origin is typing.Union and target is not None and typing.get_origin(target) is list:
            origin, target = list, typing.get_args(target)[0]
        elif origin is typing.Union and target is not None and typing.get_origin(target):
            origin = typing.get_origin(target)
        is_record = dataclasses.is_dataclass(target) and target is not Attributes
        if is_record and origin is list:
            out[f.name] = ("list", target)
        elif is_record:
            out[f.name] = ("record", target)
        else:
            out[f.name] = (_plain_kind(f.name, origin, target), None)
    return out


_KINDS = {int: "int", float: "float", str: "str", bool: "bool", dict: "object",
          Attributes: "object"}


def _plain_kind(name: str, origin: Any, target: Any) -> str:
    if name == "extras":
        return "any"
    if origin is list:
        return _KINDS.get(target, "any") + "[]"
    if origin is dict:
        return "object"
    return _KINDS.get(target, "any")


_ARRAY_PROPS = ("accessors", "bufferViews", "buffers", "meshes", "nodes", "scenes", "materials",
                "textures", "images", "samplers", "cameras", "skins", "animations",
                "extensionsUsed", "extensionsRequired")


def _check_json_shape(obj: dict[str, Any], where: str, limits: Limits) -> None:
    """Top-level types and array sizes, checked before any record is built (pygltflib coerces
    too much to rely on, and 10^7 nodes must be refused before 10^7 records exist)."""
    primitives = 0
    for key in _ARRAY_PROPS:
        if key in obj and not isinstance(obj[key], list):
            raise CookError(Code.SCHEMA, where, f"/{key}", "must be an array")
        limit = limits.max_nodes if key == "nodes" else limits.max_objects
        if len(obj.get(key, [])) > limit:
            raise CookError(Code.LIMIT, where, f"/{key}", f"{len(obj[key])} entries, limit "
                            f"{limit}")
        for i, item in enumerate(obj.get(key, [])):
            if key.startswith("extensions"):
                if not isinstance(item, str):
                    raise CookError(Code.SCHEMA, where, f"/{key}/{i}", "must be a string")
            elif not isinstance(item, dict):
                raise CookError(Code.SCHEMA, where, f"/{key}/{i}", "must be an object")
    if not isinstance(obj.get("asset"), dict):
        raise CookError(Code.SCHEMA, where, "/asset", "missing or not an object")
    for i, mesh in enumerate(obj.get("meshes", [])):
        prims = mesh.get("primitives")
        if not isinstance(prims, list):
            raise CookError(Code.SCHEMA, where, f"/meshes/{i}/primitives", "must be an array")
        primitives += len(prims)
        if primitives > limits.max_objects:
            raise CookError(Code.LIMIT, where, f"/meshes/{i}/primitives", f"more than "
                            f"{limits.max_objects} primitives in all")
        for j, prim in enumerate(prims):
            if not isinstance(prim, dict) or not isinstance(prim.get("attributes"), dict):
                raise CookError(Code.SCHEMA, where, f"/meshes/{i}/primitives/{j}",
                                "a primitive must be an object with an attributes object")


def _charge_buffers(doc: Document) -> None:
    """The buffers read from files or decoded from data URIs (a GLB's BIN chunk is part of the
    file, already charged), before they are read."""
    assert doc.budget is not None
    for i, b in enumerate(doc.gltf.buffers or []):
        # what is not a valid length, or over the buffer limit, _load_buffers refuses itself
        if b.uri is not None and not is_fallback(doc, i) and type(b.byteLength) is int and (
                0 < b.byteLength <= doc.limits.max_buffer_bytes):
            doc.budget.charge(b.byteLength, f"/buffers/{i}/byteLength", f"buffer {i}")


def _check_asset(doc: Document) -> None:
    version = str(doc.gltf.asset.version or "")
    if not version.startswith("2."):
        raise doc.error(Code.ASSET_VERSION, "/asset/version", f"glTF version {version!r}, "
                        "this cooker reads 2.x")
    for i, ext in enumerate(doc.gltf.extensionsRequired or []):
        if ext not in SUPPORTED_EXTENSIONS:
            raise doc.error(Code.UNSUPPORTED_EXTENSION, f"/extensionsRequired/{i}",
                            f"required extension {ext} is not supported by this cooker")


MESHOPT_EXTENSIONS = ("EXT_meshopt_compression", "KHR_meshopt_compression")


@dataclass(frozen=True)
class MeshoptView:
    """A buffer view's meshopt extension object, every field type-checked and the layout
    rules of the extension (stride per mode and filter, count x stride = the view's length,
    the limit on a buffer's size) proven, so a decoder may trust `count` and `stride`."""

    extension: str
    buffer: int
    byte_offset: int
    byte_length: int
    stride: int
    count: int
    mode: str
    filter: str


def _mo_int(doc: Document, ext: dict[str, Any], key: str, ptr: str, minimum: int,
            default: int | None = None) -> int:
    v = ext.get(key, default)
    if type(v) is not int or v < minimum:
        raise doc.error(Code.SCHEMA, f"{ptr}/{key}", f"must be an integer >= {minimum}, got "
                        f"{_json_type(v)}")
    return v


def _meshopt_view(doc: Document, index: int, name: str, ext: Any, view: Any) -> MeshoptView:
    """One view's extension object, checked (E_SCHEMA for types, E_MESHOPT for layout)."""
    ptr = f"/bufferViews/{index}/extensions/{name}"
    if not isinstance(ext, dict):
        raise doc.error(Code.SCHEMA, ptr, f"must be a JSON object, got {_json_type(ext)}")
    from .meshopt_decode import FILTERS, MODES

    mode, filt = ext.get("mode"), ext.get("filter", "NONE")
    filters = FILTERS if name == "KHR_meshopt_compression" else FILTERS[:4]  # COLOR is KHR's
    for key, value, allowed in (("mode", mode, MODES), ("filter", filt, filters)):
        if not isinstance(value, str):
            raise doc.error(Code.SCHEMA, f"{ptr}/{key}", f"must be a string, got "
                            f"{_json_type(value)}")
        if value not in allowed:
            raise doc.error(Code.MESHOPT, f"{ptr}/{key}", f"unknown {key} {value[:40]!r} "
                            f"({name} defines {', '.join(allowed)})")
    mv = MeshoptView(name, _mo_int(doc, ext, "buffer", ptr, 0),
                     _mo_int(doc, ext, "byteOffset", ptr, 0, default=0),
                     _mo_int(doc, ext, "byteLength", ptr, 1),
                     _mo_int(doc, ext, "byteStride", ptr, 1), _mo_int(doc, ext, "count", ptr, 1),
                     mode, filt)
    problem = _meshopt_layout_problem(mv)
    if problem:
        raise doc.error(Code.MESHOPT, ptr, problem)
    decoded = mv.count * mv.stride
    if decoded > doc.limits.max_buffer_bytes:
        raise doc.error(Code.LIMIT, f"{ptr}/count", f"{mv.count} x {mv.stride} bytes decode to "
                        f"{decoded} bytes, limit {doc.limits.max_buffer_bytes}")
    if type(view.byteLength) is int and view.byteLength != decoded:
        raise doc.error(Code.MESHOPT, ptr, f"count {mv.count} x byteStride {mv.stride} = "
                        f"{decoded} bytes, the buffer view's byteLength is {view.byteLength}")
    return mv


def _meshopt_layout_problem(mv: MeshoptView) -> str | None:
    """The extension's rule that `mv` breaks, if any."""
    s = mv.stride
    if mv.mode == "ATTRIBUTES":
        if s % 4 or s > 256:
            return f"ATTRIBUTES needs a byteStride divisible by 4 in [4, 256], got {s}"
        need = {"OCTAHEDRAL": (4, 8), "QUATERNION": (8,), "COLOR": (4, 8)}.get(mv.filter)
        if need and s not in need:
            return f"filter {mv.filter} needs byteStride {' or '.join(map(str, need))}, got {s}"
        return None
    if s not in (2, 4):
        return f"{mv.mode} needs byteStride 2 or 4, got {s}"
    if mv.filter != "NONE":
        return f"{mv.mode} takes no filter, got {mv.filter}"
    if mv.mode == "TRIANGLES" and mv.count % 3:
        return f"TRIANGLES needs a count divisible by 3, got {mv.count}"
    return None


def meshopt_views(doc: Document) -> tuple[dict[int, MeshoptView], frozenset[int]]:
    """The compressed buffer views, checked, and the fallback buffers.

    A fallback buffer is one that the extension marks `fallback`, or one without a uri that
    only compressed views reference; no extension object may name it as its source."""
    views: dict[int, MeshoptView] = {}
    plain_refs: set[object] = set()
    for i, view in enumerate(doc.gltf.bufferViews or []):
        exts = view.extensions or {}
        names = [n for n in MESHOPT_EXTENSIONS if n in exts]
        if len(names) == 2:
            raise doc.error(Code.MESHOPT, f"/bufferViews/{i}/extensions", "a buffer view uses "
                            "EXT_meshopt_compression or KHR_meshopt_compression, not both")
        if names:
            views[i] = _meshopt_view(doc, i, names[0], exts[names[0]], view)
        else:
            plain_refs.add(view.buffer)
    buffers = doc.gltf.buffers or []
    parents = {view.buffer for i, view in enumerate(doc.gltf.bufferViews or []) if i in views}
    fallback = set()
    for b, buf in enumerate(buffers):
        flags = [(buf.extensions or {}).get(n) for n in MESHOPT_EXTENSIONS]
        marked = any(isinstance(f, dict) and f.get("fallback") is True for f in flags)
        if marked or (buf.uri is None and b in parents and b not in plain_refs):
            fallback.add(b)
    for i, mv in views.items():
        ptr = f"/bufferViews/{i}/extensions/{mv.extension}/buffer"
        if not mv.buffer < len(buffers):
            raise doc.error(Code.REFERENCE, ptr, f"buffer {mv.buffer} does not exist")
        if mv.buffer in fallback:
            raise doc.error(Code.MESHOPT, ptr, f"buffer {mv.buffer} is a fallback buffer (no "
                            "data of its own); compressed data cannot come from it")
    return views, frozenset(fallback)


def is_fallback(doc: Document, index: int) -> bool:
    """Whether buffer `index` is a meshopt fallback buffer (never read)."""
    return index in doc.fallback_buffers


def _load_buffers(doc: Document, bin_chunk: memoryview | None) -> list[memoryview]:
    out: list[memoryview] = []
    folder = doc.path.parent.resolve()
    for i, buf in enumerate(doc.gltf.buffers or []):
        ptr = f"/buffers/{i}"
        length = buf.byteLength
        if not isinstance(length, int) or isinstance(length, bool) or length < 1:
            raise doc.error(Code.SCHEMA, f"{ptr}/byteLength", f"must be an integer >= 1, got "
                            f"{length!r}")
        if length > doc.limits.max_buffer_bytes:
            raise doc.error(Code.LIMIT, f"{ptr}/byteLength", f"{length} bytes, limit "
                            f"{doc.limits.max_buffer_bytes}")
        if is_fallback(doc, i):
            data = memoryview(b"")  # filled by the compressed views only: never read
            out.append(data)
            continue
        if buf.uri is None:
            if i != 0 or bin_chunk is None:
                raise doc.error(Code.REFERENCE, ptr, "buffer without uri needs a GLB BIN chunk "
                                "(only buffer 0 may use it)")
            data = bin_chunk
        else:
            if not isinstance(buf.uri, str):
                raise doc.error(Code.SCHEMA, f"{ptr}/uri", "must be a string")
            data = memoryview(_read_uri(doc, buf.uri, f"{ptr}/uri", folder, length))
        if len(data) < length:
            raise doc.error(Code.BUFFER_BOUNDS, ptr, f"buffer holds {len(data)} bytes, "
                            f"byteLength says {length}")
        out.append(data[:length])
    return out


def _read_uri(doc: Document, uri: str, ptr: str, folder: Path, length: int) -> bytes:
    if uri.startswith("data:"):
        header, sep, payload = uri.partition(",")
        if not sep or not header.endswith(";base64"):
            raise doc.error(Code.URI_UNSUPPORTED, ptr, "only base64 data URIs are supported")
        decoded_len = len(payload) * 3 // 4
        if decoded_len > min(doc.limits.max_data_uri_bytes, length + 3):
            raise doc.error(Code.LIMIT, ptr, f"data URI decodes to ~{decoded_len} bytes, more "
                            f"than byteLength {length} or the data-URI limit")
        try:
            return base64.b64decode(payload, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise doc.error(Code.URI_UNSUPPORTED, ptr, f"bad base64 payload: {exc}") from None
    target = resolve_inside(doc, uri, ptr, folder)
    try:  # the first byteLength bytes (<= the buffer limit, checked) of a regular file
        return read_regular(target, length, count=length, ids=doc.inputs)
    except OSError as exc:
        raise doc.error(Code.IO_ERROR, ptr, f"{uri}: {reason(exc)}") from None


def resolve_inside(doc: Document, uri: str, ptr: str, folder: Path) -> Path:
    """A relative reference that stays inside the asset's folder, symlinks resolved.

    Raises `CookError` (E_URI_ESCAPE) for an absolute path, a scheme, a NUL or a path that
    leaves `folder`; buffers use it, and validate applies it to image URIs the cook never reads.
    """
    rel = unquote(uri)
    if not rel.isascii():  # a lone surrogate from a JSON escape names no file
        try:
            rel.encode("utf-8")
        except UnicodeEncodeError:
            raise doc.error(Code.URI_UNSUPPORTED, ptr, f"{uri!r} is not valid Unicode (a lone "
                            "surrogate)") from None
    if "://" in uri or ":" in rel.split("/")[0] or rel.startswith(("/", "\\")) or "\x00" in rel:
        raise doc.error(Code.URI_ESCAPE, ptr, f"{uri!r} is not a relative path inside the "
                        "asset folder")
    try:
        target = (folder / rel).resolve()
    except (RuntimeError, OSError) as exc:  # Python < 3.13 raises RuntimeError on a link loop
        raise doc.error(Code.IO_ERROR, ptr, f"{uri!r} cannot be resolved: {exc}") from None
    if not target.is_relative_to(folder):
        raise doc.error(Code.URI_ESCAPE, ptr, f"{uri!r} resolves outside the asset folder")
    return target
