"""`render` aimed by its options, its default view of enclosed scenes, and its depth mode.

What is proved: `--eye/--target/--up/--fov` aim the centre ray where they say (its hit and
distance on planes at known places, a camera looking straight down without an `--up`); every
malformed or contradictory camera option is a coded usage error (E_RENDER_CAMERA, exit 2) that
writes nothing, before any device work where the options alone are wrong; the default camera
of a sky dome (a big inward-facing sphere) and of a room looks from inside at what they
enclose, while a plane seen from behind and a plain object keep the outside view; depth mode
shades the hit distance normalised to the picture's hit range (nearest white, farthest dark
grey, misses black), deterministically and the same in many tiles as in one; the camera the
CLI prints as options renders the same picture again.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cooker.cli import main
from runtime import render as render_mod
from runtime import synthetic as syn
from runtime.render import (
    CAMERA,
    DEPTH_FAR,
    INSIDE_CLEARANCE,
    CameraError,
    View,
    id_colours,
    render,
)
from tests.support.devices import lavapipe_or_skip
from tests.support.pictures import decode_png, sphere, translation, write_placed


def _planes(path: Path) -> Path:
    """TLAS instance 0: a 2 x 2 plane at z = 0; 1: a 4 x 4 plane at (10, 0, -3); both face +z."""
    return write_placed(path, [[syn.grid_mesh(2, size=2.0)], [syn.grid_mesh(2, size=4.0)]],
                        [syn.Placement(0), syn.Placement(1, translation(10, 0, -3))])


def _sky_dome(path: Path) -> Path:
    """TLAS instance 0: an inward-facing sphere of radius 50 about the origin; 1: an object, the
    unit sphere facing out, off-centre at (3, 1, -2)."""
    return write_placed(path, [[sphere("in")], [sphere("out")]],
                        [syn.Placement(0, translation(0, 0, 0, 50)),
                         syn.Placement(1, translation(3, 1, -2))])


# --- options refused (no device) ----------------------------------------------------------------

BAD_OPTIONS = {  # the option the error names, and the arguments
    "two numbers": ("--eye", ["--eye", "1,2"]),
    "four numbers": ("--target", ["--target", "1,2,3,4"]),
    "not numbers": ("--eye", ["--eye", "a,b,c"]),
    "empty": ("--up", ["--up", ""]),
    "nan": ("--eye", ["--eye", "nan,0,0"]),
    "infinite": ("--target", ["--target", "0,-inf,0"]),
    "overflowing": ("--eye", ["--eye", "1e400,0,0"]),
    "past float32 reach": ("--eye", ["--eye", "0,0,1e31"]),
    "zero up": ("--up", ["--up", "0,0,0"]),
    "fov 0": ("--fov", ["--fov", "0"]),
    "fov 180": ("--fov", ["--fov", "180"]),
    "fov negative": ("--fov", ["--fov", "-5"]),
    "fov nan": ("--fov", ["--fov", "nan"]),
    "fov infinite": ("--fov", ["--fov", "inf"]),
    "fov not a number": ("--fov", ["--fov", "wide"]),
    "eye at target": ("--eye", ["--eye", "1,1,1", "--target", "1,1,1"]),
    "up along the view": ("--up", ["--eye", "0,5,0", "--target", "0,0,0", "--up", "0,1,0"]),
    "up against the view": ("--up", ["--eye", "0,5,0", "--target", "0,0,0", "--up", "0,-2,0"]),
}


@pytest.mark.parametrize("option,args", BAD_OPTIONS.values(), ids=BAD_OPTIONS.keys())
def test_bad_camera_options_are_coded_usage_errors_that_write_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str,
        args: list[str]) -> None:
    scene = _planes(tmp_path / "s.hscene")
    out = tmp_path / "out.png"
    assert main(["render", str(scene), "-o", str(out), "--device", "lavapipe", *args]) == 2
    err = capsys.readouterr().err
    assert f"Error: {option}: " in err and CAMERA in err and "Traceback" not in err
    assert sorted(tmp_path.iterdir()) == [scene]


def test_a_view_is_checked_when_it_is_made_not_only_by_the_cli() -> None:
    with pytest.raises(CameraError) as refused:
        View(up=(0.0, 0.0, 0.0))
    assert refused.value.code == CAMERA and refused.value.option == "--up"
    with pytest.raises(CameraError):
        View(fov=float("nan"))
    with pytest.raises(CameraError):
        View(eye=(0.0, float("inf"), 0.0))
    assert View(eye=(1.0, 2.0, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1e-300),
                fov=179.9).given


# --- on a device --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def lavapipe() -> None:
    lavapipe_or_skip()


def _render(scene: Path, out: Path, mode: str = "ids", size: tuple[int, int] = (48, 32),
            view: View | None = None) -> tuple[dict[str, object], np.ndarray]:
    info = render(scene, out, size[0], size[1], mode, prefer="lavapipe",  # type: ignore[arg-type]
                  view=view)
    return info, decode_png(out.read_bytes())


@pytest.mark.vulkan
@pytest.mark.parametrize("eye,target,instance,distance", [
    ((0, 0, 5), (0, 0, 0), 0, 5.0),
    ((10, 0, 5), (10, 0, -3), 1, 8.0),
    ((0.3, -0.2, -4), (0.3, -0.2, 0), 0, 4.0),  # from behind: the back of plane 0
    ((0, 0, 5), (10, 0, -3), 1, float(np.hypot(10, 8))),
])
def test_eye_and_target_aim_the_centre_ray_at_a_known_hit(
        lavapipe: None, tmp_path: Path, eye: tuple[float, ...], target: tuple[float, ...],
        instance: int, distance: float) -> None:
    scene = _planes(tmp_path / "s.hscene")
    info, img = _render(scene, tmp_path / "o.png", size=(41, 31),  # odd: the centre ray is exact
                        view=View(eye=eye, target=target))  # type: ignore[arg-type]
    center = info["center"]
    assert info["view"] == "given"
    assert center["instance"] == instance and center["geometry"] == 0  # type: ignore[index]
    assert center["t"] == pytest.approx(distance, rel=1e-5)  # type: ignore[index]
    base = id_colours(np.array([instance]), np.array([0]))[0]
    assert np.abs(img[15, 20].astype(float) - base * 255 * (0.3 + 0.7 * abs(
        np.subtract(target, eye)[2]) / np.linalg.norm(np.subtract(target, eye)))).max() <= 1


@pytest.mark.vulkan
def test_fov_and_up_shape_the_picture(lavapipe: None, tmp_path: Path) -> None:
    """At 5 from the 2 x 2 plane, a 15 degree view is filled by it and a 60 degree one is not;
    looking straight down needs no --up (it falls back to -Z), and --up turns the picture."""
    scene = _planes(tmp_path / "s.hscene")
    narrow, _ = _render(scene, tmp_path / "n.png", view=View(eye=(0, 0, 5), target=(0, 0, 0),
                                                             fov=15))
    wide, _ = _render(scene, tmp_path / "w.png", view=View(eye=(0, 0, 5), target=(0, 0, 0),
                                                           fov=60))
    assert narrow["hit_fraction"] == 1.0 and 0 < wide["hit_fraction"] < 0.5  # type: ignore
    # A 1 x 2 floor (normal +Y) seen from 5 above: straight down, the up falls back to -Z.
    floor = np.array([[0.5, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
    down = write_placed(tmp_path / "floor.hscene", [[syn.grid_mesh(2, size=2.0)]],
                        [syn.Placement(0, floor)])
    info, _ = _render(down, tmp_path / "d.png", mode="normals", size=(41, 31),
                      view=View(eye=(0, 5, 0), target=(0, 0, 0)))
    assert info["center"]["t"] == pytest.approx(5.0, rel=1e-5)  # type: ignore[index]
    assert info["camera"].up @ np.array([0, 0, -1.0]) == pytest.approx(1)  # type: ignore
    # --up +X turns the picture a quarter: the floor's long side goes across.
    _, plain = _render(down, tmp_path / "p.png", mode="normals", size=(64, 64),
                       view=View(eye=(0, 5, 0), target=(0, 0, 0)))
    _, turned = _render(down, tmp_path / "t.png", mode="normals", size=(64, 64),
                        view=View(eye=(0, 5, 0), target=(0, 0, 0), up=(1, 0, 0)))
    assert np.array_equal(np.rot90(plain), turned) and not np.array_equal(plain, turned)


@pytest.mark.vulkan
def test_default_view_of_a_sky_dome_looks_from_inside_at_the_object(
        lavapipe: None, tmp_path: Path) -> None:
    """The three-quarter view would show the dome's outside (every hit a back face): the default
    looks along -Z from inside, at the object's centre, from the distance that frames it."""
    scene = _sky_dome(tmp_path / "dome.hscene")
    info, img = _render(scene, tmp_path / "o.png", size=(41, 31))
    camera = info["camera"]
    assert info["view"] == "inside" and info["hit_fraction"] == 1.0  # the dome all around
    assert info["center"]["instance"] == 1  # type: ignore[index]
    np.testing.assert_allclose(camera.target, (3, 1, -2), atol=1e-5)  # type: ignore
    np.testing.assert_allclose(camera.forward, (0, 0, -1))  # type: ignore[attr-defined]
    radius = np.sqrt(3)  # of the object's box
    fit = render_mod.fit_distance(radius, 40, 41, 31)
    assert info["center"]["t"] == pytest.approx(fit - 1, rel=2e-3)  # type: ignore[index]
    assert np.linalg.norm(camera.eye) < 50  # type: ignore[attr-defined]
    # The object fills the middle of the picture, the dome its corners.
    dome, obj = (id_colours(np.array([i]), np.array([0]))[0] for i in (0, 1))
    assert np.abs(img[15, 20] / 255 - obj).max() < 0.02
    ratio = img[0, 0] / 255 / dome  # the dome's colour, dimmed by its facing ratio
    assert np.abs(ratio - ratio.mean()).max() < 0.05


