"""Tests of options over grid worlds and SMDP Q-learning (Sutton, Precup, Singh 1999; essay 2.4.1, 2.4.2)."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from lmdp.domains import GridWorld
from lmdp.domains.gridworld import ACTIONS
from lmdp.learning.options import build_options, smdp_q_learning
from lmdp.planning import value_iteration

STEP = {"up": (-1, 0), "down": (1, 0), "left": (0, -1), "right": (0, 1), "stay": (0, 0)}


def rows_of(grid):
    return ["".join(r) for r in grid.cells.tolist()]


def bfs_to(rows, target):
    """Moves from every free cell to ``target`` through cells that are neither holes, goals nor obstacles."""
    h, w = len(rows), len(rows[0])
    dist = {target: 0}
    todo = deque([target])
    while todo:
        r, c = todo.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (r + dr, c + dc)
            if 0 <= n[0] < h and 0 <= n[1] < w and n not in dist and rows[n[0]][n[1]] not in "#O$":
                dist[n] = dist[(r, c)] + 1
                todo.append(n)
    return dist


@pytest.fixture(scope="module")
def paper():
    return GridWorld.named("paper")


@pytest.fixture(scope="module")
def learned(paper):
    return smdp_q_learning(paper, rng=0)


@pytest.mark.parametrize("name", ["paper", "rooms4"])
def test_option_policies_reach_their_targets(name):
    grid = GridWorld.named(name)
    rows = rows_of(grid)
    opts = build_options(grid)
    sub = [o for o in opts if o.kind != "primitive"]
    assert [o.target for o in sub] == [grid.state_of(*rc) for rc in grid.subtasks] + grid.goals.tolist()
    terminal = np.isin(np.arange(grid.n_states), np.concatenate([grid.goals, grid.holes]))
    for o in sub:
        ref = bfs_to(rows, grid.cell_of(o.target))
        starts = np.flatnonzero(o.initiation)
        assert set(starts.tolist()) == {grid.state_of(*rc) for rc in ref if ref[rc] > 0}
        assert not o.initiation[o.target] and o.termination[o.target] and o.termination[terminal].all()
        for s in starts:
            cell, k = grid.cell_of(int(s)), 0
            while grid.state_of(*cell) != o.target:
                a = o.policy[grid.state_of(*cell)]
                assert a >= 0
                dr, dc = STEP[ACTIONS[a]]
                cell = (cell[0] + dr, cell[1] + dc)
                assert rows[cell[0]][cell[1]] not in "#O", (o.name, cell)
                k += 1
                assert k <= ref[grid.cell_of(int(s))]
                if grid.state_of(*cell) != o.target:
                    assert not o.termination[grid.state_of(*cell)]
            assert k == ref[grid.cell_of(int(s))] == o.distance[s]


def test_options_of_paper(paper):
    opts = build_options(paper)
    assert [o.name for o in opts] == ["to S(1, 12)", "to S(6, 17)", "to S(8, 6)", "to $(9, 18)", *ACTIONS]
    for a, o in enumerate(opts[4:]):
        assert o.kind == "primitive" and o.termination.all()
        assert (o.policy[o.initiation] == a).all() and not o.initiation[paper.goals].any()
    assert len(build_options(paper, include_primitives=False)) == 4
    (walled,) = build_options(GridWorld.from_text("X#$"), include_primitives=False)
    assert not walled.initiation.any() and (walled.policy == -1).all() and walled.distance.tolist() == [-1, 0]
    with pytest.raises(ValueError, match="no option can start"):
        smdp_q_learning(GridWorld.from_text("X#$"), include_primitives=False, discount=0.9)
    with pytest.raises(TypeError):
        build_options("paper")


def test_smdp_q_learning_reaches_the_goal_on_paper(paper, learned):
    assert learned.reached_goal
    path = learned.greedy_path
    assert path[0] == paper.start and path[-1] in paper.goals
    cells = np.array([paper.cell_of(int(s)) for s in path])
    assert (np.abs(np.diff(cells, axis=0)).sum(axis=1) <= 1).all()  # primitive steps
    assert not np.isin(path, paper.holes).any()
    # the greedy option path is a shortest path: 41 steps, return -41 + 10 = V*(X)
    V = value_iteration(paper.to_mdp()).V
    assert len(path) - 1 == 41 and V[paper.start] == -31
    assert learned.greedy_options[-1] == "to $(9, 18)"
    assert learned.returns[-20:].mean() > -40
    assert learned.Q.shape == (paper.n_states, 9)
    assert np.isneginf(learned.Q[paper.goals]).all() and (learned.V[paper.goals] == 0).all()
    assert learned.Q[paper.start].max() == pytest.approx(-31, abs=1.0)
    assert learned.policy[paper.start] >= 0
    assert (learned.decisions <= learned.steps).all() and learned.params["seed"] == 0


def test_smdp_q_learning_is_reproducible(paper, learned):
    again = smdp_q_learning(paper, rng=0)
    np.testing.assert_array_equal(again.returns, learned.returns)
    np.testing.assert_array_equal(again.Q, learned.Q)
    assert again.greedy_options == learned.greedy_options
    other = smdp_q_learning(paper, rng=1)
    assert not np.array_equal(other.steps, learned.steps)


def test_smdp_without_primitives(paper):
    res = smdp_q_learning(paper, rng=0, include_primitives=False, episodes=100)
    assert res.Q.shape[1] == 4 and res.reached_goal
    assert res.decisions.max() < res.steps.max()  # options span many steps


def test_smdp_update_is_the_discounted_option_return():
    g = GridWorld.from_text("X.S...$")
    res = smdp_q_learning(g, episodes=1, alpha=1.0, epsilon=0.0, include_primitives=False, initial_value=-5.0)
    # greedy from X on a tie: "to S" (2 steps, R = -2) bootstraps on "to $" at S (still -5); then "to $" from S
    # (4 steps, R = -4 + 10) ends the episode
    assert [o.name for o in res.options] == ["to S(0, 2)", "to $(0, 6)"]
    assert res.Q[0].tolist() == [-7.0, -5.0] and res.Q[2, 1] == 6.0 and np.isneginf(res.Q[2, 0])
    assert res.steps[0] == 6 and res.decisions[0] == 2 and res.returns[0] == 4.0
    assert res.greedy_options == ("to $(0, 6)",) and res.reached_goal
    disc = smdp_q_learning(g, episodes=1, alpha=1.0, discount=0.9, epsilon=0.0, include_primitives=False,
                           initial_value=-5.0)
    assert disc.Q[0, 0] == pytest.approx(-1 - 0.9 + 0.9**2 * -5.0)  # R + gamma^k max Q(S, .), k = 2
    assert disc.Q[2, 1] == pytest.approx(-1 - 0.9 - 0.81 + 0.9**3 * 9)
    grid = GridWorld.named("corridor")  # X at 0, $ at 29: one option "to $"
    res = smdp_q_learning(grid, episodes=1, alpha=1.0, discount=0.9, epsilon=0.0, include_primitives=False)
    k = 29
    R = sum(-(0.9 ** j) for j in range(k)) + 0.9 ** (k - 1) * 10
    assert res.steps[0] == k and res.decisions[0] == 1
    assert res.Q[0, 0] == pytest.approx(R) and res.returns[0] == -k + 10
    half = smdp_q_learning(grid, episodes=1, alpha=0.5, discount=0.9, epsilon=0.0, include_primitives=False)
    assert half.Q[0, 0] == pytest.approx(-1000 + 0.5 * (R + 1000))  # from the pessimistic default
    assert half.params["initial_value"] == -1000


@pytest.mark.parametrize("kw", [dict(alpha=0.0), dict(episodes=0), dict(epsilon=-0.1), dict(discount=1.5),
                                dict(max_steps=0), dict(initial_value=float("nan")), dict(start=10_000)])
def test_parameters_are_checked(paper, kw):
    with pytest.raises(ValueError):
        smdp_q_learning(paper, **kw)


def test_start_is_needed():
    with pytest.raises(ValueError, match="start"):
        smdp_q_learning(GridWorld.from_text("...$"))
    with pytest.raises(ValueError):
        smdp_q_learning(GridWorld.from_text("X..$"), start=3)  # the goal
