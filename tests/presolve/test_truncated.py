"""lmdp._presolve.truncated: each task on its region, by margin or radius; the error bounds."""

from __future__ import annotations

import numpy as np
import pytest

from lmdp.basis import Exact, SparseLogBasis, Truncated, presolve
from lmdp.domains import GridWorld

from toy_models import goals_grid


@pytest.mark.parametrize("seed", [0, 4])
def test_the_margin_error_is_bounded_by_the_margin_times_z_all(seed):
    m = goals_grid(40, 10, seed=seed).to_lmdp()
    full = presolve(m, Exact("stable"), tol=1e-13)
    margin = 20.0
    cut = presolve(m, Truncated(margin=margin), tol=1e-13)
    assert isinstance(cut.log_Z_N, SparseLogBasis) and cut.truncated and cut.description == "stable (margin 20)"
    assert cut.entries == cut.log_Z_N.nnz < 0.7 * full.entries
    F, L = full.log_Z_N, cut.toarray()
    log_all = np.logaddexp.reduce(F, axis=1)
    gap = np.exp(F - log_all[:, None]) - np.exp(L - log_all[:, None])  # (z_k - z_k^trunc) / z_all
    assert gap.min() >= -1e-12  # truncation only removes paths
    assert gap.max() <= 8 * np.exp(-margin)  # c exp(-margin), c = 2-4 measured


def test_the_radius_keeps_each_task_within_its_hops_and_exact_well_inside():
    m = GridWorld.from_text("$" + "." * 400 + "$").to_lmdp()
    full = presolve(m).log_Z_N
    L = presolve(m, Truncated(radius=50)).toarray()
    assert np.all(np.isfinite(L[:50, 0])) and np.all(np.isneginf(L[60:, 0]))
    np.testing.assert_allclose(L[:25, 0], full[:25, 0], rtol=1e-9)
    assert np.all(L[:50, 0] <= full[:50, 0] + 1e-9)  # cut paths only lower the value


def test_radius_and_margin_together_keep_what_passes_both():
    m = goals_grid(25, 6, seed=1).to_lmdp()
    both = presolve(m, Truncated(margin=10.0, radius=4))
    by_radius = presolve(m, Truncated(radius=4))
    by_margin = presolve(m, Truncated(margin=10.0))
    assert both.entries <= min(by_radius.entries, by_margin.entries)
    assert both.description == "stable (radius 4)"


@pytest.mark.parametrize("kw, match", [
    ({}, "margin= .nats. or radius="), ({"radius": -1}, "radius must be"), ({"margin": 0}, "margin must be"),
    ({"margin": float("inf")}, "margin"),
])
def test_the_parameters_are_checked(kw, match):
    with pytest.raises(ValueError, match=match):
        Truncated(**kw)


@pytest.mark.parametrize("kw", [{"radius": 1.5}, {"radius": 3.0}, {"radius": True}, {"radius": float("inf")},
                                {"margin": "5"}, {"margin": [1]}, {"margin": 1j}])
def test_parameters_of_a_wrong_type_are_type_errors(kw):
    with pytest.raises(TypeError, match="radius must be an integer|margin must be a positive number"):
        Truncated(**kw)


def test_a_value_with_normalised_fields():
    t = Truncated(radius=np.int64(3))
    assert t.radius == 3 and isinstance(t.radius, int) and t == Truncated(radius=3) and hash(t) == hash(Truncated(radius=3))
    with pytest.raises(AttributeError):
        t.radius = 4


def test_the_radius_is_checked_by_the_legacy_keywords_too():  # moved here with the radius test
    import warnings

    from lmdp.multitask import MultitaskLMDP

    m = GridWorld.from_text("$" + "." * 30 + "$").to_lmdp()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        mt = MultitaskLMDP(m).presolve(radius=5)
        assert mt.info.method == "stable (radius 5)" and mt.is_truncated
        with pytest.raises(ValueError, match="radius"):
            MultitaskLMDP(m).presolve(radius=-1)
