"""infer_rewards (OptV, Dvijotham & Todorov 2010): recovery from sampled optimal behaviour, the round trip
through lmdp.solve, the gradient against finite differences, a hand-computed case, validation."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import lmdp
from lmdp.inverse import _counts, _laplacian, _pairs, _Problem, _row_softmax, infer_rewards

from toy_models import ring


def sample_pairs(policy: sp.csr_matrix, sources: np.ndarray, m: int, rng) -> np.ndarray:
    """``m`` transitions ``(s, s')``: ``s`` uniform over ``sources``, ``s' ~ policy(.|s)`` (inverse CDF per row)."""
    gen = np.random.default_rng(rng)
    s = gen.choice(sources, size=m)
    cs = np.cumsum(policy.data)
    start = np.concatenate([[0.0], cs])[policy.indptr[:-1]]
    end = cs[policy.indptr[1:] - 1]
    u = start[s] + gen.random(m) * (end[s] - start[s])
    j = np.clip(np.searchsorted(cs, u, side="right"), policy.indptr[s], policy.indptr[s + 1] - 1)
    return np.stack([s, policy.indices[j]], axis=1)


def arrival_weights(model: lmdp.LMDP, policy: sp.csr_matrix) -> np.ndarray:
    """The share of observed successors each state has when sources are uniform over N."""
    mu = np.zeros(model.n_states)
    mu[model.N] = 1.0 / model.N.size
    return policy.T @ mu


def value_error(res, true_log_z: np.ndarray, weights: np.ndarray) -> float:
    """Weighted RMS error of ``v = V / T`` after removing the best additive constant (the invariance)."""
    ok = np.isfinite(true_log_z) & (weights > 0)
    w = weights[ok] / weights[ok].sum()
    diff = res.log_z[ok] - true_log_z[ok]
    diff = diff - w @ diff
    return float(np.sqrt(w @ diff**2))


def policy_kl(true_pi: sp.csr_matrix, est_pi: sp.csr_matrix, weights: np.ndarray) -> float:
    """``sum_s w(s) KL(true(.|s) || est(.|s))`` with ``w`` normalised (same sparsity pattern)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(true_pi.data > 0, true_pi.data * (np.log(true_pi.data) - np.log(est_pi.data)), 0.0)
    rows = np.repeat(np.arange(true_pi.shape[0]), np.diff(true_pi.indptr))
    kl = np.bincount(rows, weights=terms, minlength=true_pi.shape[0])
    return float(weights @ kl / weights.sum())


# ---------------------------------------------------------------------------- hand-computed cases
def test_two_states_closed_form():
    # from 0 the passive chain moves on half the time; the agent moved on k times of m: the maximum-likelihood
    # pi(1|0) = k/m = 1 / (1 + exp(v0 - v1)), so v0 - v1 = log((m - k) / k)
    P = np.array([[0.5, 0.5], [0.0, 1.0]])
    X = np.array([[0, 1]] * 7 + [[0, 0]] * 3)
    res = infer_rewards(P, X, regularization=1e-10, tol=1e-12)
    assert res.converged
    assert res.V[0] - res.V[1] == pytest.approx(np.log(3 / 7), abs=1e-8)
    assert res.V.max() == 0.0  # the normalisation
    # first exit: r0 = V0 - log(0.5 e^V0 + 0.5 e^V1); the terminal reward is V1
    assert res.rewards[0] == pytest.approx(res.V[0] - np.log(0.5 * np.exp(res.V[0]) + 0.5 * np.exp(res.V[1])))
    assert res.rewards[1] == res.V[1]
    # the log-likelihood: 7 log(0.7) + 3 log(0.3)
    assert res.log_likelihood == pytest.approx(7 * np.log(0.7) + 3 * np.log(0.3), abs=1e-8)
    assert res.counts.n_transitions == 10 and res.counts.n_pairs == 2
    assert res.counts.departures.tolist() == [10, 0] and res.counts.arrivals.tolist() == [3, 7]


def test_three_state_chain_closed_form_with_temperature():
    # 0 -> {0, 1, 2} uniformly, 1 -> {0, 1, 2} uniformly, 2 terminal. Counts from 0: 2, 3, 5; from 1: 1, 2, 7.
    # Both rows share the softmax over (v0, v1, v2): the MLE is pi = pooled frequencies (3, 5, 12) / 20.
    P = np.array([[1 / 3, 1 / 3, 1 / 3], [1 / 3, 1 / 3, 1 / 3], [0.0, 0.0, 1.0]])
    X = [[0, 0]] * 2 + [[0, 1]] * 3 + [[0, 2]] * 5 + [[1, 0]] * 1 + [[1, 1]] * 2 + [[1, 2]] * 7
    tau = 2.5
    res = infer_rewards(P, np.array(X), temperature=tau, regularization=1e-10, tol=1e-12)
    freq = np.array([3.0, 5.0, 12.0]) / 20.0
    expected = tau * np.log(freq / freq.max())  # V up to a constant, max 0
    np.testing.assert_allclose(res.V, expected, atol=1e-7)
    # rewards: r_N = V - tau log(P exp(V / tau)); the terminal reward is V_2
    lse = tau * np.log(np.exp(expected / tau).mean())
    np.testing.assert_allclose(res.rewards, [expected[0] - lse, expected[1] - lse, expected[2]], atol=1e-7)
    assert res.log_likelihood == pytest.approx(float(np.sum(np.array([3, 5, 12]) * np.log(freq))), abs=1e-7)
    # the round trip: solving the LMDP of the rewards forwards gives V back
    np.testing.assert_allclose(lmdp.solve(res.to_lmdp()).V, res.V, atol=1e-9)


def test_gradient_and_hessian_against_finite_differences():
    rng = np.random.default_rng(4)
    n = 7
    W = (rng.random((n, n)) < 0.5) * rng.random((n, n)) + np.eye(n) * 0.1
    P = sp.csr_matrix(W / W.sum(axis=1, keepdims=True))
    src = rng.integers(0, n, 200)
    dst = np.array([rng.choice(P.indices[P.indptr[s]:P.indptr[s + 1]]) for s in src])
    c = _counts(P, src, dst)
    rows = np.repeat(np.arange(n), np.diff(P.indptr))
    prob = _Problem(P, np.log(P.data), rows, c, np.bincount(P.indices, weights=c, minlength=n),
                    np.bincount(rows, weights=c, minlength=n), 0.3, _laplacian(P), np.zeros(n, dtype=np.int64), 1)
    v = rng.normal(size=n)
    _, _, pi = prob.value(v)
    g = prob.gradient(v, pi)
    f, lse, pi_e, g_e = prob.evaluate(v)  # the one-pass kernel against the separate numpy gradient and dense sums
    np.testing.assert_allclose(g_e, g, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pi_e, _row_softmax(P.indptr, P.indices, np.log(P.data), v)[1], rtol=1e-12, atol=1e-300)
    with np.errstate(divide="ignore"):
        X = np.log(P.toarray()) + v[None, :]
    np.testing.assert_allclose(lse, np.log(np.exp(X).sum(axis=1)), rtol=1e-12)
    assert prob.penalty(v) == pytest.approx(0.15 * float(v @ (_laplacian(P) @ v)), rel=1e-12)
    a, nd = prob.a, prob.nd
    assert f == pytest.approx(a @ v - nd @ lse - prob.penalty(v), rel=1e-12)
    H = prob.hessian(pi).toarray()
    h = 1e-6
    fd = np.array([(prob.value(v + h * e)[0] - prob.value(v - h * e)[0]) / (2 * h) for e in np.eye(n)])
    fd -= fd.mean()  # the gradient is returned projected off the constant direction
    np.testing.assert_allclose(g, fd, atol=1e-6)
    fdH = np.array([(prob.gradient(v + h * e, prob.value(v + h * e)[2]) - prob.gradient(v - h * e, prob.value(v - h * e)[2]))
                    / (2 * h) for e in np.eye(n)])
    J = np.eye(n) - 1.0 / n  # the projection the gradient carries
    np.testing.assert_allclose(-fdH, J @ H, atol=1e-5)
    # the penalty is the Laplacian of the passive graph: (1/2) v'Lv = (1/2) sum p_sk (v_s - v_k)^2
    dense = P.toarray()
    assert v @ (prob.L @ v) == pytest.approx(float(np.sum(dense * (v[:, None] - v[None, :]) ** 2)))
    assert np.all(np.linalg.eigvalsh(H + H.T) >= -1e-9)  # concave objective


# ---------------------------------------------------------------------------- recovery from samples
@pytest.mark.parametrize("grid", [
    lmdp.GridWorld.named("paper", temperature=3.0),
    lmdp.GridWorld.random(12, 12, rng=3, temperature=3.0),
], ids=["paper", "random"])
def test_value_error_falls_as_one_over_sqrt_samples(grid):
    """At temperature 3 every successor the optimal policy can take is seen from 10^3 samples on (the default
    temperature 1 makes some successors so unlikely, p ~ 1e-3, that 10^3 samples are not yet in the 1/sqrt(m)
    regime). Mean of 4 seeds per size; the ratio per decade must be sqrt(10) = 3.16 within a factor 2."""
    model = grid.to_lmdp()
    sol = lmdp.solve(model)
    w = arrival_weights(model, sol.policy)
    errors = []
    for m in (10**3, 10**4, 10**5):
        errs = []
        for seed in range(4):
            res = infer_rewards(model, sample_pairs(sol.policy, model.N, m, rng=seed))
            assert res.converged
            # finite exactly where a terminal state can be reached (-inf elsewhere: no first-exit value)
            np.testing.assert_array_equal(np.isfinite(res.V), model.reaches_terminal)
            np.testing.assert_array_equal(np.isfinite(res.rewards), model.reaches_terminal)
            errs.append(value_error(res, sol.log_z, w))
        errors.append(float(np.mean(errs)))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > np.sqrt(10) / 2) & (ratios < 2 * np.sqrt(10))), (errors, ratios)
    assert errors[-1] < 0.2  # nats, at 10^5 samples


