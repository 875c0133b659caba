"""Write a file so that readers see the old file or the whole new one, never a torn one.

The one atomic-write helper: cooked scenes, rendered images and caches all go through it. A
temporary file in the target folder is written and fsync'ed, renamed over the target (atomic on
POSIX within one file system) and the folder is fsync'ed so the rename itself survives a crash.
A failure at any point leaves the previous file (or none) and no temporary behind.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

Chunk = bytes | bytearray | memoryview

DEFAULT_MODE = 0o666
"""Permission bits before the umask, as `open(2)` creates files: outputs are shared artefacts,
while `mkstemp` alone would leave them 0600."""


def write_atomic(path: str | os.PathLike[str], chunks: Chunk | Iterable[Chunk], *,
                 mode: int | None = None) -> None:
    """Write `chunks` (one bytes-like or an iterable of them) to `path` atomically.

    `mode` is the permission bits before the process umask is applied (default 0o666), so the
    file gets the same permissions a plain `open(path, "wb")` would give it.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    parts = [chunks] if isinstance(chunks, bytes | bytearray | memoryview) else chunks
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        os.fchmod(fd, (DEFAULT_MODE if mode is None else mode) & ~_umask())
        with os.fdopen(fd, "wb") as f:
            for part in parts:
                f.write(part)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(folder)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    """Persist the rename; a file system that cannot fsync a folder has nothing to persist."""
    try:
        dfd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)
