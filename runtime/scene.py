"""Open a `.hscene` file: memory-map it, check it, and expose zero-copy numpy views.

No Vulkan here: a renderer, a test or CI validation can read a scene on a machine without a GPU.
Every check that protects a GPU (bounds, index ranges, checksums) runs before any view is
handed out, so a corrupt file raises `SceneFormatError` instead of reaching a driver.
"""

from __future__ import annotations

import mmap
import os
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import format as fmt
from .checks import TABLE_KINDS, SceneCode, SceneFormatError, check_tables, decode_metadata
from .container import unpack
from .culling import cull, extract_frustum
from .files import open_regular

__all__ = ["FileIdentity", "Scene", "SceneFormatError", "VertexAttribute", "VertexBinding",
           "attribute_descriptions", "binding_description", "open"]


@dataclass(frozen=True)
class VertexBinding:
    """VkVertexInputBindingDescription's fields."""

    binding: int
    stride: int
    input_rate: int


@dataclass(frozen=True)
class VertexAttribute:
    """VkVertexInputAttributeDescription's fields."""

    location: int
    binding: int
    format: int
    offset: int


def binding_description() -> VertexBinding:
    """The one vertex buffer binding a rasterising renderer declares for cooked vertices."""
    return VertexBinding(binding=0, stride=fmt.VERTEX_DTYPE.itemsize,
                         input_rate=fmt.VK_VERTEX_INPUT_RATE_VERTEX)


def attribute_descriptions() -> list[VertexAttribute]:
    """Locations 0..4: position, normal, uv0, tangent, uv1."""
    return [VertexAttribute(location=loc, binding=0, format=f, offset=off)
            for loc, f, off in fmt.vertex_attribute_formats()]


