"""`himalaya-cook build --scheduler`: the same build on a Dask cluster (`cooker.cluster`).

One `LocalCluster` of 2 worker processes serves the module (its start costs seconds). Its
workers may use `WORKER_MEMORY` each: the nanny kills a worker past 95% of it, as a farm's
memory limit (or the OOM killer) would, which is how a real asset kills its worker every time
here: one whose cook needs more memory than that. No test hook runs in the product: workers
are killed from the test's side, by pid, while they cook.

Every build here runs under `_within(BUILD_TIMEOUT_S, ...)`: a regression that makes a build
wait forever fails its test (with every thread's stack) instead of hanging the suite, and each
test starts only once both workers are up again (`cluster`).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from cooker.build import E_WORKER, discover, run_jobs
from cooker.cli import main
from tests.support.builds import asset_tree, tree_bytes, without_times
from tests.support.gltf import write_gltf, write_quad
from tests.support.paths import CORPUS_DIR

distributed = pytest.importorskip("distributed")
from cooker.cluster import DaskExecutor, worker_view  # noqa: E402  (needs distributed)

WORKER_MEMORY = 400 << 20
"""Each worker's memory limit (the nanny kills at 95%, 380 MiB). A worker that has cooked small
assets holds ~80 MiB, ~140 MiB at its peak cooking `SLOW_GRID`; with numba loaded (by an asset
that needed MikkTSpace tangents or meshopt, and then by every large array: `cooker.group_rows`)
~170 MiB, ~270 MiB cooking `SLOW_GRID`. A worker that cooks `HUGE_VERTICES` passes 450 MiB within
a second or two and peaks past 1 GiB."""
SLOW_GRID = 350
"""A quad grid of 2 * 350^2 triangles: cooks in about a second, long enough to be killed."""
HUGE_VERTICES = 7_000_000
"""A POSITION accessor this long (no buffer view: zeros, legal glTF) is within the cook's own
memory budget (its estimate passes the default 4 GiB from ~8.5 M), far past the worker's limit."""
WORKER_CONFIG = {"distributed.worker.memory.pause": False,
                 "distributed.worker.memory.spill": False,
                 "distributed.worker.memory.target": False}
"""The workers' memory settings, passed to the nannies in dotted form so that every worker they
restart gets them too (settings nested under "distributed" are not carried past the first)."""
BUILD_TIMEOUT_S = 180.0
"""The most a build of this module may take (each takes seconds, ~20 s at worst on a loaded
machine); past it the test fails instead of hanging."""
CORPUS_FILES = ("Box/Box.gltf", "BoxInterleaved/BoxInterleaved.gltf",
                "BoxTextured_Binary/BoxTextured.glb", "BoxVertexColors/BoxVertexColors.gltf")


def _local_cluster(n_workers: int, memory_limit: int) -> Any:
    """A `LocalCluster` of `n_workers` processes of one thread; no dashboard, and the
    scheduler's HTTP server on a free port (not 8787, which another cluster may hold)."""
    import dask

    with dask.config.set({"distributed.worker.memory.terminate": 0.95}):  # read by the nannies
        return distributed.LocalCluster(
            n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}, memory_limit=memory_limit,
            silence_logs=50, config=WORKER_CONFIG)


@pytest.fixture(scope="module")
def module_cluster() -> Iterator[tuple[Any, Any]]:
    lc = _local_cluster(2, WORKER_MEMORY)
    client = distributed.Client(lc, set_as_default=False)
    try:
        yield lc, client
    finally:
        client.close()
        lc.close()


@pytest.fixture
def cluster(module_cluster: tuple[Any, Any]) -> tuple[Any, Any]:
    """The module's cluster once both its workers are up and running (a worker killed by the
    test before may still be restarting)."""
    client = module_cluster[1]
    client.wait_for_workers(2, timeout=60)
    deadline = time.monotonic() + 60
    while not all(w["status"] == "running" for w in client.scheduler_info()["workers"].values()):
        assert time.monotonic() < deadline, "the test cluster's workers did not come back"
        time.sleep(0.05)
    pause = client.run(lambda dask_worker: dask_worker.memory_manager.memory_pause_fraction)
    assert set(pause.values()) == {False}  # restarted workers too (`WORKER_CONFIG`)
    return module_cluster


