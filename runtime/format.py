"""The `.hscene` on-disk ABI, defined once.

The cooker imports this module to write a scene file and the runtime imports it to read one;
nothing else describes the layout. `docs/FORMAT.md` documents the same bytes in prose.

Invariants (checked by `runtime.scene.open` and by the tests):

* Little-endian everywhere; every dtype below is explicit `<`.
* The file is ``[Header][SectionEntry x section_count][pad][section 0][pad][section 1]...``.
  Every section starts at a multiple of ``SECTION_ALIGNMENT`` (256) bytes; every padding byte,
  between sections and after the section table, is zero.
* ``Header.file_size`` equals the file's length; the last section ends exactly at the file end.
* ``Header.header_crc`` is the CRC-32 of the header (with ``header_crc`` itself zeroed) followed by
  the section table; each section's ``crc`` is the CRC-32 of its bytes. CRC-32 detects every
  single-bit and every burst error up to 32 bits, which is the corruption model we design for.
* Each section kind appears at most once, sections are stored in ascending offset order and
  ``byte_size == count * stride`` (the metadata section has stride 1).
* Meshes tile the vertex and index arrays in table order: mesh k's ranges start where mesh k-1's
  end, and together they cover both arrays exactly.
* A mesh's indices are local to its own vertex range, ``0 .. vertex_count-1``: a BLAS geometry whose
  vertex address is offset to the mesh's first vertex reads them as they are.
"""

from __future__ import annotations

import enum
from typing import Any

import numpy as np

MAGIC = b"HSCENE\x00\x1a"
"""Eight bytes: a name, a NUL that stops C string functions and ^Z that stops DOS ``type``."""

FORMAT_VERSION = 1
SECTION_ALIGNMENT = 256
FILE_EXTENSION = ".hscene"


class HeaderFlags(enum.IntFlag):
    """Bits of ``Header.flags``."""

    MORTON_ORDER = 1 << 0
    """Triangles within each mesh and the TLAS instances are in Morton (Z-curve) order."""


class SectionKind(enum.IntEnum):
    """Kinds of section; the numbers are ABI."""

    VERTICES = 1
    INDICES = 2
    MESHES = 3
    INSTANCES = 4
    GROUPS = 5
    GEOMETRIES = 6
    TLAS_INSTANCES = 7
    MATERIALS = 8
    METADATA = 9


HEADER_DTYPE = np.dtype(
    [
        ("magic", "S8"),
        ("version", "<u4"),
        ("flags", "<u4"),
        ("file_size", "<u8"),
        ("section_count", "<u4"),
        ("header_crc", "<u4"),
        ("input_hash", "u1", (32,)),  # SHA-256 of every input byte and the canonical options
    ]
)
assert HEADER_DTYPE.itemsize == 64

SECTION_DTYPE = np.dtype(
    [
        ("kind", "<u4"),
        ("crc", "<u4"),
        ("offset", "<u8"),
        ("byte_size", "<u8"),
        ("count", "<u8"),
        ("stride", "<u8"),
    ]
)
assert SECTION_DTYPE.itemsize == 40

VERTEX_DTYPE = np.dtype(
    {
        "names": ["position", "normal", "uv0", "tangent", "uv1"],
        "formats": [("<f4", 3), ("<f4", 3), ("<f4", 2), ("<f4", 4), ("<f4", 2)],
        "offsets": [0, 12, 24, 32, 48],
        "itemsize": 56,
    }
)
"""The one vertex layout; tangent.w is the bitangent sign: B = cross(normal, tangent.xyz) * w."""

INDEX_DTYPE = np.dtype("<u4")


class MeshFlags(enum.IntFlag):
    DEGENERATE = 1 << 0
    """No vertex or no triangle left: the mesh keeps its slot but has no BLAS geometry."""


MESH_DTYPE = np.dtype(
    [
        ("first_vertex", "<u4"),
        ("vertex_count", "<u4"),
        ("first_index", "<u4"),
        ("index_count", "<u4"),
        ("group_id", "<u4"),  # glTF mesh index; also the BLAS group
        ("primitive", "<u4"),  # primitive index within the glTF mesh
        ("material_id", "<u4"),
        ("flags", "<u4"),  # MeshFlags
        ("aabb_min", "<f4", 3),
        ("aabb_max", "<f4", 3),
    ]
)
assert MESH_DTYPE.itemsize == 56

