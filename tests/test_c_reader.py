"""include/hscene.h's reader agrees with `runtime.open`: the same sections of every cooked corpus
file, and the same refusal code for every corrupted file.

`tests/support/hscene_dump.c` is compiled with the system C compiler (the tests skip when there
is none) and reads a list of paths: per file, the code's name or the section counts and CRCs it
reads through the typed pointers, and sums read through struct fields. Python computes the same
line from `runtime.open`. Corrupted files come in classes, each generated: raw bit flips and
truncations (caught by the container checks and the CRCs), the same with every CRC recomputed
(so they reach the table checks behind them), one case per table check written by
`runtime.container.pack`, and metadata edge cases (UTF-8, JSON grammar, the runtime's bounds).
"""

from __future__ import annotations

import collections
import contextlib
import io
import json
import random
import shutil
import subprocess
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import runtime
from cooker import cli
from runtime import checks, synthetic
from runtime import format as fmt
from runtime.container import pack
from tests.support.fuzz import fix_scene_crcs, flip_bits, poke_words
from tests.support.gltf_reference import compressed
from tests.support.paths import CORPUS_DIR, REPO_ROOT

K = fmt.SectionKind
DUMP_SOURCE = REPO_ROOT / "tests" / "support" / "hscene_dump.c"
C_FLAGS = ("-std=c99", "-O1", "-Wall", "-Wextra", "-Werror", "-pedantic")


def _compiler(names: tuple[str, ...]) -> str:
    for name in names:
        found = shutil.which(name)
        if found:
            return found
    pytest.skip(f"no compiler ({', '.join(names)}) on PATH")


