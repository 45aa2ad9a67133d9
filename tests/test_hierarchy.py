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


# ---------------------------------------------------------------------------- a hierarchy on every map
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from lmdp.experiments.random_maps import MapSpec, draw_maps, hierarchy_outcome, outcome_table  # noqa: E402

#: dead regions: a walled-in free cell (5, 5), a closed region with S cells (rows 6-7), the
#: walled S at (0, 8), cells that reach only holes ((6, 4)) or are enclosed by them ((7, 6), (7, 8))
EDGE_MAPS = {
    "dead regions": "X.....#.S\n.##.#.###\n.#.#.....\n.S.....O.\n...#O#.O$\n#####.###\n.S.#.#OOO\n..S#OO.O.\n",
    "no S": "X...#...\n.##...#.\n...O..#$\n",
    "start walled in": "X#....\n##.S..\n...O.$\n",
    "start among holes": ".O...S\nOXO...\n.O..O$\n",
    "start in a region without a goal": "X.S#..\n...#.S\n####.$\n",
}
REACHABLE = {"dead regions", "no S"}


def _hierarchies(grid, **kw):
    return [HierarchicalLMDP.from_grid(grid, **kw).presolve(), HierarchicalLMDP.from_grid(grid, replan="obliged", **kw).presolve(),
            LocalHierarchicalLMDP.from_grid(grid, **kw).presolve()]


@pytest.mark.parametrize("name", list(EDGE_MAPS))
def test_every_map_builds_both_hierarchies_and_runs(name):
    g = GridWorld.from_text(EDGE_MAPS[name])
    for h in _hierarchies(g):
        runs = [h.run(rng=s) for s in range(5)]
        if name in REACHABLE:
            assert all(r.reached_goal and r.outcome == "goal" for r in runs), (type(h).__name__, [r.outcome for r in runs])
        else:  # the run says so and ends: no walk to max_steps
            assert all(r.outcome == "unreachable" and not r.reached_goal and not r.reached_terminal and r.steps == 0
                       for r in runs)


def test_the_issue_maps_build_and_reach_the_goal():
    """``GridWorld.random(15, 20, p_hole=0.03)``: 20 of 30 raised 'Factor is exactly singular'."""
    for s in range(30):
        g = GridWorld.random(15, 20, p_hole=0.03, rng=s)
        for h in (HierarchicalLMDP.from_grid(g).presolve(), LocalHierarchicalLMDP.from_grid(g).presolve()):
            assert h.run(rng=s).reached_goal, (s, type(h).__name__)


def test_subtask_cells_in_dead_regions_are_sites_without_value():
    g = GridWorld.from_text(EDGE_MAPS["dead regions"])
    h = HierarchicalLMDP.from_grid(g).presolve()
    from lmdp.solve import solve

    V = solve(h.top.with_terminal_rewards(h.base.rewards[h.base.T])).V[: h.layers[0].n_subtasks]
    dead = [i for i, (r, c) in enumerate(g.subtasks) if r >= 6 or (r, c) == (0, 8)]
    assert dead and np.all(np.isneginf(V[dead])) and np.all(np.isfinite(np.delete(V, dead)))


def _map_specs(max_h, max_w):
    return st.builds(MapSpec, height=st.integers(10, max_h), width=st.integers(10, max_w),
                     p_obstacle=st.floats(0.0, 0.35), p_hole=st.floats(0.0, 0.08), seed=st.integers(0, 2**31 - 1))


def _check_outcome(o, runs):
    if o.flat_probability < 0.99:
        return
    for key, c in o.counts.items():
        assert sum(c.values()) == runs
        assert c["goal"] >= 0.95 * runs, (o.spec, key, dict(c), o.errors.get(key))


@settings(max_examples=30)
@given(spec=_map_specs(30, 40))
def test_both_hierarchies_reach_the_goal_on_random_maps(spec):
    """Wherever the flat LMDP reaches the goal (probability >= 0.99), both hierarchies do in
    >= 95% of runs, with automatic and with explicit subtasks (random free cells)."""
    _check_outcome(hierarchy_outcome(spec, runs=4), 4)


