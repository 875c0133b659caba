"""Validation findings: stable codes, severities, locations, aggregated so output stays small.

Why a module of its own: the code registry is the contract with build pipelines (they match on
codes, `--ignore` takes them, `docs/VALIDATION.md` documents each one and a test keeps the three
in step). Every `cooker.errors.Code` is also a validation code, always an error: whatever the
cooker refuses, `validate` reports under the same name; likewise every `runtime.checks.SceneCode`
is the code of a cooked file the runtime refuses.

Invariants:
* One finding per (file, code, pointer): repeats at the same place (a million bad normals in one
  accessor) add to `count` and keep only the first `max_locations` locations.
* A finding's `pointer` is a JSON pointer into the glTF (or a section path of an .hscene); a
  location may extend it with `/<element>` to name one element of the decoded accessor.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from runtime.checks import SceneCode

from .errors import Code, CookError


class Severity(enum.IntEnum):
    """Ordered so that `--fail-on warning` means `severity >= WARNING`."""

    INFO = 0
    WARNING = 1
    ERROR = 2

    @property
    def label(self) -> str:
        return self.name.lower()

    @classmethod
    def parse(cls, text: str) -> Severity:
        try:
            return cls[text.strip().upper()]
        except KeyError:
            raise ValueError(f"unknown severity {text!r} (error, warning, info)") from None


_E, _W, _I = Severity.ERROR, Severity.WARNING, Severity.INFO

CODES: dict[str, tuple[Severity, str]] = {
    **{c.value: (_E, "refused by the cooker: " + c.name.lower().replace("_", " "))
       for c in Code},
    # Source checks beyond what the cooker refuses.
    "E_INTERNAL": (_E, "the cooker failed with an unexpected exception (a cooker bug)"),
    "E_MIN_MAX": (_E, "an accessor's declared min/max differ from its data (invalid glTF)"),
    "W_NON_UNIT_NORMAL": (_W, "NORMAL vectors whose length is not 1 (the cooker renormalises)"),
    "W_TANGENT_W": (_W, "TANGENT.w not exactly +1 or -1 (the cooker snaps it to its sign)"),
    "W_DEGENERATE_INDEX": (_W, "triangles that repeat a vertex index (the cooker drops them)"),
    "W_ZERO_AREA": (_W, "triangles with distinct indices but zero area (kept, wasted in BVHs)"),
    "W_INCOMPLETE_TRIANGLE": (_W, "index count leaves trailing indices that form no triangle"),
    "W_NON_TRIANGLES": (_W, "point or line primitives (the cooker skips them)"),
    "W_NO_POSITION": (_W, "a primitive without POSITION (the cooker skips it)"),
    "W_NO_SCENE": (_W, "no scene: every mesh is cooked with zero instances"),
    "W_EXTENSION_IGNORED": (_W, "extensionsUsed names an extension the cooker does not read"),
    "W_MIXED_DOUBLE_SIDED": (_W, "a mesh (BLAS group) mixes single- and double-sided materials"),
    "W_EMPTY_GROUP": (_W, "a mesh with no triangles left: it gets no BLAS and is not traced"),
    "W_SKIN_BIND_POSE": (_W, "a placed mesh is skinned: the cooker cooks it in its bind pose"),
    "W_TEXTURE_TRANSFORM_UNBAKED": (_W, "a material's textures on one UV set carry different "
                                    "KHR_texture_transforms: the UVs stay as stored, tangents "
                                    "follow the normal texture's"),
    "I_FLAT_NORMALS": (_I, "a triangle primitive without NORMAL: flat normals will be generated"),
    "I_UNUSED_MESH": (_I, "a mesh that no node of the default scene places (not cooked)"),
    "I_UNUSED_ACCESSOR": (_I, "an accessor that nothing references"),
    "I_MIRRORED_INSTANCE": (_I, "placements with a negative determinant (TLAS flips facing)"),
    # Cooked-file checks: the refusals of runtime.checks, then the bounds only validate checks.
    SceneCode.MAGIC.value: (_E, "not an .hscene file (bad magic)"),
    SceneCode.VERSION.value: (_E, "an .hscene format version this runtime does not read"),
    SceneCode.STRUCTURE.value: (_E, "header, section table, sizes, alignment or padding invalid"),
    SceneCode.CHECKSUM.value: (_E, "a header or section CRC-32 does not match"),
    SceneCode.RANGE.value: (_E, "a cross-reference (index, mesh, group, material) out of range"),
    SceneCode.CUSTOM_INDEX.value: (_E, "a TLAS custom index outside or inconsistent with "
                                   "geometries"),
    SceneCode.FLAGS.value: (_E, "unknown header, geometry or TLAS instance flag bits"),
    SceneCode.METADATA.value: (_E, "the metadata section is not a UTF-8 JSON object"),
    SceneCode.CHANGED.value: (_E, "the file changed after it was opened (rewritten in place)"),
    "E_HSCENE_AABB": (_E, "a mesh or instance AABB does not contain its vertices"),
}


def severity_of(code: str) -> Severity:
    return CODES[code][0]


@dataclass
class Finding:
    code: str
    severity: Severity
    file: str
    pointer: str
    message: str
    count: int = 1
    locations: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, object]:
        return {"code": self.code, "severity": self.severity.label, "file": self.file,
                "pointer": self.pointer or "/", "message": self.message, "count": self.count,
                "locations": list(self.locations)}


class Findings:
    """Aggregating collector for one file."""

    def __init__(self, file: str, max_locations: int = 5) -> None:
        self.file = file
        self.max_locations = max_locations
        self._by_key: dict[tuple[str, str], Finding] = {}
        self.inputs: list[tuple[int, int]] = []
        """(st_dev, st_ino) of the files read for these findings (an asset and its buffers): a
        report written with `-o` must not replace one."""

    def add(self, code: str, pointer: str, message: str, *, count: int | None = None,
            locations: list[str] | tuple[str, ...] = ()) -> None:
        """Record `count` occurrences (default: len(locations), at least 1) of `code`."""
        n = count if count is not None else max(len(locations), 1)
        key = (code, pointer)
        f = self._by_key.get(key)
        if f is None:
            f = Finding(code, severity_of(code), self.file, pointer, message, 0, [])
            self._by_key[key] = f
        f.count += n
        room = self.max_locations - len(f.locations)
        if room > 0:
            f.locations.extend(list(locations)[:room])

    def add_error(self, exc: CookError) -> None:
        self.add(exc.code.value, exc.pointer or "", exc.reason)

    def has_errors(self) -> bool:
        return any(f.severity == Severity.ERROR for f in self._by_key.values())

    def items(self) -> list[Finding]:
        """Most severe first, then by code and pointer: stable output for diffs in CI logs."""
        return sorted(self._by_key.values(), key=lambda f: (-f.severity, f.code, f.pointer))


def first_locations(mask: np.ndarray, prefix: str, k: int) -> list[str]:
    """Locations of the first `k` flagged elements: `prefix/<element index>`."""
    return [f"{prefix}/{int(i)}" for i in np.flatnonzero(mask)[:k]]
