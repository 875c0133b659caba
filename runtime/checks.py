"""The one checker of scene tables: what every reader and the writer agree a valid scene is.

Why one: a cooked file passes through four hands (the writer before it writes, `runtime.open`,
`device.load` when a caller replaced arrays, and `himalaya-cook validate`). If each had its own
checks, the cooker could write a file the runtime rejects, or validate could pass one that the GPU
loader refuses. They all call `check_tables`, so "valid" means one thing, and every refusal
carries a stable `SceneCode` that CI can match on (docs/VALIDATION.md lists them).

Invariants established by `check_tables` (the cross-reference part of `runtime.format`'s):

* Meshes tile the vertex and index arrays in table order; index counts are multiples of 3.
* Every index is inside its own mesh's vertex range; every id (material, group, mesh, geometry)
  names an existing row; a geometry's mesh has triangles; a TLAS instance's group has geometry.
* A TLAS instance's custom index is its group's first geometry; its SBT record offset is 0.
* No unknown geometry or instance flag bit; AABBs are finite; material enums are in range.

Everything is vectorized over the tables: the cost is a few passes over the index array.
"""

from __future__ import annotations

import enum
import json
import os
from collections.abc import Mapping

import numpy as np

from . import format as fmt


class SceneCode(str, enum.Enum):
    """Why a scene was refused; the values are stable strings (never renamed once released)."""

    IO = "E_IO"
    MAGIC = "E_HSCENE_MAGIC"
    VERSION = "E_HSCENE_VERSION"
    STRUCTURE = "E_HSCENE_STRUCTURE"
    CHECKSUM = "E_HSCENE_CHECKSUM"
    RANGE = "E_HSCENE_RANGE"
    CUSTOM_INDEX = "E_HSCENE_CUSTOM_INDEX"
    FLAGS = "E_HSCENE_FLAGS"
    METADATA = "E_HSCENE_METADATA"


class SceneFormatError(ValueError):
    """A scene file (or a set of tables) is not a valid `.hscene` of a version this runtime reads.

    `code` says which rule was broken, `reason` says how, in words for a person.
    """

    def __init__(self, path: str | os.PathLike[str], reason: str, code: SceneCode) -> None:
        self.path = str(path)
        self.reason = reason
        self.code = code
        super().__init__(f"{self.path}: {reason}")


TABLE_KINDS = tuple(k for k in fmt.SECTION_DTYPES if k != fmt.SectionKind.METADATA)
"""The sections `check_tables` reads: all but the metadata, which `decode_metadata` checks."""


def check_header_flags(flags: int, path: str | os.PathLike[str]) -> None:
    """Refuse header flag bits this version does not define (a newer writer's meaning)."""
    unknown = int(flags) & ~int(sum(fmt.HeaderFlags))
    if unknown:
        raise SceneFormatError(path, f"unknown header flags 0x{unknown:x}", SceneCode.FLAGS)