@pytest.mark.parametrize("grid", [lmdp.GridWorld.named("paper"), lmdp.GridWorld.random(12, 12, rng=5)],
                         ids=["paper", "random"])
def test_forward_solve_of_recovered_rewards_gives_a_close_policy(grid):
    """Asymptotically (Wilks) the expected source-weighted KL of the maximum-likelihood policy is
    (n - 1) / (2 m), n - 1 the free values; the bound asserted is twice that."""
    model = grid.to_lmdp()
    sol = lmdp.solve(model)
    m = 10**5
    res = infer_rewards(model, sample_pairs(sol.policy, model.N, m, rng=11))
    forward = lmdp.solve(res.to_lmdp())
    assert forward.converged
    # the forward solve reproduces V and the maximum-likelihood policy
    finite = np.isfinite(forward.V)
    assert finite.all()
    np.testing.assert_allclose(forward.V, res.V, atol=1e-6)
    np.testing.assert_allclose(forward.policy.toarray(), res.policy.toarray(), atol=1e-9)
    weights = np.zeros(model.n_states)
    weights[model.N] = 1.0  # the visits: sources uniform over N
    kl = policy_kl(sol.policy, forward.policy, weights)
    bound = (model.n_states - 1) / m
    assert kl < bound, (kl, bound)
    passive = policy_kl(sol.policy, sp.csr_matrix(model.P), weights)
    assert kl < passive / 100  # and far closer than the passive dynamics are


def test_trajectories_from_solution_sample():
    model = lmdp.GridWorld.named("paper").to_lmdp()
    sol = lmdp.solve(model)
    rng = np.random.default_rng(0)
    starts = rng.choice(model.N[np.isfinite(sol.V[model.N])], size=400)
    trajs = [sol.sample(int(s), rng=rng) for s in starts]
    res = infer_rewards(model, trajs)
    pairs = np.concatenate([np.stack([t[:-1], t[1:]], 1) for t in trajs])
    same = infer_rewards(model, pairs)
    np.testing.assert_array_equal(res.V, same.V)
    assert res.counts.n_transitions == pairs.shape[0]
    kl = policy_kl(sol.policy, res.policy, res.counts.departures.astype(float))
    assert kl < (model.n_states - 1) / pairs.shape[0], kl
    # a sparse count matrix is the same observation
    C = sp.coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=model.P.shape)
    np.testing.assert_allclose(infer_rewards(model, C).V, res.V, atol=1e-12)


