"""The batch build on a Dask cluster: `himalaya-cook build ... --scheduler tcp://HOST:PORT`.

Why Dask (`dask.distributed`) and not an engine of our own: a studio that has a render or
simulation farm usually runs one already, with its scheduler, its dashboard and its operators;
a build that is one more client of it costs them nothing new to deploy. The build stays the
same build: `cooker.build.run_jobs` probes the cache here, and `DaskExecutor` is only the
executor seam (`cooker.build`'s docstring): one task per asset, each `run_job(job, cache_dir)`.

Who writes what. Workers read the sources, and write the outputs and the cache entries
themselves, through paths every machine shares (a network file system mounted at the same
place on the client and on every worker); a task sends back only its `JobResult`. Why the
workers and not this client: an output is written once, by the process that cooked it, with
the same atomic write (`runtime.files`) as a local build, so the bytes are the local build's
bytes and a worker that dies mid-write leaves the previous file or none; sending each output
back would make this one client the funnel every byte of the build goes through twice, and
the cache entry would still have to be written somewhere both can see.

Failures. A task whose worker dies (a crash, the OOM killer, the nanny's memory limit) is run
again by the scheduler on another worker, up to its `allowed-failures` setting (Dask's
default: 3); past it the scheduler gives up on the task (`KilledWorker`). The scheduler cannot
tell the task that killed a worker from the others that were queued on it, so a task given up
on is run once more here, alone (no other task of this build on the cluster): only if it takes
its worker down again is it reported failed, `E_WORKER`, and every other asset completes.

A build never waits forever. The scheduler keeps a task whose workers are all gone waiting for
a new one; a farm whose workers were stopped, or whose nannies restart workers that die again
as they start (a memory limit below a fresh worker's size, a broken environment), would hold
the build there for good. So while no result arrives, the build looks at the scheduler's
workers every `LOOK_EVERY_S`; a worker counts as live when it has stayed up `STABLE_S` and is
running (or, paused, still executing a task). With no live worker for `WORKER_WAIT_S`, every
task not done is reported failed, `E_WORKER` ("no worker could run it"), and the build ends;
the given-up tasks are not run alone then (there is nothing to run them on).

Imported only when `--scheduler` is given (the CLI's start-up does not pay for dask).
"""

from __future__ import annotations

import os
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from .build import E_INTERNAL, E_WORKER, Job, JobResult, run_job, worker_died_result

EXTRA = "cluster"
"""The optional dependency group that installs dask.distributed: `pip install
'himalaya-cooker[cluster]'`."""
CONNECT_TIMEOUT_S = 30.0
"""How long the client waits to reach the scheduler before the build is a usage error."""
WORKER_WAIT_S = 60.0
"""How long a build waits for a first worker to join a scheduler that has none, and, mid-build,
how long it goes on with no live worker before the tasks not done are failed."""
STABLE_S = 5.0
"""How long a worker must have stayed up to count as live (at most half `WORKER_WAIT_S`): a
nanny that restarts a worker dying as it starts shows a worker now and then, never a live one."""
LOOK_EVERY_S = 1.0
"""How often a build with no result arriving asks the scheduler for its workers."""
POLL_S = 0.05
"""How long the build sleeps between looks for finished tasks (results that arrive meanwhile
are taken together: the poll costs latency, not throughput)."""


class ClusterError(Exception):
    """The cluster cannot run this build as asked: dask missing, no scheduler at the address,
    no worker, or workers that do not see the build's paths or run another cooker. A usage
    error (exit 2): nothing was cooked."""


def connect(address: str, timeout: float | None = None) -> Any:
    """A `distributed.Client` of the scheduler at `address` (tcp://HOST:PORT); `timeout`
    defaults to `CONNECT_TIMEOUT_S`."""
    try:
        from distributed import Client
    except ImportError:
        raise ClusterError(f"--scheduler needs dask.distributed, which is not installed: pip "
                           f"install 'himalaya-cooker[{EXTRA}]'") from None
    try:
        return Client(address, timeout=timeout or CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"cannot reach a Dask scheduler at {address}: {exc}") from None


def worker_view(source: str, folders: Sequence[str]) -> dict[str, Any]:
    """What a worker sees of the build (run on each worker by `DaskExecutor.check`): its
    cooker's identity, the first source's size and modification time, and which of `folders`
    it cannot write into."""
    from .cache import cooker_identity

    try:
        st = os.stat(source)
        seen: tuple[int, int] | None = (st.st_size, st.st_mtime_ns)
    except OSError:
        seen = None
    blocked = [f for f in folders if not (os.path.isdir(f) and os.access(f, os.W_OK | os.X_OK))]
    return {"identity": cooker_identity(), "source": seen, "blocked": blocked}


