"""The shared log-space helpers against scipy.special.logsumexp."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.special import logsumexp

from lmdp._logspace import inverse_index, segment_logsumexp, segment_max

finite_or_neg_inf = st.one_of(st.floats(-1e300, 1e300), st.just(-np.inf))


def reference(values, segments, n, weights=None):
    out = np.full(n, -np.inf)
    for k in range(n):
        sel = segments == k
        if not sel.any():
            continue
        v = values[sel]
        b = None if weights is None else weights[sel]
        if np.all(np.isneginf(v)) or (b is not None and not np.any(b[np.isfinite(v)] > 0)):
            continue
        out[k] = logsumexp(v, b=b)
    return out


@given(st.lists(st.tuples(finite_or_neg_inf, st.integers(0, 4)), max_size=30), st.booleans())
def test_segment_logsumexp_matches_scipy(terms, weighted):
    values = np.array([t[0] for t in terms], dtype=np.float64)
    segments = np.array([t[1] for t in terms], dtype=np.int64)
    weights = np.linspace(0.0, 2.0, values.size) if weighted else None
    with np.errstate(all="raise"):  # no warning: nothing over- or underflows
        got = segment_logsumexp(values, segments, 6, weights=weights)
    np.testing.assert_allclose(got, reference(values, segments, 6, weights), rtol=1e-12, atol=0)


@given(st.lists(st.tuples(finite_or_neg_inf, st.integers(0, 4)), min_size=1, max_size=30))
def test_sorted_segments_take_the_compiled_pass_and_match_scipy(terms):
    """Sorted 1-d segments (a model's edges by row) go through one compiled pass: the same as scipy."""
    terms = sorted(terms, key=lambda t: t[1])
    values = np.array([t[0] for t in terms], dtype=np.float64)
    segments = np.array([t[1] for t in terms], dtype=np.int64)
    with np.errstate(all="raise"):
        got = segment_logsumexp(values, segments, 6)
    np.testing.assert_allclose(got, reference(values, segments, 6), rtol=1e-12, atol=0)


def test_segment_logsumexp_edge_cases():
    v = np.array([-np.inf, 0.0, 1e300, 1e300, -1e300, -np.inf])
    s = np.array([0, 1, 2, 2, 3, 3])
    got = segment_logsumexp(v, s, 5)
    assert got[0] == -np.inf and got[1] == 0.0 and got[4] == -np.inf  # all -inf, one term, empty
    assert got[2] == pytest.approx(1e300 + np.log(2.0), rel=1e-15) and got[3] == -1e300
    assert segment_logsumexp(np.zeros(0), np.zeros(0, np.int64), 3).tolist() == [-np.inf] * 3


def test_segment_max_and_inverse_index():
    assert segment_max(np.array([1.0, 5.0, -2.0]), np.array([0, 0, 2]), 3).tolist() == [5.0, -np.inf, -2.0]
    pos = inverse_index(np.array([4, 1]), 6)
    assert pos.tolist() == [-1, 1, -1, -1, 0, -1] and pos.dtype == np.int64


def test_segment_logsumexp_keeps_further_axes():
    v = np.array([[0.0, -np.inf], [1.0, 2.0], [-np.inf, -np.inf]])
    got = segment_logsumexp(v, np.array([0, 0, 2]), 3)
    assert got.shape == (3, 2)
    np.testing.assert_allclose(got[0], [logsumexp([0.0, 1.0]), 2.0])
    assert np.all(got[1] == -np.inf) and np.all(got[2] == -np.inf)


@given(st.lists(finite_or_neg_inf, max_size=12), finite_or_neg_inf, st.booleans())
def test_compiled_row_logsumexp_matches_scipy(terms, base, with_extra):
    """The compiled row log-sum-exp of the kernels (embed, Z-learning, the Bellman residual)."""
    from lmdp._kernels import row_logsumexp

    logw = np.array(terms, dtype=np.float64)
    extra = np.full(logw.size, -1.5) if with_extra else np.zeros(0)
    idx = np.arange(logw.size, dtype=np.int64)
    u = np.linspace(-2.0, 2.0, logw.size)
    mx, s = row_logsumexp(0, logw.size, logw, extra, idx, u, 0.5, base)
    v = np.r_[logw + 0.5 * u + (extra if with_extra else 0.0), base]
    want = -np.inf if np.all(np.isneginf(v)) else logsumexp(v)
    got = -np.inf if mx == -np.inf else mx + np.log(s)
    assert got == want or abs(got - want) <= 1e-12 * max(1.0, abs(want))


@pytest.mark.parametrize("weighted", [False, True])
def test_segment_logsumexp_with_few_terms_for_many_groups_is_the_same(weighted):
    """The path for few terms among many groups (a task's terminal edges over |N| rows)."""
    rng = np.random.default_rng(0)
    v = np.concatenate([rng.normal(0, 50, 12), [-np.inf, -np.inf]])
    s = rng.integers(0, 1000, v.size)
    s[-2:] = 5  # a group of -inf terms alone
    w = rng.uniform(0, 2, v.size) if weighted else None
    got = segment_logsumexp(v, s, 1000, weights=w)
    np.testing.assert_allclose(got, reference(v, s, 1000, w), rtol=1e-12, atol=0)
    block = segment_logsumexp(np.stack([v, v + 1.0], axis=1), s, 1000)  # further axes
    np.testing.assert_allclose(block[:, 1], reference(v + 1.0, s, 1000), rtol=1e-12, atol=0)
