"""Element-wise accurate solution of ``x = A x + b`` for non-negative ``A`` (rho(A) < 1), ``b >= 0``.

Both (3.1.20) and the absorbing-chain systems of a policy (expected steps, absorption
probabilities) have this form. The solution is returned as ``log x`` and may span far more
than the double range: see :func:`lmdp._kernels.rescaled_gauss_seidel`.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import _kernels, _threads

#: :func:`sweep_budget` is never below this many sweeps.
SWEEPS = 2000
#: A system in sweep order is cut into this many blocks that threads sweep side by side
#: (:func:`lmdp._threads.pipelined`): a constant, so that the result never depends on the number
#: of threads ...
SWEEP_BLOCKS = 4
#: ... each of at least this many rows (a smaller system is swept by one compiled loop).
MIN_BLOCK_ROWS = 50_000


@dataclass
class PositiveSolution:
    log_x: np.ndarray
    converged: bool
    n_iter: int
    trace: np.ndarray


def support_order(indptr: np.ndarray, indices: np.ndarray, logb: np.ndarray, max_hops: int | None = None,
                  transpose=None) -> np.ndarray:
    """Rows with ``x > 0`` (a path to some ``b > 0``), ordered by hop distance to it; with
    ``max_hops``, only those within that many hops. ``transpose``: the structure's transpose
    from :func:`lmdp._kernels.transpose_structure`, when many searches share it."""
    hops = -1 if max_hops is None else min(int(max_hops), logb.size)  # no path has more hops than states
    src, passable = logb > -np.inf, np.ones(logb.size, np.bool_)
    if transpose is None:
        return _kernels.reverse_bfs_order(indptr, indices, src, passable, hops)
    return _kernels.reverse_bfs_t(transpose[0], transpose[1], src, passable, hops)[0]


def solve_positive_system(
    indptr: np.ndarray | None,
    indices: np.ndarray | None,
    logdata: np.ndarray | None,
    logb: np.ndarray,
    *,
    tol: float = 1e-12,
    max_iter: int = 100_000,
    callback: Callable[[int, float], "bool | None"] | None = None,
    order: np.ndarray | None = None,
    every: int = 10,
    first: int | None = None,
    x0: np.ndarray | None = None,
    permuted: tuple | None = None,
    workers: int | None = None,
    blocks: tuple | None = None,
) -> PositiveSolution:
    """Solve ``x = A x + b`` with ``log A`` in CSR (``logdata``) and ``log b``, in log form.

    Rows are ordered by hop distance to the support of ``b``; one log-domain Gauss-Seidel sweep
    gives a finite lower bound on every row with ``x > 0``, then rescaled Gauss-Seidel sweeps
    converge monotonically until no entry changes by more than ``tol`` (relative). Should a
    rescaled sweep overflow (the bound far too low somewhere), a log-domain sweep lifts the
    bound first. Rows without
    a path to ``b > 0`` get ``log x = -inf`` exactly.

    ``permuted`` is :func:`lmdp._kernels.permute_system` of the system in ``order``, when the
    caller keeps it (:attr:`lmdp.LMDP.ordered_system`); given both, ``indptr``, ``indices`` and
    ``logdata`` are not read (they may be None).
    ``x0`` (``log x``, indexed like ``logb``) is a lower bound to start from, e.g. an earlier
    run's result (every iterate is one).

    A system of at least ``2 * MIN_BLOCK_ROWS`` rows whose rows in ``order`` read only nearby
    rows (a grid by hop distance) is cut into up to :data:`SWEEP_BLOCKS` blocks swept side by
    side by ``workers`` threads (default: the machine's cores) with exactly the values of plain
    sweeps (:func:`lmdp._threads.pipelined`): the result does not depend on ``workers``.
    ``blocks`` is :func:`sweep_blocks` of the permuted system, when the caller keeps it.
    ``callback(k, change)`` is called after ``first`` sweeps (default ``every``), then every
    ``every`` sweeps (each call restarts the compiled loop, which rescales the system: about two
    sweeps' work); returning True stops.

    Raises
    ------
    ValueError
        If some diagonal entry is ``>= 1`` (no bounded solution).
    """
    if order is None:
        order = support_order(indptr, indices, logb)
    if permuted is None:
        permuted = _kernels.permute_system(indptr, indices, logdata, order)
    pptr, pind, plog, logdiag = permuted
    lb = logb[order]
    u = np.full(order.size, -np.inf) if x0 is None else np.array(x0, dtype=np.float64)[order]
    if not _kernels.log_sweep(pptr, pind, plog, logdiag, lb, u):
        raise ValueError("the value is unbounded: some state has q_i * P_ii >= 1 (a rewarding self-loop)")
    if blocks is None:
        blocks = sweep_blocks(pptr, pind)
    if blocks is not False:
        w = _threads.check_workers(workers)
        converged, total, trace = _pipelined_solve(permuted, lb, u, blocks, tol=tol, max_iter=max_iter,
                                                   callback=callback, every=every, first=first, workers=w)
        log_x = np.full(logb.size, -np.inf)
        log_x[order] = u
        return PositiveSolution(log_x, converged, total, trace)
    trace = np.zeros(min(max_iter, 1024))  # grown as sweeps are made, never max_iter up front
    total = 0
    status = 0
    chunk = max_iter if callback is None else every
    if callback is not None and first is not None:
        chunk = first
    while total < max_iter and status != 1:
        k_max = min(chunk, max_iter - total, 1 << 16)
        if callback is not None:
            chunk = every
        if trace.size < total + k_max + 1:
            trace = np.concatenate([trace, np.zeros(max(trace.size, k_max + 1))])
        k, status = _kernels.rescaled_gauss_seidel(pptr, pind, plog, logdiag, lb, u, tol, k_max, trace[total:])
        total += k
        if status == 2:  # the bound is far below the solution somewhere: lift it in log form first
            _kernels.log_sweep(pptr, pind, plog, logdiag, lb, u)
            trace[total] = np.inf
            total += 1
        elif status == 0 and callback is not None and total and callback(total, float(trace[total - 1])):
            break
    converged = status == 1
    log_x = np.full(logb.size, -np.inf)
    log_x[order] = u
    return PositiveSolution(log_x, bool(converged), total, trace[:total].copy())


def sweep_blocks(pptr: np.ndarray, pind: np.ndarray, min_rows: int | None = None) -> "tuple[np.ndarray, np.ndarray] | bool":
    """``(cuts, tails)`` of the blocks of a system in sweep order (:func:`lmdp._kernels.block_plan`),
    about equal in entries: :data:`SWEEP_BLOCKS` of them or fewer, each of at least ``min_rows``
    rows (default :data:`MIN_BLOCK_ROWS`); False where fewer than two such blocks can be swept
    side by side."""
    m = pptr.size - 1
    min_rows = MIN_BLOCK_ROWS if min_rows is None else int(min_rows)
    for B in range(min(SWEEP_BLOCKS, m // max(min_rows, 1)), 1, -1):
        cuts = np.searchsorted(pptr, np.linspace(0, pptr[-1], B + 1)[1:-1]).astype(np.int64)
        cuts = np.concatenate([[0], cuts, [m]]).astype(np.int64)
        if np.any(np.diff(cuts) < min_rows // 2):
            continue
        _, tails, ok = _kernels.block_plan(pptr, pind, cuts)
        if ok:
            return cuts, tails
    return False


def _pipelined_solve(permuted, lb, u, blocks, *, tol, max_iter, callback, every, first, workers):
    """:func:`solve_positive_system`'s rescaled sweeps block by block (``u``, a lower bound of
    ``log x`` in sweep order, is updated in place). Returns ``(converged, sweeps, trace)``."""
    pptr, pind, plog, logdiag = permuted
    cuts, tails = blocks
    m = u.size
    phi = u  # the bound itself, re-centred in place: u = phi + log y at the end
    a = np.empty(plog.size)
    b = np.empty(m)
    y = np.ones(m)
    parts = [(int(lo), int(hi)) for lo, hi in zip(cuts[:-1], cuts[1:])]

    def rescale() -> None:
        _threads.each(lambda p: _kernels.scale_rows(pptr, pind, plog, logdiag, lb, phi, a, b, p[0], p[1]), parts,
                      workers)

    def recentre(big: float) -> None:
        if big > 1e100:  # y only grows (the start is a lower bound): re-centre before it overflows
            _threads.each(lambda p: _kernels.recentre_rows(phi, y, p[0], p[1]), parts, workers)
            rescale()

    trace: list[float] = []
    state = {"converged": False, "report": (every if first is None else first) if callback is not None else -1}

    def done(k: int, change: float) -> bool:
        trace.append(change)
        if change <= tol:
            state["converged"] = True
            return True
        if len(trace) == state["report"]:
            state["report"] += every
            return bool(callback(len(trace), change))
        return False

    rescale()
    while len(trace) < max_iter:
        _, stopped = _threads.pipelined(lambda lo, hi: _kernels.scaled_rows(pptr, pind, a, b, phi, y, lo, hi),
                                        cuts, tails, max_sweeps=max_iter - len(trace), workers=workers, done=done,
                                        between=recentre)
        if not stopped:
            break
        # a sweep would overflow y (the bound far below the solution somewhere): lift it in log form
        np.log(y, out=y)
        phi += y
        _kernels.log_sweep(pptr, pind, plog, logdiag, lb, phi)
        trace.append(np.inf)
        y[:] = 1.0
        rescale()
    np.log(y, out=y)
    u += y
    return state["converged"], len(trace), np.asarray(trace, dtype=np.float64)


#: Systems up to this size may be factorized when their sweeps would take too long; above it a
#: sparse factorization can cost far more than the sweeps (the fill of a 3-D grid: 2 GB at 85,000
#: states), and the sweeps go on to ``max_iter`` unless they would not end by then.
FACTOR_LIMIT = 20_000


def sweep_budget(m: int, max_iter: int = 100_000) -> float:
    """Sweeps of rescaled Gauss-Seidel worth making before a factorization of an ``m``-state system.

    Up to :data:`FACTOR_LIMIT` states, about the cost of the few sparse factorizations of
    ``newton`` on a grid, ``max(2000, 20 sqrt(m))``; above it ``max_iter``.
    """
    if m > FACTOR_LIMIT:
        return float(max_iter)
    return max(float(SWEEPS), 20.0 * np.sqrt(m))


class SlowWatch:
    """A ``stable`` callback: stops the sweeps once their predicted number exceeds the budget.

    From the changes ``c_k`` it is shown (every ``every`` sweeps) it estimates the contraction per
    sweep ``rho`` over the last five reports (from the 4th report on); the sweeps still needed are those until
    ``c <= tol (1 - rho)``, the change at which the remaining error ``c rho / (1 - rho)`` is
    below ``tol``. Changes that do not shrink count as unknown until a quarter of the budget is
    spent, then as never ending.
    """

    def __init__(self, tol: float, budget: float, user: Callable[[int, float], 'bool | None'] | None):
        self.tol, self.budget, self.user = tol, budget, user
        #: sweeps before the first report and between reports: the user's callback is promised
        #: every 10; else most models end within the first 200, and a restart of the compiled
        #: loop every 100 (each costs about 8 sweeps on a 300 x 300 grid) adds about 3%
        self.first, self.every = (10, 10) if user is not None else (200, 100)
        self.seen: list[tuple[int, float]] = []
        self.slow = False

    def rho(self) -> float:
        """The contraction per sweep over the last window (1 when it cannot tell)."""
        if len(self.seen) < 4:
            return 1.0
        k1, c1 = self.seen[-1]
        back = min(5, len(self.seen) - 1)
        k0, c0 = self.seen[-1 - back]
        if not (0 < c1 < c0 and np.isfinite(c0)):
            return 1.0
        return float((c1 / c0) ** (1.0 / (k1 - k0)))

    def predicted(self) -> float:
        """Predicted total sweeps of the run (inf when not contracting)."""
        k, c = self.seen[-1]
        rho = self.rho()
        if rho >= 1.0:
            return np.inf if k >= 0.25 * self.budget else 0.0
        target = self.tol * (1.0 - rho)
        return k + max(0.0, np.log(target / c) / np.log(rho)) if c > target else float(k)

    def __call__(self, k: int, change: float) -> bool:
        if self.user is not None and self.user(k, change):
            return True
        self.seen.append((k, change))
        if len(self.seen) >= 4 and self.predicted() > self.budget:
            self.slow = True
            return True
        return False

    @staticmethod
    def rho_of(trace: np.ndarray) -> float:
        """The contraction per sweep over the last 30 sweeps of a run (0 when it cannot tell)."""
        c = trace[-30:]
        c = c[np.isfinite(c) & (c > 0)]
        if c.size < 2 or c[-1] >= c[0]:
            return 0.0
        return float((c[-1] / c[0]) ** (1.0 / (c.size - 1)))

    def accurate(self, trace: np.ndarray) -> bool:
        """After a run that met ``tol``: whether its last change also bounds the error by ``tol``.

        A last change of exactly 0 (every change below the rounding of ``log x``) is exact.
        """
        if trace.size < 40 or trace[-1] == 0.0:
            return True  # fast enough that the change is the error, or converged to rounding
        rho = self.rho_of(trace)
        return rho == 0.0 or trace[-1] * rho / (1.0 - rho) <= 10 * self.tol


@dataclass
class BasisSolution:
    """Log solutions of many positive systems sharing ``A`` (see :func:`solve_basis`)."""

    log_X: "np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]"  # dense (n, K), or CSC (ptr, rows, vals)
    sweeps: int
    unconverged: int
    entries: int  # finite entries of log_X (the regions' sizes summed)
    inputs: tuple = ()  # for a basis left on a cluster: the futures it depends on


def default_workers() -> int:
    """Threads for the compiled basis solves: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def solve_basis(s, src_ptr: np.ndarray, src_rows: np.ndarray, src_logb: np.ndarray, *, tol: float,
                max_hops: int | None = None, floor: np.ndarray | None = None, dense: bool = True,
                workers: int | None = None, max_sweeps: int = 100_000, transpose=None,
                callback: Callable[[int, int], None] | None = None) -> BasisSolution:
    """Solve ``x_k = A x_k + b_k`` for every task ``k`` of a basis, element-wise accurate in log form.

    ``s`` is the log system (``indptr``, ``indices``, ``logdata``) and ``b_k`` is given by its
    support, CSR by task (``src_ptr``, ``src_rows``, ``src_logb``). Each task is solved on its
    own region (:func:`lmdp._kernels.basis_block`): every state that reaches its support, or
    those within ``max_hops`` edges, or those whose lower bound is at least ``floor``. The tasks
    are split into blocks of columns that ``workers`` threads solve side by side (the kernel
    releases the GIL); ``callback(done, total)`` is called as blocks finish. Returns the dense
    ``(n, K)`` array of ``log x`` (``-inf`` off the regions) or, with ``dense=False``, its CSC
    structure ``(col_ptr, rows, log_x)``.
    """
    n = s.indptr.size - 1
    K = src_ptr.size - 1
    tptr, tind = _kernels.transpose_structure(s.indptr, s.indices) if transpose is None else transpose
    hops = -1 if max_hops is None else min(int(max_hops), n)  # no path has more hops than states
    fl = np.empty(0) if floor is None else np.ascontiguousarray(floor, dtype=np.float64)
    out = np.full((n, K), -np.inf, order="F") if dense else np.empty((0, 0))
    if workers is not None and (int(workers) != workers or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    workers = min(default_workers() if workers is None else int(workers), max(K, 1))
    n_blocks = 1 if workers == 1 and callback is None else min(max(K, 1), 4 * workers)
    edges = np.linspace(0, K, n_blocks + 1).astype(np.int64)

    def block(lo: int, hi: int):
        ptr = src_ptr[lo:hi + 1] - src_ptr[lo]
        a, b = src_ptr[lo], src_ptr[hi]
        return _kernels.basis_block(s.indptr, s.indices, s.logdata, tptr, tind, ptr, src_rows[a:b],
                                    src_logb[a:b], hops, fl, tol, max_sweeps, out, lo)

    if n_blocks == 1:
        parts = [block(0, K)]
        if callback is not None:
            callback(1, 1)
    else:
        pool = ThreadPoolExecutor(workers)
        try:
            futures = [pool.submit(block, lo, hi) for lo, hi in zip(edges[:-1], edges[1:])]
            for done, _ in enumerate(as_completed(futures), 1):
                if callback is not None:
                    callback(done, n_blocks)
            parts = [f.result() for f in futures]
        except BaseException:  # Ctrl-C or an error: drop the queued blocks (running ones finish)
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
    if any(p[5] for p in parts):
        raise ValueError("the value is unbounded: some state has q_i * P_ii >= 1 (a rewarding self-loop)")
    sweeps = max(int(p[3]) for p in parts)
    unconverged = sum(int(p[4]) for p in parts)
    entries = sum(int(p[0][-1]) for p in parts)
    if dense:
        return BasisSolution(out, sweeps, unconverged, entries)
    col_ptr = np.zeros(K + 1, np.int64)
    np.cumsum(np.concatenate([np.diff(p[0]) for p in parts]), out=col_ptr[1:])
    rows = np.concatenate([p[1] for p in parts])
    vals = np.concatenate([p[2] for p in parts])
    return BasisSolution((col_ptr, rows, vals), sweeps, unconverged, entries)
