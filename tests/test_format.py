"""The on-disk ABI: vertex layout against Vulkan's attribute descriptions, and reader checks."""

from __future__ import annotations

import numpy as np
import pytest

import runtime
from runtime import format as fmt
from runtime.checks import SceneCode
from runtime.container import build_scene_bytes, encode_metadata, pack, unpack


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
    p.write_bytes(pack(t, flags=0, input_hash=bytes(32)))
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
        # Zero-copy: each view starts exactly at its section's offset inside the one mapping
        # (the section table itself is a private copy, which a rewrite of the file cannot move).
        bases = set()
        for entry, name in zip(scene.sections, ("vertices", "indices", "meshes", "instances",
                                                "groups", "geometries", "tlas_instances",
                                                "materials"), strict=False):
            view = getattr(scene, name)
            if view.size:
                bases.add(view.ctypes.data - int(entry["offset"]))
        assert len(bases) == 1
        assert not scene.materials.flags.writeable and not scene.sections.flags.writeable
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
    tlas["custom_index_mask"], tlas["sbt_offset_flags"] = fmt.pack_tlas_words(0, 0xFF, 0, 0)
    t[K.TLAS_INSTANCES] = tlas
    p = tmp_path / "s.hscene"
    p.write_bytes(build_scene_bytes(t, flags=0, input_hash=bytes(32)))
    runtime.open(p)
    tlas["custom_index_mask"], tlas["sbt_offset_flags"] = fmt.pack_tlas_words(
        0, 0xFF, fmt.MAX_SBT_OFFSET, 0)
    p.write_bytes(pack(t, flags=0, input_hash=bytes(32)))
    with pytest.raises(runtime.SceneFormatError, match="SBT"):
        runtime.open(p)


def test_tlas_words_round_trip_and_refuse_values_that_do_not_fit() -> None:
    tlas = np.zeros(3, fmt.TLAS_INSTANCE_DTYPE)
    custom = np.array([0, 7, fmt.MAX_CUSTOM_INDEX])
    flags = np.array([0, int(fmt.InstanceFlags.TRIANGLE_FLIP_FACING), 0xFF])
    tlas["custom_index_mask"], tlas["sbt_offset_flags"] = fmt.pack_tlas_words(
        custom, 0x81, np.array([0, 1, fmt.MAX_SBT_OFFSET]), flags)
    # The Vulkan bit-field layout: 24 low bits, then 8 high bits, in each word.
    assert tlas["custom_index_mask"][1] == 7 | 0x81 << 24
    assert tlas["sbt_offset_flags"][2] == fmt.MAX_SBT_OFFSET | 0xFF << 24
    got = fmt.unpack_tlas_words(tlas)
    for a, b in zip(got, (custom, [0x81] * 3, [0, 1, fmt.MAX_SBT_OFFSET], flags), strict=True):
        assert a.dtype == np.uint32 and a.tolist() == list(b)
    for bad in ((fmt.MAX_CUSTOM_INDEX + 1, 0, 0, 0), (0, 256, 0, 0), (0, 0, -1, 0),
                (0, 0, 0, 256)):
        with pytest.raises(ValueError, match="out of range"):
            fmt.pack_tlas_words(*bad)


def test_align_up_takes_ints_and_arrays() -> None:
    assert [fmt.align_up(v) for v in (0, 1, 256, 257)] == [0, 256, 256, 512]
    assert fmt.align_up(np.array([5, 8, 9]), 8).tolist() == [8, 8, 16]


def test_section_attributes_name_every_section_of_a_scene(tmp_path) -> None:
    assert set(fmt.SECTION_ATTRIBUTES) == set(fmt.SECTION_DTYPES)
    p = tmp_path / "s.hscene"
    p.write_bytes(build_scene_bytes(_empty_tables(), flags=0, input_hash=bytes(32)))
    with runtime.open(p) as scene:
        for kind, name in fmt.SECTION_ATTRIBUTES.items():
            if kind != fmt.SectionKind.METADATA:
                assert getattr(scene, name).dtype == fmt.SECTION_DTYPES[kind]
        assert scene.metadata == {"source": "empty"}


def test_unpack_reads_back_what_pack_wrote() -> None:
    t = _empty_tables()
    t[fmt.SectionKind.MATERIALS] = np.zeros(2, fmt.MATERIAL_DTYPE)
    t[fmt.SectionKind.MATERIALS]["name"] = [b"a", b"b"]
    data = pack(t, flags=int(fmt.HeaderFlags.MORTON_ORDER), input_hash=bytes(range(32)))
    header, sections, views = unpack("mem", data)
    assert fmt.HeaderFlags(int(header["flags"])) == fmt.HeaderFlags.MORTON_ORDER
    assert bytes(header["input_hash"]) == bytes(range(32))
    assert [int(s["kind"]) for s in sections] == [int(k) for k in fmt.SECTION_DTYPES]
    for kind, arr in t.items():
        assert views[kind].tobytes() == arr.tobytes()


def test_the_writer_refuses_what_the_reader_refuses_with_the_same_code() -> None:
    # build_scene_bytes runs runtime.checks first, so no file it writes fails runtime.open.
    K = fmt.SectionKind
    t = _empty_tables()
    t[K.VERTICES] = np.zeros(3, fmt.VERTEX_DTYPE)
    t[K.INDICES] = np.array([0, 1, 3], fmt.INDEX_DTYPE)
    t[K.MATERIALS] = np.zeros(1, fmt.MATERIAL_DTYPE)
    t[K.GROUPS] = np.zeros(1, fmt.GROUP_DTYPE)
    mesh = np.zeros(1, fmt.MESH_DTYPE)
    mesh["vertex_count"], mesh["index_count"] = 3, 3
    t[K.MESHES] = mesh
    with pytest.raises(runtime.SceneFormatError, match="outside its mesh") as refused:
        build_scene_bytes(t, flags=0, input_hash=bytes(32))
    assert refused.value.code == SceneCode.RANGE
    unpack("mem", pack(t, flags=0, input_hash=bytes(32)))  # the container alone is well-formed
    t[K.INDICES] = np.array([0, 1, 2], fmt.INDEX_DTYPE)
    with pytest.raises(runtime.SceneFormatError) as refused:
        build_scene_bytes(t, flags=0x10, input_hash=bytes(32))
    assert refused.value.code == SceneCode.FLAGS
    t[K.METADATA] = np.frombuffer(b"[1]", np.uint8)
    with pytest.raises(runtime.SceneFormatError) as refused:
        build_scene_bytes(t, flags=0, input_hash=bytes(32))
    assert refused.value.code == SceneCode.METADATA
