"""The compiled composition (lmdp._compose): its residual is solve()'s, its log is libm's, and
MultitaskLMDP.solve_tasks equals solve_task (and a flat solve) task by task."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lmdp import _compose
from lmdp.basis import Exact, Truncated, presolve
from lmdp.domains import GridWorld
from lmdp.model import LMDP
from lmdp.multitask import BlendWarning, MultitaskLMDP, TaskBatch
from lmdp.solve import ROUNDING, Solution, _residual, _valued_mask, solve

from toy_models import random_model



def solve_residual(task: LMDP, V: np.ndarray) -> tuple[float, bool, int]:
    """What Solution.from_log_z (solve's own check) says of the values ``V``."""
    ref = Solution.from_log_z(task, V[task.N] / task.temperature, converged=True, n_iter=0, method="ref",
                              seconds=0.0)
    return ref.residual, ref.converged, ref.underflow


def assert_same_check(sol: Solution, V: np.ndarray | None = None) -> None:
    V = sol.V if V is None else V
    res, conv, lost = solve_residual(sol.model, V)
    u = V[sol.model.N] / sol.model.temperature
    slack = 1e-13 + ROUNDING * float(np.max(np.abs(u[np.isfinite(u)]), initial=0.0))
    assert sol.converged == conv and sol.underflow == lost
    assert sol.residual == res or abs(sol.residual - res) <= slack, (sol.residual, res)


# ---------------------------------------------------------------------------- the log
def test_the_vectorised_log_is_within_one_ulp_of_libm():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.random(200_000), np.exp(rng.uniform(-700, 709, 200_000)),
                        1.0 + rng.uniform(-1e-3, 1e-3, 50_000), 1.0 + rng.uniform(-1e-12, 1e-12, 10_000),
                        [1.0, 2.0, 0.5, np.sqrt(2.0), np.sqrt(0.5), np.nextafter(np.sqrt(0.5), 0.0),
                         np.nextafter(1.0, 0.0), np.nextafter(1.0, 2.0), 2.3e-308, 1e-290, 1.7e308]])
    got = _compose.log_array(x, np.empty_like(x))
    ref = np.log(x)
    ulps = np.abs(got - ref) / np.spacing(np.maximum(np.abs(ref), np.finfo(float).tiny))
    assert ulps.max() <= 1.0
    assert got[-11] == 0.0 and np.mean(got == ref) > 0.9


# ---------------------------------------------------------------------------- the residual check
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(3, 10), n_T=st.integers(1, 3), unreachable=st.booleans(),
       data=st.data())
