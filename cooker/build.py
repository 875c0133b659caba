"""The batch build: many assets, one process, N workers, a content-addressed cache.

Why a stage of its own: pipelines cook hundreds to tens of thousands of assets, again and again,
and most runs find nothing changed. One process per asset pays the start-up each time; this
stage pays it once, cooks in worker processes, and serves unchanged assets from the cache
(`cooker.cache`) without cooking.

The pieces, in the order a build runs them:
1. discovery (`discover`, `load_manifest`): files, folders (recursive), globs or a manifest
   become a sorted list of `Job`s. A job is plain data: the source, the output (the source's
   path under its root, mirrored under the output folder as NAME.hscene) and the canonical cook
   options, so it pickles to any process or machine;
2. `run_job(job, cache_dir)`: a pure top-level function that cooks one job, or serves it from
   the cache, and always returns a `JobResult` (status, error code, cache hit or miss,
   seconds, triangles, output bytes). Bad input never raises; an unexpected exception becomes
   status "error" with E_INTERNAL;
3. `run_jobs(jobs, executor, cache_dir)`: probes the cache in this process first (a hit costs a
   hash and a link, far less than a trip to a worker), hands the misses to the executor, calls
   `on_result` as results arrive (progress, logs), stops early on `fail_fast`, and returns one
   result per job, in job order, so reports are deterministic.

The executor seam. An executor is any object with

    results(jobs: Sequence[Job], cache_dir: str | None) -> Iterator[tuple[int, JobResult]]

that runs `run_job(jobs[i], cache_dir)` for every i, somewhere, and yields `(i, result)` as each
finishes, in any order. Closing the iterator early (fail-fast) must cancel what has not
started; jobs it never yields are reported as skipped. `LocalExecutor` is a process pool of N
workers (1: in this process). A distributed executor (a Dask cluster) implements the same
method by submitting `run_job` once per job (`client.map(run_job, jobs, cache_dir=...)`) and
yielding from `as_completed`; it must turn a task lost with its worker into a failed
`JobResult` itself (`worker_died_result`), since `run_job` cannot report its own process
dying. Workers read sources and write outputs and cache entries through paths they all share,
so `Job` paths are absolute; outputs are written atomically by whoever cooks them, so a task
re-run after a worker died leaves no partial file.
"""

from __future__ import annotations

import glob
import os
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

from runtime import format as fmt
from runtime.files import read_regular, remove_temporaries

SOURCE_SUFFIXES = (".gltf", ".glb")
MAX_MANIFEST_BYTES = 16 << 20
"""A manifest lists assets and options; the bound keeps a FIFO or a device from stalling a build."""
Status = Literal["ok", "failed", "error", "skipped"]
CacheUse = Literal["hit", "miss", "off"]
E_INTERNAL = "E_INTERNAL"
"""An unexpected exception while cooking one asset: a cooker bug (the build goes on)."""
E_WORKER = "E_WORKER"
"""The process cooking the asset died (a crash or a kill) every time it was tried."""


class BuildConfigError(ValueError):
    """A usage error of the build: an unknown option, a bad manifest, a source that is absent,
    two sources mapping to one output. The CLI reports it with exit code 2."""


# --- cook options -----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Option:
    default: Any
    choices: tuple[str, ...] = ()
    minimum: float | None = None
    parse: Callable[[Any], Any] | None = None
    """Checks and normalizes a value the choices and minimum cannot describe (ValueError)."""


def _recover_instances(value: Any) -> str:
    from .dedup import parse_recover

    text = str(value).strip().lower()
    parse_recover(text)  # ValueError for anything but off, exact, on or a tolerance
    return text


def _scene(value: Any) -> int | str | None:
    """`--scene`: an index (an integer, or a string of digits), a scene's name, or None."""
    if value is None or (type(value) is int and value >= 0):
        return value
    if isinstance(value, str) and value:
        return int(value) if value.isdecimal() else value
    raise ValueError(f"must be a scene index >= 0 or a scene's name, got {value!r}")


def _memory(value: Any) -> int:
    from .validate.config import parse_size

    return parse_size(value)


