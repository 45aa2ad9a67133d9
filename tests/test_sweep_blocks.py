"""Sweeps block by block side by side (issue 14): the values of plain Gauss-Seidel exactly, the
same result whatever the number of threads, for ``stable`` and for value iteration."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

import lmdp
from lmdp import _kernels, _positive, _threads


@pytest.fixture
def small_blocks(monkeypatch):
    """Blocks of a few hundred rows, so that small models are swept block by block."""
    monkeypatch.setattr(_positive, "MIN_BLOCK_ROWS", 60)
    import lmdp.planning as planning

    monkeypatch.setattr(planning, "MIN_BLOCK_ROWS", 60)


def _models():
    out = [lmdp.GridWorld.open(30, 30).to_lmdp(),
           lmdp.GridWorld.from_text("X....#....\n.....#....\n#####.....\n.....#..O.\n.....#...$\n" * 1
                                    + ".........." * 0).to_lmdp()]
    for seed in range(3):
        out.append(lmdp.GridWorld.random(30, 30, p_obstacle=0.25, p_hole=0.03, rng=seed).to_lmdp())
    return out


def _solve_both(model, **kw):
    s = model.log_system
    args = (s.indptr, s.indices, s.logdata, s.logb)
    common = dict(order=model.valued_order, permuted=model.ordered_system, **kw)
    blocks = _positive.sweep_blocks(model.ordered_system[0], model.ordered_system[1])
    return (_positive.solve_positive_system(*args, blocks=False, **common), blocks,
            [_positive.solve_positive_system(*args, blocks=blocks, workers=w, **common) for w in (1, 2)])


def test_block_plan_marks_the_rows_that_read_other_blocks():
    model = lmdp.GridWorld.open(30, 30).to_lmdp()
    pptr, pind = model.ordered_system[:2]
    m = pptr.size - 1
    cuts = np.array([0, m // 3, 2 * m // 3, m], np.int64)
    head, tail, ok = _kernels.block_plan(pptr, pind, cuts)
    assert ok
    owner = np.searchsorted(cuts, np.arange(m), side="right") - 1
    rows = np.repeat(np.arange(m), np.diff(pptr.astype(np.int64)))
    cols = pind.astype(np.int64)
    cross = owner[rows] != owner[cols]
    assert np.all(np.abs(owner[rows] - owner[cols]) <= 1)
    for i, j in zip(rows[cross], cols[cross]):
        p, q = owner[i], owner[j]
        if q == p + 1:  # reads the next block: i in p's tail, j in q's head
            assert i >= tail[p] and j < head[q]
        else:
            assert i < head[p] and j >= tail[q]
    assert np.all(head <= tail)


def test_block_plan_refuses_far_reads():
    # row 0 reads row 5 of a chain cut into three blocks of two
    A = sp.csr_matrix((np.ones(3), ([0, 2, 4], [5, 1, 3])), shape=(6, 6))
    _, _, ok = _kernels.block_plan(A.indptr.astype(np.int64), A.indices.astype(np.int64),
                                   np.array([0, 2, 4, 6], np.int64))
    assert not ok


@pytest.mark.parametrize("k", [1, 3, 7])
def test_blocks_give_plain_sweeps_exactly(small_blocks, k):
    for model in _models():
        serial, blocks, (one, two) = _solve_both(model, tol=0.0, max_iter=k)
        if blocks is False:
            continue
        assert one.n_iter == two.n_iter == serial.n_iter == k
        np.testing.assert_array_equal(one.log_x, serial.log_x)
        np.testing.assert_array_equal(two.log_x, serial.log_x)


def test_some_models_are_cut(small_blocks):
    cut = [_positive.sweep_blocks(*m.ordered_system[:2]) is not False for m in _models()]
    assert sum(cut) >= 3


def test_blocks_converge_to_the_serial_answer(small_blocks):
    for model in _models():
        serial, blocks, (one, two) = _solve_both(model, tol=1e-12)
        assert serial.converged and one.converged and two.converged
        np.testing.assert_array_equal(one.log_x, two.log_x)
        fin = np.isfinite(serial.log_x)
        np.testing.assert_array_equal(fin, np.isfinite(one.log_x))
        np.testing.assert_allclose(one.log_x[fin], serial.log_x[fin], rtol=0, atol=1e-9)


def test_solve_same_for_every_worker_count(small_blocks):
    for model in _models():
        model.__dict__.pop("sweep_blocks", None)
        sols = [lmdp.solve(model, workers=w) for w in (1, 2, 3)]
        for s in sols[1:]:
            np.testing.assert_array_equal(s.V, sols[0].V)
            assert (s.n_iter, s.converged, s.residual, s.method) == (sols[0].n_iter, sols[0].converged,
                                                                      sols[0].residual, sols[0].method)
        ref = lmdp.solve(model, method="direct")
        fin = np.isfinite(ref.V)
        np.testing.assert_allclose(sols[0].V[fin], ref.V[fin], rtol=0, atol=1e-7)


def test_callback_every_ten_sweeps_with_blocks(small_blocks):
    model = lmdp.GridWorld.open(30, 30, goal=(15, 15), temperature=3.0).to_lmdp()
    assert model.sweep_blocks is not False
    seen = []
    sol = lmdp.solve(model, method="stable", tol=1e-14, callback=lambda p: seen.append(p.done), workers=2)
    assert seen and seen == list(range(10, 10 * len(seen) + 1, 10))
    stopped = lmdp.solve(model, method="stable", tol=1e-14, callback=lambda p: p.done >= 20, workers=2)
    assert not stopped.converged and stopped.n_iter == 20
    assert sol.n_iter > 20


def test_workers_checked():
    model = lmdp.GridWorld.named("tiny").to_lmdp()
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="workers"):
            lmdp.solve(model, workers=bad)
        with pytest.raises(ValueError, match="workers"):
            lmdp.value_iteration(lmdp.GridWorld.named("tiny").to_mdp(), workers=bad)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), band=st.integers(1, 6), n=st.integers(150, 400))
def test_random_banded_systems(seed, band, n):
    """Random positive systems whose rows read rows within ``band``: blocks of 60 rows give the
    serial sweeps exactly, for every thread count."""
    rng = np.random.default_rng(seed)
    rows, cols = [], []
    for i in range(n):
        for j in rng.choice(np.arange(max(0, i - band), min(n, i + band + 1)), size=min(3, 2 * band), replace=False):
            rows.append(i)
            cols.append(j)
    A = sp.csr_matrix((rng.uniform(0.05, 0.3, len(rows)), (rows, cols)), shape=(n, n))
    A.sum_duplicates()
    A = sp.csr_matrix(A.multiply(1.0 / np.maximum(1.0, 1.25 * np.asarray(A.sum(axis=1)).ravel())[:, None]))
    logb = np.full(n, -np.inf)
    logb[rng.choice(n, size=3, replace=False)] = rng.normal(size=3)
    ip, ix = A.indptr.astype(np.int64), A.indices.astype(np.int64)
    order = _positive.support_order(ip, ix, logb)
    permuted = _kernels.permute_system(ip, ix, np.log(A.data), order)
    old = _positive.MIN_BLOCK_ROWS
    _positive.MIN_BLOCK_ROWS = 60
    try:
        blocks = _positive.sweep_blocks(permuted[0], permuted[1])
    finally:
        _positive.MIN_BLOCK_ROWS = old
    kw = dict(order=order, permuted=permuted)
    for k, tol in ((5, 0.0), (100_000, 1e-13)):
        serial = _positive.solve_positive_system(ip, ix, np.log(A.data), logb, tol=tol, max_iter=k, blocks=False, **kw)
        if blocks is False:
            continue
        one, two = (_positive.solve_positive_system(ip, ix, np.log(A.data), logb, tol=tol, max_iter=k, blocks=blocks,
                                                    workers=w, **kw) for w in (1, 2))
        np.testing.assert_array_equal(one.log_x, two.log_x)
        if tol == 0.0:
            np.testing.assert_array_equal(one.log_x, serial.log_x)
        else:
            fin = np.isfinite(serial.log_x)
            np.testing.assert_allclose(one.log_x[fin], serial.log_x[fin], rtol=0, atol=1e-10)


# ---------------------------------------------------------------- value iteration

def _mdps():
    out = [lmdp.GridWorld.open(25, 25).to_mdp(), lmdp.GridWorld.open(25, 25).to_mdp(slip=0.2)]
    for seed in range(2):
        g = lmdp.GridWorld.random(25, 25, p_obstacle=0.25, p_hole=0.03, rng=seed)
        out += [g.to_mdp(), g.to_mdp(slip=0.2, discount=0.95)]
    out.append(lmdp.GridWorld.from_text("X.#.\n..#.\n..#$\n").to_mdp(slip=0.1))
    return out


def test_value_iteration_same_for_every_worker_count(small_blocks):
    cut = 0
    for mdp in _mdps():
        res = [lmdp.value_iteration(mdp, workers=w) for w in (1, 2)]
        cut += mdp.__dict__["_sweep_layout"].arrays[4] is not False
        np.testing.assert_array_equal(res[0].V, res[1].V)
        assert res[0].n_iter == res[1].n_iter and res[0].converged
        pi = lmdp.policy_iteration(mdp)
        live = np.isfinite(pi.V)
        np.testing.assert_allclose(res[0].V[live], pi.V[live], rtol=0, atol=1e-7)
    assert cut >= 3


def test_value_iteration_blocks_give_plain_sweeps(small_blocks, monkeypatch):
    import lmdp.planning as planning

    for mdp in _mdps():
        blocked = lmdp.value_iteration(mdp, max_iter=4, workers=2)
        lay = mdp.__dict__["_sweep_layout"]
        mdp.__dict__["_sweep_layout"] = lay._replace(arrays=lay.arrays[:4] + (False,))
        plain = lmdp.value_iteration(mdp, max_iter=4)
        np.testing.assert_array_equal(blocked.V, plain.V)
        assert blocked.n_iter == plain.n_iter
