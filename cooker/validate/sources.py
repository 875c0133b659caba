"""glTF source checks: the cooker's own trust boundary, then what it ignores or repairs.

Why through the cooker instead of a second decoder: a verdict is only useful in CI if "valid"
means "the cook will accept it". So a source goes through `gltf_io.load`, the accessor decoder,
`ingest` and `scene_graph.traverse`; every `CookError` becomes an error finding under the
cooker's code. On top come document-level checks (ignored extensions, references the cooker
never follows, image URIs, unused objects, mirrored placements), the geometry checks of
`validate.geometry` and, when no error was found, a full in-memory cook so that nothing a later
stage refuses slips through.

Invariant: `validate_source` never raises for bad input; an unexpected exception from the cooker
is itself reported (E_INTERNAL), so one broken asset cannot stop a CI run over a thousand.
"""

from __future__ import annotations

import traceback
from pathlib import Path
from typing import Any

import numpy as np

from ..accessors import AccessorReader
from ..cook import CookOptions, cook
from ..draco_decode import predecode
from ..errors import Code, CookError
from ..findings import Findings
from ..gltf_io import SUPPORTED_EXTENSIONS, Document, load, resolve_inside
from ..ingest import charge_plan
from ..notices import bind_pose_skins
from ..scene_graph import INSTANCING, Placements, traverse
from ..texture_transform import TextureTransformStats, plan_material
from .config import ValidateConfig
from .geometry import check_accessors, check_groups, check_primitive, read_primitives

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


def validate_source(path: Path, config: ValidateConfig) -> Findings:
    out = Findings(str(path), config.max_locations)
    try:
        doc = load(path, config.limits)
    except CookError as exc:
        out.add_error(exc)
        return out
    out.inputs = doc.inputs
    try:
        _validate_document(doc, out)
    except CookError as exc:
        out.add_error(exc)
    except Exception as exc:  # a cooker bug must not crash a CI run
        out.add("E_INTERNAL", "", _internal(exc))
    if config.cook and not out.has_errors():
        try:
            cook(path, None, CookOptions(limits=config.limits))
        except CookError as exc:
            out.add_error(exc)
        except Exception as exc:
            out.add("E_INTERNAL", "", "cook: " + _internal(exc))
    return out


def _internal(exc: BaseException) -> str:
    """Type, message and innermost frame: enough for a bug report without a traceback."""
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
    return f"{type(exc).__name__}: {exc}{where}"


def _validate_document(doc: Document, out: Findings) -> None:
    obj = doc.raw_json
    _check_extensions(obj, out)
    _check_references(obj, out)
    _check_images(doc, out)
    reader = AccessorReader(doc)
    charge_plan(doc, reader)  # what the cook will hold, refused before any accessor is decoded
    draco = predecode(doc, reader)  # Draco accessors hold their blob's decode
    check_accessors(doc, reader, out, draco)
    meshes = read_primitives(doc, reader, out)
    for prims in meshes:
        for src in prims:
            check_primitive(doc, reader, src, out)
    try:
        placements, _ = traverse(doc, reader)
    except CookError as exc:
        out.add_error(exc)
    else:
        _check_placements(len(obj.get("meshes", [])), placements, out)
        for skin in bind_pose_skins(doc, placements):
            out.add("W_SKIN_BIND_POSE", f"/skins/{skin}", "a placed mesh is skinned: it is "
                    "cooked in its bind pose (as stored), not animated")
    _check_texture_transforms(doc, out)
    _check_accessor_use(obj, out)
    check_groups(doc, meshes, out)


def _check_extensions(obj: dict[str, Any], out: Findings) -> None:
    required = set(obj.get("extensionsRequired", []))
    for i, ext in enumerate(obj.get("extensionsUsed", [])):
        if ext not in SUPPORTED_EXTENSIONS and ext not in required:
            out.add("W_EXTENSION_IGNORED", f"/extensionsUsed/{i}",
                    f"{ext} is used but the cooker ignores it (geometry read without it)")


def _check_texture_transforms(doc: Document, out: Findings) -> None:
    """Materials whose KHR_texture_transforms the cook cannot bake into the stored UVs."""
    stats = TextureTransformStats()
    for i in range(len(doc.gltf.materials or [])):
        try:
            plan_material(doc, i, stats)
        except CookError as exc:
            out.add_error(exc)
    for u in stats.unbaked:
        name = f" {u['name']!r}" if u.get("name") else ""
        out.add("W_TEXTURE_TRANSFORM_UNBAKED", f"/materials/{u['material']}",
                f"material{name}: textures reading UV set {u['uv_sets']} carry different "
                "KHR_texture_transforms; the UVs stay as stored, tangents follow the normal "
                "texture's")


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
            if is_list and not isinstance(value, list):
                out.add(Code.SCHEMA.value, ptr, "must be an array")
                continue
            for k, v in enumerate(value if is_list else [value]):
                if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v < n:
                    where = f"{ptr}/{k}" if is_list else ptr
                    out.add(Code.REFERENCE.value, where, f"{target} {v!r} does not exist "
                            f"({n} {target})")


def _check_images(doc: Document, out: Findings) -> None:
    """Image URIs must stay inside the asset folder even though the cooker does not read them."""
    folder = doc.path.parent.resolve()
    for i, img in enumerate(doc.raw_json.get("images", [])):
        uri = img.get("uri")
        if not isinstance(uri, str) or uri.startswith("data:"):
            continue
        try:
            target = resolve_inside(doc, uri, f"/images/{i}/uri", folder)
        except CookError as exc:
            out.add_error(exc)
            continue
        if not target.is_file():
            out.add(Code.IO_ERROR.value, f"/images/{i}/uri", f"image {uri!r} does not exist")


def _check_placements(n_meshes: int, placements: Placements, out: Findings) -> None:
    """Meshes the default scene never places, no scene at all, and mirrored placements."""
    if placements.scene is None and n_meshes:
        out.add("W_NO_SCENE", "/scenes", "no scene: meshes are cooked with zero instances")
        return
    placed = set(placements.mesh.tolist())
    for m in range(n_meshes):
        if m not in placed:
            out.add("I_UNUSED_MESH", f"/meshes/{m}", "no node of the default scene "
                    "places this mesh: it is not cooked (cook --keep-unreferenced keeps it)")
    world = placements.world[:, :3, :3]
    det = np.linalg.det(world) if world.shape[0] else np.zeros(0)
    for m in np.unique(placements.mesh[det < 0]).tolist():
        sel = (placements.mesh == m) & (det < 0)
        out.add("I_MIRRORED_INSTANCE", f"/meshes/{m}", "placed with a negative "
                "determinant: its TLAS instances flip facing", count=int(sel.sum()),
                locations=[f"/nodes/{n}" for n in placements.node[sel][:out.max_locations]])


def _check_accessor_use(obj: dict[str, Any], out: Findings) -> None:
    """Accessors no primitive, morph target, skin, animation or instancing node references."""
    used = {u for u in _accessor_references(obj)
            if isinstance(u, int) and not isinstance(u, bool)}
    unused = [i for i in range(len(obj.get("accessors", []))) if i not in used]
    if unused:
        out.add("I_UNUSED_ACCESSOR", "/accessors", f"{len(unused)} accessors are not "
                "referenced", count=len(unused),
                locations=[f"/accessors/{i}" for i in unused[:out.max_locations]])


def _accessor_references(obj: dict[str, Any]) -> list[object]:
    """Raw JSON values where accessor indices belong: any type until the caller filters."""
    refs: list[object] = []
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
    return refs
