"""The level compile: many assets, placed many times, into one `.hscene`.

Why a stage: a renderer's level is hundreds of asset files placed many times, not one glTF.
`compile_level` reads a level file (TOML, or JSON of the same structure), cooks each distinct
asset once however often it is placed (through the content-addressed cook cache when one is
given), composes every placement's transform with the asset's own scene, and compiles the
union with content dedup and, when asked, baked-instance recovery (`cooker.dedup`) across all
assets, so BLAS memory and build time follow the distinct geometry.

Level file::

    [assets]
    duck = { source = "models/Duck/Duck.gltf" }            # paths relative to the level file
    truck = { source = "truck.glb", options = { tangents = "always" } }
    block = { source = "block.toml" }                       # a level placed as an asset

    [[place]]
    asset = "duck"
    translation = [0, 0, 0]                                 # rotation = [x, y, z, w]; scale
    [[place]]
    asset = "truck"
    matrices = [[1,0,0,0, 0,1,0,0, 0,0,1,0, 5,0,0,1]]       # column-major, any number

Invariants:
* Errors are coded (`E_LEVEL_*`, `E_IO`, `E_LIMIT`) and point at the level file's entry as a
  JSON pointer (`/place/3/rotation`); every asset path is checked and every level read before
  the first cook, and nothing is written unless the whole level compiles.
* An asset is the cooked scene of its file: its mesh placements (the cooked file's instances)
  are composed as ``placement @ asset world``, in float64, in level order (placements in file
  order, matrices in order, then the asset's own placements in order).
* The level's tables are the assets' tables concatenated in first-use order (groups, mesh rows,
  vertices, indices), with bit-identical material rows shared; mesh `group_id`s number the
  groups of the whole level. A level included as an asset contributes its placements, composed
  the same way; a level that includes itself, directly or not, is `E_LEVEL_CYCLE`.
* Deterministic: the same level, assets and options give byte-identical files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime import format as fmt
from runtime.checks import SceneFormatError, check_tables, decode_metadata
from runtime.container import build_scene_bytes, encode_metadata, unpack
from runtime.files import FileTooLarge, read_regular, reason, write_output

from . import __version__
from .compile import SceneLimitError, compile_scene
from .cook import CookOptions, CookReport, cook, fallback_tangents, share_record
from .dedup import ShareOptions, share_groups
from .errors import Code, CookError, output_error
from .group_rows import group_rows
from .scene_graph import Placements, trs_matrices

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 reads TOML through the tomli backport
    import tomli as tomllib

LEVEL_SUFFIXES = (".toml", ".json")
"""An asset whose source ends so is a level, placed with all its placements."""
MAX_LEVEL_BYTES = 64 << 20
MAX_PLACEMENTS = 1 << 24
"""Composed mesh placements of a level, nested levels included (bounded before allocation)."""
MAX_DEPTH = 16
_TRS_KEYS = ("translation", "rotation", "scale")
_PLACE_KEYS = frozenset({"asset", "matrices", *_TRS_KEYS})
_SINGULAR = 1e-12
"""|det| of a placement's 3x3 below this times its largest entry cubed is singular."""
_UNIT_QUATERNION = 1e-3


@dataclass(frozen=True)
class LevelOptions:
    """How every asset is cooked and how the level is compiled."""

    cook: dict[str, Any] = field(default_factory=dict)
    """Cook options every asset starts from (`cooker.build.OPTIONS` keys); an asset's own
    `options` table overrides them."""
    share: ShareOptions = field(default_factory=ShareOptions)
    cache_dir: Path | None = None
    """The cook cache (`cooker.cache`); None cooks every asset in memory."""


@dataclass
class LevelStats:
    """What the level held; the file's metadata records all but the cache counts (a file is
    the same bytes whether its assets came from the cache or not)."""

    levels: int = 0  # level files read, the top one and included ones
    assets: int = 0  # distinct asset cooks
    placements: int = 0  # placement matrices of the top level
    mesh_placements: int = 0  # composed mesh placements, nested levels included
    cache_hits: int = 0
    cache_misses: int = 0

    def recorded(self) -> dict[str, int]:
        out = dataclasses.asdict(self)
        del out["cache_hits"], out["cache_misses"]
        return out


