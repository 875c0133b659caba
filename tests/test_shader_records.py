"""The GLSL records in runtime/shaders/ are the GPU-side dtypes of runtime/format.py, member
for member.

The shaders are parsed (struct and push-constant blocks, `const uint` vertex constants, the
`buffer_reference` blocks that index arrays of records), their std430 layout is computed from the
GLSL rules (scalars align 4; vec2 8; vec3 and vec4 16, a vec3 occupying 12 bytes so a scalar may
follow in its slot; a struct aligns to its largest member and its size rounds up to that), and
every member's name, type and offset and every record's size is compared with its dtype. The
closest-hit shader's vertex fetch (stride and the position and normal floats) is compared with
VERTEX_DTYPE. No GPU is needed; mutated copies of the shaders prove the check can fail.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from runtime import format as fmt

SHADERS = Path(__file__).resolve().parents[1] / "runtime" / "shaders"
RECORDS = {
    "GeometryInfo": fmt.GEOMETRY_INFO_DTYPE,
    "Ray": fmt.RAY_RECORD_DTYPE,
    "Hit": fmt.HIT_RECORD_DTYPE,
    "Push": fmt.PUSH_CONSTANTS_DTYPE,
    "PatchPush": fmt.TLAS_PATCH_PUSH_DTYPE,
}
ARRAY_RECORDS = ("GeometryInfo", "Ray", "Hit")
"""Records the host writes or reads as arrays through a buffer reference (std430 stride)."""
SCALARS = {"uint": "<u4", "int": "<i4", "float": "<f4"}
VECTORS = {"uvec": "<u4", "ivec": "<i4", "vec": "<f4"}


class GlslParseError(ValueError):
    """A declaration this checker does not understand (so it cannot vouch for it)."""


def glsl_type(name: str) -> tuple[str, int]:
    """(numpy scalar type, component count) of a GLSL scalar or vector type."""
    if name in SCALARS:
        return SCALARS[name], 1
    m = re.fullmatch(r"(uvec|ivec|vec)([234])", name)
    if not m:
        raise GlslParseError(f"unsupported GLSL member type {name!r}")
    return VECTORS[m.group(1)], int(m.group(2))


def std430_align_size(components: int) -> tuple[int, int]:
    """Base alignment and size in bytes of a 32-bit scalar or vector under std430."""
    return {1: (4, 4), 2: (8, 8), 3: (16, 12), 4: (16, 16)}[components]


def std430_layout(members: list[tuple[str, str]]) -> tuple[list[tuple[str, int, str, int]], int]:
    """[(member, offset, numpy scalar, components)] and the size (array stride) of a block."""
    out, offset, block_align = [], 0, 4
    for type_name, member in members:
        scalar, n = glsl_type(type_name)
        align, size = std430_align_size(n)
        offset = fmt.align_up(offset, align)
        out.append((member, offset, scalar, n))
        offset += size
        block_align = max(block_align, align)
    return out, fmt.align_up(offset, block_align)


def _source(shader_dir: Path) -> str:
    text = "\n".join(p.read_text(encoding="utf-8") for p in sorted(shader_dir.iterdir())
                     if p.suffix in (".glsl", ".rgen", ".rchit", ".rmiss", ".comp"))
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    return re.sub(r"//[^\n]*", " ", text)


def _members(body: str, block: str) -> list[tuple[str, str]]:
    out = []
    for decl in (d.strip() for d in body.split(";")):
        if not decl:
            continue
        m = re.fullmatch(r"(\w+)\s+(\w+)", decl)
        if not m:
            raise GlslParseError(f"{block}: cannot check the declaration {decl!r}")
        out.append((m.group(1), m.group(2)))
    return out


def parse_blocks(text: str) -> dict[str, list[tuple[str, str]]]:
    """Members (type, name) of every struct and of the push-constant block, by block name."""
    found: dict[str, list[tuple[str, str]]] = {}
    pattern = (r"\bstruct\s+(\w+)\s*\{([^}]*)\}\s*;"
               r"|layout\s*\(\s*push_constant\s*\)\s*uniform\s+(\w+)\s*\{([^}]*)\}\s*\w*\s*;")
    for m in re.finditer(pattern, text):
        name, body = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
        if name in found:
            raise GlslParseError(f"block {name} is declared twice")
        found[name] = _members(body, name)
    return found


def reference_blocks(text: str) -> dict[str, list[str]]:
    """Record type -> the layout qualifiers of each buffer_reference block holding an array of
    it (``layout(buffer_reference, std430, ...) buffer Name { Type x[]; };``)."""
    out: dict[str, list[str]] = {}
    pattern = (r"layout\s*\(([^)]*)\)\s*(?:readonly\s+|writeonly\s+)*buffer\s+\w+\s*"
               r"\{\s*(\w+)\s+\w+\s*\[\s*\]\s*;\s*\}")
    for m in re.finditer(pattern, text):
        quals = [q.strip() for q in m.group(1).split(",")]
        if "buffer_reference" in quals:
            out.setdefault(m.group(2), []).extend(quals)
    return out


def const_uints(text: str) -> dict[str, int]:
    return {m.group(1): int(m.group(2))
            for m in re.finditer(r"\bconst\s+uint\s+(\w+)\s*=\s*(\d+)u?\s*;", text)}


def _compatible(field: np.dtype, scalar: str, n: int) -> bool:
    base, shape = field.subdtype if field.subdtype else (field, ())
    if n == 1:
        return base.str == scalar and shape == ()
    if n == 2 and scalar == "<u4" and field.str == "<u8":
        return True  # an address: uvec2 (low, high) in GLSL, u64 on the host
    return base.str == scalar and shape == (n,)


def record_problems(shader_dir: Path) -> list[str]:
    """Every way the shaders in `shader_dir` disagree with runtime/format.py's records."""
    text = _source(shader_dir)
    blocks = parse_blocks(text)
    problems = []
    for name, dtype in RECORDS.items():
        if name not in blocks:
            problems.append(f"{name}: not declared in the shaders")
            continue
        layout, size = std430_layout(blocks[name])
        if [m for m, *_ in layout] != list(dtype.names):
            problems.append(f"{name}: members {[m for m, *_ in layout]} != {list(dtype.names)}")
            continue
        for member, offset, scalar, n in layout:
            field, field_offset = dtype.fields[member][:2]
            if field_offset != offset:
                problems.append(f"{name}.{member}: std430 offset {offset} != {field_offset}")
            if not _compatible(field, scalar, n):
                problems.append(f"{name}.{member}: GLSL {scalar} x {n} != {field}")
        if size != dtype.itemsize:
            problems.append(f"{name}: std430 size {size} != {dtype.itemsize}")
    refs = reference_blocks(text)
    for name in ARRAY_RECORDS:
        quals = refs.get(name)
        if not quals or "std430" not in quals:
            problems.append(f"{name}: no std430 buffer_reference block holds an array of it")
    consts = const_uints(text)
    vertex = fmt.VERTEX_DTYPE
    for const, expected in (("VERTEX_FLOATS", vertex.itemsize),
                            ("VERTEX_POSITION", vertex.fields["position"][1]),
                            ("VERTEX_NORMAL", vertex.fields["normal"][1])):
        if 4 * consts.get(const, -1) != expected:
            problems.append(f"{const}: {consts.get(const)} floats, VERTEX_DTYPE says "
                            f"{expected} bytes")
    if "std430" not in refs.get("float", []):
        problems.append("vertices: no std430 float[] buffer_reference to fetch them through")
    return problems


