"""The compression-accuracy bench's corner matcher and tangent statistics, on synthetic pairs
whose answer is known: a mesh against itself with quantized positions and UVs, triangles
shuffled and their corners rotated, tangents turned by known angles about the normal and some
handedness flipped; and the world-space sign of a mirrored instance."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from benchmarks.bench_compression_accuracy import (
    Corners,
    compare,
    match_corners,
    scene_corners,
    tangent_statistics,
    tolerances,
    uv_degenerate,
)
from runtime import format as fmt

BITS = 10


def _surface(n: int = 12) -> Corners:
    """A curved n x n grid (z = 0.2 sin x cos y), two triangles a cell, unwelded corners with
    analytic normals, tangents along +u (= +x), sign +1."""
    g = np.linspace(0.0, 1.0, n + 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    i, j = i.ravel(), j.ravel()
    cells = np.stack([np.stack([i, j], 1), np.stack([i + 1, j], 1), np.stack([i + 1, j + 1], 1),
                      np.stack([i, j], 1), np.stack([i + 1, j + 1], 1), np.stack([i, j + 1], 1)],
                     axis=1).reshape(-1, 2)
    x, y = g[cells[:, 0]], g[cells[:, 1]]
    z = 0.2 * np.sin(3 * x) * np.cos(2 * y)
    dzdx, dzdy = 0.6 * np.cos(3 * x) * np.cos(2 * y), -0.4 * np.sin(3 * x) * np.sin(2 * y)
    normal = np.stack([-dzdx, -dzdy, np.ones_like(x)], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    tangent = np.stack([np.ones_like(x), np.zeros_like(x), dzdx], 1)
    tangent -= normal * np.sum(normal * tangent, axis=1, keepdims=True)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return Corners(np.stack([x, y, z], 1), np.stack([x, y], 1), normal, tangent,
                   np.ones(len(x)))


def _rotate_about(v: np.ndarray, axis: np.ndarray, deg: np.ndarray) -> np.ndarray:
    """Rodrigues: each row of v turned by deg about its (unit) axis row."""
    t = np.radians(deg)[:, None]
    return (v * np.cos(t) + np.cross(axis, v) * np.sin(t)
            + axis * np.sum(axis * v, axis=1, keepdims=True) * (1 - np.cos(t)))


def _compressed_twin(ref: Corners, seed: int = 7) -> tuple[Corners, np.ndarray, np.ndarray,
                                                          np.ndarray]:
    """`ref` as a compressor writes it back: positions and UVs on a 10-bit grid, triangles
    shuffled, each triangle's corners rotated, tangents turned by a known angle per triangle,
    every seventh triangle's handedness flipped. Returns (corners, the ref index of each
    corner, the angle of each corner, which corners were flipped)."""
    rng = np.random.default_rng(seed)
    ptol, utol = tolerances(ref, BITS, BITS)
    tris = len(ref) // 3
    order = rng.permutation(tris)
    turn = rng.integers(0, 3, tris)
    source = (order[:, None] * 3 + (np.arange(3)[None, :] + turn[:, None]) % 3).ravel()
    angle_of_tri = np.linspace(0.01, 5.0, tris)[rng.permutation(tris)]
    angle = np.repeat(angle_of_tri, 3)
    flipped = np.repeat(np.arange(tris) % 7 == 0, 3)
    p = np.round(ref.position[source] / ptol) * ptol
    uv = np.round(ref.uv[source] / utol) * utol
    n = ref.normal[source]
    t = _rotate_about(ref.tangent[source], n, angle)
    sign = np.where(flipped, -ref.sign[source], ref.sign[source])
    return Corners(p, uv, n, t, sign), source, angle, flipped


def test_matcher_finds_each_corner_of_a_quantized_shuffled_twin() -> None:
    ref = _surface()
    got, source, _, _ = _compressed_twin(ref)
    ptol, utol = tolerances(ref, BITS, BITS)
    assert np.array_equal(match_corners(got, ref, ptol, utol), source)


def test_statistics_report_the_known_rotation_and_sign_flips() -> None:
    ref = _surface()
    got, _, angle, flipped = _compressed_twin(ref)
    stats = compare(got, ref, BITS, BITS)
    assert stats["matched"] == len(got) and stats["matched_fraction"] == 1.0
    assert stats["p50_deg"] == pytest.approx(np.percentile(angle, 50), abs=1e-6)
    assert stats["p99_deg"] == pytest.approx(np.percentile(angle, 99), abs=1e-6)
    assert stats["max_deg"] == pytest.approx(5.0, abs=1e-6)
    assert stats["sign_mismatches"] == int(flipped.sum()) > 0
    assert stats["undefined"] == 0


def test_corners_beyond_the_tolerance_are_unmatched_not_forced() -> None:
    ref = _surface()
    got, _, _, _ = _compressed_twin(ref)
    ptol, utol = tolerances(ref, BITS, BITS)
    far = Corners(*(np.concatenate([a, b]) for a, b in zip(
        (got.position, got.uv, got.normal, got.tangent, got.sign),
        (got.position[:3] + [0, 0, 3 * ptol], got.uv[:3], got.normal[:3], got.tangent[:3],
         got.sign[:3]), strict=True)))
    match = match_corners(far, ref, ptol, utol)
    assert (match[-3:] == -1).all() and (match[:-3] >= 0).all()
    stats = tangent_statistics(far, ref, match)
    assert stats["matched_fraction"] == pytest.approx(len(got) / len(far))


def test_matcher_keeps_the_faces_of_a_hard_edge_apart() -> None:
    """Two triangles sharing an edge's positions and UVs but with normals 90 degrees apart:
    each corner matches its own face's corner, whatever the order."""
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    n = np.array([[0, 0, 1.0]] * 3 + [[0, 1.0, 0]] * 3)
    ref = Corners(p, p[:, :2].copy(), n, np.tile([1.0, 0, 0], (6, 1)), np.ones(6))
    swap = np.array([3, 4, 5, 0, 1, 2])
    got = Corners(*(a[swap] for a in (ref.position, ref.uv, ref.normal, ref.tangent,
                                      ref.sign)))
    assert np.array_equal(match_corners(got, ref, 1e-3, 1e-3), swap)