def test_the_check_is_solves_residual(seed, n, n_T, unreachable, data):
    n_T = min(n_T, n - 2)
    m = random_model(seed, n, n_T, unreachable=unreachable, terminal_rewards=True)
    mt = MultitaskLMDP(presolve(m))
    r_T = np.array(data.draw(st.lists(st.one_of(st.floats(-30, 30), st.just(-np.inf)), min_size=n_T,
                                      max_size=n_T)))
    if not np.any(np.isfinite(r_T)):
        r_T[0] = 0.0
    sol = mt.solve_task(r_T)
    assert_same_check(sol)
    ref = solve(m.with_terminal_rewards(r_T), method="newton", tol=1e-14)
    np.testing.assert_allclose(sol.V, ref.V, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("size", [1e-9, 1e-6, 1e-3, 1.0])
@pytest.mark.parametrize("rewards", ["own", "other"])
def test_the_check_measures_a_wrong_blend_as_solve_does(size, rewards):
    """Perturbed blends: large residuals, the rows beyond NEAR_ONE and the verdict are solve()'s
    (the task's own terminal rewards, and others, some -inf: the check's right-hand side)."""
    g = GridWorld.named("paper")
    m = g.to_lmdp()
    mt = MultitaskLMDP(presolve(m))
    r_T = m.rewards[m.T]
    if rewards == "other":
        r_T = np.random.default_rng(7).uniform(-3.0, 4.0, r_T.size)
        r_T[::3] = -np.inf
    task = m.with_terminal_rewards(r_T)
    shift = float(np.max(r_T / m.temperature))
    u, a, z, V = mt._compose(np.exp(r_T / m.temperature - shift), shift, mt._valued(task, r_T))
    rng = np.random.default_rng(1)
    bump = np.where(rng.random(u.size) < 0.3, rng.normal(0, size, u.size), 0.0)
    u = np.where(np.isfinite(u), u + bump, u)
    a = np.exp(u - mt._comp().s - shift)
    res, beyond, lost = mt._check(r_T, u, a, shift, mt._valued(task, r_T))
    ref_res, ref_beyond, ref_lost = _residual(task, u, _valued_mask(task), 1.0)
    assert lost == ref_lost == 0
    np.testing.assert_allclose(res, ref_res, rtol=1e-9, atol=1e-13)
    assert (beyond <= 1e-6) == (ref_beyond <= 1e-6)


def test_the_check_takes_the_exact_path_where_z_underflows():
    """A 2,000-cell corridor: the basis columns span exp(-4000), far below the scaled rows' range."""
    g = GridWorld.from_text("$" + "." * 2000 + "$")
    m = g.to_lmdp()
    mt = MultitaskLMDP(presolve(m))
    for r_T in ([10.0, -np.inf], [1.0, 2.0], [1000.0, 0.0]):
        sol = mt.solve_task(np.array(r_T))
        assert_same_check(sol)
        assert sol.converged and sol.underflow == 0


def test_a_state_whose_blend_is_lost_is_counted_as_solve_counts_it():
    g = GridWorld.from_text("$" + "." * 2000 + "$")
    m = g.to_lmdp()
    mt = MultitaskLMDP(presolve(m, Exact("direct")))  # z underflows to 0 far from the goals
    sol = mt.solve_task(np.array([0.0, 0.0]))
    assert_same_check(sol)
    assert sol.underflow > 0 and sol.residual == np.inf and not sol.converged


def test_custom_tasks_with_signed_weights_check_as_solve():
    m = random_model(4, 9, 3, terminal_rewards=True)
    Q = np.array([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    mt = MultitaskLMDP(presolve(m, Q_T=Q))
    r_T = np.log(np.array([0.2, 3.0, 0.1]))  # q_T = Q w with weights of both signs
    w, _ = mt.blend(np.exp(r_T))
    assert np.any(w < 0)
    sol = mt.solve_task(r_T)
    assert_same_check(sol)
    np.testing.assert_allclose(sol.V, solve(m.with_terminal_rewards(r_T), method="newton", tol=1e-14).V,
                               rtol=1e-9)


@pytest.mark.parametrize("strategy", [Exact(), Truncated(margin=50)])
def test_large_grid_check_equals_solves(strategy):
    rng = np.random.default_rng(3)
    cells = np.full((40, 40), ".")
    cells.flat[rng.choice(1600, size=9, replace=False)] = "$"
    cells.flat[rng.choice(1600, size=150, replace=False)] = "#"
    m = GridWorld.from_text("\n".join("".join(r) for r in cells)).to_lmdp()
    mt = MultitaskLMDP(presolve(m, strategy))
    r_T = rng.uniform(-5, 10, m.T.size)
    sol = mt.solve_task(r_T)
    assert sol.method == "multitask"
    assert_same_check(sol)
    np.testing.assert_allclose(sol.V, solve(m.with_terminal_rewards(r_T), method="stable", tol=1e-13).V,
                               rtol=1e-10)


# ---------------------------------------------------------------------------- many tasks at once
def paper_tasks(m: LMDP, n: int, seed: int = 0) -> np.ndarray:
    R = np.random.default_rng(seed).uniform(-3, 3, (n, m.T.size))
    R[2, 0] = -np.inf  # another pattern of rewarding terminals: another group
    R[4] = -np.inf
    R[4, 1] = 0.0
    return R


def assert_batch_is_solve_task(mt: MultitaskLMDP, batch: TaskBatch, R: np.ndarray, **kw) -> None:
    assert len(batch) == R.shape[0]
    for i, sol in enumerate(batch):
        one = mt.solve_task(R[i], **kw)
        np.testing.assert_allclose(sol.V, one.V, rtol=1e-12, atol=1e-13)
        assert sol.converged == one.converged and sol.underflow == one.underflow
        assert sol.method == one.method
        if np.isnan(one.residual):
            assert np.isnan(sol.residual)
        else:  # the same up to the rounding of log z (the blocks' products sum in another order)
            u = one.V[one.model.N] / one.model.temperature
            slack = 1e-13 + ROUNDING * float(np.max(np.abs(u[np.isfinite(u)]), initial=0.0))
            assert abs(sol.residual - one.residual) <= slack
        assert_same_check(sol) if "check" not in kw else None


@pytest.mark.parametrize("chunk", [None, 1, 3])
def test_solve_tasks_equals_solve_task_and_a_flat_solve(chunk):
    g = GridWorld.named("paper")
    m = g.to_lmdp()
    mt = MultitaskLMDP(presolve(m))
    R = paper_tasks(m, 9)
    batch = mt.solve_tasks(R, chunk=chunk)
    assert batch.converged.all() and batch.methods == ("multitask",) * 9
    assert_batch_is_solve_task(mt, batch, R)
    for i in (0, 2, 4):
        np.testing.assert_allclose(batch.V[i], solve(m.with_terminal_rewards(R[i]), method="newton", tol=1e-14).V,
                                   rtol=1e-9, atol=1e-12)
    assert not batch.V.flags.writeable and "9 tasks" in repr(batch)


def test_solve_tasks_unchecked_with_states_out_and_nnls():
    g = GridWorld.named("paper")
    m = g.to_lmdp()
    mt = MultitaskLMDP(presolve(m))
    R = paper_tasks(m, 6)
    full = mt.solve_tasks(R)
    unchecked = mt.solve_tasks(R, check=False)
    assert np.isnan(unchecked.residual).all() and unchecked.converged.all()
    assert_batch_is_solve_task(mt, unchecked, R, check=False)
    states = np.array([g.start, int(m.T[0]), 3])
    some = mt.solve_tasks(R, states=states)
    np.testing.assert_array_equal(some.V, full.V[:, states])
    np.testing.assert_array_equal(some.residual, full.residual)
    with pytest.raises(ValueError, match="states"):
        some.solution(0)
    buf = np.empty((6, m.n_states))
    into = mt.solve_tasks(R, out=buf)
    assert into.V is buf and buf.flags.writeable
    np.testing.assert_array_equal(buf, full.V)
    nn = mt.solve_tasks(R, method="nnls")
    np.testing.assert_allclose(nn.V, full.V, rtol=1e-12)


def test_solve_tasks_with_custom_tasks_warns_once_outside_the_span():
    m = random_model(1, 8, 3, terminal_rewards=True)
    Q = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])  # a 2-dimensional span in R^3
    mt = MultitaskLMDP(presolve(m, Q_T=Q))
    R = m.temperature * np.log(np.array([[2.0, 3.0, 5.0], [1.0, 1.0, 2.0], [1.0, 0.5, 0.1]]))
    with pytest.warns(BlendWarning, match="1 of the 3 tasks lie outside the span") as rec:
        batch = mt.solve_tasks(R)
    assert len(rec) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BlendWarning)
        assert_batch_is_solve_task(mt, batch, R)


