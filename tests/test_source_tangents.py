"""Authored tangents are stored as docs/FORMAT.md promises: unit, orthogonal to the stored normal,
w = +-1 (issue class 7).

Generated at the breaking points of a Gram-Schmidt step: tangent equal to the normal,
antiparallel, zero, NaN, parallel up to 1e-7, mirrored (w = -1), huge components, random skews of
every size; and end to end through a cook, with the counts in the metadata and `-v`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import runtime
from cooker.basis import orthonormal_tangents
from cooker.vertices import _ORTHOGONAL_TOLERANCE, _source_tangents
from tests.support.gltf import GltfBuilder

RNG = np.random.default_rng(17)


def unit_normals(n: int) -> np.ndarray:
    v = RNG.normal(size=(n, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def assert_promise(t: np.ndarray, normals: np.ndarray) -> None:
    """FORMAT.md's tangent: finite, unit xyz, orthogonal to the normal, w exactly +-1."""
    assert np.isfinite(t).all()
    xyz, n = t[:, :3].astype(np.float64), normals.astype(np.float64)
    assert np.allclose(np.linalg.norm(xyz, axis=1), 1.0, atol=1e-6)
    cos = np.abs(np.sum(xyz * n, axis=1)) / np.linalg.norm(n, axis=1)
    assert cos.max() <= _ORTHOGONAL_TOLERANCE, cos.max()
    assert np.isin(t[:, 3], (-1.0, 1.0)).all()


def with_w(xyz: np.ndarray, w: float = 1.0) -> np.ndarray:
    return np.concatenate([xyz, np.full((len(xyz), 1), w, np.float32)], axis=1)


@pytest.mark.parametrize("w", [1.0, -1.0])
@pytest.mark.parametrize("case", ["equal", "antiparallel", "zero", "nan", "inf", "near1e-7",
                                  "near1e-5_of_a_degree"])
def test_tangents_without_a_direction_off_the_normal_take_the_fallback(case: str,
                                                                      w: float) -> None:
    n = unit_normals(64)
    xyz = {"equal": n, "antiparallel": -n, "zero": np.zeros_like(n),
           "nan": np.full_like(n, np.nan), "inf": np.full_like(n, np.inf),
           "near1e-7": n + 1e-7 * unit_normals(64),
           "near1e-5_of_a_degree": n + np.float32(1e-5 * np.pi / 180) * unit_normals(64),
           }[case].astype(np.float32)
    t, projected, fell_back = _source_tangents(with_w(xyz, w), n)
    assert (projected, fell_back) == (0, 64)
    assert np.array_equal(t, orthonormal_tangents(n))  # the documented fallback, w = +1
    assert_promise(t, n)


@pytest.mark.parametrize("w", [1.0, -1.0])
@pytest.mark.parametrize("skew", [1e-4, 1e-3, 0.1, 0.5, 0.99, 0.999999])
@pytest.mark.parametrize("scale", [1e-30, 1.0, 1e30, 3e38])
def test_skewed_tangents_are_projected_off_the_normal_keeping_their_direction_and_sign(
        skew: float, scale: float, w: float) -> None:
    """|cos| = skew between tangent and normal, any magnitude up to float32's largest."""
    n = unit_normals(256).astype(np.float64)
    ortho = np.cross(n, unit_normals(256))
    ortho /= np.linalg.norm(ortho, axis=1, keepdims=True)
    xyz = (np.sqrt(1 - skew ** 2) * ortho + skew * n) * scale
    t, projected, fell_back = _source_tangents(with_w(xyz.astype(np.float32), w),
                                               n.astype(np.float32))
    assert_promise(t, n.astype(np.float32))
    assert fell_back == 0 and projected == 256
    assert (t[:, 3] == w).all()  # a mirrored frame stays mirrored
    # The direction is the projection's: the in-plane component of the authored tangent.
    assert np.degrees(np.arccos(np.clip(np.sum(t[:, :3] * ortho, axis=1), -1, 1))).max() < 0.2


