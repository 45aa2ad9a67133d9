"""from_gymnasium: fake toy-text models, FrozenLake / CliffWalking / Taxi, and clear errors."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest

from lmdp.interop import from_gymnasium, start_distribution
from lmdp.mdp import MDP
from lmdp.planning import value_iteration


class FakeEnv:
    """Just what from_gymnasium reads: ``P`` (and optionally a start distribution)."""

    def __init__(self, P, initial_state_distrib=None):
        self.P = P
        if initial_state_distrib is not None:
            self.initial_state_distrib = initial_state_distrib


class Wrapper:
    """A gymnasium-like wrapper: the model sits on ``unwrapped``."""

    def __init__(self, env):
        self.unwrapped = env


def dict_value_iteration(P, gamma, tol=1e-13, max_iter=100_000):
    """Independent value iteration on a toy-text dictionary, using its ``terminated`` flags."""
    S = len(P)
    V = np.zeros(S)
    for _ in range(max_iter):
        new = np.array([
            max(sum(p * (r + (0.0 if term else gamma * V[s2])) for p, s2, r, term in P[s][a]) for a in P[s])
            for s in range(S)
        ])
        if np.max(np.abs(new - V)) <= tol:
            return new
        V = new
    raise AssertionError("no convergence")


# ---------------------------------------------------------------------------- fake models
def test_duplicates_are_summed_and_rewards_averaged():
    P = {
        0: {0: [(0.25, 1, 1.0, False), (0.25, 1, 3.0, False), (0.5, 2, 0.0, True)],
            1: [(1.0, 0, -1.0, False)]},
        1: {0: [(1.0, 2, 5.0, True)], 1: [(0.5, 0, 0.0, False), (0.5, 0, 0.0, False)]},
        2: {0: [(1.0, 2, 0.0, True)], 1: [(1.0, 2, 0.0, True)]},
    }
    m = from_gymnasium(FakeEnv(P))
    assert isinstance(m, MDP) and (m.n_states, m.n_actions) == (3, 2)
    np.testing.assert_allclose(m.P[0].toarray(), [[0, 0.5, 0.5], [0, 0, 1], [0, 0, 1]])
    np.testing.assert_allclose(m.P[1].toarray(), [[1, 0, 0], [1, 0, 0], [0, 0, 1]])
    # R(0, 0, 1) = (0.25 * 1 + 0.25 * 3) / 0.5 = 2, so R(0, 0) = 0.5 * 2 + 0.5 * 0 = 1
    np.testing.assert_allclose(m.R, [[1.0, -1.0], [5.0, 0.0], [0.0, 0.0]])
    assert m.terminal.tolist() == [False, False, True]


def test_terminated_flags_make_absorbing_terminal_states():
    # state 1 is entered with terminated=True, but P lists moves out of it (as CliffWalking's goal)
    P = {
        0: {0: [(1.0, 1, 10.0, True)]},
        1: {0: [(0.5, 0, 3.0, False), (0.5, 1, 7.0, True)]},
    }
    m = from_gymnasium(FakeEnv(P), discount=0.5)
    assert m.terminal.tolist() == [False, True]
    np.testing.assert_allclose(m.P[0].toarray(), [[0, 1], [0, 1]])
    np.testing.assert_allclose(m.R, [[10.0], [0.0]])  # the entering reward is kept, the terminal pays 0
    assert m.discount == 0.5
    np.testing.assert_allclose(value_iteration(m).V, [10.0, 0.0])


def test_wrappers_are_looked_through_and_zero_probability_outcomes_dropped():
    P = {0: {0: [(1.0, 1, -1.0, True), (0.0, 0, 99.0, True)]}, 1: {0: [(1.0, 1, 0.0, True)]}}
    m = from_gymnasium(Wrapper(FakeEnv(P)))
    assert m.terminal.tolist() == [False, True]  # the 0-probability "terminated" into 0 does not count
    np.testing.assert_allclose(m.R[0], [-1.0])


def test_start_distribution():
    P = {0: {0: [(1.0, 1, 0.0, True)]}, 1: {0: [(1.0, 1, 0.0, True)]}}
    assert start_distribution(FakeEnv(P)) is None
    np.testing.assert_allclose(start_distribution(Wrapper(FakeEnv(P, [0.25, 0.75]))), [0.25, 0.75])
    with pytest.raises(ValueError, match="probability distribution"):
        start_distribution(FakeEnv(P, [0.5, 0.6]))


def test_reachable_conflicting_terminated_flags_warn():
    # state 2 is entered with terminated=True from 0 and with terminated=False from 1
    P = {
        0: {0: [(1.0, 2, 1.0, True)], 1: [(1.0, 1, 0.0, False)]},
        1: {0: [(1.0, 2, 1.0, False)], 1: [(1.0, 1, -1.0, False)]},
        2: {0: [(1.0, 2, 0.0, True)], 1: [(1.0, 2, 0.0, True)]},
    }
    with pytest.warns(UserWarning, match="terminated=False"):
        m = from_gymnasium(FakeEnv(P, [1.0, 0.0, 0.0]))
    assert m.terminal.tolist() == [False, False, True]
    # unreachable from the start (as in Taxi): no warning
    P[0][1] = [(1.0, 0, -1.0, False)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        from_gymnasium(FakeEnv(P, [1.0, 0.0, 0.0]))


@pytest.mark.parametrize(
    "env, match",
    [
        (object(), "has no tabular model"),
        (FakeEnv([[(1.0, 0, 0.0, True)]]), "not a dictionary"),
        (FakeEnv({0: {0: [(1.0, 0, 0.0, True)]}, 2: {0: [(1.0, 0, 0.0, True)]}}), "no entry for 1"),
        (FakeEnv({0: {0: [(1.0, 1, 0.0, True)], 1: [(1.0, 0, 0, 0)]}, 1: {0: [(1.0, 1, 0, True)]}}), "no entry for action 1"),
        (FakeEnv({0: {0: [(1.0, 0, 0.0)]}}), "expected \\(prob, next_state, reward, terminated\\)"),
        (FakeEnv({0: {0: [(1.0, 3, 0.0, True)]}}), "outside"),
        (FakeEnv({0: {0: []}}), "is empty"),
        (FakeEnv({0: {0: [(0.5, 0, 0.0, False)]}}), "row-stochastic"),
        (FakeEnv({0: {0: [(1.0, 1, -np.inf, True)]}, 1: {0: [(1.0, 1, 0.0, True)]}}), "non-finite rewards"),
        (FakeEnv({0: {0: [(1.0, 0, 0.0, False)]}}), "undiscounted MDP"),
    ],
)
def test_clear_errors(env, match):
    with pytest.raises(TypeError if match == "not a dictionary" else ValueError, match=match):
        from_gymnasium(env)


def test_bad_discount():
    with pytest.raises(ValueError, match="discount"):
        from_gymnasium(FakeEnv({0: {0: [(1.0, 0, 0.0, True)]}}), discount=1.5)


@pytest.mark.slow
def test_importing_interop_does_not_import_gymnasium():
    code = ("import sys, lmdp, lmdp.interop; print('gymnasium' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False"]


def test_a_start_state_that_episodes_can_end_in_is_reported():
    # state 0 starts episodes and is also entered with terminated=True: the MDP makes it absorbing
    P = {0: {0: [(0.5, 1, 1.0, False), (0.5, 0, -1.0, True)]},
         1: {0: [(1.0, 2, 5.0, True)]},
         2: {0: [(1.0, 2, 0.0, True)]}}
    with pytest.warns(UserWarning, match="start states 0 are also entered with terminated=True"):
        m = from_gymnasium(FakeEnv(P, initial_state_distrib=np.array([1.0, 0.0, 0.0])))
    assert m.terminal.tolist() == [True, False, True]


# ---------------------------------------------------------------------------- gymnasium
@pytest.fixture(scope="module")
def gym():
    return pytest.importorskip("gymnasium")


@pytest.mark.parametrize("gamma", [0.9, 1.0])
@pytest.mark.parametrize("name", ["4x4", "8x8"])
def test_frozenlake_value_iteration_matches_the_toy_text_model(gym, name, gamma):
    env = gym.make("FrozenLake-v1", map_name=name)  # slippery by default
    P = env.unwrapped.P
    m = from_gymnasium(env, discount=gamma)
    n = 4 if name == "4x4" else 8
    desc = env.unwrapped.desc.ravel()
    assert (m.n_states, m.n_actions) == (n * n, 4)
    assert np.flatnonzero(m.terminal).tolist() == np.flatnonzero(np.isin(desc, [b"H", b"G"])).tolist()
    # duplicates: a slippery move into a corner lists the same next state twice; they are summed
    assert m.P_stack.nnz < sum(len(P[s][a]) for s in P for a in P[s])
    V = value_iteration(m, tol=1e-13).V
    ref = dict_value_iteration(P, gamma)
    np.testing.assert_allclose(V, ref, atol=1e-9)
    d0 = start_distribution(env)
    assert d0[0] == 1.0
    if name == "4x4" and gamma == 1.0:
        assert abs(V[0] - 0.8235) < 1e-3  # the known success probability of the optimal policy


def test_cliffwalking(gym):
    env = gym.make("CliffWalking-v1")
    m = from_gymnasium(env)
    assert (m.n_states, m.n_actions) == (48, 4)
    assert np.flatnonzero(m.terminal).tolist() == [47]
    d0 = start_distribution(env)
    assert np.flatnonzero(d0).tolist() == [36]
    res = value_iteration(m)
    assert res.V[36] == pytest.approx(-13.0)  # 13 steps along the cliff edge
    # the toy-text model lets the goal continue; the MDP ends there: compare the other states
    ref = dict_value_iteration(env.unwrapped.P, 0.9)
    V = value_iteration(from_gymnasium(env, discount=0.9)).V
    np.testing.assert_allclose(V[:47], ref[:47], atol=1e-9)


def test_taxi(gym):
    env = gym.make("Taxi-v4")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # Taxi's unreachable terminated=False entries do not warn
        m = from_gymnasium(env, discount=0.9)
    assert (m.n_states, m.n_actions) == (500, 6)
    assert m.terminal.sum() == 4  # passenger delivered, taxi at the destination
    d0 = start_distribution(env)
    assert d0.size == 500 and np.count_nonzero(d0) == 300
    # from the start states the episode never enters a terminal state without terminated=True
    start = d0 > 0
    ref = dict_value_iteration(env.unwrapped.P, 0.9)
    np.testing.assert_allclose(value_iteration(m).V[start], ref[start], atol=1e-9)


def test_blackjack_has_no_model(gym):
    with pytest.raises(ValueError, match="BlackjackEnv has no tabular model"):
        from_gymnasium(gym.make("Blackjack-v1"))
