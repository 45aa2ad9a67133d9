"""Z-learning (essay 3.2.6-3.2.7): the update rules, convergence to the exact z, the greedy
(importance-sampled) variant, reproducibility, error paths. The comparison with Q-learning is
tests/experiments/test_z_vs_q.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp

import lmdp
from lmdp.learning.zlearning import (
    LearningCurve,
    error_scales,
    log_z_update,
    z_learning,
    z_update,
)

CHAIN_P = np.array([[0.5, 0.5, 0.0], [0.25, 0.25, 0.5], [0.0, 0.0, 1.0]])
CHAIN_R = [-0.5, -0.2, 1.0]
CHAIN_T = [False, False, True]


@pytest.fixture(scope="module")
def chain():
    m = lmdp.LMDP(CHAIN_P, CHAIN_R, CHAIN_T)
    return m, lmdp.solve(m)


@pytest.fixture(scope="module")
def paper():
    g = lmdp.GridWorld.named("paper")
    return g, lmdp.solve(g.to_lmdp())


# ---------------------------------------------------------------------------- update rules
def test_z_update_hand_computed():
    # (1 - 0.25) 0.5 + 0.25 e^-1 0.8
    assert z_update(0.5, -1.0, 0.8, 0.25) == pytest.approx(0.375 + 0.2 * math.exp(-1.0), rel=1e-15)
    assert z_update(0.5, -1.0, 0.8, 0.25) == pytest.approx(0.4485758882342885, rel=1e-14)
    # temperature 2 and weight 1.5: 0.375 + 0.25 e^-0.5 0.8 1.5
    assert z_update(0.5, -1.0, 0.8, 0.25, 2.0, 1.5) == pytest.approx(0.5569592, rel=1e-7)
    # alpha = 1 forgets z_i; a hole (z_j = 0) only shrinks z_i
    assert z_update(7.0, 0.0, 0.3, 1.0) == pytest.approx(0.3)
    assert z_update(0.8, -1.0, 0.0, 0.25) == pytest.approx(0.6)
    assert z_update(0.8, -math.inf, 5.0, 0.5) == pytest.approx(0.4)


@pytest.mark.parametrize("z_i, r_i, z_j, alpha, T, w", [
    (0.5, -1.0, 0.8, 0.25, 1.0, 1.0),
    (0.5, -1.0, 0.8, 0.25, 2.0, 1.5),
    (1e-3, 2.0, 3.0, 0.9, 0.5, 0.2),
    (2.0, -0.1, 1e-5, 0.01, 1.0, 7.0),
    (0.8, -1.0, 0.0, 0.25, 1.0, 1.0),
    (0.0, -1.0, 0.4, 0.3, 1.0, 1.0),
    (4.0, 0.3, 0.4, 1.0, 1.0, 1.0),
])
def test_log_z_update_is_log_of_z_update(z_i, r_i, z_j, alpha, T, w):
    with np.errstate(divide="ignore"):
        u_i, u_j, lw = np.log(z_i), np.log(z_j), np.log(w)
    want = z_update(z_i, r_i, z_j, alpha, T, w)
    got = log_z_update(u_i, r_i, u_j, alpha, T, lw)
    assert math.exp(got) == pytest.approx(want, rel=1e-13)


def test_log_z_update_does_not_underflow():
    assert log_z_update(-math.inf, -1.0, -math.inf, 0.5, 1.0, 0.0) == -math.inf
    # z ~ e^-2000 is 0 in floats, the log form is exact: log(0.5 e^-2000 + 0.5 e^-1 e^-2000)
    got = log_z_update(-2000.0, -1.0, -2000.0, 0.5, 1.0, 0.0)
    assert got == pytest.approx(-2000.0 + math.log(0.5 * (1 + math.exp(-1.0))), abs=1e-12)
    assert z_update(math.exp(-2000.0), -1.0, math.exp(-2000.0), 0.5) == 0.0


# ---------------------------------------------------------------------------- convergence
def test_passive_converges_to_exact_z_on_a_chain(chain):
    m, sol = chain
    res = z_learning(m, samples=500_000, rng=0, eval_every=10_000)
    # measured: max relative error of z 0.15 % - 1.8 % over seeds 0-7 (c = 100); 3 % stated
    assert np.max(np.abs(res.z / sol.z - 1.0)) < 0.03
    assert res.final_error < 0.03
    assert res.samples == 500_000 and res.visits.sum() == 500_000
    assert res.eval_samples[0] == 0 and res.eval_samples[-1] == 500_000
    assert res.error[0] == pytest.approx(0.45467, abs=1e-5)  # V = 0 at first: |0 - V*(1)| / V*(2)


def test_greedy_converges_to_exact_z_on_a_chain(chain):
    m, sol = chain
    res = z_learning(m, samples=20_000, sampling="greedy", c=1000, rng=0)
    # the importance-weighted target is the exact backup: noise-free, converges to round-off
    np.testing.assert_allclose(res.z, sol.z, rtol=1e-8)


@pytest.mark.parametrize("sampling, rtol", [("passive", 0.03), ("greedy", 1e-8)])
def test_transition_rewards_and_temperature(sampling, rtol):
    R = sp.csr_matrix(np.array([[0.3, -0.4, 0.0], [0.2, 0.0, -0.1], [0.0, 0.0, 0.0]]))
    m = lmdp.LMDP(CHAIN_P, CHAIN_R, CHAIN_T, transition_rewards=R, temperature=0.7)
    sol = lmdp.solve(m)
    res = z_learning(m, samples=500_000, sampling=sampling, c=1000 if sampling == "greedy" else 100, rng=0)
    np.testing.assert_allclose(res.z, sol.z, rtol=rtol)
    np.testing.assert_allclose(res.V, 0.7 * np.log(res.z), rtol=1e-12)


def test_terminal_z_fixed_at_q_T(paper):
    g, sol = paper
    m = g.to_lmdp()
    res = z_learning(g, samples=5_000, rng=0, exact=sol)
    np.testing.assert_array_equal(res.log_z[m.T], m.rewards[m.T])  # temperature 1
    assert np.all(res.z[g.holes] == 0.0) and res.z[g.goals[0]] == pytest.approx(math.exp(10.0))


def test_passive_on_paper_reaches_five_percent(paper):
    g, sol = paper
    res = z_learning(g, samples=300_000, restart="random", rng=0, exact=sol)
    # measured: 5 % after 100k-120k samples over seeds 0-5; 1 % after 565k (seed 0)
    assert res.final_error < 0.05
    assert res.samples_to(0.05) <= 200_000


def test_passive_from_the_start_alone_does_not_learn_paper(paper):
    # the passive walk from X dies in a hole after ~44 steps and never reaches the goal's corner:
    # a documented limitation (z(X) = e^-73.6 is a rare-event expectation under P)
    g, sol = paper
    res = z_learning(g, samples=100_000, rng=0, exact=sol)
    assert res.start_error[-1] > 0.2


def test_greedy_is_faster_than_passive_on_paper(paper):
    g, sol = paper
    for seed in (0, 1):
        p = z_learning(g, samples=300_000, restart="random", rng=seed, exact=sol)
        q = z_learning(g, samples=300_000, restart="random", sampling="greedy", c=1000, rng=seed, exact=sol)
        # measured: 5 % after 15k-20k (greedy) against 100k-120k (passive)
        assert q.samples_to(0.05) * 4 < p.samples_to(0.05)
        assert q.samples_to(0.01) is not None and q.final_error < 1e-6


def test_greedy_from_the_start_learns_the_start_value(paper):
    g, sol = paper
    p = z_learning(g, samples=60_000, rng=0, exact=sol)
    q = z_learning(g, samples=60_000, sampling="greedy", c=1000, rng=0, exact=sol)
    assert q.samples_to(0.01, which="start") <= 30_000  # measured 10k-11k, seeds 0-5
    assert q.start_error[-1] < 0.01
    assert p.start_error[-1] > 0.2


# ---------------------------------------------------------------------------- bookkeeping
def test_same_seed_same_run(paper):
    g, sol = paper
    for sampling in ("passive", "greedy"):
        a = z_learning(g, samples=20_000, sampling=sampling, rng=3, exact=sol)
        b = z_learning(g, samples=20_000, sampling=sampling, rng=3, exact=sol)
        c = z_learning(g, samples=20_000, sampling=sampling, rng=4, exact=sol)
        np.testing.assert_array_equal(a.log_z, b.log_z)
        np.testing.assert_array_equal(a.error, b.error)
        np.testing.assert_array_equal(a.visits, b.visits)
        assert not np.array_equal(a.log_z, c.log_z)


def test_exact_may_be_a_solution_an_array_or_omitted(chain):
    m, sol = chain
    a = z_learning(m, samples=2_000, rng=1, eval_every=100)
    b = z_learning(m, samples=2_000, rng=1, eval_every=100, exact=sol)
    c = z_learning(m, samples=2_000, rng=1, eval_every=100, exact=np.asarray(sol.V))
    np.testing.assert_array_equal(a.error, b.error)
    np.testing.assert_array_equal(a.error, c.error)
    assert np.isnan(a.start_error).all()  # no start state on a bare LMDP: random restarts
    assert a.params["restart"] == "random"
    d = z_learning(m, samples=2_000, rng=1, eval_every=100, start=0)
    expected = abs(d.V[0] - sol.V[0]) / abs(sol.V[0])
    assert d.start_error[-1] == pytest.approx(expected)


def test_error_curve_matches_its_definition(paper):
    g, sol = paper
    res = z_learning(g, samples=7_500, eval_every=1_000, rng=0, exact=sol)
    np.testing.assert_array_equal(res.eval_samples, [0, 1000, 2000, 3000, 4000, 5000, 6000, 7000, 7500])
    fin = np.isfinite(sol.V)
    want = np.max(np.abs(res.V[fin] - sol.V[fin])) / np.max(np.abs(sol.V[fin]))
    assert res.error[-1] == pytest.approx(want, rel=1e-12)
    assert res.start_error[-1] == pytest.approx(abs(res.V[g.start] - sol.V[g.start]) / abs(sol.V[g.start]))


def test_samples_to():
    c = LearningCurve("x", np.array([0, 10, 20, 30, 40]), np.array([1.0, 0.005, 0.02, 0.008, 0.001]),
                      np.array([1.0, 0.5, 0.2, 0.1, 0.05]), 0.0)
    assert c.samples_to(0.01) == 10
    assert c.samples_to(0.01, sustained=True) == 30
    assert c.samples_to(0.0001) is None
    assert c.samples_to(0.06, which="start") == 40
    assert c.samples_to(0.01, which="start") is None
    with pytest.raises(ValueError, match="which"):
        c.samples_to(0.01, which="min")


def test_error_scales():
    finite, norm, start_norm = error_scales(np.array([-4.0, -np.inf, 0.0, 2.0]), start=2)
    assert finite.tolist() == [0, 2, 3] and norm == 4.0 and start_norm == 1.0  # V(start) = 0: divided by 1
    assert error_scales(np.array([0.0, -np.inf]))[1:] == (1.0, 1.0)


# ---------------------------------------------------------------------------- errors
@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.5, "c/k", "fast", None, True, float("nan")])
def test_bad_alpha(chain, alpha):
    with pytest.raises(ValueError, match="alpha|schedule"):
        z_learning(chain[0], samples=10, alpha=alpha)


@pytest.mark.parametrize("c", [0, -1.0, float("inf"), "a"])
def test_bad_c(chain, c):
    with pytest.raises(ValueError, match="c must"):
        z_learning(chain[0], samples=10, c=c)


def test_bad_sampling_restart_and_counts(chain, paper):
    m = chain[0]
    with pytest.raises(ValueError, match="sampling"):
        z_learning(m, samples=10, sampling="active")
    with pytest.raises(ValueError, match="restart"):
        z_learning(m, samples=10, restart="anywhere")
    with pytest.raises(ValueError, match="start state"):
        z_learning(m, samples=10, restart="start")
    for bad, error in ((0, ValueError), (-5, ValueError), (2.5, TypeError), (True, TypeError)):
        with pytest.raises(error, match="samples"):
            z_learning(m, samples=bad)
    with pytest.raises(ValueError, match="eval_every"):
        z_learning(m, samples=10, eval_every=0)
    with pytest.raises(ValueError, match="terminal"):
        z_learning(m, samples=10, start=2)
    with pytest.raises(ValueError, match="out of range"):
        z_learning(m, samples=10, start=3)
    with pytest.raises(ValueError, match="z0"):
        z_learning(m, samples=10, z0=0.0)
    with pytest.raises(ValueError, match="exact"):
        z_learning(m, samples=10, exact=np.zeros(5))
    with pytest.raises(TypeError, match="LMDP"):
        z_learning("paper", samples=10)


@pytest.mark.parametrize("sampling", ["passive", "greedy"])
def test_a_progress_callback_changes_nothing(sampling):
    from lmdp.domains import GridWorld
    from lmdp.learning import z_learning

    calls = []
    g = GridWorld.named("paper")
    a = z_learning(g, samples=5_000, sampling=sampling, rng=4, eval_every=700)
    b = z_learning(g, samples=5_000, sampling=sampling, rng=4, eval_every=700, callback=calls.append)
    np.testing.assert_array_equal(a.log_z, b.log_z)
    np.testing.assert_array_equal(a.error, b.error)
    np.testing.assert_array_equal(a.eval_samples, b.eval_samples)
    assert a.episodes == b.episodes and len(calls) == 100
    assert calls[-1] == lmdp.Progress("z_learning", 5_000, 5_000)
    old = []
    with pytest.warns(DeprecationWarning, match="two arguments is deprecated"):
        z_learning(g, samples=5_000, sampling=sampling, rng=4, eval_every=700, callback=lambda d, t: old.append((d, t)))
    assert old == [(p.done, p.total) for p in calls]


def test_a_callback_that_returns_true_stops_the_run(paper):
    g, sol = paper
    full = z_learning(g, samples=10_000, rng=2, exact=sol, eval_every=1_000)
    res = z_learning(g, samples=10_000, rng=2, exact=sol, eval_every=1_000, callback=lambda p: p.done >= 3_000)
    assert res.samples == 3_000 and res.visits.sum() == 3_000
    np.testing.assert_array_equal(res.eval_samples, [0, 1000, 2000, 3000])
    np.testing.assert_array_equal(res.error, full.error[:4])
    # a stop between measurements measures where it stopped
    res = z_learning(g, samples=10_000, rng=2, exact=sol, eval_every=1_000, callback=lambda p: p.done >= 2_500)
    assert res.eval_samples.tolist() == [0, 1000, 2000, 2500] and res.samples == 2_500


def test_rng_and_its_deprecated_name(paper):
    g, sol = paper
    a = z_learning(g, samples=2_000, rng=9, exact=sol)
    with pytest.warns(DeprecationWarning, match="z_learning: seed= is deprecated, use rng="):
        b = z_learning(g, samples=2_000, seed=9, exact=sol)
    np.testing.assert_array_equal(a.log_z, b.log_z)
    assert b.params["seed"] == 9
    gen_a = z_learning(g, samples=2_000, rng=np.random.default_rng(9), exact=sol)
    gen_b = z_learning(g, samples=2_000, rng=np.random.default_rng(9), exact=sol)
    np.testing.assert_array_equal(gen_a.log_z, gen_b.log_z)
    with pytest.raises(TypeError, match="rng must be"):
        z_learning(g, samples=10, rng=1.5)
