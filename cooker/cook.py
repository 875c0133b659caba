"""The cook: glTF in, one `.hscene` out, stage by stage.

load -> ingest -> traverse -> fix-ups (optional) -> materials -> per primitive (vertices -> weld
-> order) -> compile -> write.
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

from runtime import checks
from runtime import format as fmt
from runtime.container import SceneBuffer, encode_metadata
from runtime.files import check_output, write_output

from . import __version__
from .accessors import AccessorReader
from .compile import SceneLimitError, compile_scene, mesh_row, mesh_table
from .dedup import ShareOptions, ShareStats, share_groups
from .errors import Code, output_error
from .fixups import FixupOptions, apply_fixups
from .gltf_io import Document, Limits, load
from .ingest import SourcePrimitive, ingest
from .materials import Materials, read_materials
from .morph import MorphStats, pose_meshes
from .notices import gather_notices, summary_line
from .order import triangle_order
from .scene_graph import traverse
from .vertices import VertexOptions, VertexStats, build_vertices
from .weld import compact_first_use, weld

OrderMode = Literal["morton", "source"]


@dataclass(frozen=True)
class CookOptions:
    """Everything that changes the output. Limits guard the input and change nothing written."""

    order: OrderMode = "morton"
    """morton: triangles within each mesh and TLAS instances along a Z-curve (BVH builders that
    follow input order, like lavapipe's, trace ~1000x faster); source: keep the glTF order."""
    vertex: VertexOptions = field(default_factory=VertexOptions)
    fixups: FixupOptions = field(default_factory=FixupOptions)
    limits: Limits = field(default_factory=Limits)
    share: ShareOptions = field(default_factory=ShareOptions)
    progress: bool = False  # a progress bar for slow optional stages (xatlas)
    scene: int | str | None = None
    """The scene to cook, by index or name (None: `scene`, else scene 0)."""
    keep_unreferenced: bool = False
    """Cook meshes that no node of the scene places too (zero instances); by default they are
    neither decoded nor cooked and get no BLAS."""

    def canonical(self) -> dict[str, Any]:
        """The output-affecting options as plain JSON values (cache keys; `recorded` is what
        the file's metadata and input hash hold)."""
        out = {"order": self.order, "tangents": self.vertex.tangents,
               "tangent_method": self.vertex.tangent_method, **self.fixups.canonical(),
               **self.share.canonical()}
        if not self.share.dedup:
            out["dedup"] = False
        if self.scene is not None:  # named only when chosen: the default's files keep bytes
            out["scene"] = self.scene
        if self.keep_unreferenced:
            out["keep_unreferenced"] = True
        return out

    def recorded(self, deduplicated: bool) -> dict[str, Any]:
        """The options a file records: dedup is named only where it merged groups, so a file
        without bit-identical meshes is the same bytes with dedup on or off."""
        out = self.canonical()
        out.pop("dedup", None)
        if deduplicated:
            out["dedup"] = True
        return out


@dataclass
class WeldStats:
    """What the exact weld merged and dropped, over every primitive."""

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

    The bytes are the file's one buffer (a `bytearray`, built in place by `SceneBuffer`, never
    copied into a `bytes`).

    Raises `CookError` on invalid input before anything is written, and for an output that
    cannot take the file (E_IO) or is one of the files the cook read (E_OUTPUT_IS_INPUT), the
    latter two checked right after loading, before the work.
    """
    options = options or CookOptions()
    timer = _Timer()
    warnings: list[str] = []
    with timer.stage("load"):
        doc = load(input_path, options.limits)
        if output_path is not None:
            _check_output(output_path, doc)
        reader = AccessorReader(doc)
        inputs = hash_inputs(doc)
    with timer.stage("traverse"):
        placements, traversal_stats = traverse(doc, reader, options.scene)
    if traversal_stats.scene is None:
        warnings.append("the file has no scene: its meshes are cooked with zero instances")
    referenced = None if options.keep_unreferenced or traversal_stats.scene is None else \
        sorted(set(placements.mesh.tolist()))
    with timer.stage("ingest"):
        source_meshes, ingest_stats = ingest(
            doc, reader, unweld_all=options.vertex.tangents == "always"
            or options.fixups.normals == "flat", meshes=referenced,
            tangents=options.vertex.tangents, tangent_method=options.vertex.tangent_method)
        source_meshes, placements, morph_stats = pose_meshes(doc, reader, source_meshes,
                                                             placements)
        del reader  # its decoded accessors live on only where a primitive holds them
        _drop_input_bytes(doc)

    with timer.stage("fixups"):
        fixup_stats = apply_fixups(source_meshes, options.fixups, progress=options.progress)
    materials, material_stats = read_materials(doc, source_meshes)
    parts = _cook_primitives(source_meshes, materials, options, timer)
    notices = gather_notices(doc, placements, ingest_stats, materials.transforms)
    if notices:
        warnings.append(summary_line(notices, {u["material"]: u.get("name", "")
                                               for u in materials.transforms.unbaked}))

    with timer.stage("compile"), _coded_limits(doc):
        meshes = mesh_table(parts.mesh_rows, parts.vertices, parts.indices)
        out = _geometry_into_file(meshes, parts)
        sharing, share_stats = share_groups(
            meshes, len(parts.mesh_base) - 1, out.vertices, out.indices,
            fallback_tangents(parts.vertex_stats.records), options.share)
        tables, cstats = compile_scene(meshes, np.asarray(parts.mesh_base, dtype=np.int64),
                                       placements, materials.table,
                                       morton=options.order == "morton", sharing=sharing)
        boxes = tables.instances
        if not (np.isfinite(boxes["aabb_min"]).all() and np.isfinite(boxes["aabb_max"]).all()):
            # Finite float32 positions under a finite transform can still land past float32's
            # range; the runtime rejects a file with such a box, so the cook must not write it.
            raise doc.error(Code.NON_FINITE, "/nodes", "a placed mesh's world bounds overflow "
                            "float32, the precision the scene file stores")

    stats = {
        "ingest": dataclasses.asdict(ingest_stats),
        "traverse": dataclasses.asdict(traversal_stats),
        "vertices": parts.vertex_stats.as_metadata(),
        "weld": dataclasses.asdict(parts.weld_stats),
        "compile": dataclasses.asdict(cstats),
        "prepare": dataclasses.asdict(fixup_stats),  # the fix-ups' key in the file's metadata
        "materials": dataclasses.asdict(material_stats),
        **share_record(share_stats, options.share),
    }
    deduplicated = share_stats.dedup_groups_merged > 0
    metadata = {
        "source": doc.name,
        "cooker": {"name": "himalaya-cook", "version": __version__},
        "options": options.recorded(deduplicated),
        "stats": stats,
        "primitives": parts.vertex_stats.records,
        "warnings": warnings,
        **_optional_records(doc, referenced, morph_stats, materials, notices),
    }
    K = fmt.SectionKind
    section_tables = {
        K.MESHES: meshes, K.INSTANCES: tables.instances, K.GROUPS: tables.groups,
        K.GEOMETRIES: tables.geometries,
        K.TLAS_INSTANCES: tables.tlas_instances, K.MATERIALS: materials.table,
        K.METADATA: _bounded_metadata(doc, metadata),
    }
    flags = int(fmt.HeaderFlags.MORTON_ORDER) if options.order == "morton" else 0
    with timer.stage("write"):
        data = out.finish(section_tables, flags=flags,
                          input_hash=input_hash(doc, options, deduplicated,
                                                 inputs=inputs))
        del out
        if output_path is not None:
            try:
                write_output(output_path, data, protect=doc.inputs)
            except OSError as exc:
                raise output_error(os.fspath(output_path), exc) from None
    return data, CookReport(source=str(input_path), file_bytes=len(data), stats=stats,
                            timings=timer.timings, warnings=warnings)


def _optional_records(doc: Document, referenced: list[int] | None, morph: MorphStats,
                      materials: Materials, notices: dict[str, Any]) -> dict[str, Any]:
    """Metadata keys that exist only where their feature did something, so that the files of
    assets without it keep their bytes: the meshes left out as unreferenced, the morph poses,
    the baked texture transforms and the notices (`cooker.notices`)."""
    out: dict[str, Any] = {}
    n_meshes = len(doc.gltf.meshes or [])
    if referenced is not None and len(referenced) < n_meshes:
        kept = set(referenced)
        out["unreferenced_meshes"] = [m for m in range(n_meshes) if m not in kept]
    if morph.as_metadata():
        out["morph"] = morph.as_metadata()
    if materials.transforms.as_metadata():
        out["texture_transforms"] = materials.transforms.as_metadata()
    if notices:
        out["notices"] = notices
    return out


def _geometry_into_file(meshes: np.ndarray, parts: _CookedPrimitives) -> SceneBuffer:
    """The file's bytes with every mesh's vertices and indices in place, each mesh dropped from
    `parts` as it is copied: the geometry is never held twice (`SceneBuffer`)."""
    out = SceneBuffer(int(meshes["vertex_count"].sum(dtype=np.int64)),
                      int(meshes["index_count"].sum(dtype=np.int64)))
    for k, row in enumerate(meshes):
        v0, i0 = int(row["first_vertex"]), int(row["first_index"])
        out.vertices[v0:v0 + int(row["vertex_count"])] = parts.vertices[k]
        out.indices[i0:i0 + int(row["index_count"])] = parts.indices[k]
        parts.vertices[k] = parts.indices[k] = _DROPPED
    return out


_DROPPED = np.zeros(0)
"""What a copied mesh's place in `_CookedPrimitives` holds once its arrays are freed."""


