"""lmdp._presolve.exact: the whole basis, by one LU, by log-domain solves, or both."""

from __future__ import annotations

import numpy as np
import pytest

from lmdp.basis import Exact, presolve
from lmdp.domains import GridWorld

from toy_models import flat_columns, random_model


@pytest.mark.parametrize("method", ["auto", "direct", "stable"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_method_equals_flat_solves_of_each_task(method, seed):
    m = random_model(seed)
    b = presolve(m, Exact(method), tol=1e-13)
    np.testing.assert_allclose(b.log_Z_N, flat_columns(m), rtol=1e-9, atol=1e-12)
    assert b.strategy == Exact(method) and b.converged and b.unconverged == 0
    assert b.method == ("stable" if method == "stable" else "direct")
    assert b.entries == int(np.isfinite(b.log_Z_N).sum())


def test_custom_tasks_equal_their_flat_solves():
    m = random_model(3, n=8, n_T=3)
    Q = np.array([[1.0, 0.5], [0.0, 0.5], [2.0, 0.0]])
    for method in ("direct", "stable"):
        b = presolve(m, Exact(method), Q_T=Q, tol=1e-13)
        np.testing.assert_allclose(b.log_Z_N, flat_columns(m, Q), rtol=1e-9)
        assert not b.identity and b.n_tasks == 2


def test_auto_repairs_the_columns_the_lu_loses_to_underflow():
    m = GridWorld.from_text("$" + "." * 2000 + "$").to_lmdp()
    direct = presolve(m, Exact("direct"))
    assert np.any(np.isinf(direct.log_Z_N))  # z lost
    auto = presolve(m, Exact())
    assert auto.method in ("stable", "direct+stable") and np.all(np.isfinite(auto.log_Z_N))
    assert auto.sweeps > 0


def test_the_method_is_checked():
    with pytest.raises(ValueError, match="unknown presolve method 'lu'"):
        Exact("lu")
    with pytest.raises(AttributeError):
        Exact().method = "direct"  # a value
