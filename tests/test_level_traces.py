"""Composed, deduplicated and recovered scenes trace like the plain cook of the same geometry.

Each pair of scenes is traced through the runtime (lavapipe here) with the same camera rays;
they must agree on hit or miss, on t within 1e-5 of the scene diagonal and on the world-space
triangle hit, for all but a handful of rays that graze an edge (1 in 1000). The plain cook is
the reference because it is itself checked against embree over the source glTF
(tests/test_runtime_vulkan.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import runtime
from cooker.cook import CookOptions, cook
from cooker.dedup import DEFAULT_TOLERANCE, ShareOptions
from cooker.level import LevelOptions, compile_level
from tests.support.devices import validated_lavapipe
from tests.support.levels import bake, blob, similarity, write_asset, write_level
from tests.support.traces import camera_rays, mismatches, scene_diagonal, trace

pytest.importorskip("vulkan")

pytestmark = pytest.mark.vulkan
GRAZING = 1e-3
"""Fraction of rays allowed to disagree: a ray through a shared edge may name either side."""


@pytest.fixture(scope="module")
def device() -> Any:
    yield from validated_lavapipe()


def _compare(device: Any, a: Path, b: Path) -> dict[str, float]:
    sa, sb = runtime.open(a), runtime.open(b)
    diag = scene_diagonal(sb)
    inst = sb.instances
    o, d = camera_rays(inst["aabb_min"].min(0).astype(np.float64),
                       inst["aabb_max"].max(0).astype(np.float64), views=4, res=48)
    got = mismatches(trace(device, sa, o, d), trace(device, sb, o, d), diag)
    assert got["hits"] > 0.05, "the rays must hit the scene"
    return got


def _agree(got: dict[str, float]) -> None:
    assert got["hit"] <= GRAZING and got["t"] <= GRAZING and got["triangle"] <= GRAZING, got


def test_composed_level_traces_like_one_gltf_of_its_placements(device: Any,
                                                                tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    meshes = [blob(s) for s in range(3)]
    for k, m in enumerate(meshes):
        write_asset(tmp_path / f"m{k}.gltf", [m])
    places = [(k % 3, similarity(rng, mirror=k % 4 == 1, reach=4.0)) for k in range(8)]
    level = write_level(tmp_path / "level.toml", {f"m{k}": f"m{k}.gltf" for k in range(3)},
                        [(f"m{k}", [m]) for k, m in places])
    compile_level(level, tmp_path / "level.hscene", LevelOptions())
    one = write_asset(tmp_path / "one.gltf", meshes, places)
    cook(one, tmp_path / "one.hscene", CookOptions(share=ShareOptions(dedup=False)))
    _agree(_compare(device, tmp_path / "level.hscene", tmp_path / "one.hscene"))


def test_deduplicated_cook_traces_like_the_plain_cook(device: Any, tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    m = blob(7)
    src = write_asset(tmp_path / "dup.gltf", [m, m, m, blob(8)],
                      [(k % 4, similarity(rng, reach=3.0)) for k in range(6)])
    cook(src, tmp_path / "dedup.hscene", CookOptions())
    cook(src, tmp_path / "plain.hscene", CookOptions(share=ShareOptions(dedup=False)))
    s = runtime.open(tmp_path / "dedup.hscene")
    assert s.metadata["stats"]["share"]["dedup_groups_merged"] == 2
    _agree(_compare(device, tmp_path / "dedup.hscene", tmp_path / "plain.hscene"))


def test_recovered_instances_trace_like_the_baked_copies(device: Any, tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    base = blob(11)
    copies = [bake(base, similarity(rng, mirror=k % 2 == 1, reach=3.0)) for k in range(4)]
    src = write_asset(tmp_path / "baked.gltf", [base, *copies])
    cook(src, tmp_path / "recovered.hscene",
         CookOptions(share=ShareOptions(recover=DEFAULT_TOLERANCE)))
    cook(src, tmp_path / "plain.hscene", CookOptions(share=ShareOptions(dedup=False)))
    s = runtime.open(tmp_path / "recovered.hscene")
    assert s.metadata["stats"]["share"]["recovered_instances"] == 4
    assert int(np.count_nonzero(s.groups["geometry_count"])) == 1
    _agree(_compare(device, tmp_path / "recovered.hscene", tmp_path / "plain.hscene"))