OPTIONS: dict[str, _Option] = {
    "order": _Option("morton", ("morton", "source")),
    "tangents": _Option("auto", ("auto", "always", "never")),
    "tangent_method": _Option("mikktspace", ("mikktspace", "fast")),
    "uv1": _Option("source", ("source", "xatlas", "none")),
    "uv1_overwrite": _Option(False),
    "atlas_resolution": _Option(1024, minimum=0),
    "atlas_padding": _Option(2, minimum=0),
    "atlas_texels_per_unit": _Option(0.0, minimum=0),
    "atlas_brute_force": _Option(False),
    "atlas_max_chart_iterations": _Option(1, minimum=1),
    "repair": _Option("none", ("none", "basic", "full")),
    "normals": _Option("source", ("source", "flat", "smooth")),
    "dedup": _Option(True),
    "recover_instances": _Option("off", parse=_recover_instances),
    "max_elements": _Option(1 << 26, minimum=1),
    "max_memory": _Option(4 << 30, parse=_memory),
    "scene": _Option(None, parse=_scene),
    "keep_unreferenced": _Option(False),
}
"""The cook options a build accepts (manifest tables, `--set KEY=VALUE`): `cook`'s options with
underscores, their defaults `cook`'s defaults. Every job carries all of them, filled in."""


