"""The format's definition for readers outside Python: a C header with a reader, and a GLSL include.

Why generated: `runtime.format` defines the file once, as numpy dtypes, enums and constants. A C++
renderer and the ray tracing shaders need the same layout in their own languages; a copy written
by hand would drift the day a field moves. Both outputs are emitted from the module's objects
(field names, offsets, sizes, nested shapes, enum members, constants), checked into the repository
(`include/hscene.h`, `runtime/shaders/hscene.glsl`), and `tests/test_codegen.py` regenerates them
and fails on any difference.

* The C header (`c_header`) holds a C99 struct per record dtype with a static assertion on its
  size and on every field's offset, the enums and flags, the constants, the error codes and a
  single-header reader (`#define HSCENE_IMPLEMENTATION` in one translation unit) that maps a file
  and makes every check `runtime.open` makes, returning the same code. The checks themselves are
  C written after `runtime.container.unpack` and `runtime.checks` (the `_READER` text below),
  with their numbers (limits, known flag bits, the section order and strides) generated.
* The GLSL include (`glsl_include`) holds the vertex layout in floats, for `buffer_reference`
  fetches, and the geometry info record, its std430 layout checked against the dtype here.

A layout C or std430 cannot express without packing pragmas (a field before its natural
alignment) raises `CodegenError` instead of emitting something that would not match.
"""

from __future__ import annotations

import argparse
import enum
import re
import sys
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from . import checks
from . import format as fmt

REPO_ROOT = Path(__file__).resolve().parent.parent
C_HEADER_PATH = Path("include") / "hscene.h"
GLSL_INCLUDE_PATH = Path("runtime") / "shaders" / "hscene.glsl"
GLSL_RECORDS = {"GeometryInfo": "GEOMETRY_INFO_DTYPE"}
"""GLSL name -> `runtime.format` dtype of each record the include declares."""

_C_SCALARS = {"<u4": "uint32_t", "<i4": "int32_t", "<u8": "uint64_t", "<i8": "int64_t",
              "<f4": "float", "|u1": "uint8_t", "|i1": "int8_t", "<u2": "uint16_t",
              "<i2": "int16_t", "<f8": "double"}
_GLSL_SCALARS = {"<u4": "uint", "<i4": "int", "<f4": "float"}
_GLSL_VECTORS = {"<u4": "uvec", "<i4": "ivec", "<f4": "vec"}


class CodegenError(ValueError):
    """A definition of `runtime.format` that the target language cannot lay out identically."""


# --- what the module defines ---------------------------------------------------------------------

def record_dtypes() -> dict[str, np.dtype]:
    """Every record dtype of `runtime.format` (``*_DTYPE`` with fields), in definition order."""
    return {name: value for name, value in vars(fmt).items()
            if name.endswith("_DTYPE") and isinstance(value, np.dtype) and value.names}


def scalar_dtypes() -> dict[str, np.dtype]:
    """The ``*_DTYPE`` definitions without fields (INDEX_DTYPE): a C typedef each."""
    return {name: value for name, value in vars(fmt).items()
            if name.endswith("_DTYPE") and isinstance(value, np.dtype) and not value.names}


def enums() -> dict[str, type[enum.IntEnum] | type[enum.IntFlag]]:
    return {name: value for name, value in vars(fmt).items()
            if isinstance(value, type) and issubclass(value, enum.IntEnum | enum.IntFlag)
            and value.__module__ == fmt.__name__}


def constants() -> dict[str, int | str | bytes]:
    """Public module-level int, str and bytes constants of `runtime.format`."""
    return {name: value for name, value in vars(fmt).items()
            if re.fullmatch(r"[A-Z][A-Z0-9_]*", name) and not isinstance(value, bool)
            and isinstance(value, int | str | bytes)}


def _snake(camel: str) -> str:
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", camel).lower()


def c_type_name(dtype_name: str) -> str:
    """``VERTEX_DTYPE`` -> ``hscene_vertex``."""
    return "hscene_" + dtype_name[:-len("_DTYPE")].lower()


def _dtype_name(dtype: np.dtype) -> str | None:
    for name, value in {**record_dtypes(), **scalar_dtypes()}.items():
        if value is dtype:
            return name
    return None


def _element_c_type(dtype: np.dtype) -> str:
    name = _dtype_name(dtype)
    return c_type_name(name) if name else _C_SCALARS[dtype.str]


def _singular(attribute: str) -> str:
    """``vertices`` -> ``vertex``, ``meshes`` -> ``mesh``, ``geometries`` -> ``geometry``."""
    for plural, single in (("ices", "ex"), ("ies", "y"), ("shes", "sh"), ("s", "")):
        if attribute.endswith(plural):
            return attribute[:-len(plural)] + single
    raise CodegenError(f"cannot name the count of section {attribute!r}")


def section_fields() -> list[tuple[fmt.SectionKind, str, str, str]]:
    """(kind, element C type, pointer name, count name) of each section, in file order. A
    section of bytes (stride 1) has a ``_size``, every other a ``_count``."""
    out = []
    for kind, dtype in fmt.SECTION_DTYPES.items():
        attr = fmt.SECTION_ATTRIBUTES[kind]
        count = f"{attr}_size" if dtype.itemsize == 1 else f"{_singular(attr)}_count"
        out.append((kind, _element_c_type(dtype), attr, count))
    return out


def error_codes() -> list[tuple[str, int, str]]:
    """(C name, value, Python code string) of every `SceneCode`: -1, -2, ... in declaration
    order, so a code added at the end of `SceneCode` never renumbers the others."""
    return [(f"HSCENE_E_{code.name}", -(i + 1), code.value)
            for i, code in enumerate(checks.SceneCode)]


# --- C ---------------------------------------------------------------------------------------

def _c_field(name: str, field: np.dtype) -> tuple[str, int]:
    """(declaration, C alignment) of one field; nested shapes become C arrays."""
    base, shape = field.subdtype if field.subdtype else (field, ())
    if base.kind == "S":
        ctype, dims, align = "char", (base.itemsize, *shape), 1
    elif base.kind == "V" or base.str not in _C_SCALARS:
        raise CodegenError(f"field {name}: no C type for {base}")
    else:
        ctype, dims, align = _C_SCALARS[base.str], tuple(shape), base.itemsize
    return f"{ctype} {name}" + "".join(f"[{n}]" for n in dims) + ";", align


def _c_struct(dtype_name: str, dtype: np.dtype) -> list[str]:
    cname = c_type_name(dtype_name)
    lines = [f"/* {dtype_name}: {dtype.itemsize} bytes. */", f"typedef struct {cname} {{"]
    cursor, struct_align, pads = 0, 1, 0
    fields = sorted(dtype.names, key=lambda n: dtype.fields[n][1])
    for name in fields:
        field, offset = dtype.fields[name][:2]
        decl, align = _c_field(name, field)
        natural = fmt.align_up(cursor, align)
        if offset < natural:
            raise CodegenError(f"{dtype_name}.{name} at offset {offset} is not {align}-aligned "
                               f"after the previous field (C would place it at {natural})")
        if offset > natural:
            lines.append(f"    uint8_t reserved{pads}_[{offset - cursor}];")
            pads += 1
        lines.append(f"    {decl:<40} /* offset {offset}, {field.itemsize} bytes */")
        cursor, struct_align = offset + field.itemsize, max(struct_align, align)
    if dtype.itemsize % struct_align:
        raise CodegenError(f"{dtype_name}: size {dtype.itemsize} is not a multiple of its "
                           f"alignment {struct_align}")
    if dtype.itemsize > cursor:
        lines.append(f"    uint8_t reserved{pads}_[{dtype.itemsize - cursor}];")
    lines.append(f"}} {cname};")
    lines.append(f"HSCENE_STATIC_ASSERT(sizeof({cname}) == {dtype.itemsize}, "
                 f"\"{cname} size\");")
    for name in fields:
        lines.append(f"HSCENE_STATIC_ASSERT(offsetof({cname}, {name}) == "
                     f"{dtype.fields[name][1]}, \"{cname}.{name} offset\");")
    return lines + [""]


