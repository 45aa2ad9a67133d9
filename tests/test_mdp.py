"""The MDP model: validation, the stacked layout, expected rewards; GridWorld.to_mdp."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from lmdp.domains import GridWorld
from lmdp.domains.gridworld import ACTIONS
from lmdp.mdp import MDP

EYE2 = np.eye(2)
GO = np.array([[0.0, 1.0], [0.0, 1.0]])


def two_state(**kw):
    return MDP([EYE2, GO], R=[[-1.0, -2.0], [0.0, 0.0]], terminal=[False, True], **kw)


def test_stack_layout_and_expected_rewards():
    m = two_state()
    assert m.P_stack.shape == (4, 2)
    # row s * A + a is P[a][s]
    np.testing.assert_array_equal(m.P_stack.toarray(), [[1, 0], [0, 1], [0, 1], [0, 1]])
    np.testing.assert_array_equal(m.R, [[-1.0, -2.0], [0.0, 0.0]])
    np.testing.assert_array_equal(m.P[1].toarray(), GO)


def test_per_transition_rewards_give_expected_R():
    P0 = np.array([[0.5, 0.5], [0.0, 1.0]])
    R0 = sp.csr_matrix(np.array([[-1.0, 3.0], [0.0, 0.0]]))
    m = MDP([P0], R=[R0], terminal=[False, True])
    assert m.R[0, 0] == pytest.approx(0.5 * -1.0 + 0.5 * 3.0)


def test_q_values():
    m = two_state(discount=0.5)
    Q = m.q_values(np.array([-4.0, 0.0]))
    np.testing.assert_allclose(Q, [[-1.0 + 0.5 * -4.0, -2.0], [0.0, 0.0]])


@pytest.mark.parametrize(
    "P, R, terminal, kw, match",
    [
        (np.eye(2), [[0.0], [0.0]], [False, True], {}, "sequence of per-action"),
        ([EYE2, np.eye(3)], [[0.0, 0.0]] * 2, [False, True], {}, r"P\[1\] has shape"),
        ([np.array([[1.5, -0.5], [0, 1]])], [[0.0], [0.0]], [False, True], {}, "negative"),
        ([np.array([[np.nan, 1], [0, 1]])], [[0.0], [0.0]], [False, True], {}, "NaN"),
        ([np.array([[0.5, 0.4], [0, 1]])], [[0.0], [0.0]], [False, True], {}, "not row-stochastic"),
        ([EYE2, GO], [[0.0], [0.0]], [False, True], {}, r"R must have shape \(2, 2\)"),
        ([EYE2, GO], [[-np.inf, 0.0], [0.0, 0.0]], [False, True], {}, "large finite penalty"),
        ([EYE2, GO], [[0.0, 0.0]] * 2, [False], {}, "terminal must be a boolean mask of shape"),
        ([EYE2, np.array([[0, 1.0], [1.0, 0]])], [[0.0, 0.0]] * 2, [False, True], {}, "absorbing under every action"),
        ([EYE2, GO], [[0.0, 0.0]] * 2, [False, True], {"discount": 0.0}, r"discount must be in \(0, 1\]"),
        ([EYE2, GO], [[0.0, 0.0]] * 2, [False, True], {"discount": 1.5}, r"discount must be in \(0, 1\]"),
        ([np.eye(3)], [[0.0]] * 3, [False, False, True], {}, "cannot reach a terminal state"),
        ([np.array([[0.5, 0.5], [0, 1]])], [sp.csr_matrix(np.array([[0, 0], [1.0, 0]]))], [False, True], {},
         "probability 0"),
    ],
)
def test_errors(P, R, terminal, kw, match):
    with pytest.raises(ValueError, match=match):
        MDP(P, R, terminal, **kw)


def test_unreachable_is_fine_with_discount():
    m = MDP([np.eye(3)], [[-1.0]] * 3, [False, False, True], discount=0.9)
    assert m.n_states == 3


def test_grid_to_mdp_deterministic_moves():
    g = GridWorld.from_text("X.#\n..$\n")
    m = g.to_mdp()
    assert m.n_actions == len(ACTIONS) == 5
    s = g.state_of(0, 0)
    P = m.P
    up, down, left, right, stay = (P[a] for a in range(5))
    assert up[s, s] == 1.0 and left[s, s] == 1.0  # the border: stay in place
    assert down[s, g.state_of(1, 0)] == 1.0 and right[s, g.state_of(0, 1)] == 1.0 and stay[s, s] == 1.0
    s01 = g.state_of(0, 1)
    assert right[s01, s01] == 1.0  # the obstacle blocks: stay
    goal = g.goals[0]
    s11 = g.state_of(1, 1)
    assert m.R[s11, ACTIONS.index("right")] == pytest.approx(-1.0 + 10.0)
    assert m.R[s11, ACTIONS.index("up")] == pytest.approx(-1.0)
    assert all(P[a][goal, goal] == 1.0 for a in range(5)) and m.terminal[goal]


def test_grid_to_mdp_slip_and_hole_penalty():
    g = GridWorld.from_text("XO\n.$\n")
    m = g.to_mdp(slip=0.5, hole_penalty=-50.0)
    s = g.state_of(0, 0)
    right = m.P[ACTIONS.index("right")]
    hole = g.holes[0]
    # intended move 0.5 + 0.5 / 5 slip; the slips up/left/stay keep s; down goes to (1, 0)
    assert right[s, hole] == pytest.approx(0.5 + 0.1)
    assert right[s, s] == pytest.approx(0.3)
    assert right[s, g.state_of(1, 0)] == pytest.approx(0.1)
    assert m.R[s, ACTIONS.index("right")] == pytest.approx(-1.0 + 0.6 * -50.0)
    with pytest.raises(ValueError, match="slip"):
        g.to_mdp(slip=1.5)


def brute_force_grid_mdp(g: GridWorld, slip: float, hole_penalty: float) -> tuple[np.ndarray, np.ndarray]:
    """``(P[a, s, s'], R[s, a])`` of a grid, cell by cell and move by move."""
    moves = {"up": (-1, 0), "down": (1, 0), "left": (0, -1), "right": (0, 1), "stay": (0, 0)}
    cells = g.cells
    H, W = cells.shape
    n, A = g.n_states, len(ACTIONS)
    P, R = np.zeros((A, n, n)), np.zeros((n, A))
    for s in range(n):
        r, c = g.cell_of(s)
        if cells[r, c] in "O$":
            P[:, s, s] = 1.0
            continue
        for a in range(A):
            for b, name in enumerate(ACTIONS):
                p = (1.0 - slip) * (a == b) + slip / A
                dr, dc = moves[name]
                rr, cc = r + dr, c + dc
                t = g.state_of(rr, cc) if 0 <= rr < H and 0 <= cc < W and cells[rr, cc] != "#" else s
                P[a, s, t] += p
                bonus = {"$": g.goal_reward, "O": hole_penalty}.get(cells[g.cell_of(t)], 0.0)
                R[s, a] += p * (g.step_reward + bonus)
    return P, R


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("slip", [0.0, 0.3])
def test_grid_to_mdp_equals_the_cell_by_cell_model(seed, slip):
    """to_mdp builds the stacked arrays at once (no validation: right by construction): the
    same as a cell-by-cell construction, and the validating constructor accepts it as it is."""
    g = GridWorld.random(7, 9, p_obstacle=0.2, p_hole=0.08, rng=seed)
    m = g.to_mdp(slip=slip, hole_penalty=-40.0)
    P, R = brute_force_grid_mdp(g, slip, -40.0)
    for a in range(len(ACTIONS)):
        np.testing.assert_allclose(m.P[a].toarray(), P[a], rtol=0, atol=1e-15)
    np.testing.assert_allclose(m.R, R, rtol=1e-14, atol=1e-12)
    checked = MDP(m.P, m.R, m.terminal)
    np.testing.assert_array_equal(checked.dead, m.dead)
    assert (checked.P_stack != m.P_stack).nnz == 0
