"""Hostile glTF documents for the amplification and JSON-value tests, and a bounded CLI run.

Each generator returns a small document (a dict, or raw text where JSON's own encoder cannot
write the case) that declares far more work than its size: zero-filled accessors (legal glTF: an
accessor without a bufferView is zeros), shared instancing accessors, strips and fans, many
primitives over one accessor, huge arrays of empty objects. `run_bounded` runs the CLI in a
child process under an address-space cap and a timeout, so that a blow-up fails the test
(MemoryError, exit 3, or a kill) instead of swapping the machine, and reports its peak memory.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
ADDRESS_SPACE_CAP = 1536 << 20  # the cap the tests run the CLI under: ~1.5 GB


def _zeros_accessor(count: int, type_: str = "VEC3", component: int = 5126) -> dict[str, Any]:
    return {"componentType": component, "count": count, "type": type_}


def _doc(accessors: list[dict], meshes: list[dict], nodes: list[dict],
         **extra: Any) -> dict[str, Any]:
    return {"asset": {"version": "2.0"}, "accessors": accessors, "meshes": meshes,
            "nodes": nodes, "scenes": [{"nodes": list(range(len(nodes)))}], "scene": 0,
            **extra}


def zero_filled_positions(count: int = 1 << 26) -> dict[str, Any]:
    """One primitive whose POSITION declares `count` zero vertices (no bufferView): ~340 bytes."""
    return _doc([_zeros_accessor(count)], [{"primitives": [{"attributes": {"POSITION": 0}}]}],
                [{"mesh": 0}])


def shared_instancing(nodes: int = 256, count: int = 1 << 18) -> dict[str, Any]:
    """`nodes` nodes sharing one zero-filled `count`-copy EXT_mesh_gpu_instancing accessor."""
    ext = {"EXT_mesh_gpu_instancing": {"attributes": {"TRANSLATION": 1}}}
    return _doc([_zeros_accessor(3), _zeros_accessor(count)],
                [{"primitives": [{"attributes": {"POSITION": 0}}]}],
                [{"mesh": 0, "extensions": ext} for _ in range(nodes)],
                extensionsUsed=["EXT_mesh_gpu_instancing"])


def many_primitives_one_accessor(primitives: int = 1000, count: int = 1 << 20
                                 ) -> dict[str, Any]:
    """`primitives` primitives reusing one `count`-vertex accessor: decoded once, cooked n times."""
    prims = [{"attributes": {"POSITION": 0}} for _ in range(primitives)]
    return _doc([_zeros_accessor(count)], [{"primitives": prims}], [{"mesh": 0}])


def expanding_indices(mode: int, count: int = 1 << 25, *, normals: bool = True,
                      normal_texture: bool = False) -> dict[str, Any]:
    """Three vertices and a zero-filled index accessor of `count` indices in `mode` (strips and
    fans: count - 2 triangles); without normals the cook unwelds to 3 corners per triangle."""
    accessors = [_zeros_accessor(3), _zeros_accessor(count, "SCALAR", 5125)]
    attrs = {"POSITION": 0}
    if normals:
        accessors.append(_zeros_accessor(3))
        attrs["NORMAL"] = 2
    prim: dict[str, Any] = {"attributes": attrs, "indices": 1, "mode": mode}
    extra: dict[str, Any] = {}
    if normal_texture:
        accessors.append(_zeros_accessor(3, "VEC2"))
        attrs["TEXCOORD_0"] = len(accessors) - 1
        prim["material"] = 0
        extra = {"materials": [{"normalTexture": {"index": 0}}], "textures": [{}]}
    return _doc(accessors, [{"primitives": [prim]}], [{"mesh": 0}], **extra)


def empty_objects_text(key: str, n: int) -> bytes:
    """A document whose top-level array `key` holds `n` empty objects, written directly (10^7
    dicts are what the test must not make)."""
    head = b'{"asset":{"version":"2.0"},"' + key.encode() + b'":['
    return head + b",".join([b"{}"] * n) + b"]}"


def write(path: Path, doc: dict[str, Any] | bytes) -> Path:
    path.write_bytes(doc if isinstance(doc, bytes) else json.dumps(doc).encode())
    return path


@dataclass(frozen=True)
class BoundedRun:
    returncode: int
    stdout: str
    stderr: str
    seconds: float
    peak_rss_bytes: int


_CHILD = """
import atexit, resource, sys
atexit.register(lambda: sys.stderr.write(
    "\\npeak_rss_kib=%d\\n" % resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))
from cooker.cli import main
sys.exit(main())
"""


def run_bounded(args: list[str], *, cap: int = ADDRESS_SPACE_CAP, timeout: float = 60.0,
                cwd: Path | None = None) -> BoundedRun:
    """`himalaya-cook ARGS` in a child under an RLIMIT_AS cap, with the child's peak RSS (it
    reports its own at exit; a child killed before that reports none and fails the test)."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))

    env = dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1",
               OMP_NUM_THREADS="1")
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, preexec_fn=limit, env=env,
                            cwd=cwd or REPO)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise AssertionError(f"himalaya-cook {args} ran past {timeout} s") from None
    text = err.decode("utf-8", "backslashreplace")
    peak = [int(line.split("=")[1]) for line in text.splitlines()
            if line.startswith("peak_rss_kib=")]
    assert peak, f"the child died without reporting its memory: rc {proc.returncode}\n{text}"
    text = "\n".join(line for line in text.splitlines() if not line.startswith("peak_rss_kib="))
    return BoundedRun(proc.returncode, out.decode("utf-8", "backslashreplace"), text.strip(),
                      time.perf_counter() - t0, peak[-1] * 1024)