def test_solve_tasks_blends_weights_that_underflow_exactly():
    g = GridWorld.from_text("$" + "." * 2000 + "$")
    m = g.to_lmdp()
    mt = MultitaskLMDP(presolve(m))
    R = np.array([[1000.0, 0.0], [1.0, 2.0], [-np.inf, 3.0]])
    batch = mt.solve_tasks(R)
    assert_batch_is_solve_task(mt, batch, R)


def test_solve_tasks_solves_what_a_truncated_basis_misses_flat():
    rng = np.random.default_rng(5)
    cells = np.full((60, 60), ".")
    cells.flat[rng.choice(3600, size=12, replace=False)] = "$"
    m = GridWorld.from_text("\n".join("".join(r) for r in cells)).to_lmdp()
    mt = MultitaskLMDP(presolve(m, Truncated(margin=50)))
    R = np.random.default_rng(0).uniform(-5, 10, (4, m.T.size))
    R[1] = -np.inf
    R[1, 0] = 0.0  # one goal alone: the truncated basis misses it
    with pytest.warns(BlendWarning, match="misses 1 of the 4 tasks"):
        batch = mt.solve_tasks(R)
    assert batch.methods[1] != "multitask" and batch.methods[0] == "multitask"
    for i in range(4):
        ref = solve(m.with_terminal_rewards(R[i]), method="stable", tol=1e-13)
        np.testing.assert_allclose(batch.V[i], ref.V, rtol=1e-9)
    assert batch.converged.all()


