"""Nothing silent: what a cook skipped or approximated, as facts and as one warning line.

Why: a cook that drops point primitives, ignores an extension, poses a skin in its bind pose
or leaves a texture transform unbaked still succeeds, and its output looks complete. The facts
go into the file's metadata ("notices", read by `inspect --json`) and one summary line, naming
each fact's validation code (docs/VALIDATION.md), goes to the cook's warnings (stderr, unless
`-q`). An asset with nothing to report has no notices: its file's bytes do not change.
"""

from __future__ import annotations

from typing import Any

from .gltf_io import SUPPORTED_EXTENSIONS, Document
from .ingest import IngestStats
from .scene_graph import Placements
from .texture_transform import TextureTransformStats

SUMMARY_PREFIX = "skipped or approximated: "


def gather_notices(doc: Document, placements: Placements, ingest: IngestStats,
                   transforms: TextureTransformStats) -> dict[str, Any]:
    """The notices of one cook, keys present only where there is something to say."""
    out: dict[str, Any] = {}
    for key, value in (("no_position_primitives", ingest.skipped_no_position_primitives),
                       ("point_primitives", ingest.skipped_point_primitives),
                       ("line_primitives", ingest.skipped_line_primitives)):
        if value:
            out[key] = int(value)
    used = doc.raw_json.get("extensionsUsed")
    ignored = sorted({e for e in used if isinstance(e, str) and e not in SUPPORTED_EXTENSIONS}
                     ) if isinstance(used, list) else []
    if ignored:
        out["ignored_extensions"] = ignored
    skins = bind_pose_skins(doc, placements)
    if skins:
        out["bind_pose_skins"] = skins
    if transforms.unbaked:
        out["unbaked_texture_transforms"] = [int(u["material"]) for u in transforms.unbaked]
    return out


def bind_pose_skins(doc: Document, placements: Placements) -> list[int]:
    """Skins of the placed mesh nodes: cooked as stored (the bind pose), never skinned."""
    nodes = doc.raw_json.get("nodes")
    nodes = nodes if isinstance(nodes, list) else []
    skins = set()
    for n in set(placements.node.tolist()):
        skin = nodes[n].get("skin") if isinstance(nodes[n], dict) else None
        if type(skin) is int and skin >= 0:
            skins.add(skin)
    return sorted(skins)


def summary_line(notices: dict[str, Any], materials: dict[int, str] | None = None) -> str:
    """One line, each fact with its code: "skipped or approximated: 2 line primitives
    (W_NON_TRIANGLES); extension KHR_x ignored (W_EXTENSION_IGNORED); ..."."""
    parts: list[str] = []
    n = notices.get("no_position_primitives", 0)
    if n:
        parts.append(f"{_count(n, 'primitive')} without POSITION (W_NO_POSITION)")
    for key, kind in (("point_primitives", "point"), ("line_primitives", "line")):
        n = notices.get(key, 0)
        if n:
            parts.append(f"{_count(n, kind + ' primitive')} (W_NON_TRIANGLES)")
    ext = notices.get("ignored_extensions", [])
    if ext:
        parts.append(f"extension{'s' if len(ext) > 1 else ''} {', '.join(ext)} ignored "
                     "(W_EXTENSION_IGNORED)")
    skins = notices.get("bind_pose_skins", [])
    if skins:
        parts.append(f"skin{'s' if len(skins) > 1 else ''} "
                     f"{', '.join(f'/skins/{s}' for s in skins)} in bind pose "
                     "(W_SKIN_BIND_POSE)")
    mats = notices.get("unbaked_texture_transforms", [])
    if mats:
        named = ", ".join(f"/materials/{m}" + (f" ({materials[m]!r})" if materials
                                                and materials.get(m) else "") for m in mats)
        parts.append(f"texture transforms not baked in {named}: tangents follow the normal "
                     "texture's (W_TEXTURE_TRANSFORM_UNBAKED)")
    return SUMMARY_PREFIX + "; ".join(parts)


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"
