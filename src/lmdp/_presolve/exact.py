"""The exact basis (Algorithm 2): ``Z_N = (I - Q_N P_NN)^-1 Q_N P_NT Q_T``, every entry."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .. import _kernels
from .._positive import solve_basis, support_order
from ..model import LMDP
from ._common import Notify, Raw, log_rhs, select, sources

__all__ = ["Exact"]

#: ``auto`` uses the log-domain solves beyond this many non-terminal states (as :func:`lmdp.solve`).
AUTO_DIRECT_LIMIT = 20_000
#: ``auto`` solves a task again in the log domain when the LU's element-wise residual exceeds this.
DIRECT_RESIDUAL = 1e-9


@dataclass(frozen=True)
class Exact:
    """Solve every basis task on every state.

    Parameters
    ----------
    method : {"auto", "direct", "stable"}
        ``direct``: one sparse LU factorization and all ``K`` right-hand sides at once, exact
        while every ``z`` stays inside the double range. ``stable``: an element-wise accurate
        log-domain solve per task (the core solver's ``stable`` method, compiled for the whole
        basis, in blocks of columns on ``workers`` threads), for domains where ``z``
        underflows. ``auto`` (default): ``stable`` beyond 20,000 non-terminal states, else
        ``direct``, checked on its element-wise residual, and ``stable`` for the tasks where
        that exceeds 1e-9.

    Examples
    --------
    >>> import lmdp
    >>> basis = lmdp.presolve(lmdp.GridWorld.named("paper").to_lmdp(), lmdp.Exact())
    >>> basis.method, basis.converged
    ('direct', True)
    """

    method: str = "auto"

    def __post_init__(self):
        if self.method not in ("auto", "direct", "stable"):
            raise ValueError(f"unknown presolve method {self.method!r}; choose auto, direct or stable")

    def _solve(self, model: LMDP, Q_T: np.ndarray | None, *, tol: float, workers: int | None,
               notify: Notify) -> Raw:
        s = model.log_system
        n = s.logb.size
        K = model.T.size if Q_T is None else Q_T.shape[1]
        method = "stable" if self.method == "auto" and n > AUTO_DIRECT_LIMIT else self.method
        logB = None if Q_T is None else log_rhs(model, Q_T)
        logZ = entries = None
        todo = np.arange(K)
        used = "stable"
        if method in ("auto", "direct") and n:
            logB = log_rhs(model, Q_T) if logB is None else logB
            M = model.system_matrix()
            A = (sp.identity(M.shape[0], format="csc") - M).tocsc()
            with np.errstate(under="ignore", over="ignore"):
                B = np.exp(logB)
            Z = spla.splu(A).solve(B) if n > 1 else B / A.toarray()[0, 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                logZ = np.log(np.maximum(Z, 0.0)).reshape(n, K)
            used = "direct"
            if method == "direct":
                todo = np.zeros(0, dtype=int)
            else:
                todo = np.array([k for k in range(K) if not _accurate(model, logZ[:, k], logB[:, k])], dtype=int)
                used = "direct" if todo.size == 0 else "direct+stable"
        sweeps = unconverged = 0
        if todo.size:
            ptr, rows, logb = sources(model, Q_T, logB)
            if todo.size < K:  # the tasks the direct solve got wrong
                ptr, rows, logb = select(ptr, rows, logb, todo)
            res = solve_basis(s, ptr, rows, logb, tol=tol, dense=True, workers=workers, callback=notify)
            sweeps, unconverged = res.sweeps, res.unconverged
            if logZ is None:
                logZ, entries = res.log_X, res.entries
            else:
                logZ[:, todo] = res.log_X
        if logZ is None:  # no non-terminal states
            logZ = np.full((n, K), -np.inf)
        if entries is None:
            entries = int(np.isfinite(logZ).sum())
        return Raw(logZ, self, used, int(sweeps), int(unconverged), int(entries))


def solve_positive_support(s, logb: np.ndarray) -> np.ndarray:
    """Mask of the rows of the log system ``s`` that reach ``logb > -inf``."""
    mask = np.zeros(logb.size, dtype=bool)
    mask[support_order(s.indptr, s.indices, logb)] = True
    return mask


def _accurate(model: LMDP, u_N: np.ndarray, logb: np.ndarray) -> bool:
    """Whether the direct solve of one task meets its Bellman equation element-wise (1e-9)."""
    s = model.log_system
    valued = solve_positive_support(s, logb)
    if np.any(valued & ~np.isfinite(u_N)):
        return False
    G = _kernels.log_bellman(s.indptr, s.indices, s.logdata, logb, np.where(valued, u_N, -np.inf), 1.0,
                             np.empty(u_N.size))
    return not valued.any() or float(np.max(np.abs(u_N[valued] - G[valued]))) <= DIRECT_RESIDUAL
