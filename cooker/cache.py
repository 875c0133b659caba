"""The content-addressed cook cache: a cooked file is stored under the hash of what made it.

Why: build pipelines cook the same unchanged assets run after run. The key is the SHA-256 of
every byte the cook reads (the .gltf/.glb, every external buffer; data URIs and a GLB's BIN
chunk are inside the main file), the source's file name (the cooked metadata records it), the
canonical cook options and the cooker's identity (format version, cooker version, numpy and
Python versions, and a hash of the cooker's and runtime's own code files). Equal keys therefore
mean byte-identical outputs, so a hit is the stored file linked or copied to the output.

Layout under the cache folder (default ``$XDG_CACHE_HOME/himalaya/cook``)::

    objects/ab/<key>.hscene   the cooked bytes
    objects/ab/<key>.json     the record: SHA-256 and size of the bytes, triangles, identity

Invariants:
- Both files are written atomically (`runtime.atomic`), the record last: a record commits an
  entry. A reader therefore never sees a half-written file, and a concurrent writer of the same
  key writes the same bytes (keys are content addresses), so any interleaving stays consistent.
- Every read verifies the bytes against the record's SHA-256 and size. A truncated, corrupted or
  unreadable entry is dropped and reported as a miss: the caller cooks again; it is never served.
- Each hit stamps the record's modification time: that stamp is the entry's last use, which
  `prune` evicts by (least recently used first). Access times are never relied on (noatime).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import sys
import time
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime import format as fmt
from runtime.files import (
    TEMP_SUFFIX,
    FileId,
    check_output,
    open_regular,
    read_regular,
    read_up_to,
    reason,
    temp_prefix,
    write_atomic,
    write_output,
)

from . import __version__

KEY_DOMAIN = b"himalaya-cook cache v1\0"
ENTRY_SUFFIX = fmt.FILE_EXTENSION
RECORD_SUFFIX = ".json"
MAX_RECORD_BYTES = 16 << 20
"""An entry's record is JSON of a size, a digest and the warnings: far less than this bound,
which only keeps a damaged or hostile cache folder (a FIFO, a device) from stalling a cook."""
STALE_TEMP_SECONDS = 3600.0
"""A temporary file older than this is a crashed writer's leftover; prune removes it."""


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/himalaya/cook``, the XDG default ``~/.cache`` when it is unset."""
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "himalaya" / "cook"


# --- what the cook reads ----------------------------------------------------------------------


@dataclass(frozen=True)
class Inputs:
    """Every file a cook of `source` reads, in read order (the source first), and their bytes'
    digest. `files` is what a depfile lists; `digest` is what the cache key covers."""

    source: Path
    files: tuple[Path, ...]
    digest: bytes


class InputsUnknown(Exception):
    """The inputs cannot be determined without cooking (unreadable, malformed or too large).

    Not an error of the build: the cook itself then reads the file and reports the coded error.
    """


def read_inputs(source: str | os.PathLike[str], max_file_bytes: int = 4 << 30,
                max_buffer_bytes: int = 4 << 30, max_memory: int = 4 << 30) -> Inputs:
    """The files a cook of `source` reads and the SHA-256 over their bytes.

    Buffers resolve exactly as the cook resolves them (`gltf_io.resolve_inside`), so the key
    covers the bytes the cook will read; whole files are hashed, a superset of the cook's reads
    (a change past a buffer's `byteLength` only costs a miss). Only regular files are opened,
    non-blocking, and every read is bounded by the limit.
    """
    from .gltf_io import GLB_MAGIC, json_parse_bytes, resolve_inside

    source = Path(source)
    raw = _read_regular(source, min(max_file_bytes, max_memory))
    h = hashlib.sha256(KEY_DOMAIN)
    h.update(source.name.encode("utf-8", "surrogateescape") + b"\0")
    _update(h, raw)
    files = [source]
    json_bytes = _glb_json(raw) if raw[:4] == GLB_MAGIC.to_bytes(4, "little") else raw
    if json_parse_bytes(json_bytes) > max_memory:  # the cook refuses it unparsed (E_LIMIT)
        raise InputsUnknown(f"{source}: the JSON is too large to parse within the budget")
    try:
        obj = json.loads(json_bytes.decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InputsUnknown(f"{source}: not JSON") from exc
    buffers = obj.get("buffers", []) if isinstance(obj, dict) else []
    folder = source.parent.resolve()
    resolver = _Resolver(source)
    for i, buf in enumerate(buffers if isinstance(buffers, list) else []):
        uri = buf.get("uri") if isinstance(buf, dict) else None
        if not isinstance(uri, str) or uri.startswith("data:"):
            continue
        try:
            target = resolve_inside(resolver, uri, f"/buffers/{i}/uri", folder)  # type: ignore
        except Exception as exc:  # a refused URI: the cook reports it with its code
            raise InputsUnknown(str(exc)) from exc
        _update(h, _read_regular(target, max_buffer_bytes))
        files.append(target)
    return Inputs(source=source, files=tuple(files), digest=h.digest())


class _Resolver:
    """Stands in for a `Document` where `resolve_inside` only needs one to build its error."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def error(self, code: object, pointer: str, reason: str) -> Exception:
        return InputsUnknown(f"{self.path}: {pointer}: {reason}")


def _update(h: Any, data: bytes) -> None:
    h.update(len(data).to_bytes(8, "little"))
    h.update(data)


def _glb_json(raw: bytes) -> bytes:
    """The JSON chunk of a GLB, or `InputsUnknown` when the container is malformed."""
    if len(raw) < 20:
        raise InputsUnknown("GLB shorter than its header")
    length, kind = int.from_bytes(raw[12:16], "little"), int.from_bytes(raw[16:20], "little")
    if kind != 0x4E4F534A or length > len(raw) - 20:
        raise InputsUnknown("GLB without a JSON chunk")
    return raw[20:20 + length]


def _read_regular(path: Path, limit: int) -> bytes:
    """A regular file's bytes, at most `limit` of them; anything else is `InputsUnknown`."""
    try:
        return read_regular(path, limit)
    except OSError as exc:
        raise InputsUnknown(f"{path}: {reason(exc)}") from exc


# --- identity and keys ------------------------------------------------------------------------


@functools.cache
def cooker_identity() -> str:
    """A hash naming this exact cooker: a change to any of its code files changes it.

    The runtime's modules are included because the writer packs and checks through them.
    """
    h = hashlib.sha256(b"himalaya-cook identity v1\0")
    h.update(f"format {fmt.FORMAT_VERSION}; cooker {__version__}; numpy {np.__version__}; "
             f"python {sys.version_info[0]}.{sys.version_info[1]}\0".encode())
    for root in (Path(__file__).parent, Path(fmt.__file__).parent):  # cooker/, runtime/
        for path in sorted(root.rglob("*.py")):
            _update(h, path.relative_to(root.parent).as_posix().encode())
            _update(h, path.read_bytes())
    return h.hexdigest()


def cache_key(inputs: Inputs, canonical_options: dict[str, Any]) -> str:
    """The entry name: inputs, output-affecting options and the cooker's identity."""
    h = hashlib.sha256(KEY_DOMAIN)
    h.update(cooker_identity().encode() + b"\0")
    h.update(json.dumps(canonical_options, sort_keys=True).encode() + b"\0")
    h.update(inputs.digest)
    return h.hexdigest()


# --- entries ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Entry:
    """A verified entry: its bytes match the record's SHA-256 and size."""

    path: Path
    data: bytes
    triangles: int
    inode: tuple[int, int]  # (st_dev, st_ino) of the file that was verified
    warnings: tuple[str, ...] = ()
    """The cook's warnings, replayed on a hit so a cached cook says what a fresh one says."""


def _paths(cache_dir: Path, key: str) -> tuple[Path, Path]:
    folder = cache_dir / "objects" / key[:2]
    return folder / f"{key}{ENTRY_SUFFIX}", folder / f"{key}{RECORD_SUFFIX}"


def lookup(cache_dir: Path, key: str) -> Entry | None:
    """The verified entry for `key`, or None (absent, or found broken and dropped)."""
    blob, record = _paths(cache_dir, key)
    try:
        meta = json.loads(read_regular(record, MAX_RECORD_BYTES))  # a FIFO here must not hang
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        drop(cache_dir, key)
        return None
    entry = _verified(blob, meta)
    if entry is None:
        drop(cache_dir, key)
        return None
    with contextlib.suppress(OSError):  # the last-use stamp; a read-only cache still serves
        os.utime(record)
    return entry


def _verified(blob: Path, meta: Any) -> Entry | None:
    if not isinstance(meta, dict):
        return None
    size, digest, triangles = meta.get("bytes"), meta.get("sha256"), meta.get("triangles")
    warnings = meta.get("warnings", [])
    if not (isinstance(size, int) and isinstance(digest, str) and isinstance(triangles, int)
            and isinstance(warnings, list) and all(isinstance(w, str) for w in warnings)):
        return None
    try:
        with open_regular(blob) as (fd, st):  # never blocks on a FIFO or reads a device
            if st.st_size != size:
                return None
            data = read_up_to(fd, size + 1, size)
    except OSError:
        return None
    if len(data) != size or hashlib.sha256(data).hexdigest() != digest:
        return None
    return Entry(path=blob, data=data, triangles=triangles, inode=(st.st_dev, st.st_ino),
                 warnings=tuple(warnings))


def store(cache_dir: Path, key: str, data: bytes, triangles: int,
          warnings: Sequence[str] = ()) -> None:
    """Add an entry (bytes first, the committing record last); a failure leaves no entry."""
    blob, record = _paths(cache_dir, key)
    meta = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest(),
            "triangles": int(triangles), "warnings": list(warnings),
            "identity": cooker_identity(),
            "created": round(time.time(), 3)}
    write_atomic(blob, data)
    write_atomic(record, json.dumps(meta, sort_keys=True).encode())