@pytest.mark.vulkan
def test_default_view_of_a_room_stays_inside_its_walls(lavapipe: None, tmp_path: Path) -> None:
    """A room alone (an inward sphere of radius 6, turned so that no axis meets a vertex): the
    eye goes INSIDE_CLEARANCE of the way to the +Z wall and sees the far one."""
    axis = np.array([1.0, 2.0, 3.0]) / np.sqrt(14)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    turn = np.eye(4)
    turn[:3, :3] = 6 * (np.eye(3) + np.sin(0.3) * k + (1 - np.cos(0.3)) * k @ k)
    scene = write_placed(tmp_path / "room.hscene", [[sphere("in")]], [syn.Placement(0, turn)])
    info, _ = _render(scene, tmp_path / "o.png", size=(41, 31))
    assert info["view"] == "inside" and info["hit_fraction"] == 1.0
    eye = info["camera"].eye  # type: ignore[attr-defined]
    # The facets lie inside the sphere by at most 1 - cos(pi / 24) of its radius.
    np.testing.assert_allclose(eye[:2], 0, atol=1e-5)
    assert eye[2] == pytest.approx(INSIDE_CLEARANCE * 6, rel=1e-2)
    assert info["center"]["t"] == pytest.approx(  # type: ignore[index]
        (1 + INSIDE_CLEARANCE) * 6, rel=1e-2)


