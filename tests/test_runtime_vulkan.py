"""The Vulkan runtime on a real device (lavapipe here; HIMALAYA_DEVICE=gpu picks a GPU).

What is proved: every corpus model, cooked and loaded, traces like an independent CPU ray
caster (embree) over the SOURCE glTF's world-space triangles; every GPU hit names a cooked
triangle that contains the hit point at the reported barycentrics; hand-built scenes with
mirrored instances, multi-geometry groups, degenerate groups, no geometry and a million
triangles load and trace like a brute-force reference. The Khronos validation layer is on for
the whole module and any message it sends fails the test that caused it.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import runtime
from runtime import accel, staging, upload
from runtime import format as fmt
from runtime import synthetic as syn
from runtime.checks import SceneCode
from tests.support import gltf_reference
from tests.support.devices import validated_lavapipe
from tests.support.traces import camera_rays

vk_binding = pytest.importorskip("vulkan")

from runtime.container import write_scene  # noqa: E402
from runtime.device import Device, DeviceError  # noqa: E402

pytestmark = pytest.mark.vulkan


@pytest.fixture(scope="module")
def device() -> Any:
    yield from validated_lavapipe()


@pytest.fixture(autouse=True)
def no_validation_messages(request: pytest.FixtureRequest) -> Any:
    yield
    if "device" in request.fixturenames:
        dev = request.getfixturevalue("device")
        messages, dev.messages[:] = list(dev.messages), []
        assert messages == [], "validation layer:\n" + "\n".join(messages)


def _write(tmp_path: Path, name: str, tables: dict) -> Any:
    path = tmp_path / f"{name}.hscene"
    write_scene(path, tables, flags=0, input_hash=bytes(32))
    return runtime.open(path)


# --- references ---------------------------------------------------------------------------

def brute_force(tris: np.ndarray, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest hit (t, triangle index) of each ray, Möller-Trumbore in float64, no culling."""
    a, b, c = (tris[:, k].astype(np.float64) for k in range(3))
    e1, e2 = b - a, c - a
    o64, d64 = o.astype(np.float64), d.astype(np.float64)
    p = np.cross(d64[:, None, :], e2[None])
    det = np.einsum("tk,rtk->rt", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1), 0)
    s = o64[:, None, :] - a[None]
    u = np.einsum("rtk,rtk->rt", s, p) * inv
    q = np.cross(s, e1[None])
    v = np.einsum("rk,rtk->rt", d64, q) * inv
    t = np.einsum("tk,rtk->rt", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0)
    t = np.where(hit, t, np.inf)
    idx = np.argmin(t, axis=1)
    return t[np.arange(len(o)), idx], idx