def normalize_options(values: Mapping[str, Any], where: str = "options",
                      base: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """`base` (default: the defaults) updated with `values`, each checked and typed.

    Keys may use '-' or '_'. Strings are converted for `--set order=source` and
    `--set atlas_resolution=512`; raises `BuildConfigError` naming `where` otherwise.
    """
    out = dict(base) if base is not None else {k: o.default for k, o in OPTIONS.items()}
    for raw_key, value in values.items():
        key = str(raw_key).replace("-", "_")
        spec = OPTIONS.get(key)
        if spec is None:
            raise BuildConfigError(f"{where}: unknown cook option {raw_key!r} (known: "
                                   f"{', '.join(OPTIONS)})")
        out[key] = _typed(spec, value, f"{where}: {key}")
    return out


def _typed(spec: _Option, value: Any, where: str) -> Any:
    if spec.parse is not None:
        try:
            return spec.parse(value)
        except (TypeError, ValueError) as exc:
            raise BuildConfigError(f"{where}: {exc}") from None
    kind = type(spec.default)
    if kind is bool:
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        if not isinstance(value, bool):
            raise BuildConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if kind is str:
        if value not in spec.choices:
            raise BuildConfigError(f"{where} must be one of {', '.join(spec.choices)}, "
                                   f"got {value!r}")
        return value
    try:
        if isinstance(value, bool):
            raise ValueError
        number = kind(value) if isinstance(value, str | int | float) else None
        if number is None or (kind is int and isinstance(value, float)):
            raise ValueError
    except (TypeError, ValueError):
        raise BuildConfigError(f"{where} must be a number, got {value!r}") from None
    if spec.minimum is not None and not number >= spec.minimum:
        raise BuildConfigError(f"{where} must be >= {spec.minimum}, got {value!r}")
    return number


def cook_options(options: Mapping[str, Any], xatlas_cache: str | None = None) -> Any:
    """The `CookOptions` for a job's option dict (imported here: discovery needs no cooker)."""
    from .cook import CookOptions
    from .dedup import ShareOptions, parse_recover
    from .fixups import FixupOptions
    from .gltf_io import Limits
    from .uv_atlas import AtlasOptions
    from .vertices import VertexOptions

    o = options
    atlas = AtlasOptions(resolution=o["atlas_resolution"], padding=o["atlas_padding"],
                         texels_per_unit=o["atlas_texels_per_unit"],
                         brute_force=o["atlas_brute_force"],
                         max_chart_iterations=o["atlas_max_chart_iterations"])
    fixups = FixupOptions(repair=o["repair"], normals=o["normals"], uv1=o["uv1"],
                          uv1_overwrite=o["uv1_overwrite"], atlas=atlas,
                          cache_dir=Path(xatlas_cache) if xatlas_cache else None)
    return CookOptions(order=o["order"],
                       vertex=VertexOptions(tangents=o["tangents"],
                                            tangent_method=o["tangent_method"]),
                       fixups=fixups,
                       limits=Limits(max_accessor_elements=o["max_elements"],
                                     max_memory=o["max_memory"]),
                       share=ShareOptions(dedup=o["dedup"],
                                          recover=parse_recover(o["recover_instances"])),
                       scene=o.get("scene"), keep_unreferenced=o.get("keep_unreferenced", False))


def cook_flags(options: Mapping[str, Any]) -> list[str]:
    """`himalaya-cook cook` flags for the options that differ from the defaults (ninja edges)."""
    out: list[str] = []
    for key, spec in OPTIONS.items():
        value = options.get(key, spec.default)
        if value == spec.default:
            continue
        flag = "--" + key.replace("_", "-")
        if key == "dedup":
            out.append("--no-dedup")
        elif isinstance(spec.default, bool):
            out.append(flag)
        else:
            out += [flag, str(value)]
    return out


# --- jobs and results -------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    """One asset to cook: plain, picklable data (absolute paths, JSON-valued options)."""

    source: str
    output: str
    name: str
    """The source relative to its root, '/'-separated: reports and logs name assets by it."""
    options: dict[str, Any] = field(default_factory=lambda: normalize_options({}))


@dataclass
class JobResult:
    """What became of one job; `seconds` is the only field that varies between equal runs."""

    name: str
    source: str
    output: str
    status: Status
    code: str | None = None
    message: str | None = None
    cache: CacheUse = "off"
    seconds: float = 0.0
    triangles: int | None = None
    output_bytes: int | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def failed(self) -> bool:
        return self.status in ("failed", "error")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def skipped_result(job: Job) -> JobResult:
    """A job a fail-fast build never ran."""
    return JobResult(job.name, job.source, job.output, "skipped")


def worker_died_result(job: Job, detail: str) -> JobResult:
    """A job whose process died each time it ran (for executors that see worker deaths)."""
    return JobResult(job.name, job.source, job.output, "failed", code=E_WORKER,
                     message=f"the process cooking {job.source} died: {detail}")


def run_job(job: Job, cache_dir: str | None) -> JobResult:
    """Cook one job (or serve it from the cache at `cache_dir`; None: no cache).

    Never raises for a bad asset: a coded error is status "failed" with its code, an
    unexpected exception status "error" with E_INTERNAL and the traceback as the message.
    """
    t0 = time.perf_counter()
    try:
        result = _run(job, cache_dir)
    except Exception as exc:
        result = _failure(job, exc)
        result.cache = "miss" if cache_dir is not None else "off"
    result.seconds = round(time.perf_counter() - t0, 6)
    return result


def probe_cache(job: Job, cache_dir: str) -> JobResult | None:
    """The job served from the cache when its entry is there and sound, else None (to cook).

    Cheap (a hash of the inputs and a link), so `run_jobs` runs it in the calling process.
    """
    from . import cache

    t0 = time.perf_counter()
    try:
        inputs = cache.read_inputs(job.source)
        key = cache.cache_key(inputs, _canonical(job.options))
        result = _serve(job, Path(cache_dir), key, inputs)
    except (cache.InputsUnknown, OSError):
        return None
    if result is not None:
        result.seconds = round(time.perf_counter() - t0, 6)
    return result


def _canonical(options: Mapping[str, Any]) -> dict[str, Any]:
    """What of the options changes the output: `CookOptions.canonical`, the cook's own view."""
    return cook_options(options).canonical()


def _run(job: Job, cache_dir: str | None) -> JobResult:
    from . import cache
    from .cook import cook

    key = inputs = None
    if cache_dir is not None:
        try:
            inputs = cache.read_inputs(job.source)
            key = cache.cache_key(inputs, _canonical(job.options))
        except cache.InputsUnknown:
            key = None  # the cook reads the file and reports what is wrong with it
        if key is not None and inputs is not None:
            served = _serve(job, Path(cache_dir), key, inputs)
            if served is not None:
                return served
    xatlas = str(Path(cache_dir) / "xatlas") if cache_dir is not None else None
    data, report = cook(job.source, job.output, cook_options(job.options, xatlas))
    triangles = cache.triangle_count(data)
    if key is not None:
        try:
            cache.store(Path(cache_dir), key, data, triangles,  # type: ignore[arg-type]
                        report.warnings)
        except OSError:
            pass  # a read-only or full cache costs the next run a cook, never this one
    return JobResult(job.name, job.source, job.output, "ok",
                     cache="miss" if cache_dir is not None else "off",
                     triangles=triangles, output_bytes=len(data),
                     warnings=list(report.warnings))


def _serve(job: Job, cache_dir: Path, key: str, inputs: Any) -> JobResult | None:
    from runtime.files import OutputError, identities

    from . import cache
    from .errors import output_error

    entry = cache.lookup(cache_dir, key)
    if entry is None:
        return None
    try:
        cache.materialize(entry, Path(job.output), protect=identities(inputs.files))
    except OutputError as exc:
        raise output_error(job.output, exc) from None
    return JobResult(job.name, job.source, job.output, "ok", cache="hit",
                     triangles=entry.triangles, output_bytes=len(entry.data),
                     warnings=list(entry.warnings))


def _failure(job: Job, exc: Exception) -> JobResult:
    from runtime.scene import SceneFormatError

    from .errors import CookError

    base = dict(name=job.name, source=job.source, output=job.output)
    if isinstance(exc, CookError):
        return JobResult(**base, status="failed", code=exc.code.value, message=str(exc))
    if isinstance(exc, SceneFormatError):
        return JobResult(**base, status="failed", code=str(exc.code.value), message=str(exc))
    if isinstance(exc, OSError):  # an output or cache folder that cannot be written
        return JobResult(**base, status="failed", code="E_IO",
                         message=f"{exc.filename or job.output}: {exc.strerror or exc}")
    return JobResult(**base, status="error", code=E_INTERNAL,
                     message="".join(traceback.format_exception(exc, limit=-8)).rstrip())


# --- executors --------------------------------------------------------------------------------


class Executor(Protocol):
    """Runs `run_job` for each job somewhere; yields (index, result) as each completes."""

    def results(self, jobs: Sequence[Job], cache_dir: str | None
                ) -> Iterator[tuple[int, JobResult]]: ...


class LocalExecutor:
    """`workers` processes on this machine (1: in this process, no pool at all).

    Workers start from a fork server that has imported the cooker once, so each costs a fork,
    not an interpreter start. A crashed worker breaks the pool and fails every job not yet
    done: those run again in a fresh pool, and what a second crash takes down runs one job at a
    time, each alone in a fresh process, so only an asset that kills its process every time is
    reported (E_WORKER) and the innocent ones complete.
    """

    def __init__(self, workers: int | None = None,
                 fn: Callable[[Job, str | None], JobResult] | None = None) -> None:
        self.workers = max(1, workers or os.cpu_count() or 1)
        self.fn = fn or run_job
        """What runs each job: `run_job`, or a picklable stand-in (tests crash workers)."""

    def results(self, jobs: Sequence[Job], cache_dir: str | None
                ) -> Iterator[tuple[int, JobResult]]:
        if self.workers == 1 or len(jobs) <= 1:
            for i, job in enumerate(jobs):
                yield i, self.fn(job, cache_dir)
            return
        pending: Sequence[int] = range(len(jobs))
        for _ in range(2):  # a full pool, then one more for what a crash took down with it
            lost: list[int] = []
            yield from self._pool(pending, jobs, cache_dir, min(self.workers, len(pending)),
                                  lost)
            if not lost:
                return
            pending = lost
        for i in pending:  # each alone: a death now is the asset's, not a neighbour's
            again: list[int] = []
            yield from self._pool([i], jobs, cache_dir, 1, again)
            if again:
                yield i, worker_died_result(jobs[i], "the worker process exited abruptly")

    def _pool(self, indices: Sequence[int] | range, jobs: Sequence[Job], cache_dir: str | None,
              workers: int, lost: list[int]) -> Iterator[tuple[int, JobResult]]:
        ctx = _mp_context()
        started = ctx.SimpleQueue()  # each worker's pid, so a broken pool's leftovers can go
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                   initializer=_report_pid, initargs=(started,))
        try:
            futures: dict[Future[JobResult], int] = {
                pool.submit(self.fn, jobs[i], cache_dir): i for i in indices}
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    result = fut.result()
                except BrokenProcessPool:
                    lost.append(i)
                    continue
                except Exception as exc:  # the result could not come back (pickling)
                    result = _failure(jobs[i], exc)
                yield i, result
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            if lost:  # a killed worker cannot remove the temporary of the output it was writing
                pids = set()
                while not started.empty():
                    pids.add(started.get())
                for folder in sorted({os.path.dirname(jobs[i].output) for i in indices}):
                    remove_temporaries(folder, pids)
            started.close()
        lost.sort()


