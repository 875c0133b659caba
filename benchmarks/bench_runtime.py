"""Vulkan runtime speed: upload, BLAS and TLAS builds, tracing, and what the build flags cost.

Measured on whatever `runtime.Device()` picks (HIMALAYA_DEVICE=lavapipe|gpu overrides):

* upload GiB/s: vertex + index bytes over the host copy's own span (preadv from the file on
  worker threads, each chunk checked as it lands: indices against their mesh, vertices finite,
  and the CRC-32 where `runtime.open` verified it; 1 and N threads), "mapped" (into mapped
  buffer memory) and "dma" (into pinned slots that copy commands move to device memory);
* BLAS M triangles/s: triangles over the build submissions (submit to fence; a DMA load's
  waves start while the upload runs, so theirs includes the upload's tail);
* TLAS M instances/s: instances over the TLAS build submission; the 1M-instance load end to end
  (best of three), its table read and check, and its patch (host or device);
* a 64M-triangle scene on a GPU: batches under the default scratch budget, the scratch peak,
  BLAS bytes before and after compaction, per-phase times;
* trace M rays/s: one dispatch of a camera's rays (submit to fence), and the whole `trace` call;
* load / (raw DMA + raw build): the whole `device.load` over a raw copy command of its vertex
  and index bytes from pinned memory plus the build submissions of a mapped load (which builds
  after its whole upload), in the same run;
* load / raw build: the whole `device.load` over the two build submissions (goal <= 1.25), warm
  (the device's pooled scratch/build storage reused), cold (pool released first), with the
  CRCs verified again on the copy (a scene opened with `verify_checksums=True`), and from
  arrays (every view replaced by a private copy: what a scene not from `runtime.open` costs);
* build time vs trace time vs memory for fast-trace, fast-build and compacted builds (chart).

The scenes are synthetic and spatially ordered (grid patches, instances in row order), as the
cooker's Morton order makes real ones: lavapipe's BVH follows input order.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import save_chart
from runtime import format as fmt
from runtime import synthetic as syn


def _terrain_tables(groups: int, n: int) -> dict:
    """`groups` grid patches of 2 n^2 triangles each, tiled in a row-major square."""
    side = int(np.ceil(np.sqrt(groups)))
    prims = [[syn.grid_mesh(n, size=1.0, z=0.02 * (g % 7))] for g in range(groups)]
    places = []
    for g in range(groups):
        t = np.eye(4)
        t[:3, 3] = (g % side, g // side, 0)
        places.append(syn.Placement(g, t))
    return syn.scene_tables(prims, places)


def _instanced_tables(count: int) -> dict:
    """One quad placed `count` times on a row-major grid; tables filled vectorized."""
    tables = syn.scene_tables([[syn.grid_mesh(1, size=0.8)]], [syn.Placement(0)])
    side = int(np.ceil(np.sqrt(count)))
    k = np.arange(count)
    tlas = np.zeros(count, fmt.TLAS_INSTANCE_DTYPE)
    tlas["transform"][:, 0, 0] = tlas["transform"][:, 1, 1] = tlas["transform"][:, 2, 2] = 1
    tlas["transform"][:, 0, 3] = k % side
    tlas["transform"][:, 1, 3] = k // side
    tlas["custom_index_mask"], tlas["sbt_offset_flags"] = fmt.pack_tlas_words(
        0, fmt.MAX_BYTE_FIELD, 0, int(fmt.InstanceFlags.TRIANGLE_FACING_CULL_DISABLE))
    inst = np.zeros(count, fmt.INSTANCE_DTYPE)
    inst["transform"][:] = np.eye(4, dtype=np.float32)
    inst["transform"][:, 0, 3] = k % side
    inst["transform"][:, 1, 3] = k // side
    inst["aabb_min"] = np.column_stack([k % side - 0.4, k // side - 0.4, np.zeros(count)])
    inst["aabb_max"] = np.column_stack([k % side + 0.4, k // side + 0.4, np.zeros(count)])
    tables[fmt.SectionKind.TLAS_INSTANCES] = tlas
    tables[fmt.SectionKind.INSTANCES] = inst
    return tables


def _down_rays(lo: np.ndarray, hi: np.ndarray, res: int) -> tuple[np.ndarray, np.ndarray]:
    """A res x res fan of rays from above the scene's centre looking down over all of it."""
    center = (lo + hi) / 2
    eye = center + np.array([0.0, 0.0, max(hi[0] - lo[0], hi[1] - lo[1])])
    s = (np.arange(res) + 0.5) / res - 0.5
    gx, gy = np.meshgrid(s, s)
    d = np.column_stack([gx.ravel(), gy.ravel(), -np.ones(gx.size)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(eye, d.shape).astype(np.float32), d.astype(np.float32)


def _load_and_trace(device: Any, scene: Any, rays: tuple[np.ndarray, np.ndarray],
                    **opts: Any) -> dict:
    gpu = device.load(scene, **opts)
    gpu.trace(rays[0][:1024], rays[1][:1024])  # pipeline JIT + SBT outside the timing
    t0 = time.perf_counter()
    hits = gpu.trace(*rays)
    trace_wall = time.perf_counter() - t0
    trace_gpu = device.trace_pipeline().last_trace_s
    st = gpu.stats
    gpu.close()
    t = st["times"]
    return {
        "stats": st,
        "hit_fraction": float(hits["hit"].mean()),
        "trace_gpu_s": trace_gpu,
        "trace_wall_s": trace_wall,
        "trace_mrays_per_s": len(rays[0]) / trace_gpu / 1e6,
        "trace_call_mrays_per_s": len(rays[0]) / trace_wall / 1e6,
        "upload_gib_per_s": st["upload_gib_per_s"],
        "upload_source": st["upload_source"],
        "blas_mtris_per_s": st["triangles"] / max(t["blas_build_s"], 1e-9) / 1e6,
        "load_over_raw_build": t["total_s"] / max(t["raw_build_s"], 1e-9),
    }


def _upload_modes(device: Any, scenes: dict[str, Any]) -> dict:
    """The checked upload alone, by source, thread count and mode (loads without tracing):
    "mapped" writes the device's buffers through a mapping, "dma" checks chunks in pinned
    slots and copies them with copy commands."""
    out = {}
    for name, scene in scenes.items():
        for threads in (1, 0):
            for mode in ("mapped", "dma"):
                gpu = device.load(scene, upload_threads=threads, upload=mode)
                st = gpu.stats
                out[f"{name}_{st['upload_threads']}t_{mode}"] = {
                    "upload_gib_per_s": st["upload_gib_per_s"],
                    "upload_copy_s": st["times"]["upload_copy_s"],
                    "upload_wait_s": st["times"]["upload_wait_s"],
                    "upload_tail_s": st["times"]["upload_staging_s"],
                    "slot_wait_s": st["upload_slot_wait_s"],
                    "total_s": st["times"]["total_s"]}
                gpu.close()
    return out


def _raw_dma_s(device: Any, nbytes: int, repeat: int = 3) -> float:
    """Best of `repeat` single copy commands of `nbytes` from pinned host memory into a
    device-local buffer, submit to fence: the bus's own time for a load's upload bytes."""
    from runtime import upload, vk

    stage = device.create_buffer(nbytes, vk.VK_BUFFER_USAGE_TRANSFER_SRC_BIT, host="pinned",
                                 device_address=False)
    dst = device.create_buffer(nbytes, vk.VK_BUFFER_USAGE_TRANSFER_DST_BIT, host="none",
                               device_address=False)
    try:
        stage.view()[:] = 1  # touched, as a file's bytes read into it would be
        return min(upload.copy_staged(device, [(stage, dst)]) for _ in range(repeat))
    finally:
        device.destroy_buffer(stage)
        device.destroy_buffer(dst)


def _scale(device: Any, tmp: Path, triangles: int) -> dict:
    """A scene of `triangles` in 512 grid patches under the default scratch budget: how many
    batches, the scratch peak, BLAS bytes before and after compaction, per-phase times."""
    import runtime
    from runtime.container import write_scene

    groups = 512
    n = max(1, int(np.sqrt(triangles / groups / 2)))
    path = tmp / "scale.hscene"
    t0 = time.perf_counter()
    write_scene(path, _terrain_tables(groups, n), flags=0, input_hash=bytes(32))
    write_s = time.perf_counter() - t0
    scene = runtime.open(path, verify_checksums=False)
    gpu = device.load(scene)
    st = gpu.stats
    out = {"triangles": st["triangles"], "file_bytes": path.stat().st_size, "write_s": write_s,
           "batches": st["batches"], "scratch_peak_bytes": st["scratch_peak_bytes"],
           "blas_bytes_uncompacted": st["blas_bytes_uncompacted"],
           "blas_bytes": st["blas_bytes"], "compaction_saved_bytes":
           st["compaction_saved_bytes"], "upload_mode": st["upload_mode"],
           "blas_mtris_per_s": st["triangles"] / max(st["times"]["blas_build_s"], 1e-9) / 1e6,
           "times": st["times"]}
    gpu.close()
    scene.close()
    path.unlink()
    device.release_transient()
    return out


def run(out_dir: Path, quick: bool) -> dict:
    import runtime

    out_dir.mkdir(parents=True, exist_ok=True)
    groups, n = (32, 128) if quick else (128, 128)  # 1.05M or 4.2M triangles
    instances = 100_000 if quick else 1_000_000
    res = 512 if quick else 1024
    t0 = time.perf_counter()
    device = runtime.Device()
    device_s = time.perf_counter() - t0
    result: dict[str, Any] = {"device": device.name, "device_create_s": device_s,
                              "instance_s": device.timings["instance_s"], "quick": quick}
    with tempfile.TemporaryDirectory() as tmp:
        from runtime.container import write_scene

        terrain_path = Path(tmp) / "terrain.hscene"
        write_scene(terrain_path, _terrain_tables(groups, n), flags=0, input_hash=bytes(32))
        terrain = runtime.open(terrain_path, verify_checksums=False)
        lo, hi = terrain.instances["aabb_min"].min(0), terrain.instances["aabb_max"].max(0)
        rays = _down_rays(lo, hi, res)
        variants = {
            "fast_trace": {"fast_build": False, "compact": False},
            "fast_build": {"fast_build": True, "compact": False},
            # forced COMPACT copies: shows their cost where they save nothing (lavapipe)
            "compacted": {"fast_build": False, "compact": True, "compact_below": 2.0},
            "default": {},
            # the host writes device memory through a mapping: the build waits for the whole
            # upload, so its build time is the raw build rate the default's waves compare to
            "mapped": {"upload": "mapped"},
        }
        result["variants"] = {name: _load_and_trace(device, terrain, rays, **opts)
                              for name, opts in variants.items()}
        device.release_transient()
        result["variants"]["default_cold"] = _load_and_trace(device, terrain, rays)
        crc = runtime.open(terrain_path)
        result["variants"]["checksums"] = _load_and_trace(device, crc, rays)
        arrays = runtime.open(terrain_path, verify_checksums=False)
        for name in fmt.SECTION_ATTRIBUTES.values():
            if name != "metadata":  # replaced views: copied from the arrays, checked as copied
                setattr(arrays, name, np.array(getattr(arrays, name)))
        result["variants"]["arrays"] = _load_and_trace(device, arrays, rays)
        result["upload_modes"] = _upload_modes(device, {"file": terrain, "file_crc": crc,
                                                        "arrays": arrays})
        crc.close()
        arrays.close()
        small = _load_and_trace(device, terrain, rays, compact=True, scratch_budget=8 << 20)
        result["batched_8mib_scratch"] = {"batches": small["stats"]["batches"],
                                          "blas_mtris_per_s": small["blas_mtris_per_s"]}

        main_stats = result["variants"]["default"]["stats"]
        result["raw_dma_s"] = _raw_dma_s(device, main_stats["vertex_bytes"]
                                         + main_stats["index_bytes"])

        inst_path = Path(tmp) / "instances.hscene"
        write_scene(inst_path, _instanced_tables(instances), flags=0, input_hash=bytes(32))
        inst_scene = runtime.open(inst_path, verify_checksums=False)
        loads = []
        for _ in range(3):  # best of three: a shared machine's noise is upward
            gpu = device.load(inst_scene)
            loads.append(gpu.stats)
            gpu.close()
        best = min(loads, key=lambda st: st["times"]["total_s"])
        t = best["times"]
        result["tlas"] = {"instances": instances, "build_s": t["tlas_build_s"],
                          "host_patch_upload_s": t["instances_s"],
                          "table_copy_s": t["instances_copy_s"],
                          "tables_read_and_checked_s": t["validate_s"],
                          "load_total_s": t["total_s"],
                          "minstances_per_s": instances / max(t["tlas_build_s"], 1e-9) / 1e6,
                          "bytes": best["tlas_bytes"], "upload_mode": best["upload_mode"]}
        terrain.close()
        inst_scene.close()
        if not quick and not device.info.is_lavapipe:
            result["scale_64m"] = _scale(device, Path(tmp), 64 << 20)
    device.close()
    main = result["variants"]["default"]
    forced = result["variants"]["compacted"]
    raw_build_s = result["variants"]["mapped"]["stats"]["times"]["raw_build_s"]
    dma_plus_build = result["raw_dma_s"] + raw_build_s
    result["headline"] = {
        "device": result["device"],
        "triangles": main["stats"]["triangles"],
        "upload_gib_per_s": main["upload_gib_per_s"],
        "blas_mtris_per_s": main["blas_mtris_per_s"],
        "tlas_minstances_per_s": result["tlas"]["minstances_per_s"],
        "trace_mrays_per_s": main["trace_mrays_per_s"],
        "load_over_raw_build": main["load_over_raw_build"],
        "upload_mode": main["stats"]["upload_mode"],
        "raw_dma_ms": result["raw_dma_s"] * 1e3,
        "raw_dma_gib_per_s": (main["stats"]["vertex_bytes"] + main["stats"]["index_bytes"])
        / max(result["raw_dma_s"], 1e-9) / 2**30,
        "load_over_dma_plus_build": main["stats"]["times"]["total_s"] / dma_plus_build,
        "raw_build_ms_mapped_load": raw_build_s * 1e3,
        "build_waves": main["stats"]["build_waves"],
        "blas_mtris_per_s_mapped":
            result["variants"]["mapped"]["blas_mtris_per_s"],
        "tlas_1m_load_ms": result["tlas"]["load_total_s"] * 1e3,
        "load_over_raw_build_cold": result["variants"]["default_cold"]["load_over_raw_build"],
        "load_over_raw_build_checksums":
            result["variants"]["checksums"]["load_over_raw_build"],
        "load_over_raw_build_arrays": result["variants"]["arrays"]["load_over_raw_build"],
        "upload_source": main["upload_source"],
        "load_ms": main["stats"]["times"]["total_s"] * 1e3,
        "raw_build_ms": main["stats"]["times"]["raw_build_s"] * 1e3,
        "upload_modes_gib_per_s": {k: v["upload_gib_per_s"]
                                   for k, v in result["upload_modes"].items()},
        "compaction_saved_fraction": 1 - forced["stats"]["blas_bytes"]
        / forced["stats"]["blas_bytes_uncompacted"],
        "default_compaction_skipped": main["stats"]["compaction_skipped"],
        "load_over_raw_build_forced_compaction": forced["load_over_raw_build"],
    }
    (out_dir / "bench_runtime.json").write_text(json.dumps(result, indent=2, default=float))
    _chart(result, out_dir / "bench_runtime.png")
    return result["headline"]


def _chart(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["fast_trace", "fast_build", "compacted", "default"]
    loads = ["default", "default_cold", "checksums", "arrays"]
    v = result["variants"]
    panels = [
        ("BLAS build (ms)", names, [v[k]["stats"]["times"]["blas_build_s"] * 1e3
                                    for k in names]),
        ("compaction copy (ms)", names, [v[k]["stats"]["times"]["compaction_copy_s"] * 1e3
                                         for k in names]),
        ("trace (ms)", names, [v[k]["trace_gpu_s"] * 1e3 for k in names]),
        ("BLAS memory (MiB)", names, [v[k]["stats"]["blas_bytes"] / 2**20 for k in names]),
        ("device.load (ms)", loads, [v[k]["stats"]["times"]["total_s"] * 1e3 for k in loads]),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(17, 3.8))
    for ax, (title, labels, values) in zip(axes, panels, strict=True):
        ax.bar(labels, values, color=["#4c72b0", "#dd8452", "#55a868", "#8172b3"][:len(labels)])
        ax.set_title(title)
        ax.tick_params(axis="x", rotation=20)
        for i, val in enumerate(values):
            ax.text(i, val, f"{val:.1f}", ha="center", va="bottom", fontsize=8)
    tris = v[names[0]]["stats"]["triangles"]
    fig.suptitle(f"{result['device']}: {tris / 1e6:.2f}M triangles, "
                 f"{len(v) and v[names[0]]['stats']['blas_count']} BLAS")
    save_chart(fig, path)
