"""The `build` and `cache` commands, and the cache and depfile options of `cook`.

Why apart from `cooker.cli`: these commands import only click at start-up (the CLI's start-up
budget), and the engine (`cooker.build`), the cache and the cooker itself when they run. What
they print: on a terminal a live bar (tqdm: counts, throughput, ETA), in a log one line per
asset, nothing with `-q` but failures; reports (`--report` JSON, `--junit` XML) hold one record
per asset in the jobs' order (sorted by output), identical between equal runs but for times.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from .terminal import printable

if TYPE_CHECKING:
    from .build import Job, JobResult
    from .cook import CookOptions, CookReport

EXIT_OK, EXIT_INVALID, EXIT_USAGE, EXIT_INTERNAL = 0, 1, 2, 3


# --- cook through the cache -------------------------------------------------------------------


def cached_cook(source: Path, output: Path, options: CookOptions, cache_dir: Path | None,
                depfile: Path | None = None) -> tuple[CookReport, str]:
    """`cook` with the build's cache: (the report, "hit" | "miss" | "off").

    A hit writes the stored file (verified) without cooking; its report has the stored size and
    warnings and no stage statistics. The depfile lists the files the cook reads either way.
    """
    from runtime.files import identities

    from . import cache
    from .cook import CookReport, cook

    inputs = key = None
    try:
        inputs = cache.read_inputs(source, options.limits.max_file_bytes,
                                   options.limits.max_buffer_bytes, options.limits.max_memory)
        key = cache.cache_key(inputs, options.canonical()) if cache_dir is not None else None
    except cache.InputsUnknown:
        pass  # the cook reads the file itself and reports what is wrong with it
    if key is not None and cache_dir is not None and inputs is not None:
        t0 = time.perf_counter()
        entry = cache.lookup(cache_dir, key)
        if entry is not None:
            _materialize(entry, output, identities(inputs.files))
            _depfile(depfile, output, inputs)
            report = CookReport(source=str(source), file_bytes=len(entry.data), stats={},
                                timings={"cache": time.perf_counter() - t0},
                                warnings=list(entry.warnings))
            return report, "hit"
    data, report = cook(source, output, options)
    if key is not None and cache_dir is not None:
        try:
            cache.store(cache_dir, key, data, cache.triangle_count(data), report.warnings)
        except OSError:
            pass  # a read-only or full cache costs the next run a cook, never this one
    _depfile(depfile, output, inputs if inputs is not None else None, source)
    return report, "miss" if cache_dir is not None else "off"


def _materialize(entry: Any, output: Path, protect: set[tuple[int, int]]) -> None:
    """A hit's output, refused as the cook refuses it (E_OUTPUT_IS_INPUT, E_IO: exit 1)."""
    from runtime.files import OutputError

    from . import cache
    from .errors import output_error

    try:
        cache.materialize(entry, output, protect=protect)
    except OutputError as exc:
        raise output_error(str(output), exc) from None


def _depfile(depfile: Path | None, output: Path, inputs: Any, source: Path | None = None
             ) -> None:
    if depfile is None:
        return
    from .depfile import write_depfile

    files = list(inputs.files) if inputs is not None else [source]
    try:
        write_depfile(depfile, output, files)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None


# --- build ------------------------------------------------------------------------------------


def _parse_sets(values: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in values:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise click.BadParameter(f"{item!r} is not KEY=VALUE", param_hint="--set")
        out[key.strip()] = value.strip()
    return out


@click.command("build")
@click.argument("sources", nargs=-1, type=click.Path(path_type=str))
@click.option("--manifest", type=click.Path(dir_okay=False, path_type=Path),
              help="A TOML manifest: asset globs, cook options per glob, out_dir, naming.")
@click.option("--out-dir", type=click.Path(file_okay=False, path_type=Path),
              help="Folder the outputs go to, mirroring the source tree (NAME.hscene).")
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=None,
              help="Worker processes  [default: the machine's cores; 1: in this process].")
@click.option("-s", "--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="A cook option for every asset (repeatable): order=source, tangents=always, "
                   "uv1=xatlas, ... (the manifest's option keys).")
