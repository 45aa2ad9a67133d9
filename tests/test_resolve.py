"""resolve(): an incremental re-solve equals a full solve of the changed model (issue 13)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

import lmdp
from lmdp import GridWorld, resolve, solve
from lmdp.model import LMDP


# ------------------------------------------------------------------ helpers
def state_map(before: GridWorld, after: GridWorld) -> np.ndarray:
    """The new index of every state of ``before`` (-1 where its cell became an obstacle)."""
    out = np.full(before.n_states, -1, dtype=np.int64)
    for s in range(before.n_states):
        r, c = before.cell_of(s)
        if after.cells[r, c] != "#":
            out[s] = after.state_of(r, c)
    return out


def grid(text: str, **params) -> GridWorld:
    return GridWorld.from_text("\n".join(line.strip() for line in text.strip().splitlines()), **params)


def edit(g: GridWorld, changes: dict[tuple[int, int], str]) -> GridWorld:
    cells = np.array(g.cells)
    for (r, c), ch in changes.items():
        cells[r, c] = ch
    return GridWorld.from_text("\n".join("".join(row) for row in cells))


def reference(model: LMDP) -> np.ndarray:
    """V of the changed model by a tight Newton solve (independent of the region machinery)."""
    return solve(model, method="newton", tol=1e-14).V


def assert_equal_to_full(sol, model: LMDP, *, rtol: float = 1e-8):
    V_ref = reference(model)
    np.testing.assert_array_equal(np.isneginf(sol.V), np.isneginf(V_ref), err_msg="-inf pattern")
    fin = np.isfinite(V_ref)
    err = np.abs(sol.V[fin] - V_ref[fin]) / np.maximum(1.0, np.abs(V_ref[fin]))
    assert err.max(initial=0.0) <= rtol, f"worst relative error {err.max():.3g}"
    np.testing.assert_array_equal(sol.V[model.T], model.rewards[model.T])
    with np.errstate(under="ignore"):
        np.testing.assert_allclose(sol.z, np.exp(sol.V / model.temperature), rtol=1e-12, atol=0)
    assert sol.converged
    assert sol.model is model


def incremental(before: GridWorld, after: GridWorld, **kw):
    old = solve(before.to_lmdp())
    model = after.to_lmdp()
    new = resolve(old, model, states=state_map(before, after), max_fraction=1.0, **kw)
    assert new.method == "resolve", new.method
    assert_equal_to_full(new, model)
    return old, new, model


# ------------------------------------------------------------------ hand cases on grids
#: the start has to go round the wall to reach the goal
TWO_ROUTES = """
X.........
#########.
....$.....
"""


def test_blocked_corridor_values_go_down_and_a_cut_off_pocket_to_minus_inf():
    # the short corridor at (4, 1)-(4, 3) is closed; the pocket (2, 2)-(2, 7) loses its only door (3, 2)
    before = grid("""
        X.........
        .########.
        .#......#.
        .#.######.
        ....$.....
    """)
    after = edit(before, {(4, 1): "#", (3, 2): "#"})
    old, new, model = incremental(before, after)
    assert new.V[after.start] < old.V[before.start] - 5.0  # the detour is longer
    pocket = [after.state_of(2, c) for c in range(2, 8)]
    assert np.all(np.isneginf(new.V[pocket]))  # no reward can be reached any more
    assert np.all(np.isfinite(old.V[[before.state_of(2, c) for c in range(2, 8)]]))
    assert 0 < new.touched <= model.N.size


def test_a_long_detour_values_fall_by_hundreds_of_nats():
    # the only short way down is closed: the walk goes round a wall of 300 cells, V falls by ~600
    L = 300
    before = GridWorld.from_text("X" + "." * L + "\n" + "." + "#" * (L - 1) + ".\n" + "$" + "." * L)
    after = edit(before, {(1, 0): "#"})
    old, new, _ = incremental(before, after)
    assert new.V[after.start] < old.V[before.start] - 500.0
    # rebuilt from below in a few sweeps per round; Gauss-Seidel from the old values (above) would
    # count the value down for about 570 sweeps
    assert new.n_iter < 300


def test_shortcut_values_go_up():
    before = grid(TWO_ROUTES)
    after = edit(before, {(1, 0): "."})  # a gap in the wall below the start
    old, new, _ = incremental(before, after)
    assert new.V[after.start] > old.V[before.start] + 5.0


def test_new_goal_and_removed_goal():
    before = grid(TWO_ROUTES)
    after = edit(before, {(0, 3): "$"})  # a second goal near the start
    old, new, model = incremental(before, after)
    assert new.V[after.start] > old.V[before.start] + 5.0
    # and back: the goal becomes a free cell again (a terminal state turns non-terminal)
    new2 = resolve(new, before.to_lmdp(), states=state_map(after, before), max_fraction=1.0)
    assert new2.method == "resolve"
    assert_equal_to_full(new2, new2.model)
    np.testing.assert_allclose(new2.V, old.V, rtol=1e-9, atol=1e-9)


def test_goal_reward_change_on_a_general_lmdp():
    g = grid("""
        $.....
        ......
        .....$
    """)
    model = g.to_lmdp()
    old = solve(model)
    r = model.rewards.copy()
    far = g.state_of(2, 5)
    r[far] = 3.0  # the second goal pays less
    changed = LMDP(model.P, r, model.terminal, temperature=model.temperature)
    new = resolve(old, changed, max_fraction=1.0)
    assert new.method == "resolve"
    assert_equal_to_full(new, changed)
    assert new.V[g.state_of(2, 4)] < old.V[g.state_of(2, 4)] - 1.0


def test_no_change_touches_nothing():
    g = GridWorld.named("paper")
    model = g.to_lmdp()
    old = solve(model)
    same = g.to_lmdp()  # another object with the same content
    for other in (model, same):
        new = resolve(old, other)
        assert new.touched == 0 and new.method == "resolve" and new.n_iter == 0
        np.testing.assert_array_equal(new.V, old.V)
        assert new.converged and new.residual == old.residual


def test_a_local_change_touches_a_small_region():
    g = GridWorld.open(60, 60, goal=(0, 0))
    after = edit(g, {(58, 57): "#"})  # far from the goal: only the corner behind it moves
    old = solve(g.to_lmdp())
    model = after.to_lmdp()
    new = resolve(old, model, states=state_map(g, after))
    assert new.method == "resolve"
    assert 0 < new.touched < 0.02 * model.N.size
    assert_equal_to_full(new, model)
    # the states far away kept their previous values exactly
    m = state_map(g, after)
    assert new.V[m[g.state_of(1, 1)]] == old.V[g.state_of(1, 1)]


def test_a_change_that_moves_everything_is_a_full_solve():
    g = GridWorld.open(40, 40, goal=(0, 0))
    after = edit(g, {(0, 1): "#"})  # next to the goal: every value moves
    old = solve(g.to_lmdp())
    model = after.to_lmdp()
    new = resolve(old, model, states=state_map(g, after))
    assert new.method.startswith("resolve(") and new.touched == model.N.size
    assert_equal_to_full(new, model)


def test_added_states_without_an_old_counterpart():
    before = grid("""
        X.#..
        ..#..
        ..#.$
    """)
    after = edit(before, {(0, 2): ".", (1, 2): "."})  # two new states open the wall
    m = state_map(before, after)
    assert sorted(set(range(after.n_states)) - set(m.tolist())) == [after.state_of(0, 2), after.state_of(1, 2)]
    old, new, _ = incremental(before, after)
    assert np.isneginf(old.V[before.start]) is np.False_ or old.V[before.start] < new.V[after.start]


def test_previously_unreachable_states_get_a_value():
    before = grid("""
        ...#..
        ...#.$
        ...#..
    """)
    after = edit(before, {(1, 3): "."})
    old, new, _ = incremental(before, after)
    assert np.isneginf(old.V[before.state_of(1, 0)]) and np.isfinite(new.V[after.state_of(1, 0)])


def test_temperature_change_is_a_full_solve():
    g = GridWorld.named("paper")
    old = solve(g.to_lmdp())
    hot = GridWorld(g.cells, temperature=2.0).to_lmdp()
    new = resolve(old, hot, max_fraction=1.0)
    assert new.method.startswith("resolve(")
    assert_equal_to_full(new, hot)


def test_transition_rewards_are_compared():
    g = GridWorld.named("tiny")
    model = g.to_lmdp()
    R = model.P.copy()
    R.data[:] = -0.1
    with_R = LMDP(model.P, model.rewards, model.terminal, transition_rewards=R)
    old = solve(with_R)
    R2 = R.copy()
    R2.data[model.P.indptr[0]] = -2.0  # one transition of state 0 costs more
    changed = LMDP(model.P, model.rewards, model.terminal, transition_rewards=R2)
    new = resolve(old, changed, max_fraction=1.0)
    assert new.method == "resolve" and new.touched >= 1
    assert_equal_to_full(new, changed)
    assert resolve(old, LMDP(model.P, model.rewards, model.terminal, transition_rewards=R)).touched == 0


def test_callback_can_stop_and_reports_progress():
    before = grid(TWO_ROUTES)
    after = edit(before, {(1, 0): "."})
    old = solve(before.to_lmdp())
    seen = []

    def stop(p):
        seen.append(p)
        return True

    new = resolve(old, after.to_lmdp(), states=state_map(before, after), max_fraction=1.0, callback=stop)
    assert not new.converged
    assert seen and seen[0].stage == "resolve" and seen[0].done == 1


def test_a_chain_of_changes():
    g = GridWorld.open(12, 12, goal=(0, 0))
    sol = solve(g.to_lmdp())
    rng = np.random.default_rng(3)
    for _ in range(6):
        cells = np.array(g.cells)
        r, c = rng.integers(0, 12, 2)
        if cells[r, c] in "$":
            continue
        cells[r, c] = "#" if cells[r, c] == "." else "."
        nxt = GridWorld(cells)
        sol = resolve(sol, nxt.to_lmdp(), states=state_map(g, nxt), max_fraction=1.0)
        assert_equal_to_full(sol, sol.model)
        g = nxt


# ------------------------------------------------------------------ input checks
def test_input_errors():
    g = GridWorld.named("tiny")
    model = g.to_lmdp()
    old = solve(model)
    n = model.n_states
    with pytest.raises(TypeError, match="previous must be an lmdp.Solution"):
        resolve(model, model)
    with pytest.raises(TypeError, match="model must be an lmdp.LMDP"):
        resolve(old, g)
    with pytest.raises(ValueError, match="discounted"):
        resolve(solve(model, discount=0.9), model)
    smaller = GridWorld.from_text("X.$").to_lmdp()
    with pytest.raises(ValueError, match="give states="):
        resolve(old, smaller)
    with pytest.raises(ValueError, match="shape"):
        resolve(old, model, states=np.arange(n - 1))
    with pytest.raises(ValueError, match="out of range|in \\[0"):
        resolve(old, model, states=np.arange(n) + 1)
    with pytest.raises(ValueError, match="-1 \\(removed\\)"):
        resolve(old, model, states=np.full(n, -2))
    with pytest.raises(ValueError, match="one to one"):
        resolve(old, model, states=np.zeros(n, dtype=int))
    with pytest.raises(TypeError, match="integer"):
        resolve(old, model, states=np.arange(n, dtype=float))
    with pytest.raises(ValueError, match="tol"):
        resolve(old, model, tol=0.0)
    with pytest.raises(ValueError, match="max_fraction"):
        resolve(old, model, max_fraction=0.0)
    with pytest.raises(TypeError, match="max_iter"):
        resolve(old, model, max_iter=2.5)


def test_an_inaccurate_previous_solution_is_not_used():
    model = GridWorld.named("paper").to_lmdp()
    rough = solve(model, method="stable", max_iter=2)
    assert not rough.converged
    new = resolve(rough, model)
    assert new.method.startswith("resolve(")
    assert_equal_to_full(new, model)


# ------------------------------------------------------------------ property-based: random models, random changes
def random_rows(rng, n_rows: int, cols: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    rows = []
    for _ in range(n_rows):
        k = int(rng.integers(1, min(4, cols.size) + 1))
        c = np.sort(rng.choice(cols, size=k, replace=False))
        w = rng.uniform(0.05, 1.0, size=k)
        rows.append((c, w / w.sum()))
    return rows


def random_model(rng, n: int) -> LMDP:
    """A sparse random first-exit LMDP: some terminal states, negative rewards on N (-inf on a few)."""
    terminal = np.zeros(n, bool)
    terminal[rng.choice(n, size=int(rng.integers(1, max(2, n // 3) + 1)), replace=False)] = True
    P = np.zeros((n, n))
    for i, (c, w) in zip(range(n), random_rows(rng, n, np.arange(n))):
        P[i, c] = w
    P[terminal] = 0.0
    P[terminal, terminal] = 1.0
    r = np.where(terminal, rng.uniform(-2, 2, n), -rng.uniform(0.2, 2, n))
    r[rng.random(n) < 0.05] = -np.inf
    return LMDP(P, r, terminal, temperature=float(rng.uniform(0.5, 2)))


def random_change(rng, model: LMDP) -> tuple[LMDP, np.ndarray]:
    """Rows replaced, rewards changed, terminals added or removed, states removed and added, renumbered."""
    n = model.n_states
    P = model.P.toarray()
    r = model.rewards.copy()
    term = model.terminal.copy()
    # replace rows
    for i in rng.choice(n, size=int(rng.integers(0, 3)), replace=False):
        if not term[i]:
            (c, w), = random_rows(rng, 1, np.arange(n))
            P[i] = 0.0
            P[i, c] = w
    # change rewards
    for i in rng.choice(n, size=int(rng.integers(0, 3)), replace=False):
        r[i] = rng.uniform(-2, 2) if term[i] else (-np.inf if rng.random() < 0.2 else -rng.uniform(0.2, 2))
    # a terminal added or removed
    if rng.random() < 0.3:
        i = int(rng.integers(n))
        if term[i] and term.sum() > 1:
            term[i] = False
            (c, w), = random_rows(rng, 1, np.arange(n))
            P[i] = 0.0
            P[i, c] = w
            r[i] = -rng.uniform(0.2, 2)
        elif not term[i]:
            term[i] = True
            P[i] = 0.0
            P[i, i] = 1.0
            r[i] = rng.uniform(-2, 2)
    # remove states (renormalizing the rows into them) and add new ones
    keep = np.ones(n, bool)
    if rng.random() < 0.4 and n > 3:
        keep[rng.choice(n, size=int(rng.integers(1, 3)), replace=False)] = False
    n_add = int(rng.integers(0, 3)) if rng.random() < 0.4 else 0
    kept = np.flatnonzero(keep)
    m = kept.size + n_add
    Q = np.zeros((m, m))
    Q[:kept.size, :kept.size] = P[np.ix_(kept, kept)]
    r2 = np.concatenate([r[kept], -rng.uniform(0.2, 2, n_add)])
    t2 = np.concatenate([term[kept], np.zeros(n_add, bool)])
    for a, (c, w) in zip(range(kept.size, m), random_rows(rng, n_add, np.arange(m))):
        Q[a, c] = w
    for a in range(kept.size, m):  # some old rows now lead into the new states
        for i in rng.choice(kept.size, size=int(rng.integers(0, 3)), replace=False):
            if not t2[i]:
                Q[i, a] = rng.uniform(0.05, 1.0)
    for i in range(m):
        if t2[i]:
            Q[i] = 0.0
            Q[i, i] = 1.0
        elif Q[i].sum() == 0:  # its successors were all removed
            Q[i, i] = 1.0
    Q /= Q.sum(axis=1, keepdims=True)
    if not t2.any():
        t2[0] = True
        Q[0] = 0.0
        Q[0, 0] = 1.0
    # renumber at random
    perm = rng.permutation(m)  # new index of each state of Q
    Pn = np.zeros((m, m))
    Pn[np.ix_(perm, perm)] = Q
    rn = np.empty(m)
    rn[perm] = r2
    tn = np.empty(m, bool)
    tn[perm] = t2
    states = np.full(n, -1, np.int64)
    states[kept] = perm[:kept.size]
    return LMDP(sp.csr_matrix(Pn), rn, tn, temperature=model.temperature), states


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 14))
def test_random_changes_on_random_models(seed, n):
    rng = np.random.default_rng(seed)
    model = random_model(rng, n)
    old = solve(model)
    changed, states = random_change(rng, model)
    new = resolve(old, changed, states=states, max_fraction=1.0)
    assert new.method == "resolve"
    assert_equal_to_full(new, changed)
    assert 0 <= new.touched <= changed.N.size


def random_map(rng, h: int, w: int) -> np.ndarray:
    cells = rng.choice(np.array(list(".#O")), size=(h, w), p=[0.7, 0.22, 0.08])
    cells.flat[rng.choice(h * w, size=int(rng.integers(1, 3)), replace=False)] = "$"
    return cells


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), h=st.integers(2, 9), w=st.integers(2, 9), k=st.integers(1, 4))
def test_random_edits_on_random_maps(seed, h, w, k):
    rng = np.random.default_rng(seed)
    cells = random_map(rng, h, w)
    before = GridWorld(cells)
    after_cells = cells.copy()
    for _ in range(k):
        after_cells[rng.integers(h), rng.integers(w)] = rng.choice(list(".#O$"))
    if "$" not in after_cells:
        after_cells.flat[rng.integers(h * w)] = "$"
    after = GridWorld(after_cells)
    old = solve(before.to_lmdp())
    model = after.to_lmdp()
    new = resolve(old, model, states=state_map(before, after), max_fraction=1.0)
    assert new.method == "resolve"
    assert_equal_to_full(new, model)


@pytest.mark.skipif(not hasattr(GridWorld, "state_map"), reason="GridWorld.state_map not in this tree")
def test_gridworld_state_map_is_the_states_argument():
    before = grid(TWO_ROUTES)
    after = edit(before, {(1, 0): ".", (0, 5): "#", (2, 9): "$"})
    np.testing.assert_array_equal(before.state_map(after), state_map(before, after))
    old = solve(before.to_lmdp())
    new = resolve(old, after.to_lmdp(), states=before.state_map(after), max_fraction=1.0)
    assert new.method == "resolve"
    assert_equal_to_full(new, new.model)


def test_solution_touched_field():
    sol = solve(GridWorld.named("tiny").to_lmdp())
    assert sol.touched is None and "touched" not in repr(sol)
    again = resolve(sol, sol.model)
    assert again.touched == 0 and "touched=0" in repr(again)
    assert dataclasses.replace(sol, touched=3).touched == 3
    assert lmdp.resolve is resolve