def _bounded_metadata(doc: Document, metadata: dict[str, Any]) -> np.ndarray:
    """The metadata section, refused (E_LIMIT, exit 1) when larger than a reader decodes.

    Why here: it holds a record per primitive and per warning, so it grows with the asset, and
    past `runtime.checks.MAX_METADATA_BYTES` the writer would refuse the cook's own file, which
    the CLI reports as a cooker bug (exit 3) although the input is what is too large.
    """
    encoded = encode_metadata(metadata)
    if encoded.size > checks.MAX_METADATA_BYTES:
        raise doc.error(Code.LIMIT, "/meshes", f"the scene's metadata would be {encoded.size} "
                        f"bytes (a record per primitive), more than the "
                        f"{checks.MAX_METADATA_BYTES} a reader decodes")
    return encoded


def _drop_input_bytes(doc: Document) -> None:
    """Let the asset's bytes and buffers go once every accessor the cook reads is decoded.

    Why: a GLB and its buffers are about the size of the file the cook writes (0.7x for an
    indexed mesh), and nothing after ingest and morph posing reads them (the input hash is
    taken at load, `hash_inputs`); held to the end they sat under every later stage's peak.
    """
    doc.buffers = []
    doc.source_bytes = b""


def _check_output(output_path: str | os.PathLike[str], doc: Document) -> None:
    """Refuse an unusable output before the work: the source, a buffer, a directory, ..."""
    try:
        check_output(output_path, doc.inputs)
    except OSError as exc:
        raise output_error(os.fspath(output_path), exc) from None


