"""The first-exit system in sweep order read from ``P`` itself (issue 14: no log system alongside).

Without transition rewards, :attr:`LMDP.valued_order`, :attr:`LMDP.ordered_system`, the
terminal edges and the residual of a ``stable`` solve no longer go through
:attr:`LMDP.log_system`. Each is compared here, bit for bit, with the same thing computed
through the log system (the earlier path, still taken when the log system exists), on models
with unreachable states, ``-inf`` rewards (terminal and not), self-loops and positive rewards,
and the reachability and lower bound with an independent computation.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import lmdp
from lmdp import LMDP
from lmdp.solve import _residual, _valued_mask

from reference import reachable_value_mask, value_iteration


def awkward_model(seed: int, n: int = 40) -> tuple:
    """A sparse random model: some non-terminal states never reach a rewarding terminal, some
    have reward -inf, one terminal has reward -inf, several rows loop on themselves."""
    rng = np.random.default_rng(seed)
    P = (rng.random((n, n)) < 0.12) * rng.random((n, n))
    np.fill_diagonal(P, np.where(rng.random(n) < 0.5, rng.random(n), 0.0))
    terminal = np.zeros(n, bool)
    terminal[rng.choice(n, 6, replace=False)] = True
    P[terminal] = 0.0
    P[terminal, terminal] = 1.0
    closed = rng.choice(np.flatnonzero(~terminal), 5, replace=False)  # a class that never ends
    P[np.ix_(closed, np.arange(n))] = 0.0
    P[np.ix_(closed, closed)] = rng.random((5, 5)) + 0.1
    empty = P.sum(axis=1) == 0
    P[empty, empty] = 1.0
    P /= P.sum(axis=1, keepdims=True)
    r = np.where(terminal, rng.uniform(-3, 3, n), -rng.uniform(0.05, 2.0, n))
    free = np.flatnonzero(~terminal & ~np.isin(np.arange(n), closed))
    r[rng.choice(free, 3, replace=False)] = -np.inf
    r[np.flatnonzero(terminal)[0]] = -np.inf
    return sp.csr_matrix(P), r, terminal, float(rng.uniform(0.3, 3.0))


def models():
    out = [awkward_model(s) for s in range(8)]
    g = lmdp.GridWorld.random(14, 19, rng=2, hole_reward=-4.0)
    m = g.to_lmdp()
    out.append((m.P, m.rewards.copy(), m.terminal.copy(), m.temperature))
    return out


def pair(args):
    """The same model twice: one left to the direct path, one with its log system built first."""
    P, r, t, tau = args
    direct, via = LMDP(P, r, t, temperature=tau), LMDP(P, r, t, temperature=tau)
    via.log_system  # noqa: B018 - the earlier path
    return direct, via


@pytest.mark.parametrize("args", models())
def test_direct_order_system_and_edges_equal_the_log_system_path(args):
    direct, via = pair(args)
    np.testing.assert_array_equal(direct.valued_order, via.valued_order)
    assert direct.valued_order.dtype == via.valued_order.dtype
    for a, b in zip(direct.ordered_system, via.ordered_system):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    for a, b in zip(direct.terminal_edges, via.terminal_edges):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(direct.log_rhs(1.0), via.log_system.logb)
    assert "log_system" not in direct.__dict__  # none of it built the log system
    # the terminal edges as the log system once computed them, in numpy
    P, n = direct.P, direct.n_states
    rows = np.repeat(np.arange(n), np.diff(P.indptr))
    kT = ~direct.terminal[rows] & direct.terminal[P.indices]
    pos, tpos = np.cumsum(~direct.terminal) - 1, np.cumsum(direct.terminal) - 1
    with np.errstate(divide="ignore"):
        logc = (direct.rewards / direct.temperature)[rows] + np.log(P.data)
    e = direct.terminal_edges
    np.testing.assert_array_equal(e.rows, pos[rows[kT]])
    np.testing.assert_array_equal(e.cols, tpos[P.indices[kT]])
    np.testing.assert_array_equal(e.logc, logc[kT])


@pytest.mark.parametrize("args", models())
def test_valued_states_are_those_that_reach_a_rewarding_terminal(args):
    direct, _ = pair(args)
    P, r, t, _tau = args
    want = reachable_value_mask(P.toarray(), r, t)[~t]
    np.testing.assert_array_equal(_valued_mask(direct), want)


@pytest.mark.parametrize("args", models())
def test_stable_solve_and_residual_equal_the_log_system_path(args):
    direct, via = pair(args)
    a, b = lmdp.solve(direct, method="stable"), lmdp.solve(via, method="stable")
    assert "log_system" not in direct.__dict__
    np.testing.assert_array_equal(a.V, b.V)
    assert (a.residual, a.n_iter, a.converged, a.underflow) == (b.residual, b.n_iter, b.converged, b.underflow)
    # the residual on the ordered system against the one over N, same iterate, bit for bit
    u = a.V[direct.N] / direct.temperature
    fresh = LMDP(*args[:3], temperature=args[3])
    fresh.log_system  # noqa: B018 - no ordered system: _residual takes the log system
    assert _residual(direct, u, _valued_mask(direct), 1.0) == _residual(fresh, u, _valued_mask(fresh), 1.0)
    assert "ordered_system" not in fresh.__dict__
    ref = value_iteration(args[0].toarray(), args[1], args[2], args[3])
    np.testing.assert_allclose(a.V, ref, rtol=1e-8, atol=1e-8)


def test_ordered_residual_counts_lost_states_and_an_empty_system():
    direct, via = pair(awkward_model(3))
    lmdp.solve(direct, method="stable")
    lmdp.solve(via, method="stable")
    u = np.zeros(direct.N.size)
    u[direct.valued_order[:2]] = -np.inf  # two valued states whose z underflowed
    assert _residual(direct, u, _valued_mask(direct), 1.0) == (np.inf, np.inf, 2)
    fresh = LMDP(*awkward_model(3)[:3], temperature=awkward_model(3)[3])
    assert _residual(fresh, u, _valued_mask(fresh), 1.0) == (np.inf, np.inf, 2)
    # no valued state at all: every terminal reward -inf
    P, r, t, tau = awkward_model(4)
    r = np.where(t, -np.inf, r)
    m = LMDP(P, r, t, temperature=tau)
    sol = lmdp.solve(m, method="stable")
    assert np.all(sol.V[m.N] == -np.inf) and sol.residual == 0.0


def test_positive_rewards():
    P = sp.csr_matrix([[0.5, 0.25, 0.25], [0.3, 0.3, 0.4], [0.0, 0.0, 1.0]])
    t = np.array([False, False, True])
    for r in ([0.3, -2.0, 0.0], [-0.5, 0.1, 1.0]):
        direct = LMDP(P, r, t)
        via = LMDP(P, r, t)
        via.log_system  # noqa: B018
        for x, y in zip(direct.ordered_system, via.ordered_system):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(lmdp.solve(direct).V, lmdp.solve(via).V)
    with pytest.raises(ValueError, match="singular system"):  # the full check, not the fast exit
        LMDP(P, [0.8, -2.0, 0.0], t)


@pytest.mark.parametrize("r_max, fast", [(-1.0, True), (-1e-6, True), (-1e-12, False), (0.0, False), (0.5, False)])
def test_rows_contract_only_where_every_row_sums_below_the_threshold(r_max, fast):
    P = sp.csr_matrix([[0.5, 0.5], [0.0, 1.0]])
    m = LMDP(P, [r_max, 0.0], [False, True])
    assert m._rows_contract() is fast
    R = sp.csr_matrix([[0.0, 0.5], [0.0, 0.0]])  # a positive transition reward: the full check
    assert not LMDP(P, [-1.0, 0.0], [False, True], transition_rewards=R)._rows_contract()


def test_fast_exit_keeps_the_singular_error_of_q_near_one():
    # a closed class with reward -1e-14: q rounds to within 1e-12 of one, still singular
    P = sp.csr_matrix([[0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="singular system"):
        LMDP(P, [-1e-14, -1e-14, 0.0], [False, False, True])