def _within(seconds: float, fn: Callable[..., Any], *args: Any) -> Any:
    """`fn(*args)` in a thread; fails the test, with every thread's stack, past `seconds`."""
    out: list[Any] = []
    errors: list[BaseException] = []

    def target() -> None:
        try:
            out.append(fn(*args))
        except BaseException as exc:  # re-raised in the test's thread
            errors.append(exc)

    thread = threading.Thread(target=target, daemon=True, name="build-under-test")
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        frames = sys._current_frames()
        stacks = "\n".join(f"--- {t.name}\n" + "".join(traceback.format_stack(frames[t.ident]))
                           for t in threading.enumerate() if t.ident in frames)
        pytest.fail(f"the build did not end within {seconds:g} s:\n{stacks}")
    if errors:
        raise errors[0]
    return out[0]


@pytest.fixture
def allowed_failures(cluster: tuple[Any, Any]) -> Iterator[Any]:
    """Sets the scheduler's allowed-failures for one test (Dask's default is 3)."""
    scheduler = cluster[0].scheduler
    before = scheduler.allowed_failures

    def set_to(n: int) -> None:
        scheduler.allowed_failures = n

    yield set_to
    scheduler.allowed_failures = before


def _cook(args: list[str]) -> int:
    """`himalaya-cook ARGS`' exit code, the run bounded by `BUILD_TIMEOUT_S`."""
    return int(_within(BUILD_TIMEOUT_S, main, args))


def _sources(root: Path) -> Path:
    """Synthetic assets in nested folders plus a few corpus files (when the corpus is there)."""
    asset_tree(root, 4)
    for rel in CORPUS_FILES:
        folder = CORPUS_DIR / rel.split("/")[0]
        if folder.is_dir():
            shutil.copytree(folder, root / "corpus" / folder.name)
    return root


def _huge(folder: Path) -> Path:
    g = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
         "nodes": [{"mesh": 0}], "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
         "accessors": [{"componentType": 5126, "count": HUGE_VERTICES, "type": "VEC3",
                        "min": [0, 0, 0], "max": [0, 0, 0]}]}
    return write_gltf(folder, g, b"", "huge.gltf")


def _report(path: Path) -> dict[str, Any]:
    return without_times(json.loads(path.read_text(encoding="utf-8")))


def _no_partial_files(out: Path) -> None:
    leftovers = [p for p in out.rglob("*") if p.is_file() and p.suffix != ".hscene"
                 or p.name.startswith(".")]
    assert leftovers == []


def test_a_cluster_build_writes_the_bytes_and_report_of_a_local_jobs_1_build(
        tmp_path: Path, cluster: tuple[Any, Any]) -> None:
    src = _sources(tmp_path / "src")
    (src / "broken.gltf").write_text("{", encoding="utf-8")  # a failure is reported alike
    address = cluster[0].scheduler_address
    for name, where in (("local", ["-j", "1"]), ("dask", ["--scheduler", address])):
        rc = _cook(["build", str(src), "--out-dir", str(tmp_path / name), "-q", "--no-cache",
                    "--report", str(tmp_path / f"{name}.json"), *where])
        assert rc == 1  # broken.gltf
    local, dask_ = tree_bytes(tmp_path / "local"), tree_bytes(tmp_path / "dask")
    assert dask_ == local and len(local) >= 4
    assert _report(tmp_path / "dask.json") == _report(tmp_path / "local.json")
    assert _report(tmp_path / "dask.json")["summary"]["failed"] == 1


