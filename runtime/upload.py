"""Upload: a scene's section bytes into private tables and device buffers, checked as copied.

Why the checks run on the copy: a scene from `runtime.open` is a shared, read-only mapping. A
non-renaming writer (`cp other.hscene scene.hscene`, an editor saving in place) changes the bytes
it shows after `runtime.open` checked them, so a loader that trusted that check and copied out
of the mapping (or out of the file) could hand an out-of-range index to a BLAS build: a crash,
not an exception. So nothing is trusted: every byte a build or a shader follows is checked as
it is copied, in memory that only this process writes.

* The tables a build or a shader follows (meshes, groups, geometries, TLAS instances,
  materials) are read into private arrays and checked there with `runtime.checks.check_tables`
  (``elements=False``); the build uses only those copies.
* Vertices and indices are checked chunk by chunk (`check_vertex_span`, `check_index_span`)
  on the worker threads, after the chunk is read and before the build can see it: in place
  where the destination is host-cached memory (lavapipe), else in a per-thread bounce buffer
  that stays in cache, then copied on (reading back write-combined device memory crawls).
* Where `runtime.open` verified the section CRCs, each copied section's CRC-32 (per chunk,
  combined) must equal the one in the private copy of the section table it checked.
* The descriptor `runtime.open` kept is the inode it checked: a file renamed over the name
  later changes nothing; an in-place change of its size or timestamps after the open is
  `E_HSCENE_CHANGED` (after the content checks, which name what is wrong when they can), and a
  file that became shorter than its section table says is `E_HSCENE_CHANGED` too.
* A section whose Scene attribute a caller replaced (or a scene built without `runtime.open`)
  is copied from the array, with the same checks and no CRC.

Why threads: one thread copying 170 MB out of a file ran at 2.8-3.2 GiB/s on an H100 machine
(50 ms against a 5 ms BLAS build). `os.preadv`, numpy's copies and reductions and `zlib.crc32`
release the GIL, so the workers overlap each other and the main thread's BLAS setup.

Invariants:

* When `Uploader.wait` returns or raises, no task of that group is running; after
  `Uploader.close` no task at all is: a buffer a worker writes is freed only after one of them.
* A buffer the host fills is host-visible device-local memory where the device has it; else the
  host fills a staging buffer and one submission copies it into device-local memory.
"""

from __future__ import annotations

import errno
import os
import threading
import time
import zlib
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_all
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from . import format as fmt
from . import vk
from .checks import (
    SceneCode,
    SceneFormatError,
    check_index_span,
    check_tables,
    check_tlas_span,
    check_vertex_span,
)
from .resources import Buffer
from .staging import DmaTarget, StagingRing

if TYPE_CHECKING:
    from .device import Device

UPLOAD_CHUNK = 8 << 20
"""Bytes per worker task: large enough that a task's overhead costs nothing, small enough that
every worker gets several tasks of a 100 MiB section."""
STEP = 1 << 20
"""Bytes read, checked and CRC'd at a time inside a task: they stay in cache between the read,
the checks and the copy on."""

INPUT_USAGE = (vk.VK_BUFFER_USAGE_SHADER_DEVICE_ADDRESS_BIT
               | vk.VK_BUFFER_USAGE_ACCELERATION_STRUCTURE_BUILD_INPUT_READ_ONLY_BIT_KHR
               | vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT)
"""Usage of every buffer a build reads (vertices, indices, TLAS instances)."""

K = fmt.SectionKind
TABLE_SECTIONS = (K.MESHES, K.GROUPS, K.GEOMETRIES, K.TLAS_INSTANCES, K.MATERIALS)
"""The small tables a build or a shader follows: read into private arrays, checked there."""

Check = Callable[[np.ndarray, int], None]
"""A chunk check: (the chunk's bytes as uint8, its byte offset in the section)."""


@dataclass
class Tables:
    """Private, checked copies of the tables a load follows, and the counts of the rest."""

    path: str
    meshes: np.ndarray
    groups: np.ndarray
    geometries: np.ndarray
    tlas_instances: np.ndarray
    materials: np.ndarray
    vertex_count: int
    index_count: int


# --- the source of a scene's bytes ------------------------------------------------------------

