"""Structure-aware fuzzer of cooked `.hscene` files: `python -m tests.support.scene_fuzz`.

Why structure-aware: a flipped bit dies at a CRC, and a random word rarely lands on a field that
matters. Each case here rewrites named things (header fields, section-table entries, table
records field by field, whole rows, the metadata's JSON) and then recomputes every CRC, so the
mutation reaches the checks behind them: the container's layout rules, the cross-references
and values of `runtime.checks`, the metadata bounds and types.

The contract checked, per case: `runtime.open`, `himalaya-cook validate` and `himalaya-cook
inspect` (in-process, through the CLI's exit-code mapping) agree (`tests.support.scenes`):
all accept, or all refuse with the same `E_HSCENE_*` code, a known one; nothing raises but
`SceneFormatError`; each case ends within a time limit. A batch of the cases then goes through
the CLI in subprocesses: `validate --format json` over them (its per-file codes must be the
in-process ones, exit 0 or 1) and `inspect` of a sample (exit 0 or 1 as in-process, never 3).

Cases are deterministic functions of (seed, id): `--replay ID` reruns one with its traceback.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime import format as fmt
from runtime.checks import MAX_METADATA_DEPTH, METADATA_KEYS, SceneCode
from runtime.container import pack
from tests.support.fuzz import fix_scene_crcs
from tests.support.scenes import Tables, scene_bytes, synthetic_tables, tables_of, verdicts

K = fmt.SectionKind
KNOWN_CODES = frozenset(c.value for c in SceneCode)
_HEADER_FIELDS = ("version", "flags", "file_size", "section_count")
_SECTION_FIELDS = ("kind", "offset", "byte_size", "count", "stride")


@dataclass
class Workspace:
    """The seed scenes (tables, flags, input hash) and a folder for the cases' files."""

    root: Path
    seeds: dict[str, tuple[Tables, int, bytes]] = field(default_factory=dict)


def make_workspace(root: Path) -> Workspace:
    """Seeds that need no corpus: the synthetic scene (every kind of row, cooker-like metadata)
    and a cooked 2 x 2 quad grid (the cooker's own tables and metadata)."""
    from cooker.cook import cook
    from tests.support.gltf import write_quad

    ws = Workspace(root)
    root.mkdir(parents=True, exist_ok=True)
    ws.seeds["synthetic"] = (synthetic_tables(), int(fmt.HeaderFlags.MORTON_ORDER), bytes(32))
    data, _ = cook(write_quad(root / "quad", n=2), None)
    ws.seeds["cooked"] = tables_of(data)
    return ws


# --------------------------------------------------------------------------- value choices


def _uint_values(rng: random.Random, old: int, bits: int, counts: list[int]) -> int:
    top = (1 << bits) - 1
    choices = [0, 1, old + 1, old - 1, old * 2, top, top - 1, 1 << 24, (1 << 24) - 1, 1 << 31,
               rng.getrandbits(bits), *counts, *(c + 1 for c in counts),
               *(c - 1 for c in counts)]
    return rng.choice(choices) % (top + 1)


def _float_values(rng: random.Random, old: float) -> float:
    return rng.choice([np.nan, np.inf, -np.inf, 3.4e38, -3.4e38, 1e-45, 0.0, -0.0, 1e20,
                       old * 2, old + 1, -old, old * 1e30])


