"""A scene file rewritten in place after `runtime.open`: the load refuses it with a code, never
crashes, whatever table the rewrite changed (issue class "what reaches the GPU is what was
checked").

What is proved, in a child process on lavapipe with the validation layer on (a crash there is a
failed case, not a dead test run): for a rewrite of each table a build or a shader follows (an
index out of its mesh's range, a bad group, geometry, mesh or material id, a wrong custom
index, unknown flags, a NaN transform or vertex), for valid changes of vertex bytes, for the
tables no GPU reads, for truncation, growth and a file replaced by another valid scene, the
load raises `SceneFormatError` with the code the rule it breaks has (E_HSCENE_CHECKSUM where
only the CRC `runtime.open` verified can tell, E_HSCENE_CHANGED where only the file's size or
timestamps can); the same when the rewrite races the load, after its table check; and for
randomly generated single-field rewrites (the CRCs recomputed, so only the content can tell)
the code is the one `runtime.open` of the rewritten file gives, or CHECKSUM/CHANGED where that
file is itself valid.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import runtime
from runtime import format as fmt
from runtime import synthetic as syn
from runtime.checks import SceneCode
from runtime.container import pack, write_scene
from tests.support.paths import REPO_ROOT
from tests.support.rewrite import RewriteCase, write_cases

pytestmark = pytest.mark.vulkan
K = fmt.SectionKind
Tables = dict[fmt.SectionKind, np.ndarray]


def _base_tables(z: float = 0.0) -> Tables:
    t = np.eye(4)
    t[:3, 3] = (3.0, 0.0, 1.0)
    return syn.scene_tables([[syn.grid_mesh(3, z=z), syn.grid_mesh(2, size=0.5)],
                             [syn.grid_mesh(4, z=z + 0.25)]],
                            [syn.Placement(0), syn.Placement(1, t), syn.Placement(0, t @ t)])


def _packed(tables: Tables) -> bytes:
    """The tables as file bytes with valid CRCs and no checks: what a hostile writer makes."""
    return pack(tables, flags=0, input_hash=bytes(32))


def _mutated(edit: Callable[[Tables], None]) -> bytes:
    tables = {k: np.array(v) for k, v in _base_tables().items()}
    edit(tables)
    return _packed(tables)


def _set(kind: fmt.SectionKind, field: str, row: int, value: object) -> Callable[[Tables], None]:
    def edit(t: Tables) -> None:
        (t[kind][field] if field else t[kind])[row] = value
    return edit


def _bad_index(t: Tables) -> None:
    m = t[K.MESHES][1]
    t[K.INDICES][int(m["first_index"]) + 4] = int(m["vertex_count"]) + 7


def _custom_index(t: Tables) -> None:
    custom, mask, sbt, flags = fmt.unpack_tlas_words(t[K.TLAS_INSTANCES])
    t[K.TLAS_INSTANCES]["custom_index_mask"], t[K.TLAS_INSTANCES]["sbt_offset_flags"] = \
        fmt.pack_tlas_words(custom + 1, mask, sbt, flags)


def _tlas_flags(t: Tables) -> None:
    t[K.TLAS_INSTANCES]["sbt_offset_flags"][0] |= np.uint32(0x80 << 24)


def _moved_vertices(t: Tables) -> None:
    t[K.VERTICES]["position"][:, 2] += np.float32(0.5)


def _metadata(t: Tables) -> None:
    text = t[K.METADATA].tobytes()
    t[K.METADATA] = np.frombuffer(text.replace(b"runtime", b"RUNTIME"), np.uint8)


SAME_SIZE: dict[str, tuple[Callable[[Tables], None], str | None]] = {
    # name: (edit, code; None: CHECKSUM where open verified the CRCs, else CHANGED)
    "index_past_its_mesh": (_bad_index, "E_HSCENE_RANGE"),
    "index_near_2_32": (_set(K.INDICES, "", 0, 0xFFFFFFF0), "E_HSCENE_RANGE"),
    "tlas_group_id": (_set(K.TLAS_INSTANCES, "group_id", 1, 9), "E_HSCENE_RANGE"),
    "geometry_mesh_id": (_set(K.GEOMETRIES, "mesh_id", 0, 77), "E_HSCENE_RANGE"),
    "geometry_material_id": (_set(K.GEOMETRIES, "material_id", 2, 5), "E_HSCENE_RANGE"),
    "group_geometry_range": (_set(K.GROUPS, "first_geometry", 1, 40), "E_HSCENE_RANGE"),
    "mesh_vertex_count": (_set(K.MESHES, "vertex_count", 0, 1 << 20), "E_HSCENE_RANGE"),
    "mesh_material_id": (_set(K.MESHES, "material_id", 1, 3), "E_HSCENE_RANGE"),
    "tlas_custom_index": (_custom_index, "E_HSCENE_CUSTOM_INDEX"),
    "tlas_flags": (_tlas_flags, "E_HSCENE_FLAGS"),
    "tlas_transform_nan": (_set(K.TLAS_INSTANCES, "transform", 2, np.nan), "E_HSCENE_RANGE"),
    "vertex_nan": (_set(K.VERTICES, "position", 5, np.nan), "E_HSCENE_RANGE"),
    "material_alpha_mode": (_set(K.MATERIALS, "alpha_mode", 0, 9), "E_HSCENE_RANGE"),
    "vertices_moved": (_moved_vertices, None),
    "instance_table_only": (_set(K.INSTANCES, "mesh_id", 0, 50), "E_HSCENE_CHANGED"),
    "metadata_only": (_metadata, "E_HSCENE_CHANGED"),
}


def _run(tmp_path: Path, cases: list[RewriteCase]) -> dict[str, str]:
    spec, progress = tmp_path / "cases.json", tmp_path / "progress"
    write_cases(spec, cases)
    env = dict(os.environ, HIMALAYA_VALIDATION="1")
    proc = subprocess.run([sys.executable, "-m", "tests.support.rewrite", str(spec),
                           str(progress)], cwd=REPO_ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    if proc.returncode != 0:
        last = progress.read_text() if progress.exists() else "<before the first case>"
        if "DeviceError" in proc.stderr:
            pytest.skip(f"no Vulkan ray tracing device with validation: {proc.stderr[-300:]}")
        pytest.fail(f"the child died (rc {proc.returncode}) in case {last!r}:\n"
                    f"{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["messages"] == [], "validation layer:\n" + "\n".join(out["messages"])
    return out["results"]


def _original(tmp_path: Path, name: str) -> str:
    path = tmp_path / f"{name}.hscene"
    write_scene(path, _base_tables(), flags=0, input_hash=bytes(32))
    return str(path)


def _bytes_file(tmp_path: Path, name: str, data: bytes) -> str:
    path = tmp_path / f"{name}.new"
    path.write_bytes(data)
    return str(path)


def test_every_table_rewritten_in_place_is_refused_with_its_code(tmp_path: Path) -> None:
    base = _packed(_base_tables())
    other = _packed(syn.scene_tables([[syn.grid_mesh(12)]], [syn.Placement(0)]))
    same_size_other = _packed(_base_tables(z=-0.5))
    cases: list[RewriteCase] = []
    expected: dict[str, str] = {}
    # "dma": the same rewrites against a load whose checked chunks reach the device by copy
    # commands out of pinned slots (a discrete GPU's path, forced on lavapipe).
    for verify, upload in ((True, "auto"), (False, "auto"), (True, "dma")):
        tag = ("crc" if verify else "nocrc") + ("/dma" if upload == "dma" else "")
        for name, (edit, code) in SAME_SIZE.items():
            data = _mutated(edit)
            assert len(data) == len(base), name
            for when in ("before_load", "after_tables"):
                key = f"{name}/{tag}/{when}"
                cases.append(RewriteCase(key, _original(tmp_path, key.replace("/", "_")),
                                         _bytes_file(tmp_path, key.replace("/", "_"), data),
                                         verify_checksums=verify, when=when, upload=upload))
                if code is None:
                    expected[key] = "E_HSCENE_CHECKSUM" if verify else "E_HSCENE_CHANGED"
                elif when == "after_tables" and name not in ("index_past_its_mesh",
                                                             "index_near_2_32", "vertex_nan"):
                    # The tables were read and checked before this rewrite: the build uses
                    # those copies; the file changed under the load all the same.
                    expected[key] = "E_HSCENE_CHANGED"
                else:
                    expected[key] = code
        for name, data, trunc in (("truncated_half", None, len(base) // 2),
                                  ("truncated_to_table", None, 512),
                                  ("emptied", None, 0),
                                  ("grown", base + bytes(256), None),
                                  ("replaced_by_other_scene", other, None),
                                  ("replaced_by_same_size_scene", same_size_other, None)):
            key = f"{name}/{tag}"
            cases.append(RewriteCase(key, _original(tmp_path, key.replace("/", "_")),
                                     None if data is None else
                                     _bytes_file(tmp_path, key.replace("/", "_"), data),
                                     truncate_to=trunc, verify_checksums=verify,
                                     upload=upload))
            expected[key] = ("E_HSCENE_CHECKSUM" if verify else "E_HSCENE_CHANGED") \
                if name == "replaced_by_same_size_scene" else "E_HSCENE_CHANGED"
    assert len(same_size_other) == len(base) and len(other) != len(base)
    results = _run(tmp_path, cases)
    wrong = {k: (results.get(k), v) for k, v in expected.items() if results.get(k) != v}
    assert not wrong, "case: (got, expected)\n" + "\n".join(f"{k}: {v}"
                                                          for k, v in wrong.items())


# --- generated single-field rewrites ----------------------------------------------------------

GPU_TABLES = (K.VERTICES, K.INDICES, K.MESHES, K.GROUPS, K.GEOMETRIES, K.TLAS_INSTANCES,
              K.MATERIALS)


def _random_edit(rng: np.random.Generator) -> tuple[str, Callable[[Tables], None]]:
    """One field of one row of one table a load reads, set to random bytes (or a nearby
    integer): the structure-aware mutation a hostile writer with a CRC calculator makes."""
    kind = GPU_TABLES[int(rng.integers(len(GPU_TABLES)))]
    dtype = fmt.SECTION_DTYPES[kind]
    names = dtype.names or ("",)
    field = names[int(rng.integers(len(names)))]
    nearby = bool(rng.integers(2))
    seed = int(rng.integers(1 << 30))

    def edit(t: Tables) -> None:
        r = np.random.default_rng(seed)
        table = t[kind]
        row = int(r.integers(len(table)))
        col = table[field] if field else table
        cell = col[row:row + 1]
        raw = cell.view(np.uint8)
        if nearby and np.issubdtype(cell.dtype.base, np.integer) and cell.ndim == 1:
            cell[0] = max(0, int(cell[0]) + int(r.integers(-3, 60)))
        else:
            raw[...] = r.integers(0, 256, raw.shape, dtype=np.uint8)

    return f"{kind.name.lower()}.{field or 'value'}", edit


def _open_code(path: Path) -> str | None:
    try:
        runtime.open(path).close()
    except runtime.SceneFormatError as exc:
        return exc.code.value
    return None


def test_generated_single_field_rewrites_get_the_code_open_would_give(tmp_path: Path) -> None:
    rng = np.random.default_rng(20240917)
    cases: list[RewriteCase] = []
    expected: dict[str, str] = {}
    base = _packed(_base_tables())
    for i in range(40):
        what, edit = _random_edit(rng)
        data = _mutated(edit)
        if data == base:
            continue
        probe = tmp_path / f"probe{i}.hscene"
        probe.write_bytes(data)
        code = _open_code(probe)
        verify = bool(i % 2)
        key = f"{i}:{what}/{'crc' if verify else 'nocrc'}"
        stem = f"gen{i}"
        cases.append(RewriteCase(key, _original(tmp_path, stem),
                                 _bytes_file(tmp_path, stem, data), verify_checksums=verify))
        expected[key] = code or ("E_HSCENE_CHECKSUM" if verify else "E_HSCENE_CHANGED")
    assert len(cases) >= 30
    results = _run(tmp_path, cases)
    wrong = {k: (results.get(k), v) for k, v in expected.items() if results.get(k) != v}
    assert not wrong, "case: (got, expected)\n" + "\n".join(f"{k}: {v}"
                                                          for k, v in wrong.items())
    assert SceneCode.RANGE.value in expected.values()  # the generator reaches the range rules
