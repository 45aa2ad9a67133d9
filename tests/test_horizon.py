"""solve_finite_horizon (3.1.23) against brute-force path enumeration."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given
from hypothesis import strategies as st

import reference as ref
from conftest import lmdp_cases
from lmdp.horizon import solve_finite_horizon
from lmdp.model import LMDP

tiny = st.one_of(lmdp_cases(max_states=4), lmdp_cases(max_states=4, transition_rewards=True))


@st.composite
def finals(draw, n):
    return np.array([draw(st.one_of(st.floats(-3.0, 3.0), st.just(-np.inf))) for _ in range(n)])


@given(case=tiny, H=st.integers(0, 4), data=st.data())
def test_matches_brute_force(case, H, data):
    final = data.draw(st.one_of(st.none(), finals(case.n)))
    sol = solve_finite_horizon(case.model, H, final=final)
    assert sol.V.shape == sol.z.shape == (H + 1, case.n)
    assert sol.horizon == H and sol.n_iter == H and sol.converged and sol.method == "backward"
    for t in range(H + 1):
        expect = ref.brute_force_finite_horizon(case.P, case.rewards, case.terminal, H - t, case.tau, final, case.R)
        np.testing.assert_array_equal(np.isneginf(sol.V[t]), np.isneginf(expect), err_msg=f"t={t}")
        fin = np.isfinite(expect)
        np.testing.assert_allclose(sol.V[t][fin], expect[fin], rtol=1e-10, atol=1e-12, err_msg=f"t={t}")


@given(case=tiny, H=st.integers(0, 6), data=st.data())
def test_final_and_terminal_values(case, H, data):
    final = data.draw(finals(case.n))
    sol = solve_finite_horizon(case.model, H, final=final)
    N, T = case.N, case.T
    np.testing.assert_allclose(sol.V[H, N], final[N], rtol=1e-15, atol=1e-300)  # (-inf where final is -inf)
    # terminal states keep r_T at every time, whatever `final` says there
    np.testing.assert_allclose(sol.V[:, T], np.broadcast_to(case.rewards[T], (H + 1, T.size)), rtol=1e-15, atol=1e-300)
    assert np.all(sol.V[:, T] == sol.V[:1, T])  # constant in time
    with np.errstate(under="ignore"):
        np.testing.assert_allclose(sol.z, np.exp(sol.V / case.tau), rtol=1e-14, atol=0)


@given(case=tiny, H=st.integers(1, 5))
def test_policies_are_stochastic_and_follow_z_t_plus_1(case, H):
    sol = solve_finite_horizon(case.model, H)
    Rd = np.zeros_like(case.P) if case.R is None else case.R
    for t in range(H):
        pi = sol.policy(t)
        assert sp.issparse(pi) and pi.shape == (case.n, case.n)
        D = pi.toarray()
        assert np.all(D >= 0) and np.all(D[case.P == 0] == 0)
        np.testing.assert_allclose(D.sum(axis=1), 1.0, atol=1e-12)
        # pi_t(i, j) ~ P_ij exp((R_ij + V_{t+1}(j)) / tau) on rows with a finite value ahead
        with np.errstate(divide="ignore"):
            X = np.where(case.P > 0, np.log(case.P) + (Rd + sol.V[t + 1][None, :]) / case.tau, -np.inf)
        for i in case.N:
            if np.isfinite(X[i]).any():
                w = np.exp(X[i] - X[i].max())
                np.testing.assert_allclose(D[i], w / w.sum(), rtol=1e-9, atol=1e-14)
    with pytest.raises(ValueError, match=r"t must be in \[0, %d\)" % H):
        sol.policy(H)
    with pytest.raises(ValueError, match=r"t must be in"):
        sol.policy(-1)


def test_horizon_zero():
    P = np.array([[0.5, 0.5], [0.0, 1.0]])
    m = LMDP(P, [-1.0, 0.7], [False, True])
    sol = solve_finite_horizon(m, 0)
    np.testing.assert_allclose(sol.V, [[0.0, 0.7]], rtol=1e-15)
    sol = solve_finite_horizon(m, 0, final=[-5.0, 123.0])
    np.testing.assert_allclose(sol.V, [[-5.0, 0.7]], rtol=1e-15)
    with pytest.raises(ValueError, match=r"t must be in \[0, 0\)"):
        sol.policy(0)
    np.testing.assert_array_equal(sol.sample(0, rng=1), [0])


def test_hand_computed_two_steps():
    # 0 -> {0: .5, 1: .5}, 1 terminal (r = 0), r_0 = -1, tau = 1, final 0
    P = np.array([[0.5, 0.5], [0.0, 1.0]])
    m = LMDP(P, [-1.0, 0.0], [False, True])
    sol = solve_finite_horizon(m, 2)
    z1 = np.exp(-1.0) * (0.5 * 1.0 + 0.5 * 1.0)  # one step to go
    z0 = np.exp(-1.0) * (0.5 * z1 + 0.5 * 1.0)  # two steps to go
    np.testing.assert_allclose(sol.V[:, 0], [np.log(z0), np.log(z1), 0.0], rtol=1e-14)


@given(case=lmdp_cases(max_rho=0.9))
def test_long_horizon_with_minus_inf_final_tends_to_first_exit(case):
    """With ``final = -inf`` (must end in a terminal state) the value grows with the steps to go and
    tends to the first-exit value."""
    H = 600
    sol = solve_finite_horizon(case.model, H, final=np.full(case.n, -np.inf))
    V = sol.V
    fin = np.isfinite(V[:-1]) & np.isfinite(V[1:])
    assert np.all((V[:-1] >= V[1:] - 1e-12 * np.abs(V[1:]) - 1e-14)[fin])
    V_ref = case.V_ref
    np.testing.assert_array_equal(np.isneginf(V[0]), np.isneginf(V_ref))
    ok = np.isfinite(V_ref)
    np.testing.assert_allclose(V[0][ok], V_ref[ok], rtol=1e-9, atol=1e-10)


def test_sample_stops_at_terminal_or_horizon():
    n = 10
    P = np.zeros((n, n))
    P[0, 0] = 1.0
    for i in range(1, n):
        P[i, i - 1] += 0.5
        P[i, min(i + 1, n - 1)] += 0.5
    m = LMDP(P, np.r_[0.0, np.full(n - 1, -0.2)], np.r_[True, np.zeros(n - 1, bool)])
    sol = solve_finite_horizon(m, 4)
    for seed in range(10):
        path = sol.sample(9, rng=seed)
        assert len(path) == 5 and path[0] == 9  # the goal is 9 steps away: the horizon ends the walk
        assert np.all(np.abs(np.diff(path)) <= 1) and not m.terminal[path].any()
        np.testing.assert_array_equal(path, sol.sample(9, rng=seed))
    path = sol.sample(1, rng=0)
    assert len(path) <= 5 and (m.terminal[path[-1]] or len(path) == 5)
    assert not m.terminal[path[:-1]].any()


# ------------------------------------------------------------------ errors
@pytest.fixture(scope="module")
def small():
    return LMDP(np.array([[0.5, 0.5], [0.0, 1.0]]), [-1.0, 0.0], [False, True])


@pytest.mark.parametrize("H, error", [(-1, ValueError), (-10, ValueError), (1.5, ValueError), (2.000001, ValueError),
                                      (float("inf"), ValueError), (float("nan"), ValueError), (None, TypeError),
                                      ("3", TypeError), (True, TypeError)])
def test_bad_horizon(small, H, error):
    with pytest.raises(error, match="horizon must be a non-negative integer"):
        solve_finite_horizon(small, H)


def test_integral_float_horizon_is_accepted(small):
    assert solve_finite_horizon(small, 3.0).horizon == 3


@pytest.mark.parametrize("final", [[0.0], [0.0, 0.0, 0.0], [[0.0, 0.0]], 0.0])
def test_bad_final_shape(small, final):
    with pytest.raises(ValueError, match=r"final must have shape \(2,\)"):
        solve_finite_horizon(small, 2, final=final)


@pytest.mark.parametrize("final", [[np.nan, 0.0], [np.inf, 0.0]])
def test_bad_final_values(small, final):
    with pytest.raises(ValueError, match="final values must not be NaN or"):
        solve_finite_horizon(small, 2, final=final)


# ------------------------------------------------------------------ time-varying dynamics P(t)
def backward_recursion(case, Ps, final=None):
    """``V_t`` of ``z(t) = Q Lambda(t) z(t + 1)`` by a plain dense recursion in z-space (tiny models)."""
    H = len(Ps)
    n, tau, T = case.n, case.tau, case.terminal
    Rd = np.zeros((n, n)) if case.R is None else np.where(case.P > 0, case.R, 0.0)
    fin = np.zeros(n) if final is None else np.asarray(final, dtype=np.float64)
    with np.errstate(divide="ignore", under="ignore"):
        z = np.where(T, np.exp(case.rewards / tau), np.exp(fin / tau))
        out = [z]
        q = np.exp(case.rewards / tau)
        for t in range(H - 1, -1, -1):
            L = Ps[t] * np.exp(np.where(Ps[t] > 0, Rd, 0.0) / tau)
            z = np.where(T, q, q * (L @ z))
            out.append(z)
        return tau * np.log(np.array(out[::-1]))


def brute_force_paths(case, Ps, start, final=None):
    """``V_0(start)`` by enumerating every path with time-indexed probabilities (tiny models)."""
    H = len(Ps)
    n, tau = case.n, case.tau
    Rd = np.zeros((n, n)) if case.R is None else np.where(case.P > 0, case.R, 0.0)
    fin = np.zeros(n) if final is None else np.asarray(final, dtype=np.float64)
    terms = []

    def walk(s, t, logp, total):
        if case.terminal[s]:
            terms.append(logp + (total + case.rewards[s]) / tau)
            return
        if t == H:
            terms.append(logp + (total + fin[s]) / tau)
            return
        for j in np.flatnonzero(Ps[t][s] > 0):
            walk(j, t + 1, logp + np.log(Ps[t][s, j]), total + case.rewards[s] + Rd[s, j])

    walk(start, 0, 0.0, 0.0)
    terms = np.array(terms)
    terms = terms[np.isfinite(terms)]
    if terms.size == 0:
        return -np.inf
    mx = terms.max()
    return tau * (mx + np.log(np.exp(terms - mx).sum()))


@st.composite
def dynamics_for(draw, case, H):
    """``H`` random row-stochastic matrices with the case's terminal rows absorbing."""
    out = []
    for _ in range(H):
        M = np.array([[draw(st.sampled_from([0.0, 0.0, 0.1, 0.5, 1.0])) for _ in range(case.n)] for _ in range(case.n)])
        M[np.arange(case.n), np.arange(case.n)] += 0.05  # no empty row
        M[case.terminal] = 0.0
        M[case.T, case.T] = 1.0
        out.append(M / M.sum(axis=1, keepdims=True))
    return out