def drop(cache_dir: Path, key: str) -> None:
    """Remove an entry, its record first (so no reader pairs a record with a missing file)."""
    for path in reversed(_paths(cache_dir, key)):
        with contextlib.suppress(FileNotFoundError, OSError):
            path.unlink()


def materialize(entry: Entry, output: Path, protect: Collection[FileId] = ()) -> None:
    """Write a verified entry to `output` atomically: a hard link when the entry is still the
    file that was verified, else a copy of the verified bytes. The output's modification time
    is now, so make and ninja see it as newer than the inputs it was cooked from."""
    if not _link(entry, output, protect):
        write_output(output, entry.data, protect=protect)


def _link(entry: Entry, output: Path, protect: Collection[FileId]) -> bool:
    """Hard-link the verified entry over `output` atomically; False where a link cannot be made
    (another file system, no link support) or the entry changed since it was verified."""
    if check_output(output, protect):  # a device or FIFO: the copy writes through, never links
        return False
    folder = output.parent
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f"{temp_prefix()}{os.urandom(4).hex()}{TEMP_SUFFIX}"
    try:
        os.link(entry.path, tmp)
    except OSError:
        return False
    try:
        st = os.stat(tmp)
        if (st.st_dev, st.st_ino) != entry.inode:
            os.unlink(tmp)
            return False
        os.utime(tmp)
        os.replace(tmp, output)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            return False  # the copy tries again, and reports a failure as an OutputError
        raise
    _fsync_dir(folder)
    return True


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def triangle_count(data: bytes) -> int:
    """Triangles of a cooked file, from its section table (the writer produced it)."""
    sections = np.frombuffer(data, dtype=fmt.SECTION_DTYPE, count=len(fmt.SECTION_DTYPES),
                             offset=fmt.HEADER_DTYPE.itemsize)
    row = sections[sections["kind"] == int(fmt.SectionKind.INDICES)]
    return int(row["count"][0]) // 3 if row.size else 0