def decode_metadata(raw: np.ndarray, path: str | os.PathLike[str]) -> dict[str, object]:
    """The metadata section as the JSON object it must be."""
    try:
        value = json.loads(np.asarray(raw, dtype=np.uint8).tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SceneFormatError(path, f"metadata section is not UTF-8 JSON: {exc}",
                               SceneCode.METADATA) from None
    if not isinstance(value, dict):
        raise SceneFormatError(path, "metadata section is not a JSON object", SceneCode.METADATA)
    return value


def check_tables(views: Mapping[fmt.SectionKind, np.ndarray],
                 path: str | os.PathLike[str]) -> None:
    """Raise `SceneFormatError` unless every cross-reference of the tables is in range.

    `views` maps at least the `TABLE_KINDS` to arrays of their `runtime.format` dtypes (file
    views, or arrays a caller built or replaced); this is what keeps a GPU from reading outside
    a buffer, so it runs before any table reaches a device or a file.
    """
    _check_meshes(views, path)
    _check_groups_and_geometries(views, path)
    _check_instances(views, path)
    _check_tlas(views, path)
    _check_values(views, path)


def _fail(path: str | os.PathLike[str], reason: str, code: SceneCode = SceneCode.RANGE
          ) -> SceneFormatError:
    return SceneFormatError(path, reason, code)


def _check_meshes(v: Mapping[fmt.SectionKind, np.ndarray], path: str | os.PathLike[str]) -> None:
    K = fmt.SectionKind
    meshes = v[K.MESHES]
    nv, ni = len(v[K.VERTICES]), len(v[K.INDICES])
    fv = meshes["first_vertex"].astype(np.int64)
    vc = meshes["vertex_count"].astype(np.int64)
    fi = meshes["first_index"].astype(np.int64)
    ic = meshes["index_count"].astype(np.int64)
    # Meshes tile the vertex and index arrays in order, without gaps or overlap.
    if (np.any(fv != np.cumsum(vc) - vc) or np.any(fi != np.cumsum(ic) - ic)
            or int(vc.sum()) != nv or int(ic.sum()) != ni or np.any(ic % 3)):
        raise _fail(path, "mesh vertex and index ranges do not tile the vertex and index arrays")
    if np.any(meshes["material_id"] >= len(v[K.MATERIALS])):
        raise _fail(path, "a mesh names a material that does not exist")
    if len(meshes) and np.any(meshes["group_id"] >= len(v[K.GROUPS])):
        raise _fail(path, "a mesh names a group that does not exist")
    if ni and np.any(v[K.INDICES] >= np.repeat(vc, ic)):
        raise _fail(path, "an index is outside its mesh's vertex range")


def _check_groups_and_geometries(v: Mapping[fmt.SectionKind, np.ndarray],
                                 path: str | os.PathLike[str]) -> None:
    K = fmt.SectionKind
    meshes, groups, geoms = v[K.MESHES], v[K.GROUPS], v[K.GEOMETRIES]
    fg = groups["first_geometry"].astype(np.int64)
    gc = groups["geometry_count"].astype(np.int64)
    if np.any(fg + gc > len(geoms)):
        raise _fail(path, "a group's geometry range lies outside the geometry table")
    if np.any(geoms["mesh_id"] >= len(meshes)) or np.any(geoms["material_id"]
                                                         >= len(v[K.MATERIALS])):
        raise _fail(path, "a geometry names a mesh or material that does not exist")
    if len(geoms) and np.any(meshes["index_count"][geoms["mesh_id"]] == 0):
        raise _fail(path, "a geometry names a mesh without triangles")
    if np.any(geoms["flags"] & ~np.uint32(int(sum(fmt.GeometryFlags)))):
        raise _fail(path, "unknown geometry flags", SceneCode.FLAGS)


def _check_instances(v: Mapping[fmt.SectionKind, np.ndarray],
                     path: str | os.PathLike[str]) -> None:
    K = fmt.SectionKind
    inst = v[K.INSTANCES]
    if np.any(inst["mesh_id"] >= len(v[K.MESHES])) or np.any(inst["material_id"]
                                                             >= len(v[K.MATERIALS])):
        raise _fail(path, "an instance names a mesh or material that does not exist")


def _check_tlas(v: Mapping[fmt.SectionKind, np.ndarray], path: str | os.PathLike[str]) -> None:
    K = fmt.SectionKind
    tlas, groups = v[K.TLAS_INSTANCES], v[K.GROUPS]
    if not len(tlas):
        return
    gid = tlas["group_id"]
    if np.any(gid >= len(groups)):
        raise _fail(path, "a TLAS instance names a group that does not exist")
    gid = gid.astype(np.int64)
    if np.any(groups["geometry_count"][gid] == 0):
        raise _fail(path, "a TLAS instance names a group without geometry")
    custom, _, sbt_offset, flags = fmt.unpack_tlas_words(tlas)
    if np.any(custom.astype(np.int64) != groups["first_geometry"][gid].astype(np.int64)):
        raise _fail(path, "a TLAS instance's custom index is not its group's first geometry",
                    SceneCode.CUSTOM_INDEX)
    if np.any(flags & ~np.uint32(int(sum(fmt.InstanceFlags)))):
        raise _fail(path, "unknown TLAS instance flags", SceneCode.FLAGS)
    if np.any(sbt_offset):
        # Version 1 has one hit group: a non-zero SBT offset would make a loader size its
        # shader binding table from untrusted data (up to 2^24 records).
        raise _fail(path, "a TLAS instance has a non-zero SBT record offset",
                    SceneCode.STRUCTURE)


def _check_values(v: Mapping[fmt.SectionKind, np.ndarray], path: str | os.PathLike[str]) -> None:
    """Values a reader trusts without a reference: finite boxes (culling), material enums."""
    K = fmt.SectionKind
    for name, table in (("mesh", v[K.MESHES]), ("instance", v[K.INSTANCES])):
        if len(table) and not (np.all(np.isfinite(table["aabb_min"]))
                               and np.all(np.isfinite(table["aabb_max"]))):
            raise _fail(path, f"a {name} AABB is not finite")
    mats = v[K.MATERIALS]
    if np.any(mats["alpha_mode"] > max(fmt.AlphaMode)) or np.any(mats["double_sided"] > 1):
        raise _fail(path, "a material has an invalid alpha mode or double-sided value")