@pytest.mark.slow
@settings(max_examples=60)
@given(spec=_map_specs(60, 80))
def test_both_hierarchies_reach_the_goal_on_random_maps_up_to_60_by_80(spec):
    _check_outcome(hierarchy_outcome(spec, runs=10), 10)


def test_outcome_table_counts_maps_runs_and_causes():
    outs = [hierarchy_outcome(s, runs=2) for s in draw_maps(2, rng=5, sizes=((10, 10), (14, 14)))]
    text = outcome_table(outs)
    assert "2 maps" in text and "hlmdp    explicit" in text and "unreachable" in text
    assert all(sum(c.values()) == 2 for o in outs for c in o.counts.values())


# ---------------------------------------------------------------------------- path quality
@pytest.mark.parametrize("name", [pytest.param("rooms(10, 9)", marks=pytest.mark.slow), "rooms(6, 7)", "paper"])
def test_hlmdp_episodes_are_as_short_as_the_flat_lmdps(name):
    from lmdp.solve import solve

    g = GridWorld.named("paper") if name == "paper" else GridWorld.rooms(*eval(name[5:]), rng=3)
    h = HierarchicalLMDP.from_grid(g).presolve()
    runs = [h.run(rng=s) for s in range(25)]
    assert all(r.reached_goal for r in runs)
    flat = solve(g.to_lmdp()).expected_steps()[g.start]
    # measured (100 runs): 1.00 on rooms(10, 9), rooms(6, 7) and paper; the passive layer above 7.6 on rooms(10, 9)
    assert np.mean([r.steps for r in runs]) <= 1.25 * flat


def test_the_composed_layer_above_has_the_base_values_at_the_sites():
    """Its values, as subtask rewards, are the blend's own values at the sites (a fixed point)."""
    from lmdp.solve import solve

    g = GridWorld.rooms(4, 5, rng=0)
    h = HierarchicalLMDP.from_grid(g).presolve()
    r_T = h.base.rewards[h.base.T]
    K = h.layers[0].n_subtasks
    V_top = solve(h.top.with_terminal_rewards(r_T)).V[:K]
    V = h._solve_layer(0, r_T, V_top).V
    np.testing.assert_allclose(V[h.layers[0].sites], V_top, rtol=1e-9)
    passive = HierarchicalLMDP.from_grid(g, layer_above="passive").presolve()
    assert passive.top.n_states == h.top.n_states  # the same states above, priced differently:
    assert np.all(passive.top.rewards[:K] == -1.0) and np.all(h.top.rewards[:K] < -1.0)  # a walk costs its steps


def test_obliged_replanning_climbs_waypoints_to_the_goal():
    from lmdp.solve import solve

    g = GridWorld.rooms(4, 5, rng=0)
    h = HierarchicalLMDP.from_grid(g, replan="obliged").presolve()
    V_top = solve(h.top.with_terminal_rewards(h.base.rewards[h.base.T])).V
    runs = [h.run(rng=s) for s in range(20)]
    assert all(r.reached_goal for r in runs)
    for r in runs:
        ks = [e[2] for e in r.events]
        assert ks and np.all(np.diff(V_top[ks]) > 0)  # one waypoint after another, each nearer the goal
    assert np.mean([r.steps for r in runs]) <= 1.25 * solve(g.to_lmdp()).expected_steps()[g.start]


def test_hierarchy_options_are_checked():
    m = GridWorld.named("tiny").to_lmdp()
    with pytest.raises(ValueError, match="layer_above"):
        HierarchicalLMDP(m, [[0]], layer_above="flat")
    with pytest.raises(ValueError, match="replan"):
        HierarchicalLMDP(m, [[0]], replan="never")


def test_place_subtasks_places_one_site_on_a_tiny_model():
    m = GridWorld.from_text("X$").to_lmdp()
    assert place_subtasks(m).tolist() == [0]