def _c_literal(value: int | str | bytes) -> str:
    if isinstance(value, int):
        return f"{value}u" if value >= 0 else f"({value})"
    raw = value.encode("utf-8") if isinstance(value, str) else value
    return '"' + "".join(chr(b) if 32 <= b < 127 and chr(b) not in '"\\?' else f"\\{b:03o}"
                         for b in raw) + '"'


def _doc_line(obj: object) -> str:
    doc = vars(obj).get("__doc__")
    return doc.strip().splitlines()[0].replace("``", "") if doc else ""


def _c_enums() -> list[str]:
    lines = []
    for name, cls in enums().items():
        prefix = "HSCENE_" + _snake(name).upper()
        doc = _doc_line(cls)
        lines.append(f"/* {name}" + (f": {doc}" if doc else "") + " */")
        if issubclass(cls, enum.IntFlag):
            for member in cls:
                lines.append(f"#define {prefix}_{member.name} 0x{int(member):x}u")
            lines.append(f"#define {prefix}_KNOWN_BITS 0x{int(sum(cls)):x}u")
        else:
            ctype = f"hscene_{_snake(name)}"
            lines.append(f"typedef enum {ctype} {{")
            lines += [f"    {prefix}_{m.name} = {int(m)}," for m in cls]
            lines.append(f"}} {ctype};")
            lines.append(f"#define {prefix}_MAX {int(max(cls))}u")
        lines.append("")
    return lines


def _c_constants() -> list[str]:
    lines = ["/* Constants of runtime/format.py. */"]
    for name, value in constants().items():
        lines.append(f"#define HSCENE_{name} {_c_literal(value)}")
    lines.append(f"#define HSCENE_MAGIC_SIZE {len(fmt.MAGIC)}u")
    lines.append(f"#define HSCENE_SECTION_COUNT {len(fmt.SECTION_DTYPES)}u")
    table_end = fmt.HEADER_DTYPE.itemsize + len(fmt.SECTION_DTYPES) * fmt.SECTION_DTYPE.itemsize
    lines.append(f"#define HSCENE_TABLE_END {table_end}u")
    lines.append("/* Vertex input (runtime.attribute_descriptions): location, VkFormat, offset. */")
    for (location, vk_format, offset), name in zip(fmt.vertex_attribute_formats(),
                                                   fmt.VERTEX_DTYPE.names, strict=True):
        upper = name.upper()
        lines.append(f"#define HSCENE_VERTEX_{upper}_LOCATION {location}u")
        lines.append(f"#define HSCENE_VERTEX_{upper}_FORMAT {vk_format}u")
        lines.append(f"#define HSCENE_VERTEX_{upper}_OFFSET {offset}u")
    lines.append("/* Limits of the metadata section (runtime/checks.py). */")
    for name in ("MAX_METADATA_BYTES", "MAX_METADATA_DEPTH", "MAX_METADATA_INT"):
        lines.append(f"#define HSCENE_{name} {getattr(checks, name)}ull")
    return lines + [""]


def _c_errors() -> list[str]:
    lines = ["/* Return codes: 0, or the negative code of the runtime.checks.SceneCode that",
             "   runtime.open raises for the same file (hscene_error_name gives its string). */",
             "typedef enum hscene_result {", "    HSCENE_OK = 0,"]
    lines += [f"    {c} = {v}, /* {s} */" for c, v, s in error_codes()]
    return lines + ["} hscene_result;", ""]


def _c_file_struct() -> list[str]:
    lines = ["/* An open scene: typed views of every section, valid until hscene_close. */",
             "typedef struct hscene_file {",
             "    const hscene_header *header;",
             "    const hscene_section *sections; /* HSCENE_SECTION_COUNT entries */"]
    for kind, ctype, pointer, count in section_fields():
        lines.append(f"    const {ctype} *{pointer};")
        lines.append(f"    size_t {count}; /* section {kind.name} */")
    lines += ["    const void *data; /* the whole file */",
              "    size_t size;",
              "    const char *reason; /* after a failure: which check failed, in words */",
              "    int mapped_; /* hscene_close unmaps data */",
              "} hscene_file;", ""]
    return lines


def _c_generated_reader_tables() -> str:
    crc = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        crc.append(c)
    assert zlib.crc32(b"123456789") == 0xCBF43926  # the polynomial zlib and this table use
    rows = [", ".join(f"0x{c:08x}u" for c in crc[i:i + 6]) for i in range(0, 256, 6)]
    layout = "\n".join(f"    {{{int(k)}u, {d.itemsize}u}}, /* {k.name} */"
                       for k, d in fmt.SECTION_DTYPES.items())
    threshold = (1 << 1024) - (1 << 970)  # the smallest decimal a double rounds to infinity
    return ("static const uint32_t hscene_crc_table_[256] = {\n    "
            + ",\n    ".join(rows) + "\n};\n\n"
            + "static const struct { uint32_t kind; uint64_t stride; } "
            + "hscene_layout_[HSCENE_SECTION_COUNT] = {\n" + layout + "\n};\n\n"
            + "/* 2^1024 - 2^970: a decimal at least this large rounds to an infinite double. */\n"
            + f"static const char hscene_double_overflow_[] = \"{threshold}\";\n")


_METADATA_KINDS = ("object", "array", "string", "count", "atlas")


def _c_metadata_rules() -> str:
    """`runtime.checks.METADATA_KEYS` and the atlas record's fields as C tables."""
    kinds = "\n".join(f"#define HSCENE_META_{k.upper()}_ {i}"
                      for i, k in enumerate(_METADATA_KINDS))
    rules = []
    for pattern, kind in checks.METADATA_KEYS:
        if kind not in _METADATA_KINDS:
            raise CodegenError(f"metadata kind {kind!r} has no C check")
        parts = pattern.split("/")[1:]
        if len(parts) > 6 or any(not p.isascii() or '"' in p or "\\" in p for p in parts):
            raise CodegenError(f"metadata pattern {pattern!r} does not fit the C rule table")
        cells = ", ".join(f'"{p}"' for p in parts)
        rules.append(f"    {{{len(parts)}, HSCENE_META_{kind.upper()}_, {{{cells}}}}},")
    fields = []
    for name, test in checks._ATLAS_FIELDS.items():
        number = {checks._is_count: 0, checks._is_number: 1}.get(test)
        if number is None:
            raise CodegenError(f"atlas field {name}: no C check for {test}")
        fields.append(f'    {{"{name}", {number}}},')
    return (kinds + "\n\nstatic const struct { unsigned parts; int kind; const char *part[6]; } "
            f"hscene_meta_rules_[{len(rules)}] = {{\n" + "\n".join(rules) + "\n};\n\n"
            "/* Fields of an atlas record: 0 a count (integer >= 0), 1 any number. */\n"
            "static const struct { const char *name; int number; } "
            f"hscene_atlas_fields_[{len(fields)}] = {{\n" + "\n".join(fields) + "\n};\n")


def _c_error_names() -> str:
    cases = "\n".join(f"    case {c}: return \"{s}\";" for c, _, s in error_codes())
    return ("const char *hscene_error_name(int code)\n{\n    switch (code) {\n"
            "    case HSCENE_OK: return \"OK\";\n" + cases
            + "\n    default: return \"E_UNKNOWN\";\n    }\n}\n")


