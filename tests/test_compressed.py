"""Compressed geometry: meshopt buffer views and Draco primitives cook like their plain twins.

* The meshopt decoder is the reference's bit for bit: on 116 reference vectors (every mode,
  both attribute versions, every filter; `scripts/meshopt_vectors.mjs`) and on every
  accessor of every EXT meshopt file of the compressed corpus against its reference decode.
* Every compressed corpus file cooks; EXT meshopt and Draco variants give the world-space
  triangles (positions and uv0 per corner, as multisets) of their reference decode's cook bit
  for bit, KHR meshopt variants its triangle count; the compressed files of the main corpus
  cook to their uncompressed twin's triangle count.
* Hostile compressed payloads (truncated, bit-flipped, wrong stride, count, mode and filter,
  decoded sizes past the declared ones) end in success or a coded error, quickly.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import runtime
from cooker import meshopt_decode as md
from cooker.accessors import AccessorReader
from cooker.cook import CookOptions, cook
from cooker.errors import Code, CookError
from cooker.gltf_io import load
from tests.support import compressed as cz
from tests.support import fuzz
from tests.support.paths import REPO_ROOT

VECTORS = REPO_ROOT / "tests" / "data" / "meshopt"
DECODERS = {"ATTRIBUTES": md.decode_attributes, "TRIANGLES": md.decode_triangles,
            "INDICES": md.decode_indices}


def _vectors() -> tuple[list[dict[str, Any]], bytes]:
    index = json.loads((VECTORS / "vectors.json").read_text(encoding="utf-8"))
    return index["cases"], (VECTORS / "vectors.bin").read_bytes()


def _decode(case: dict[str, Any], data: bytes) -> np.ndarray:
    out = DECODERS[case["mode"]](data, case["count"], case["stride"])
    md.unfilter(out, case["filter"], case["count"], case["stride"])
    return out


def test_meshopt_decoder_matches_the_reference_on_every_vector() -> None:
    cases, blob = _vectors()
    assert {c["mode"] for c in cases} == set(md.MODES)
    assert {c["filter"] for c in cases} == set(md.FILTERS)
    assert {c["version"] for c in cases if c["mode"] == "ATTRIBUTES"} == {0, 1}
    wrong = []
    for c in cases:
        start, n = c["encoded"]
        got = hashlib.sha256(_decode(c, blob[start:start + n]).tobytes()).hexdigest()
        if got != c["sha256"]:
            wrong.append(c["name"])
    assert not wrong


def test_meshopt_streams_cut_or_extended_by_a_byte_are_refused() -> None:
    """The stream's length is exact: one byte short or one extra is a MeshoptError."""
    cases, blob = _vectors()
    for c in cases[::7]:
        start, n = c["encoded"]
        data = blob[start:start + n]
        for bad in (data[:-1], data + b"\0", data[:1]):
            with pytest.raises(md.MeshoptError):
                _decode(c, bad)


def _uses(doc: Any) -> dict[tuple, int]:
    """Accessor per use (mesh, primitive, attribute / indices; instancing attributes)."""
    out: dict[tuple, int] = {}
    for m, mesh in enumerate(doc.gltf.meshes or []):
        for p, prim in enumerate(mesh.primitives):
            attrs = prim.attributes if isinstance(prim.attributes, dict) else vars(
                prim.attributes)
            out.update({(m, p, k): v for k, v in attrs.items() if v is not None})
            if prim.indices is not None:
                out[(m, p, "indices")] = prim.indices
    for n, node in enumerate(doc.gltf.nodes or []):
        inst = (node.extensions or {}).get("EXT_mesh_gpu_instancing")
        if inst:
            out.update({("node", n, k): v for k, v in inst["attributes"].items()})
    return out


EXT_MESHOPT = cz.compressed_files(cz.EXACT_VARIANTS[:4])


@pytest.mark.parametrize("path", EXT_MESHOPT or [None],
                         ids=[f"{p.parent.name}-{p.stem}" for p in EXT_MESHOPT] or ["absent"])
def test_meshopt_decoded_accessors_equal_the_reference_decode(path: Path | None) -> None:
    if path is None:
        pytest.skip(f"no compressed corpus at {cz.COMPRESSED_DIR}")
    doc, ref = load(path), load(cz.reference_of(path))
    assert doc.meshopt and not ref.meshopt
    mine, theirs = AccessorReader(doc), AccessorReader(ref)
    uses, ref_uses = _uses(doc), _uses(ref)
    assert uses.keys() == ref_uses.keys()
    for key, acc in uses.items():
        a, b = mine.raw(acc, ""), theirs.raw(ref_uses[key], "")
        assert a.dtype == b.dtype and a.shape == b.shape, key
        assert a.tobytes() == b.tobytes(), key


def _cook_scene(path: Path, tmp: Path) -> runtime.Scene:
    out = tmp / (path.parent.name + "-" + path.stem + ".hscene")
    cook(path, out, CookOptions())
    return runtime.open(out)