def test_a_cluster_build_shares_the_cache_with_local_builds(
        tmp_path: Path, cluster: tuple[Any, Any]) -> None:
    src = tmp_path / "src"
    asset_tree(src, 3)
    cache = tmp_path / "cache"
    address = cluster[0].scheduler_address
    assert _cook(["build", str(src), "--out-dir", str(tmp_path / "a"), "-q", "--cache-dir",
                  str(cache), "--scheduler", address, "--report", str(tmp_path / "a.json")]) == 0
    assert main(["build", str(src), "--out-dir", str(tmp_path / "b"), "-q", "--cache-dir",
                 str(cache), "-j", "1", "--report", str(tmp_path / "b.json")]) == 0
    assert [a["cache"] for a in _report(tmp_path / "a.json")["assets"]] == ["miss"] * 3
    assert [a["cache"] for a in _report(tmp_path / "b.json")["assets"]] == ["hit"] * 3
    assert tree_bytes(tmp_path / "a") == tree_bytes(tmp_path / "b")


def _kill_when_cooking(client: Any, key: str, killed: list[int], stop: threading.Event) -> None:
    """SIGKILL the worker process that is executing task `key` (as a crash would)."""
    while not stop.is_set():
        running = client.run(lambda dask_worker: (
            os.getpid(), [str(ts.key) for ts in dask_worker.state.executing]))
        for pid, keys in running.values():
            if key in keys:
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
        time.sleep(0.02)


def test_a_worker_killed_mid_build_has_its_task_rerun_and_no_partial_output(
        tmp_path: Path, cluster: tuple[Any, Any], allowed_failures: Any) -> None:
    allowed_failures(2)
    client = cluster[1]
    src = tmp_path / "src"
    asset_tree(src, 4)
    write_quad(src / "slow", name="slow.gltf", n=SLOW_GRID)
    jobs = discover([src], tmp_path / "dask")
    expected = run_jobs(discover([src], tmp_path / "local"), _local(), None)
    executor = DaskExecutor(client)
    slow = next(i for i, j in enumerate(jobs) if j.name == "slow/slow.gltf")
    killed: list[int] = []
    stop = threading.Event()
    killer = threading.Thread(target=_kill_when_cooking,
                              args=(client, executor.key(slow), killed, stop))
    killer.start()
    try:
        results = _within(BUILD_TIMEOUT_S, run_jobs, jobs, executor, None)
    finally:
        stop.set()
        killer.join()
    assert len(killed) == 1  # the worker died while it cooked the slow asset
    assert killed[0] not in client.run(os.getpid).values()  # and the nanny replaced it
    assert [(r.status, r.code) for r in results] == [("ok", None)] * 5, \
        [r.message for r in results]
    assert executor.rerun_alone == []  # the scheduler's own retry ran it again
    assert tree_bytes(tmp_path / "dask") == tree_bytes(tmp_path / "local")
    assert [r.output_bytes for r in results] == [r.output_bytes for r in expected]
    _no_partial_files(tmp_path / "dask")


def _local() -> Any:
    from cooker.build import LocalExecutor

    return LocalExecutor(1)


def test_an_asset_that_kills_its_worker_every_time_fails_after_the_retries_alone(
        tmp_path: Path, cluster: tuple[Any, Any], allowed_failures: Any,
        capsys: pytest.CaptureFixture[str]) -> None:
    allowed_failures(1)
    src = tmp_path / "src"
    asset_tree(src, 4)
    _huge(src / "huge")
    rc = _cook(["build", str(src), "--out-dir", str(tmp_path / "dask"), "--no-cache",
                "--scheduler", cluster[0].scheduler_address, "--report",
                str(tmp_path / "dask.json")])
    assert rc == 1
    assert "FAILED E_WORKER huge/huge.gltf" in capsys.readouterr().err
    report = _report(tmp_path / "dask.json")
    by_name = {a["asset"]: (a["status"], a["code"]) for a in report["assets"]}
    assert by_name.pop("huge/huge.gltf") == ("failed", E_WORKER)
    assert set(by_name.values()) == {("ok", None)} and len(by_name) == 4
    assert not (tmp_path / "dask" / "huge").exists()
    _no_partial_files(tmp_path / "dask")
    others = [j for j in discover([src], tmp_path / "local") if j.name != "huge/huge.gltf"]
    run_jobs(others, _local(), None)
    assert tree_bytes(tmp_path / "dask") == tree_bytes(tmp_path / "local")


