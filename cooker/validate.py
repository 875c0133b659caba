"""`himalaya-cook validate`: stable, machine-readable verdicts on glTF sources and .hscene files.

Why it reuses the cooker instead of a second decoder: a verdict is only useful in CI if "valid"
means "the cook will accept it". So sources go through the cooker's own trust boundary
(`gltf_io.load`), accessor decoder (`AccessorReader`), primitive reader (`ingest`) and scene walk
(`scene_graph.traverse`); every `CookError` becomes an error finding under the cooker's code.
On top of that come the checks the cooker repairs or tolerates silently (non-unit normals,
tangent w, degenerate triangles, skipped primitives, unused objects, BLAS facts) and, when no
error was found, a full in-memory cook so that nothing the later stages refuse slips through.
Cooked files go through `runtime.open` (structure, CRCs, ranges) plus AABB containment.

Invariants:
* One bad primitive does not hide the next: primitives are read one by one, each error recorded.
* Findings are aggregated per code and pointer (see `cooker.findings`); element-level checks are
  vectorized over the accessor, never a Python loop per vertex or triangle.
* `validate_file` never raises for bad input; an unexpected exception from the cooker is itself
  reported (E_INTERNAL), so one broken asset cannot stop a CI run over a thousand.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

import numpy as np

from runtime import format as fmt

from .accessors import AccessorReader
from .errors import Code, CookError
from .findings import CODES, Finding, Findings, Severity
from .gltf_io import SUPPORTED_EXTENSIONS, Document, Limits, _resolve_inside, _split_glb, load
from .ingest import IngestStats, SourcePrimitive, _read_primitive
from .scene_graph import INSTANCING, Placements, traverse

SOURCE_SUFFIXES = (".gltf", ".glb")
SCENE_SUFFIXES = (fmt.FILE_EXTENSION,)
UNIT_TOLERANCE = 0.00674
"""|length - 1| above this is a non-unit normal: glTF-Validator's threshold, slightly above the
largest error of signed 8-bit quantization (so KHR_mesh_quantization normals pass)."""
ZERO_AREA_RELATIVE = float(np.finfo(np.float32).eps)
"""|cross(e1, e2)| <= eps * longest_edge^2: collinear within float32 resolution."""


class ConfigError(ValueError):
    """A bad --config file or option value: a usage error (exit 2), not a finding."""


@dataclass(frozen=True)
class ValidateConfig:
    fail_on: Severity = Severity.ERROR
    ignore: frozenset[str] = frozenset()
    limits: Limits = field(default_factory=Limits)
    cook: bool = True
    """Run the full cook in memory when no error was found (catches late-stage refusals)."""
    max_locations: int = 5


@dataclass
class FileReport:
    file: str
    kind: str  # "source" or "scene"
    findings: list[Finding]
    seconds: float

    def failing(self, fail_on: Severity) -> list[Finding]:
        return [f for f in self.findings if f.severity >= fail_on]


# --------------------------------------------------------------------------- configuration

_CONFIG_KEYS = {"ignore", "fail_on", "limits", "cook", "max_locations"}


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Parse a JSON or TOML config file (by suffix; .toml is TOML, anything else JSON)."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror or exc}") from None
    try:
        if path.suffix.lower() == ".toml":
            try:
                import tomllib
            except ImportError:  # Python 3.10
                raise ConfigError("TOML configs need Python 3.11 (tomllib); use JSON") from None
            data = tomllib.loads(text.decode("utf-8"))
        else:
            data = json.loads(text.decode("utf-8"))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"config {path} does not parse: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config {path} must be an object/table")
    unknown = set(data) - _CONFIG_KEYS
    if unknown:
        raise ConfigError(f"config {path}: unknown keys {sorted(unknown)} "
                          f"(allowed: {sorted(_CONFIG_KEYS)})")
    return data


def make_config(file_values: dict[str, Any] | None = None, *, fail_on: str | None = None,
                ignore: tuple[str, ...] = (), max_elements: int | None = None) -> ValidateConfig:
    """Config file values, then command-line values on top (CLI wins; ignore lists add up)."""
    v = dict(file_values or {})
    cfg = ValidateConfig()
    try:
        sev = Severity.parse(fail_on or v.get("fail_on", "error"))
    except (ValueError, AttributeError) as exc:
        raise ConfigError(str(exc)) from None
    if sev == Severity.INFO:
        raise ConfigError("fail_on must be error or warning")
    codes = list(v.get("ignore", []))
    if not all(isinstance(c, str) for c in codes):
        raise ConfigError("ignore must be a list of code strings")
    codes += list(ignore)
    unknown = [c for c in codes if c not in CODES]
    if unknown:
        raise ConfigError(f"unknown codes in ignore: {unknown} (see docs/VALIDATION.md)")
    limits_in = v.get("limits", {})
    names = {f.name for f in fields(Limits)}
    if not isinstance(limits_in, dict) or set(limits_in) - names or not all(
            isinstance(x, int) and not isinstance(x, bool) and x >= 1
            for x in limits_in.values()):
        raise ConfigError(f"limits must map {sorted(names)} to integers >= 1")
    limits = replace(cfg.limits, **limits_in)
    if max_elements is not None:
        limits = replace(limits, max_accessor_elements=max_elements)
    cook = v.get("cook", True)
    max_loc = v.get("max_locations", 5)
    if not isinstance(cook, bool) or not isinstance(max_loc, int) or max_loc < 0:
        raise ConfigError("cook must be a boolean and max_locations an integer >= 0")
    return ValidateConfig(fail_on=sev, ignore=frozenset(codes), limits=limits, cook=cook,
                          max_locations=max_loc)


# --------------------------------------------------------------------------- file discovery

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
    if path.suffix.lower() in SCENE_SUFFIXES:
        return True
    if path.suffix.lower() in SOURCE_SUFFIXES:
        return False
    try:
        with path.open("rb") as f:
            return f.read(len(fmt.MAGIC)) == fmt.MAGIC
    except OSError:
        return False


def validate_file(path: str | os.PathLike[str], config: ValidateConfig | None = None
                  ) -> FileReport:
    config = config or ValidateConfig()
    path = Path(path)
    t0 = time.perf_counter()
    scene = is_scene_file(path)
    out = validate_scene(path, config) if scene else validate_source(path, config)
    findings = [f for f in out.items() if f.code not in config.ignore]
    return FileReport(str(path), "scene" if scene else "source", findings,
                      time.perf_counter() - t0)


def validate_paths(paths: list[str | os.PathLike[str]], config: ValidateConfig | None = None
                   ) -> list[FileReport]:
    return [validate_file(p, config) for p in collect_files(paths)]


# --------------------------------------------------------------------------- glTF sources

def validate_source(path: Path, config: ValidateConfig) -> Findings:
    out = Findings(str(path), config.max_locations)
    try:
        doc = load(path, config.limits)
    except CookError as exc:
        out.add_error(exc)
        return out
    try:
        _validate_document(doc, config, out)
    except CookError as exc:
        out.add_error(exc)
    except Exception as exc:  # a cooker bug must not crash a CI run
        out.add("E_INTERNAL", "", _internal(exc))
    if config.cook and not out.has_errors():
        from .pipeline import CookOptions, cook

        try:
            cook(path, None, CookOptions(limits=config.limits))
        except CookError as exc:
            out.add_error(exc)
        except Exception as exc:
            out.add("E_INTERNAL", "", "cook: " + _internal(exc))
    return out


def _internal(exc: BaseException) -> str:
    """Type, message and innermost frame: enough for a bug report without a traceback."""
    import traceback

    tb = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
    return f"{type(exc).__name__}: {exc}{where}"


def _raw_json(doc: Document) -> dict[str, Any]:
    """The JSON object as parsed (pygltflib drops what it does not model); load() accepted it."""
    raw = doc.source_bytes
    if raw[:4] == b"glTF":
        raw = _split_glb(raw, str(doc.path))[0]
    return json.loads(raw.decode("utf-8-sig"))


def _validate_document(doc: Document, config: ValidateConfig, out: Findings) -> None:
    obj = _raw_json(doc)
    _check_extensions(obj, out)
    _check_references(obj, out)
    _check_images(doc, obj, out)
    reader = AccessorReader(doc)
    for i in range(len(doc.gltf.accessors or [])):
        try:
            raw = reader.raw(i, f"/accessors/{i}")
        except CookError as exc:
            if exc.code != Code.ACCESSOR:  # type rules apply only where geometry uses them
                out.add_error(exc)
            continue
        _check_bounds(obj["accessors"][i], raw, f"/accessors/{i}", out)
    prims = _read_primitives(doc, reader, out)
    for src in prims:
        _check_primitive(doc, reader, src, out)
    try:
        placements, _ = traverse(doc, reader)
    except CookError as exc:
        out.add_error(exc)
        placements = None
    _check_usage(doc, obj, placements, out)
    _check_groups(doc, prims, placements, out)


def _check_bounds(acc: dict[str, Any], raw: np.ndarray, ptr: str, out: Findings) -> None:
    """Declared min/max must equal the data's (in the accessor's own component type, sparse
    values included): glTF requires it and renderers cull and quantize by these bounds."""
    data = raw.astype(np.float64)
    for key, actual in (("min", data.min(axis=0)), ("max", data.max(axis=0))):
        declared = acc.get(key)
        if declared is None:
            continue
        if not isinstance(declared, list) or len(declared) != raw.shape[1] or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in declared):
            out.add(Code.SCHEMA.value, f"{ptr}/{key}", f"must be {raw.shape[1]} numbers")
            continue
        want = np.asarray(declared, dtype=np.float64).astype(raw.dtype).astype(np.float64)
        bad = want != actual
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            out.add("E_MIN_MAX", f"{ptr}/{key}", f"declared {key} {declared[k]!r} of component "
                    f"{k} != the data's {actual[k]!r}", count=int(bad.sum()))


def _check_extensions(obj: dict[str, Any], out: Findings) -> None:
    required = set(obj.get("extensionsRequired", []))
    for i, ext in enumerate(obj.get("extensionsUsed", [])):
        if ext not in SUPPORTED_EXTENSIONS and ext not in required:
            out.add("W_EXTENSION_IGNORED", f"/extensionsUsed/{i}",
                    f"{ext} is used but the cooker ignores it (geometry read without it)")


# (array, dotted property, target array, property holds a list)
_REFERENCES = (
    ("scenes", "nodes", "nodes", True),
    ("nodes", "children", "nodes", True),
    ("nodes", "mesh", "meshes", False),
    ("nodes", "camera", "cameras", False),
    ("nodes", "skin", "skins", False),
    ("skins", "joints", "nodes", True),
    ("skins", "skeleton", "nodes", False),
    ("skins", "inverseBindMatrices", "accessors", False),
    ("textures", "source", "images", False),
    ("textures", "sampler", "samplers", False),
    ("images", "bufferView", "bufferViews", False),
    ("accessors", "bufferView", "bufferViews", False),
    ("accessors", "sparse.indices.bufferView", "bufferViews", False),
    ("accessors", "sparse.values.bufferView", "bufferViews", False),
    ("bufferViews", "buffer", "buffers", False),
    ("materials", "pbrMetallicRoughness.baseColorTexture.index", "textures", False),
    ("materials", "pbrMetallicRoughness.metallicRoughnessTexture.index", "textures", False),
    ("materials", "normalTexture.index", "textures", False),
    ("materials", "occlusionTexture.index", "textures", False),
    ("materials", "emissiveTexture.index", "textures", False),
)


def _check_references(obj: dict[str, Any], out: Findings) -> None:
    """Index properties the cooker never follows (textures, skins...) are still asset bugs."""
    for array, prop, target, is_list in _REFERENCES:
        n = len(obj.get(target, []))
        for i, item in enumerate(obj.get(array, [])):
            value: Any = item
            for key in prop.split("."):
                value = value.get(key) if isinstance(value, dict) else None
            if value is None:
                continue
            ptr = f"/{array}/{i}/" + prop.replace(".", "/")
            values = value if is_list and isinstance(value, list) else [value]
            if is_list and not isinstance(value, list):
                out.add(Code.SCHEMA.value, ptr, "must be an array")
                continue
            for k, v in enumerate(values):
                if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v < n:
                    where = f"{ptr}/{k}" if is_list else ptr
                    out.add(Code.REFERENCE.value, where, f"{target} {v!r} does not exist "
                            f"({n} {target})")


def _check_images(doc: Document, obj: dict[str, Any], out: Findings) -> None:
    """Image URIs must stay inside the asset folder even though the cooker does not read them."""
    folder = doc.path.parent.resolve()
    for i, img in enumerate(obj.get("images", [])):
        uri = img.get("uri")
        if not isinstance(uri, str) or uri.startswith("data:"):
            continue
        try:
            target = _resolve_inside(doc, uri, f"/images/{i}/uri", folder)
        except CookError as exc:
            out.add_error(exc)
            continue
        if not target.is_file():
            out.add(Code.IO_ERROR.value, f"/images/{i}/uri", f"image {uri!r} does not exist")


def _read_primitives(doc: Document, reader: AccessorReader, out: Findings
                     ) -> list[SourcePrimitive]:
    """Every readable primitive; each unreadable one becomes a finding and is left out."""
    n_materials = len(doc.gltf.materials or [])
    stats = IngestStats()
    prims: list[SourcePrimitive] = []
    for m, mesh in enumerate(doc.gltf.meshes or []):
        for p, prim in enumerate(mesh.primitives or []):
            try:
                src = _read_primitive(doc, reader, m, p, prim, n_materials, stats)
            except CookError as exc:
                out.add_error(exc)
                continue
            if src is None:
                out.add("W_NO_POSITION", f"/meshes/{m}/primitives/{p}",
                        "no POSITION attribute: the cooker skips this primitive")
                continue
            prims.append(src)
    return prims


def _first(mask: np.ndarray, prefix: str, k: int) -> list[str]:
    return [f"{prefix}/{int(i)}" for i in np.flatnonzero(mask)[:k]]


def _check_primitive(doc: Document, reader: AccessorReader, src: SourcePrimitive,
                     out: Findings) -> None:
    ptr = src.pointer
    k = out.max_locations
    if not src.is_triangles:
        kind = "points" if src.mode == 0 else "lines"
        out.add("W_NON_TRIANGLES", ptr, f"mode {src.mode} ({kind}): no triangles, the cooker "
                "skips this primitive")
    elif src.normals is None:
        out.add("I_FLAT_NORMALS", ptr, "no NORMAL: flat normals will be generated")
    if src.normals is not None:
        length = np.linalg.norm(src.normals.astype(np.float64), axis=1)
        bad = np.abs(length - 1.0) > UNIT_TOLERANCE
        if bad.any():
            out.add("W_NON_UNIT_NORMAL", f"{ptr}/attributes/NORMAL",
                    f"normal length off 1 by up to {float(np.abs(length - 1).max()):.3g}",
                    count=int(bad.sum()), locations=_first(bad, f"{ptr}/attributes/NORMAL", k))
    if src.tangents is not None:
        bad = ~np.isin(src.tangents[:, 3], (-1.0, 1.0))
        if bad.any():
            out.add("W_TANGENT_W", f"{ptr}/attributes/TANGENT", "tangent w is not +1 or -1",
                    count=int(bad.sum()), locations=_first(bad, f"{ptr}/attributes/TANGENT", k))
    if src.triangles is None:
        return
    prim = doc.gltf.meshes[src.mesh].primitives[src.primitive]
    n_idx = reader.count(prim.indices, f"{ptr}/indices") if prim.indices is not None else (
        src.positions.shape[0])
    if src.mode == 4 and n_idx % 3 or src.mode in (5, 6) and n_idx < 3:
        out.add("W_INCOMPLETE_TRIANGLE", ptr, f"{n_idx} indices in mode {src.mode}: trailing "
                "indices form no triangle")
    tri = src.triangles
    if tri.shape[0] == 0:
        return
    repeated = (tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 0] == tri[:, 2])
    if repeated.any():
        out.add("W_DEGENERATE_INDEX", ptr, "triangles repeat a vertex index (dropped)",
                count=int(repeated.sum()), locations=_first(repeated, f"{ptr}/triangles", k))
    p = src.positions.astype(np.float64)[tri]
    e1, e2, e3 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 2] - p[:, 1]
    cross = np.linalg.norm(np.cross(e1, e2), axis=1)
    longest = np.max(np.stack([(e * e).sum(axis=1) for e in (e1, e2, e3)]), axis=0)
    zero = ~repeated & (cross <= ZERO_AREA_RELATIVE * longest)
    if zero.any():
        out.add("W_ZERO_AREA", ptr, "triangles with distinct indices have zero area (kept)",
                count=int(zero.sum()), locations=_first(zero, f"{ptr}/triangles", k))


def _check_usage(doc: Document, obj: dict[str, Any], placements: Placements | None,
                 out: Findings) -> None:
    n_meshes = len(obj.get("meshes", []))
    if placements is not None and placements.scene is None and n_meshes:
        out.add("W_NO_SCENE", "/scenes", "no scene: meshes are cooked with zero instances")
    elif placements is not None:
        placed = set(placements.mesh.tolist())
        for m in range(n_meshes):
            if m not in placed:
                out.add("I_UNUSED_MESH", f"/meshes/{m}", "no node of the default scene "
                        "places this mesh")
        world = placements.world[:, :3, :3]
        det = np.linalg.det(world) if world.shape[0] else np.zeros(0)
        for m in np.unique(placements.mesh[det < 0]).tolist():
            sel = (placements.mesh == m) & (det < 0)
            out.add("I_MIRRORED_INSTANCE", f"/meshes/{m}", "placed with a negative "
                    "determinant: its TLAS instances flip facing", count=int(sel.sum()),
                    locations=[f"/nodes/{n}" for n in placements.node[sel][:out.max_locations]])
    refs: list[object] = []  # raw JSON values: may be any type until filtered
    for mesh in obj.get("meshes", []):
        for prim in mesh.get("primitives", []):
            refs += list(prim.get("attributes", {}).values()) + [prim.get("indices")]
            targets = prim.get("targets")
            for target in targets if isinstance(targets, list) else []:
                if isinstance(target, dict):
                    refs += list(target.values())
    for skin in obj.get("skins", []):
        refs.append(skin.get("inverseBindMatrices"))
    for anim in obj.get("animations", []):
        samplers = anim.get("samplers")
        for s in samplers if isinstance(samplers, list) else []:
            if isinstance(s, dict):
                refs += [s.get("input"), s.get("output")]
    for node in obj.get("nodes", []):
        exts = node.get("extensions")
        inst = exts.get(INSTANCING) if isinstance(exts, dict) else None
        if isinstance(inst, dict) and isinstance(inst.get("attributes"), dict):
            refs += list(inst["attributes"].values())
    used = {u for u in refs if isinstance(u, int) and not isinstance(u, bool)}
    unused = [i for i in range(len(obj.get("accessors", []))) if i not in used]
    if unused:
        out.add("I_UNUSED_ACCESSOR", "/accessors", f"{len(unused)} accessors are not "
                "referenced", count=len(unused),
                locations=[f"/accessors/{i}" for i in unused[:out.max_locations]])


def _check_groups(doc: Document, prims: list[SourcePrimitive], placements: Placements | None,
                  out: Findings) -> None:
    """BLAS groups are glTF meshes: mixed sidedness and empty groups change what is traced."""
    materials = doc.gltf.materials or []
    by_mesh: dict[int, list[SourcePrimitive]] = {}
    for src in prims:
        by_mesh.setdefault(src.mesh, []).append(src)
    for m in range(len(doc.gltf.meshes or [])):
        tris = [s for s in by_mesh.get(m, []) if s.is_triangles]
        sides = {bool(materials[s.material].doubleSided) if s.material is not None else False
                 for s in tris}
        if len(sides) > 1:
            out.add("W_MIXED_DOUBLE_SIDED", f"/meshes/{m}", "mixes single- and double-sided "
                    "materials: its TLAS instances keep facing culling, so the double-sided "
                    "primitives are culled from behind when rays cull back faces")
        live = 0
        for s in tris:
            t = s.triangles
            live += int(np.count_nonzero((t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2])
                                         & (t[:, 0] != t[:, 2])))
        if live == 0:
            out.add("W_EMPTY_GROUP", f"/meshes/{m}", "no triangles: this mesh gets no BLAS and "
                    "its instances are not traced")


# --------------------------------------------------------------------------- cooked files

_SCENE_REASONS = (
    ("bad magic", "E_HSCENE_MAGIC"),
    ("format version", "E_HSCENE_VERSION"),
    ("checksum", "E_HSCENE_CHECKSUM"),
    ("metadata", "E_HSCENE_METADATA"),
    ("custom index", "E_HSCENE_CUSTOM_INDEX"),
    ("flags", "E_HSCENE_FLAGS"),
    ("cannot read", Code.IO_ERROR.value),
    ("does not exist", "E_HSCENE_RANGE"),
    ("outside", "E_HSCENE_RANGE"),
    ("tile", "E_HSCENE_RANGE"),
    ("names a", "E_HSCENE_RANGE"),
    ("not finite", "E_HSCENE_RANGE"),
    ("invalid alpha", "E_HSCENE_RANGE"),
)


def scene_error_code(reason: str) -> str:
    """Map a `SceneFormatError` reason to a stable code (structure when nothing else fits)."""
    for needle, code in _SCENE_REASONS:
        if needle in reason:
            return code
    return "E_HSCENE_STRUCTURE"


def validate_scene(path: Path, config: ValidateConfig) -> Findings:
    import runtime

    out = Findings(str(path), config.max_locations)
    try:
        with runtime.open(path) as s:
            check_scene_tables(s.vertices, s.meshes, s.instances, s.geometries,
                               s.tlas_instances, out)
    except runtime.SceneFormatError as exc:
        out.add(scene_error_code(exc.reason), "", exc.reason)
    return out


def check_scene_tables(vertices: np.ndarray, meshes: np.ndarray, instances: np.ndarray,
                       geometries: np.ndarray, tlas: np.ndarray, out: Findings) -> None:
    """Checks beyond `runtime.open`'s: AABBs contain what they bound; custom indices and flags
    are re-checked here so the verdict does not depend on one reader's implementation."""
    from .compile import world_aabbs

    k = out.max_locations
    nonempty = meshes["vertex_count"] > 0
    live = nonempty & ((meshes["flags"] & fmt.MeshFlags.DEGENERATE) == 0)
    if live.any():
        # Meshes tile the vertex array in order (runtime.open checked it), so reduceat over the
        # starts of the non-empty meshes yields exactly each one's own vertex range.
        first = meshes["first_vertex"][nonempty].astype(np.int64)
        pos = vertices["position"]
        bad_mesh = np.zeros(meshes.shape[0], dtype=bool)
        bad_mesh[nonempty] = (np.any(meshes["aabb_min"][nonempty]
                                     > np.minimum.reduceat(pos, first, axis=0), axis=1)
                              | np.any(meshes["aabb_max"][nonempty]
                                       < np.maximum.reduceat(pos, first, axis=0), axis=1))
        bad_mesh &= live
        if bad_mesh.any():
            out.add("E_HSCENE_AABB", "/sections/MESHES", "mesh AABBs do not contain their "
                    "vertices", count=int(bad_mesh.sum()),
                    locations=_first(bad_mesh, "/sections/MESHES", k))
    if instances.shape[0]:
        mid = instances["mesh_id"].astype(np.int64)
        ok = live[mid]
        lo, hi = world_aabbs(meshes["aabb_min"][mid], meshes["aabb_max"][mid],
                             instances["transform"].astype(np.float64))
        bad = ok & (np.any(instances["aabb_min"] > lo, axis=1)
                    | np.any(instances["aabb_max"] < hi, axis=1))
        if bad.any():
            out.add("E_HSCENE_AABB", "/sections/INSTANCES", "instance world AABBs do not "
                    "contain their transformed mesh box", count=int(bad.sum()),
                    locations=_first(bad, "/sections/INSTANCES", k))
    if tlas.shape[0]:
        custom = tlas["custom_index_mask"] & np.uint32(fmt.MAX_CUSTOM_INDEX)
        bad = custom >= geometries.shape[0]
        if bad.any():
            out.add("E_HSCENE_CUSTOM_INDEX", "/sections/TLAS_INSTANCES", "custom index outside "
                    "the geometry table", count=int(bad.sum()),
                    locations=_first(bad, "/sections/TLAS_INSTANCES", k))
        iflags = tlas["sbt_offset_flags"] >> np.uint32(24)
        bad = (iflags & ~np.uint32(int(sum(fmt.InstanceFlags)))) != 0
        if bad.any():
            out.add("E_HSCENE_FLAGS", "/sections/TLAS_INSTANCES", "unknown TLAS instance flags",
                    count=int(bad.sum()), locations=_first(bad, "/sections/TLAS_INSTANCES", k))
    if geometries.shape[0]:
        bad = (geometries["flags"] & ~np.uint32(int(sum(fmt.GeometryFlags)))) != 0
        if bad.any():
            out.add("E_HSCENE_FLAGS", "/sections/GEOMETRIES", "unknown geometry flags",
                    count=int(bad.sum()), locations=_first(bad, "/sections/GEOMETRIES", k))