# --- the shipped shaders --------------------------------------------------------------------

def test_shader_records_match_the_format_dtypes() -> None:
    assert record_problems(SHADERS) == []


def test_closest_hit_fetches_vertices_at_the_cooked_stride() -> None:
    consts = const_uints(_source(SHADERS))
    assert 4 * consts["VERTEX_FLOATS"] == fmt.VERTEX_DTYPE.itemsize == 56
    chit = (SHADERS / "trace.rchit").read_text(encoding="utf-8")
    assert "vertex * VERTEX_FLOATS + first" in chit  # the one place the stride is applied
    assert "gl_InstanceCustomIndexEXT + gl_GeometryIndexEXT" in chit


# --- the checker itself -----------------------------------------------------------------------

def test_std430_packs_a_scalar_after_a_vec3_and_aligns_vectors() -> None:
    layout, size = std430_layout([("vec3", "a"), ("float", "b"), ("uint", "c"), ("vec2", "d"),
                                  ("uvec4", "e")])
    assert [(m, o) for m, o, *_ in layout] == [("a", 0), ("b", 12), ("c", 16), ("d", 24),
                                               ("e", 32)]
    assert size == 48
    assert std430_layout([("uvec2", "a"), ("uint", "b")])[1] == 16  # struct aligns to 8


def test_an_unknown_declaration_is_an_error_not_a_skip() -> None:
    with pytest.raises(GlslParseError):
        parse_blocks("struct S { uint a[4]; };")
    with pytest.raises(GlslParseError):
        std430_layout(parse_blocks("struct S { mat3 m; };")["S"])


MUTATIONS = {
    "swapped members": ("    float u;\n    float v;", "    float v;\n    float u;", "Hit"),
    "changed type": ("    uint material;", "    float material;", "GeometryInfo.material"),
    "dropped member": ("    float tmin;\n", "", "Ray"),
    "vec3 moved after pad": ("    vec3 normal;\n    float pad;", "    float pad;\n    vec3 normal;",
                             "Hit"),
    "wider push member": ("    uint count;", "    uvec2 count;", "Push"),
    "patch push reordered": ("    uint stride_words;",
                             "    uint field_word;\n    uint stride_words;", "PatchPush"),
    "vertex stride": ("VERTEX_FLOATS = 14u", "VERTEX_FLOATS = 16u", "VERTEX_FLOATS"),
    "normal offset": ("VERTEX_NORMAL = 3u", "VERTEX_NORMAL = 4u", "VERTEX_NORMAL"),
    "std140 reference": ("buffer_reference, std430, buffer_reference_align = 8",
                         "buffer_reference, std140, buffer_reference_align = 8", "GeometryInfo"),
}


@pytest.mark.parametrize("name", sorted(MUTATIONS))
def test_a_mutated_shader_declaration_is_caught(name: str, tmp_path: Path) -> None:
    old, new, blamed = MUTATIONS[name]
    copy = tmp_path / "shaders"
    shutil.copytree(SHADERS, copy)
    hits = [p for p in copy.iterdir() if old in p.read_text(encoding="utf-8")]
    assert len(hits) == 1, f"mutation {name!r} must apply to exactly one shader"
    hits[0].write_text(hits[0].read_text(encoding="utf-8").replace(old, new, 1),
                       encoding="utf-8")
    problems = record_problems(copy)
    assert problems and any(p.startswith(blamed) for p in problems), problems