def test_orthogonal_tangents_are_stored_exactly_as_before() -> None:
    """Within the tolerance nothing moves: the normalised authored xyz, bit for bit."""
    n = unit_normals(1000)
    ortho = np.cross(n, unit_normals(1000))
    ortho = 3.0 * ortho / np.linalg.norm(ortho, axis=1, keepdims=True)
    ortho = (ortho + 3.0 * 0.5 * _ORTHOGONAL_TOLERANCE * n).astype(np.float32)  # |cos| 5e-6
    t, projected, fell_back = _source_tangents(with_w(ortho, -1.0), n)
    xyz = ortho.astype(np.float64)
    expected = (xyz / np.linalg.norm(xyz, axis=1, keepdims=True)).astype(np.float32)
    assert (projected, fell_back) == (0, 0)
    assert np.array_equal(t[:, :3], expected) and (t[:, 3] == -1).all()


def test_w_is_snapped_to_its_sign() -> None:
    n = unit_normals(4)
    xyz = np.cross(n, unit_normals(4)).astype(np.float32)
    tangents = np.concatenate([xyz, np.array([[0.3], [-0.2], [0.0], [np.nan]], np.float32)], 1)
    t, _, _ = _source_tangents(tangents, n)
    assert t[:, 3].tolist() == [1.0, -1.0, 1.0, 1.0]


def _cook_quad(tmp_path: Path, tangents: np.ndarray, name: str) -> Path:
    b = GltfBuilder()
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    normals = np.tile(np.array([[0, 0, 1]], np.float32), (4, 1))
    b.node(mesh=b.mesh([b.primitive(pos, [0, 1, 2, 0, 2, 3], normals=normals,
                                    tangents=tangents)]))
    return b.write(tmp_path / name / "quad.gltf")


def test_a_cook_repairs_authored_tangents_and_counts_it(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    from cooker.cli import main

    tangents = np.array([[0, 0, 1, 1],  # equal to the normal: fallback
                         [1, 0, 1, -1],  # 45 degrees off: projected to +x, mirrored
                         [0, 2, 0.5, 1],  # skewed: projected to +y
                         [1, 0, 0, 1]], np.float32)  # already orthogonal
    src = _cook_quad(tmp_path, tangents, "skewed")
    out = tmp_path / "skewed.hscene"
    assert main(["cook", str(src), "-o", str(out), "-v", "--order", "source"]) == 0
    printed = capsys.readouterr().out
    assert "reorthogonalized_source_tangents=2" in printed
    assert "source_tangent_fallbacks=1" in printed
    with runtime.open(out) as s:
        v = s.vertices
        stats = s.metadata["stats"]["vertices"]
        record = s.metadata["primitives"][0]
        assert_promise(np.asarray(v["tangent"]), np.asarray(v["normal"]))
        by_position = {tuple(p): tuple(t) for p, t in zip(v["position"].tolist(),
                                                          v["tangent"].tolist(), strict=True)}
    assert by_position[(1.0, 0.0, 0.0)] == (1.0, 0.0, 0.0, -1.0)
    assert by_position[(1.0, 1.0, 0.0)] == (0.0, 1.0, 0.0, 1.0)
    assert by_position[(0.0, 1.0, 0.0)] == (1.0, 0.0, 0.0, 1.0)
    assert stats["reorthogonalized_source_tangents"] == 2
    assert stats["source_tangent_fallbacks"] == 1
    assert record["reorthogonalized"] == 2 and record["fallback_corners"] == 1


def test_a_cook_of_orthogonal_tangents_records_no_repair(tmp_path: Path) -> None:
    """The counts appear only where a repair happened: such files keep their bytes."""
    from cooker.cook import cook

    tangents = np.tile(np.array([[1, 0, 0, 1]], np.float32), (4, 1))
    data, _ = cook(_cook_quad(tmp_path, tangents, "ortho"), None)
    meta = json.loads(data[data.rindex(b'{"cooker"'):])
    assert "reorthogonalized_source_tangents" not in meta["stats"]["vertices"]
    assert "source_tangent_fallbacks" not in meta["stats"]["vertices"]
    assert "reorthogonalized" not in meta["primitives"][0]