def _mutate_field(t: Tables, rng: random.Random) -> str:
    """One field of one record set to a value at a breaking point of its type."""
    kinds = [k for k in t if k != K.METADATA and len(t[k])]
    kind = rng.choice(kinds)
    table = t[kind]
    row = rng.randrange(len(table))
    counts = [len(t[k]) for k in t]
    if table.dtype.names is None:  # INDICES
        table[row] = _uint_values(rng, int(table[row]), 32, counts)
        return f"{kind.name}[{row}]={int(table[row])}"
    name = rng.choice(table.dtype.names)
    cell = table[name][row:row + 1].reshape(-1)  # a writable view of the field's elements
    base = table.dtype.fields[name][0].base
    i = rng.randrange(cell.size)
    if base.kind == "f":
        with np.errstate(over="ignore", invalid="ignore"):
            cell[i] = np.float32(_float_values(rng, float(cell[i])))
    elif base.kind == "u":
        cell[i] = _uint_values(rng, int(cell[i]), base.itemsize * 8, counts)
    elif base.kind == "i":
        cell[i] = rng.choice([-2, -1, 0, 1, 2, 3, 2 ** 31 - 1, -(2 ** 31)])
    else:  # a name: bytes that are no UTF-8, control characters, a NUL inside
        cell[i] = rng.choice([b"\xff\xfe", b"a\x00b", b"\x1b[31m", b"x" * 64, b""])
    return f"{kind.name}[{row}].{name}[{i}]={cell[i]!r}"


def _mutate_tlas_word(t: Tables, rng: random.Random) -> str:
    tlas = t[K.TLAS_INSTANCES]
    if not len(tlas):
        return _mutate_field(t, rng)
    row = rng.randrange(len(tlas))
    words = list(fmt.unpack_tlas_words(tlas[row:row + 1]))
    which = rng.randrange(4)
    limit = (fmt.MAX_CUSTOM_INDEX, fmt.MAX_BYTE_FIELD, fmt.MAX_SBT_OFFSET,
             fmt.MAX_BYTE_FIELD)[which]
    words[which] = np.array([rng.choice([0, 1, int(words[which][0]) + 1, limit,
                                         rng.randrange(limit + 1)]) % (limit + 1)])
    first, second = fmt.pack_tlas_words(*words)
    tlas["custom_index_mask"][row], tlas["sbt_offset_flags"][row] = first[0], second[0]
    return f"TLAS[{row}] word field {which}={int(words[which][0])}"


def _mutate_rows(t: Tables, rng: random.Random) -> str:
    """Drop, duplicate or append a zero row: the counts change, the tables stay well packed."""
    kind = rng.choice([k for k in t if k != K.METADATA])
    table = t[kind]
    op = rng.choice(["drop", "dup", "zero"]) if len(table) else "zero"
    if op == "drop":
        i = rng.randrange(len(table))
        t[kind] = np.delete(table, i)
    elif op == "dup":
        i = rng.randrange(len(table))
        t[kind] = np.insert(table, i, table[i])
    else:
        t[kind] = np.concatenate([table, np.zeros(1, table.dtype)])
    return f"{op} row of {kind.name}"


# --------------------------------------------------------------------------- metadata


def _deep(depth: int, brackets: str) -> Any:
    node: Any = 1
    for _ in range(depth):
        node = [node] if brackets == "[]" else {"k": node}
    return node


_NUMBER_TOKENS = ("9007199254740993", "1" + "0" * 30, "9" * 5000, "-" + "9" * 50_000, "1e400",
                  "-1e999", "NaN", "Infinity", "-Infinity", "1.5", "-1", "0")
_JSON_VALUES: tuple[Any, ...] = ("text", "", 0, -1, 1.5, 2 ** 53, True, None, [], {}, [1],
                                 {"a": 1}, "\x1b[2J", "\ud800")


def _set_pointer(meta: Any, pointer: str, value: Any, rng: random.Random) -> bool:
    """Set the node `pointer` names (``*``: a random existing member) to `value`."""
    node = meta
    parts = pointer.split("/")[1:]
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        if isinstance(node, dict):
            key = rng.choice(list(node)) if part == "*" and node else part
            if part == "*" and not node:
                return False
            if last:
                node[key] = value
                return True
            if key not in node:
                return False
            node = node[key]
        elif isinstance(node, list) and part == "*" and node:
            i = rng.randrange(len(node))
            if last:
                node[i] = value
                return True
            node = node[i]
        else:
            return False
    return False


