"""One page for `make bench`: build/bench/index.html, every chart with the tables behind it, the
machine and the peers' versions.

Generic by convention, so a new bench appears without an edit here: every `NAME.json` in the
folder (but `summary.json`, which `benchmarks.run` writes, and `environment.json`) is one section
titled NAME, holding the PNGs named `NAME.png` or `NAME_*.png` / `NAME-*.png` (a chart belongs
to the longest such JSON name) and the JSON as tables: a flat object is a key/value table, a list
of objects a table with one column per key, nested values a sub-table under their key. PNGs no
JSON claims are shown at the end. Charts are linked relatively (the page and its charts move
together, and the page stays small). Everything taken from a file or the machine is escaped; the
page is well-formed XHTML-compatible markup (every element closed), so an XML parser reads it.

``python -m benchmarks.report [DIR]`` rebuilds the page from what DIR holds (default build/bench).
"""

from __future__ import annotations

import argparse
import hashlib
import html
import json
import os
import platform
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

from runtime.files import write_atomic

REPO_ROOT = Path(__file__).resolve().parent.parent
INDEX = "index.html"
NOT_BENCHES = ("summary", "environment")
"""JSON files of the folder that are not a bench's own results."""
MAX_ROWS = 400
"""Rows shown of one table (a note says how many were left out)."""
MAX_DEPTH = 6
MAX_CELL = 240
"""Characters of a nested value shown inside a cell."""
NPM_ROOTS = ("build/npm", "build/gltf-validator", "build/bench/node")
"""Folders the benches and tests install npm packages into (see bench_build, bench_tangents and
tests/test_validate.py)."""
C_REFERENCE = REPO_ROOT.parent / "shared" / "peers" / "mikktspace-c"


@dataclass
class Section:
    name: str
    data: Any
    charts: list[str] = field(default_factory=list)
    error: str | None = None


# --- what the folder holds ------------------------------------------------------------------

def collect(out_dir: Path) -> tuple[list[Section], list[str]]:
    """The sections (one per bench JSON, sorted by name) and the PNGs no JSON claims."""
    sections = []
    for path in sorted(out_dir.glob("*.json")):
        if path.stem in NOT_BENCHES:
            continue
        try:
            sections.append(Section(path.stem, json.loads(path.read_text(encoding="utf-8"))))
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            sections.append(Section(path.stem, None, error=f"{type(exc).__name__}: {exc}"))
    by_length = sorted(sections, key=lambda s: -len(s.name))
    orphans = []
    for png in sorted(p.name for p in out_dir.glob("*.png")):
        stem = png[:-4]
        owner = next((s for s in by_length if stem == s.name
                      or stem.startswith((s.name + "_", s.name + "-"))), None)
        (owner.charts if owner else orphans).append(png)
    return sections, orphans


# --- the machine and the peers --------------------------------------------------------------

def _first_line(cmd: list[str]) -> str | None:
    exe = shutil.which(cmd[0])
    if exe is None:
        return None
    try:
        proc = subprocess.run([exe, *cmd[1:]], capture_output=True, text=True, timeout=30,
                              stdin=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError):
        return None
    lines = (proc.stdout or proc.stderr).strip().splitlines()
    return lines[0].strip() if lines else None


def _proc_field(path: str, key: str) -> str | None:
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    m = re.search(rf"^{re.escape(key)}\s*[:=]\s*(.+)$", text, re.M)
    return m.group(1).strip().strip('"') if m else None


def _memory() -> str | None:
    kib = _proc_field("/proc/meminfo", "MemTotal")
    if kib and kib.split()[0].isdigit():
        return f"{int(kib.split()[0]) / 2**20:.1f} GiB"
    return None


def _vulkan_device() -> str | None:
    """The device `runtime.Device()` picks, asked in a child (a broken driver must not take the
    report down with it)."""
    code = "import runtime; d = runtime.Device(); print(d.name); d.close()"
    try:
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              timeout=120, cwd=REPO_ROOT, stdin=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError):
        return None
    out = proc.stdout.strip().splitlines()
    return out[-1] if proc.returncode == 0 and out else None


def machine(probe_vulkan: bool = True) -> dict[str, str | None]:
    import numpy

    return {
        "CPU": _proc_field("/proc/cpuinfo", "model name") or platform.processor() or None,
        "cores": f"{os.cpu_count()} logical, {len(os.sched_getaffinity(0))} usable"
        if hasattr(os, "sched_getaffinity") else str(os.cpu_count()),
        "memory": _memory(),
        "OS": " / ".join(filter(None, (_proc_field("/etc/os-release", "PRETTY_NAME"),
                                       platform.platform()))),
        "Python": sys.version.split()[0],
        "numpy": numpy.__version__,
        "Vulkan device": _vulkan_device() if probe_vulkan else None,
    }