def c_header() -> str:
    """The text of `include/hscene.h`."""
    lines = [_PROLOGUE]
    lines += _c_constants()
    lines += _c_enums()
    lines += _c_errors()
    for name, dtype in scalar_dtypes().items():
        lines += [f"typedef {_C_SCALARS[dtype.str]} {c_type_name(name)}; /* {name} */", ""]
    lines += ["/* Records: the dtypes of runtime/format.py, field for field (little-endian). */",
              ""]
    for name, dtype in record_dtypes().items():
        lines += _c_struct(name, dtype)
    lines += _c_file_struct()
    lines.append(_API)
    lines.append("#ifdef HSCENE_IMPLEMENTATION")
    lines.append(_IMPL_INCLUDES)
    lines.append(_c_generated_reader_tables())
    lines.append(_c_metadata_rules())
    lines.append(_c_error_names())
    lines.append(_READER)
    lines.append("#endif /* HSCENE_IMPLEMENTATION */")
    return "\n".join(lines).rstrip() + "\n"


_PROLOGUE = """\
/* hscene.h: the .hscene scene file (docs/FORMAT.md) for C and C++, with a reader.
 *
 * GENERATED by `python -m runtime.format --emit-c` from runtime/format.py; do not edit (a test
 * regenerates it and fails on any difference).
 *
 * Use: include it anywhere for the records; in exactly one C or C++ file,
 *     #define HSCENE_IMPLEMENTATION
 *     #include "hscene.h"
 * for the reader (POSIX: open, fstat, mmap). hscene_open maps a file and makes every check
 * Python's runtime.open makes, in the same order; it returns HSCENE_OK or the negative
 * HSCENE_E_* of the runtime.checks.SceneCode runtime.open raises for the same file. Records are
 * little-endian and read in place, so the reader refuses to compile for a big-endian target.
 */
#ifndef HSCENE_H
#define HSCENE_H

#include <stddef.h>
#include <stdint.h>

#if defined(__BYTE_ORDER__) && defined(__ORDER_LITTLE_ENDIAN__) \\
    && __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "hscene.h reads little-endian records in place"
#endif

#ifdef __cplusplus
#define HSCENE_STATIC_ASSERT(cond, msg) static_assert(cond, msg)
extern "C" {
#else
#define HSCENE_STATIC_ASSERT(cond, msg) _Static_assert(cond, msg)
#endif
"""

_API = """\
/* hscene_open_options flags. */
#define HSCENE_OPEN_SKIP_SECTION_CRC 0x1u /* runtime.open(verify_checksums=False) */

/* Map and check `path`; on success fill `out` and return HSCENE_OK, else return a negative
   HSCENE_E_* with `out` cleared but for `out->reason`. */
int hscene_open(const char *path, hscene_file *out);
int hscene_open_options(const char *path, unsigned options, hscene_file *out);
/* Check a file already in memory (8-byte aligned; it must outlive `out`): the same checks and
   codes; hscene_close then releases nothing. */
int hscene_open_memory(const void *data, size_t size, unsigned options, hscene_file *out);
/* Unmap the file (when hscene_open mapped it) and clear `f`; a cleared `f` is left alone. */
void hscene_close(hscene_file *f);
/* zlib's CRC-32: pass 0 to start, the previous result to continue. */
uint32_t hscene_crc32(uint32_t crc, const void *data, size_t size);
/* The runtime.checks.SceneCode string of a code ("E_HSCENE_MAGIC"), "OK" for 0. */
const char *hscene_error_name(int code);

/* The packed words of a TLAS instance (VkAccelerationStructureInstanceKHR bit-fields). */
static inline uint32_t hscene_tlas_custom_index(const hscene_tlas_instance *t)
{ return t->custom_index_mask & HSCENE_MAX_CUSTOM_INDEX; }
static inline uint32_t hscene_tlas_mask(const hscene_tlas_instance *t)
{ return t->custom_index_mask >> HSCENE_CUSTOM_INDEX_BITS; }
static inline uint32_t hscene_tlas_sbt_offset(const hscene_tlas_instance *t)
{ return t->sbt_offset_flags & HSCENE_MAX_SBT_OFFSET; }
static inline uint32_t hscene_tlas_flags(const hscene_tlas_instance *t)
{ return t->sbt_offset_flags >> HSCENE_SBT_OFFSET_BITS; }

#ifdef __cplusplus
}
#endif
#endif /* HSCENE_H */
"""

_IMPL_INCLUDES = """\
#ifndef HSCENE_IMPLEMENTATION_DONE_
#define HSCENE_IMPLEMENTATION_DONE_
#include <fcntl.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>
#ifdef O_CLOEXEC
#define HSCENE_O_CLOEXEC_ O_CLOEXEC
#else
#define HSCENE_O_CLOEXEC_ 0
#endif
#ifdef __cplusplus
extern "C" {
#endif
"""

