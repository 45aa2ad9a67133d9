"""The optimal controlled transitions (3.1.13, 3.2.3), sampling and the most likely path."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given
from hypothesis import strategies as st

import reference as ref
from conftest import lmdp_cases
from lmdp.model import LMDP
from lmdp.policy import controlled_policy, most_likely_path, sample_trajectory
from lmdp.solve import solve

any_case = st.one_of(lmdp_cases(), lmdp_cases(transition_rewards=True))


def expected_policy(case, V, gamma=1.0):
    """(3.1.13)/(3.2.3) from a value vector: ``pi_ij ~ P_ij exp((R_ij + gamma V_j) / tau)``; rows with no
    finite value ahead keep the passive dynamics; terminal rows stay absorbing."""
    P = case.P
    Rd = np.zeros_like(P) if case.R is None else case.R
    with np.errstate(divide="ignore"):
        X = np.where(P > 0, np.log(P) + (Rd + gamma * V[None, :]) / case.tau, -np.inf)
    pi = np.zeros_like(P)
    for i in range(case.n):
        m = X[i].max()
        if m == -np.inf:
            pi[i] = P[i]
        else:
            w = np.exp(X[i] - m)
            pi[i] = w / w.sum()
    return pi


@given(case=any_case)
def test_policy_is_a_stochastic_matrix_on_P_pattern(case):
    sol = solve(case.model, tol=1e-13)
    pi = sol.policy
    assert sp.issparse(pi) and pi.format == "csr"
    assert pi.shape == (case.n, case.n)
    D = pi.toarray()
    assert np.all(D >= 0)
    assert np.all(D[case.P == 0] == 0)
    np.testing.assert_allclose(D.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(D[case.T], np.eye(case.n)[case.T])
    # exactly P's sparsity pattern (entries may be 0 where z_j = 0)
    Pm = case.model.P
    np.testing.assert_array_equal(pi.indptr, Pm.indptr)
    np.testing.assert_array_equal(pi.indices, Pm.indices)
    assert sol.policy is pi  # cached


@given(case=any_case)
def test_policy_matches_3_1_13_on_finite_rows(case):
    V = case.V_ref
    D = solve(case.model, tol=1e-13).policy.toarray()
    expect = expected_policy(case, V)
    live = np.isfinite(V) & ~case.terminal
    np.testing.assert_allclose(D[live], expect[live], rtol=1e-8, atol=1e-12)
    # never steps into a state without a value when it can avoid it
    assert np.all(D[np.ix_(live, ~np.isfinite(V))] == 0)


@given(case=lmdp_cases())
def test_dead_rows_keep_passive_dynamics(case):
    """A row from which no finite value can be reached keeps P (controlled_policy docstring)."""
    V = case.V_ref
    D = solve(case.model, tol=1e-13).policy.toarray()
    dead = ~case.terminal & np.array([not np.isfinite(V[case.P[i] > 0]).any() for i in range(case.n)])
    np.testing.assert_allclose(D[dead], case.P[dead], rtol=1e-14, atol=0)


def test_dead_row_with_transition_rewards_keeps_passive_dynamics():
    # state 0 leads only to the -inf state 1; its passive row is (.5, .5)
    P = np.array([[0.5, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    R = sp.csr_matrix(np.array([[0.0, -3.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    m = LMDP(P, [-1.0, -np.inf, 0.0], [False, False, True], transition_rewards=R)
    D = solve(m).policy.toarray()
    np.testing.assert_allclose(D[0], [0.5, 0.5, 0.0], rtol=1e-14)


@given(case=any_case)
def test_policy_value_equals_V(case):
    """Key optimality check: reward minus tau KL(pi || p) accumulated by the policy equals V."""
    sol = solve(case.model, tol=1e-13)
    V_ref = case.V_ref
    live = np.isfinite(V_ref) & ~case.terminal
    v = ref.policy_evaluation(sol.policy.toarray(), case.P, case.rewards, case.terminal, case.tau, case.R,
                              states=live)
    np.testing.assert_allclose(v[live], V_ref[live], rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(v[live], sol.V[live], rtol=1e-8, atol=1e-9)


@given(case=lmdp_cases(neg_inf=False, closed_class=False), eps=st.floats(0.05, 1.0))
def test_other_policies_are_worse(case, eps):
    """Mixing the optimal policy with P (or taking P itself) never gains and loses somewhere."""
    pi = solve(case.model, tol=1e-13).policy.toarray()
    mix = (1 - eps) * pi + eps * case.P
    v = ref.policy_evaluation(mix, case.P, case.rewards, case.terminal, case.tau)
    V = case.V_ref
    N = case.N
    assert np.all(v[N] <= V[N] + 1e-9 * np.maximum(1, np.abs(V[N])))
    if np.abs(pi[N] - case.P[N]).max() > 1e-3:  # the loss is second order in the deviation
        assert np.any(v[N] < V[N] - 1e-12)


@given(case=lmdp_cases(), gamma=st.floats(0.3, 0.95))
def test_discounted_policy_value_equals_V(case, gamma):
    sol = solve(case.model, method="newton", discount=gamma, tol=1e-12)
    V = ref.discounted_value_iteration(case.P, case.rewards, case.terminal, gamma, case.tau)
    D = sol.policy.toarray()
    live = np.isfinite(V) & ~case.terminal
    np.testing.assert_allclose(D[live], expected_policy(case, V, gamma)[live], rtol=1e-8, atol=1e-12)
    v = ref.policy_evaluation(D, case.P, case.rewards, case.terminal, case.tau, states=live, gamma=gamma)
    np.testing.assert_allclose(v[live], V[live], rtol=1e-8, atol=1e-9)


def test_hand_computed_three_state_policy():
    # 0 -> {0: .2, 1: .4, 2: .4}; 1, 2 terminal; r = (-1, 0, -2), tau = 1
    P = np.array([[0.2, 0.4, 0.4], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    m = LMDP(P, [-1.0, 0.0, -2.0], [False, True, True])
    z1, z2 = 1.0, np.exp(-2.0)
    z0 = np.exp(-1.0) * (0.4 * z1 + 0.4 * z2) / (1 - 0.2 * np.exp(-1.0))
    w = np.array([0.2 * z0, 0.4 * z1, 0.4 * z2])
    for method in ("direct", "stable", "newton"):
        sol = solve(m, method=method)
        np.testing.assert_allclose(sol.z, [z0, z1, z2], rtol=1e-12)
        np.testing.assert_allclose(sol.policy.toarray(), [w / w.sum(), [0, 1, 0], [0, 0, 1]], rtol=1e-12, atol=0)
    # the same through controlled_policy with a hand-made log z
    pi = controlled_policy(m, np.log([z0, z1, z2])).toarray()
    np.testing.assert_allclose(pi[0], w / w.sum(), rtol=1e-12)


def test_hand_computed_policy_with_temperature_and_transition_rewards():
    # (3.2.3): pi_0j ~ P_0j exp(R_0j / tau) z_j with z = exp(V / tau)
    P = np.array([[0.5, 0.5], [0.0, 1.0]])
    R = sp.csr_matrix(np.array([[-1.0, 0.5], [0.0, 0.0]]))
    tau = 2.0
    m = LMDP(P, [-1.0, 0.3], [False, True], temperature=tau, transition_rewards=R)
    q0, z1 = np.exp(-0.5), np.exp(0.15)
    z0 = q0 * 0.5 * np.exp(0.25) * z1 / (1 - q0 * 0.5 * np.exp(-0.5))
    w = np.array([0.5 * np.exp(-0.5) * z0, 0.5 * np.exp(0.25) * z1])
    np.testing.assert_allclose(solve(m).policy.toarray()[0], w / w.sum(), rtol=1e-12)


# ------------------------------------------------------------------ sampling
def chain(n=30):
    """0 is the goal; i -> i-1 or i+1 (.5 each), reflecting at n-1; reward -.1."""
    P = np.zeros((n, n))
    P[0, 0] = 1.0
    for i in range(1, n):
        P[i, i - 1] += 0.5
        P[i, min(i + 1, n - 1)] += 0.5
    r = np.full(n, -0.1)
    r[0] = 0.0
    term = np.zeros(n, bool)
    term[0] = True
    return LMDP(P, r, term)


@pytest.fixture(scope="module")
def chain_sol():
    return solve(chain())


def test_sample_same_seed_same_path(chain_sol):
    a = chain_sol.sample(29, rng=123)
    b = chain_sol.sample(29, rng=123)
    np.testing.assert_array_equal(a, b)
    c = chain_sol.sample(29, rng=np.random.default_rng(7))
    d = chain_sol.sample(29, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(c, d)
    paths = {tuple(chain_sol.sample(29, rng=s)) for s in range(10)}
    assert len(paths) > 1  # the policy is stochastic


def test_sample_ends_at_a_terminal_following_the_policy(chain_sol):
    D = chain_sol.policy.toarray()
    term = chain_sol.model.terminal
    for seed in range(20):
        path = chain_sol.sample(15, rng=seed)
        assert path[0] == 15 and path.dtype.kind == "i"
        assert term[path[-1]] and not term[path[:-1]].any()
        assert np.all(D[path[:-1], path[1:]] > 0)


def test_sample_respects_max_steps(chain_sol):
    path = chain_sol.sample(29, rng=0, max_steps=3)  # the goal is 29 steps away
    assert len(path) == 4 and not chain_sol.model.terminal[path].any()
    assert np.all(np.abs(np.diff(path)) <= 1)
    np.testing.assert_array_equal(chain_sol.sample(29, rng=0, max_steps=0), [29])
    for seed in range(5):
        assert len(chain_sol.sample(29, rng=seed, max_steps=40)) <= 41
    np.testing.assert_array_equal(chain_sol.sample(0, rng=0), [0])  # terminal start


def test_sample_errors(chain_sol):
    with pytest.raises(ValueError, match="out of range"):
        chain_sol.sample(30)
    with pytest.raises(ValueError, match="out of range"):
        chain_sol.sample(-1)
    with pytest.raises(ValueError, match="max_steps must be an integer >= 0"):
        chain_sol.sample(3, max_steps=-1)


def test_first_step_frequencies_match_the_policy():
    P = np.array([[0.1, 0.3, 0.4, 0.2], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    m = LMDP(P, [-0.5, 0.0, -0.7, -1.5], [False, True, True, True])
    pi = solve(m).policy
    rng = np.random.default_rng(2024)
    k = 4000
    firsts = np.array([sample_trajectory(pi, 0, m.terminal, rng=rng, max_steps=1)[1] for _ in range(k)])
    freq = np.bincount(firsts, minlength=4) / k
    p = pi.toarray()[0]
    sigma = np.sqrt(p * (1 - p) / k)
    assert np.all(np.abs(freq - p) <= 5 * sigma + 1e-12), (freq, p)


# ------------------------------------------------------------------ most likely path
def _pol(rows):
    n = len(rows)
    return sp.csr_matrix(np.array(rows, dtype=float), shape=(n, n))


def test_most_likely_path_prefers_the_larger_product():
    pi = _pol([
        [0.0, 0.6, 0.4, 0.0],
        [0.0, 0.5, 0.0, 0.5],  # self-loop ignored; 0-1-3 has probability .3
        [0.0, 0.0, 0.0, 1.0],  # 0-2-3 has probability .4
        [0.0, 0.0, 0.0, 1.0],
    ])
    targets = np.array([False, False, False, True])
    np.testing.assert_array_equal(most_likely_path(pi, 0, targets), [0, 2, 3])
    np.testing.assert_array_equal(most_likely_path(pi, 1, targets), [1, 3])


def test_most_likely_path_longer_but_likelier():
    # 0 -> 3 directly (.2) or 0 -> 1 -> 2 -> 3 (.8 * .9 * .9 = .648)
    pi = _pol([
        [0.0, 0.8, 0.0, 0.2],
        [0.0, 0.0, 0.9, 0.1],
        [0.0, 0.0, 0.1, 0.9],
        [0.0, 0.0, 0.0, 1.0],
    ])
    np.testing.assert_array_equal(most_likely_path(pi, 0, [False, False, False, True]), [0, 1, 2, 3])


def test_most_likely_path_through_probability_one_moves_and_edge_cases():
    pi = _pol([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(most_likely_path(pi, 0, [False, False, True, False]), [0, 1, 2])
    # state 3 cannot be reached: just the start
    np.testing.assert_array_equal(most_likely_path(pi, 0, [False, False, False, True]), [0])
    # the start is a target
    np.testing.assert_array_equal(most_likely_path(pi, 2, [False, False, True, False]), [2])


def test_most_likely_path_of_a_solved_chain(chain_sol):
    path = most_likely_path(chain_sol.policy, 5, chain_sol.model.terminal)
    np.testing.assert_array_equal(path, [5, 4, 3, 2, 1, 0])


@pytest.mark.parametrize("start", [2.5, 2.0, True, np.bool_(False), None, np.nan, "3", [3]])
def test_sample_refuses_a_start_that_is_not_an_integer(chain_sol, start):
    with pytest.raises(TypeError, match="start must be an integer state index"):
        chain_sol.sample(start)


def test_sample_takes_numpy_integers(chain_sol):
    for s in (np.int64(5), np.int32(5), np.array(5)):
        np.testing.assert_array_equal(chain_sol.sample(s, rng=1), chain_sol.sample(5, rng=1))


def test_sample_draws_as_it_goes_and_equals_one_draw(chain_sol):
    """max_steps=10**12 allocates nothing up front; the path is the one a single draw of
    max_steps uniforms gives (the chunks continue one stream)."""
    from lmdp import _kernels

    pol = chain_sol.policy
    cum = _kernels.row_cumsum(pol.indptr, pol.data)
    term = chain_sol.model.terminal
    for seed in range(8):
        for steps in (10**12, 5_000, 70, 64, 1):
            path = chain_sol.sample(29, rng=seed, max_steps=steps)
            one = _kernels.sample_path(pol.indptr, pol.indices, cum, term, 29,
                                       np.random.default_rng(seed).random(min(steps, 5_000)))
            if steps >= 5_000:
                assert term[path[-1]]  # it ended long before the draws ran out
            np.testing.assert_array_equal(path, one, err_msg=f"seed {seed}, max_steps {steps}")


def test_sample_refuses_a_walk_that_cannot_end_instead_of_filling_memory():
    P = np.array([[0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.0, 0.0, 1.0]])
    sol = solve(LMDP(P, [-1.0, -1.0, 0.0], [False, False, True]))
    with pytest.raises(ValueError, match="can never reach a terminal state"):
        sol.sample(0, max_steps=10**12)
    assert len(sol.sample(0, max_steps=1000, rng=0)) == 1001  # a small budget is walked to its end


def test_solution_policy_is_an_attribute_and_the_old_call_warns(chain_sol):
    pol = chain_sol.policy
    assert sp.issparse(pol) and pol.shape == (30, 30)
    with pytest.warns(DeprecationWarning, match="policy is an attribute now"):
        assert chain_sol.policy() is pol
