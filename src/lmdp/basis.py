"""The presolved basis of a multitask LMDP as a value (essay section 4.1, Algorithm 2).

:func:`presolve` solves the basis tasks of a model, ``Z_N = (I - Q_N P_NN)^-1 Q_N P_NT Q_T``,
with a *strategy* (a small immutable value) and returns a :class:`Basis`: the log
desirabilities ``log Z_N`` (dense, by entries, or left on a Dask cluster), the tasks they span
and how they were obtained. Nothing is mutated: :class:`lmdp.MultitaskLMDP` and the hierarchies
take a basis and only compose it.

The strategies, one private module each (:mod:`lmdp._presolve`):

- :class:`Exact` (default): every entry; one sparse LU and all right-hand sides, log-domain
  solves where ``z`` underflows.
- :class:`Truncated`: each task on its region only, ``Truncated(margin=M)`` (competitive, in
  nats) or ``Truncated(radius=R)`` (hops).
- :class:`OnDask`: the log-domain solves in blocks of columns on a Dask cluster (optionally
  truncated), gathered or kept there.

Examples
--------
>>> import lmdp
>>> model = lmdp.GridWorld.named("paper").to_lmdp()
>>> basis = lmdp.presolve(model)
>>> basis.n_tasks == model.T.size, basis.converged, basis.log_Z_N.flags.writeable
(True, True, False)
>>> sol = lmdp.MultitaskLMDP(basis).solve_task(model.rewards[model.T])
>>> bool(abs(sol.V[0] - lmdp.solve(model).V[0]) < 1e-8)
True
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, Optional, Tuple, Union

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from ._callbacks import Callback, notifier
from ._presolve import Exact, OnDask, Truncated
from ._validate import check_count, check_tol
from .model import LMDP

__all__ = ["Basis", "Exact", "OnDask", "SparseLogBasis", "Truncated", "presolve"]

Strategy = Union[Exact, Truncated, OnDask]


def _index_type(n_tasks: int):
    """Task indices fit 4 bytes for any realistic basis: 12 bytes per stored entry."""
    return np.int32 if n_tasks < 2**31 else np.int64


#: entries per slice of the checks over a basis' values: their temporaries stay small (a basis
#: of 10^8 entries is checked without masks of its size)
_CHECK_CHUNK = 1 << 22


def _any_nan_or_inf(values: np.ndarray) -> bool:
    """Whether ``values`` holds a NaN or ``+inf``, checked slice by slice."""
    flat = np.asarray(values).ravel(order="K")
    for a in range(0, flat.size, _CHECK_CHUNK):
        part = flat[a:a + _CHECK_CHUNK]
        if np.isnan(part).any() or (part == np.inf).any():
            return True
    return False


def _frozen(a: np.ndarray) -> np.ndarray:
    """``a`` made read-only without a copy where it owns its memory (the caller's array becomes
    read-only too: a basis can be gigabytes); a view of other memory is copied first, so that no
    writable array is left that could change the basis."""
    if not a.flags.owndata or a.base is not None:
        a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class SparseLogBasis:
    """A truncated basis stored by its entries: ``log Z_N`` row by row (CSR), ``-inf`` elsewhere.

    The entries are the logs themselves, so a stored 0 is ``z = 1``, not a missing entry. The
    arrays are those given, made read-only (views of other memory are copied first); integer
    and float types are checked and converted to int64 / int32 / float64.

    Attributes
    ----------
    indptr, indices, data : ndarray
        CSR by state: row ``i``'s tasks are ``indices[indptr[i]:indptr[i+1]]`` (int32) and
        their ``log z`` values ``data[...]``: 12 bytes per entry.
    shape : tuple of int
        ``(|N|, K)``.
    """

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    shape: Tuple[int, int]

    def __post_init__(self):
        try:
            shape = tuple(int(x) for x in self.shape)
        except (TypeError, ValueError):
            raise TypeError(f"shape must be two integers (|N|, K), got {self.shape!r}") from None
        if len(shape) != 2 or min(shape) < 0:
            raise ValueError(f"shape must be two integers (|N|, K) >= 0, got {self.shape!r}")
        arrays = {name: np.asarray(getattr(self, name)) for name in ("indptr", "indices", "data")}
        for name in ("indptr", "indices"):
            if arrays[name].ndim != 1 or not np.issubdtype(arrays[name].dtype, np.integer):
                raise TypeError(f"SparseLogBasis.{name} must be a 1-D integer array, got {arrays[name].dtype} "
                                f"of shape {arrays[name].shape}")
        data = arrays["data"]
        if data.ndim != 1 or not np.issubdtype(data.dtype, np.floating):
            raise TypeError(f"SparseLogBasis.data must be a 1-D float array, got {data.dtype} of shape {data.shape}")
        ptr, ind = arrays["indptr"], arrays["indices"]
        if ptr.size != shape[0] + 1 or ptr[0] != 0 or np.any(np.diff(ptr) < 0) or ptr[-1] != data.size \
                or ind.size != data.size:
            raise ValueError(f"SparseLogBasis: indptr must rise from 0 to the {data.size} entries over {shape[0]} "
                             f"rows, and indices match the entries")
        if ind.size and (ind.min() < 0 or ind.max() >= shape[1]):
            raise ValueError(f"SparseLogBasis.indices must be task numbers in [0, {shape[1]})")
        if _any_nan_or_inf(data):
            raise ValueError("SparseLogBasis.data (log z) must not be NaN or +inf")
        arrays["indptr"] = ptr.astype(np.int64, copy=False)
        arrays["indices"] = ind if ind.dtype in (np.int32, np.int64) else ind.astype(_index_type(shape[1]))
        arrays["data"] = data.astype(np.float64, copy=False)
        for name, a in arrays.items():
            object.__setattr__(self, name, _frozen(a))
        object.__setattr__(self, "shape", shape)

    @classmethod
    def from_csc(cls, col_ptr: np.ndarray, rows: np.ndarray, vals: np.ndarray,
                 shape: tuple[int, int]) -> SparseLogBasis:
        """From the CSC structure of :func:`lmdp._positive.solve_basis` (tasks as columns).

        Parameters
        ----------
        col_ptr : ndarray of int, shape (K + 1,)
            Where each task's entries start in ``rows`` and ``vals``.
        rows : ndarray of int
            The non-terminal state (row) of each entry.
        vals : ndarray of float
            ``log Z_N`` of each entry.
        shape : (int, int)
            ``(|N|, K)``.
        """
        pos = sp.csc_matrix((np.arange(1, vals.size + 1, dtype=np.int64), rows, col_ptr), shape=shape).tocsr()
        pos.sort_indices()
        return cls(pos.indptr.astype(np.int64), pos.indices.astype(_index_type(shape[1])), vals[pos.data - 1], shape)

    @classmethod
    def from_dense(cls, L: np.ndarray) -> SparseLogBasis:
        """The finite entries of a dense ``log Z_N``."""
        rows, cols = np.nonzero(np.isfinite(L))
        indptr = np.zeros(L.shape[0] + 1, np.int64)
        np.cumsum(np.bincount(rows, minlength=L.shape[0]), out=indptr[1:])
        return cls(indptr, cols.astype(_index_type(L.shape[1])), L[rows, cols].astype(np.float64), L.shape)

    @property
    def nbytes(self) -> int:
        return int(self.indptr.nbytes + self.indices.nbytes + self.data.nbytes)

    @property
    def nnz(self) -> int:
        return int(self.data.size)

    def rows(self) -> np.ndarray:
        """The row of every entry."""
        return np.repeat(np.arange(self.shape[0]), np.diff(self.indptr))

    def row_reduce(self, ufunc: np.ufunc, values: np.ndarray, empty: float) -> np.ndarray:
        """``ufunc.reduce`` of ``values`` (one per entry) over each row; ``empty`` for empty rows.

        Parameters
        ----------
        ufunc : numpy.ufunc
            A binary ufunc with ``reduceat`` (``np.maximum``, ``np.add``).
        values : ndarray, shape (nnz,)
            One value per stored entry, in the entries' order.
        empty : float
            The result of a row without entries.
        """
        out = np.full(self.shape[0], empty)
        full = np.flatnonzero(np.diff(self.indptr))
        if full.size:
            out[full] = ufunc.reduceat(values, self.indptr[full])
        return out

    def row_entries(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The entries of some rows as a CSR of its own: ``(indptr, indices, data)``, row ``a``
        of it row ``rows[a]`` of this basis.

        Parameters
        ----------
        rows : ndarray of int
            Rows (non-terminal states) of ``log Z_N``.
        """
        rows = np.asarray(rows, dtype=np.int64)
        at, _ = self._entries_of(rows)
        indptr = np.zeros(rows.size + 1, np.int64)
        np.cumsum(self.indptr[rows + 1] - self.indptr[rows], out=indptr[1:])
        return indptr, self.indices[at], self.data[at]

    @classmethod
    def _trusted(cls, indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, shape: tuple,
                 column_counts: np.ndarray | None = None) -> SparseLogBasis:
        """A basis from arrays that are right by construction (a radius presolve's: int64
        ``indptr``, int32/int64 ``indices``, float64 ``data``), made read-only, without the
        constructor's passes over the entries; ``column_counts`` kept where they are known."""
        out = object.__new__(cls)
        for name, a in (("indptr", indptr), ("indices", indices), ("data", data)):
            a.setflags(write=False)
            object.__setattr__(out, name, a)
        object.__setattr__(out, "shape", (int(shape[0]), int(shape[1])))
        if column_counts is not None:
            out._keep_column_counts(column_counts)
        return out

    def _keep_column_counts(self, counts: np.ndarray) -> None:
        """Keep ``counts`` (each task's entries, known to the caller) as :meth:`column_counts`."""
        counts.setflags(write=False)
        object.__setattr__(self, "_column_counts", counts)

    def column_counts(self) -> np.ndarray:
        """The entries of every task (column), read-only; counted once and kept (a radius
        presolve and an update know them without a pass over the entries)."""
        counts = self.__dict__.get("_column_counts")
        if counts is None:
            counts = np.bincount(self.indices, minlength=self.shape[1]).astype(np.int64)
            self._keep_column_counts(counts)
        return counts

    def _entries_of(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions of the entries of ``rows`` (in order) and, for each, its index in ``rows``."""
        counts = self.indptr[rows + 1] - self.indptr[rows]
        at = np.repeat(self.indptr[rows] - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        return at, np.repeat(np.arange(rows.size), counts)

    def signed_logsumexp(self, rows: np.ndarray, w: np.ndarray) -> np.ndarray:
        """``log(sum_k w_k exp(log Z_N[i, k]))`` for the given rows, weights of any sign, from the
        entries alone (``-inf`` where the sum is not positive).

        Parameters
        ----------
        rows : ndarray of int
            The non-terminal states (rows of ``log Z_N``) wanted.
        w : ndarray of float, shape (K,)
            One weight per task.
        """
        rows = np.asarray(rows, dtype=np.int64)
        at, owner = self._entries_of(rows)
        wk = w[self.indices[at]]
        keep = wk != 0
        at, owner, wk = at[keep], owner[keep], wk[keep]
        x = self.data[at]
        mx = np.full(rows.size, -np.inf)
        np.maximum.at(mx, owner, x)
        safe = np.where(np.isfinite(mx), mx, 0.0)
        acc = np.zeros(rows.size)
        with np.errstate(under="ignore"):
            np.add.at(acc, owner, wk * np.exp(x - safe[owner]))
        with np.errstate(divide="ignore"):
            return np.where(acc > 0, safe + np.log(np.where(acc > 0, acc, 1.0)), -np.inf)

    def toarray(self, rows: np.ndarray | None = None) -> np.ndarray:
        """The dense ``log Z_N`` (``-inf`` off the entries), or only the given rows."""
        if rows is None:
            out = np.full(self.shape, -np.inf)
            out[self.rows(), self.indices] = self.data
            return out
        rows = np.asarray(rows, dtype=np.int64)
        at, owner = self._entries_of(rows)
        out = np.full((rows.size, self.shape[1]), -np.inf)
        out[owner, self.indices[at]] = self.data[at]
        return out

    def check(self) -> Optional[str]:
        """What is wrong with the structure (a row pointer that does not fit the entries, task
        indices out of range or not increasing within a row), or None."""
        indptr, indices, n, K = self.indptr, self.indices, self.shape[0], self.shape[1]
        if indptr.shape != (n + 1,) or indices.shape != self.data.shape or self.data.ndim != 1:
            return f"indptr of {indptr.size} entries for {n} rows, {indices.size} indices for {self.data.size} values"
        if indptr[0] != 0 or indptr[-1] != self.data.size or np.any(np.diff(indptr) < 0):
            return "indptr is not a CSR row pointer of its entries"
        if self.data.size and (indices.min() < 0 or indices.max() >= K):
            return f"task indices outside 0..{K - 1}"
        for a in range(1, self.data.size, _CHECK_CHUNK):  # entry e against e - 1, slice by slice
            b = min(a + _CHECK_CHUNK, self.data.size)
            step = indices[a:b].astype(np.int64) - indices[a - 1:b - 1]
            row_start = np.zeros(b - a, bool)  # entry e begins a row (e < nnz is in indptr)
            row_start[indptr[np.searchsorted(indptr, a):np.searchsorted(indptr, b)] - a] = True
            if np.any((step <= 0) & ~row_start):
                return "task indices not strictly increasing within a row"
        return None


def check_tasks(Q_T, n_terminal: int) -> np.ndarray | None:
    """``Q_T`` as a read-only float64 ``(n_terminal, K)`` array of exponentiated terminal rewards,
    or None for the identity (given as None)."""
    if Q_T is None:
        return None
    Q = np.array(Q_T.toarray() if sp.issparse(Q_T) else Q_T, dtype=np.float64)
    if Q.ndim != 2 or Q.shape[0] != n_terminal or Q.shape[1] == 0:
        raise ValueError(f"basis must have shape ({n_terminal}, K) with K >= 1 (one row per terminal state), "
                         f"got {Q.shape}")
    if not np.all(np.isfinite(Q)) or np.any(Q < 0):
        raise ValueError("basis entries must be finite and non-negative (they are exp(r_T))")
    Q.setflags(write=False)
    return Q


@dataclass(frozen=True, eq=False)
class Basis:
    """A presolved multitask basis (Algorithm 2): an immutable value, made by :func:`presolve`.

    Attributes
    ----------
    model : LMDP
        Passive dynamics and non-terminal rewards shared by every task.
    log_Z_N : ndarray, SparseLogBasis or dask.array.Array
        ``log Z_N``, shape ``(|N|, K)``: column ``k`` is ``log z_N`` of basis task ``k``,
        element-wise accurate where ``Z_N`` itself underflows (``-inf`` where ``z = 0``). Dense
        (a read-only array), by its entries for a truncated basis (:class:`SparseLogBasis`), or
        left on a Dask cluster (``OnDask(keep="dask")``; :meth:`gather` brings it back).
    Q_T : ndarray or None
        The tasks it spans, ``(|T|, K)``: each column the exponentiated terminal rewards of one
        task (read-only); None for the identity (task ``k`` rewards terminal ``T[k]`` alone).
    strategy : Exact or Truncated
        What was solved (an :class:`OnDask` presolve records the strategy it ran).
    method : str
        How: ``"direct"`` (one sparse LU), ``"stable"`` (log-domain solves) or
        ``"direct+stable"`` (the LU, and log-domain solves for the tasks it got wrong).
    tol : float or None
        Tolerance of the log-domain solves (None: not recorded, a file of format 1).
    converged : bool
        Every solve met the tolerance.
    unconverged : int or None
        Solves that did not: basis tasks, and the solve of all tasks together that a margin
        truncation makes (None: not recorded).
    sweeps : int or None
        Most Gauss-Seidel sweeps of any block of tasks (0 for ``direct``; None: not recorded).
    entries : int
        Entries of ``log Z_N`` that are finite (``z > 0``): the basis's real size.
    seconds : float
        Wall-clock time of the presolve (of the update, for a basis from :meth:`updated`).
    dask_workers : int or None
        The Dask workers that solved it, or None (solved on this machine).
    recomputed : int or None
        For a basis from :meth:`updated`: how many of its tasks were solved again (new tasks
        included); None for a fresh presolve (and for a basis read from a file).

    Notes
    -----
    The constructor validates the fields (shapes against the model, no NaN or ``+inf`` in a
    local ``log Z_N``) and stores read-only views of the arrays, not copies: arrays passed in
    must not be changed afterwards. Replace fields with :func:`dataclasses.replace`.
    """

    model: LMDP
    log_Z_N: Any = field(repr=False)
    Q_T: Optional[np.ndarray] = field(default=None, repr=False)
    strategy: Union[Exact, Truncated] = Exact()
    method: str = "direct"
    tol: Optional[float] = None
    converged: bool = True
    unconverged: Optional[int] = 0
    sweeps: Optional[int] = 0
    entries: int = 0
    seconds: float = 0.0
    dask_workers: Optional[int] = None
    recomputed: Optional[int] = None
    _inputs: tuple = field(default=(), repr=False)  # what a basis kept on a cluster needs to recompute a block

    def __post_init__(self):
        m = self.model
        if not isinstance(m, LMDP):
            raise TypeError(f"model must be an lmdp.LMDP, got {type(m).__name__}")
        if m.T.size == 0:
            raise ValueError("a multitask basis needs terminal states: the model has none")
        object.__setattr__(self, "Q_T", check_tasks(self.Q_T, m.T.size))
        if not isinstance(self.strategy, (Exact, Truncated)):
            raise TypeError(f"strategy must be an lmdp.Exact or lmdp.Truncated, got {type(self.strategy).__name__}")
        K = m.T.size if self.Q_T is None else self.Q_T.shape[1]
        L = self.log_Z_N
        if isinstance(L, SparseLogBasis):
            values, problem = L.data, L.check()
        elif hasattr(L, "compute"):  # a dask array: its values stay on the cluster
            values, problem = None, None
        else:
            L = np.asarray(L)
            if L.dtype != np.float64:
                raise TypeError(f"log_Z_N must hold float64, got {L.dtype}")
            values, problem = L, None
            object.__setattr__(self, "log_Z_N", _frozen(L))
        if tuple(np.shape(L)) != (m.N.size, K):
            problem = f"shape {tuple(np.shape(L))}, expected {(m.N.size, K)} (non-terminal states, basis tasks)"
        if problem is None and values is not None and _any_nan_or_inf(values):
            bad = np.isnan(values) | (values == np.inf)
            if bad.any():
                cols = np.unique(L.indices[bad]) if isinstance(L, SparseLogBasis) else np.flatnonzero(bad.any(axis=0))
                problem = f"NaN or +inf entries in {cols.size} basis tasks, first: {cols[:5].tolist()}"
        if problem is not None:
            raise ValueError(f"log_Z_N is not a basis of this model: {problem}")
        for name in ("entries", "unconverged", "sweeps", "dask_workers", "recomputed"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 0):
                raise ValueError(f"{name} must be a count >= 0 (or None), got {v!r}")
        object.__setattr__(self, "converged", bool(self.converged))
        object.__setattr__(self, "seconds", float(self.seconds))

    @property
    def n_tasks(self) -> int:
        """Number of basis tasks ``K``."""
        return int(np.shape(self.log_Z_N)[1])

    @property
    def identity(self) -> bool:
        """Whether the tasks are the identity (``Q_T`` None: one per terminal state)."""
        return self.Q_T is None

    @property
    def truncated(self) -> bool:
        """Whether the basis was truncated (a :class:`Truncated` strategy): an approximate basis."""
        return isinstance(self.strategy, Truncated)

    @property
    def on_cluster(self) -> bool:
        """Whether ``log_Z_N`` was left on a Dask cluster (``OnDask(keep="dask")``)."""
        return hasattr(self.log_Z_N, "compute")

    @property
    def memory_bytes(self) -> int:
        """Bytes of the stored ``log Z_N`` (on the cluster, for a basis kept there)."""
        return int(self.log_Z_N.nbytes)

    @property
    def description(self) -> str:
        """The method in words: ``"direct"``, ``"stable (margin 20)"``, ``"stable on 4 Dask workers"``, ..."""
        out = f"stable ({self.strategy.label})" if self.truncated else self.method
        return out if self.dask_workers is None else f"{out} on {self.dask_workers} Dask workers"

    def toarray(self) -> np.ndarray:
        """The dense ``log Z_N`` (built from the entries of a truncated basis; computed from the
        cluster for a basis kept there)."""
        L = self.log_Z_N
        if isinstance(L, SparseLogBasis):
            return L.toarray()
        if self.on_cluster:
            from ._presolve.dask import compute

            return compute(L)
        return L

    def updated(self, model: LMDP, *, states: ArrayLike | None = None, workers: int | None = None) -> Basis:
        r"""The basis of a changed model, solving again only the tasks whose desirability the change moves.

        Parameters
        ----------
        model : LMDP
            The changed model: rows of ``P`` or non-terminal rewards changed, states added or
            removed, goals (terminal states) added or removed. Its terminal rewards are
            ignored, as :func:`presolve` ignores them.
        states : array_like of int, optional
            ``states[i]``: the index in ``model`` of old state ``i``, or -1 where it was removed
            (length ``self.model.n_states``); None: the same numbering (the state counts must
            agree). States of ``model`` that no old state maps to are new.
        workers : int, optional
            Threads for the log-domain solves (as :func:`presolve`).

        Returns
        -------
        Basis
            Equal to ``presolve(model, self.strategy, Q_T=...)`` to the solver's tolerance, with
            ``recomputed`` the tasks solved again and ``seconds`` the time of the update. The
            tasks: for the identity basis, one per terminal state of ``model`` (a new goal is a
            new column, a removed goal drops its column); for other ``Q_T``, the old tasks on
            the terminals that remain (a task left with no terminal is dropped, a task that lost
            one is solved again), then a unit task for each new terminal.

        Raises
        ------
        ValueError
            For bad ``states``, a changed model without terminal states, or a basis kept on a
            Dask cluster (:meth:`gather` it first).
        TypeError
            For a model that is not an :class:`lmdp.LMDP`.

        Notes
        -----
        Task ``k`` is solved again when its old support (the states with ``z_k > 0``; its
        region, for a truncated basis) contains a state whose equation (3.1.20) changed, or
        when a changed state reaches one of its terminals in the changed model (within the
        radius, for ``Truncated(radius=)``). Otherwise its old column solves the changed
        system exactly and is kept (see :mod:`lmdp._presolve._update`). On a connected map with
        an exact basis every task reaches every state, so a change there moves every task but
        the new ones are still just new columns; a truncated basis, or a map of separate
        regions, moves only the tasks near the change. A margin-truncated basis
        (``Truncated(margin=)``) depends on all tasks together and is presolved again.

        A truncated basis of the identity's tasks (``Truncated(radius=)``) comes back with its
        entries merged on demand (:class:`lmdp._presolve._update.MergedLogBasis`, a
        :class:`SparseLogBasis`): its rows are read from this basis and the solves without
        writing the whole CSR again (every kept entry renumbered), until something reads the
        arrays ``indptr``, ``indices`` or ``data`` themselves; then every row is merged once.
        Until then it keeps this basis' arrays alive (shared, not copied).

        Examples
        --------
        >>> import numpy as np, lmdp
        >>> grid = lmdp.GridWorld.from_text("$...#...$\n....#....")
        >>> basis = lmdp.presolve(grid.to_lmdp())
        >>> cells = np.array(grid.cells, copy=True); cells[1, 7] = "#"  # block a cell on the right
        >>> new = lmdp.GridWorld(cells)
        >>> states = np.array([new.state_of(*grid.cell_of(s)) if grid.cell_of(s) != (1, 7) else -1
        ...                    for s in range(grid.n_states)])
        >>> up = basis.updated(new.to_lmdp(), states=states)
        >>> up.recomputed, up.n_tasks  # the left goal's task does not see the change
        (1, 2)
        """
        from ._presolve._update import updated_basis

        return updated_basis(self, model, states, workers=workers)

    def gather(self) -> Basis:
        """A basis kept on a Dask cluster, brought into local memory (the same basis otherwise)."""
        if not self.on_cluster:
            return self
        return dataclasses.replace(self, log_Z_N=self.toarray(), _inputs=())


def presolve(model: LMDP, strategy: Strategy = Exact(), *, Q_T: ArrayLike | None = None, tol: float = 1e-10,
             workers: int | None = None, callback: Callback | None = None) -> Basis:
    """Solve every basis task of ``model``: ``Z_N = (I - Q_N P_NN)^-1 Q_N P_NT Q_T`` (Algorithm 2).

    Parameters
    ----------
    model : LMDP
        Passive dynamics and non-terminal rewards shared by every task (its own terminal
        rewards are ignored). Transition rewards are supported.
    strategy : Exact, Truncated or OnDask
        How (see the module notes): ``Exact()`` (default), ``Truncated(margin=...)`` or
        ``Truncated(radius=...)``, ``OnDask(client, keep=..., truncation=...)``.
    Q_T : array_like, shape (n_terminal, K), optional
        The tasks: each column the exponentiated terminal rewards ``q_T`` of one basis task,
        non-negative. Default the identity: task ``k`` rewards terminal ``T[k]`` alone (reward
        0 there, ``-inf`` at the others).
    tol : float
        Tolerance of the log-domain solves.
    workers : int, optional
        Threads for the log-domain solves, each taking a block of basis columns (default: the
        CPUs this process may use). Not with :class:`OnDask`.
    callback : callable, optional
        ``callback(progress)`` with an :class:`lmdp.Progress` (stage ``"presolve"``, ``done``
        and ``total`` blocks of basis columns) as blocks finish; the return value is ignored.
        The older ``callback(done, total)`` still works, with a ``DeprecationWarning``.

    Returns
    -------
    Basis

    Raises
    ------
    ValueError
        For a model without terminal states, bad tasks, ``tol`` or ``workers``.
    TypeError
        For a strategy that is none of the three.
    lmdp.distributed.PresolveError
        When an :class:`OnDask` presolve loses its workers too often; nothing is returned.

    Examples
    --------
    >>> import lmdp
    >>> model = lmdp.GridWorld.named("paper").to_lmdp()
    >>> lmdp.presolve(model, lmdp.Truncated(margin=20)).description
    'stable (margin 20)'
    """
    return presolve_with(model, strategy, Q_T=Q_T, tol=tol, workers=workers,
                         notify=None if callback is None else notifier(callback, "presolve"))


def presolve_with(model: LMDP, strategy: Strategy, *, Q_T=None, tol: float = 1e-10, workers: int | None = None,
                  notify=None) -> Basis:
    """:func:`presolve` with the callback already a ``notify(done, total)`` (or None)."""
    if not isinstance(model, LMDP):
        raise TypeError(f"model must be an lmdp.LMDP, got {type(model).__name__}")
    if model.T.size == 0:
        raise ValueError("a multitask basis needs terminal states: the model has none")
    Q = check_tasks(Q_T, model.T.size)
    if not isinstance(strategy, (Exact, Truncated, OnDask)):
        raise TypeError(f"strategy must be lmdp.Exact(), lmdp.Truncated(...) or lmdp.OnDask(client), "
                        f"got {type(strategy).__name__}")
    if isinstance(tol, str):
        raise TypeError(f"tol must be a positive number, got {tol!r} (str)")
    check_tol("tol", tol)
    if workers is not None:
        check_count("workers", workers, 1)
    t0 = time.perf_counter()
    raw = strategy._solve(model, Q, tol=float(tol), workers=workers, notify=notify)
    log_Z = raw.log_X
    if isinstance(log_Z, tuple):  # the CSC structure of a truncated basis
        log_Z = SparseLogBasis.from_csc(*log_Z, shape=(model.N.size, model.T.size if Q is None else Q.shape[1]))
    return Basis(model=model, log_Z_N=log_Z, Q_T=Q, strategy=raw.strategy, method=raw.method, tol=float(tol),
                 converged=raw.unconverged == 0, unconverged=raw.unconverged, sweeps=raw.sweeps, entries=raw.entries,
                 seconds=time.perf_counter() - t0, dask_workers=raw.dask_workers, _inputs=raw.inputs)