@dataclass(frozen=True)
class FileIdentity:
    """What `fstat` says of an opened file: an in-place write, a truncation or a `touch` moves
    `mtime_ns` or `ctime_ns` (user code cannot set ctime back), to the file system's timestamp
    granularity."""

    dev: int
    ino: int
    size: int
    mtime_ns: int
    ctime_ns: int

    @classmethod
    def of(cls, st: os.stat_result) -> FileIdentity:
        return cls(st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


class Scene:
    """A mapped scene file. Section attributes are read-only numpy views into the mapping.

    A scene from `open` also keeps a descriptor of the file it checked (the same inode even if
    another file is renamed over the name later) and private copies of the header and section
    table. The mapping is shared, so it shows whatever a later in-place write puts there: a GPU
    loader reads the bytes it uploads through `fileno` and `file_section`, and checks them as
    they are copied.
    """

    vertices: np.ndarray
    indices: np.ndarray
    meshes: np.ndarray
    instances: np.ndarray
    groups: np.ndarray
    geometries: np.ndarray
    tlas_instances: np.ndarray
    materials: np.ndarray
    metadata: dict[str, Any]

    def __init__(self, path: Path, buffer: mmap.mmap | bytes, header: np.void,
                 sections: np.ndarray, views: dict[fmt.SectionKind, np.ndarray]) -> None:
        self.path = path
        self._buffer = buffer
        self.header = header
        self.sections = sections
        self.identity: FileIdentity | None = None
        """The file `open` checked, as it was then; None for a Scene built any other way."""
        self.checksums_verified = False
        """Whether `open` verified every section's CRC (a loader then verifies what it copies)."""
        self._fd: int | None = None
        self._fd_finalizer: Any = None
        self._checked = {kind: views[kind] for kind in TABLE_KINDS}
        for kind in TABLE_KINDS:
            setattr(self, fmt.SECTION_ATTRIBUTES[kind], views[kind])
        self.metadata = decode_metadata(views[fmt.SectionKind.METADATA], path)

    def _attach_file(self, fd: int, identity: FileIdentity, checksums_verified: bool) -> None:
        self._fd = fd
        self._fd_finalizer = weakref.finalize(self, os.close, fd)
        self.identity = identity
        self.checksums_verified = checksums_verified

    def fileno(self) -> int | None:
        """The descriptor of the file `open` checked (None: not from `open`, or closed)."""
        return self._fd

    def file_section(self, kind: fmt.SectionKind) -> tuple[int, int, int | None] | None:
        """(offset, byte size, CRC-32 or None) of section `kind` in the opened file, from the
        private section table, if the scene's attribute for it is still the view `open`
        checked (a caller may replace it: a test plants a bad array that way); else None. The
        CRC is given only where `open` verified it."""
        if self._fd is None or getattr(self, fmt.SECTION_ATTRIBUTES[kind], None) \
                is not self._checked.get(kind):
            return None
        row = self.sections[self.sections["kind"] == int(kind)][0]
        return (int(row["offset"]), int(row["byte_size"]),
                int(row["crc"]) if self.checksums_verified else None)

    def changed_since_open(self) -> str | None:
        """Why the opened file is no longer as `open` found it (size or timestamps moved), or
        None. A file renamed over its name does not count: the descriptor keeps the old inode,
        whose bytes are the ones checked."""
        if self._fd is None or self.identity is None:
            return None
        try:
            st = os.fstat(self._fd)
        except OSError as exc:
            return f"cannot stat the opened file: {exc.strerror or exc}"
        was, now = self.identity, FileIdentity.of(st)
        # Renaming another file over the name unlinks this inode, which moves its ctime; its
        # bytes are still the checked ones, so an unlinked file is judged by size and mtime.
        fields = ("size", "mtime_ns", "ctime_ns") if st.st_nlink else ("size", "mtime_ns")
        moved = [f"{name} {getattr(was, name)} -> {getattr(now, name)}" for name in fields
                 if getattr(was, name) != getattr(now, name)]
        if not moved:
            return None
        return "the file changed after runtime.open (" + ", ".join(moved) + ")"

    @property
    def version(self) -> int:
        return int(self.header["version"])

    @property
    def flags(self) -> fmt.HeaderFlags:
        return fmt.HeaderFlags(int(self.header["flags"]))

    @property
    def file_size(self) -> int:
        return int(self.header["file_size"])

    @property
    def triangle_count(self) -> int:
        return int(self.indices.shape[0] // 3)

    def mesh_indices(self, mesh_id: int) -> np.ndarray:
        """The mesh's triangle indices, local to its vertex range, shape (T, 3)."""
        m = self.meshes[mesh_id]
        first, count = int(m["first_index"]), int(m["index_count"])
        return self.indices[first:first + count].reshape(-1, 3)

    def mesh_vertices(self, mesh_id: int) -> np.ndarray:
        m = self.meshes[mesh_id]
        first, count = int(m["first_vertex"]), int(m["vertex_count"])
        return self.vertices[first:first + count]

    def cull(self, view_proj: Any, *, depth: str = "zero_to_one") -> np.ndarray:
        """Ascending uint32 indices of instances whose world AABB meets the view's frustum.

        Reads the file's AABBs through strided views of the instance records (no copy); the
        planes, the p-vertex test and its conservativeness are in `runtime.culling`.
        """
        return cull(extract_frustum(view_proj, depth),  # type: ignore[arg-type]
                    self.instances["aabb_min"], self.instances["aabb_max"])

    def close(self) -> None:
        """Release the mapping. Views handed out earlier must not be used afterwards."""
        for kind in TABLE_KINDS:
            setattr(self, fmt.SECTION_ATTRIBUTES[kind], None)
        self._checked = {}
        if self._fd_finalizer is not None:
            self._fd_finalizer()  # closes the descriptor, once
            self._fd = self._fd_finalizer = None
        buf, self._buffer = self._buffer, None
        if isinstance(buf, mmap.mmap):
            try:
                buf.close()
            except BufferError:
                pass  # a caller still holds a view; the mapping goes with the last reference

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open(path: str | os.PathLike[str], *, verify_checksums: bool = True) -> Scene:  # noqa: A001
    """Map `path` and return a `Scene`; raise `SceneFormatError` on anything malformed.

    Structure, bounds and index ranges are always checked (they are what keeps a bad file away
    from a GPU); `verify_checksums=False` skips only the CRC pass over the section bytes.
    """
    path = Path(path)
    try:
        # A regular file only, opened without blocking: a FIFO or a device is refused, not
        # waited on; the mapping is of the descriptor that was checked.
        with open_regular(path) as (fd, st):
            # An empty file cannot be mapped; `unpack` refuses it as shorter than the header.
            buf: mmap.mmap | bytes = (mmap.mmap(fd, 0, access=mmap.ACCESS_READ)
                                      if st.st_size else b"")
            kept = os.dup(fd)  # the checked inode, for a loader's own reads
    except (OSError, ValueError) as exc:  # ValueError: mmap of a file emptied since fstat
        raise SceneFormatError(path, f"cannot read: {getattr(exc, 'strerror', None) or exc}",
                               SceneCode.IO) from None
    try:
        header, sections, views = unpack(path, buf, verify_checksums)
        check_tables(views, path)
        scene = Scene(path, buf, header, sections, views)
    except BaseException:
        os.close(kept)
        raise
    scene._attach_file(kept, FileIdentity.of(st), verify_checksums)
    return scene
