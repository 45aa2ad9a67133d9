"""The machine's cores for compiled passes over row ranges (the kernels release the GIL).

A pass over a model's rows (a blend, its residual check) is cut into :func:`row_parts`, up to
:data:`PARTS_PER_CORE` per core, and :func:`each` runs them in the calling thread and on a small
pool of threads kept for the process, each thread taking the next part left (a core that
another process keeps busy takes fewer). A dispatch costs tens of microseconds, so a model is
cut only where each part has at least :data:`MIN_PART_ROWS` rows. :func:`side_by_side` runs one
compiled call per thread that takes its parts itself by an atomic ticket (a new task's
composition: a part then costs an atomic step, not a dispatch), on helper threads of its own
that a job reaches by one call into C. :func:`pipelined` runs Gauss-Seidel sweeps by blocks
side by side (the solvers' ``workers=``; :func:`limited`).
"""

from __future__ import annotations

import _thread
import contextlib
import itertools
import os
import queue
import threading
from collections.abc import Callable, Iterator, Sequence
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
_local = threading.local()  # .limit: the threads each() may use in this thread (see limited())


_cores: int | None = None


def cores() -> int:
    """The CPUs this process may run on (read once: the pool of :func:`each` is sized by it, and a
    system call per pass cost microseconds of a composition's hundreds)."""
    global _cores
    if _cores is None:
        try:
            _cores = max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # pragma: no cover - not Linux
            _cores = max(1, os.cpu_count() or 1)
    return _cores


def row_parts(m: int, *, min_rows: int = MIN_PART_ROWS, per_core: int = PARTS_PER_CORE) -> np.ndarray:
    """Boundaries ``[0, b_1, ..., m]`` of the parts a pass over ``m`` rows is cut into: up to
    ``per_core`` per core, each of at least ``min_rows`` rows (one part for a small model or a
    single core). More parts than cores let :func:`each` balance the load: a core that another
    process keeps busy takes fewer of them."""
    c = cores()
    k = 1 if c == 1 else max(1, min(per_core * c, m // max(min_rows, 1)))
    return np.linspace(0, m, k + 1).astype(np.int64)


def _the_pool() -> ThreadPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max(1, cores() - 1), thread_name_prefix="lmdp-rows")
        return _pool


def each(fn: Callable[[_P], _T], parts: Sequence[_P], workers: int | None = None) -> list[_T]:
    """``[fn(p) for p in parts]``, side by side: this thread and the pool's take the next part
    left until none is (so a busy core does fewer of them). ``workers``: the most threads
    (this one included) that take parts (default: :func:`limited`'s, else :func:`cores`; at
    most :func:`cores`; 1 runs them here, in order).

    Every part has finished when this returns or raises (the first error is raised), so the
    caller's buffers are never written after it.
    """
    n = len(parts)
    c = cores()
    if workers is None:
        workers = getattr(_local, "limit", None) or c
    w = max(1, min(int(workers), c))
    if n == 1 or w == 1:
        return [fn(p) for p in parts]
    out: list = [None] * n
    ticket = itertools.count()  # next() on a count is atomic under the GIL
    job = [fn, parts]  # emptied on return: a pool thread drops its work item (take) a moment after
                       # its future is done, and must not keep the caller's arrays alive meanwhile

    def take() -> None:
        f, ps = job
        while (i := next(ticket)) < n:
            out[i] = f(ps[i])

    helpers = [_the_pool().submit(take) for _ in range(min(w - 1, n - 1))]
    try:
        take()
    finally:
        for f in helpers:  # not started yet: nothing left for it (and a pool busy with callers of
            f.cancel()     # each() from its own threads cannot deadlock on it)
        errors = [f.exception() for f in helpers if not f.cancelled()]  # waits for every part
        job.clear()
    for err in errors:
        if err is not None:
            raise err
    return out


class _Job:
    """One call of a :func:`side_by_side` function on a helper thread: ``done`` is released when it has
    run (or was skipped: ``cancelled`` before it started), ``error`` what it raised."""

    __slots__ = ("fn", "cancelled", "error", "done")

    def __init__(self, fn: Callable[[], object]):
        self.fn, self.cancelled, self.error = fn, False, None
        self.done = _thread.allocate_lock()
        self.done.acquire()

    def run(self) -> None:
        try:
            if not self.cancelled:
                self.fn()
        except BaseException as err:  # noqa: BLE001 - handed to the caller
            self.error = err
        finally:
            self.fn = None
            self.done.release()


_helpers: list[queue.SimpleQueue] = []


def _helper_loop(jobs: queue.SimpleQueue) -> None:
    while True:
        jobs.get().run()


def _the_helpers(k: int) -> list[queue.SimpleQueue]:
    """The job queues of ``k`` helper threads of :func:`side_by_side` (started on first use, kept
    for the process): a job is handed over by one call into C (``SimpleQueue.put``), where a
    :class:`~concurrent.futures.ThreadPoolExecutor` runs tens of microseconds of Python on each
    side."""
    started = []
    with _lock:  # the queues listed under the lock, their threads started after it (a fork meanwhile
        while len(_helpers) < k:  # must not find the lock held)
            jobs: queue.SimpleQueue = queue.SimpleQueue()
            _helpers.append(jobs)
            started.append(jobs)
        out = _helpers[:k]
    for jobs in started:  # a job put before its thread runs waits in the queue
        threading.Thread(target=_helper_loop, args=(jobs,), name="lmdp-side", daemon=True).start()
    return out


def _forget_threads() -> None:
    """In a forked child, which has none of the parent's threads: no helpers, no pool, a new lock
    (one the parent held at the fork would stay held)."""
    global _lock, _pool
    _helpers.clear()
    _pool = None
    _lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_threads)