@contextmanager
def _coded_limits(doc: Document) -> Iterator[None]:
    """A scene too large for the format's fixed-width fields is invalid input (exit 1)."""
    try:
        yield
    except SceneLimitError as exc:
        raise doc.error(Code.LIMIT, "", str(exc)) from None


def fallback_tangents(records: list[dict[str, Any]]) -> np.ndarray:
    """(mesh rows,) bool: the mesh's tangents are the fallback basis, which no normal map
    reads and which instance recovery therefore does not compare."""
    return np.array([r.get("tangents") == "fallback" for r in records], dtype=bool)


def share_record(stats: ShareStats, options: ShareOptions) -> dict[str, Any]:
    """The metadata's "share" stats where sharing changed or may change the output (absent
    otherwise, so a file without duplicates keeps its bytes)."""
    if stats.dedup_groups_merged or options.recover is not None:
        return {"share": dataclasses.asdict(stats)}
    return {}


def input_hash(doc: Document, options: CookOptions, deduplicated: bool = False, *,
               inputs: Any = None) -> bytes:
    """SHA-256 over every input byte (the glTF/GLB and each buffer) and the recorded options.

    `inputs` is `hash_inputs(doc)` taken earlier (the cook takes it at load and then lets the
    bytes go); without it the document's bytes are hashed now.
    """
    h = (hash_inputs(doc) if inputs is None else inputs).copy()
    h.update(json.dumps(options.recorded(deduplicated), sort_keys=True).encode())
    return h.digest()