def _npm_packages() -> dict[str, str]:
    """name -> version of each package an npm root's package.json depends on, as installed."""
    found = {}
    for root in NPM_ROOTS:
        folder = REPO_ROOT / root
        try:
            deps = json.loads((folder / "package.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            deps = {}
        for name in dict(deps.get("dependencies") or {}) if isinstance(deps, dict) else {}:
            try:
                meta = json.loads((folder / "node_modules" / name / "package.json")
                                  .read_text(encoding="utf-8"))
                found[f"npm {name}"] = str(meta.get("version"))
            except (OSError, ValueError, AttributeError):
                continue
    return found


def _c_reference() -> str | None:
    source = C_REFERENCE / "mikktspace.c"
    if not source.is_file():
        return None
    digest = hashlib.sha256(source.read_bytes()).hexdigest()[:12]
    return f"reference MikkTSpace (mmikk/MikkTSpace), mikktspace.c sha256 {digest}"


def peers() -> dict[str, str | None]:
    out: dict[str, str | None] = {
        "node": _first_line(["node", "--version"]),
        "npm": _first_line(["npm", "--version"]),
        **_npm_packages(),
        "C reference": _c_reference(),
        "C compiler": _first_line(["cc", "--version"]),
        "glslangValidator": _first_line(["glslangValidator", "--version"]),
    }
    try:
        import embreex

        out["embree (embreex)"] = str(getattr(embreex, "__version__", "installed"))
    except ImportError:
        out["embree (embreex)"] = None
    return out


def environment(probe_vulkan: bool = True) -> dict[str, dict[str, str | None]]:
    return {"machine": machine(probe_vulkan), "peers": peers()}


# --- HTML -----------------------------------------------------------------------------------

def _e(value: object) -> str:
    return html.escape(str(value), quote=True)


def _scalar(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if value is None:
        return "null"
    return str(value)


def _is_scalar(value: object) -> bool:
    return value is None or isinstance(value, (str, int, float, bool))


def _cell(value: object) -> str:
    if _is_scalar(value):
        return _e(_scalar(value))
    text = json.dumps(value, default=str)
    return _e(text if len(text) <= MAX_CELL else text[:MAX_CELL] + "…")


def _rows_note(total: int) -> list[str]:
    return [f"<p class=\"note\">{total - MAX_ROWS} more rows in the JSON.</p>"] \
        if total > MAX_ROWS else []


def _records_table(rows: list[dict[str, Any]]) -> list[str]:
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    out = ["<table>", "<tr>" + "".join(f"<th>{_e(c)}</th>" for c in columns) + "</tr>"]
    for row in rows[:MAX_ROWS]:
        out.append("<tr>" + "".join(f"<td>{_cell(row.get(c, ''))}</td>" for c in columns)
                   + "</tr>")
    return [*out, "</table>", *_rows_note(len(rows))]


def _tables(value: Any, depth: int = 0) -> list[str]:
    """The value as tables: see the module docstring."""
    if depth >= MAX_DEPTH or _is_scalar(value):
        return [f"<p>{_cell(value)}</p>"]
    if isinstance(value, list):
        if value and all(isinstance(v, dict) for v in value):
            return _records_table(value)
        if all(_is_scalar(v) for v in value):
            shown = ", ".join(_scalar(v) for v in value[:MAX_ROWS])
            more = f" … ({len(value)} items)" if len(value) > MAX_ROWS else ""
            return [f"<p>[{_e(shown)}{_e(more)}]</p>"]
        value = {str(i): v for i, v in enumerate(value)}
    if not isinstance(value, dict):
        return [f"<p>{_cell(value)}</p>"]
    flat = [(k, v) for k, v in value.items() if _is_scalar(v)]
    nested = [(k, v) for k, v in value.items() if not _is_scalar(v)]
    out = []
    if flat:
        out.append("<table>")
        out += [f"<tr><th>{_e(k)}</th><td>{_cell(v)}</td></tr>" for k, v in flat[:MAX_ROWS]]
        out += ["</table>", *_rows_note(len(flat))]
    for k, v in nested:
        out += ["<details open=\"open\">" if depth == 0 else "<details>",
                f"<summary>{_e(k)}</summary>", *_tables(v, depth + 1), "</details>"]
    return out


def _figure(png: str) -> list[str]:
    src = _e(quote(png))
    return [f"<figure><a href=\"{src}\"><img src=\"{src}\" alt=\"{_e(png)}\" /></a>",
            f"<figcaption>{_e(png)}</figcaption></figure>"]


def _section(s: Section, summary: dict[str, Any]) -> list[str]:
    anchor = _e("bench-" + re.sub(r"[^A-Za-z0-9_-]", "-", s.name))
    out = [f"<section id=\"{anchor}\">", f"<h2>{_e(s.name)}</h2>"]
    ran = _ran(summary, s.name)
    if ran:
        out.append(f"<p class=\"note\">{_e(ran)}</p>")
    for png in s.charts:
        out += _figure(png)
    if s.error:
        out.append(f"<p class=\"error\">{_e(s.name)}.json cannot be read: {_e(s.error)}</p>")
    else:
        out += ["<details><summary>tables</summary>", *_tables(s.data), "</details>"]
    return [*out, "</section>"]


def _ran(summary: dict[str, Any], name: str) -> str | None:
    """How long the bench that wrote NAME.json ran, when `benchmarks.run` recorded it."""
    benches = summary.get("benches") if isinstance(summary, dict) else None
    if not isinstance(benches, dict):
        return None
    for bench, info in benches.items():
        if str(bench).removeprefix("bench_") in (name, name.removeprefix("bench_")) \
                and isinstance(info, dict) and "seconds" in info:
            return f"{bench}: {info['seconds']} s" + (" (failed)" if "error" in
                                                      (info.get("result") or {}) else "")
    return None


def _key_values(title: str, values: dict[str, Any]) -> list[str]:
    rows = [f"<tr><th>{_e(k)}</th><td>{_e('—' if v is None else v)}</td></tr>"
            for k, v in values.items()]
    return [f"<h2>{_e(title)}</h2>", "<table>", *rows, "</table>"]


STYLE = ("body{font:14px sans-serif;margin:2em;max-width:1200px}"
         "table{border-collapse:collapse;margin:.5em 0}"
         "td,th{border:1px solid #ccc;padding:2px 6px;text-align:left;vertical-align:top}"
         "th{background:#f4f4f4}img{max-width:100%}figure{margin:1em 0}"
         ".note{color:#666}.error{color:#a00}details{margin-left:1em}")


def render(sections: list[Section], orphans: list[str], env: dict[str, Any],
           summary: dict[str, Any]) -> str:
    """The page's text (see the module docstring)."""
    toc = "".join(f"<li><a href=\"#{_e('bench-' + re.sub(r'[^A-Za-z0-9_-]', '-', s.name))}\">"
                  f"{_e(s.name)}</a></li>" for s in sections)
    body = ["<h1>Himalaya Cooker benchmarks</h1>",
            f"<p class=\"note\">quick run: {_e(summary.get('quick', 'unknown'))}</p>"
            if isinstance(summary, dict) and "quick" in summary else "",
            f"<ul>{toc}</ul>" if toc else "<p>No bench results in this folder.</p>",
            *_key_values("Machine", env.get("machine") or {}),
            *_key_values("Peers", env.get("peers") or {})]
    for s in sections:
        body += _section(s, summary)
    if orphans:
        body += ["<section id=\"other-charts\">", "<h2>Other charts</h2>"]
        for png in orphans:
            body += _figure(png)
        body.append("</section>")
    return "\n".join(["<!DOCTYPE html>", "<html lang=\"en\">", "<head>",
                      "<meta charset=\"utf-8\" />", "<title>Himalaya Cooker benchmarks</title>",
                      f"<style>{STYLE}</style>", "</head>", "<body>", *filter(None, body),
                      "</body>", "</html>", ""])


def write_report(out_dir: Path, env: dict[str, Any] | None = None) -> Path:
    """Write OUT_DIR/index.html from what OUT_DIR holds; `env` defaults to environment.json
    there (written by `benchmarks.run`), else the machine as it is now."""
    out_dir = Path(out_dir)
    summary = _read_json(out_dir / "summary.json")
    if env is None:
        env = _read_json(out_dir / "environment.json") or environment()
    sections, orphans = collect(out_dir)
    path = out_dir / INDEX
    write_atomic(path, render(sections, orphans, env, summary).encode("utf-8"))
    return path


def _read_json(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", type=Path, default=Path("build/bench"))
    args = parser.parse_args(argv)
    print(f"wrote {write_report(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