@dataclass(frozen=True)
class _Asset:
    """A cooked asset's tables and its mesh placements (asset-local groups and worlds)."""

    key: str
    name: str
    source: str
    views: dict[fmt.SectionKind, np.ndarray]
    metadata: dict[str, Any]
    input_hash: bytes
    flags: int
    group: np.ndarray  # (J,) asset-local group of each mesh placement
    world: np.ndarray  # (J, 4, 4) float64
    cache: str


@dataclass
class _Block:
    """Composed placements of one cooked asset: its key, asset-local groups, world matrices."""

    key: str
    group: np.ndarray
    world: np.ndarray


@dataclass
class _Compiler:
    options: LevelOptions
    stats: LevelStats = field(default_factory=LevelStats)
    assets: dict[str, _Asset] = field(default_factory=dict)  # by cook key, first-use order
    level_bytes: list[bytes] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


def compile_level(level_path: str | os.PathLike[str],
                  output_path: str | os.PathLike[str] | None,
                  options: LevelOptions | None = None) -> tuple[bytes, CookReport]:
    """Compile `level_path` into one scene; write it atomically when `output_path` is given.

    Raises `CookError` (nothing written) for a bad level file, a missing or bad asset, or a
    composed scene past the format's limits.
    """
    options = options or LevelOptions()
    state = _Compiler(options)
    t0 = time.perf_counter()
    blocks = _flatten(Path(level_path), state, (), np.eye(4)[None])
    state.timings["assets"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    data, stats = _compile(Path(level_path), blocks, state)
    state.timings["compile"] = time.perf_counter() - t0
    if output_path is not None:
        t0 = time.perf_counter()
        try:
            write_output(output_path, data)
        except OSError as exc:
            raise output_error(os.fspath(output_path), exc) from None
        state.timings["write"] = time.perf_counter() - t0
    return data, CookReport(source=str(level_path), file_bytes=len(data), stats=stats,
                            timings=state.timings, warnings=state.warnings)


# --- the level file ---------------------------------------------------------------------------


def _error(code: Code, path: Path, pointer: str, why: str) -> CookError:
    return CookError(code, str(path), pointer, why)


def _escape(name: str) -> str:
    """A JSON pointer token (RFC 6901)."""
    return name.replace("~", "~0").replace("/", "~1")


def read_level(path: Path) -> tuple[bytes, dict[str, Any]]:
    """The level file's bytes and its parsed object (TOML, or JSON for a `.json` file)."""
    try:
        raw = read_regular(path, MAX_LEVEL_BYTES)
    except FileTooLarge:
        raise _error(Code.LIMIT, path, "", f"level file over {MAX_LEVEL_BYTES} bytes") from None
    except OSError as exc:
        raise _error(Code.IO_ERROR, path, "", reason(exc)) from None
    try:
        text = raw.decode("utf-8")
        value = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        # ValueError covers json.JSONDecodeError and tomllib.TOMLDecodeError.
        raise _error(Code.LEVEL_SYNTAX, path, "", f"not a valid "
                     f"{'JSON' if path.suffix.lower() == '.json' else 'TOML'} level: "
                     f"{exc}") from None
    if not isinstance(value, dict):
        raise _error(Code.LEVEL_SCHEMA, path, "", "a level is an object with assets and place")
    return raw, value


@dataclass(frozen=True)
class _Entry:
    name: str
    source: Path
    options: dict[str, Any]


def _assets(path: Path, level: dict[str, Any], base: dict[str, Any]) -> dict[str, _Entry]:
    """The asset table, every source resolved against the level's folder and present."""
    from .build import BuildConfigError, normalize_options

    unknown = sorted(set(level) - {"assets", "place"})
    if unknown:
        raise _error(Code.LEVEL_SCHEMA, path, f"/{_escape(unknown[0])}",
                     "unknown key (a level has assets and place)")
    assets = level.get("assets")
    if not isinstance(assets, dict) or not assets:
        raise _error(Code.LEVEL_SCHEMA, path, "/assets", "must be a non-empty table of assets")
    out: dict[str, _Entry] = {}
    for name, entry in assets.items():  # per asset entry
        ptr = f"/assets/{_escape(name)}"
        if not isinstance(entry, dict):
            raise _error(Code.LEVEL_SCHEMA, path, ptr, "must be a table with a source")
        extra = sorted(set(entry) - {"source", "options"})
        if extra:
            raise _error(Code.LEVEL_SCHEMA, path, f"{ptr}/{_escape(extra[0])}",
                         "unknown key (an asset has source and options)")
        source = entry.get("source")
        if not isinstance(source, str) or not source or "\0" in source:
            raise _error(Code.LEVEL_SCHEMA, path, f"{ptr}/source", "must be a non-empty path")
        file = (path.parent / source) if not os.path.isabs(source) else Path(source)
        if not file.is_file():
            why = "no such file" if not file.exists() else "not a regular file"
            raise _error(Code.IO_ERROR, path, f"{ptr}/source", f"{source}: {why}")
        opts = entry.get("options", {})
        if not isinstance(opts, dict):
            raise _error(Code.LEVEL_SCHEMA, path, f"{ptr}/options", "must be a table")
        try:
            typed = normalize_options(opts, f"{ptr}/options", base=base)
        except BuildConfigError as exc:
            raise _error(Code.LEVEL_SCHEMA, path, f"{ptr}/options", str(exc)) from None
        out[name] = _Entry(name, file, typed)
    return out


def placement_matrices(path: Path, place: Any, ptr: str) -> np.ndarray:
    """(K, 4, 4) float64 matrices of one `[[place]]` entry: `matrices`, or T @ R @ S."""
    if "matrices" in place:
        if any(k in place for k in _TRS_KEYS):
            raise _error(Code.LEVEL_SCHEMA, path, ptr, "give matrices or translation/rotation/"
                         "scale, not both")
        mats = place["matrices"]
        if (not isinstance(mats, list) or not mats or len(mats) > MAX_PLACEMENTS
                or not all(isinstance(m, list) and len(m) == 16 for m in mats)):
            raise _error(Code.LEVEL_SCHEMA, path, f"{ptr}/matrices",
                         f"must be a non-empty array (at most {MAX_PLACEMENTS}) of arrays of 16 "
                         "numbers")
        _numbers(path, [x for m in mats for x in m], f"{ptr}/matrices")
        out = np.asarray(mats, dtype=np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
        _check_transforms(path, out, f"{ptr}/matrices")
        return out
    t = _vector(path, place.get("translation"), 3, f"{ptr}/translation", (0.0, 0.0, 0.0))
    r = _vector(path, place.get("rotation"), 4, f"{ptr}/rotation", (0.0, 0.0, 0.0, 1.0))
    s = _vector(path, place.get("scale"), 3, f"{ptr}/scale", (1.0, 1.0, 1.0))
    if abs(float(np.linalg.norm(r)) - 1.0) > _UNIT_QUATERNION:
        raise _error(Code.LEVEL_TRANSFORM, path, f"{ptr}/rotation",
                     f"not a unit quaternion (length {float(np.linalg.norm(r)):.6g})")
    out = trs_matrices(t[None], r[None], s[None])
    _check_transforms(path, out, ptr)
    return out


def _numbers(path: Path, values: list[Any], ptr: str) -> None:
    if not all(type(v) in (int, float) for v in values):
        raise _error(Code.LEVEL_SCHEMA, path, ptr, "must hold numbers only")


def _vector(path: Path, value: Any, n: int, ptr: str, default: tuple[float, ...]) -> np.ndarray:
    if value is None:
        return np.asarray(default, dtype=np.float64)
    if not isinstance(value, list) or len(value) != n:
        raise _error(Code.LEVEL_SCHEMA, path, ptr, f"must be an array of {n} numbers")
    _numbers(path, value, ptr)
    out = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(out)):
        raise _error(Code.LEVEL_TRANSFORM, path, ptr, "contains NaN or Inf")
    return out


def _check_transforms(path: Path, m: np.ndarray, ptr: str) -> None:
    """Finite, affine (last row 0 0 0 1) and invertible, for every matrix at once."""
    finite = np.isfinite(m).all(axis=(1, 2))
    affine = np.all(m[:, 3, :] == (0.0, 0.0, 0.0, 1.0), axis=1)
    with np.errstate(over="ignore", invalid="ignore"):
        det = np.linalg.det(np.where(finite[:, None, None], m, 0.0)[:, :3, :3])
        size = np.abs(m[:, :3, :3]).max(axis=(1, 2))
        singular = ~(np.abs(det) > _SINGULAR * size ** 3)
    for bad, why in ((~finite, "contains NaN or Inf"),
                     (~affine, "is not affine (its last row must be 0 0 0 1)"),
                     (singular, "is singular (a zero scale or a flattening matrix)")):
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            where = f"{ptr}/{k}" if ptr.endswith("/matrices") else ptr
            raise _error(Code.LEVEL_TRANSFORM, path, where, f"transform {why}")


# --- flattening: levels into blocks of cooked-asset placements ----------------------------------


def _flatten(path: Path, state: _Compiler, stack: tuple[Path, ...], outer: np.ndarray
             ) -> list[_Block]:
    """Every mesh placement of the level at `path` under each of the `outer` matrices."""
    resolved = path.resolve()
    if len(stack) >= MAX_DEPTH:
        raise _error(Code.LIMIT, path, "", f"levels nested deeper than {MAX_DEPTH}")
    raw, level = read_level(path)
    state.level_bytes.append(raw)
    state.stats.levels += 1
    base = _base_options(state)
    entries = _assets(path, level, base)
    places = level.get("place", [])
    if not isinstance(places, list):
        raise _error(Code.LEVEL_SCHEMA, path, "/place", "must be an array of tables")
    checked = []
    for i, place in enumerate(places):  # per [[place]] entry; matrices are checked as arrays
        ptr = f"/place/{i}"
        if not isinstance(place, dict):
            raise _error(Code.LEVEL_SCHEMA, path, ptr, "must be a table")
        extra = sorted(set(place) - _PLACE_KEYS)
        if extra:
            raise _error(Code.LEVEL_SCHEMA, path, f"{ptr}/{_escape(extra[0])}", "unknown key")
        name = place.get("asset")
        if not isinstance(name, str):
            raise _error(Code.LEVEL_SCHEMA, path, f"{ptr}/asset", "must name an asset")
        if name not in entries:
            raise _error(Code.LEVEL_ASSET, path, f"{ptr}/asset",
                         f"no asset {name!r} in [assets]")
        checked.append((entries[name], placement_matrices(path, place, ptr), ptr))
    for entry in entries.values():  # included levels: a cycle is found before any cook
        if entry.source.suffix.lower() in LEVEL_SUFFIXES and (
                entry.source.resolve() in (*stack, resolved)):
            raise _error(Code.LEVEL_CYCLE, path, f"/assets/{_escape(entry.name)}/source",
                         f"{entry.source} includes {path} again")
    if not stack:
        state.stats.placements = sum(m.shape[0] for _, m, _ in checked)
    blocks: list[_Block] = []
    for entry, mats, ptr in checked:  # per placement entry
        worlds = (outer[:, None] @ mats[None]).reshape(-1, 4, 4)
        if entry.source.suffix.lower() in LEVEL_SUFFIXES:
            blocks.extend(_flatten(entry.source, state, (*stack, resolved), worlds))
        else:
            blocks.append(_place(_cooked(entry, state), worlds, state, path, ptr))
    return blocks


def _base_options(state: _Compiler) -> dict[str, Any]:
    from .build import normalize_options

    return normalize_options(state.options.cook, "cook options")


def _place(asset: _Asset, worlds: np.ndarray, state: _Compiler, path: Path, ptr: str) -> _Block:
    """The asset's mesh placements under each of `worlds`, placement-major."""
    count = worlds.shape[0] * asset.group.shape[0]
    state.stats.mesh_placements += count
    if state.stats.mesh_placements > MAX_PLACEMENTS:
        raise _error(Code.LIMIT, path, ptr, f"more than {MAX_PLACEMENTS} mesh placements")
    world = (worlds[:, None] @ asset.world[None]).reshape(-1, 4, 4)
    group = np.tile(asset.group, worlds.shape[0])
    return _Block(asset.key, group, world)


def _cooked(entry: _Entry, state: _Compiler) -> _Asset:
    """The entry's cooked asset: cooked once per (file, options), from the cache if it has it."""
    from .build import cook_options

    options: CookOptions = cook_options(entry.options)
    key = json.dumps([str(entry.source.resolve()), options.canonical()], sort_keys=True)
    if key in state.assets:
        return state.assets[key]
    data, used = _cook_bytes(entry.source, options, state.options.cache_dir)
    state.stats.assets += 1
    state.stats.cache_hits += used == "hit"
    state.stats.cache_misses += used == "miss"
    try:
        header, _, views = unpack(entry.source, data)
        check_tables(views, entry.source)
        metadata = decode_metadata(views[fmt.SectionKind.METADATA], entry.source)
    except SceneFormatError as exc:  # a cache entry that is not a scene: a broken cache
        raise CookError(Code.IO_ERROR, str(entry.source), "", f"cooked asset unreadable: "
                        f"{exc.reason}") from None
    meshes = views[fmt.SectionKind.MESHES]
    inst = views[fmt.SectionKind.INSTANCES]
    # One instance row per (placement, primitive), in traversal order: a placement is the row
    # of its group's first mesh.
    gid = meshes["group_id"].astype(np.int64)
    first = np.full(len(views[fmt.SectionKind.GROUPS]), -1, np.int64)
    first[gid[::-1]] = np.arange(gid.size)[::-1]
    mesh_id = inst["mesh_id"].astype(np.int64)
    rows = np.flatnonzero(first[gid[mesh_id]] == mesh_id) if mesh_id.size else mesh_id
    asset = _Asset(key=key, name=entry.name, source=str(entry.source), views=views,
                   metadata=metadata, input_hash=bytes(header["input_hash"]),
                   flags=int(header["flags"]), group=gid[mesh_id[rows]],
                   world=inst["transform"][rows].astype(np.float64), cache=used)
    state.warnings.extend(f"{entry.name}: {w}" for w in metadata.get("warnings", []))
    state.assets[key] = asset
    return asset


def _cook_bytes(source: Path, options: CookOptions, cache_dir: Path | None) -> tuple[bytes, str]:
    """A cook of `source` (bytes, "hit" | "miss" | "off"), stored in the cache on a miss."""
    from . import cache

    key = None
    if cache_dir is not None:
        try:
            key = cache.cache_key(cache.read_inputs(source), options.canonical())
        except cache.InputsUnknown:
            key = None  # the cook reads the file and reports what is wrong with it
        entry = cache.lookup(cache_dir, key) if key is not None else None
        if entry is not None:
            return entry.data, "hit"
    data, _ = cook(source, None, options)
    if key is not None and cache_dir is not None:
        try:
            cache.store(cache_dir, key, data, cache.triangle_count(data))
        except OSError:
            pass  # a read-only or full cache costs the next run a cook, never this one
    return data, "miss" if cache_dir is not None else "off"


# --- the level's tables -----------------------------------------------------------------------


def _compile(path: Path, blocks: list[_Block], state: _Compiler) -> tuple[bytes, dict[str, Any]]:
    """Concatenate the assets' tables, compose placements, share and compile, pack."""
    K = fmt.SectionKind
    assets = list(state.assets.values())
    group_base = np.cumsum([0] + [len(a.views[K.GROUPS]) for a in assets])
    base_of = {a.key: int(group_base[i]) for i, a in enumerate(assets)}
    materials, material_of = _materials(assets)
    try:
        meshes = _meshes(assets, group_base, material_of)
    except SceneLimitError as exc:
        raise _error(Code.LIMIT, path, "", str(exc)) from None
    vertices = _concat([a.views[K.VERTICES] for a in assets], fmt.VERTEX_DTYPE)
    indices = _concat([a.views[K.INDICES] for a in assets], fmt.INDEX_DTYPE)
    n_groups = int(group_base[-1])
    mesh_base = np.searchsorted(meshes["group_id"].astype(np.int64), np.arange(n_groups + 1))
    group = np.concatenate([b.group + base_of[b.key] for b in blocks]) if blocks else \
        np.zeros(0, np.int64)
    world = np.concatenate([b.world for b in blocks]) if blocks else np.zeros((0, 4, 4))
    if not np.all(np.isfinite(world)) or (world.size and float(np.abs(world).max())
                                          > float(np.finfo(np.float32).max)):
        raise _error(Code.NON_FINITE, path, "/place", "a composed placement transform overflows "
                     "float32, the precision the scene file stores")
    placements = Placements(np.arange(group.size, dtype=np.int64), group.astype(np.int64),
                            world, None)
    records = [r for a in assets for r in a.metadata.get("primitives", [])]
    cook_base = _base_options(state)
    morton = cook_base["order"] == "morton"
    try:
        sharing, share_stats = share_groups(meshes, n_groups, vertices, indices,
                                            _free_tangents(records, meshes.shape[0]),
                                            state.options.share)
        tables, cstats = compile_scene(meshes, mesh_base, placements, materials, morton=morton,
                                       sharing=sharing)
    except SceneLimitError as exc:
        raise _error(Code.LIMIT, path, "", str(exc)) from None
    boxes = tables.instances
    if not (np.isfinite(boxes["aabb_min"]).all() and np.isfinite(boxes["aabb_max"]).all()):
        raise _error(Code.NON_FINITE, path, "/place", "a placed mesh's world bounds overflow "
                     "float32, the precision the scene file stores")
    deduplicated = share_stats.dedup_groups_merged > 0
    recorded = {**_recorded_cook(cook_base), **state.options.share.canonical(),
                **({"dedup": True} if deduplicated else {})}
    stats = {"level": state.stats.recorded(), "compile": dataclasses.asdict(cstats),
             **share_record(share_stats, state.options.share)}
    metadata = {
        "source": path.name,
        "cooker": {"name": "himalaya-cook", "version": __version__},
        "options": recorded,
        "stats": stats,
        "assets": [{"name": a.name, "source": os.path.relpath(a.source, path.parent),
                    "input_hash": a.input_hash.hex(), "first_group": int(group_base[i]),
                    "groups": int(group_base[i + 1] - group_base[i])}
                   for i, a in enumerate(assets)],
        "primitives": records,
        "warnings": state.warnings,
    }
    section_tables = {
        K.VERTICES: vertices, K.INDICES: indices, K.MESHES: meshes,
        K.INSTANCES: tables.instances, K.GROUPS: tables.groups, K.GEOMETRIES: tables.geometries,
        K.TLAS_INSTANCES: tables.tlas_instances, K.MATERIALS: materials,
        K.METADATA: encode_metadata(metadata),
    }
    all_morton = morton and all(a.flags & fmt.HeaderFlags.MORTON_ORDER for a in assets)
    flags = int(fmt.HeaderFlags.MORTON_ORDER) if all_morton else 0
    report_stats = {**stats, "level": dataclasses.asdict(state.stats)}
    return build_scene_bytes(section_tables, flags=flags,
                             input_hash=_level_hash(state, assets, recorded)), report_stats


def _recorded_cook(options: dict[str, Any]) -> dict[str, Any]:
    from .build import cook_options

    return cook_options(options).recorded(False)


def _free_tangents(records: list[dict[str, Any]], rows: int) -> np.ndarray:
    out = fallback_tangents(records)
    if out.shape[0] != rows:  # metadata without one record per mesh: compare every tangent
        return np.zeros(rows, dtype=bool)
    return out


def _materials(assets: list[_Asset]) -> tuple[np.ndarray, list[np.ndarray]]:
    """The level's material table (bit-identical rows shared) and each asset's row map."""
    parts = [np.asarray(a.views[fmt.SectionKind.MATERIALS]) for a in assets]
    table = _concat(parts, fmt.MATERIAL_DTYPE)
    if table.shape[0] == 0:
        return table, [np.zeros(0, np.int64) for _ in assets]
    first, ids = group_rows(table)
    offsets = np.cumsum([0] + [p.shape[0] for p in parts])
    return table[first], [ids[offsets[i]:offsets[i + 1]] for i in range(len(parts))]


def _meshes(assets: list[_Asset], group_base: np.ndarray,
            material_of: list[np.ndarray]) -> np.ndarray:
    """The mesh tables concatenated: ranges re-based, groups and materials renumbered."""
    parts = []
    for i, a in enumerate(assets):  # per asset
        m = np.array(a.views[fmt.SectionKind.MESHES])
        m["group_id"] = m["group_id"].astype(np.int64) + group_base[i]
        if m.shape[0]:
            m["material_id"] = material_of[i][m["material_id"].astype(np.int64)]
        parts.append(m)
    meshes = _concat(parts, fmt.MESH_DTYPE)
    vc = meshes["vertex_count"].astype(np.int64)
    ic = meshes["index_count"].astype(np.int64)
    if vc.sum() >= 1 << 32 or ic.sum() >= 1 << 32:
        raise SceneLimitError("the level has 2^32 or more vertices or indices (u32 ranges)")
    meshes["first_vertex"] = np.cumsum(vc) - vc
    meshes["first_index"] = np.cumsum(ic) - ic
    return meshes


def _concat(parts: list[np.ndarray], dtype: np.dtype) -> np.ndarray:
    return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(0, dtype)


def _level_hash(state: _Compiler, assets: list[_Asset], recorded: dict[str, Any]) -> bytes:
    """SHA-256 over the level files read, each asset's own input hash and the options."""
    h = hashlib.sha256(b"himalaya-cook level v1\0")
    for raw in state.level_bytes:
        h.update(len(raw).to_bytes(8, "little"))
        h.update(raw)
    for a in assets:
        h.update(a.input_hash)
    h.update(json.dumps(recorded, sort_keys=True).encode())
    return h.digest()


__all__ = ["LevelOptions", "LevelStats", "compile_level", "placement_matrices", "read_level"]
