"""Reading and writing the files a user names: regular files only, bounded reads, atomic writes.

Why one module: every path on a command line or in a glTF URI is untrusted. It may name a FIFO
(a blocking open waits forever for a writer), a device (`/dev/zero` never ends), a directory, a
socket or a symlink loop; an output may name one of the run's own inputs. The cooker, the
runtime's scene reader, `validate` and the renderer all go through these helpers, so each of
those cases is refused the same way everywhere, as an `OSError` whose `strerror` says why.

Reads (`open_regular`, `read_regular`):
* The path is `stat`'ed first and refused unless it is a regular file, so no device is ever
  opened (opening some has side effects); the open itself is non-blocking and the descriptor is
  `fstat`'ed again, so a file swapped for a FIFO between the two checks is still refused.
* A read stops at the limit: at most `limit + 1` bytes are read whatever `st_size` says (a file
  may grow while it is read, `/proc` files report 0), and more than `limit` is `FileTooLarge`.

Writes (`write_output`, `write_atomic`):
* A regular file (or a new name) is written atomically: a temporary file in the target folder is
  written and fsync'ed, renamed over the target (atomic on POSIX within one file system), and the
  folder is fsync'ed so the rename survives a crash. The temporary name is short and does not
  grow with the target's (`.hc-PID-XXXXXXXX.tmp`), so every name the file system allows works.
  A failure at any point leaves the previous file (or none) and no temporary behind.
* A character device or a FIFO that already exists is written through, never replaced: `-o
  /dev/null` and `-o /dev/stdout` work, and a FIFO gets the bytes its reader waits for. A FIFO
  is opened non-blocking, so with no reader the write fails at once (`ENXIO`) instead of waiting
  forever. Such a write is not atomic (a device has no "previous file" to keep). Block devices,
  sockets and directories are refused.
* `protect` names the (st_dev, st_ino) identities of the files a run read: an output that is
  one of them (the same name, a hard link, a symlink to it) is refused with `OutputIsInput`
  before anything is written, so a run never destroys its own input.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from collections.abc import Collection, Iterable, Iterator
from pathlib import Path

Chunk = bytes | bytearray | memoryview
FileId = tuple[int, int]
"""(st_dev, st_ino): one file, whatever name or link reaches it."""

DEFAULT_MODE = 0o666
"""Permission bits before the umask, as `open(2)` creates files: outputs are shared artefacts,
while `mkstemp` alone would leave them 0600."""
TEMP_PREFIX, TEMP_SUFFIX = ".hc-", ".tmp"
"""The temporary file of an atomic write: `.hc-` + the writer's pid + `-` + 8 random characters
+ `.tmp`, at most 24 bytes. The pid lets whoever saw that writer die remove what it left."""

_READ_CHUNK = 64 << 20
"""Largest single read past the size `fstat` reported (a growing or size-less file)."""


class NotRegularFile(OSError):
    """A path names something other than a regular file where only one will do."""

    def __init__(self, path: str | os.PathLike[str], mode: int, use: str = "read") -> None:
        self.kind = describe_mode(mode)
        super().__init__(errno.EINVAL, f"{self.kind}, not a regular file: refusing to {use} it",
                         os.fspath(path))


class FileTooLarge(OSError):
    """A file holds more bytes than the caller's limit (only `limit + 1` of them were read)."""

    def __init__(self, path: str | os.PathLike[str], limit: int, size: int | None) -> None:
        self.size = size
        """What `fstat` reported, or None when the reads found more than it said."""
        self.limit = limit
        shown = f"{size} bytes" if size is not None else f"more than {limit} bytes"
        super().__init__(errno.EFBIG, f"file is {shown}, limit {limit}", os.fspath(path))


class OutputError(OSError):
    """An output could not be written, or was refused; `filename` is the output's path.

    Every failure of `check_output`, `write_output` and `write_atomic` is one, so a caller can
    tell "the output failed" from any other `OSError` of its run (a cache, a device, a read).
    """


