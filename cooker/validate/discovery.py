"""Which files a validation run covers, and whether each is a glTF source or a cooked scene."""

from __future__ import annotations

import os
from pathlib import Path

from runtime import format as fmt

from .config import ConfigError

SOURCE_SUFFIXES = (".gltf", ".glb")
SCENE_SUFFIXES = (fmt.FILE_EXTENSION,)


def collect_files(paths: list[str | os.PathLike[str]]) -> list[Path]:
    """Files named directly, plus *.gltf/*.glb/*.hscene under folders (sorted, no symlinked
    folders followed: a link loop cannot make the walk endless)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = []
            for root, dirs, files in os.walk(p, followlinks=False):
                dirs.sort()
                found += [Path(root) / f for f in files
                          if f.lower().endswith(SOURCE_SUFFIXES + SCENE_SUFFIXES)]
            out += sorted(found)
        elif p.exists():
            out.append(p)
        else:
            raise ConfigError(f"{p}: no such file or folder")
    return out


def is_scene_file(path: Path) -> bool:
    """By suffix, else by the magic bytes: a cooked file keeps its kind whatever its name."""
    if path.suffix.lower() in SCENE_SUFFIXES:
        return True
    if path.suffix.lower() in SOURCE_SUFFIXES:
        return False
    try:
        with path.open("rb") as f:
            return f.read(len(fmt.MAGIC)) == fmt.MAGIC
    except OSError:
        return False
