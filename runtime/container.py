"""The `.hscene` container, both directions: tables to file bytes, and file bytes to table views.

Why the writer lives beside its reader: the layout rules (header, section table, 256-byte
alignment, zeroed padding, CRCs, the input-hash field) are one contract, `runtime.format`'s, and
keeping both directions in one module keeps them from drifting. The cooker hands tables to
`build_scene_bytes`/`write_scene`; tests, benchmarks and other tools write files the same way
without the cooker.

Two layers:

* `pack` / `unpack` are the container alone: they know section kinds, dtypes and the byte layout,
  nothing of what the tables mean. `pack` is public so that tests can write a well-formed
  container around tables the runtime must reject.
* `build_scene_bytes` / `write_scene` first run `runtime.checks` on the tables, header flags and
  metadata, so a file they write is one `runtime.open` accepts, by construction.

Invariants of `pack`'s output (what `unpack` checks): sections in `SECTION_DTYPES` order, each at a
multiple of `SECTION_ALIGNMENT`, every padding byte zero, no trailing bytes; ``header_crc`` is the
CRC-32 of the header (``header_crc`` zeroed) and the section table; each entry's ``crc`` is the
CRC-32 of its section's bytes.
"""

from __future__ import annotations

import json
import mmap
import os
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import format as fmt
from .checks import (
    SceneCode,
    SceneFormatError,
    check_header_flags,
    check_tables,
    decode_metadata,
)
from .files import write_atomic

INPUT_HASH_BYTES = fmt.HEADER_DTYPE["input_hash"].shape[0]
TABLE_END = fmt.HEADER_DTYPE.itemsize + len(fmt.SECTION_DTYPES) * fmt.SECTION_DTYPE.itemsize
"""Where the section table of a version-1 file ends (the first section starts aligned after)."""
_CRC_AT = fmt.HEADER_DTYPE.fields["header_crc"][1]


@dataclass(frozen=True)
class WriteStats:
    file_bytes: int
    section_bytes: dict[str, int]


def encode_metadata(metadata: Mapping[str, Any]) -> np.ndarray:
    """Canonical JSON (sorted keys, no whitespace variation) so equal inputs give equal bytes."""
    text = json.dumps(metadata, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False)
    try:
        data = text.encode("utf-8")
    except UnicodeEncodeError:
        # A lone UTF-16 surrogate (a glTF name or extension string can hold one) has no UTF-8
        # form: it is stored as U+FFFD, the replacement the readers of names already show.
        data = text.encode("utf-16", "surrogatepass").decode("utf-16", "replace").encode("utf-8")
    return np.frombuffer(data, dtype=np.uint8)


def build_scene_bytes(tables: Mapping[fmt.SectionKind, np.ndarray], *, flags: int,
                      input_hash: bytes) -> bytes:
    """The file bytes of a scene, refused with `SceneFormatError` if `runtime.open` would refuse
    them: the writer runs the readers' own checks, so no writer can produce a file they reject."""
    _check_kinds(tables)
    K = fmt.SectionKind
    out = SceneBuffer(tables[K.VERTICES].shape[0], tables[K.INDICES].shape[0])
    out.vertices[:] = tables[K.VERTICES].reshape(-1)
    out.indices[:] = tables[K.INDICES].reshape(-1)
    return bytes(out.finish({k: v for k, v in tables.items() if k not in _BULK},
                            flags=flags, input_hash=input_hash))


_BULK = (fmt.SectionKind.VERTICES, fmt.SectionKind.INDICES)
"""The sections that grow with the geometry; they lead the file, so their offsets depend on
their own sizes alone."""