def test_solve_tasks_checks_in_z_on_a_grid_and_concludes_the_rows_it_leaves(monkeypatch):
    """On a grid's uniform dynamics a batch task's values and check are one pass in ``z``
    (:func:`lmdp._compose.finish_check`), as :meth:`solve_task`'s; where rows are off by more than
    NEAR_ONE but the task is still accepted (a margin-25 basis: residuals 9e-8 to 2e-7), those
    rows are concluded exactly, and every task is its own solve_task (the flat ones too)."""
    rng = np.random.default_rng(5)
    cells = np.full((30, 30), ".")
    cells.flat[rng.choice(900, size=6, replace=False)] = "$"
    m = GridWorld.from_text("\n".join("".join(r) for r in cells)).to_lmdp()
    mt = MultitaskLMDP(presolve(m, Truncated(margin=25)))
    assert mt._comp().grid is not None
    R = np.random.default_rng(0).uniform(-5, 10, (6, m.T.size))
    passes, concluded = [], []
    fc, cc = _compose.finish_check, _compose.conclude
    monkeypatch.setattr(_compose, "finish_check", lambda *a: passes.append(1) or fc(*a))
    monkeypatch.setattr(_compose, "conclude", lambda *a: concluded.append(a[-1]) or cc(*a))
    with pytest.warns(BlendWarning, match="misses"):
        batch = mt.solve_tasks(R)
    assert len(passes) == 6 and False in concluded  # rows left by the pass in z: concluded from its sums
    ok = [i for i in range(6) if batch.methods[i] == "multitask"]
    assert len(ok) >= 3 and np.max(batch.residual[ok]) > _compose.NEAR_ONE
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BlendWarning)
        assert_batch_is_solve_task(mt, batch, R)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(R_T=np.ones(3)), "one task per row"),
        (dict(R_T=np.ones((2, 2))), "one task per row"),
        (dict(R_T=np.full((2, 3), np.nan)), "NaN"),
        (dict(R_T=np.array([[0.0, 1.0, 2.0], [-np.inf] * 3])), "reward no terminal"),
        (dict(R_T=np.zeros((2, 3)), method="svd"), "unknown blend method"),
        (dict(R_T=np.zeros((2, 3)), states=[0, 99]), "states"),
        (dict(R_T=np.zeros((2, 3)), out=np.empty((3, 3))), "out must be"),
    ],
)
def test_solve_tasks_checks_its_inputs(kw, match):
    mt = MultitaskLMDP(presolve(random_model(2, 6, 3, terminal_rewards=True)))
    with pytest.raises(ValueError, match=match):
        mt.solve_tasks(**kw)
    with pytest.raises(TypeError, match="chunk"):
        mt.solve_tasks(np.zeros((1, 3)), chunk=2.0)


def test_an_empty_batch():
    mt = MultitaskLMDP(presolve(random_model(2, 6, 3, terminal_rewards=True)))
    batch = mt.solve_tasks(np.zeros((0, 3)))
    assert len(batch) == 0 and batch.V.shape == (0, 6)


# ---------------------------------------------------------------------------- the layouts of the passes
def goals_model(size: int, goals: int, seed: int) -> LMDP:
    rng = np.random.default_rng(seed)
    cells = np.full((size, size), ".")
    cells.flat[rng.choice(size * size, size=goals, replace=False)] = "$"
    return GridWorld.from_text("\n".join("".join(r) for r in cells)).to_lmdp()


