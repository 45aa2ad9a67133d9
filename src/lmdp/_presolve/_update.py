"""A presolved basis brought up to date with a changed model (:meth:`lmdp.Basis.updated`): only
the basis tasks whose desirability the change moves are solved again.

Which tasks move. The change alters the equations of some states (:mod:`lmdp._changes`):
``C_old`` in the old numbering (removed states, states that became terminal, non-terminal
states with another row or reward) and ``C_new`` in the new one (added states, states that
stopped being terminal, the same changed rows). Task ``k``'s old column still solves the new
system unless (a) its old support (the states with ``z_k > 0``; its region, for a truncated
basis) meets ``C_old``, or (b) some state of ``C_new`` reaches one of its sources (the states
stepping into its terminals with ``q > 0``) in the new system, within ``radius`` hops for a
``Truncated(radius=)`` basis. Otherwise every state whose equation changed has ``z_k = 0``
before and after, paths to task ``k``'s terminals avoid the changed states, and the old column
is the new one (the same numbers: the solve of the new model would repeat the old one). A
margin truncation depends on all tasks together (``z_all``): such a basis is presolved again.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import ArrayLike

from .. import _kernels
from .._changes import compare
from .._logspace import inverse_index
from ..basis import SparseLogBasis, _index_type
from ..model import LMDP
from ._common import select, task_sources
from .truncated import Truncated, radius_columns

__all__ = ["MergedLogBasis", "updated_basis"]


def updated_basis(basis, model: LMDP, states: ArrayLike | None = None, *, workers: int | None = None,
                  change=None, local=None):
    """See :meth:`lmdp.Basis.updated`.

    ``change``: the :class:`lmdp._changes.Change` from ``basis.model`` to ``model`` when the
    caller already knows it (:meth:`lmdp.LocalHierarchicalLMDP.update` finds it from the cells
    that changed); then ``states`` is not read. ``local``: a
    :class:`lmdp._presolve._local.PatchedSystem` of ``model`` (the caller made ``model`` from
    ``basis.model``'s rows): the test of which tasks the change reaches and the solves of a
    radius truncation read the changed system through it, on the regions only, and never
    ``model.log_system`` (the same regions, systems and sweeps: the same numbers).
    """
    from ..basis import Basis, presolve_with

    t0 = time.perf_counter()
    if not isinstance(model, LMDP):
        raise TypeError(f"model must be an lmdp.LMDP, got {type(model).__name__}")
    if model.T.size == 0:
        raise ValueError("a multitask basis needs terminal states: the changed model has none")
    if basis.on_cluster:
        raise ValueError("this basis is kept on a Dask cluster: gather() it first, then update it")
    old = basis.model
    ch = compare(old, model, states) if change is None else change
    tol = 1e-10 if basis.tol is None else basis.tol
    strategy = basis.strategy

    # ---- the tasks of the changed model: old columns (src >= 0) and new ones (src = -1)
    if local is not None:  # its maps between the old and the new positions in T and N
        alive = local.nT_of_oT >= 0
        old_row_of_new_T = local.oT_of_nT.copy()
    else:
        t_new_of_old = ch.new_of_old[old.T]
        alive = t_new_of_old >= 0
        alive[alive] &= model.terminal[t_new_of_old[alive]]
        tpos = inverse_index(model.T, model.n_states)
        old_row_of_new_T = np.full(model.T.size, -1, dtype=np.int64)
        old_row_of_new_T[tpos[t_new_of_old[alive]]] = np.flatnonzero(alive)
    moved_Q = np.zeros(0, dtype=bool)
    if basis.Q_T is None:
        src = old_row_of_new_T.copy()  # identity: task j is terminal T[j]
        Q_new = None
    else:
        Q = basis.Q_T
        rows = np.where(old_row_of_new_T >= 0, old_row_of_new_T, 0)
        Q_kept = np.where((old_row_of_new_T >= 0)[:, None], Q[rows], 0.0)
        keep_col = np.flatnonzero(np.any(Q_kept > 0, axis=0))
        moved_Q = np.any(Q[~alive][:, keep_col] > 0, axis=0)  # weight on a terminal that is gone
        fresh_T = np.flatnonzero(old_row_of_new_T < 0)
        units = np.zeros((model.T.size, fresh_T.size))
        units[fresh_T, np.arange(fresh_T.size)] = 1.0
        Q_new = np.hstack([Q_kept[:, keep_col], units])
        src = np.r_[keep_col, np.full(fresh_T.size, -1)].astype(np.int64)
    K = src.size

    if isinstance(strategy, Truncated) and strategy.margin is not None:
        todo = np.arange(K)  # a margin truncation depends on every task at once
    else:
        todo = np.flatnonzero(_moved(basis, model, ch, src, Q_new, moved_Q, strategy, local))
    unit_radius = bool(todo.size) and Q_new is None and isinstance(strategy, Truncated) and strategy.margin is None
    if unit_radius and local is not None:  # the same solves, on the union of the regions read through local
        log_S, sweeps, missed = local.solve(todo, min(strategy.radius, model.N.size), tol=tol, workers=workers)
        sub = _Solved(log_S, "stable", int(sweeps), int(missed))
    elif unit_radius:
        # the unit tasks of todo's terminals on their regions: what presolve_with(model, strategy,
        # Q_T=those unit columns) solves (the same sources, hops and kernel, so the same numbers),
        # in one pass over the regions (radius_columns), without the checks of its inputs and of
        # the basis it would wrap the result in
        ptr, rows, logb = select(*task_sources(model), todo)
        log_S, sweeps, missed = radius_columns(model.log_system, ptr, rows, logb, min(strategy.radius, model.N.size),
                                               tol=tol, workers=workers)
        sub = _Solved(log_S, "stable", int(sweeps), int(missed))
    elif todo.size:
        if Q_new is None:  # the unit tasks of todo's terminals, without the whole identity
            Q_sub = np.zeros((model.T.size, todo.size))
            Q_sub[todo, np.arange(todo.size)] = 1.0
        else:
            Q_sub = Q_new[:, todo]
        if todo.size == K and Q_new is None:
            Q_sub = None
        sub = presolve_with(model, strategy, Q_T=Q_sub, tol=tol, workers=workers)
    else:
        sub = None

    # ---- assemble log Z_N over the new N and the new tasks
    if local is not None:
        row_src = local.oN_of_nN  # old row of each new row, or -1
    else:
        old_pos = inverse_index(old.N, old.n_states)
        from_old = ch.old_of_new[model.N]
        row_src = np.where(from_old >= 0, old_pos[np.maximum(from_old, 0)], -1)  # old row of each new row, or -1
    kept = src >= 0  # the old tasks not solved again, in order
    kept[todo] = False
    kept = np.flatnonzero(kept)
    L = basis.log_Z_N
    if isinstance(L, SparseLogBasis):
        log_Z = _assemble_entries(L, sub, row_src, src, kept, todo, (model.N.size, K))
    else:
        log_Z = np.full((model.N.size, K), -np.inf)
        have = np.flatnonzero(row_src >= 0)
        if kept.size and have.size:
            log_Z[np.ix_(have, kept)] = L[np.ix_(row_src[have], src[kept])]
        if sub is not None:
            log_Z[:, todo] = sub.toarray()
        log_Z = np.ascontiguousarray(log_Z)
    methods = {sub.method} if sub is not None else set()
    if kept.size or sub is None:
        methods.add(basis.method)
    method = methods.pop() if len(methods) == 1 else "direct+stable"
    unconverged = (sub.unconverged or 0) if sub is not None else 0
    if not basis.converged:
        unconverged += basis.unconverged or 1
    entries = int(log_Z.nnz) if isinstance(log_Z, SparseLogBasis) else int(np.isfinite(log_Z).sum())
    sweeps = max(basis.sweeps or 0, sub.sweeps or 0) if sub is not None else basis.sweeps
    fields = dict(model=model, log_Z_N=log_Z, Q_T=Q_new, strategy=strategy, method=method, tol=float(tol),
                  converged=unconverged == 0, unconverged=int(unconverged),
                  sweeps=None if sweeps is None else int(sweeps), entries=entries,
                  seconds=time.perf_counter() - t0, recomputed=int(todo.size))
    if isinstance(log_Z, SparseLogBasis) and Q_new is None:
        # built here from a checked basis and checked solves: its structure holds by construction,
        # and the checks of the constructor are passes over every entry
        return _unchecked(Basis, **fields)
    return Basis(**fields)


class _Solved(NamedTuple):
    """The tasks solved again by :func:`radius_basis` directly: what the merge reads of a basis."""

    log_Z_N: SparseLogBasis
    method: str
    sweeps: int
    unconverged: int

    def toarray(self) -> np.ndarray:
        """The dense ``log Z_N`` of these tasks."""
        return self.log_Z_N.toarray()


def _unchecked(cls, **values):
    """An instance of the frozen dataclass ``cls`` with these fields (the others their
    defaults), without its ``__post_init__`` checks: for values this module assembled from
    checked parts (the old basis, the solves of the changed model)."""
    obj = object.__new__(cls)
    for f in dataclasses.fields(cls):
        if f.name in values:
            v = values.pop(f.name)
        elif f.default is not dataclasses.MISSING:
            v = f.default
        else:
            v = f.default_factory()
        object.__setattr__(obj, f.name, v)
    if values:  # pragma: no cover - a field name misspelt here
        raise TypeError(f"{cls.__name__} has no fields {sorted(values)}")
    return obj


def _moved(basis, model: LMDP, ch, src: np.ndarray, Q_new, moved_Q: np.ndarray, strategy, local=None) -> np.ndarray:
    """Mask over the new tasks: those to solve again (new ones included); ``local`` as
    :func:`updated_basis`."""
    old = basis.model
    K = src.size
    moved = src < 0
    if moved_Q.size:
        moved[: moved_Q.size] |= moved_Q
    # (a) the old support meets a changed old state
    rows = _positions_in_N(ch.changed_old, old.terminal)
    if rows.size:
        L = basis.log_Z_N
        if isinstance(L, SparseLogBasis):
            touched = np.zeros(L.shape[1], dtype=bool)
            touched[L.row_entries(rows)[1]] = True
        else:
            touched = np.isfinite(L[rows]).any(axis=0)
        moved[src >= 0] |= touched[src[src >= 0]]
    # (b) a changed new state reaches a task's sources in the new system (within the radius)
    C = _positions_in_N(ch.changed_new, model.terminal)
    if C.size:
        hops = -1
        if isinstance(strategy, Truncated) and strategy.radius is not None:
            hops = min(int(strategy.radius), model.N.size)
        if local is not None:
            hit_T = local.reached_terminals(C, hops)
        else:
            s = model.log_system
            start = np.zeros(model.N.size, dtype=np.bool_)
            start[C] = True
            # along the forward edges i -> j: the structure itself passed as the "transpose"
            _, dist = _kernels.reverse_bfs_t(s.indptr, s.indices, start, np.ones(model.N.size, np.bool_), hops)
            e = model.terminal_edges
            live = (e.logc > -np.inf) & (dist[e.rows] >= 0)
            hit_T = np.zeros(model.T.size, dtype=bool)
            hit_T[e.cols[live]] = True
        if Q_new is None:
            moved |= hit_T
        else:
            moved |= np.any(Q_new[hit_T] > 0, axis=0)
    return moved


def _assemble_entries(L, sub, row_src: np.ndarray, src: np.ndarray, kept: np.ndarray, todo: np.ndarray,
                      shape: tuple[int, int]):
    """The entries of the updated truncated basis: the kept tasks' old entries, renumbered, and
    the tasks solved again, row by row (:func:`_merge_rows`). Where the runs of every row come
    in order (always for the updates of this module) the merge is deferred: a
    :class:`MergedLogBasis` reads the rows it is asked for from the old basis and the solves,
    and writes the whole CSR only when something reads the arrays themselves."""
    col_of_old = np.full(L.shape[1], -1, dtype=np.int64)
    col_of_old[src[kept]] = kept
    if sub is None:
        S = SparseLogBasis(np.zeros(shape[0] + 1, np.int64), np.zeros(0, np.int32), np.zeros(0), (shape[0], 0))
    else:
        S = sub.log_Z_N
        if not isinstance(S, SparseLogBasis):
            S = SparseLogBasis.from_dense(S)
    row_src = row_src.astype(np.int64, copy=False)
    todo = todo.astype(np.int64, copy=False)
    # the kept tasks keep their order and the solved ones come sorted: each row is a merge of
    # two sorted runs (else, never for the updates of this module, an insertion sort)
    in_order = bool(np.all(np.diff(kept) > 0) and np.all(np.diff(src[kept]) > 0) and np.all(np.diff(todo) > 0))
    if isinstance(L, MergedLogBasis) and L._parts is not None:
        L._materialize()  # an update of an update: its own merge first (one level of deferral)
    out = MergedLogBasis._deferred(L, row_src, col_of_old, S, todo, (int(shape[0]), int(shape[1])))
    if not in_order:
        out._materialize(in_order=False)
    return out



class MergedLogBasis(SparseLogBasis):
    """The entries of an updated truncated basis, merged on demand: the kept tasks' entries are
    the old basis' (``old``), renumbered, the tasks solved again those of their solves.

    An update changes a few tasks of a basis of millions of entries, and renumbers the others
    (a removed state shifts the rows after it, a removed task the columns): writing the whole
    CSR again is a pass over every entry, the largest cost of an update after the solves. This
    keeps what the merge needs: row ``i`` is old row ``row_src[i]``, each column ``c`` renamed
    ``col_of_old[c]`` (dropped where -1; increasing over the kept columns), merged with row
    ``i`` of ``solved`` (its column ``c`` renamed ``todo[c]``). :meth:`row_entries`, what the
    hierarchy's layer above and its walks read, merges only the rows asked for
    (:func:`_merge_rows`); the first read of ``indptr``, ``indices`` or ``data`` merges every row
    once (the same kernel, the same values) and the basis is a plain :class:`SparseLogBasis`
    from then on (the old basis and the solves are let go). ``nnz`` and the column counts are
    known without a merge.
    """

    def __init__(self, *args, **kwargs):  # pragma: no cover - built by _deferred only
        raise TypeError("MergedLogBasis is made by an update (lmdp.Basis.updated)")

    @classmethod
    def _deferred(cls, old: SparseLogBasis, row_src: np.ndarray, col_of_old: np.ndarray, solved: SparseLogBasis,
                  todo: np.ndarray, shape: tuple[int, int]) -> MergedLogBasis:
        """The merge of ``old`` and ``solved`` (see the class), its entry count and column counts
        from ``old``'s column counts: a kept column loses the entries of the old rows removed."""
        out = object.__new__(cls)
        object.__setattr__(out, "shape", shape)
        object.__setattr__(out, "_parts", (old, row_src, col_of_old, solved, todo))
        gone = _unmapped(row_src, old.shape[0])  # old rows without a new row
        g_ptr, g_ind, _ = old.row_entries(gone)
        lost = np.bincount(g_ind, minlength=old.shape[1]) if g_ind.size else np.zeros(old.shape[1], np.int64)
        counts = np.zeros(shape[1], np.int64)
        kept = np.flatnonzero(col_of_old >= 0)
        counts[col_of_old[kept]] = old.column_counts()[kept] - lost[kept]
        counts[todo] += solved.column_counts()
        out._keep_column_counts(counts)
        object.__setattr__(out, "_nnz", int(counts.sum()))
        return out

    def __getattr__(self, name: str):
        # only for attributes not yet set: the CSR arrays before the merge
        if name in ("indptr", "indices", "data") and self.__dict__.get("_parts") is not None:
            self._materialize()
            return self.__dict__[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __reduce__(self):
        return SparseLogBasis, (self.indptr, self.indices, self.data, self.shape)

    @property
    def nnz(self) -> int:
        return self._nnz

    @property
    def nbytes(self) -> int:
        return int(8 * (self.shape[0] + 1) + (np.dtype(_index_type(self.shape[1])).itemsize + 8) * self._nnz)

    @property
    def merged(self) -> bool:
        """Whether the CSR arrays have been written (by a read of ``indptr``, ``indices`` or ``data``)."""
        return self.__dict__.get("_parts") is None

    def row_entries(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """See :meth:`SparseLogBasis.row_entries`; before the merge, these rows merged alone.

        Parameters
        ----------
        rows : ndarray of int
            Rows (non-terminal states) of ``log Z_N``.
        """
        parts = self.__dict__.get("_parts")
        if parts is None:
            return super().row_entries(rows)
        rows = np.asarray(rows, dtype=np.int64)
        ptr, ind, val, w, _ = _merged(parts, rows, self.shape[1], True)
        return ptr, ind[:w], val[:w]

    def _materialize(self, in_order: bool = True) -> None:
        """Merge every row into the CSR arrays (once) and let the old basis and the solves go."""
        parts = self.__dict__.get("_parts")
        if parts is None:
            return
        ptr, ind, val, w, bound = _merged(parts, np.arange(self.shape[0], dtype=np.int64), self.shape[1], in_order)
        if w < bound:  # some old entries dropped (tasks solved again or gone): shrink in place
            ind = _shrunk(ind, w)
            val = _shrunk(val, w)
        if w != self._nnz:  # pragma: no cover - the counts and the merge disagree: never expected
            raise RuntimeError(f"MergedLogBasis: {w} entries merged, {self._nnz} counted")
        for name, a in (("indptr", ptr), ("indices", ind), ("data", val)):
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        object.__setattr__(self, "_parts", None)


def _merged(parts, rows: np.ndarray, n_tasks: int, in_order: bool):
    """:func:`_merge_rows` of ``rows`` from a :class:`MergedLogBasis`'s parts: ``(indptr,
    indices, data, entries, bound)``, the arrays at most ``bound`` long (``entries`` used)."""
    old, row_src, col_of_old, S, todo = parts
    src_rows = row_src[rows]
    have = src_rows >= 0
    o = src_rows[have]
    bound = int((old.indptr[o + 1] - old.indptr[o]).sum()) + int((S.indptr[rows + 1] - S.indptr[rows]).sum())
    indptr = np.empty(rows.size + 1, np.int64)
    ind = np.empty(bound, _index_type(n_tasks))
    val = np.empty(bound, np.float64)
    w = _merge_rows(old.indptr, old.indices, old.data, row_src, col_of_old, S.indptr, S.indices, S.data, todo, rows,
                    indptr, ind, val, in_order)
    return indptr, ind, val, int(w), bound


def _shrunk(a: np.ndarray, n: int) -> np.ndarray:
    """The first ``n`` entries of ``a`` as an array that owns its memory (resized in place where
    numpy can, else copied)."""
    try:
        a.resize(n, refcheck=False)
        return a
    except ValueError:  # pragma: no cover - another reference holds it
        return a[:n].copy()


@njit(cache=True, nogil=True)
def _positions_in_N(mask, terminal):
    """The positions among the non-terminal states (``N``) of the non-terminal states in ``mask``,
    in order (one pass; ``searchsorted(N, flatnonzero(mask & ~terminal))``)."""
    m = 0
    for s in range(mask.size):
        m += mask[s] and not terminal[s]
    out = np.empty(m, np.int64)
    a = w = 0
    for s in range(mask.size):
        if terminal[s]:
            continue
        if mask[s]:
            out[w] = a
            w += 1
        a += 1
    return out


@njit(cache=True, nogil=True)
def _unmapped(row_src, n_old):
    """The old rows (of ``n_old``) that no new row comes from (``row_src[i]``: new row ``i``'s old
    row, -1 for none), in order."""
    hit = np.zeros(n_old, np.bool_)
    m = n_old
    for i in range(row_src.size):
        o = row_src[i]
        if o >= 0 and not hit[o]:
            hit[o] = True
            m -= 1
    out = np.empty(m, np.int64)
    w = 0
    for o in range(n_old):
        if not hit[o]:
            out[w] = o
            w += 1
    return out


@njit(cache=True, nogil=True)
def _merge_rows(o_ptr, o_ind, o_val, row_src, col_of_old, s_ptr, s_ind, s_val, todo, rows, indptr, ind, val,
                in_order):
    """The CSR entries of rows ``rows`` of the updated basis into ``ind``, ``val`` and ``indptr``
    (``indptr[a]`` where ``rows[a]`` starts; returns the entry count): new row ``i`` holds old
    row ``row_src[i]``'s entries of kept tasks (column ``col_of_old[c]``, dropped where -1) and
    row ``i`` of the tasks solved again (column ``todo[c]``), sorted by column: merged where
    both runs are in order (``in_order``), else sorted by insertion."""
    w = 0
    for a in range(rows.size):
        i = rows[a]
        indptr[a] = w
        o = row_src[i]
        lo, hi = 0, 0
        if o >= 0:
            lo, hi = o_ptr[o], o_ptr[o + 1]
        t, t_end = s_ptr[i], s_ptr[i + 1]
        if in_order:
            if t == t_end:  # no task solved again here: the old row renumbered, dropped columns skipped
                for e in range(lo, hi):
                    k = col_of_old[o_ind[e]]
                    ind[w] = k
                    val[w] = o_val[e]
                    w += k >= 0
                continue
            for e in range(lo, hi):
                k = col_of_old[o_ind[e]]
                if k < 0:
                    continue
                while t < t_end and todo[s_ind[t]] < k:
                    ind[w] = todo[s_ind[t]]
                    val[w] = s_val[t]
                    w += 1
                    t += 1
                ind[w] = k
                val[w] = o_val[e]
                w += 1
            while t < t_end:
                ind[w] = todo[s_ind[t]]
                val[w] = s_val[t]
                w += 1
                t += 1
            continue
        b = w
        for e in range(lo, hi):
            k = col_of_old[o_ind[e]]
            if k >= 0:
                ind[w] = k
                val[w] = o_val[e]
                w += 1
        for e in range(t, t_end):
            ind[w] = todo[s_ind[e]]
            val[w] = s_val[e]
            w += 1
        for p in range(b + 1, w):  # insertion sort
            k, v = ind[p], val[p]
            q = p - 1
            while q >= b and ind[q] > k:
                ind[q + 1] = ind[q]
                val[q + 1] = val[q]
                q -= 1
            ind[q + 1] = k
            val[q + 1] = v
    indptr[rows.size] = w
    return w
