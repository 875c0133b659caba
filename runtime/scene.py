"""Open a `.hscene` file: memory-map it, check it, and expose zero-copy numpy views.

No Vulkan here: a renderer, a test or CI validation can read a scene on a machine without a GPU.
Every check that protects a GPU (bounds, index ranges, checksums) runs before any view is
handed out, so a corrupt file raises `SceneFormatError` instead of reaching a driver.
"""

from __future__ import annotations

import json
import mmap
import os
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import format as fmt


class SceneFormatError(ValueError):
    """A scene file is not a valid `.hscene` of a version this runtime reads."""

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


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


class Scene:
    """A mapped scene file. Section attributes are read-only numpy views into the mapping."""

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
        self.verified: tuple[int, int, int, int] | None = None
        """(st_dev, st_ino, st_size, st_mtime_ns) of the file whose mapped views `runtime.open`
        checked, so a loader may skip re-checking them and read the bytes from that file; None
        for a Scene built any other way."""
        self.vertices = views[fmt.SectionKind.VERTICES]
        self.indices = views[fmt.SectionKind.INDICES]
        self.meshes = views[fmt.SectionKind.MESHES]
        self.instances = views[fmt.SectionKind.INSTANCES]
        self.groups = views[fmt.SectionKind.GROUPS]
        self.geometries = views[fmt.SectionKind.GEOMETRIES]
        self.tlas_instances = views[fmt.SectionKind.TLAS_INSTANCES]
        self.materials = views[fmt.SectionKind.MATERIALS]
        raw_meta = views[fmt.SectionKind.METADATA]
        try:
            self.metadata = json.loads(raw_meta.tobytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SceneFormatError(path, f"metadata section is not UTF-8 JSON: {exc}") from None
        if not isinstance(self.metadata, dict):
            raise SceneFormatError(path, "metadata section is not a JSON object")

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
        from .culling import cull, extract_frustum

        return cull(extract_frustum(view_proj, depth),  # type: ignore[arg-type]
                    self.instances["aabb_min"], self.instances["aabb_max"])

    def close(self) -> None:
        """Release the mapping. Views handed out earlier must not be used afterwards."""
        for name in ("vertices", "indices", "meshes", "instances", "groups", "geometries",
                     "tlas_instances", "materials"):
            setattr(self, name, None)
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
        with path.open("rb") as f:
            st = os.fstat(f.fileno())
            size = st.st_size
            if size < fmt.HEADER_DTYPE.itemsize:
                raise SceneFormatError(path, f"file is {size} bytes, shorter than the header")
            buf: mmap.mmap | bytes = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except OSError as exc:
        raise SceneFormatError(path, f"cannot read: {exc.strerror or exc}") from None
    header, sections, views = _parse(path, buf, size, verify_checksums)
    scene = Scene(path, buf, header, sections, views)
    scene.verified = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
    return scene


def _parse(path: Path, buf: mmap.mmap | bytes, size: int, verify: bool
           ) -> tuple[np.void, np.ndarray, dict[fmt.SectionKind, np.ndarray]]:
    def fail(reason: str) -> SceneFormatError:
        return SceneFormatError(path, reason)

    header = np.frombuffer(buf, dtype=fmt.HEADER_DTYPE, count=1)[0]
    if bytes(buf[:8]) != fmt.MAGIC:
        raise fail("not a .hscene file (bad magic)")
    if int(header["version"]) != fmt.FORMAT_VERSION:
        raise fail(f"format version {int(header['version'])}, this runtime reads "
                   f"{fmt.FORMAT_VERSION}")
    if int(header["file_size"]) != size:
        raise fail(f"header says {int(header['file_size'])} bytes, file has {size}")
    unknown_flags = int(header["flags"]) & ~int(sum(fmt.HeaderFlags))
    if unknown_flags:
        raise fail(f"unknown header flags 0x{unknown_flags:x}")
    n = int(header["section_count"])
    table_end = fmt.HEADER_DTYPE.itemsize + n * fmt.SECTION_DTYPE.itemsize
    if n != len(fmt.SECTION_DTYPES) or table_end > size:
        raise fail(f"section count {n}, expected {len(fmt.SECTION_DTYPES)}")
    raw_header = bytearray(buf[:table_end])
    crc_at = fmt.HEADER_DTYPE.fields["header_crc"][1]
    raw_header[crc_at:crc_at + 4] = bytes(4)  # header_crc itself is not covered
    if zlib.crc32(raw_header) != int(header["header_crc"]):
        raise fail("header or section table checksum mismatch")
    sections = np.frombuffer(buf, dtype=fmt.SECTION_DTYPE, count=n,
                             offset=fmt.HEADER_DTYPE.itemsize)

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
            raise fail(f"section {kind.name}: checksum mismatch")
        views[kind] = np.frombuffer(buf, dtype=dtype, count=count, offset=offset)
        cursor = offset + nbytes
    if cursor != size:
        raise fail(f"{size - cursor} trailing bytes after the last section")
    check_ranges(fail, views)
    return header, sections, views


def check_ranges(fail: Any, v: dict[fmt.SectionKind, np.ndarray]) -> None:
    """Every cross-reference in range: what keeps a GPU from reading outside a buffer."""
    K = fmt.SectionKind
    nv, ni = len(v[K.VERTICES]), len(v[K.INDICES])
    meshes, groups, geoms = v[K.MESHES], v[K.GROUPS], v[K.GEOMETRIES]
    nmat = len(v[K.MATERIALS])
    fv = meshes["first_vertex"].astype(np.int64)
    vc = meshes["vertex_count"].astype(np.int64)
    fi = meshes["first_index"].astype(np.int64)
    ic = meshes["index_count"].astype(np.int64)
    # Meshes tile the vertex and index arrays in order, without gaps or overlap.
    if (np.any(fv != np.cumsum(vc) - vc) or np.any(fi != np.cumsum(ic) - ic)
            or int(vc.sum()) != nv or int(ic.sum()) != ni or np.any(ic % 3)):
        raise fail("mesh vertex and index ranges do not tile the vertex and index arrays")
    if np.any(meshes["material_id"] >= nmat):
        raise fail("a mesh names a material that does not exist")
    if len(meshes) and np.any(meshes["group_id"] >= len(groups)):
        raise fail("a mesh names a group that does not exist")
    if ni and np.any(v[K.INDICES] >= np.repeat(vc, ic)):
        raise fail("an index is outside its mesh's vertex range")
    nmesh, ngeom = len(meshes), len(geoms)
    fg = groups["first_geometry"].astype(np.int64)
    gc = groups["geometry_count"].astype(np.int64)
    if np.any(fg + gc > ngeom):
        raise fail("a group's geometry range lies outside the geometry table")
    if np.any(geoms["mesh_id"] >= nmesh) or np.any(geoms["material_id"] >= nmat):
        raise fail("a geometry names a mesh or material that does not exist")
    if ngeom and np.any(meshes["index_count"][geoms["mesh_id"]] == 0):
        raise fail("a geometry names a mesh without triangles")
    allowed_geom = int(sum(fmt.GeometryFlags))
    if np.any(geoms["flags"] & ~np.uint32(allowed_geom)):
        raise fail("unknown geometry flags")
    inst = v[K.INSTANCES]
    if np.any(inst["mesh_id"] >= nmesh) or np.any(inst["material_id"] >= nmat):
        raise fail("an instance names a mesh or material that does not exist")
    tlas = v[K.TLAS_INSTANCES]
    if len(tlas):
        gid = tlas["group_id"]
        if np.any(gid >= len(groups)):
            raise fail("a TLAS instance names a group that does not exist")
        gid = gid.astype(np.int64)
        if np.any(gc[gid] == 0):
            raise fail("a TLAS instance names a group without geometry")
        custom = tlas["custom_index_mask"] & np.uint32(fmt.MAX_CUSTOM_INDEX)
        if np.any(custom.astype(np.int64) != fg[gid]):
            raise fail("a TLAS instance's custom index is not its group's first geometry")
        inst_flags = tlas["sbt_offset_flags"] >> np.uint32(24)
        if np.any(inst_flags & ~np.uint32(int(sum(fmt.InstanceFlags)))):
            raise fail("unknown TLAS instance flags")
        if np.any(tlas["sbt_offset_flags"] & np.uint32(0xFFFFFF)):
            # Version 1 has one hit group: a non-zero SBT offset would make a loader size its
            # shader binding table from untrusted data (up to 2^24 records).
            raise fail("a TLAS instance has a non-zero SBT record offset")
    for name, table in (("mesh", meshes), ("instance", inst)):
        if len(table) and not (np.all(np.isfinite(table["aabb_min"]))
                               and np.all(np.isfinite(table["aabb_max"]))):
            raise fail(f"a {name} AABB is not finite")
    mats = v[K.MATERIALS]
    if np.any(mats["alpha_mode"] > max(fmt.AlphaMode)) or np.any(mats["double_sided"] > 1):
        raise fail("a material has an invalid alpha mode or double-sided value")
