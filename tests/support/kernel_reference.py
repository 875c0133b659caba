"""The cooker's kernels on their numpy path: the yardstick for the compiled one.

Each cooker stage that has a compiled kernel (`cooker.weld`, `cooker.order`, `cooker.compile`'s
`world_aabbs`, `cooker.group_rows`) keeps the numpy code it had before, for inputs below
`cooker.group_rows.use_compiled`'s thresholds. These wrappers run that numpy code whatever the
input's size, so tests can check the compiled path gives byte-identical results and
`benchmarks/bench_kernels.py` can time both in one run, against the code the cook really runs.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

from cooker import compile as compile_stage
from cooker import group_rows as gr
from cooker import order
from cooker import weld as weld_stage
from cooker.group_rows import group_rows_sorted as group_rows

__all__ = ["compact_first_use", "group_rows", "morton_codes", "morton_order", "numpy_path",
           "triangle_order", "weld", "world_aabbs"]

F = TypeVar("F", bound=Callable)


@contextmanager
def numpy_path() -> Iterator[None]:
    """Every `use_compiled` answers False inside: the cooker runs its numpy code."""
    saved = gr.COMPILED_MIN_ROWS, gr.COLD_MIN_ROWS
    gr.COMPILED_MIN_ROWS = gr.COLD_MIN_ROWS = 1 << 62
    try:
        yield
    finally:
        gr.COMPILED_MIN_ROWS, gr.COLD_MIN_ROWS = saved


def _on_numpy(fn: F) -> F:
    """`fn` run inside `numpy_path`."""
    @functools.wraps(fn)
    def call(*args: object, **kwargs: object) -> object:
        with numpy_path():
            return fn(*args, **kwargs)
    return call  # type: ignore[return-value]


weld = _on_numpy(weld_stage.weld)
compact_first_use = _on_numpy(weld_stage.compact_first_use)
morton_codes = _on_numpy(order.morton_codes)
morton_order = _on_numpy(order.morton_order)
triangle_order = _on_numpy(order.triangle_order)
world_aabbs = _on_numpy(compile_stage.world_aabbs)