@click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Cook cache  [default: $XDG_CACHE_HOME/himalaya/cook].")
@click.option("--no-cache", is_flag=True, help="Neither read nor write the cache.")
@click.option("--fail-fast", is_flag=True, help="Stop at the first failed asset.")
@click.option("--report", "report_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write a JSON report: one record per asset.")
@click.option("--junit", "junit_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write a JUnit XML report: one testcase per asset.")
@click.option("--ninja", "ninja_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write a ninja file cooking these assets (one `cook` edge with a depfile "
                   "per asset) instead of building.")
@click.option("--scheduler", metavar="tcp://HOST:PORT", default=None,
              help="Cook on the Dask cluster of this scheduler, one task per asset (needs the "
                   "'cluster' extra; sources, --out-dir and the cache on shared storage).")
@click.option("-q", "--quiet", is_flag=True, help="Print nothing but failures.")
def build_cmd(sources: tuple[str, ...], manifest: Path | None, out_dir: Path | None,
              jobs: int | None, sets: tuple[str, ...], cache_dir: Path | None, no_cache: bool,
              fail_fast: bool, report_path: Path | None, junit_path: Path | None,
              ninja_path: Path | None, scheduler: str | None, quiet: bool) -> None:
    """Cook every SOURCE (files, folders recursively, globs) or a --manifest into --out-dir.

    A bad asset is reported with its coded error and the others still build. Exit 0: all
    built; 1: an asset failed; 2: usage; 3: an internal error on some asset.
    """
    if scheduler is not None and (jobs is not None or ninja_path is not None):
        raise click.UsageError("--scheduler cooks on a cluster's workers: it takes neither "
                               "--jobs nor --ninja")
    job_list = _jobs(sources, manifest, out_dir, _parse_sets(sets))
    cache_root = None if no_cache else (cache_dir or _default_cache())
    if ninja_path is not None:
        _write_ninja(ninja_path, job_list, cache_dir, no_cache)
        if not quiet:
            click.echo(f"{ninja_path}: {len(job_list)} cook edges")
        return
    results, seconds = _execute(job_list, jobs, cache_root, fail_fast, quiet, scheduler)
    root = _out_root(job_list, out_dir, manifest)
    if report_path is not None:
        _write_report(report_path, json_report(results, root, seconds))
    if junit_path is not None:
        _write_report(junit_path, junit_report(results, seconds))
    failed = [r for r in results if r.failed]
    if not quiet:
        click.echo(_summary_line(results, seconds))
    if any(r.status == "error" for r in results):
        raise click.exceptions.Exit(EXIT_INTERNAL)
    if failed:
        raise click.exceptions.Exit(EXIT_INVALID)


def _default_cache() -> Path:
    from .cache import default_cache_dir

    return default_cache_dir()


def _jobs(sources: Sequence[str], manifest: Path | None, out_dir: Path | None,
          sets: dict[str, str]) -> list[Job]:
    from .build import BuildConfigError, discover, load_manifest

    try:
        if manifest is not None:
            if sources:
                raise BuildConfigError("give SOURCE arguments or --manifest, not both")
            job_list = load_manifest(manifest).jobs(out_dir, sets)
        else:
            if not sources:
                raise BuildConfigError("no SOURCE given (files, folders, globs or --manifest)")
            if out_dir is None:
                raise BuildConfigError("--out-dir is required without a manifest")
            job_list = discover(sources, out_dir, sets)
    except BuildConfigError as exc:
        raise click.UsageError(str(exc)) from None
    if not job_list:
        raise click.UsageError("no .gltf or .glb files found under the given sources")
    return job_list


def _out_root(job_list: Sequence[Job], out_dir: Path | None, manifest: Path | None) -> Path:
    if out_dir is not None:
        return out_dir.absolute()
    from .build import load_manifest

    found = load_manifest(manifest).out_dir if manifest is not None else None
    return found.absolute() if found is not None else Path.cwd()


def _execute(job_list: list[Job], jobs: int | None, cache_root: Path | None, fail_fast: bool,
             quiet: bool, scheduler: str | None = None) -> tuple[list[JobResult], float]:
    from .build import LocalExecutor, run_jobs
    from .cluster import ClusterError  # cooker.cluster imports dask only when it connects

    t0 = time.perf_counter()
    client = None
    if scheduler is None:
        executor: Any = LocalExecutor(jobs)
    else:
        from .cluster import DaskExecutor, connect

        try:
            client = connect(scheduler)
        except ClusterError as exc:
            raise click.UsageError(str(exc)) from None
        executor = DaskExecutor(client)
    progress = Progress(len(job_list), quiet)
    try:
        if client is not None:  # before the cache is probed: a refused cluster writes nothing
            executor.check(job_list, str(cache_root) if cache_root is not None else None)
        results = run_jobs(job_list, executor,
                           str(cache_root) if cache_root is not None else None,
                           fail_fast=fail_fast, on_result=progress.update)
    except ClusterError as exc:  # the workers cannot run this build (checked before any cook)
        raise click.UsageError(str(exc)) from None
    finally:
        progress.close()
        if client is not None:
            client.close()
    return results, time.perf_counter() - t0


