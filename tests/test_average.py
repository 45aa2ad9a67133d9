"""solve_average_cost (Todorov 2009): against dense eigendecompositions, sampled trajectories, MarkovChain."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given
from hypothesis import strategies as st
from scipy.special import logsumexp

import lmdp
from lmdp.average import solve_average_cost

from toy_models import ring

METHODS = ("auto", "power", "krylov")


@st.composite
def irreducible_models(draw, max_n: int = 9):
    """A random irreducible passive chain (a cycle through every state plus random edges),
    rewards in [-3, 3] and a temperature."""
    n = draw(st.integers(2, max_n))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    W = (rng.random((n, n)) < draw(st.floats(0.0, 0.7))) * rng.random((n, n))
    W[np.arange(n), (np.arange(n) + 1) % n] += 0.1 + rng.random(n)  # irreducible
    P = W / W.sum(axis=1, keepdims=True)
    r = rng.uniform(-3, 3, n)
    tau = draw(st.sampled_from([0.3, 1.0, 4.0]))
    return P, r, tau


def dense_reference(P: np.ndarray, r: np.ndarray, tau: float, Lam: np.ndarray | None = None):
    """``(rho, log z normalised to max 0, left eigenvector)`` from numpy.linalg.eig of ``diag(q) Lambda``."""
    M = np.exp(r / tau)[:, None] * (P if Lam is None else Lam)
    vals, vecs = np.linalg.eig(M)
    i = int(np.argmax(vals.real))
    z = np.abs(vecs[:, i].real)
    z = np.maximum(z, 1e-300)  # entries lost to rounding: the comparison skips them
    lvals, lvecs = np.linalg.eig(M.T)
    w = np.abs(lvecs[:, int(np.argmax(lvals.real))].real)
    return tau * np.log(vals[i].real), np.log(z / z.max()), w


def assert_same_desirability(sol, log_z_ref, what):
    """z norm-wise (what a dense eigensolver gets right), log z where the reference's z is well above its
    rounding (a dense eigenvector's entries near 1e-16 of the largest have no relative accuracy)."""
    with np.errstate(under="ignore"):
        np.testing.assert_allclose(sol.z, np.exp(log_z_ref), rtol=0, atol=1e-10, err_msg=what)
    ok = log_z_ref > np.log(1e-6)
    np.testing.assert_allclose(sol.log_z[ok], log_z_ref[ok], atol=1e-6, err_msg=what)


@given(case=irreducible_models())
def test_matches_dense_eigendecomposition(case):
    P, r, tau = case
    rho, log_z, _ = dense_reference(P, r, tau)
    for method in METHODS:
        sol = solve_average_cost(P, rewards=r, temperature=tau, method=method, tol=1e-12)
        assert sol.converged, method
        assert sol.average_reward == pytest.approx(rho, abs=1e-9), method
        lo, hi = sol.average_reward_bounds
        assert lo - 1e-12 <= rho <= hi + 1e-12
        assert_same_desirability(sol, log_z, method)
        assert sol.V.max() == 0.0 and sol.z.max() == 1.0


@given(case=irreducible_models(max_n=6))
def test_lmdp_with_transition_rewards_matches_dense(case):
    P, r, tau = case
    rng = np.random.default_rng(7)
    R = np.where(P > 0, rng.uniform(-1, 1, P.shape), 0.0)
    neg = -1.0 - np.abs(r)  # an LMDP without terminals must have rewards that decay (no singular first-exit form)
    model = lmdp.LMDP(P, neg, np.zeros(P.shape[0], bool), temperature=tau, transition_rewards=sp.csr_matrix(R))
    rho, log_z, _ = dense_reference(P, neg, tau, Lam=P * np.exp(R / tau))
    sol = solve_average_cost(model, tol=1e-12)
    assert sol.average_reward == pytest.approx(rho, abs=1e-9)
    assert_same_desirability(sol, log_z, "auto")
    # the stationary mean of the per-step reward (with E[R] and the KL cost) is the average reward
    mu = sol.stationary_distribution()
    assert float(mu @ sol.step_reward()) == pytest.approx(rho, abs=1e-9)


def _ring(n: int, stay: float = 1.0) -> sp.csr_matrix:
    rows = np.repeat(np.arange(n), 3)
    cols = np.stack([(np.arange(n) - 1) % n, np.arange(n), (np.arange(n) + 1) % n], axis=1).ravel()
    w = np.tile([1.0, stay, 1.0], n)
    P = sp.csr_matrix((w, (rows, cols)), shape=(n, n))
    P.sum_duplicates()
    return sp.diags(1.0 / np.asarray(P.sum(axis=1)).ravel()) @ P


def test_long_run_mean_of_reward_minus_kl_along_samples():
    """The sampled per-step reward ``r(s) - tau log(pi(s'|s) / p(s'|s))`` averages to ``rho``."""
    n = 30
    P = _ring(n)
    rng = np.random.default_rng(3)
    r = np.sin(np.arange(n) / 3.0) + 0.3 * rng.standard_normal(n)
    tau = 0.7
    sol = solve_average_cost(P, rewards=r, temperature=tau)
    path = sol.sample(0, 400_000, rng=11)
    assert path.shape == (400_001,)
    s, t = path[:-1], path[1:]
    pi = sol.policy.toarray()
    Pd = P.toarray()
    gain = r[s] - tau * np.log(pi[s, t] / Pd[s, t])
    burn = 1000
    batches = gain[burn:].reshape(100, -1).mean(axis=1)  # batch means: the steps are correlated
    se = batches.std(ddof=1) / np.sqrt(batches.size)
    assert se < 0.01  # the check below has power
    assert abs(gain[burn:].mean() - sol.average_reward) < 5 * se
    # and a wrong answer would fail it: the passive chain's own average reward is far off
    assert abs(sol.average_reward - float(lmdp.MarkovChain(P).stationary_distribution() @ r)) > 20 * se


def test_stationary_distribution_is_z_times_left_eigenvector():
    n = 12
    P = _ring(n, stay=0.5).toarray()
    P[0] = 0.0
    P[0, [0, 5, 7]] = [0.2, 0.5, 0.3]  # not reversible
    r = np.linspace(-1, 1, n) ** 2
    sol = solve_average_cost(P, rewards=r)
    _, log_z, w = dense_reference(P, r, 1.0)
    mu_ref = np.exp(log_z) * w
    mu_ref /= mu_ref.sum()
    mu = sol.stationary_distribution()
    np.testing.assert_allclose(mu, mu_ref, rtol=1e-8, atol=1e-14)
    assert lmdp.MarkovChain(sol.policy).is_ergodic
    np.testing.assert_allclose(mu @ sol.policy.toarray(), mu, atol=1e-14)
    assert float(mu @ sol.step_reward()) == pytest.approx(sol.average_reward, abs=1e-10)


@pytest.mark.parametrize("method", METHODS)
def test_periodic_chain(method):
    """A ring without self-loops of even length has period 2: plain power iteration would cycle."""
    n = 40
    P = _ring(n, stay=0.0)
    r = np.cos(2 * np.pi * np.arange(n) / n) + 0.2 * np.sin(np.arange(n))
    sol = solve_average_cost(P, rewards=r, method=method, tol=1e-11)
    rho, log_z, _ = dense_reference(P.toarray(), r, 1.0)
    assert sol.period == 2 and sol.converged
    assert sol.average_reward == pytest.approx(rho, abs=1e-9)
    np.testing.assert_allclose(sol.log_z, log_z, atol=1e-6)


def _log_relative_value_iteration(P: sp.csr_matrix, r: np.ndarray, tau: float, steps: int) -> tuple[float, np.ndarray]:
    """An independent reference in log form: ``u <- r / tau + logsumexp_j(log p_ij + u_j)`` renormalised,
    with the lazy shift (periodic chains), by scipy's logsumexp over dense rows."""
    logP = np.log(np.where(P.toarray() > 0, P.toarray(), 0.0) + 0.0, where=P.toarray() > 0,
                  out=np.full(P.shape, -np.inf))
    u = np.zeros(P.shape[0])
    for _ in range(steps):
        G = r / tau + logsumexp(logP + u[None, :], axis=1)
        g = G - u
        u = np.logaddexp(G - 0.5 * (g.min() + g.max()), u)
        u -= u.max()
    G = r / tau + logsumexp(logP + u[None, :], axis=1)
    return tau * 0.5 * ((G - u).min() + (G - u).max()), u


@pytest.mark.parametrize("method", METHODS)
def test_desirability_beyond_the_double_range(method):
    """At a low temperature log z spans thousands of nats: z itself underflows, V stays accurate."""
    n = 60
    P = _ring(n)
    r = -np.abs(np.arange(n) - 20.0) / 10.0
    tau = 0.01
    sol = solve_average_cost(P, rewards=r, temperature=tau, method=method)
    assert sol.converged
    assert sol.V.min() / tau < -800  # z spans more than exp(-745): beyond the doubles
    assert np.isfinite(sol.V).all() and (sol.z == 0).any()
    rho, u = _log_relative_value_iteration(P, r, tau, 4000)
    assert sol.average_reward == pytest.approx(rho, abs=1e-9)
    np.testing.assert_allclose(sol.log_z, u, rtol=1e-9)


def test_minus_inf_rewards_are_never_entered():
    n = 10
    P = _ring(n)
    r = np.linspace(-1, 0, n)
    r[4] = -np.inf
    sol = solve_average_cost(P, rewards=r)
    assert sol.V[4] == -np.inf and sol.z[4] == 0.0
    assert np.all(sol.policy.toarray()[:, 4] == 0.0)
    assert sol.converged and np.isfinite(np.delete(sol.V, 4)).all()
    path = sol.sample(4, 1000, rng=0)
    assert 4 not in path[1:]


def test_callback_stops_and_reports():
    P = _ring(50)
    r = np.sin(np.arange(50))
    seen = []
    sol = solve_average_cost(P, rewards=r, method="power", callback=lambda p: seen.append(p) or p.done >= 5)
    assert not sol.converged and sol.n_iter == 5
    assert seen[0].stage == "average_cost" and seen[-1].done == 5


def test_same_seed_same_sample():
    sol = solve_average_cost(_ring(8), rewards=np.arange(8.0) / 8)
    np.testing.assert_array_equal(sol.sample(0, 500, rng=5), sol.sample(0, 500, rng=5))
    assert not np.array_equal(sol.sample(0, 500, rng=5), sol.sample(0, 500, rng=6))


def test_bad_input_is_refused_clearly():
    grid = lmdp.GridWorld.named("paper").to_lmdp()
    with pytest.raises(ValueError, match="terminal states"):
        solve_average_cost(grid)
    P = sp.block_diag([_ring(3), _ring(4)]).tocsr()
    with pytest.raises(ValueError, match="reducible: 2 communicating classes"):
        solve_average_cost(P, rewards=np.zeros(7))
    with pytest.raises(ValueError, match="reducible"):  # a transient state: still two classes
        solve_average_cost([[0.5, 0.5], [0.0, 1.0]], rewards=[0.0, 0.0])
    with pytest.raises(TypeError, match="rewards="):
        solve_average_cost(_ring(3))
    m = lmdp.LMDP(_ring(3), [-1.0, -1.0, -1.0], [False] * 3)
    with pytest.raises(TypeError, match="model's own"):
        solve_average_cost(m, rewards=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="unknown method"):
        solve_average_cost(_ring(3), rewards=np.zeros(3), method="eig")
    with pytest.raises(ValueError, match="every reward is -inf"):
        solve_average_cost(_ring(3), rewards=np.full(3, -np.inf))
    with pytest.raises(ValueError, match="row-stochastic"):
        solve_average_cost([[0.5, 0.4], [0.5, 0.5]], rewards=[0.0, 0.0])
    with pytest.raises(ValueError, match="tol"):
        solve_average_cost(_ring(3), rewards=np.zeros(3), tol=0)


def test_lmdp_without_terminals_equals_matrix_input():
    P = _ring(7)
    r = -1.0 - np.arange(7) / 7
    a = solve_average_cost(lmdp.LMDP(P, r, np.zeros(7, bool), temperature=2.0))
    b = solve_average_cost(P, rewards=r, temperature=2.0)
    assert a.average_reward == pytest.approx(b.average_reward, abs=1e-12)
    np.testing.assert_allclose(a.V, b.V, atol=1e-9)
    # adding a constant to every reward shifts the average reward by it and keeps the policy
    c = solve_average_cost(P, rewards=r + 5.0, temperature=2.0)
    assert c.average_reward == pytest.approx(b.average_reward + 5.0, abs=1e-9)
    np.testing.assert_allclose(c.policy.toarray(), b.policy.toarray(), atol=1e-12)


def test_auto_hands_a_slowly_mixing_small_chain_to_krylov():
    """A ring of 30 states whose power steps stall (still 4.7e-9 after 10^6 steps): ``auto`` goes on by
    ``krylov`` from their vector after AUTO_POWER_STEPS, converged, and matches a dense eigensolve."""
    from lmdp.average import AUTO_POWER_STEPS

    n = 30
    P = ring(n)
    r = np.sin(np.arange(n) / 3.0)
    sol = lmdp.solve_average_cost(P, rewards=r, temperature=0.7)
    assert sol.converged and sol.method.startswith("power+krylov") and sol.n_iter > AUTO_POWER_STEPS
    lam = np.max(np.linalg.eigvals(P * np.exp(r / 0.7)[:, None]).real)
    assert sol.average_reward == pytest.approx(0.7 * np.log(lam), abs=1e-12)
    assert sol.residual <= 1e-10


def test_auto_stopped_by_its_callback_does_not_go_on_by_krylov():
    """A callback's stop ends ``auto`` where it stops, unconverged: the small-model hand-over to krylov
    is only for power steps that ran out."""
    n = 30
    P = ring(n)
    sol = lmdp.solve_average_cost(P, rewards=np.sin(np.arange(n) / 3.0), temperature=0.7,
                                  callback=lambda p: p.done >= 10)
    assert not sol.converged and sol.method == "power" and sol.n_iter == 10