def _report_pid(started: Any) -> None:
    """Pool initializer: tell the parent this worker's pid."""
    started.put(os.getpid())


def _mp_context() -> Any:
    """A fork server preloaded with the cooker where the platform has one, else spawn."""
    import multiprocessing

    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["cooker.build", "cooker.cook", "cooker.cache"])
        return ctx
    return multiprocessing.get_context("spawn")


def run_jobs(jobs: Sequence[Job], executor: Executor, cache_dir: str | None = None, *,
             fail_fast: bool = False, on_result: Callable[[JobResult], None] | None = None,
             probe: bool = True) -> list[JobResult]:
    """Run every job; one result per job, in job order (skipped where fail-fast stopped).

    With a cache and `probe`, hits are served here before the executor sees the misses.
    """
    results: list[JobResult | None] = [None] * len(jobs)
    pending = list(range(len(jobs)))
    if cache_dir is not None and probe:
        pending = []
        for i, job in enumerate(jobs):
            hit = probe_cache(job, cache_dir)
            if hit is None:
                pending.append(i)
                continue
            results[i] = hit
            if on_result is not None:
                on_result(hit)
    stream = executor.results([jobs[i] for i in pending], cache_dir)
    try:
        for k, result in stream:
            results[pending[k]] = result
            if on_result is not None:
                on_result(result)
            if fail_fast and result.failed:
                break
    finally:
        close = getattr(stream, "close", None)
        if close is not None:
            close()
    return [r if r is not None else skipped_result(jobs[i]) for i, r in enumerate(results)]