def test_average_cost_form_round_trip():
    n = 12
    P = ring(n)
    r = np.sin(np.arange(n) / 2.0)
    truth = lmdp.solve_average_cost(P, rewards=r, temperature=0.7)
    # sources uniform (a long path of the chain would leave the low-reward states nearly unvisited)
    X = sample_pairs(truth.policy, np.arange(n), 200_000, rng=3)
    res = infer_rewards(P, X, temperature=0.7, form="average", average_reward=truth.average_reward)
    assert res.converged and res.form == "average"
    d = res.V - truth.V
    assert np.max(np.abs(d - d.mean())) < 0.05  # 0.027 measured (16,700 samples a state)
    # rewards up to a constant: with average_reward = rho*, the rewards themselves
    assert np.max(np.abs(res.rewards - r)) < 0.1  # 0.022 measured
    again = lmdp.solve_average_cost(P, rewards=res.rewards, temperature=0.7)
    np.testing.assert_allclose(again.V, res.V, atol=1e-8)
    assert again.average_reward == pytest.approx(truth.average_reward, abs=1e-8)
    with pytest.raises(ValueError, match="average-form"):
        res.to_lmdp()


def test_methods_agree():
    model = lmdp.GridWorld.named("tiny").to_lmdp()
    sol = lmdp.solve(model)
    X = sample_pairs(sol.policy, model.N, 5000, rng=2)
    a = infer_rewards(model, X)
    b = infer_rewards(model, X, method="lbfgs", tol=1e-7)
    assert a.converged and b.converged and a.method == "newton" and b.method == "lbfgs"
    np.testing.assert_allclose(a.V, b.V, atol=1e-4)


# ---------------------------------------------------------------------------- unobserved states
def test_unobserved_states_get_the_harmonic_value_never_nan():
    # a chain 0 - 1 - 2 - 3 - 4 (terminal), observations only from state 0
    n = 5
    P = np.zeros((n, n))
    for i in range(n - 1):
        nb = [j for j in (i - 1, i, i + 1) if 0 <= j < n]
        P[i, nb] = 1.0 / len(nb)
    P[n - 1, n - 1] = 1.0
    res = infer_rewards(P, [[0, 1], [0, 1], [0, 0]], regularization=0.5)
    assert np.all(np.isfinite(res.V)) and np.all(np.isfinite(res.rewards))
    assert res.counts.n_identified == 2 and res.counts.n_unobserved == 3
    # states 2, 3, 4 are stationary points of the penalty: the passive-weighted mean of neighbours, both ways
    v = res.log_z
    for s in (2, 3, 4):
        num = P[s] @ v + P[:, s] @ v
        assert v[s] == pytest.approx(num / (1.0 + P[:, s].sum()), abs=1e-8)


def test_unreached_terminal_gets_a_finite_low_reward():
    model = lmdp.GridWorld.named("paper").to_lmdp()  # holes: reward -inf, never entered
    sol = lmdp.solve(model)
    res = infer_rewards(model, sample_pairs(sol.policy, model.N, 20_000, rng=1))
    holes = model.T[~np.isfinite(model.rewards[model.T])]
    assert np.all(np.isfinite(res.rewards[holes]))
    goal = model.T[np.isfinite(model.rewards[model.T])]
    assert np.all(res.rewards[holes] < res.rewards[goal].min() - 5)  # far below the goal: avoided


def test_states_that_cannot_exit_get_minus_inf_and_a_valid_lmdp():
    # 0 <-> 1 closed (never reaches the terminal 3); 2 -> {2, 3}; observations from 2 only
    P = np.array([[0.5, 0.5, 0, 0], [0.5, 0.5, 0, 0], [0, 0, 0.5, 0.5], [0, 0, 0, 1.0]])
    res = infer_rewards(P, [[2, 3], [2, 3], [2, 2]])
    assert np.isneginf(res.V[:2]).all() and np.isneginf(res.rewards[:2]).all()
    assert np.isfinite(res.V[2:]).all()
    np.testing.assert_allclose(res.policy.toarray()[:2], P[:2])  # passive where nothing has a value
    np.testing.assert_allclose(lmdp.solve(res.to_lmdp()).V, res.V)