@pytest.mark.parametrize("close", [False, True])
def test_the_layouts_of_a_grid_give_the_sums_of_the_rows(close):
    """A grid's check runs by diagonals, segments of the other offsets (the rows beside a terminal
    state) and the entries left, and a truncated basis blends by runs of rows: all equal the
    plain row-by-row sums, over any range of rows."""
    if close:  # goals a few cells apart: short segments between them, summed one by one
        cells = np.full((50, 50), ".")
        for r, k in [(10, 10), (10, 13), (30, 5), (40, 40), (40, 41)]:
            cells[r, k] = "$"
        m = GridWorld.from_text("\n".join("".join(r) for r in cells)).to_lmdp()
    else:
        m = goals_model(50, 6, seed=2)
    mt = MultitaskLMDP(presolve(m, Truncated(margin=50)))
    c = mt._comp()
    assert c.dia is not None and c.dia[0].tolist() == [-50, -1, 0, 1, 50] and c.dia[7].size > 0
    assert (c.dia[3].size > 0) == close
    covered = c.dia[1].astype(bool).sum() + c.dia[3].size + c.dia[8].sum()
    assert covered == c.C.size and np.all(c.dia[8] >= _compose.MIN_SEGMENT)
    w = np.random.default_rng(0).uniform(0, 1, m.T.size)
    by_rows, by_runs = np.empty(m.N.size), np.empty(m.N.size)
    _compose.blend_sparse(c.Zr.indptr, c.Zr.indices, c.Zr.data, w, by_rows, 0, m.N.size)
    _compose.blend_runs(*c.runs_by_task, w, by_runs, 0, m.N.size)
    if c.runs_by_task is not None:
        np.testing.assert_allclose(by_runs, by_rows, rtol=1e-14, atol=0)
    pad = c.dia[2]
    a_pad = np.zeros(m.N.size + 2 * pad)
    a_pad[pad:-pad] = by_rows
    dia, csr = np.empty(m.N.size), np.empty(m.N.size)
    _compose.blend_sparse(c.indptr, c.indices, c.C, by_rows, csr, 0, m.N.size)
    _compose.sum_dia(*c.dia, a_pad, dia, 0, m.N.size)
    np.testing.assert_allclose(dia, csr, rtol=1e-14, atol=0)
    lo, hi = 37, m.N.size - 5  # a range that starts and ends inside segments and blocks
    ex = slice(*np.searchsorted(c.dia[3], [lo, hi]))
    part = np.full(m.N.size, np.nan)
    _compose.sum_dia(*c.dia[:3], c.dia[3][ex], c.dia[4][ex], c.dia[5][ex], *c.dia[6:], a_pad, part, lo, hi)
    np.testing.assert_array_equal(part[lo:hi], dia[lo:hi])
    assert MultitaskLMDP(presolve(random_model(0, 12, 3, terminal_rewards=True)))._comp().dia is None  # no main diagonals: by rows


def test_solve_task_is_the_same_whatever_the_layout():
    m = goals_model(40, 5, seed=4)
    r_T = np.random.default_rng(1).uniform(-5, 10, m.T.size)
    mt = MultitaskLMDP(presolve(m, Truncated(margin=50)))
    sol = mt.solve_task(r_T)
    plain = MultitaskLMDP(mt.basis)
    c = plain._comp()
    plain._composer = _compose.cut(replace(c, dia=None, runs_by_task=None), 1)  # rows only
    other = plain.solve_task(r_T)
    np.testing.assert_allclose(sol.V, other.V, rtol=1e-13)
    assert sol.converged == other.converged and abs(sol.residual - other.residual) < 1e-12


def test_threads_compose_side_by_side():
    """Each thread has its own temporaries: tasks composed at once in several threads are each right."""
    from concurrent.futures import ThreadPoolExecutor

    m = goals_model(30, 5, seed=7)
    mt = MultitaskLMDP(presolve(m))
    R = np.random.default_rng(3).uniform(-5, 10, (24, m.T.size))
    alone = [mt.solve_task(r).V for r in R]
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(lambda r: mt.solve_task(r).V, R))
    for a, b in zip(alone, together):
        np.testing.assert_array_equal(a, b)


def walled_model() -> LMDP:
    text = "\n".join(["$....#....", ".##..#.##.", "....$#....", "#####...##", "..O......$", "....######", ".$...#..O."])
    return GridWorld.from_text(text).to_lmdp()