EXACT = cz.compressed_files(cz.EXACT_VARIANTS)
KHR = cz.compressed_files(cz.KHR_VARIANTS)


@pytest.mark.parametrize("path", EXACT or [None],
                         ids=[f"{p.parent.name}-{p.stem}" for p in EXACT] or ["absent"])
def test_compressed_file_cooks_to_its_reference_decodes_triangles(path: Path | None,
                                                                    tmp_path: Path) -> None:
    if path is None:
        pytest.skip(f"no compressed corpus at {cz.COMPRESSED_DIR}")
    with _cook_scene(path, tmp_path) as got, _cook_scene(cz.reference_of(path), tmp_path) as want:
        a, b = cz.world_triangles(got), cz.world_triangles(want)
        assert a.shape == b.shape and a.shape[0] > 0
        assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize("path", KHR or [None],
                         ids=[f"{p.parent.name}-{p.stem}" for p in KHR] or ["absent"])
def test_khr_meshopt_file_cooks_to_its_references_triangle_count(path: Path | None,
                                                                   tmp_path: Path) -> None:
    if path is None:
        pytest.skip(f"no compressed corpus at {cz.COMPRESSED_DIR}")
    assert load(path).meshopt
    with _cook_scene(path, tmp_path) as got, _cook_scene(cz.reference_of(path), tmp_path) as want:
        assert got.triangle_count > 0 and got.triangle_count == want.triangle_count


def _triangles(path: Path, tmp: Path) -> tuple[int, int]:
    """(source triangles, cooked triangles + the degenerate ones the weld dropped)."""
    out = tmp / (path.parent.name + ".hscene")
    _, report = cook(path, out, CookOptions())
    with runtime.open(out) as scene:
        cooked = scene.triangle_count
    return (report.stats["ingest"]["source_triangles"],
            cooked + report.stats["weld"]["dropped_degenerate_triangles"])


def test_compressed_corpus_file_cooks_to_its_twins_triangle_count(
        compressed_entry: dict[str, Any], tmp_path: Path) -> None:
    """Draco's quantization can make a few corners bit-identical, so the weld may drop
    triangles its twin keeps (Lantern_Draco: 14 of 5394): the triangles read and the triangles
    cooked plus dropped equal the twin's."""
    got = _triangles(Path(compressed_entry["file"]), tmp_path)
    want = _triangles(cz.twin_of(compressed_entry), tmp_path)
    assert got[0] > 0 and got == want


# --- hostile payloads ---------------------------------------------------------------------------

FUZZ_CASES = 240


@pytest.fixture(scope="module")
def workspace(corpus_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> fuzz.Workspace:
    if not all((corpus_dir / rel).is_file() for rel in fuzz.COMPRESSED_SEEDS):
        pytest.skip("compressed fuzz seeds missing from the corpus")
    return fuzz.make_workspace(corpus_dir, tmp_path_factory.mktemp("czfuzz"), scenes=False)


def test_hostile_compressed_payloads_end_in_success_or_a_coded_error(
        workspace: fuzz.Workspace) -> None:
    outcomes: dict[str, int] = {}
    slowest = 0.0
    for case_id in range(FUZZ_CASES):
        outcome, seconds, detail = fuzz.run_case(workspace, 1, case_id, 20.0, "compressed")
        assert not outcome.startswith(("CRASH", "TIMEOUT")), detail or outcome
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
        slowest = max(slowest, seconds)
    assert slowest < 5.0, outcomes
    # The mutations reach both decoders' refusals and still let valid variants through.
    for needed in ("cook:ok", "cook:E_MESHOPT", "cook:E_DRACO"):
        assert outcomes.get(needed, 0) > 0, (needed, outcomes)


def test_meshopt_view_declaring_more_than_its_buffer_limit_is_refused_before_decoding(
        corpus_dir: Path, tmp_path: Path) -> None:
    """count x byteStride is checked against the buffer limit at load: no allocation."""
    folder = tmp_path / "m"
    src = corpus_dir / "BoxMeshopt"
    folder.mkdir()
    (folder / "BoxMeshopt.bin").write_bytes((src / "BoxMeshopt.bin").read_bytes())
    g = json.loads((src / "BoxMeshopt.gltf").read_text())
    ext = g["bufferViews"][1]["extensions"]["EXT_meshopt_compression"]
    ext["count"] = 1 << 40
    g["bufferViews"][1]["byteLength"] = ext["count"] * ext["byteStride"]
    (folder / "BoxMeshopt.gltf").write_text(json.dumps(g))
    t0 = time.perf_counter()
    with pytest.raises(CookError) as info:
        cook(folder / "BoxMeshopt.gltf", None, CookOptions())
    assert info.value.code == Code.LIMIT
    assert info.value.pointer == "/bufferViews/1/extensions/EXT_meshopt_compression/count"
    assert time.perf_counter() - t0 < 2.0
