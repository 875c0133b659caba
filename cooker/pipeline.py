"""The cook: glTF in, one `.hscene` out, stage by stage.

load -> ingest -> traverse -> per primitive (vertices -> weld -> order) -> compile -> write.
Each stage returns a stats record; they land in the file's metadata (counts only, so the output
stays byte-identical for the same input and options) and, with timings, in `-v` output.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from runtime import format as fmt
from runtime.atomic import write_atomic
from runtime.container import build_scene_bytes, encode_metadata

from . import __version__
from .accessors import AccessorReader
from .compile import SceneLimitError, compile_scene
from .errors import Code
from .gltf_io import Document, Limits, load
from .ingest import SourcePrimitive, ingest
from .order import triangle_order
from .prepare import PrepareOptions, prepare, stats_dict
from .scene_graph import traverse
from .vertices import MaterialInfo, VertexOptions, VertexStats, build_vertices
from .weld import compact_first_use, weld

OrderMode = Literal["morton", "source"]


@dataclass(frozen=True)
class CookOptions:
    """Everything that changes the output. Limits guard the input and change nothing written."""

    order: OrderMode = "morton"
    """morton: triangles within each mesh and TLAS instances along a Z-curve (BVH builders that
    follow input order, like lavapipe's, trace ~1000x faster); source: keep the glTF order."""
    vertex: VertexOptions = field(default_factory=VertexOptions)
    prepare: PrepareOptions = field(default_factory=PrepareOptions)
    limits: Limits = field(default_factory=Limits)
    progress: bool = False  # a progress bar for slow optional stages (xatlas)

    def canonical(self) -> dict[str, Any]:
        """The output-affecting options as plain JSON values (metadata and input hash)."""
        return {"order": self.order, "tangents": self.vertex.tangents,
                "tangent_method": self.vertex.tangent_method, **self.prepare.canonical()}


@dataclass
class WeldStats:
    input_vertices: int = 0
    output_vertices: int = 0
    dropped_degenerate_triangles: int = 0


@dataclass
class CookReport:
    source: str
    file_bytes: int
    stats: dict[str, Any]
    timings: dict[str, float]
    warnings: list[str]


class _Timer:
    def __init__(self) -> None:
        self.timings: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0


def cook(input_path: str | os.PathLike[str], output_path: str | os.PathLike[str] | None,
         options: CookOptions | None = None) -> tuple[bytes, CookReport]:
    """Cook `input_path`; write atomically to `output_path` when given; return (bytes, report).

    Raises `CookError` on invalid input before anything is written.
    """
    options = options or CookOptions()
    timer = _Timer()
    warnings: list[str] = []
    with timer.stage("load"):
        doc = load(input_path, options.limits)
        reader = AccessorReader(doc)
    with timer.stage("ingest"):
        source_meshes, ingest_stats = ingest(doc, reader)
    with timer.stage("traverse"):
        placements, traversal_stats = traverse(doc, reader)
    if traversal_stats.scene is None:
        warnings.append("the file has no scene: its meshes are cooked with zero instances")

    with timer.stage("prepare"):
        prepare_stats = prepare(source_meshes, options.prepare, progress=options.progress)

    materials, material_infos, default_material = _materials(doc, source_meshes)
    vstats = VertexStats()
    wstats = WeldStats()
    vertex_parts: list[np.ndarray] = []
    index_parts: list[np.ndarray] = []
    mesh_rows: list[tuple] = []
    mesh_base = [0]
    for prims in source_meshes:
        for src in prims:
            if not src.is_triangles:
                continue
            mat = default_material if src.material is None else src.material
            with timer.stage("vertices"):
                verts, tri = build_vertices(src, material_infos[mat], options.vertex, vstats)
            with timer.stage("weld"):
                wstats.input_vertices += int(verts.shape[0])
                verts, tri, dropped = weld(verts, tri)
                wstats.dropped_degenerate_triangles += dropped
                wstats.output_vertices += int(verts.shape[0])
            with timer.stage("order"):
                if options.order == "morton" and tri.shape[0] > 1:
                    tri = tri[triangle_order(verts["position"], tri)]
                    verts, tri = compact_first_use(verts, tri)
            mesh_rows.append(_mesh_row(src, mat, verts, tri))
            vertex_parts.append(verts)
            index_parts.append(tri.astype(np.uint32).reshape(-1))
        mesh_base.append(len(mesh_rows))

    with timer.stage("compile"), _coded_limits(doc):
        meshes = _mesh_table(mesh_rows, vertex_parts, index_parts)
        vertices = np.concatenate(vertex_parts) if vertex_parts else np.zeros(0, fmt.VERTEX_DTYPE)
        indices = (np.concatenate(index_parts) if index_parts
                   else np.zeros(0, fmt.INDEX_DTYPE)).astype(fmt.INDEX_DTYPE)
        tables, cstats = compile_scene(meshes, np.asarray(mesh_base, dtype=np.int64), placements,
                                       materials, morton=options.order == "morton")
        boxes = tables.instances
        if not (np.isfinite(boxes["aabb_min"]).all() and np.isfinite(boxes["aabb_max"]).all()):
            # Finite float32 positions under a finite transform can still land past float32's
            # range; the runtime rejects a file with such a box, so the cook must not write it.
            raise doc.error(Code.NON_FINITE, "/nodes", "a placed mesh's world bounds overflow "
                            "float32, the precision the scene file stores")

    stats = {
        "ingest": dataclasses.asdict(ingest_stats),
        "traverse": dataclasses.asdict(traversal_stats),
        "vertices": {k: v for k, v in dataclasses.asdict(vstats).items() if k != "records"},
        "weld": dataclasses.asdict(wstats),
        "compile": dataclasses.asdict(cstats),
        "prepare": stats_dict(prepare_stats),
        "materials": {"count": int(materials.shape[0]),
                      "default_material_added": default_material is not None},
    }
    metadata = {
        "source": doc.name,
        "cooker": {"name": "himalaya-cook", "version": __version__},
        "options": options.canonical(),
        "stats": stats,
        "primitives": vstats.records,
        "warnings": warnings,
    }
    K = fmt.SectionKind
    section_tables = {
        K.VERTICES: vertices, K.INDICES: indices, K.MESHES: meshes,
        K.INSTANCES: tables.instances, K.GROUPS: tables.groups, K.GEOMETRIES: tables.geometries,
        K.TLAS_INSTANCES: tables.tlas_instances, K.MATERIALS: materials,
        K.METADATA: encode_metadata(metadata),
    }
    flags = int(fmt.HeaderFlags.MORTON_ORDER) if options.order == "morton" else 0
    with timer.stage("write"):
        data = build_scene_bytes(section_tables, flags=flags,
                                 input_hash=input_hash(doc, options))
        if output_path is not None:
            write_atomic(output_path, data)
    return data, CookReport(source=str(input_path), file_bytes=len(data), stats=stats,
                            timings=timer.timings, warnings=warnings)


@contextmanager
def _coded_limits(doc: Document) -> Iterator[None]:
    """A scene too large for the format's fixed-width fields is invalid input (exit 1)."""
    try:
        yield
    except SceneLimitError as exc:
        raise doc.error(Code.LIMIT, "", str(exc)) from None


def input_hash(doc: Document, options: CookOptions) -> bytes:
    """SHA-256 over every input byte (the glTF/GLB and each buffer) and the options.

    Each byte is hashed once: a GLB's BIN chunk and data-URI buffers are already part of
    ``source_bytes``, so only buffers read from their own files are added.
    """
    h = hashlib.sha256(b"himalaya-cook input v1\0")
    external = [part for part, buf in zip(doc.buffers, doc.gltf.buffers or [], strict=True)
                if isinstance(buf.uri, str) and not buf.uri.startswith("data:")]
    for part in (doc.source_bytes, *external):
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    h.update(json.dumps(options.canonical(), sort_keys=True).encode())
    return h.digest()


def _mesh_row(src: SourcePrimitive, material: int, verts: np.ndarray, tri: np.ndarray) -> tuple:
    if tri.shape[0] == 0:
        zero = np.zeros(3, np.float32)
        return (src.mesh, src.primitive, material, int(fmt.MeshFlags.DEGENERATE), zero, zero)
    pos = verts["position"]
    return (src.mesh, src.primitive, material, 0, pos.min(axis=0), pos.max(axis=0))


def _mesh_table(rows: list[tuple], vertex_parts: list[np.ndarray],
                index_parts: list[np.ndarray]) -> np.ndarray:
    meshes = np.zeros(len(rows), dtype=fmt.MESH_DTYPE)
    if not rows:
        return meshes
    vcount = np.array([v.shape[0] for v in vertex_parts], dtype=np.int64)
    icount = np.array([i.shape[0] for i in index_parts], dtype=np.int64)
    if vcount.sum() >= 1 << 32 or icount.sum() >= 1 << 32:
        raise SceneLimitError("the scene has 2^32 or more vertices or indices (u32 ranges)")
    meshes["vertex_count"] = vcount
    meshes["first_vertex"] = np.cumsum(vcount) - vcount
    meshes["index_count"] = icount
    meshes["first_index"] = np.cumsum(icount) - icount
    meshes["group_id"] = [r[0] for r in rows]
    meshes["primitive"] = [r[1] for r in rows]
    meshes["material_id"] = [r[2] for r in rows]
    meshes["flags"] = [r[3] for r in rows]
    meshes["aabb_min"] = np.array([r[4] for r in rows], dtype=np.float32)
    meshes["aabb_max"] = np.array([r[5] for r in rows], dtype=np.float32)
    return meshes


def _materials(doc: Document, source_meshes: list[list[SourcePrimitive]]
               ) -> tuple[np.ndarray, list[MaterialInfo], int | None]:
    """The material table (glTF order, plus the spec's default material when a triangle
    primitive has none) and what the vertex stage needs to know of each."""
    gl = doc.gltf.materials or []
    needs_default = any(p.material is None and p.is_triangles for ps in source_meshes for p in ps)
    n = len(gl) + (1 if needs_default else 0)
    table = np.zeros(n, dtype=fmt.MATERIAL_DTYPE)
    infos: list[MaterialInfo] = []
    modes = {"OPAQUE": fmt.AlphaMode.OPAQUE, "MASK": fmt.AlphaMode.MASK,
             "BLEND": fmt.AlphaMode.BLEND}
    for i, m in enumerate(gl):
        ptr = f"/materials/{i}"
        mode = m.alphaMode or "OPAQUE"
        if mode not in modes:
            raise doc.error(Code.SCHEMA, f"{ptr}/alphaMode", f"unknown alpha mode {mode!r}")
        cutoff = 0.5 if m.alphaCutoff is None else m.alphaCutoff
        if not isinstance(cutoff, int | float) or not np.isfinite(cutoff) or cutoff < 0:
            raise doc.error(Code.SCHEMA, f"{ptr}/alphaCutoff", "must be a number >= 0")
        nt = m.normalTexture
        texcoord = -1
        if nt is not None:
            texcoord = 0 if nt.texCoord is None else nt.texCoord
            if not isinstance(texcoord, int) or isinstance(texcoord, bool) or texcoord < 0:
                    raise doc.error(Code.SCHEMA, f"{ptr}/normalTexture/texCoord",
                                "must be an integer >= 0")
        table[i] = (modes[mode], cutoff, 1 if m.doubleSided else 0, texcoord,
                    _name_bytes(m.name))
        infos.append(MaterialInfo(has_normal_texture=nt is not None,
                                  normal_texcoord=max(texcoord, 0)))
    default = None
    if needs_default:
        default = len(gl)
        table[default] = (fmt.AlphaMode.OPAQUE, 0.5, 0, -1, b"(default)")
        infos.append(MaterialInfo())
    return table, infos, default


def _name_bytes(name: object) -> bytes:
    """UTF-8, NULs removed, truncated on a character boundary to fit the fixed field."""
    if not isinstance(name, str):
        return b""
    raw = name.replace("\x00", "").encode("utf-8")[: fmt.MATERIAL_NAME_BYTES]
    return raw.decode("utf-8", errors="ignore").encode("utf-8")


__all__ = ["CookOptions", "CookReport", "cook", "input_hash"]