@pytest.mark.parametrize("case", ["exact", "truncated", "runs", "blocks"])
def test_the_parts_of_a_pass_give_the_same_tasks(case):
    """Cut into parts (a thread each, :mod:`lmdp._threads`), a blend, its check and a batch of
    tasks are the same as in one pass: the runs, the truncated basis's runs and the diagonal
    layout's other entries are cut at the parts' boundaries, every row counted once."""
    # "blocks": more rows than one block of the check (lmdp._compose.CHECK_BLOCK), whatever the parts
    m = {"runs": goals_model(50, 6, seed=2), "blocks": goals_model(95, 5, seed=3)}.get(case) or walled_model()
    assert case != "blocks" or m.N.size > 2 * _compose.CHECK_BLOCK
    mt = MultitaskLMDP(presolve(m, Exact() if case in ("exact", "blocks") else
                                Truncated(margin=50 if case == "runs" else 30)))
    assert mt.is_truncated == (case in ("truncated", "runs"))
    assert case != "runs" or mt._comp().runs_by_task is not None
    rng = np.random.default_rng(5)
    R = rng.uniform(-5, 10, (6, m.T.size))
    if case in ("exact", "truncated"):
        R[1, :2] = -np.inf  # some states off the valued ones
    one = MultitaskLMDP(mt.basis)
    one._composer = _compose.cut(one._comp(), 1)
    ref = [one.solve_task(r) for r in R]
    assert all(sol.method == "multitask" for sol in ref)
    ref_batch = one.solve_tasks(R)
    for k in (2, 3, 7):
        many = MultitaskLMDP(mt.basis)
        many._composer = _compose.cut(many._comp(), k)
        assert len(many._composer.parts) == k
        for r, sol in zip(R, ref):
            got = many.solve_task(r)
            np.testing.assert_array_equal(got.V, sol.V)
            assert got.residual == sol.residual and got.converged == sol.converged
        batch = many.solve_tasks(R)
        np.testing.assert_array_equal(batch.V, ref_batch.V)
        np.testing.assert_array_equal(batch.residual, ref_batch.residual)
    np.testing.assert_allclose(ref_batch.V[0], solve(m.with_terminal_rewards(R[0])).V, rtol=1e-9)
    for r, sol in zip(R[:2], ref):  # the check is solve()'s residual
        res, conv, lost = solve_residual(m.with_terminal_rewards(r), sol.V)
        assert abs(sol.residual - res) <= 1e-12 and sol.converged == conv


@pytest.mark.parametrize("which", ["goals", "walled"])
@pytest.mark.parametrize("k", [1, 2, 5, 40])
def test_the_check_inside_the_blend_pass_is_the_check_after_it(k, which):
    """The rows a part checks in its own pass (``Part.inner``: every column inside the part) and the
    rows left between the parts give the residual of a check made after the whole blend, bit for
    bit; with parts too short to have such rows (k = 40) every row is checked after the pass. Where
    the check goes by main diagonals, an inner row reads no other part's values on any of them
    (zero coefficients included: another thread may be writing those values)."""
    m = goals_model(50, 6, seed=2) if which == "goals" else walled_model()
    mt = MultitaskLMDP(presolve(m, Truncated(margin=50)))
    mt._composer = c = _compose.cut(mt._comp(), k)
    first, last = c.span
    n = m.N.size
    for p in c.parts:  # the inner rows read only the part's own rows; the middle row is in them where it can be
        i0, i1 = p.inner[0]
        assert p.lo <= i0 <= i1 <= p.hi
        assert np.all(first[i0:i1] >= p.lo) and np.all(last[i0:i1] < p.hi)
        mid = p.lo + (p.hi - p.lo) // 2
        assert (i0 <= mid < i1) == bool(first[mid] >= p.lo and last[mid] < p.hi)
        if c.dia is not None:
            read = np.arange(i0, i1)[:, None] + c.dia[0][None, :]
            assert np.all(((read >= p.lo) & (read < p.hi)) | (read < 0) | (read >= n))
    if which == "goals":
        assert (k == 40) == all(p.inner[0, 0] == p.inner[0, 1] for p in c.parts)
    rows = np.concatenate([np.arange(*r) for r in np.concatenate([c.between] + [p.inner for p in c.parts])])
    assert np.array_equal(np.sort(rows), np.arange(m.N.size))  # every row checked once
    rng = np.random.default_rng(4)
    for trial in range(4):
        r_T = rng.uniform(-5, 10, m.T.size)
        if trial == 3:
            r_T[:2] = -np.inf
        task = m.with_terminal_rewards(r_T)
        shift = float(np.max(r_T / m.temperature))
        valued = mt._valued(task, r_T)
        w = np.exp(r_T / m.temperature - shift)
        u, a, z, V, checked = mt._composed(w, shift, valued, mt._logb(r_T))
        after = mt._check(r_T, u.copy(), a.copy(), shift, valued)
        assert checked == after and (checked[1] <= 1e-6 or trial == 3)  # trial 3: rows the truncation loses
        if trial < 3:  # the check is solve()'s residual
            sol = mt.solve_task(r_T)
            res, conv, _ = solve_residual(task, sol.V)
            assert sol.method == "multitask" and abs(sol.residual - res) <= 1e-12 and sol.converged == conv


