"""Piray & Daw's default representation ``M = (diag(exp(-r_N / T)) - P_NN)^-1``, kept up to date
when the world changes (Piray & Daw 2021).

With the library's conventions (``q = exp(r / T)``, 3.1.17), the first-exit equation (3.1.20)
``z_N = Q_N P_NN z_N + Q_N P_NT z_T`` is ``(Q_N^-1 - P_NN) z_N = P_NT q_T``, so

    z_N = M P_NT q_T,    M = (diag(exp(-r_N / T)) - P_NN)^-1.

``M`` depends on the non-terminal rewards and the dynamics among non-terminal states only:
a new goal or new terminal rewards are a product with ``M`` (:meth:`DefaultRepresentation.solve`);
a barrier or a reward change alters a few rows of ``A = diag(exp(-r_N / T)) - P_NN``, ``A' =
A + U V^T`` with ``U`` the ``k`` unit columns of the changed rows, and the Sherman-Morrison-
Woodbury identity

    (A + U V^T)^-1 = M - M U (I_k + V^T M U)^-1 V^T M

updates ``M`` at the cost of ``k`` columns of ``M`` and a ``k x k`` solve
(:meth:`DefaultRepresentation.update`). With transition rewards ``P`` is ``Lambda`` (3.2.4).
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike

from ._changes import Change, compare
from ._validate import check_count
from .model import LMDP
from .solve import Solution

__all__ = ["DefaultRepresentation"]

#: ``method="dense"`` refuses more non-terminal states than this (``8 n^2`` bytes: 3.2 GB) unless forced.
DENSE_LIMIT = 20_000
#: ``method="auto"`` is dense up to this many non-terminal states (200 MB), sparse beyond.
AUTO_DENSE_LIMIT = 5_000
#: ``|r_N / T|`` above this: ``exp(-r_N / T)`` over- or underflows the double range.
LOG_Q_LIMIT = 700.0
#: A capacitance matrix ``I + V^T M U`` worse conditioned than this: factorize again instead.
COND_LIMIT = 1e10


class DefaultRepresentation:
    """The default representation ``M = (diag(exp(-r_N / T)) - P_NN)^-1`` of an LMDP (Piray & Daw 2021).

    Parameters
    ----------
    model : LMDP
        The model. Its non-terminal rewards must satisfy ``|r_N / temperature| <= 700`` (or be
        ``-inf``: such a state is never entered, its row becomes the identity); else
        ``exp(-r_N / T)`` leaves the double range and the log-domain solvers
        (:func:`lmdp.solve`) are the tool.
    method : {"auto", "dense", "sparse"}
        ``"dense"``: the inverse ``M`` itself, ``8 |N|^2`` bytes (200 MB at 5,000 non-terminal
        states, 3.2 GB at 20,000) and ``O(|N|^3)`` time; refused beyond 20,000 non-terminal
        states unless ``force=True``. ``"sparse"``: a sparse LU factorization of ``A``
        (:func:`scipy.sparse.linalg.splu`) applied on demand instead of ``M``. ``"auto"``
        (default): dense up to 5,000 non-terminal states, sparse beyond.
    force : bool
        Build a dense ``M`` beyond 20,000 non-terminal states.
    max_rank : int, optional
        The most rank the low-rank corrections of :meth:`update` may accumulate before the
        representation is factorized again from the changed model (default
        ``min(512, max(16, |N| // 4))``).

    Attributes
    ----------
    model : LMDP
        The model represented.
    method : str
        ``"dense"`` or ``"sparse"``.
    rank : int
        Rank of the Woodbury corrections accumulated since the last factorization (0 after one).
    last_rank : int
        ``k``, the rows changed by the :meth:`update` that made this object (0 for a build).
    how : str
        How this object was obtained: ``"dense inverse"``, ``"sparse LU"``, ``"woodbury rank k"``,
        ``"unchanged"``, or ``"rebuilt (...)"`` when an update factorized again.
    seconds : float
        Wall-clock time of the build or of the update that made this object.

    Raises
    ------
    ValueError
        For rewards outside the range above, a dense representation beyond 20,000 non-terminal
        states without ``force``, an unknown ``method``, or a system whose inverse is not finite.
    TypeError
        For a model that is not an :class:`lmdp.LMDP`.

    Notes
    -----
    ``A = Q_N^-1 - Lambda_NN`` and ``z_N = M Lambda_NT q_T`` (3.1.20 multiplied by ``Q_N^-1``).
    The representation is computed in ``z``-space, not in logs: like ``lmdp.solve(method=
    "direct")`` it is norm-wise accurate, and a ``z`` far below ``max z`` (a value hundreds of
    nats below the best) has a large relative error or underflows; the :class:`lmdp.Solution`
    it returns reports that in its element-wise ``residual``, ``converged`` and ``underflow``.

    Updates never change ``self``: :meth:`update` returns a new representation sharing the
    factorization and one correction per update since, ``M_j = M_(j-1) - (M_(j-1) U_j) C_j^-1
    V_j^T M_(j-1)`` with the ``|N| x k_j`` columns ``M_(j-1) U_j`` and the LU of the ``k_j x k_j``
    capacitance matrix ``C_j = I + V_j^T M_(j-1) U_j`` (``|N| rank`` numbers in all): a product
    ``M b`` costs one product with ``M_0`` (or one LU solve) and ``O(|N| rank)``. It factorizes
    the changed model again instead when the accumulated rank would pass ``max_rank``, when a
    capacitance matrix is ill conditioned (condition above 1e10), or, for the sparse method
    without an explicit ``max_rank``, when ``k`` exceeds the break-even rank measured at the
    factorization (its time over that of one solve: an update costs about ``k`` solves).
    Removed states and states that became terminal keep their last row of ``A`` (nothing enters
    them any more, so the block of ``M`` over the live states is the inverse of theirs: the
    matrix is block triangular), which keeps the rank to the rows that really changed; added
    states are appended.

    References
    ----------
    Piray, P. and Daw, N. D. (2021). Linear reinforcement learning in planning, grid fields,
    and cognitive control. *Nature Communications* 12, 4942.

    Woodbury, M. A. (1950). Inverting modified matrices. Memorandum Report 42, Statistical
    Research Group, Princeton University.

    Examples
    --------
    >>> import numpy as np, lmdp
    >>> grid = lmdp.GridWorld.open(6, 6, goal=(0, 0))
    >>> dr = lmdp.DefaultRepresentation(grid.to_lmdp())
    >>> dr.method, dr.M.shape
    ('dense', (35, 35))
    >>> sol = dr.solve()
    >>> bool(np.allclose(sol.V, lmdp.solve(grid.to_lmdp()).V))
    True
    """

    def __init__(self, model: LMDP, *, method: str = "auto", force: bool = False,
                 max_rank: int | None = None) -> None:
        t0 = time.perf_counter()
        if not isinstance(model, LMDP):
            raise TypeError(f"DefaultRepresentation needs an lmdp.LMDP, got {type(model).__name__}")
        if method not in ("auto", "dense", "sparse"):
            raise ValueError(f"unknown method {method!r}; choose auto, dense or sparse")
        if not isinstance(force, (bool, np.bool_)):
            raise TypeError(f"force must be True or False, got {force!r}")
        if max_rank is not None:
            max_rank = check_count("max_rank", max_rank, 0)
        n = model.N.size
        if method == "auto":
            method = "dense" if n <= AUTO_DENSE_LIMIT else "sparse"
        if method == "dense" and n > DENSE_LIMIT and not force:
            raise ValueError(
                f"a dense default representation of {n} non-terminal states takes {8 * n * n / 1e9:.3g} GB (8 n^2 "
                f"bytes) and O(n^3) time; the limit is {DENSE_LIMIT}: use method='sparse' (a sparse LU), or "
                "force=True")
        A = _system(model)
        self._init(model, method, A, np.arange(n, dtype=np.int64), max_rank)
        self.how = "dense inverse" if method == "dense" else "sparse LU"
        self.seconds = time.perf_counter() - t0

    def _init(self, model: LMDP, method: str, A: sp.csr_matrix, live: np.ndarray, max_rank: int | None) -> None:
        """Factorize ``A`` (every slot live)."""
        m = A.shape[0]
        self.model = model
        self.method = method
        self._max_rank_arg = max_rank
        self._max_rank = max_rank if max_rank is not None else min(512, max(16, m // 4))
        self._m0 = m
        self._A = A
        self._live = live
        self._break_even = np.inf
        if method == "dense":
            if m:
                with np.errstate(over="ignore", invalid="ignore"):
                    M = sla.inv(A.toarray(), overwrite_a=True, check_finite=False)
                if not np.all(np.isfinite(M)):
                    raise ValueError("the default representation is not finite (the system is singular or its "
                                     "inverse overflows): use lmdp.solve")
            else:
                M = np.zeros((0, 0))
            M.setflags(write=False)
            self._M0, self._lu = M, None
        else:
            self._M0 = None
            self._lu = None
            if m:
                t0 = time.perf_counter()
                self._lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A")
                t1 = time.perf_counter()
                self._solve_lu(np.ones((m, 2)))
                t2 = time.perf_counter()
                # an update of rank k costs about k solves: beyond this, factorizing again is cheaper
                self._break_even = (t1 - t0) / max((t2 - t1) / 2, 1e-9)
        self._levels: tuple = ()
        self.rank = 0
        self.last_rank = 0
        self._dense_cache: np.ndarray | None = None

    # ------------------------------------------------------------------ the operator
    # M_t = M_0 (the identity on the slots added since), corrected by one level per update:
    # M_j = M_(j-1) - (M_(j-1) U_j) C_j^-1 V_j^T M_(j-1), applied in order; a level touches only
    # the slots that existed when it was made.
    @property
    def _m(self) -> int:
        return self._A.shape[0]

    def _apply(self, B: np.ndarray, *, levels: tuple | None = None) -> np.ndarray:
        """``M_t B`` over the slots (``B``: (m,) or (m, k)); ``levels`` default all."""
        m0 = self._m0
        out = np.array(B, dtype=np.float64, copy=True)
        if m0:
            top = out[:m0]
            if self._M0 is not None:
                out[:m0] = self._M0 @ top
            else:
                out[:m0] = self._solve_lu(top)
        return self._correct(out, levels)

    def _solve_lu(self, B: np.ndarray) -> np.ndarray:
        """``A_0^-1 B`` with the sparse LU, column by column (SuperLU is slower on blocks of them)."""
        if B.ndim == 1 or B.shape[1] == 1:
            return self._lu.solve(np.ascontiguousarray(B))
        out = np.empty(B.shape)
        for j in range(B.shape[1]):
            out[:, j] = self._lu.solve(np.ascontiguousarray(B[:, j]))
        return out

    def _columns(self, c: np.ndarray) -> np.ndarray:
        """``M_t[:, c]``: columns of ``M_0`` (dense; ``|c|`` solves with the LU), corrected."""
        m, m0 = self._m, self._m0
        E = np.zeros((m, c.size))
        E[c, np.arange(c.size)] = 1.0
        if self._M0 is None:
            return self._apply(E)
        inb = np.flatnonzero(c < m0)
        E[:m0, inb] = self._M0[:, c[inb]]  # the slots added since M_0 keep their unit columns
        return self._correct(E)

    def _correct(self, out: np.ndarray, levels: tuple | None = None) -> np.ndarray:
        """Apply the levels (default all) to ``out``, ``M_0`` already applied, in place."""
        for MU, C, Vt in self._levels if levels is None else levels:
            mj = MU.shape[0]
            out[:mj] -= MU @ sla.lu_solve(C, Vt @ out[:mj], check_finite=False)
        return out

    def _dense(self) -> np.ndarray:
        """``M_t`` over the slots, materialized (dense method only)."""
        if self._dense_cache is None:
            m, m0 = self._m, self._m0
            if m == m0 and not self._levels:
                D = self._M0
            else:
                D = np.eye(m)
                D[:m0, :m0] = self._M0
                self._correct(D)
                D.setflags(write=False)
            self._dense_cache = D
        return self._dense_cache

    # ------------------------------------------------------------------ public
    @property
    def M(self) -> np.ndarray:
        """``M`` itself, ``(|N|, |N|)`` over ``model.N`` in order (read-only; dense method only).

        After updates it is materialized once (``O(|N|^2 rank)``) and kept.
        """
        if self.method != "dense":
            raise ValueError("a sparse default representation holds no dense M (that is its point): use dot(B) for "
                             "M B, or build it with method='dense'")
        D = self._dense()
        live = self._live
        if live.size == D.shape[0] and np.array_equal(live, np.arange(live.size)):
            return D
        out = D[np.ix_(live, live)]
        out.setflags(write=False)
        return out

    @property
    def memory_bytes(self) -> int:
        """Bytes held: ``M_0`` (dense) or the LU factors (sparse), the corrections ``X``, ``Y`` and ``A``."""
        if self._M0 is not None:
            base = self._M0.nbytes
        elif self._lu is not None:
            base = 12 * (self._lu.L.nnz + self._lu.U.nnz)
        else:
            base = 0
        A = self._A
        levels = sum(MU.nbytes + C[0].nbytes + Vt.data.nbytes + Vt.indices.nbytes for MU, C, Vt in self._levels)
        return int(base + levels + A.data.nbytes + A.indices.nbytes + A.indptr.nbytes)

    def dot(self, B: ArrayLike) -> np.ndarray:
        """``M B``, rows and columns of ``M`` over ``model.N`` in order.

        Parameters
        ----------
        B : array_like, shape (|N|,) or (|N|, k)
            Vectors over the non-terminal states.

        Returns
        -------
        ndarray
            ``M B``, the shape of ``B``.
        """
        X = np.asarray(B, dtype=np.float64)
        n = self.model.N.size
        if X.ndim not in (1, 2) or X.shape[0] != n:
            raise ValueError(f"B must have shape ({n},) or ({n}, k) (the non-terminal states), got {X.shape}")
        full = np.zeros((self._m,) + X.shape[1:])
        full[self._live] = X
        return self._apply(full)[self._live]

    def solve(self, r_T: ArrayLike | None = None) -> Solution:
        """The solution for terminal rewards ``r_T``: ``z_N = M P_NT q_T`` (Piray & Daw's new goals).

        Parameters
        ----------
        r_T : array_like, shape (n_terminal,), optional
            Terminal rewards over ``model.T`` (default the model's own). ``-inf`` switches a goal
            off; a goal appears by giving it a finite reward. ``q_T`` is scaled by its largest
            entry, so terminal rewards do not overflow; those more than about 745 nats below the
            largest vanish.

        Returns
        -------
        Solution
            Of the model with these terminal rewards; ``method`` names the representation
            (``"default representation (dense)"``, ``"... (sparse LU, woodbury rank 12)"``),
            ``seconds`` the product alone. Its residual is checked element-wise.

        Raises
        ------
        ValueError
            For ``r_T`` of another shape, NaN or ``+inf``.
        """
        t0 = time.perf_counter()
        m = self.model
        if r_T is None:
            task, r = m, m.rewards[m.T]
        else:
            task = m.with_terminal_rewards(r_T)  # checks the shape, NaN and +inf
            r = task.rewards[m.T]
        u = r / m.temperature
        fin = np.isfinite(u)
        shift = float(u[fin].max()) if fin.any() else 0.0
        with np.errstate(under="ignore"):
            q = np.where(fin, np.exp(np.where(fin, u, 0.0) - shift), 0.0)
        b = _rhs(m) @ q
        full = np.zeros(self._m)
        full[self._live] = b
        z = self._apply(full)[self._live]
        with np.errstate(divide="ignore", invalid="ignore"):
            log_z = np.where(z > 0, np.log(np.where(z > 0, z, 1.0)), -np.inf) + shift
        label = "dense" if self.method == "dense" else "sparse LU"
        if self.rank:
            label += f", woodbury rank {self.rank}"
        return Solution.from_log_z(task, log_z, converged=True, n_iter=1, method=f"default representation ({label})",
                                   seconds=time.perf_counter() - t0)

    def update(self, model: LMDP, *, states: ArrayLike | None = None) -> DefaultRepresentation:
        """The representation of a changed model, by a Woodbury update of rank ``k`` (the rows that changed).

        Parameters
        ----------
        model : LMDP
            The changed model: other rows of ``P`` (a barrier: transitions into blocked states
            removed, rows renormalised), other non-terminal rewards, states added or removed,
            states that became terminal (a new goal) or stopped being terminal.
        states : array_like of int, optional
            ``states[i]``: the index in ``model`` of old state ``i``, or -1 where it was removed
            (length ``self.model.n_states``); None: the same numbering (then the state counts
            must agree). States of ``model`` that no old state maps to are new.

        Returns
        -------
        DefaultRepresentation
            Of ``model``; ``self`` is unchanged. ``how`` is ``"woodbury rank k"`` (``last_rank``
            is ``k``), ``"unchanged"``, or ``"rebuilt (...)"`` where the accumulated rank would
            pass ``max_rank`` or the update would be ill conditioned; ``seconds`` its time.

        Raises
        ------
        ValueError
            For bad ``states``, or a changed model outside the representable range (as the
            constructor).

        Notes
        -----
        The changed rows are found by comparing ``A' = diag(exp(-r'_N / T)) - P'_NN`` with
        ``A`` row by row (bit for bit), in the old numbering extended by the new states (a
        blocked cell changes the rows of its neighbours, not its own: see the class notes); then
        ``A' = A + U V^T`` with ``U`` the unit columns of the ``k`` changed rows and ``V^T``
        their differences, and ``M' = M - (M U) (I_k + V^T M U)^-1 (V^T M)``: ``k`` columns of
        ``M`` (``k`` solves with the sparse LU), ``V^T M U`` and the LU of a ``k x k`` matrix.
        Dense or sparse, ``M'`` is kept in that factored form.
        """
        t0 = time.perf_counter()
        if not isinstance(model, LMDP):
            raise TypeError(f"update needs an lmdp.LMDP, got {type(model).__name__}")
        old = self.model
        change = compare(old, model, states)
        new_of_old = change.new_of_old
        slot_of_old = np.full(old.n_states, -1, dtype=np.int64)
        slot_of_old[old.N] = self._live
        # slots of the new non-terminal states: an old non-terminal state keeps its slot
        slot_of_new = np.full(model.n_states, -1, dtype=np.int64)
        keep = (new_of_old >= 0) & (slot_of_old >= 0)
        keep[keep] &= ~model.terminal[new_of_old[keep]]
        slot_of_new[new_of_old[keep]] = slot_of_old[keep]
        fresh = model.N[slot_of_new[model.N] < 0]
        m_old = self._m
        slot_of_new[fresh] = m_old + np.arange(fresh.size)
        m = m_old + fresh.size
        live = slot_of_new[model.N]
        A_N = _system(model).tocoo()
        A_old = self._A if fresh.size == 0 else sp.block_diag((self._A, sp.identity(fresh.size)), format="csr")
        # dead slots (removed states, states now terminal) keep their old rows: nothing enters them,
        # so the live block of the inverse is the inverse of the live block (block triangular)
        dead = np.ones(m, dtype=bool)
        dead[live] = False
        Ad = A_old[np.flatnonzero(dead)].tocoo()
        dslots = np.flatnonzero(dead)
        A_new = sp.csr_matrix((np.r_[A_N.data, Ad.data], (np.r_[live[A_N.row], dslots[Ad.row]],
                                                          np.r_[live[A_N.col], Ad.col])), shape=(m, m))
        # only the rows of the changed non-terminal states, and of those stepping into a state that
        # became or stopped being terminal (the entry leaves or joins P_NN), can differ
        slots = np.sort(slot_of_new[_rows_that_can_change(old, model, change)])
        D = (A_new[slots] - A_old[slots]).tocsr()
        D.eliminate_zeros()
        differ = np.diff(D.indptr) > 0
        changed = slots[differ]
        k = changed.size
        if k == 0:
            out = self._derived(model, A_new, live, self._levels, "unchanged", 0)
            out.seconds = time.perf_counter() - t0
            return out
        if self.rank + k > self._max_rank:
            return self._rebuilt(model, f"rank {self.rank + k} > max_rank {self._max_rank}", t0)
        if self._max_rank_arg is None and k > self._break_even:
            return self._rebuilt(model, f"rank {k}: a new sparse LU is cheaper than {k} solves", t0)
        grown = self._derived(model, A_old, live, self._levels, "", 0)  # on m slots, before the change
        Vt = D[np.flatnonzero(differ)]
        MU = grown._columns(changed)  # (m, k): k columns of M (k solves with the LU)
        C = np.eye(k) + np.asarray(Vt @ MU)  # the capacitance matrix I + V^T M U
        try:
            cond = float(np.linalg.cond(C))
        except np.linalg.LinAlgError:
            cond = np.inf
        if not np.isfinite(cond) or cond > COND_LIMIT:
            return self._rebuilt(model, f"capacitance condition {cond:.3g}", t0)
        level = (MU, sla.lu_factor(C, check_finite=False), Vt)
        out = self._derived(model, A_new, live, self._levels + (level,), f"woodbury rank {k}", k)
        out.seconds = time.perf_counter() - t0
        return out

    def _derived(self, model: LMDP, A: sp.csr_matrix, live: np.ndarray, levels: tuple, how: str,
                 k: int) -> DefaultRepresentation:
        """A representation sharing this one's factorization, with other corrections."""
        out = object.__new__(DefaultRepresentation)
        out.__dict__.update(self.__dict__)
        out.model, out._A, out._live, out._levels = model, A, live, levels
        out.rank = int(sum(lv[0].shape[1] for lv in levels))
        out.last_rank = k
        out.how = how
        out._dense_cache = None
        out.seconds = 0.0
        return out

    def _rebuilt(self, model: LMDP, why: str, t0: float) -> DefaultRepresentation:
        out = DefaultRepresentation(model, method=self.method, force=True, max_rank=self._max_rank_arg)
        out.how = f"rebuilt ({why})"
        out.seconds = time.perf_counter() - t0
        return out

    def __repr__(self) -> str:
        return (f"DefaultRepresentation({self.method}, n_nonterminal={self.model.N.size}, rank={self.rank}, "
                f"how={self.how!r}, seconds={self.seconds:.3g})")


def _rows_that_can_change(old: LMDP, new: LMDP, change: Change) -> np.ndarray:
    """The non-terminal states of ``new`` whose row of ``A`` may differ from the old one: those
    :func:`~lmdp._changes.compare` finds changed, and their predecessors that step into a state
    that became or stopped being terminal."""
    flip = np.zeros(new.n_states, dtype=bool)
    kept = np.flatnonzero(change.new_of_old >= 0)
    flip[change.new_of_old[kept]] = old.terminal[kept] != new.terminal[change.new_of_old[kept]]
    maybe = change.changed_new.copy()
    if flip.any():
        P = new.P
        into = flip[P.indices]
        maybe[np.repeat(np.arange(new.n_states), np.diff(P.indptr))[into]] = True
    return np.flatnonzero(maybe & ~new.terminal)


def _check_range(model: LMDP) -> None:
    u = model.rewards[model.N] / model.temperature
    bad = np.flatnonzero(np.isfinite(u) & (np.abs(u) > LOG_Q_LIMIT))
    if bad.size:
        s = int(model.N[bad[0]])
        raise ValueError(
            f"the default representation needs |r / temperature| <= {LOG_Q_LIMIT:g} on the non-terminal states "
            f"(exp(-r / T) leaves the double range beyond): {bad.size} states are outside, first: state {s} "
            f"(r / T = {u[bad[0]]:.4g}); use lmdp.solve (log domain) or a larger temperature")


def _system(model: LMDP) -> sp.csr_matrix:
    """``A = diag(exp(-r_N / T)) - Lambda_NN`` over ``model.N`` (rows of ``q = 0``: the identity)."""
    _check_range(model)
    N = model.N
    L = model.Lambda[N][:, N].tocsr()
    if L.nnz and not np.all(np.isfinite(L.data)):
        raise ValueError("P * exp(R / temperature) overflows: the default representation needs finite transition "
                         "weights; use lmdp.solve")
    u = model.rewards[N] / model.temperature
    never = ~np.isfinite(u)  # q = 0: z = 0, the row becomes e_i
    d = np.exp(-np.where(never, 0.0, u))
    A = (sp.diags(d) - L).tocsr() if not never.any() else (sp.diags(np.where(never, 1.0, d))
                                                           - sp.diags((~never).astype(float)) @ L).tocsr()
    A.sum_duplicates()
    A.eliminate_zeros()
    A.sort_indices()
    return A


def _rhs(model: LMDP) -> sp.csr_matrix:
    """``Lambda_NT`` with the rows of ``q = 0`` removed: ``b = Lambda_NT q_T``."""
    L = model.Lambda[model.N][:, model.T].tocsr()
    never = ~np.isfinite(model.rewards[model.N])
    if never.any():
        L = (sp.diags((~never).astype(float)) @ L).tocsr()
    return L

