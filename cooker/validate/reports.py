"""Per-file results and the three report formats CI consumes: text, JSON and JUnit XML.

Every report holds what the input chose to say (file names that are not UTF-8, node names with
lone surrogates, messages quoting control characters), so each format escapes what it prints:
text through `printable` (a terminal sees no escape sequence, a UTF-8 log no surrogate), JUnit
through `xml_safe` (the XML stays well-formed for any input), JSON through `json.dumps`' ASCII
escapes. A report is always written; printing never fails.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from xml.etree import ElementTree as ET

from ..findings import Finding, Severity
from ..terminal import printable

_XML_FORBIDDEN = re.compile("[^\t\n\r\x20-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")


def xml_safe(text: str) -> str:
    """`text` with the characters XML 1.0 cannot hold (control characters, lone surrogates,
    U+FFFE/U+FFFF) written as visible escapes (`\\x1b`, `\\udc80`): ElementTree escapes
    `<&"` but writes these as they are, and one of them makes the whole report unreadable."""
    return _XML_FORBIDDEN.sub(lambda m: repr(m.group())[1:-1] if ord(m.group()) < 0x100
                              else f"\\u{ord(m.group()):04x}", text)


@dataclass
class FileReport:
    file: str
    kind: str  # "source" or "scene"
    findings: list[Finding]
    seconds: float
    inputs: tuple[tuple[int, int], ...] = ()
    """(st_dev, st_ino) of every file read to validate it (`Findings.inputs`)."""

    def failing(self, fail_on: Severity) -> list[Finding]:
        return [f for f in self.findings if f.severity >= fail_on]


def summary(reports: list[FileReport], fail_on: Severity) -> dict[str, int]:
    counts = {s.label: 0 for s in reversed(Severity)}
    for r in reports:
        for f in r.findings:
            counts[f.severity.label] += 1
    return {"files": len(reports), "failed": sum(bool(r.failing(fail_on)) for r in reports),
            **counts}


def exit_code(reports: list[FileReport], fail_on: Severity) -> int:
    """0 clean (or only findings below fail_on), 1 findings at or above it."""
    return 1 if any(r.failing(fail_on) for r in reports) else 0


def render_text(reports: list[FileReport], fail_on: Severity) -> str:
    lines = []
    for r in reports:
        name = printable(r.file)
        if not r.findings:
            lines.append(f"{name}: ok")
        for f in r.findings:
            times = f" (x{f.count})" if f.count > 1 else ""
            where = f" at {', '.join(f.locations)}" if f.locations and f.count > 1 else ""
            lines.append(printable(f"{name}:{f.pointer or '/'}: {f.severity.label} {f.code}: "
                                   f"{f.message}{times}{where}"))
    s = summary(reports, fail_on)
    lines.append(f"{s['files']} files, {s['failed']} failed (fail-on {fail_on.label}): "
                 f"{s['error']} errors, {s['warning']} warnings, {s['info']} infos")
    return "\n".join(lines)


def render_json(reports: list[FileReport], fail_on: Severity) -> str:
    doc = {"tool": "himalaya-cook validate", "fail_on": fail_on.label,
           "summary": summary(reports, fail_on),
           "files": [{"file": r.file, "kind": r.kind,
                      "status": "fail" if r.failing(fail_on) else "pass",
                      "seconds": round(r.seconds, 6),
                      "findings": [f.to_dict() for f in r.findings]} for r in reports]}
    return json.dumps(doc, indent=2, sort_keys=True)


def render_junit(reports: list[FileReport], fail_on: Severity) -> str:
    """One testcase per file; findings at/above fail_on are <failure>s, the rest system-out."""
    s = summary(reports, fail_on)
    suite = ET.Element("testsuite", name="himalaya-cook validate", tests=str(s["files"]),
                       failures=str(s["failed"]), errors="0",
                       time=f"{sum(r.seconds for r in reports):.6f}")
    for r in reports:
        case = ET.SubElement(suite, "testcase", classname=f"himalaya-cook.validate.{r.kind}",
                             name=xml_safe(r.file), time=f"{r.seconds:.6f}")
        for f in r.failing(fail_on):
            fail = ET.SubElement(case, "failure", type=f.code,
                                 message=xml_safe(f"{f.code} at {f.pointer or '/'}: "
                                                  f"{f.message}"))
            fail.text = json.dumps(f.to_dict(), sort_keys=True)  # ASCII: always valid XML
        rest = [f for f in r.findings if f.severity < fail_on]
        if rest:
            ET.SubElement(case, "system-out").text = xml_safe("\n".join(
                f"{f.severity.label} {f.code} at {f.pointer or '/'}: {f.message} (x{f.count})"
                for f in rest))
    root = ET.Element("testsuites", tests=str(s["files"]), failures=str(s["failed"]))
    root.append(suite)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode")


RENDERERS = {"text": render_text, "json": render_json, "junit": render_junit}