class SceneBuffer:
    """A scene file built in place: the cook writes vertices and indices straight into the file's
    bytes, one mesh at a time, then hands over the small tables (`finish`).

    Why: the vertex and index sections are most of a file. Concatenating the meshes, then
    packing the tables into a buffer, then copying that into `bytes` held four copies of them
    at once; here each byte of geometry exists once (and in the mesh it is copied from, until
    the caller drops that). Same layout as `pack`, so the same bytes.
    """

    def __init__(self, vertex_count: int, index_count: int) -> None:
        K = fmt.SectionKind
        vstart = fmt.align_up(TABLE_END)
        vbytes = vertex_count * fmt.SECTION_DTYPES[K.VERTICES].itemsize
        istart = fmt.align_up(vstart + vbytes)
        ibytes = index_count * fmt.SECTION_DTYPES[K.INDICES].itemsize
        self._end = istart + ibytes
        self._bulk_counts = {K.VERTICES: vertex_count, K.INDICES: index_count}
        self._data = bytearray(self._end)  # zero-filled: every padding byte is initialised
        self.vertices = np.frombuffer(self._data, fmt.SECTION_DTYPES[K.VERTICES], vertex_count,
                                      vstart)
        """The vertex section, writable; fill it before `finish`."""
        self.indices = np.frombuffer(self._data, fmt.SECTION_DTYPES[K.INDICES], index_count,
                                     istart)
        """The index section, writable; fill it before `finish`."""

    def finish(self, tables: Mapping[fmt.SectionKind, np.ndarray], *, flags: int,
               input_hash: bytes) -> bytearray:
        """Append the other sections, check everything as `build_scene_bytes` does, write the
        header last; return the file's bytes (this object's buffer, no copy).

        `tables` holds every kind but vertices and indices. Refused with `SceneFormatError`
        where `runtime.open` would refuse the file; the checks read the sections in the buffer,
        so what is checked is what is written.
        """
        where = "<tables to write>"
        check_header_flags(flags, where)
        if len(input_hash) != INPUT_HASH_BYTES:
            raise ValueError(f"input_hash must be {INPUT_HASH_BYTES} bytes (SHA-256)")
        rest = [k for k in fmt.SECTION_DTYPES if k not in _BULK]
        _check_kinds({**tables, fmt.SectionKind.VERTICES: self.vertices,
                      fmt.SectionKind.INDICES: self.indices})
        data, cursor = self._data, self._end
        del self.vertices, self.indices, self._data  # views pin the buffer's size
        tail = bytearray()
        for kind in rest:
            arr = np.ascontiguousarray(tables[kind]).reshape(-1)
            offset = fmt.align_up(cursor)
            tail.extend(bytes(offset - cursor))
            tail.extend(arr.view(np.uint8).data)
            cursor = offset + arr.nbytes
        try:
            data.extend(tail)  # in place where the allocator can grow the block
        except BufferError:  # a caller still holds a view of the geometry: grow a copy
            data = bytearray(data)
            data.extend(tail)
        del tail
        counts = {k: int(tables[k].size) for k in rest}
        counts.update(self._bulk_counts)
        sections, views = _layout(data, counts)
        check_tables(views, where)
        decode_metadata(views[fmt.SectionKind.METADATA], where)
        header = np.zeros(1, dtype=fmt.HEADER_DTYPE)
        header[0] = (fmt.MAGIC, fmt.FORMAT_VERSION, flags, len(data), len(sections), 0,
                     np.frombuffer(input_hash, dtype=np.uint8))
        data[:fmt.HEADER_DTYPE.itemsize] = header.tobytes()
        data[fmt.HEADER_DTYPE.itemsize:TABLE_END] = sections.tobytes()
        crc = zlib.crc32(memoryview(data)[:TABLE_END])
        data[_CRC_AT:_CRC_AT + 4] = np.uint32(crc).astype("<u4").tobytes()
        return data


