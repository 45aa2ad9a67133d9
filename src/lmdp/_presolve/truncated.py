"""The truncated basis: each task solved on its region only (a hop radius, or a competitive margin)."""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Optional

import numpy as np
from numba import njit

from .. import _kernels
from .._positive import default_workers, solve_basis, solve_positive_system
from ..model import LMDP
from ._common import Notify, Raw, sources
from .._validate import check_count, check_tol

__all__ = ["Truncated"]


@dataclass(frozen=True)
class Truncated:
    """Solve each basis task only where it can matter, ``z = 0`` beyond: the basis is stored by
    its entries (:class:`lmdp.basis.SparseLogBasis`), 12 bytes each.

    Parameters
    ----------
    margin : float, optional
        Competitive truncation, in nats: solve task ``k`` only where its desirability is at
        least ``exp(-margin)`` times that of all basis tasks together, ``z_all = Z_N 1`` (one
        extra solve), and set it to 0 beyond. Each state keeps only the tasks that can matter
        there, so the cost follows the tasks' regions, not ``n K``. See Notes.
    radius : int, optional
        Truncate every task to the states within ``radius`` hops of its sources (the states
        that step into its terminal). The values near the boundary of a neighbourhood are
        slightly low (paths that leave it are cut).

    Notes
    -----
    At least one of ``margin`` and ``radius``; with both, a state must pass both tests.

    With ``margin``, task ``k``'s region grows from its terminal and a state joins it when a
    lower bound of ``z_k`` there is at least ``exp(-margin) z_all`` (first the bound of one
    sweep, then, for the states that failed, one update from the solved region). If beyond the
    region ``z_k <= c exp(-margin) z_all``, then ``0 <= z_k - z_k^trunc <= c exp(-margin) z_all``
    everywhere: the truncated paths are those that leave the region, and from there on ``z_k``
    is at most that fraction of ``z_all``. Since membership is tested on lower bounds, ``c`` is
    a small factor above 1 (2 to 4 measured on grid worlds). A blend with weights ``w >= 0``
    then has relative error at most ``c exp(-margin) K max(w) / min(w)``; for blends that put
    little weight near some states, :meth:`lmdp.MultitaskLMDP.solve_task` notices by its
    residual check and solves the task flat instead.

    Examples
    --------
    >>> import lmdp
    >>> model = lmdp.GridWorld.open(30, 30, goal=(0, 0)).to_lmdp()
    >>> basis = lmdp.presolve(model, lmdp.Truncated(radius=5))
    >>> basis.method, basis.truncated, basis.entries < model.N.size
    ('stable', True, True)
    """

    margin: Optional[float] = None
    radius: Optional[int] = None

    def __post_init__(self):
        if self.margin is None and self.radius is None:
            raise ValueError("Truncated needs margin= (nats) or radius= (hops)")
        if self.radius is not None:
            object.__setattr__(self, "radius", check_count("radius", self.radius, 0))
        if self.margin is not None:
            if isinstance(self.margin, (str, complex)) or not np.isrealobj(self.margin):
                raise TypeError(f"margin must be a positive number of nats, got {self.margin!r}")
            object.__setattr__(self, "margin", check_tol("margin", self.margin))

    @property
    def label(self) -> str:
        """``"radius R"`` or ``"margin M"`` (the radius first when both are set)."""
        return f"radius {self.radius}" if self.radius is not None else f"margin {self.margin:g}"

    def _inputs(self, model: LMDP, Q_T: np.ndarray | None, tol: float):
        """The tasks' sources, the hop limit, the margin's floor of ``log z`` and the unconverged
        count of its solve of all tasks together (shared with :class:`lmdp.OnDask`)."""
        s = model.log_system
        ptr, rows, logb = sources(model, Q_T)
        floor, missed = None, 0
        if self.margin is not None:
            logb_all = np.full(s.logb.size, -np.inf)
            np.logaddexp.at(logb_all, rows, logb)
            z_all = solve_positive_system(s.indptr, s.indices, s.logdata, logb_all, tol=tol)
            floor = z_all.log_x - self.margin
            missed = 0 if z_all.converged else 1
        hops = None if self.radius is None else min(self.radius, s.logb.size)  # no path has more hops than states
        return ptr, rows, logb, hops, floor, missed

    def _solve(self, model: LMDP, Q_T: np.ndarray | None, *, tol: float, workers: int | None,
               notify: Notify) -> Raw:
        ptr, rows, logb, hops, floor, missed = self._inputs(model, Q_T, tol)
        if floor is None:  # radius only: the regions are known in advance, the rows written in place
            log_Z, sweeps, unconverged = radius_basis(model.log_system, ptr, rows, logb, hops, tol=tol,
                                                      workers=workers, notify=notify)
            return Raw(log_Z, self, "stable", sweeps, unconverged, int(log_Z.data.size))
        res = solve_basis(model.log_system, ptr, rows, logb, tol=tol, max_hops=hops, floor=floor, dense=False,
                          workers=workers, callback=notify)
        return Raw(res.log_X, self, "stable", int(res.sweeps), int(res.unconverged) + missed, int(res.entries))


#: entries of one block of tasks in :func:`radius_basis` (16 bytes each while the block is in flight)
BLOCK_ENTRIES = 1 << 22