def _nearest_folder(path: str) -> str:
    """The nearest existing folder at or above `path` (the part a worker must be able to
    write into: the cook makes the rest)."""
    p = Path(path)
    while not p.is_dir() and p != p.parent:
        p = p.parent
    return str(p)


class DaskExecutor:
    """Runs each job as one Dask task on the cluster of `client` (the executor seam)."""

    def __init__(self, client: Any) -> None:
        self.client = client
        self.token = uuid.uuid4().hex[:12]
        """Names this build's tasks (`himalaya-cook-TOKEN-I`): two builds never share a key."""
        self.checked = False
        self.rerun_alone: list[int] = []
        """The jobs the scheduler gave up on that ran again alone (the indices `results` got)."""
        self.stalled = False
        """Whether the cluster went `WORKER_WAIT_S` without a live worker (`_Liveness`)."""

    def key(self, index: int, suffix: str = "") -> str:
        """The task key of job `index` of this build (what the dashboard and worker logs show);
        `suffix` "-alone" for its run alone."""
        return f"himalaya-cook-{self.token}-{index}{suffix}"

    def check(self, jobs: Sequence[Job], cache_dir: str | None) -> None:
        """Refuse (ClusterError) a cluster whose workers would fail every asset the same way:
        none joined, another cooker, or the build's files not where this client sees them."""
        from .cache import cooker_identity

        if not jobs or self.checked:
            return
        try:
            self.client.wait_for_workers(1, timeout=WORKER_WAIT_S)
        except TimeoutError:
            raise ClusterError(f"no worker joined the scheduler within {WORKER_WAIT_S:.0f} s "
                               "(start some: dask worker tcp://HOST:PORT)") from None
        source = jobs[0].source
        st = os.stat(source)
        folders = sorted({_nearest_folder(os.path.dirname(jobs[0].output))}
                         | ({_nearest_folder(cache_dir)} if cache_dir is not None else set()))
        views = self.client.run(worker_view, source, folders)
        problems = []
        for worker, view in sorted(views.items()):
            if view["identity"] != cooker_identity():
                problems.append(f"{worker} runs another cooker (a different version or code): "
                                "install the same one on every worker")
            elif view["source"] != (st.st_size, st.st_mtime_ns):
                problems.append(f"{worker} does not see {source} as this client does: the "
                                "sources must be on storage every worker mounts at the same path")
            elif view["blocked"]:
                problems.append(f"{worker} cannot write into {', '.join(view['blocked'])}: the "
                                "output folder and the cache must be shared and writable")
        if problems:
            raise ClusterError("the cluster cannot run this build:\n  " + "\n  ".join(problems))
        self.checked = True

    def results(self, jobs: Sequence[Job], cache_dir: str | None
                ) -> Iterator[tuple[int, JobResult]]:
        self.check(jobs, cache_dir)
        given_up: list[int] = []
        yield from self._run(range(len(jobs)), jobs, cache_dir, given_up, "")
        self.rerun_alone = [] if self.stalled else given_up
        for i in given_up:  # alone: a death now is the asset's, not a neighbour's
            if self.stalled:
                yield i, _no_worker(jobs[i])
                continue
            lost: list[int] = []
            yield from self._run([i], jobs, cache_dir, lost, "-alone")
            if lost:
                yield i, worker_died_result(jobs[i], self._detail())

    def _detail(self) -> str:
        try:
            deaths = int(self.client.run_on_scheduler(_allowed_failures)) + 1
        except Exception:  # a scheduler that cannot run our function (no cooker installed there)
            return "workers died running it, and again when it ran alone"
        return (f"{deaths} workers died running it (the scheduler's allowed-failures is "
                f"{deaths - 1}), and {deaths} more when it ran alone")

    def _run(self, indices: Sequence[int], jobs: Sequence[Job], cache_dir: str | None,
             lost: list[int], suffix: str) -> Iterator[tuple[int, JobResult]]:
        """One task per job of `indices` (keys end in `suffix`: a rerun is a new task); the
        jobs whose tasks the scheduler gave up on go to `lost`, the others are yielded (failed,
        `E_WORKER`, once the cluster has stalled: `_Liveness`)."""
        from asyncio import CancelledError as TaskCancelled
        from concurrent.futures import CancelledError as FutureCancelled

        from distributed import KilledWorker, as_completed

        if self.stalled:
            yield from ((i, _no_worker(jobs[i])) for i in indices)
            return
        keys = [self.key(i, suffix) for i in indices]
        futures = self.client.map(run_job, [jobs[i] for i in indices], cache_dir=cache_dir,
                                  key=keys, pure=False)
        where = {f.key: i for f, i in zip(futures, indices, strict=True)}
        pending = set(futures)
        done = as_completed(futures, loop=self.client.loop)
        liveness = _Liveness(self.client)
        try:
            while not done.is_empty():
                batch = done.next_batch(block=False)
                if not batch:
                    if liveness.stalled():
                        self.stalled = True
                        break
                    time.sleep(POLL_S)
                    continue
                liveness.progress()
                for fut in batch:
                    pending.discard(fut)
                    i = where[fut.key]
                    exc = None if fut.status == "finished" else _exception(fut)
                    if exc is None:
                        # Finished, also where the status said otherwise as we looked: a key
                        # lost with a dying worker is computed again and may land meanwhile.
                        result = fut.result()
                    else:
                        lost_with_cluster = (KilledWorker, TaskCancelled, FutureCancelled, OSError)
                        if isinstance(exc, lost_with_cluster):
                            # The cluster, not the asset: its worker died, or the result was
                            # lost with a worker or a connection. It runs again (alone, if the
                            # scheduler gave up on it), never reported as the asset's error.
                            lost.append(i)
                            continue
                        result = _not_run(jobs[i], exc)
                    fut.release()
                    yield i, result
            stuck = sorted(where[f.key] for f in pending)
            if stuck:
                self.client.cancel(list(pending))
                pending.clear()
                yield from ((i, _no_worker(jobs[i])) for i in stuck)
        finally:
            if pending:  # closed early (fail-fast): what has not started never starts
                self.client.cancel(list(pending))
        lost.sort()


