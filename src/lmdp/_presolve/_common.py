"""What the presolve strategies share: the right-hand sides of the basis tasks and the result record."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np

from .._logspace import segment_logsumexp

from ..model import LMDP

#: ``notify(done, total)`` as blocks of basis columns finish, or None (then the solves need no blocks).
Notify = Optional[Callable[[int, int], Any]]


@dataclass(frozen=True)
class Raw:
    """What a strategy returns to :func:`lmdp.presolve`.

    ``log_X`` is the dense ``(|N|, K)`` array of ``log Z_N`` (NumPy, or a :mod:`dask.array`
    left on a cluster), the CSC structure ``(col_ptr, rows, values)`` of its finite entries, or
    already a :class:`lmdp.basis.SparseLogBasis` (a radius truncation writes its rows in place);
    ``strategy`` what was solved (an :class:`~lmdp.Exact` or a :class:`~lmdp.Truncated`);
    ``method`` how; ``unconverged`` the solves that missed ``tol``; ``inputs`` what a basis
    kept on a cluster needs to recompute a lost block.
    """

    log_X: Any
    strategy: Any
    method: str
    sweeps: int
    unconverged: int
    entries: int
    dask_workers: Optional[int] = None
    inputs: tuple = ()


def task_sources(model: LMDP):
    """Supports of the identity basis tasks of ``model`` (one per terminal state, ``q = 1`` there
    alone): CSR by task of the non-terminal rows that step into it and ``log(q_i Lambda_ik)``."""
    e = model.terminal_edges
    live = e.logc > -np.inf  # a row with q_i = 0 (reward -inf) steps nowhere: not a source
    rows, cols, logc = e.rows[live], e.cols[live], e.logc[live]
    order = np.argsort(cols, kind="stable")
    ptr = np.zeros(model.T.size + 1, np.int64)
    np.cumsum(np.bincount(cols, minlength=model.T.size), out=ptr[1:])
    return ptr, rows[order].astype(np.int64), logc[order]


def log_rhs(model: LMDP, Q_T: np.ndarray | None) -> np.ndarray:
    """``log(Q_N Lambda_NT Q_T)``, shape (|N|, K), without forming ``exp`` of large logs
    (``Q_T`` None: the identity)."""
    s = model.log_system
    e = model.terminal_edges
    r = e.rows
    K = model.T.size if Q_T is None else Q_T.shape[1]
    out = np.full((s.logb.size, K), -np.inf)
    if Q_T is None:  # task k: only terminal k; each (row, terminal) edge appears once
        out[r, e.cols] = e.logc
        return out
    with np.errstate(divide="ignore"):
        logQ = np.log(Q_T)  # (nT, K)
    vals = e.logc[:, None] + logQ[e.cols]  # (edges, K)
    return segment_logsumexp(vals, r, s.logb.size)


def sources(model: LMDP, Q_T: np.ndarray | None, logB: np.ndarray | None = None):
    """Each basis task's right-hand side by its support: CSR by task of ``(rows, log b)``."""
    if Q_T is None:
        return task_sources(model)
    if logB is None:
        unit = _unit_columns(Q_T)
        if unit is not None:  # tasks of one terminal each (q = 1 there): those of the identity, selected
            return select(*task_sources(model), unit)
    logB = log_rhs(model, Q_T) if logB is None else logB
    K = logB.shape[1]
    cols, rows = np.nonzero(np.isfinite(logB).T)
    ptr = np.zeros(K + 1, np.int64)
    np.cumsum(np.bincount(cols, minlength=K), out=ptr[1:])
    return ptr, rows.astype(np.int64), logB[rows, cols]


def _unit_columns(Q_T: np.ndarray) -> np.ndarray | None:
    """The terminal of each column of ``Q_T`` if every column is a unit vector (``q = 1`` at one
    terminal, 0 elsewhere: a subset of the identity's tasks), else None."""
    Q = np.asarray(Q_T)
    if Q.ndim != 2 or Q.shape[1] == 0:
        return None
    nz = Q != 0
    if not np.all(nz.sum(axis=0) == 1):
        return None
    at = np.argmax(nz, axis=0)
    return at.astype(np.int64) if np.all(Q[at, np.arange(Q.shape[1])] == 1.0) else None


def select(ptr: np.ndarray, rows: np.ndarray, logb: np.ndarray, todo: np.ndarray):
    """The sources of the tasks ``todo`` only (CSR by task, in that order)."""
    sel = [np.arange(ptr[k], ptr[k + 1]) for k in todo]
    new_ptr = np.concatenate([[0], np.cumsum([x.size for x in sel])]).astype(np.int64)
    idx = np.concatenate(sel) if sel else np.zeros(0, np.int64)
    return new_ptr, rows[idx], logb[idx]