def _parsed(raw: bytes) -> Any:
    """The metadata as JSON, or None once an earlier mutation left it unparsable or too deep
    for Python's parser."""
    try:
        return json.loads(raw)
    except (ValueError, RecursionError):
        return None


def _mutate_metadata(t: Tables, rng: random.Random) -> str:
    raw = t[K.METADATA].tobytes()
    meta = _parsed(raw)
    r = rng.random() if isinstance(meta, dict) else rng.uniform(0.6, 1.0)
    if r < 0.4:  # a known key given a value of a random type
        pointer = rng.choice(METADATA_KEYS)[0]
        value = rng.choice(_JSON_VALUES)
        if not _set_pointer(meta, pointer, value, rng):
            meta[rng.choice(["source", "options", "stats", "warnings"])] = value
        text = json.dumps(meta).encode("utf-8", "surrogatepass")
        what = f"metadata {pointer}={value!r}"
    elif r < 0.6:  # nesting around the depth bound, or far past it
        depth = rng.choice([MAX_METADATA_DEPTH - 2, MAX_METADATA_DEPTH - 1, MAX_METADATA_DEPTH,
                            1000, 100_000])
        brackets = rng.choice(["[]", "{}"])
        pointer = rng.choice(["/deep", "/stats/deep", "/warnings"])
        _set_pointer(meta, pointer, "@DEEP@", rng)
        text = json.dumps(meta).encode()
        nested = (brackets[0] + '"k":' if brackets == "{}" else brackets[0]) * depth
        text = text.replace(b'"@DEEP@"', nested.encode() + b"1" + brackets[1].encode() * depth)
        what = f"metadata nesting {depth} {brackets} at {pointer}"
    elif r < 0.8:  # a number token past the bounds, where a number or any value stands
        token = rng.choice(_NUMBER_TOKENS).encode()
        at = [i for i in range(len(raw)) if raw[i:i + 1] in (b":", b",", b"[")]
        i = rng.choice(at) + 1 if at else 0
        end = i
        while end < len(raw) and raw[end:end + 1] not in (b",", b"}", b"]"):
            end += 1
        text = raw[:i] + token + raw[end:]
        what = f"metadata number {token[:20]!r} at {i}"
    else:  # bytes: truncated, one byte changed, not UTF-8, not an object
        raw = raw or b"{}"
        choice = rng.randrange(5)
        text = [raw[:rng.randrange(len(raw) + 1)],
                raw[:(i := rng.randrange(len(raw)))] + bytes([rng.randrange(256)]) + raw[i + 1:],
                raw[:-1] + b',"x":"\xff"}', b"[" + raw + b"]", b""][choice]
        what = f"metadata bytes #{choice}"
    t[K.METADATA] = np.frombuffer(text, np.uint8)
    return what


# --------------------------------------------------------------------------- container