# ---------------------------------------------------------------------------- (4.2.2): the two readings
def _exit_readings(aug, n0):
    """(4.2.1)-(4.2.2) as the library reads them and as printed, rows scaled by the exit probability."""
    P = aug.P.toarray()
    N, T = aug.N, aug.T
    G = np.linalg.inv(np.eye(N.size) - P[np.ix_(N, N)])
    P_NS, P_NT = P[np.ix_(N, np.arange(n0, aug.n_states))], P[np.ix_(N, T[T < n0])]
    p = P_NS.sum(axis=0)[:, None]
    P_SS = P_NS.T @ G @ P_NS
    library = np.hstack([P_SS, P_NS.T @ G @ P_NT]) / p
    printed = np.hstack([P_SS, (P_NT.T @ G @ P_NS).T]) / p  # printed: P_NT^T (I - P_NN)^-1 P_NS, |T| x |S|
    return library, printed


def _monte_carlo_exits(aug, starts, walks, rng):
    """Where passive walks of ``aug`` from each start are absorbed: frequencies over the terminal states."""
    C = np.cumsum(aug.P.toarray(), axis=1)
    out = np.zeros((len(starts), aug.n_states))
    for i, s in enumerate(starts):
        pos = np.full(walks, s)
        live = ~aug.terminal[pos]
        while live.any():
            u = rng.random(live.sum()) * C[pos[live], -1]
            pos[live] = np.minimum((u[:, None] >= C[pos[live]]).sum(axis=1), aug.n_states - 1)
            live = ~aug.terminal[pos]
        out[i] = np.bincount(pos, minlength=aug.n_states) / walks
    return out


def test_exit_distribution_4_2_2_library_reading_against_monte_carlo():
    """The library's P_ST = P_NS^T (I - P_NN)^-1 P_NT is where a walk from a site exits; the
    printed P_NT^T (I - P_NN)^-1 P_NS, read from subtasks to terminals, transposes the inverse:
    its rows do not sum to a constant and miss the Monte-Carlo estimate."""
    m = GridWorld.from_text("X.O.\n....\n...$\n").to_lmdp()
    sites = np.array([1, 5, 7])
    aug = augment(m, sites, exit_probability=0.15)
    library, printed = _exit_readings(aug, m.n_states)
    np.testing.assert_allclose(library.sum(axis=1), 1.0, atol=1e-12)
    assert np.ptp(printed.sum(axis=1)) > 0.1  # measured: 1.014, 1.163, 1.101
    walks = 20_000
    freq = _monte_carlo_exits(aug, sites, walks, np.random.default_rng(0))
    cols = np.concatenate([np.arange(m.n_states, aug.n_states), m.T])
    mc = freq[:, cols]
    se = np.sqrt(np.maximum(mc * (1 - mc), 1e-4) / walks)
    assert np.all(np.abs(library - mc) < 5 * se)
    assert np.max(np.abs(printed - mc) / se) > 20  # measured: the printed reading is off by up to 0.095, the library 0.007
    _, H = higher_layer(aug, m.n_states, sites)
    np.testing.assert_allclose(H.toarray(), library, atol=1e-12)


# ---------------------------------------------------------------------------- the local form at scale
def _csc_radius_basis(model, radius, Q_T=None, tol=1e-10):
    """The radius basis the way it was built before :func:`radius_basis`: CSC blocks, then transposed."""
    from lmdp._positive import solve_basis
    from lmdp._presolve._common import sources
    from lmdp.basis import SparseLogBasis

    ptr, rows, logb = sources(model, Q_T)
    res = solve_basis(model.log_system, ptr, rows, logb, tol=tol, max_hops=radius, dense=False)
    return SparseLogBasis.from_csc(*res.log_X, shape=(model.N.size, ptr.size - 1))


