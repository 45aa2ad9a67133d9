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
size gets it back: jemalloc's decay of dirty pages, for the few arrays that matter. A thread
gives it back to the kernel once the decay has passed.

An array from :func:`take` views the memory through a ``memoryview``; the memory comes back
here when the last view of it dies (a :func:`weakref.finalize` on that ``memoryview``), unless
something else still holds its buffer (a ``memoryview`` made from that one, say: the memory's
reference count tells), and only arrays of at least :data:`MIN_BYTES` are kept (a small one
would take a large one's place). One daemon thread per process gives memory back once its
decay has passed; it is started by :func:`take`, never while the module's lock is held (a
collection in a new thread may drop a result, whose return here takes the lock).
"""

from __future__ import annotations

import math
import mmap
import os
import sys
import threading
import time
import weakref

import numpy as np

#: Dropped arrays kept at most (a stream of batches, each made while the previous one is still held,
#: needs two).
MAX_KEPT = 2
#: Arrays smaller than this are not kept (new memory of that size costs little to touch).
MIN_BYTES = 16 << 20
#: float64 entries per memory page (the first-touch pass of a new array).
PAGE_DOUBLES = max(1, mmap.PAGESIZE // 8)

_lock = threading.RLock()  # re-entrant: a view dropped while the lock is held returns its memory here
_wake = threading.Condition(_lock)  # the reaper's: an array kept, or released
_kept: list[tuple[float, float, np.ndarray]] = []  # (time dropped, decay, memory), oldest first
_reaper: threading.Thread | None = None


def take(shape: tuple, decay: float) -> np.ndarray:
    """A C-contiguous, writeable float64 array of ``shape`` (contents undefined): the memory of a
    dropped one of the same size if one was kept, else new memory, its pages faulted in by one
    write per page (left to the threads of a matrix product, the first touch of a large result
    costs about half again a batch's time). ``decay``: seconds its memory is kept once it is
    dropped (0: not kept, a plain new array; ``inf``: until :func:`release`); arrays below
    :data:`MIN_BYTES` are plain new ones."""
    size = int(np.prod(shape, dtype=np.int64))
    mem = _reuse(size)
    if mem is None:
        mem = np.empty(size)  # numpy's own allocation: huge pages
        mem[::PAGE_DOUBLES] = 0.0
    if not decay > 0.0 or 8 * size < MIN_BYTES:
        return mem.reshape(shape)
    if _reaper is None:
        _start_reaper()
    return _watched(mem, float(decay)).reshape(shape)


def _watched(mem: np.ndarray, decay: float) -> np.ndarray:
    """A view of ``mem`` whose death hands ``mem`` to :func:`_back`."""
    flat = np.frombuffer(memoryview(mem), dtype=np.float64)
    done = weakref.finalize(flat.base, _back, mem, decay)  # flat.base: numpy's own memoryview of mem
    done.atexit = False
    return flat


def kept_bytes() -> int:
    """Bytes of dropped arrays kept now."""
    with _lock:
        _expire(time.monotonic())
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
    """The last view of ``mem`` died: keep it ``decay`` seconds, unless its buffer is held still."""
    if sys.getrefcount(mem) > _CLEAN:  # a memoryview made from the view's, or the like: not ours
        return
    with _lock:
        _kept.append((time.monotonic(), decay, mem))
        del _kept[:-MAX_KEPT]
        _wake.notify()


def _expire(now: float) -> None:
    _kept[:] = [e for e in _kept if now - e[0] < e[1]]


def _start_reaper() -> None:
    global _reaper
    thread = threading.Thread(target=_reap, name="lmdp-buffers", daemon=True)
    with _lock:
        if _reaper is not None:
            return
        _reaper = thread
    try:
        thread.start()  # outside the lock
    except RuntimeError:  # no new threads at interpreter shutdown: expired at the next take instead
        with _lock:
            _reaper = None


def _reap() -> None:
    """The reaper: drops each kept array once its decay has passed (waits otherwise)."""
    with _lock:
        while True:
            now = time.monotonic()
            _expire(now)
            due = min((t + d for t, d, _ in _kept), default=math.inf)
            _wake.wait(None if due == math.inf else due - now + 0.005)


def _clean_count() -> int:
    """The reference count :func:`_back` sees of a memory whose views all died (calibrated on the
    same path, so that it holds on any interpreter version)."""
    seen: list[int] = []

    def made() -> np.ndarray:  # as take(): no reference to the memory but the view's once it returns
        mem = np.empty(1)
        view = np.frombuffer(memoryview(mem), dtype=np.float64)
        weakref.finalize(view.base, lambda m, _d: seen.append(sys.getrefcount(m)), mem, 0.0).atexit = False
        return view

    made()  # the view dies at once
    return seen[0]


_CLEAN = _clean_count()


def _forget() -> None:  # a forked child: no reaper, maybe a lock held by another thread, the parent's memory
    global _lock, _wake, _reaper
    _lock = threading.RLock()
    _wake, _reaper = threading.Condition(_lock), None
    _kept.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget)
