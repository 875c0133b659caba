"""`render` at the edges of what it accepts: scenes no float32 camera can frame are refused with
a code (exit 1), and the CLI's largest resolution is traced in bounded tiles (exit 0).

What is proved: framing runs in float64 and refuses, with E_RENDER_FRAMING and before any device
work, every scene whose camera would sit past float32's reach (generated bounds from 1e31 to
3e38, and non-finite ones); a 16384 x 16384 render issues trace calls of at most `TILE_RAYS`
rays that cover every pixel once, keeps its peak memory to a few tiles and writes a PNG an
independent decoder reads; a picture traced in many small tiles equals the one traced whole.
"""

from __future__ import annotations

import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cooker.cli import main
from runtime import render as render_mod
from runtime import synthetic as syn
from runtime.container import write_scene
from runtime.render import BACKGROUND, RenderError, fit_camera, png_chunks
from tests.support.devices import lavapipe_or_skip
from tests.support.pictures import decode_png


def _scene_at(path: Path, half_extent: float, center: float = 0.0) -> Path:
    """A 2x2 grid spanning [center - half_extent, center + half_extent] in x and y."""
    prim = syn.grid_mesh(2, size=2.0)
    prim.positions = (prim.positions.astype(np.float64) * half_extent + center).astype(
        np.float32)
    write_scene(path, syn.scene_tables([[prim]], [syn.Placement(0)]), flags=0,
                input_hash=bytes(32))
    return path


@pytest.mark.parametrize("half_extent", [3e38, 1e37, 1e33, 1e31])
def test_unframable_scene_exits_1_with_a_code_and_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], half_extent: float) -> None:
    scene = _scene_at(tmp_path / "huge.hscene", half_extent)
    out = tmp_path / "out.png"
    assert main(["render", str(scene), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "E_RENDER_FRAMING" in err and "Traceback" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == [scene]


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_non_finite_bounds_cannot_be_framed(bad: float) -> None:
    with pytest.raises(RenderError) as refused:
        fit_camera(np.array([0.0, 0.0, bad]), np.ones(3), 64, 48)
    assert refused.value.code == "E_RENDER_FRAMING"


@pytest.mark.parametrize("center,half_extent", [(0.0, 1e-9), (1e20, 1e-3), (-5e28, 1.0),
                                                (1e3, 1e3), (0.0, 1e29)])
def test_framable_scenes_get_a_float32_camera_looking_at_them(center: float,
                                                               half_extent: float) -> None:
    lo, hi = np.full(3, center - half_extent), np.full(3, center + half_extent)
    cam = fit_camera(lo, hi, 64, 48)
    o, d = cam.rays(24, 25)
    assert np.all(np.isfinite(o)) and np.all(np.isfinite(d))
    np.testing.assert_allclose(np.linalg.norm(d.astype(np.float64), axis=1), 1, atol=1e-6)
    # The centre ray points from the eye at the box centre (within a pixel's angle).
    to_center = np.full(3, center) - cam.eye
    to_center /= np.linalg.norm(to_center)
    assert float(d[32].astype(np.float64) @ to_center) > np.cos(np.radians(1.0))


def test_png_stream_decodes_to_the_blocks_it_was_given() -> None:
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (37, 11, 3), dtype=np.uint8)
    data = b"".join(png_chunks(11, 37, [img[:5], img[5:6], img[6:]]))
    decoded = decode_png(data)
    assert np.array_equal(decoded, img)
    with pytest.raises(ValueError, match="rows"):
        b"".join(png_chunks(11, 38, [img]))


# --- on a device ------------------------------------------------------------------------------

@pytest.mark.vulkan
def test_largest_resolution_traces_in_bounded_tiles(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """16384 x 16384 through the CLI on a real device and load: every trace call is at most
    TILE_RAYS rays and together they cover every pixel once, and the peak of traced memory
    stays a few tiles, not the 2^28 * ~150 bytes of one pass. (The trace, the ray generation
    and the shading are stand-ins that cost nothing here, and the PNG is compressed at level
    1, so that 2^28 pixels take seconds. The camera is given, so the default camera's probe
    adds no trace call.)"""
    lavapipe_or_skip()
    from runtime.resources import GpuScene
    from runtime.rt_pipeline import HIT_DTYPE

    calls: list[int] = []
    sky = np.tile(BACKGROUND, (render_mod.TILE_RAYS, 1))
    misses = np.zeros(render_mod.TILE_RAYS, HIT_DTYPE)

    def fake_trace(self: Any, origins: Any, directions: Any, *args: Any) -> np.ndarray:
        calls.append(len(origins))
        return misses[:len(origins)]

    def cheap_rays(self: Any, first: int, end: int) -> tuple[np.ndarray, np.ndarray]:
        n = (end - first) * self.width
        return (np.broadcast_to(self.eye.astype(np.float32), (n, 3)),
                np.broadcast_to(self.forward.astype(np.float32), (n, 3)))

    def cheap_shade(hits: np.ndarray, directions: Any, mode: Any, *args: Any) -> np.ndarray:
        return sky[:len(hits)]

    monkeypatch.setattr(GpuScene, "trace", fake_trace)
    monkeypatch.setattr(render_mod.Camera, "rays", cheap_rays)
    monkeypatch.setattr(render_mod, "shade", cheap_shade)
    monkeypatch.setattr(render_mod, "PNG_COMPRESSION", 1)
    scene = _scene_at(tmp_path / "s.hscene", 1.0)
    out = tmp_path / "big.png"
    tracemalloc.start()
    try:
        code = main(["render", str(scene), "-o", str(out), "--width", "16384", "--height",
                     "16384", "--device", "lavapipe", "--eye", "0,0,5", "--target", "0,0,0"])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert code == 0
    assert max(calls) <= render_mod.TILE_RAYS and sum(calls) == 16384 * 16384
    tile_bytes = render_mod.TILE_RAYS * (HIT_DTYPE.itemsize + 3 + 3 + 24)
    assert peak < 8 * tile_bytes, f"peak {peak / 2**20:.0f} MiB"
    with out.open("rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[16:24] == (16384).to_bytes(4, "big") * 2


@pytest.mark.vulkan
def test_a_picture_traced_in_small_tiles_equals_one_traced_whole(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    lavapipe_or_skip()
    scene = _scene_at(tmp_path / "s.hscene", 1.0)
    whole, tiled = tmp_path / "whole.png", tmp_path / "tiled.png"
    render_mod.render(scene, whole, 40, 30, "ids", prefer="lavapipe")
    monkeypatch.setattr(render_mod, "TILE_RAYS", 97)  # 2 rows of 40 per tile; 15 tiles
    info = render_mod.render(scene, tiled, 40, 30, "ids", prefer="lavapipe")
    a, b = decode_png(whole.read_bytes()), decode_png(tiled.read_bytes())
    assert np.array_equal(a, b) and 0 < info["hit_fraction"] < 1
    assert np.array_equal(a[0, 0], BACKGROUND) and not np.array_equal(a[15, 20], BACKGROUND)