def _mutate_header(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    b = bytearray(data)
    name = rng.choice(_HEADER_FIELDS + ("magic",))
    if name == "magic":
        b[rng.randrange(8)] ^= 1 << rng.randrange(8)
        return bytes(b), "header magic"
    base, at = fmt.HEADER_DTYPE.fields[name][:2]
    old = int.from_bytes(b[at:at + base.itemsize], "little")
    value = _uint_values(rng, old, base.itemsize * 8, [len(data), 9, 2])
    b[at:at + base.itemsize] = value.to_bytes(base.itemsize, "little")
    return fix_scene_crcs(bytes(b)), f"header {name}={value}"


def _mutate_section(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    b = bytearray(data)
    entry = rng.randrange(len(fmt.SECTION_DTYPES))
    name = rng.choice(_SECTION_FIELDS)
    base, at = fmt.SECTION_DTYPE.fields[name][:2]
    at += fmt.HEADER_DTYPE.itemsize + entry * fmt.SECTION_DTYPE.itemsize
    old = int.from_bytes(b[at:at + base.itemsize], "little")
    value = rng.choice([_uint_values(rng, old, base.itemsize * 8, [len(data)]),
                        old + fmt.SECTION_ALIGNMENT, old - fmt.SECTION_ALIGNMENT,
                        old + rng.choice([1, 4, 56])]) % (1 << (8 * base.itemsize))
    b[at:at + base.itemsize] = value.to_bytes(base.itemsize, "little")
    return fix_scene_crcs(bytes(b)), f"section {entry}.{name}={value}"


def make_case(ws: Workspace, seed: int, case_id: int) -> tuple[str, bytes, str]:
    """(seed name, file bytes, what was done) of one case."""
    rng = random.Random(seed * 1_000_003 + case_id)
    name = rng.choice(sorted(ws.seeds))
    tables0, flags, input_hash = ws.seeds[name]
    t = {k: v.copy() for k, v in tables0.items()}
    done = []
    r = rng.random()
    if r < 0.15:
        data, what = _mutate_header(pack(t, flags=flags, input_hash=input_hash), rng)
        return name, data, what
    if r < 0.3:
        data, what = _mutate_section(pack(t, flags=flags, input_hash=input_hash), rng)
        return name, data, what
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        s = rng.random()
        mutate = (_mutate_field if s < 0.55 else _mutate_tlas_word if s < 0.65
                  else _mutate_rows if s < 0.75 else _mutate_metadata)
        done.append(mutate(t, rng))
    return name, scene_bytes(t, flags, input_hash), "; ".join(done)


# --------------------------------------------------------------------------- running


class CaseTimeout(Exception):
    pass


def _on_alarm(signum: int, frame: Any) -> None:
    raise CaseTimeout()


def run_case(ws: Workspace, seed: int, case_id: int, time_limit: float = 10.0
             ) -> tuple[str, str, Path]:
    """(outcome, detail, the case's file). Outcomes: 'accept', a refusal code, 'CRASH ...',
    'DISAGREE', 'UNKNOWN_CODE ...', 'TIMEOUT'."""
    name, data, what = make_case(ws, seed, case_id)
    path = ws.root / f"case{case_id}.hscene"
    path.write_bytes(data)
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    signal.setitimer(signal.ITIMER_REAL, time_limit)
    try:
        v = verdicts(path)
    except CaseTimeout:
        return "TIMEOUT", f"case {case_id} {name}: {what}", path
    except Exception as exc:  # noqa: BLE001 - anything but SceneFormatError is the finding
        return (f"CRASH {type(exc).__name__}",
                f"case {case_id} {name}: {what}\n{traceback.format_exc(limit=-6)}", path)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    if v.open is not None and v.open not in KNOWN_CODES:
        return f"UNKNOWN_CODE {v.open}", f"case {case_id} {name}: {what}", path
    problem = v.disagreement()
    if problem:
        return "DISAGREE", f"case {case_id} {name}: {what}\n{problem}", path
    return ("accept" if v.open is None else v.open), "", path


def check_cli(paths: dict[Path, str], inspect_sample: int, rng: random.Random) -> list[str]:
    """The CLI in subprocesses on files whose in-process verdict is known (`paths`: file ->
    'accept' or code): one `validate --format json` over all, `inspect` of a sample. Returns
    the disagreements."""
    cli = [sys.executable, "-m", "cooker.cli"]
    problems = []
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [
        str(Path(__file__).resolve().parents[2]), os.environ.get("PYTHONPATH")])))
    run = subprocess.run([*cli, "validate", "--format", "json", *map(str, paths)],
                         capture_output=True, text=True, env=env, timeout=600)
    refused = any(v != "accept" for v in paths.values())
    if run.returncode != (1 if refused else 0):
        problems.append(f"validate exited {run.returncode}: {run.stderr[-500:]}")
    else:
        for f in json.loads(run.stdout)["files"]:
            codes = {x["code"] for x in f["findings"]} - {"E_HSCENE_AABB"}
            want = paths[Path(f["file"])]
            if codes != (set() if want == "accept" else {want}):
                problems.append(f"validate {f['file']}: {sorted(codes)}, in-process {want}")
    for path in rng.sample(sorted(paths), min(inspect_sample, len(paths))):
        run = subprocess.run([*cli, "inspect", str(path)], capture_output=True, text=True,
                             env=env, timeout=120)
        want = paths[path]
        if run.returncode != (0 if want == "accept" else 1) or (
                want != "accept" and want not in run.stderr):
            problems.append(f"inspect {path}: exit {run.returncode}, in-process {want}: "
                            f"{run.stderr[-300:]}")
    return problems


