"""Pieces every bench shares: one OpenBLAS thread while timing, the chart's last steps, and the
command line a bench module runs as on its own.

Why one place: the benches time numpy on one core against compiled single-threaded loops, and
numpy's bundled OpenBLAS would otherwise spread its matrix products over every core.
"""

from __future__ import annotations

import ctypes
import glob
import json
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


def _openblas() -> ctypes.CDLL | None:
    """numpy's bundled OpenBLAS, where its thread-count control can be found."""
    here = os.path.join(os.path.dirname(np.__file__), "..", "numpy.libs", "*openblas*")
    for path in glob.glob(here):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        if hasattr(lib, "scipy_openblas_set_num_threads64_"):
            return lib
    return None


@contextmanager
def one_blas_thread() -> Iterator[int | None]:
    """OpenBLAS pinned to one thread inside, its own count restored after. Yields the count it
    had, or None where it cannot be controlled (then nothing is pinned)."""
    blas = _openblas()
    threads_before = blas.scipy_openblas_get_num_threads64_() if blas else None
    if blas:
        blas.scipy_openblas_set_num_threads64_(1)
    try:
        yield threads_before
    finally:
        if blas and threads_before:
            blas.scipy_openblas_set_num_threads64_(threads_before)


def save_chart(fig: Any, path: Path) -> None:
    """Lay out, write at the report's resolution and free a matplotlib figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_quick_run(run: Callable[[Path, bool], dict]) -> None:
    """`python -m benchmarks.bench_X [DIR]`: the quick run into DIR (default build/bench), its
    result printed as JSON."""
    print(json.dumps(run(Path(sys.argv[1] if len(sys.argv) > 1 else "build/bench"), True),
                     indent=1))
