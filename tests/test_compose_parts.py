"""One compiled call per thread for a new task (lmdp._compose.compose_parts, lmdp._threads.side_by_side):
the parts taken by an atomic ticket, the lean pass of solve_task (z and V alone) and its fallback,
the rewards checked and weighted in one pass (terminal_weights), all against the passes in full,
a flat solve and solve()'s own residual."""

from __future__ import annotations

import itertools
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import pytest

from lmdp import _compose, _threads
from lmdp.basis import Exact, Truncated, presolve
from lmdp.domains import GridWorld
from lmdp.model import LMDP
from lmdp.multitask import BlendWarning, MultitaskLMDP
from lmdp.solve import Solution, solve


def goals_model(size: int, goals: int, seed: int) -> LMDP:
    rng = np.random.default_rng(seed)
    cells = np.full((size, size), ".")
    cells.flat[rng.choice(size * size, size=goals, replace=False)] = "$"
    return GridWorld.from_text("\n".join("".join(r) for r in cells)).to_lmdp()


def walled_model() -> LMDP:
    text = "\n".join(["$....#....", ".##..#.##.", "....$#....", "#####...##", "..O......$", "....######", ".$...#..O."])
    return GridWorld.from_text(text).to_lmdp()


def solve_check(task: LMDP, V: np.ndarray) -> tuple[float, bool]:
    """solve()'s own residual and verdict for the values ``V`` (Solution.from_log_z)."""
    ref = Solution.from_log_z(task, V[task.N] / task.temperature, converged=True, n_iter=0, method="ref", seconds=0.0)
    return ref.residual, ref.converged


# ---------------------------------------------------------------- side_by_side

def test_side_by_side_does_every_item_once_and_runs_meanwhile_first_here():
    n = 50
    ticket = itertools.count()
    done: list[tuple[int, int]] = []
    order: list[str] = []
    lock = threading.Lock()

    def fn() -> None:
        while (i := next(ticket)) < n:
            with lock:
                done.append((i, threading.get_ident()))

    def meanwhile() -> None:
        order.append("meanwhile")
        assert not any(t == threading.get_ident() for _, t in done)  # before this thread's own fn()

    _threads.side_by_side(fn, n, meanwhile=meanwhile)
    assert sorted(i for i, _ in done) == list(range(n)) and order == ["meanwhile"]
    with _threads.limited(1):  # this thread alone
        ticket = itertools.count()
        done.clear()
        _threads.side_by_side(fn, n)
        assert sorted(i for i, _ in done) == list(range(n)) and {t for _, t in done} == {threading.get_ident()}


@pytest.mark.skipif(_threads.cores() < 2, reason="one core: no helper thread")
def test_side_by_side_raises_a_helpers_error_and_waits_for_it():
    """A helper's error is raised here (this thread's fn waits for the helper to start: a call not
    started when this thread's work is done is skipped, as each() cancels its futures)."""
    main = threading.get_ident()
    started = threading.Event()

    def fn() -> None:
        if threading.get_ident() != main:
            started.set()
            raise RuntimeError("in a helper")
        assert started.wait(10.0)

    with pytest.raises(RuntimeError, match="in a helper"):
        _threads.side_by_side(fn, 2, settled=lambda: False)
    _threads.side_by_side(lambda: None, 2, settled=lambda: True)  # settled: no waiting, no error
    started.clear()
    with pytest.raises(RuntimeError, match="in a helper"):  # without settled: waited for too
        _threads.side_by_side(fn, 2)


def test_settle_sees_the_completion_flag():
    state = np.zeros(3, np.int64)
    assert not _compose.settle(state, 10)
    state[2] = 1
    assert _compose.settle(state, 10)


# ---------------------------------------------------------------- terminal_weights

