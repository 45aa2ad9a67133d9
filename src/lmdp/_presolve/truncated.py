"""The truncated basis: each task solved on its region only (a hop radius, or a competitive margin)."""

from __future__ import annotations

import queue as queue_mod
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Optional

import numpy as np
from numba import njit

from .. import _kernels, _threads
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

    With ``radius`` alone the regions are known before any solve, so the basis is written
    straight into its rows (:func:`radius_basis`): its peak memory is the basis (12 bytes an
    entry) and the model, not the basis two or three times over; 10^7 states of a rooms map
    (2.2 x 10^8 entries) fit in under 8 GB. The regions' search reads the transposed structure
    of the model's log system (4 bytes an entry and 8 a state, a third of the system), which
    is kept with the model afterwards: an update of the basis
    (:meth:`lmdp.LocalHierarchicalLMDP.update`) reads the old states' predecessors from it.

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
            from ._local import log_transpose

            # the transpose is kept with the model: an update reads the old predecessors from it
            log_Z, sweeps, unconverged = radius_basis(model.log_system, ptr, rows, logb, hops, tol=tol,
                                                      workers=workers, notify=notify, transpose=log_transpose(model))
            return Raw(log_Z, self, "stable", sweeps, unconverged, int(log_Z.data.size))
        res = solve_basis(model.log_system, ptr, rows, logb, tol=tol, max_hops=hops, floor=floor, dense=False,
                          workers=workers, callback=notify)
        return Raw(res.log_X, self, "stable", int(res.sweeps), int(res.unconverged) + missed, int(res.entries))


#: tasks between two progress reports of :func:`radius_basis` (per thread)
REPORT_TASKS = 4096


@njit(cache=True, nogil=True, inline="always")
def _ball(k, tptr, tind, src_ptr, src_rows, src_logb, max_hops, dist, queue):
    """Task ``k``'s region into ``queue`` (returns its size): breadth-first from its support
    (the rows with ``b_k > 0``) along the reversed edges, the states within ``max_hops`` hops
    (``max_hops < 0``: all), in the order of :func:`lmdp._kernels.basis_block` without a floor."""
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
        tail = _kernels.enqueue_predecessors(queue[head], dist, tptr, tind, queue, tail, max_hops)
        head += 1
    return tail


@njit(cache=True, nogil=True)
def _ball_counts(tptr, tind, src_ptr, src_rows, src_logb, lo, hi, max_hops, row_count, dist, queue):
    """Adds 1 to ``row_count`` at every state of the regions of tasks ``lo .. hi - 1``; returns
    each one's state count. ``dist`` is -1 everywhere and is left so; ``queue`` scratch."""
    task_count = np.zeros(hi - lo, np.int64)
    for k in range(lo, hi):
        tail = _ball(k, tptr, tind, src_ptr, src_rows, src_logb, max_hops, dist, queue)
        for a in range(tail):
            i = queue[a]
            row_count[i] += 1
            dist[i] = -1
        task_count[k - lo] = tail
    return task_count


@njit(cache=True, nogil=True, inline="always")
def _region_solve(k, indptr, indices, logdata, tptr, tind, src_ptr, src_rows, src_logb, max_hops, tol, max_sweeps,
                  dist, loc, queue, trace):
    """Task ``k`` solved on its region (:func:`_ball`), as :func:`lmdp._kernels.basis_block` does
    without a floor: ``(m, u, sweeps, status)``, the region ``queue[:m]`` (``loc`` and ``dist`` set
    there: the caller resets them), ``u`` its ``log x`` in that order, status 1 converged, 0 out
    of sweeps, -1 unbounded (some ``q_i P_ii >= 1``)."""
    m = _ball(k, tptr, tind, src_ptr, src_rows, src_logb, max_hops, dist, queue)
    for a in range(m):
        loc[queue[a]] = a
    lbl = np.full(m, -np.inf)
    for t in range(src_ptr[k], src_ptr[k + 1]):  # the support comes first in the region
        if src_logb[t] == -np.inf:
            continue
        a = loc[src_rows[t]]
        lbl[a] = src_logb[t] if lbl[a] == -np.inf else np.logaddexp(lbl[a], src_logb[t])
    pptr, pind, plog, logdiag = _kernels._region_system(indptr, indices, logdata, queue, m, loc)
    u = np.full(m, -np.inf)
    if not _kernels.log_sweep(pptr, pind, plog, logdiag, lbl, u):
        return m, u, 0, -1
    total, status = _kernels.sweep_region(pptr, pind, plog, logdiag, lbl, u, tol, max_sweeps, 0, trace)
    return m, u, total, status