@given(case=tiny, H=st.integers(0, 4), data=st.data())
def test_time_varying_matches_backward_recursion(case, H, data):
    Ps = data.draw(dynamics_for(case, H))
    final = data.draw(st.one_of(st.none(), finals(case.n)))
    as_seq = data.draw(st.sampled_from(["list", "callable", "sparse", "array"]))
    P = {"list": Ps, "callable": lambda t: Ps[t], "sparse": [sp.csr_matrix(M) for M in Ps],
         "array": np.array(Ps).reshape(H, case.n, case.n)}[as_seq]
    sol = solve_finite_horizon(case.model, H, final=final, P=P)
    expect = backward_recursion(case, Ps, final)
    assert sol.V.shape == expect.shape == (H + 1, case.n)
    np.testing.assert_array_equal(np.isneginf(sol.V), np.isneginf(expect))
    ok = np.isfinite(expect)
    np.testing.assert_allclose(sol.V[ok], expect[ok], rtol=1e-10, atol=1e-12)
    assert len(sol.dynamics) == H and all(np.allclose(D.toarray(), M) for D, M in zip(sol.dynamics, Ps))


@given(case=lmdp_cases(max_states=4), H=st.integers(1, 3), data=st.data())
def test_time_varying_matches_path_enumeration(case, H, data):
    Ps = data.draw(dynamics_for(case, H))
    sol = solve_finite_horizon(case.model, H, P=Ps)
    for s in range(case.n):
        expect = brute_force_paths(case, Ps, s)
        if expect == -np.inf:
            assert sol.V[0, s] == -np.inf
        else:
            np.testing.assert_allclose(sol.V[0, s], expect, rtol=1e-10, atol=1e-12)


