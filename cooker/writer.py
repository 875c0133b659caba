"""Serialise scene tables into one `.hscene` file, atomically.

Why a stage of its own: the layout rules (256-byte alignment, zeroed padding, CRCs, header) are
the ABI of `runtime/format.py`, and writing them in one place keeps the cooker from ever
producing a file the runtime would reject. The file appears under its final name only once it is
complete and on disk: temp file in the target folder, fsync, rename, fsync of the folder. A
failure at any point leaves the previous output (or none), never a partial file.
"""

from __future__ import annotations

import json
import os
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from runtime import format as fmt
from runtime.atomic import write_atomic


@dataclass(frozen=True)
class WriteStats:
    file_bytes: int
    section_bytes: dict[str, int]


def encode_metadata(metadata: Mapping[str, Any]) -> np.ndarray:
    """Canonical JSON (sorted keys, no whitespace variation) so equal inputs give equal bytes."""
    text = json.dumps(metadata, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False)
    return np.frombuffer(text.encode("utf-8"), dtype=np.uint8)


def build_scene_bytes(tables: Mapping[fmt.SectionKind, np.ndarray], *, flags: int,
                      input_hash: bytes) -> bytes:
    """Lay out header, section table and sections exactly as `runtime.format` defines them."""
    if set(tables) != set(fmt.SECTION_DTYPES):
        missing = sorted(k.name for k in set(fmt.SECTION_DTYPES) - set(tables))
        raise ValueError(f"scene tables missing sections: {missing}")
    if len(input_hash) != 32:
        raise ValueError("input_hash must be 32 bytes (SHA-256)")
    kinds = list(fmt.SECTION_DTYPES)
    arrays = []
    for kind in kinds:
        arr = np.ascontiguousarray(tables[kind])
        if arr.dtype != fmt.SECTION_DTYPES[kind]:
            raise TypeError(f"section {kind.name} has dtype {arr.dtype}, "
                            f"expected {fmt.SECTION_DTYPES[kind]}")
        arrays.append(arr.reshape(-1))

    table_end = fmt.HEADER_DTYPE.itemsize + len(kinds) * fmt.SECTION_DTYPE.itemsize
    sections = np.zeros(len(kinds), dtype=fmt.SECTION_DTYPE)
    cursor = table_end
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
    out[fmt.HEADER_DTYPE.itemsize:table_end] = sections.tobytes()
    crc_at = fmt.HEADER_DTYPE.fields["header_crc"][1]
    out[crc_at:crc_at + 4] = np.uint32(zlib.crc32(out[:table_end])).astype("<u4").tobytes()
    view = memoryview(out)
    for entry, arr in zip(sections, arrays, strict=True):
        start = int(entry["offset"])
        view[start:start + arr.nbytes] = arr.view(np.uint8).data
    return bytes(out)


def write_scene(path: str | os.PathLike[str], tables: Mapping[fmt.SectionKind, np.ndarray], *,
                flags: int, input_hash: bytes) -> WriteStats:
    """Build and atomically write a scene file; return its size and per-section byte counts."""
    data = build_scene_bytes(tables, flags=flags, input_hash=input_hash)
    write_atomic(path, data)
    return WriteStats(file_bytes=len(data),
                      section_bytes={k.name.lower(): int(tables[k].nbytes) for k in tables})