@njit(cache=True, nogil=True)
def _radius_solve(indptr, indices, logdata, tptr, tind, src_ptr, src_rows, src_logb, lo, hi, max_hops, tol,
                  max_sweeps, dist, loc, queue, trace, fill, out_ind, out_val):
    """Solve tasks ``lo .. hi - 1`` on their regions (:func:`_region_solve`), writing task ``k``'s
    ``log x`` at state ``i`` to ``out_ind[fill[i]] = k``, ``out_val[fill[i]]`` (then
    ``fill[i] += 1``). Returns ``(sweeps, unconverged, entries, status)``: status 1 if some
    ``q_i P_ii >= 1``."""
    most = 0
    entries = 0
    unconverged = 0
    for k in range(lo, hi):
        m, u, total, status = _region_solve(k, indptr, indices, logdata, tptr, tind, src_ptr, src_rows, src_logb,
                                            max_hops, tol, max_sweeps, dist, loc, queue, trace)
        if status == -1:
            return most, unconverged, entries, 1
        if status != 1:
            unconverged += 1
        if total > most:
            most = total
        entries += m
        for a in range(m):
            i = queue[a]
            p = fill[i]
            fill[i] = p + 1
            out_ind[p] = k
            out_val[p] = u[a]
            loc[i] = -1
            dist[i] = -1
    return most, unconverged, entries, 0


@njit(cache=True, nogil=True)
def _radius_columns(indptr, indices, logdata, tptr, tind, src_ptr, src_rows, src_logb, lo, hi, max_hops, tol,
                    max_sweeps, dist, loc, queue, trace, row_count):
    """Tasks ``lo .. hi - 1`` solved on their regions (:func:`_region_solve`), task by task into
    columns: ``(col_ptr, rows, vals, sweeps, unconverged, status)`` (CSC of these tasks, status 1
    if some ``q_i P_ii >= 1``), 1 added to ``row_count`` at every state of every region."""
    col_ptr = np.zeros(hi - lo + 1, np.int64)
    rows = np.empty(4096, np.int64)
    vals = np.empty(4096)
    w = 0
    most = 0
    unconverged = 0
    for k in range(lo, hi):
        m, u, total, status = _region_solve(k, indptr, indices, logdata, tptr, tind, src_ptr, src_rows, src_logb,
                                            max_hops, tol, max_sweeps, dist, loc, queue, trace)
        if status == -1:
            return col_ptr, rows, vals, most, unconverged, 1
        if status != 1:
            unconverged += 1
        if total > most:
            most = total
        if w + m > rows.size:  # grown by doubling: the regions' sizes are known only once found
            cap = max(2 * rows.size, w + m)
            r2, v2 = np.empty(cap, np.int64), np.empty(cap)
            r2[:w] = rows[:w]
            v2[:w] = vals[:w]
            rows, vals = r2, v2
        for a in range(m):
            i = queue[a]
            rows[w] = i
            vals[w] = u[a]
            w += 1
            row_count[i] += 1
            loc[i] = -1
            dist[i] = -1
        col_ptr[k - lo + 1] = w
    return col_ptr, rows[:w], vals[:w], most, unconverged, 0


@njit(cache=True, nogil=True)
def _columns_to_rows(col_ptr, rows, vals, lo, fill, out_ind, out_val):
    """Task ``lo + c``'s entries (CSC column ``c``) into the rows at ``fill[i]`` (then ``fill[i] += 1``)."""
    for c in range(col_ptr.size - 1):
        for e in range(col_ptr[c], col_ptr[c + 1]):
            i = rows[e]
            p = fill[i]
            fill[i] = p + 1
            out_ind[p] = lo + c
            out_val[p] = vals[e]


