"""SPIR-V of the ray tracing shaders: which file serves a stage, and how one is made.

The GLSL ships inside the package (`runtime/shaders/`), so an installed runtime has it. Its
SPIR-V is named ``{stage}.{digest}.spv``, the digest a SHA-256 of glslang's arguments and of every
stage and include, so an edited shader is never served stale and a stale file is never chosen.
A stage's SPIR-V is looked up, first hit wins, in:

1. ``$HIMALAYA_SPV_DIR`` (SPIR-V compiled elsewhere, for a machine without glslang);
2. ``runtime/spv/``: what a wheel carries when glslangValidator was on PATH as it was built
   (`setup.py`'s build step calls `compile_all` on the sources it packs);
3. ``build/spv`` of a source checkout;
4. the user cache, ``$XDG_CACHE_HOME/himalaya/spv`` (``~/.cache`` when unset).

When none holds it, glslangValidator compiles every stage into the first of those a program may
write (``$HIMALAYA_SPV_DIR``, else ``build/spv`` in a checkout, else the user cache), so glslang is
needed only where shaders are edited. Without it, `ShaderBuildError` says so with a code and the
fixes, never a traceback from the middle of a build.

Standard library only (the one atomic-write helper aside): `setup.py` imports this module while a
wheel is built, where numpy and the Vulkan binding may be absent.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .files import write_atomic

PACKAGE_DIR = Path(__file__).resolve().parent
SHADER_DIR = PACKAGE_DIR / "shaders"
PACKAGED_SPV_DIR = PACKAGE_DIR / "spv"
"""Filled only in a built wheel; a checkout compiles into build/spv instead."""
TRACE_STAGES = ("trace.rgen", "trace.rmiss", "trace.rchit")
"""The ray tracing pipeline's stages, in its stage order."""
PATCH_STAGE = "patch_tlas.comp"
"""The compute shader that patches BLAS addresses into TLAS instances on the device."""
STAGES = (*TRACE_STAGES, PATCH_STAGE)
INCLUDES = ("common.glsl", "hscene.glsl")
"""Every file a stage `#include`s (hscene.glsl is generated from `runtime.format`): all of them
are hashed into the SPIR-V name, so an edit to any include recompiles."""
GLSLANG_ARGS = ("--target-env", "vulkan1.2")
GLSLANG = "glslangValidator"
ENV_SPV_DIR = "HIMALAYA_SPV_DIR"

NO_SPIRV = "E_SHADER_NO_SPIRV"
COMPILE = "E_SHADER_COMPILE"
SOURCES = "E_SHADER_SOURCES"


class ShaderBuildError(RuntimeError):
    """No usable SPIR-V for the shaders: a stable `code` (E_SHADER_*) and the fix, in words.

    A property of the installation, not a bug: the command line exits 1 with the message."""

    def __init__(self, reason: str, code: str) -> None:
        self.reason = reason
        self.code = code
        super().__init__(f"{reason} [{code}]")


def source_tree_root() -> Path | None:
    """The checkout this package runs from, or None when it is installed (no pyproject.toml
    beside the package)."""
    root = PACKAGE_DIR.parent
    return root if (root / "pyproject.toml").is_file() else None


def user_cache_dir() -> Path:
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "himalaya" / "spv"


def spirv_dir() -> Path:
    """Where SPIR-V is compiled to when no folder holds it: $HIMALAYA_SPV_DIR, else build/spv of
    a checkout, else the user cache."""
    env = os.environ.get(ENV_SPV_DIR)
    if env:
        return Path(env)
    root = source_tree_root()
    return root / "build" / "spv" if root is not None else user_cache_dir()


def search_dirs() -> list[Path]:
    """The folders a stage's SPIR-V is looked up in, in order (see the module docstring)."""
    dirs = []
    env = os.environ.get(ENV_SPV_DIR)
    if env:
        dirs.append(Path(env))
    dirs.append(PACKAGED_SPV_DIR)
    root = source_tree_root()
    if root is not None:
        dirs.append(root / "build" / "spv")
    dirs.append(user_cache_dir())
    return dirs


def _sources(shader_dir: Path) -> Iterator[tuple[str, bytes]]:
    for name in (*INCLUDES, *STAGES):
        try:
            yield name, (shader_dir / name).read_bytes()
        except OSError as exc:
            raise ShaderBuildError(
                f"shader source {shader_dir / name} cannot be read ({exc.strerror or exc}): the "
                "runtime package is incomplete; reinstall it", SOURCES) from None


def source_hash(shader_dir: Path | None = None) -> str:
    """The digest in every SPIR-V name: glslang's arguments and each source, named."""
    h = hashlib.sha256()
    h.update(" ".join(GLSLANG_ARGS).encode())
    for name, data in _sources(shader_dir or SHADER_DIR):
        h.update(name.encode() + b"\0" + data)
    return h.hexdigest()[:16]


def spv_name(stage: str, digest: str) -> str:
    return f"{stage}.{digest}.spv"


def find(stage: str, digest: str) -> Path | None:
    """The first folder's SPIR-V of `stage` at `digest`, or None."""
    for d in search_dirs():
        candidate = d / spv_name(stage, digest)
        if candidate.is_file():
            return candidate
    return None


def spirv(stage: str) -> bytes:
    """SPIR-V of one stage: found (see `search_dirs`), else compiled once and kept."""
    digest = source_hash()
    found = find(stage, digest)
    if found is None:
        compile_all(spirv_dir(), digest)
        found = spirv_dir() / spv_name(stage, digest)
    return found.read_bytes()


def _missing_glslang(digest: str | None) -> ShaderBuildError:
    where = ", ".join(str(d) for d in search_dirs())
    what = f"no SPIR-V of these shaders (digest {digest}) in {where}" if digest else \
        "SPIR-V cannot be compiled"
    return ShaderBuildError(
        f"{what}, and no {GLSLANG} on PATH to compile them. Fix: install glslang "
        f"(Debian/Ubuntu: apt-get install glslang-tools); or, where it is installed, run "
        f"`python -m runtime.rt_pipeline DIR` and set {ENV_SPV_DIR}=DIR here; or install a wheel "
        f"built with {GLSLANG} on PATH (it carries the SPIR-V)", NO_SPIRV)


def compile_all(out_dir: Path, digest: str | None = None,
                shader_dir: Path | None = None) -> list[Path]:
    """Compile every stage of `shader_dir` into `out_dir` (each file written atomically: a
    parallel process never reads a half-written one)."""
    shader_dir = shader_dir or SHADER_DIR
    exe = shutil.which(GLSLANG)
    if exe is None:
        raise _missing_glslang(digest)
    digest = digest or source_hash(shader_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    with tempfile.TemporaryDirectory(prefix="himalaya-spv-") as tmp:
        for stage in STAGES:
            compiled = Path(tmp) / f"{stage}.spv"
            proc = subprocess.run([exe, *GLSLANG_ARGS, "-o", str(compiled),
                                   str(shader_dir / stage)], capture_output=True, text=True)
            if proc.returncode != 0:
                raise ShaderBuildError(f"{GLSLANG} rejected {stage}:\n{proc.stdout}{proc.stderr}",
                                       COMPILE)
            dst = out_dir / spv_name(stage, digest)
            write_atomic(dst, compiled.read_bytes())
            written.append(dst)
    return written


def main(argv: list[str] | None = None) -> int:
    """``python -m runtime.rt_pipeline [OUT_DIR]``: compile every stage (default: `spirv_dir`)."""
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else spirv_dir()
    try:
        paths = compile_all(out)
    except ShaderBuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