@pytest.mark.vulkan
@pytest.mark.parametrize("what", ["plane from behind", "object"])
def test_scenes_that_enclose_nothing_keep_the_outside_view(lavapipe: None, tmp_path: Path,
                                                           what: str) -> None:
    flip = np.diag([1.0, 1.0, -1.0, 1.0])  # the plane's normal turns to -z, away from the eye
    groups = [[syn.grid_mesh(2, size=2.0)]] if what != "object" else [[sphere("out")]]
    scene = write_placed(tmp_path / "s.hscene", groups,
                         [syn.Placement(0, flip if what != "object" else np.eye(4))])
    info, _ = _render(scene, tmp_path / "o.png")
    assert info["view"] == "outside" and info["center"]["instance"] == 0  # type: ignore
    back = render_mod.VIEW_DIR / np.linalg.norm(render_mod.VIEW_DIR)
    np.testing.assert_allclose(info["camera"].forward, -back)  # type: ignore[attr-defined]


@pytest.mark.vulkan
def test_depth_is_the_hit_distance_normalised_to_the_hit_range(
        lavapipe: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Plane 0 at 5 from the eye, plane 1 at 8 and off to the side: the nearest hit is white,
    the farthest DEPTH_FAR grey, every hit linear in distance between, misses black; the same
    bytes twice, and traced in many tiles (two passes) as in one."""
    scene = _planes(tmp_path / "s.hscene")
    view = View(eye=(4, 0, 5), target=(4, 0, 0), fov=90)
    info, img = _render(scene, tmp_path / "d.png", mode="depth", size=(64, 48), view=view)
    near, far = info["depth_range"]  # type: ignore[misc]
    camera = info["camera"]
    origins, dirs = camera.rays(0, 48)  # type: ignore[attr-defined]
    # Independent distances: the ray to the plane z = 0 or z = -3 it meets.
    d = dirs.astype(np.float64)
    t0, t1 = 5 / -d[:, 2], 8 / -d[:, 2]
    p0, p1 = origins + t0[:, None] * d, origins + t1[:, None] * d
    on0 = np.all(np.abs(p0[:, :2]) <= 1, axis=1)
    on1 = ~on0 & np.all(np.abs(p1[:, :2] - (10, 0)) <= 2, axis=1)
    t = np.where(on0, t0, np.where(on1, t1, np.nan))
    assert near == pytest.approx(np.nanmin(t), rel=1e-5)
    assert far == pytest.approx(np.nanmax(t), rel=1e-5)
    want = np.round(255 * (1 - (1 - DEPTH_FAR) * (t - near) / (far - near)))
    grey = img.reshape(-1, 3).astype(float)
    assert np.all(grey[:, 0] == grey[:, 1]) and np.all(grey[:, 1] == grey[:, 2])
    rim = ((np.abs(np.abs(p0[:, :2]).max(1) - 1) < 0.05)  # rays that graze a plane's edge
           | (np.abs(np.abs(p1[:, :2] - (10, 0)).max(1) - 2) < 0.05))
    inner = ~np.isnan(t) & ~rim
    assert on0.sum() > 20 and on1.sum() > 20
    assert np.abs(grey[inner, 0] - want[inner]).max() <= 1
    assert np.all(grey[np.isnan(t) & ~rim] == 0)
    again = tmp_path / "again.png"
    _render(scene, again, mode="depth", size=(64, 48), view=view)
    monkeypatch.setattr(render_mod, "TILE_RAYS", 200)  # 3 rows a tile: 16 tiles, two passes
    tiled = tmp_path / "tiled.png"
    _render(scene, tiled, mode="depth", size=(64, 48), view=view)
    assert again.read_bytes() == (tmp_path / "d.png").read_bytes() == tiled.read_bytes()


@pytest.mark.vulkan
def test_the_printed_camera_renders_the_same_picture(lavapipe: None, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    scene = _sky_dome(tmp_path / "dome.hscene")
    first, second = tmp_path / "a.png", tmp_path / "b.png"
    assert main(["render", str(scene), "-o", str(first), "--width", "40", "--height", "30",
                 "--device", "lavapipe", "--mode", "normals"]) == 0
    line = capsys.readouterr().out.splitlines()[-1]
    assert line.startswith("camera (inside): --eye ")
    options = line.split(": ", 1)[1].split()
    assert main(["render", str(scene), "-o", str(second), "--width", "40", "--height", "30",
                 "--device", "lavapipe", "--mode", "normals", *options]) == 0
    assert "camera (given)" in capsys.readouterr().out
    assert first.read_bytes() == second.read_bytes()


@pytest.mark.vulkan
def test_a_partial_view_takes_the_rest_from_the_default_camera(
        lavapipe: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--target alone keeps the default eye; --eye alone looks at the default target; an --eye
    that is the default target is a usage error found once the default is known."""
    scene = _sky_dome(tmp_path / "dome.hscene")
    base, _ = _render(scene, tmp_path / "a.png")
    eye = tuple(base["camera"].eye)  # type: ignore[attr-defined]
    moved, _ = _render(scene, tmp_path / "b.png", view=View(target=(0.0, 0.0, 0.0)))
    np.testing.assert_array_equal(moved["camera"].eye, eye)  # type: ignore[attr-defined]
    assert moved["center"]["instance"] == 0  # the dome, behind the origin  # type: ignore
    looking, _ = _render(scene, tmp_path / "c.png", view=View(eye=(3.0, 1.0, 10.0)))
    np.testing.assert_allclose(looking["camera"].target, (3, 1, -2), atol=1e-5)  # type: ignore
    assert looking["center"]["instance"] == 1  # type: ignore[index]
    out = tmp_path / "d.png"
    assert main(["render", str(scene), "-o", str(out), "--device", "lavapipe", "--eye",
                 ",".join(repr(float(x)) for x in base["camera"].target)]) == 2  # type: ignore
    assert CAMERA in capsys.readouterr().err and not out.exists()