def test_terminal_weights_are_numpys():
    m = goals_model(12, 6, seed=1)
    rng = np.random.default_rng(2)
    for trial in range(5):
        r = rng.uniform(-50, 50, m.T.size) * (10.0 if trial == 4 else 1.0)
        if trial >= 2:
            r[:2] = -np.inf
        z, V, w = np.full(m.n_states, np.nan), np.full(m.n_states, np.nan), np.empty(m.T.size)
        status, shift, finite, logged = _compose.terminal_weights(r, m.temperature, m.T, z, V, w)
        u_T = r / m.temperature
        assert status == 0 and shift == np.max(u_T) and finite == bool(np.all(np.isfinite(r)))
        with np.errstate(under="ignore", over="ignore"):
            np.testing.assert_array_equal(w, np.exp(u_T - np.max(u_T)))
            np.testing.assert_array_equal(z[m.T], np.exp(u_T))
        np.testing.assert_array_equal(V[m.T], r)
        assert np.all(np.isnan(z[m.N])) and np.all(np.isnan(V[m.N]))  # nothing else written
        assert logged == bool(np.any(np.isfinite(u_T) & (w == 0.0)))
    for bad, status in ((np.nan, 1), (np.inf, 1)):
        r = np.zeros(m.T.size)
        r[3] = bad
        assert _compose.terminal_weights(r, 1.0, m.T, z, V, w)[0] == status
    assert _compose.terminal_weights(np.full(m.T.size, -np.inf), 1.0, m.T, z, V, w)[0] == 2


def test_solve_task_checks_its_rewards_and_keeps_its_own_copy():
    m = goals_model(10, 4, seed=3)
    mt = MultitaskLMDP(presolve(m))
    for bad, match in ((np.array([0.0, np.nan, 0.0, 0.0]), "NaN"), (np.array([0.0, np.inf, 0.0, 0.0]), r"\+inf"),
                       (np.full(4, -np.inf), "all -inf"), (np.zeros(3), "shape")):
        with pytest.raises(ValueError, match=match):
            mt.solve_task(bad)
    with pytest.raises(ValueError, match="unknown blend method"):
        mt.solve_task(np.zeros(4), method="svd")
    r = np.array([1.0, -2.0, 0.5, 3.0])
    sol = mt.solve_task(r)
    r[:] = 100.0  # the caller's array changes afterwards: the task's does not
    np.testing.assert_array_equal(sol.V[m.T], [1.0, -2.0, 0.5, 3.0])
    np.testing.assert_array_equal(sol.model.rewards[m.T], [1.0, -2.0, 0.5, 3.0])
    np.testing.assert_allclose(sol.V, solve(m.with_terminal_rewards([1.0, -2.0, 0.5, 3.0])).V, rtol=1e-9)
    big = np.array([800.0, 0.0, 0.0, 0.0])  # weights that underflow: the general path's log-form blend
    np.testing.assert_allclose(mt.solve_task(big).V, solve(m.with_terminal_rewards(big), method="stable",
                                                           tol=1e-13).V, rtol=1e-9)


# ---------------------------------------------------------------- the lean pass

def _task(mt: MultitaskLMDP, r_T: np.ndarray):
    m = mt.model
    task = m.with_terminal_rewards(r_T)
    shift = float(np.max(r_T / m.temperature))
    w = np.exp(r_T / m.temperature - shift)
    return task, shift, w, mt._valued(task, r_T), np.exp(r_T / m.temperature)


CASES = {
    "runs": lambda: (goals_model(50, 6, seed=2), Truncated(margin=50), None),
    "csr rows": lambda: (goals_model(40, 5, seed=4), Truncated(margin=50), "rows"),
    "dense": lambda: (goals_model(30, 5, seed=1), Exact(), None),
    "walled": lambda: (walled_model(), Truncated(margin=30), None),
}


