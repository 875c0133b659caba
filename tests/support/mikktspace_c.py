"""The reference MikkTSpace in C (../shared/peers/mikktspace-c), built and run as a peer.

Why: the tests check the compiled kernels corner by corner against the reference on meshes
built to break them, and the benchmark times the reference on the very corners it times ours
on. The C sources stay in the shared folder (never copied here); `build` compiles them with the
system compiler (``cc -O2``) into a folder of the caller's, and returns None when the sources or
a compiler are absent (the caller skips). `run` writes the harness's input file (int32 T, then
float32 positions, normals, uvs of unwelded corners), runs it and returns its tangents in
glTF's sign convention (the harness writes the raw MikkTSpace sign; glTF's is its negation)
with the seconds the harness measured around `genTangSpaceDefault` alone.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from tests.support.paths import SHARED_DIR

SOURCE_DIR = SHARED_DIR / "peers" / "mikktspace-c"


def build(out_dir: Path) -> Path | None:
    """Path of the compiled harness in out_dir (built if missing), or None if it cannot be."""
    exe = Path(out_dir) / "mikktspace-harness"
    if exe.is_file():
        return exe
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    sources = [SOURCE_DIR / "harness.c", SOURCE_DIR / "mikktspace.c"]
    if cc is None or not all(s.is_file() for s in sources):
        return None
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    try:
        subprocess.run([cc, "-O2", "-o", str(exe), *map(str, sources), f"-I{SOURCE_DIR}", "-lm"],
                       check=True, capture_output=True, timeout=120)
    except (subprocess.SubprocessError, OSError):
        return None
    return exe


def run(exe: Path, positions: np.ndarray, normals: np.ndarray,
        uvs: np.ndarray) -> tuple[np.ndarray, float]:
    """((C, 4) float32 reference tangents, glTF sign; seconds of genTangSpaceDefault)."""
    p = np.ascontiguousarray(positions, dtype=np.float32).reshape(-1, 3)
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.bin", Path(tmp) / "out.bin"
        with open(src, "wb") as f:
            np.int32(p.shape[0] // 3).tofile(f)
            for a, k in ((p, 3), (normals, 3), (uvs, 2)):
                np.ascontiguousarray(a, dtype=np.float32).reshape(-1, k).tofile(f)
        out = subprocess.run([str(exe), str(src), str(dst)], check=True, capture_output=True,
                             text=True, timeout=600).stdout
        t = np.fromfile(dst, dtype=np.float32).reshape(-1, 4).copy()
    t[:, 3] = -t[:, 3]
    return t, float(out.split()[2])