@pytest.mark.parametrize("which", ["open", "goals", "walled"])
def test_the_grid_layout_is_the_bellman_right_hand_side(which):
    """``pc_i sum_d z_{N_i + offsets[d]}`` over the mask's bits is ``(Q Lambda z)_i`` of the
    model's matrix (terminal columns included) for any ``z``: checked against ``P`` itself. A
    map with walls numbers its free cells only, so its rows' offsets vary (15 on the walled
    map, more than a mask byte holds): no layout there."""
    open_map = "\n".join(["$......", ".......", "...$...", ".......", "......$"])
    m = {"open": lambda: GridWorld.from_text(open_map).to_lmdp(), "goals": lambda: goals_model(30, 5, seed=1),
         "walled": walled_model}[which]()
    c = MultitaskLMDP(presolve(m))._comp()
    if which == "walled":
        assert c.grid is None
        return
    assert c.grid is not None
    offsets, mask, pc = c.grid
    z = np.random.default_rng(0).uniform(0.1, 2.0, m.n_states)
    q = np.exp(m.rewards / m.temperature)
    ref = (q[:, None] * m.P.toarray() @ z)[m.N]  # Q Lambda z (uniform passive dynamics: Lambda = P)
    got = np.array([pc[i] * sum(z[m.N[i] + o] for d, o in enumerate(offsets) if mask[i] >> d & 1)
                    for i in range(m.N.size)])
    np.testing.assert_allclose(got, ref, rtol=1e-14)
    assert MultitaskLMDP(presolve(random_model(0, 12, 3, terminal_rewards=True)))._comp().grid is None


@pytest.mark.parametrize("k", [1, 3, 7, 40])
def test_the_check_in_z_is_the_scaled_check(k):
    """The check read from ``z`` over every state (grid layout) gives the scaled check's residual to
    the rounding of ``log z``, solve()'s verdict, and the same rows beyond ``NEAR_ONE`` on a
    perturbed blend; the same whatever the parts."""
    m = goals_model(50, 6, seed=2)
    mt = MultitaskLMDP(presolve(m, Truncated(margin=50)))
    mt._composer = c = _compose.cut(mt._comp(), k)
    assert c.grid is not None
    rng = np.random.default_rng(8)
    for trial in range(3):
        r_T = rng.uniform(-5, 10, m.T.size)
        task = m.with_terminal_rewards(r_T)
        shift = float(np.max(r_T / m.temperature))
        valued = mt._valued(task, r_T)
        w = np.exp(r_T / m.temperature - shift)
        z_T = np.exp(r_T / m.temperature)
        u, a, z, V, in_z = mt._composed(w, shift, valued, mt._logb(r_T), z_T)
        sc = mt._scratch()  # the check in the blend's pass (finish_check) is one check after it, bit for bit
        whole = _compose.check_rows(c, sc, valued, np.array([[0, m.N.size]]), z)
        assert _compose.conclude(c, mt._logb(r_T), shift, u, ROUNDING, sc, whole, False) == in_z
        scaled = mt._check(r_T, u.copy(), a.copy(), shift, valued)
        tol = 8 * ROUNDING * float(np.max(np.abs(u[valued])))  # the rounding of log z
        assert abs(in_z[0] - scaled[0]) <= tol and in_z[2] == scaled[2] == 0
        res, conv, _ = solve_residual(task, V)
        assert abs(in_z[0] - res) <= 1e-12 and (in_z[1] <= 1e-6) == conv
    sol = mt.solve_task(r_T)  # a wrong blend: rows beyond NEAR_ONE, found in z as in the scaled check
    bad = np.array(sol.V)
    bad[m.N[::7]] += 1e-4
    u_bad = bad[m.N] / m.temperature
    with np.errstate(under="ignore"):
        a_bad = np.exp(u_bad - c.s - shift)
    z_bad = np.exp(bad / m.temperature)
    sc = mt._scratch()
    sc.a[:] = a_bad
    got = _compose.conclude(c, mt._logb(r_T), shift, u_bad, ROUNDING, sc,
                            _compose.check_rows(c, sc, valued, np.array([[0, m.N.size]]), z_bad), False)
    ref = mt._check(r_T, u_bad, a_bad, shift, valued)
    assert abs(got[0] - ref[0]) <= 1e-12 * ref[0] + 1e-13 and got[0] > 1e-5 and (got[1] > 1e-6) == (ref[1] > 1e-6)