INSTANCE_DTYPE = np.dtype(
    [
        ("transform", "<f4", (4, 4)),  # row-major, column vectors: transform[:3, 3] is translation
        ("aabb_min", "<f4", 3),  # world space, rounded outward to float32
        ("aabb_max", "<f4", 3),
        ("mesh_id", "<u4"),
        ("material_id", "<u4"),
    ]
)
assert INSTANCE_DTYPE.itemsize == 96

GROUP_DTYPE = np.dtype(
    [
        ("first_geometry", "<u4"),  # into the geometry table; equals the TLAS custom index
        ("geometry_count", "<u4"),  # 0: the group gets no BLAS
        ("triangle_count", "<u4"),
    ]
)


class GeometryFlags(enum.IntFlag):
    """VkGeometryFlagBitsKHR values, stored as they are passed to Vulkan."""

    OPAQUE = 0x1
    NO_DUPLICATE_ANY_HIT_INVOCATION = 0x2


GEOMETRY_DTYPE = np.dtype(
    [
        ("mesh_id", "<u4"),
        ("material_id", "<u4"),
        ("flags", "<u4"),  # GeometryFlags
    ]
)


class InstanceFlags(enum.IntFlag):
    """VkGeometryInstanceFlagBitsKHR values."""

    TRIANGLE_FACING_CULL_DISABLE = 0x1
    TRIANGLE_FLIP_FACING = 0x2
    FORCE_OPAQUE = 0x4
    FORCE_NO_OPAQUE = 0x8


TLAS_INSTANCE_DTYPE = np.dtype(
    [
        ("transform", "<f4", (3, 4)),  # VkTransformMatrixKHR, row-major 3x4
        ("custom_index_mask", "<u4"),  # bits 0..23 instanceCustomIndex, 24..31 mask
        ("sbt_offset_flags", "<u4"),  # bits 0..23 SBT record offset, 24..31 VkGeometryInstanceFlags
        ("group_id", "<u8"),  # the runtime overwrites this with the group's BLAS device address
    ]
)
"""Byte-identical to VkAccelerationStructureInstanceKHR (64 bytes), so the runtime patches one
column and uploads the table as it is."""
assert TLAS_INSTANCE_DTYPE.itemsize == 64

CUSTOM_INDEX_BITS = 24
MAX_CUSTOM_INDEX = (1 << CUSTOM_INDEX_BITS) - 1
SBT_OFFSET_BITS = 24
MAX_SBT_OFFSET = (1 << SBT_OFFSET_BITS) - 1
MAX_BYTE_FIELD = 0xFF
"""The mask and the instance flags are the top 8 bits of their words."""


def pack_tlas_words(custom_index: Any, mask: Any, sbt_offset: Any,
                    flags: Any) -> tuple[np.ndarray, np.ndarray]:
    """The (``custom_index_mask``, ``sbt_offset_flags``) u32 words of a TLAS instance.

    VkAccelerationStructureInstanceKHR packs a 24-bit field and an 8-bit field into each u32
    (C bit-fields, low bits first); this pair is the one place that spells the packing out.
    Inputs broadcast like numpy arrays; a value that does not fit its field raises ValueError
    rather than spilling into its neighbour.
    """
    fields = [(custom_index, MAX_CUSTOM_INDEX, "custom index"), (mask, MAX_BYTE_FIELD, "mask"),
              (sbt_offset, MAX_SBT_OFFSET, "SBT record offset"),
              (flags, MAX_BYTE_FIELD, "instance flags")]
    words = []
    for value, limit, what in fields:
        arr = np.asarray(value, dtype=np.int64)
        if arr.size and (arr.min() < 0 or arr.max() > limit):
            raise ValueError(f"TLAS {what} out of range 0..{limit}")
        words.append(arr.astype(np.uint32))
    low_index, high_mask, low_sbt, high_flags = words
    return (low_index | (high_mask << np.uint32(CUSTOM_INDEX_BITS)),
            low_sbt | (high_flags << np.uint32(SBT_OFFSET_BITS)))


