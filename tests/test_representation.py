"""lmdp.DefaultRepresentation (Piray & Daw 2021) against a fresh inverse and a fresh lmdp.solve."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

import lmdp
from conftest import lmdp_cases
from lmdp import representation as rep
from lmdp.domains import GridWorld
from lmdp.model import LMDP
from lmdp.representation import DefaultRepresentation


def fresh_M(model: LMDP) -> np.ndarray:
    """``(diag(exp(-r_N / T)) - Lambda_NN)^-1`` by numpy, rows of ``q = 0`` the identity."""
    N = model.N
    u = model.rewards[N] / model.temperature
    L = model.Lambda[N][:, N].toarray()
    never = ~np.isfinite(u)
    A = np.diag(np.exp(-np.where(never, 0.0, u))) - np.where(never[:, None], 0.0, L)
    return np.linalg.inv(A)


def as_M(dr: DefaultRepresentation) -> np.ndarray:
    return dr.M if dr.method == "dense" else dr.dot(np.eye(dr.model.N.size))


def assert_M(dr: DefaultRepresentation, model: LMDP, rtol: float = 1e-10):
    ref = fresh_M(model)
    got = as_M(dr)
    assert got.shape == ref.shape
    scale = max(float(np.max(np.abs(ref), initial=0.0)), 1e-300)
    assert float(np.max(np.abs(got - ref), initial=0.0)) <= rtol * scale


def assert_V(sol: lmdp.Solution, model: LMDP):
    ref = lmdp.solve(model, method="newton", tol=1e-13).V
    np.testing.assert_array_equal(np.isneginf(sol.V), np.isneginf(ref))
    ok = np.isfinite(ref)
    np.testing.assert_allclose(sol.V[ok], ref[ok], rtol=1e-8, atol=1e-8 * model.temperature)


def random_model(rng: np.random.Generator, n: int, n_T: int, *, density: float = 0.5) -> LMDP:
    """Dense random LMDP, last ``n_T`` states terminal, strictly negative rewards on N (never singular)."""
    P = rng.random((n, n)) * (rng.random((n, n)) < density)
    P[np.arange(n), rng.integers(0, n, n)] += 0.1  # no empty row
    terminal = np.arange(n) >= n - n_T
    P[terminal] = 0.0
    P[terminal, terminal] = 1.0
    P /= P.sum(axis=1, keepdims=True)
    r = np.where(terminal, rng.uniform(-1, 1, n), -rng.uniform(0.05, 2, n))
    return LMDP(P, r, terminal, temperature=float(rng.uniform(0.5, 2)))


def changed_rows(rng: np.random.Generator, model: LMDP, k: int, *, rewards: bool) -> tuple[LMDP, np.ndarray]:
    """``model`` with ``k`` non-terminal rows of ``P`` (and optionally their rewards) redrawn."""
    P = model.P.toarray()
    n = model.n_states
    rows = rng.choice(model.N, size=min(k, model.N.size), replace=False)
    for i in rows:
        P[i] = rng.random(n) * (rng.random(n) < 0.5)
        P[i, rng.integers(0, n)] += 0.1
        P[i] /= P[i].sum()
    r = model.rewards.copy()
    if rewards:
        r[rows] = -rng.uniform(0.05, 2, rows.size)
    return LMDP(P, r, model.terminal, temperature=model.temperature), rows


# ------------------------------------------------------------------ the representation itself
@pytest.mark.parametrize("method", ["dense", "sparse"])
@given(case=st.one_of(lmdp_cases(max_states=7), lmdp_cases(max_states=7, transition_rewards=True)))
@settings(max_examples=30)
def test_build_equals_fresh_inverse_and_solve(method, case):
    dr = DefaultRepresentation(case.model, method=method)
    assert dr.method == method and dr.rank == 0 and dr.last_rank == 0
    assert dr.how == ("dense inverse" if method == "dense" else "sparse LU")
    assert_M(dr, case.model)
    sol = dr.solve()
    assert sol.method.startswith("default representation") and sol.seconds >= 0
    assert_V(sol, case.model)


@pytest.mark.parametrize("method", ["dense", "sparse"])
@given(case=lmdp_cases(max_states=7), data=st.data())
@settings(max_examples=30)
def test_new_terminal_rewards(method, case, data):
    """New goals: z_N = M P_NT q_T for other terminal rewards (-inf switches a goal off)."""
    nT = case.T.size
    r_T = np.array(data.draw(st.lists(st.one_of(st.floats(-3, 3), st.just(-np.inf)), min_size=nT, max_size=nT)))
    dr = DefaultRepresentation(case.model, method=method)
    sol = dr.solve(r_T)
    task = case.model.with_terminal_rewards(r_T)
    np.testing.assert_array_equal(sol.V[case.T], r_T)
    assert_V(sol, task)


def test_terminal_rewards_do_not_overflow():
    m = GridWorld.open(4, 4, goal=(0, 0), goal_reward=5000.0).to_lmdp()
    sol = DefaultRepresentation(m).solve()
    ref = lmdp.solve(m).V
    np.testing.assert_allclose(sol.V, ref, rtol=1e-12)


# ------------------------------------------------------------------ Woodbury updates
@pytest.mark.parametrize("method", ["dense", "sparse"])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 12), k=st.integers(1, 4), rewards=st.booleans(),
       steps=st.integers(1, 3))
@settings(max_examples=40)
def test_row_changes_equal_a_fresh_inverse(method, seed, n, k, rewards, steps):
    rng = np.random.default_rng(seed)
    model = random_model(rng, n, max(1, n // 4))
    dr = DefaultRepresentation(model, method=method, max_rank=64)
    total = 0
    for _ in range(steps):
        model, rows = changed_rows(rng, model, k, rewards=rewards)
        dr = dr.update(model)
        assert dr.model is model
        assert dr.last_rank <= rows.size  # a redrawn row may come out the same
        total += dr.last_rank
        assert dr.rank == total and (dr.how == f"woodbury rank {dr.last_rank}" or dr.how == "unchanged")
        assert_M(dr, model)
        assert_V(dr.solve(), model)


@pytest.mark.parametrize("method", ["dense", "sparse"])
def test_grid_barrier_goal_and_freed_cells(method):
    grid = GridWorld.open(9, 9, goal=(0, 0))
    dr = DefaultRepresentation(grid.to_lmdp(), method=method, max_rank=200)
    # a barrier of 5 cells: only the rows of their neighbours change (the blocked rows are kept)
    g1 = grid.edit(block=[(4, c) for c in range(1, 6)])
    s1 = grid.state_map(g1)
    d1 = dr.update(g1.to_lmdp(), states=s1)
    assert d1.how == "woodbury rank 12" and d1.last_rank == 12  # 5 above, 5 below, 2 at the ends
    assert_M(d1, g1.to_lmdp())
    assert_V(d1.solve(), g1.to_lmdp())
    # a new goal (a state becomes terminal) and a freed cell (a state is added)
    g2 = g1.edit(goal=[(8, 8)], free=[(4, 3)])
    s2 = g1.state_map(g2)
    d2 = d1.update(g2.to_lmdp(), states=s2)
    assert d2.how.startswith("woodbury") and d2.model.N.size == g2.to_lmdp().N.size
    assert_M(d2, g2.to_lmdp())
    assert_V(d2.solve(), g2.to_lmdp())
    # the first goal removed (a terminal state becomes non-terminal)
    g3 = g2.edit(free=[(0, 0)])
    s3 = g2.state_map(g3)
    d3 = d2.update(g3.to_lmdp(), states=s3)
    assert_M(d3, g3.to_lmdp())
    assert_V(d3.solve(), g3.to_lmdp())
    assert d3.rank == d1.last_rank + d2.last_rank + d3.last_rank
    # the old representations are unchanged
    assert_M(dr, grid.to_lmdp())
    assert_M(d1, g1.to_lmdp())
    # no change
    same = d3.update(g3.to_lmdp())
    assert same.how == "unchanged" and same.last_rank == 0 and same.rank == d3.rank
    assert d3.memory_bytes > 0 and "woodbury" in d3.solve().method


@pytest.mark.parametrize("method", ["dense", "sparse"])
def test_rebuilds_past_max_rank(method):
    grid = GridWorld.open(6, 6, goal=(0, 0))
    dr = DefaultRepresentation(grid.to_lmdp(), method=method, max_rank=3)
    g1 = grid.edit(block=[(3, c) for c in range(0, 3)])
    s1 = grid.state_map(g1)
    d1 = dr.update(g1.to_lmdp(), states=s1)
    assert d1.how.startswith("rebuilt (rank") and d1.rank == 0
    assert_M(d1, g1.to_lmdp())
    assert_V(d1.solve(), g1.to_lmdp())


def test_reward_change_and_minus_inf_rewards():
    grid = GridWorld.open(5, 5, goal=(0, 0))
    m = grid.to_lmdp()
    dr = DefaultRepresentation(m)
    r = m.rewards.copy()
    r[m.N[[3, 7]]] = [-4.0, -np.inf]  # a costly state and one never entered
    m2 = LMDP(m.P, r, m.terminal, temperature=m.temperature)
    d2 = dr.update(m2)
    assert d2.last_rank == 2
    assert_M(d2, m2)
    assert_V(d2.solve(), m2)
    assert d2.solve().V[m.N[7]] == -np.inf


def test_underflow_is_reported_not_hidden():
    # a corridor of 900 cells at step reward -1: z far from the goal is below the double range
    m = GridWorld.from_text("$" + "." * 900).to_lmdp()
    sol = DefaultRepresentation(m, method="sparse").solve()
    assert sol.underflow > 0 and not sol.converged


# ------------------------------------------------------------------ errors
@pytest.fixture(scope="module")
def small():
    return GridWorld.open(3, 3, goal=(0, 0)).to_lmdp()


def test_errors(small, monkeypatch):
    with pytest.raises(TypeError, match="needs an lmdp.LMDP"):
        DefaultRepresentation("model")
    with pytest.raises(ValueError, match="unknown method 'lu'"):
        DefaultRepresentation(small, method="lu")
    with pytest.raises(TypeError, match="force must be True or False"):
        DefaultRepresentation(small, force=1)
    with pytest.raises(ValueError, match="max_rank must be an integer >= 0"):
        DefaultRepresentation(small, max_rank=-1)
    monkeypatch.setattr(rep, "DENSE_LIMIT", 4)
    with pytest.raises(ValueError, match=r"takes .* GB \(8 n\^2 bytes\).*use method='sparse'"):
        DefaultRepresentation(small, method="dense")
    assert DefaultRepresentation(small, method="dense", force=True).M.shape == (8, 8)
    monkeypatch.undo()
    big = LMDP(small.P, np.where(small.terminal, 0.0, -800.0), small.terminal)
    with pytest.raises(ValueError, match=r"needs \|r / temperature\| <= 700.*use lmdp.solve"):
        DefaultRepresentation(big)
    dr = DefaultRepresentation(small)
    with pytest.raises(ValueError, match="overflow|700"):
        dr.update(big)
    with pytest.raises(ValueError, match=r"r_T must have shape \(1,\)"):
        dr.solve([0.0, 1.0])
    with pytest.raises(ValueError, match="must not be NaN"):
        dr.solve([np.nan])
    with pytest.raises(ValueError, match=r"B must have shape \(8,\)"):
        dr.dot(np.ones(3))
    with pytest.raises(ValueError, match="holds no dense M"):
        DefaultRepresentation(small, method="sparse").M  # noqa: B018
    with pytest.raises(TypeError, match="update needs an lmdp.LMDP"):
        dr.update(None)


def test_state_map_errors(small):
    dr = DefaultRepresentation(small)
    other = GridWorld.open(3, 4, goal=(0, 0)).to_lmdp()
    with pytest.raises(ValueError, match="give states="):
        dr.update(other)
    with pytest.raises(ValueError, match=r"states must be an int array of shape \(9,\)"):
        dr.update(other, states=np.arange(5))
    with pytest.raises(ValueError, match=r"states must be an int array"):
        dr.update(other, states=np.arange(9.0))
    with pytest.raises(ValueError, match=r"new indices in \[0, 12\) or -1"):
        dr.update(other, states=np.arange(9) + 4)
    with pytest.raises(ValueError, match="two old states to the same new state 0"):
        dr.update(other, states=np.zeros(9, dtype=int))


def test_sparse_dot_and_repr(small):
    dr = DefaultRepresentation(small, method="sparse")
    B = np.arange(16.0).reshape(8, 2)
    np.testing.assert_allclose(dr.dot(B), fresh_M(small) @ B, rtol=1e-12)
    np.testing.assert_allclose(dr.dot(B[:, 0]), fresh_M(small) @ B[:, 0], rtol=1e-12)
    assert "DefaultRepresentation(sparse" in repr(dr)


def test_sparse_default_update_refactorizes_beyond_break_even(small):
    dr = DefaultRepresentation(small, method="sparse")
    dr._break_even = 0.5  # any change costs more than a factorization
    m2, _ = changed_rows(np.random.default_rng(0), small, 1, rewards=True)
    out = dr.update(m2)
    assert out.how.startswith("rebuilt (rank 1: a new sparse LU is cheaper")
    assert_M(out, m2)


def test_lazy_export():
    assert lmdp.DefaultRepresentation is DefaultRepresentation
    assert "DefaultRepresentation" in lmdp.__all__ and "DefaultRepresentation" in dir(lmdp)


def test_sparse_matrix_model_and_transition_rewards():
    P = sp.csr_matrix(np.array([[0.2, 0.5, 0.3], [0.4, 0.2, 0.4], [0.0, 0.0, 1.0]]))
    R = sp.csr_matrix(np.array([[0.1, -0.3, 0.2], [0.0, -1.0, 0.5], [0.0, 0.0, 0.0]]))
    m = LMDP(P, [-0.5, -0.2, 1.0], [False, False, True], temperature=0.7, transition_rewards=R)
    dr = DefaultRepresentation(m)
    assert_M(dr, m)
    assert_V(dr.solve(), m)