@pytest.mark.parametrize("k", [1, 3, 13])
@pytest.mark.parametrize("case", list(CASES))
def test_the_lean_pass_is_the_full_pass(case, k):
    """z, V and the check of the lean pass (solve_task's: no a, no u, a buffer per thread) are
    those of the pass in full, bit for bit, whatever the parts and the threads; and V is a flat
    solve's, the residual solve()'s own."""
    m, strategy, layout = CASES[case]()
    mt = MultitaskLMDP(presolve(m, strategy))
    c = mt._comp()
    if layout == "rows":
        c = replace(c, runs_by_task=None)
    mt._composer = _compose.cut(c, k)
    assert (case == "walled") == (mt._composer.grid is None)
    rng = np.random.default_rng(9)
    for trial in range(4):
        r_T = rng.uniform(-5, 10, m.T.size)
        if trial == 3:
            r_T[:1] = -np.inf
        task, shift, w, valued, z_T = _task(mt, r_T)
        for logb in (None, mt._logb(r_T)):
            v = valued if logb is not None else None
            full = mt._composed(w, shift, v, logb, z_T)
            for workers in (1, None):
                with _threads.limited(workers):
                    lean = mt._composed(w, shift, v, logb, z_T, lean=True)
                np.testing.assert_array_equal(lean[2][m.N], full[2][m.N])
                np.testing.assert_array_equal(lean[3][m.N], full[3][m.N])
                assert lean[4] == full[4]
                if logb is not None and case != "walled" and trial < 3:
                    assert lean[0] is None and lean[1] is None  # nothing left for the full pass
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BlendWarning)  # trial 3: a truncated basis may miss the task
            sol = mt.solve_task(r_T)
        assert sol.method == "multitask" or (trial == 3 and mt.is_truncated)
        np.testing.assert_allclose(sol.V, solve(task).V, rtol=1e-9)
        res, conv = solve_check(task, sol.V)
        assert abs(sol.residual - res) <= 1e-12 and sol.converged == conv
        if sol.method == "multitask":
            np.testing.assert_array_equal(mt.solve_task(r_T, check=False).V, sol.V)


def test_a_lean_pass_whose_rows_need_more_is_made_again_in_full():
    """Rows the lean pass cannot finish (a value lost by the truncation: recomputed exactly; rows the
    check leaves): the pass is made again in full, with the full pass's result; solve_task then
    solves the task flat, as it says."""
    m = goals_model(40, 8, seed=5)
    mt = MultitaskLMDP(presolve(m, Truncated(margin=10)))
    r_T = np.full(m.T.size, -np.inf)
    r_T[0] = 0.0  # one goal alone: far from it the truncated column is 0
    task, shift, w, valued, z_T = _task(mt, r_T)
    logb = mt._logb(r_T)
    full = mt._composed(w, shift, valued, logb, z_T)
    lean = mt._composed(w, shift, valued, logb, z_T, lean=True)
    assert lean[0] is not None and lean[1] is not None  # made again in full: u and a kept
    np.testing.assert_array_equal(lean[3][m.N], full[3][m.N])
    assert lean[4] == full[4] and full[4][1] > 1e-6
    with pytest.warns(BlendWarning, match="truncated basis"):
        sol = mt.solve_task(r_T)
    assert sol.method != "multitask"
    np.testing.assert_allclose(sol.V, solve(task).V, rtol=1e-12)
    mild = MultitaskLMDP(presolve(m, Truncated(margin=3)))  # rows beyond NEAR_ONE left by the check
    r2 = np.random.default_rng(1).uniform(-5, 10, m.T.size)
    task2, shift2, w2, valued2, z_T2 = _task(mild, r2)
    full2 = mild._composed(w2, shift2, valued2, mild._logb(r2), z_T2)
    lean2 = mild._composed(w2, shift2, valued2, mild._logb(r2), z_T2, lean=True)
    assert lean2[0] is not None and lean2[4][0] > 1e-6  # made again in full
    np.testing.assert_array_equal(lean2[3][m.N], full2[3][m.N])
    assert lean2[4] == full2[4]