_READER = r"""
uint32_t hscene_crc32(uint32_t crc, const void *data, size_t size)
{
    const uint8_t *p = (const uint8_t *)data;
    crc = ~crc;
    while (size--)
        crc = hscene_crc_table_[(crc ^ *p++) & 0xffu] ^ (crc >> 8);
    return ~crc;
}

#define HSCENE_FAIL_(code, why) do { out->reason = (why); return (code); } while (0)

/* A float's bits are finite: not every exponent bit set (read through memcpy, never as a
   float, so fast-math options cannot fold the test away). */
static int hscene_finite_(const float *v, size_t n)
{
    size_t i;
    for (i = 0; i < n; i++) {
        uint32_t bits;
        memcpy(&bits, &v[i], 4);
        if ((bits & 0x7f800000u) == 0x7f800000u)
            return 0;
    }
    return 1;
}

/* --- runtime.container.unpack --------------------------------------------------------- */

static int hscene_container_(const uint8_t *p, size_t size, unsigned options, hscene_file *out)
{
    const hscene_header *h = (const hscene_header *)p;
    const hscene_section *s;
    const uint8_t *base[HSCENE_SECTION_COUNT];
    size_t count[HSCENE_SECTION_COUNT];
    uint64_t table_end, cursor;
    uint32_t crc;
    unsigned i;
    static const uint8_t zero_crc[4] = {0, 0, 0, 0};

    if (size < sizeof(hscene_header))
        HSCENE_FAIL_(HSCENE_E_STRUCTURE, "file shorter than the header");
    if (memcmp(h->magic, HSCENE_MAGIC, HSCENE_MAGIC_SIZE) != 0)
        HSCENE_FAIL_(HSCENE_E_MAGIC, "not a .hscene file (bad magic)");
    if (h->version != HSCENE_FORMAT_VERSION)
        HSCENE_FAIL_(HSCENE_E_VERSION, "a format version this reader does not read");
    if (h->file_size != (uint64_t)size)
        HSCENE_FAIL_(HSCENE_E_STRUCTURE, "header file_size is not the file's size");
    if (h->flags & ~HSCENE_HEADER_FLAGS_KNOWN_BITS)
        HSCENE_FAIL_(HSCENE_E_FLAGS, "unknown header flags");
    table_end = sizeof(hscene_header) + (uint64_t)h->section_count * sizeof(hscene_section);
    if (h->section_count != HSCENE_SECTION_COUNT || table_end > size)
        HSCENE_FAIL_(HSCENE_E_STRUCTURE, "wrong section count");
    crc = hscene_crc32(0, p, offsetof(hscene_header, header_crc));
    crc = hscene_crc32(crc, zero_crc, 4);
    crc = hscene_crc32(crc, p + offsetof(hscene_header, header_crc) + 4,
                       (size_t)table_end - offsetof(hscene_header, header_crc) - 4);
    if (crc != h->header_crc)
        HSCENE_FAIL_(HSCENE_E_CHECKSUM, "header or section table checksum mismatch");

    s = (const hscene_section *)(p + sizeof(hscene_header));
    cursor = table_end;
    for (i = 0; i < HSCENE_SECTION_COUNT; i++) {
        const hscene_section *e = &s[i];
        uint64_t stride = hscene_layout_[i].stride, j;
        if (e->kind != hscene_layout_[i].kind)
            HSCENE_FAIL_(HSCENE_E_STRUCTURE, "a section is missing or out of order");
        if (e->stride != stride || e->byte_size % stride || e->byte_size / stride != e->count)
            HSCENE_FAIL_(HSCENE_E_STRUCTURE, "a section's stride x count is not its byte size");
        if (e->offset % HSCENE_SECTION_ALIGNMENT || e->offset < cursor || e->offset > size
            || e->byte_size > size - e->offset)
            HSCENE_FAIL_(HSCENE_E_STRUCTURE, "a section is misaligned or out of bounds");
        for (j = cursor; j < e->offset; j++)
            if (p[j])
                HSCENE_FAIL_(HSCENE_E_STRUCTURE, "non-zero padding before a section");
        if (!(options & HSCENE_OPEN_SKIP_SECTION_CRC)
            && hscene_crc32(0, p + e->offset, (size_t)e->byte_size) != e->crc)
            HSCENE_FAIL_(HSCENE_E_CHECKSUM, "a section's checksum does not match");
        base[i] = p + e->offset;
        count[i] = (size_t)e->count;
        cursor = e->offset + e->byte_size;
    }
    if (cursor != size)
        HSCENE_FAIL_(HSCENE_E_STRUCTURE, "trailing bytes after the last section");
    HSCENE_SECTION_VIEWS_
    out->header = h;
    out->sections = s;
    return HSCENE_OK;
}

/* --- runtime.checks.check_tables, check by check in its order ---------------------------- */

static int hscene_check_meshes_(hscene_file *out)
{
    const hscene_mesh *m = out->meshes;
    size_t n = out->mesh_count, k;
    uint64_t vertices = 0, indices = 0, i;
    int tiled = 1;
    for (k = 0; k < n; k++) {
        if (m[k].first_vertex != vertices || m[k].first_index != indices || m[k].index_count % 3)
            tiled = 0;
        vertices += m[k].vertex_count;
        indices += m[k].index_count;
    }
    if (!tiled || vertices != out->vertex_count || indices != out->index_count)
        HSCENE_FAIL_(HSCENE_E_RANGE,
                     "mesh vertex and index ranges do not tile the vertex and index arrays");
    for (k = 0; k < n; k++)
        if (m[k].material_id >= out->material_count)
            HSCENE_FAIL_(HSCENE_E_RANGE, "a mesh names a material that does not exist");
    for (k = 0; k < n; k++)
        if (m[k].group_id >= out->group_count)
            HSCENE_FAIL_(HSCENE_E_RANGE, "a mesh names a group that does not exist");
    for (k = 0; k < n; k++)
        for (i = m[k].first_index; i < (uint64_t)m[k].first_index + m[k].index_count; i++)
            if (out->indices[i] >= m[k].vertex_count)
                HSCENE_FAIL_(HSCENE_E_RANGE, "an index is outside its mesh's vertex range");
    for (k = 0; k < n; k++)
        if (m[k].flags & ~HSCENE_MESH_FLAGS_KNOWN_BITS)
            HSCENE_FAIL_(HSCENE_E_FLAGS, "unknown mesh flags");
    for (k = 0; k < n; k++)
        if (!(m[k].flags & HSCENE_MESH_FLAGS_DEGENERATE) != (m[k].index_count != 0))
            HSCENE_FAIL_(HSCENE_E_FLAGS, "a mesh's DEGENERATE flag does not say whether it "
                                         "has triangles");
    return HSCENE_OK;
}

static int hscene_check_groups_and_geometries_(hscene_file *out)
{
    const hscene_group *g = out->groups;
    const hscene_geometry *geo = out->geometries;
    size_t k;
    for (k = 0; k < out->group_count; k++)
        if ((uint64_t)g[k].first_geometry + g[k].geometry_count > out->geometry_count)
            HSCENE_FAIL_(HSCENE_E_RANGE,
                         "a group's geometry range lies outside the geometry table");
    for (k = 0; k < out->geometry_count; k++)
        if (geo[k].mesh_id >= out->mesh_count || geo[k].material_id >= out->material_count)
            HSCENE_FAIL_(HSCENE_E_RANGE, "a geometry names a mesh or material that does not exist");
    for (k = 0; k < out->geometry_count; k++)
        if (out->meshes[geo[k].mesh_id].index_count == 0)
            HSCENE_FAIL_(HSCENE_E_RANGE, "a geometry names a mesh without triangles");
    for (k = 0; k < out->geometry_count; k++)
        if (geo[k].flags & ~HSCENE_GEOMETRY_FLAGS_KNOWN_BITS)
            HSCENE_FAIL_(HSCENE_E_FLAGS, "unknown geometry flags");
    return HSCENE_OK;
}

static int hscene_check_instances_(hscene_file *out)
{
    size_t k;
    for (k = 0; k < out->instance_count; k++)
        if (out->instances[k].mesh_id >= out->mesh_count
            || out->instances[k].material_id >= out->material_count)
            HSCENE_FAIL_(HSCENE_E_RANGE,
                         "an instance names a mesh or material that does not exist");
    return HSCENE_OK;
}

static int hscene_check_tlas_(hscene_file *out)
{
    const hscene_tlas_instance *t = out->tlas_instances;
    size_t n = out->tlas_instance_count, k;
    for (k = 0; k < n; k++)
        if (t[k].group_id >= out->group_count)
            HSCENE_FAIL_(HSCENE_E_RANGE, "a TLAS instance names a group that does not exist");
    for (k = 0; k < n; k++)
        if (out->groups[t[k].group_id].geometry_count == 0)
            HSCENE_FAIL_(HSCENE_E_RANGE, "a TLAS instance names a group without geometry");
    for (k = 0; k < n; k++)
        if (hscene_tlas_custom_index(&t[k]) != out->groups[t[k].group_id].first_geometry)
            HSCENE_FAIL_(HSCENE_E_CUSTOM_INDEX,
                         "a TLAS instance's custom index is not its group's first geometry");
    for (k = 0; k < n; k++)
        if (hscene_tlas_flags(&t[k]) & ~HSCENE_INSTANCE_FLAGS_KNOWN_BITS)
            HSCENE_FAIL_(HSCENE_E_FLAGS, "unknown TLAS instance flags");
    for (k = 0; k < n; k++)
        if (hscene_tlas_sbt_offset(&t[k]))
            HSCENE_FAIL_(HSCENE_E_STRUCTURE, "a TLAS instance has a non-zero SBT record offset");
    return HSCENE_OK;
}

#define HSCENE_FLOATS_(field) (sizeof(field) / sizeof(float))

static int hscene_check_values_(hscene_file *out)
{
    size_t k;
    for (k = 0; k < out->mesh_count; k++)
        if (!hscene_finite_(out->meshes[k].aabb_min, HSCENE_FLOATS_(out->meshes[k].aabb_min)))
            HSCENE_FAIL_(HSCENE_E_RANGE, "a mesh AABB is not finite");
    for (k = 0; k < out->mesh_count; k++)
        if (!hscene_finite_(out->meshes[k].aabb_max, HSCENE_FLOATS_(out->meshes[k].aabb_max)))
            HSCENE_FAIL_(HSCENE_E_RANGE, "a mesh AABB is not finite");
    for (k = 0; k < out->instance_count; k++)
        if (!hscene_finite_(out->instances[k].aabb_min,
                            HSCENE_FLOATS_(out->instances[k].aabb_min))
            || !hscene_finite_(out->instances[k].aabb_max,
                               HSCENE_FLOATS_(out->instances[k].aabb_max))
            || !hscene_finite_(&out->instances[k].transform[0][0],
                               HSCENE_FLOATS_(out->instances[k].transform)))
            HSCENE_FAIL_(HSCENE_E_RANGE, "an instance AABB or transform is not finite");
    for (k = 0; k < out->tlas_instance_count; k++)
        if (!hscene_finite_(&out->tlas_instances[k].transform[0][0],
                            HSCENE_FLOATS_(out->tlas_instances[k].transform)))
            HSCENE_FAIL_(HSCENE_E_RANGE, "a TLAS instance transform is not finite");
    for (k = 0; k < out->material_count; k++)
        if (out->materials[k].alpha_mode > HSCENE_ALPHA_MODE_MAX
            || out->materials[k].double_sided > 1)
            HSCENE_FAIL_(HSCENE_E_RANGE,
                         "a material has an invalid alpha mode or double-sided value");
    for (k = 0; k < out->material_count; k++)
        if (!hscene_finite_(&out->materials[k].alpha_cutoff, 1))
            HSCENE_FAIL_(HSCENE_E_RANGE, "a material's alpha cutoff is not finite");
    /* Every float of every vertex (the record is packed floats). */
    if (!hscene_finite_((const float *)(const void *)out->vertices,
                        out->vertex_count * (sizeof(hscene_vertex) / sizeof(float))))
        HSCENE_FAIL_(HSCENE_E_RANGE, "a vertex has a non-finite attribute");
    return HSCENE_OK;
}

/* --- runtime.checks.decode_metadata ------------------------------------------------------ */

/* Strict UTF-8 as Python decodes it: no overlong forms, no surrogates, nothing past U+10FFFF. */
static int hscene_utf8_(const uint8_t *s, size_t n)
{
    size_t i = 0;
    while (i < n) {
        uint8_t c = s[i];
        size_t len, k;
        uint32_t cp;
        if (c < 0x80) { i++; continue; }
        if (c >= 0xc2 && c <= 0xdf) { len = 2; cp = c & 0x1fu; }
        else if (c >= 0xe0 && c <= 0xef) { len = 3; cp = c & 0x0fu; }
        else if (c >= 0xf0 && c <= 0xf4) { len = 4; cp = c & 0x07u; }
        else return 0;
        if (n - i < len)
            return 0;
        for (k = 1; k < len; k++) {
            if ((s[i + k] & 0xc0) != 0x80)
                return 0;
            cp = (cp << 6) | (s[i + k] & 0x3fu);
        }
        if ((len == 3 && (cp < 0x800 || (cp >= 0xd800 && cp <= 0xdfff)))
            || (len == 4 && (cp < 0x10000 || cp > 0x10ffff)))
            return 0;
        i += len;
    }
    return 1;
}

typedef struct hscene_json_ {
    const uint8_t *s;
    size_t n, i;
} hscene_json_;

static void hscene_ws_(hscene_json_ *j)
{
    while (j->i < j->n && (j->s[j->i] == ' ' || j->s[j->i] == '\t' || j->s[j->i] == '\n'
                           || j->s[j->i] == '\r'))
        j->i++;
}

static int hscene_hex_(uint8_t c)
{
    return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f') || (c >= 'A' && c <= 'F');
}

/* A string from its opening quote, as Python's json reads it (no control character, the
   escapes \" \\ \/ \b \f \n \r \t \uXXXX). */
static int hscene_string_(hscene_json_ *j)
{
    j->i++;
    while (j->i < j->n) {
        uint8_t c = j->s[j->i++];
        if (c == '"')
            return 1;
        if (c < 0x20)
            return 0;
        if (c == '\\') {
            if (j->i >= j->n)
                return 0;
            c = j->s[j->i++];
            if (c == 'u') {
                int k;
                if (j->n - j->i < 4)
                    return 0;
                for (k = 0; k < 4; k++)
                    if (!hscene_hex_(j->s[j->i + k]))
                        return 0;
                j->i += 4;
            } else if (!strchr("\"\\/bfnrt", c) || c == 0) {
                return 0;
            }
        }
    }
    return 0;
}

static int hscene_digit_(const hscene_json_ *j)
{
    return j->i < j->n && j->s[j->i] >= '0' && j->s[j->i] <= '9';
}

/* Whether the decimal digits d[0..n) (a first digit non-zero), read as an integer of `whole`
   digits and a fraction, are at least 2^1024 - 2^970: a double would be infinite. */
static int hscene_overflows_(const uint8_t *d, size_t n, const uint8_t *frac, size_t nf,
                             int64_t whole)
{
    const size_t width = sizeof(hscene_double_overflow_) - 1;
    size_t k;
    if (whole != (int64_t)width)
        return whole > (int64_t)width;
    for (k = 0; k < width; k++) {
        uint8_t c = k < n ? d[k] : (k - n < nf ? frac[k - n] : '0');
        if (c != (uint8_t)hscene_double_overflow_[k])
            return c > (uint8_t)hscene_double_overflow_[k];
    }
    return 1;
}

/* A number (JSON grammar, as Python's json matches it): an integer must be at most
   HSCENE_MAX_METADATA_INT in magnitude, any other number finite as a double. */
static int hscene_number_(hscene_json_ *j)
{
    const uint8_t *ip, *fp = NULL;
    size_t ni, nf = 0, k;
    int64_t exp = 0;
    int has_exp = 0;
    if (j->i < j->n && j->s[j->i] == '-')
        j->i++;
    if (!hscene_digit_(j))
        return 0;
    ip = j->s + j->i;
    if (j->s[j->i] == '0')
        j->i++;
    else
        while (hscene_digit_(j))
            j->i++;
    ni = (size_t)(j->s + j->i - ip);
    if (j->i + 1 < j->n && j->s[j->i] == '.' && j->s[j->i + 1] >= '0' && j->s[j->i + 1] <= '9') {
        j->i++;
        fp = j->s + j->i;
        while (hscene_digit_(j))
            j->i++;
        nf = (size_t)(j->s + j->i - fp);
    }
    if (j->i < j->n && (j->s[j->i] == 'e' || j->s[j->i] == 'E')) {
        size_t at = j->i++;
        int negative = 0;
        if (j->i < j->n && (j->s[j->i] == '+' || j->s[j->i] == '-'))
            negative = j->s[j->i++] == '-';
        if (!hscene_digit_(j)) {
            j->i = at; /* "1e" is the number 1 followed by an e */
        } else {
            has_exp = 1;
            while (hscene_digit_(j)) {
                if (exp < 1000000000)
                    exp = exp * 10 + (j->s[j->i] - '0');
                j->i++;
            }
            if (negative)
                exp = -exp;
        }
    }
    if (!fp && !has_exp) {
        uint64_t v = 0;
        if (ni > 16)
            return 0;
        for (k = 0; k < ni; k++)
            v = v * 10 + (uint64_t)(ip[k] - '0');
        return v <= HSCENE_MAX_METADATA_INT;
    }
    /* Skip leading zeros of the integer part, then of the fraction. */
    for (k = 0; k < ni && ip[k] == '0'; k++)
        ;
    if (k < ni)
        return !hscene_overflows_(ip + k, ni - k, fp, nf, (int64_t)(ni - k) + exp);
    for (k = 0; k < nf && fp[k] == '0'; k++)
        ;
    if (k == nf)
        return 1; /* zero */
    return !hscene_overflows_(fp + k, nf - k, NULL, 0, exp - (int64_t)k);
}

static int hscene_literal_(hscene_json_ *j, const char *word)
{
    size_t n = strlen(word);
    if (j->n - j->i < n || memcmp(j->s + j->i, word, n) != 0)
        return 0;
    j->i += n;
    return 1;
}

/* One JSON document holding an object (`json.loads` and an isinstance check), without
   recursion: the open containers are a bit stack no deeper than HSCENE_MAX_METADATA_DEPTH. */
static int hscene_json_object_(const uint8_t *s, size_t n)
{
    hscene_json_ j;
    uint8_t open[HSCENE_MAX_METADATA_DEPTH];
    size_t depth = 0;
    j.s = s;
    j.n = n;
    j.i = 0;
    hscene_ws_(&j);
    if (j.i >= n || s[j.i] != '{')
        return 0;
    for (;;) {
        /* At a value. */
        hscene_ws_(&j);
        if (j.i >= n)
            return 0;
        if (s[j.i] == '{' || s[j.i] == '[') {
            if (depth == HSCENE_MAX_METADATA_DEPTH)
                return 0;
            open[depth++] = s[j.i++];
            hscene_ws_(&j);
            if (j.i < n && s[j.i] == (open[depth - 1] == '{' ? '}' : ']')) {
                j.i++;
                depth--;
            } else if (open[depth - 1] == '{') {
                if (j.i >= n || s[j.i] != '"' || !hscene_string_(&j))
                    return 0;
                hscene_ws_(&j);
                if (j.i >= n || s[j.i++] != ':')
                    return 0;
                continue;
            } else {
                continue;
            }
        } else if (s[j.i] == '"') {
            if (!hscene_string_(&j))
                return 0;
        } else if (s[j.i] == '-' || (s[j.i] >= '0' && s[j.i] <= '9')) {
            if (!hscene_number_(&j))
                return 0;
        } else if (!hscene_literal_(&j, "true") && !hscene_literal_(&j, "false")
                   && !hscene_literal_(&j, "null")) {
            return 0; /* NaN and Infinity included: the runtime refuses them */
        }
        /* After a value: close containers or go on to the next member. */
        for (;;) {
            hscene_ws_(&j);
            if (depth == 0)
                return j.i == n;
            if (j.i >= n)
                return 0;
            if (s[j.i] == (open[depth - 1] == '{' ? '}' : ']')) {
                j.i++;
                depth--;
                continue;
            }
            if (s[j.i++] != ',')
                return 0;
            if (open[depth - 1] == '{') {
                hscene_ws_(&j);
                if (j.i >= n || s[j.i] != '"' || !hscene_string_(&j))
                    return 0;
                hscene_ws_(&j);
                if (j.i >= n || s[j.i++] != ':')
                    return 0;
            }
            break;
        }
    }
}

/* --- the known keys (runtime.checks.METADATA_KEYS), on a document already validated ---- */

static long hscene_hex4_(const uint8_t *s)
{
    long v = 0;
    int k;
    for (k = 0; k < 4; k++)
        v = v * 16 + (s[k] <= '9' ? s[k] - '0' : (s[k] | 0x20) - 'a' + 10);
    return v;
}

/* The next code point of the JSON string at *p (inside its quotes, escapes decoded, a
   surrogate pair escape combined as Python's json combines it); -1 at the closing quote. */
static long hscene_code_point_(const uint8_t **p)
{
    const uint8_t *s = *p;
    long cp;
    if (*s == '"')
        return -1;
    if (*s == '\\') {
        static const char from[] = "\"\\/bfnrt", to[] = "\"\\/\b\f\n\r\t";
        if (s[1] != 'u') {
            *p = s + 2;
            return (long)(uint8_t)to[strchr(from, s[1]) - from];
        }
        cp = hscene_hex4_(s + 2);
        *p = s + 6;
        if (cp >= 0xd800 && cp <= 0xdbff && s[6] == '\\' && s[7] == 'u') {
            long low = hscene_hex4_(s + 8);
            if (low >= 0xdc00 && low <= 0xdfff) {
                *p = s + 12;
                return 0x10000 + ((cp - 0xd800) << 10) + (low - 0xdc00);
            }
        }
        return cp;
    }
    if (*s < 0x80) { *p = s + 1; return *s; }
    if (*s < 0xe0) { *p = s + 2; return ((long)(s[0] & 0x1f) << 6) | (s[1] & 0x3f); }
    if (*s < 0xf0) {
        *p = s + 3;
        return ((long)(s[0] & 0x0f) << 12) | ((long)(s[1] & 0x3f) << 6) | (s[2] & 0x3f);
    }
    *p = s + 4;
    return ((long)(s[0] & 0x07) << 18) | ((long)(s[1] & 0x3f) << 12) | ((long)(s[2] & 0x3f) << 6)
           | (s[3] & 0x3f);
}

/* Decoded comparison of two JSON strings (each at its opening quote). */
static int hscene_key_cmp_(const uint8_t *a, const uint8_t *b)
{
    a++;
    b++;
    for (;;) {
        long x = hscene_code_point_(&a), y = hscene_code_point_(&b);
        if (x != y)
            return x < y ? -1 : 1;
        if (x < 0)
            return 0;
    }
}

static int hscene_key_is_(const uint8_t *key, const char *word)
{
    long c;
    key++;
    while ((c = hscene_code_point_(&key)) >= 0)
        if (c != (uint8_t)*word++)
            return 0;
    return *word == 0;
}

/* The end of the value (or string) that starts at s[i]: the document is valid JSON. */
static size_t hscene_skip_(const uint8_t *s, size_t i)
{
    size_t depth = 0;
    do {
        if (s[i] == '"') {
            for (i++; s[i] != '"'; i++)
                if (s[i] == '\\')
                    i++;
            i++;
        } else if (s[i] == '{' || s[i] == '[') {
            depth++;
            i++;
        } else if (s[i] == '}' || s[i] == ']') {
            depth--;
            i++;
        } else if (depth) {
            i++;
        } else {
            while (!strchr(",}] \t\r\n", s[i]))
                i++;
        }
    } while (depth);
    return i;
}

static size_t hscene_skip_ws_(const uint8_t *s, size_t i)
{
    while (s[i] == ' ' || s[i] == '\t' || s[i] == '\n' || s[i] == '\r')
        i++;
    return i;
}

/* The members of the object (or elements of the array) whose bracket is at s[at]. */
typedef struct hscene_members_ {
    const uint8_t *s;
    size_t i;
    int object;
} hscene_members_;

static hscene_members_ hscene_members_begin_(const uint8_t *s, size_t at)
{
    hscene_members_ m;
    m.s = s;
    m.i = at + 1;
    m.object = s[at] == '{';
    return m;
}

/* The next member's key (0 in an array) and value positions; 0 after the last. */
static int hscene_members_next_(hscene_members_ *m, size_t *key, size_t *value)
{
    const uint8_t *s = m->s;
    size_t i = hscene_skip_ws_(s, m->i);
    if (s[i] == ',')
        i = hscene_skip_ws_(s, i + 1);
    if (s[i] == '}' || s[i] == ']')
        return 0;
    *key = 0;
    if (m->object) {
        *key = i;
        i = hscene_skip_ws_(s, hscene_skip_(s, i)); /* at the colon */
        i = hscene_skip_ws_(s, i + 1);
    }
    *value = i;
    m->i = hscene_skip_(s, i);
    return 1;
}

/* The value of the last member named `word` (a dict keeps the last of duplicate keys), or 0. */
static size_t hscene_last_(const uint8_t *s, size_t object, const char *word, size_t *key_at)
{
    hscene_members_ m = hscene_members_begin_(s, object);
    size_t key, value, found = 0;
    while (hscene_members_next_(&m, &key, &value))
        if (hscene_key_is_(s + key, word)) {
            found = value;
            *key_at = key;
        }
    return found;
}

static int hscene_is_count_(const uint8_t *s, size_t v)
{
    size_t end = hscene_skip_(s, v), k;
    int zero = 1;
    if (!(s[v] == '-' || (s[v] >= '0' && s[v] <= '9')))
        return 0;
    for (k = v; k < end; k++) {
        if (s[k] == '.' || s[k] == 'e' || s[k] == 'E')
            return 0;
        if (s[k] >= '1' && s[k] <= '9')
            zero = 0;
    }
    return s[v] != '-' || zero; /* -0 is the integer 0 */
}

static int hscene_is_number_(const uint8_t *s, size_t v)
{
    return s[v] == '-' || (s[v] >= '0' && s[v] <= '9');
}

/* The key of an atlas: a decimal mesh index, 1 to 10 ASCII digits. */
static int hscene_atlas_key_(const uint8_t *key)
{
    long c;
    int n = 0;
    key++;
    while ((c = hscene_code_point_(&key)) >= 0)
        if (c < '0' || c > '9' || ++n > 10)
            return 0;
    return n > 0;
}

static int hscene_kind_ok_(const uint8_t *s, int kind, size_t key, size_t v)
{
    size_t k, at;
    switch (kind) {
    case HSCENE_META_OBJECT_: return s[v] == '{';
    case HSCENE_META_ARRAY_: return s[v] == '[';
    case HSCENE_META_STRING_: return s[v] == '"';
    case HSCENE_META_COUNT_: return hscene_is_count_(s, v);
    default:
        if (!key || !hscene_atlas_key_(s + key) || s[v] != '{')
            return 0;
        for (k = 0; k < sizeof hscene_atlas_fields_ / sizeof hscene_atlas_fields_[0]; k++) {
            size_t f = hscene_last_(s, v, hscene_atlas_fields_[k].name, &at);
            if (!f || !(hscene_atlas_fields_[k].number ? hscene_is_number_(s, f)
                                                       : hscene_is_count_(s, f)))
                return 0;
        }
        return 1;
    }
}

typedef struct hscene_member_ {
    const uint8_t *key;
    size_t index, key_at, value;
} hscene_member_;

static int hscene_member_cmp_(const void *a, const void *b)
{
    const hscene_member_ *x = (const hscene_member_ *)a, *y = (const hscene_member_ *)b;
    int c = hscene_key_cmp_(x->key, y->key);
    return c ? c : (x->index < y->index ? -1 : 1);
}

static int hscene_match_(const uint8_t *s, unsigned rule, unsigned part, size_t key, size_t v);

/* Every distinct key's last member of the object at s[v] against the rest of the rule:
   sorted by key, then position, so that the last of each run of equal keys is the dict's. */
static int hscene_match_members_(const uint8_t *s, unsigned rule, unsigned part, size_t v)
{
    hscene_members_ m = hscene_members_begin_(s, v);
    hscene_member_ *all;
    size_t n = 0, k, key, value;
    int ok = 1;
    while (hscene_members_next_(&m, &key, &value))
        n++;
    if (!n)
        return 1;
    all = (hscene_member_ *)malloc(n * sizeof *all);
    if (!all)
        return -1;
    m = hscene_members_begin_(s, v);
    for (k = 0; hscene_members_next_(&m, &key, &value); k++) {
        all[k].key = s + key;
        all[k].index = k;
        all[k].key_at = key;
        all[k].value = value;
    }
    qsort(all, n, sizeof *all, hscene_member_cmp_);
    for (k = 0; k < n && ok == 1; k++)
        if (k + 1 == n || hscene_key_cmp_(all[k].key, all[k + 1].key) != 0)
            ok = hscene_match_(s, rule, part + 1, all[k].key_at, all[k].value);
    free(all);
    return ok;
}

/* 1 when every node of rule `rule` below the value at s[v] (parts from `part` on) has its
   kind, 0 when one has not, -1 when memory ran out; as runtime.checks._matches walks. */
static int hscene_match_(const uint8_t *s, unsigned rule, unsigned part, size_t key, size_t v)
{
    const char *name = hscene_meta_rules_[rule].part[part];
    if (part == hscene_meta_rules_[rule].parts)
        return hscene_kind_ok_(s, hscene_meta_rules_[rule].kind, key, v);
    if (s[v] == '{' && strcmp(name, "*") == 0)
        return hscene_match_members_(s, rule, part, v);
    if (s[v] == '{') {
        size_t at = 0, found = hscene_last_(s, v, name, &at);
        return found ? hscene_match_(s, rule, part + 1, at, found) : 1;
    }
    if (s[v] == '[' && strcmp(name, "*") == 0) {
        hscene_members_ m = hscene_members_begin_(s, v);
        size_t element, value;
        int ok = 1;
        while (ok == 1 && hscene_members_next_(&m, &element, &value))
            ok = hscene_match_(s, rule, part + 1, 0, value);
        return ok;
    }
    return 1;
}

static int hscene_check_metadata_(hscene_file *out)
{
    unsigned rule;
    if (out->metadata_size > HSCENE_MAX_METADATA_BYTES)
        HSCENE_FAIL_(HSCENE_E_METADATA, "metadata section larger than a reader decodes");
    if (!hscene_utf8_(out->metadata, out->metadata_size))
        HSCENE_FAIL_(HSCENE_E_METADATA, "metadata section is not UTF-8");
    if (!hscene_json_object_(out->metadata, out->metadata_size))
        HSCENE_FAIL_(HSCENE_E_METADATA, "metadata section is not a JSON object within the "
                                        "reader's bounds (depth, integers, finite numbers)");
    for (rule = 0; rule < sizeof hscene_meta_rules_ / sizeof hscene_meta_rules_[0]; rule++) {
        int ok = hscene_match_(out->metadata, rule, 0, 0, hscene_skip_ws_(out->metadata, 0));
        if (ok < 0)
            HSCENE_FAIL_(HSCENE_E_IO, "out of memory checking the metadata keys");
        if (!ok)
            HSCENE_FAIL_(HSCENE_E_METADATA, "a known metadata key has the wrong kind of value");
    }
    return HSCENE_OK;
}

/* --- hscene_open ------------------------------------------------------------------------- */

static int hscene_check_(const void *data, size_t size, unsigned options, hscene_file *out)
{
    int rc;
    if ((uintptr_t)data % 8)
        HSCENE_FAIL_(HSCENE_E_IO, "the buffer is not 8-byte aligned");
    if ((rc = hscene_container_((const uint8_t *)data, size, options, out)) != HSCENE_OK
        || (rc = hscene_check_meshes_(out)) != HSCENE_OK
        || (rc = hscene_check_groups_and_geometries_(out)) != HSCENE_OK
        || (rc = hscene_check_instances_(out)) != HSCENE_OK
        || (rc = hscene_check_tlas_(out)) != HSCENE_OK
        || (rc = hscene_check_values_(out)) != HSCENE_OK
        || (rc = hscene_check_metadata_(out)) != HSCENE_OK)
        return rc;
    out->data = data;
    out->size = size;
    return HSCENE_OK;
}

static int hscene_failed_(hscene_file *out, int rc)
{
    const char *reason = out->reason;
    memset(out, 0, sizeof *out);
    out->reason = reason;
    return rc;
}

int hscene_open_memory(const void *data, size_t size, unsigned options, hscene_file *out)
{
    int rc;
    memset(out, 0, sizeof *out);
    rc = hscene_check_(data, size, options, out);
    return rc == HSCENE_OK ? rc : hscene_failed_(out, rc);
}

int hscene_open_options(const char *path, unsigned options, hscene_file *out)
{
    struct stat st;
    void *map = NULL;
    size_t size;
    int fd, rc;
    static const uint64_t empty_[1] = {0};
    memset(out, 0, sizeof *out);
    /* Non-blocking, as runtime.files.open_regular: a FIFO is refused, never waited on. */
    fd = open(path, O_RDONLY | O_NONBLOCK | O_NOCTTY | HSCENE_O_CLOEXEC_);
    if (fd < 0)
        HSCENE_FAIL_(HSCENE_E_IO, "cannot open the file");
    if (fstat(fd, &st) != 0 || !S_ISREG(st.st_mode) || (uint64_t)st.st_size > SIZE_MAX) {
        close(fd);
        HSCENE_FAIL_(HSCENE_E_IO, "not a regular file, or cannot read it");
    }
    size = (size_t)st.st_size;
    if (size) {
        map = mmap(NULL, size, PROT_READ, MAP_SHARED, fd, 0);
        if (map == MAP_FAILED) {
            close(fd);
            HSCENE_FAIL_(HSCENE_E_IO, "cannot map the file");
        }
    }
    close(fd);
    rc = hscene_check_(map ? map : (const void *)empty_, size, options, out);
    if (rc != HSCENE_OK) {
        if (map)
            munmap(map, size);
        return hscene_failed_(out, rc);
    }
    out->mapped_ = map != NULL;
    return HSCENE_OK;
}

int hscene_open(const char *path, hscene_file *out)
{
    return hscene_open_options(path, 0, out);
}

void hscene_close(hscene_file *f)
{
    if (f->mapped_ && f->data)
        munmap((void *)f->data, f->size);
    memset(f, 0, sizeof *f);
}

#ifdef __cplusplus
}
#endif
#endif /* HSCENE_IMPLEMENTATION_DONE_ */
"""