# --- discovery --------------------------------------------------------------------------------


DEFAULT_NAMING = "{dir}/{stem}" + fmt.FILE_EXTENSION
"""Output names under the output folder: {dir} is the source's folder relative to its root
('' at the root), {stem} its name without the suffix, {name} with it, {ext} the suffix."""


def discover(sources: Sequence[str | os.PathLike[str]], out_dir: str | os.PathLike[str],
             options: Mapping[str, Any] | None = None, naming: str = DEFAULT_NAMING) -> list[Job]:
    """Jobs for files, folders (recursive: *.gltf, *.glb) and globs, sorted by output.

    A folder's root is itself, a glob's the folder before its first wildcard, and the files
    named one by one share one root: the deepest folder holding all of them (so `a/x.gltf
    b/x.gltf` cook to `a/x.hscene` and `b/x.hscene`). Each output is the source's path under
    its root, mirrored under `out_dir`.
    """
    opts = normalize_options(options or {})
    found: dict[Path, tuple[Path, dict[str, Any]]] = {}
    files: list[Path] = []
    for src in sources:
        for path, root in _expand(str(src)):
            if root is None:
                files.append(path)
            else:
                found.setdefault(path, (root, opts))
    if files:
        common = Path(os.path.commonpath([p.parent for p in files]))
        for path in files:
            found.setdefault(path, (common, opts))
    return _jobs(found, Path(out_dir), naming)


def _expand(arg: str) -> list[tuple[Path, Path | None]]:
    """(absolute source, its root) for one command-line source; None: a file named itself."""
    if glob.has_magic(arg):
        root = Path(_glob_root(arg)).absolute()
        hits = sorted(Path(p).absolute() for p in glob.glob(arg, recursive=True))
        return [(p, root) for p in hits if _is_source_file(p)]
    path = Path(arg).absolute()
    if path.is_dir():
        return [(p, path) for p in _walk(path)]
    if path.is_file():
        return [(path, None)]
    raise BuildConfigError(f"{arg}: no such file or folder")


def _glob_root(pattern: str) -> str:
    parts = Path(pattern).parts
    fixed = [p for p in parts[:next(i for i, p in enumerate(parts) if glob.has_magic(p))]]
    return str(Path(*fixed)) if fixed else "."


def _walk(folder: Path) -> list[Path]:
    """Regular *.gltf/*.glb files under `folder`, sorted; symlinked folders are not followed
    (a link loop cannot make the walk endless) and a FIFO named x.glb is not a source."""
    out = []
    for root, dirs, files in os.walk(folder, followlinks=False):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        out += [Path(root) / f for f in files if _is_source_file(Path(root) / f)]
    return sorted(out)


def _is_source_file(path: Path) -> bool:
    return path.suffix.lower() in SOURCE_SUFFIXES and path.is_file()


def _output_name(rel: Path, naming: str) -> str:
    parent = rel.parent.as_posix()
    try:
        name = naming.format(dir="" if parent == "." else parent, stem=rel.stem, name=rel.name,
                             ext=rel.suffix)
    except (KeyError, IndexError, ValueError) as exc:
        raise BuildConfigError(f"naming {naming!r}: {exc}") from None
    name = "/".join(p for p in name.split("/") if p)
    if not name or any(p == ".." for p in name.split("/")):
        raise BuildConfigError(f"naming {naming!r} gives {name!r} for {rel}: an output must "
                               "stay inside the output folder")
    return name


