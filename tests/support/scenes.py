"""Cooked-scene helpers: editable tables of a file, seed scenes, and the three readers' verdicts.

Why here: the cooked-file tests and the structure-aware `.hscene` fuzzer (`scene_fuzz`) both
rewrite tables behind valid CRCs and then ask the same question of every reader: do
`runtime.open`, `himalaya-cook validate` and `himalaya-cook inspect` agree on accepting or on
refusing the file, and with the same `E_HSCENE_*` code?
"""

from __future__ import annotations

import contextlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime import format as fmt
from runtime import synthetic as syn
from runtime.checks import SceneFormatError
from runtime.container import encode_metadata, pack, unpack
from runtime.scene import open as open_scene

Tables = dict[fmt.SectionKind, np.ndarray]

COOKER_LIKE_METADATA = {
    "source": "synthetic.gltf",
    "cooker": {"name": "himalaya-cook", "version": "0"},
    "options": {"order": "source", "tangents": "auto", "tangent_method": "mikktspace"},
    "stats": {"ingest": {"skipped_primitives": 0}, "compile": {"tlas_duplicates_dropped": 1},
              "weld": {"dropped_degenerate_triangles": 2},
              "vertices": {"flat_normal_primitives": 0},
              "prepare": {"atlases": {"0": {"width": 8, "height": 8, "charts": 1,
                                            "utilisation": 0.5}}}},
    "primitives": [{"mesh": 0, "primitive": 0, "tangents": "source"}],
    "warnings": ["a warning"],
}
"""Metadata holding every key of `runtime.checks.METADATA_KEYS`, with the cooker's types."""


def tables_of(data: bytes) -> tuple[Tables, int, bytes]:
    """(writable copies of every section, header flags, input hash) of a scene's bytes."""
    header, _, views = unpack("<scene>", data)
    return ({k: v.copy() for k, v in views.items()}, int(header["flags"]),
            bytes(header["input_hash"]))


def synthetic_tables() -> Tables:
    """A small valid scene with every kind of row: two groups (one of two primitives), a
    degenerate primitive, a mirrored and a translated placement, two materials."""
    quad = syn.Primitive(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32),
                         np.array([[0, 1, 2], [0, 2, 3]], np.uint32))
    tri = syn.Primitive(np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1]], np.float32),
                        np.array([[0, 1, 2]], np.uint32), material=1, opaque=False)
    empty = syn.Primitive(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32))
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    shifted = np.eye(4)
    shifted[:3, 3] = (5, 0, 0)
    tables = syn.scene_tables([[quad, tri], [empty], [quad]],
                              [syn.Placement(0), syn.Placement(0, mirror),
                               syn.Placement(2, shifted)], material_count=2)
    tables[fmt.SectionKind.METADATA] = encode_metadata(COOKER_LIKE_METADATA)
    return tables


def scene_bytes(tables: Tables, flags: int = 0, input_hash: bytes = bytes(32)) -> bytes:
    """The container around `tables` with every CRC right, whatever the tables hold."""
    return pack(tables, flags=flags, input_hash=input_hash)


@dataclass(frozen=True)
class Verdicts:
    """What each reader said of one file: None for acceptance, else the E_HSCENE_* code."""

    open: str | None
    validate: frozenset[str]  # every finding code validate reported
    inspect_exit: int
    inspect_stderr: str

    def disagreement(self) -> str | None:
        """Why the readers disagree, or None: open's refusal code must be validate's only
        finding and appear in inspect's error (exit 1); an accepted file must inspect (exit
        0) and validate without a refusal code (E_HSCENE_AABB is validate's deeper check)."""
        if self.open is not None:
            if self.validate != {self.open}:
                return f"open refused with {self.open}, validate found {sorted(self.validate)}"
            if self.inspect_exit != 1 or self.open not in self.inspect_stderr:
                return (f"open refused with {self.open}, inspect exited {self.inspect_exit}: "
                        f"{self.inspect_stderr.strip()[-300:]}")
            return None
        if self.inspect_exit != 0:
            return f"open accepted, inspect exited {self.inspect_exit}: {self.inspect_stderr}"
        if self.validate - {"E_HSCENE_AABB"}:
            return f"open accepted, validate found {sorted(self.validate)}"
        return None


def verdicts(path: Path) -> Verdicts:
    """Run `runtime.open`, `validate_file` and `inspect` (in-process, through the CLI's `main`
    and its exit-code mapping) on `path`. Any exception but `SceneFormatError` propagates."""
    from cooker.cli import main
    from cooker.validate import validate_file

    try:
        with open_scene(path):
            opened = None
    except SceneFormatError as exc:
        opened = exc.code.value
    found = frozenset(f.code for f in validate_file(path).findings)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["inspect", "--json", str(path)])
    if rc == 0:
        json.loads(out.getvalue())  # the summary is one JSON object
    return Verdicts(opened, found, rc, err.getvalue())
