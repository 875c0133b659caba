"""Coded errors for bad input: every refusal names the file, the glTF object and the reason.

Codes are stable strings (documented in README.md): build pipelines match on them, so a code is
never renamed once released. The CLI maps `CookError` to exit code 1 (invalid input).
"""

from __future__ import annotations

import enum

from runtime.files import OutputIsInput, reason


class Code(str, enum.Enum):
    """Stable error codes of the cooker."""

    IO_ERROR = "E_IO"  # a file could not be read, or an output could not be written
    JSON_INVALID = "E_JSON"  # not UTF-8 JSON, or not a glTF object
    GLB_INVALID = "E_GLB"  # bad GLB header or chunk layout
    ASSET_VERSION = "E_VERSION"  # asset.version is not 2.x
    SCHEMA = "E_SCHEMA"  # a property has the wrong type or an impossible value
    REFERENCE = "E_REFERENCE"  # an index names an object that does not exist
    URI_ESCAPE = "E_URI_ESCAPE"  # a URI leaves the asset's folder (absolute, '..', symlink)
    URI_UNSUPPORTED = "E_URI"  # a URI scheme or data URI the cooker cannot read
    BUFFER_BOUNDS = "E_BUFFER_BOUNDS"  # a buffer view or accessor reaches past its storage
    ACCESSOR = "E_ACCESSOR"  # accessor type/componentType not allowed for its use
    COUNT_MISMATCH = "E_COUNT_MISMATCH"  # attribute counts disagree with POSITION's
    INDEX_RANGE = "E_INDEX_RANGE"  # an index is >= the vertex count
    PRIMITIVE_RESTART = "E_PRIMITIVE_RESTART"  # an index equals the component type's maximum
    NON_FINITE = "E_NON_FINITE"  # NaN or Inf in positions, normals, UVs, tangents or transforms
    NODE_GRAPH = "E_NODE_GRAPH"  # node cycle, or a node with several parents
    UNSUPPORTED_EXTENSION = "E_UNSUPPORTED_EXTENSION"  # extensionsRequired names one we lack
    LIMIT = "E_LIMIT"  # a declared size exceeds the configured limit
    MESHOPT = "E_MESHOPT"  # a meshopt-compressed buffer view: bad layout, or a corrupt stream
    DRACO = "E_DRACO"  # a Draco-compressed primitive: corrupt, or not what its accessors declare
    OUTPUT_IS_INPUT = "E_OUTPUT_IS_INPUT"  # the output names a file the run reads
    LEVEL_SYNTAX = "E_LEVEL_SYNTAX"  # a level file is not valid TOML (or JSON for .json)
    LEVEL_SCHEMA = "E_LEVEL_SCHEMA"  # a level entry has the wrong type, or a missing/unknown key
    LEVEL_ASSET = "E_LEVEL_ASSET"  # a placement names an asset the level does not define
    LEVEL_TRANSFORM = "E_LEVEL_TRANSFORM"  # a placement transform: NaN, singular, not affine
    LEVEL_CYCLE = "E_LEVEL_CYCLE"  # a level includes itself, directly or through others


class CookError(Exception):
    """Invalid input: the cook stops and writes nothing."""

    def __init__(self, code: Code, file: str, pointer: str, reason: str) -> None:
        self.code = code
        self.file = file
        self.pointer = pointer
        self.reason = reason
        super().__init__(f"{file}: {code.value} at {pointer or '/'}: {reason}")

    def to_dict(self) -> dict[str, str]:
        return {"code": self.code.value, "file": self.file, "pointer": self.pointer or "/",
                "reason": self.reason}


def output_error(path: str, exc: OSError) -> CookError:
    """An output that cannot be written, as a coded error: the file is the output, there is no
    glTF object, and the reason is the system's (E_OUTPUT_IS_INPUT for one of the run's own
    inputs, E_IO for everything else: a missing or read-only folder, a full disk, a directory)."""
    code = Code.OUTPUT_IS_INPUT if isinstance(exc, OutputIsInput) else Code.IO_ERROR
    return CookError(code, path, "", f"cannot write the output: {reason(exc)}")
