"""The log system of a model changed in a few rows, read where it is needed without being
written whole (:meth:`lmdp.LocalHierarchicalLMDP.update`).

A changed model whose states are the old ones renumbered by a monotone map (removed states
dropped, new ones inserted) and whose rows are the old rows, their columns renumbered, except
at a few states ``redo`` (the rows built again): its system of (3.1.20) is the old system
renumbered except at those rows. :class:`PatchedSystem` keeps the old system, the maps and the
rows built again, and answers what an update of a truncated basis asks of the new system:

- :meth:`PatchedSystem.reached_terminals`: the terminals that the rows within ``hops`` steps
  of some states step into (the test (b) of :func:`lmdp._presolve._update._moved`);
- :meth:`PatchedSystem.solve`: tasks solved on their regions, by :func:`.truncated.radius_columns`
  on the system of the union of their regions alone (the states within ``hops`` hops of
  their sources), copied out of the old system and the rows built again.

The copy keeps every row's entries in their order and numbers the states of the union in the
order of the whole system (a monotone renumbering), so a region's breadth-first order, its
system and the sweeps over it are those of :func:`.truncated.radius_basis` on the whole
changed system: the same numbers, to the last bit. The work is that of the regions, not of
the model (whose arrays the changed model writes only when something reads them).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..model import LMDP, LogSystem
from .truncated import radius_columns

__all__ = ["PatchedSystem", "log_transpose"]


def log_transpose(model: LMDP) -> tuple[np.ndarray, np.ndarray]:
    """The transposed structure of ``model.log_system`` (:func:`lmdp._kernels.transpose_as`, int32
    rows where they fit), computed once and kept with the model: a radius presolve makes it
    for its regions, an update reads the predecessors of the old states from it."""
    from .. import _kernels

    tr = model.__dict__.get("_nn_transpose")
    if tr is None:
        s = model.log_system
        n = s.indptr.size - 1
        tr = _kernels.transpose_as(s.indptr, s.indices, np.int32 if n < 2**31 - 1 else np.int64)
        model.__dict__["_nn_transpose"] = tr
    return tr


class PatchedSystem:
    """The log system of ``new``, made from ``old``'s where ``new``'s rows are ``old``'s rows
    renumbered (``new_of_old``, monotone over the kept states) except at the states ``rows``,
    whose rows of ``P`` are given (CSR ``r_ptr``, ``r_ind``, ``r_val``, columns in the new
    numbering; every row that differs, and every row with a successor whose terminal flag
    changed). Models without transition rewards.

    Parameters
    ----------
    old, new : LMDP
        The models (``new``'s ``P`` is not read).
    new_of_old, old_of_new : ndarray of int
        The state maps (-1: none).
    rows : ndarray of int
        The new states whose rows are given, sorted.
    r_ptr, r_ind, r_val : ndarray
        Their rows of ``P``.
    """

    def __init__(self, old: LMDP, new: LMDP, new_of_old: np.ndarray, old_of_new: np.ndarray, rows: np.ndarray,
                 r_ptr: np.ndarray, r_ind: np.ndarray, r_val: np.ndarray) -> None:
        s = old.log_system
        self.o_ptr, self.o_ind, self.o_log = s.indptr, s.indices, s.logdata
        self.o_tptr, self.o_tind = log_transpose(old)
        e = old.terminal_edges  # by row (terminal_edge_entries writes them row by row): searched, not indexed
        self.ot_row, self.ot_col, self.ot_logc = e.rows, e.cols, e.logc
        self.n_N, self.n_T = new.N.size, new.T.size
        maps = _state_maps(np.ascontiguousarray(new_of_old, dtype=np.int64), old.terminal, new.terminal, old.N.size,
                           old.T.size, self.n_N, self.n_T)
        self.nN_of_oN, self.oN_of_nN, self.nT_of_oT, self.oT_of_nT = maps
        # the rows given, as rows of the log system: log(q_i P_ij) as LMDP.log_system writes them
        # (the same numpy operations on the same numbers), split into the part over N (finite
        # entries) and the edges into T (every one, as terminal_edges keeps them)
        rows = np.asarray(rows, np.int64)
        nt = ~new.terminal[rows]
        lens = np.diff(r_ptr)
        rd_rows = rows[nt]
        self.rd = np.searchsorted(new.N, rd_rows)  # their positions in N (sorted, as rows)
        self.rd_at = np.full(self.n_N, -1, np.int64)
        self.rd_at[self.rd] = np.arange(self.rd.size)
        sel = np.repeat(nt, lens)
        cols = r_ind[sel].astype(np.int64)
        owner = np.repeat(np.arange(self.rd.size), lens[nt])
        u = new.rewards[rd_rows] / new.temperature
        with np.errstate(divide="ignore"):
            c = u[owner] + np.log(r_val[sel])
        to_T = new.terminal[cols]
        keep = ~to_T & (c > -np.inf)
        self.r_ptr = np.zeros(self.rd.size + 1, np.int64)
        np.cumsum(np.bincount(owner[keep], minlength=self.rd.size), out=self.r_ptr[1:])
        self.r_ind, self.r_log = np.searchsorted(new.N, cols[keep]), c[keep]
        self.rt_ptr = np.zeros(self.rd.size + 1, np.int64)
        np.cumsum(np.bincount(owner[to_T], minlength=self.rd.size), out=self.rt_ptr[1:])
        self.rt_row, self.rt_col, self.rt_logc = owner[to_T], np.searchsorted(new.T, cols[to_T]), c[to_T]
        # the predecessors through the rows given: their entries over N by column
        order = np.argsort(self.r_ind, kind="stable")  # by column, rows increasing within one
        self.rp_col = self.r_ind[order]
        self.rp_row = self.rd[np.repeat(np.arange(self.rd.size), np.diff(self.r_ptr))[order]]
        # the old tasks' sources (task_sources of old): CSR by old terminal
        live = e.logc > -np.inf
        o_cols = e.cols[live]
        srt = np.argsort(o_cols, kind="stable")
        self.os_ptr = np.zeros(old.T.size + 1, np.int64)
        np.cumsum(np.bincount(o_cols, minlength=old.T.size), out=self.os_ptr[1:])
        self.os_rows, self.os_logc = e.rows[live][srt], e.logc[live][srt]

    # ------------------------------------------------------------------ what an update asks
    def reached_terminals(self, start: np.ndarray, hops: int) -> np.ndarray:
        """Mask over the new terminals: those that a row within ``hops`` steps (-1: any) of the new
        non-terminal states ``start`` (positions in N) steps into with ``q P > 0``."""
        hit, ok = _forward_hits(np.asarray(start, np.int64), int(hops), self.o_ptr, self.o_ind, self.nN_of_oN,
                                self.oN_of_nN, self.rd_at, self.r_ptr, self.r_ind, self.ot_row, self.ot_col,
                                self.ot_logc, self.nT_of_oT, self.rt_ptr, self.rt_col, self.rt_logc, self.n_T)
        if not ok:
            raise RuntimeError(_INCOMPLETE)  # pragma: no cover - a caller's mistake
        return hit

    def sources(self, tasks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`._common.task_sources` of the new model, of ``tasks`` (new terminal positions)
        only, in that order: CSR by task of the source rows (positions in N) and their
        ``log(q_i P_ik)``."""
        tasks = np.asarray(tasks, np.int64)
        slot = np.full(self.n_T, -1, np.int64)
        slot[tasks] = np.arange(tasks.size)
        o = self.oT_of_nT[tasks]
        have = np.flatnonzero(o >= 0)
        lens = self.os_ptr[o[have] + 1] - self.os_ptr[o[have]]
        at = np.repeat(self.os_ptr[o[have]] - np.cumsum(lens) + lens, lens) + np.arange(int(lens.sum()))
        k_rows = self.nN_of_oN[self.os_rows[at]]
        k_task = np.repeat(have, lens)
        keep = k_rows >= 0
        keep[keep] = self.rd_at[k_rows[keep]] < 0  # a row given has its own edges, below
        r_task = slot[self.rt_col]
        mine = (r_task >= 0) & (self.rt_logc > -np.inf)
        task = np.concatenate([k_task[keep], r_task[mine]])
        row = np.concatenate([k_rows[keep], self.rd[self.rt_row[mine]]])
        logc = np.concatenate([self.os_logc[at][keep], self.rt_logc[mine]])
        srt = np.lexsort((row, task))  # by task, rows increasing: the order of task_sources
        ptr = np.zeros(tasks.size + 1, np.int64)
        np.cumsum(np.bincount(task, minlength=tasks.size), out=ptr[1:])
        return ptr, row[srt], logc[srt]

    def solve(self, tasks: np.ndarray, hops: int, *, tol: float, workers: int | None):
        """Tasks ``tasks`` (new terminal positions) solved on their regions within ``hops`` hops of
        their sources, as :func:`.truncated.radius_columns` solves them on the whole new system:
        ``(log_Z, sweeps, unconverged)``, ``log_Z`` a :class:`lmdp.basis.SparseLogBasis` over
        the new N (rows) and ``tasks`` (columns)."""
        from ..basis import SparseLogBasis

        ptr, rows, logb = self.sources(tasks)
        live = rows[logb > -np.inf]
        ball = np.sort(_reverse_ball(live, int(hops), self.n_N, self.o_tptr, self.o_tind, self.nN_of_oN,
                                     self.oN_of_nN, self.rd_at, self.rp_col, self.rp_row))
        loc = np.full(self.n_N, -1, np.int64)
        loc[ball] = np.arange(ball.size)
        indptr, indices, logdata, ok = _compact(ball, loc, self.o_ptr, self.o_ind, self.o_log, self.nN_of_oN,
                                                self.oN_of_nN, self.rd_at, self.r_ptr, self.r_ind, self.r_log)
        if not ok:
            raise RuntimeError(_INCOMPLETE)  # pragma: no cover - a caller's mistake
        sub = LogSystem(indptr, indices, logdata, np.zeros(0))
        # no hop limit beyond the whole system's (no path within the union has more hops than it has states)
        L, sweeps, missed = radius_columns(sub, ptr, loc[rows], logb, hops, tol=tol, workers=workers)
        full_ptr = _spread_ptr(ball, L.indptr, self.n_N)
        out = SparseLogBasis._trusted(full_ptr, L.indices, L.data, (self.n_N, L.shape[1]), L.column_counts())
        return out, sweeps, missed


_INCOMPLETE = ("PatchedSystem: a kept row steps into a state removed or made terminal: its row should have been "
               "given (rows=)")


# ---------------------------------------------------------------------------- compiled loops
@njit(cache=True, nogil=True)
def _state_maps(new_of_old, o_term, n_term, o_nN, o_nT, n_nN, n_nT):
    """The maps between the old and the new positions in N and in T, in one pass over the
    states: ``(nN_of_oN, oN_of_nN, nT_of_oT, oT_of_nT)`` (-1: none; a state that changed
    between N and T has none)."""
    posN = np.empty(n_term.size, np.int64)  # each new state's position in its own set
    a = b = 0
    for s in range(n_term.size):
        if n_term[s]:
            posN[s] = b
            b += 1
        else:
            posN[s] = a
            a += 1
    nN_of_oN = np.full(o_nN, -1, np.int64)
    oN_of_nN = np.full(n_nN, -1, np.int64)
    nT_of_oT = np.full(o_nT, -1, np.int64)
    oT_of_nT = np.full(n_nT, -1, np.int64)
    a = b = 0
    for o in range(o_term.size):
        s = new_of_old[o]
        if o_term[o]:
            if s >= 0 and n_term[s]:
                nT_of_oT[b] = posN[s]
                oT_of_nT[posN[s]] = b
            b += 1
        else:
            if s >= 0 and not n_term[s]:
                nN_of_oN[a] = posN[s]
                oN_of_nN[posN[s]] = a
            a += 1
    return nN_of_oN, oN_of_nN, nT_of_oT, oT_of_nT


@njit(cache=True, nogil=True, inline="always")
def _seeded(states, n):
    """A breadth-first search over ``n`` states begun at ``states`` (repeats once):
    ``(dist, queue, tail)``, ``dist`` 0 at them and -1 elsewhere, ``queue[:tail]`` them."""
    dist = np.full(n, -1, np.int64)
    queue = np.empty(n, np.int64)
    tail = 0
    for s in states:
        if dist[s] < 0:
            dist[s] = 0
            queue[tail] = s
            tail += 1
    return dist, queue, tail


@njit(cache=True, nogil=True)
def _forward_hits(start, hops, o_ptr, o_ind, nN_of_oN, oN_of_nN, rd_at, r_ptr, r_ind, ot_row, ot_col, ot_logc,
                  nT_of_oT, rt_ptr, rt_col, rt_logc, n_T):
    """Breadth-first from ``start`` along the rows of the patched system (a row given, else the
    old row renumbered), ``hops`` steps at most (-1: any): ``(hit, ok)``, the terminals that a
    reached row steps into with a finite coefficient, ``ok`` False if a kept row steps into a
    state that is gone (its row should have been given). The old terminal edges
    (``ot_row``, sorted) are found by binary search."""
    n = oN_of_nN.size
    dist, queue, tail = _seeded(start, n)
    hit = np.zeros(n_T, np.bool_)
    head = 0
    while head < tail:
        i = queue[head]
        head += 1
        expand = hops < 0 or dist[i] < hops
        k = rd_at[i]
        if k >= 0:
            for t in range(rt_ptr[k], rt_ptr[k + 1]):
                if rt_logc[t] > -np.inf:
                    hit[rt_col[t]] = True
            if expand:
                for e in range(r_ptr[k], r_ptr[k + 1]):
                    j = r_ind[e]
                    if dist[j] < 0:
                        dist[j] = dist[i] + 1
                        queue[tail] = j
                        tail += 1
            continue
        o = oN_of_nN[i]
        for t in range(np.searchsorted(ot_row, o), np.searchsorted(ot_row, o, side="right")):
            c = nT_of_oT[ot_col[t]]
            if c < 0:
                return hit, False
            if ot_logc[t] > -np.inf:
                hit[c] = True
        if expand:
            for e in range(o_ptr[o], o_ptr[o + 1]):
                j = nN_of_oN[o_ind[e]]
                if j < 0:
                    return hit, False
                if dist[j] < 0:
                    dist[j] = dist[i] + 1
                    queue[tail] = j
                    tail += 1
    return hit, True


@njit(cache=True, nogil=True)
def _reverse_ball(sources, hops, n, o_tptr, o_tind, nN_of_oN, oN_of_nN, rd_at, rp_col, rp_row):
    """The states within ``hops`` hops (-1: any) of ``sources`` along the reversed edges of the
    patched system: the predecessors of a state are the old ones renumbered whose rows were
    kept, and the rows given that step into it (``rp_row[e]`` into ``rp_col[e]``, sorted by it)."""
    dist, queue, tail = _seeded(sources, n)
    head = 0
    while head < tail:
        i = queue[head]
        head += 1
        if hops >= 0 and dist[i] >= hops:
            continue
        o = oN_of_nN[i]
        if o >= 0:
            for e in range(o_tptr[o], o_tptr[o + 1]):
                p = nN_of_oN[o_tind[e]]
                if p >= 0 and rd_at[p] < 0 and dist[p] < 0:
                    dist[p] = dist[i] + 1
                    queue[tail] = p
                    tail += 1
        for e in range(np.searchsorted(rp_col, i), np.searchsorted(rp_col, i, side="right")):
            p = rp_row[e]
            if dist[p] < 0:
                dist[p] = dist[i] + 1
                queue[tail] = p
                tail += 1
    return queue[:tail].copy()


@njit(cache=True, nogil=True)
def _spread_ptr(ball, ptr, n):
    """The row pointer over ``n`` rows of a CSR whose rows ``ball`` (sorted) are those of ``ptr``
    in order and the others empty."""
    out = np.empty(n + 1, np.int64)
    out[0] = 0
    a = 0
    for i in range(n):
        if a < ball.size and ball[a] == i:
            out[i + 1] = out[i] + ptr[a + 1] - ptr[a]
            a += 1
        else:
            out[i + 1] = out[i]
    return out


@njit(cache=True, nogil=True)
def _compact(ball, loc, o_ptr, o_ind, o_log, nN_of_oN, oN_of_nN, rd_at, r_ptr, r_ind, r_log):
    """The patched system's rows of the states ``ball`` (sorted), columns ``loc`` (their positions
    in ``ball``; -1 elsewhere, dropped), entries in their order: CSR ``(indptr, indices, logdata,
    ok)``, ``ok`` False if a kept row steps into a state that is gone from N."""
    m = ball.size
    indptr = np.zeros(m + 1, np.int64)
    for a in range(m):
        i = ball[a]
        k = rd_at[i]
        c = 0
        if k >= 0:
            for e in range(r_ptr[k], r_ptr[k + 1]):
                c += loc[r_ind[e]] >= 0
        else:
            o = oN_of_nN[i]
            for e in range(o_ptr[o], o_ptr[o + 1]):
                j = nN_of_oN[o_ind[e]]
                if j < 0:
                    return indptr, np.empty(0, np.int64), np.empty(0), False
                c += loc[j] >= 0
        indptr[a + 1] = indptr[a] + c
    indices = np.empty(indptr[m], np.int64)
    logdata = np.empty(indptr[m])
    for a in range(m):
        i = ball[a]
        k = rd_at[i]
        w = indptr[a]
        if k >= 0:
            for e in range(r_ptr[k], r_ptr[k + 1]):
                j = loc[r_ind[e]]
                if j >= 0:
                    indices[w] = j
                    logdata[w] = r_log[e]
                    w += 1
        else:
            o = oN_of_nN[i]
            for e in range(o_ptr[o], o_ptr[o + 1]):
                j = loc[nN_of_oN[o_ind[e]]]
                if j >= 0:
                    indices[w] = j
                    logdata[w] = o_log[e]
                    w += 1
    return indptr, indices, logdata, True
