"""Hierarchical LMDPs (4.2): augmentation, P_SS and P_ST against the dense formulas, Algorithm 3 runs."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import pytest

from lmdp.domains import GridWorld
from lmdp.hierarchy import HierarchicalLMDP, LocalHierarchicalLMDP, augment, higher_layer, place_subtasks


def test_augment_adds_absorbing_subtask_states():
    m = GridWorld.from_text("X..\n...\n..$\n").to_lmdp()
    sites = [1, 4]
    aug = augment(m, sites, exit_probability=0.2)
    assert aug.n_states == m.n_states + 2
    assert aug.terminal[-2:].all()
    P = aug.P.toarray()
    np.testing.assert_allclose(P[1, m.n_states], 0.2)
    np.testing.assert_allclose(P[1, : m.n_states], 0.8 * m.P.toarray()[1])
    np.testing.assert_allclose(P[0, : m.n_states], m.P.toarray()[0])  # not a site: unchanged
    np.testing.assert_allclose(P[-1], np.eye(aug.n_states)[-1])


def test_higher_layer_matches_dense_formulas():
    m = GridWorld.from_text("X.O.\n....\n...$\n").to_lmdp()
    sites = np.array([1, 5, 7])
    aug = augment(m, sites, exit_probability=0.15)
    top, H = higher_layer(aug, m.n_states, sites)
    P = aug.P.toarray()
    N, T = aug.N, aug.T
    G = np.linalg.inv(np.eye(N.size) - P[np.ix_(N, N)])
    S_cols = np.arange(m.n_states, aug.n_states)
    T_base = T[T < m.n_states]
    pos = {s: i for i, s in enumerate(N)}
    E = np.zeros((sites.size, N.size))
    E[np.arange(sites.size), [pos[s] for s in sites]] = 1.0
    P_SS = E @ G @ P[np.ix_(N, S_cols)]  # (4.2.1), row convention: start at the site
    P_ST = E @ G @ P[np.ix_(N, T_base)]  # (4.2.2)
    dense = np.hstack([P_SS, P_ST])
    dense /= dense.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(H.toarray(), dense, atol=1e-12)
    assert top.n_states == sites.size + T_base.size
    assert top.terminal[sites.size:].all() and not top.terminal[: sites.size].any()
    np.testing.assert_allclose(top.P.toarray().sum(axis=1), 1.0)


def test_place_subtasks_every_log_n_states():
    m = GridWorld.open(20, 20).to_lmdp()
    s = place_subtasks(m)
    assert s.size == pytest.approx((m.n_states - 1) / round(np.log(m.n_states)), abs=1)
    assert not m.terminal[s].any()
    assert place_subtasks(m, spacing=50).size == 8


@pytest.fixture(scope="module")
def paper_h():
    return HierarchicalLMDP.from_grid(GridWorld.named("paper")).presolve()


def test_hlmdp_reaches_the_goal_on_paper(paper_h):
    runs = [paper_h.run(rng=s) for s in range(100)]
    assert sum(r.reached_goal for r in runs) >= 99  # measured: 100 of 100
    assert all(r.trajectory[0] == paper_h.grid.start for r in runs)
    assert any(r.events for r in runs)  # the layer above is consulted
    r = runs[0]
    assert r.total_reward == pytest.approx(-(len(r.trajectory) - 1) + 10.0)


def test_same_seed_same_run(paper_h):
    a, b = paper_h.run(rng=3), paper_h.run(rng=3)
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
    assert a.events == b.events


def test_three_layer_stack_runs_and_reaches_the_goal():
    g = GridWorld.named("rooms4")
    h = HierarchicalLMDP.from_grid(g, layers=2).presolve()
    assert len(h.layers) == 2
    runs = [h.run(rng=s) for s in range(10)]
    assert all(r.reached_goal for r in runs)


def test_errors():
    m = GridWorld.named("tiny").to_lmdp()
    with pytest.raises(ValueError, match="non-terminal"):
        augment(m, [int(m.T[0])])
    with pytest.raises(ValueError, match="exit_probability"):
        augment(m, [0], exit_probability=1.0)
    with pytest.raises(ValueError, match="distinct"):
        augment(m, [0, 0])
    with pytest.raises(ValueError, match="at least one"):
        HierarchicalLMDP(m, [])
    with pytest.raises(ValueError, match="start"):
        HierarchicalLMDP(m, [[0]]).run()


def test_rooms_generator():
    g = GridWorld.rooms(3, 4, rng=1)
    assert g.shape == (14, 14)
    assert len(g.subtasks) == 2 * 3 * 2  # one doorway per pair of neighbouring rooms
    assert g.cells[0, 0] == "X" and g.cells[-1, -1] == "$"
    assert GridWorld.rooms(3, 4, rng=1).to_text() == g.to_text()
    assert GridWorld.rooms(3, 4, rng=2).to_text() != g.to_text()
    with pytest.raises(ValueError, match="room_size"):
        GridWorld.rooms(2, 1)


@pytest.mark.parametrize("mode", ["value", "policy"])
def test_hlmdp_crosses_a_rooms_map(mode):
    g = GridWorld.rooms(8, 6, rng=2)
    h = HierarchicalLMDP.from_grid(g, subtask_rewards=mode).presolve()  # subtasks at the doorways
    assert h.layers[0].n_subtasks == len(g.subtasks)
    runs = [h.run(rng=s) for s in range(10)]
    assert all(r.reached_goal for r in runs)  # measured: 20 of 20 for both modes


@pytest.mark.slow
def test_shuttling_without_forgetting_is_possible():
    g = GridWorld.rooms(4, 5, rng=0)
    h = HierarchicalLMDP.from_grid(g, subtask_rewards="policy", forget_visited=False).presolve()
    runs = [h.run(rng=s, max_steps=3000) for s in range(10)]
    ks = [e[2] for e in max(runs, key=lambda r: len(r.events)).events]
    # some run goes back and forth between two subtasks: A, B, A, B
    assert any(ks[i] == ks[i + 2] and ks[i + 1] == ks[i + 3] for i in range(len(ks) - 3))


def test_radius_basis_equals_a_sparse_solve_on_each_neighbourhood():
    """basis_block's hop-limited solves against scipy's LU on the explicit subsystem."""
    import scipy.sparse.linalg as spla

    from lmdp import _kernels
    from lmdp._positive import solve_basis
    from lmdp.multitask import task_sources

    g = GridWorld.from_text("$" + "." * 300 + "$")
    m = g.to_lmdp()
    s = m.log_system
    ptr, rows, logb = task_sources(m)
    cp, r, v = solve_basis(s, ptr, rows, logb, tol=1e-12, max_hops=40, dense=False, workers=2).log_X
    A = sp.csr_matrix((np.exp(s.logdata), s.indices, s.indptr), shape=(s.logb.size,) * 2)
    for k in range(2):
        b = np.zeros(s.logb.size)
        b[rows[ptr[k]:ptr[k + 1]]] = np.exp(logb[ptr[k]:ptr[k + 1]])
        src = b > 0
        d = _kernels.hop_distance(s.indptr, s.indices, src, np.ones(s.logb.size, np.bool_))
        keep = np.flatnonzero((d >= 0) & (d <= 40))
        x = spla.spsolve((sp.identity(keep.size) - A[keep][:, keep]).tocsc(), b[keep])
        got = np.full(s.logb.size, -np.inf)
        got[r[cp[k]:cp[k + 1]]] = v[cp[k]:cp[k + 1]]
        np.testing.assert_array_equal(np.flatnonzero(np.isfinite(got)), np.sort(keep))
        np.testing.assert_allclose(got[keep], np.log(x), rtol=1e-10)


@pytest.mark.parametrize("name", ["paper", "rooms"])
def test_local_hierarchy_follows_the_optimal_policy(name):
    from lmdp.hierarchy import LocalHierarchicalLMDP
    from lmdp.solve import solve

    g = GridWorld.named("paper") if name == "paper" else GridWorld.rooms(10, 9, rng=3)
    h = LocalHierarchicalLMDP.from_grid(g).presolve()
    runs = [h.run(rng=s) for s in range(20)]
    assert all(r.reached_goal for r in runs)  # measured: 20 of 20 on both
    flat = solve(g.to_lmdp())
    flat_len = np.mean([len(flat.sample(g.start, rng=s)) - 1 for s in range(200)])
    # the composed layer above makes the blended base policy (nearly) the optimal one
    assert np.mean([r.steps for r in runs]) == pytest.approx(flat_len, rel=0.15)
    if name == "rooms":  # local: far fewer entries than the dense basis
        assert h.basis_entries < 0.5 * h.aug.n_states * h.aug.T.size


def test_local_hierarchy_same_seed_same_run():
    from lmdp.hierarchy import LocalHierarchicalLMDP

    h = LocalHierarchicalLMDP.from_grid(GridWorld.rooms(4, 5, rng=0)).presolve()
    a, b = h.run(rng=5), h.run(rng=5)
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
    with pytest.raises(ValueError, match="radius"):
        LocalHierarchicalLMDP(GridWorld.named("tiny").to_lmdp(), [0], radius=0)


@pytest.fixture(scope="module")
def tiny_hierarchies():
    g = GridWorld.named("paper")
    return [HierarchicalLMDP.from_grid(g).presolve(), LocalHierarchicalLMDP.from_grid(g).presolve()]


@pytest.mark.parametrize("start, error, match", [
    (-5, ValueError, "out of range"), (10**9, ValueError, "out of range"), (2.5, TypeError, "integer"),
    (True, TypeError, "integer"), (np.nan, TypeError, "integer"),
])
def test_run_checks_its_start(tiny_hierarchies, start, error, match):
    for h in tiny_hierarchies:
        with pytest.raises(error, match=match):
            h.run(start=start)


def test_run_checks_max_steps_and_r_T(tiny_hierarchies):
    for h in tiny_hierarchies:
        n_T = h.base.T.size
        with pytest.raises(ValueError, match="max_steps must be an integer >= 0"):
            h.run(max_steps=-1)
        with pytest.raises(ValueError, match=rf"r_T must have shape \({n_T},\)"):
            h.run(np.zeros(n_T + 1))
        with pytest.raises(ValueError, match="NaN"):
            h.run(np.full(n_T, np.nan))
        r = h.run(max_steps=0)
        assert r.trajectory.tolist() == [h.grid.start] and r.steps == 0


# ---------------------------------------------------------------------------- the interface both share
def test_both_hierarchies_share_presolve_and_run():
    import inspect

    for name in ("presolve", "run"):
        a = inspect.signature(getattr(HierarchicalLMDP, name))
        b = inspect.signature(getattr(LocalHierarchicalLMDP, name))
        assert a == b, name
    run = inspect.signature(HierarchicalLMDP.run).parameters
    assert run["rng"].default is None and run["max_steps"].default == 100_000 and run["seed"].default is None
    assert inspect.signature(HierarchicalLMDP.presolve).parameters["tol"].default == 1e-11


@pytest.mark.parametrize("cls", [HierarchicalLMDP, LocalHierarchicalLMDP])
def test_run_before_presolve_is_an_error_and_never_presolves(cls):
    g = GridWorld.named("paper")
    h = cls.from_grid(g)
    assert h.grid is g and not h.is_presolved and h.bases == () and h.presolve_seconds is None
    with pytest.raises(ValueError, match=r"not presolved: call presolve\(\) first"):
        h.run(rng=0)
    assert not h.is_presolved  # run did not presolve behind the user's back
    assert h.presolve() is h and h.is_presolved and len(h.bases) >= 1
    assert all(b.converged for b in h.bases)
    assert h.run(rng=0).reached_goal


def test_the_local_basis_exists_with_the_object_and_says_when_it_is_not_solved():
    h = LocalHierarchicalLMDP.from_grid(GridWorld.named("paper"))
    assert h.basis is None
    for attr in ("log_Z", "basis_entries", "presolve_converged"):
        with pytest.raises(ValueError, match="call presolve"):
            getattr(h, attr)
    h.presolve()
    assert h.basis.truncated and h.basis.strategy.radius == h.radius
    assert h.basis_entries == h.log_Z.nnz == h.basis.entries and h.presolve_converged


@pytest.mark.parametrize("cls", [HierarchicalLMDP, LocalHierarchicalLMDP])
def test_rng_is_reproducible_and_seed_is_its_deprecated_name(cls):
    h = cls.from_grid(GridWorld.rooms(4, 5, rng=0)).presolve()
    a, b = h.run(rng=7), h.run(rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
    with pytest.warns(DeprecationWarning, match="seed= is deprecated, use rng="):
        c = h.run(seed=7)
    np.testing.assert_array_equal(a.trajectory, c.trajectory)
    with pytest.raises(TypeError, match="rng= only"):
        h.run(rng=1, seed=1)


@pytest.mark.parametrize("cls", [HierarchicalLMDP, LocalHierarchicalLMDP])
def test_presolve_reports_progress_per_layer(cls):
    from lmdp._callbacks import Progress

    seen = []
    h = cls.from_grid(GridWorld.named("paper"), **({"layers": 2} if cls is HierarchicalLMDP else {}))
    h.presolve(callback=seen.append, workers=1)
    assert all(isinstance(p, Progress) and p.stage == "presolve" for p in seen)
    # log-domain solves report their blocks; an exact layer solved by one LU reports nothing
    assert cls is HierarchicalLMDP or {p.detail for p in seen} == {"layer 1 of 1"}
    with pytest.raises(ValueError, match="not both"):
        h.presolve(workers=1, client=object())


def test_a_hierarchy_built_by_hand_takes_its_grid_in_the_constructor():
    g = GridWorld.named("paper")
    m = g.to_lmdp()
    sites = [g.state_of(r, c) for r, c in g.subtasks]
    h = HierarchicalLMDP(m, [sites], grid=g).presolve()
    assert h.run(rng=1).trajectory[0] == g.start
    assert HierarchicalLMDP(m, [sites]).grid is None


def test_run_says_whether_it_reached_a_terminal_and_a_goal(tiny_hierarchies):
    for h in tiny_hierarchies:
        r = h.run(rng=0)
        assert r.reached_terminal and r.reached_goal
        r = h.run(rng=0, max_steps=1)
        assert not r.reached_terminal and not r.reached_goal
