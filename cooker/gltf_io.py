"""Read a glTF 2.0 asset (.gltf or .glb) and every buffer it references, within limits.

Why this is its own stage: it is the trust boundary. Everything after it may assume that the JSON
parsed, that each buffer is in memory with at least its declared `byteLength`, and that no URI
left the asset's folder. Sizes are checked before anything is allocated: a GLB chunk length, a
data URI's decoded length and an external file's size are compared with the configured limits
first. pygltflib turns the JSON into typed records; the GLB container is parsed here so that its
chunk lengths are bounds-checked before any slice is taken.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import functools
import json
import os
import struct
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import unquote

from pygltflib import GLTF2, Attributes

from .errors import Code, CookError

GLB_MAGIC = 0x46546C67  # 'glTF'
GLB_CHUNK_JSON = 0x4E4F534A
GLB_CHUNK_BIN = 0x004E4942

SUPPORTED_EXTENSIONS = frozenset({
    "KHR_mesh_quantization",
    "EXT_mesh_gpu_instancing",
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
    """Upper bounds on untrusted sizes; each can be raised from the CLI."""

    max_file_bytes: int = 4 << 30
    max_buffer_bytes: int = 4 << 30
    max_data_uri_bytes: int = 512 << 20
    max_accessor_elements: int = 1 << 26  # 1 GiB of VEC4 floats; --max-elements raises it
    max_nodes: int = 1 << 22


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

    @property
    def name(self) -> str:
        return self.path.name

    def error(self, code: Code, pointer: str, reason: str) -> CookError:
        return CookError(code, str(self.path), pointer, reason)


def load(path: str | os.PathLike[str], limits: Limits | None = None) -> Document:
    """Parse `path` and load its buffers; raise `CookError` for anything unreadable or unsafe."""
    limits = limits or Limits()
    path = Path(path)
    where = str(path)
    try:
        size = path.stat().st_size
        if size > limits.max_file_bytes:
            raise CookError(Code.LIMIT, where, "", f"file is {size} bytes, limit "
                            f"{limits.max_file_bytes}")
        raw = path.read_bytes()
    except OSError as exc:
        raise CookError(Code.IO_ERROR, where, "", exc.strerror or str(exc)) from None

    bin_chunk: memoryview | None = None
    if raw[:4] == struct.pack("<I", GLB_MAGIC):
        json_bytes, bin_chunk = _split_glb(raw, where)
    else:
        json_bytes = raw
    obj, gltf = _parse_json(json_bytes, where)
    doc = Document(path=path, gltf=gltf, buffers=[], source_bytes=raw, raw_json=obj,
                   limits=limits)
    _check_asset(doc)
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


def _parse_json(json_bytes: bytes, where: str) -> tuple[dict[str, Any], GLTF2]:
    try:
        text = json_bytes.decode("utf-8-sig")
        obj = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise CookError(Code.JSON_INVALID, where, "", f"not UTF-8 JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise CookError(Code.JSON_INVALID, where, "", "top-level JSON value is not an object")
    _check_json_shape(obj, where)
    try:
        return obj, _build(GLTF2, obj)
    except (TypeError, ValueError, AttributeError) as exc:
        raise CookError(Code.SCHEMA, where, "", f"glTF JSON does not match the schema: "
                        f"{type(exc).__name__}: {exc}") from None


def _build(cls: type, value: Any) -> Any:
    """pygltflib's record classes built straight from the JSON values.

    Why not `GLTF2.from_dict`: its dataclasses_json path costs ~2 ms per object (1.2 s of a
    1.45 s BrainStem cook went there); constructing the same dataclasses from their type hints
    is ~100x faster and yields identical objects. Unknown keys are dropped, as pygltflib does;
    values keep their JSON types, which the stages check where they read them.
    """
    if not isinstance(value, dict):
        raise TypeError(f"{cls.__name__} must be a JSON object, got {type(value).__name__}")
    kwargs = {}
    for name, (kind, inner) in _record_fields(cls).items():
        if name not in value:
            continue
        v = value[name]
        if kind == "record" and v is not None:
            v = _build(inner, v)
        elif kind == "list" and v is not None:
            if not isinstance(v, list):
                raise TypeError(f"{cls.__name__}.{name} must be an array")
            v = [_build(inner, item) for item in v]
        kwargs[name] = v
    return cls(**kwargs)


@functools.cache
def _record_fields(cls: type) -> dict[str, tuple[str, type | None]]:
    """Per field: ('record', cls) for a nested record, ('list', cls) for a list of records,
    ('plain', None) otherwise. Primitive attributes stay a plain dict (custom names allowed)."""
    out: dict[str, tuple[str, type | None]] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        origin = typing.get_origin(hint)
        target = hint if origin is None else (args[0] if args else None)
        if origin is typing.Union and target is not None and typing.get_origin(target) is list:
            origin, target = list, typing.get_args(target)[0]
        is_record = dataclasses.is_dataclass(target) and target is not Attributes
        if is_record and origin is list:
            out[f.name] = ("list", target)
        elif is_record:
            out[f.name] = ("record", target)
        else:
            out[f.name] = ("plain", None)
    return out


_ARRAY_PROPS = ("accessors", "bufferViews", "buffers", "meshes", "nodes", "scenes", "materials",
                "textures", "images", "samplers", "cameras", "skins", "animations",
                "extensionsUsed", "extensionsRequired")


def _check_json_shape(obj: dict[str, Any], where: str) -> None:
    """Top-level types, checked before pygltflib sees them (it coerces too much to rely on)."""
    for key in _ARRAY_PROPS:
        if key in obj and not isinstance(obj[key], list):
            raise CookError(Code.SCHEMA, where, f"/{key}", "must be an array")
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
        for j, prim in enumerate(prims):
            if not isinstance(prim, dict) or not isinstance(prim.get("attributes"), dict):
                raise CookError(Code.SCHEMA, where, f"/meshes/{i}/primitives/{j}",
                                "a primitive must be an object with an attributes object")


def _check_asset(doc: Document) -> None:
    version = str(doc.gltf.asset.version or "")
    if not version.startswith("2."):
        raise doc.error(Code.ASSET_VERSION, "/asset/version", f"glTF version {version!r}, "
                        "this cooker reads 2.x")
    for i, ext in enumerate(doc.gltf.extensionsRequired or []):
        if ext not in SUPPORTED_EXTENSIONS:
            raise doc.error(Code.UNSUPPORTED_EXTENSION, f"/extensionsRequired/{i}",
                            f"required extension {ext} is not supported by this cooker")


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
    try:
        size = target.stat().st_size
        if size > doc.limits.max_buffer_bytes:
            raise doc.error(Code.LIMIT, ptr, f"{target.name} is {size} bytes, limit "
                            f"{doc.limits.max_buffer_bytes}")
        with target.open("rb") as f:
            return f.read(length)
    except OSError as exc:
        raise doc.error(Code.IO_ERROR, ptr, f"{uri}: {exc.strerror or exc}") from None


def resolve_inside(doc: Document, uri: str, ptr: str, folder: Path) -> Path:
    """A relative reference that stays inside the asset's folder, symlinks resolved.

    Raises `CookError` (E_URI_ESCAPE) for an absolute path, a scheme, a NUL or a path that
    leaves `folder`; buffers use it, and validate applies it to image URIs the cook never reads.
    """
    rel = unquote(uri)
    if "://" in uri or ":" in rel.split("/")[0] or rel.startswith(("/", "\\")) or "\x00" in rel:
        raise doc.error(Code.URI_ESCAPE, ptr, f"{uri!r} is not a relative path inside the "
                        "asset folder")
    target = (folder / rel).resolve()
    if not target.is_relative_to(folder):
        raise doc.error(Code.URI_ESCAPE, ptr, f"{uri!r} resolves outside the asset folder")
    return target
