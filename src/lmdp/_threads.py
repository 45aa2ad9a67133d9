"""The machine's cores for compiled passes over row ranges (the kernels release the GIL).

A pass over a model's rows (a blend, its residual check) is cut into :func:`row_parts`, one per
core, and :func:`each` runs one part in the calling thread and the others on a small pool of
threads kept for the process: a dispatch costs tens of microseconds, so a model is cut only
where each part has at least :data:`MIN_PART_ROWS` rows.
"""

from __future__ import annotations

import itertools
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import numpy as np

#: Rows below which a part is not cut further (its dispatch would cost more than it saves).
MIN_PART_ROWS = 12_500
#: Parts per core at most.
PARTS_PER_CORE = 4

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
    """Boundaries ``[0, b_1, ..., m]`` of the parts a pass over ``m`` rows is cut into: up to
    :data:`PARTS_PER_CORE` per core, each of at least ``min_rows`` rows (one part for a small
    model or a single core). More parts than cores let :func:`each` balance the load: a core
    that another process keeps busy takes fewer of them."""
    c = cores()
    k = 1 if c == 1 else max(1, min(PARTS_PER_CORE * c, m // max(min_rows, 1)))
    return np.linspace(0, m, k + 1).astype(np.int64)


def _the_pool() -> ThreadPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max(1, cores() - 1), thread_name_prefix="lmdp-rows")
        return _pool


def each(fn: Callable[[_P], _T], parts: Sequence[_P]) -> list[_T]:
    """``[fn(p) for p in parts]``, side by side: this thread and the pool's take the next part
    left until none is (so a busy core does fewer of them).

    Every part has finished when this returns or raises (the first error is raised), so the
    caller's buffers are never written after it.
    """
    n = len(parts)
    if n == 1:
        return [fn(parts[0])]
    out: list = [None] * n
    ticket = itertools.count()  # next() on a count is atomic under the GIL

    def take() -> None:
        while (i := next(ticket)) < n:
            out[i] = fn(parts[i])

    helpers = [_the_pool().submit(take) for _ in range(min(cores() - 1, n - 1))]
    try:
        take()
    finally:
        errors = [f.exception() for f in helpers]  # waits for every part
    for err in errors:
        if err is not None:
            raise err
    return out
