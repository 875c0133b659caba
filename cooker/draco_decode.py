"""KHR_draco_mesh_compression: a primitive's Draco blob decoded into its accessors' arrays.

Why bounded the way it is: the decoder (DracoPy, the Python binding of Google's Draco) decodes
a whole blob in C++ before anything can be checked, a tiny blob can declare a huge mesh, and
a single flipped bit in an attribute stream can keep the library busy for many seconds. So:
* the bitstream header is read here first (version 2.x, mesh, sequential or edgebreaker
  connectivity, metadata skipped) and its face and vertex counts must match the accessors'
  declared counts before any decoding; the decode's size is charged to the memory budget;
* the decode itself runs in a forked child process under a CPU-time and an address-space
  limit derived from those counts, and the parent reads back no more bytes than the arrays
  the accessors declare; a child that fails, overruns or dies is E_DRACO, the cook goes on
  bounded (where fork is unavailable the decode runs in-process, size checks still first);
* what comes back must agree with the accessors: count, type (components), componentType
  (Draco's data type), indices within range of the accessor's type.

Attributes map through the extension's attribute ids (`attributes: {"POSITION": 0}` names
Draco attribute unique id 0); the primitive's other attributes still come from their own
accessors. Decoded arrays are handed to the `AccessorReader` as the accessors' data
(`provide`), so the usual checks (NaN, index range, restart values) apply to them unchanged.
"""

from __future__ import annotations

import os
import pickle
import resource
import select
import signal
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import Code

EXTENSION = "KHR_draco_mesh_compression"

# Draco data types (draco/core/draco_types.h) -> glTF componentType.
_COMPONENT_TYPES = {1: 5120, 2: 5121, 3: 5122, 4: 5123, 6: 5125, 9: 5126}
_TYPE_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_DTYPES = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}

# Time and memory the decode may take: a base plus a share per declared face, generous for a
# slow machine (a million faces decode in about half a second here), and the decoder's own
# working memory per face on top of the arrays (measured: ~150 B per face at 10^6 faces).
DECODE_SECONDS_BASE = 2.0
DECODE_SECONDS_PER_FACE = 20e-6
DECODER_FACE_BYTES = 400
DECODER_BASE_BYTES = 64 << 20


class DracoError(ValueError):
    """A Draco blob that cannot be decoded within its declared counts."""


@dataclass(frozen=True)
class DracoHeader:
    """What the bitstream's first bytes declare."""

    version: tuple[int, int]
    method: int  # 0 sequential, 1 edgebreaker
    faces: int
    vertices: int  # the encoded vertex count (edgebreaker) or the point count (sequential)


def _varint(blob: bytes, pos: int) -> tuple[int, int]:
    value = 0
    for i in range(5):
        if pos >= len(blob):
            raise DracoError("the header ends inside a number")
        byte = blob[pos]
        pos += 1
        value |= (byte & 0x7F) << (7 * i)
        if byte < 0x80:
            return value, pos
    raise DracoError("a header number is longer than 5 bytes")


def _skip_metadata(blob: bytes, pos: int, depth: int = 0) -> int:
    """Past one metadata record (entries, then nested records), depth-limited."""
    if depth > 32:
        raise DracoError("metadata nested deeper than 32 levels")
    entries, pos = _varint(blob, pos)
    for _ in range(entries):
        for _part in range(2):  # name, then value: a length byte and that many bytes
            if pos >= len(blob):
                raise DracoError("the metadata ends early")
            pos += 1 + blob[pos]
    nested, pos = _varint(blob, pos)
    for _ in range(nested):
        if pos >= len(blob):
            raise DracoError("the metadata ends early")
        pos += 1 + blob[pos]
        pos = _skip_metadata(blob, pos, depth + 1)
    if pos > len(blob):
        raise DracoError("the metadata ends early")
    return pos


