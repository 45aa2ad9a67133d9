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

import numpy as np
from numba import njit
from numpy.typing import ArrayLike

from .. import _kernels
from .._changes import compare
from .._logspace import inverse_index
from ..model import LMDP
from .truncated import Truncated

__all__ = ["updated_basis"]


def updated_basis(basis, model: LMDP, states: ArrayLike | None = None, *, workers: int | None = None,
                  change=None):
    """See :meth:`lmdp.Basis.updated`.

    ``change``: the :class:`lmdp._changes.Change` from ``basis.model`` to ``model`` when the
    caller already knows it (:meth:`lmdp.LocalHierarchicalLMDP.update` finds it from the cells
    that changed, :func:`lmdp._changes.compare` with ``rows=``); then ``states`` is not read.
    """
    from ..basis import Basis, SparseLogBasis, presolve_with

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
        todo = np.flatnonzero(_moved(basis, model, ch, src, Q_new, moved_Q, strategy))
    if todo.size:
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
    old_pos = inverse_index(old.N, old.n_states)
    from_old = ch.old_of_new[model.N]
    row_src = np.where(from_old >= 0, old_pos[np.maximum(from_old, 0)], -1)  # old row of each new row, or -1
    kept = np.setdiff1d(np.flatnonzero(src >= 0), todo)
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


def _moved(basis, model: LMDP, ch, src: np.ndarray, Q_new, moved_Q: np.ndarray, strategy) -> np.ndarray:
    """Mask over the new tasks: those to solve again (new ones included)."""
    from ..basis import SparseLogBasis

    old = basis.model
    K = src.size
    moved = src < 0
    if moved_Q.size:
        moved[: moved_Q.size] |= moved_Q
    # (a) the old support meets a changed old state
    old_pos = inverse_index(old.N, old.n_states)
    rows = old_pos[np.flatnonzero(ch.changed_old & ~old.terminal)]
    if rows.size:
        L = basis.log_Z_N
        if isinstance(L, SparseLogBasis):
            at, _ = L._entries_of(rows)
            touched = np.zeros(L.shape[1], dtype=bool)
            touched[L.indices[at]] = True
        else:
            touched = np.isfinite(L[rows]).any(axis=0)
        moved[src >= 0] |= touched[src[src >= 0]]
    # (b) a changed new state reaches a task's sources in the new system (within the radius)
    new_pos = inverse_index(model.N, model.n_states)
    C = new_pos[np.flatnonzero(ch.changed_new & ~model.terminal)]
    if C.size:
        s = model.log_system
        start = np.zeros(model.N.size, dtype=np.bool_)
        start[C] = True
        hops = -1
        if isinstance(strategy, Truncated) and strategy.radius is not None:
            hops = min(int(strategy.radius), model.N.size)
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
    the tasks solved again, row by row in one linear pass (:func:`_merge_rows`)."""
    from ..basis import SparseLogBasis, _index_type

    col_of_old = np.full(L.shape[1], -1, dtype=np.int64)
    col_of_old[src[kept]] = kept
    if sub is None:
        s_ptr, s_ind, s_val = np.zeros(shape[0] + 1, np.int64), np.zeros(0, np.int64), np.zeros(0)
    else:
        S = sub.log_Z_N
        if not isinstance(S, SparseLogBasis):
            S = SparseLogBasis.from_dense(S)
        s_ptr, s_ind, s_val = S.indptr, S.indices, S.data
    row_src = row_src.astype(np.int64)
    todo = todo.astype(np.int64)
    # the kept tasks keep their order and the solved ones come sorted: each row is a merge of
    # two sorted runs (else, never for the updates of this module, an insertion sort)
    in_order = bool(np.all(np.diff(kept) > 0) and np.all(np.diff(src[kept]) > 0) and np.all(np.diff(todo) > 0))
    # at most the old entries of the rows kept and the new ones: written in one pass, then cut
    # to size (the arrays that own their memory become the basis, without a copy)
    have = row_src >= 0
    bound = int((L.indptr[row_src[have] + 1] - L.indptr[row_src[have]]).sum()) + int(s_ptr[-1])
    indptr = np.empty(shape[0] + 1, np.int64)
    ind = np.empty(bound, _index_type(shape[1]))
    val = np.empty(bound, np.float64)
    w = _merge_rows(L.indptr, L.indices, L.data, row_src, col_of_old, s_ptr, s_ind, s_val, todo, indptr, ind, val,
                    in_order)
    if w < bound:  # some old entries dropped (tasks solved again or gone): shrink in place
        ind = _shrunk(ind, w)
        val = _shrunk(val, w)
    out = object.__new__(SparseLogBasis)  # its structure holds by construction: no pass over it to check
    for name, a in (("indptr", indptr), ("indices", ind), ("data", val)):
        a.setflags(write=False)
        object.__setattr__(out, name, a)
    object.__setattr__(out, "shape", (int(shape[0]), int(shape[1])))
    return out


def _shrunk(a: np.ndarray, n: int) -> np.ndarray:
    """The first ``n`` entries of ``a`` as an array that owns its memory (resized in place where
    numpy can, else copied)."""
    try:
        a.resize(n, refcheck=False)
        return a
    except ValueError:  # pragma: no cover - another reference holds it
        return a[:n].copy()


@njit(cache=True, nogil=True)
def _merge_rows(o_ptr, o_ind, o_val, row_src, col_of_old, s_ptr, s_ind, s_val, todo, indptr, ind, val, in_order):
    """The CSR entries of the updated basis into ``ind``, ``val`` and ``indptr`` (returns the
    entry count): new row ``i`` holds old row ``row_src[i]``'s entries of kept tasks (column
    ``col_of_old[c]``, dropped where -1) and row ``i`` of the tasks solved again (column
    ``todo[c]``), sorted by column: merged where both runs are in order (``in_order``), else
    sorted by insertion."""
    n = row_src.size
    w = 0
    for i in range(n):
        indptr[i] = w
        o = row_src[i]
        lo, hi = 0, 0
        if o >= 0:
            lo, hi = o_ptr[o], o_ptr[o + 1]
        t, t_end = s_ptr[i], s_ptr[i + 1]
        if in_order:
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
        a = w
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
        for p in range(a + 1, w):  # insertion sort
            k, v = ind[p], val[p]
            q = p - 1
            while q >= a and ind[q] > k:
                ind[q + 1] = ind[q]
                val[q + 1] = val[q]
                q -= 1
            ind[q + 1] = k
            val[q + 1] = v
    indptr[n] = w
    return w
