"""Render a picture of a cooked scene through `GpuScene.trace`: the quickest visual check that a
cook and a load did what they should.

Why trace and not a rasteriser: the picture then shows exactly what the renderer's rays see
(TLAS instances, BLAS geometries, the geometry-info indirection to shading normals), so a wrong
transform, a flipped mirror or a broken vertex fetch shows up in the image.

The camera is a pinhole one, aimed by a `View` (eye, target, up, vertical field of view; each
part the user leaves out comes from the default camera). The default camera looks at the centre
of the world bounds of every instance from a fixed three-quarter direction, at the distance
where the bounding sphere fills the field of view, unless that view is of the outside of an
enclosure (a sky dome, a room): see `default_camera` for the rule and why. The framing is
computed in float64 and refused with a code (`RenderError`, E_RENDER_FRAMING) where float32
rays cannot express it; camera options that cannot make a camera are `CameraError`s
(E_RENDER_CAMERA, a usage error). Rays are traced in tiles of whole rows and the PNG (a few
lines of zlib, so no imaging library) is compressed and written tile by tile, atomically:
memory is bounded by a tile, not by the picture.
"""

from __future__ import annotations

import dataclasses
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .device import Device
from .files import FileId, check_output, identities, write_output
from .resources import GpuScene
from .scene import Scene
from .scene import open as open_scene

Mode = Literal["normals", "ids", "depth"]
MODES: tuple[str, ...] = ("normals", "ids", "depth")
FOV_Y_DEG = 40.0
"""The default vertical field of view, in degrees."""
VIEW_DIR = np.array([0.55, 0.45, 0.7])  # from the target towards the eye; glTF is +Y up
UP = np.array([0.0, 1.0, 0.0])
UP_WHEN_VERTICAL = np.array([0.0, 0.0, -1.0])
"""The default up of a camera looking straight up or down (where +Y cannot be): glTF's forward."""
INSIDE_BACK = np.array([0.0, 0.0, 1.0])
"""From the target towards the eye of the inside view: it looks along -Z, glTF's camera forward,
horizontally."""
BACKGROUND = np.array([24, 24, 28], np.uint8)


TILE_RAYS = 1 << 20
"""Rays per trace call, in whole image rows (at least one): what a render holds at a time (rays,
hits, colours: about 150 bytes a pixel) is bounded by this, whatever the image size."""
FRAMING = "E_RENDER_FRAMING"
"""The code of a scene whose bounds no float32 camera can frame (README, `render`)."""
CAMERA = "E_RENDER_CAMERA"
"""The code of camera options that make no camera (a usage error: exit 2)."""
EYE_LIMIT = 2.0 ** 100
"""Largest eye coordinate magnitude: far inside float32 (2^128), so that every difference a
ray traversal forms between the eye and the scene's boxes stays finite."""
PNG_COMPRESSION = 6
"""zlib level of the PNG stream."""
MIN_RELATIVE_RADIUS = 1e-3
"""A scene is framed as if it were at least this fraction of its distance from the origin in
size: float32 (spacing 2^-23 relative) still resolves the picture there."""
PROBE_SIZE = (64, 48)
"""Rays (columns, rows) of the probe that decides whether the default view is from inside."""
INSIDE_CLEARANCE = 0.9
"""The inside eye sits at most this fraction of the way from the target to the enclosure."""
CLEARANCE_STEPS = 16
"""Hits on content a clearance ray passes through before it gives up looking for the
enclosure (the eye then keeps its fitted distance)."""
PARALLEL_SINE = 1e-6
"""An up closer than this (sine of the angle) to the view direction does not fix a roll."""
DEPTH_FAR = 0.125
"""Grey level (of 1) of the farthest hit in depth mode, the nearest being 1: misses stay black,
the farthest hit does not."""


class RenderError(ValueError):
    """A valid scene this renderer cannot picture, with a stable `code` (exit 1, not 3)."""

    def __init__(self, path: str | os.PathLike[str], reason: str, code: str = FRAMING) -> None:
        self.path = str(path)
        self.reason = reason
        self.code = code
        super().__init__(f"{self.path}: {reason} [{code}]")


class CameraError(ValueError):
    """Camera options that make no camera: `option` names the one at fault (a CLI usage error,
    exit 2, with `code` E_RENDER_CAMERA)."""

    def __init__(self, option: str, reason: str) -> None:
        self.option = option
        self.reason = reason
        self.code = CAMERA
        super().__init__(f"{option}: {reason} [{CAMERA}]")