@dataclass
class FuzzResult:
    cases: int
    outcomes: collections.Counter
    failures: list[tuple[int, str, str]]
    cli_problems: list[str]
    seconds: float

    @property
    def bad(self) -> int:
        return sum(n for k, n in self.outcomes.items()
                   if k.startswith(("CRASH", "TIMEOUT", "DISAGREE", "UNKNOWN"))) + len(
            self.cli_problems)

    def report(self) -> str:
        lines = [f"{self.cases} .hscene cases in {self.seconds:.1f} s, {self.bad} failures"]
        lines += [f"  {n:8d}  {k}" for k, n in sorted(self.outcomes.items(),
                                                       key=lambda kv: (-kv[1], kv[0]))]
        for cid, outcome, detail in self.failures[:10]:
            lines.append(f"--- {outcome} (replay: python -m tests.support.scene_fuzz --replay "
                         f"{cid})\n{detail}")
        lines += [f"--- CLI: {p}" for p in self.cli_problems[:10]]
        return "\n".join(lines)


def fuzz(cases: int, *, seed: int = 1, cli_cases: int = 50, inspect_sample: int = 5,
         time_limit: float = 10.0) -> FuzzResult:
    """Run `cases` cases in-process, then `cli_cases` of them (a spread) through the CLI."""
    t0 = time.perf_counter()
    outcomes: collections.Counter = collections.Counter()
    failures: list[tuple[int, str, str]] = []
    with tempfile.TemporaryDirectory(prefix="hscenefuzz") as tmp:
        ws = make_workspace(Path(tmp) / "ws")
        cli_dir = Path(tmp) / "cli"
        cli_dir.mkdir()
        keep = set(range(0, cases, max(1, cases // max(cli_cases, 1)))) if cli_cases else set()
        kept: dict[Path, str] = {}
        for i in range(cases):
            outcome, detail, path = run_case(ws, seed, i, time_limit)
            outcomes[outcome] += 1
            if detail:
                failures.append((i, outcome, detail))
            elif i in keep:
                kept[path.rename(cli_dir / path.name)] = outcome
            else:
                path.unlink()
        problems = check_cli(kept, inspect_sample, random.Random(seed)) if kept else []
    return FuzzResult(cases, outcomes, failures, problems, time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cli-cases", type=int, default=200, help="cases rerun through the CLI")
    ap.add_argument("--inspect-sample", type=int, default=20,
                    help="of those, how many `inspect` runs in its own process")
    ap.add_argument("--time-limit", type=float, default=10.0, help="seconds per case")
    ap.add_argument("--replay", type=int, default=None, help="run one case id, in-process")
    ap.add_argument("--dump", type=Path, default=None, help="with --replay: write the file")
    args = ap.parse_args(argv)
    if args.replay is not None:
        with tempfile.TemporaryDirectory(prefix="hscenefuzz") as tmp:
            ws = make_workspace(Path(tmp))
            name, data, what = make_case(ws, args.seed, args.replay)
            print(f"case {args.replay}: seed {name}: {what}")
            if args.dump:
                args.dump.write_bytes(data)
            outcome, detail, _ = run_case(ws, args.seed, args.replay, args.time_limit)
            print(f"{outcome}\n{detail}")
            return 1 if detail else 0
    result = fuzz(args.cases, seed=args.seed, cli_cases=args.cli_cases,
                  inspect_sample=args.inspect_sample, time_limit=args.time_limit)
    print(result.report())
    return 1 if result.bad else 0


if __name__ == "__main__":
    sys.exit(main())
