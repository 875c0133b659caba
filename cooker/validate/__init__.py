"""`himalaya-cook validate`: stable, machine-readable verdicts on glTF sources and .hscene files.

The package reads as the run does: `config` (what to check and what fails), `discovery` (which
files, of which kind), `sources` and `geometry` (glTF through the cooker's own stages, plus what
the cook repairs or tolerates), `scenes` (cooked files through `runtime.checks`, plus bounds),
`reports` (text, JSON, JUnit). Codes and aggregation are `cooker.findings`'.

Invariants:
* One bad primitive does not hide the next: primitives are read one by one, each error recorded.
* Findings are aggregated per code and pointer; element-level checks are vectorized.
* `validate_file` never raises for bad input (an unexpected cooker exception is E_INTERNAL).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from .config import ConfigError, ValidateConfig, load_config, make_config
from .discovery import SCENE_SUFFIXES, SOURCE_SUFFIXES, collect_files, is_scene_file
from .reports import (
    RENDERERS,
    FileReport,
    exit_code,
    render_json,
    render_junit,
    render_text,
    summary,
)
from .scenes import validate_scene
from .sources import validate_source

__all__ = [
    "RENDERERS", "SCENE_SUFFIXES", "SOURCE_SUFFIXES", "ConfigError", "FileReport",
    "ValidateConfig", "collect_files", "exit_code", "is_scene_file", "load_config",
    "make_config", "render_json", "render_junit", "render_text", "summary", "validate_file",
    "validate_paths", "validate_scene", "validate_source",
]


def validate_file(path: str | os.PathLike[str], config: ValidateConfig | None = None
                  ) -> FileReport:
    """One file's findings (minus ignored codes), as a source or a scene by its kind."""
    config = config or ValidateConfig()
    path = Path(path)
    t0 = time.perf_counter()
    scene = is_scene_file(path)
    out = validate_scene(path, config) if scene else validate_source(path, config)
    findings = [f for f in out.items() if f.code not in config.ignore]
    return FileReport(str(path), "scene" if scene else "source", findings,
                      time.perf_counter() - t0, tuple(out.inputs))


def validate_paths(paths: list[str | os.PathLike[str]], config: ValidateConfig | None = None
                   ) -> list[FileReport]:
    return [validate_file(p, config) for p in collect_files(paths)]