def _section_views_code() -> str:
    """The C statements setting each section's pointer and count, in section order."""
    lines = []
    for i, (_, ctype, pointer, count) in enumerate(section_fields()):
        lines.append(f"out->{pointer} = (const {ctype} *)(const void *)base[{i}];")
        lines.append(f"out->{count} = count[{i}];")
    return "\n    ".join(lines)


_READER = _READER.replace("HSCENE_SECTION_VIEWS_", _section_views_code())


# --- GLSL --------------------------------------------------------------------------------------

def _glsl_member(name: str, field: np.dtype) -> tuple[str, int, int]:
    """(GLSL type, std430 alignment, size) of a field: u64 addresses become uvec2."""
    base, shape = field.subdtype if field.subdtype else (field, ())
    if base.str == "<u8" and shape == ():
        return "uvec2", 8, 8
    if base.str in _GLSL_SCALARS and shape == ():
        return _GLSL_SCALARS[base.str], 4, 4
    if base.str in _GLSL_VECTORS and len(shape) == 1 and shape[0] in (2, 3, 4):
        n = shape[0]
        return f"{_GLSL_VECTORS[base.str]}{n}", 8 if n == 2 else 16, 4 * n
    raise CodegenError(f"field {name}: no std430 GLSL type for {field}")


def _glsl_struct(glsl_name: str, dtype_name: str) -> list[str]:
    dtype = getattr(fmt, dtype_name)
    lines = [f"// {dtype_name} ({dtype.itemsize} bytes, std430).", f"struct {glsl_name} {{"]
    cursor, align_max = 0, 4
    for name in dtype.names:
        field, offset = dtype.fields[name][:2]
        gtype, align, size = _glsl_member(name, field)
        if fmt.align_up(cursor, align) != offset:
            raise CodegenError(f"{dtype_name}.{name}: std430 puts it at "
                               f"{fmt.align_up(cursor, align)}, the dtype at {offset}")
        lines.append(f"    {gtype} {name};")
        cursor, align_max = offset + size, max(align_max, align)
    if fmt.align_up(cursor, align_max) != dtype.itemsize:
        raise CodegenError(f"{dtype_name}: std430 size {fmt.align_up(cursor, align_max)} != "
                           f"{dtype.itemsize}")
    return lines + ["};", ""]


