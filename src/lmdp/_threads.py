"""The machine's cores for compiled passes over row ranges (the kernels release the GIL).

A pass over a model's rows (a blend, its residual check) is cut into :func:`row_parts`, one per
core, and :func:`each` runs one part in the calling thread and the others on a small pool of
threads kept for the process: a dispatch costs tens of microseconds, so a model is cut only
where each part has at least :data:`MIN_PART_ROWS` rows.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import numpy as np

#: Rows below which a pass is not cut (its dispatch would cost more than the part saves).
MIN_PART_ROWS = 20_000

_T = TypeVar("_T")
_P = TypeVar("_P")
_pool: ThreadPoolExecutor | None = None
_lock = threading.Lock()


def cores() -> int:
    """The CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def row_parts(m: int, *, min_rows: int = MIN_PART_ROWS) -> np.ndarray:
    """Boundaries ``[0, b_1, ..., m]`` of the parts a pass over ``m`` rows is cut into: one per
    core, each of at least ``min_rows`` rows (one part for a small model or a single core)."""
    k = max(1, min(cores(), m // max(min_rows, 1)))
    return np.linspace(0, m, k + 1).astype(np.int64)


def _the_pool() -> ThreadPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max(1, cores() - 1), thread_name_prefix="lmdp-rows")
        return _pool


def each(fn: Callable[[_P], _T], parts: Sequence[_P]) -> list[_T]:
    """``[fn(p) for p in parts]``: the first part in this thread, the others on the pool, side by side.

    Every part has finished when this returns or raises (the first error is raised), so the
    caller's buffers are never written after it.
    """
    if len(parts) == 1:
        return [fn(parts[0])]
    futures = [_the_pool().submit(fn, p) for p in parts[1:]]
    try:
        first = fn(parts[0])
    finally:
        rest = [f.exception() for f in futures]  # waits for every part
    for f, err in zip(futures, rest):
        if err is not None:
            raise err
    return [first] + [f.result() for f in futures]