# --- stats and prune --------------------------------------------------------------------------


@dataclass
class CacheStats:
    """What `cache stats` prints; `stale_entries` were made by another cooker identity."""

    path: str
    entries: int = 0
    bytes: int = 0
    stale_entries: int = 0
    stale_bytes: int = 0
    orphan_files: int = 0
    oldest_use: float | None = None
    newest_use: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class _Scanned:
    key: str
    used: float
    size: int
    stale: bool


def _scan(cache_dir: Path) -> tuple[list[_Scanned], list[Path]]:
    """Committed entries (record and file present) and orphans (a file without its partner, or
    an old temporary), sorted by key."""
    entries: list[_Scanned] = []
    orphans: list[Path] = []
    identity = cooker_identity()
    now = time.time()
    for folder in sorted((cache_dir / "objects").glob("??")):
        names = {p.name: p for p in folder.iterdir()}
        for name, path in sorted(names.items()):
            if name.startswith("."):
                if _age(path, now) > STALE_TEMP_SECONDS:
                    orphans.append(path)
                continue
            key, suffix = name.rsplit(".", 1)[0], "." + name.rsplit(".", 1)[-1]
            partner = key + (RECORD_SUFFIX if suffix == ENTRY_SUFFIX else ENTRY_SUFFIX)
            if partner not in names:
                if _age(path, now) > STALE_TEMP_SECONDS:  # a writer may be between its files
                    orphans.append(path)
                continue
            if suffix != RECORD_SUFFIX:
                continue
            entries.append(_entry_of(key, path, names[partner], identity))
    return entries, orphans