# ---------------------------------------------------------------------------- validation
def test_validation_messages():
    P = np.array([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match=r"p\(s'\|s\) = 0.*\(0, 2\)"):
        infer_rewards(P, [[0, 1], [0, 2]])
    with pytest.raises(ValueError, match="out of range.*0 to 2.*\\(1, 3\\)"):
        infer_rewards(P, np.array([[0, 1], [1, 3]]))
    with pytest.raises(ValueError, match="out of range"):
        infer_rewards(P, np.array([[-1, 0]]))
    with pytest.raises(ValueError, match="no transitions"):
        infer_rewards(P, np.zeros((0, 2), dtype=int))
    with pytest.raises(ValueError, match="no transitions"):
        infer_rewards(P, [[0], [1]])
    with pytest.raises(ValueError, match="no transitions"):
        infer_rewards(P, sp.csr_matrix((3, 3)))
    with pytest.raises(TypeError, match="integer"):
        infer_rewards(P, np.array([[0.5, 1.0]]))
    with pytest.raises(TypeError, match="trajectories"):
        infer_rewards(P, 3)
    with pytest.raises(ValueError, match="absorbing"):
        infer_rewards(P, [[0, 1]], terminal=[True, False, True])
    with pytest.raises(ValueError, match="no terminal states"):
        infer_rewards(P, [[0, 1]], terminal=[False, False, True], form="average")
    with pytest.raises(ValueError, match="needs a terminal state"):
        infer_rewards(np.full((2, 2), 0.5), [[0, 1]])
    with pytest.raises(ValueError, match="unknown form"):
        infer_rewards(P, [[0, 1]], form="discounted")
    with pytest.raises(ValueError, match="unknown method"):
        infer_rewards(P, [[0, 1]], method="bfgs")
    with pytest.raises(ValueError, match="regularization"):
        infer_rewards(P, [[0, 1]], regularization=0.0)
    model = lmdp.LMDP(P, rewards=[-1.0, -1.0, 0.0], terminal=[False, False, True])
    with pytest.raises(TypeError, match="terminal="):
        infer_rewards(model, [[0, 1]], terminal=[False, False, True])
    with pytest.raises(ValueError, match="average-cost form"):
        infer_rewards(model, [[0, 1]], form="average")


def test_pairs_accepts_every_layout():
    n = 4
    a, b = _pairs(np.array([[0, 1], [1, 2]]), n)
    assert a.tolist() == [0, 1] and b.tolist() == [1, 2]
    a, b = _pairs([[0, 1, 2, 3], [2, 3]], n)  # ragged trajectories
    assert a.tolist() == [0, 1, 2, 2] and b.tolist() == [1, 2, 3, 3]
    a, b = _pairs(np.array([[0, 1, 2], [1, 2, 3]]), n)  # (k, L) trajectories
    assert a.tolist() == [0, 1, 1, 2] and b.tolist() == [1, 2, 2, 3]


def test_public_export():
    assert lmdp.infer_rewards is infer_rewards
    assert "infer_rewards" in lmdp.__all__ and "InverseResult" in lmdp.__all__


# ---------------------------------------------------------------------------- the Newton path, independently
def _random_first_exit(n: int, rng) -> tuple[sp.csr_matrix, np.ndarray]:
    """A sparse random chain of ``n`` states whose last two are terminal and reached from everywhere."""
    W = (rng.random((n, n)) < 0.15) * rng.random((n, n))
    W[np.arange(n - 2), np.arange(1, n - 1)] += 0.5  # a path along the states to the terminal ones
    W[:, -2:] *= 0.3
    W[-2:] = 0.0
    W[[-2, -1], [-2, -1]] = 1.0
    return sp.csr_matrix(W / W.sum(axis=1, keepdims=True)), np.arange(n) >= n - 2


@pytest.mark.parametrize("seed", [0, 1])
def test_newton_matches_an_independent_optimiser(seed):
    """The penalised log-likelihood written densely here (no code of lmdp.inverse), maximised by scipy's BFGS to
    a tight tolerance: the same v as infer_rewards' inexact Newton, up to the additive constant."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(seed)
    n, lam = 25, 0.1
    P, term = _random_first_exit(n, rng)
    D = P.toarray()
    src = rng.integers(0, n - 2, 400)
    dst = np.array([rng.choice(n, p=D[s]) for s in src])
    C = np.zeros((n, n))
    np.add.at(C, (src, dst), 1.0)
    with np.errstate(divide="ignore"):
        logD = np.log(D)

    def neg(v):
        x = logD + v[None, :]
        mx = x.max(axis=1, keepdims=True)
        e = np.exp(x - mx)
        lse = mx[:, 0] + np.log(e.sum(axis=1))
        pi = e / e.sum(axis=1, keepdims=True)
        diff = v[:, None] - v[None, :]
        f = np.sum(C * (v[None, :] - lse[:, None])) - 0.5 * lam * np.sum(D * diff**2)
        nd = C.sum(axis=1)
        g = C.sum(axis=0) - pi.T @ nd - lam * ((D + D.T) * diff).sum(axis=1)
        return -f, -g

    ref = minimize(neg, np.zeros(n), jac=True, method="BFGS", options={"gtol": 1e-10, "maxiter": 10_000})
    res = infer_rewards(P, np.stack([src, dst], axis=1), terminal=term, regularization=lam, tol=1e-12)
    assert res.converged and res.method == "newton"
    np.testing.assert_allclose(res.log_z, ref.x - ref.x.max(), atol=1e-6)


def test_newton_refactorises_where_conjugate_gradients_stall(monkeypatch):
    """With CG allowed a single iteration, later steps fall back to a fresh factorisation (the kept ordering):
    the same maximum as the default path, to the tolerance."""
    import lmdp.inverse as inv

    model = lmdp.GridWorld.random(12, 12, rng=3, temperature=3.0).to_lmdp()
    X = sample_pairs(lmdp.solve(model).policy, model.N, 20_000, rng=5)
    default = infer_rewards(model, X, tol=1e-9)  # the gradient rule: both to the same tight tolerance
    calls = []
    factor = inv._NewtonSystem._factor

    def counted(self, A):
        calls.append(self.perm is None)
        factor(self, A)

    monkeypatch.setattr(inv._NewtonSystem, "_factor", counted)
    monkeypatch.setattr(inv, "_CG_MAX_ITER", 1)
    monkeypatch.setattr(inv, "_CG_REUSE_ITER", 1)
    forced = infer_rewards(model, X, tol=1e-9)
    assert default.converged and forced.converged
    assert calls[0] and len(calls) > 1 and not any(calls[1:])  # one fresh ordering, then the kept one
    ok = np.isfinite(default.V)
    assert np.array_equal(ok, np.isfinite(forced.V))
    np.testing.assert_allclose(forced.V[ok], default.V[ok], rtol=0, atol=1e-4)  # both within tol of the maximum


def test_newton_system_solves_against_dense():
    """_NewtonSystem: the first factorisation, a CG solve preconditioned by the two-level cycle (no
    factorisation of A), and a refactorisation with the kept ordering, each against numpy's dense solve."""
    from lmdp.inverse import _NewtonSystem

    rng = np.random.default_rng(7)
    n = 40
    G = sp.random(n, n, density=0.1, random_state=8)
    lap = sp.diags(np.asarray((G + G.T).sum(axis=1)).ravel()) - (G + G.T)
    A1 = (lap + 0.1 * sp.identity(n)).tocsc()
    A2 = (lap + sp.diags(rng.random(n))).tocsc()
    b = rng.normal(size=n)
    system = _NewtonSystem(n)
    np.testing.assert_allclose(system.direction(A1, b, 0.0), np.linalg.solve(A1.toarray(), b), rtol=1e-9, atol=1e-9)
    x = system.direction(A2, b, 1e-10)  # CG, preconditioned by the two-level cycle of A2
    assert system.n_factor == 1 and system.n_cg > 0 and system.n_pre == 1
    np.testing.assert_allclose(x, np.linalg.solve(A2.toarray(), b), rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(system.direction(A2, b, 0.0), np.linalg.solve(A2.toarray(), b), rtol=1e-9, atol=1e-9)
    assert system.n_factor == 2  # the kept ordering


def test_hessian_against_its_dense_formula_with_unobserved_sources():
    """The compiled assembly on its fixed pattern: diag(Pi^T n) - Pi^T diag(n) Pi + lam L, written densely, on a
    sparse P where some sources are never observed (their rows contribute nothing but the penalty)."""
    rng = np.random.default_rng(11)
    n, lam = 30, 0.2
    P, _ = _random_first_exit(n, rng)
    src = rng.integers(0, 12, 300)  # only the first 12 states are sources
    dst = np.array([rng.choice(P.indices[P.indptr[s]:P.indptr[s + 1]]) for s in src])
    c = _counts(P, src, dst)
    rows = np.repeat(np.arange(n), np.diff(P.indptr))
    nd = np.bincount(rows, weights=c, minlength=n)
    prob = _Problem(P, np.log(P.data), rows, c, np.bincount(P.indices, weights=c, minlength=n), nd, lam,
                    _laplacian(P), np.zeros(n, dtype=np.int64), 1)
    _, _, pi = prob.value(rng.normal(size=n))
    Pi = sp.csr_matrix((pi, P.indices, P.indptr), shape=P.shape).toarray()
    D = P.toarray()
    Ld = np.diag(1.0 + D.sum(axis=0)) - D - D.T
    dense = np.diag(Pi.T @ nd) - Pi.T @ np.diag(nd) @ Pi + lam * Ld
    H = prob.hessian(pi)
    np.testing.assert_allclose(H.toarray(), dense, atol=1e-12)
    T = sp.csr_matrix(H.T)  # the pattern is symmetric, so that the CSR arrays serve as CSC
    T.sort_indices()
    assert np.array_equal(T.indptr, H.indptr) and np.array_equal(T.indices, H.indices)
    assert abs(H - H.T).max() <= 1e-12 * abs(H).max()
    shifted = prob.hessian(pi, shifted=True).toarray()
    np.testing.assert_allclose(shifted - H.toarray(), np.eye(n) * 1e-12 * max(1.0, dense.diagonal().max()),
                               rtol=1e-3, atol=1e-18)
    # the matrix-free product (CG's, no assembly) is the shifted matrix's
    times = prob.hessian_times(pi)
    for x in (rng.normal(size=n), np.ones(n)):
        np.testing.assert_allclose(times(x), shifted @ x, rtol=1e-12, atol=1e-12 * np.abs(shifted).max())


# ---------------------------------------------------------------------------- the statistical stopping rule
@pytest.mark.parametrize("grid", [lmdp.GridWorld.random(12, 12, rng=3, temperature=3.0), lmdp.GridWorld.named("paper"),
                                  lmdp.GridWorld.random(20, 20, rng=7)], ids=["random12", "paper", "random20"])
@pytest.mark.parametrize("m", [2000, 200_000])
def test_statistical_rule_is_far_inside_the_sampling_error(grid, m):
    """The default rule (tol=None: Newton decrement at most 1e-4 per identified state, then that step) against a
    tight solve (tol=1e-12) of the same data: the penalised objective within the rule's bound, the value within
    1% of its sampling error (the tight estimate's error against the truth), the policy KL to the truth the same
    to 0.1%."""
    model = grid.to_lmdp()
    sol = lmdp.solve(model)
    X = sample_pairs(sol.policy, model.N, m, rng=1)
    fast = infer_rewards(model, X)
    tight = infer_rewards(model, X, tol=1e-12)
    assert fast.converged and tight.converged
    gap = (tight.log_likelihood - tight.penalty) - (fast.log_likelihood - fast.penalty)
    assert -1e-9 * abs(tight.log_likelihood) <= gap <= 0.5e-4 * fast.counts.n_identified
    w = arrival_weights(model, sol.policy)
    ok = np.isfinite(sol.log_z) & (w > 0)
    ww = w[ok] / w[ok].sum()
    d = fast.log_z[ok] - tight.log_z[ok]
    d -= ww @ d
    assert np.sqrt(ww @ d**2) <= 0.01 * value_error(tight, sol.log_z, w)
    weights = np.zeros(model.n_states)
    weights[model.N] = 1.0
    kl_fast, kl_tight = policy_kl(sol.policy, fast.policy, weights), policy_kl(sol.policy, tight.policy, weights)
    assert abs(kl_fast / kl_tight - 1) < 1e-3


# ---------------------------------------------------------------------------- the compiled pieces, independently
def _m_matrix(n: int, rng, density: float = 0.15) -> sp.csr_matrix:
    """A random symmetric weighted graph Laplacian plus a small positive diagonal (an M-matrix), sorted CSR."""
    G = sp.random(n, n, density=density, random_state=int(rng.integers(1 << 30)))
    G = (G + G.T).tocsr()
    G.setdiag(0.0)
    G.eliminate_zeros()
    A = (sp.diags(np.asarray(G.sum(axis=1)).ravel() + 1e-3 * rng.random(n)) - G).tocsr()
    A.sort_indices()
    return A


def test_two_level_cycle_against_its_dense_formula():
    """The compiled cycle equals the two-level formula written densely with numpy: a forward Gauss-Seidel sweep
    ``S = (D + L)^-1``, the coarse correction ``Q = R^T (R A R^T)^-1 R`` (the coarse diagonal scaled by
    ``1 + _COARSE_SHIFT``), the backward sweep ``S^T``: ``B = S^T + (I - S^T A) [S + Q (I - A S)]``, the
    operator of ``z = S r; z += Q (r - A z); z += S^T (r - A z)``."""
    from lmdp.inverse import _COARSE_SHIFT, _TwoLevel

    rng = np.random.default_rng(3)
    A = _m_matrix(60, rng, density=0.08)
    pre = _TwoLevel(A)
    Ad = A.toarray()
    S = np.linalg.inv(np.tril(Ad))
    R = np.zeros((pre.n_coarse, 60))
    R[pre.agg, np.arange(60)] = 1.0
    Ac = R @ Ad @ R.T
    Ac[np.diag_indices_from(Ac)] *= 1.0 + _COARSE_SHIFT
    Q = R.T @ np.linalg.solve(Ac, R)
    eye = np.eye(60)
    B = S.T + (eye - S.T @ Ad) @ (S + Q @ (eye - Ad @ S))
    for r in (rng.normal(size=60), np.ones(60)):
        np.testing.assert_allclose(pre(r), B @ r, rtol=1e-9, atol=1e-9 * np.abs(B @ r).max())


def test_aggregates_and_their_galerkin_matrix():
    from lmdp.inverse import _aggregate, _galerkin

    rng = np.random.default_rng(5)
    A = _m_matrix(60, rng)
    agg, nc = _aggregate(A.indptr, A.indices, A.data, 0.05, 9)
    assert agg.min() == 0 and agg.max() == nc - 1 and np.unique(agg).size == nc < 60
    R = sp.csr_matrix((np.ones(60), (agg, np.arange(60))), shape=(nc, 60))
    cptr, cind, cdat = _galerkin(A.indptr, A.indices, A.data, agg, nc, 0.5)
    C = sp.csr_matrix((cdat, cind, cptr), shape=(nc, nc))
    assert C.has_sorted_indices
    expected = (R @ A @ R.T).toarray()
    expected[np.diag_indices(nc)] *= 1.5
    np.testing.assert_allclose(C.toarray(), expected, rtol=1e-12, atol=1e-12)


def test_two_level_cycle_is_symmetric_positive_definite():
    """The preconditioner as a dense matrix (applied to the unit vectors): symmetric, positive definite, and a
    better approximation of A^-1 than symmetric Gauss-Seidel alone (a smaller condition number of B A)."""
    from lmdp.inverse import _TwoLevel

    rng = np.random.default_rng(9)
    A = _m_matrix(80, rng, density=0.06)
    pre = _TwoLevel(A)
    Minv = np.column_stack([pre(e) for e in np.eye(80)])
    np.testing.assert_allclose(Minv, Minv.T, rtol=1e-9, atol=1e-12)
    assert np.linalg.eigvalsh(0.5 * (Minv + Minv.T)).min() > 0
    Ad = A.toarray()
    D = np.diag(np.diag(Ad))
    sgs = np.linalg.inv(np.triu(Ad)) @ D @ np.linalg.inv(np.tril(Ad))  # ((D + L) D^-1 (D + U))^-1

    def cond(B):
        ev = np.sort(np.abs(np.linalg.eigvals(B @ Ad)))
        return ev[-1] / ev[0]

    assert cond(Minv) < cond(sgs)


@pytest.mark.parametrize("dense", [None, False, True], ids=["rows of at most 8 (padded table)", "short rows",
                                                         "long rows"])
def test_pair_counting_against_unique(dense):
    from lmdp.inverse import _PAD, _count_pairs

    rng = np.random.default_rng(2)
    n = 50
    if dense is None:  # 1 to _PAD entries a row (the diagonal among them), row 0 exactly _PAD: a full slot
        W = np.zeros((n, n))
        for i in range(n):
            k = _PAD if i == 0 else int(rng.integers(1, _PAD + 1))
            W[i, rng.permutation(np.delete(np.arange(n), i))[: k - 1]] = rng.random(k - 1) + 0.1
        W[np.arange(n), np.arange(n)] += 0.1
        assert (W > 0).sum(axis=1).max() == _PAD
    else:
        W = rng.random((n, n)) * (rng.random((n, n)) < (0.9 if dense else 0.08))
        W[np.arange(n), np.arange(n)] += 0.1
        assert (W > 0).sum(axis=1).max() > _PAD  # the scan and the binary search
    P = sp.csr_matrix(W / W.sum(axis=1, keepdims=True))
    P.sort_indices()
    rows = np.repeat(np.arange(n), np.diff(P.indptr))
    pick = rng.integers(0, P.nnz, 5000)
    src, dst = rows[pick], P.indices[pick]
    c, ok = _count_pairs(P.indptr, P.indices, src, dst)
    assert ok
    np.testing.assert_array_equal(c, np.bincount(pick, minlength=P.nnz))
    for row in range(n):  # a pair absent from P, below, between or above the row's entries, is reported
        for d in np.flatnonzero(W[row] == 0):
            assert not _count_pairs(P.indptr, P.indices, np.r_[src[:50], row], np.r_[dst[:50], d])[1]
    assert not _count_pairs(P.indptr, P.indices, np.r_[src, n], np.r_[dst, 0])[1]
    assert not _count_pairs(P.indptr, P.indices, np.r_[src, 0], np.r_[dst, -1])[1]


def test_row_softmax_against_numpy():
    from lmdp.inverse import _row_softmax

    rng = np.random.default_rng(1)
    P, _ = _random_first_exit(20, rng)
    logp = np.log(P.data)
    v = rng.normal(size=20) * 30
    lse, pi = _row_softmax(P.indptr, P.indices, logp, v)
    D = P.toarray()
    with np.errstate(divide="ignore"):
        X = np.log(D) + v[None, :]
    ref_lse = np.log(np.sum(np.exp(X - X.max(axis=1, keepdims=True)), axis=1)) + X.max(axis=1)
    np.testing.assert_allclose(lse, ref_lse, rtol=1e-12)
    ref_pi = np.exp(X - ref_lse[:, None])
    np.testing.assert_allclose(sp.csr_matrix((pi, P.indices, P.indptr), shape=P.shape).toarray(), ref_pi,
                               rtol=1e-10, atol=1e-300)


@pytest.mark.parametrize("tol", [None, 1e-9])
def test_data_that_fit_the_passive_dynamics_exactly_stop_at_once(tol):
    """Observed frequencies equal to P: the gradient is exactly 0 at the start, under either rule."""
    P = np.array([[0.5, 0.5], [0.0, 1.0]])
    res = infer_rewards(P, [[0, 0], [0, 1]], tol=tol)
    assert res.converged and res.n_iter == 0
    np.testing.assert_array_equal(res.V, [0.0, 0.0])


def test_weak_components_and_projection_against_scipy():
    """The components against scipy's connected_components (the same partition, numbered in order), and the projection off
    each component's constant against a numpy mean per component."""
    from scipy.sparse.csgraph import connected_components

    from lmdp.inverse import _component_max, _less_component_means, _weak_components

    rng = np.random.default_rng(5)
    for n, density in ((1, 1.0), (40, 0.01), (60, 0.03), (30, 0.3)):
        G = sp.random(n, n, density=density, random_state=int(rng.integers(1 << 30)), format="csr")
        G = (G + sp.identity(n)).tocsr()
        G.sort_indices()
        labels, count = _weak_components(G)
        ref_count, ref = connected_components(G, directed=True, connection="weak")
        assert count == ref_count and labels.max() == count - 1
        pairs = set(zip(labels.tolist(), ref.tolist()))
        assert len(pairs) == count  # a bijection between the two labellings
        assert labels[0] == 0 and np.all(np.diff(np.maximum.accumulate(labels)) <= 1)  # numbered in order
        g = rng.normal(size=n)
        top = np.full(count, -np.inf)
        np.maximum.at(top, labels, g)
        np.testing.assert_array_equal(_component_max(g, labels, count), top)
        out = _less_component_means(g, labels, np.bincount(labels).astype(float))
        for c in range(count):
            np.testing.assert_allclose(out[labels == c], g[labels == c] - g[labels == c].mean(), atol=1e-12)


@pytest.mark.parametrize("form", ["first-exit", "average"])
def test_reported_quantities_recomputed_from_the_returned_value_on_several_components(form):
    """Three weak components (two chains and an unobserved one): V is normalised to max 0 on each, and the
    rewards, log-likelihood, penalty and gradient norm the result reports (kept from the last Newton evaluation,
    before that normalisation) are those computed afresh, with numpy, from the returned V."""
    rng = np.random.default_rng(12)
    blocks, X, off = [], [], 0
    for n in (9, 7, 5):
        if form == "first-exit":
            B, _ = _random_first_exit(n, rng)
        else:
            W = (rng.random((n, n)) < 0.4) * rng.random((n, n)) + np.eye(n) * 0.1
            W[np.arange(n), (np.arange(n) + 1) % n] += 0.5
            B = sp.csr_matrix(W / W.sum(axis=1, keepdims=True))
        if n != 5:
            policy = B.copy()
            policy.data = policy.data * rng.random(policy.nnz)
            policy = sp.csr_matrix(policy.multiply(1.0 / policy.sum(axis=1)))
            X.append(sample_pairs(policy, np.arange(n - 2 if form == "first-exit" else n), 3000, rng=off) + off)
        blocks.append(B)
        off += n
    P = sp.block_diag(blocks, format="csr")
    P.sort_indices()
    X = np.concatenate(X)
    res = infer_rewards(P, X, form=form)
    assert res.converged
    v, D = res.log_z, P.toarray()
    for lo, hi in ((0, 9), (9, 16), (16, 21)):
        assert v[lo:hi].max() == 0.0
    with np.errstate(divide="ignore"):
        lse = np.log(D @ np.exp(v))
    expected = v - lse
    if form == "first-exit":
        expected[res.terminal] = v[res.terminal]
    np.testing.assert_allclose(res.rewards, expected, atol=1e-9)
    lam = res.regularization
    pen = 0.5 * lam * float(np.sum(D * (v[:, None] - v[None, :]) ** 2))
    assert res.penalty == pytest.approx(pen, rel=1e-9, abs=1e-9)
    pi = D * np.exp(v)[None, :] / np.exp(lse)[:, None]
    assert res.log_likelihood == pytest.approx(float(np.sum(np.log(pi[X[:, 0], X[:, 1]]))), rel=1e-10)
    c = np.zeros_like(D)
    np.add.at(c, (X[:, 0], X[:, 1]), 1.0)
    nd = c.sum(axis=1)
    L = np.diag(1.0 + D.sum(axis=0)) - D - D.T
    g = c.sum(axis=0) - pi.T @ nd - lam * (L @ v)
    for lo, hi in ((0, 9), (9, 16), (16, 21)):
        g[lo:hi] -= g[lo:hi].mean()
    assert res.gradient_norm == pytest.approx(float(np.abs(g).max()), rel=1e-6, abs=1e-9)


def test_start_falls_back_to_zero_where_worse_and_skips_that_evaluation_otherwise(monkeypatch):
    """:func:`_start`: f(0) is evaluated only where the start could be below it (its bound: within rounding of
    0); a start made worse than v = 0 (a direction replaced by a large random one) gives v = 0 and its exact
    evaluation."""
    import lmdp.inverse as inv

    rng = np.random.default_rng(6)
    n = 25
    P, _ = _random_first_exit(n, rng)
    src = rng.integers(0, n - 2, 400)
    dst = np.array([rng.choice(P.indices[P.indptr[s]:P.indptr[s + 1]]) for s in src])
    c = _counts(P, src, dst)
    rows = np.repeat(np.arange(n), np.diff(P.indptr))
    prob = _Problem(P, np.log(P.data), rows, c, np.bincount(P.indices, weights=c, minlength=n),
                    np.bincount(rows, weights=c, minlength=n), 0.1, None, np.zeros(n, dtype=np.int64), 1)
    calls = []
    evaluate = inv._Problem.evaluate
    monkeypatch.setattr(inv._Problem, "evaluate", lambda self, v: calls.append(v.copy()) or evaluate(self, v))
    v, f, lse, pi, g = inv._start(prob, inv._NewtonSystem(n))
    assert len(calls) == 1 and np.any(v != 0) and f > 0  # a good start: f(0) ~ 0 not evaluated
    for got, ref in zip((f, lse, pi, g), evaluate(prob, v)):
        np.testing.assert_array_equal(got, ref)
    monkeypatch.setattr(inv._NewtonSystem, "direction", lambda self, A, b, rtol, op=None: 50.0 * rng.normal(size=n))
    calls.clear()
    v, f, lse, pi, g = inv._start(prob, inv._NewtonSystem(n))
    assert len(calls) == 2 and not np.any(v) and not np.any(calls[1])
    for got, ref in zip((f, lse, pi, g), evaluate(prob, np.zeros(n))):
        np.testing.assert_array_equal(got, ref)


def test_conjugate_gradients_end_early_only_where_the_decrement_test_passes():
    """_pcg's early end (the Newton decrement rule): at the first iterate within the early residual when b'x is
    at most the given slope there, else on to the full tolerance; either way the residual is the one reported,
    checked against the dense system."""
    from lmdp.inverse import _NO_OP, _pcg, _TwoLevel

    rng = np.random.default_rng(4)
    A = _m_matrix(120, rng, density=0.05)
    b = rng.normal(size=120)
    pre = _TwoLevel(A).arrays
    csr = (A.indptr, A.indices, A.data)
    Ad = A.toarray()

    def rel(x):
        return np.linalg.norm(b - Ad @ x) / np.linalg.norm(b)

    full, k_full, ok = _pcg(False, _NO_OP, csr, pre, b, 1e-10, 200, 0.0, 0.0)
    assert ok and rel(full) <= 1e-9
    early, k_early, ok = _pcg(False, _NO_OP, csr, pre, b, 1e-10, 200, 0.3, np.inf)
    assert ok and rel(early) <= 0.3 + 1e-12 and k_early < k_full
    prev, k_prev, _ = _pcg(False, _NO_OP, csr, pre, b, 0.3 * 1.0000001, 200, 0.0, 0.0)  # the first iterate within
    np.testing.assert_array_equal(early, prev)
    assert k_prev == k_early
    refused, k, ok = _pcg(False, _NO_OP, csr, pre, b, 1e-10, 200, 0.3, b @ early - 1e-9)  # the test fails there
    assert ok and k == k_full and rel(refused) <= 1e-9


@pytest.mark.parametrize("spread", [1.0, 300.0, 3000.0], ids=["shared exponentials", "mixed", "own maxima"])
def test_evaluation_kernel_against_the_row_softmax_and_numpy_over_any_value_range(spread):
    """_evaluate's softmax (one exponential per state from the largest value, each row on its own maximum where
    its values lie more than _SHARED_EXP below) against _row_softmax and the dense log-sum-exp, for values
    spreading over 1, 300 and 3000 nats (beyond the double range, where shared exponentials would underflow)."""
    from lmdp.inverse import _SHARED_EXP, _evaluate

    rng = np.random.default_rng(8)
    n = 60
    P, _ = _random_first_exit(n, rng)
    v = -spread * rng.random(n)
    v[0] = 0.0
    logp = np.log(P.data)
    a, nd = rng.random(n) * 5, rng.random(n) * 5
    colsum1 = 1.0 + np.bincount(P.indices, weights=P.data, minlength=n)
    f, lse, pi, g, vlv = _evaluate(P.indptr, P.indices, logp, P.data, a, nd, colsum1, 0.2, v)
    ref_lse, ref_pi = _row_softmax(P.indptr, P.indices, logp, v)
    # a shared row's successors 745 nats below max v underflow to 0: at most exp(745 - _SHARED_EXP) of its largest
    np.testing.assert_allclose(pi, ref_pi, rtol=1e-12, atol=np.exp(-(745.0 - _SHARED_EXP)))
    assert np.all((pi > 0) | (ref_pi < np.exp(-(745.0 - _SHARED_EXP))))
    np.testing.assert_allclose(lse, ref_lse, rtol=1e-13, atol=1e-13)
    X = np.where(P.toarray() > 0, np.log(np.maximum(P.toarray(), 1e-300)) + v[None, :], -np.inf)
    mx = X.max(axis=1)
    np.testing.assert_allclose(lse, mx + np.log(np.exp(X - mx[:, None]).sum(axis=1)), rtol=1e-13, atol=1e-13)
    L = _laplacian(P)
    assert vlv == pytest.approx(float(v @ (L @ v)), rel=1e-12)
    assert f == pytest.approx(float(a @ v - nd @ lse - 0.1 * vlv), rel=1e-12)
    Pi = sp.csr_matrix((pi, P.indices, P.indptr), shape=P.shape)
    np.testing.assert_allclose(g, a - Pi.T @ nd - 0.2 * (L @ v), rtol=1e-10, atol=1e-10 * np.abs(a).max())
    rows_max = np.maximum.reduceat(v[P.indices], P.indptr[:-1])
    shared = rows_max - v.max() >= -_SHARED_EXP
    assert shared.all() if spread < _SHARED_EXP else (shared.any() and not shared.all())


def test_evaluation_kernel_on_rows_whose_largest_term_is_a_tiny_passive_probability():
    """A row whose highest successor value carries a tiny passive probability (its largest term
    log p + v far below max v) takes its own maximum: finite, and equal to _row_softmax (the shared
    exponentials would underflow its every term to 0 and divide by zero)."""
    from lmdp.inverse import _evaluate

    P = sp.csr_matrix(np.array([[0.5, 0.5, 0.0], [0.0, 1e-200, 1.0 - 1e-200], [0.0, 0.0, 1.0]]))
    v = np.array([0.0, -400.0, -1000.0])
    logp = np.log(P.data)
    a, nd = np.ones(3), np.ones(3)
    colsum1 = 1.0 + np.bincount(P.indices, weights=P.data, minlength=3)
    f, lse, pi, g, vlv = _evaluate(P.indptr, P.indices, logp, P.data, a, nd, colsum1, 0.0, v)
    ref_lse, ref_pi = _row_softmax(P.indptr, P.indices, logp, v)
    assert np.isfinite(lse).all() and np.isfinite(pi).all() and np.isfinite(f)
    np.testing.assert_allclose(lse, ref_lse, rtol=1e-13)
    np.testing.assert_allclose(lse[1], np.log(1e-200) - 400.0, rtol=1e-13)  # exp(-600) of the other term is lost
    np.testing.assert_allclose(pi, ref_pi, rtol=1e-12, atol=1e-300)


def test_hessian_pattern_of_a_dense_model_against_scipy():
    """_hessian_structure on a dense P (every row reaching every state: its bound on the pattern's size
    must stay within n per row, not the visits' n^3): the pattern of L + Pi^T diag(n) Pi, from scipy."""
    from lmdp.inverse import _hessian_structure

    rng = np.random.default_rng(3)
    n = 40
    D = rng.random((n, n)) + 0.1
    P = sp.csr_matrix(D / D.sum(axis=1, keepdims=True))
    observed = rng.random(n) < 0.5
    T = P.T.tocsr()
    indptr, indices = _hessian_structure(P.indptr, P.indices, T.indptr, T.indices, observed)
    S = (abs(P) + abs(P.T) + sp.eye(n) + abs(P.T @ sp.diags(observed.astype(float)) @ P)).tocsr()
    S.sort_indices()
    np.testing.assert_array_equal(indptr, S.indptr)
    np.testing.assert_array_equal(indices, S.indices)


def test_start_system_against_its_numpy_formula():
    """_start_system: the smoothed frequencies and the weighted residual arrivals, written with numpy (sources
    never observed keep p and contribute nothing)."""
    from lmdp.inverse import _start_system

    rng = np.random.default_rng(10)
    n = 30
    P, _ = _random_first_exit(n, rng)
    src = rng.integers(0, 15, 500)  # half the states never a source
    dst = np.array([rng.choice(P.indices[P.indptr[s]:P.indptr[s + 1]]) for s in src])
    c = _counts(P, src, dst)
    rows = np.repeat(np.arange(n), np.diff(P.indptr))
    nd = np.bincount(rows, weights=c, minlength=n)
    q, b = _start_system(P.indptr, P.indices, P.data, np.log(P.data), c, nd, 0.5)
    ns = nd[rows]
    q_ref = np.where(ns > 0, (c + 0.5 * P.data) / (ns + 0.5), P.data)
    y = np.log(q_ref) - np.log(P.data)
    ybar = np.bincount(rows, weights=q_ref * y, minlength=n)
    b_ref = np.bincount(P.indices, weights=ns * q_ref * (y - ybar[rows]), minlength=n)
    np.testing.assert_allclose(q, q_ref, rtol=1e-14)
    np.testing.assert_allclose(b, b_ref, rtol=1e-10, atol=1e-10)