def _radius_setup(s, src_ptr: np.ndarray, max_hops: int | None, tol: float, workers: int | None, transpose=None):
    """What :func:`radius_basis` and :func:`radius_columns` start from, their arguments checked:
    ``(n, K, hops, itype, tptr, tind, parts)``: the states and tasks, the hop limit (-1: none),
    the index type of the scratch, the transposed structure (``transpose`` where the caller has
    it, :func:`lmdp._presolve._local.log_transpose`), and the tasks of each thread
    (``parts[w]`` to ``parts[w + 1]``; at most one thread a task)."""
    n = s.indptr.size - 1
    K = src_ptr.size - 1
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    if workers is not None and (int(workers) != workers or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    hops = -1 if max_hops is None else min(int(max_hops), n)
    itype = np.int32 if n < 2**31 - 1 else np.int64
    tptr, tind = _kernels.transpose_as(s.indptr, s.indices, itype) if transpose is None else transpose
    workers = max(1, min(default_workers() if workers is None else int(workers), K))
    return n, K, hops, itype, tptr, tind, np.linspace(0, K, workers + 1).astype(np.int64)


def radius_columns(s, src_ptr: np.ndarray, src_rows: np.ndarray, src_logb: np.ndarray, max_hops: int | None, *,
                   tol: float, workers: int | None = None, max_sweeps: int = 100_000):
    """:func:`radius_basis` for a few tasks (those an update solves again): the same solves, the
    same basis, in one pass over the regions instead of two.

    :func:`radius_basis` first counts each row's entries (a breadth-first pass over every
    region) so that the solves write straight into the rows: for a presolve, whose basis is
    large, that bounds the memory. For a few tasks the counting pass costs more than the
    entries it saves, so here each thread solves its range of tasks into columns of its own
    and the columns are then written into the rows (by task, as :func:`radius_basis` orders
    them). The kernel of each task is the same (:func:`_region_solve`), so are the values.

    Returns
    -------
    log_Z : SparseLogBasis
        Built without the constructor's passes over its entries (structure by construction).
    sweeps : int
        The largest sweep count of a task.
    unconverged : int
        Tasks that ran out of sweeps.
    """
    from ..basis import SparseLogBasis, _index_type

    n, K, hops, itype, tptr, tind, parts = _radius_setup(s, src_ptr, max_hops, tol, workers)
    workers = parts.size - 1
    counts = [np.zeros(n, np.int64) for _ in range(workers)]

    def solve(w: int):
        dist, loc, queue = np.full(n, -1, itype), np.full(n, -1, itype), np.empty(n, itype)
        out = _radius_columns(s.indptr, s.indices, s.logdata, tptr, tind, src_ptr, src_rows, src_logb,
                              int(parts[w]), int(parts[w + 1]), hops, tol, max_sweeps, dist, loc, queue,
                              np.empty(max_sweeps + 1), counts[w])
        if out[5]:
            raise ValueError("the value is unbounded: some state has q_i * P_ii >= 1 (a rewarding self-loop)")
        return out

    # the process's pool (lmdp._threads.each): an update solves a few tasks, and starting threads
    # for them cost a tenth of their solves' CPU time
    results = _threads.each(solve, range(workers), workers)
    row_count = counts[0]
    for c in counts[1:]:
        row_count += c
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(row_count, out=indptr[1:])
    fill = indptr[:-1].copy()
    E = int(indptr[-1])
    out_ind = np.empty(E, _index_type(K))
    out_val = np.empty(E, np.float64)
    for w, (col_ptr, rows, vals, _, _, _) in enumerate(results):  # by task: each row sorted by task
        _columns_to_rows(col_ptr, rows, vals, int(parts[w]), fill, out_ind, out_val)
    columns = np.concatenate([np.diff(r[0]) for r in results]) if results else np.zeros(0, np.int64)
    log_Z = SparseLogBasis._trusted(indptr, out_ind, out_val, (n, K), columns)
    return log_Z, max(int(r[3]) for r in results), sum(int(r[4]) for r in results)


def radius_basis(s, src_ptr: np.ndarray, src_rows: np.ndarray, src_logb: np.ndarray, max_hops: int | None, *,
                 tol: float, workers: int | None = None, notify: Notify = None, max_sweeps: int = 100_000,
                 transpose=None):
    """The basis of a radius truncation straight into its CSR by state, 12 bytes an entry.

    The regions do not depend on the solution (every state within ``max_hops`` hops of a
    task's support), so a breadth-first pass first counts each row's entries, per thread, for
    its own contiguous range of tasks. Every thread then solves its tasks (the kernel of
    :func:`lmdp._kernels.basis_block`, task by task, so the values are the same) and writes
    each task's values into the rows at its own offsets (after the threads before it): no
    CSC structure, no transpose of it, rows sorted by task. The memory is the basis itself, the
    model, and per thread four arrays over the states.

    Returns
    -------
    log_Z : SparseLogBasis
    sweeps : int
        The largest sweep count of a task.
    unconverged : int
        Tasks that ran out of sweeps.
    """
    from ..basis import SparseLogBasis, _index_type

    # each thread its own contiguous range of tasks (neighbouring tasks, regions of like size),
    # its own scratch over the states and its own count of every row's entries
    n, K, hops, itype, tptr, tind, parts = _radius_setup(s, src_ptr, max_hops, tol, workers, transpose)
    workers = parts.size - 1
    scratch = [(np.full(n, -1, itype), np.empty(n, itype)) for _ in range(workers)]
    counts = [np.zeros(n, np.int64) for _ in range(workers)]

    def count(w: int):
        return _ball_counts(tptr, tind, src_ptr, src_rows, src_logb, parts[w], parts[w + 1], hops, counts[w],
                            *scratch[w])

    if workers > 1:
        with ThreadPoolExecutor(workers) as pool:
            task_counts = list(pool.map(count, range(workers)))
    else:
        task_counts = [count(0)]
    indptr = np.zeros(n + 1, np.int64)
    for c in counts:
        indptr[1:] += c
    np.cumsum(indptr, out=indptr)
    E = int(indptr[-1])
    counted = [int(c.sum()) for c in counts]
    # thread w writes row i from indptr[i] + (the entries of the threads before it): counts -> offsets
    start = indptr[:-1].copy()
    for c in counts:
        nxt = start + c
        c[:] = start
        start = nxt
    del start, nxt
    out_ind = np.empty(E, _index_type(K))
    out_val = np.empty(E, np.float64)
    chunks = [np.append(np.arange(parts[w], parts[w + 1], REPORT_TASKS), parts[w + 1]) for w in range(workers)]
    total_chunks = sum(max(c.size - 1, 0) for c in chunks)
    reports: queue_mod.Queue = queue_mod.Queue()
    stop = threading.Event()

    def solve(w: int):
        dist, q = scratch[w]
        loc = np.full(n, -1, itype)
        trace = np.empty(max_sweeps + 1)
        most = missed = written = 0
        c = chunks[w]
        for a, b in zip(c[:-1], c[1:]):
            if stop.is_set():
                break
            sw, un, ne, status = _radius_solve(s.indptr, s.indices, s.logdata, tptr, tind, src_ptr, src_rows, src_logb,
                                           int(a), int(b), hops, tol, max_sweeps, dist, loc, q, trace, counts[w],
                                           out_ind, out_val)
            if status:
                stop.set()
                raise ValueError("the value is unbounded: some state has q_i * P_ii >= 1 (a rewarding self-loop)")
            most, missed, written = max(most, int(sw)), missed + int(un), written + int(ne)
            reports.put(1)
        return most, missed, written

    if workers == 1 and notify is None:
        results = [solve(0)]
    else:
        pool = ThreadPoolExecutor(workers)
        try:
            futures = [pool.submit(solve, w) for w in range(workers)]
            done = 0
            while not all(f.done() for f in futures) or not reports.empty():
                try:
                    reports.get(timeout=0.05)
                except queue_mod.Empty:
                    continue
                done += 1
                if notify is not None:
                    notify(done, total_chunks)
            results = [f.result() for f in futures]
        except BaseException:  # Ctrl-C or an error: the threads stop after their current chunk
            stop.set()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown()
    if [r[2] for r in results] != counted or not np.array_equal(counts[-1], indptr[1:]):
        # never expected: the counted regions are those solved
        raise RuntimeError("radius_basis: the counted regions differ from the solved ones")  # pragma: no cover
    del counts, scratch, tptr, tind
    log_Z = SparseLogBasis(indptr, out_ind, out_val, (n, K))
    log_Z._keep_column_counts(np.concatenate(task_counts) if task_counts else np.zeros(0, np.int64))  # counted above
    return log_Z, max(r[0] for r in results), sum(r[1] for r in results)