@given(case=tiny, H=st.integers(0, 4))
def test_constant_dynamics_equal_the_model(case, H):
    plain = solve_finite_horizon(case.model, H)
    tv = solve_finite_horizon(case.model, H, P=[case.P] * H)
    np.testing.assert_allclose(tv.V, plain.V, rtol=1e-13, atol=1e-14)
    for t in range(H):
        np.testing.assert_allclose(tv.policy(t).toarray(), plain.policy(t).toarray(), rtol=1e-12, atol=1e-14)
    assert plain.dynamics is None


@given(case=lmdp_cases(max_states=5), H=st.integers(1, 4), data=st.data())
def test_time_varying_policy_follows_P_t(case, H, data):
    Ps = data.draw(dynamics_for(case, H))
    sol = solve_finite_horizon(case.model, H, P=lambda t: Ps[t])
    for t in range(H):
        D = sol.policy(t).toarray()
        assert np.all(D[Ps[t] == 0] == 0)
        np.testing.assert_allclose(D.sum(axis=1), 1.0, atol=1e-12)
        with np.errstate(divide="ignore"):
            X = np.where(Ps[t] > 0, np.log(Ps[t]) + sol.V[t + 1][None, :] / case.tau, -np.inf)
        for i in case.N:
            if np.isfinite(X[i]).any():
                w = np.exp(X[i] - X[i].max())
                np.testing.assert_allclose(D[i], w / w.sum(), rtol=1e-9, atol=1e-14)