def _layout(data: bytearray, counts: Mapping[fmt.SectionKind, int]
            ) -> tuple[np.ndarray, dict[fmt.SectionKind, np.ndarray]]:
    """The section table (with CRCs) and a read view per section of a file laid out as `pack`
    lays it out, from every section's element count."""
    sections = np.zeros(len(fmt.SECTION_DTYPES), dtype=fmt.SECTION_DTYPE)
    views: dict[fmt.SectionKind, np.ndarray] = {}
    cursor = TABLE_END
    for i, (kind, dtype) in enumerate(fmt.SECTION_DTYPES.items()):
        offset, count = fmt.align_up(cursor), counts[kind]
        views[kind] = view = np.frombuffer(data, dtype, count, offset)
        sections[i] = (int(kind), zlib.crc32(view.data), offset, view.nbytes, count,
                       dtype.itemsize)
        cursor = offset + view.nbytes
    return sections, views


def write_scene(path: str | os.PathLike[str], tables: Mapping[fmt.SectionKind, np.ndarray], *,
                flags: int, input_hash: bytes) -> WriteStats:
    """Check, build and atomically write a scene file; return its size and section byte counts."""
    data = build_scene_bytes(tables, flags=flags, input_hash=input_hash)
    write_atomic(path, data)
    return WriteStats(file_bytes=len(data),
                      section_bytes={k.name.lower(): int(tables[k].nbytes) for k in tables})


def pack(tables: Mapping[fmt.SectionKind, np.ndarray], *, flags: int, input_hash: bytes) -> bytes:
    """Lay out header, section table and sections exactly as `runtime.format` defines them."""
    _check_kinds(tables)
    if len(input_hash) != INPUT_HASH_BYTES:
        raise ValueError(f"input_hash must be {INPUT_HASH_BYTES} bytes (SHA-256)")
    kinds = list(fmt.SECTION_DTYPES)
    arrays = [np.ascontiguousarray(tables[kind]).reshape(-1) for kind in kinds]

    sections = np.zeros(len(kinds), dtype=fmt.SECTION_DTYPE)
    cursor = TABLE_END
    for i, (kind, arr) in enumerate(zip(kinds, arrays, strict=True)):
        offset = fmt.align_up(cursor)
        sections[i] = (int(kind), zlib.crc32(arr.data), offset, arr.nbytes, arr.shape[0],
                       arr.dtype.itemsize)
        cursor = offset + arr.nbytes
    file_size = cursor

    out = bytearray(file_size)  # zero-filled: every padding byte is initialised
    header = np.zeros(1, dtype=fmt.HEADER_DTYPE)
    header[0] = (fmt.MAGIC, fmt.FORMAT_VERSION, flags, file_size, len(kinds), 0,
                 np.frombuffer(input_hash, dtype=np.uint8))
    out[:fmt.HEADER_DTYPE.itemsize] = header.tobytes()
    out[fmt.HEADER_DTYPE.itemsize:TABLE_END] = sections.tobytes()
    out[_CRC_AT:_CRC_AT + 4] = np.uint32(zlib.crc32(out[:TABLE_END])).astype("<u4").tobytes()
    view = memoryview(out)
    for entry, arr in zip(sections, arrays, strict=True):
        start = int(entry["offset"])
        view[start:start + arr.nbytes] = arr.view(np.uint8).data
    return bytes(out)


def _check_kinds(tables: Mapping[fmt.SectionKind, np.ndarray]) -> None:
    """Every section kind present with its dtype: a caller's bug, not a file's (so not coded)."""
    if set(tables) != set(fmt.SECTION_DTYPES):
        missing = sorted(k.name for k in set(fmt.SECTION_DTYPES) - set(tables))
        raise ValueError(f"scene tables missing sections: {missing}")
    for kind, dtype in fmt.SECTION_DTYPES.items():
        if tables[kind].dtype != dtype:
            raise TypeError(f"section {kind.name} has dtype {tables[kind].dtype}, "
                            f"expected {dtype}")


