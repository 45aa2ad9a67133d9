"""Compiled composition of a presolved basis (Algorithm 2) and its residual check, one pass each.

A new task's desirability is the blend ``z_N = Z_N w``. The basis is kept row-scaled,
``Z_N = diag(exp(s)) Zr`` with ``s`` the row maxima of ``log Z_N`` (so ``Zr`` lies in
``[0, 1]``), and a blend is ``log z_i = s_i + shift + log (Zr w)_i``: one read of ``Zr`` and
one ``log`` per state (:func:`compose_dense`, :func:`compose_sparse`).

The residual of the blend against the task's Bellman equation (3.1.21), the one
:func:`lmdp.solve` reports (``max_i |log z_i - log (Q Lambda z)_i|`` over the valued states),
is computed in the same scaling: with ``a_i = (Zr w)_i`` and the per-basis coefficients
``C_ij = exp(log(q_i Lambda_ij) + s_j - s_i)`` (at most 1 for an exact basis: ``z_i >= q_i
Lambda_ij z_j`` column by column),

    ``log z_i - log (Q Lambda z)_i = log(a_i / (beta_i + sum_j C_ij a_j))``,
    ``beta_i = exp(log b_i - s_i - shift)``

so the check is one sparse product over ``P``'s entries, one division per state and a
logarithm only for the rows that are off by more than 1e-7 (:func:`residual`). Every term is
non-negative, so the sum is accurate to rounding wherever ``a_i`` is a normal number; rows where
it is not (``a_i <= 1e-280``, a coefficient the scaling cannot represent, a huge terminal term)
are computed by the exact log-domain sum of :func:`lmdp._kernels.log_bellman` instead.

A batch of tasks (:meth:`lmdp.MultitaskLMDP.solve_tasks`) is one matrix product per block of
tasks, each task then finished and checked by the same kernels.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from itertools import pairwise

import numpy as np
import scipy.sparse as sp
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from ._kernels import row_logsumexp
from ._threads import each, row_parts

_NEG_INF = -np.inf
#: ``(Zr w)_i`` at or below this is recomputed by an exact log-sum-exp (cancellation, subnormals).
TINY = 1e-290
#: The scaled residual sum is used where ``a_i`` exceeds this (else the exact log-domain row).
FAST_FLOOR = 1e-280
#: A row whose ratio ``a_i / (Q Lambda z)_i`` is within this of 1 has a residual below 1.0000001e-7:
#: below ``ACCEPT_RESIDUAL`` (1e-6) without computing its logarithm.
NEAR_ONE = 1e-7
#: Coefficients ``C_ij`` above ``exp(CLIP)`` make their row use the exact path.
CLIP = 20.0
#: ``z`` for :func:`finish` where only ``V`` is wanted (a task of a batch).
NO_Z = np.zeros(0)
_FM = {"reassoc", "contract"}  # reassociation (vectorised dots), fused multiply-add: no change of meaning


@dataclass(frozen=True)
class Composer:
    """What a basis precomputes for composition: the row scaling, the scaled basis and the check's coefficients."""

    s: np.ndarray  # row maxima of log Z_N (0 where a row is all -inf)
    es: np.ndarray  # exp(s) (0 or inf where it is not representable: z is then exp(u))
    Zr: object  # C-ordered ndarray (n, K), or a scipy CSR matrix (a truncated basis)
    C: np.ndarray | None  # exp(logdata + s_j - s_i) on the log system's entries (None: not built)
    indptr: np.ndarray
    indices: np.ndarray  # int32
    logdata: np.ndarray
    rowfast: np.ndarray  # rows whose coefficients are all representable
    runs: np.ndarray  # (r0, r1, k0): rows r0..r1-1 are the consecutive states k0, k0+1, ...
    every: np.ndarray  # all True: no mask
    plain: np.ndarray  # rowfast rows without terminal edges: the vectorised path of the check
    runs_by_task: tuple | None  # a truncated basis by task and runs of consecutive rows (blend_runs), or None
    dia: tuple | None  # (offsets, Cd, pad): the system by diagonals, where it has few (grids), else None
    parts: tuple = ()  # the row ranges the passes are cut into, one per core (:class:`Part`)
    span: tuple | None = None  # (first, last): the smallest and largest column of each row of the log system
    reach: int = 0  # the most rows between a row and a column of it (span's)
    between: np.ndarray | None = None  # (k, 2): the row ranges of the parts outside their inner rows
    grid: tuple | None = None  # (offsets, mask, pc): the check in z over every state (:func:`_grid_layout`), or None
    fused_parts: int = 0  # parts of :func:`compose_parts` (its dispatch is cheap: finer), 0: ``parts``'


@dataclass(frozen=True)
class Part:
    """Rows ``[lo, hi)`` of a :class:`Composer`'s passes, run by one thread (:mod:`lmdp._threads`):
    its ``runs`` of consecutive states and its share of ``runs_by_task``, cut at ``lo`` and
    ``hi``, and its ``inner`` rows, whose check reads only this part's values (checked in the
    blend's own pass; the check of the others needs the neighbouring parts' values)."""

    lo: int
    hi: int
    runs: np.ndarray
    by_task: tuple | None
    inner: np.ndarray  # [[lo', hi')] (int64, shape (1, 2); lo' = hi' where no row is inner)


def row_scaling(L) -> tuple[np.ndarray, object]:
    """``(s, Zr)`` for a dense ``log Z_N`` (ndarray) or a :class:`lmdp.basis.SparseLogBasis`."""
    if isinstance(L, np.ndarray):
        r = np.max(L, axis=1, initial=-np.inf)
        s = np.where(np.isfinite(r), r, 0.0)
        Zr = np.empty(L.shape)  # C order: each state's K weights contiguous, one streaming read per blend
        with np.errstate(under="ignore"):
            np.exp(np.subtract(L, s[:, None], out=Zr), out=Zr)
        return s, Zr
    s = L.row_reduce(np.maximum, L.data, -np.inf)
    s[~np.isfinite(s)] = 0.0
    with np.errstate(under="ignore"):
        Zr = sp.csr_matrix((np.exp(L.data - s[L.rows()]), L.indices, L.indptr), shape=L.shape)
    return s, Zr


def composer(model, L) -> Composer:
    """The :class:`Composer` of a local basis ``L`` of ``model``."""
    s, Zr = row_scaling(L)
    sysm = model.log_system
    C, rowfast = _coefficients(sysm.indptr, sysm.indices, sysm.logdata, s, CLIP)
    with np.errstate(over="ignore", under="ignore"):
        es = np.exp(s)
    N = model.N
    starts = np.concatenate([[0], np.flatnonzero(np.diff(N) != 1) + 1]).astype(np.int64)
    runs = np.stack([starts, np.append(starts[1:], N.size), N[starts]], axis=1) if N.size else np.zeros((0, 3), np.int64)
    plain = rowfast.copy()
    plain[model.terminal_edges.rows] = False
    runs = np.ascontiguousarray(runs, dtype=np.int64)
    by_task = None if isinstance(Zr, np.ndarray) else _runs_by_task(Zr)
    grid = _grid_layout(model, sysm)
    # what a new task's pass reads once each, side by side on huge pages (:func:`_slab`): the
    # composer's own arrays, which every path (and the plan) shares, not copies of them
    first, rest = _slab(np.zeros(0) if by_task is None else by_task[4], [s, es] + ([] if grid is None else [grid[2]]))
    s, es = rest[0], rest[1]
    if by_task is not None:
        by_task = (*by_task[:4], first)
    if grid is not None:
        grid = (grid[0], grid[1], rest[2])
    dia = _diagonals(sysm.indptr, sysm.indices, C)
    span = _span(sysm.indptr, sysm.indices, None if dia is None else dia[0])
    parts = tuple(_part(int(lo), int(hi), runs, by_task, span) for lo, hi in pairwise(row_parts(N.size)))
    return Composer(s, es, Zr, C, sysm.indptr, sysm.indices.astype(np.int32), sysm.logdata, rowfast, runs,
                    np.ones(N.size, dtype=bool), plain, by_task, dia, parts, span,
                    int(np.max(np.maximum(np.arange(N.size) - span[0], span[1] - np.arange(N.size)), initial=0)),
                    _between(parts), grid,
                    row_parts(N.size, min_rows=FUSED_MIN_ROWS, per_core=FUSED_PARTS_PER_CORE).size - 1)