class _Liveness:
    """Whether a build's cluster can still make progress (the module docstring, "never waits
    forever"): the time since a result arrived or a live worker was seen."""

    def __init__(self, client: Any) -> None:
        self.client = client
        self.wait_s = WORKER_WAIT_S
        self.stable_s = min(STABLE_S, WORKER_WAIT_S / 2)
        self.first_seen: dict[str, float] = {}
        self.last_live = self.last_look = time.monotonic()

    def progress(self) -> None:
        """A result arrived: the cluster is working."""
        self.last_live = time.monotonic()

    def stalled(self) -> bool:
        """True once no live worker has been seen for `WORKER_WAIT_S` (asks the scheduler at
        most every `LOOK_EVERY_S`)."""
        now = time.monotonic()
        if now - self.last_look >= LOOK_EVERY_S:
            self.last_look = now
            workers = _workers(self.client)
            self.first_seen = {a: self.first_seen.get(a, now) for a in workers}
            if any(working and now - self.first_seen[a] >= self.stable_s
                   for a, working in workers.items()):
                self.last_live = now
        return now - self.last_live > self.wait_s


def _workers(client: Any) -> dict[str, bool]:
    """The scheduler's workers, each with whether it can run a task now (running, or paused
    while it executes one); none when the scheduler cannot be asked."""
    try:
        info = client.scheduler_info(n_workers=-1)["workers"]
    except (OSError, TimeoutError):
        return {}
    return {address: w.get("status") == "running"
            or w.get("metrics", {}).get("task_counts", {}).get("executing", 0) > 0
            for address, w in info.items()}


def _no_worker(job: Job) -> JobResult:
    """A job left undone when the cluster had no live worker for `WORKER_WAIT_S`."""
    return JobResult(job.name, job.source, job.output, "failed", code=E_WORKER,
                     message=f"no worker could run {job.source}: the scheduler had no live "
                             f"worker for {WORKER_WAIT_S:g} s (workers stopped or died and "
                             "none replaced them, or they kept dying as they started)")


def _allowed_failures(dask_scheduler: Any = None) -> int:
    """The scheduler's `allowed-failures` (run on the scheduler, for the failure message)."""
    return int(getattr(dask_scheduler, "allowed_failures", 3))


def _exception(fut: Any) -> BaseException | None:
    """The error of a task that did not finish: its exception, or why it was cancelled (the
    scheduler lost it: a dropped connection, a restart); None where it finished after all."""
    from asyncio import CancelledError

    try:
        return fut.exception()  # type: ignore[no-any-return]
    except (Exception, CancelledError) as exc:
        return exc


def _not_run(job: Job, exc: BaseException) -> JobResult:
    """A task that raised outside `run_job` (which never raises): the job could not reach its
    worker or its result could not come back (a pickling or deserialization error)."""
    return JobResult(job.name, job.source, job.output, "error", code=E_INTERNAL,
                     message=f"the cluster could not run {job.source}: "
                             f"{type(exc).__name__}: {exc}")


__all__ = ["EXTRA", "ClusterError", "DaskExecutor", "connect", "worker_view"]