def unpack_tlas_words(tlas: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(custom_index, mask, sbt_offset, flags), u32 arrays, of a ``TLAS_INSTANCE_DTYPE`` table."""
    first = np.asarray(tlas["custom_index_mask"], dtype=np.uint32)
    second = np.asarray(tlas["sbt_offset_flags"], dtype=np.uint32)
    return (first & np.uint32(MAX_CUSTOM_INDEX), first >> np.uint32(CUSTOM_INDEX_BITS),
            second & np.uint32(MAX_SBT_OFFSET), second >> np.uint32(SBT_OFFSET_BITS))


class AlphaMode(enum.IntEnum):
    OPAQUE = 0
    MASK = 1
    BLEND = 2


MATERIAL_NAME_BYTES = 64

MATERIAL_DTYPE = np.dtype(
    [
        ("alpha_mode", "<u4"),  # AlphaMode
        ("alpha_cutoff", "<f4"),
        ("double_sided", "<u4"),  # 0 or 1
        ("normal_texcoord", "<i4"),  # TEXCOORD set of the normal texture, -1 when it has none
        ("name", f"S{MATERIAL_NAME_BYTES}"),  # UTF-8, truncated on a character boundary, NUL-padded
    ]
)
assert MATERIAL_DTYPE.itemsize == 80

SECTION_DTYPES: dict[SectionKind, np.dtype] = {
    SectionKind.VERTICES: VERTEX_DTYPE,
    SectionKind.INDICES: INDEX_DTYPE,
    SectionKind.MESHES: MESH_DTYPE,
    SectionKind.INSTANCES: INSTANCE_DTYPE,
    SectionKind.GROUPS: GROUP_DTYPE,
    SectionKind.GEOMETRIES: GEOMETRY_DTYPE,
    SectionKind.TLAS_INSTANCES: TLAS_INSTANCE_DTYPE,
    SectionKind.MATERIALS: MATERIAL_DTYPE,
    SectionKind.METADATA: np.dtype("u1"),
}
"""Every section kind a version-1 file has, each exactly once, in this order."""

SECTION_ATTRIBUTES: dict[SectionKind, str] = {
    SectionKind.VERTICES: "vertices",
    SectionKind.INDICES: "indices",
    SectionKind.MESHES: "meshes",
    SectionKind.INSTANCES: "instances",
    SectionKind.GROUPS: "groups",
    SectionKind.GEOMETRIES: "geometries",
    SectionKind.TLAS_INSTANCES: "tlas_instances",
    SectionKind.MATERIALS: "materials",
    SectionKind.METADATA: "metadata",
}
"""The attribute of `runtime.scene.Scene` (and of the cooker's tables) holding each section."""

# Vulkan vertex input, without importing Vulkan: VkFormat numbers from vulkan_core.h.
VK_FORMAT_R32G32_SFLOAT = 103
VK_FORMAT_R32G32B32_SFLOAT = 106
VK_FORMAT_R32G32B32A32_SFLOAT = 109
VK_VERTEX_INPUT_RATE_VERTEX = 0

_VK_FORMAT_OF_COMPONENTS = {
    2: VK_FORMAT_R32G32_SFLOAT,
    3: VK_FORMAT_R32G32B32_SFLOAT,
    4: VK_FORMAT_R32G32B32A32_SFLOAT,
}


def align_up(value: Any, alignment: int = SECTION_ALIGNMENT) -> Any:
    """The smallest multiple of `alignment` >= `value`; an int or an integer numpy array."""
    return (value + alignment - 1) // alignment * alignment


def vertex_attribute_formats() -> list[tuple[int, int, int]]:
    """(location, VkFormat, offset) for each Vertex field, in location order 0..4."""
    out = []
    for location, name in enumerate(VERTEX_DTYPE.names):
        base, offset = VERTEX_DTYPE.fields[name][:2]
        out.append((location, _VK_FORMAT_OF_COMPONENTS[base.shape[0]], offset))
    return out


# --- GPU-side records ---------------------------------------------------------------------------
# Not stored in the file: what the ray tracing shaders in shaders/ read and write, defined here
# beside the file records so both ABIs live in one place. tests/test_shader_records.py parses the
# GLSL declarations and checks each member's name, type and std430 offset and each record's size
# against these dtypes. An address is a u64 here and a uvec2 (low word first) in GLSL, where
# GL_EXT_buffer_reference_uvec2 turns it into a reference without the shaderInt64 feature.

GEOMETRY_INFO_DTYPE = np.dtype(
    [
        ("vertex_address", "<u8"),  # the geometry's mesh's first vertex (VERTEX_DTYPE stride)
        ("index_address", "<u8"),  # the mesh's first index (INDEX_DTYPE, local to the mesh)
        ("material", "<u4"),  # into MATERIALS
        ("pad", "<u4"),
    ]
)
"""One record per geometry-table row (GLSL `GeometryInfo`): the closest-hit shader reads row
``gl_InstanceCustomIndexEXT + gl_GeometryIndexEXT``, the runtime writes it at load."""
assert GEOMETRY_INFO_DTYPE.itemsize == 24

RAY_RECORD_DTYPE = np.dtype(
    [("origin", "<f4", (3,)), ("tmin", "<f4"), ("direction", "<f4", (3,)), ("tmax", "<f4")]
)
"""One ray of a trace (GLSL `Ray`), read by the raygen shader at its launch index."""
assert RAY_RECORD_DTYPE.itemsize == 32

HIT_RECORD_DTYPE = np.dtype(
    [
        ("hit", "<u4"),  # 1 on a hit, 0 on a miss
        ("instance", "<u4"),  # gl_InstanceID: the TLAS_INSTANCES row
        ("custom_index", "<u4"),  # gl_InstanceCustomIndexEXT: the group's first geometry
        ("geometry", "<u4"),  # gl_GeometryIndexEXT: the geometry within the BLAS
        ("primitive", "<u4"),  # gl_PrimitiveID: the triangle within the geometry's mesh
        ("t", "<f4"),
        ("u", "<f4"),  # barycentrics of corners 1 and 2
        ("v", "<f4"),
        ("normal", "<f4", (3,)),  # interpolated shading normal, world space, unit length
        ("pad", "<f4"),
    ]
)
"""The closest hit the raygen shader writes per ray (GLSL `Hit`); the miss shader leaves `hit` 0,
the ids 0xFFFFFFFF, `t` -1 and the rest 0."""
assert HIT_RECORD_DTYPE.itemsize == 48

PUSH_CONSTANTS_DTYPE = np.dtype(
    [
        ("rays", "<u8"),  # RAY_RECORD_DTYPE[count]
        ("hits", "<u8"),  # HIT_RECORD_DTYPE[count]
        ("geometry_info", "<u8"),  # GEOMETRY_INFO_DTYPE[geometry count]
        ("count", "<u4"),  # rays in this dispatch
        ("width", "<u4"),  # launch width: ray index = launch y * width + launch x
    ]
)
"""The push constants of every trace stage (GLSL `Push`)."""
assert PUSH_CONSTANTS_DTYPE.itemsize == 32

TLAS_PATCH_PUSH_DTYPE = np.dtype(
    [
        ("instances", "<u8"),  # TLAS_INSTANCE_DTYPE[instance_count] on the device
        ("addresses", "<u8"),  # u64 BLAS device address per group (0: no BLAS)
        ("instance_count", "<u4"),
        ("stride_words", "<u4"),  # TLAS_INSTANCE_DTYPE.itemsize // 4
        ("field_word", "<u4"),  # offset of group_id // 4: the reference Vulkan reads
        ("pad", "<u4"),
    ]
)
"""The push constants of the TLAS patch compute shader (GLSL `PatchPush`)."""
assert TLAS_PATCH_PUSH_DTYPE.itemsize == 32


if __name__ == "__main__":
    # `python -m runtime.format --emit-c [PATH]` / `--emit-glsl [PATH]`: runtime.codegen writes
    # the C header and reader and the GLSL include from this module's definitions. It is run as
    # a script, not imported: codegen imports this module, which imports nothing of the runtime.
    import runpy

    runpy.run_module("runtime.codegen", run_name="__main__", alter_sys=True)