def _write_ninja(path: Path, job_list: list[Job], cache_dir: Path | None, no_cache: bool
                 ) -> None:
    from .depfile import write_ninja

    args = ["--no-cache"] if no_cache else (["--cache-dir", str(cache_dir.absolute())]
                                            if cache_dir is not None else [])
    try:
        write_ninja(path, job_list, [sys.executable, "-m", "cooker.cli"], args)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None


def _write_report(path: Path, text: str) -> None:
    from runtime.files import OutputError, write_output

    from .errors import output_error

    try:
        write_output(path, text.encode("utf-8", "backslashreplace"))
    except OutputError as exc:
        raise output_error(str(path), exc) from None


# --- progress ---------------------------------------------------------------------------------


class Progress:
    """A tqdm bar on a terminal (stderr), one line per asset otherwise, failures always."""

    def __init__(self, total: int, quiet: bool) -> None:
        self.total = total
        self.quiet = quiet
        self.done = 0
        self.counts = {"ok": 0, "failed": 0, "hit": 0}
        self.bar: Any = None
        if not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            # A terminal reporting no size (some ptys) would hide the bar: assume 80x24.
            try:
                sized = os.get_terminal_size(sys.stderr.fileno()).columns > 0
            except OSError:
                sized = False
            self.bar = tqdm(total=total, unit="asset", file=sys.stderr, dynamic_ncols=sized,
                            ncols=None if sized else 80, nrows=None if sized else 24)

    def update(self, result: JobResult) -> None:
        self.done += 1
        if result.failed or result.status == "ok":
            self.counts["failed" if result.failed else "ok"] += 1
        self.counts["hit"] += result.cache == "hit"
        line = self._line(result)
        if self.bar is not None:
            if result.failed:
                self.bar.write(line, file=sys.stderr)
            self.bar.set_postfix(ok=self.counts["ok"], failed=self.counts["failed"],
                                 hits=self.counts["hit"], refresh=False)
            self.bar.update(1)
        elif result.failed:
            click.echo(line, err=True)
        elif not self.quiet and result.status != "skipped":
            click.echo(line)

    def _line(self, r: JobResult) -> str:
        where = f"[{self.done}/{self.total}]"
        if r.failed:
            return f"{where} FAILED {r.code} {printable(r.name)}: {printable(r.message or '')}"
        return (f"{where} {r.status} {r.cache:<4} {r.seconds:8.3f}s {printable(r.name)}: "
                f"{r.triangles} triangles, {r.output_bytes} bytes")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _summary_line(results: Sequence[JobResult], seconds: float) -> str:
    n = len(results)
    ok = sum(r.status == "ok" for r in results)
    failed = sum(r.failed for r in results)
    skipped = sum(r.status == "skipped" for r in results)
    hits = sum(r.cache == "hit" for r in results)
    rate = n / seconds if seconds > 0 else 0.0
    return (f"built {ok}/{n} assets ({hits} from the cache), {failed} failed"
            + (f", {skipped} skipped" if skipped else "") + f" in {seconds:.2f} s "
            f"({rate:.1f} assets/s)")


# --- reports ----------------------------------------------------------------------------------


def _record(r: JobResult, root: Path) -> dict[str, Any]:
    out = Path(r.output)
    return {"asset": r.name, "source": r.source,
            "output": out.relative_to(root).as_posix() if out.is_relative_to(root) else r.output,
            "status": r.status, "code": r.code, "message": r.message, "cache": r.cache,
            "seconds": r.seconds, "triangles": r.triangles, "output_bytes": r.output_bytes,
            "warnings": r.warnings}