def read_header(blob: bytes) -> DracoHeader:
    """The declared counts of a Draco 2.x mesh bitstream, read without decoding it."""
    if len(blob) < 11 or blob[:5] != b"DRACO":
        raise DracoError("not a Draco bitstream (no DRACO magic)")
    version = (blob[5], blob[6])
    if version[0] != 2 or version[1] > 2:
        raise DracoError(f"Draco bitstream version {version[0]}.{version[1]}; this cooker "
                         "reads 2.0 to 2.2")
    if blob[7] != 1:
        raise DracoError("a Draco point cloud, not a mesh (point clouds are not supported)")
    method, flags = blob[8], blob[9] | (blob[10] << 8)
    if method not in (0, 1):
        raise DracoError(f"unknown Draco connectivity method {method}")
    pos = 11
    if flags & 0x8000:  # metadata: per-attribute records, then the geometry's
        n, pos = _varint(blob, pos)
        for _ in range(n):
            _, pos = _varint(blob, pos)
            pos = _skip_metadata(blob, pos)
        pos = _skip_metadata(blob, pos)
    if method == 1:
        pos += 1  # the traversal decoder type
        if version < (2, 2):
            _, pos = _varint(blob, pos)  # new vertices (2.0 and 2.1 only)
        vertices, pos = _varint(blob, pos)
        faces, pos = _varint(blob, pos)
    else:
        faces, pos = _varint(blob, pos)
        vertices, pos = _varint(blob, pos)
    if method == 1 and vertices > 3 * faces:
        raise DracoError(f"{vertices} encoded vertices for {faces} faces")
    return DracoHeader(version, method, faces, vertices)


def _decode_here(blob: bytes) -> tuple[np.ndarray, dict[int, tuple[int, np.ndarray]]]:
    """(faces (F, 3) uint32, {unique id: (Draco data type, (N, C) array)}) by DracoPy."""
    import DracoPy

    try:
        mesh = DracoPy.decode(blob)
    except Exception as exc:  # noqa: BLE001 - the binding raises its own types and ValueError
        raise DracoError(f"the Draco decoder refused the blob: {exc}") from None
    faces = getattr(mesh, "faces", None)
    if faces is None:
        raise DracoError("the blob decodes to a point cloud, not a mesh")
    attrs = {int(a["unique_id"]): (int(a["data_type"]), np.asarray(a["data"]))
             for a in mesh.attributes}
    return np.asarray(faces, dtype=np.uint32).reshape(-1, 3), attrs


def _child(blob: bytes, write_fd: int, cpu_seconds: int, address_bytes: int) -> None:
    """In the forked child: limit ourselves, decode, send the arrays back, exit."""
    try:
        for kind, soft in ((resource.RLIMIT_CPU, cpu_seconds), (resource.RLIMIT_AS,
                                                                 address_bytes)):
            hard = resource.getrlimit(kind)[1]  # never above a limit set on us already
            soft = soft if hard == resource.RLIM_INFINITY else min(soft, hard)
            resource.setrlimit(kind, (soft, hard))
        try:
            result: Any = ("ok", _decode_here(blob))
        except DracoError as exc:
            result = ("error", str(exc))
        except MemoryError:
            result = ("error", "the decode needs more memory than its declared counts allow")
        data = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
        view = memoryview(data)
        while view:
            view = view[os.write(write_fd, view):]
    finally:
        os._exit(0)


