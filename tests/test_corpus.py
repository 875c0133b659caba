"""Every corpus model cooks, and what comes out matches an independent reading of the glTF.

The expected numbers come from `tests/support/gltf_reference.py`, which shares no code with the
cooker: triangles (plus dropped degenerates) equal the source's, one instance per (node, triangle
primitive) placement in traversal order with the same world matrix, and each mesh holds the
source primitive's triangles bit for bit in local space, corner order kept, only reordered.
Negative models fail with exit code 1 and leave no file behind.

Each model is cooked once per module (in-process through `cooker.cli.main`, which is what the
console script runs); a few cases go through the real console script to pin its exit codes.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import runtime
from cooker import cli
from runtime import format as fmt
from tests.support import gltf_reference as ref
from tests.support.paths import REPO_ROOT


@dataclass
class Cooked:
    source: Path
    output: Path
    rc: int
    stderr: str
    summary: dict[str, Any]
    doc: ref.Document
    scene: runtime.Scene | None


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


def cook(source: Path, out_dir: Path) -> Cooked:
    output = out_dir / (source.stem + fmt.FILE_EXTENSION)
    rc, _, err = run_cli(["cook", str(source), "-o", str(output), "-q"])
    summary: dict[str, Any] = {}
    scene = None
    if rc == 0:
        irc, text, ierr = run_cli(["inspect", str(output), "--json"])
        assert irc == 0, ierr
        summary = json.loads(text)
        scene = runtime.open(output)
    return Cooked(source, output, rc, err, summary, ref.load(source), scene)


@pytest.fixture(scope="module")
def cooked(positive_entry: dict[str, Any], tmp_path_factory: pytest.TempPathFactory):
    c = cook(Path(positive_entry["file"]), tmp_path_factory.mktemp("cooked"))
    yield c
    if c.scene is not None:
        c.scene.close()


@pytest.fixture(scope="module")
def cooked_sample(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("sample")
    gltf = folder / "sample_scene.gltf"
    subprocess.run([sys.executable, str(REPO_ROOT / "samples" / "make_sample_scene.py"),
                    str(gltf)], check=True)
    c = cook(gltf, folder)
    yield c
    if c.scene is not None:
        c.scene.close()


# ---------------------------------------------------------------------------------------------
# Checks, shared by the corpus and the sample scene


def check_cooks(c: Cooked) -> None:
    assert c.rc == 0, f"{c.source}: exit {c.rc}: {c.stderr}"
    assert c.output.is_file()
    assert c.summary["file_bytes"] == c.output.stat().st_size


def check_counts(c: Cooked) -> None:
    check_cooks(c)
    stats = ref.primitive_stats(c.doc)
    s = c.summary
    got = {k: s[k] for k in ("instances", "materials", "meshes", "skipped_primitives",
                             "flat_normal_primitives")}
    got["triangles_with_dropped"] = s["triangles"] + s["dropped_degenerate_triangles"]
    want = {
        "triangles_with_dropped": ref.source_triangle_count(c.doc),
        "instances": len(ref.instance_pairs(c.doc)),
        "materials": ref.expected_material_count(c.doc),
        "meshes": stats.triangle_primitives,
        "skipped_primitives": stats.points_primitives + stats.lines_primitives,
        "flat_normal_primitives": stats.triangle_primitives_without_normal,
    }
    assert got == want
    assert s["triangles"] == s["indices"] // 3 == c.scene.triangle_count


def _bits(tris: np.ndarray) -> np.ndarray:
    """(T, 3, 3) float32 -> (T, 9) uint32 bit patterns (so -0.0 != 0.0 and NaNs compare)."""
    return np.ascontiguousarray(tris, dtype=np.float32).reshape(-1, 9).view(np.uint32)


def _multiset(rows: np.ndarray) -> dict[bytes, int]:
    uniq, counts = np.unique(rows, axis=0, return_counts=True)
    return {r.tobytes(): int(n) for r, n in zip(uniq, counts, strict=True)}


def check_local_triangles(c: Cooked) -> None:
    """Per mesh: cooked triangles = source triangles minus index-degenerates, bit-exact."""
    check_cooks(c)
    scene = c.scene
    source_prims = [(m, p) for m, mesh in enumerate(c.doc.gltf.get("meshes", []))
                    for p, prim in enumerate(mesh["primitives"])
                    if prim.get("mode", ref.TRIANGLES) in ref.TRIANGLE_MODES]
    cooked_prims = list(zip(scene.meshes["group_id"].tolist(),
                            scene.meshes["primitive"].tolist(), strict=True))
    assert cooked_prims == source_prims
    dropped_total = 0
    for k, (m, p) in enumerate(source_prims):
        cooked = scene.mesh_vertices(k)["position"][scene.mesh_indices(k)]
        src = _bits(ref.local_triangles(c.doc, m, p))
        have, want = _multiset(_bits(cooked)), _multiset(src)
        extra = {r: n - want.get(r, 0) for r, n in have.items() if n > want.get(r, 0)}
        assert not extra, f"mesh {k} (/meshes/{m}/primitives/{p}): {sum(extra.values())} " \
                          f"cooked triangles not in the source (corner order counts)"
        missing = [np.frombuffer(r, np.uint32).reshape(3, 3) for r, n in want.items()
                   for _ in range(n - have.get(r, 0))]
        # Only a triangle with two bit-identical corner positions can weld into a repeated index.
        for tri in missing:
            assert (tri[0] == tri[1]).all() or (tri[1] == tri[2]).all() \
                or (tri[0] == tri[2]).all(), f"mesh {k}: a non-degenerate triangle was dropped"
        dropped_total += len(missing)
    assert dropped_total == c.summary["dropped_degenerate_triangles"]


def check_instances(c: Cooked) -> None:
    """Instances in traversal order: same (mesh, primitive) and world matrix as the source."""
    check_cooks(c)
    scene = c.scene
    pairs = ref.instance_pairs(c.doc)
    inst = scene.instances
    assert len(inst) == len(pairs)
    if not pairs:
        return
    mesh_key = np.stack([scene.meshes["group_id"], scene.meshes["primitive"]], axis=1)
    got_keys = mesh_key[inst["mesh_id"]].tolist()
    assert got_keys == [[pr.mesh, pr.primitive] for pr in pairs]
    want = np.stack([pr.world for pr in pairs])
    scale = max(1.0, float(np.abs(want[:, :3, 3]).max()))
    np.testing.assert_allclose(inst["transform"], want.astype(np.float32), rtol=1e-6,
                               atol=1e-6 * scale)
    np.testing.assert_array_equal(inst["material_id"], scene.meshes["material_id"][inst["mesh_id"]])


def check_world_bounds(c: Cooked) -> None:
    """Each instance's world AABB holds its mesh's cooked vertices, transformed in float64."""
    check_cooks(c)
    scene = c.scene
    for i, row in enumerate(scene.instances):
        pos = scene.mesh_vertices(int(row["mesh_id"]))["position"].astype(np.float64)
        if len(pos) == 0:
            continue
        t = row["transform"].astype(np.float64)
        world = pos @ t[:3, :3].T + t[:3, 3]
        lo, hi = world.min(axis=0), world.max(axis=0)
        slack = 1e-6 * max(1.0, float(np.abs(world).max()))
        assert (row["aabb_min"] <= lo + slack).all() and (row["aabb_max"] >= hi - slack).all(), i


def _serving_groups(scene: runtime.Scene) -> dict[int, int]:
    """Group -> the first group with the same live meshes byte for byte (content dedup), for
    every group with triangles; a plain dictionary of bytes, independent of the cooker's."""
    content: dict[int, list[bytes]] = {}
    for k, row in enumerate(scene.meshes):
        if not row["flags"] & fmt.MeshFlags.DEGENERATE:
            content.setdefault(int(row["group_id"]), []).append(
                scene.mesh_vertices(k).tobytes() + scene.mesh_indices(k).tobytes()
                + int(row["material_id"]).to_bytes(4, "little"))
    first: dict[tuple[bytes, ...], int] = {}
    return {g: first.setdefault(tuple(parts), g) for g, parts in sorted(content.items())}