@pytest.mark.parametrize("workers", [1, 2, 3])
@pytest.mark.parametrize("rooms, radius", [(3, 4), (6, 30), (12, 26)])
def test_the_radius_basis_written_in_place_is_the_csc_one(rooms, radius, workers):
    from lmdp.basis import Truncated, presolve

    g = GridWorld.rooms(rooms, 9, rng=rooms)
    aug = LocalHierarchicalLMDP.from_grid(g, radius=radius).aug
    b = presolve(aug, Truncated(radius=radius), workers=workers)
    ref = _csc_radius_basis(aug, radius)
    L = b.log_Z_N
    assert L.indices.dtype == np.int32 and b.entries == L.nnz == ref.nnz
    for name in ("indptr", "indices", "data"):  # bit for bit: the same kernel, task by task
        np.testing.assert_array_equal(getattr(L, name), getattr(ref, name))
    assert L.check() is None and b.converged


@pytest.mark.parametrize("workers", [1, 2, 3])
@pytest.mark.parametrize("rooms, radius", [(3, 4), (6, 30)])
def test_the_radius_columns_of_a_few_tasks_are_the_csc_basis(rooms, radius, workers):
    """radius_columns (the solves of an update, in one pass) against the CSC reference of the same
    tasks, bit for bit, with its column counts."""
    from lmdp._presolve._common import select, task_sources
    from lmdp._presolve.truncated import radius_columns

    g = GridWorld.rooms(rooms, 9, rng=rooms)
    aug = LocalHierarchicalLMDP.from_grid(g, radius=radius).aug
    K = aug.T.size
    rng = np.random.default_rng(rooms + workers)
    for todo in (np.arange(K), np.sort(rng.choice(K, size=min(K, 5), replace=False)), np.array([K - 1])):
        Q = np.zeros((K, todo.size))
        Q[todo, np.arange(todo.size)] = 1.0
        ref = _csc_radius_basis(aug, radius, Q_T=Q)
        L, sweeps, missed = radius_columns(aug.log_system, *select(*task_sources(aug), todo), radius, tol=1e-10,
                                           workers=workers)
        assert L.shape == ref.shape and missed == 0 and sweeps > 0
        for name in ("indptr", "indices", "data"):
            np.testing.assert_array_equal(getattr(L, name), getattr(ref, name))
        np.testing.assert_array_equal(L.column_counts(), np.bincount(ref.indices, minlength=todo.size))
        assert L.check() is None and not L.data.flags.writeable


def test_the_radius_columns_refuse_a_rewarding_self_loop_and_bad_arguments():
    from lmdp._presolve._common import task_sources
    from lmdp._presolve.truncated import radius_columns
    from lmdp.model import LMDP

    from types import SimpleNamespace

    # a state with q P_ii = 1.2 (a model the constructor refuses): its log system alone
    loop = SimpleNamespace(indptr=np.array([0, 1]), indices=np.array([0]), logdata=np.log([1.2]), logb=np.zeros(1))
    one = (np.array([0, 1]), np.array([0]), np.zeros(1))
    for workers in (1, 2):
        with pytest.raises(ValueError, match="unbounded"):
            radius_columns(loop, *one, 3, tol=1e-10, workers=workers)
    P = sp.csr_matrix(np.array([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]]))
    m = LMDP(P, [-1.0, -1.0, 0.0], [False, False, True])
    with pytest.raises(ValueError, match="tol"):
        radius_columns(m.log_system, *task_sources(m), 3, tol=0.0)
    with pytest.raises(ValueError, match="workers"):
        radius_columns(m.log_system, *task_sources(m), 3, tol=1e-10, workers=0)


def test_the_radius_basis_of_blended_tasks_and_its_progress():
    from lmdp.basis import Truncated, presolve
    from lmdp import Progress

    m = GridWorld.rooms(5, 5, rng=1).to_lmdp()
    Q = np.random.default_rng(0).random((m.T.size, 3))
    Q[:, 0] = 0.0
    Q[0, 0] = 1.0
    got = []
    b = presolve(m, Truncated(radius=7), Q_T=Q, workers=2, callback=lambda p: got.append((p.done, p.total)))
    ref = _csc_radius_basis(m, 7, Q_T=Q)
    np.testing.assert_array_equal(b.log_Z_N.data, ref.data)
    np.testing.assert_array_equal(b.log_Z_N.indices, ref.indices)
    assert got and got[-1][0] == got[-1][1] and [d for d, _ in got] == sorted(d for d, _ in got)