def unpack(path: str | os.PathLike[str], buf: mmap.mmap | bytes, verify_checksums: bool = True
           ) -> tuple[np.void, np.ndarray, dict[fmt.SectionKind, np.ndarray]]:
    """Header, section table and a zero-copy view per section of the container in `buf`.

    Checks the container only (magic, version, sizes, order, alignment, padding, CRCs unless
    `verify_checksums` is False); what the tables mean is `runtime.checks`' business.
    """
    size = len(buf)

    def fail(reason: str, code: SceneCode = SceneCode.STRUCTURE) -> SceneFormatError:
        return SceneFormatError(path, reason, code)

    if size < fmt.HEADER_DTYPE.itemsize:
        raise fail(f"file is {size} bytes, shorter than the header")
    # One private copy of the header and section table: every check below and the returned
    # header and table read it, so a file rewritten in place while it is read (a shared mapping
    # shows the new bytes) cannot make the table a loader trusts differ from the one checked.
    table = bytes(buf[:min(size, TABLE_END)])
    header = np.frombuffer(table, dtype=fmt.HEADER_DTYPE, count=1)[0]
    if table[:len(fmt.MAGIC)] != fmt.MAGIC:
        raise fail("not a .hscene file (bad magic)", SceneCode.MAGIC)
    if int(header["version"]) != fmt.FORMAT_VERSION:
        raise fail(f"format version {int(header['version'])}, this runtime reads "
                   f"{fmt.FORMAT_VERSION}", SceneCode.VERSION)
    if int(header["file_size"]) != size:
        raise fail(f"header says {int(header['file_size'])} bytes, file has {size}")
    check_header_flags(int(header["flags"]), path)
    n = int(header["section_count"])
    table_end = fmt.HEADER_DTYPE.itemsize + n * fmt.SECTION_DTYPE.itemsize
    if n != len(fmt.SECTION_DTYPES) or table_end > size:
        raise fail(f"section count {n}, expected {len(fmt.SECTION_DTYPES)}")
    raw_header = bytearray(table[:table_end])
    raw_header[_CRC_AT:_CRC_AT + 4] = bytes(4)  # header_crc itself is not covered
    if zlib.crc32(raw_header) != int(header["header_crc"]):
        raise fail("header or section table checksum mismatch", SceneCode.CHECKSUM)
    sections = np.frombuffer(table, dtype=fmt.SECTION_DTYPE, count=n,
                             offset=fmt.HEADER_DTYPE.itemsize)
    views = _section_views(buf, sections, table_end, verify_checksums, fail)
    return header, sections, views


def _section_views(buf: mmap.mmap | bytes, sections: np.ndarray, table_end: int, verify: bool,
                   fail: Any) -> dict[fmt.SectionKind, np.ndarray]:
    size = len(buf)
    views: dict[fmt.SectionKind, np.ndarray] = {}
    cursor = table_end
    for entry, kind in zip(sections, fmt.SECTION_DTYPES, strict=True):
        if int(entry["kind"]) != kind:
            raise fail(f"section {kind.name} missing or out of order (found kind "
                       f"{int(entry['kind'])})")
        offset, nbytes = int(entry["offset"]), int(entry["byte_size"])
        count, stride = int(entry["count"]), int(entry["stride"])
        dtype = fmt.SECTION_DTYPES[kind]
        if stride != dtype.itemsize or count * stride != nbytes:
            raise fail(f"section {kind.name}: stride {stride} x count {count} != {nbytes} bytes")
        if offset % fmt.SECTION_ALIGNMENT or offset < cursor or offset + nbytes > size:
            raise fail(f"section {kind.name}: offset {offset} misaligned or out of bounds")
        if any(buf[cursor:offset]):
            raise fail(f"non-zero padding before section {kind.name}")
        if verify and zlib.crc32(memoryview(buf)[offset:offset + nbytes]) != int(entry["crc"]):
            raise fail(f"section {kind.name}: checksum mismatch", SceneCode.CHECKSUM)
        views[kind] = np.frombuffer(buf, dtype=dtype, count=count, offset=offset)
        cursor = offset + nbytes
    if cursor != size:
        raise fail(f"{size - cursor} trailing bytes after the last section")
    return views