def _jobs(found: Mapping[Path, tuple[Path, dict[str, Any]]], out_dir: Path,
          naming: str) -> list[Job]:
    out_root = out_dir.absolute()
    jobs: dict[str, Job] = {}
    for path, (root, opts) in found.items():
        rel = path.relative_to(root) if path.is_relative_to(root) else Path(path.name)
        output = str(out_root / _output_name(rel, naming))
        other = jobs.get(output)
        if other is not None:
            raise BuildConfigError(f"{other.source} and {path} would both be cooked to "
                                   f"{output}")
        jobs[output] = Job(source=str(path), output=output, name=rel.as_posix(), options=opts)
    return sorted(jobs.values(), key=lambda j: (j.output, j.source))


@dataclass(frozen=True)
class Manifest:
    """A build described in a file (TOML): which assets, their options, where outputs go.

    ```toml
    out_dir = "build/assets"          # relative to the manifest's folder
    naming = "{dir}/{stem}.hscene"    # optional
    [options]                         # optional: for every asset
    order = "morton"
    [[assets]]                        # one table per glob; a glob without options is fine
    glob = "props/**/*.glb"           # relative to the manifest's folder ('**' recurses)
    options = { tangents = "always" }
    ```
    An asset matched by several entries takes the options of the last one that matches it
    (later entries refine earlier ones); its root, for the mirrored output path, is the folder
    before the first wildcard of the first entry that matches it.
    """

    path: Path
    out_dir: Path | None
    naming: str
    assets: tuple[tuple[str, dict[str, Any]], ...]

    def jobs(self, out_dir: str | os.PathLike[str] | None = None,
             options: Mapping[str, Any] | None = None) -> list[Job]:
        """The manifest's jobs; `out_dir` and `options` (command line) override its own."""
        target = Path(out_dir) if out_dir is not None else self.out_dir
        if target is None:
            raise BuildConfigError(f"{self.path}: no out_dir in the manifest and no --out-dir")
        base = self.path.parent.absolute()
        found: dict[Path, tuple[Path, dict[str, Any]]] = {}
        for pattern, opts in self.assets:
            merged = normalize_options(options or {}, "command line", opts)
            full = str(base / pattern)
            root = Path(_glob_root(full)) if glob.has_magic(full) else Path(full).parent
            for hit in sorted(Path(p) for p in glob.glob(full, recursive=True)):
                if _is_source_file(hit):
                    found[hit] = (found[hit][0] if hit in found else root, merged)
        return _jobs(found, target, self.naming)


def load_manifest(path: str | os.PathLike[str]) -> Manifest:
    """Parse a manifest; `BuildConfigError` names the file and the key that is wrong."""
    import tomllib

    path = Path(path)
    try:
        data = tomllib.loads(read_regular(path, MAX_MANIFEST_BYTES).decode("utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise BuildConfigError(f"{path}: {exc}") from None
    unknown = set(data) - {"out_dir", "naming", "options", "assets"}
    if unknown:
        raise BuildConfigError(f"{path}: unknown keys {sorted(unknown)}")
    common = normalize_options(_table(data, "options", path), f"{path}: options")
    entries = data.get("assets")
    if not isinstance(entries, list) or not entries:
        raise BuildConfigError(f"{path}: [[assets]] needs at least one entry with a glob")
    assets = []
    for i, entry in enumerate(entries):
        where = f"{path}: assets[{i}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("glob"), str):
            raise BuildConfigError(f"{where} needs a glob string")
        if set(entry) - {"glob", "options"}:
            extra = sorted(set(entry) - {"glob", "options"})
            raise BuildConfigError(f"{where}: unknown keys {extra}")
        assets.append((entry["glob"], normalize_options(_table(entry, "options", path), where,
                                                        common)))
    out_dir = data.get("out_dir")
    naming = data.get("naming", DEFAULT_NAMING)
    if out_dir is not None and not isinstance(out_dir, str) or not isinstance(naming, str):
        raise BuildConfigError(f"{path}: out_dir and naming must be strings")
    return Manifest(path=path, out_dir=(path.parent / out_dir) if out_dir else None,
                    naming=naming, assets=tuple(assets))


def _table(data: Mapping[str, Any], key: str, path: Path) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise BuildConfigError(f"{path}: {key} must be a table")
    return value


__all__ = ["BuildConfigError", "Executor", "Job", "JobResult", "LocalExecutor", "Manifest",
           "OPTIONS", "cook_flags", "cook_options", "discover", "load_manifest",
           "normalize_options", "probe_cache", "run_job", "run_jobs", "skipped_result",
           "worker_died_result"]
