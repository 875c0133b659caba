"""The generated C header and GLSL include are what `runtime.format` says today, and the generator
refuses a layout it cannot reproduce.

`include/hscene.h` and `runtime/shaders/hscene.glsl` are checked in; regenerating them here must
give the same bytes, so editing a dtype, an enum, a constant or a `SceneCode` without running
`make headers` fails. The compiled reader is tested in tests/test_c_reader.py.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime import checks, codegen, rt_pipeline, spirv
from runtime import format as fmt
from tests.support.paths import REPO_ROOT


def test_checked_in_c_header_is_the_generated_one() -> None:
    assert (REPO_ROOT / codegen.C_HEADER_PATH).read_text(encoding="utf-8") == codegen.c_header()


def test_checked_in_glsl_include_is_the_generated_one() -> None:
    assert (REPO_ROOT / codegen.GLSL_INCLUDE_PATH).read_text(encoding="utf-8") \
        == codegen.glsl_include()


@pytest.mark.parametrize("flag,expected", [("--emit-c", codegen.c_header),
                                           ("--emit-glsl", codegen.glsl_include)])
def test_the_format_module_writes_each_file_to_a_named_path(flag: str, expected, tmp_path: Path
                                                           ) -> None:
    target = tmp_path / "out" / "file"
    proc = subprocess.run([sys.executable, "-m", "runtime.format", flag, str(target)],
                          cwd=REPO_ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert target.read_text(encoding="utf-8") == expected()


def test_every_record_has_a_struct_with_size_and_offset_assertions() -> None:
    header = codegen.c_header()
    for name, dtype in codegen.record_dtypes().items():
        cname = codegen.c_type_name(name)
        assert f"HSCENE_STATIC_ASSERT(sizeof({cname}) == {dtype.itemsize}," in header
        for field in dtype.names:
            assert (f"HSCENE_STATIC_ASSERT(offsetof({cname}, {field}) == "
                    f"{dtype.fields[field][1]},") in header
    assert "typedef struct hscene_vertex {" in header and fmt.VERTEX_DTYPE.itemsize == 56
    assert "float transform[3][4];" in header  # nested shapes become C arrays
    assert f"char name[{fmt.MATERIAL_NAME_BYTES}];" in header


def test_file_struct_names_every_section_pointer_and_count() -> None:
    header = codegen.c_header()
    body = header.split("typedef struct hscene_file {", 1)[1].split("} hscene_file;", 1)[0]
    expected = {"vertices": "vertex_count", "indices": "index_count", "meshes": "mesh_count",
                "instances": "instance_count", "groups": "group_count",
                "geometries": "geometry_count", "tlas_instances": "tlas_instance_count",
                "materials": "material_count", "metadata": "metadata_size"}
    for pointer, count in expected.items():
        assert re.search(rf"const \w+ \*{pointer};", body), pointer
        assert f"size_t {count};" in body, count
    assert "const hscene_vertex *vertices;" in body


def test_error_codes_are_the_scene_codes_negated_in_declaration_order() -> None:
    header = codegen.c_header()
    found = {m.group(1): int(m.group(2))
             for m in re.finditer(r"^\s+HSCENE_E_(\w+) = (-\d+),", header, re.M)}
    assert found == {code.name: -(i + 1) for i, code in enumerate(checks.SceneCode)}
    for code in checks.SceneCode:
        assert f'case HSCENE_E_{code.name}: return "{code.value}";' in header


def test_enums_flags_and_constants_come_from_the_module() -> None:
    header = codegen.c_header()
    for member in fmt.SectionKind:
        assert f"HSCENE_SECTION_KIND_{member.name} = {int(member)}," in header
    for cls, prefix in ((fmt.GeometryFlags, "GEOMETRY_FLAGS"), (fmt.InstanceFlags,
                                                                 "INSTANCE_FLAGS")):
        assert f"#define HSCENE_{prefix}_KNOWN_BITS 0x{int(sum(cls)):x}u" in header
    assert f"#define HSCENE_SECTION_ALIGNMENT {fmt.SECTION_ALIGNMENT}u" in header
    assert '#define HSCENE_MAGIC "HSCENE\\000\\032"' in header


def test_a_field_c_cannot_place_at_its_offset_is_refused() -> None:
    misaligned = np.dtype({"names": ["a", "b"], "formats": ["<u4", "<u8"],
                           "offsets": [0, 4], "itemsize": 12})
    with pytest.raises(codegen.CodegenError, match="not 8-aligned"):
        codegen._c_struct("BAD_DTYPE", misaligned)
    gap = np.dtype({"names": ["a", "b"], "formats": ["<u4", "<u4"], "offsets": [0, 8],
                    "itemsize": 16})
    assert "uint8_t reserved0_[4];" in "\n".join(codegen._c_struct("GAP_DTYPE", gap))


def test_a_record_std430_cannot_lay_out_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    packed = np.dtype([("a", "<u4"), ("b", "<f4", (3,))])  # std430 puts the vec3 at 16
    monkeypatch.setattr(fmt, "BAD_DTYPE", packed, raising=False)
    with pytest.raises(codegen.CodegenError, match="std430"):
        codegen._glsl_struct("Bad", "BAD_DTYPE")


def test_glsl_vertex_constants_are_the_dtype_offsets_in_floats() -> None:
    text = codegen.glsl_include()
    for name in fmt.VERTEX_DTYPE.names:
        offset = fmt.VERTEX_DTYPE.fields[name][1]
        assert f"const uint VERTEX_{name.upper()} = {offset // 4}u;" in text
    assert f"const uint VERTEX_FLOATS = {fmt.VERTEX_DTYPE.itemsize // 4}u;" in text


def _included(shader_dir: Path, name: str) -> set[str]:
    text = (shader_dir / name).read_text(encoding="utf-8")
    direct = set(re.findall(r'^\s*#include\s+"([^"]+)"', text, re.M))
    return direct.union(*(_included(shader_dir, n) for n in direct))


def test_every_include_of_every_stage_is_part_of_the_spirv_hash() -> None:
    used = set().union(*(_included(rt_pipeline.SHADER_DIR, s) for s in rt_pipeline.STAGES))
    assert "hscene.glsl" in _included(rt_pipeline.SHADER_DIR, "trace.rchit")
    assert used == set(rt_pipeline.INCLUDES)


def test_editing_the_generated_include_changes_the_spirv_name(tmp_path: Path) -> None:
    copy = tmp_path / "shaders"
    shutil.copytree(rt_pipeline.SHADER_DIR, copy)
    before = spirv.source_hash(copy)
    assert before == spirv.source_hash()
    include = copy / "hscene.glsl"
    include.write_text(include.read_text(encoding="utf-8") + "// edited\n", encoding="utf-8")
    assert spirv.source_hash(copy) != before


def test_format_doc_lists_every_c_error_code_with_its_value() -> None:
    doc = (REPO_ROOT / "docs" / "FORMAT.md").read_text(encoding="utf-8")
    rows = {m.group(1): (m.group(2), int(m.group(3))) for m in re.finditer(
        r"^\| `(HSCENE_E_\w+)` \| `(E_\w+)` \| (-\d+)", doc, re.M)}
    assert rows == {c: (s, v) for c, v, s in codegen.error_codes()}
