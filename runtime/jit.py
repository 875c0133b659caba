"""The one way this project compiles a kernel: ``numba.njit`` with its on-disk cache.

Why a module of its own: importing numba costs a few hundred milliseconds, so only the kernel
modules import this one, and they are imported on a kernel's first call, never at start-up
(`himalaya-cook --help` and `runtime.open` load no compiler). The cache means a new process
loads the compiled machine code instead of compiling again.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba


def jit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``numba.njit(cache=True)``, or without the cache where none can be written.

    numba refuses ``cache=True`` at decoration (RuntimeError) when neither the folder beside the
    source, ``NUMBA_CACHE_DIR`` nor the user's cache folder is writable: a read-only install
    then compiles once per process instead of failing. No fastmath: kernels keep IEEE semantics
    (no reassociation, no contraction into FMA, NaN compares false), which their rounding
    arguments and the byte-identical output rely on.
    """
    try:
        return numba.njit(cache=True)(fn)
    except RuntimeError:
        return numba.njit(cache=False)(fn)
