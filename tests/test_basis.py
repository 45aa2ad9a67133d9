"""lmdp.basis: the presolved basis as an immutable value, and the one function that makes it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import lmdp
from lmdp._callbacks import Progress
from lmdp.basis import Basis, Exact, SparseLogBasis, Truncated, presolve
from lmdp.domains import GridWorld


@pytest.fixture(scope="module")
def model():
    return GridWorld.named("paper").to_lmdp()


def test_the_new_names_are_exported():
    assert lmdp.presolve is presolve and lmdp.Basis is Basis and lmdp.Exact is Exact
    assert lmdp.Truncated is Truncated and lmdp.OnDask.__name__ == "OnDask"
    assert {"Basis", "Exact", "OnDask", "Truncated", "presolve"} <= set(lmdp.__all__)


@pytest.mark.parametrize("strategy", [Exact(), Truncated(margin=20)], ids=repr)
def test_a_basis_is_immutable(model, strategy):
    b = presolve(model, strategy, Q_T=np.eye(model.T.size)[:, :4])
    for name in ("log_Z_N", "Q_T", "strategy", "method", "converged", "entries"):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(b, name, None)
    arrays = [b.Q_T] + ([b.log_Z_N.data, b.log_Z_N.indices, b.log_Z_N.indptr]
                        if isinstance(b.log_Z_N, SparseLogBasis) else [b.log_Z_N])
    for a in arrays:
        assert not a.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            a[0] = 1
    if isinstance(b.log_Z_N, SparseLogBasis):
        with pytest.raises(dataclasses.FrozenInstanceError):
            b.log_Z_N.data = None


def test_the_fields_say_how_it_was_obtained(model):
    b = presolve(model, Exact("stable"), tol=1e-12, workers=1)
    assert (b.strategy, b.method, b.tol, b.converged, b.unconverged, b.dask_workers) == \
        (Exact("stable"), "stable", 1e-12, True, 0, None)
    assert b.sweeps > 0 and b.seconds > 0 and b.entries == int(np.isfinite(b.log_Z_N).sum())
    assert b.n_tasks == model.T.size and b.identity and b.Q_T is None and not b.truncated and not b.on_cluster
    assert b.memory_bytes == b.log_Z_N.nbytes and b.description == "stable" and b.gather() is b
    assert b.toarray() is b.log_Z_N
    r = repr(b)
    assert r.startswith("Basis(model=LMDP(") and "log_Z_N" not in r


def test_the_constructor_validates_its_fields(model):
    b = presolve(model)
    with pytest.raises(ValueError, match="shape"):
        Basis(model=model, log_Z_N=b.log_Z_N[:, :3], strategy=b.strategy)
    with pytest.raises(ValueError, match="NaN"):
        Basis(model=model, log_Z_N=np.full_like(b.log_Z_N, np.nan))
    with pytest.raises(TypeError, match="float64"):
        Basis(model=model, log_Z_N=b.log_Z_N.astype(np.float32))
    with pytest.raises(ValueError, match="basis must have shape"):
        Basis(model=model, log_Z_N=b.log_Z_N, Q_T=np.ones((2, 2)))
    with pytest.raises(ValueError, match="entries must be a count"):
        dataclasses.replace(b, entries=-1)
    with pytest.raises(TypeError, match="Exact or lmdp.Truncated"):
        dataclasses.replace(b, strategy="exact")
    with pytest.raises(TypeError, match="lmdp.LMDP"):
        Basis(model=None, log_Z_N=b.log_Z_N)
    with pytest.raises(ValueError, match="indptr must rise"):
        SparseLogBasis(np.zeros(model.N.size + 1, np.int64), np.zeros(1, np.int32), np.zeros(1), b.log_Z_N.shape)
    n, K = b.log_Z_N.shape
    with pytest.raises(TypeError, match="data must be a 1-D float array"):  # it would save, and not load
        SparseLogBasis(np.arange(n + 1), np.zeros(n, np.int64), np.zeros(n, np.int64), (n, K))
    with pytest.raises(TypeError, match="indptr must be a 1-D integer array"):
        SparseLogBasis(np.arange(n + 1.0), np.zeros(n, np.int64), np.zeros(n), (n, K))
    with pytest.raises(ValueError, match=r"task numbers in \[0, "):
        SparseLogBasis(np.arange(n + 1), np.full(n, K), np.zeros(n), (n, K))
    E = SparseLogBasis(np.arange(n + 1), np.zeros(n, np.int64), np.zeros(n, np.float32), (n, K))
    assert E.data.dtype == np.float64 and not E.data.flags.writeable


def test_no_writable_array_is_left_that_changes_a_basis(model):
    b = presolve(model)
    L = np.array(b.log_Z_N)
    view = L[:, :]  # a view: copied, so changing L cannot change the basis
    B = Basis(model=model, log_Z_N=view)
    L[:] = 0.0
    assert np.array_equal(B.log_Z_N, b.log_Z_N) and not B.log_Z_N.flags.writeable
    assert B.log_Z_N.base is None  # no writable array behind it either
    with pytest.raises(ValueError, match="read-only"):
        B.log_Z_N[:] = 0.0


def test_presolve_checks_its_inputs(model):
    with pytest.raises(TypeError, match="strategy must be"):
        presolve(model, "direct")
    with pytest.raises(TypeError, match="lmdp.LMDP"):
        presolve(GridWorld.named("paper"))
    with pytest.raises(ValueError, match="tol"):
        presolve(model, tol=0)
    with pytest.raises(TypeError, match="workers"):
        presolve(model, workers=1.5)
    with pytest.raises(ValueError, match="workers"):
        presolve(model, workers=0)
    with pytest.raises(ValueError, match="non-negative"):
        presolve(model, Q_T=-np.ones((model.T.size, 1)))
    no_exit = lmdp.LMDP(np.full((2, 2), 0.5), -np.ones(2), [False, False])
    with pytest.raises(ValueError, match="terminal states"):
        presolve(no_exit)


def test_presolve_reports_progress_and_keeps_the_two_argument_form(model):
    seen = []
    presolve(model, Exact("stable"), workers=2, callback=seen.append)
    assert seen and all(isinstance(p, Progress) and p.stage == "presolve" for p in seen)
    assert seen[-1].done == seen[-1].total
    old = []
    with pytest.warns(DeprecationWarning, match="two arguments"):
        presolve(model, Truncated(radius=3), workers=2, callback=lambda done, total: old.append((done, total)))
    assert old and old[-1][0] == old[-1][1]


def test_the_same_presolve_gives_the_same_basis(model):
    a, b = presolve(model, Truncated(margin=20), workers=1), presolve(model, Truncated(margin=20), workers=2)
    for name in ("indptr", "indices", "data"):
        np.testing.assert_array_equal(getattr(a.log_Z_N, name), getattr(b.log_Z_N, name))