def _stop_workers(lc: Any) -> None:
    """Stop the cluster's workers for good (a farm's workers shut down)."""
    lc.scale(0)


def _storm(lc: Any) -> None:
    """Make the nanny kill each worker it starts as it starts (its memory limit below a fresh
    worker's size), restarting it again and again."""
    for nanny in lc.workers.values():
        nanny.memory_manager.memory_limit = 16 << 20


@pytest.mark.parametrize("break_cluster", [_stop_workers, _storm],
                         ids=["workers-stopped", "restart-storm"])
def test_a_build_left_without_a_live_worker_fails_the_rest_with_e_worker_and_ends(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        break_cluster: Callable[[Any], None]) -> None:
    import cooker.cluster

    monkeypatch.setattr(cooker.cluster, "WORKER_WAIT_S", 2.0)
    src = tmp_path / "src"
    asset_tree(src, 3)
    jobs = discover([src], tmp_path / "out")
    lc = _local_cluster(1, WORKER_MEMORY)
    client = distributed.Client(lc, set_as_default=False)
    try:
        executor = DaskExecutor(client)
        executor.check(jobs, None)  # a healthy cluster when the build starts
        break_cluster(lc)
        deadline = time.monotonic() + 60
        while client.scheduler_info()["workers"]:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        t0 = time.monotonic()
        results = _within(BUILD_TIMEOUT_S, run_jobs, jobs, executor, None)
        seconds = time.monotonic() - t0
    finally:
        client.close()
        lc.close()
    assert [(r.status, r.code) for r in results] == [("failed", E_WORKER)] * 3
    assert all(r.message is not None and r.message.startswith(f"no worker could run {r.source}")
               for r in results)
    assert executor.stalled and executor.rerun_alone == []
    assert 2.0 <= seconds < 2.0 + 30
    assert not (tmp_path / "out").exists()


def test_without_the_cluster_extra_scheduler_is_a_usage_error_naming_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    write_quad(tmp_path / "src")
    monkeypatch.setitem(__import__("sys").modules, "distributed", None)  # import fails
    rc = main(["build", str(tmp_path / "src"), "--out-dir", str(tmp_path / "out"),
               "--scheduler", "tcp://127.0.0.1:8786"])
    assert rc == 2
    assert "himalaya-cooker[cluster]" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_an_unreachable_scheduler_or_mixed_options_are_usage_errors(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    import cooker.cluster

    write_quad(tmp_path / "src")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(cooker.cluster, "CONNECT_TIMEOUT_S", 0.5)
    args = ["build", str(tmp_path / "src"), "--out-dir", str(tmp_path / "out")]
    assert main([*args, "--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
    assert "cannot reach a Dask scheduler" in capsys.readouterr().err
    assert main([*args, "--scheduler", f"tcp://127.0.0.1:{port}", "-j", "2"]) == 2
    assert main([*args, "--scheduler", f"tcp://127.0.0.1:{port}", "--ninja",
                 str(tmp_path / "b.ninja")]) == 2
    assert not (tmp_path / "out").exists()


def test_a_worker_reports_what_it_cannot_see_or_write(tmp_path: Path) -> None:
    write_quad(tmp_path / "src")
    view = worker_view(str(tmp_path / "src" / "quad.gltf"), [str(tmp_path)])
    st = (tmp_path / "src" / "quad.gltf").stat()
    assert view["source"] == (st.st_size, st.st_mtime_ns) and view["blocked"] == []
    missing = worker_view(str(tmp_path / "elsewhere.gltf"), [str(tmp_path / "not-mounted")])
    assert missing["source"] is None and missing["blocked"] == [str(tmp_path / "not-mounted")]
