"""Peak resident memory of a command, measured in a child process.

Why a wrapper process: `resource.getrusage(RUSAGE_CHILDREN).ru_maxrss` is the largest peak of
every child a process has waited for, so each measurement runs in a fresh wrapper whose only
child is the command: the number is that command's peak and nothing else's.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

_WRAPPER = ("import json, resource, subprocess, sys, time; t = time.perf_counter(); "
            "r = subprocess.run(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.PIPE); "
            "s = time.perf_counter() - t; sys.stdout.buffer.write(r.stdout); "
            "sys.stderr.buffer.write(r.stderr); "
            "print(json.dumps({'rc': r.returncode, 'seconds': s, 'maxrss_kib': "
            "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}), file=sys.stderr)")

COOK_PROBE = r"""
import json, resource, sys, time
from contextlib import contextmanager
import cooker.cook as cm
from cooker.gltf_io import Limits
from cooker.vertices import VertexOptions

stages = {}
plain = cm._Timer.stage

@contextmanager
def stage(self, name):
    with plain(self, name):
        yield
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    stages[name] = max(stages.get(name, 0), peak)

cm._Timer.stage = stage
source, output, tangents, method = sys.argv[1:5]
options = cm.CookOptions(vertex=VertexOptions(tangents=tangents, tangent_method=method),
                         limits=Limits(max_memory=1 << 40))
data, report = cm.cook(source, output, options)
print(json.dumps({"file_bytes": len(data), "seconds": report.timings, "peak_bytes": stages}))
"""
"""A cook of argv[1] to argv[2] with --tangents argv[3] and --tangent-method argv[4]: prints its
per-stage seconds, the
process's peak resident bytes at the end of each stage and the file's size, as JSON."""


@dataclass(frozen=True)
class ChildRun:
    returncode: int
    seconds: float
    peak_bytes: int
    stdout: str
    stderr: str


def run_measured(cmd: Sequence[str], cwd: Path | None = None, timeout: float | None = None
                 ) -> ChildRun:
    """Run `cmd` in a fresh wrapper; its exit status, wall seconds and peak resident bytes."""
    r = subprocess.run([sys.executable, "-c", _WRAPPER, *cmd], capture_output=True, text=True,
                       cwd=cwd, timeout=timeout)
    *err, last = r.stderr.rstrip("\n").split("\n")
    stats = json.loads(last)
    return ChildRun(stats["rc"], stats["seconds"], stats["maxrss_kib"] * 1024, r.stdout,
                    "\n".join(err))


def cook_measured(source: Path, output: Path, tangents: str = "always",
                  cwd: Path | None = None, timeout: float | None = None,
                  method: str = "mikktspace") -> tuple[ChildRun, dict]:
    """`COOK_PROBE` of `source` in a child: the run and the probe's JSON report."""
    run = run_measured([sys.executable, "-c", COOK_PROBE, str(source), str(output), tangents,
                        method], cwd=cwd, timeout=timeout)
    if run.returncode != 0:
        raise RuntimeError(f"the measured cook failed: {run.stderr[-2000:]}")
    return run, json.loads(run.stdout.strip().splitlines()[-1])