class Source:
    """Where a load takes each section's bytes from: the file `runtime.open` checked (through a
    duplicate of the descriptor it kept) for each section whose Scene attribute is still the
    view it checked, else the scene's array."""

    def __init__(self, scene: Any) -> None:
        self.scene = scene
        self.path = str(getattr(scene, "path", "<scene>"))
        fileno = getattr(scene, "fileno", None)
        fd = fileno() if callable(fileno) else None
        self.fd: int | None = os.dup(fd) if fd is not None else None
        self.from_file: set[fmt.SectionKind] = set()
        self.from_arrays: set[fmt.SectionKind] = set()
        self.expected_crc: dict[fmt.SectionKind, int] = {}
        identity = getattr(scene, "identity", None)
        if self.fd is not None and identity is not None \
                and os.fstat(self.fd).st_size != identity.size:
            # A size that moved is proof of a rewrite: no read of the old layout is worth it.
            self.close()
            raise SceneFormatError(self.path, scene.changed_since_open()
                                   or "the file changed size after runtime.open",
                                   SceneCode.CHANGED)

    @property
    def kind(self) -> str:
        """"file", "arrays" or "mixed": where the sections read so far came from."""
        if self.from_file and self.from_arrays:
            return "mixed"
        return "file" if self.from_file else "arrays"

    @property
    def checksums(self) -> str:
        """"verified" where every section read came from the file with a CRC to match."""
        return "verified" if self.from_file and not self.from_arrays and set(
            self.expected_crc) >= self.from_file else "not verified"

    def count(self, kind: fmt.SectionKind) -> int:
        """Elements of section `kind` as the load will read them."""
        entry = self._file_entry(kind)
        if entry is not None:
            return entry[1] // fmt.SECTION_DTYPES[kind].itemsize
        return len(getattr(self.scene, fmt.SECTION_ATTRIBUTES[kind]))

    def queue(self, uploader: Uploader, group: str, kind: fmt.SectionKind,
              dst: np.ndarray | DmaTarget, check: Check | None, direct: bool,
              defer: bool = False) -> None:
        """Queue the copy of section `kind` into the uint8 array `dst` (its exact size), each
        chunk checked by `check` where the bytes land (`direct`: `dst` is host-cached memory,
        else in a bounce buffer first) before it is copied on."""
        entry = self._file_entry(kind)
        itemsize = fmt.SECTION_DTYPES[kind].itemsize
        if entry is not None:
            offset, nbytes, crc = entry
            if nbytes != len(dst):
                raise RuntimeError(f"section {kind.name}: {nbytes} bytes for a {len(dst)}-byte "
                                   "buffer")
            self.from_file.add(kind)
            if crc is not None:
                self.expected_crc[kind] = crc
            read = _file_reader(self.fd, offset, self.path)  # type: ignore[arg-type]
        else:
            view = getattr(self.scene, fmt.SECTION_ATTRIBUTES[kind])
            src = np.ascontiguousarray(view, dtype=fmt.SECTION_DTYPES[kind]).reshape(-1)
            if src.nbytes != len(dst):
                raise RuntimeError(f"section {kind.name}: {src.nbytes} bytes for a "
                                   f"{len(dst)}-byte buffer")
            self.from_arrays.add(kind)
            read = _array_reader(src.view(np.uint8))
        uploader.transfer(group, kind, read, dst, check, direct, itemsize,
                          crc=kind in self.expected_crc and entry is not None, defer=defer)

    def verify(self, kind: fmt.SectionKind, crc: int | None) -> None:
        """Refuse section `kind` if its copy's CRC-32 is not the one `runtime.open` verified."""
        want = self.expected_crc.get(kind)
        if want is not None and (crc or 0) != want:  # None: an empty section, CRC 0
            raise SceneFormatError(self.path, f"section {kind.name}: checksum mismatch in the "
                                   "bytes read for upload (the file changed after "
                                   "runtime.open)", SceneCode.CHECKSUM)

    def check_unchanged(self) -> None:
        """Refuse a file whose size or timestamps moved since `runtime.open` (where any section
        was read from it): the bytes read may be a mix of two versions."""
        changed = getattr(self.scene, "changed_since_open", None)
        reason = changed() if self.from_file and callable(changed) else None
        if reason:
            raise SceneFormatError(self.path, reason, SceneCode.CHANGED)

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def _file_entry(self, kind: fmt.SectionKind) -> tuple[int, int, int | None] | None:
        if self.fd is None:
            return None
        file_section = getattr(self.scene, "file_section", None)
        return file_section(kind) if callable(file_section) else None


