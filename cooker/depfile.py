"""Depfiles and ninja files: let make and ninja see every file a cook reads.

Why: a .gltf names its .bin buffers inside its JSON, so a build system that only knows the .gltf
misses a changed buffer, and one that knows nothing re-cooks everything. `cook --depfile OUT.d`
writes the files the cook read (`cooker.cache.read_inputs`: the asset, then each external
buffer) as one Make rule, a syntax both make (`-include`) and ninja (`depfile =`, `deps = gcc`)
read. `build --ninja` writes a ninja file with one `cook` edge per asset, each with its depfile.

Escaping follows what both parsers accept: in a depfile a space is `\\ `, `#` is `\\#` and `$`
is `$$`; in a ninja file `$`, ' ' and ':' are `$`-escaped. A newline cannot be written in either
syntax, so a path holding one is refused (`ValueError`) rather than written wrongly.
"""

from __future__ import annotations

import os
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.files import write_atomic

if TYPE_CHECKING:
    from .build import Job


def _check(path: str) -> str:
    if "\n" in path or "\r" in path or "\0" in path:
        raise ValueError(f"{path!r}: a newline or NUL in a path cannot be written in a depfile")
    return path


def make_escape(path: str) -> str:
    """A path as a Make (and ninja depfile) word."""
    return _check(path).replace("\\", "\\\\").replace(" ", "\\ ").replace("#", "\\#") \
        .replace("$", "$$")


def depfile_text(target: str | os.PathLike[str], deps: Sequence[str | os.PathLike[str]]) -> str:
    """`target: dep dep ...` as one rule, one dependency per continued line."""
    words = [make_escape(os.fspath(d)) for d in deps]
    return make_escape(os.fspath(target)) + ":" + "".join(f" \\\n  {w}" for w in words) + "\n"


def write_depfile(path: str | os.PathLike[str], target: str | os.PathLike[str],
                  deps: Sequence[str | os.PathLike[str]]) -> None:
    """Write the depfile atomically: make never reads a torn rule."""
    write_atomic(path, depfile_text(target, deps).encode("utf-8", "surrogateescape"))


def ninja_escape(path: str) -> str:
    """A path as a ninja build-line word."""
    return _check(path).replace("$", "$$").replace(" ", "$ ").replace(":", "$:")


def ninja_text(jobs: Sequence[Job], cooker: Sequence[str], cache_args: Sequence[str] = ()) -> str:
    """A ninja file cooking each job with `cooker cook IN -o OUT --depfile OUT.d`.

    `cooker` is the command that runs `himalaya-cook` (its absolute path, so the file works from
    any folder); `cache_args` are passed to every cook (`--cache-dir DIR`, `--no-cache`). Each
    edge carries its job's non-default options, so `ninja` cooks exactly what `build` would.
    """
    from .build import cook_flags

    command = " ".join(shlex.quote(c) for c in [*cooker, "cook"])
    extra = " ".join(shlex.quote(a) for a in cache_args)
    lines = [
        "# Written by himalaya-cook build --ninja: one cook per asset, each with its depfile.",
        "ninja_required_version = 1.3",
        "",
        "rule cook",
        f"  command = {command} $in -o $out --depfile $out.d -q {extra} $flags".rstrip(),
        "  depfile = $out.d",
        "  deps = gcc",
        "  description = COOK $out",
        "",
    ]
    for job in jobs:
        lines.append(f"build {ninja_escape(job.output)}: cook {ninja_escape(job.source)}")
        flags = " ".join(shlex.quote(f) for f in cook_flags(job.options))
        if flags:
            lines.append(f"  flags = {flags.replace('$', '$$')}")
    lines.append("")
    return "\n".join(lines)


def write_ninja(path: str | os.PathLike[str], jobs: Sequence[Job], cooker: Sequence[str],
                cache_args: Sequence[str] = ()) -> None:
    write_atomic(Path(path), ninja_text(jobs, cooker, cache_args).encode("utf-8",
                                                                          "surrogateescape"))