@pytest.fixture(scope="module")
def dump(tmp_path_factory: pytest.TempPathFactory) -> Callable[[list[Path]], list[str]]:
    """Compile the dump program once; the fixture runs it over a list of files."""
    exe = tmp_path_factory.mktemp("cdump") / "hscene_dump"
    proc = subprocess.run([_compiler(("cc", "gcc", "clang")), *C_FLAGS,
                           f"-I{REPO_ROOT / 'include'}", str(DUMP_SOURCE), "-o", str(exe)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr

    def run(paths: list[Path]) -> list[str]:
        out = subprocess.run([str(exe)], input="".join(f"{p}\n" for p in paths),
                             capture_output=True, text=True, timeout=120, check=True).stdout
        return out.splitlines()

    return run


def _crc(arr: np.ndarray | bytes) -> str:
    data = arr if isinstance(arr, bytes) else np.ascontiguousarray(arr).tobytes()
    return f"{zlib.crc32(data):08x}"


def python_line(path: Path) -> str:
    """What the dump program must print for `path`, from `runtime.open`."""
    try:
        s = runtime.open(path)
    except runtime.SceneFormatError as exc:
        return exc.code.value
    with s:
        raw = path.read_bytes()
        meta = s.sections[-1]
        metadata = raw[int(meta["offset"]):int(meta["offset"]) + int(meta["byte_size"])]
        parts = [f"OK {int(s.header['flags'])} {s.file_size}"]
        parts += [f" {len(getattr(s, fmt.SECTION_ATTRIBUTES[k]))}:"
                  f"{_crc(getattr(s, fmt.SECTION_ATTRIBUTES[k]))}" for k in checks.TABLE_KINDS]
        parts.append(f" {len(metadata)}:{_crc(metadata)}")
        m, i, g, t, mat = s.meshes, s.instances, s.groups, s.tlas_instances, s.materials
        u = np.uint64

        def total(*terms: np.ndarray) -> int:
            return int(sum((x.astype(u).sum(dtype=u) for x in terms), u(0)))

        custom, mask, _, flags = fmt.unpack_tlas_words(t)
        sums = [
            _crc(s.vertices["uv1"]),
            total(m["vertex_count"], 3 * m["material_id"].astype(u), 5 * m["group_id"].astype(u),
                  7 * m["primitive"].astype(u), 11 * m["flags"].astype(u)),
            total(i["mesh_id"], 3 * i["material_id"].astype(u)),
            total(g["triangle_count"], 3 * g["first_geometry"].astype(u)),
            _crc(np.ascontiguousarray(t["transform"][:, :, 3], dtype="<f4")),
            total(custom, 3 * mask.astype(u), 5 * flags.astype(u), 7 * t["group_id"].astype(u)),
            total(mat["alpha_mode"], 3 * mat["double_sided"].astype(u),
                  5 * (mat["normal_texcoord"].astype(np.int64) + 1).astype(u)),
            _crc(mat["name"].astype("S64").tobytes()),
        ]
        return "".join(parts) + " | " + " ".join(str(x) for x in sums)


def compare(dump: Callable[[list[Path]], list[str]], paths: list[Path]) -> None:
    got = dict(zip(paths, dump(paths), strict=True))
    mismatches = {p.name: (python_line(p), got[p]) for p in paths if python_line(p) != got[p]}
    assert not mismatches, f"{len(mismatches)} of {len(paths)} differ: " + "\n".join(
        f"{name}: python {py!r} != C {c!r}" for name, (py, c) in sorted(mismatches.items())[:10])


# --- the header compiles cleanly as C99 and C++ --------------------------------------------------

def test_the_header_compiles_as_c99_and_as_cpp_with_every_warning(tmp_path: Path) -> None:
    cc = _compiler(("cc", "gcc", "clang"))
    for std in ("-std=c99", "-std=c11"):
        proc = subprocess.run([cc, std, *C_FLAGS[1:], f"-I{REPO_ROOT / 'include'}", "-c",
                               str(DUMP_SOURCE), "-o", str(tmp_path / "a.o")],
                              capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
    cxx = shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")
    if cxx:
        proc = subprocess.run([cxx, "-std=c++11", "-Wall", "-Wextra", "-Werror", "-x", "c++",
                               f"-I{REPO_ROOT / 'include'}", "-c", str(DUMP_SOURCE),
                               "-o", str(tmp_path / "b.o")], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr


# --- the corpus ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cooked_corpus(corpus_manifest: list[dict], tmp_path_factory: pytest.TempPathFactory
                  ) -> list[Path]:
    """Every corpus model that must cook (not negative, not Draco/meshopt-compressed)."""
    folder = tmp_path_factory.mktemp("cooked_for_c")
    out = []
    for entry in (e for e in corpus_manifest if not e["negative"] and not compressed(e)):
        target = folder / (entry["path"].replace("/", "_") + fmt.FILE_EXTENSION)
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            rc = cli.main(["cook", entry["file"], "-o", str(target), "-q"])
        assert rc == 0, entry["path"]
        out.append(target)
    return out


def test_c_reader_reads_every_cooked_corpus_file_as_runtime_open(
        dump: Callable[[list[Path]], list[str]], cooked_corpus: list[Path]) -> None:
    lines = dump(cooked_corpus)
    assert all(line.startswith("OK ") for line in lines), lines
    compare(dump, cooked_corpus)


# --- corrupted files ---------------------------------------------------------------------------

def synthetic_tables() -> dict[fmt.SectionKind, np.ndarray]:
    """Three groups (two primitives, one degenerate primitive, one more mesh), two materials,
    mirrored and plain placements: every table has rows and every flag kind occurs."""
    quad = synthetic.grid_mesh(2)
    tri = synthetic.Primitive(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32),
                              np.array([[0, 1, 2]], np.uint32), material=1, opaque=False)
    empty = synthetic.Primitive(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32))
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    shifted = np.eye(4)
    shifted[:3, 3] = (2, 3, 4)
    return synthetic.scene_tables(
        [[quad, tri], [empty], [tri]],
        [synthetic.Placement(0), synthetic.Placement(0, mirror), synthetic.Placement(2, shifted),
         synthetic.Placement(1)], material_count=2)


def packed(tables: dict[fmt.SectionKind, np.ndarray], flags: int = 0) -> bytes:
    return pack(tables, flags=flags, input_hash=bytes(range(32)))


def _edit(kind: fmt.SectionKind, field: str, row: int, value: object
          ) -> Callable[[dict], None]:
    def apply(t: dict[fmt.SectionKind, np.ndarray]) -> None:
        t[kind][field][row] = value
    return apply


def _tlas_word(custom: int | None = None, sbt: int | None = None, flags: int | None = None
               ) -> Callable[[dict], None]:
    def apply(t: dict[fmt.SectionKind, np.ndarray]) -> None:
        c, m, s, f = (int(x[0]) for x in fmt.unpack_tlas_words(t[K.TLAS_INSTANCES]))
        row = t[K.TLAS_INSTANCES]
        row["custom_index_mask"][0] = (custom if custom is not None else c) | (m << 24)
        row["sbt_offset_flags"][0] = (sbt if sbt is not None else s) | (
            (flags if flags is not None else f) << 24)
    return apply


def _nan(kind: fmt.SectionKind, field: str, index: tuple = ()) -> Callable[[dict], None]:
    def apply(t: dict[fmt.SectionKind, np.ndarray]) -> None:
        t[kind][field][(0, *index)] = np.float32("nan") if not index else np.float32("inf")
    return apply


def _index_outside(t: dict[fmt.SectionKind, np.ndarray]) -> None:
    t[K.INDICES][4] = t[K.MESHES]["vertex_count"][0]


TABLE_BREAKS: dict[str, Callable[[dict], None]] = {
    "mesh tiling": _edit(K.MESHES, "first_vertex", 1, 1),
    "index count not a multiple of 3": _edit(K.MESHES, "index_count", 0, 4),
    "mesh material": _edit(K.MESHES, "material_id", 0, 2),
    "mesh group": _edit(K.MESHES, "group_id", 1, 3),
    "index outside its mesh": _index_outside,
    "unknown mesh flag": _edit(K.MESHES, "flags", 0, 4),
    "DEGENERATE on a live mesh": _edit(K.MESHES, "flags", 0, 1),
    "live-flag on an empty mesh": _edit(K.MESHES, "flags", 2, 0),
    "group geometry range": _edit(K.GROUPS, "geometry_count", 2, 5),
    "geometry mesh": _edit(K.GEOMETRIES, "mesh_id", 0, 9),
    "geometry material": _edit(K.GEOMETRIES, "material_id", 0, 7),
    "geometry on an empty mesh": _edit(K.GEOMETRIES, "mesh_id", 0, 2),
    "unknown geometry flag": _edit(K.GEOMETRIES, "flags", 1, 0x10),
    "instance mesh": _edit(K.INSTANCES, "mesh_id", 0, 99),
    "instance material": _edit(K.INSTANCES, "material_id", 0, 99),
    "TLAS group": _edit(K.TLAS_INSTANCES, "group_id", 0, 3),
    "TLAS group without geometry": _edit(K.TLAS_INSTANCES, "group_id", 0, 1),
    "custom index": _tlas_word(custom=1),
    "unknown instance flag": _tlas_word(flags=0x10),
    "SBT offset": _tlas_word(sbt=1),
    "mesh AABB NaN": _nan(K.MESHES, "aabb_min"),
    "mesh AABB inf": _nan(K.MESHES, "aabb_max", (1,)),
    "instance AABB": _nan(K.INSTANCES, "aabb_max"),
    "instance transform": _nan(K.INSTANCES, "transform", (3, 3)),
    "TLAS transform": _nan(K.TLAS_INSTANCES, "transform", (2, 1)),
    "alpha mode": _edit(K.MATERIALS, "alpha_mode", 1, 3),
    "double sided": _edit(K.MATERIALS, "double_sided", 0, 2),
    "alpha cutoff": _nan(K.MATERIALS, "alpha_cutoff"),
    "vertex normal": _nan(K.VERTICES, "normal", (2,)),
    "vertex uv1": _nan(K.VERTICES, "uv1"),
}

METADATA_CASES: dict[str, bytes] = {
    "canonical": b'{"a":[1,2.5,-3e-2,true,false,null,"x"],"b":{}}',
    "whitespace around": b' \t\r\n{ "a" : [ ] , "b" : { } }\n ',
    "empty object": b"{}",
    "empty": b"",
    "array": b"[1]",
    "string": b'"x"',
    "trailing comma": b'{"a":1,}',
    "trailing array comma": b'{"a":[1,]}',
    "extra data": b"{}{}",
    "single quotes": b"{'a':1}",
    "unquoted key": b"{a:1}",
    "missing colon": b'{"a" 1}',
    "mismatched bracket": b'{"a":[1}',
    "unterminated": b'{"a":[1',
    "nested 32": b'{"a":' + b"[" * 31 + b"]" * 31 + b"}",
    "nested 33": b'{"a":' + b"[" * 32 + b"]" * 32 + b"}",
    "brackets in strings": b'{"[[[[":"' + b"{" * 40 + b'"}',
    "2^53": b'{"a":9007199254740992}',
    "-2^53": b'{"a":-9007199254740992}',
    "2^53+1": b'{"a":9007199254740993}',
    "17 digits": b'{"a":10000000000000000}',
    "leading zero": b'{"a":01}',
    "minus zero": b'{"a":-0}',
    "lone minus": b'{"a":-}',
    "dot without digits": b'{"a":1.}',
    "exponent without digits": b'{"a":1e}',
    "large double": b'{"a":1.7976931348623157e308}',
    "overflowing double": b'{"a":1e309}',
    "just below infinity": b'{"a":179769313486231580793728971405303415079934132710037826936173'
                           b"778980444968292764750946649017977587207096330286416692887910946555"
                           b"547851940402630657488671505820681908902000708383676273854845817711"
                           b"531764475730270069855571366959622842914819860834936475292719074168"
                           b"444365510704342711559699508093042880177904174497791.9999}",
    "exactly the rounding threshold": b'{"a":17976931348623158079372897140530341507993413271003'
                                      b"7826936173778980444968292764750946649017977587207096330"
                                      b"2864166928879109465555478519404026306574886715058206819"
                                      b"0890200070838367627385484581771153176447573027006985557"
                                      b"1366959622842914819860834936475292719074168444365510704"
                                      b"342711559699508093042880177904174497792}",
    "huge exponent of zero": b'{"a":0e99999999999999}',
    "tiny": b'{"a":1e-99999}',
    "fraction overflow": b'{"a":0.00000000001e320}',
    "NaN": b'{"a":NaN}',
    "Infinity": b'{"a":Infinity}',
    "minus Infinity": b'{"a":-Infinity}',
    "true prefix": b'{"a":tru}',
    "control character": b'{"a":"x\ty"}',
    "escapes": b'{"a":"\\" \\\\ \\/ \\b \\f \\n \\r \\t \\u00e9 \\ud800"}',
    "bad escape": b'{"a":"\\x"}',
    "short unicode escape": b'{"a":"\\u12"}',
    "non-ASCII": '{"é":"日本","😀":1}'.encode(),
    "BOM": b"\xef\xbb\xbf{}",
    "invalid UTF-8": b'{"a":"\xff"}',
    "overlong UTF-8": b'{"a":"\xc0\xaf"}',
    "UTF-8 surrogate": b'{"a":"\xed\xa0\x80"}',
    "UTF-8 past U+10FFFF": b'{"a":"\xf4\x90\x80\x80"}',
    "truncated UTF-8": b'{"a":"\xe6\x97"}',
    "NUL outside": b"{}\x00",
}

_ATLAS = b'{"width":1,"height":2,"charts":3,"utilisation":0.5}'
METADATA_KEY_CASES: dict[str, bytes] = {
    "source a number": b'{"source":1}',
    "source fixed by a later duplicate": b'{"source":1,"source":"x"}',
    "source broken by a later duplicate": b'{"source":"x","source":1}',
    "escaped key": b'{"\\u0073ource":1}',
    "non-ASCII key": '{"sourc\u00e9":1,"sourcé":2}'.encode(),
    "cooker an array": b'{"cooker":[]}',
    "options order a number": b'{"options":{"order":1}}',
    "stats member not an object": b'{"stats":{"a":1}}',
    "stats member shadowed": b'{"stats":{"a":1,"a":{}}}',
    "stats member shadowed by a surrogate pair": '{"stats":{"\\ud83d\\ude00":1,"😀":{}}}'.encode(),
    "stats member last broken": b'{"stats":{"a":{},"b":{},"a":2}}',
    "count negative": b'{"stats":{"compile":{"tlas_duplicates_dropped":-1}}}',
    "count minus zero": b'{"stats":{"weld":{"dropped_degenerate_triangles":-0}}}',
    "count a float": b'{"stats":{"ingest":{"skipped_primitives":1.0}}}',
    "count a boolean": b'{"stats":{"vertices":{"flat_normal_primitives":true}}}',
    "count fine": b'{"stats":{"vertices":{"flat_normal_primitives":7}}}',
    "atlas": b'{"stats":{"prepare":{"atlases":{"0":' + _ATLAS + b',"12":' + _ATLAS + b"}}}}",
    "atlas key not digits": b'{"stats":{"prepare":{"atlases":{"x":' + _ATLAS + b"}}}}",
    "atlas key 11 digits": b'{"stats":{"prepare":{"atlases":{"12345678901":' + _ATLAS + b"}}}}",
    "atlas key empty": b'{"stats":{"prepare":{"atlases":{"":' + _ATLAS + b"}}}}",
    "atlas key escaped digit": b'{"stats":{"prepare":{"atlases":{"\\u0031":' + _ATLAS + b"}}}}",
    "atlas key non-ASCII digit": '{"stats":{"prepare":{"atlases":{"\u0663":'.encode() + _ATLAS
                                 + b"}}}}",
    "atlas field missing": b'{"stats":{"prepare":{"atlases":{"0":{"width":1,"height":2,'
                           b'"utilisation":1}}}}}',
    "atlas utilisation a boolean": b'{"stats":{"prepare":{"atlases":{"0":{"width":1,"height":2,'
                                   b'"charts":3,"utilisation":false}}}}}',
    "atlas utilisation an integer": b'{"stats":{"prepare":{"atlases":{"0":{"width":1,'
                                    b'"height":2,"charts":3,"utilisation":-1}}}}}',
    "atlas field fixed by a duplicate": b'{"stats":{"prepare":{"atlases":{"0":{"width":"x",'
                                        b'"width":1,"height":2,"charts":3,"utilisation":0}}}}}',
    "atlases an array": b'{"stats":{"prepare":{"atlases":[]}}}',
    "prepare an array": b'{"stats":{"prepare":[]}}',
    "primitives an object": b'{"primitives":{}}',
    "primitive not an object": b'{"primitives":[{},1]}',
    "primitive tangents a number": b'{"primitives":[{"tangents":"mikktspace"},{"tangents":1}]}',
    "warnings": b'{"warnings":["a","b"]}',
    "warning a number": b'{"warnings":["a",1]}',
    "unknown keys of any kind": b'{"other":{"source":1},"options":{"x":[1]}}',
}


def _write(folder: Path, name: str, data: bytes) -> Path:
    path = folder / f"{name.replace(' ', '_').replace('/', '_')}.hscene"
    path.write_bytes(data)
    return path


def test_c_reader_refuses_each_table_break_with_the_runtime_code(
        dump: Callable[[list[Path]], list[str]], tmp_path: Path) -> None:
    paths = [_write(tmp_path, "valid", packed(synthetic_tables()))]
    for name, breaks in TABLE_BREAKS.items():
        tables = synthetic_tables()
        breaks(tables)
        paths.append(_write(tmp_path, name, packed(tables)))
    codes = {python_line(p).split()[0] for p in paths}
    assert {"OK", "E_HSCENE_RANGE", "E_HSCENE_FLAGS", "E_HSCENE_CUSTOM_INDEX",
            "E_HSCENE_STRUCTURE"} <= codes  # every class of table check is reached
    compare(dump, paths)


def test_c_reader_decides_metadata_as_runtime_open(
        dump: Callable[[list[Path]], list[str]], tmp_path: Path) -> None:
    paths = []
    for name, text in {**METADATA_CASES, **METADATA_KEY_CASES}.items():
        tables = synthetic_tables()
        tables[K.METADATA] = np.frombuffer(text, np.uint8)
        paths.append(_write(tmp_path, name, packed(tables)))
    codes = [python_line(p).split()[0] for p in paths]
    assert codes.count("OK") >= 20 and codes.count("E_HSCENE_METADATA") >= 40
    compare(dump, paths)


def _container_breaks(data: bytes) -> dict[str, bytes]:
    """Header and section-table edits, with the header CRC recomputed where it comes later."""
    table = fmt.HEADER_DTYPE.itemsize
    entry = fmt.SECTION_DTYPE.itemsize
    out: dict[str, bytes] = {}

    def edit(name: str, at: int, value: bytes, fix: bool = True) -> None:
        b = bytearray(data)
        b[at:at + len(value)] = value
        out[name] = fix_scene_crcs(bytes(b)) if fix else bytes(b)

    edit("magic", 0, b"X", fix=False)
    edit("version", 8, (2).to_bytes(4, "little"), fix=False)
    edit("header flag", 12, (2).to_bytes(4, "little"), fix=False)
    edit("file size", 16, (len(data) + 1).to_bytes(8, "little"), fix=False)
    edit("section count 8", 24, (8).to_bytes(4, "little"))
    edit("section count huge", 24, (0xFFFFFFFF).to_bytes(4, "little"), fix=False)
    edit("kind order", table, (2).to_bytes(4, "little"))
    edit("stride", table + 32, (57).to_bytes(8, "little"))
    edit("count", table + entry + 24, (10 ** 18).to_bytes(8, "little"))
    edit("count wraps", table + entry + 24, (1 << 62).to_bytes(8, "little"))
    edit("offset misaligned", table + 8, (513).to_bytes(8, "little"))
    edit("offset before the table", table + 8, (256).to_bytes(8, "little"))
    edit("offset past the end", table + 8 * entry + 8, (1 << 63).to_bytes(8, "little"))
    edit("padding", fmt.HEADER_DTYPE.itemsize + 9 * entry + 3, b"\x01", fix=False)
    edit("header CRC", 28, b"\x00\x00\x00\x00", fix=False)
    edit("section CRC", table + 4, b"\x00\x00\x00\x00", fix=False)
    b = bytearray(data + b"\x00" * 256)
    b[16:24] = len(b).to_bytes(8, "little")
    out["trailing bytes"] = fix_scene_crcs(bytes(b))
    for n in sorted({0, 1, 63, 64, 100, 423, 424, 511, 512, len(data) - 1}):
        out[f"truncated to {n}"] = data[:n]
    out["one byte more"] = data + b"\x00"
    return out


def test_c_reader_refuses_container_breaks_and_truncations_with_the_runtime_code(
        dump: Callable[[list[Path]], list[str]], tmp_path: Path) -> None:
    paths = [_write(tmp_path, name, data)
             for name, data in _container_breaks(packed(synthetic_tables())).items()]
    codes = {python_line(p).split()[0] for p in paths}
    assert {"E_HSCENE_MAGIC", "E_HSCENE_VERSION", "E_HSCENE_FLAGS", "E_HSCENE_STRUCTURE",
            "E_HSCENE_CHECKSUM"} <= codes
    compare(dump, paths)


def test_c_reader_refuses_random_corruptions_with_the_runtime_code(
        dump: Callable[[list[Path]], list[str]], tmp_path: Path,
        request: pytest.FixtureRequest) -> None:
    """Bit flips anywhere (the CRCs catch them), and flips and special words with every CRC
    recomputed (the structural and table checks must), of a synthetic and, with the corpus, a
    cooked scene (its metadata is the cooker's)."""
    bases = {"synthetic": packed(synthetic_tables(), int(fmt.HeaderFlags.MORTON_ORDER))}
    sample = CORPUS_DIR / "Box" / "Box.gltf"
    if sample.is_file():
        target = tmp_path / "box.hscene"
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            assert cli.main(["cook", str(sample), "-o", str(target), "-q"]) == 0
        bases["box"] = target.read_bytes()
    rng = random.Random(16)
    paths = []
    for base_name, data in bases.items():
        for case in range(400):
            kind = case % 4
            n = rng.randint(1, 3)
            if kind == 0:
                out = flip_bits(data, rng, n)
            elif kind == 1:
                head = flip_bits(data[:512], rng, n)
                out = head + data[512:]
            elif kind == 2:
                out = fix_scene_crcs(flip_bits(data, rng, n))
            else:
                out = fix_scene_crcs(poke_words(data, rng, n))
            paths.append(_write(tmp_path, f"{base_name}-{case}", out))
    codes = [python_line(p).split()[0] for p in paths]
    seen = collections.Counter(codes)
    expected = ["OK", "E_HSCENE_CHECKSUM", "E_HSCENE_STRUCTURE", "E_HSCENE_RANGE"]
    if "box" in bases:  # the cooker's metadata is long enough for flips to land in it often
        expected.append("E_HSCENE_METADATA")
    assert all(seen[c] >= 5 for c in expected), seen
    compare(dump, paths)


def test_metadata_cases_are_valid_json_where_python_says_so() -> None:
    """The metadata table's 'OK' cases are accepted because they are JSON objects in bounds, not
    because the reader is lax: Python's json agrees on each."""
    for name in ("canonical", "whitespace around", "empty object", "nested 32", "2^53",
                 "large double", "escapes", "non-ASCII"):
        assert isinstance(json.loads(METADATA_CASES[name]), dict), name