@pytest.mark.parametrize("strategy", [Exact(), Truncated(margin=50)])
def test_threads_solve_tasks_side_by_side(strategy, monkeypatch):
    """Callers in several threads share the helper threads: each task is still its own (a helper's
    call that starts late finds its call's ticket spent and writes nothing). Parts of 64 rows, so
    that the small model is cut as a large one is and the helpers take parts."""
    monkeypatch.setattr(_compose, "FUSED_MIN_ROWS", 64)
    m = goals_model(30, 5, seed=7)
    mt = MultitaskLMDP(presolve(m, strategy))
    assert mt._plan().bounds.size - 1 == min(_compose.FUSED_PARTS_PER_CORE * _threads.cores(), m.N.size // 64)
    R = np.random.default_rng(3).uniform(-5, 10, (24, m.T.size))
    alone = [mt.solve_task(r).V for r in R]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with ThreadPoolExecutor(4) as pool:
            together = list(pool.map(lambda r: mt.solve_task(r).V, np.concatenate([R, R])))
    for a, b in zip(alone + alone, together):
        np.testing.assert_array_equal(a, b)
    for V in alone[:2]:  # and each is still right afterwards (no late write into a returned result)
        assert np.all(np.isfinite(V))
    np.testing.assert_allclose(alone[0], solve(m.with_terminal_rewards(R[0])).V, rtol=1e-9)


def test_the_plans_large_arrays_share_one_allocation_aligned_to_huge_pages():
    a, b, c = np.arange(400_000.0), np.linspace(0, 1, 300_000), np.zeros(0)
    first, (second, third) = _compose._slab(a, [b, c])
    np.testing.assert_array_equal(first, a)
    np.testing.assert_array_equal(second, b)
    assert third.size == 0 and first.base is second.base is not None
    assert first.ctypes.data % (2 << 20) == 0 and second.ctypes.data == first.ctypes.data + a.nbytes
    small, (same,) = _compose._slab(a[:10], [b[:10]])  # below SLAB_BYTES: the arrays themselves
    assert same is b[:10].base or np.shares_memory(same, b)
    np.testing.assert_array_equal(small, a[:10])
    m = goals_model(30, 5, seed=1)  # a plan's copies are the composer's values
    mt = MultitaskLMDP(presolve(m, Truncated(margin=50)))
    pl, c = mt._plan(), mt._comp()
    np.testing.assert_array_equal(pl.s, c.s)
    np.testing.assert_array_equal(pl.es, c.es)
    np.testing.assert_array_equal(pl.pc, c.grid[2])
    np.testing.assert_array_equal(pl.data, c.runs_by_task[4])


def test_the_plan_shares_the_composers_arrays():
    """The plan reads the composer's own arrays (the basis by runs, the scalings, the grid's
    coefficients): no second copy of the truncated basis."""
    mt = MultitaskLMDP(presolve(goals_model(40, 6, seed=2), Truncated(margin=20)))
    c, pl = mt._comp(), mt._plan()
    assert c.runs_by_task is not None and pl.data is c.runs_by_task[4]
    assert pl.s is c.s and pl.es is c.es
    assert c.grid is not None and pl.pc is c.grid[2]


def test_a_reset_basis_frees_the_old_composer():
    """presolve() (the deprecated form) forgets the previous composer, its plan and the threads'
    temporaries that hold it: the old scaled basis is freed at once."""
    import gc
    import weakref

    m = goals_model(20, 4, seed=5)
    mt = MultitaskLMDP(presolve(m, Truncated(margin=20)))
    mt.solve_task(np.zeros(m.T.size))
    old = weakref.ref(mt._comp())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        mt.presolve(method="stable")
    gc.collect()
    assert old() is None
    np.testing.assert_allclose(mt.solve_task(np.ones(m.T.size)).V, solve(m.with_terminal_rewards(np.ones(m.T.size))).V,
                               rtol=1e-9)


@pytest.mark.parametrize("strategy", [Exact(), Truncated(margin=20)])
def test_rewards_overflowing_over_the_temperature_are_refused(strategy):
    """A finite reward whose r / temperature overflows is a clear error in both paths, not NaN values."""
    m = goals_model(12, 3, seed=4)
    hot = LMDP(m.P, m.rewards, m.terminal, temperature=0.1)
    mt = MultitaskLMDP(presolve(hot, strategy))
    r = np.array([1e308, 0.0, -1.0])
    with pytest.raises(ValueError, match="overflows the double range"):
        mt.solve_task(r)
    with pytest.raises(ValueError, match="overflows the double range"):
        mt._solve_general(r, "pinv", True, 0.0)