def hash_inputs(doc: Document) -> Any:
    """The input hash's SHA-256 state over every input byte, before the options are added.

    Each byte is hashed once: a GLB's BIN chunk and data-URI buffers are already part of
    ``source_bytes``, so only buffers read from their own files are added.
    """
    h = hashlib.sha256(b"himalaya-cook input v1\0")
    external = [part for part, buf in zip(doc.buffers, doc.gltf.buffers or [], strict=True)
                if isinstance(buf.uri, str) and not buf.uri.startswith("data:")]
    for part in (doc.source_bytes, *external):
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h


@dataclass
class _CookedPrimitives:
    """The per-primitive stages' output, in mesh table order."""

    vertices: list[np.ndarray] = field(default_factory=list)
    indices: list[np.ndarray] = field(default_factory=list)
    mesh_rows: list[tuple] = field(default_factory=list)
    mesh_base: list[int] = field(default_factory=lambda: [0])  # first row of each glTF mesh
    vertex_stats: VertexStats = field(default_factory=VertexStats)
    weld_stats: WeldStats = field(default_factory=WeldStats)


def _cook_primitives(source_meshes: list[list[SourcePrimitive]], materials: Materials,
                     options: CookOptions, timer: _Timer) -> _CookedPrimitives:
    """vertices -> weld -> order for every triangle primitive, in glTF mesh/primitive order.

    Consumes `source_meshes`: each primitive leaves its list as it is cooked, so the decoded
    arrays of a primitive no other one shares are freed before the next one is built.
    """
    out = _CookedPrimitives()
    wstats = out.weld_stats
    for group, prims in enumerate(source_meshes):  # a glTF mesh, or a further morph pose
        prims.reverse()
        while prims:
            # Dropped once cooked, its decoded arrays with it. A copy of the record: the vertex
            # stage may take arrays over from it, and a morph pose can list one primitive twice.
            src = dataclasses.replace(prims.pop())
            if not src.is_triangles:
                continue
            mat = materials.index(src.material)
            with timer.stage("vertices"):
                built = build_vertices(src, materials.infos[mat], options.vertex,
                                       out.vertex_stats)
                if group != src.mesh:
                    out.vertex_stats.records[-1]["group"] = group
                primitive = src.primitive
                del src  # its attributes are packed: only `built` holds what the weld reads
            with timer.stage("weld"):
                wstats.input_vertices += built.input_vertices
                verts, tri, dropped = (drop_collapsed(built.vertices, built.triangles)
                                       if built.grouped else weld(built.vertices,
                                                                  built.triangles))
                del built
                wstats.dropped_degenerate_triangles += dropped
                wstats.output_vertices += int(verts.shape[0])
            with timer.stage("order"):
                if options.order == "morton" and tri.shape[0] > 1:
                    tri = tri[triangle_order(verts["position"], tri)]
                    verts, tri = compact_first_use(verts, tri)
            out.mesh_rows.append(mesh_row(group, primitive, mat, verts, tri))
            out.vertices.append(verts)
            out.indices.append(tri.astype(np.uint32).reshape(-1))
            del verts, tri  # the int64 triangles, not under the next primitive's weld
        out.mesh_base.append(len(out.mesh_rows))
    return out


def drop_collapsed(vertices: np.ndarray, triangles: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, int]:
    """`cooker.weld.weld` of vertices that are already bitwise distinct: drop the triangles
    with two corners on one vertex and renumber in first use, as the weld does after grouping."""
    keep = ((triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2])
            & (triangles[:, 0] != triangles[:, 2]))
    dropped = int(triangles.shape[0] - np.count_nonzero(keep))
    verts, tri = compact_first_use(vertices, triangles[keep])
    return verts, tri, dropped


__all__ = ["CookOptions", "CookReport", "cook", "input_hash"]