# --------------------------------------------------------------------------- output

def summary(reports: list[FileReport], fail_on: Severity) -> dict[str, int]:
    counts = {s.label: 0 for s in reversed(Severity)}
    for r in reports:
        for f in r.findings:
            counts[f.severity.label] += 1
    return {"files": len(reports), "failed": sum(bool(r.failing(fail_on)) for r in reports),
            **counts}


def exit_code(reports: list[FileReport], fail_on: Severity) -> int:
    """0 clean (or only findings below fail_on), 1 findings at or above it."""
    return 1 if any(r.failing(fail_on) for r in reports) else 0


def render_text(reports: list[FileReport], fail_on: Severity) -> str:
    lines = []
    for r in reports:
        if not r.findings:
            lines.append(f"{r.file}: ok")
        for f in r.findings:
            times = f" (x{f.count})" if f.count > 1 else ""
            where = f" at {', '.join(f.locations)}" if f.locations and f.count > 1 else ""
            lines.append(f"{r.file}:{f.pointer or '/'}: {f.severity.label} {f.code}: "
                         f"{f.message}{times}{where}")
    s = summary(reports, fail_on)
    lines.append(f"{s['files']} files, {s['failed']} failed (fail-on {fail_on.label}): "
                 f"{s['error']} errors, {s['warning']} warnings, {s['info']} infos")
    return "\n".join(lines)


