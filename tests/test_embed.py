"""embed / decode / planning.evaluate_policy: (E1) on random MDPs, hand-computed cases, grids, errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given
from hypothesis import strategies as st
from scipy.special import logsumexp

from lmdp.domains import GridWorld
from lmdp.embed import DECODE_RTOL, EmbeddingReport, EmbeddingWarning, decode, embed
from lmdp.mdp import MDP
from lmdp.model import LMDP
from lmdp.planning import evaluate_policy, policy_iteration, value_iteration
from lmdp.solve import solve


# ---------------------------------------------------------------------------- helpers
def random_mdp(seed, n_free, n_term, A, *, discount=0.9, twins=False, max_support=4, reward_scale=5.0):
    """A random MDP as dense per-action matrices: sparse rows, rewards in [-reward_scale, 0]."""
    rng = np.random.default_rng(seed)
    S = n_free + n_term
    P = np.zeros((A, S, S))
    for a in range(A):
        for s in range(n_free):
            k = rng.integers(1, min(S, max_support) + 1)
            cols = rng.choice(S, size=k, replace=False)
            P[a, s, cols] = rng.dirichlet(np.ones(k))
    for t in range(n_free, S):
        P[:, t, t] = 1.0
    R = -reward_scale * rng.random((S, A))
    if twins and A > 1:  # an action with the same transition as another, dearer
        for s in range(n_free):
            if rng.random() < 0.5:
                a, b = rng.choice(A, size=2, replace=False)
                P[b, s] = P[a, s]
                R[s, b] = R[s, a] - rng.random() * 3.0
    R[n_free:] = 0.0
    return MDP(list(P), R, np.arange(S) >= n_free, discount=discount), P, R


def kl(p, logq):
    """``KL(p || q)`` given ``log q`` (which may hold -inf off the support)."""
    m = p > 0
    return float(np.sum(p[m] * (np.log(p[m]) - logq[m])))


def log_passive(model: LMDP) -> np.ndarray:
    """``log Lambda`` (log P plus transition rewards / tau) as a dense array, -inf off the pattern."""
    out = np.full(model.P.shape, -np.inf)
    rows = np.repeat(np.arange(model.n_states), np.diff(model.P.indptr))
    out[rows, model.P.indices] = model.log_Lambda_data
    return out


def reference_fit(D, l, tau):
    """Independent numpy version of the per-state fit: least squares of (E2), flattest log p."""
    A, K = D.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        H = -np.sum(np.where(D > 0, D * np.log(D), 0.0), axis=1)
    b = l / tau + H
    if K == 1 or A == 1:
        w = np.zeros(K)
    else:
        w = np.linalg.lstsq(D - D.mean(axis=0), b.mean() - b, rcond=1e-10)[0]
    t = -np.mean(b + D @ w)
    c = w + t
    return c, b


def soft_value_iteration(logP, r, terminal, tau, gamma, r_T=None, iters=5000):
    """``V = r + tau log sum_j P_ij exp(gamma V_j / tau)`` on N, ``V_T = r_T``: the LMDP directly."""
    V = np.zeros(r.size)
    V[terminal] = 0.0 if r_T is None else r_T
    for _ in range(iters):
        with np.errstate(divide="ignore"):
            new = r + tau * logsumexp(logP + gamma * V[None, :] / tau, axis=1)
        new[terminal] = V[terminal]
        if np.max(np.abs(new - V)) < 1e-13:
            break
        V = new
    return V


# ---------------------------------------------------------------------------- hand-computed
def test_one_state_two_actions_closed_form():
    # actions to two terminal states with costs 1 and 2: q - m_1 = 1, q - m_2 = 2, e^m1 + e^m2 = 1
    P = [np.array([[0, 1, 0], [0, 1, 0], [0, 0, 1.0]]), np.array([[0, 0, 1], [0, 1, 0], [0, 0, 1.0]])]
    mdp = MDP(P, R=[[-1.0, -2.0], [0, 0], [0, 0]], terminal=[False, True, True])
    model, rep = embed(mdp, temperature=1.0, return_report=True)
    e = np.e
    np.testing.assert_allclose(model.P.toarray()[0], [0, e / (1 + e), 1 / (1 + e)], rtol=1e-14)
    q = 1 - np.log(1 + 1 / e)
    assert rep.state_cost[0] == pytest.approx(q, rel=1e-14)
    assert model.rewards[0] == pytest.approx(-q, rel=1e-14)
    assert rep.exact.all() and rep.inexact.size == 0 and rep.offset == 0.0 and rep.discount is None
    assert model.T.tolist() == [1, 2] and model.rewards[1:].tolist() == [0.0, 0.0]
    # the LMDP's value: log(e^-1 + e^-2), better than either action (it may mix them)
    sol = solve(model)
    assert sol.V[0] == pytest.approx(np.log(np.exp(-1) + np.exp(-2)), rel=1e-12)
    assert decode(sol, mdp).tolist() == [0, 0, 0]


def test_one_state_two_stochastic_actions_on_a_shared_support():
    # 2 actions over the same 2 successors: a square system with a unique solution
    p1, p2 = np.array([0.8, 0.2]), np.array([0.3, 0.7])
    P = [np.array([[0, 0.8, 0.2], [0, 1, 0], [0, 0, 1.0]]), np.array([[0, 0.3, 0.7], [0, 1, 0], [0, 0, 1.0]])]
    mdp = MDP(P, R=[[-1.5, -0.5], [0, 0], [0, 0]], terminal=[False, True, True])
    for tau in (1.0, 0.3):
        model, rep = embed(mdp, temperature=tau, return_report=True)
        logp = np.log(model.P.toarray()[0, 1:])
        q = rep.state_cost[0]
        assert q + tau * kl(p1, logp) == pytest.approx(1.5, abs=1e-13)
        assert q + tau * kl(p2, logp) == pytest.approx(0.5, abs=1e-13)
        assert rep.exact[0] and rep.residual[0] < 1e-13


def test_single_successor_and_dominated_twins():
    # both actions go to terminal 1, costs 1 and 5
    P = [np.array([[0, 1.0], [0, 1]]), np.array([[0, 1.0], [0, 1]])]
    mdp = MDP(P, R=[[-1.0, -5.0], [0, 0]], terminal=[False, True])
    model, rep = embed(mdp, return_report=True)
    assert rep.single_successor.tolist() == [0]
    assert rep.dominated.tolist() == [1, 0] and rep.exact.all()
    assert rep.state_cost[0] == pytest.approx(1.0)  # the cheaper twin's cost; p is the point mass
    model, rep = embed(mdp, prune_dominated=False, return_report=True)
    assert rep.state_cost[0] == pytest.approx(3.0)  # least squares: the mean
    assert rep.inexact.tolist() == [0] and rep.residual[0] == pytest.approx(2.0)


def test_tiny_passive_probabilities_move_into_transition_rewards():
    # a cost gap of 2000 nats: p(2) = e^-2000 underflows; the LMDP keeps it as a transition reward
    P = [np.array([[0, 1, 0], [0, 1, 0], [0, 0, 1.0]]), np.array([[0, 0, 1], [0, 1, 0], [0, 0, 1.0]])]
    mdp = MDP(P, R=[[-1.0, -2001.0], [0, 0], [0, 0]], terminal=[False, True, True])
    model, rep = embed(mdp, temperature=1.0, return_report=True)
    assert rep.rescaled.tolist() == [0] and rep.exact.all()
    assert model.transition_rewards is not None
    logL = model.log_Lambda_data[model.P.indptr[0]:model.P.indptr[1]]
    np.testing.assert_allclose(logL, [-np.log1p(np.exp(-2000.0)), -2000.0], atol=1e-12)
    sol = solve(model)
    assert sol.V[0] == pytest.approx(-1.0, abs=1e-12)
    assert decode(sol, mdp).tolist()[0] == 0


# ---------------------------------------------------------------------------- random MDPs
@given(
    seed=st.integers(0, 2**32 - 1),
    n_free=st.integers(1, 5),
    n_term=st.integers(1, 2),
    A=st.integers(1, 4),
    tau=st.sampled_from([0.5, 1.0, 2.0]),
    twins=st.booleans(),
)
def test_exact_states_satisfy_E1_for_every_action(seed, n_free, n_term, A, tau, twins):
    mdp, P, R = random_mdp(seed, n_free, n_term, A, twins=twins)
    model, rep = embed(mdp, temperature=tau, return_report=True)
    assert isinstance(rep, EmbeddingReport)
    logL = log_passive(model)
    for s in range(n_free):
        logp = logL[s]
        assert np.all(np.isfinite(logp[P[:, s].max(axis=0) > 0]))  # the row covers every action's support
        assert logsumexp(logp) == pytest.approx(0.0, abs=1e-12)
        q = rep.state_cost[s]
        l = -R[s]
        gaps = np.array([q + tau * kl(P[a, s], logp) - l[a] for a in range(A)])
        tol = 1e-9 * (1 + np.abs(l).max())
        # a dominated action (a cheaper twin with the same transition) is charged its twin's cost
        twin_cost = np.array([min(l[b] for b in range(A) if np.allclose(P[b, s], P[a, s], atol=1e-13)) for a in range(A)])
        kept = twin_cost == l
        assert abs(np.max(np.abs(gaps[kept])) - rep.residual[s]) <= 1e-9 * (1 + np.abs(l).max())
        if rep.exact[s]:
            assert np.all(np.abs(gaps[kept]) <= tol)
            np.testing.assert_allclose(q + tau * np.array([kl(P[a, s], logp) for a in range(A)])[~kept],
                                       twin_cost[~kept], atol=tol)
        # a least-squares fit: no worse than the independent reference's
        on = np.isfinite(logp)
        D = P[kept][:, s][:, on]
        c_ref, b = reference_fit(D, l[kept], tau)
        c = logp[on] - q / tau
        assert np.linalg.norm(D @ c + b) <= np.linalg.norm(D @ c_ref + b) + 1e-8 * (1 + np.abs(b).max())


@given(seed=st.integers(0, 2**32 - 1), n_free=st.integers(1, 4), A=st.integers(2, 4))
def test_generic_states_with_few_actions_are_exact(seed, n_free, A):
    # A <= K independent actions on a common support of 5 successors: always exactly embeddable
    rng = np.random.default_rng(seed)
    S = n_free + 5
    P = np.zeros((A, S, S))
    for a in range(A):
        P[a, :n_free, n_free:] = rng.dirichlet(np.ones(5), size=n_free)
    P[:, np.arange(n_free, S), np.arange(n_free, S)] = 1.0
    R = np.zeros((S, A))
    R[:n_free] = -rng.random((n_free, A)) * 3
    mdp = MDP(list(P), R, np.arange(S) >= n_free, discount=0.9)
    _, rep = embed(mdp, return_report=True)
    assert rep.inexact.size == 0 and rep.max_residual < 1e-10


@given(seed=st.integers(0, 2**32 - 1), shift=st.floats(-50, 50))
def test_a_cost_offset_moves_q_and_not_p(seed, shift):
    mdp, P, R = random_mdp(seed, 4, 1, 3, max_support=3)
    R2 = R.copy()
    R2[:4] += shift
    mdp2 = MDP(list(P), R2, mdp.terminal, discount=0.9)
    m1, r1 = embed(mdp, temperature=1.0, return_report=True)
    m2, r2 = embed(mdp2, temperature=1.0, return_report=True)
    np.testing.assert_allclose(log_passive(m2), log_passive(m1), atol=1e-9 * (1 + abs(shift)))
    np.testing.assert_allclose(r2.state_cost[:4], r1.state_cost[:4] - shift, atol=1e-9 * (1 + abs(shift)))


@given(seed=st.integers(0, 2**32 - 1), tau=st.sampled_from([0.5, 1.0]))
def test_offset_changes_values_by_a_constant_only(seed, tau):
    # zero rewards: the embedded state rewards are >= 0, so the discounted LMDP is shifted
    mdp, P, R = random_mdp(seed, 4, 1, 3, reward_scale=0.0, discount=0.8)
    model, rep = embed(mdp, temperature=tau, return_report=True)
    sol = solve(model, discount=rep.discount)
    unshifted = -np.asarray(rep.state_cost)
    ref = soft_value_iteration(log_passive(model), unshifted, mdp.terminal, tau, 0.8)
    np.testing.assert_allclose(rep.value(sol), ref, atol=1e-8)
    if rep.offset != 0.0:
        np.testing.assert_allclose(sol.V - ref, rep.offset / (1 - 0.8), atol=1e-8)


@given(seed=st.integers(0, 2**32 - 1), A=st.integers(1, 4))
def test_kl_and_greedy_rules_agree_where_exact(seed, A):
    mdp, P, R = random_mdp(seed, 5, 1, A, max_support=5)
    model, rep = embed(mdp, temperature=1.0, return_report=True)
    sol = solve(model, discount=rep.discount)
    a_kl, a_gr = decode(sol, mdp, check=False), decode(sol, mdp, rule="greedy", check=False)
    V = np.asarray(sol.V)
    Q = mdp.R + 0.9 * (mdp.P_stack @ V).reshape(mdp.n_states, A)
    ex = rep.exact & ~mdp.terminal
    # same action, or an exact tie in the MDP action value
    idx = np.flatnonzero(ex)
    assert np.allclose(Q[idx, a_kl[idx]], Q[idx, a_gr[idx]], atol=1e-9 * (1 + np.abs(Q).max()))
    assert a_kl[mdp.terminal].tolist() == [0] * int(mdp.terminal.sum())


# ---------------------------------------------------------------------------- grids and decoding
GRID = """\
X...#...
.##.#.O.
....#...
.O......
...##..$
"""


@pytest.mark.parametrize("discount", [0.95, 1.0])
def test_decode_is_optimal_on_a_deterministic_grid(discount):
    g = GridWorld.from_text(GRID)
    mdp = g.to_mdp(discount=discount)
    # tau = 0.1: the KL rebate tau * log 5 per step stays below the step cost (see embed, notes)
    model, rep = embed(mdp, temperature=0.1, return_report=True)
    assert rep.inexact.size == 0
    sol = solve(model, discount=rep.discount)
    opt = value_iteration(mdp).V
    for rule in ("kl", "greedy"):
        pol = decode(sol, mdp, rule=rule)
        np.testing.assert_allclose(evaluate_policy(mdp, pol), opt, atol=1e-9)
    assert rep.value(sol)[g.start] >= opt[g.start] - 1e-9  # the LMDP relaxes the MDP


def test_slippery_grid_embeds_exactly():
    mdp = GridWorld.from_text(GRID).to_mdp(slip=0.2, discount=0.95)
    _, rep = embed(mdp, return_report=True)
    assert rep.inexact.size == 0 and rep.single_successor.size == 0
    assert rep.support_size.max() == 5


def test_gymnasium_frozenlake_embeds_and_decodes():
    gym = pytest.importorskip("gymnasium")
    from lmdp.interop import from_gymnasium

    mdp = from_gymnasium(gym.make("FrozenLake-v1"), discount=0.99)
    model, rep = embed(mdp, temperature=0.05, return_report=True)
    assert rep.inexact.size == 0 and rep.offset < 0
    sol = solve(model, discount=rep.discount)
    V = evaluate_policy(mdp, decode(sol, mdp, start=0))
    assert 0.5 < V[0] <= value_iteration(mdp).V[0] + 1e-12


# ---------------------------------------------------------------------------- the temperature
def frozenlake(discount, **kw):
    gym = pytest.importorskip("gymnasium")
    from lmdp.interop import from_gymnasium, start_distribution

    env = gym.make("FrozenLake-v1", **kw)
    return from_gymnasium(env, discount=discount), start_distribution(env)


@pytest.mark.parametrize("kw, optimum", [({}, "0.1805"), ({"map_name": "8x8"}, "0.04825")])
def test_frozenlake_at_temperature_1_warns(kw, optimum):
    # the trap: tau = 1 prices a nat of control at the goal's reward; the policy never arrives
    mdp, d0 = frozenlake(0.95, **kw)
    sol = solve(embed(mdp, temperature=1.0), discount=0.95)
    with pytest.warns(EmbeddingWarning, match=rf"worth -?\S+ at the start states against the MDP's optimum {optimum} "
                                               r".*100\.0% of \|optimum\|.*smaller temperature"):
        pol = decode(sol, mdp, start=d0)
    assert abs(evaluate_policy(mdp, pol)[0]) < 1e-12
    with pytest.warns(EmbeddingWarning, match="temperature 1 is a loose relaxation"):
        decode(sol, mdp)  # the default start: every non-terminal state
    with pytest.warns(EmbeddingWarning):
        decode(sol, mdp, rule="greedy", start=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        decode(sol, mdp, check=False)


@pytest.mark.parametrize("discount, rel", [(0.95, 1e-9), (0.99, 0.03)])
def test_frozenlake_default_temperature_decodes_near_the_optimum(discount, rel):
    mdp, d0 = frozenlake(discount)
    opt = value_iteration(mdp, tol=1e-12).V[0]
    model, rep = embed(mdp, start=d0, return_report=True)
    assert rep.search and rep.temperature in [t for t, _ in rep.search]
    assert rep.search[0][0] == pytest.approx(np.ptp(mdp.R[mdp.N]))  # the first rung: the reward range, 1/3
    assert rep.temperature < 0.2
    assert rep.optimal_value == pytest.approx(opt, rel=1e-8)
    sol = solve(model, discount=rep.discount)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pol = decode(sol, mdp, start=d0)
    V0 = evaluate_policy(mdp, pol)[0]
    assert V0 == pytest.approx(rep.decoded_value, rel=1e-12)
    assert opt * (1 - rel) <= V0 <= opt + 1e-12
    if discount == 0.95:
        assert V0 == pytest.approx(0.1805, abs=5e-5)


def test_a_decoded_policy_within_the_tolerance_does_not_warn():
    # FrozenLake 8x8, gamma 0.95: the best temperature found decodes 2.3 % below the optimum
    mdp, d0 = frozenlake(0.95, map_name="8x8")
    model, rep = embed(mdp, start=0, return_report=True)
    assert 0 < rep.optimal_value - rep.decoded_value <= DECODE_RTOL * rep.optimal_value
    assert len(rep.search) == 2 * 6 + 1 + 2 * 3  # no rung optimal: the ladder and three refinements
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        decode(solve(model, discount=0.95), mdp, start=0)


@pytest.mark.parametrize("discount", [0.95, 1.0])
def test_no_warning_where_the_embedding_is_fine(discount):
    mdp = GridWorld.from_text(GRID).to_mdp(discount=discount)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for tau in (0.1, "auto"):
            model, rep = embed(mdp, temperature=tau, return_report=True)
            pol = decode(solve(model, discount=rep.discount), mdp)
            np.testing.assert_allclose(evaluate_policy(mdp, pol), value_iteration(mdp).V, atol=1e-9)
    # the default stopped at the first rung whose policy is optimal
    assert rep.decoded_value == rep.optimal_value
    assert np.isfinite(rep.search[-1][1]) and rep.temperature == rep.search[-1][0]


def test_cliffwalking_default_temperature_is_optimal_and_silent():
    gym = pytest.importorskip("gymnasium")
    from lmdp.interop import from_gymnasium

    mdp = from_gymnasium(gym.make("CliffWalking-v1"), discount=0.99)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model, rep = embed(mdp, return_report=True)
        pol = decode(solve(model, discount=0.99), mdp)
    np.testing.assert_allclose(evaluate_policy(mdp, pol), value_iteration(mdp, tol=1e-12).V, atol=1e-8)
    # tau = 1 decodes a policy that walks off the cliff from the start: -100 against -12.25
    sol = solve(embed(mdp, temperature=1.0), discount=0.99)
    with pytest.warns(EmbeddingWarning, match=r"worth -100 at the start states against the MDP's optimum -12\.25"):
        decode(sol, mdp, start=36)


def test_auto_skips_unbounded_temperatures():
    # undiscounted paper grid: tau >= 1 / log 5 makes the first-exit LMDP unbounded; smaller ones work
    g = GridWorld.named("paper")
    mdp = g.to_mdp()
    model, rep = embed(mdp, start=g.start, return_report=True)
    taus = np.array([t for t, _ in rep.search])
    vals = np.array([v for _, v in rep.search])
    assert np.isnan(vals[taus > 1 / np.log(5)]).all() and rep.temperature < 1 / np.log(5)
    assert np.all(np.diff(taus) < 0)  # largest first
    assert rep.discount is None and rep.decoded_value == rep.optimal_value == value_iteration(mdp).V[g.start]
    with pytest.raises(ValueError, match="unbounded first-exit LMDP"):
        embed(mdp, temperature=1.0)


def test_slippery_paper_grid_warns_at_every_temperature():
    # no temperature decodes the slippery grid well (the LMDP can avoid the holes no action avoids)
    g = GridWorld.named("paper")
    mdp = g.to_mdp(slip=0.1, discount=0.95)
    model, rep = embed(mdp, start=g.start, return_report=True)
    assert rep.decoded_value < rep.optimal_value * (1 + DECODE_RTOL)  # values are negative
    assert max(v for _, v in rep.search) == rep.decoded_value
    with pytest.warns(EmbeddingWarning, match="if it chose this one, no temperature tried decodes better"):
        decode(solve(model, discount=0.95), mdp, start=g.start)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_auto_temperature_scales_with_the_rewards(seed):
    # R -> c R with tau -> c tau is the same embedding scaled by c: the same search, the same policy
    mdp, P, R = random_mdp(seed, 5, 1, 3, max_support=3)
    mdp2 = MDP(list(P), 10.0 * R, mdp.terminal, discount=0.9)
    m1, r1 = embed(mdp, return_report=True)
    m2, r2 = embed(mdp2, return_report=True)
    assert r2.temperature == pytest.approx(10.0 * r1.temperature, rel=1e-12)
    assert len(r2.search) == len(r1.search)
    assert r2.decoded_value == pytest.approx(10.0 * r1.decoded_value, rel=1e-9)
    assert r2.optimal_value == pytest.approx(10.0 * r1.optimal_value, rel=1e-9)
    p1 = decode(solve(m1, discount=0.9), mdp, check=False)  # (seed 0 decodes 77 % short at every temperature)
    p2 = decode(solve(m2, discount=0.9), mdp2, check=False)
    np.testing.assert_allclose(evaluate_policy(mdp2, p2), evaluate_policy(mdp2, p1), atol=1e-9)


def test_start_weights():
    mdp, _, _ = random_mdp(3, 4, 1, 2)
    a = embed(mdp, start=2, return_report=True)[1]
    b = embed(mdp, start=[2, 2], return_report=True)[1]
    c = embed(mdp, start=np.eye(5)[2], return_report=True)[1]
    assert a.temperature == b.temperature == c.temperature and a.decoded_value == b.decoded_value == c.decoded_value
    V = evaluate_policy(mdp, decode(solve(embed(mdp, start=2), discount=0.9), mdp, start=2))
    assert V[2] == pytest.approx(a.decoded_value, rel=1e-12)
    for bad in (-1, 5, [], [0.5], np.zeros(5), -np.eye(5)[0], True, "0", np.ones((5, 1))):
        with pytest.raises(ValueError, match="start"):
            embed(mdp, start=bad)
        with pytest.raises(ValueError, match="start"):
            decode(solve(embed(mdp, temperature=1.0), discount=0.9), mdp, start=bad)
    with pytest.raises(ValueError, match="start"):
        embed(mdp, temperature=1.0, start=7)  # checked even where unused


def test_embedding_warning_is_exported():
    import lmdp

    assert lmdp.EmbeddingWarning is EmbeddingWarning and issubclass(EmbeddingWarning, UserWarning)
    assert "EmbeddingWarning" in lmdp.__all__


# ---------------------------------------------------------------------------- evaluate_policy
def test_evaluate_policy_matches_policy_iteration():
    mdp = GridWorld.from_text(GRID).to_mdp(slip=0.2)
    res = policy_iteration(mdp)
    np.testing.assert_allclose(evaluate_policy(mdp, res.policy), res.V, atol=1e-9)
    mdp = GridWorld.from_text(GRID).to_mdp(slip=0.2, discount=0.9)
    res = value_iteration(mdp, tol=1e-12)
    np.testing.assert_allclose(evaluate_policy(mdp, res.policy), res.V, atol=1e-9)


def test_evaluate_policy_never_ending_classes():
    # 0 -> 1 -> 0 cycle (action 0), 2 -> terminal 3; action 1 goes to the terminal from anywhere
    def cyc(r):
        P0 = np.array([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 1.0]])
        P1 = np.array([[0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 1.0]])
        R = np.array([[r[0], -1], [r[1], -1], [-1, -1], [0, 0.0]])
        return MDP([P0, P1], R, [False, False, False, True])

    assert evaluate_policy(cyc([0.0, 0.0]), [0, 0, 0, 0]).tolist() == [0.0, 0.0, -1.0, 0.0]
    assert evaluate_policy(cyc([-1.0, 0.0]), [0, 0, 0, 0])[:2].tolist() == [-np.inf, -np.inf]
    V = evaluate_policy(cyc([1.0, -1.0]), [0, 0, 0, 0])  # average reward 0: the total is undefined
    assert np.isnan(V[:2]).all() and V[2] == -1.0
    # +2 / -1: average +1/2 per step (a model the MDP accepts only with a way out)
    assert evaluate_policy(cyc([2.0, -1.0]), [0, 0, 0, 0])[:2].tolist() == [np.inf, np.inf]
    # a transient state that may fall into a zero-reward loop or end
    P0 = np.array([[0, 0.5, 0.5], [0, 1, 0], [0, 0, 1.0]])
    P1 = np.array([[0, 0, 1.0], [0, 0, 1], [0, 0, 1]])
    mdp = MDP([P0, P1], [[-2.0, -5.0], [0.0, -1.0], [0.0, 0.0]], [False, False, True])
    np.testing.assert_allclose(evaluate_policy(mdp, [0, 0, 0]), [-2.0, 0.0, 0.0])


# ---------------------------------------------------------------------------- errors
def small_mdp(discount=0.9):
    P = [np.array([[0, 1, 0], [0, 1, 0], [0, 0, 1.0]]), np.array([[0, 0, 1], [0, 1, 0], [0, 0, 1.0]])]
    return MDP(P, R=[[-1.0, -2.0], [0, 0], [0, 0]], terminal=[False, True, True], discount=discount)


@pytest.mark.parametrize("bad", [None, "mdp", np.eye(2), small_mdp(1.0).P])
def test_embed_rejects_non_mdps(bad):
    with pytest.raises(TypeError, match="embed needs an lmdp.MDP"):
        embed(bad)


@pytest.mark.parametrize("tau", [0, -1, np.nan, np.inf, "warm", "AUTO", True, None])
def test_embed_rejects_bad_temperatures(tau):
    wrong_type = tau is None or isinstance(tau, bool)  # a bool or None is not a number: TypeError
    with pytest.raises(TypeError if wrong_type else ValueError, match="temperature"):
        embed(small_mdp(), temperature=tau)


@pytest.mark.parametrize("tol", [0, -1e-9, np.inf])
def test_embed_rejects_bad_tolerances(tol):
    with pytest.raises(ValueError, match="tol"):
        embed(small_mdp(), tol=tol)


def test_undiscounted_embedding_with_rebates_is_rejected():
    # free steps, reward only at the goal (as FrozenLake), undiscounted: the passive walk earns
    # tau * KL(p_a || p) = log 3 per step forever, so the first-exit LMDP is unbounded
    g = GridWorld.from_text("X...$", step_reward=0.0)
    with pytest.raises(ValueError, match="unbounded first-exit LMDP.*discount < 1"):
        embed(g.to_mdp(), temperature=1.0)
    # at every temperature: the default search says so
    with pytest.raises(ValueError, match=r"unbounded first-exit LMDP.*discount < 1.*temperature='auto' tried 13 temperatures"):
        embed(g.to_mdp())
    model, rep = embed(g.to_mdp(discount=0.9), return_report=True)
    assert rep.offset < 0 and rep.discount == 0.9 and model.rewards[model.N].max() < 0


def test_decode_errors():
    mdp = small_mdp()
    model = embed(mdp)
    sol = solve(model, discount=0.9)
    with pytest.raises(TypeError, match="decode needs an lmdp.MDP"):
        decode(sol, "mdp")
    with pytest.raises(TypeError, match="must be an lmdp.Solution"):
        decode(model, mdp)
    with pytest.raises(ValueError, match="unknown rule"):
        decode(sol, mdp, rule="nearest")
    with pytest.raises(ValueError, match="the first-exit problem: use lmdp.solve\\(model, discount=0.9\\)"):
        decode(solve(model), mdp)
    with pytest.raises(ValueError, match="solved discount 0.5"):
        decode(solve(model, discount=0.5), mdp)
    with pytest.raises(ValueError, match="the MDP is undiscounted"):
        decode(sol, small_mdp(1.0))
    other = solve(GridWorld.named("tiny").to_lmdp())
    with pytest.raises(ValueError, match="9 states but the MDP has 3"):
        decode(other, small_mdp(1.0))


def test_evaluate_policy_errors():
    mdp = small_mdp()
    with pytest.raises(ValueError, match="3 integer action indices"):
        evaluate_policy(mdp, [0, 1])
    with pytest.raises(ValueError, match="integer"):
        evaluate_policy(mdp, [0.5, 0, 0])
    with pytest.raises(ValueError, match="outside \\[0, 2\\) in states 0"):
        evaluate_policy(mdp, [2, 0, 0])
    with pytest.raises(TypeError, match="evaluate_policy needs an lmdp.MDP"):
        evaluate_policy(sp.eye(3), [0, 0, 0])


def test_embed_evaluate_policy_is_a_deprecated_alias():
    import importlib

    module = importlib.import_module("lmdp.embed")  # lmdp.embed is the function
    with pytest.warns(DeprecationWarning, match="lmdp.planning.evaluate_policy"):
        alias = module.evaluate_policy
    assert alias is evaluate_policy
    with pytest.warns(DeprecationWarning):
        from lmdp.embed import evaluate_policy as again  # noqa: F401
    with pytest.raises(AttributeError):
        module.no_such_name  # noqa: B018


def test_report_repr_and_decode_on_terminals():
    mdp = GridWorld.named("tiny").to_mdp(slip=0.1, discount=0.9)
    model, rep = embed(mdp, return_report=True)
    assert repr(rep).startswith("EmbeddingReport(states=9, inexact=0/7")
    assert f"temperature={rep.temperature:.4g} (auto: {len(rep.search)} tried" in repr(rep)
    assert "auto" not in repr(embed(mdp, temperature=0.5, return_report=True)[1])
    pol = decode(solve(model, discount=0.9), mdp, check=False)
    assert pol.dtype == np.int64 and pol[mdp.terminal].tolist() == [0, 0]
