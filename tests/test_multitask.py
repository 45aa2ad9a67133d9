"""Multitask LMDPs (4.1): compositionality, blends, span warnings, accuracy where z underflows."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from lmdp.basis import Exact, Truncated, presolve
from lmdp.domains import GridWorld
from lmdp.model import LMDP
from lmdp.multitask import BlendWarning, MultitaskLMDP
from lmdp.solve import solve

from toy_models import goals_grid, random_model


def composed(model, strategy=Exact(), **kw) -> MultitaskLMDP:
    """What ``MultitaskLMDP(model).presolve(...)`` made before: a basis, then its composition."""
    return MultitaskLMDP(presolve(model, strategy, **kw))



@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(3, 9), n_T=st.integers(1, 3), data=st.data())
def test_blended_task_equals_blend_of_solutions(seed, n, n_T, data):
    n_T = min(n_T, n - 1)
    m = random_model(seed, n, n_T, terminal_rewards=True)
    mt = composed(m)
    r_T = np.array(data.draw(st.lists(st.floats(-3, 3), min_size=n_T, max_size=n_T)))
    sol = mt.solve_task(r_T)
    ref = solve(m.with_terminal_rewards(r_T), method="newton", tol=1e-14)
    np.testing.assert_allclose(sol.V, ref.V, rtol=1e-9, atol=1e-12)
    # linearity: the basis columns themselves blend to the same z
    q = np.exp(r_T / m.temperature)
    np.testing.assert_allclose(mt.Z_N @ q, ref.z[m.N], rtol=1e-9, atol=1e-300)
    rows = sol.policy.toarray()
    np.testing.assert_allclose(rows.sum(axis=1), 1.0)


def test_paper_task_equals_direct_solve_and_new_tasks():
    g = GridWorld.named("paper")
    m = g.to_lmdp()
    mt = composed(m)
    assert mt.info.n_tasks == m.T.size and mt.info.converged
    ref = solve(m, method="newton", tol=1e-14)
    fin = np.isfinite(ref.V)
    sol = mt.solve_task(m.rewards[m.T])
    np.testing.assert_array_equal(np.isfinite(sol.V), fin)
    np.testing.assert_allclose(sol.V[fin], ref.V[fin], rtol=1e-9)
    assert sol.method == "multitask" and sol.residual < 1e-9


def test_presolve_stays_accurate_where_z_underflows():
    # a corridor of 2,000 cells with a goal at each end: each basis column spans ~exp(-4000)
    g = GridWorld.from_text("$" + "." * 2000 + "$")
    m = g.to_lmdp()
    mt = composed(m)
    assert mt.info.method in ("stable", "direct+stable")
    assert np.all(np.isfinite(mt.log_Z_N))
    for r_T in ([10.0, -np.inf], [-np.inf, 3.0], [1.0, 2.0]):
        sol = mt.solve_task(np.array(r_T))
        ref = solve(m.with_terminal_rewards(np.array(r_T)), method="stable", tol=1e-13)
        np.testing.assert_allclose(sol.V, ref.V, rtol=1e-9)
        assert sol.underflow == 0


def test_direct_presolve_underflows_and_says_so():
    g = GridWorld.from_text("$" + "." * 2000 + "$")
    mt = composed(g.to_lmdp(), Exact("direct"))
    assert mt.info.method == "direct"
    assert np.any(np.isinf(mt.log_Z_N))  # z lost: what "auto" repairs


def test_blend_outside_span_warns_and_nnls_is_non_negative():
    m = random_model(1, 6, 3, terminal_rewards=True)
    basis = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])  # a 2-dimensional span in R^3
    mt = composed(m, Q_T=basis)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        w, res = mt.blend(np.array([2.0, 3.0, 5.0]))  # in the span: no warning
    np.testing.assert_allclose(w, [2.0, 3.0])
    assert res < 1e-12
    with pytest.warns(BlendWarning, match="outside the span"):
        w, res = mt.blend(np.array([1.0, 0.0, 0.0]))
    assert res > 0.1
    with pytest.warns(BlendWarning):
        w, _ = mt.blend(np.array([1.0, 0.0, 0.0]), method="nnls")
    assert np.all(w >= 0) and np.all(basis @ w >= 0)


def test_truncated_basis_keeps_the_peaks():
    g = GridWorld.from_text("$" + "." * 300 + "$")
    mt = composed(g.to_lmdp())
    Zs = mt.truncated(1e-12)
    assert sp.issparse(Zs) and Zs.nnz < mt.log_Z_N.size / 2
    dense = mt.Z_N
    np.testing.assert_allclose(Zs.max(axis=0).toarray().ravel(), dense.max(axis=0))


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda mt: mt.blend(np.ones(5)), "q_T must have shape"),
        (lambda mt: mt.blend(-np.ones(3)), "non-negative"),
        (lambda mt: mt.blend(np.ones(3), method="svd"), "unknown blend method"),
        (lambda mt: mt.solve_task(np.full(3, -np.inf)), "rewards no terminal"),
        (lambda mt: mt.solve_task(np.ones(2)), "r_T must have shape"),
        (lambda mt: Exact("lu"), "unknown presolve method"),
    ],
)
def test_errors(call, match):
    mt = composed(random_model(2, 6, 3, terminal_rewards=True))
    with pytest.raises(ValueError, match=match):
        call(mt)


def test_constructor_errors():
    m = random_model(3, 5, 2, terminal_rewards=True)
    with pytest.raises(ValueError, match="basis must have shape"):
        MultitaskLMDP(m, basis=np.ones((3, 1)))
    with pytest.raises(ValueError, match="non-negative"):
        MultitaskLMDP(m, basis=-np.ones((2, 1)))
    with pytest.raises(ValueError, match="call presolve"):
        MultitaskLMDP(m).log_Z_N  # noqa: B018


def test_terminal_rewards_of_very_different_sizes_blend_exactly():
    g = GridWorld.from_text("$" + "." * 2000 + "$")
    m = g.to_lmdp()
    mt = composed(m)
    r_T = np.array([1000.0, 0.0])  # q_T = (e^1000, 1): the second weight underflows next to the first
    sol = mt.solve_task(r_T)
    ref = solve(m.with_terminal_rewards(r_T), method="stable", tol=1e-13)
    np.testing.assert_allclose(sol.V, ref.V, rtol=1e-9)


def test_unchecked_blend_equals_checked():
    m = GridWorld.named("paper").to_lmdp()
    mt = composed(m)
    r_T = m.rewards[m.T]
    a, b = mt.solve_task(r_T), mt.solve_task(r_T, check=False)
    np.testing.assert_array_equal(np.isfinite(a.V), np.isfinite(b.V))
    np.testing.assert_allclose(a.V[np.isfinite(a.V)], b.V[np.isfinite(a.V)], rtol=1e-12)
    assert np.isnan(b.residual) and a.residual < 1e-9 and a.converged and b.converged



def test_margin_basis_composes_tasks_that_weight_every_region():
    m = goals_grid(60, 12, seed=5).to_lmdp()
    mt = composed(m, Truncated(margin=50))
    r_T = np.random.default_rng(0).uniform(-5, 10, m.T.size)
    with warnings.catch_warnings():
        warnings.simplefilter("error", BlendWarning)
        sol = mt.solve_task(r_T)
    ref = solve(m.with_terminal_rewards(r_T), method="stable", tol=1e-13)
    assert sol.method == "multitask" and sol.converged
    np.testing.assert_allclose(sol.V, ref.V, rtol=1e-9)


def test_margin_basis_solves_a_task_it_cannot_compose_flat_with_a_warning():
    m = goals_grid(60, 12, seed=5).to_lmdp()
    mt = composed(m, Truncated(margin=10))
    r_T = np.full(m.T.size, -np.inf)
    r_T[0] = 0.0  # one goal alone: far from it, the truncated column is all there is, and it is 0
    with pytest.warns(BlendWarning, match="truncated basis"):
        sol = mt.solve_task(r_T)
    ref = solve(m.with_terminal_rewards(r_T), method="stable", tol=1e-13)
    np.testing.assert_allclose(sol.V, ref.V, rtol=1e-9)
    with pytest.raises(ValueError, match="margin"):
        Truncated(margin=-1)


def test_threads_give_the_same_basis_as_one():
    m = goals_grid(30, 7, seed=6).to_lmdp()
    one = composed(m, Exact("stable"), workers=1).log_Z_N
    two = composed(m, Exact("stable"), workers=2).log_Z_N
    np.testing.assert_array_equal(one, two)


@pytest.mark.parametrize("strategy", [Exact("stable"), Truncated(margin=15.0), Truncated(radius=6)], ids=repr)
def test_info_counts_the_entries_that_are_not_zero(strategy):  # counted by the kernel, checked here
    mt = composed(goals_grid(20, 5, seed=2).to_lmdp(), strategy)
    assert mt.info.entries == mt.basis.entries == int(np.isfinite(mt.log_Z_N).sum())


def test_sparse_log_basis_keeps_log_zero_and_empty_rows():
    from lmdp.multitask import SparseLogBasis

    rng = np.random.default_rng(0)
    L = np.where(rng.random((50, 7)) < 0.3, rng.normal(size=(50, 7)), -np.inf)
    L[3] = -np.inf
    L[4, 2] = 0.0  # z = 1: an entry, not a hole
    E = SparseLogBasis.from_dense(L)
    np.testing.assert_array_equal(E.toarray(), L)
    idx = np.array([4, 3, 10, 49, 0])
    np.testing.assert_array_equal(E.toarray(idx), L[idx])
    np.testing.assert_array_equal(E.row_reduce(np.maximum, E.data, -np.inf), L.max(axis=1))


def test_a_truncated_basis_is_stored_by_its_entries_and_blends_like_the_dense_one():
    m = goals_grid(60, 12, seed=5).to_lmdp()
    mt = composed(m, Truncated(margin=30))
    E = mt.log_Z_N_entries
    assert E is not None and E.nnz == mt.info.entries and mt.info.memory_bytes == E.nbytes
    assert E.nbytes < 0.8 * mt.log_Z_N.nbytes  # 32% of the entries kept, at 12 bytes each
    dense = MultitaskLMDP(replace(mt.basis, log_Z_N=mt.log_Z_N))  # the same basis, stored dense
    assert dense.log_Z_N_entries is None
    r_T = np.random.default_rng(1).uniform(-5, 10, m.T.size)
    np.testing.assert_allclose(mt.solve_task(r_T, check=False).V, dense.solve_task(r_T, check=False).V, rtol=1e-13)
    big = np.full(m.T.size, 0.0)
    big[0] = 1000.0  # weights that underflow next to the largest: the exact log-form blend
    np.testing.assert_allclose(mt.solve_task(big, check=False).V, dense.solve_task(big, check=False).V, rtol=1e-13)
    Z1, Z2 = mt.truncated(1e-8).toarray(), dense.truncated(1e-8).toarray()
    np.testing.assert_allclose(Z1, Z2, rtol=1e-13)


@pytest.mark.parametrize("strategy", [Exact("stable"), Truncated(radius=2), Truncated(margin=5.0), Exact("direct")],
                         ids=repr)
def test_a_state_with_reward_minus_inf_next_to_a_terminal_is_no_source(strategy):
    P = np.array([[.2, .5, 0, .3, 0], [.5, 0, 0, .5, 0], [0, .6, .2, 0, .2], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1.]])
    m = LMDP(P, np.array([-1.0, -np.inf, -0.5, 0, 0]), np.array([0, 0, 0, 1, 1], bool))
    L = composed(m, strategy).log_Z_N
    for k, r_T in enumerate(np.eye(2)):  # each basis task against a flat solve of it
        ref = solve(m.with_terminal_rewards(np.where(r_T > 0, 0.0, -np.inf)), method="newton", tol=1e-14)
        np.testing.assert_allclose(L[:, k], ref.V[m.N], rtol=1e-9)


def test_sparse_signed_logsumexp_equals_the_dense_one():
    from lmdp.multitask import SparseLogBasis, _signed_logsumexp

    rng = np.random.default_rng(3)
    L = np.where(rng.random((40, 6)) < 0.4, rng.normal(scale=300, size=(40, 6)), -np.inf)
    E = SparseLogBasis.from_dense(L)
    rows = np.array([0, 5, 7, 39, 12, 5])
    for w in (rng.random(6), rng.normal(size=6), np.array([0, 1.0, 0, 0, 0, 0])):
        np.testing.assert_allclose(E.signed_logsumexp(rows, w), _signed_logsumexp(L[rows], w), rtol=1e-12)


def test_presolve_options_are_checked():
    m = goals_grid(10, 3, seed=1).to_lmdp()
    with pytest.raises(ValueError, match="workers"):
        presolve(m, Exact("stable"), workers=0)
    with pytest.raises(ValueError, match="tol"):
        presolve(m, Exact("stable"), tol=float("nan"))
    with pytest.raises(TypeError, match="strategy"):
        presolve(m, "stable")
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="method='direct'"):
        MultitaskLMDP(m).presolve(method="direct", margin=10)  # the old keywords, checked as they were
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="keep"):
        MultitaskLMDP(m).presolve(keep="dask")


# ---------------------------------------------------------------------------- the deprecated in-place presolve
@pytest.mark.parametrize("kw, strategy", [
    ({}, Exact()), ({"method": "stable", "tol": 1e-12}, Exact("stable")), ({"method": "direct"}, Exact("direct")),
    ({"margin": 15.0}, Truncated(margin=15.0)), ({"radius": 4}, Truncated(radius=4)),
], ids=str)
def test_the_deprecated_presolve_warns_and_solves_the_same_basis(kw, strategy):
    m = goals_grid(15, 4, seed=3).to_lmdp()
    old = MultitaskLMDP(m)
    with pytest.warns(DeprecationWarning, match=r"MultitaskLMDP\(lmdp.presolve\(model, strategy"):
        assert old.presolve(**kw) is old
    new = MultitaskLMDP(presolve(m, strategy, tol=kw.get("tol", 1e-10)))
    assert old.basis.strategy == new.basis.strategy and old.info.method == new.info.method
    np.testing.assert_array_equal(old.log_Z_N, new.log_Z_N)
    r_T = np.linspace(-1, 2, m.T.size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BlendWarning)
        np.testing.assert_array_equal(old.solve_task(r_T).V, new.solve_task(r_T).V)


def test_the_deprecated_presolve_keeps_custom_tasks_and_two_argument_callbacks():
    m = random_model(1, 6, 3, terminal_rewards=True)
    basis = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    seen = []
    with pytest.warns(DeprecationWarning):  # the method, and the callback of two arguments
        mt = MultitaskLMDP(m, basis=basis).presolve(method="stable", callback=lambda done, total: seen.append(total))
    assert seen and mt.basis.Q_T.tolist() == basis.tolist()
    np.testing.assert_array_equal(mt.log_Z_N, presolve(m, Exact("stable"), Q_T=basis).log_Z_N)


def test_a_multitask_lmdp_composes_its_basis_and_never_changes_it():
    m = goals_grid(12, 3, seed=4).to_lmdp()
    b = presolve(m)
    mt = MultitaskLMDP(b)
    assert mt.basis is b and mt.model is m and mt.n_tasks == b.n_tasks and mt.identity
    before = b.log_Z_N.copy()
    mt.solve_task(np.zeros(m.T.size))
    np.testing.assert_array_equal(b.log_Z_N, before)
    with pytest.raises(TypeError, match="Basis alone"):
        MultitaskLMDP(b, basis=np.eye(m.T.size))
    with pytest.raises(TypeError, match="Basis alone"):
        MultitaskLMDP(m, basis=b)
    with pytest.raises(TypeError, match="takes an lmdp.Basis"):
        MultitaskLMDP("model")
    blend_only = MultitaskLMDP(m, basis=np.eye(m.T.size)[:, :2])  # no basis: blends, no tasks solved
    assert blend_only.basis is None and blend_only.info is None and blend_only.blend(np.array([1.0, 2, 0]))[1] == 0


def test_a_task_model_writes_its_rewards_at_first_use():
    """with_terminal_rewards leaves the new rewards array to its first read (a composed task never
    reads it): the same array as written eagerly, read-only, not changed by the caller's array
    afterwards, kept through a pickle; other missing attributes are still AttributeErrors."""
    import pickle

    m = GridWorld.named("paper").to_lmdp()
    r = np.random.default_rng(0).uniform(-3, 3, m.T.size)
    task = m.with_terminal_rewards(r)
    expected = m.rewards.copy()
    expected[m.T] = r
    r[:] = 0.0  # the caller's array changes: the task does not
    again = pickle.loads(pickle.dumps(task))
    assert "rewards" not in task.__dict__
    np.testing.assert_array_equal(task.rewards, expected)
    assert not task.rewards.flags.writeable and task.rewards is task.rewards
    np.testing.assert_array_equal(again.rewards, expected)
    with pytest.raises(AttributeError, match="no_such"):
        task.no_such  # noqa: B018
    mt = MultitaskLMDP(presolve(m))
    sol = mt.solve_task(expected[m.T])
    np.testing.assert_allclose(sol.V, solve(m.with_terminal_rewards(expected[m.T])).V, rtol=1e-9)
    np.testing.assert_array_equal(sol.V[m.T], expected[m.T])
