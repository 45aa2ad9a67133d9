"""Large result arrays whose memory is kept a few seconds after they are dropped, for the next one
of the same size (:meth:`lmdp.MultitaskLMDP.solve_tasks`' values).

A large numpy array is its own memory mapping: dropping it hands the pages back to the kernel,
and the next array of that size is first touched again page by page. Where the machine is a
virtual one whose memory balloon reports free pages to the host (virtio free page reporting),
memory left free for more than about a second goes back to the host, and its next first touch
costs several times more: 0.4-0.8 s for 762 MiB, against 0.09 s for memory freed just before, on
the 2-core VM of the benchmarks. A stream of batches (one dropped, the next made) then spends
more on its pages than on its products. Here a dropped array's memory is kept for
``decay`` seconds instead (at most :data:`MAX_KEPT` of them) and the next :func:`take` of the same
size gets it back: jemalloc's decay of dirty pages, for the few arrays that matter. A timer
gives it back to the kernel once the decay has passed.

An array from :func:`take` views the memory through a ``memoryview``; the memory comes back
here when the last view of it dies (a :func:`weakref.finalize` on that ``memoryview``).
"""

from __future__ import annotations

import mmap
import os
import threading
import time
import weakref

import numpy as np

#: Dropped arrays kept at most (a stream of batches, each made while the previous one is still held,
#: needs two).
MAX_KEPT = 2
#: float64 entries per memory page (the first-touch pass of a new array).
PAGE_DOUBLES = max(1, mmap.PAGESIZE // 8)

_lock = threading.RLock()  # re-entrant: a view dropped while the lock is held returns its memory here
_kept: list[tuple[float, float, np.ndarray]] = []  # (time dropped, decay, memory), oldest first
_timer: threading.Timer | None = None
_due = 0.0  # when _timer fires


def take(shape: tuple, decay: float) -> np.ndarray:
    """A C-contiguous, writeable float64 array of ``shape`` (contents undefined): the memory of a
    dropped one of the same size if one was kept, else new memory, its pages faulted in by one
    write per page (left to the threads of a matrix product, the first touch of a large result
    costs about half again a batch's time). ``decay``: seconds its memory is kept once it is
    dropped (0: not kept, a plain new array)."""
    size = int(np.prod(shape, dtype=np.int64))
    mem = _reuse(size)
    if mem is None:
        mem = np.empty(size)  # numpy's own allocation: huge pages
        mem[::PAGE_DOUBLES] = 0.0
    if decay <= 0.0 or size == 0:
        return mem.reshape(shape)
    flat = np.frombuffer(memoryview(mem), dtype=np.float64)
    done = weakref.finalize(flat.base, _back, mem, float(decay))  # flat.base: numpy's own memoryview of mem
    done.atexit = False
    return flat.reshape(shape)


def kept_bytes() -> int:
    """Bytes of dropped arrays kept now."""
    with _lock:
        return sum(m.nbytes for _, _, m in _kept)


def release() -> None:
    """Give every kept array's memory back now."""
    with _lock:
        _kept.clear()


def _reuse(size: int) -> np.ndarray | None:
    with _lock:
        _expire(time.monotonic())
        for k in range(len(_kept) - 1, -1, -1):  # the most recently dropped first
            if _kept[k][2].size == size:
                return _kept.pop(k)[2]
    return None


def _back(mem: np.ndarray, decay: float) -> None:
    """The last view of ``mem`` died: keep it ``decay`` seconds."""
    with _lock:
        _kept.append((time.monotonic(), decay, mem))
        del _kept[:-MAX_KEPT]
        _schedule()


def _expire(now: float) -> None:
    _kept[:] = [e for e in _kept if now - e[0] < e[1]]


def _schedule() -> None:
    """A timer for the first expiry of the kept arrays (one at a time: one due later is replaced)."""
    global _timer, _due
    if not _kept:
        return
    due = min(t + d for t, d, _ in _kept)
    if _timer is not None:
        if due >= _due:
            return
        _timer.cancel()
    _due = due
    _timer = threading.Timer(max(due - time.monotonic(), 0.0) + 0.01, _tick)
    _timer.daemon = True
    _timer.start()


def _tick() -> None:
    global _timer
    with _lock:
        _timer = None
        _expire(time.monotonic())
        _schedule()


def _forget_timer() -> None:  # a forked child has no timer thread, and maybe a lock held by one
    global _lock, _timer
    _lock, _timer = threading.RLock(), None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_timer)
