"""The on-disk ABI: vertex layout against Vulkan's attribute descriptions, and reader checks."""

from __future__ import annotations

import numpy as np
import pytest

import runtime
from cooker.writer import build_scene_bytes, encode_metadata
from runtime import format as fmt


def test_vertex_is_56_bytes_with_the_documented_offsets() -> None:
    assert fmt.VERTEX_DTYPE.itemsize == 56
    offsets = {name: fmt.VERTEX_DTYPE.fields[name][1] for name in fmt.VERTEX_DTYPE.names}
    assert offsets == {"position": 0, "normal": 12, "uv0": 24, "tangent": 32, "uv1": 48}


def test_attribute_descriptions_match_the_vertex_dtype_and_vulkan_formats() -> None:
    b = runtime.binding_description()
    assert (b.binding, b.stride, b.input_rate) == (0, 56, 0)
    attrs = runtime.attribute_descriptions()
    assert [a.location for a in attrs] == [0, 1, 2, 3, 4]
    # VkFormat values from vulkan_core.h: R32G32B32_SFLOAT=106, R32G32_SFLOAT=103,
    # R32G32B32A32_SFLOAT=109.
    assert [a.format for a in attrs] == [106, 106, 103, 109, 103]
    assert [a.offset for a in attrs] == [0, 12, 24, 32, 48]
    assert all(a.binding == 0 for a in attrs)


def test_tlas_record_matches_vk_acceleration_structure_instance() -> None:
    # VkAccelerationStructureInstanceKHR: 48-byte 3x4 transform, two packed u32, u64 reference.
    d = fmt.TLAS_INSTANCE_DTYPE
    assert d.itemsize == 64
    assert [d.fields[n][1] for n in d.names] == [0, 48, 52, 56]


def _empty_tables() -> dict[fmt.SectionKind, np.ndarray]:
    t = {k: np.zeros(0, dtype=d) for k, d in fmt.SECTION_DTYPES.items()}
    t[fmt.SectionKind.METADATA] = encode_metadata({"source": "empty"})
    return t


def test_sections_are_256_aligned_and_padding_is_zero() -> None:
    tables = _empty_tables()
    tables[fmt.SectionKind.MATERIALS] = np.zeros(3, dtype=fmt.MATERIAL_DTYPE)
    data = build_scene_bytes(tables, flags=0, input_hash=bytes(32))
    n = len(fmt.SECTION_DTYPES)
    sections = np.frombuffer(data, fmt.SECTION_DTYPE, count=n, offset=fmt.HEADER_DTYPE.itemsize)
    covered = np.zeros(len(data), dtype=bool)
    covered[: fmt.HEADER_DTYPE.itemsize + n * fmt.SECTION_DTYPE.itemsize] = True
    for s in sections:
        assert int(s["offset"]) % 256 == 0
        covered[int(s["offset"]): int(s["offset"]) + int(s["byte_size"])] = True
    assert not np.frombuffer(data, np.uint8)[~covered].any()


def test_open_rejects_a_bad_magic_a_wrong_version_and_a_truncated_file(tmp_path) -> None:
    good = build_scene_bytes(_empty_tables(), flags=0, input_hash=bytes(32))
    cases = {
        "magic": b"XSCENE\x00\x1a" + good[8:],
        "version": good[:8] + (99).to_bytes(4, "little") + good[12:],
        "truncated": good[:-1],
        "extended": good + b"\x00",
    }
    for name, data in cases.items():
        p = tmp_path / f"{name}.hscene"
        p.write_bytes(data)
        with pytest.raises(runtime.SceneFormatError):
            runtime.open(p)


def test_open_rejects_an_index_outside_its_mesh(tmp_path) -> None:
    K = fmt.SectionKind
    t = _empty_tables()
    t[K.VERTICES] = np.zeros(3, fmt.VERTEX_DTYPE)
    t[K.INDICES] = np.array([0, 1, 3], fmt.INDEX_DTYPE)  # 3 >= vertex_count
    t[K.MATERIALS] = np.zeros(1, fmt.MATERIAL_DTYPE)
    t[K.GROUPS] = np.zeros(1, fmt.GROUP_DTYPE)
    mesh = np.zeros(1, fmt.MESH_DTYPE)
    mesh["vertex_count"], mesh["index_count"] = 3, 3
    t[K.MESHES] = mesh
    p = tmp_path / "bad.hscene"
    p.write_bytes(build_scene_bytes(t, flags=0, input_hash=bytes(32)))
    with pytest.raises(runtime.SceneFormatError, match="outside its mesh"):
        runtime.open(p)
    t[K.INDICES] = np.array([0, 1, 2], fmt.INDEX_DTYPE)
    p.write_bytes(build_scene_bytes(t, flags=0, input_hash=bytes(32)))
    assert runtime.open(p).mesh_indices(0).tolist() == [[0, 1, 2]]


def test_views_are_zero_copy_and_read_only(tmp_path) -> None:
    t = _empty_tables()
    t[fmt.SectionKind.MATERIALS] = np.zeros(2, fmt.MATERIAL_DTYPE)
    p = tmp_path / "s.hscene"
    p.write_bytes(build_scene_bytes(t, flags=0, input_hash=bytes(32)))
    with runtime.open(p) as scene:
        # Zero-copy: each view starts exactly at its section's offset inside the one mapping.
        base = scene.sections.ctypes.data - fmt.HEADER_DTYPE.itemsize
        for entry, name in zip(scene.sections, ("vertices", "indices", "meshes", "instances",
                                                "groups", "geometries", "tlas_instances",
                                                "materials"), strict=False):
            view = getattr(scene, name)
            if view.size:
                assert view.ctypes.data == base + int(entry["offset"]), name
        assert not scene.materials.flags.writeable
        assert scene.metadata == {"source": "empty"}


def test_open_rejects_a_non_zero_sbt_record_offset(tmp_path) -> None:
    # A loader sizes its shader binding table from these 24 bits: version 1 has one hit group.
    K = fmt.SectionKind
    t = _empty_tables()
    t[K.VERTICES] = np.zeros(3, fmt.VERTEX_DTYPE)
    t[K.VERTICES]["position"] = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    t[K.INDICES] = np.array([0, 1, 2], fmt.INDEX_DTYPE)
    t[K.MATERIALS] = np.zeros(1, fmt.MATERIAL_DTYPE)
    mesh = np.zeros(1, fmt.MESH_DTYPE)
    mesh["vertex_count"], mesh["index_count"] = 3, 3
    t[K.MESHES] = mesh
    t[K.GROUPS] = np.array([(0, 1, 1)], fmt.GROUP_DTYPE)
    t[K.GEOMETRIES] = np.array([(0, 0, 1)], fmt.GEOMETRY_DTYPE)
    tlas = np.zeros(1, fmt.TLAS_INSTANCE_DTYPE)
    tlas["transform"] = np.eye(4)[:3]
    tlas["custom_index_mask"] = 0xFF << 24
    t[K.TLAS_INSTANCES] = tlas
    p = tmp_path / "s.hscene"
    p.write_bytes(build_scene_bytes(t, flags=0, input_hash=bytes(32)))
    runtime.open(p)
    tlas["sbt_offset_flags"] = 0xFFFFFF
    p.write_bytes(build_scene_bytes(t, flags=0, input_hash=bytes(32)))
    with pytest.raises(runtime.SceneFormatError, match="SBT"):
        runtime.open(p)
