"""Basis.updated / MultitaskLMDP.update: the updated basis equals a fresh presolve of the changed model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import lmdp
from lmdp.domains import GridChange, GridWorld
from lmdp.model import LMDP
from lmdp._presolve._update import MergedLogBasis
from toy_models import random_model


def assert_same(up: lmdp.Basis, fresh: lmdp.Basis):
    assert up.model.N.size == fresh.model.N.size and up.n_tasks == fresh.n_tasks
    if fresh.Q_T is None:
        assert up.Q_T is None
    else:
        np.testing.assert_allclose(up.Q_T, fresh.Q_T, rtol=0, atol=0)
    assert isinstance(up.log_Z_N, type(fresh.log_Z_N))
    if isinstance(fresh.log_Z_N, lmdp.basis.SparseLogBasis):
        assert_same_entries(up.log_Z_N, fresh.log_Z_N)
    a, b = up.toarray(), fresh.toarray()
    np.testing.assert_array_equal(np.isneginf(a), np.isneginf(b))
    ok = np.isfinite(b)
    np.testing.assert_allclose(a[ok], b[ok], rtol=1e-8, atol=1e-8)
    assert up.entries == fresh.entries and up.converged
    assert up.strategy == fresh.strategy and fresh.recomputed is None


def assert_same_entries(E, F) -> None:
    """A basis of entries (merged on demand, or not) has the structure of ``F``, to the last bit in
    its counts and structure, read by rows (before any merge) and then as its arrays."""
    assert E.shape == F.shape and E.nnz == F.nnz and E.nbytes == F.nbytes
    np.testing.assert_array_equal(E.column_counts(), np.bincount(F.indices, minlength=F.shape[1]))
    rng = np.random.default_rng(0)
    some = np.unique(rng.integers(0, F.shape[0], size=min(F.shape[0], 7))) if F.shape[0] else np.zeros(0, int)
    for rows in (some, np.arange(F.shape[0])[::-1]):
        got, want = E.row_entries(rows), F.row_entries(rows)
        for x, y in zip(got, want):
            assert np.array_equal(x, y)
    if isinstance(E, MergedLogBasis):
        assert not E.merged  # the reads above merged nothing
    ptr, ind = E.indptr, E.indices  # the arrays: every row merged once
    assert np.array_equal(ptr, F.indptr) and np.array_equal(ind, F.indices)
    assert E.check() is None
    if isinstance(E, MergedLogBasis):
        assert E.merged and not E.indptr.flags.writeable and not E.data.flags.writeable


ROOMS = "\n".join([
    "$..#..$",
    "...#...",
    "#######",
    "...#...",
    "$..#..$",
])


@pytest.mark.parametrize("strategy", [lmdp.Exact(), lmdp.Exact("stable"), lmdp.Truncated(radius=2)])
def test_change_in_one_room_recomputes_its_task_only(strategy):
    grid = GridWorld.from_text(ROOMS)
    basis = lmdp.presolve(grid.to_lmdp(), strategy)
    new = grid.edit(block=[(1, 5)])  # in the top right room
    states = grid.state_map(new)
    up = basis.updated(new.to_lmdp(), states=states)
    assert up.recomputed == 1 and up.n_tasks == 4
    assert_same(up, lmdp.presolve(new.to_lmdp(), strategy))
    assert basis.recomputed is None and basis.model.n_states == grid.n_states  # the old basis is unchanged


@pytest.mark.parametrize("strategy", [lmdp.Exact(), lmdp.Truncated(radius=3)])
def test_new_goal_is_a_new_column_and_a_removed_goal_drops_one(strategy):
    grid = GridWorld.from_text(ROOMS)
    basis = lmdp.presolve(grid.to_lmdp(), strategy)
    g1 = grid.edit(goal=[(3, 1)])  # a second goal in the bottom left room
    s1 = grid.state_map(g1)
    up = basis.updated(g1.to_lmdp(), states=s1)
    assert up.n_tasks == 5 and up.recomputed == 2  # the new goal's task and its neighbour's
    assert_same(up, lmdp.presolve(g1.to_lmdp(), strategy))
    g2 = g1.edit(free=[(0, 6)])  # the top right goal removed
    s2 = g1.state_map(g2)
    up2 = up.updated(g2.to_lmdp(), states=s2)
    assert up2.n_tasks == 4 and up2.recomputed == 0  # its room has no other goal: nothing else moves
    assert_same(up2, lmdp.presolve(g2.to_lmdp(), strategy))


def test_truncated_basis_on_an_open_grid_moves_only_nearby_tasks():
    rng = np.random.default_rng(3)
    cells = np.full((20, 20), ".")
    goals = rng.choice(400, size=12, replace=False)
    cells.flat[goals] = "$"
    grid = GridWorld(cells)
    strategy = lmdp.Truncated(radius=3)
    basis = lmdp.presolve(grid.to_lmdp(), strategy)
    free = [(r, c) for r in range(20) for c in range(20) if cells[r, c] == "."]
    r, c = free[len(free) // 2]
    new = grid.edit(block=[(r, c)])
    states = grid.state_map(new)
    up = basis.updated(new.to_lmdp(), states=states)
    assert 0 <= up.recomputed < 6
    assert_same(up, lmdp.presolve(new.to_lmdp(), strategy))


def test_freed_cell_adds_a_state():
    grid = GridWorld.from_text(ROOMS)
    basis = lmdp.presolve(grid.to_lmdp())
    new = grid.edit(free=[(2, 1)])  # a doorway between the left rooms
    states = grid.state_map(new)
    up = basis.updated(new.to_lmdp(), states=states)
    assert up.model.n_states == grid.n_states + 1 and up.recomputed == 2
    assert_same(up, lmdp.presolve(new.to_lmdp()))


def test_reward_change_and_no_change():
    grid = GridWorld.from_text(ROOMS)
    m = grid.to_lmdp()
    basis = lmdp.presolve(m)
    same = basis.updated(m)
    assert same.recomputed == 0
    np.testing.assert_array_equal(same.log_Z_N, basis.log_Z_N)
    r = m.rewards.copy()
    r[grid.state_of(4, 5)] = -3.0  # bottom right room
    m2 = LMDP(m.P, r, m.terminal)
    up = basis.updated(m2)
    assert up.recomputed == 1
    assert_same(up, lmdp.presolve(m2))
    # terminal rewards are not part of a basis task
    r3 = m.rewards.copy()
    r3[m.T] = [1.0, 2.0, 3.0, 4.0]
    assert basis.updated(LMDP(m.P, r3, m.terminal)).recomputed == 0


def test_temperature_change_moves_every_task():
    grid = GridWorld.from_text(ROOMS)
    basis = lmdp.presolve(grid.to_lmdp())
    hot = GridWorld(grid.cells, temperature=2.0).to_lmdp()
    up = basis.updated(hot)
    assert up.recomputed == 4
    assert_same(up, lmdp.presolve(hot))


def test_margin_truncation_is_presolved_again():
    grid = GridWorld.from_text(ROOMS)
    strategy = lmdp.Truncated(margin=20)
    basis = lmdp.presolve(grid.to_lmdp(), strategy)
    new = grid.edit(block=[(1, 5)])
    states = grid.state_map(new)
    up = basis.updated(new.to_lmdp(), states=states)
    assert up.recomputed == 4
    assert_same(up, lmdp.presolve(new.to_lmdp(), strategy))


def test_general_tasks():
    grid = GridWorld.from_text(ROOMS)
    m = grid.to_lmdp()
    Q = np.array([[1.0, 0.0, 0.5], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.5]])  # terminals x tasks
    basis = lmdp.presolve(m, Q_T=Q)
    # the bottom left goal (T[2]) removed: task 1 (on it alone) is dropped; a new goal appended
    g1 = grid.edit(free=[(4, 0)], goal=[(3, 5)])
    s1 = grid.state_map(g1)
    up = basis.updated(g1.to_lmdp(), states=s1)
    assert up.n_tasks == 3 and up.Q_T.shape == (4, 3)
    assert_same(up, lmdp.presolve(g1.to_lmdp(), Q_T=up.Q_T))
    # a change in the top right room (terminal T[1]) moves task 0 only, the one with weight there
    g2 = grid.edit(block=[(1, 4)])
    s2 = grid.state_map(g2)
    up2 = basis.updated(g2.to_lmdp(), states=s2)
    assert up2.recomputed == 1
    assert_same(up2, lmdp.presolve(g2.to_lmdp(), Q_T=Q))


@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 3), stable=st.booleans())
@settings(max_examples=25)
def test_random_row_changes(seed, k, stable):
    rng = np.random.default_rng(seed)
    m = random_model(int(rng.integers(1000)), n=9, n_T=3)
    strategy = lmdp.Exact("stable" if stable else "direct")
    basis = lmdp.presolve(m, strategy)
    P = m.P.toarray()
    for i in rng.choice(m.N, size=k, replace=False):
        P[i] = rng.random(m.n_states) * (rng.random(m.n_states) < 0.5)
        P[i, m.T[0]] += 0.05
        P[i] /= P[i].sum()
    m2 = LMDP(P, m.rewards, m.terminal, temperature=m.temperature)
    up = basis.updated(m2)
    assert 0 <= up.recomputed <= basis.n_tasks
    assert_same(up, lmdp.presolve(m2, strategy))


@given(seed=st.integers(0, 2**32 - 1), radius=st.one_of(st.none(), st.integers(1, 4)), data=st.data())
@settings(max_examples=25)
def test_random_cell_edits_on_random_maps(seed, radius, data):
    rng = np.random.default_rng(seed)
    cells = np.where(rng.random((6, 7)) < 0.2, "#", ".")
    cells.flat[rng.choice(42, size=3, replace=False)] = "$"
    grid = GridWorld(cells, step_reward=-0.5)
    strategy = lmdp.Exact() if radius is None else lmdp.Truncated(radius=radius)
    basis = lmdp.presolve(grid.to_lmdp(), strategy)
    edits = {}
    for _ in range(data.draw(st.integers(1, 3))):
        r, c = int(rng.integers(6)), int(rng.integers(7))
        edits[(r, c)] = data.draw(st.sampled_from(["#", ".", "$"]))
    try:
        new = grid.apply(GridChange.from_edits((r, c, ch) for (r, c), ch in edits.items()))
    except ValueError as exc:
        if "leaves no goal" in str(exc):
            return
        raise
    states = grid.state_map(new)
    up = basis.updated(new.to_lmdp(), states=states)
    fresh = lmdp.presolve(new.to_lmdp(), strategy)
    assert_same(up, fresh)
    assert up.recomputed <= up.n_tasks


def test_multitask_update_solves_tasks_of_the_changed_model():
    grid = GridWorld.from_text(ROOMS)
    mt = lmdp.MultitaskLMDP(lmdp.presolve(grid.to_lmdp()))
    new = grid.edit(block=[(1, 5)], goal=[(3, 1)])
    states = grid.state_map(new)
    mt2 = mt.update(new.to_lmdp(), states=states)
    assert mt2 is not mt and mt2.n_tasks == 5 and mt2.basis.recomputed == 3  # top right, bottom left, new
    m2 = new.to_lmdp()
    r_T = np.linspace(-1.0, 2.0, m2.T.size)
    sol = mt2.solve_task(r_T)
    ref = lmdp.solve(m2.with_terminal_rewards(r_T)).V
    np.testing.assert_allclose(sol.V, ref, rtol=1e-8, atol=1e-8)
    assert mt.n_tasks == 4  # unchanged


def test_errors():
    grid = GridWorld.from_text(ROOMS)
    basis = lmdp.presolve(grid.to_lmdp())
    with pytest.raises(TypeError, match="model must be an lmdp.LMDP"):
        basis.updated("x")
    with pytest.raises(ValueError, match="give states="):
        basis.updated(GridWorld.open(3, 3).to_lmdp())
    with pytest.raises(ValueError, match="states must be an int array"):
        basis.updated(grid.to_lmdp(), states=np.arange(3))
    m = grid.to_lmdp()
    no_goal = LMDP(m.P[m.N][:, m.N].toarray() / m.P[m.N][:, m.N].toarray().sum(axis=1, keepdims=True),
                   m.rewards[m.N], np.zeros(m.N.size, bool))
    states = np.full(m.n_states, -1)
    states[m.N] = np.arange(m.N.size)
    with pytest.raises(ValueError, match="needs terminal states"):
        basis.updated(no_goal, states=states)
    with pytest.raises(ValueError, match="has no basis"):
        lmdp.MultitaskLMDP(m).update(m)


@pytest.mark.parametrize("reorder", [False, True])
def test_assembled_entries_are_the_dense_assembly(reorder):
    """The kept tasks' old entries (rows renumbered, some dropped) and the solved ones, merged
    row by row; with the old columns in another order, by the insertion sort."""
    from lmdp._presolve._update import _assemble_entries
    from lmdp.basis import SparseLogBasis

    rng = np.random.default_rng(3)
    n_old, K_old, n_new = 30, 9, 28
    dense_old = np.where(rng.random((n_old, K_old)) < 0.4, rng.normal(size=(n_old, K_old)), -np.inf)
    L = SparseLogBasis.from_dense(dense_old)
    K = 10
    src = rng.permutation(np.r_[np.arange(K_old), [-1]])[:K] if reorder else np.r_[np.arange(K_old), -1]
    todo = np.sort(np.r_[np.flatnonzero(src < 0), rng.choice(np.flatnonzero(src >= 0), 2, replace=False)])
    kept = np.setdiff1d(np.flatnonzero(src >= 0), todo)
    row_src = np.r_[rng.permutation(n_old)[:n_new - 2], [-1, -1]]
    dense_sub = np.where(rng.random((n_new, todo.size)) < 0.5, rng.normal(size=(n_new, todo.size)), -np.inf)

    class Sub:
        log_Z_N = SparseLogBasis.from_dense(dense_sub)

    got = _assemble_entries(L, Sub, row_src, src, kept, todo, (n_new, K))
    want = np.full((n_new, K), -np.inf)
    have = row_src >= 0
    want[np.ix_(np.flatnonzero(have), kept)] = dense_old[np.ix_(row_src[have], src[kept])]
    want[:, todo] = dense_sub
    assert got.check() is None
    assert np.array_equal(got.toarray(), want)
    assert got.indptr.flags.owndata and got.indices.flags.owndata and got.data.flags.owndata


def test_an_updated_truncated_basis_saves_and_loads_as_the_fresh_presolve(tmp_path):
    grid = GridWorld.from_text(ROOMS)
    basis = lmdp.presolve(grid.to_lmdp(), lmdp.Truncated(radius=3))
    cells = np.array(grid.cells, copy=True)
    cells[1, 1] = "#"
    new = GridWorld(cells)
    up = basis.updated(new.to_lmdp(), states=grid.state_map(new))
    assert isinstance(up.log_Z_N, MergedLogBasis) and not up.log_Z_N.merged
    path = lmdp.save(tmp_path / "up.npz", up)
    back = lmdp.load(path)
    fresh = lmdp.presolve(new.to_lmdp(), lmdp.Truncated(radius=3))
    for name in ("indptr", "indices", "data"):
        assert np.array_equal(getattr(back.log_Z_N, name), getattr(fresh.log_Z_N, name))