#: Parts per core of :func:`compose_parts` at most (a part costs it an atomic step, not a dispatch: more
#: of them balance the threads' load better), each of at least this many rows.
FUSED_PARTS_PER_CORE = 8
FUSED_MIN_ROWS = 4096


#: The check in z over every state (:func:`grid_ratios`) where a row's entries lie at most at this
#: many offsets from its state (a mask bit each).
MAX_GRID_OFFSETS = 8


def _grid_layout(model, sysm):
    """``(offsets, mask, pc)`` where every row ``i`` of the task's system has one coefficient for all its
    entries, those into N and the terminal edges (``q_i Lambda_ij = pc_i`` for every ``j``: a grid's
    uniform passive dynamics), and its entries lie at a few offsets from its state in the full state
    numbering (``j = N_i + offsets[d]`` where bit ``d`` of ``mask[i]`` is set); None otherwise.

    Then ``(Q Lambda z)_i = pc_i sum_d z_{N_i + offsets[d]}`` over every state, terminal ones
    included (their ``z_T`` is the task's right-hand side, eq. 3.1.21): the check reads the
    blend's ``z`` itself, one coefficient and a mask byte per row, not a coefficient per entry."""
    N, m = model.N, sysm.indptr.size - 1
    e = model.terminal_edges
    rows = np.concatenate([np.repeat(np.arange(m), np.diff(sysm.indptr)), e.rows])
    if rows.size == 0:
        return None
    logc = np.concatenate([sysm.logdata, e.logc])
    off = np.concatenate([N[sysm.indices], model.T[e.cols]]) - N[rows]
    lp = np.full(m, -np.inf)
    np.maximum.at(lp, rows, logc)
    offsets = np.unique(off)
    if offsets.size > MAX_GRID_OFFSETS or not np.array_equal(logc, lp[rows]):
        return None
    mask = np.zeros(m, dtype=np.uint8)
    np.bitwise_or.at(mask, rows, (1 << np.searchsorted(offsets, off)).astype(np.uint8))
    with np.errstate(under="ignore"):
        return offsets.astype(np.int64), mask, np.exp(lp)


def _between(parts: tuple) -> np.ndarray:
    """The rows of ``parts`` outside their inner rows, as ranges ``(k, 2)`` (by row)."""
    r = [(lo, hi) for p in parts for lo, hi in ((p.lo, int(p.inner[0, 0])), (int(p.inner[0, 1]), p.hi)) if hi > lo]
    return np.array(r, dtype=np.int64).reshape(-1, 2)


