"""The flat baseline of Figure 2.4: Q-learning on Taxi with MAXQ-Q's start states."""

from __future__ import annotations

import numpy as np
import pytest

from lmdp.learning.flatq import FlatQResult, flat_greedy_returns, flat_q_learning
from lmdp.learning.maxq import maxq_q_learning
from lmdp.planning import value_iteration


def test_flat_q_learning(taxi):
    f = flat_q_learning(taxi, episodes=1000, rng=0)
    m = maxq_q_learning(taxi, episodes=1000, rng=0)
    np.testing.assert_array_equal(f.starts, m.starts)  # same seed, same start states
    assert isinstance(f, FlatQResult) and f.Q.shape == (500, 6) and f.returns.shape == (1000,)
    g = flat_q_learning(taxi, episodes=1000, rng=0)
    np.testing.assert_array_equal(g.returns, f.returns)
    assert f.returns[-100:].mean() > 0  # it learns too, more slowly
    assert set(f.starts.tolist()) <= set(taxi.initial_states().tolist())
    with pytest.warns(DeprecationWarning, match="flat_q_learning: seed= is deprecated"):
        old = flat_q_learning(taxi, episodes=1000, seed=0)
    np.testing.assert_array_equal(old.Q, f.Q)


def test_flat_greedy_returns(taxi):
    starts = taxi.initial_states()
    V = value_iteration(taxi.to_mdp())
    np.testing.assert_allclose(flat_greedy_returns(V.Q, taxi, starts), V.V[starts])  # the optimal Q's policy
    f = flat_q_learning(taxi, episodes=200, rng=1)
    np.testing.assert_array_equal(flat_greedy_returns(f, taxi), flat_greedy_returns(f.Q, taxi, starts))
    # a policy that never delivers is cut at max_steps: -1 a step
    assert flat_greedy_returns(np.zeros((500, 6)), taxi, [int(starts[0])], max_steps=7).tolist() == [-7.0]
    with pytest.raises(ValueError, match="shape"):
        flat_greedy_returns(np.zeros((5, 6)), taxi)
