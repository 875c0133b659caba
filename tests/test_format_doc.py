"""docs/FORMAT.md cannot drift from runtime/format.py.

Every record table in the document is marked ``<!-- dtype: NAME -->`` and every enum table
``<!-- enum: NAME -->``; this test parses them and compares field names, order, offsets, sizes
and types with the numpy dtypes, enum values with the enum classes, and checks that every dtype
and enum the module defines is documented. Editing the ABI without the document fails here.
"""

from __future__ import annotations

import enum
import re
from pathlib import Path

import numpy as np
import pytest

from runtime import format as fmt

DOC = Path(__file__).resolve().parents[1] / "docs" / "FORMAT.md"
_BASE_TYPES = {"<u4": "u32", "<i4": "i32", "<u8": "u64", "<f4": "f32", "|u1": "u8"}


def _tables() -> dict[tuple[str, str], list[list[str]]]:
    """{(marker kind, name): body rows as cell lists} for every marked table in the document."""
    lines = DOC.read_text(encoding="utf-8").splitlines()
    out: dict[tuple[str, str], list[list[str]]] = {}
    for i, line in enumerate(lines):
        m = re.fullmatch(r"<!-- (dtype|enum|constants|vertex-attributes)(?:: (\w+))? -->",
                         line.strip())
        if not m:
            continue
        j = i + 1
        rows = []
        while j < len(lines) and lines[j].startswith("|"):
            rows.append([c.strip() for c in lines[j].strip().strip("|").split("|")])
            j += 1
        assert len(rows) >= 3 and set(rows[1][0]) <= set("-:"), f"no table after {line!r}"
        key = (m.group(1), m.group(2) or "")
        assert key not in out, f"table {key} documented twice"
        out[key] = rows[2:]
    return out


TABLES = _tables()
DTYPES = {name: getattr(fmt, name) for name in dir(fmt)
          if name.endswith("_DTYPE") and getattr(fmt, name).names}  # records; INDEX_DTYPE below
ENUMS = {name: obj for name, obj in vars(fmt).items()
         if isinstance(obj, type) and issubclass(obj, enum.Enum) and obj.__module__ == fmt.__name__}


def _type_name(dtype: np.dtype) -> str:
    base, shape = dtype.subdtype if dtype.subdtype else (dtype, ())
    if base.kind == "S":
        return f"char[{base.itemsize}]"
    return _BASE_TYPES[base.str] + "".join(f"[{n}]" for n in shape)


def _code(cell: str) -> str:
    return cell.strip("`")


def test_every_record_dtype_and_enum_is_documented() -> None:
    assert {n for k, n in TABLES if k == "dtype"} == set(DTYPES)
    assert {n for k, n in TABLES if k == "enum"} == set(ENUMS)


@pytest.mark.parametrize("name", sorted(DTYPES))
def test_record_table_matches_dtype_field_by_field(name: str) -> None:
    dtype = DTYPES[name]
    rows = TABLES[("dtype", name)]
    documented = [(int(r[0]), int(r[1]), _code(r[2]), r[3]) for r in rows]
    actual = [(dtype.fields[f][1], dtype.fields[f][0].itemsize, f, _type_name(dtype.fields[f][0]))
              for f in dtype.names]
    assert documented == actual
    # The stated record size follows the table.
    text = DOC.read_text(encoding="utf-8")
    after = text.split(f"<!-- dtype: {name} -->", 1)[1]
    size = re.search(r"Record size: (\d+) bytes", after)
    assert size and int(size.group(1)) == dtype.itemsize


@pytest.mark.parametrize("name", sorted(ENUMS))
def test_enum_table_matches_enum_values(name: str) -> None:
    documented = {_code(r[1]): int(r[0], 0) for r in TABLES[("enum", name)]}
    assert documented == {m.name: int(m.value) for m in ENUMS[name]}


def test_constants_table_matches_module_constants() -> None:
    rows = {_code(r[0]): _code(r[1]) for r in TABLES[("constants", "")]}
    assert bytes.fromhex(rows.pop("MAGIC")) == fmt.MAGIC
    assert rows == {k: str(getattr(fmt, k)) for k in rows}
    assert set(rows) == {"FORMAT_VERSION", "SECTION_ALIGNMENT", "MATERIAL_NAME_BYTES",
                         "CUSTOM_INDEX_BITS"}


def test_vertex_attribute_table_matches_vulkan_descriptions() -> None:
    rows = TABLES[("vertex-attributes", "")]
    documented = [(int(r[0]), _code(r[1]), int(r[3]), int(r[4])) for r in rows]
    names = list(fmt.VERTEX_DTYPE.names)
    actual = [(loc, names[loc], vk, off) for loc, vk, off in fmt.vertex_attribute_formats()]
    assert documented == actual
    for r in rows:  # the VkFormat name in the table is the constant with that number
        assert getattr(fmt, _code(r[2])) == int(r[3])


def test_index_and_metadata_element_types_match_the_prose() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert fmt.INDEX_DTYPE == np.dtype("<u4")
    assert "`u32` per triangle corner (record size 4)" in text
    assert fmt.SECTION_DTYPES[fmt.SectionKind.METADATA].itemsize == 1
    assert "UTF-8 JSON **object** (stride 1" in text


def test_documented_first_section_offset_follows_from_the_layout_rules() -> None:
    table_end = fmt.HEADER_DTYPE.itemsize + len(fmt.SECTION_DTYPES) * fmt.SECTION_DTYPE.itemsize
    text = DOC.read_text(encoding="utf-8")
    assert f"offset {fmt.align_up(table_end)} (version 1)" in text
    assert f"ends at 64 + 9 x 40 = {table_end}" in text
    kinds = [_code(r[1]) for r in TABLES[("enum", "SectionKind")]]
    assert kinds == [k.name for k in fmt.SECTION_DTYPES]  # documented in file order