def _address_space() -> int:
    """This process's virtual size (the child inherits it; its limit is this plus the decode)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            return int(f.read().split()[0]) * resource.getpagesize()
    except (OSError, ValueError, IndexError):
        return 0


def decode(blob: bytes, faces: int, max_result_bytes: int, isolate: bool = True
           ) -> tuple[np.ndarray, dict[int, tuple[int, np.ndarray]]]:
    """Decode `blob`, whose header declared `faces`, returning at most `max_result_bytes` of
    arrays; in a limited child process where the platform forks (see the module docstring)."""
    seconds = DECODE_SECONDS_BASE + DECODE_SECONDS_PER_FACE * faces
    if not isolate or not hasattr(os, "fork") or _address_space() == 0:
        return _decode_here(blob)
    import DracoPy  # noqa: F401 - imported once here, inherited by every child

    work = DECODER_BASE_BYTES + DECODER_FACE_BYTES * faces + 3 * max_result_bytes
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child's lines run in another process
        os.close(read_fd)
        _child(blob, write_fd, int(seconds) + 1, _address_space() + work)
    os.close(write_fd)
    outcome: tuple[bytes | None, str | None] | None = None
    try:
        outcome = _collect(read_fd, pid, seconds, max_result_bytes + (1 << 20))
    finally:
        os.close(read_fd)
        if outcome is None:  # interrupted (a signal, an alarm): the child never outlives us
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
    data, problem = outcome
    if problem or data is None:
        raise DracoError(problem or "the decoder sent nothing back")
    status, payload = pickle.loads(data)  # noqa: S301 - our own child's bytes
    if status != "ok":
        raise DracoError(payload)
    return payload


def _collect(fd: int, pid: int, seconds: float, limit: int) -> tuple[bytes | None, str | None]:
    """(the child's reply, None), or (None, what went wrong), within `seconds` and `limit`
    bytes; the child has been reaped when this returns."""
    chunks: list[bytes] = []
    size = 0
    deadline = time.monotonic() + seconds + 1.0
    problem = None
    while True:
        left = deadline - time.monotonic()
        ready = select.select([fd], [], [], max(left, 0))[0] if left > 0 else []
        if not ready:
            problem = f"the decode took longer than {seconds:.1f} s"
            break
        chunk = os.read(fd, 1 << 20)
        if not chunk:
            break
        size += len(chunk)
        if size > limit:
            problem = "the decode returned more data than the accessors declare"
            break
        chunks.append(chunk)
    if problem:
        os.kill(pid, signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    if problem:
        return None, problem
    if not chunks:
        why = (f"signal {os.WTERMSIG(status)}" if os.WIFSIGNALED(status)
               else f"exit status {os.WEXITSTATUS(status)}")
        return None, f"the decoder stopped ({why}): out of time or memory, or crashed"
    return b"".join(chunks), None


# --- the glTF side ------------------------------------------------------------------------------

def draco_extension(doc: Any, prim: Any, ptr: str) -> dict[str, Any] | None:
    """A primitive's Draco extension object, type-checked; None when it has none."""
    ext = (prim.extensions or {}).get(EXTENSION) if isinstance(prim.extensions, dict) else None
    if ext is None:
        return None
    eptr = f"{ptr}/extensions/{EXTENSION}"
    if not isinstance(ext, dict):
        raise doc.error(Code.SCHEMA, eptr, "must be a JSON object")
    view = ext.get("bufferView")
    if type(view) is not int or view < 0:
        raise doc.error(Code.SCHEMA, f"{eptr}/bufferView", "must be an integer >= 0")
    attrs = ext.get("attributes")
    if not isinstance(attrs, dict) or not attrs:
        raise doc.error(Code.SCHEMA, f"{eptr}/attributes", "must be a non-empty object")
    for name, uid in attrs.items():
        if type(uid) is not int or uid < 0:
            raise doc.error(Code.SCHEMA, f"{eptr}/attributes/{name}", "must be an integer >= 0")
    return ext


def decode_draco(doc: Any, reader: Any, ptr: str, prim: Any) -> None:
    """A Draco primitive's blob decoded, its arrays handed to `reader` as its accessors' data;
    nothing for a primitive without the extension."""
    ext = draco_extension(doc, prim, ptr)
    if ext is not None:
        decode_primitive(doc, reader, ptr, prim, ext)


def predecode(doc: Any, reader: Any) -> set[int]:
    """Decode every Draco primitive into `reader` ahead of the primitives' own reading, and
    return every accessor a Draco primitive maps (indices and mapped attributes).

    Why validate needs it: it checks every accessor's data and bounds before reading the
    primitives. A Draco accessor has no data of its own, and its declared min/max describe
    what the encoder was given, before Draco's lossy quantization: such an accessor is checked
    through its primitive (E_DRACO and the primitive checks), not by bounds. A blob that does
    not decode is left to the primitive's own reading, which reports why."""
    from .errors import CookError

    mapped: set[int] = set()
    for m, mesh in enumerate(doc.gltf.meshes or []):
        for p, prim in enumerate(mesh.primitives or []):
            ext = (prim.extensions or {}).get(EXTENSION) if isinstance(
                prim.extensions, dict) else None
            if not isinstance(ext, dict):
                continue
            attrs = prim.attributes if isinstance(prim.attributes, dict) else vars(
                prim.attributes)
            names = ext.get("attributes") if isinstance(ext.get("attributes"), dict) else {}
            mapped.update(a for a in [prim.indices, *(attrs.get(n) for n in names)]
                          if type(a) is int)
            try:
                decode_draco(doc, reader, f"/meshes/{m}/primitives/{p}", prim)
            except CookError:
                pass
    return mapped


def decode_primitive(doc: Any, reader: Any, ptr: str, prim: Any, ext: dict[str, Any]) -> None:
    """Decode the primitive's blob and hand its arrays to `reader` as the accessors' data
    (once: a primitive whose indices already hold this blob's decode is not decoded again)."""
    eptr = f"{ptr}/extensions/{EXTENSION}"
    key = ("draco", ext["bufferView"])
    if type(prim.indices) is int and reader.source_of(prim.indices) == key:
        return
    raw_attrs = prim.attributes if isinstance(prim.attributes, dict) else vars(prim.attributes)
    targets: dict[int, tuple[str, int]] = {}  # unique id -> (semantic, accessor)
    for name, uid in ext["attributes"].items():
        acc = raw_attrs.get(name)
        if acc is None:
            raise doc.error(Code.DRACO, f"{eptr}/attributes/{name}", f"{name} is not an "
                            "attribute of the primitive")
        if uid in targets:
            raise doc.error(Code.DRACO, f"{eptr}/attributes/{name}", f"Draco attribute {uid} "
                            f"is mapped twice ({targets[uid][0]} and {name})")
        targets[uid] = (name, acc)
    if prim.indices is None:
        raise doc.error(Code.DRACO, f"{ptr}/indices", "a Draco mesh primitive needs an "
                        "indices accessor")
    blob = bytes(reader.view_bytes(ext["bufferView"], f"{eptr}/bufferView"))
    n_idx = reader.count(prim.indices, f"{ptr}/indices")
    counts = {uid: reader.count(acc, f"{ptr}/attributes/{name}")
              for uid, (name, acc) in targets.items()}
    try:
        header = read_header(blob)
    except DracoError as exc:
        raise doc.error(Code.DRACO, eptr, str(exc)) from None
    if header.faces * 3 != n_idx:
        raise doc.error(Code.DRACO, eptr, f"the blob declares {header.faces} faces, the "
                        f"indices accessor {n_idx} indices")
    accessors = doc.gltf.accessors
    result_bytes = header.faces * 12 + sum(
        counts[uid] * _TYPE_COMPONENTS.get(accessors[acc].type, 16) * 8
        for uid, (_, acc) in targets.items())
    doc.budget.charge(result_bytes + DECODER_FACE_BYTES * header.faces, eptr,
                      f"decoding a Draco mesh of {header.faces} faces")
    try:
        faces, attrs = decode(blob, header.faces, 4 * result_bytes)
    except DracoError as exc:
        raise doc.error(Code.DRACO, eptr, str(exc)) from None
    reader.provide(prim.indices, _indices(doc, ptr, accessors[prim.indices], faces, n_idx), key)
    for uid, (name, acc) in targets.items():
        apt = f"{eptr}/attributes/{name}"
        if uid not in attrs:
            raise doc.error(Code.DRACO, apt, f"the blob has no attribute with id {uid}")
        reader.provide(acc, _attribute(doc, apt, accessors[acc], *attrs[uid]), key)


def _indices(doc: Any, ptr: str, acc: Any, faces: np.ndarray, n_idx: int) -> np.ndarray:
    flat = faces.reshape(-1)
    if flat.shape[0] != n_idx:
        raise doc.error(Code.DRACO, f"{ptr}/indices", f"the blob decodes to {flat.shape[0]} "
                        f"indices, the accessor declares {n_idx}")
    dtype = np.dtype(_DTYPES.get(acc.componentType, "<u4"))
    if dtype.kind != "u":
        raise doc.error(Code.ACCESSOR, f"{ptr}/indices", "indices must be SCALAR "
                        "UNSIGNED_BYTE/SHORT/INT")
    if flat.size and int(flat.max()) > np.iinfo(dtype).max:
        raise doc.error(Code.DRACO, f"{ptr}/indices", f"decoded index {int(flat.max())} does "
                        f"not fit the accessor's componentType {acc.componentType}")
    return flat.astype(dtype).reshape(-1, 1)


def _attribute(doc: Any, apt: str, acc: Any, data_type: int, data: np.ndarray) -> np.ndarray:
    """The decoded attribute as the accessor declares it, or E_DRACO saying what differs."""
    ctype = _COMPONENT_TYPES.get(data_type)
    ncomp = _TYPE_COMPONENTS.get(acc.type)
    data = data.reshape(data.shape[0], -1)
    problems = []
    if data.shape[0] != acc.count:
        problems.append(f"{data.shape[0]} elements, the accessor declares {acc.count}")
    if data.shape[1] != ncomp:
        problems.append(f"{data.shape[1]} components, the accessor's type {acc.type} has "
                        f"{ncomp}")
    if ctype != acc.componentType:
        problems.append(f"Draco data type {data_type} (componentType {ctype}), the accessor "
                        f"declares {acc.componentType}")
    if acc.normalized and ctype == 5126:
        problems.append("normalized float components")
    if problems:
        raise doc.error(Code.DRACO, apt, "the decoded attribute disagrees with its accessor: "
                        + "; ".join(problems))
    return np.ascontiguousarray(data.astype(_DTYPES[ctype]))
