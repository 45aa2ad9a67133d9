"""Value and policy iteration against hand-computed MDPs, each other, and brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lmdp.domains import GridWorld
from lmdp.mdp import MDP
from lmdp.planning import policy_iteration, value_iteration


def chain(n=4, p_slip=0.0, discount=1.0):
    """States 0..n-1, n-1 terminal; action 0 right (slips back with p_slip), action 1 stays; reward -1."""
    right = np.zeros((n, n))
    stay = np.eye(n)
    for s in range(n - 1):
        right[s, s + 1] = 1 - p_slip
        right[s, max(s - 1, 0)] += p_slip
    right[n - 1, n - 1] = 1.0
    R = np.full((n, 2), -1.0)
    R[n - 1] = 0.0
    return MDP([right, stay], R, np.arange(n) == n - 1, discount=discount)


def test_hand_computed_chain_undiscounted():
    for solver in (value_iteration, policy_iteration):
        res = solver(chain())
        np.testing.assert_allclose(res.V, [-3, -2, -1, 0])
        assert res.converged and res.policy[:3].tolist() == [0, 0, 0]
        assert res.residual < 1e-12


def test_hand_computed_chain_discounted():
    g = 0.5
    res = value_iteration(chain(discount=g), tol=1e-13)
    # V(2) = -1, V(1) = -1 + g V(2), V(0) = -1 + g V(1)
    np.testing.assert_allclose(res.V[:3], [-1 - g * (1 + g), -1 - g, -1.0], atol=1e-12)


def test_slippery_chain_against_closed_form():
    # V(s) for a first-exit chain with slips: solve the linear system of the always-right policy
    m = chain(n=5, p_slip=0.3)
    A = np.eye(4) - m.P[0].toarray()[:4, :4]
    exact = np.linalg.solve(A, -np.ones(4))
    for solver in (value_iteration, policy_iteration):
        np.testing.assert_allclose(solver(m).V[:4], exact, rtol=1e-9)


def _random_mdp(seed, S, A, discount):
    rng = np.random.default_rng(seed)
    P = []
    for _ in range(A):
        M = rng.random((S, S)) * (rng.random((S, S)) < 0.5)
        M[:, S - 1] += 0.05  # every action can end
        M[S - 1] = 0.0
        M[S - 1, S - 1] = 1.0
        P.append(M / M.sum(axis=1, keepdims=True))
    R = -rng.random((S, A))
    return MDP(P, R, np.arange(S) == S - 1, discount=discount)


def _brute_force(m: MDP):
    """Best over every deterministic policy of its exact evaluation."""
    S, A = m.n_states, m.n_actions
    best = np.full(S, -np.inf)
    N = np.flatnonzero(~m.terminal)
    for pol in itertools.product(range(A), repeat=N.size):
        Ppi = np.array([m.P[a].toarray()[s] for s, a in zip(N, pol)])[:, N]
        r = m.R[N, list(pol)]
        V = np.linalg.solve(np.eye(N.size) - m.discount * Ppi, r)
        best[N] = np.maximum(best[N], V)
    best[m.terminal] = 0.0
    return best


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), S=st.integers(2, 5), A=st.integers(1, 3), disc=st.sampled_from([1.0, 0.9]))
def test_random_mdps_against_brute_force(seed, S, A, disc):
    m = _random_mdp(seed, S, A, disc)
    exact = _brute_force(m)
    vi = value_iteration(m, tol=1e-12)
    pi = policy_iteration(m)
    np.testing.assert_allclose(vi.V, exact, atol=1e-8)
    np.testing.assert_allclose(pi.V, exact, atol=1e-9)
    assert vi.converged and pi.converged


@pytest.mark.parametrize("kw", [{}, {"slip": 0.1}, {"discount": 0.9}, {"slip": 0.2, "discount": 0.95}])
def test_vi_and_pi_agree_on_paper(kw):
    m = GridWorld.named("paper").to_mdp(**kw)
    vi, pi = value_iteration(m, tol=1e-12), policy_iteration(m)
    np.testing.assert_allclose(vi.V, pi.V, atol=1e-8)
    assert vi.residual < 1e-8


def test_paper_optimum_is_the_shortest_path():
    g = GridWorld.named("paper")
    res = value_iteration(g.to_mdp())
    # deterministic, step -1, goal +10: V(start) = 10 - (shortest path length), found by BFS here
    from collections import deque

    free = {(r, c) for r in range(g.shape[0]) for c in range(g.shape[1]) if g.cells[r, c] in ".XS$"}
    start, goal = g.cell_of(g.start), g.cell_of(int(g.goals[0]))
    dist, q = {start: 0}, deque([start])
    while q:
        r, c = q.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nxt = (r + dr, c + dc)
            if nxt in free and nxt not in dist:
                dist[nxt] = dist[(r, c)] + 1
                q.append(nxt)
    assert res.V[g.start] == pytest.approx(10 - dist[goal])


def test_errors():
    m = chain()
    with pytest.raises(ValueError, match="tol"):
        value_iteration(m, tol=0)
    with pytest.raises(ValueError, match="max_iter"):
        value_iteration(m, max_iter=0)
    with pytest.raises(ValueError, match="V0"):
        value_iteration(m, V0=np.zeros(2))
    with pytest.raises(ValueError, match="policy"):
        policy_iteration(m, policy=[5, 0, 0, 0])


def test_not_converged_is_reported():
    res = value_iteration(GridWorld.named("paper").to_mdp(slip=0.2), max_iter=2)
    assert not res.converged and res.n_iter == 2 and res.residual > 1e-3


def test_walled_in_cells_are_dead_with_value_minus_inf():
    g = GridWorld.from_text("X.#.\n..#.\n..#$\n")  # the goal's column is cut off from X's 6 cells
    g2 = GridWorld.from_text("X.#.\n..##\n...$\n")  # (0, 3) is walled in: it can never end
    m = g2.to_mdp()
    dead = g2.state_of(0, 3)
    assert m.dead[dead] and m.dead.sum() == 1
    for solver in (value_iteration, policy_iteration):
        res = solver(m)
        assert res.V[dead] == -np.inf and np.isfinite(res.V[g2.start])
        assert res.residual < 1e-9
    assert g.to_mdp().dead.sum() == 6


def test_unbounded_undiscounted_policy_is_refused():
    # action 0 stays with reward +1 forever, action 1 ends with reward -1: the value is unbounded
    stay, go = np.eye(2), np.array([[0.0, 1.0], [0.0, 1.0]])
    m = MDP([stay, go], [[1.0, -1.0], [0.0, 0.0]], [False, True])
    with pytest.raises(ValueError, match="unbounded"):
        policy_iteration(m)
    res = value_iteration(m, max_iter=50)
    assert not res.converged


@pytest.mark.parametrize("kw, error, match", [({"tol": "a"}, ValueError, "tol"), ({"tol": None}, TypeError, "tol"),
                                              ({"max_iter": float("inf")}, TypeError, "max_iter"),
                                              ({"max_iter": 0}, ValueError, "max_iter"),
                                              ({"V0": [np.inf, 0, 0, 0]}, ValueError, "finite")])
def test_more_bad_arguments(kw, error, match):
    with pytest.raises(error, match=match):
        value_iteration(chain(), **kw)


@pytest.mark.parametrize("gamma", [0.99, 1.0])
def test_stochastic_value_iteration_starts_low_not_at_zero(gamma):
    # from V = 0 the values of a negative-reward problem start too high and fall about one step's
    # reward per sweep (a sweep per hop of the diameter); the default start is the worst reward per
    # hop, which needs far fewer sweeps for the same answer
    mdp = GridWorld.open(40, 40, goal=(0, 0)).to_mdp(slip=0.2, discount=gamma)
    default = value_iteration(mdp, tol=1e-10)
    zero = value_iteration(mdp, tol=1e-10, V0=np.zeros(mdp.n_states))
    exact = policy_iteration(mdp)
    assert default.converged and zero.converged
    assert default.n_iter < 0.6 * zero.n_iter
    np.testing.assert_allclose(default.V, exact.V, rtol=0, atol=1e-7)
    np.testing.assert_allclose(zero.V, exact.V, rtol=0, atol=1e-7)


def test_stochastic_value_iteration_start_stays_finite_for_huge_penalties():
    # the worst reward per hop overflows to -inf here; a -inf start could never rise again where
    # every action may slip onto it, so the start is clipped to the finite range
    grid = GridWorld.open(30, 30, goal=(0, 0)).to_mdp(slip=0.2, discount=1.0)
    R = grid.R.copy()
    R[~grid.terminal, 4] = -1e307  # staying costs a fortune; the values stay modest
    mdp = MDP([grid.P_stack[a::5].tocsr() for a in range(5)], R, grid.terminal, discount=1.0)
    res = value_iteration(mdp)
    exact = policy_iteration(mdp)
    assert res.converged and np.isfinite(res.V).all()
    assert np.abs(exact.V).max() < 1e3
    np.testing.assert_allclose(res.V, exact.V, rtol=1e-9, atol=0)