def embree_cast(tris: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Closest t per ray (inf on a miss) from embree over world triangles."""
    if len(tris) == 0:
        return np.full(len(o), np.inf)
    rtcs = pytest.importorskip("embreex.rtcore_scene")
    from embreex.mesh_construction import TriangleMesh

    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, np.ascontiguousarray(tris, np.float32))
    res = scene.run(np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32),
                    output=1)
    t = res["tfar"].astype(np.float64)
    return np.where(res["geomID"] >= 0, t, np.inf)


def cooked_hit_triangles(scene: Any, r: np.ndarray) -> np.ndarray:
    """World corners (H, 3, 3) of the cooked triangle each hit names, through the same
    instance -> custom index + geometry -> mesh -> local indices path the shader takes."""
    inst = scene.tlas_instances[r["instance"]]
    assert np.all(r["custom_index"] == fmt.unpack_tlas_words(inst)[0])
    group = scene.groups[inst["group_id"].astype(np.int64)]
    assert np.all(r["geometry"] < group["geometry_count"])
    row = r["custom_index"].astype(np.int64) + r["geometry"]
    mesh = scene.meshes[scene.geometries["mesh_id"][row].astype(np.int64)]
    assert np.all(3 * r["primitive"] < mesh["index_count"])
    corner = mesh["first_index"].astype(np.int64)[:, None] + 3 * r["primitive"][:, None] \
        + np.arange(3)
    local = scene.vertices["position"][mesh["first_vertex"].astype(np.int64)[:, None]
                                       + scene.indices[corner]].astype(np.float64)
    m = inst["transform"].astype(np.float64)
    return np.einsum("hij,hkj->hki", m[:, :, :3], local) + m[:, None, :, 3]


def check_hits_name_containing_triangles(scene: Any, o: np.ndarray, d: np.ndarray,
                                         r: np.ndarray, tol: float) -> None:
    h = r["hit"]
    if not np.any(h):
        return
    rr = r[h]
    w = cooked_hit_triangles(scene, rr)
    p = o[h].astype(np.float64) + rr["t"][:, None].astype(np.float64) * d[h]
    u, v = rr["u"].astype(np.float64)[:, None], rr["v"].astype(np.float64)[:, None]
    q = w[:, 0] + u * (w[:, 1] - w[:, 0]) + v * (w[:, 2] - w[:, 0])
    err = np.linalg.norm(p - q, axis=1)
    assert err.max() <= tol, f"hit point {err.max():.3g} from its named triangle (tol {tol:.3g})"
    eps = 1e-4
    assert np.all((u >= -eps) & (v >= -eps) & (u + v <= 1 + eps)), "barycentrics out of range"
    n = np.linalg.norm(rr["normal"], axis=1)
    assert np.all(np.abs(n - 1) < 1e-3), "shading normal is not unit length"


# --- device, validation -------------------------------------------------------------------

def test_validation_messenger_reports_a_planted_error(device: Device) -> None:
    """The no-message assertion is meaningful: a zero-size buffer is reported."""
    from runtime import vk

    keep: list[Any] = []
    info = vk.new("VkBufferCreateInfo", keep, sType=vk.VK_STRUCTURE_TYPE_BUFFER_CREATE_INFO,
                  size=0, usage=vk.VK_BUFFER_USAGE_STORAGE_BUFFER_BIT)
    out = vk.ffi.new("VkBuffer *")
    if vk.lib.vkCreateBuffer(device.device, info, vk.ffi.NULL, out) == vk.VK_SUCCESS:
        vk.lib.vkDestroyBuffer(device.device, out[0], vk.ffi.NULL)
    assert any("VUID-VkBufferCreateInfo-size" in m for m in device.messages)
    device.messages.clear()


def test_device_error_names_the_missing_extension(monkeypatch: pytest.MonkeyPatch,
                                                  device: Device) -> None:
    from runtime import device as device_mod

    monkeypatch.setattr(device_mod, "REQUIRED_EXTENSIONS",
                        (*device_mod.REQUIRED_EXTENSIONS, "VK_KHR_no_such_extension"))
    with pytest.raises(DeviceError, match="VK_KHR_no_such_extension"):
        Device(prefer="auto")


def test_unknown_preference_and_env_override(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HIMALAYA_DEVICE", raising=False)  # the suite may run with it set
    with pytest.raises(DeviceError, match="unknown device preference"):
        Device(prefer="tpu")
    monkeypatch.setenv("HIMALAYA_DEVICE", "quantum")
    with pytest.raises(DeviceError, match="quantum"):
        Device(prefer="auto")


def test_plan_batches_fits_budget_and_covers_in_order() -> None:
    sizes = np.array([100, 50, 300, 10, 10, 90, 5])
    batches = accel.plan_batches(sizes, 150)
    assert batches[0][0] == 0 and batches[-1][1] == len(sizes)
    assert all(a[1] == b[0] for a, b in zip(batches, batches[1:], strict=False))
    for s, e in batches:
        assert e - s == 1 or sizes[s:e].sum() <= 150
    assert batches == [(0, 2), (2, 3), (3, 7)]
    assert accel.plan_batches(np.array([], np.int64), 10) == []


# --- hand-built scenes --------------------------------------------------------------------

def _mixed_scene() -> tuple[dict, np.ndarray]:
    """Two groups (one with two geometries), placed plain, mirrored, rotated+scaled; and the
    world triangles in TLAS order for the brute-force reference."""
    rng = np.random.default_rng(7)
    tri = syn.Primitive(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.2]], np.float32),
                        np.array([[0, 1, 2]], np.uint32))
    pos = rng.normal(size=(30, 3)).astype(np.float32)
    blob = syn.Primitive(pos, rng.integers(0, 30, size=(40, 3)).astype(np.uint32),
                         opaque=False)
    grid = syn.grid_mesh(6, size=2.0, z=-0.5)
    mirror = np.diag([-1.0, 1, 1, 1])
    mirror[:3, 3] = (3, 0, 0)
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s, 0, -2], [s, c, 0, 1], [0, 0, 1, 0.5], [0, 0, 0, 1]]) \
        @ np.diag([1.5, 0.5, 1.0, 1])
    placements = [syn.Placement(0), syn.Placement(1, mirror), syn.Placement(0, rot),
                  syn.Placement(1, np.eye(4), flags=0)]
    tables = syn.scene_tables([[tri, blob], [grid]], placements)
    return tables, placements


def _world_triangles(scene: Any) -> tuple[np.ndarray, np.ndarray]:
    """Every cooked triangle in world space, with its (instance, geometry, primitive) key."""
    tris, keys = [], []
    for i, inst in enumerate(scene.tlas_instances):
        g = scene.groups[int(inst["group_id"])]
        m = inst["transform"].astype(np.float64)
        for k in range(int(g["geometry_count"])):
            mesh_id = int(scene.geometries[int(g["first_geometry"]) + k]["mesh_id"])
            local = scene.mesh_vertices(mesh_id)["position"][scene.mesh_indices(mesh_id)]
            tris.append(local.astype(np.float64) @ m[:, :3].T + m[:, 3])
            n = len(local)
            keys.append(np.stack([np.full(n, i), np.full(n, k), np.arange(n)], 1))
    return np.concatenate(tris), np.concatenate(keys)


def test_mixed_scene_matches_brute_force(device: Device, tmp_path: Path) -> None:
    tables, _ = _mixed_scene()
    scene = _write(tmp_path, "mixed", tables)
    gpu = device.load(scene)
    tris, keys = _world_triangles(scene)
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    o, d = camera_rays(lo, hi, views=4, res=24)
    r = gpu.trace(o, d)
    t_ref, idx = brute_force(tris, o, d)
    diag = float(np.linalg.norm(hi - lo))
    assert np.array_equal(r["hit"], np.isfinite(t_ref))
    both = r["hit"]
    assert both.sum() > len(o) // 20
    assert np.max(np.abs(r["t"][both] - t_ref[both])) <= 1e-4 * diag
    # Where the reference's closest triangle is unambiguous, the GPU names the same one.
    got = np.stack([r["instance"], r["geometry"], r["primitive"]], 1)[both]
    same = np.all(got == keys[idx[both]], axis=1)
    assert same.mean() > 0.99
    check_hits_name_containing_triangles(scene, o, d, r, 1e-4 * diag)
    assert np.all(r["t"][~both] == np.inf) and np.all(r["instance"][~both] == -1)


def test_mirrored_instance_normals_follow_the_mirror(device: Device, tmp_path: Path) -> None:
    """A grid facing +z mirrored through z: its world shading normal faces -z, hit from both
    sides (double-sided: no culling)."""
    grid = syn.grid_mesh(2, size=2.0)
    flip = np.diag([1.0, 1, -1, 1])
    flip[2, 3] = 1.0
    scene = _write(tmp_path, "mirror", syn.scene_tables([[grid]], [syn.Placement(0, flip)]))
    gpu = device.load(scene)
    o = np.array([[0.1, 0.2, 5], [0.1, 0.2, -5]], np.float32)
    d = np.array([[0, 0, -1], [0, 0, 1]], np.float32)
    r = gpu.trace(o, d)
    assert np.all(r["hit"])
    np.testing.assert_allclose(r["t"], [4, 6], atol=1e-5)
    np.testing.assert_allclose(r["normal"], [[0, 0, -1], [0, 0, -1]], atol=1e-6)


def test_tmin_tmax_limit_the_hit(device: Device, tmp_path: Path) -> None:
    grid_a, grid_b = syn.grid_mesh(2, z=0.0), syn.grid_mesh(2, z=-1.0)
    scene = _write(tmp_path, "two", syn.scene_tables([[grid_a, grid_b]], [syn.Placement(0)]))
    gpu = device.load(scene)
    o = np.tile(np.array([[0.1, 0.1, 1]], np.float32), (3, 1))
    d = np.tile(np.array([[0, 0, -1]], np.float32), (3, 1))
    r = gpu.trace(o, d, tmin=np.array([0, 1.5, 0]), tmax=np.array([np.inf, np.inf, 0.5]))
    assert r["hit"].tolist() == [True, True, False]
    np.testing.assert_allclose(r["t"][:2], [1, 2], atol=1e-6)
    assert r["geometry"][:2].tolist() == [0, 1]
    with pytest.raises(ValueError):
        gpu.trace(o, d, tmin=-1)


def test_geometry_info_records_point_at_mesh_ranges(device: Device, tmp_path: Path) -> None:
    tables, _ = _mixed_scene()
    scene = _write(tmp_path, "ginfo", tables)
    gpu = device.load(scene)
    buf = gpu.buffers["geometry_info"]
    if buf.mapped is None:
        pytest.skip("geometry info lives in unmapped device memory on this device")
    rec = buf.view(fmt.GEOMETRY_INFO_DTYPE)[:len(scene.geometries)]
    mesh = scene.meshes[scene.geometries["mesh_id"].astype(np.int64)]
    assert np.array_equal(rec["vertex_address"], gpu.buffers["vertices"].address
                          + mesh["first_vertex"].astype(np.uint64) * np.uint64(56))
    assert np.array_equal(rec["index_address"], gpu.buffers["indices"].address
                          + mesh["first_index"].astype(np.uint64) * np.uint64(4))
    assert np.array_equal(rec["material"], scene.geometries["material_id"])
    assert gpu.stats["geometry_info_bytes"] == 24 * len(scene.geometries)


def test_zero_geometry_scene_loads_and_misses(device: Device, tmp_path: Path) -> None:
    scene = _write(tmp_path, "empty", syn.scene_tables([], []))
    gpu = device.load(scene)
    assert gpu.stats["blas_count"] == 0 and gpu.stats["instances"] == 0
    r = gpu.trace(np.zeros((5, 3)), np.tile([0.0, 0, 1], (5, 1)))
    assert not r["hit"].any()


def test_degenerate_only_group_loads(device: Device, tmp_path: Path) -> None:
    """One group of zero-area triangles (a BLAS that no ray hits), one group whose only
    primitive has no triangles (no BLAS, no instance), one real group."""
    flat = syn.Primitive(np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [0, 0, 0]], np.float32),
                         np.array([[0, 1, 2], [0, 3, 1], [1, 1, 1]], np.uint32),
                         normals=np.zeros((4, 3), np.float32))
    empty = syn.Primitive(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32))
    real = syn.grid_mesh(2, z=-3.0)
    tables = syn.scene_tables([[flat], [empty], [real]],
                              [syn.Placement(0), syn.Placement(1), syn.Placement(2)])
    scene = _write(tmp_path, "degenerate", tables)
    assert scene.groups["geometry_count"].tolist() == [1, 0, 1]
    gpu = device.load(scene)
    assert gpu.stats["blas_count"] == 2
    o = np.array([[1, 1, 5], [0.5, 0.5, 5], [0.1, 0.1, 5]], np.float32)
    d = np.array([[0, 0, -1]] * 3, np.float32)
    r = gpu.trace(o, d)
    # Rays through the zero-area triangles' line go on to the real grid (or miss).
    assert np.all(~r["hit"] | (r["instance"] == 1))


def test_build_variants_trace_identically(device: Device, tmp_path: Path) -> None:
    """fast-build, uncompacted and a scratch budget of one BLAS per batch all give the same
    hits as the default build."""
    groups = [[syn.grid_mesh(4 + k, z=-k * 0.25)] for k in range(5)]
    tables = syn.scene_tables(groups, [syn.Placement(k) for k in range(5)])
    scene = _write(tmp_path, "variants", tables)
    o, d = camera_rays(np.array([-0.5, -0.5, -1.0]), np.array([0.5, 0.5, 0.0]), 3, 20)
    base = device.load(scene)
    ref = base.trace(o, d)
    assert base.stats["batches"] == 1
    # compact_below=2 forces the COMPACT copies even where they save nothing (lavapipe).
    for opts in ({"fast_build": True}, {"compact": False}, {"scratch_budget": 1},
                 {"compact_below": 2.0}):
        g = device.load(scene, **opts)
        r = g.trace(o, d)
        assert np.array_equal(r["hit"], ref["hit"]), opts
        np.testing.assert_allclose(r["t"][r["hit"]], ref["t"][ref["hit"]], rtol=1e-6)
        if "scratch_budget" in opts:
            assert g.stats["batches"] == 5
        if "compact_below" in opts:
            assert g.stats["compacted"] and g.stats["times"]["compaction_copy_s"] > 0
            assert g.stats["blas_bytes"] <= g.stats["blas_bytes_uncompacted"]
        g.close()
    base.close()


def test_million_triangle_scene_loads(device: Device, tmp_path: Path) -> None:
    grid = syn.grid_mesh(708, size=10.0)  # 1,002,528 triangles
    scene = _write(tmp_path, "million", syn.scene_tables([[grid]], [syn.Placement(0)]))
    gpu = device.load(scene)
    assert gpu.stats["triangles"] == 2 * 708 * 708
    rng = np.random.default_rng(1)
    xy = rng.uniform(-4.9, 4.9, size=(4096, 2))
    o = np.column_stack([xy, np.full(len(xy), 2.0)]).astype(np.float32)
    r = gpu.trace(o, np.tile([0.0, 0, -1], (len(o), 1)))
    assert r["hit"].all()
    np.testing.assert_allclose(r["t"], 2.0, atol=1e-5)
    check_hits_name_containing_triangles(scene, o, np.tile([0.0, 0, -1], (len(o), 1)), r, 1e-4)
    gpu.close()


def test_bad_index_is_rejected_before_any_build(device: Device, tmp_path: Path) -> None:
    tables, _ = _mixed_scene()
    scene = _write(tmp_path, "bad", tables)
    idx = np.array(scene.indices)
    idx[5] = 10_000  # past its mesh's vertex range: a GPU would read out of bounds
    fake = SimpleNamespace(**{name: getattr(scene, name) for name in (
        "vertices", "meshes", "instances", "groups", "geometries", "tlas_instances",
        "materials", "path")}, indices=idx)
    with pytest.raises(runtime.SceneFormatError, match="outside its mesh"):
        device.load(fake)
    bad_tlas = np.array(scene.tlas_instances)
    bad_tlas["group_id"][0] = 99
    fake.indices, fake.tlas_instances = scene.indices, bad_tlas
    with pytest.raises(runtime.SceneFormatError, match="group"):
        device.load(fake)


# --- DMA uploads: checked in pinned slots, moved by copy commands ----------------------------

def _small_slots(device: Device, monkeypatch: pytest.MonkeyPatch, nbytes: int) -> None:
    """A fresh staging ring of `nbytes` slots: a small scene then spans many slots per task,
    and a task waits for its slots' copies."""
    device.release_transient()
    monkeypatch.setattr(staging, "SLOT_BYTES", nbytes)


def test_dma_upload_traces_like_the_mapped_upload(device: Device, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """Forced on lavapipe, the discrete GPU's path (chunks read into pinned slots, checked and
    CRC'd there, copied into device-local buffers by copy commands; the TLAS table patched in a
    pinned buffer and copied) gives the mapped upload's hits bit for bit, from the file with
    its CRCs verified and from replaced arrays; its pinned slots stay with the device, at most
    a lane per worker thread."""
    _small_slots(device, monkeypatch, 64 << 10)
    tables, _ = _mixed_scene()
    scene = _write(tmp_path, "dma", tables)
    mapped = device.load(scene, upload="mapped")
    o, d, ref = _trace_mixed(mapped, scene)
    dma = device.load(scene, upload="dma")
    st = dma.stats
    assert st["upload_mode"] == "dma" and mapped.stats["upload_mode"] == "mapped"
    assert st["checksums"] == "verified" and st["upload_source"] == "file"
    pinned = st["pinned_bytes"]
    assert pinned > 0
    r = dma.trace(o, d)
    for field in ("hit", "t", "primitive", "geometry", "instance"):
        assert np.array_equal(r[field], ref[field]), field
    copied = runtime.open(scene.path)
    copied.vertices = np.array(copied.vertices)
    again = device.load(copied, upload="dma")
    assert again.stats["upload_source"] == "mixed"
    # one lane per task running at once, at most one per worker thread, kept between loads
    most = again.stats["upload_threads"] * staging.SLOTS_PER_LANE * (64 << 10)
    assert pinned <= again.stats["pinned_bytes"] <= most
    assert np.array_equal(again.trace(o, d)["t"], ref["t"])
    for g in (mapped, dma, again):
        g.close()


def test_dma_upload_of_a_scene_many_slots_long(device: Device, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """A million triangles through 256 KiB slots (hundreds of copies per section, every task
    reusing its two slots): every ray still hits where the grid is."""
    _small_slots(device, monkeypatch, 256 << 10)
    grid = syn.grid_mesh(708, size=10.0)
    scene = _write(tmp_path, "dma_million", syn.scene_tables([[grid]], [syn.Placement(0)]))
    gpu = device.load(scene, upload="dma")
    assert gpu.stats["upload_mode"] == "dma"
    rng = np.random.default_rng(3)
    xy = rng.uniform(-4.9, 4.9, size=(2048, 2))
    o = np.column_stack([xy, np.full(len(xy), 2.0)]).astype(np.float32)
    d = np.tile([0.0, 0, -1], (len(o), 1)).astype(np.float32)
    r = gpu.trace(o, d)
    assert r["hit"].all()
    check_hits_name_containing_triangles(scene, o, d, r, 1e-4)
    gpu.close()


def test_dma_upload_refuses_a_bad_index_before_any_build(device: Device, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    """The check runs on the pinned copy, before its copy command: a bad index in the last
    chunk of many is refused with its code, nothing the load made is left, and the device
    loads the good scene next."""
    _small_slots(device, monkeypatch, 64 << 10)
    tables, _ = _mixed_scene()
    scene = _write(tmp_path, "dma_bad", tables)
    idx = np.array(scene.indices)
    idx[-2] = 1 << 20
    scene.indices = idx
    allocs = device.counters["allocs"]
    frees = device.counters["frees"]
    with pytest.raises(runtime.SceneFormatError, match="outside its mesh") as refused:
        device.load(scene, upload="dma")
    assert refused.value.code == SceneCode.RANGE
    assert device.staging_ring().pinned_bytes > 0  # the pinned slots stay with the device
    device.release_transient()  # ... as do the pooled scratch and build storage: free them
    # _small_slots emptied the pools: every buffer the failed load made is freed now
    assert device.counters["frees"] - frees == device.counters["allocs"] - allocs > 0
    good = device.load(runtime.open(scene.path), upload="dma")
    assert good.stats["upload_mode"] == "dma"
    good.close()


def test_plan_waves_cut_each_batch_in_order_and_wave_bytes_cover_its_meshes(
        device: Device, tmp_path: Path) -> None:
    """Waves tile the BLASes in build order, never straddle a batch, at most `per_batch` per
    batch; each BLAS's byte ranges are exactly its meshes' vertex and index bytes."""
    groups = [[syn.grid_mesh(2 + k), syn.grid_mesh(1 + k % 3, z=0.5)] for k in range(9)]
    tables = syn.scene_tables(groups, [syn.Placement(k) for k in range(9)])
    scene = _write(tmp_path, "waves", tables)
    up = upload.Uploader(1)
    try:
        t = upload.read_tables(upload.Source(scene), up)
    finally:
        up.close()
    inputs = accel.group_geometries(t, 1 << 20, 1 << 30, accel.BuildOptions())
    batches = [(0, 2), (2, 3), (3, 9)]
    waves = accel.plan_waves(inputs, batches, 4)
    assert [w[0] for w in waves] == [0] + [w[1] for w in waves[:-1]] and waves[-1][1] == 9
    for s, e, k in waves:
        assert batches[k][0] <= s < e <= batches[k][1]
    counts = [sum(w[2] == k for w in waves) for k in range(3)]
    assert counts[:2] == [2, 1] and 2 <= counts[2] <= 4  # at most 4, by equal triangle counts
    v_lo, v_hi, i_lo, i_hi = accel.wave_bytes(inputs, 1 << 20, 1 << 30)
    m = t.meshes
    for b in range(9):
        rows = m[m["group_id"] == b]
        assert v_lo[b] == rows["first_vertex"].min() * 56
        assert v_hi[b] == (rows["first_vertex"] + rows["vertex_count"]).max() * 56
        assert i_lo[b] == rows["first_index"].min() * 4
        assert i_hi[b] == (rows["first_index"] + rows["index_count"]).max() * 4


def test_dma_load_builds_in_waves_as_bytes_land(device: Device, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """Several BLASes in one batch build in several waves, each submitted once its own bytes
    are checked, and trace exactly as one mapped build of all of them."""
    _small_slots(device, monkeypatch, 64 << 10)
    groups = [[syn.grid_mesh(24, z=-0.1 * k)] for k in range(8)]
    tables = syn.scene_tables(groups, [syn.Placement(k) for k in range(8)])
    scene = _write(tmp_path, "waves_load", tables)
    o, d = camera_rays(np.array([-0.5, -0.5, -1.0]), np.array([0.5, 0.5, 0.0]), 3, 24)
    mapped = device.load(scene, upload="mapped")
    dma = device.load(scene, upload="dma")
    assert mapped.stats["build_waves"] == 1 and dma.stats["build_waves"] == 4
    ref, r = mapped.trace(o, d), dma.trace(o, d)
    assert r["hit"].any()
    for field in ("hit", "t", "primitive", "instance"):
        assert np.array_equal(r[field], ref[field]), field
    mapped.close()
    dma.close()


def test_dma_load_patches_blas_addresses_into_the_tlas_on_the_device(device: Device,
                                                                     tmp_path: Path) -> None:
    """Thousands of instances of five groups: the compute shader's patched table (each group
    id replaced by its BLAS's address on the device) traces exactly as the host-patched one;
    every instance is hit where it stands."""
    side = 60
    groups = [[syn.grid_mesh(1 + k, size=0.8)] for k in range(5)]
    places = []
    for k in range(side * side):
        t = np.eye(4)
        t[:3, 3] = (k % side, k // side, 0.0)
        places.append(syn.Placement(k % 5, t))
    scene = _write(tmp_path, "patched", syn.scene_tables(groups, places))
    xy = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2) + 0.013
    o = np.column_stack([xy, np.full(len(xy), 1.0)]).astype(np.float32)
    d = np.tile([0.0, 0, -1], (len(o), 1)).astype(np.float32)
    mapped = device.load(scene, upload="mapped")
    dma = device.load(scene, upload="dma")
    ref, r = mapped.trace(o, d), dma.trace(o, d)
    assert r["hit"].all() and dma.stats["instances"] == side * side
    for field in ("instance", "custom_index", "geometry", "primitive", "t"):
        assert np.array_equal(r[field], ref[field]), field
    assert np.array_equal(np.sort(r["instance"]), np.arange(side * side))
    mapped.close()
    dma.close()


def test_unknown_upload_mode_is_refused(device: Device, tmp_path: Path) -> None:
    scene = _write(tmp_path, "mode", syn.scene_tables([[syn.grid_mesh(2)]], [syn.Placement(0)]))
    with pytest.raises(ValueError, match="upload='pcie'"):
        device.load(scene, upload="pcie")


# --- what a load trusts from runtime.open, where it reads, what it keeps ---------------------

def _trace_mixed(gpu: Any, scene: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tris, _ = _world_triangles(scene)
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    o, d = camera_rays(lo, hi, views=3, res=16)
    return o, d, gpu.trace(o, d)


def test_opened_scene_is_read_from_its_file_and_checked_as_copied(device: Device,
                                                                  tmp_path: Path) -> None:
    """A scene from runtime.open is read through the descriptor open kept, its CRCs verified
    again on the copy; a scene whose every view a caller replaced is copied from the arrays;
    both trace identically."""
    tables, _ = _mixed_scene()
    scene = _write(tmp_path, "opened", tables)
    gpu = device.load(scene)
    assert gpu.stats["upload_source"] == "file" and gpu.stats["checksums"] == "verified"
    o, d, ref = _trace_mixed(gpu, scene)
    t_ref, _ = brute_force(_world_triangles(scene)[0], o, d)
    assert np.array_equal(ref["hit"], np.isfinite(t_ref)) and ref["hit"].any()
    unchecked = runtime.open(scene.path, verify_checksums=False)
    fast = device.load(unchecked)
    assert fast.stats["upload_source"] == "file" and fast.stats["checksums"] == "not verified"
    copied = runtime.open(scene.path)
    for name in fmt.SECTION_ATTRIBUTES.values():
        if name != "metadata":
            setattr(copied, name, np.array(getattr(copied, name)))
    full = device.load(copied)
    assert full.stats["upload_source"] == "arrays"
    for g in (fast, full):
        r = g.trace(o, d)
        assert np.array_equal(r["hit"], ref["hit"])
        assert np.array_equal(r["t"], ref["t"]) and np.array_equal(r["primitive"],
                                                                   ref["primitive"])
        g.close()
    gpu.close()


def test_replaced_view_voids_the_open_check(device: Device, tmp_path: Path) -> None:
    """Assigning a new (bad) array to an opened Scene makes the load copy that array instead
    of the file's section, and check it as copied: the bad index is refused before any build."""
    tables, _ = _mixed_scene()
    scene = _write(tmp_path, "replaced", tables)
    assert scene.file_section(fmt.SectionKind.INDICES) is not None
    idx = np.array(scene.indices)
    idx[5] = 10_000
    scene.indices = idx
    assert scene.file_section(fmt.SectionKind.INDICES) is None
    with pytest.raises(runtime.SceneFormatError, match="outside its mesh") as refused:
        device.load(scene)
    assert refused.value.code == SceneCode.RANGE


def test_file_replaced_after_open_uploads_the_checked_bytes(device: Device,
                                                            tmp_path: Path) -> None:
    """A cook that renames a new file over an opened one: the load reads the inode the open
    checked (through the descriptor it kept), not the new file."""
    first = syn.scene_tables([[syn.grid_mesh(3, z=0.0)]], [syn.Placement(0)])
    second = syn.scene_tables([[syn.grid_mesh(3, z=-0.5)]], [syn.Placement(0)])
    scene = _write(tmp_path, "swap", first)
    other = tmp_path / "other.hscene"
    write_scene(other, second, flags=0, input_hash=bytes(32))
    os.replace(other, scene.path)
    gpu = device.load(scene)
    assert gpu.stats["upload_source"] == "file" and gpu.stats["checksums"] == "verified"
    r = gpu.trace(np.array([[0.1, 0.1, 1.0]], np.float32), np.array([[0, 0, -1.0]], np.float32))
    assert r["hit"][0]
    np.testing.assert_allclose(r["t"], [1.0], atol=1e-6)  # the z=0 grid of the opened file
    gpu.close()


def test_refused_file_read_goes_through_the_bounce_buffer(device: Device, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    """Where the kernel will not read into mapped device memory (EFAULT), the bytes are read
    into a private bounce buffer, checked there and copied on; the scene still traces right."""
    real = os.preadv
    refused: list[int] = []

    def refuse_once_per_task(fd: int, buffers: Any, offset: int) -> int:
        if len(buffers[0]) > upload.STEP // 2 or not refused:
            refused.append(offset)
            if len(refused) % 2:
                raise OSError(14, "Bad address")
        return real(fd, buffers, offset)

    tables, _ = _mixed_scene()
    scene = _write(tmp_path, "refused", tables)
    ref = device.load(scene)
    monkeypatch.setattr(upload.os, "preadv", refuse_once_per_task)
    gpu = device.load(scene, upload="mapped")  # a dma upload reads into pinned memory
    assert refused and gpu.stats["upload_bounced_steps"] >= 1
    assert gpu.stats["upload_source"] == "file" and gpu.stats["checksums"] == "verified"
    o, d, r = _trace_mixed(gpu, scene)
    r_ref = ref.trace(o, d)
    assert r["hit"].any() and np.array_equal(r["t"], r_ref["t"])
    gpu.close()
    ref.close()


def test_loads_reuse_the_pooled_scratch_and_build_storage(device: Device,
                                                          tmp_path: Path) -> None:
    """A second identical load allocates the scratch (and, with COMPACT copies, the build
    storage) no more, nor, uploading by DMA, the pinned staging slots it finds pooled; and it
    traces the same."""
    tables, _ = _mixed_scene()
    scene = _write(tmp_path, "pool", tables)
    for opts in ({}, {"compact_below": 2.0}):
        device.release_transient()
        first = device.load(scene, **opts)
        second = device.load(scene, **opts)
        saved = 2 if first.stats["compacted"] else 1  # uncompacted BLASes keep their storage
        # Slots the first load pinned, less any the second added (its workers may take more
        # lanes at once); 0 on a mapped upload.
        slot = staging.SLOT_BYTES
        saved += (2 * first.stats["pinned_bytes"] - second.stats["pinned_bytes"]) // slot
        assert second.stats["allocs"] == first.stats["allocs"] - saved, opts
        o, d, r1 = _trace_mixed(first, scene)
        r2 = second.trace(o, d)
        assert np.array_equal(r1["hit"], r2["hit"]) and np.array_equal(r1["t"], r2["t"])
        first.close()
        second.close()


def test_a_load_failing_mid_build_frees_what_it_created(device: Device, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """A failure after the BLAS build (here: a planted one in the TLAS phase) frees every
    buffer and acceleration structure the load made; the device then loads the scene fine."""
    def fail(*args: Any) -> Any:
        raise RuntimeError("planted TLAS failure")

    tables, _ = _mixed_scene()
    scene = _write(tmp_path, "fails", tables)
    for opts in ({}, {"compact_below": 2.0}):
        device.release_transient()
        before = dict(device.counters)
        with monkeypatch.context() as patch:
            patch.setattr(accel, "build_tlas", fail)
            with pytest.raises(RuntimeError, match="planted"):
                device.load(scene, **opts)
        device.release_transient()
        allocs = device.counters["allocs"] - before["allocs"]
        assert allocs > 0 and device.counters["frees"] - before["frees"] == allocs, opts
    gpu = device.load(scene)
    o, d, r = _trace_mixed(gpu, scene)
    assert r["hit"].any()
    gpu.close()


# --- the corpus, cooked ---------------------------------------------------------------------

ENV_COOKED_DIR = "HIMALAYA_COOKED_DIR"
"""A folder of files cooked elsewhere, named by `cooked_name`: used instead of cooking here."""


def cooked_name(entry: dict) -> str:
    return entry["path"].replace("/", "__") + ".hscene"


def test_corpus_model_traces_like_its_source(device: Device, positive_entry: dict,
                                             tmp_path_factory: pytest.TempPathFactory) -> None:
    precooked = os.environ.get(ENV_COOKED_DIR)
    if precooked:  # a machine without the cooker's native dependencies (the GPU machine)
        out = Path(precooked) / cooked_name(positive_entry)
        if not out.is_file():
            pytest.skip(f"no pre-cooked {out}")
    else:
        from cooker.cook import CookOptions, cook

        out = tmp_path_factory.mktemp("cooked") / cooked_name(positive_entry)
        cook(positive_entry["file"], out, CookOptions())
    scene = runtime.open(out)
    source = gltf_reference.load(positive_entry["file"])
    src = gltf_reference.world_triangles(source).astype(np.float64)
    if len(src):
        lo, hi = src.reshape(-1, 3).min(0), src.reshape(-1, 3).max(0)
    else:
        lo, hi = -np.ones(3), np.ones(3)
    diag = max(float(np.linalg.norm(hi - lo)), 1e-6)
    o, d = camera_rays(lo, hi, views=7, res=40)  # 11,200 rays: 99.99% leaves room for one
    gpu = device.load(scene)
    r = gpu.trace(o, d)
    gpu.close()
    t_ref = embree_cast(src, o, d)
    hit_ref = np.isfinite(t_ref)
    mismatch = r["hit"] != hit_ref
    both = r["hit"] & hit_ref
    far = np.zeros(len(o), bool)
    far[both] = np.abs(r["t"][both] - t_ref[both]) > 1e-4 * diag
    assert mismatch.mean() <= 1e-4, f"{mismatch.sum()} of {len(o)} rays disagree on hit/miss"
    assert far.mean() <= 1e-4, \
        f"{far.sum()} hits differ in t by more than 1e-4 of the diagonal"
    check_hits_name_containing_triangles(scene, o, d, r, 1e-4 * diag)


# --- render ---------------------------------------------------------------------------------

def test_render_writes_a_png_of_the_scene(device: Device, tmp_path: Path) -> None:
    """The picture is decodable by an independent PNG reader, framed on the scene (the centre
    pixel hits, the corners miss) and coloured by the world normal of what was hit."""
    mpimg = pytest.importorskip("matplotlib.image")
    from runtime.render import BACKGROUND, render

    grid = syn.grid_mesh(4, size=2.0)
    rot = np.eye(4)
    rot[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # +z normal -> -y
    scene_path = tmp_path / "render.hscene"
    write_scene(scene_path, syn.scene_tables([[grid]], [syn.Placement(0, rot)]), flags=0,
                input_hash=bytes(32))
    out = tmp_path / "out.png"
    info = render(scene_path, out, 64, 48, "normals", prefer=device.info.is_lavapipe
                  and "lavapipe" or "gpu")
    img = (mpimg.imread(out) * 255).round().astype(np.uint8)
    assert img.shape == (48, 64, 3)
    assert 0 < info["hit_fraction"] < 1
    assert np.array_equal(img[0, 0], BACKGROUND)
    # Seen from +y... the camera sits at +y, the plane's world normal is -y or +y: g = 0 or 255.
    assert img[24, 32, 1] in (0, 1, 254, 255) and not np.array_equal(img[24, 32], BACKGROUND)
    out_ids = tmp_path / "ids.png"
    render(scene_path, out_ids, 32, 24, "ids", prefer=device.info.is_lavapipe
           and "lavapipe" or "gpu")
    assert mpimg.imread(out_ids).shape == (24, 32, 3)
