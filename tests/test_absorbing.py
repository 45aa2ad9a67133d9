"""Expected steps and absorption probabilities of the optimal policy, against dense solves."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import lmdp_cases
from lmdp.model import LMDP
from lmdp.solve import solve


def dense_reference(sol):
    """``t = (I - pi_SS)^-1 1`` and ``h = (I - pi_SS)^-1 pi_S,T`` by a dense solve."""
    pi = sol.policy.toarray()
    T = sol.model.terminal
    S = np.flatnonzero(~T & np.isfinite(sol.V))
    A = np.eye(S.size) - pi[np.ix_(S, S)]
    t = np.linalg.solve(A, np.ones(S.size)) if S.size else np.zeros(0)
    h = np.linalg.solve(A, pi[np.ix_(S, np.flatnonzero(T))]) if S.size else np.zeros((0, T.sum()))
    return S, t, h


@settings(max_examples=40, deadline=None)
@given(lmdp_cases())
def test_expected_steps_and_absorption_match_a_dense_solve(case):
    m = LMDP(case.P, case.rewards, case.terminal, temperature=case.tau)
    sol = solve(m)
    S, t, h = dense_reference(sol)
    steps = sol.expected_steps()
    np.testing.assert_allclose(steps[S], t, rtol=1e-8)
    assert np.all(steps[m.terminal] == 0)
    for k, target in enumerate(m.T):
        mask = np.zeros(m.n_states, bool)
        mask[target] = True
        p = sol.absorption_probability(mask)
        np.testing.assert_allclose(p[S], h[:, k], rtol=1e-8, atol=1e-12)
        assert np.all((p[S] >= 0) & (p[S] <= 1))


def corridor(length: int, tau: float) -> LMDP:
    """0 is the goal; stay/left/right, 1/3 each (the wall turns right into stay); reward -1."""
    P = np.zeros((length, length))
    P[0, 0] = 1.0
    for i in range(1, length):
        P[i, i - 1] += 1 / 3
        P[i, i] += 1 / 3
        P[i, min(i + 1, length - 1)] += 1 / 3
    r = -np.ones(length)
    r[0] = 0.0
    return LMDP(P, r, np.arange(length) == 0, temperature=tau)


@pytest.mark.parametrize("tau", [1e4, 1e6])
def test_expected_steps_where_the_policy_mixes_slowly(tau):
    """At a high temperature the optimal walk is nearly passive: ~10^5-10^6 steps to the goal,
    far more sweeps than Gauss-Seidel may take (it used to fail: 'did not converge')."""
    sol = solve(corridor(1000, tau))
    S, t, h = dense_reference(sol)
    steps = sol.expected_steps()
    assert steps[-1] > 5e4
    np.testing.assert_allclose(steps[S], t, rtol=1e-7)
    p = sol.absorption_probability(np.arange(1000) == 0)
    assert np.all(p <= 1.0) and np.allclose(p[S], 1.0, rtol=1e-9)