def report_summary(results: Sequence[JobResult], seconds: float) -> dict[str, Any]:
    return {"assets": len(results), "ok": sum(r.status == "ok" for r in results),
            "failed": sum(r.failed for r in results),
            "skipped": sum(r.status == "skipped" for r in results),
            "cache_hits": sum(r.cache == "hit" for r in results),
            "cache_misses": sum(r.cache == "miss" for r in results),
            "seconds": round(seconds, 6)}


def json_report(results: Sequence[JobResult], out_root: Path, seconds: float) -> str:
    """One record per asset in job order; outputs relative to the output folder."""
    doc = {"summary": report_summary(results, seconds),
           "assets": [_record(r, out_root) for r in results]}
    return json.dumps(doc, indent=2, sort_keys=True, ensure_ascii=True) + "\n"


def junit_report(results: Sequence[JobResult], seconds: float) -> str:
    """One testcase per asset: a failure (type = the error code), skipped, or a pass."""
    import xml.etree.ElementTree as ET

    from .validate.reports import xml_safe

    s = report_summary(results, seconds)
    suite = ET.Element("testsuite", name="himalaya-cook build", tests=str(s["assets"]),
                       failures=str(s["failed"]), errors="0", skipped=str(s["skipped"]),
                       time=f"{seconds:.6f}")
    for r in results:
        case = ET.SubElement(suite, "testcase", classname="himalaya-cook.build",
                             name=xml_safe(r.name), time=f"{r.seconds:.6f}")
        if r.failed:
            fail = ET.SubElement(case, "failure", type=r.code or "",
                                 message=xml_safe(f"{r.code}: {r.message or ''}"))
            fail.text = xml_safe(r.message or "")
        elif r.status == "skipped":
            ET.SubElement(case, "skipped", message="not run: an earlier asset failed "
                          "(--fail-fast)")
        else:
            ET.SubElement(case, "system-out").text = xml_safe(
                f"cache {r.cache}, {r.triangles} triangles, {r.output_bytes} bytes"
                + "".join(f"\nwarning: {w}" for w in r.warnings))
    root = ET.Element("testsuites", tests=str(s["assets"]), failures=str(s["failed"]))
    root.append(suite)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") \
        + "\n"


# --- cache ------------------------------------------------------------------------------------


@click.group("cache")
def cache_group() -> None:
    """Inspect or shrink the cook cache."""


@cache_group.command("stats")
@click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Cook cache  [default: $XDG_CACHE_HOME/himalaya/cook].")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def cache_stats_cmd(cache_dir: Path | None, as_json: bool) -> None:
    """Entries, bytes and last use of the cook cache."""
    from .cache import stats

    s = stats(cache_dir or _default_cache())
    if as_json:
        click.echo(json.dumps(s.as_dict(), sort_keys=True))
        return
    click.echo(f"{s.path}: {s.entries} entries, {_size(s.bytes)}")
    if s.stale_entries:
        click.echo(f"  {s.stale_entries} entries ({_size(s.stale_bytes)}) from other cooker "
                   "versions (prune evicts them first once unused)")
    if s.orphan_files:
        click.echo(f"  {s.orphan_files} leftover files of interrupted writes")
    if s.oldest_use is not None and s.newest_use is not None:
        click.echo(f"  last use: oldest {_when(s.oldest_use)}, newest {_when(s.newest_use)}")


@cache_group.command("prune")
@click.option("--max-size", required=True, metavar="SIZE",
              help="Evict least-recently-used entries until the cache holds at most SIZE "
                   "(bytes, or with K, M, G, T: binary units; 0 empties it).")
@click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Cook cache  [default: $XDG_CACHE_HOME/himalaya/cook].")
def cache_prune_cmd(max_size: str, cache_dir: Path | None) -> None:
    """Shrink the cook cache to --max-size, least recently used entries first."""
    from .cache import parse_size, prune

    try:
        limit = parse_size(max_size)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--max-size") from None
    r = prune(cache_dir or _default_cache(), limit)
    click.echo(f"removed {r.removed_entries} entries ({_size(r.removed_bytes)}) and "
               f"{r.removed_orphans} leftover files; kept {r.kept_entries} entries "
               f"({_size(r.kept_bytes)})")


def _size(n: int) -> str:
    value = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024:
            return f"{int(value)} B" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    return f"{value:.1f} TiB"


def _when(stamp: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(stamp))


__all__ = ["build_cmd", "cache_group", "cached_cook", "json_report", "junit_report"]