def read_tables(source: Source, uploader: Uploader,
                host_table: Callable[[int], np.ndarray] | None = None) -> Tables:
    """The tables a build or a shader follows, read into private memory and checked there:
    the small ones first, with `check_tables` (``elements=False``: vertices and indices are
    checked as they are copied); then the TLAS instances, which may be tens of MiB, on the
    workers, each chunk checked against the groups as it lands (`check_tlas_span`); then the
    CRCs.

    `host_table(nbytes)`, where given, is the private host memory (a uint8 array) the TLAS
    instances are read into: a buffer that the device copies from or reads itself
    (`tlas_table_memory`), so the table is checked, patched and uploaded where it landed.

    The instance table (culling's, never a GPU's) is not read: `runtime.open` checked it.
    """
    arrays: dict[fmt.SectionKind, np.ndarray] = {}
    for kind in TABLE_SECTIONS:
        if kind != K.TLAS_INSTANCES:
            arrays[kind] = np.empty(source.count(kind), fmt.SECTION_DTYPES[kind])
            source.queue(uploader, "tables", kind, arrays[kind].view(np.uint8), None, True)
    crcs = uploader.wait("tables").crcs
    nv, ni = source.count(K.VERTICES), source.count(K.INDICES)
    views = dict(arrays)
    # Counts only: with elements=False check_tables reads no vertex, index or instance value,
    # and the TLAS instances are checked below, chunk by chunk.
    views[K.VERTICES] = np.broadcast_to(np.zeros((), fmt.VERTEX_DTYPE), (nv,))
    views[K.INDICES] = np.broadcast_to(np.zeros((), fmt.INDEX_DTYPE), (ni,))
    views[K.INSTANCES] = np.zeros(0, fmt.INSTANCE_DTYPE)
    views[K.TLAS_INSTANCES] = np.zeros(0, fmt.TLAS_INSTANCE_DTYPE)
    check_tables(views, source.path, elements=False)

    dtype = fmt.TLAS_INSTANCE_DTYPE
    nbytes = source.count(K.TLAS_INSTANCES) * dtype.itemsize
    tlas = (host_table(nbytes) if host_table is not None else np.empty(nbytes, np.uint8))
    groups, path = arrays[K.GROUPS], source.path

    def check_tlas(chunk: np.ndarray, at: int) -> None:
        check_tlas_span(groups, chunk.view(dtype), at // dtype.itemsize, path)

    source.queue(uploader, "tlas", K.TLAS_INSTANCES, tlas, check_tlas, True)
    crcs.update(uploader.wait("tlas").crcs)
    arrays[K.TLAS_INSTANCES] = tlas.view(dtype)
    for kind in TABLE_SECTIONS:
        source.verify(kind, crcs.get(kind))
    return Tables(path=source.path, meshes=arrays[K.MESHES], groups=arrays[K.GROUPS],
                  geometries=arrays[K.GEOMETRIES], tlas_instances=arrays[K.TLAS_INSTANCES],
                  materials=arrays[K.MATERIALS], vertex_count=nv, index_count=ni)


def element_checks(tables: Tables) -> dict[fmt.SectionKind, Check]:
    """The chunk checks of the vertex and index bytes: `check_tables`' per-element rules, run
    on each chunk against only the meshes that chunk overlaps."""
    meshes, path = tables.meshes, tables.path
    index_end = np.cumsum(meshes["index_count"].astype(np.int64))
    vsize, isize = fmt.VERTEX_DTYPE.itemsize, fmt.INDEX_DTYPE.itemsize

    def indices(chunk: np.ndarray, at: int) -> None:
        first = at // isize
        lo = int(np.searchsorted(index_end, first, side="right"))
        hi = int(np.searchsorted(index_end, first + len(chunk) // isize, side="left")) + 1
        check_index_span(meshes[lo:hi], chunk.view(fmt.INDEX_DTYPE), first, path)

    def vertices(chunk: np.ndarray, at: int) -> None:
        check_vertex_span(meshes, chunk.view(fmt.VERTEX_DTYPE), at // vsize, path)

    return {K.VERTICES: vertices, K.INDICES: indices}


# --- worker threads ---------------------------------------------------------------------------

@dataclass
class GroupResult:
    span_s: float
    """Seconds from the group's first task's start to its last one's end: the copy's own span."""
    crcs: dict[fmt.SectionKind, int]
    """CRC-32 of each section whose tasks computed one, combined in order."""


@dataclass
class Task:
    """One worker task: bytes [start, end) of a section, and its future."""

    kind: fmt.SectionKind
    start: int
    end: int
    future: Future


class Uploader:
    """Checked copies on worker threads, in named groups so a phase waits only for its own."""

    def __init__(self, threads: int) -> None:
        threads = threads or max(1, min(8, os.cpu_count() or 1))
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="himalaya-upload")
        self._tasks: dict[str, list[Task]] = {}
        self._deferred: dict[str, list[tuple[float, fmt.SectionKind, int, int, tuple]]] = {}
        self.threads = threads
        self.bounced = 0
        """Steps that went through a bounce buffer (destination not host-cached, or the
        kernel refused to read into it)."""
        self._lock = threading.Lock()
        self._rings: set[StagingRing] = set()

    def transfer(self, group: str, kind: fmt.SectionKind, read: Reader,
                 dst: np.ndarray | DmaTarget, check: Check | None, direct: bool, itemsize: int,
                 *, crc: bool, defer: bool = False) -> None:
        """Queue `dst` (a uint8 array, or a device buffer's range filled by copies out of
        pinned slots) filled by `read`, in tasks of whole elements of `itemsize`. With
        `defer`, the tasks wait for `start(group)`, which interleaves the group's sections."""
        most = STEP
        if isinstance(dst, DmaTarget):
            self._rings.add(dst.ring)
            most = min(STEP, dst.ring.slot_bytes)  # a step fills at most one slot
        step = max(itemsize, most - most % itemsize)
        span = step * max(1, UPLOAD_CHUNK // step)
        for a in range(0, len(dst), span):
            b = min(a + span, len(dst))
            args = (read, dst[a:b], a, step, check, direct, crc)
            if defer:
                self._deferred.setdefault(group, []).append((a / len(dst), kind, a, b, args))
            else:
                self._submit(group, kind, a, b, args)

    def start(self, group: str) -> None:
        """Submit `group`'s deferred tasks in order of their position in their section, so that
        every section's first bytes land first (a build of the first BLASes needs the first
        vertices and the first indices, not all vertices first)."""
        for _, kind, a, b, args in sorted(self._deferred.pop(group, []), key=lambda t: t[0]):
            self._submit(group, kind, a, b, args)

    def ready(self, group: str, kind: fmt.SectionKind, lo: int, hi: int) -> None:
        """Block until every task of `group` writing bytes [lo, hi) of section `kind` has
        ended (its chunks checked, and with DMA their copies submitted); re-raise its error."""
        for task in self._tasks.get(group, []):
            if task.kind == kind and task.start < hi and task.end > lo:
                task.future.result()

    def _submit(self, group: str, kind: fmt.SectionKind, a: int, b: int, args: tuple) -> None:
        self._tasks.setdefault(group, []).append(
            Task(kind, a, b, self._pool.submit(self._run, *args)))

    def wait(self, group: str) -> GroupResult:
        """Block until every task of `group` has ended, then re-raise the first error."""
        tasks = self._tasks.pop(group, [])
        try:
            results = [(t.kind, t.future.result()) for t in tasks]
        except BaseException:
            wait_all([t.future for t in tasks])  # the others may still be writing: let them end
            raise
        crcs: dict[fmt.SectionKind, int] = {}
        for kind, (_, _, crc, length) in results:
            if crc is not None:
                crcs[kind] = crc32_combine(crcs[kind], crc, length) if kind in crcs else crc
        span = (max(r[1] for _, r in results) - min(r[0] for _, r in results)
                if results else 0.0)
        return GroupResult(span_s=span, crcs=crcs)

    def close(self) -> None:
        """Cancel what has not started, wait for what has and for the copies they submitted:
        nothing writes into freed memory."""
        self._pool.shutdown(wait=True, cancel_futures=True)
        for ring in self._rings:
            ring.drain()
        self._rings.clear()

    def _run(self, read: Reader, dst: np.ndarray | DmaTarget, at: int, step: int,
             check: Check | None, direct: bool, want_crc: bool
             ) -> tuple[float, float, int | None, int]:
        if isinstance(dst, DmaTarget):
            return self._run_dma(read, dst, at, step, check, want_crc)
        t0 = time.perf_counter()
        crc = 0
        bounce = _bounce(step) if not direct else None
        for a in range(0, len(dst), step):
            b = min(a + step, len(dst))
            target = chunk = dst[a:b]
            if bounce is None:
                try:
                    read(target, at + a)
                except _ReadRefused:  # a sandbox may not read into a device mapping
                    bounce = _bounce(step)
            if bounce is not None:
                chunk = bounce[:b - a]
                try:
                    read(chunk, at + a)
                except _ReadRefused as exc:  # not even into private memory: a real I/O error
                    raise exc.error from None
                with self._lock:
                    self.bounced += 1
            if check is not None:
                check(chunk, at + a)  # on the bytes that will reach the device, before they do
            if want_crc:
                crc = zlib.crc32(chunk, crc)
            if chunk is not target:
                np.copyto(target, chunk)
        return t0, time.perf_counter(), crc if want_crc else None, len(dst)

    def _run_dma(self, read: Reader, dst: DmaTarget, at: int, step: int, check: Check | None,
                 want_crc: bool) -> tuple[float, float, int | None, int]:
        """A task of a DMA upload: steps read into a lane's pinned slots, checked and CRC'd
        there, each full slot submitted as one copy into `dst` (`runtime.staging`)."""
        t0 = time.perf_counter()
        crc = 0
        lane = dst.ring.take()
        try:
            per_slot = max(1, lane.slot_bytes // step) * step
            for s0 in range(0, len(dst), per_slot):
                s1 = min(s0 + per_slot, len(dst))
                slot = lane.acquire()
                for a in range(s0, s1, step):
                    b = min(a + step, s1)
                    chunk = slot.view[a - s0:b - s0]
                    try:
                        read(chunk, at + a)
                    except _ReadRefused as exc:  # pinned memory is private: a real I/O error
                        raise exc.error from None
                    if check is not None:
                        check(chunk, at + a)  # before the copy that takes it to the device
                    if want_crc:
                        crc = zlib.crc32(chunk, crc)
                lane.submit(slot, s1 - s0, dst.buffer, dst.offset + s0)
        finally:
            dst.ring.give(lane)
        return t0, time.perf_counter(), crc if want_crc else None, len(dst)


Reader = Callable[[np.ndarray, int], None]
"""Fills a uint8 array with the section's bytes at an offset."""


class _ReadRefused(Exception):
    """The kernel would not read into this destination (EFAULT: a device mapping); `error` is
    what to raise if it refuses a private bounce buffer too."""

    def __init__(self, error: SceneFormatError) -> None:
        super().__init__(str(error))
        self.error = error


_local = threading.local()


def _bounce(step: int) -> np.ndarray:
    """This thread's bounce buffer of at least `step` bytes, reused across tasks."""
    buf = getattr(_local, "bounce", None)
    if buf is None or len(buf) < step:
        buf = _local.bounce = np.empty(step, np.uint8)
    return buf


def _file_reader(fd: int, base: int, path: str) -> Reader:
    def read(dst: np.ndarray, at: int) -> None:
        view = memoryview(dst)
        done = 0
        while done < len(view):
            try:
                n = os.preadv(fd, [view[done:]], base + at + done)
            except OSError as exc:
                error = SceneFormatError(path, f"cannot read: {exc.strerror or exc}",
                                         SceneCode.IO)
                if exc.errno == errno.EFAULT:
                    raise _ReadRefused(error) from None
                raise error from None
            if n <= 0:
                raise SceneFormatError(
                    path, f"the file ended {len(view) - done} bytes early at byte "
                    f"{base + at + done}: it was truncated after runtime.open",
                    SceneCode.CHANGED)
            done += n
    return read


def _array_reader(src: np.ndarray) -> Reader:
    def read(dst: np.ndarray, at: int) -> None:
        np.copyto(dst, src[at:at + len(dst)])  # releases the GIL for a plain byte copy
    return read


# --- CRC-32 of a section copied in chunks -----------------------------------------------------

_CRC_POLY = 0xEDB88320


def _multmodp(a: int, b: int) -> int:
    """a * b modulo the CRC-32 polynomial (reflected bit order, as zlib)."""
    m, p = 1 << 31, 0
    while True:
        if a & m:
            p ^= b
            if not a & (m - 1):
                return p
        m >>= 1
        b = (b >> 1) ^ _CRC_POLY if b & 1 else b >> 1


def _x2n_table() -> list[int]:
    table, p = [], 1 << 30  # x^1
    for _ in range(32):
        table.append(p)
        p = _multmodp(p, p)
    return table


_X2N = _x2n_table()
_SHIFTS: dict[int, int] = {}


def _x8nmodp(n: int) -> int:
    """x^(8n) modulo the polynomial: the operator that appends n zero bytes (cached per n)."""
    p = _SHIFTS.get(n)
    if p is None:
        p, k, m = 1 << 31, 3, n
        while m:
            if m & 1:
                p = _multmodp(_X2N[k & 31], p)
            m >>= 1
            k += 1
        _SHIFTS[n] = p
    return p


def crc32_combine(crc1: int, crc2: int, len2: int) -> int:
    """CRC-32 of A + B from crc32(A), crc32(B) and len(B) (zlib's crc32_combine, which
    Python's zlib does not expose): chunks are CRC'd on several threads, then combined."""
    return _multmodp(_x8nmodp(len2), crc1) ^ crc2


# --- device buffers ---------------------------------------------------------------------------

def start_inputs(device: Device, tables: Tables, source: Source, uploader: Uploader,
                 buffers: dict[str, Buffer], ring: StagingRing | None = None
                 ) -> tuple[list[tuple[Buffer, Buffer]], int]:
    """Create the ``vertices`` and ``indices`` buffers in `buffers` and queue their checked
    copies on the workers as group "inputs".

    With `ring` (a discrete GPU), the buffers are device-local and each worker's checked chunks
    reach them by copy commands out of the ring's pinned slots. Without, the host writes them
    through a mapping (or fills staging buffers, named ``staging_*``, copied in one submission
    by `finish_inputs`).

    The buffers' addresses are valid on return, their contents only after `finish_inputs`.
    Returns the (staging, destination) pairs and the bytes queued.
    """
    staged: list[tuple[Buffer, Buffer]] = []
    nbytes_total = 0
    checks = element_checks(tables)
    for name, kind, count, extra in (
            ("vertices", K.VERTICES, tables.vertex_count, vk.VK_BUFFER_USAGE_VERTEX_BUFFER_BIT),
            ("indices", K.INDICES, tables.index_count, vk.VK_BUFFER_USAGE_INDEX_BUFFER_BIT)):
        nbytes = count * fmt.SECTION_DTYPES[kind].itemsize
        usage = INPUT_USAGE | extra
        if ring is not None:
            buf = buffers[name] = device.create_buffer(
                nbytes, usage | vk.VK_BUFFER_USAGE_TRANSFER_DST_BIT, host="none")
            source.queue(uploader, "inputs", kind, DmaTarget(ring, buf, 0, nbytes),
                         checks[kind], True, defer=True)
            nbytes_total += nbytes
            continue
        buf, stage = input_buffer(device, nbytes, usage)
        buffers[name] = buf
        if stage is not None:
            buffers["staging_" + name] = stage
            staged.append((stage, buf))
        target = stage or buf
        source.queue(uploader, "inputs", kind, target.view()[:nbytes], checks[kind],
                     target.host_cached)
        nbytes_total += nbytes
    uploader.start("inputs")
    return staged, nbytes_total


def finish_inputs(device: Device, uploader: Uploader, source: Source,
                  staged: list[tuple[Buffer, Buffer]], buffers: dict[str, Buffer],
                  ring: StagingRing | None = None) -> tuple[float, float, float]:
    """Wait for group "inputs", verify their CRCs and that the file did not change, then run
    the staging copies and free the staging buffers; with `ring`, wait for the copies still in
    flight instead.

    Returns (the copy's own span, the wall time waited for it, the staging submission's or the
    copies' tail time).
    """
    t = time.perf_counter()
    result = uploader.wait("inputs")
    wait_s = time.perf_counter() - t
    for kind in (K.VERTICES, K.INDICES):
        source.verify(kind, result.crcs.get(kind))
    source.check_unchanged()
    if ring is not None:
        return result.span_s, wait_s, ring.drain()
    staging_s = copy_staged(device, staged)
    for name in ("vertices", "indices"):
        device.destroy_buffer(buffers.pop("staging_" + name, None))
    return result.span_s, wait_s, staging_s


def tlas_table_memory(device: Device, buffers: dict[str, Buffer], *, dma: bool = False
                      ) -> Callable[[int], np.ndarray]:
    """The `read_tables` hook that puts the TLAS instance table in host memory the upload
    needs no further host copy from: the ``instances`` buffer itself where the host reads and
    writes it at cache speed (lavapipe), else a pinned ``staging_instances`` buffer that one
    copy command moves into a device-local ``instances`` buffer (`finish_tlas_table`, or
    with `dma` a copy while the BLASes build and a patch on the device: `runtime.tlas_patch`).

    Why: the table is patched in place (group ids to BLAS addresses, one vectorized pass), and
    a million instances are 64 MiB: a private array and then a copy into the device's buffer
    cost two host passes where one does."""
    usage = INPUT_USAGE | vk.VK_BUFFER_USAGE_TRANSFER_DST_BIT

    def allocate(nbytes: int) -> np.ndarray:
        if not device.has_separate_memory and not dma:
            buf = buffers["instances"] = device.create_buffer(nbytes, usage, host="write")
            if buf.host_cached:
                return buf.view()[:nbytes]
        else:
            buf = buffers["instances"] = device.create_buffer(nbytes, usage, host="none")
        stage = buffers["staging_instances"] = device.create_buffer(
            nbytes, vk.VK_BUFFER_USAGE_TRANSFER_SRC_BIT, host="pinned", device_address=False)
        return stage.view()[:nbytes]

    return allocate


def finish_tlas_table(device: Device, buffers: dict[str, Buffer]) -> float:
    """Copy the patched TLAS table from its pinned staging buffer, where it has one, into the
    ``instances`` buffer; returns the submission's seconds. The staging buffer is freed by the
    load when it ends (the load's table view points into it until then)."""
    stage = buffers.get("staging_instances")
    if stage is None:
        return 0.0
    return copy_staged(device, [(stage, buffers["instances"])])


def upload_table(device: Device, data: np.ndarray, usage: int) -> Buffer:
    """One buffer holding `data` (a small private host array: nothing to check): one memmove
    into mapped memory, through a staging copy where the device needs one. On failure nothing
    it created is left."""
    nbytes = int(data.nbytes)
    src = np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    buf, stage = input_buffer(device, nbytes, usage)
    try:
        (stage or buf).write(0, src, nbytes)
        if stage is not None:
            copy_staged(device, [(stage, buf)])
    except BaseException:
        device.destroy_buffer(buf)
        raise
    finally:
        device.destroy_buffer(stage)
    return buf


def input_buffer(device: Device, nbytes: int, usage: int) -> tuple[Buffer, Buffer | None]:
    """The buffer the GPU reads, and the staging buffer the host fills where that buffer is not
    host-visible device-local memory but the device has device-local memory (else None: the
    host writes the buffer itself)."""
    usage |= vk.VK_BUFFER_USAGE_TRANSFER_DST_BIT
    buf = device.create_buffer(nbytes, usage, host="write")
    if buf.device_local or not device.has_device_local_memory:
        return buf, None
    device.destroy_buffer(buf)
    buf = device.create_buffer(nbytes, usage, host="none")
    try:
        stage = device.create_buffer(nbytes, vk.VK_BUFFER_USAGE_TRANSFER_SRC_BIT,
                                     host="staging", device_address=False)
    except BaseException:
        device.destroy_buffer(buf)
        raise
    return buf, stage


def copy_staged(device: Device, pairs: list[tuple[Buffer, Buffer]]) -> float:
    """One submission copying each staging buffer into its device-local buffer; returns its
    submit-to-fence seconds (0 without pairs)."""
    if not pairs:
        return 0.0
    regions = [vk.ffi.new("VkBufferCopy *", {"srcOffset": 0, "dstOffset": 0, "size": dst.size})
               for _, dst in pairs]

    def record(cmd: Any) -> None:
        for (stage, dst), region in zip(pairs, regions, strict=True):
            vk.lib.vkCmdCopyBuffer(cmd, stage.handle, dst.handle, 1, region)
        device.barrier(cmd, vk.VK_PIPELINE_STAGE_TRANSFER_BIT, vk.VK_ACCESS_TRANSFER_WRITE_BIT,
                       vk.VK_PIPELINE_STAGE_ACCELERATION_STRUCTURE_BUILD_BIT_KHR
                       | vk.VK_PIPELINE_STAGE_RAY_TRACING_SHADER_BIT_KHR,
                       vk.VK_ACCESS_SHADER_READ_BIT
                       | vk.VK_ACCESS_ACCELERATION_STRUCTURE_READ_BIT_KHR)

    return device.submit(record)
