"""`himalaya-cook`: cook glTF into `.hscene`, inspect cooked files.

Exit codes (README.md): 0 ok, 1 invalid input, 2 usage error, 3 internal error.
"""

from __future__ import annotations

import json
import sys
import traceback
from pathlib import Path
from typing import Any

import click

import runtime
from runtime.files import FileId, OutputError, check_output, identities, write_output

from . import __version__
from .build_cli import build_cmd, cache_group, cached_cook
from .errors import CookError, output_error
from .terminal import printable

EXIT_OK, EXIT_INVALID, EXIT_USAGE, EXIT_INTERNAL = 0, 1, 2, 3
# Start-up: every command imports what it needs when it runs (numpy, the cooker's stages, the
# validator, the GPU stack), so `--help` and a cache hit pay for none of them. `runtime` here
# is the package, whose names load on first use.


class _SizeType(click.ParamType):
    """A byte count with an optional binary unit (`cooker.validate.config.parse_size`)."""

    name = "size"

    def convert(self, value: object, param: click.Parameter | None,
                ctx: click.Context | None) -> int:
        from .validate.config import parse_size

        try:
            return parse_size(value if isinstance(value, int) else str(value))
        except ValueError as exc:
            self.fail(str(exc), param, ctx)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="himalaya-cook")
def cli() -> None:
    """Cook glTF 2.0 assets into memory-mappable ray-tracing scene files (.hscene)."""


cli.add_command(build_cmd)
cli.add_command(cache_group)


@cli.command("cook")
@click.argument("source", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Output .hscene path (written atomically).")
@click.option("--order", type=click.Choice(["morton", "source"]), default="morton",
              show_default=True, help="Triangle and TLAS instance order.")
@click.option("--tangents", type=click.Choice(["auto", "always", "never"]), default="auto",
              show_default=True, help="When to generate tangents (auto: where a normal map "
              "needs them and the source has none).")
@click.option("--tangent-method", type=click.Choice(["mikktspace", "fast"]),
              default="mikktspace", show_default=True,
              help="mikktspace: the reference algorithm; fast: per-vertex accumulation.")
@click.option("--uv1", type=click.Choice(["source", "xatlas", "none"]), default="source",
              show_default=True, help="Lightmap UVs: authored TEXCOORD_1 (or zeros), xatlas "
              "for meshes lacking it, or zeros.")
@click.option("--uv1-overwrite", is_flag=True, help="With --uv1 xatlas: unwrap every mesh.")
@click.option("--atlas-resolution", type=click.IntRange(min=0), default=1024, show_default=True,
              help="xatlas atlas size in texels (0: from --atlas-texels-per-unit).")
@click.option("--atlas-padding", type=click.IntRange(min=0), default=2, show_default=True,
              help="Texels between charts.")
@click.option("--atlas-texels-per-unit", type=click.FloatRange(min=0), default=0.0,
              show_default=True, help="Texel density (0: fit the resolution).")
@click.option("--atlas-brute-force", is_flag=True, help="Slower, tighter chart packing.")
@click.option("--atlas-max-chart-iterations", type=click.IntRange(min=1), default=1,
              show_default=True, help="xatlas chart-growing iterations (more: fewer charts).")
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Processes for xatlas.")
@click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Cook cache, shared with `build` (default: $XDG_CACHE_HOME/himalaya/cook); "
              "the xatlas cache goes in its xatlas/ folder.")
@click.option("--no-cache", is_flag=True, help="Neither read nor write the cook and xatlas "
              "caches.")