def _vertex_floats() -> Iterator[tuple[str, int, int]]:
    vertex = fmt.VERTEX_DTYPE
    for name in vertex.names:
        field, offset = vertex.fields[name][:2]
        if field.base != np.dtype("<f4") or offset % 4:
            raise CodegenError(f"VERTEX_DTYPE.{name} is not float32 at a 4-byte offset")
        yield name, offset // 4, field.itemsize // 4


def glsl_include() -> str:
    """The text of `runtime/shaders/hscene.glsl`."""
    vertex = fmt.VERTEX_DTYPE
    if vertex.itemsize % 4:
        raise CodegenError("VERTEX_DTYPE is not a whole number of floats")
    lines = [
        "// hscene.glsl: the .hscene records a shader reads (docs/FORMAT.md).",
        "// GENERATED by `python -m runtime.format --emit-glsl` from runtime/format.py; do not",
        "// edit (a test regenerates it and fails on any difference).",
        "#ifndef HSCENE_GLSL",
        "#define HSCENE_GLSL",
        "",
        f"// VERTEX_DTYPE ({vertex.itemsize} bytes) as 32-bit floats, for a std430 float[]",
        "// buffer_reference: a vertex's stride, then the first float of each attribute.",
        f"const uint VERTEX_FLOATS = {vertex.itemsize // 4}u;",
    ]
    for name, first, count in _vertex_floats():
        lines.append(f"const uint VERTEX_{name.upper()} = {first}u;  // {count} floats")
    lines.append("")
    for glsl_name, dtype_name in GLSL_RECORDS.items():
        lines += _glsl_struct(glsl_name, dtype_name)
    lines.append("#endif  // HSCENE_GLSL")
    return "\n".join(lines) + "\n"