def _span(indptr: np.ndarray, indices: np.ndarray, offsets: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(first, last)``: the smallest and the largest column of each row (the row itself where it has none)
    that the check reads; with the ``offsets`` of a system stored by its main diagonals, every row's
    column on each of them too (the diagonal kernels read it, zero coefficient or not), within ``[0, m)``."""
    m = indptr.size - 1
    first, last = np.arange(m), np.arange(m)
    has = np.flatnonzero(np.diff(indptr) > 0)
    if has.size:
        first[has] = np.minimum.reduceat(indices, indptr[has])
        last[has] = np.maximum.reduceat(indices, indptr[has])
    if offsets is not None and offsets.size and m:
        rows = np.arange(m)
        np.minimum(first, np.clip(rows + int(offsets.min()), 0, m - 1), out=first)
        np.maximum(last, np.clip(rows + int(offsets.max()), 0, m - 1), out=last)
    return first, last


def whole(c: Composer) -> Part:
    """All the rows of ``c``'s passes as one :class:`Part`."""
    return _part(0, c.s.size, c.runs, c.runs_by_task, c.span)


def cut(c: Composer, k: int) -> Composer:
    """The composer ``c`` with its passes cut into ``k`` parts (whatever the machine's cores)."""
    edges = np.linspace(0, c.s.size, k + 1).astype(np.int64)
    parts = tuple(_part(int(lo), int(hi), c.runs, c.runs_by_task, c.span) for lo, hi in pairwise(edges))
    return replace(c, parts=parts, between=_between(parts), fused_parts=0)


def _cut_runs(row0: np.ndarray, length: np.ndarray, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The runs of rows ``[row0, row0 + length)`` cut to ``[lo, hi)``: ``(kept, new row0, new length)``."""
    a = np.maximum(row0, lo)
    b = np.minimum(row0 + length, hi)
    kept = np.flatnonzero(b > a)
    return kept, a[kept], (b - a)[kept]


def _part(lo: int, hi: int, runs: np.ndarray, by_task, span=None) -> Part:
    """The :class:`Part` of rows ``[lo, hi)`` (``span``: :func:`_span` of the log system, for its ``inner`` rows)."""
    kept, r0, n = _cut_runs(runs[:, 0], runs[:, 1] - runs[:, 0], lo, hi)
    my_runs = np.ascontiguousarray(np.stack([r0, r0 + n, runs[kept, 2] + (r0 - runs[kept, 0])], axis=1)
                                   if kept.size else np.zeros((0, 3), np.int64), dtype=np.int64)
    mine = None
    if by_task is not None:
        task_ptr, row0, start, length, data = by_task
        kept, a, n = _cut_runs(row0, length, lo, hi)
        task = np.repeat(np.arange(task_ptr.size - 1), np.diff(task_ptr))[kept]
        ptr = np.zeros(task_ptr.size, dtype=np.int64)
        np.cumsum(np.bincount(task, minlength=task_ptr.size - 1), out=ptr[1:])
        mine = (ptr, a.astype(np.int64), (start[kept] + (a - row0[kept])).astype(np.int64), n.astype(np.int64), data)
    inner = (lo, lo) if span is None else _inner(lo, hi, *span)
    return Part(lo, hi, my_runs, mine, np.array([inner], dtype=np.int64))


def _inner(lo: int, hi: int, first: np.ndarray, last: np.ndarray) -> tuple[int, int]:
    """The rows ``[lo', hi')`` around the middle of ``[lo, hi)`` whose rows of the system have every
    column in ``[lo, hi)`` (their check needs no other part's values; empty where the middle row's
    does not)."""
    inside = (first[lo:hi] >= lo) & (last[lo:hi] < hi)
    mid = (hi - lo) // 2
    if hi <= lo or not inside[mid]:
        return lo, lo
    out_head, out_tail = np.flatnonzero(~inside[:mid]), np.flatnonzero(~inside[mid:])
    return (lo + (int(out_head[-1]) + 1 if out_head.size else 0),
            lo + mid + (int(out_tail[0]) if out_tail.size else hi - lo - mid))


#: A truncated basis is blended by runs (:func:`blend_runs`) when its runs are at least this long on average.
MIN_RUN = 4.0


def _runs_by_task(Zr: sp.csr_matrix):
    """``(task_ptr, row0, start, length, data)``: each task's entries of the scaled basis as runs of
    consecutive rows (row ``row0[r] + j`` has ``data[start[r] + j]``), the runs of task ``k`` being
    ``task_ptr[k]:task_ptr[k + 1]``; None when the runs are short (no gain over the rows' CSR)."""
    Zc = Zr.tocsc()
    Zc.sort_indices()
    rows, K = Zc.indices.astype(np.int64), Zc.shape[1]
    if rows.size == 0:
        return None
    col = np.repeat(np.arange(K), np.diff(Zc.indptr))
    new = np.ones(rows.size, dtype=bool)  # an entry that starts a run: a new task, or not the next row
    new[1:] = (col[1:] != col[:-1]) | (rows[1:] != rows[:-1] + 1)
    start = np.flatnonzero(new)
    if rows.size / start.size < MIN_RUN:
        return None
    length = np.diff(np.append(start, rows.size))
    task_ptr = np.zeros(K + 1, dtype=np.int64)
    np.cumsum(np.bincount(col[start], minlength=K), out=task_ptr[1:])
    return task_ptr, rows[start], start.astype(np.int64), length.astype(np.int64), np.ascontiguousarray(Zc.data)


#: Entries off the main diagonals at one offset on at least this many consecutive rows are summed
#: as a segment (vectorised), the others one by one.
MIN_SEGMENT = 8
#: The check stores the system's main diagonals (those holding an entry in at least half of the rows,
#: at most this many: a grid's five) as arrays, when they hold at least 3/4 of the entries.
MAX_DIAGONALS = 9


def _diagonals(indptr: np.ndarray, indices: np.ndarray, C: np.ndarray):
    """``(offsets, Cd, pad, ex_rows, ex_cols, ex_C, sg_ptr, sg_row, sg_len, sg_col, sg_start, sg_C)``:
    ``Cd[d, i] = C_ij`` for ``j = i + offsets[d]`` on the main diagonals (0 where there is no
    entry); the other entries as segments of consecutive rows at one offset (a grid's rows
    beside a terminal state, whose neighbours' row numbers shift by one: ``C_ij`` for ``i = sg_row[g]
    + t``, ``j = sg_col[g] + t``, ``t < sg_len[g]``, in ``sg_C[sg_start[g] + t]``; the segments cut
    at multiples of :data:`CHECK_BLOCK` rows and listed by block, ``sg_ptr``) where they are at
    least :data:`MIN_SEGMENT` rows long; and the entries left one by one (by row). None when the
    system has no such diagonals (then the check's sparse product is by rows)."""
    m = indptr.size - 1
    rows = np.repeat(np.arange(m), np.diff(indptr))
    off = indices - rows
    offsets, which, count = np.unique(off, return_inverse=True, return_counts=True)
    main = np.flatnonzero(count >= m / 2)
    if main.size == 0 or main.size > MAX_DIAGONALS or count[main].sum() < 0.75 * C.size:
        return None
    slot = np.full(offsets.size, -1)
    slot[main] = np.arange(main.size)
    d = slot[which.ravel()]
    Cd = np.zeros((main.size, m))
    on = d >= 0
    Cd[d[on], rows[on]] = C[on]
    ex = np.flatnonzero(~on)
    order = ex[np.lexsort((rows[ex], off[ex]))]  # by offset, then row
    r, o = rows[order], off[order]
    new = np.ones(order.size, dtype=bool)
    new[1:] = (o[1:] != o[:-1]) | (r[1:] != r[:-1] + 1) | (r[1:] // CHECK_BLOCK != r[:-1] // CHECK_BLOCK)
    start = np.flatnonzero(new)
    length = np.diff(np.append(start, order.size))
    long = length >= MIN_SEGMENT
    by_row = np.argsort(r[start[long]], kind="stable")
    g0, gl = start[long][by_row], length[long][by_row]
    pos = np.repeat(g0 - np.cumsum(np.append(0, gl[:-1])), gl) + np.arange(int(gl.sum()))  # each segment's entries
    sg_C = np.ascontiguousarray(C[order[pos]])
    sg_ptr = np.zeros(m // CHECK_BLOCK + 2, dtype=np.int64)
    np.cumsum(np.bincount(r[g0] // CHECK_BLOCK, minlength=sg_ptr.size - 1), out=sg_ptr[1:])
    sg_start = np.append(0, np.cumsum(gl)[:-1]).astype(np.int64)
    single = np.ones(order.size, dtype=bool)
    single[pos] = False
    rest = np.sort(order[single])  # the entries are by row
    return (offsets[main].astype(np.int64), Cd, int(np.max(np.abs(offsets[main]))), rows[rest].astype(np.int64),
            indices[rest].astype(np.int64), np.ascontiguousarray(C[rest]), sg_ptr, r[g0].astype(np.int64),
            gl.astype(np.int64), (r[g0] + o[g0]).astype(np.int64), sg_start, sg_C)


@njit(cache=True, nogil=True)
def _coefficients(indptr, indices, logdata, s, clip):
    m = indptr.size - 1
    C = np.empty(logdata.size)
    fast = np.ones(m, np.bool_)
    for i in range(m):
        for t in range(indptr[i], indptr[i + 1]):
            x = logdata[t] + s[indices[t]] - s[i]
            if x > clip:
                fast[i] = False
                x = clip
            C[t] = np.exp(x)
    return C, fast


@njit(cache=True, nogil=True, fastmath=_FM)
def blend_dense(Zr, w, acc, lo, hi, base=0):
    """``acc = Zr w`` on the rows ``[lo, hi)``: one streaming read of the C-ordered scaled basis (row
    ``i`` into ``acc[i - base]``: ``base`` a buffer of these rows alone)."""
    K = w.size
    for i in range(lo, hi):
        x = 0.0
        for k in range(K):
            x += Zr[i, k] * w[k]
        acc[i - base] = x


@njit(cache=True, nogil=True, fastmath=_FM)
def blend_sparse(indptr, indices, data, w, acc, lo, hi, base=0):
    """``acc = Zr w`` on the rows ``[lo, hi)`` of a CSR ``Zr`` (a truncated basis); also the check's
    ``tot = C a`` by rows. Row ``i`` into ``acc[i - base]``."""
    for i in range(lo, hi):
        x = 0.0
        for t in range(indptr[i], indptr[i + 1]):
            x += data[t] * w[indices[t]]
        acc[i - base] = x


@njit(cache=True, nogil=True, fastmath=_FM)
def blend_runs(task_ptr, row0, start, length, data, w, acc, lo, hi, base=0):
    """``acc = Zr w`` on the rows ``[lo, hi)``, task by task, one vectorised ``acc[rows] += w_k
    Zr[rows, k]`` per run of consecutive rows (a truncated basis of a grid: each task's region
    is rows of cells); the runs given are those of these rows (:class:`Part`). Row ``i`` into
    ``acc[i - base]``."""
    acc[lo - base:hi - base] = 0.0
    for k in range(task_ptr.size - 1):
        wk = w[k]
        if wk == 0.0:
            continue
        for r in range(task_ptr[k], task_ptr[k + 1]):
            dst = acc[row0[r] - base:row0[r] - base + length[r]]
            src = data[start[r]:start[r] + length[r]]
            for j in range(dst.size):
                dst[j] += wk * src[j]


@njit(cache=True, inline="always", error_model="numpy")
def _finish_row(x, si, on, ei, shift, eshift, tau):
    """One row of :func:`finish` from its blend ``x``: ``(a_i, u_i, z_i, V_i, redo_i, odd_i)``, no
    branches (bitwise ``&`` and ``|``, selects: its loops vectorise). ``u_i = -inf``, ``a_i = 0``
    and ``z_i = 0`` off the valued rows (``on`` False), ``u_i`` NaN where ``x`` is not safely
    positive (``redo_i``: the caller recomputes the row exactly), ``odd_i`` where ``z_i`` is not a
    normal number or ``V_i`` overflows."""
    ui = si + shift + _log(x)
    off = not on
    ok = (x > TINY) & (x < np.inf)
    redo = on & (not ok)
    x = 0.0 if off else x
    ui = _NEG_INF if off else (ui if ok else np.nan)
    zi = x * (ei * eshift)  # 0 off valued
    vi = ui * tau  # -inf off valued
    odd = (ui > _NEG_INF) & ((zi <= 1e-300) | (zi >= 1e300) | (np.abs(vi) == np.inf))
    return x, ui, zi, vi, redo, odd


@njit(cache=True, nogil=True, error_model="numpy")
def finish(a, s, es, shift, eshift, tau, valued, runs, u, z, V, lo, hi, base=0):
    """From the scaled blend ``a = Zr w`` on the rows ``[lo, hi)``: ``u = s + shift + log a`` and the
    Solution's ``z`` and ``V`` at their states (``z = a exp(s) exp(shift)``, ``V = tau u``), one
    vectorised pass over each run of consecutive non-terminal states (``runs``, rows ``[r0, r1)``
    being the states ``k0, k0 + 1, ...``, cut here to ``[lo, hi)``; they cover it). Rows off
    ``valued`` get ``u = -inf``, ``a = 0`` (all True: no mask).

    Returns ``(redo, odd)``: rows whose ``a`` is not safely positive (``u`` NaN there: the caller
    recomputes them exactly), and rows whose ``V`` overflows or whose ``z`` is not a normal
    number by that product (the caller takes ``exp(u)`` there and checks ``V``). An empty ``z``:
    ``V`` alone (a task of a batch), ``odd`` the rows whose ``V`` overflows. An empty ``u``: ``z``
    and ``V`` alone, ``a`` read at ``i - base`` (a buffer of these rows: neither ``a`` nor ``u``
    kept; the same ``z``, ``V`` and counts).
    """
    redo = 0
    odd = 0
    for r in range(runs.shape[0]):
        r0, r1 = max(runs[r, 0], lo), min(runs[r, 1], hi)  # the run's rows in [lo, hi)
        if r1 <= r0:
            continue
        k0 = runs[r, 2] + (r0 - runs[r, 0])
        n = r1 - r0
        ar, sr, vr, ur, er = a[r0 - base:r1 - base], s[r0:r1], valued[r0:r1], u[r0:r1], es[r0:r1]  # slices: the
        Vo = V[k0:k0 + n]                                                                          # loops vectorise
        if u.size == 0:  # z and V alone (the same operations as below, without the stores to a and u)
            zo = z[k0:k0 + n]
            on = 0
            for j in range(n):
                on += vr[j]
            if on == n:  # every row valued (the usual case): the same values without the mask's selects
                for j in range(n):
                    _, _, zo[j], Vo[j], r_, o_ = _finish_row(ar[j], sr[j], True, er[j], shift, eshift, tau)
                    redo, odd = redo + r_, odd + o_
            else:
                for j in range(n):
                    _, _, zo[j], Vo[j], r_, o_ = _finish_row(ar[j], sr[j], vr[j], er[j], shift, eshift, tau)
                    redo, odd = redo + r_, odd + o_
            continue
        if z.size == 0:
            for j in range(n):  # no branches (bitwise & and |, selects)
                x = ar[j]
                ui = sr[j] + shift + _log(x)
                off = not vr[j]
                ok = (x > TINY) & (x < np.inf)
                redo += vr[j] & (not ok)
                ar[j] = 0.0 if off else x
                ui = _NEG_INF if off else (ui if ok else np.nan)  # NaN where the caller recomputes
                ur[j] = ui
                vi = ui * tau
                odd += (ui > _NEG_INF) & (np.abs(vi) == np.inf)
                Vo[j] = vi
            continue
        zo = z[k0:k0 + n]
        for j in range(n):
            ar[j], ur[j], zo[j], Vo[j], r_, o_ = _finish_row(ar[j], sr[j], vr[j], er[j], shift, eshift, tau)
            redo, odd = redo + r_, odd + o_
    return redo, odd


# fdlibm's __ieee754_log (error below 1 ulp) without its special cases, so that it vectorises:
# for normal positive x only (the callers select other values away).
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_LG1, _LG2, _LG3 = 6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01
_LG4, _LG5 = 2.222219843214978396e-01, 1.818357216161805012e-01
_LG6, _LG7 = 1.531383769920937332e-01, 1.479819860511658591e-01


@intrinsic
def _bits(typingctx, x):
    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.IntType(64))
    return types.int64(types.float64), codegen


@intrinsic
def _double(typingctx, b):
    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.DoubleType())
    return types.float64(types.int64), codegen


@njit(cache=True, inline="always", error_model="numpy")
def _log(x):
    """``log(x)`` for a normal positive double, within 1 ulp (fdlibm); any bits in, no exception out."""
    b = _bits(x)
    kb = (b - 0x3FE6A09E667F3BCD + (1023 << 52)) >> 52  # exponent of x / sqrt(1/2), biased: never negative
    m = _double(b - ((kb - 1023) << 52))  # in [sqrt(1/2), sqrt(2))
    k = _double(kb + 0x4330000000000000) - (4503599627370496.0 + 1023.0)  # kb - 1023 as a double, exactly
    f = m - 1.0
    t = f / (2.0 + f)
    z = t * t
    w = z * z
    r = z * (_LG1 + w * (_LG3 + w * (_LG5 + w * _LG7))) + w * (_LG2 + w * (_LG4 + w * _LG6))
    hfsq = 0.5 * f * f
    return k * _LN2_HI - ((hfsq - (t * (hfsq + r) + k * _LN2_LO)) - f)


@njit(cache=True, nogil=True, error_model="numpy")
def log_array(x, out):
    """:func:`_log` of every entry (normal positive values only)."""
    for i in range(x.size):
        out[i] = _log(x[i])
    return out


@njit(cache=True, nogil=True)
def _exact_row(i, indptr, indices, logdata, logb_i, u):
    """``log(exp(logb_i) + sum_j exp(logdata_ij + u_j))`` (as :func:`lmdp._kernels.log_bellman`)."""
    mx, acc = row_logsumexp(indptr[i], indptr[i + 1], logdata, np.zeros(0), indices, u, 1.0, logb_i)
    return _NEG_INF if mx == _NEG_INF else mx + np.log(acc)


@njit(cache=True, nogil=True, fastmath={"contract"})
def _five(Cd, at, a_pad, out, lo, hi):
    """``out = sum_d Cd[d, lo:hi] * a_pad[at[d]:at[d] + hi - lo]`` over five diagonals in one pass, the
    terms added in the order ``d = 0, 1, ..., 4`` (as :func:`sum_dia`'s loop by diagonal: the same bits)."""
    n = hi - lo
    c0, c1, c2, c3, c4 = Cd[0, lo:hi], Cd[1, lo:hi], Cd[2, lo:hi], Cd[3, lo:hi], Cd[4, lo:hi]
    x0, x1, x2 = a_pad[at[0]:at[0] + n], a_pad[at[1]:at[1] + n], a_pad[at[2]:at[2] + n]
    x3, x4 = a_pad[at[3]:at[3] + n], a_pad[at[4]:at[4] + n]
    for i in range(n):
        t = c0[i] * x0[i]
        t = t + c1[i] * x1[i]
        t = t + c2[i] * x2[i]
        t = t + c3[i] * x3[i]
        out[i] = t + c4[i] * x4[i]


@njit(cache=True, nogil=True, fastmath=_FM)
def sum_dia(offsets, Cd, pad, ex_rows, ex_cols, ex_C, sg_ptr, sg_row, sg_len, sg_col, sg_start, sg_C, a_pad, tot, lo,
            hi, base=0):
    """:func:`blend_sparse` of the check (``tot = C a``) on the rows ``[lo, hi)`` for a system stored
    by its main diagonals (:func:`_diagonals`), ``tot_i = sum_d Cd[d, i] a[i + offsets[d]]``
    (``a_pad``: ``a`` with ``pad`` zeros on each side; vectorised, no gathers), then the segments
    that cross these rows (vectorised too), then the other entries given (``ex_*``, those of
    these rows) one by one. Each row's sum is in the same order whatever ``lo`` and ``hi``. Row
    ``i``'s sum goes to ``tot[i - base]`` (``base``: a buffer of the block's rows alone)."""
    if hi <= lo:
        return
    out = tot[lo - base:hi - base]  # slices: the loops vectorise
    if offsets.size == 5:  # a grid's: one pass, the five products summed in the order of the loop below
        _five(Cd, offsets + (pad + lo), a_pad, out, lo, hi)
    else:
        out[:] = 0.0
        for d in range(offsets.size):
            o = offsets[d] + pad + lo
            c, x = Cd[d, lo:hi], a_pad[o:o + hi - lo]
            for i in range(out.size):
                out[i] += c[i] * x[i]
    for blk in range(lo // CHECK_BLOCK, (hi - 1) // CHECK_BLOCK + 1):
        for g in range(sg_ptr[blk], sg_ptr[blk + 1]):
            r0, r1 = max(sg_row[g], lo), min(sg_row[g] + sg_len[g], hi)
            if r1 <= r0:
                continue
            k, j = sg_start[g] + r0 - sg_row[g], sg_col[g] + r0 - sg_row[g] + pad
            dst, src, x = tot[r0 - base:r1 - base], sg_C[k:k + r1 - r0], a_pad[j:j + r1 - r0]
            for t in range(dst.size):
                dst[t] += src[t] * x[t]
    for t in range(ex_rows.size):
        tot[ex_rows[t] - base] += ex_C[t] * a_pad[ex_cols[t] + pad]


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc"})
def ratios(a, tot, valued, plain, odd, lo, hi, base=0):
    """On the rows ``[lo, hi)``: the extremes ``(n, low, high)`` of ``ratio_i = a_i / (Q Lambda z)_i``
    (scaled) over the plain rows (no terminal edge, coefficients representable) where ``a_i`` is
    a normal number (1 if none, vectorised); the valued rows that need more (:func:`odd_rows`:
    the others, and those off by more than ``NEAR_ONE``) are listed in ``odd[lo - base:lo - base
    + n]``. Row ``i``'s sum is ``tot[i - base]``."""
    ar, vr, pr = a[lo:hi], valued[lo:hi], plain[lo:hi]
    tr, flag = tot[lo - base:hi - base], odd[lo - base:hi - base]  # first a 0/1 flag per row
    low = high = _bits(1.0)  # the extremes by their bits: positive doubles order as their bits, and an
    count = 0                # integer min/max reduction vectorises (a float one does not in numba)
    for i in range(ar.size):  # no branches (bitwise & and |, selects): the loop vectorises
        ai, t = ar[i], tr[i]
        fine = vr[i] & pr[i] & (ai > FAST_FLOOR)
        ratio = _bits(ai / t if fine else 1.0)  # a >= 0 by now (signed rows refilled): t >= 0, ratio > 0 or +inf
        low = min(low, ratio)
        high = max(high, ratio)
        f = vr[i] & ((not fine) | (abs(ai - t) > NEAR_ONE * t))
        flag[i] = f
        count += f
    n = 0
    if count:
        for i in range(flag.size):
            if flag[i]:
                flag[n] = lo + i  # n <= i: never overwrites a flag still to be read
                n += 1
    return n, _double(low), _double(high)


#: Rows per block of :func:`dia_ratios`: its sums and ratios stay in the core's cache between the two.
CHECK_BLOCK = 4096


@njit(cache=True, nogil=True, error_model="numpy")
def dia_ratios(offsets, Cd, pad, ex_rows, ex_cols, ex_C, sg_ptr, sg_row, sg_len, sg_col, sg_start, sg_C, a_pad, a, tot,
               valued, plain, odd, lo, hi):
    """:func:`sum_dia` and then :func:`ratios` on the rows ``[lo, hi)``, block by block of
    :data:`CHECK_BLOCK` rows, each block's sums and flags in buffers of its own that stay in the
    core's cache (``ex_*`` are these rows' other entries, by row). Returns ``ratios``' ``(n,
    low, high)``, the odd rows in ``odd[lo:lo + n]``; ``tot`` gets the sums of those rows alone
    (what :func:`odd_rows` reads)."""
    n = 0
    low, high = 1.0, 1.0
    if hi <= lo:
        return n, low, high
    width = min(CHECK_BLOCK, hi - lo)
    sums, flags = np.empty(width), np.empty(width, np.int64)
    e0 = 0
    for b0 in range(lo, hi, CHECK_BLOCK):
        b1 = min(b0 + CHECK_BLOCK, hi)
        e1 = e0
        while e1 < ex_rows.size and ex_rows[e1] < b1:
            e1 += 1
        sum_dia(offsets, Cd, pad, ex_rows[e0:e1], ex_cols[e0:e1], ex_C[e0:e1], sg_ptr, sg_row, sg_len, sg_col,
                sg_start, sg_C, a_pad, sums, b0, b1, b0)
        e0 = e1
        k, lb, hb = ratios(a, sums, valued, plain, flags, b0, b1, b0)
        low, high = min(low, lb), max(high, hb)
        for t in range(k):  # the block's odd rows after the earlier blocks'
            i = flags[t]
            odd[lo + n + t] = i
            tot[i] = sums[i - b0]
        n += k
    return n, low, high


@njit(cache=True, nogil=True, error_model="numpy")
def odd_rows(rows, indptr, indices, logdata, rowfast, logb, s, shift, u, a, tot, rounding):
    """``(lo, hi, worst, beyond, lost)`` over the rows :func:`ratios` left: a terminal edge (its
    term ``exp(log b_i - s_i - shift)`` added here), a value lost (``u = -inf``), a scaled value
    that is not a normal number or a coefficient the scaling cannot hold (the exact log-domain
    row), or a residual above ``NEAR_ONE``."""
    lo, hi = 1.0, 1.0
    worst = beyond = 0.0
    lost = 0
    for i in rows:
        ui = u[i]
        if not ui > _NEG_INF:
            lost += 1
            continue
        ai = a[i]
        xb = logb[i] - s[i] - shift
        if rowfast[i] and ai > FAST_FLOOR and not xb >= 600.0:
            tb = tot[i] + (np.exp(xb) if xb > -745.2 else 0.0)
            ratio = ai / tb  # inf where tb is 0: G_i = -inf
            lo, hi = min(lo, ratio), max(hi, ratio)
            if abs(ai - tb) <= NEAR_ONE * tb:
                continue
            d = abs(np.log(ratio))
        else:
            d = abs(ui - _exact_row(i, indptr, indices, logdata, logb[i], u))
            worst = max(worst, d)
        beyond = max(beyond, d - rounding * abs(ui))
    return lo, hi, worst, beyond, lost


@njit(cache=True, error_model="numpy")  # keeps the GIL: a helper returning from the last task takes it later
def terminal_weights(r, tau, T, z, V, w):
    """A new task's terminal rewards ``r`` in one pass, for :meth:`lmdp.MultitaskLMDP.solve_task`
    with one basis task per terminal state: the weights ``w = exp(u_T - shift)`` (``u_T = r /
    tau``, ``shift`` its largest entry: (4.1.1) scaled so that huge or tiny rewards stay
    representable), and the terminal entries of the Solution's arrays, ``z[T] = exp(u_T)`` and
    ``V[T] = r`` exactly. Returns ``(status, shift, finite, logged)``: ``status`` 1 where an
    entry is NaN or ``+inf``, 2 where every one is ``-inf``, 3 where ``r / tau`` overflows
    (nothing written in these three), else 0;
    ``finite``: every reward is finite; ``logged``: a finite reward's weight underflows to 0
    (the blend must then be made in log form)."""
    top = _NEG_INF
    for i in range(r.size):
        x = r[i]
        if not x < np.inf:  # NaN or +inf
            return 1, 0.0, False, False
        top = max(top, x / tau)
    if top == _NEG_INF:
        return 2, 0.0, False, False
    if top == np.inf:  # a finite reward over the temperature beyond the double range
        return 3, 0.0, False, False
    finite, logged = True, False
    for i in range(r.size):
        x = r[i]
        ut = x / tau
        q = np.exp(ut - top)
        w[i] = q
        if ut > _NEG_INF:
            logged |= q == 0.0
        else:
            finite = False
        z[T[i]] = np.exp(ut)
        V[T[i]] = x
    return 0, top, finite, logged


def _item_pointer(context, builder, sig, args):
    """The address of ``counters[i]`` (the intrinsics' first two arguments)."""
    ty = sig.args[0]
    return cgutils.get_item_pointer(context, builder, ty, context.make_array(ty)(context, builder, args[0]), [args[1]])


@intrinsic
def _add(typingctx, counters, i, v):
    """``counters[i] += v`` as one atomic step (sequentially consistent: every write before it is
    seen by a thread that sees its result); the value before."""
    def codegen(context, builder, sig, args):
        return builder.atomic_rmw("add", _item_pointer(context, builder, sig, args), args[2], "seq_cst")
    return types.int64(counters, types.intp, types.int64), codegen


@njit(cache=True, inline="always")
def _take(counters, i):
    """``counters[i] += 1`` as one atomic step (:func:`_add`); the value before."""
    return _add(counters, i, np.int64(1))


@intrinsic
def _seen(typingctx, counters, i):
    """``counters[i]``, read as one atomic step (sequentially consistent)."""
    def codegen(context, builder, sig, args):
        return builder.load_atomic(_item_pointer(context, builder, sig, args), "seq_cst", 8)
    return types.int64(counters, types.intp), codegen


@dataclass(frozen=True)
class Plan:
    """A :class:`Composer`'s parts as flat arrays, for :func:`compose_parts` (one compiled call per
    thread, the parts taken by an atomic ticket): ``bounds`` (part ``p`` is the rows
    ``[bounds[p], bounds[p + 1])``), ``inner`` (``(k, 2)``, :attr:`Part.inner`), the blend's kind
    (0 dense, 1 by runs, 2 by rows of a CSR basis) with its arrays (``dense``; ``indptr``,
    ``indices``; ``data``; the parts' runs of :func:`blend_runs` one after another, ``ptrs[p]``
    part ``p``'s ``task_ptr`` into them) and the composer's ``between`` rows: ``owner[r]`` the
    part whose rows range ``r`` is, ``by_part`` (``(k + 1,)``) the ranges of part ``p`` from
    ``by_part[p]``, ``need[r]`` the parts (the owner and its neighbours) that must be done before
    range ``r`` is checked, and ``local``: every range reads those parts' rows alone (else the
    ranges wait for every part); ``s``, ``es``, ``pc``: the composer's row scaling and grid
    coefficients, with ``data`` in one allocation where they are large (:func:`_slab`)."""

    bounds: np.ndarray
    inner: np.ndarray
    kind: int
    dense: np.ndarray
    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    ptrs: np.ndarray
    row0: np.ndarray
    start: np.ndarray
    length: np.ndarray
    between: np.ndarray
    owner: np.ndarray
    by_part: np.ndarray
    need: np.ndarray
    local: bool
    s: np.ndarray
    es: np.ndarray
    pc: np.ndarray


def plan(c: Composer) -> Plan:
    """The :class:`Plan` of ``c``'s parts (``c.fused_parts`` of them where it says so)."""
    if c.fused_parts and c.fused_parts != len(c.parts):
        c = cut(c, c.fused_parts)
    parts = c.parts
    k = len(parts)
    bounds = np.array([p.lo for p in parts] + [parts[-1].hi if parts else 0], dtype=np.int64)
    inner = np.ascontiguousarray(np.concatenate([p.inner for p in parts]) if parts else np.zeros((0, 2)),
                                 dtype=np.int64)
    empty_i = np.zeros(0, np.int64)
    dense, indptr, indices = np.zeros((0, 0)), np.zeros(0, np.int32), np.zeros(0, np.int32)
    ptrs, row0, start, length = np.zeros((k, 1), np.int64), empty_i, empty_i, empty_i
    if isinstance(c.Zr, np.ndarray):
        kind, dense, data = 0, c.Zr, np.zeros(0)
    elif c.runs_by_task is not None:
        kind, data = 1, c.runs_by_task[4]
        sizes = np.array([p.by_task[1].size for p in parts], dtype=np.int64)
        offs = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        ptrs = np.ascontiguousarray(np.stack([p.by_task[0] + o for p, o in zip(parts, offs)]), dtype=np.int64)
        row0, start, length = (np.ascontiguousarray(np.concatenate([p.by_task[j] for p in parts]), dtype=np.int64)
                               for j in (1, 2, 3))
    else:  # the composer's arrays themselves (their index type: no copy, and no wrap past 2**31 entries)
        kind, data = 2, c.Zr.data
        indptr, indices = c.Zr.indptr, c.Zr.indices
    between = np.ascontiguousarray(c.between, dtype=np.int64).reshape(-1, 2)
    owner = (np.searchsorted(bounds, between[:, 0], side="right") - 1).astype(np.int64)
    by_part = np.searchsorted(owner, np.arange(k + 1)).astype(np.int64)
    need = (np.minimum(owner + 1, k - 1) - np.maximum(owner - 1, 0) + 1).astype(np.int64)
    local = c.span is not None or not between.shape[0]
    if between.shape[0] and c.span is not None:
        first, last = c.span
        for (r0, r1), p in zip(between.tolist(), owner.tolist()):
            lo_ok, hi_ok = bounds[max(p - 1, 0)], bounds[min(p + 2, k)]
            local &= bool(r1 <= r0 or (first[r0:r1].min() >= lo_ok and last[r0:r1].max() < hi_ok))
    pc = c.grid[2] if c.grid is not None else np.zeros(0)
    return Plan(bounds, inner, kind, dense, indptr, indices, data, ptrs, row0, start, length, between, owner, by_part,
                need, local, c.s, c.es, pc)


#: Bytes from which numpy asks the kernel for huge pages (``madvise``): a new task's passes read
#: the composer's arrays (the plan shares them) once each, from memory when the cache is cold,
#: and with 4 KiB pages each page is a miss of the address translation too.
SLAB_BYTES = 4 << 20


def _slab(first: np.ndarray, rest: list) -> tuple[np.ndarray, list]:
    """Copies of float64 arrays side by side in one allocation, aligned to 2 MiB pages, where
    together they reach :data:`SLAB_BYTES` (numpy's huge pages); the arrays themselves otherwise
    (the caller keeps what it is given back, not the originals: :func:`composer`)."""
    arrays = [first] + rest
    total = sum(a.size for a in arrays)
    if 8 * total < SLAB_BYTES:
        return np.ascontiguousarray(first), rest
    huge = 1 << 18  # float64 entries of a 2 MiB page: the slab aligned and padded to whole pages
    raw = np.empty(-(-total // huge) * huge + huge)
    skip = (-raw.ctypes.data // 8) % huge
    slab = raw[skip:skip + total]
    out, at = [], 0
    for a in arrays:
        out.append(slab[at:at + a.size])
        out[-1][:] = a
        at += a.size
    return out[0], out[1:]


@njit(cache=True, nogil=True, error_model="numpy")
def compose_parts(state, kind, bounds, inner, dense, indptr, indices, data, ptrs, row0, start, length, w, a, s, es,
                  shift, eshift, tau, valued, runs, u, z, V, check, reach, offsets, mask, pc, odd, between, by_part,
                  need, local, waits, out, bout, summary):
    """The blend of every part (:class:`Plan`) and its :func:`finish` (with ``check``:
    :func:`finish_check`, the check in ``z`` of its inner rows), the parts taken one by one by
    the atomic ticket ``state[0]``: called once by each thread (:func:`lmdp._threads.side_by_side`),
    it returns when none is left. Part ``p``'s ``(redo, odd, n, low, high)`` go to ``out[p]``
    (``n, low, high`` of its inner rows' check; 0, 1, 1 without it). The rows ``between`` the
    parts (range ``r``'s check in ``bout[r]``, as :func:`grid_ratios` gives it) are checked by
    the thread that completes the last part they read (``local``: of the owner and its
    neighbours, ``need[r]`` of them, counted in ``waits[r]``, zeros on entry; else all of them,
    by the thread that completes the last part). ``state[1]`` counts the units done (parts and
    ranges); the thread that completes the last one writes ``summary = (redo, odd, n, low,
    high)`` over all of them (``n``: rows left for :func:`odd_rows`) and then sets ``state[2] =
    1``: after that nothing more is written (what :func:`settle` waits for).

    With an empty ``u`` (lean), ``z`` and ``V`` alone: each thread blends a part into a buffer
    of its own, of the part's rows (it stays in the core's cache from part to part, where the
    whole ``a`` would come from memory), and neither ``a`` nor ``u`` is written; a caller whose
    summary shows rows that need more makes the passes again in full.

    The results are bit for bit those of the passes by :class:`Part` (the same kernels on the
    same rows)."""
    k = bounds.size - 1
    lean = u.size == 0
    width = 0
    if lean:
        for q in range(k):
            width = max(width, bounds[q + 1] - bounds[q])
    blk = np.empty(width)
    while True:
        p = _take(state, 0)
        if p >= k:
            break
        lo, hi = bounds[p], bounds[p + 1]
        acc, base = (blk, lo) if lean else (a, 0)
        if kind == 0:
            blend_dense(dense, w, acc, lo, hi, base)
        elif kind == 1:
            blend_runs(ptrs[p], row0, start, length, data, w, acc, lo, hi, base)
        else:
            blend_sparse(indptr, indices, data, w, acc, lo, hi, base)
        if check:
            redo, nodd, n, low, high = finish_check(acc, s, es, shift, eshift, tau, valued, runs, u, z, V, lo, hi,
                                                    inner[p:p + 1], reach, offsets, mask, pc, odd, base)
        else:
            redo, nodd = finish(acc, s, es, shift, eshift, tau, valued, runs, u, z, V, lo, hi, base)
            n, low, high = 0, 1.0, 1.0
        out[p, 0], out[p, 1], out[p, 2], out[p, 3], out[p, 4] = redo, nodd, n, low, high
        units = 1
        if check and local:  # the ranges of this part and its neighbours whose last part this was
            for r in range(by_part[max(p - 1, 0)], by_part[min(p + 2, k)]):
                if _take(waits, r) == need[r] - 1:
                    grid_ratios(runs, offsets, mask, pc, z, valued, odd, between[r:r + 1], bout[r:r + 1])
                    units += 1
        total = k + (between.shape[0] if check and local else 0)
        if _add(state, 1, units) + units == total:  # the last unit: every value and check is written
            if check and not local and between.shape[0]:
                grid_ratios(runs, offsets, mask, pc, z, valued, odd, between, bout)
            tot = np.zeros(5)
            tot[3] = tot[4] = 1.0
            for q in range(k):
                tot[0] += out[q, 0]
                tot[1] += out[q, 1]
                tot[2] += out[q, 2]
                tot[3], tot[4] = min(tot[3], out[q, 3]), max(tot[4], out[q, 4])
            if check:
                for q in range(between.shape[0]):
                    tot[2] += bout[q, 0]
                    tot[3], tot[4] = min(tot[3], bout[q, 1]), max(tot[4], bout[q, 2])
            summary[:] = tot
            _take(state, 2)


@njit(cache=True)
def settle(state, spins):
    """Whether :func:`compose_parts` has completed (``state[2]``), waiting up to ``spins`` reads of it
    (keeping the GIL: a helper whose call returns meanwhile cannot take it from the waiting caller)."""
    for _ in range(spins):
        if _seen(state, 2):
            return True
    return _seen(state, 2) != 0


class Scratch:
    """The temporaries of one composition, kept between calls (a thread's own: see
    :meth:`lmdp.MultitaskLMDP._scratch`): fresh arrays of ``|N|`` entries cost more in page
    faults than the passes that fill them. ``a`` lies inside ``a_pad`` (``pad`` zeros each side,
    for :func:`sum_dia`)."""

    def __init__(self, m: int, pad: int):
        self.m, self.pad = m, pad
        self.a_pad = np.zeros(m + 2 * pad)
        self.a = self.a_pad[pad:pad + m]
        self.u, self.tot = np.empty(m), np.empty(m)
        self.rows = np.empty(m, dtype=np.int64)
        self._extra: Extra | None = None
        self._results: tuple | None = None
        self._w = np.empty(0)

    def results(self, k: int, nb: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(out, bout, summary)`` of :func:`compose_parts` for ``k`` parts and ``nb`` ranges between
        them, one buffer kept between calls."""
        held = self._results
        if held is None or held[0].shape[0] != k or held[1].shape[0] != nb:
            buf = np.empty(5 * k + 3 * nb + 5)
            held = (buf[:5 * k].reshape(k, 5), buf[5 * k:5 * k + 3 * nb].reshape(nb, 3), buf[5 * k + 3 * nb:])
            self._results = held
        return held

    def weights(self, K: int) -> np.ndarray:
        """A buffer of ``K`` blend weights (one task's), kept between calls."""
        if self._w.size != K:
            self._w = np.empty(K)
        return self._w

    def extra(self, n_states: int) -> Extra:
        """The further temporaries of a task of a batch (:class:`Extra`), made on first use."""
        if self._extra is None or self._extra.row.size != n_states:
            self._extra = Extra(self.m, n_states)
        return self._extra


class Extra:
    """A batch task's temporaries (:meth:`lmdp.MultitaskLMDP.solve_tasks`): its values over every
    state (``row``, where the result's row cannot take them), ``z`` (not kept) and ``logb``
    (``log b_i`` of the rows with terminal edges, set task by task; ``-inf`` on the others)."""

    def __init__(self, m: int, n_states: int):
        self.row, self.z = np.empty(n_states), np.empty(n_states)
        self.logb = np.full(m, -np.inf)


def scratch_for(c: Composer, held: Scratch | None) -> Scratch:
    """``held`` if it fits the composer ``c``, else a new :class:`Scratch`."""
    pad = 0 if c.dia is None else c.dia[2]
    if held is None or held.m != c.s.size or held.pad != pad:
        held = Scratch(c.s.size, pad)
    return held


def check_rows(c: Composer, sc: Scratch, valued: np.ndarray, ranges: np.ndarray, z: np.ndarray | None = None) -> list:
    """The check's sparse product and ratios on the row ranges ``ranges`` (``(k, 2)``, disjoint;
    :func:`dia_ranges`, or :func:`blend_sparse` and :func:`ratios` by rows): ``(lo, n, low, high)``
    for each, the rows left for :func:`odd_rows` in ``sc.rows[lo:lo + n]`` (their sums in
    ``sc.tot``). Reads ``sc.a`` at the columns of these rows. With ``z`` (the blend's over every
    state, terminal ones included, every valued one a normal number; ``c.grid`` not None): the
    check in ``z`` itself (:func:`grid_ratios`), the sums of the rows left not computed
    (:func:`conclude` with ``sums=False``)."""
    out = np.empty((ranges.shape[0], 3))
    if z is not None:
        grid_ratios(c.runs, *c.grid, z, valued, sc.rows, ranges, out)
    elif c.dia is not None:
        dia_ranges(*c.dia, sc.a_pad, sc.a, sc.tot, valued, c.plain, sc.rows, ranges, out)
    else:
        for r, (lo, hi) in enumerate(ranges):
            blend_sparse(c.indptr, c.indices, c.C, sc.a, sc.tot, lo, hi)
            out[r] = ratios(sc.a, sc.tot, valued, c.plain, sc.rows, lo, hi)
    return [(lo, int(n), low, high) for (lo, _), (n, low, high) in zip(ranges.tolist(), out.tolist())]


@njit(cache=True, nogil=True, fastmath=_FM)
def csr_rows(rows, indptr, indices, C, a, tot):
    """``tot_i = sum_j C_ij a_j`` (:func:`blend_sparse`'s sum) for the listed rows only."""
    for i in rows:
        x = 0.0
        for t in range(indptr[i], indptr[i + 1]):
            x += C[t] * a[indices[t]]
        tot[i] = x


#: Rows per block of :func:`grid_ratios` (its sums stay in the core's first cache).
GRID_BLOCK = 1024


@njit(cache=True, nogil=True)
def _five_masked(z, at, w, mb, tb):
    """``tb[j] = sum_d z[at[d] + j]`` over the bits ``d`` of ``mb[j]`` set, five offsets, added in the
    order of ``d`` from 0 as :func:`grid_ratios`' masked sums by offset are (the same bits), in one
    pass (selects: vectorised)."""
    z0, z1, z2 = z[at[0]:at[0] + w], z[at[1]:at[1] + w], z[at[2]:at[2] + w]
    z3, z4 = z[at[3]:at[3] + w], z[at[4]:at[4] + w]
    for j in range(w):
        m = mb[j]
        x = z0[j] if m & 1 else 0.0
        x = x + (z1[j] if m & 2 else 0.0)
        x = x + (z2[j] if m & 4 else 0.0)
        x = x + (z3[j] if m & 8 else 0.0)
        tb[j] = x + (z4[j] if m & 16 else 0.0)


@njit(cache=True, nogil=True, error_model="numpy")
def finish_check(a, s, es, shift, eshift, tau, valued, runs, u, z, V, lo, hi, inner, reach, offsets, mask, pc, odd,
                 base=0):
    """:func:`finish` on the rows ``[lo, hi)`` and :func:`grid_ratios` on their inner rows ``inner =
    [[i0, i1)]`` in one pass, block by block: the check of a row follows as soon as every row it
    reads (within ``reach`` rows of it) is finished, so its ``z`` is still in the core's cache.
    Returns ``finish``'s ``(redo, odd)`` and the check's ``(n, low, high)``, the rows it left in
    ``odd[i0:i0 + n]`` (as one :func:`grid_ratios` call on the inner rows would). ``base``, an
    empty ``u``: as :func:`finish`'s."""
    redo = nodd = n = 0
    low = high = 1.0
    i0, i1 = inner[0, 0], inner[0, 1]
    rng, res = np.empty((1, 2), np.int64), np.empty((1, 3))
    done = i0  # the inner rows checked so far: [i0, done)
    step = max(GRID_BLOCK, reach)
    for b0 in range(lo, hi, step):
        b1 = min(b0 + step, hi)
        r, o = finish(a, s, es, shift, eshift, tau, valued, runs, u, z, V, b0, b1, base)
        redo += r
        nodd += o
        upto = i1 if b1 == hi else min(i1, b1 - reach)  # rows whose reads are all finished
        if upto > done:
            rng[0, 0], rng[0, 1] = done, upto
            grid_ratios(runs, offsets, mask, pc, z, valued, odd, rng, res)
            k = int(res[0, 0])
            for t in range(k):  # after the earlier blocks' rows (k rows from done: never overwritten)
                odd[i0 + n + t] = odd[done + t]
            n += k
            low, high = min(low, res[0, 1]), max(high, res[0, 2])
            done = upto
    return redo, nodd, n, low, high


@njit(cache=True, inline="always", error_model="numpy", fastmath={"contract"})
def _ratio(zi, g, on):
    """A row of :func:`grid_ratios`: the bits of ``z_i / g_i`` where the row is valued (``on``) and
    both are normal numbers (of 1 elsewhere), and whether the row needs more (valued, and not
    both normal or off by more than ``NEAR_ONE``); no branches."""
    fine = on & (zi > 1e-300) & (zi < 1e300) & (g > 1e-300) & (g < 1e300)
    return _bits(zi / g if fine else 1.0), on & ((not fine) | (abs(zi - g) > NEAR_ONE * g))


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
def grid_ratios(runs, offsets, mask, pc, z, valued, odd, ranges, out):
    """The check in ``z`` over every state (:func:`_grid_layout`): on each row range ``ranges[r] =
    (lo, hi)``, ``ratio_i = z_i / (pc_i sum_d z_{N_i + offsets[d]})`` (the sum over the bits of
    ``mask[i]``, in the order of ``d``) for the valued rows where both are normal numbers, its
    extremes ``(n, low, high)`` in ``out[r]``; the valued rows that need more (the others, and
    those off by more than ``NEAR_ONE``) listed in ``odd[lo:lo + n]``. ``runs``: the rows' states
    (:class:`Composer`), ``z`` the whole state space's (terminal states: the task's ``z_T``).
    Vectorised by blocks of :data:`GRID_BLOCK` rows of a run (masked sums, then the ratios)."""
    S = z.size
    lo_off, hi_off = offsets[0], offsets[-1]
    t = np.empty(GRID_BLOCK)
    for r in range(ranges.shape[0]):
        lo, hi = ranges[r, 0], ranges[r, 1]
        n = 0
        low = high = _bits(1.0)
        if hi > lo:
            q0 = np.searchsorted(runs[:, 1], lo, side="right")  # the first run that ends after lo
            for q in range(q0, runs.shape[0]):
                r0, r1, k0 = max(runs[q, 0], lo), min(runs[q, 1], hi), runs[q, 2] + max(lo - runs[q, 0], 0)
                if r1 <= r0:
                    break
                for b0 in range(r0, r1, GRID_BLOCK):
                    b1 = min(b0 + GRID_BLOCK, r1)
                    k = k0 + (b0 - r0)
                    w = b1 - b0
                    tb, mb, pb, vb, zb = t[:w], mask[b0:b1], pc[b0:b1], valued[b0:b1], z[k:k + w]
                    inside = k + lo_off >= 0 and k + w - 1 + hi_off < S
                    count = full = 0
                    if inside and offsets.size == 5:
                        for j in range(w):
                            full += (mb[j] == 31) & vb[j]
                    if full == w:  # every row valued, with all five terms (an open grid's): one pass
                        at = k + offsets
                        z0, z1, z2 = z[at[0]:at[0] + w], z[at[1]:at[1] + w], z[at[2]:at[2] + w]
                        z3, z4 = z[at[3]:at[3] + w], z[at[4]:at[4] + w]
                        for j in range(w):  # the sum in _five_masked's order: the same bits
                            ratio, f = _ratio(zb[j], pb[j] * ((((z0[j] + z1[j]) + z2[j]) + z3[j]) + z4[j]), True)
                            low = min(low, ratio)
                            high = max(high, ratio)
                            tb[j] = f
                            count += f
                    else:
                        if inside and offsets.size == 5:  # a grid's: the five masked terms in one pass
                            _five_masked(z, k + offsets, w, mb, tb)
                        elif inside:
                            tb[:] = 0.0
                            for d in range(offsets.size):
                                bit = np.uint8(1 << d)
                                zd = z[k + offsets[d]:k + offsets[d] + w]
                                for j in range(w):
                                    tb[j] += zd[j] if mb[j] & bit else 0.0
                        else:  # a block at the ends of the state numbering: reads checked one by one
                            tb[:] = 0.0
                            for d in range(offsets.size):
                                bit = np.uint8(1 << d)
                                for j in range(w):
                                    kk = k + j + offsets[d]
                                    if mb[j] & bit and 0 <= kk < S:
                                        tb[j] += z[kk]
                        for j in range(w):  # no branches: the loop vectorises
                            ratio, f = _ratio(zb[j], pb[j] * tb[j], vb[j])
                            low = min(low, ratio)
                            high = max(high, ratio)
                            tb[j] = f
                            count += f
                    if count:
                        for j in range(w):
                            if tb[j] != 0.0:
                                odd[lo + n] = b0 + j
                                n += 1
        out[r, 0], out[r, 1], out[r, 2] = n, _double(low), _double(high)


@njit(cache=True, nogil=True, error_model="numpy")
def dia_ranges(offsets, Cd, pad, ex_rows, ex_cols, ex_C, sg_ptr, sg_row, sg_len, sg_col, sg_start, sg_C, a_pad, a, tot,
               valued, plain, odd, ranges, out):
    """:func:`dia_ratios` on each row range ``ranges[r] = (lo, hi)`` (its share of the other
    entries ``ex_*``, all of them by row, found here), its ``(n, low, high)`` in ``out[r]``."""
    for r in range(ranges.shape[0]):
        lo, hi = ranges[r, 0], ranges[r, 1]
        e0, e1 = np.searchsorted(ex_rows, lo), np.searchsorted(ex_rows, hi)
        n, low, high = dia_ratios(offsets, Cd, pad, ex_rows[e0:e1], ex_cols[e0:e1], ex_C[e0:e1], sg_ptr, sg_row, sg_len,
                                  sg_col, sg_start, sg_C, a_pad, a, tot, valued, plain, odd, lo, hi)
        out[r, 0], out[r, 1], out[r, 2] = n, low, high


def conclude(c: Composer, logb: np.ndarray | Callable[[], np.ndarray], shift: float, u: np.ndarray, rounding: float,
             sc: Scratch, done: list, sums: bool = True) -> tuple[float, float, int]:
    """:func:`residual`'s result from the checks of row ranges, ``done`` a list of ``(lo, n, low,
    high)`` (:func:`check_rows` of rows from ``lo``, together every valued row once): their
    extremes, and :func:`odd_rows` over the rows they left (their scaled sums computed here
    first where the checks did not, ``sums=False``). ``logb`` may be a function that returns
    it: called only where rows are left."""
    lo, hi = min(d[2] for d in done), max(d[3] for d in done)
    odd = [sc.rows[d[0]:d[0] + d[1]] for d in done if d[1]]
    worst = beyond = 0.0
    if odd:
        rows = np.concatenate(odd)
        if not sums:
            csr_rows(rows, c.indptr, c.indices, c.C, sc.a, sc.tot)
        if callable(logb):
            logb = logb()
        lo2, hi2, worst, beyond, lost = odd_rows(rows, c.indptr, c.indices, c.logdata, c.rowfast, logb,
                                                  c.s, shift, u, sc.a, sc.tot, rounding)
        if lost:
            return np.inf, np.inf, int(lost)
        lo, hi = min(lo, lo2), max(hi, hi2)
    with np.errstate(divide="ignore"):
        return max(worst, float(np.log(hi)), -float(np.log(lo))), float(beyond), 0


def residual(c: Composer, logb: np.ndarray, shift: float, u: np.ndarray, a: np.ndarray, valued: np.ndarray,
             rounding: float, scratch: Scratch | None = None, parts: tuple | None = None) -> tuple[float, float, int]:
    """``(residual, beyond, lost)`` of a blend, as :func:`lmdp.solve._residual` defines them.

    ``u`` (``-inf`` off ``valued``) and ``a`` come from :func:`finish` (with the exact rows filled
    in: ``a_i = exp(u_i - s_i - shift)`` there). ``beyond`` is the largest ``|u_i - G_i| -
    rounding |u_i|`` over the rows off by more than ``NEAR_ONE`` (0 if none): every other row is
    below ``ACCEPT_RESIDUAL`` anyway. Three passes: the sparse product (by diagonals where the
    system has few, :class:`Composer`) and the ratios of the plain rows (vectorised), both by
    :class:`Part` on the machine's cores (:func:`check_rows`; by diagonals: block by block,
    :func:`dia_ratios`), then the few rows left (:func:`odd_rows`, :func:`conclude`). The
    temporaries are ``scratch``'s (new ones without it). ``parts``: other :class:`Part` than
    ``c.parts`` (:func:`whole`: one pass, for a thread that checks one task of many).
    """
    sc = scratch_for(c, scratch)
    if a is not sc.a:
        sc.a[:] = a
    parts = c.parts if parts is None else parts
    done = each(lambda p: check_rows(c, sc, valued, np.array([[p.lo, p.hi]], dtype=np.int64))[0], parts)
    return conclude(c, logb, shift, u, rounding, sc, done)