@click.option("--depfile", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write a Make/Ninja depfile listing every file the cook reads.")
@click.option("--repair", type=click.Choice(["none", "basic", "full"]), default="none",
              show_default=True, help="pymeshlab clean-up per primitive.")
@click.option("--normals", type=click.Choice(["source", "flat", "smooth"]), default="source",
              show_default=True, help="source: authored, flat where missing (glTF); smooth: "
              "angle-weighted where missing; flat: flat everywhere.")
@click.option("--max-elements", type=click.IntRange(min=1), default=None,
              help="Largest accessor count accepted  [default: the cooker's limit].")
@click.option("--max-memory", type=_SizeType(), default=None, metavar="SIZE",
              help="Memory budget the declared work of an asset is charged to before it is "
              "allocated (e.g. 4G, 512M)  [default: 4G].")
@click.option("--no-dedup", is_flag=True, help="Give bit-identical meshes a BLAS each "
              "(default: they share one).")
@click.option("--recover-instances", "recover", default="off", show_default=True,
              metavar="off|exact|on|TOL", callback=lambda c, p, v: _recover(v),
              help="Draw meshes that are another mesh moved, scaled or mirrored as instances "
              "of it: exact, on (1e-5) or TOL, a fraction of the mesh's diagonal.")
@click.option("--scene", "scene", default=None, metavar="N|NAME",
              help="Cook this scene (an index, or a scene's name)  [default: the file's "
              "`scene`, else scene 0].")
@click.option("--keep-unreferenced", is_flag=True, help="Also cook meshes no node of the "
              "scene places (zero instances); by default they are not decoded.")
@click.option("-v", "--verbose", is_flag=True, help="Print per-stage times and statistics.")
@click.option("-q", "--quiet", is_flag=True, help="Print nothing on success (warnings "
              "included).")
def cook_cmd(source: Path, output: Path, order: str, tangents: str, tangent_method: str,
             uv1: str, uv1_overwrite: bool, atlas_resolution: int, atlas_padding: int,
             atlas_texels_per_unit: float, atlas_brute_force: bool,
             atlas_max_chart_iterations: int, jobs: int, cache_dir: Path | None, no_cache: bool,
             depfile: Path | None, repair: str, normals: str, max_elements: int,
             max_memory: int | None, no_dedup: bool, recover: float | None,
             scene: str | None, keep_unreferenced: bool, verbose: bool, quiet: bool) -> None:
    """Cook SOURCE (.gltf or .glb) into OUTPUT (.hscene)."""
    from .cache import default_cache_dir as default_cook_cache
    from .cook import CookOptions
    from .dedup import ShareOptions
    from .fixups import FixupOptions
    from .gltf_io import Limits
    from .uv_atlas import AtlasOptions, default_cache_dir
    from .vertices import VertexOptions

    if max_elements is None:
        max_elements = Limits.max_accessor_elements

    atlas = AtlasOptions(resolution=atlas_resolution, padding=atlas_padding,
                         texels_per_unit=atlas_texels_per_unit, brute_force=atlas_brute_force,
                         max_chart_iterations=atlas_max_chart_iterations)
    prep = FixupOptions(repair=repair, normals=normals, uv1=uv1,  # type: ignore[arg-type]
                          uv1_overwrite=uv1_overwrite, atlas=atlas, jobs=jobs,
                          cache_dir=None if no_cache else (cache_dir / "xatlas" if cache_dir
                                                          else default_cache_dir()))
    options = CookOptions(order=order,  # type: ignore[arg-type]
                          vertex=VertexOptions(tangents=tangents,  # type: ignore[arg-type]
                                               tangent_method=tangent_method),  # type: ignore
                          fixups=prep, limits=Limits(
                              max_accessor_elements=max_elements,
                              max_memory=max_memory or Limits.max_memory),
                          share=ShareOptions(dedup=not no_dedup, recover=recover),
                          progress=not quiet,
                          scene=int(scene) if scene is not None and scene.isdecimal()
                          else scene, keep_unreferenced=keep_unreferenced)
    try:
        report, _ = cached_cook(source, output, options,
                                None if no_cache else (cache_dir or default_cook_cache()),
                                depfile)
    except runtime.SceneFormatError as exc:
        # The writer runs the readers' checker on the cook's own tables: a refusal there is a
        # bug of the cooker, not a fault of the user's input.
        click.echo(f"internal error: E_INTERNAL: {printable(str(source))}: the cooked tables "
                   f"failed the scene checker ({exc.code.value}: {exc.reason}); please report "
                   "it with the file", err=True)
        raise click.exceptions.Exit(EXIT_INTERNAL) from None
    for w in [] if quiet else report.warnings:  # the notices' summary line among them
        click.echo(f"warning: {printable(str(source))}: {printable(w)}", err=True)
    _print_report(report, source, output, verbose, quiet)


def _print_report(report: Any, source: Path, output: Path, verbose: bool, quiet: bool) -> None:
    if verbose:
        total = sum(report.timings.values())
        click.echo(f"{printable(str(source))} -> {printable(str(output))}: "
                   f"{report.file_bytes} bytes in {total * 1000:.1f} ms")
        for stage, seconds in report.timings.items():
            click.echo(f"  {stage:<10} {seconds * 1000:9.2f} ms")
        for stage, values in report.stats.items():
            click.echo(f"  [{stage}] " + ", ".join(f"{k}={_brief(v)}" for k, v in values.items()))
    elif not quiet:
        click.echo(f"{printable(str(output))}: {report.file_bytes} bytes")


def _recover(value: str) -> float | None:
    from .dedup import parse_recover

    try:
        return parse_recover(value)
    except ValueError:
        raise click.BadParameter(f"{value!r}: use off, exact, on or a tolerance >= 0") from None


@cli.command("compile")
@click.argument("level", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Output .hscene path (written atomically, only if the whole level compiles).")
@click.option("--order", type=click.Choice(["morton", "source"]), default="morton",
              show_default=True, help="Triangle and TLAS instance order.")
@click.option("--tangents", type=click.Choice(["auto", "always", "never"]), default="auto",
              show_default=True, help="Every asset's tangents (an asset's options override).")
@click.option("--tangent-method", type=click.Choice(["mikktspace", "fast"]),
              default="mikktspace", show_default=True, help="As for cook.")
@click.option("--no-dedup", is_flag=True, help="Give bit-identical meshes a BLAS each.")
@click.option("--recover-instances", "recover", default="off", show_default=True,
              metavar="off|exact|on|TOL", callback=lambda c, p, v: _recover(v),
              help="As for cook, across every asset of the level.")
@click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Cook cache the assets are served from and stored in (default: "
              "$XDG_CACHE_HOME/himalaya/cook).")
@click.option("--no-cache", is_flag=True, help="Cook every asset in memory.")
@click.option("-v", "--verbose", is_flag=True, help="Print per-stage times and statistics.")
@click.option("-q", "--quiet", is_flag=True, help="Print nothing on success.")
def compile_cmd(level: Path, output: Path, order: str, tangents: str, tangent_method: str,
                no_dedup: bool, recover: float | None, cache_dir: Path | None, no_cache: bool,
                verbose: bool, quiet: bool) -> None:
    """Compile LEVEL (.toml, or .json) with every asset it places into OUTPUT (.hscene)."""
    from .cache import default_cache_dir as default_cook_cache
    from .dedup import ShareOptions
    from .level import LevelOptions, compile_level

    options = LevelOptions(cook={"order": order, "tangents": tangents,
                                 "tangent_method": tangent_method},
                           share=ShareOptions(dedup=not no_dedup, recover=recover),
                           cache_dir=None if no_cache else (cache_dir or default_cook_cache()))
    _, report = compile_level(level, output, options)
    for w in report.warnings:
        click.echo(f"warning: {printable(str(level))}: {w}", err=True)
    _print_report(report, level, output, verbose, quiet)


def _brief(value: object) -> str:
    """Counts print as they are; per-record lists (kept whole in the metadata) as their size."""
    if isinstance(value, list):
        return f"[{len(value)} records]"
    if isinstance(value, dict) and any(isinstance(v, dict | list) for v in value.values()):
        return f"{{{len(value)} entries}}"
    return str(value)


@cli.command("inspect")
@click.argument("scene", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def inspect_cmd(scene: Path, as_json: bool) -> None:
    """Summarise a cooked SCENE file (a malformed one: exit 1 with its E_HSCENE_* code)."""
    summary = inspect_summary(scene)
    if as_json:
        click.echo(json.dumps(summary, sort_keys=True))
        return
    click.echo(f"{printable(str(scene))}  (format v{summary['format_version']}, "
               f"{summary['file_bytes']} bytes, source {printable(str(summary['source']))})")
    for key in ("vertices", "indices", "triangles", "meshes", "instances", "blas_groups",
                "geometries", "tlas_instances", "tlas_duplicates_dropped",
                "dedup_groups_merged", "dedup_bytes_saved", "recovered_instances", "materials",
                "skipped_primitives", "dropped_degenerate_triangles", "flat_normal_primitives"):
        click.echo(f"  {key:<30} {summary[key]}")
    click.echo(f"  {'tangents':<30} {summary['tangents']}")
    for mesh, atlas in sorted(summary["atlases"].items(), key=lambda kv: int(kv[0])):
        click.echo(f"  atlas of mesh {mesh:<16} {atlas['width']}x{atlas['height']}, "
                   f"{atlas['charts']} charts, utilisation {atlas['utilisation']:.3f}")


def inspect_summary(path: Path) -> dict[str, Any]:
    """The `inspect --json` object: counts read from the file's tables and metadata.

    Every metadata key read here is one of `runtime.checks.METADATA_KEYS`, whose types
    `runtime.open` has checked, so a file that opens has a summary."""
    import numpy as np

    from runtime import format as fmt

    with runtime.open(path) as s:
        stats = s.metadata.get("stats", {})
        kinds: dict[str, int] = {}
        for rec in s.metadata.get("primitives", []):
            kinds[str(rec.get("tangents"))] = kinds.get(str(rec.get("tangents")), 0) + 1
        return {
            "format_version": s.version,
            "file_bytes": s.file_size,
            "source": s.metadata.get("source"),
            "vertices": int(s.vertices.shape[0]),
            "indices": int(s.indices.shape[0]),
            "triangles": s.triangle_count,
            "meshes": int(s.meshes.shape[0]),
            "degenerate_meshes": int(np.count_nonzero(
                s.meshes["flags"] & fmt.MeshFlags.DEGENERATE)),
            "instances": int(s.instances.shape[0]),
            "blas_groups": int(np.count_nonzero(s.groups["geometry_count"])),
            "geometries": int(s.geometries.shape[0]),
            "tlas_instances": int(s.tlas_instances.shape[0]),
            "tlas_duplicates_dropped": int(stats.get("compile", {}).get(
                "tlas_duplicates_dropped", 0)),
            "materials": int(s.materials.shape[0]),
            "skipped_primitives": int(stats.get("ingest", {}).get("skipped_primitives", 0)),
            "dropped_degenerate_triangles": int(stats.get("weld", {}).get(
                "dropped_degenerate_triangles", 0)),
            "flat_normal_primitives": int(stats.get("vertices", {}).get(
                "flat_normal_primitives", 0)),
            "tangents": kinds,
            "notices": _notices(s.metadata.get("notices")),
            "scene": _count_or_none(stats.get("traverse", {}).get("scene")),
            "order": s.metadata.get("options", {}).get("order"),
            "atlases": stats.get("prepare", {}).get("atlases", {}),
            **{key: int(stats.get("share", {}).get(key, 0))
               for key in ("dedup_groups_merged", "dedup_bytes_saved", "recovered_instances")},
        }


def _count_or_none(value: object) -> int | None:
    """The cooked scene's index (None: the file had no scene, or the key is not a count)."""
    return value if type(value) is int and value >= 0 else None


def _notices(notices: object) -> dict[str, Any]:
    """What the cook skipped or approximated (`cooker.notices`): counts and lists of names or
    indices. Read defensively instead of through `runtime.checks.METADATA_KEYS` (whose C twin
    every reader shares): anything else in a hand-made file's metadata is left out."""
    if not isinstance(notices, dict):
        return {}

    def plain(v: object) -> bool:
        return isinstance(v, str) or (type(v) is int and v >= 0)

    return {k: v for k, v in notices.items()
            if plain(v) or (isinstance(v, list) and all(plain(x) for x in v))}


@cli.command("validate")
@click.argument("paths", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--format", "fmt_name", type=click.Choice(["text", "json", "junit"]),
              default="text", show_default=True, help="Report format (junit: one testcase "
              "per file).")
@click.option("--fail-on", type=click.Choice(["error", "warning"]), default=None,
              help="Lowest severity that fails the run (exit 1)  [default: error, or config].")
@click.option("--ignore", "ignore", multiple=True, metavar="CODE",
              help="Drop findings with this code (repeatable; codes in docs/VALIDATION.md).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
              help="JSON or TOML file: ignore, fail_on, limits, cook, max_locations.")
@click.option("--max-elements", type=click.IntRange(min=1), default=None,
              help="Largest accessor count accepted  [default: the cooker's limit].")
@click.option("--max-memory", type=_SizeType(), default=None, metavar="SIZE",
              help="Memory budget the declared work of an asset is charged to before it is "
              "allocated (e.g. 4G, 512M)  [default: 4G].")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the report to this file instead of stdout.")
def validate_cmd(paths: tuple[Path, ...], fmt_name: str, fail_on: str | None,
                 ignore: tuple[str, ...], config_path: Path | None, max_elements: int | None,
                 max_memory: int | None, output: Path | None) -> None:
    """Validate glTF/GLB sources and .hscene files (folders recurse).

    Exit 0: clean or only findings below --fail-on; 1: findings at or above it; 2: usage.
    """
    from .validate import (
        RENDERERS,
        ConfigError,
        collect_files,
        exit_code,
        load_config,
        make_config,
        validate_file,
    )

    try:
        values = load_config(config_path) if config_path is not None else None
        config = make_config(values, fail_on=fail_on, ignore=ignore, max_elements=max_elements,
                             max_memory=max_memory)
        found = collect_files(list(paths))
    except ConfigError as exc:
        raise click.UsageError(str(exc)) from None
    if not found:
        raise click.UsageError("no .gltf, .glb or .hscene files found under the given paths")
    # The report never replaces what the run reads: checked before the run against the files
    # and the config, and at the write against the buffers the sources turned out to read too.
    protect = identities([*found, *([config_path] if config_path is not None else [])])
    if output is not None:
        _report_output(output, protect)
    reports = [validate_file(p, config) for p in found]
    text = RENDERERS[fmt_name](reports, config.fail_on)
    if output is not None:
        protect.update(i for r in reports for i in r.inputs)
        _report_output(output, protect, (text + "\n").encode("utf-8", "backslashreplace"))
    else:
        click.echo(text)
    code = exit_code(reports, config.fail_on)
    if code:
        raise click.exceptions.Exit(code)


def _report_output(output: Path, protect: set[FileId], data: bytes | None = None) -> None:
    """Check (`data` None) or write validate's `-o` file, as a coded error when it cannot be."""
    try:
        if data is None:
            check_output(output, protect)
        else:
            write_output(output, data, protect=protect)
    except OutputError as exc:
        raise output_error(str(output), exc) from None


@cli.command("render")
@click.argument("scene", type=click.Path(dir_okay=False, exists=True, path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Output .png path.")
@click.option("--width", type=click.IntRange(min=1, max=16384), default=640, show_default=True)
@click.option("--height", type=click.IntRange(min=1, max=16384), default=480, show_default=True)
@click.option("--mode", type=click.Choice(["normals", "ids", "depth"]), default="normals",
              show_default=True, help="Shading normals, a colour per (instance, geometry), or "
              "the hit distance (white nearest, dark grey farthest, misses black).")
@click.option("--eye", metavar="X,Y,Z", help="Camera position  [default: fitted to the scene].")
@click.option("--target", metavar="X,Y,Z",
              help="Point the camera looks at  [default: the default camera's].")
@click.option("--up", metavar="X,Y,Z", help="Which way is up in the picture  [default: +Y].")
@click.option("--fov", metavar="DEG", help="Vertical field of view in degrees, in "
              "(0, 180)  [default: 40].")
@click.option("--device", "prefer", type=click.Choice(["auto", "lavapipe", "gpu"]),
              default="auto", show_default=True, help="Vulkan device (HIMALAYA_DEVICE overrides).")
def render_cmd(scene: Path, output: Path, width: int, height: int, mode: str, eye: str | None,
               target: str | None, up: str | None, fov: str | None, prefer: str) -> None:
    """Render SCENE (.hscene) to a PNG by tracing one ray per pixel on a Vulkan device.

    The default camera looks at the scene's bounds from a three-quarter view above; where that
    view would see mostly the back of surfaces (a sky dome, a room), it moves inside, looking
    along -Z at the centre of the rest (README, `render`). The camera used is printed as
    options that give it again.
    """
    from runtime.device import DeviceError
    from runtime.render import CameraError, RenderError, View, render
    from runtime.spirv import ShaderBuildError

    try:
        view = View.parse(eye, target, up, fov)
        info = render(scene, output, width, height, mode, prefer, view)  # type: ignore[arg-type]
    except CameraError as exc:  # options that make no camera: a usage error
        raise click.UsageError(str(exc)) from None
    except DeviceError as exc:
        click.echo(f"error: {exc}", err=True)
        raise click.exceptions.Exit(EXIT_INTERNAL) from None
    except RenderError as exc:  # a valid scene no float32 camera frames: the input's limit
        click.echo(f"error: {exc}", err=True)
        raise click.exceptions.Exit(EXIT_INVALID) from None
    except ShaderBuildError as exc:  # an installation without SPIR-V or glslang: say the fix
        click.echo(f"error: {exc}", err=True)
        raise click.exceptions.Exit(EXIT_INVALID) from None
    except OutputError as exc:  # the PNG: a bad path, a full disk, or the scene itself
        raise output_error(str(output), exc) from None
    click.echo(f"{output}: {width}x{height} {mode} on {info['device']}, "
               f"{100 * float(info['hit_fraction']):.1f}% of pixels hit")
    click.echo(f"camera ({info['view']}): {info['camera'].options()}")  # type: ignore[attr-defined]


def main(argv: list[str] | None = None) -> int:
    """Entry point: maps outcomes to the documented exit codes."""
    try:
        rv = cli.main(args=argv, prog_name="himalaya-cook", standalone_mode=False)
    except CookError as exc:
        click.echo(f"error: {printable(str(exc))}", err=True)
        return EXIT_INVALID
    except OutputError as exc:  # an output any command writes (a cache copy included)
        click.echo(f"error: {printable(str(output_error(str(exc.filename or ''), exc)))}",
                   err=True)
        return EXIT_INVALID
    except runtime.SceneFormatError as exc:  # a user's .hscene (inspect, render) is malformed
        click.echo(f"error: {printable(exc.path)}: {exc.code.value}: {exc.reason}", err=True)
        return EXIT_INVALID
    except click.exceptions.Exit as exc:
        return int(exc.exit_code)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        return EXIT_INTERNAL
    except click.ClickException as exc:
        exc.show()
        return EXIT_USAGE
    except Exception as exc:  # a bug of ours, not the user's input
        traceback.print_exc()
        click.echo(f"internal error: {type(exc).__name__}: {exc}", err=True)
        return EXIT_INTERNAL
    # Non-standalone click returns (not raises) the code of a command's ctx.exit(code).
    return rv if isinstance(rv, int) and not isinstance(rv, bool) else EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