Vec3 = tuple[float, float, float]


def parse_vector(text: str, option: str) -> Vec3:
    """`X,Y,Z` as three finite floats, or a `CameraError` naming `option`."""
    parts = text.split(",")
    if len(parts) != 3:
        raise CameraError(option, f"{text!r} is not X,Y,Z (three comma-separated numbers)")
    try:
        v = tuple(float(x) for x in parts)
    except ValueError:
        raise CameraError(option, f"{text!r} is not X,Y,Z (three comma-separated numbers)") \
            from None
    return v[0], v[1], v[2]


def _unit(v: np.ndarray) -> np.ndarray:
    """`v` / |v| without the underflow or overflow of squaring tiny or huge components."""
    v = v / np.abs(v).max()
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class View:
    """How to aim the camera: world-space eye, target and up and a vertical field of view in
    degrees. A part left None comes from the default camera (`default_camera`); the up's default
    is +Y (-Z for a camera looking straight up or down). Checked on construction, so a `View`
    that exists holds finite vectors, an eye and target a float32 ray can start from, an up
    that is not zero and a field of view in (0, 180)."""

    eye: Vec3 | None = None
    target: Vec3 | None = None
    up: Vec3 | None = None
    fov: float | None = None

    def __post_init__(self) -> None:
        for option, v in (("--eye", self.eye), ("--target", self.target), ("--up", self.up)):
            if v is None:
                continue
            a = np.asarray(v, np.float64)
            if a.shape != (3,):
                raise CameraError(option, f"{v!r} is not a 3-vector")
            if not np.all(np.isfinite(a)):
                raise CameraError(option, f"{_vec(a)} is not finite")
            if option != "--up" and float(np.abs(a).max()) > EYE_LIMIT:
                raise CameraError(option, f"{_vec(a)} is past the {EYE_LIMIT:.3g} a float32 ray "
                                  "can start from")
            if option == "--up" and not a.any():
                raise CameraError(option, "the zero vector is no direction")
        if self.fov is not None and not (np.isfinite(self.fov) and 0 < self.fov < 180):
            raise CameraError("--fov", f"{self.fov!r} is not an angle in (0, 180) degrees")

    @classmethod
    def parse(cls, eye: str | None = None, target: str | None = None, up: str | None = None,
              fov: str | None = None) -> View:
        """A `View` from the CLI's strings (`X,Y,Z`, degrees); `CameraError` for any that is
        not one."""
        degrees = None
        if fov is not None:
            try:
                degrees = float(fov)
            except ValueError:
                raise CameraError("--fov", f"{fov!r} is not a number of degrees") from None
        return cls(eye=None if eye is None else parse_vector(eye, "--eye"),
                   target=None if target is None else parse_vector(target, "--target"),
                   up=None if up is None else parse_vector(up, "--up"), fov=degrees)

    @property
    def given(self) -> bool:
        """Eye and target both given: no default camera is needed."""
        return self.eye is not None and self.target is not None

    @property
    def fov_deg(self) -> float:
        return FOV_Y_DEG if self.fov is None else float(self.fov)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera in float64; `rays` casts only the rows asked for to float32."""

    eye: np.ndarray
    forward: np.ndarray
    right: np.ndarray
    up: np.ndarray
    tan_half: float
    width: int
    height: int
    target: np.ndarray | None = None
    """What it was aimed at; None: eye + forward."""
    aim_up: np.ndarray | None = None
    """The up it was aimed with (`up` is that made orthogonal to `forward`); None: `up`."""
    fov: float = FOV_Y_DEG
    """The vertical field of view in degrees that `tan_half` was made from."""

    def rays(self, first_row: int, end_row: int) -> tuple[np.ndarray, np.ndarray]:
        """Origins and unit directions ((end_row - first_row) * width, 3) of those rows."""
        aspect = self.width / self.height
        ys = (1 - (np.arange(first_row, end_row) + 0.5) / self.height * 2) * self.tan_half
        xs = ((np.arange(self.width) + 0.5) / self.width * 2 - 1) * self.tan_half * aspect
        d = (self.forward + xs[None, :, None] * self.right
             + ys[:, None, None] * self.up).reshape(-1, 3)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.eye.astype(np.float32), d.shape), d.astype(np.float32)

    def resized(self, width: int, height: int) -> Camera:
        """The same view at another resolution (the probe's)."""
        return dataclasses.replace(self, width=width, height=height)

    def options(self) -> str:
        """This camera as the `render` options that make it again, bit for bit (shortest
        round-tripping decimals)."""
        target = self.eye + self.forward if self.target is None else self.target
        up = self.up if self.aim_up is None else self.aim_up

        def vec(v: np.ndarray) -> str:
            return ",".join(repr(float(x)) for x in v)
        return f"--eye {vec(self.eye)} --target {vec(target)} --up {vec(up)} --fov {self.fov!r}"


def aim(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None, fov_deg: float,
        width: int, height: int) -> Camera:
    """The camera at `eye` looking at `target` with `up` rolled upright (None: +Y, or -Z when
    looking straight up or down); `CameraError` where eye and target coincide or a given up is
    parallel to the view direction (neither fixes a camera)."""
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    if np.array_equal(eye, target):
        raise CameraError("--eye", f"the eye {_vec(eye)} is the target: it looks nowhere")
    fwd = _unit(target - eye)
    ups = [np.asarray(up, np.float64)] if up is not None else [UP, UP_WHEN_VERTICAL]
    for u in ups:
        side = np.cross(fwd, _unit(u))
        if np.linalg.norm(side) >= PARALLEL_SINE:
            break
    else:
        raise CameraError("--up", f"{_vec(ups[0])} is parallel to the view direction "
                          f"{_vec(fwd)}: it does not say which way is up")
    right = _unit(side)
    return Camera(eye=eye, forward=fwd, right=right, up=np.cross(right, fwd),
                  tan_half=float(np.tan(np.radians(fov_deg) / 2)), width=width, height=height,
                  target=target, aim_up=u, fov=float(fov_deg))


def fit_distance(radius: float, fov_deg: float, width: int, height: int) -> float:
    """How far from its centre a camera sees a sphere of `radius` fill the narrower field of
    view."""
    half = np.radians(fov_deg) / 2
    return radius / float(np.sin(min(half, np.arctan(np.tan(half) * width / height))))


def fit_camera(lo: np.ndarray, hi: np.ndarray, width: int, height: int,
               where: str | os.PathLike[str] = "<scene>", fov_deg: float = FOV_Y_DEG,
               back: np.ndarray = VIEW_DIR) -> Camera:
    """A camera framing the box [lo, hi] from direction `back` (from the box centre towards
    the eye), computed in float64; `RenderError` (E_RENDER_FRAMING) where no float32 ray can:
    bounds that are not finite, or an eye past `EYE_LIMIT` (a scene spanning most of the
    float32 range, as one with vertices at +-3e38)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise RenderError(where, "the scene's bounds are not finite: it cannot be framed")
    center = lo / 2 + hi / 2  # no overflow even for bounds near the float64 range
    # A floor on the radius: a point-like scene far from the origin is framed as a small box
    # float32 can still resolve there.
    radius = max(float(np.linalg.norm(hi / 2 - lo / 2)), 1e-6,
                 MIN_RELATIVE_RADIUS * float(np.abs(center).max()))
    eye = center + _unit(np.asarray(back, np.float64)) * fit_distance(radius, fov_deg, width,
                                                                      height)
    reach = float(np.abs(eye).max())
    if not np.isfinite(reach) or reach > EYE_LIMIT:
        raise RenderError(where, f"the scene's bounds [{_vec(lo)}, {_vec(hi)}] need a camera at "
                          f"{reach:.3g}, past the {EYE_LIMIT:.3g} a float32 ray can start from")
    return aim(eye, center, None, fov_deg, width, height)


def _vec(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.3g}" for x in v) + ")"


def scene_bounds(scene: object) -> tuple[np.ndarray, np.ndarray]:
    inst = scene.instances  # type: ignore[attr-defined]
    if len(inst):
        return (inst["aabb_min"].min(0).astype(np.float64),
                inst["aabb_max"].max(0).astype(np.float64))
    return -np.ones(3), np.ones(3)


def tlas_bounds(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """World boxes (T, 3) of the TLAS instances (what a hit's `instance` names): each group's
    mesh boxes united, its 8 corners transformed, in float64."""
    meshes, tlas = scene.meshes, scene.tlas_instances
    groups = len(scene.groups)
    glo, ghi = np.full((groups, 3), np.inf), np.full((groups, 3), -np.inf)
    live = meshes["index_count"] > 0
    np.minimum.at(glo, meshes["group_id"][live], meshes["aabb_min"][live].astype(np.float64))
    np.maximum.at(ghi, meshes["group_id"][live], meshes["aabb_max"][live].astype(np.float64))
    gid = tlas["group_id"].astype(np.int64)
    pick = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1  # (8, 3) corner selectors
    corners = np.where(pick[None].astype(bool), ghi[gid][:, None, :], glo[gid][:, None, :])
    m = tlas["transform"].astype(np.float64)  # (T, 3, 4)
    world = np.einsum("tij,tkj->tki", m[:, :, :3], corners) + m[:, None, :, 3]
    return world.min(1), world.max(1)


def facing_away(hits: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Hits whose shading normal points along the ray: the back of a surface."""
    dots = np.einsum("ij,ij->i", hits["normal"].astype(np.float64),
                     directions.astype(np.float64))
    return hits["hit"] & (dots > 0)


def default_camera(scene: Scene, gpu: GpuScene, outside: Camera) -> tuple[Camera, str]:
    """The default camera and which it is, "outside" or "inside".

    The rule: `outside` (the three-quarter view fitted to the bounds) is probed with a
    `PROBE_SIZE` grid of rays. Where more than half of its hits see the back of a surface
    (shading normal along the ray), the scene may enclose its content (a sky dome, a room,
    modelled facing inwards), and from outside the user would see its back. The enclosure is
    then the TLAS instances whose probe hits are mostly back faces; the target is the centre
    of the other instances' bounds (all of the scene's if there are none). Rays from the
    target along +X, -X, +Z and -Z, passing through the content, must all meet the enclosure
    (else it encloses nothing: a lone plane seen from behind keeps the outside view). The
    eye then looks at the target horizontally along -Z (glTF's camera forward, +Y up) from
    the distance that frames those bounds, but at most `INSIDE_CLEARANCE` of the way to the
    enclosure along +Z: inside it, seeing the content."""
    w, h = PROBE_SIZE
    probe = outside.resized(w, h)
    origins, directions = probe.rays(0, h)
    hits = gpu.trace(origins, directions)
    back = facing_away(hits, directions)
    if 2 * int(np.count_nonzero(back)) <= int(np.count_nonzero(hits["hit"])):
        return outside, "outside"
    count = len(scene.tlas_instances)
    seen = np.flatnonzero(hits["hit"])
    ids = hits["instance"][seen]
    backs = np.bincount(ids, weights=back[seen].astype(np.float64), minlength=count)
    enclosing = 2 * backs > np.bincount(ids, minlength=count)
    lo, hi = tlas_bounds(scene)
    content = ~enclosing
    if content.any():
        lo, hi = lo[content].min(0), hi[content].max(0)
    else:
        lo, hi = scene_bounds(scene)
    target = lo / 2 + hi / 2
    around = np.array([INSIDE_BACK, -INSIDE_BACK, [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    room = clearances(gpu, target, around, enclosing)
    if not np.all(np.isfinite(room)):
        return outside, "outside"
    radius = max(float(np.linalg.norm(hi / 2 - lo / 2)), 1e-6,
                 MIN_RELATIVE_RADIUS * float(np.abs(target).max()))
    dist = min(fit_distance(radius, outside.fov, outside.width, outside.height),
               INSIDE_CLEARANCE * float(room[0]))
    return aim(target + INSIDE_BACK * dist, target, None, outside.fov, outside.width,
               outside.height), "inside"


def clearances(gpu: GpuScene, start: np.ndarray, directions: np.ndarray,
               enclosing: np.ndarray) -> np.ndarray:
    """Distance from `start` along each unit direction (K, 3) to its first hit on an
    `enclosing` TLAS instance, passing through up to `CLEARANCE_STEPS` hits on others; inf
    where a ray escapes or finds none. One trace of the K rays per step."""
    k = len(directions)
    origins = np.broadcast_to(start.astype(np.float32), (k, 3))
    dirs = directions.astype(np.float32)
    tmin = np.zeros(k, np.float32)
    out = np.full(k, np.inf)
    live = np.arange(k)
    for _ in range(CLEARANCE_STEPS):
        hits = gpu.trace(origins[live], dirs[live], tmin[live])
        hit = hits["hit"]
        met = np.zeros(len(live), bool)
        met[hit] = enclosing[hits["instance"][hit]]
        out[live[met]] = hits["t"][met]
        through = hit & ~met
        tmin[live[through]] = np.nextafter(hits["t"][through], np.float32(np.inf))
        live = live[through]
        if not len(live):
            break
    return out


def shade(hits: np.ndarray, directions: np.ndarray, mode: Mode,
          depth_range: tuple[float, float] | None = None) -> np.ndarray:
    """(N, 3) uint8 colours: normals mapped to [0, 1]; or a colour per (instance, geometry)
    dimmed by the facing ratio so shapes stay readable; or the hit distance as grey, white at
    the near end of `depth_range` to `DEPTH_FAR` at its far end. Misses are the background
    (black in depth mode). Only the hit rows are computed in float64 (a tile of sky costs a
    fill)."""
    if mode not in MODES:
        raise ValueError(f"unknown render mode {mode!r}: expected one of {', '.join(MODES)}")
    out = np.empty((len(hits), 3), np.uint8)
    out[:] = 0 if mode == "depth" else BACKGROUND
    h = np.flatnonzero(hits["hit"])
    if not len(h):
        return out
    hit = hits[h]
    n = hit["normal"].astype(np.float64)
    if mode == "normals":
        rgb = 0.5 * (n + 1)
    elif mode == "depth":
        near, far = depth_range if depth_range is not None else (0.0, 0.0)
        t = hit["t"].astype(np.float64)
        frac = (t - near) / (far - near) if far > near else np.zeros(len(t))
        rgb = np.repeat((1 - (1 - DEPTH_FAR) * np.clip(frac, 0, 1))[:, None], 3, 1)
    else:
        rgb = id_colours(hit["instance"], hit["geometry"])
        facing = np.abs(np.einsum("ij,ij->i", n, directions[h].astype(np.float64)))
        rgb = rgb * (0.3 + 0.7 * facing[:, None])
    out[h] = np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
    return out


def id_colours(instance: np.ndarray, geometry: np.ndarray) -> np.ndarray:
    """The (N, 3) base colour in [0.25, 1] of each (TLAS instance, geometry) in ids mode."""
    key = (instance.astype(np.uint64) * np.uint64(0x9E3779B1)
           + geometry.astype(np.uint64) * np.uint64(0x85EBCA77)) & np.uint64(0xFFFFFF)
    base = np.stack([(key >> np.uint64(s)) & np.uint64(0xFF) for s in (0, 8, 16)], 1)
    return 0.25 + 0.75 * base.astype(np.float64) / 255
def png_chunks(width: int, height: int, row_blocks: Iterable[np.ndarray]) -> Iterator[bytes]:
    """An 8-bit RGB PNG, streamed: signature, IHDR, one IDAT per block of (rows, width, 3)
    uint8 rows (filter 0 per row, one zlib stream across them), IEND. Holds one block at a
    time, so a 16384 x 16384 picture never exists in memory whole."""
    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    yield b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0,
                                                          0, 0))
    stream = zlib.compressobj(PNG_COMPRESSION)
    rows = 0
    for block in row_blocks:
        n = block.shape[0]
        raw = np.zeros((n, 1 + width * 3), np.uint8)
        raw[:, 1:] = block.reshape(n, width * 3)
        rows += n
        data = stream.compress(raw.tobytes())
        if data:
            yield chunk(b"IDAT", data)
    if rows != height:
        raise ValueError(f"{rows} image rows for a {height}-row PNG")
    yield chunk(b"IDAT", stream.flush()) + chunk(b"IEND", b"")


def write_png(path: str | os.PathLike[str], image: np.ndarray, *,
              protect: frozenset[FileId] = frozenset()) -> None:
    """An (H, W, 3) uint8 image as a PNG; never over a file in `protect` (the scene it shows)."""
    h, w, _ = image.shape
    write_output(path, png_chunks(w, h, [image]), protect=protect)


def tile_rows(width: int) -> int:
    """Image rows per trace call: `TILE_RAYS` rays, at least one row."""
    return max(1, TILE_RAYS // width)


def render(scene_path: str | os.PathLike[str], out_png: str | os.PathLike[str],
           width: int = 640, height: int = 480, mode: Mode = "normals",
           prefer: str = "auto", view: View | None = None) -> dict[str, object]:
    """Load the cooked scene on a Vulkan device, trace one ray per pixel from the camera `view`
    aims (None: the default camera), write `out_png`. Returns what was done (device, camera,
    hit fraction, the centre pixel's hit, load stats) for the CLI to print.

    The default camera (`default_camera`) is the three-quarter view fitted to the bounds,
    unless most of what that view hits is the back of surfaces that surround the rest of the
    scene along +-X and +-Z (a sky dome, a room): it then looks along -Z from inside them at
    the centre of the rest, no more than 0.9 of the way out to the enclosure. Why: from
    outside, such a scene shows nothing but the back of its enclosure.

    Rays are made, traced, shaded and compressed `tile_rows` rows at a time while the PNG is
    written (atomically), so memory is bounded by a tile, not by the picture. Depth mode
    traces twice where the picture is more than one tile: once for the range of hit
    distances it is normalised to, once to shade."""
    if width < 1 or height < 1:
        raise ValueError("width and height must be positive")
    if mode not in MODES:
        raise ValueError(f"unknown render mode {mode!r}: expected one of {', '.join(MODES)}")
    view = view if view is not None else View()
    protect = frozenset(identities([scene_path]))
    check_output(out_png, protect)  # an unusable output fails before the device work, not after
    scene = open_scene(Path(scene_path))
    try:
        # Aimed, or framed (or refused), before any device work.
        if view.given:
            fixed = aim(np.asarray(view.eye), np.asarray(view.target), view.up, view.fov_deg,
                        width, height)
            return _render(scene, fixed, view, out_png, mode, prefer, protect)
        outside = fit_camera(*scene_bounds(scene), width, height, where=scene_path,
                             fov_deg=view.fov_deg)
        return _render(scene, outside, view, out_png, mode, prefer, protect)
    finally:
        scene.close()


def _camera(scene: Scene, gpu: GpuScene, start: Camera, view: View) -> tuple[Camera, str]:
    """The camera `view` asks for and its kind: `start` and "given" where eye and target are
    given, else the default camera's kind (from `start`, the outside view) with the given parts
    of `view` replacing its own."""
    if view.given:
        return start, "given"
    width, height = start.width, start.height
    base, kind = default_camera(scene, gpu, start)
    if view.eye is None and view.target is None and view.up is None:
        return base, kind
    eye = base.eye if view.eye is None else np.asarray(view.eye, np.float64)
    target = base.target if view.target is None else np.asarray(view.target, np.float64)
    return aim(eye, target, view.up, view.fov_deg, width, height), kind


def _render(scene: Scene, start: Camera, view: View, out_png: str | os.PathLike[str],
            mode: Mode, prefer: str, protect: frozenset[FileId]) -> dict[str, object]:
    """The device part of `render`: the trace of each tile runs while the PNG is written, so
    the output's temporary file is open for as long as the device works (and is removed if
    it fails)."""
    width, height = start.width, start.height
    hit_count = 0
    center: dict[str, object] = {}
    step = tile_rows(width)
    with Device(prefer=prefer) as device:
        gpu = device.load(scene)
        camera, kind = _camera(scene, gpu, start, view)
        depth_range, cached = (hit_range(gpu, camera, step) if mode == "depth"
                               else (None, None))

        def blocks() -> Iterator[np.ndarray]:
            nonlocal hit_count
            for first in range(0, height, step):
                end = min(height, first + step)
                origins, directions = camera.rays(first, end)
                hits = cached if cached is not None else gpu.trace(origins, directions)
                hit_count += int(np.count_nonzero(hits["hit"]))
                if first <= height // 2 < end:
                    center.update(_center_hit(hits[(height // 2 - first) * width + width // 2]))
                yield shade(hits, directions, mode, depth_range).reshape(end - first, width, 3)

        write_output(out_png, png_chunks(width, height, blocks()), protect=protect)
        stats = dict(gpu.stats)
        device_name = device.name
    return {"device": device_name, "width": width, "height": height, "mode": mode,
            "camera": camera, "view": kind, "center": center, "depth_range": depth_range,
            "hit_fraction": hit_count / (width * height), "load": stats}


def _center_hit(hit: np.void) -> dict[str, object]:
    """The centre pixel's hit: TLAS instance, geometry and distance, or None each on a miss."""
    if not hit["hit"]:
        return {"instance": None, "geometry": None, "t": None}
    return {"instance": int(hit["instance"]), "geometry": int(hit["geometry"]),
            "t": float(hit["t"])}


def hit_range(gpu: GpuScene, camera: Camera, step: int
              ) -> tuple[tuple[float, float] | None, np.ndarray | None]:
    """The nearest and farthest hit distance of the picture (None: no hit) by a first trace of
    every tile, and that trace's hits where the picture is one tile (the shading pass reuses
    them instead of tracing again)."""
    near, far = np.inf, -np.inf
    hits = None
    for first in range(0, camera.height, step):
        hits = gpu.trace(*camera.rays(first, min(camera.height, first + step)))
        t = hits["t"][hits["hit"]]
        if len(t):
            near, far = min(near, float(t.min())), max(far, float(t.max()))
    whole = hits if step >= camera.height else None
    return ((near, far) if near <= far else None), whole