def render_json(reports: list[FileReport], fail_on: Severity) -> str:
    doc = {"tool": "himalaya-cook validate", "fail_on": fail_on.label,
           "summary": summary(reports, fail_on),
           "files": [{"file": r.file, "kind": r.kind,
                      "status": "fail" if r.failing(fail_on) else "pass",
                      "seconds": round(r.seconds, 6),
                      "findings": [f.to_dict() for f in r.findings]} for r in reports]}
    return json.dumps(doc, indent=2, sort_keys=True)


def render_junit(reports: list[FileReport], fail_on: Severity) -> str:
    """One testcase per file; findings at/above fail_on are <failure>s, the rest system-out."""
    s = summary(reports, fail_on)
    suite = ET.Element("testsuite", name="himalaya-cook validate", tests=str(s["files"]),
                       failures=str(s["failed"]), errors="0",
                       time=f"{sum(r.seconds for r in reports):.6f}")
    for r in reports:
        case = ET.SubElement(suite, "testcase", classname=f"himalaya-cook.validate.{r.kind}",
                             name=r.file, time=f"{r.seconds:.6f}")
        for f in r.failing(fail_on):
            fail = ET.SubElement(case, "failure", type=f.code,
                                 message=f"{f.code} at {f.pointer or '/'}: {f.message}")
            fail.text = json.dumps(f.to_dict(), sort_keys=True)
        rest = [f for f in r.findings if f.severity < fail_on]
        if rest:
            ET.SubElement(case, "system-out").text = "\n".join(
                f"{f.severity.label} {f.code} at {f.pointer or '/'}: {f.message} (x{f.count})"
                for f in rest)
    root = ET.Element("testsuites", tests=str(s["files"]), failures=str(s["failed"]))
    root.append(suite)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode")


RENDERERS = {"text": render_text, "json": render_json, "junit": render_junit}
