"""Multitask LMDPs (essay section 4.1, Algorithm 2): a basis of terminal-reward tasks, solved
once, from which any task in its span is solved by a blend.

Tasks share ``P`` and the non-terminal rewards and differ only in the terminal rewards. By
linearity (3.1.19), the desirability of ``q_T = Q_T w`` is ``z_N = Z_N w`` (4.1.1).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.optimize as sopt
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import _kernels
from ._positive import solve_basis, solve_positive_system
from .model import LMDP
from .solve import ACCEPT_RESIDUAL, AUTO_DIRECT_LIMIT, Solution, _residual, _valued_mask, solve

__all__ = ["BlendWarning", "MultitaskLMDP", "PresolveInfo", "SparseLogBasis"]

#: A blend whose relative residual ``||Q_T w - q_T|| / ||q_T||`` exceeds this is out of the span.
SPAN_TOL = 1e-9


from .errors import BlendWarning  # noqa: E402,F401  (defined in lmdp.errors)


@dataclass(frozen=True)
class PresolveInfo:
    """How the basis was solved.

    Attributes
    ----------
    method : str
        ``"direct"`` (one sparse LU, all right-hand sides) or ``"stable"`` (one element-wise
        accurate log-domain solve per basis task).
    seconds : float
    n_tasks : int
    memory_bytes : int
        Memory of the stored ``log Z_N``.
    converged : bool
        Every basis task met the tolerance.
    entries : int
        Entries of ``Z_N`` that are not exactly 0 (after truncation, the basis's real size).
    """

    method: str
    seconds: float
    n_tasks: int
    memory_bytes: int
    converged: bool
    entries: int


def _index_type(n_tasks: int):
    """Task indices fit 4 bytes for any realistic basis: 12 bytes per stored entry."""
    return np.int32 if n_tasks < 2**31 else np.int64


class SparseLogBasis:
    """A truncated basis stored by its entries: ``log Z_N`` row by row (CSR), ``-inf`` elsewhere.

    The entries are the logs themselves, so a stored 0 is ``z = 1``, not a missing entry.

    Attributes
    ----------
    indptr, indices, data : ndarray
        CSR by state: row ``i``'s tasks are ``indices[indptr[i]:indptr[i+1]]`` (int32) and
        their ``log z`` values ``data[...]``: 12 bytes per entry.
    shape : tuple of int
        ``(|N|, K)``.
    """

    def __init__(self, indptr, indices, data, shape):
        self.indptr, self.indices, self.data, self.shape = indptr, indices, data, tuple(shape)

    @classmethod
    def from_csc(cls, col_ptr, rows, vals, shape) -> SparseLogBasis:
        """From the CSC structure of :func:`lmdp._positive.solve_basis` (tasks as columns)."""
        pos = sp.csc_matrix((np.arange(1, vals.size + 1, dtype=np.int64), rows, col_ptr), shape=shape).tocsr()
        pos.sort_indices()
        return cls(pos.indptr.astype(np.int64), pos.indices.astype(_index_type(shape[1])), vals[pos.data - 1], shape)

    @property
    def nbytes(self) -> int:
        return int(self.indptr.nbytes + self.indices.nbytes + self.data.nbytes)

    @property
    def nnz(self) -> int:
        return int(self.data.size)

    def rows(self) -> np.ndarray:
        """The row of every entry."""
        return np.repeat(np.arange(self.shape[0]), np.diff(self.indptr))

    def row_reduce(self, ufunc, values: np.ndarray, empty: float) -> np.ndarray:
        """``ufunc.reduce`` of ``values`` (one per entry) over each row; ``empty`` for empty rows."""
        out = np.full(self.shape[0], empty)
        full = np.flatnonzero(np.diff(self.indptr))
        if full.size:
            out[full] = ufunc.reduceat(values, self.indptr[full])
        return out

    @classmethod
    def from_dense(cls, L: np.ndarray) -> SparseLogBasis:
        """The finite entries of a dense ``log Z_N``."""
        rows, cols = np.nonzero(np.isfinite(L))
        indptr = np.zeros(L.shape[0] + 1, np.int64)
        np.cumsum(np.bincount(rows, minlength=L.shape[0]), out=indptr[1:])
        return cls(indptr, cols.astype(_index_type(L.shape[1])), L[rows, cols].astype(np.float64), L.shape)

    def _entries_of(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions of the entries of ``rows`` (in order) and, for each, its index in ``rows``."""
        counts = self.indptr[rows + 1] - self.indptr[rows]
        at = np.repeat(self.indptr[rows] - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        return at, np.repeat(np.arange(rows.size), counts)

    def signed_logsumexp(self, rows: np.ndarray, w: np.ndarray) -> np.ndarray:
        """``log(sum_k w_k exp(log Z_N[i, k]))`` for the given rows, weights of any sign, from the
        entries alone (``-inf`` where the sum is not positive)."""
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


class MultitaskLMDP:
    """A library of LMDP tasks that differ in their terminal rewards (4.1, Algorithm 2).

    Parameters
    ----------
    model : LMDP
        Passive dynamics and non-terminal rewards shared by every task (its own terminal
        rewards are ignored). Transition rewards are supported.
    basis : array_like, shape (n_terminal, K), optional
        ``Q_T``: each column the exponentiated terminal rewards ``q_T`` of one basis task,
        non-negative. Default the identity: task ``k`` rewards terminal ``T[k]`` alone (reward
        0 there, ``-inf`` at the others).

    Examples
    --------
    >>> import lmdp
    >>> grid = lmdp.GridWorld.named("paper")
    >>> mt = lmdp.MultitaskLMDP(grid.to_lmdp()).presolve()
    >>> r_T = grid.to_lmdp().rewards[grid.to_lmdp().T]
    >>> sol = mt.solve_task(r_T)
    >>> bool(abs(sol.V[grid.start] - lmdp.solve(grid.to_lmdp()).V[grid.start]) < 1e-8)
    True
    """

    def __init__(self, model: LMDP, basis=None):
        self.model = model
        nT = model.T.size
        if nT == 0:
            raise ValueError("a multitask LMDP needs terminal states: the model has none")
        if basis is None:
            Q_T = np.eye(nT)
        else:
            Q_T = np.array(basis.toarray() if sp.issparse(basis) else basis, dtype=np.float64)
            if Q_T.ndim != 2 or Q_T.shape[0] != nT or Q_T.shape[1] == 0:
                raise ValueError(f"basis must have shape ({nT}, K) with K >= 1 (one row per terminal state), "
                                 f"got {Q_T.shape}")
            if not np.all(np.isfinite(Q_T)) or np.any(Q_T < 0):
                raise ValueError("basis entries must be finite and non-negative (they are exp(r_T))")
        self.Q_T = Q_T
        self._identity = basis is None
        self._log_Z_N: np.ndarray | None = None
        self._truncated = False
        self._cluster_inputs: tuple = ()
        self._scaled: tuple[np.ndarray, np.ndarray] | None = None  # row maxima of log Z_N, Z_N scaled by them
        self.info: PresolveInfo | None = None

    @property
    def n_tasks(self) -> int:
        """Number of basis tasks ``K``."""
        return self.Q_T.shape[1]

    # ------------------------------------------------------------------ presolve
    def _log_rhs(self) -> np.ndarray:
        """``log(Q_N Lambda_NT Q_T)``, shape (|N|, K), without forming ``exp`` of large logs."""
        m = self.model
        s = m.log_system
        e = m.terminal_edges
        r = e.rows
        out = np.full((s.logb.size, self.n_tasks), -np.inf)
        if self._identity:  # task k: only terminal k; each (row, terminal) edge appears once
            out[r, e.cols] = e.logc
            return out
        with np.errstate(divide="ignore"):
            logQ = np.log(self.Q_T)  # (nT, K)
        vals = e.logc[:, None] + logQ[e.cols]  # (edges, K)
        if vals.size:
            mx = np.full_like(out, -np.inf)
            np.maximum.at(mx, r, vals)
            acc = np.zeros_like(out)
            with np.errstate(invalid="ignore"):
                np.add.at(acc, r, np.where(np.isfinite(vals), np.exp(vals - mx[r]), 0.0))
            fin = np.isfinite(mx)
            with np.errstate(divide="ignore"):
                out[fin] = mx[fin] + np.log(acc[fin])
        return out

    def _sources(self, logB: np.ndarray | None):
        """Each basis task's right-hand side by its support: CSR by task of ``(rows, log b)``."""
        if self._identity:
            return task_sources(self.model)
        fin = np.isfinite(logB)
        cols, rows = np.nonzero(fin.T)
        ptr = np.zeros(self.n_tasks + 1, np.int64)
        np.cumsum(np.bincount(cols, minlength=self.n_tasks), out=ptr[1:])
        return ptr, rows.astype(np.int64), logB[rows, cols]

    def presolve(self, *, method: str = "auto", tol: float = 1e-10, radius: int | None = None,
                 margin: float | None = None, workers: int | None = None, client=None, keep: str = "gather",
                 blocks: int | None = None, callback=None) -> MultitaskLMDP:
        """Solve every basis task: ``Z_N = (I - Q_N P_NN)^-1 Q_N P_NT Q_T`` (Algorithm 2).

        Parameters
        ----------
        method : {"auto", "direct", "stable"}
            ``direct``: one sparse LU factorization and all ``K`` right-hand sides at once, exact
            while every ``z`` stays inside the double range. ``stable``: an element-wise accurate
            log-domain solve per task (the core solver's ``stable`` method, compiled for the
            whole basis), for domains where ``z`` underflows. ``auto``: ``stable`` beyond 20,000
            non-terminal states, else ``direct``, checked on its element-wise residual, and
            ``stable`` for the tasks where that exceeds 1e-9.
        tol : float
            Tolerance of the ``stable`` solves.
        radius : int, optional
            Truncate every basis task to the states within ``radius`` hops of its terminal
            state (``stable`` solves on that neighbourhood, ``z = 0`` beyond). The values near
            the boundary of a neighbourhood are slightly low (paths that leave it are cut).
        margin : float, optional
            Competitive truncation, in nats: solve task ``k`` only where its desirability is at
            least ``exp(-margin)`` times that of all basis tasks together, ``z_all = Z_N 1``
            (one extra solve), and set it to 0 beyond. Each state keeps only the tasks that can
            matter there, so the cost follows the tasks' regions, not ``n K``. See Notes.
        workers : int, optional
            Threads for the ``stable`` solves, each taking a block of basis columns (default:
            the CPUs this process may use).
        client : distributed.Client, optional
            Solve the blocks of basis columns on a Dask cluster instead
            (:func:`lmdp.distributed.solve_basis_on`): the system travels to every worker once,
            each block is solved where it lands. Implies ``method="stable"``. Without a client
            nothing of Dask is imported.
        keep : {"gather", "dask"}
            With a client: bring the basis back (default), or leave it in the workers' memory
            as a :class:`dask.array.Array` (``log_Z_N``); blends then run on the cluster.
        blocks : int, optional
            With a client: the number of blocks of columns (default four per worker thread).
        callback : callable, optional
            ``callback(done, total)`` as blocks of basis columns finish (for progress bars).

        Returns
        -------
        MultitaskLMDP
            ``self``, with ``log_Z_N``, ``Z_N`` and ``info`` set.

        Notes
        -----
        With ``margin``, task ``k``'s region grows from its terminal and a state joins it when a
        lower bound of ``z_k`` there is at least ``exp(-margin) z_all`` (first the bound of one
        sweep, then, for the states that failed, one update from the solved region). If beyond
        the region ``z_k <= c exp(-margin) z_all``, then
        ``0 <= z_k - z_k^trunc <= c exp(-margin) z_all`` everywhere: the truncated paths are
        those that leave the region, and from there on ``z_k`` is at most that fraction of
        ``z_all``. Since membership is tested on lower bounds, ``c`` is a small factor above 1
        (2 to 4 measured on grid worlds). A blend with weights ``w >= 0`` then has relative
        error at most ``c exp(-margin) K max(w) / min(w)``; for blends that put little weight
        near some states, :meth:`solve_task` notices by its residual check and solves the task
        flat instead.
        """
        if method not in ("auto", "direct", "stable"):
            raise ValueError(f"unknown presolve method {method!r}; choose auto, direct or stable")
        if radius is not None and (int(radius) != radius or radius < 0):
            raise ValueError(f"radius must be a non-negative integer, got {radius!r}")
        if margin is not None and not (np.isfinite(margin) and margin > 0):
            raise ValueError(f"margin must be a positive number of nats, got {margin!r}")
        if not (np.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a positive number, got {tol!r}")
        t0 = time.perf_counter()
        m = self.model
        s = m.log_system
        K = self.n_tasks
        logB = None if self._identity else self._log_rhs()
        truncating = radius is not None or margin is not None
        if radius is not None:
            radius = min(int(radius), s.logb.size)  # no path has more hops than states
        if keep not in ("gather", "dask") or (keep == "dask" and client is None):
            raise ValueError(f"keep must be 'gather', or 'dask' with a client; got {keep!r}")
        if method == "direct" and (truncating or client is not None):
            raise ValueError("radius, margin and client use the stable solves; method='direct' cannot take them")
        if truncating or client is not None or (method == "auto" and s.logb.size > AUTO_DIRECT_LIMIT):
            method = "stable"  # a large domain: z underflows, and each log-domain solve is cheaper than an LU
        logZ = entries = None
        inputs: tuple = ()
        todo = np.arange(K)
        used = "stable"
        if method in ("auto", "direct") and s.logb.size:
            logB = self._log_rhs() if logB is None else logB
            M = m.system_matrix()
            A = (sp.identity(M.shape[0], format="csc") - M).tocsc()
            with np.errstate(under="ignore", over="ignore"):
                B = np.exp(logB)
            Z = spla.splu(A).solve(B) if s.logb.size > 1 else B / A.toarray()[0, 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                logZ = np.log(np.maximum(Z, 0.0)).reshape(s.logb.size, K)
            used = "direct"
            if method == "direct":
                todo = np.zeros(0, dtype=int)
            else:
                todo = np.array([k for k in range(K) if not self._accurate(logZ[:, k], logB[:, k])], dtype=int)
                used = "direct" if todo.size == 0 else "direct+stable"
        converged = True
        if todo.size:
            ptr, rows, logb = self._sources(logB)
            if todo.size < K:  # the tasks the direct solve got wrong
                sel = [np.arange(ptr[k], ptr[k + 1]) for k in todo]
                ptr = np.concatenate([[0], np.cumsum([x.size for x in sel])]).astype(np.int64)
                idx = np.concatenate(sel)
                rows, logb = rows[idx], logb[idx]
            floor = None
            if margin is not None:
                logb_all = np.full(s.logb.size, -np.inf)
                np.logaddexp.at(logb_all, rows, logb)
                z_all = solve_positive_system(s.indptr, s.indices, s.logdata, logb_all, tol=tol)
                floor = z_all.log_x - float(margin)
                converged &= z_all.converged
            dense = not truncating or keep == "dask"  # a truncated basis is stored by its entries
            if client is not None:
                from .distributed import solve_basis_on

                res = solve_basis_on(client, s, ptr, rows, logb, tol=tol, max_hops=radius, floor=floor,
                                     dense=dense, blocks=blocks, keep=keep, callback=callback)
            else:
                res = solve_basis(s, ptr, rows, logb, tol=tol, max_hops=radius, floor=floor, dense=dense,
                                  workers=workers, callback=callback)
            converged &= res.unconverged == 0
            if logZ is None:
                logZ, entries = res.log_X, res.entries
                if not dense:
                    logZ = SparseLogBasis.from_csc(*res.log_X, shape=(s.logb.size, K))
                inputs = res.inputs
            else:
                logZ[:, todo] = res.log_X
        if logZ is None:  # no non-terminal states
            logZ = np.full((s.logb.size, K), -np.inf)
        if radius is not None:
            used = f"stable (radius {int(radius)})"
        elif margin is not None:
            used = f"stable (margin {float(margin):g})"
        if client is not None:
            used += f" on {len(client.nthreads())} Dask workers"
        if entries is None:
            entries = int(np.isfinite(logZ).sum())
        info = PresolveInfo(used, time.perf_counter() - t0, K, int(logZ.nbytes), bool(converged), int(entries))
        self._set_presolved(logZ, info, truncated=truncating)
        self._cluster_inputs = inputs  # what a basis kept on a cluster needs to recompute a lost block
        return self

    def _set_presolved(self, log_Z_N, info: PresolveInfo, *, truncated: bool) -> MultitaskLMDP:
        """Install a solved basis (from :meth:`presolve`, or read back by :func:`lmdp.load`)."""
        self._log_Z_N = log_Z_N
        self._scaled = None
        self._truncated = bool(truncated)
        self.info = info
        return self

    @property
    def is_truncated(self) -> bool:
        """Whether the basis was truncated (``presolve(radius=...)`` or ``margin=...``)."""
        return self._truncated

    @property
    def on_cluster(self) -> bool:
        """Whether the basis was left on a Dask cluster (``presolve(client=..., keep="dask")``)."""
        return self._log_Z_N is not None and hasattr(self._log_Z_N, "compute")

    def gather(self) -> MultitaskLMDP:
        """Bring a basis kept on a Dask cluster into local memory (a no-op otherwise); ``self``."""
        if self.on_cluster:
            self._log_Z_N = self._compute(self._log_Z_N)
            self._scaled = None
            self._cluster_inputs = ()
        return self

    @staticmethod
    def _compute(x) -> np.ndarray:
        """A dask result, with the loss of a block (and of what it needs) said plainly."""
        from concurrent.futures import CancelledError

        from .distributed import PresolveError

        for attempt in range(3):  # a computation caught by a worker's death is cancelled: run it again
            try:
                return np.asarray(x.compute())
            except CancelledError as e:
                if attempt == 2:
                    raise PresolveError(f"the basis kept on the Dask cluster lost blocks it cannot recompute ({e}); "
                                        "presolve again") from e
                time.sleep(0.5 * (attempt + 1))

    def _accurate(self, u_N: np.ndarray, logb: np.ndarray) -> bool:
        s = self.model.log_system
        valued = solve_positive_support(s, logb)
        if np.any(valued & ~np.isfinite(u_N)):
            return False
        G = _kernels.log_bellman(s.indptr, s.indices, s.logdata, logb, np.where(valued, u_N, -np.inf), 1.0,
                                 np.empty(u_N.size))
        return not valued.any() or float(np.max(np.abs(u_N[valued] - G[valued]))) <= 1e-9

    def _blend_log(self, w: np.ndarray) -> np.ndarray:
        """``log(Z_N w)`` row by row: one product with the row-scaled basis (sparse for a truncated one), exact fallback.

        ``Z_N = exp(r) * Zr`` with ``r`` the row maxima of ``log Z_N``, so ``Zr`` lies in
        ``[0, 1]`` with a 1 in every row and ``log(Z_N w) = r + log(Zr w)``. Rows where that
        product is not safely positive (zero weight on every column that matters, signed weights
        that cancel, or a subnormal result) are recomputed by an exact signed log-sum-exp.
        """
        if self._scaled is None:
            if self._log_Z_N is None:
                raise ValueError("call presolve() first")
            L = self._log_Z_N
            if self.on_cluster:  # row maxima come back; the scaled basis stays on the cluster
                import dask.array as da

                r = self._compute(L.max(axis=1))
                safe = np.where(np.isfinite(r), r, 0.0)
                Zr = da.exp(L - safe[:, None]).persist()
            elif isinstance(L, SparseLogBasis):
                safe = L.row_reduce(np.maximum, L.data, -np.inf)
                safe[~np.isfinite(safe)] = 0.0
                with np.errstate(under="ignore"):
                    Zr = sp.csr_matrix((np.exp(L.data - safe[L.rows()]), L.indices, L.indptr), shape=L.shape)
            else:
                r = np.max(L, axis=1, initial=-np.inf)
                safe = np.where(np.isfinite(r), r, 0.0)
                with np.errstate(under="ignore"):
                    Zr = np.exp(L - safe[:, None])
            self._scaled = (safe, Zr)
        safe, Zr = self._scaled
        acc = Zr @ w
        if self.on_cluster:
            acc = self._compute(acc)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = safe + np.log(acc)
        redo = ~(acc > 1e-290)  # also where the product lost precision in subnormal numbers
        if redo.any():
            idx = np.flatnonzero(redo)
            L = self._log_Z_N
            if isinstance(L, SparseLogBasis):
                out[redo] = L.signed_logsumexp(idx, w)
            else:
                out[redo] = _signed_logsumexp(self._compute(L[idx]) if self.on_cluster else L[idx], w)
        return out

    @property
    def log_Z_N(self) -> np.ndarray:
        """``log Z_N``, shape (|N|, K): element-wise accurate where ``Z_N`` itself underflows.

        A truncated basis is stored by its entries (:attr:`log_Z_N_entries`); this builds the
        dense array from them (``-inf`` elsewhere). A basis kept on a Dask cluster is a
        :class:`dask.array.Array`.
        """
        if self._log_Z_N is None:
            raise ValueError("call presolve() first")
        if isinstance(self._log_Z_N, SparseLogBasis):
            return self._log_Z_N.toarray()
        return self._log_Z_N

    @property
    def log_Z_N_entries(self) -> SparseLogBasis | None:
        """The entries of a truncated basis (:class:`SparseLogBasis`), or None for a dense one."""
        return self._log_Z_N if isinstance(self._log_Z_N, SparseLogBasis) else None

    @property
    def Z_N(self) -> np.ndarray:
        """The desirability matrix ``Z_N = [z_N^1, ..., z_N^K]`` (may underflow; see ``log_Z_N``)."""
        with np.errstate(under="ignore"):
            return np.exp(self.log_Z_N)

    def truncated(self, rtol: float = 1e-12) -> sp.csc_matrix:
        """``Z_N`` as a sparse matrix without the entries below ``rtol`` times their column's largest.

        For large domains most of a basis column is negligible next to its peak (z decays
        exponentially with the distance to the task's terminal): this keeps memory near the
        support that matters. Returns a CSC matrix (columns = tasks).
        """
        E = self.log_Z_N_entries
        if E is not None:  # straight from the entries
            rows = E.rows()
            peak = np.full(E.shape[1], -np.inf)
            np.maximum.at(peak, E.indices, E.data)
            keep = E.data >= peak[E.indices] + np.log(rtol)
            with np.errstate(under="ignore"):
                data = np.exp(E.data[keep])
            return sp.csc_matrix((data, (rows[keep], E.indices[keep])), shape=E.shape)
        L = np.asarray(self.log_Z_N)  # a basis on a cluster comes back here
        peak = np.max(L, axis=0, initial=-np.inf)
        keep = L >= peak + np.log(rtol)
        rows, cols = np.nonzero(keep)
        with np.errstate(under="ignore"):
            data = np.exp(L[rows, cols])
        return sp.csc_matrix((data, (rows, cols)), shape=L.shape)

    # ------------------------------------------------------------------ new tasks
    def blend(self, q_T, method: str = "pinv") -> tuple[np.ndarray, float]:
        """Weights ``w`` with ``Q_T w ~ q_T`` (4.1.1, 4.1.2) and the residual ``||Q_T w - q_T||``.

        Parameters
        ----------
        q_T : array_like, shape (n_terminal,)
            Exponentiated terminal rewards of the new task (non-negative).
        method : {"pinv", "nnls"}
            ``pinv``: Moore-Penrose least squares ``w = Q_T^+ q_T`` (the essay's choice);
            ``nnls``: non-negative least squares, so that ``Q_T w >= 0`` holds (the constraint
            of 4.1.2) and every blended ``z`` stays non-negative.

        Returns
        -------
        w : ndarray, shape (K,)
        residual : float

        Warns
        -----
        BlendWarning
            When ``q_T`` lies outside the span of the basis (relative residual above 1e-9).
        """
        q = np.asarray(q_T, dtype=np.float64)
        if q.shape != (self.Q_T.shape[0],):
            raise ValueError(f"q_T must have shape ({self.Q_T.shape[0]},), got {q.shape}")
        if not np.all(np.isfinite(q)) or np.any(q < 0):
            raise ValueError("q_T must be finite and non-negative (it is exp(r_T))")
        if method not in ("pinv", "nnls"):
            raise ValueError(f"unknown blend method {method!r}; choose pinv or nnls")
        if self._identity:  # Q_T = I: both methods give w = q_T exactly
            return q.copy(), 0.0
        w = np.linalg.lstsq(self.Q_T, q, rcond=None)[0] if method == "pinv" else sopt.nnls(self.Q_T, q)[0]
        residual = float(np.linalg.norm(self.Q_T @ w - q))
        if residual > SPAN_TOL * max(float(np.linalg.norm(q)), 1e-300):
            warnings.warn(
                f"q_T lies outside the span of the {self.n_tasks} basis tasks: residual {residual:.3g} "
                f"(relative {residual / max(float(np.linalg.norm(q)), 1e-300):.3g}); the solution is approximate",
                BlendWarning,
                stacklevel=2,
            )
        return w, residual

    def solve_task(self, r_T, *, method: str = "pinv", check: bool = True) -> Solution:
        """Solve the task with terminal rewards ``r_T`` by blending the basis: ``z_N = Z_N w``.

        Parameters
        ----------
        r_T : array_like, shape (n_terminal,)
            Terminal rewards (``-inf`` allowed); ``q_T = exp(r_T / temperature)``.
        method : {"pinv", "nnls"}
            How to compute the blend (see :meth:`blend`).
        check : bool
            Compute the element-wise residual of the blended solution against the task's
            Bellman equation (default). Without it, ``residual`` is NaN and ``converged`` only
            says that the presolve converged: the blend itself is then a single dense product.
            With a truncated basis (``presolve(radius=...)`` or ``margin=...``) a residual above
            1e-6 means the truncation matters for this task: it is then solved flat (with a
            :class:`BlendWarning`), and the result is that flat :func:`lmdp.solve`'s, its
            ``method`` included.

        Returns
        -------
        Solution
            With ``method="multitask"``; its ``policy()`` is (3.1.13) for the blended ``z``.
        """
        t0 = time.perf_counter()
        m = self.model
        r = np.asarray(r_T, dtype=np.float64)
        if r.shape != (m.T.size,):
            raise ValueError(f"r_T must have shape ({m.T.size},), got {r.shape}")
        if np.any(np.isnan(r)) or np.any(r == np.inf):
            raise ValueError("r_T must not be NaN or +inf")
        if not np.any(r > -np.inf):
            raise ValueError("r_T rewards no terminal state (all -inf): every value would be -inf")
        # scale q_T by its largest entry so that huge or tiny rewards stay representable
        u_T = r / m.temperature
        shift = float(np.max(u_T)) if np.isfinite(np.max(u_T)) else 0.0
        with np.errstate(under="ignore"):
            q = np.exp(u_T - shift)
        if self._identity and np.any(np.isfinite(u_T) & (q == 0.0)):
            # some weights underflow next to the largest: blend in log form, exactly (w = q_T)
            E = self.log_Z_N_entries
            if E is not None:
                x = E.data + np.where(np.isfinite(u_T), u_T, -np.inf)[E.indices]
                mx = E.row_reduce(np.maximum, x, -np.inf)
                safe = np.where(np.isfinite(mx), mx, 0.0)
                with np.errstate(under="ignore", invalid="ignore"):
                    acc = E.row_reduce(np.add, np.nan_to_num(np.exp(x - safe[E.rows()]), nan=0.0), 0.0)
                with np.errstate(divide="ignore"):
                    u_N = np.where(acc > 0, safe + np.log(np.where(acc > 0, acc, 1.0)), -np.inf)
            else:
                u_N = _log_weighted_logsumexp(np.asarray(self.log_Z_N), u_T)
        else:
            w, _ = self.blend(q, method=method)
            u_N = self._blend_log(w) + shift
        task = m.with_terminal_rewards(r)
        if check:
            valued = _valued_mask(task)
            u_N = np.where(valued, u_N, -np.inf)
            residual, relative, underflow = _residual(task, u_N, valued, 1.0)
            if self._truncated and relative > ACCEPT_RESIDUAL:
                warnings.warn(
                    f"the truncated basis ({self.info.method}) misses this task (blend residual {residual:.3g}): "
                    "it puts little weight near some states; solving it flat instead",
                    BlendWarning,
                    stacklevel=2,
                )
                return solve(task)
        else:
            residual, relative, underflow = float("nan"), float("nan"), 0
        u = np.empty(m.n_states)
        u[m.N] = u_N
        u[m.T] = u_T
        with np.errstate(under="ignore", over="ignore"):
            z = np.exp(u)
        V = u * m.temperature
        V[m.T] = r
        for a in (z, V):
            a.setflags(write=False)
        ok = bool(self.info.converged and (not check or relative <= ACCEPT_RESIDUAL))
        return Solution(task, z, V, ok, 0, residual, np.zeros(0), "multitask", time.perf_counter() - t0, None,
                        underflow)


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


def solve_positive_support(s, logb: np.ndarray) -> np.ndarray:
    """Mask of the rows of the log system ``s`` that reach ``logb > -inf``."""
    from ._positive import support_order

    mask = np.zeros(logb.size, dtype=bool)
    mask[support_order(s.indptr, s.indices, logb)] = True
    return mask


def _signed_logsumexp(L: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``log(sum_k w_k exp(L[:, k]))`` row by row, for weights of any sign (-inf where <= 0)."""
    nz = np.flatnonzero(w)
    L, w = L[:, nz], w[nz]
    with np.errstate(divide="ignore", invalid="ignore", under="ignore"):
        mx = np.max(L, axis=1, initial=-np.inf)
        safe = np.where(np.isfinite(mx), mx, 0.0)
        acc = np.exp(L - safe[:, None]) @ w  # every exponent <= 0: no overflow
        out = np.where(acc > 0, safe + np.log(np.where(acc > 0, acc, 1.0)), -np.inf)
    return out


def _log_weighted_logsumexp(L: np.ndarray, logw: np.ndarray) -> np.ndarray:
    """``log(sum_k exp(logw_k + L[:, k]))`` row by row, for weights given by their logs."""
    keep = np.isfinite(logw)
    X = L[:, keep] + logw[keep]
    with np.errstate(invalid="ignore", under="ignore"):
        mx = np.max(X, axis=1, initial=-np.inf)
        safe = np.where(np.isfinite(mx), mx, 0.0)
        acc = np.exp(X - safe[:, None]).sum(axis=1)
    return np.where(np.isfinite(mx), safe + np.log(np.where(acc > 0, acc, 1.0)), -np.inf)