def check_tlas(c: Cooked) -> None:
    """One TLAS instance per unique (serving group, world matrix); mirrored ones flip."""
    check_cooks(c)
    scene = c.scene
    serving = _serving_groups(scene)
    placements = {}
    for n, world, _ in ref.traverse(c.doc):
        m = c.doc.gltf["nodes"][n].get("mesh")
        if m is None or m not in serving:
            continue
        for w in ref.instance_copies(c.doc, n, world):
            placements.setdefault((serving[m], w.astype(np.float32).tobytes()), w)
    tlas = scene.tlas_instances
    assert len(tlas) == len(placements)
    groups = sorted(int(g) for g in tlas["group_id"])
    assert groups == sorted(m for m, _ in placements)
    flip = fmt.unpack_tlas_words(tlas)[3] & np.uint32(fmt.InstanceFlags.TRIANGLE_FLIP_FACING)
    det = np.linalg.det(tlas["transform"][:, :, :3].astype(np.float64))
    np.testing.assert_array_equal(flip != 0, det < 0)


CHECKS = [check_counts, check_local_triangles, check_instances, check_world_bounds, check_tlas]


# ---------------------------------------------------------------------------------------------
# Tests


@pytest.mark.parametrize("check", [check_cooks, *CHECKS], ids=lambda f: f.__name__)
def test_corpus_model_matches_the_independent_reader(cooked: Cooked, check) -> None:
    """Each check on each model: it cooks; counts match the reader; local triangles are the
    source's bit for bit; instances follow traversal with the source's world matrices; world
    bounds hold their geometry; one TLAS instance per unique placement."""
    check(cooked)