class OutputIsInput(OutputError):
    """An output path names a file that the same run reads: writing it would destroy the input."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__(errno.EEXIST, "the output is one of this run's input files (same file, "
                         "hard link or symlink): refusing to overwrite an input",
                         os.fspath(path))


def describe_mode(mode: int) -> str:
    """'a FIFO', 'a directory', ... for messages."""
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISREG, "a regular file")):
        if test(mode):
            return name
    return "a special file"


def reason(exc: OSError) -> str:
    """The words of an `OSError` without its repr noise: 'No such file or directory'."""
    return exc.strerror or str(exc)


# --------------------------------------------------------------------------- reading


@contextlib.contextmanager
def open_regular(path: str | os.PathLike[str]) -> Iterator[tuple[int, os.stat_result]]:
    """A blocking read-only descriptor of the regular file at `path`, and its `fstat`.

    Raises `OSError` (`NotRegularFile` for a FIFO, device, directory or socket; `ELOOP` for a
    symlink loop; `ENOENT`, `EACCES`, ...) without ever blocking. The descriptor is closed when
    the block ends.
    """
    before = os.stat(path)
    if not stat.S_ISREG(before.st_mode):
        raise NotRegularFile(path, before.st_mode)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise NotRegularFile(path, st.st_mode)
        os.set_blocking(fd, True)
        yield fd, st
    finally:
        os.close(fd)


def read_regular(path: str | os.PathLike[str], limit: int, *, count: int | None = None,
                 ids: list[FileId] | None = None) -> bytes:
    """The bytes of the regular file at `path`, never more than `limit`.

    With `count`, only the first `count` bytes (or fewer, at the end of the file) are read, and
    the file may be longer; without it the whole file is read and a file over `limit` (by
    `fstat` or by what a read finds) raises `FileTooLarge`. The file's identity is appended to
    `ids` when given (callers keep the files they read, so an output never replaces one).
    """
    with open_regular(path) as (fd, st):
        if ids is not None:
            ids.append((st.st_dev, st.st_ino))
        if count is not None:
            return read_up_to(fd, min(count, limit), st.st_size)
        if st.st_size > limit:
            raise FileTooLarge(path, limit, st.st_size)
        data = read_up_to(fd, limit + 1, st.st_size)
        if len(data) > limit:
            raise FileTooLarge(path, limit, None)
        return data


def read_up_to(fd: int, most: int, expected: int = 0) -> bytes:
    """Read `fd` until end of file or `most` bytes, whichever comes first; `expected` (the size
    `fstat` reported) sizes the first read, so a file of the size it claims takes one `read`
    and no copy, while a file that lies about its size still costs at most `most` bytes."""
    parts: list[bytes] = []
    total = 0
    want = min(most, expected + 1)
    while total < most:
        part = os.read(fd, max(1, min(want, most - total)))
        if not part:
            break
        parts.append(part)
        total += len(part)
        want = min(_READ_CHUNK, max(want, total))
    return parts[0] if len(parts) == 1 else b"".join(parts)


def identities(paths: Iterable[str | os.PathLike[str]]) -> set[FileId]:
    """(st_dev, st_ino) of each path that exists (links followed); the others are skipped."""
    out = set()
    for p in paths:
        try:
            st = os.stat(p)
        except (OSError, ValueError):
            continue
        out.add((st.st_dev, st.st_ino))
    return out


# --------------------------------------------------------------------------- writing


def check_output(path: str | os.PathLike[str], protect: Collection[FileId] = ()) -> bool:
    """Whether `path` can take an output at all, checked before a long run rather than after.

    Returns True for an existing character device or FIFO (written through), False for a new
    name or a regular file (written atomically). Raises `OutputError`: an empty name, a
    directory, a block device or socket, a parent that is not a folder, or (`OutputIsInput`) a
    file in `protect`. Whether the folder is writable is left to the write itself.
    """
    with _as_output_error(path):
        return _check_output(os.fspath(path), protect)


def write_output(path: str | os.PathLike[str], chunks: Chunk | Iterable[Chunk], *,
                 mode: int | None = None, protect: Collection[FileId] = ()) -> None:
    """Write `chunks` to `path`: through to an existing character device or FIFO, otherwise
    atomically (`write_atomic`). Raises `OutputError`; the module docstring lists the cases."""
    if check_output(path, protect):
        with _as_output_error(path):
            _write_through(path, _parts(chunks))
    else:
        write_atomic(path, chunks, mode=mode, protect=protect)


def write_atomic(path: str | os.PathLike[str], chunks: Chunk | Iterable[Chunk], *,
                 mode: int | None = None, protect: Collection[FileId] = ()) -> None:
    """Write `chunks` (one bytes-like or an iterable of them) to the file `path` atomically.

    `mode` is the permission bits before the process umask is applied (default 0o666), so the
    file gets the same permissions a plain `open(path, "wb")` would give it. A target that is
    not a regular file (or a new name) is refused, as is one in `protect` (checked again just
    before the rename, so an input that appeared under the name meanwhile is still kept).
    Raises `OutputError`, leaving the previous file (or none) and no temporary.
    """
    with _as_output_error(path):
        if _check_output(os.fspath(path), protect):
            raise NotRegularFile(path, os.stat(path).st_mode, "replace")
        _replace(Path(path), _parts(chunks), DEFAULT_MODE if mode is None else mode, protect)


@contextlib.contextmanager
def _as_output_error(path: str | os.PathLike[str]) -> Iterator[None]:
    """Any `OSError` of an output step as an `OutputError` naming the output."""
    try:
        yield
    except OutputError:
        raise
    except OSError as exc:
        raise OutputError(exc.errno, reason(exc), os.fspath(path)) from exc


def _check_output(name: str, protect: Collection[FileId]) -> bool:
    if not name:
        raise OSError(errno.ENOENT, "empty output path")
    if name.endswith(os.sep):
        raise IsADirectoryError(errno.EISDIR, "the output path ends in a folder separator")
    try:
        st = os.stat(name)
    except FileNotFoundError:
        _check_parent(Path(name))
        return False
    if (st.st_dev, st.st_ino) in protect:
        raise OutputIsInput(name)
    if stat.S_ISCHR(st.st_mode) or stat.S_ISFIFO(st.st_mode):
        return True
    if not stat.S_ISREG(st.st_mode):
        raise NotRegularFile(name, st.st_mode, "replace")
    return False


def _check_parent(path: Path) -> None:
    """The nearest existing ancestor of a new output must be a folder (mkdir makes the rest)."""
    for parent in path.parents:
        try:
            st = os.stat(parent)
        except FileNotFoundError:
            if os.path.lexists(parent):
                raise FileNotFoundError(errno.ENOENT, f"{parent} is a symlink to nothing, not "
                                        "a folder") from None
            continue
        if not stat.S_ISDIR(st.st_mode):
            raise NotADirectoryError(errno.ENOTDIR, f"{parent} is {describe_mode(st.st_mode)}, "
                                     "not a folder")
        return


def temp_prefix(pid: int | None = None) -> str:
    """The start of the temporary names process `pid` (this one by default) writes."""
    return f"{TEMP_PREFIX}{os.getpid() if pid is None else pid}-"


def remove_temporaries(folder: str | os.PathLike[str], pids: Collection[int]) -> int:
    """Unlink the temporaries that the processes `pids` left in `folder`; the count removed.

    Only for writers the caller knows are dead (a worker pool that broke): a killed process
    cannot remove its own temporary, and a name with a live writer's pid is never touched.
    """
    removed = 0
    for pid in pids:
        for tmp in Path(folder).glob(f"{temp_prefix(pid)}*{TEMP_SUFFIX}"):
            with contextlib.suppress(OSError):
                tmp.unlink()
                removed += 1
    return removed


def _replace(path: Path, parts: Iterable[Chunk], mode: int, protect: Collection[FileId]) -> None:
    """Temporary file, fsync, rename, fsync the folder; the temporary goes on any failure."""
    folder = path.parent
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(), suffix=TEMP_SUFFIX, dir=folder)
    try:
        os.fchmod(fd, mode & ~_umask())
        with os.fdopen(fd, "wb") as f:
            for part in parts:
                f.write(part)
            f.flush()
            os.fsync(f.fileno())
        if protect and identities([path]) & set(protect):
            raise OutputIsInput(path)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(folder)


def _parts(chunks: Chunk | Iterable[Chunk]) -> Iterable[Chunk]:
    return [chunks] if isinstance(chunks, bytes | bytearray | memoryview) else chunks


def _write_through(path: str | os.PathLike[str], parts: Iterable[Chunk]) -> None:
    """Write into an existing character device or FIFO, without creating or truncating."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        if exc.errno == errno.ENXIO:
            raise OSError(errno.ENXIO, "no process is reading this FIFO") from None
        raise
    try:
        st = os.fstat(fd)
        if not (stat.S_ISCHR(st.st_mode) or stat.S_ISFIFO(st.st_mode)):
            raise NotRegularFile(path, st.st_mode, "write through")  # swapped since the check
        os.set_blocking(fd, True)
        for part in parts:
            view = memoryview(part).cast("B")
            while view:
                view = view[os.write(fd, view):]
    finally:
        os.close(fd)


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