def side_by_side(fn: Callable[[], object], n: int, workers: int | None = None, *,
                 meanwhile: Callable[[], object] | None = None, settled: Callable[[], bool] | None = None) -> None:
    """``fn()`` in this thread and in up to ``n - 1`` helper threads, where ``fn`` takes its work
    itself (a compiled loop over a shared atomic ticket, :func:`lmdp._compose.compose_parts`):
    a thread that starts late finds less left, or nothing. ``workers`` as :func:`each`'s.

    The helpers are asked first, then ``meanwhile()`` runs here, then ``fn()``. When it returns,
    ``settled()`` (a short compiled spin on the work's completion flag that keeps the GIL, so
    that a helper's return cannot take it meanwhile; True once every item is done) says whether
    the work is complete: then the helpers' calls not started are skipped and those running are
    not waited for (``fn`` must write nothing of the caller's after its last item is done: it
    only finds the ticket spent). Otherwise, or without ``settled``, this returns when every
    helper's call has run, raising the first error.
    """
    c = cores()
    if workers is None:
        workers = getattr(_local, "limit", None) or c
    k = max(1, min(int(workers), c, n))
    if k == 1:
        if meanwhile is not None:
            meanwhile()
        fn()
        return
    jobs: list[_Job] = []
    complete = False
    try:
        for q in _the_helpers(k - 1):  # inside the try: an interruption here still waits for those handed out
            job = _Job(fn)
            q.put(job)
            jobs.append(job)
        if meanwhile is not None:
            meanwhile()
        fn()
        complete = settled is not None and bool(settled())
    finally:
        for job in jobs:
            job.cancelled = True
        if not complete:
            for job in jobs:
                job.done.acquire()
    for job in jobs:
        if not complete and job.error is not None:
            raise job.error


@contextlib.contextmanager
def limited(workers: int | None) -> Iterator[None]:
    """Within the block, :func:`each` called from this thread without ``workers`` uses at most
    ``workers`` threads (None: no limit)."""
    old = getattr(_local, "limit", None)
    _local.limit = None if workers is None else check_workers(workers)
    try:
        yield
    finally:
        _local.limit = old


def check_workers(workers: int | None) -> int:
    """``workers`` as a thread count: None is :func:`cores`; a positive integer is kept."""
    if workers is None:
        return getattr(_local, "limit", None) or cores()
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be a positive integer or None, got {workers!r}")
    return int(workers)


def pipelined(run: Callable[[int, int], tuple], cuts: np.ndarray, tails: np.ndarray, *, max_sweeps: int,
              workers: int | None, done: Callable[[int, float], bool],
              between: Callable[[float], None] | None = None) -> tuple[int, bool]:
    """Gauss-Seidel sweeps over rows in blocks, the blocks side by side, each row getting exactly
    the values of plain sweeps over all rows in order (so the result is the same whatever the
    number of threads).

    ``cuts`` and ``tails`` come from :func:`lmdp._kernels.block_plan`: block ``p`` is the rows
    ``[cuts[p], cuts[p+1])`` and reads only its neighbours', block ``p-1``'s tail from its head
    ``[cuts[p], h_p)``, block ``p+1``'s head from its tail ``[tails[p], cuts[p+1])``. Block ``p``
    runs one sweep behind block ``p-1``: in round ``r`` every block ``p <= r`` makes its sweep
    ``r - p`` over ``[cuts[p], tails[p])`` (side by side: no block reads rows another writes
    then), and after that the tails (block ``p+1``'s head, which they read, is then at the sweep
    before, as in a plain sweep). So the first blocks run up to ``len(cuts) - 2`` sweeps ahead
    of the last; no block makes more than ``max_sweeps``.

    ``run(lo, hi)`` sweeps rows ``[lo, hi)`` in place and returns ``(change, big, stop)``
    (:func:`lmdp._kernels.scaled_rows`); ``done(k, change)`` is called in order as sweep ``k`` is
    complete on every block, with its largest change, and returns True to stop;
    ``between(big)`` after every round with the round's largest ``big``. Returns ``(sweeps
    complete, stopped)``: ``stopped`` is True when a ``run`` stopped at a row (``stop >= 0``)
    and the round was left unfinished (the rows are then at mixed sweeps: start again).
    """
    B = cuts.size - 1
    pending: dict[int, float] = {}
    complete = 0
    r = 0
    while complete < max_sweeps:
        active = [p for p in range(B) if 0 <= r - p < max_sweeps]
        first = each(lambda p: run(int(cuts[p]), int(tails[p])), active, workers)
        if any(f[2] >= 0 for f in first):
            return complete, True
        big = max(f[1] for f in first)
        for p, f in zip(active, first):
            c = f[0]
            if p < B - 1 and tails[p] < cuts[p + 1]:
                c2, b2, stop = run(int(tails[p]), int(cuts[p + 1]))
                if stop >= 0:
                    return complete, True
                c, big = max(c, c2), max(big, b2)
            pending[r - p] = max(pending.get(r - p, 0.0), c)
        if between is not None:
            between(big)
        r += 1
        k = r - B  # the sweep the last block has just finished
        if k >= 0:
            complete += 1
            if done(k, pending.pop(k)):
                break
    return complete, False