@pytest.mark.parametrize("check", CHECKS, ids=[f.__name__ for f in CHECKS])
def test_sample_scene_matches_the_independent_reader(cooked_sample: Cooked, check) -> None:
    check(cooked_sample)


def test_sample_scene_exercises_what_it_promises(cooked_sample: Cooked) -> None:
    s = cooked_sample.summary
    check_cooks(cooked_sample)
    assert s["skipped_primitives"] == 2  # one points, one lines primitive
    assert s["dropped_degenerate_triangles"] == 3  # the stitched strip's repeated indices
    assert s["flat_normal_primitives"] == 2
    assert s["tlas_duplicates_dropped"] == 1  # twin a / twin b
    tlas = cooked_sample.scene.tlas_instances
    flags = fmt.unpack_tlas_words(tlas)[3]
    assert np.count_nonzero(flags & fmt.InstanceFlags.TRIANGLE_FLIP_FACING) == 1  # duo mirrored
    assert np.count_nonzero(flags & fmt.InstanceFlags.TRIANGLE_FACING_CULL_DISABLE) == 1  # strip
    mats = cooked_sample.scene.materials
    assert sorted(mats["alpha_mode"].tolist()) == [0, 0, 0, 0, 1, 2]  # 5 glTF + default
    assert mats["normal_texcoord"].tolist().count(0) == 1


def test_sample_header_hash_and_metadata_follow_format_md(cooked_sample: Cooked) -> None:
    """docs/FORMAT.md's input_hash recipe and metadata keys, recomputed from the input files."""
    import hashlib

    check_cooks(cooked_sample)
    scene = cooked_sample.scene
    meta = scene.metadata
    assert {"source", "cooker", "options", "stats", "primitives", "warnings"} <= set(meta)
    assert meta["source"] == cooked_sample.source.name
    h = hashlib.sha256(b"himalaya-cook input v1\0")
    own_files = [part for part, buf in zip(cooked_sample.doc.buffers,
                                           cooked_sample.doc.gltf["buffers"], strict=True)
                 if not buf.get("uri", "data:").startswith("data:")]  # BIN, data: in the file
    for part in (cooked_sample.source.read_bytes(), *own_files):
        h.update(len(part).to_bytes(8, "little") + part)
    h.update(json.dumps(meta["options"], sort_keys=True).encode())
    at = fmt.HEADER_DTYPE.fields["input_hash"][1]  # raw bytes of the u8[32] field
    assert scene.header.tobytes()[at:at + 32] == h.digest()
    assert scene.flags == fmt.HeaderFlags.MORTON_ORDER


def test_negative_model_fails_with_exit_1_and_leaves_no_file(negative_entry: dict[str, Any],
                                                              tmp_path: Path) -> None:
    output = tmp_path / "out.hscene"
    rc, _, err = run_cli(["cook", negative_entry["file"], "-o", str(output)])
    assert rc == 1, err
    assert err.startswith("error: ") and "E_" in err  # a coded error
    assert list(tmp_path.iterdir()) == []  # neither the output nor a temporary file


def _console_script() -> list[str]:
    script = Path(sys.executable).parent / "himalaya-cook"
    if script.is_file():
        return [str(script)]
    found = shutil.which("himalaya-cook")
    return [found] if found else [sys.executable, "-m", "cooker.cli"]


def test_console_script_exit_codes(corpus_dir: Path, tmp_path: Path) -> None:
    """The installed entry point maps outcomes to 0 (ok), 1 (invalid input), 2 (usage)."""
    out = tmp_path / "box.hscene"
    ok = subprocess.run([*_console_script(), "cook", str(corpus_dir / "Box" / "Box.gltf"), "-o",
                         str(out), "-q"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert out.is_file()
    bad = tmp_path / "bad.hscene"
    restart = (corpus_dir / "AssetGenerator_Negative_Mesh_PrimitiveRestart"
               / "Mesh_PrimitiveRestart_08.gltf")
    neg = subprocess.run([*_console_script(), "cook", str(restart), "-o", str(bad)],
                         capture_output=True, text=True)
    assert neg.returncode == 1, neg.stderr
    assert not bad.exists()
    usage = subprocess.run([*_console_script(), "cook", str(restart)], capture_output=True,
                           text=True)
    assert usage.returncode == 2
