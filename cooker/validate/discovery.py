"""Which files a validation run covers, and whether each is a glTF source or a cooked scene.

Discovery never blocks and never reads without a bound: a FIFO, a device, a socket or a symlink
loop that a folder holds under an asset's name is still listed, so that validating it reports
it (E_IO from the reader, which refuses anything but a regular file) instead of hanging the run
or dropping it silently.
"""

from __future__ import annotations

import os
from pathlib import Path

from runtime import format as fmt
from runtime.files import read_regular

from .config import ConfigError

SOURCE_SUFFIXES = (".gltf", ".glb")
SCENE_SUFFIXES = (fmt.FILE_EXTENSION,)


def collect_files(paths: list[str | os.PathLike[str]]) -> list[Path]:
    """Files named directly, plus *.gltf/*.glb/*.hscene under folders (sorted, no symlinked
    folders followed: a link loop cannot make the walk endless). A named symlink that leads
    nowhere (dangling, or a loop) is a file to report, not a missing path."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = []
            for root, dirs, files in os.walk(p, followlinks=False):
                dirs.sort()
                found += [Path(root) / f for f in files
                          if f.lower().endswith(SOURCE_SUFFIXES + SCENE_SUFFIXES)]
            out += sorted(found)
        elif p.exists() or p.is_symlink():
            out.append(p)
        else:
            raise ConfigError(f"{p}: no such file or folder")
    return out


def is_scene_file(path: Path) -> bool:
    """By suffix, else by the magic bytes: a cooked file keeps its kind whatever its name.

    Only a regular file's first bytes are read; anything else is taken for a source, whose
    reader then reports why it cannot be read."""
    if path.suffix.lower() in SCENE_SUFFIXES:
        return True
    if path.suffix.lower() in SOURCE_SUFFIXES:
        return False
    try:
        return read_regular(path, len(fmt.MAGIC), count=len(fmt.MAGIC)) == fmt.MAGIC
    except OSError:
        return False
