"""Absorbing-chain quantities of a policy: expected steps to absorption, absorption probabilities.

Both are ``x = pi_SS x + b`` over the transient states ``S``, solved element-wise accurately
in log form by :func:`lmdp._positive.solve_positive_system` while its sweeps contract fast, and
by a sparse factorization where the chain mixes slowly (high temperatures, long corridors).
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ._positive import SlowWatch, solve_positive_system, sweep_budget


def _solve(policy: sp.csr_matrix, S: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``x = A x + b`` with ``A = pi_SS``: rescaled Gauss-Seidel (element-wise accurate) while it
    contracts fast enough, else a sparse factorization of ``I - A`` (a chain that mixes slowly:
    a high temperature, a long corridor). A chain that never ends is a ValueError."""
    A = policy[S][:, S].tocsr()
    A.eliminate_zeros()
    A.sort_indices()
    m = S.size
    tol = 1e-13
    watch = SlowWatch(tol, sweep_budget(m), None)
    with np.errstate(divide="ignore"):
        res = solve_positive_system(A.indptr.astype(np.int64), A.indices.astype(np.int64), np.log(A.data),
                                    np.log(b), tol=tol, max_iter=int(sweep_budget(m)), callback=watch,
                                    every=watch.every, first=watch.first)
    if res.converged and watch.accurate(res.trace):
        return np.exp(res.log_x)
    reach = res.log_x > -np.inf  # rows that reach b > 0 (the rest are 0 exactly)
    x = np.zeros(m)
    if reach.any():
        R = np.flatnonzero(reach)
        M = (sp.identity(R.size, format="csc") - A[R][:, R]).tocsc()
        with warnings.catch_warnings():
            warnings.simplefilter("error", spla.MatrixRankWarning)
            try:
                x[R] = spla.spsolve(M, b[R]) if R.size > 1 else b[R] / M.toarray().ravel()
            except spla.MatrixRankWarning:
                x[R] = np.nan
        resid = np.abs(M @ x[R] - b[R])
        bad = ~np.isfinite(x[R]) | (x[R] < -1e-9 * np.abs(x[R]).max(initial=1.0)) \
            | (resid > 1e-8 * np.maximum(1.0, np.abs(x[R])))
        if bad.any():
            raise ValueError("the absorbing-chain system is singular: the policy does not end from some states")
        x[R] = np.maximum(x[R], 0.0)
    return x


def expected_steps(policy: sp.csr_matrix, terminal: np.ndarray, valued: np.ndarray) -> np.ndarray:
    """Expected transitions until a terminal state: ``t = pi_SS t + 1`` on the transient states.

    ``valued`` marks the states whose policy surely ends in a terminal state; the others get nan.
    """
    S = np.flatnonzero(~terminal & valued)
    out = np.full(policy.shape[0], np.nan)
    out[terminal] = 0.0
    out[S] = _solve(policy, S, np.ones(S.size))
    return out


def absorption_probability(
    policy: sp.csr_matrix, terminal: np.ndarray, targets: np.ndarray, valued: np.ndarray
) -> np.ndarray:
    """Probability of being absorbed in ``targets`` (terminal states): ``h = pi_SS h + pi_S,targets 1``."""
    if targets.shape != terminal.shape:
        raise ValueError(f"targets must be a mask of shape {terminal.shape}, got {targets.shape}")
    S = np.flatnonzero(~terminal & valued)
    rhs = np.asarray(policy[S][:, np.flatnonzero(targets & terminal)].sum(axis=1)).ravel()
    out = np.full(policy.shape[0], np.nan)
    out[terminal] = 0.0
    out[targets & terminal] = 1.0
    out[S] = np.minimum(_solve(policy, S, rhs), 1.0)  # a probability: never above one by rounding
    return out