class _Scene:
    """What `scene_corners` reads of a `runtime.Scene`: instances, per-mesh views."""

    def __init__(self, vertices: np.ndarray, indices: np.ndarray, matrix: np.ndarray) -> None:
        self.instances = np.zeros(1, fmt.INSTANCE_DTYPE)
        self.instances["transform"][0] = matrix
        self._v, self._i = vertices, indices

    def mesh_vertices(self, _: int) -> np.ndarray:
        return self._v

    def mesh_indices(self, _: int) -> np.ndarray:
        return self._i


@pytest.mark.parametrize("diagonal", [(1.0, 1.0, 1.0), (-1.0, 1.0, 1.0), (2.0, -0.5, 3.0)])
def test_world_frame_of_an_instance_keeps_its_bitangent(diagonal: Any) -> None:
    """B = cross(N, T) * w must point along the local bitangent through the matrix, a
    mirroring matrix included (that is what the world sign's det rule is for): the same
    direction under a rotation or a mirror, the same side of T under a non-uniform scale."""
    v = np.zeros(3, fmt.VERTEX_DTYPE)
    v["position"] = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    v["normal"] = [0, 0, 1]
    v["tangent"] = [0.6, 0.8, 0, -1]
    m = np.eye(4, dtype=np.float32)
    m[:3, :3] = np.diag(diagonal) @ np.array([[0.8, -0.6, 0], [0.6, 0.8, 0], [0, 0, 1]])
    world = scene_corners(_Scene(v, np.array([[0, 1, 2]], np.uint32), m))
    local_b = np.cross(v["normal"].astype(np.float64), v["tangent"][:, :3]) * -1
    want = local_b @ m[:3, :3].T.astype(np.float64)
    got = np.cross(world.normal, world.tangent) * world.sign[:, None]
    cos = np.sum(got * want, axis=1) / np.linalg.norm(got, axis=1) / np.linalg.norm(want, axis=1)
    if len(set(map(abs, diagonal))) == 1:
        assert np.allclose(cos, 1.0)
    assert (cos > 0).all()


def test_triangles_without_uv_area_are_counted_apart_from_the_angles() -> None:
    """A triangle with collinear UVs has only a fallback tangent: a 90 degree disagreement
    there is counted as uv_degenerate with its own max, not in p50/p99/max or the signs."""
    ref = _surface(4)
    got, source, angle, _ = _compressed_twin(ref)
    flat_tri = int(source[0]) // 3
    uv = ref.uv.copy()
    uv[flat_tri * 3:flat_tri * 3 + 3] = [[0.1, 0.5], [0.2, 0.5], [0.3, 0.5]]
    ref = Corners(ref.position, uv, ref.normal, ref.tangent, ref.sign)
    got_uv = got.uv.copy()
    got_uv[:3] = uv[source[:3]]
    turned = got.tangent.copy()
    turned[:3] = _rotate_about(ref.tangent[source[:3]], got.normal[:3], np.full(3, 90.0))
    got = Corners(got.position, got_uv, got.normal, turned, -ref.sign[source])
    assert uv_degenerate(ref).sum() == 3
    stats = compare(got, ref, BITS, BITS)
    assert stats["uv_degenerate"] == 3 and stats["compared"] == len(got) - 3
    assert stats["uv_degenerate_max_deg"] == pytest.approx(90.0)
    assert stats["max_deg"] == pytest.approx(angle[3:].max(), abs=1e-6)
    assert stats["sign_mismatches"] == len(got) - 3