# --- command line ------------------------------------------------------------------------------

def _default(relative: Path) -> Path:
    """The source tree's copy when run from a checkout, else the same path under the cwd."""
    root = REPO_ROOT if (REPO_ROOT / "pyproject.toml").is_file() else Path.cwd()
    return root / relative


def write(text: str, path: Path) -> None:
    from .files import write_atomic

    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, text.encode("utf-8"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m runtime.format",
        description="Write the C header and reader, or the GLSL include, generated from "
                    "runtime/format.py ('-' writes to standard output).")
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--emit-c", nargs="?", const="", metavar="PATH",
                       help=f"write the C header (default {C_HEADER_PATH})")
    group.add_argument("--emit-glsl", nargs="?", const="", metavar="PATH",
                       help=f"write the GLSL include (default {GLSL_INCLUDE_PATH})")
    args = parser.parse_args(argv)
    if args.emit_c is not None:
        text, target, default = c_header(), args.emit_c, C_HEADER_PATH
    else:
        text, target, default = glsl_include(), args.emit_glsl, GLSL_INCLUDE_PATH
    if target == "-":
        sys.stdout.write(text)
        return 0
    path = Path(target) if target else _default(default)
    try:
        write(text, path)
    except OSError as exc:
        print(f"python -m runtime.format: cannot write {path}: {exc.strerror or exc}",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
