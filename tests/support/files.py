"""Hostile file-system entries and a CLI runner that cannot hang a test run.

Why here: the tests of reads (inputs that are not regular files) and of writes (outputs that
alias inputs or name special files) build the same entries and run the same subprocess, with a
timeout, so that a regression to a blocking open fails in seconds instead of stalling `make test`.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

from runtime.files import TEMP_PREFIX, TEMP_SUFFIX

from .paths import REPO_ROOT

CLI_TIMEOUT_S = 20


def _fifo(path: Path) -> None:
    os.mkfifo(path)


def _dev_null(path: Path) -> None:
    path.symlink_to("/dev/null")


def _dev_zero(path: Path) -> None:
    path.symlink_to("/dev/zero")


def _loop(path: Path) -> None:
    other = path.with_name(path.name + ".other")
    path.symlink_to(other.name)
    other.symlink_to(path.name)


def _directory(path: Path) -> None:
    path.mkdir()


def _socket(path: Path) -> None:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(path))
    s.close()  # the socket file stays; connecting to it is refused


def _dangling(path: Path) -> None:
    path.symlink_to(path.name + ".missing")


SPECIAL_ENTRIES: dict[str, Callable[[Path], None]] = {
    "fifo": _fifo, "dev_null": _dev_null, "dev_zero": _dev_zero, "symlink_loop": _loop,
    "directory": _directory, "socket": _socket, "dangling_symlink": _dangling,
}
"""Makers of entries that are not a readable regular file, by name (pytest ids). Each makes the
entry at the path it is given (a symlink's target beside it)."""


def leftover_temporaries(folder: Path) -> list[Path]:
    """Temporary files of `runtime.files.write_atomic` under `folder` (none after any write)."""
    return sorted(folder.rglob(f"{TEMP_PREFIX}*{TEMP_SUFFIX}"))


def run_cli(*args: str | os.PathLike[str], timeout: float = CLI_TIMEOUT_S
            ) -> subprocess.CompletedProcess[str]:
    """`himalaya-cook ARGS` in a fresh interpreter; raises `subprocess.TimeoutExpired` (a failed
    test, not a hung run) when it takes longer than `timeout` seconds."""
    return subprocess.run([sys.executable, "-m", "cooker.cli", *map(os.fspath, args)],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL, check=False)


def run_python(code: str, *args: str | os.PathLike[str], timeout: float = CLI_TIMEOUT_S
               ) -> subprocess.CompletedProcess[str]:
    """`python -c CODE ARGS` from the repository root, with the same timeout as `run_cli`."""
    return subprocess.run([sys.executable, "-c", code, *map(os.fspath, args)], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL, check=False)


@contextlib.contextmanager
def fifo_reader(path: Path) -> Iterator[Callable[[], bytes]]:
    """A FIFO at `path` with a reader already attached (opened non-blocking, so this never
    waits); yields a function that drains what was written so far."""
    os.mkfifo(path)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    got = bytearray()

    def drain() -> bytes:
        while True:
            try:
                part = os.read(fd, 1 << 16)
            except BlockingIOError:
                break
            if not part:
                break
            got.extend(part)
        return bytes(got)

    try:
        yield drain
    finally:
        os.close(fd)