def test_the_radius_basis_refuses_a_rewarding_self_loop():
    from lmdp.basis import Truncated, presolve
    from lmdp.model import LMDP

    P = sp.csr_matrix(np.array([[0.5, 0.5, 0.0], [0.0, 0.9, 0.1], [0.0, 0.0, 1.0]]))
    with pytest.raises(ValueError, match="unbounded|singular"):
        presolve(LMDP(P, [-1.0, 0.2, 0.0], [False, False, True]), Truncated(radius=3))


def test_augment_is_the_block_matrix_of_4_2():
    m = GridWorld.rooms(3, 4, rng=2).to_lmdp()
    sites = np.array([3, 17, 40])
    aug = augment(m, sites, exit_probability=0.25)
    n, K = m.n_states, sites.size
    scale = np.ones(n)
    scale[sites] = 0.75
    exits = sp.csr_matrix((np.full(K, 0.25), (sites, np.arange(K))), shape=(n, K))
    ref = sp.bmat([[sp.diags(scale) @ m.P, exits], [None, sp.identity(K)]]).tocsr()
    assert (aug.P != ref).nnz == 0 and aug.P.has_sorted_indices
    np.testing.assert_array_equal(aug.P.toarray(), ref.toarray())


def test_the_walker_blends_a_sparse_basis_as_the_dense_one():
    from lmdp.hierarchy import _Walker

    h = LocalHierarchicalLMDP.from_grid(GridWorld.rooms(4, 5, rng=0)).presolve()
    aug, L = h.aug, h.basis.log_Z_N
    reach = np.ones(aug.n_states, bool)
    logw = np.random.default_rng(1).uniform(-5, 0, aug.T.size)
    logw[::3] = -np.inf
    sparse, dense = _Walker(aug, L, reach), _Walker(aug, L.toarray(), reach)
    for w in (sparse, dense):
        w.set_weights(logw)
    states = np.arange(aug.n_states)
    np.testing.assert_allclose(sparse._log_z(states), dense._log_z(states), rtol=1e-13, atol=0)


def test_the_local_hierarchy_keeps_one_copy_of_its_basis_and_one_top_per_task():
    h = LocalHierarchicalLMDP.from_grid(GridWorld.rooms(4, 5, rng=0)).presolve()
    assert not hasattr(h, "_log_Z")
    Z = h.log_Z
    assert sp.isspmatrix_csr(Z) and Z.nnz == h.basis_entries
    np.testing.assert_array_equal(Z.data, h.basis.log_Z_N.data)
    top = h._top(h.base.rewards[h.base.T])
    assert h._top(h.base.rewards[h.base.T]) is top  # the runs of one task share the layer above
    other = h._top(h.base.rewards[h.base.T] - 1.0)
    assert other is not top and np.all(other < top)


@pytest.mark.parametrize("rooms", [20, pytest.param(60, marks=pytest.mark.slow)])
def test_the_local_hierarchy_reaches_the_goal_on_a_large_rooms_map(rooms):
    g = GridWorld.rooms(rooms, 9, rng=rooms)
    h = LocalHierarchicalLMDP.from_grid(g).presolve()
    assert h.presolve_converged and h.basis.log_Z_N.check() is None
    runs = [h.run(rng=s, max_steps=10**6) for s in range(20)]
    assert sum(r.reached_goal for r in runs) >= 19
    flat = __import__("lmdp").solve(g.to_lmdp())
    mean_flat = np.mean([len(flat.sample(g.start, rng=s, max_steps=10**6)) - 1 for s in range(20)])
    assert np.mean([r.steps for r in runs]) < 1.25 * mean_flat
