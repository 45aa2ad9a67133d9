"""lmdp._buffers: a dropped result's memory comes back for the next of its size, only once no view of
it is left, and is given back after its decay."""

from __future__ import annotations

import gc
import math
import threading
import time

import numpy as np
import pytest

from lmdp import _buffers
from lmdp.domains import GridWorld
from lmdp.basis import presolve
from lmdp.multitask import MultitaskLMDP
import lmdp.multitask as multitask


@pytest.fixture(autouse=True)
def empty(monkeypatch):
    monkeypatch.setattr(_buffers, "MIN_BYTES", 0)  # the arrays here are small
    _buffers.release()
    yield
    _buffers.release()


def address(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


def test_the_memory_of_a_dropped_array_comes_back_for_the_same_size_only():
    a = _buffers.take((3, 1000), 5.0)
    assert a.shape == (3, 1000) and a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable
    where = address(a)
    view = a[1:]
    del a
    assert _buffers.kept_bytes() == 0  # a view of it is alive
    del view
    assert _buffers.kept_bytes() == 3000 * 8
    other = _buffers.take((2, 1000), 5.0)  # another size: new memory
    assert address(other) != where and _buffers.kept_bytes() == 3000 * 8
    again = _buffers.take((1000, 3), 5.0)  # the same size, another shape: the same memory
    assert address(again) == where and again.shape == (1000, 3) and _buffers.kept_bytes() == 0


def test_at_most_two_are_kept_and_none_past_their_decay():
    arrays = [_buffers.take((100,), 5.0) for _ in range(3)]
    del arrays
    assert _buffers.kept_bytes() == 2 * 800
    short = _buffers.take((50,), 0.05)
    del short
    assert _buffers.kept_bytes() == 800 + 400  # the oldest of the three went, then the next oldest
    deadline = time.monotonic() + 5.0
    while _buffers.kept_bytes() == 1200 and time.monotonic() < deadline:  # the timer expires the short one
        time.sleep(0.02)
    assert _buffers.kept_bytes() == 800


def test_no_decay_keeps_nothing():
    a = _buffers.take((10,), 0.0)
    del a
    assert _buffers.kept_bytes() == 0


def test_batches_of_a_stream_reuse_the_memory_and_keep_their_values(monkeypatch):
    """A batch's memory is back the moment the batch is dropped: no pool thread keeps a view of it
    (lmdp._threads.each empties its job before it returns)."""
    m = GridWorld.from_text("$.....\n......\n.....$").to_lmdp()
    mt = MultitaskLMDP(presolve(m))
    R = np.random.default_rng(0).uniform(-3, 3, (4, 2))
    first = mt.solve_tasks(R)
    ref = first.V.copy()
    where = address(first.V)
    second = mt.solve_tasks(R[::-1])  # made while the first is held: new memory
    assert address(second.V) != where
    block = R.shape[0] * m.n_states * 8
    del first
    assert _buffers.kept_bytes() == block
    third = mt.solve_tasks(R)
    assert address(third.V) == where
    np.testing.assert_array_equal(third.V, ref)
    assert not third.V.flags.writeable
    for _ in range(30):  # back each time at once, though pool threads ran some of its tasks
        b = mt.solve_tasks(R)
        del b
        assert _buffers.kept_bytes() == block
    _buffers.release()
    del second, third
    assert _buffers.kept_bytes() == 2 * block
    monkeypatch.setattr(multitask, "RESULT_DECAY_S", 0.0)  # kept memory still taken, not kept again
    fourth = mt.solve_tasks(R)
    assert address(fourth.V) == where and _buffers.kept_bytes() == block
    del fourth
    assert _buffers.kept_bytes() == block
    multitask.release_kept_results()
    assert _buffers.kept_bytes() == 0


def test_memory_whose_buffer_is_still_held_is_not_kept():
    """A memoryview (or an array) made from the view's own memoryview holds the buffer, not that
    memoryview: the memory must not come back while it lives."""
    a = _buffers.take((4, 1000), 5.0)
    a[:] = 1.0
    held = [np.asarray(a.base.base), memoryview(a.base.base)[8:], np.frombuffer(a.base.base)]
    del a
    assert _buffers.kept_bytes() == 0
    b = _buffers.take((4, 1000), 5.0)
    b[:] = 7.0
    assert all(np.all(np.asarray(h, dtype=np.uint8 if isinstance(h, memoryview) else None) != 7.0) for h in held[::2])
    assert np.all(held[0] == 1.0)


def test_small_arrays_are_plain_and_an_infinite_decay_keeps_until_release(monkeypatch):
    monkeypatch.setattr(_buffers, "MIN_BYTES", 8000)
    small = _buffers.take((999,), 5.0)
    assert small.base is None or not isinstance(small.base.base, memoryview)
    del small
    assert _buffers.kept_bytes() == 0
    big = _buffers.take((1000,), math.inf)
    del big
    time.sleep(0.05)  # the reaper woke and found nothing due
    assert _buffers.kept_bytes() == 8000 and _buffers._reaper.is_alive()
    _buffers.release()
    assert _buffers.kept_bytes() == 0


def test_a_collection_in_the_new_reaper_thread_that_drops_a_result_does_not_deadlock(monkeypatch):
    """A new thread may collect garbage before it signals that it started; a result in that
    garbage comes back through the module's lock: the reaper is started outside it."""

    class Collecting(threading.Thread):
        def _bootstrap_inner(self):  # before the thread tells start() it runs
            gc.collect()
            super()._bootstrap_inner()

    def drop() -> None:
        gc.disable()
        try:
            cycle = [_buffers.take((1000,), 5.0)]
            cycle.append(cycle)
            del cycle  # garbage in a cycle, for the new thread's collection
            monkeypatch.setattr(_buffers, "_reaper", None)
            monkeypatch.setattr(threading, "Thread", Collecting)
            a = _buffers.take((2000,), 5.0)  # starts a reaper
            del a
        finally:
            gc.enable()

    worker = threading.Thread(target=drop, daemon=True)
    worker.start()
    worker.join(10.0)
    assert not worker.is_alive()
    assert _buffers.kept_bytes() == 3000 * 8