def _entry_of(key: str, record: Path, blob: Path, identity: str) -> _Scanned:
    try:
        used = record.stat().st_mtime
        size = blob.stat().st_size + record.stat().st_size
        stale = json.loads(read_regular(record, MAX_RECORD_BYTES)).get("identity") != identity
    except (OSError, ValueError, AttributeError):
        used, size, stale = 0.0, 0, True
    return _Scanned(key=key, used=used, size=size, stale=stale)


def _age(path: Path, now: float) -> float:
    try:
        return now - path.lstat().st_mtime
    except OSError:
        return 0.0


def stats(cache_dir: Path) -> CacheStats:
    """Entries, bytes and last-use range of the cache at `cache_dir` (absent: empty)."""
    out = CacheStats(path=str(cache_dir))
    entries, orphans = _scan(cache_dir)
    out.orphan_files = len(orphans)
    for e in entries:
        out.entries += 1
        out.bytes += e.size
        if e.stale:
            out.stale_entries += 1
            out.stale_bytes += e.size
    if entries:
        out.oldest_use = min(e.used for e in entries)
        out.newest_use = max(e.used for e in entries)
    return out


@dataclass
class PruneResult:
    removed_entries: int = 0
    removed_bytes: int = 0
    removed_orphans: int = 0
    kept_entries: int = 0
    kept_bytes: int = 0


def prune(cache_dir: Path, max_bytes: int) -> PruneResult:
    """Evict least-recently-used entries until the cache holds at most `max_bytes`; remove
    orphans (crashed writers' leftovers) as well."""
    entries, orphans = _scan(cache_dir)
    result = PruneResult()
    for path in orphans:
        with contextlib.suppress(OSError):
            path.unlink()
            result.removed_orphans += 1
    total = sum(e.size for e in entries)
    for e in sorted(entries, key=lambda e: (e.used, e.key)):
        if total <= max_bytes:
            break
        drop(cache_dir, e.key)
        total -= e.size
        result.removed_entries += 1
        result.removed_bytes += e.size
    result.kept_entries = len(entries) - result.removed_entries
    result.kept_bytes = total
    return result


_UNITS = {"": 1, "B": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def parse_size(text: str) -> int:
    """`2G`, `512M`, `100k`, `1.5GiB`, `4096`: binary units; raises ValueError otherwise."""
    s = text.strip().upper().removesuffix("IB").removesuffix("B")
    unit = s[-1:] if s[-1:] in _UNITS and s[-1:].isalpha() else ""
    number = s[:-1] if unit else s
    value = float(number)
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"size {text!r} must be a finite number >= 0")
    return int(value * _UNITS[unit])


def iter_keys(cache_dir: Path) -> Iterator[str]:
    """Keys of committed entries (tests and tools)."""
    yield from (e.key for e in _scan(cache_dir)[0])
