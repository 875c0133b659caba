"""The one way this project compiles a kernel: ``numba.njit`` with its on-disk cache.

Why a module of its own: importing numba costs a few hundred milliseconds, so only the kernel
modules import this one, and they are imported on a kernel's first call, never at start-up
(`himalaya-cook --help` and `runtime.open` load no compiler). The cache means a new process
loads the compiled machine code instead of compiling again.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import numba


def _load_numpy_support_without_scipy() -> None:
    """Import numba's numpy lowering (which its first compile or cache load would import)
    with scipy.linalg held off: at import it probes for scipy's BLAS, and importing
    scipy.linalg for that probe took 0.2 s of every cook's 2.5 s (1M-triangle torus, 2-core
    machine). Without the probe numba's np.correlate and np.convolve use their plain loop;
    np.dot and np.linalg still find BLAS when a kernel compiles them (they ask again then).
    No kernel here uses any of them. A process that already holds scipy.linalg is untouched.
    """
    if "scipy.linalg" in sys.modules:
        return
    sys.modules["scipy.linalg"] = None  # type: ignore[assignment]  # import raises ImportError
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        if sys.modules.get("scipy.linalg", 0) is None:
            del sys.modules["scipy.linalg"]


_load_numpy_support_without_scipy()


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
