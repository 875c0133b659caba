"""Mutation fuzzer for the cooker, `validate` and `runtime.open`: `python -m tests.support.fuzz`.

Why mutation of real files rather than random bytes: random bytes die in the JSON parser; small
corpus files with one to three targeted mutations reach every stage (GLB container, buffers,
accessors, primitives, traversal, compile) and the cooked-file reader's range checks.

The contract checked: every case ends in success, a `CookError` (cook) or `SceneFormatError`
(open), and `validate` reports no E_INTERNAL; within a per-case time limit and under an address
space limit (a declared size that allocates before checking shows up as MemoryError). Anything
else is a CRASH outcome, printed with its case id; `--replay ID` reruns one case with the full
traceback (cases are deterministic functions of --seed and the id).

Mutations: bit flips and truncation of the main file; JSON value mutations (counts, offsets,
strides, indices, component types, modes, URIs, node links: huge, negative, off-by-one, wrong
types, deletions, cycles); GLB header and chunk lengths and types; buffer bytes (NaN, Inf,
huge values, random words); cooked .hscene bit flips, truncation, and field rewrites with every
CRC recomputed so that the mutation reaches the structural and range checks behind the CRCs.

A second family, `--family json-values`, replaces any value of a seed (scalars, arrays,
objects, keys) by a hostile one: integers of 25, 400 and 5000 digits, 2^40 and 2^64, values past
float32, lone surrogates, control and bidirectional characters, every wrong JSON type, arrays of
tens of thousands of empty objects. A third of its cases validate and render all three reports,
which must stay UTF-8 encodable, free of control characters (text) and well-formed (JUnit).
Each run reports the largest worker's peak resident memory.

A fourth family, `--family compressed`, mutates the compressed seeds' payloads: meshopt and
Draco bytes truncated (the declared length cut) and bit-flipped, meshopt byteStride, count,
mode and filter rewritten, counts raised with the decoded length to match (decoded sizes
larger than the stream holds), Draco accessors' counts, types and attribute ids changed, and
the EXT extension renamed to KHR (a valid file). Every case must still end in success or a
coded error within the time limit; Draco decodes run in their own bounded child process.

The fuzzer cooks with `--max-elements` 2^22 and a 1 GiB memory budget: an accessor without a
bufferView is legal glTF and is zero-filled to its declared count, so under the default limits
a two-mutation case (delete bufferView, raise count) would legitimately allocate gigabytes.
That allocation is bounded by the limits, not by a missing check; counts with a bufferView are
checked against the data whatever the limit.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import multiprocessing as mp
import os
import random
import re
import resource
import shutil
import signal
import struct
import sys
import tempfile
import time
import traceback
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.support.gltf import glb_bytes, split_glb
from tests.support.paths import CORPUS_DIR

DEFAULT_CORPUS = CORPUS_DIR

SEEDS = (
    "Box/Box.gltf",
    "Box_Binary/Box.glb",
    "Box_Embedded/Box.gltf",
    "BoxInterleaved/BoxInterleaved.gltf",
    "BoxTextured_Binary/BoxTextured.glb",
    "Triangle/Triangle.gltf",
    "TriangleWithoutIndices/TriangleWithoutIndices.gltf",
    "SimpleSparseAccessor/SimpleSparseAccessor.gltf",
    "SimpleInstancing/SimpleInstancing.gltf",
    "SimpleMeshes/SimpleMeshes.gltf",
    "MeshPrimitiveModes/MeshPrimitiveModes.gltf",
)
COMPRESSED_SEEDS = ("BoxMeshopt/BoxMeshopt.gltf", "Box_Draco/Box.gltf",
                    "Avocado_Draco/Avocado.gltf")
SCENE_SEEDS = ("Box/Box.gltf", "SimpleInstancing/SimpleInstancing.gltf",
               "MeshPrimitiveModes/MeshPrimitiveModes.gltf")
FUZZ_MAX_ELEMENTS = 1 << 22
FUZZ_MAX_MEMORY = 1 << 30  # the cook's budget: what it admits must fit the address space below
ADDRESS_SPACE_LIMIT = 6 << 30

INTERESTING_KEYS = {
    "count", "byteOffset", "byteStride", "byteLength", "bufferView", "buffer", "componentType",
    "type", "indices", "mode", "material", "mesh", "children", "nodes", "scene", "uri",
    "POSITION", "NORMAL", "TANGENT", "TEXCOORD_0", "TEXCOORD_1", "sparse", "values", "matrix",
    "translation", "rotation", "scale", "normalized", "attributes", "primitives", "asset",
    "version", "extensionsRequired", "extensions", "TRANSLATION", "ROTATION", "SCALE",
    "alphaMode", "alphaCutoff", "doubleSided", "normalTexture", "texCoord", "buffers",
    "accessors", "bufferViews", "meshes", "scenes",
}
URI_VALUES = ("../Box0.bin", "/etc/passwd", "..%2F..%2Fetc%2Fpasswd", "file:///etc/passwd",
              "http://example.com/x.bin", "data:application/octet-stream;base64,AAAA",
              "data:,abc", "data:application/octet-stream;base64,!!!!", "nul\x00.bin", "",
              "C:\\\\x.bin", "missing.bin", ".")


def _special_values(rng: random.Random, old: Any) -> Any:
    base = old if isinstance(old, int) and not isinstance(old, bool) else rng.randint(0, 8)
    choices: list[Any] = [
        base + 1, base - 1, base * 2, 0, 1, -1, -(2 ** 31), 2 ** 31 - 1, 2 ** 31, 2 ** 32 - 1,
        2 ** 32, 2 ** 53, 2 ** 63, 2 ** 64, 10 ** 30, 1e308, -1e308, 0.5, -0.0, math.nan,
        math.inf, -math.inf, "x", "", "SCALAR", "VEC3", "MAT4", [], [0], [0, 1, 2], {}, {"a": 1},
        None, True, False, 5120, 5121, 5122, 5123, 5125, 5126, 5124, 7, 255, 65535,
        rng.randint(0, 100), rng.randint(-(2 ** 40), 2 ** 40),
    ]
    if isinstance(old, str):
        choices += list(URI_VALUES) + [old + "x", old[:-1], old.upper()]
    if isinstance(old, list):
        choices += [old[:-1], old + old[-1:], old[::-1], [None] * len(old),
                    [math.nan] * len(old), old * 50]
        if old and all(isinstance(x, int | float) and not isinstance(x, bool) for x in old):
            # transforms near and past float32's range; NaN and Inf were above
            choices += [[x * rng.choice((1e38, 3e38, 1e20, -1.0)) + rng.choice((0, 3e38))
                         for x in old]]
    return rng.choice(choices)


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every (container path, key) in a JSON tree, depth-first (recursion depth is the JSON's,
    which the seeds bound)."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append(prefix + (k,))
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append(prefix + (i,))
            out += _paths(v, prefix + (i,))
    return out


def _get(root: Any, path: tuple) -> Any:
    for k in path:
        root = root[k]
    return root


def mutate_json(obj: dict[str, Any], rng: random.Random, n: int) -> str:
    """Apply n mutations in place; return a short description."""
    done = []
    for _ in range(n):
        paths = _paths(obj)
        if not paths:
            break
        keyed = [p for p in paths if isinstance(p[-1], str) and p[-1] in INTERESTING_KEYS
                 or len(p) >= 2 and isinstance(p[-2], str) and p[-2] in INTERESTING_KEYS]
        path = rng.choice(keyed if keyed and rng.random() < 0.8 else paths)
        parent, key = _get(obj, path[:-1]), path[-1]
        r = rng.random()
        if r < 0.12:
            del parent[key]
            done.append(f"del {'/'.join(map(str, path))}")
            continue
        if r < 0.2 and "nodes" in obj and isinstance(obj["nodes"], list) and obj["nodes"]:
            # node graph: a child link to an arbitrary node (cycles, two parents, self loops)
            i = rng.randrange(len(obj["nodes"]))
            node = obj["nodes"][i]
            if isinstance(node, dict):
                node.setdefault("children", [])
                if isinstance(node["children"], list):
                    node["children"].append(rng.choice([i, 0, rng.randrange(len(obj["nodes"]))]))
                    done.append(f"link /nodes/{i}")
                    continue
        if r < 0.25 and isinstance(parent, list):
            parent.append(parent[key])
            done.append(f"dup {'/'.join(map(str, path))}")
            continue
        parent[key] = _special_values(rng, parent[key])
        done.append(f"set {'/'.join(map(str, path))}={str(parent[key])[:40]}")
    return "; ".join(done)


# --------------------------------------------------------------------------- JSON values
# The family `json-values`: every value of a seed document, scalar or container, replaced by a
# value of the wrong type or size. Integers longer than json.dumps can write (Python refuses
# int -> str past 4300 digits) are placeholders replaced in the text.

_HUGE = "\x00HUGE%d\x00"


def _huge_int(digits: int) -> str:
    return _HUGE % digits


JSON_VALUES: tuple[Any, ...] = (
    _huge_int(25), _huge_int(400), _huge_int(5000), "-" + _huge_int(400), 2 ** 40, 2 ** 64,
    -(2 ** 63) - 1, 1e39, -1e39, 3.4e38, 1e-45, -0.0, 0.5, "\ud800", "a\udcffb", "\udbff\udbff",
    "\x1b[31mred\x07\x00", "\u202eevil", "false", "true", "", "OPAQUE", True, False, None, [],
    [1, 2], [[]], {}, {"a": 1}, [{}] * 3, [_huge_int(400)] * 16, ["\ud800"] * 2,
)


def mutate_json_values(obj: dict[str, Any], rng: random.Random, n: int) -> str:
    """Replace `n` values (any path: scalars, arrays, objects, array entries) with a hostile
    value, or blow one top-level array up to many entries; return a description."""
    done = []
    for _ in range(n):
        paths = _paths(obj)
        if rng.random() < 0.05:
            key = rng.choice(("nodes", "accessors", "meshes", "materials", "scenes"))
            obj[key] = [{}] * rng.choice((2000, 20000, 60000))
            done.append(f"grow /{key}={len(obj[key])}")
            continue
        if not paths:
            break
        path = rng.choice(paths)
        parent, key = _get(obj, path[:-1]), path[-1]
        value = rng.choice(JSON_VALUES)
        if rng.random() < 0.1 and isinstance(key, str):  # the key itself: a lone surrogate
            parent[key + rng.choice(("\ud800", "\x1b"))] = parent.pop(key)
            done.append(f"rekey {'/'.join(map(str, path))}")
            continue
        parent[key] = value
        done.append(f"set {'/'.join(map(str, path))}={ascii(value)[:40]}")
    return "; ".join(done)


def dumps_json_values(obj: dict[str, Any]) -> bytes:
    """`obj` as JSON text, placeholders replaced by their digits (and lone surrogates written as
    JSON escapes, which `ensure_ascii` does)."""
    text = json.dumps(obj)
    for digits in (25, 400, 5000):
        for sign in ("", "-"):
            text = text.replace(json.dumps(sign + _huge_int(digits)), sign + "7" * digits)
    return text.encode()


def make_json_value_case(ws: Workspace, seed: int, case_id: int) -> dict[str, Any]:
    """One case of the `json-values` family: a seed with 1-3 value mutations, cooked or
    validated (a third: validate renders all three reports, which must stay printable)."""
    rng = random.Random(seed * 2_000_003 + case_id)
    rel = rng.choice(SEEDS)
    is_glb = rel.endswith(".glb")
    if is_glb:
        j, b = split_glb(ws.sources[rel])
        obj = json.loads(j)
    else:
        obj, b = json.loads(ws.sources[rel]), None
    what = "values " + mutate_json_values(obj, rng, rng.choice([1, 1, 2, 3]))
    text = dumps_json_values(obj)
    main = glb_bytes(text, b) if is_glb else text
    target = "report" if rng.random() < 0.33 else "cook"
    return {"target": target, "seed": rel, "what": what, "main": main, "buffers": {}}


def check_reports(path: Path, limits: Any) -> str:
    """validate `path` and render text, JSON and JUnit: '' when every report is printable (UTF-8
    encodable, no control character on a text line, JUnit well-formed XML), else why not."""
    from xml.etree import ElementTree as ET

    from cooker.validate import RENDERERS, ValidateConfig, validate_file

    config = ValidateConfig(limits=limits, cook=False)
    rep = validate_file(path, config)
    internal = [f for f in rep.findings if f.code == "E_INTERNAL"]
    if internal:
        return f"E_INTERNAL: {internal[0].message}"
    text = RENDERERS["text"]([rep], config.fail_on)
    text.encode("utf-8")
    if re.search("[\x00-\x09\x0b-\x1f\x7f-\x9f]", text):
        return "control character in the text report"
    json.loads(RENDERERS["json"]([rep], config.fail_on))
    ET.fromstring(RENDERERS["junit"]([rep], config.fail_on).encode("utf-8"))
    return ""


def flip_bits(data: bytes, rng: random.Random, n: int) -> bytes:
    b = bytearray(data)
    for _ in range(n):
        i = rng.randrange(len(b) * 8)
        b[i // 8] ^= 1 << (i % 8)
    return bytes(b)


_WORDS = (0, 1, 0xFFFFFFFF, 0x7FFFFFFF, 0x80000000, 0x7FC00000, 0x7F800000, 0xFF800000,
          0x7F7FFFFF, 0x00FFFFFF, 0x01000000, 0xFF)


def poke_words(data: bytes, rng: random.Random, n: int) -> bytes:
    """Overwrite aligned 32-bit words with special values (NaN/Inf floats, huge indices)."""
    b = bytearray(data)
    words = len(b) // 4
    for _ in range(n if words else 0):
        i = rng.randrange(words) * 4
        v = rng.choice(_WORDS + (rng.getrandbits(32),))
        b[i:i + 4] = struct.pack("<I", v)
    return bytes(b)


def fix_scene_crcs(data: bytes) -> bytes:
    """Recompute every section CRC (where the section lies in the file) and the header CRC."""
    from runtime import format as fmt

    b = bytearray(data)
    hsize, ssize = fmt.HEADER_DTYPE.itemsize, fmt.SECTION_DTYPE.itemsize
    if len(b) < hsize:
        return bytes(b)
    n = min(struct.unpack_from("<I", b, 24)[0], (len(b) - hsize) // ssize)
    for i in range(n):
        at = hsize + i * ssize
        _, _, off, size = struct.unpack_from("<IIQQ", b, at)
        if off + size <= len(b):
            struct.pack_into("<I", b, at + 4, zlib.crc32(b[off:off + size]))
    table_end = hsize + n * ssize
    crc_at = fmt.HEADER_DTYPE.fields["header_crc"][1]
    struct.pack_into("<I", b, crc_at, 0)
    if struct.unpack_from("<I", b, 24)[0] == n:
        struct.pack_into("<I", b, crc_at, zlib.crc32(b[:table_end]))
    return bytes(b)


class CaseTimeout(Exception):
    pass


def _on_alarm(signum: int, frame: Any) -> None:
    raise CaseTimeout()


@dataclass
class Workspace:
    root: Path
    corpus: Path
    sources: dict[str, bytes] = field(default_factory=dict)
    buffers: dict[str, dict[str, bytes]] = field(default_factory=dict)
    scenes: dict[str, bytes] = field(default_factory=dict)


_WS: Workspace | None = None


def make_workspace(corpus: Path, root: Path, scenes: bool = True) -> Workspace:
    """Private copies of the seed folders: mutated files are written beside their buffers
    (`scenes`: also cook the .hscene seeds that the mixed family rewrites)."""
    from cooker.cook import cook

    ws = Workspace(root=root, corpus=corpus)
    for rel in SEEDS + tuple(r for r in COMPRESSED_SEEDS if (corpus / r).is_file()):
        src = corpus / rel
        folder = root / Path(rel).parent
        if not folder.exists():
            shutil.copytree(src.parent, folder)
        ws.sources[rel] = src.read_bytes()
        bufs = {}
        if src.suffix == ".gltf":
            for b in json.loads(ws.sources[rel]).get("buffers", []):
                uri = b.get("uri", "")
                if uri and not uri.startswith("data:"):
                    bufs[uri] = (src.parent / uri).read_bytes()
        ws.buffers[rel] = bufs
    for rel in SCENE_SEEDS if scenes else ():
        ws.scenes[rel] = cook(corpus / rel, None)[0]
    if (corpus / COMPRESSED_SEEDS[0]).is_file():  # compile the meshopt kernels outside any case
        cook(corpus / COMPRESSED_SEEDS[0], None)
    return ws


def _init_worker(corpus: str, root: str, time_limit: float) -> None:
    global _WS
    try:
        resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE_LIMIT, ADDRESS_SPACE_LIMIT))
    except (ValueError, OSError):
        pass
    signal.signal(signal.SIGALRM, _on_alarm)
    worker_root = Path(root) / f"w{os.getpid()}"
    worker_root.mkdir(parents=True, exist_ok=True)
    _WS = make_workspace(Path(corpus), worker_root)
    _WS_TIME[0] = time_limit


_WS_TIME = [10.0]


def make_case(ws: Workspace, seed: int, case_id: int) -> dict[str, Any]:
    """The mutated input of one case: which target, which bytes, what was done."""
    rng = random.Random(seed * 1_000_003 + case_id)
    r = rng.random()
    if r < 0.15:
        rel = rng.choice(SCENE_SEEDS)
        data = ws.scenes[rel]
        s = rng.random()
        if s < 0.35:
            data, what = flip_bits(data, rng, rng.randint(1, 4)), "scene flip"
        elif s < 0.5:
            data, what = data[:rng.randrange(len(data))], "scene truncate"
        else:
            b = bytearray(data)
            for _ in range(rng.randint(1, 3)):
                i = rng.randrange(len(b) // 4) * 4
                b[i:i + 4] = struct.pack("<I", rng.choice(_WORDS + (rng.getrandbits(32),
                                                                     rng.randint(0, 64))))
            data, what = fix_scene_crcs(bytes(b)), "scene poke+crc"
        return {"target": "open", "seed": rel, "what": what, "main": data, "buffers": {}}
    rel = rng.choice(SEEDS)
    main = ws.sources[rel]
    buffers: dict[str, bytes] = {}
    is_glb = rel.endswith(".glb")
    target = "validate" if rng.random() < 0.06 else "cook"
    s = rng.random()
    if s < 0.12:
        main, what = flip_bits(main, rng, rng.randint(1, 8)), "flip"
    elif s < 0.2:
        main, what = main[:rng.randrange(len(main))], "truncate"
    elif s < 0.32:
        what = "buffer poke"
        if is_glb:
            j, b = split_glb(main)
            main = glb_bytes(j, poke_words(b or b"", rng, rng.randint(1, 6)))
        elif ws.buffers[rel]:
            uri = rng.choice(sorted(ws.buffers[rel]))
            buffers[uri] = poke_words(ws.buffers[rel][uri], rng, rng.randint(1, 6))
        else:
            main, what = flip_bits(main, rng, 2), "flip"
    elif s < 0.4 and is_glb:
        b = bytearray(main)
        field_at = rng.choice([8, 12, 16, 12 + 8 + struct.unpack_from("<I", main, 12)[0]])
        fmt_v = rng.choice([0, 1, 3, len(main), len(main) + 4, 2 ** 31, 2 ** 32 - 1,
                            struct.unpack_from("<I", main, min(field_at, len(main) - 4))[0]
                            + rng.choice([-4, -1, 1, 4])])
        if field_at + 4 <= len(b):
            struct.pack_into("<I", b, field_at, fmt_v % 2 ** 32)
        main, what = bytes(b), f"glb field {field_at}={fmt_v}"
    else:
        if is_glb:
            j, b = split_glb(main)
            obj = json.loads(j)
        else:
            obj, b = json.loads(main), None
        what = "json " + mutate_json(obj, rng, rng.choice([1, 1, 1, 2, 3]))
        text = json.dumps(obj).encode()
        main = glb_bytes(text, b) if is_glb else text
    return {"target": target, "seed": rel, "what": what, "main": main, "buffers": buffers}


def run_case(ws: Workspace, seed: int, case_id: int, time_limit: float = 10.0,
             family: str = "mixed") -> tuple[str, float, str]:
    """(outcome, seconds, detail). Outcomes: '<target>:ok', '<target>:<code>', 'CRASH ...',
    'TIMEOUT ...'. Detail is the traceback for crashes. `family` picks the case maker."""
    import runtime
    from cooker.cook import CookOptions, cook
    from cooker.errors import CookError
    from cooker.gltf_io import Limits
    from cooker.validate import ValidateConfig, validate_file

    case = FAMILIES[family](ws, seed, case_id)
    rel = case["seed"]
    folder = ws.root / Path(rel).parent
    suffix = ".hscene" if case["target"] == "open" else Path(rel).suffix
    path = folder / f"{Path(rel).stem}.fuzz{suffix}"
    path.write_bytes(case["main"])
    for uri, data in case["buffers"].items():
        (folder / uri).write_bytes(data)
    limits = Limits(max_accessor_elements=FUZZ_MAX_ELEMENTS, max_memory=FUZZ_MAX_MEMORY)
    t0 = time.perf_counter()
    detail = ""
    signal.setitimer(signal.ITIMER_REAL, time_limit)
    try:
        if case["target"] == "open":
            with runtime.open(path):
                pass
            outcome = "open:ok"
        elif case["target"] == "report":
            why = check_reports(path, limits)
            outcome, detail = ("CRASH report", why) if why else ("report:ok", "")
        elif case["target"] == "validate":
            rep = validate_file(path, ValidateConfig(limits=limits, cook=False))
            internal = [f for f in rep.findings if f.code == "E_INTERNAL"]
            if internal:
                outcome, detail = "CRASH validate:E_INTERNAL", internal[0].message
            else:
                outcome = "validate:" + ("errors" if any(
                    f.severity == 2 for f in rep.findings) else "ok")
        else:
            # What the cooker writes, the runtime must accept: no corrupt output either. The
            # writer runs the runtime's checks itself, so a refusal may come from the cook.
            try:
                data, _ = cook(path, None, CookOptions(limits=limits))
                out_path = path.with_suffix(".out.hscene")
                out_path.write_bytes(data)
                with runtime.open(out_path):
                    pass
            except runtime.SceneFormatError as exc:
                outcome, detail = "CRASH cook:output-rejected", str(exc)
            else:
                outcome = "cook:ok"
    except CookError as exc:
        outcome = f"{case['target']}:{exc.code.value}"
    except runtime.SceneFormatError:
        outcome = "open:SceneFormatError"
    except CaseTimeout:
        outcome = f"TIMEOUT {case['target']}"
    except BaseException as exc:  # noqa: BLE001 - the point is to catch everything else
        if isinstance(exc, KeyboardInterrupt):
            raise
        outcome = f"CRASH {case['target']}:{type(exc).__name__}"
        detail = traceback.format_exc(limit=-4)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        for uri in case["buffers"]:
            (folder / uri).write_bytes(ws.buffers[rel][uri])
    seconds = time.perf_counter() - t0
    if detail:
        detail = f"case {case_id} seed={rel} {case['what']}\n{detail}"
    return outcome, seconds, detail


def _worker_run(args: tuple[int, list[int], str]) -> tuple[list[tuple[int, str, float, str]],
                                                             int]:
    """A chunk's results and the worker's peak resident bytes so far."""
    seed, ids, family = args
    assert _WS is not None
    out = [(i, *run_case(_WS, seed, i, _WS_TIME[0], family)) for i in ids]
    return out, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


@dataclass
class FuzzResult:
    cases: int
    outcomes: collections.Counter
    max_seconds: float
    slowest_case: int
    failures: list[tuple[int, str, str]]  # (case id, outcome, detail)
    seconds: float
    peak_rss_bytes: int = 0  # the largest worker's peak resident memory

    @property
    def bad(self) -> int:
        return sum(n for k, n in self.outcomes.items() if k.startswith(("CRASH", "TIMEOUT")))

    def report(self) -> str:
        lines = [f"{self.cases} cases in {self.seconds:.1f} s, slowest case {self.slowest_case}"
                 f" {self.max_seconds * 1000:.0f} ms, {self.bad} crashes/timeouts, peak "
                 f"worker memory {self.peak_rss_bytes >> 20} MiB"]
        for k, n in sorted(self.outcomes.items(), key=lambda kv: (-kv[1], kv[0])):
            lines.append(f"  {n:8d}  {k}")
        for cid, outcome, detail in self.failures[:10]:
            lines.append(f"--- {outcome} (replay: python -m tests.support.fuzz --replay {cid})\n"
                         f"{detail}")
        return "\n".join(lines)


def fuzz(cases: int, *, seed: int = 1, workers: int = 2, corpus: Path = DEFAULT_CORPUS,
         time_limit: float = 10.0, chunk: int = 200, family: str = "mixed") -> FuzzResult:
    t0 = time.perf_counter()
    peak = 0
    outcomes: collections.Counter = collections.Counter()
    failures: list[tuple[int, str, str]] = []
    worst, worst_id = 0.0, -1
    with tempfile.TemporaryDirectory(prefix="hfuzz") as tmp:
        jobs = [(seed, list(range(s, min(s + chunk, cases))), family)
                for s in range(0, cases, chunk)]
        ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
        with ctx.Pool(workers, initializer=_init_worker,
                      initargs=(str(corpus), tmp, time_limit)) as pool:
            for batch, rss in pool.imap_unordered(_worker_run, jobs):
                peak = max(peak, rss)
                for cid, outcome, secs, detail in batch:
                    outcomes[outcome] += 1
                    if secs > worst:
                        worst, worst_id = secs, cid
                    if outcome.startswith(("CRASH", "TIMEOUT")):
                        failures.append((cid, outcome, detail))
    failures.sort()
    return FuzzResult(cases, outcomes, worst, worst_id, failures, time.perf_counter() - t0,
                      peak)


_MESHOPT_NAMES = ("EXT_meshopt_compression", "KHR_meshopt_compression")


def _payloads(obj: dict[str, Any]) -> list[tuple[str, dict[str, Any], dict[str, Any] | None]]:
    """(kind, the JSON object whose byteOffset/byteLength locate the payload, the primitive)
    for every meshopt extension object and every Draco primitive of a seed."""
    out: list[tuple[str, dict[str, Any], dict[str, Any] | None]] = []
    for view in obj.get("bufferViews", []):
        out += [("meshopt", view["extensions"][n], None) for n in _MESHOPT_NAMES
                if n in view.get("extensions", {})]
    for mesh in obj.get("meshes", []):
        for prim in mesh["primitives"]:
            ext = prim.get("extensions", {}).get("KHR_draco_mesh_compression")
            if ext:
                out.append(("draco", obj["bufferViews"][ext["bufferView"]], prim))
    return out


def _mutate_payload(obj: dict[str, Any], bufs: dict[str, bytes], rng: random.Random) -> str:
    """One mutation of one compressed payload of `obj` (buffer bytes in `bufs` by uri)."""
    kind, holder, prim = rng.choice(_payloads(obj))
    offset, length = holder.get("byteOffset", 0), holder["byteLength"]
    uri = obj["buffers"][holder["buffer"]]["uri"]
    r = rng.random()
    if r < 0.2:
        holder["byteLength"] = rng.randrange(1, length)
        return f"{kind} truncate to {holder['byteLength']}"
    if r < 0.45:
        b = bytearray(bufs[uri])
        for _ in range(rng.randint(1, 4)):
            b[offset + rng.randrange(length)] ^= 1 << rng.randrange(8)
        bufs[uri] = bytes(b)
        return f"{kind} flip"
    if kind == "draco":
        return _mutate_draco(obj, holder, prim, rng)
    return _mutate_meshopt(obj, holder, rng)


def _mutate_meshopt(obj: dict[str, Any], ext: dict[str, Any], rng: random.Random) -> str:
    key = rng.choice(["byteStride", "count", "count+length", "mode", "filter", "rename"])
    parent = next(v for v in obj["bufferViews"] if ext in v.get("extensions", {}).values())
    if key == "rename":  # EXT -> KHR everywhere: a valid file
        text = json.dumps(obj).replace("EXT_meshopt_compression", "KHR_meshopt_compression")
        obj.clear()
        obj.update(json.loads(text))
        return "meshopt rename to KHR"
    if key == "count+length":  # decoded size past what the stream holds, declared consistently
        ext["count"] *= rng.choice([2, 3, 16])
        parent["byteLength"] = ext["count"] * ext["byteStride"]
        return f"meshopt count {ext['count']} with byteLength"
    values = {"byteStride": [0, 1, 2, 3, 4, 6, 8, 12, 16, 20, 256, 260, -4, "4"],
              "count": [ext["count"] + 1, ext["count"] - 1, 0, ext["count"] * 2, 2 ** 31,
                        2 ** 40, -1, 1.5],
              "mode": ["ATTRIBUTES", "TRIANGLES", "INDICES", "BOGUS", 0],
              "filter": ["NONE", "OCTAHEDRAL", "QUATERNION", "EXPONENTIAL", "COLOR", "x", 1]}
    ext[key] = rng.choice(values[key])
    return f"meshopt {key}={ext[key]!r}"


def _mutate_draco(obj: dict[str, Any], view: dict[str, Any], prim: dict[str, Any] | None,
                  rng: random.Random) -> str:
    assert prim is not None
    ext = prim["extensions"]["KHR_draco_mesh_compression"]
    name = rng.choice(sorted(ext["attributes"]))
    r = rng.random()
    if r < 0.3:
        old = ext["attributes"][name]
        ext["attributes"][name] = rng.choice([old + 1 if type(old) is int else 1, 99, -1, "0"])
        return f"draco attribute id {name}={ext['attributes'][name]!r}"
    acc = obj["accessors"][prim["indices"] if r < 0.45 else prim["attributes"][name]]
    key = rng.choice(["count", "count", "type", "componentType", "normalized"])
    acc[key] = rng.choice({"count": [acc["count"] + 1, acc["count"] - 1, acc["count"] * 2,
                                     2 ** 30, 3],
                           "type": ["SCALAR", "VEC2", "VEC4", "MAT4"],
                           "componentType": [5120, 5121, 5122, 5123, 5125, 5126],
                           "normalized": [True]}[key])
    return f"draco accessor {key}={acc[key]!r}"


def make_compressed_case(ws: Workspace, seed: int, case_id: int) -> dict[str, Any]:
    """A compressed seed with one or two payload mutations (see the module docstring)."""
    rng = random.Random(seed * 1_000_003 + case_id)
    rel = rng.choice(COMPRESSED_SEEDS)
    obj = json.loads(ws.sources[rel])
    bufs = dict(ws.buffers[rel])
    what = "; ".join(_mutate_payload(obj, bufs, rng) for _ in range(rng.choice([1, 1, 2])))
    changed = {uri: data for uri, data in bufs.items() if data is not ws.buffers[rel][uri]}
    return {"target": "validate" if rng.random() < 0.1 else "cook", "seed": rel, "what": what,
            "main": json.dumps(obj).encode(), "buffers": changed}


FAMILIES = {"mixed": make_case, "json-values": make_json_value_case,
            "compressed": make_compressed_case}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=10_000)
    ap.add_argument("--family", choices=sorted(FAMILIES), default="mixed",
                    help="mixed: bytes, containers and JSON structure; json-values: every "
                    "value of the wrong type or size")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=max(1, min(os.cpu_count() or 1, 8)))
    ap.add_argument("--corpus", type=Path, default=DEFAULT_CORPUS)
    ap.add_argument("--time-limit", type=float, default=10.0, help="seconds per case")
    ap.add_argument("--replay", type=int, default=None, help="run one case id, in-process")
    ap.add_argument("--dump", type=Path, default=None, help="with --replay: write the input")
    args = ap.parse_args(argv)
    if not (args.corpus / SEEDS[0]).is_file():
        print(f"no corpus at {args.corpus}", file=sys.stderr)
        return 2
    if args.replay is not None:
        with tempfile.TemporaryDirectory(prefix="hfuzz") as tmp:
            signal.signal(signal.SIGALRM, _on_alarm)
            ws = make_workspace(args.corpus, Path(tmp))
            case = FAMILIES[args.family](ws, args.seed, args.replay)
            print(f"case {args.replay}: target {case['target']} seed {case['seed']} "
                  f"{case['what']}")
            if args.dump:
                args.dump.write_bytes(case["main"])
            outcome, secs, detail = run_case(ws, args.seed, args.replay, args.time_limit,
                                             args.family)
            print(f"{outcome} in {secs * 1000:.1f} ms\n{detail}")
            return 1 if outcome.startswith(("CRASH", "TIMEOUT")) else 0
    result = fuzz(args.cases, seed=args.seed, workers=args.workers, corpus=args.corpus,
                  time_limit=args.time_limit,
                  family=args.family)
    print(result.report())
    return 1 if result.bad else 0


if __name__ == "__main__":
    sys.exit(main())
