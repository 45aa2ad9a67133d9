"""Z-learning against Q-learning on one map (lmdp.experiments.z_vs_q): curves, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

import lmdp
from lmdp.experiments.z_vs_q import compare_with_q_learning


@pytest.fixture(scope="module")
def paper():
    return lmdp.GridWorld.named("paper")


def errors(cmp):
    return {k: c.error for k, c in cmp.curves.items()}


def same(a, b) -> bool:
    return all(np.array_equal(a.curves[k].error, b.curves[k].error) for k in a.curves)


def test_compare_with_q_learning_smoke(paper):
    cmp = compare_with_q_learning(paper, budget=20_000, rng=0, eval_every=2_000)
    assert set(cmp.curves) == {"z_passive", "z_greedy", "q_learning"}
    for curve in cmp.curves.values():
        assert curve.samples[0] == 0 and np.all(np.diff(curve.samples) > 0)
        assert curve.samples[-1] >= 20_000
        assert curve.error.shape == curve.samples.shape
    assert cmp.curves["z_passive"].samples[-1] == 20_000  # Q-learning may overshoot by one chunk
    assert cmp.curves["q_learning"].error[0] > cmp.curves["q_learning"].error[-1]
    again = compare_with_q_learning(paper, budget=20_000, rng=0, eval_every=2_000)
    assert same(cmp, again)
    assert "q_learning" in cmp.summary()
    assert set(cmp.samples_to(0.5)) == set(cmp.curves)
    assert cmp.params["seed"] == 0


def test_the_same_generator_gives_the_same_comparison(paper):
    """The fix: a Generator was replaced by fresh OS entropy, so its runs could not be reproduced."""
    a = compare_with_q_learning(paper, budget=3_000, rng=np.random.default_rng(12), eval_every=1_000)
    b = compare_with_q_learning(paper, budget=3_000, rng=np.random.default_rng(12), eval_every=1_000)
    c = compare_with_q_learning(paper, budget=3_000, rng=np.random.default_rng(13), eval_every=1_000)
    assert same(a, b) and not same(a, c)
    gen = np.random.default_rng(12)  # a Generator is advanced: two calls on one Generator differ
    first, second = (compare_with_q_learning(paper, budget=3_000, rng=gen, eval_every=1_000) for _ in range(2))
    assert same(first, a) and not same(first, second)
    ss = compare_with_q_learning(paper, budget=3_000, rng=np.random.SeedSequence(5), eval_every=1_000)
    assert same(ss, compare_with_q_learning(paper, budget=3_000, rng=5, eval_every=1_000))


def test_seed_is_a_deprecated_name_of_rng(paper):
    with pytest.warns(DeprecationWarning, match="compare_with_q_learning: seed= is deprecated"):
        old = compare_with_q_learning(paper, budget=3_000, seed=7, eval_every=1_000)
    assert same(old, compare_with_q_learning(paper, budget=3_000, rng=7, eval_every=1_000))
    with pytest.raises(TypeError, match="give rng= only"):
        compare_with_q_learning(paper, budget=3_000, rng=1, seed=7)


def test_bad_arguments(paper):
    with pytest.raises(ValueError, match="budget"):
        compare_with_q_learning(paper, budget=0)
    with pytest.raises(TypeError, match="rng must be"):
        compare_with_q_learning(paper, budget=10, rng="x")
    with pytest.raises(ValueError, match="no start"):
        compare_with_q_learning(lmdp.GridWorld.from_text("..$"), budget=10)