def test_time_varying_corridor_and_sampling():
    # a corridor 0 (goal) .. 5; the passage 2 -> 1 is closed on the first two steps
    n = 6
    def corridor(open_):
        P = np.zeros((n, n))
        P[0, 0] = 1.0
        for i in range(1, n):
            P[i, i - 1] = 0.5 if (open_ or i != 2) else 0.0
            P[i, min(i + 1, n - 1)] += 0.5
            P[i, i] += 1.0 - P[i].sum()
        return P
    m = LMDP(corridor(True), np.r_[0.0, np.full(n - 1, -0.5)], np.r_[True, np.zeros(n - 1, bool)])
    closed, opened = corridor(False), corridor(True)
    calls = []

    def P(t):
        calls.append(t)
        return closed if t < 2 else opened

    sol = solve_finite_horizon(m, 6, P=P, final=np.full(n, -np.inf))
    assert sorted(calls) == list(range(6))
    plain = solve_finite_horizon(m, 6, final=np.full(n, -np.inf))
    assert sol.V[0, 3] < plain.V[0, 3]  # the closed passage costs value at the start
    np.testing.assert_allclose(sol.V[2:], plain.V[2:], rtol=1e-14)  # from t = 2 on the dynamics are the model's
    for seed in range(5):
        path = sol.sample(2, rng=seed)
        assert path.size <= 7 and not (path[1:3] == 1).any()  # 2 -> 1 is closed at t = 0, 1


def test_same_matrix_object_is_prepared_once(monkeypatch):
    from lmdp import horizon as hz

    m = LMDP(np.array([[0.5, 0.5], [0.0, 1.0]]), [-1.0, 0.0], [False, True])
    seen = []
    real = hz._Steps._prepare

    def spy(self, raw, t):
        seen.append(t)
        return real(self, raw, t)

    monkeypatch.setattr(hz._Steps, "_prepare", spy)
    A = np.array([[0.5, 0.5], [0.0, 1.0]])
    B = np.array([[0.9, 0.1], [0.0, 1.0]])
    solve_finite_horizon(m, 6, P=[A, B, A, B, A, B])
    assert len(seen) == 2


@pytest.mark.parametrize("P, error, match", [
    (np.eye(2), TypeError, r"sequence of 2 transition matrices .* leave P out"),
    (sp.identity(2, format="csr"), TypeError, r"leave P out"),
    (3, TypeError, "sequence of 2 transition matrices"),
    ([np.eye(2)], ValueError, r"one matrix per step: 2 \(the horizon\), got 1"),
    ([np.eye(2), np.eye(3)], ValueError, r"P\(1\) has shape \(3, 3\), expected \(2, 2\)"),
    ([np.eye(2), np.array([[0.5, 0.2], [0.0, 1.0]])], ValueError, r"P\(1\) is not row-stochastic"),
    ([np.eye(2), np.array([[1.5, -0.5], [0.0, 1.0]])], ValueError, r"P\(1\) has 1 negative"),
    ([np.eye(2), np.array([[0.5, 0.5], [0.5, 0.5]])], ValueError, r"P\(1\): the model's terminal states must stay "
                                                                  r"absorbing .* first: 1"),
    (lambda t: "x", ValueError, r"P\(1\) must be a scipy.sparse matrix or a 2-D array"),
])
def test_bad_dynamics(small, P, error, match):
    with pytest.raises(error, match=match):
        solve_finite_horizon(small, 2, P=P)
