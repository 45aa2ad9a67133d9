"""Q-learning: the pure update rule, convergence on a tiny chain, paper-map behaviour, seeds."""

from __future__ import annotations

import numpy as np
import pytest

from lmdp.domains import GridWorld
from lmdp.learning.qlearning import q_learning, q_update
from lmdp.mdp import MDP
from lmdp.planning import value_iteration


def test_q_update_hand_computed():
    assert q_update(0.0, -1.0, 2.0, 0.5, 0.9) == pytest.approx(0.5 * (-1.0 + 0.9 * 2.0))
    assert q_update(3.0, 1.0, 0.0, 1.0, 1.0) == pytest.approx(1.0)
    assert q_update(3.0, 1.0, 5.0, 0.0 + 1e-12, 1.0) == pytest.approx(3.0)


def test_reaches_q_star_on_tiny_chain():
    # 0 -> 1 -> 2 (terminal); action 0 moves right, action 1 stays; reward -1
    right = np.array([[0, 1, 0], [0, 0, 1], [0, 0, 1.0]])
    m = MDP([right, np.eye(3)], [[-1, -1], [-1, -1], [0, 0]], [False, False, True], discount=0.9)
    res = q_learning(m, start=0, episodes=3000, alpha=0.2, epsilon=1.0, epsilon_decay=0.999, rng=1)
    Q_star = value_iteration(m, tol=1e-13).Q
    np.testing.assert_allclose(res.Q[:2], Q_star[:2], atol=1e-3)


@pytest.fixture(scope="module")
def paper():
    g = GridWorld.named("paper")
    return g, g.to_mdp()


def test_same_seed_same_curves(paper):
    g, m = paper
    a = q_learning(m, start=g.start, rng=7, episodes=300)
    b = q_learning(m, start=g.start, rng=7, episodes=300)
    c = q_learning(m, start=g.start, rng=8, episodes=300)
    np.testing.assert_array_equal(a.returns, b.returns)
    np.testing.assert_array_equal(a.Q, b.Q)
    assert not np.array_equal(a.returns, c.returns)


def test_greedy_path_matches_value_iteration_for_most_seeds(paper):
    g, m = paper
    vi = value_iteration(m)
    seeds = range(10)
    hits = 0
    for s in seeds:
        res = q_learning(g, rng=s)
        assert res.returns.shape == (2500,) and res.steps.shape == (2500,)
        # the greedy path is optimal when its return equals the optimum from the start
        if res.reached_terminal and len(res.greedy_path) - 1 == 10 - vi.V[g.start]:
            hits += 1
    assert hits / len(seeds) >= 0.8  # measured: 10 of 10


def test_result_fields(paper):
    g, m = paper
    res = q_learning(m, start=g.start, rng=0, episodes=500)
    assert 1 <= res.stable_episode <= 500 and 1 <= res.value_stable_episode <= 500
    assert res.greedy_path[0] == g.start
    assert res.params["episodes"] == 500 and res.params["discount"] == 1.0
    np.testing.assert_array_equal(res.V, res.Q.max(axis=1))
    assert res.steps.min() >= 1 and res.seconds >= 0


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"episodes": 0}, "episodes"),
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": 1.5}, "alpha"),
        ({"epsilon": -0.1}, "epsilon"),
        ({"max_steps": 0}, "max_steps"),
        ({"discount": 2.0}, "discount"),
        ({"Q0": np.zeros((2, 2))}, "Q0"),
    ],
)
def test_errors(paper, kw, match):
    g, m = paper
    with pytest.raises(ValueError, match=match):
        q_learning(m, start=g.start, **kw)


def test_start_errors(paper):
    g, m = paper
    with pytest.raises(ValueError, match="start"):
        q_learning(m)
    with pytest.raises(ValueError, match="terminal"):
        q_learning(m, start=int(g.goals[0]))
    with pytest.raises(TypeError, match="MDP"):
        q_learning(object())


def test_bad_seed_and_q0(paper):
    g, m = paper
    with pytest.raises(TypeError, match="rng must be None, an integer seed"):
        q_learning(m, start=g.start, rng="x", episodes=1)
    with pytest.raises(ValueError, match="a seed must be >= 0"):
        q_learning(m, start=g.start, rng=-1, episodes=1)
    with pytest.raises(ValueError, match="finite"):
        q_learning(m, start=g.start, Q0=np.full((m.n_states, m.n_actions), np.nan), episodes=1)


def test_a_progress_callback_changes_nothing():
    import lmdp
    from lmdp.domains import GridWorld
    from lmdp.learning import q_learning

    calls = []
    a = q_learning(GridWorld.named("paper"), rng=3, episodes=250)
    b = q_learning(GridWorld.named("paper"), rng=3, episodes=250, callback=calls.append)
    np.testing.assert_array_equal(a.Q, b.Q)
    np.testing.assert_array_equal(a.returns, b.returns)
    assert (a.stable_episode, a.value_stable_episode) == (b.stable_episode, b.value_stable_episode)
    assert calls[-1] == lmdp.Progress("q_learning", 250, 250) and len(calls) == 125  # every 2 episodes
    old = []
    with pytest.warns(DeprecationWarning, match="two arguments is deprecated"):
        q_learning(GridWorld.named("paper"), rng=3, episodes=250, callback=lambda d, t: old.append((d, t)))
    assert old[-1] == (250, 250) and len(old) == 125


def test_a_callback_that_returns_true_stops_after_its_chunk(paper):
    g, m = paper
    full = q_learning(m, start=g.start, rng=5, episodes=300)
    res = q_learning(m, start=g.start, rng=5, episodes=300, callback=lambda p: p.done >= 30)
    assert res.returns.shape == res.steps.shape == (30,)  # chunks of 3 episodes (1 % of 300)
    np.testing.assert_array_equal(res.returns, full.returns[:30])


def test_rng_and_its_deprecated_name(paper):
    g, m = paper
    a = q_learning(m, start=g.start, rng=11, episodes=100)
    with pytest.warns(DeprecationWarning, match="q_learning: seed= is deprecated, use rng="):
        b = q_learning(m, start=g.start, seed=11, episodes=100)
    np.testing.assert_array_equal(a.Q, b.Q)
    c = q_learning(m, start=g.start, rng=np.random.default_rng(11), episodes=100)
    d = q_learning(m, start=g.start, rng=np.random.default_rng(11), episodes=100)
    np.testing.assert_array_equal(c.Q, d.Q)
    with pytest.raises(TypeError, match="give rng= only"):
        q_learning(m, start=g.start, rng=1, seed=1, episodes=1)


def test_q_learning_returns_is_q_learning_per_alpha_and_seed(paper):
    from lmdp.learning.qlearning import q_learning_returns

    g, m = paper
    curves = q_learning_returns(m, alphas=(0.1, 0.5), seeds=range(2, 4), episodes=40, start=g.start)
    assert list(curves) == [0.1, 0.5] and curves[0.5].shape == (2, 40)
    np.testing.assert_array_equal(curves[0.5][1], q_learning(m, start=g.start, alpha=0.5, rng=3, episodes=40).returns)
    assert q_learning_returns(g, alphas=[0.2], seeds=3, episodes=5)[0.2].shape == (3, 5)
    with pytest.raises(ValueError, match="seeds"):
        q_learning_returns(g, seeds=[])