@njit(cache=True, nogil=True)
def _ball_counts(tptr, tind, src_ptr, src_rows, src_logb, max_hops, row_count):
    """The region of every task of a radius truncation (the states within ``max_hops`` reversed
    edges of its support, exactly those :func:`lmdp._kernels.basis_block` solves on without a
    floor): adds 1 to ``row_count`` at each of its states and returns each task's state count."""
    n = tptr.size - 1
    K = src_ptr.size - 1
    dist = np.full(n, -1, np.int64)
    queue = np.empty(n, np.int64)
    task_count = np.zeros(K, np.int64)
    for k in range(K):
        tail = 0
        for t in range(src_ptr[k], src_ptr[k + 1]):
            s = src_rows[t]
            if src_logb[t] == -np.inf or dist[s] >= 0:
                continue
            dist[s] = 0
            queue[tail] = s
            tail += 1
        head = 0
        while head < tail:
            i = queue[head]
            head += 1
            if max_hops < 0 or dist[i] < max_hops:
                for e in range(tptr[i], tptr[i + 1]):
                    p = tind[e]
                    if dist[p] < 0:
                        dist[p] = dist[i] + 1
                        queue[tail] = p
                        tail += 1
        for a in range(tail):
            i = queue[a]
            row_count[i] += 1
            dist[i] = -1
        task_count[k] = tail
    return task_count


@njit(cache=True, nogil=True)
def _scatter(col_ptr, rows, vals, col0, fill, out_ind, out_val):
    """Write a block of CSC columns (tasks ``col0 ..``) into the CSR rows at their fill positions."""
    for k in range(col_ptr.size - 1):
        for e in range(col_ptr[k], col_ptr[k + 1]):
            i = rows[e]
            p = fill[i]
            fill[i] = p + 1
            out_ind[p] = col0 + k
            out_val[p] = vals[e]


def radius_basis(s, src_ptr: np.ndarray, src_rows: np.ndarray, src_logb: np.ndarray, max_hops: int | None, *,
                 tol: float, workers: int | None = None, notify: Notify = None, max_sweeps: int = 100_000):
    """The basis of a radius truncation straight into its CSR by state, 12 bytes an entry.

    The regions do not depend on the solution (every state within ``max_hops`` hops of a
    task's support), so one breadth-first pass counts each row's entries first; the tasks are
    then solved in blocks of about :data:`BLOCK_ENTRIES` entries (``workers`` threads, a few
    blocks in flight) and each block is written into the rows as it comes back, in task
    order, so that the columns of a row are sorted. The peak memory is the basis itself plus
    the model and a few blocks, instead of the CSC structure, its concatenation and its
    transpose side by side. The values are those of :func:`lmdp._positive.solve_basis` (the
    same kernel, task by task).

    Returns
    -------
    log_Z : SparseLogBasis
    sweeps : int
        The largest sweep count of a task.
    unconverged : int
        Tasks that ran out of sweeps.
    """
    from ..basis import SparseLogBasis, _index_type

    n = s.indptr.size - 1
    K = src_ptr.size - 1
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    hops = -1 if max_hops is None else min(int(max_hops), n)
    tptr, tind = _kernels.transpose_structure(s.indptr, s.indices)
    row_count = np.zeros(n, np.int64)
    task_count = _ball_counts(tptr, tind, src_ptr, src_rows, src_logb, hops, row_count)
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(row_count, out=indptr[1:])
    del row_count
    E = int(indptr[-1])
    out_ind = np.empty(E, _index_type(K))
    out_val = np.empty(E, np.float64)
    fill = indptr[:-1].copy()
    workers = min(default_workers() if workers is None else int(workers), max(K, 1))
    n_blocks = min(max(K, 1), max(4 * workers, -(-E // BLOCK_ENTRIES)))
    cum = np.concatenate([[0], np.cumsum(task_count)])
    edges = np.unique(np.concatenate([[0, K], np.searchsorted(cum, np.linspace(0, E, n_blocks + 1)[1:-1])]))
    edges = edges[(edges >= 0) & (edges <= K)]
    n_blocks = edges.size - 1
    fl, none = np.empty(0), np.empty((0, 0))

    def block(lo: int, hi: int):
        a, b = src_ptr[lo], src_ptr[hi]
        return _kernels.basis_block(s.indptr, s.indices, s.logdata, tptr, tind, src_ptr[lo:hi + 1] - a,
                                    src_rows[a:b], src_logb[a:b], hops, fl, tol, max_sweeps, none, 0)

    sweeps = unconverged = 0
    pool = ThreadPoolExecutor(max(workers, 1))
    pending: deque = deque()
    nxt = 0
    try:
        while nxt < n_blocks and len(pending) <= workers:
            pending.append((int(edges[nxt]), pool.submit(block, int(edges[nxt]), int(edges[nxt + 1]))))
            nxt += 1
        done = 0
        while pending:
            lo, fut = pending.popleft()
            col_ptr, rows, vals, most, missed, status = fut.result()
            del fut
            if nxt < n_blocks:
                pending.append((int(edges[nxt]), pool.submit(block, int(edges[nxt]), int(edges[nxt + 1]))))
                nxt += 1
            if status:
                raise ValueError("the value is unbounded: some state has q_i * P_ii >= 1 (a rewarding self-loop)")
            _scatter(col_ptr, rows, vals, lo, fill, out_ind, out_val)
            del col_ptr, rows, vals
            sweeps, unconverged = max(sweeps, int(most)), unconverged + int(missed)
            done += 1
            if notify is not None:
                notify(done, n_blocks)
    except BaseException:  # Ctrl-C or an error: drop the queued blocks (running ones finish)
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    if not np.array_equal(fill, indptr[1:]):  # pragma: no cover - the count and the kernel disagree
        raise RuntimeError("radius_basis: the counted regions differ from the solved ones")
    del fill
    return SparseLogBasis(indptr, out_ind, out_val, (n, K)), sweeps, unconverged
