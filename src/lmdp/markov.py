"""Markov chains on a finite state space (essay section 2.1).

A :class:`MarkovChain` wraps a row-stochastic transition matrix ``P`` (row ``i`` is the
distribution of the next state from state ``i``) and answers the questions of section 2.1:
the ``n``-step distribution ``lambda^T P^n``, reducibility (definition 2.1.1), periodicity
(2.1.2), the stationary distribution ``pi^T P = pi^T``, reversibility (2.1.3), mean recurrence
times (2.1.4) and ergodicity (2.1.5).

Everything is sparse: graph structure comes from :mod:`scipy.sparse.csgraph`, linear systems
are solved with a sparse LU, and no ``n x n`` dense matrix is ever formed.
"""

from __future__ import annotations

from functools import cached_property
from numbers import Integral

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike
from scipy.sparse import csgraph
from scipy.sparse.linalg import splu

from ._validate import ROW_SUM_TOL, check_stochastic, input_eps
from ._validate import as_csr as _as_csr
from ._validate import first as _first

__all__ = ["MarkovChain"]


class MarkovChain:
    """A time-homogeneous Markov chain with transition matrix ``P`` (essay section 2.1).

    Parameters
    ----------
    P : scipy.sparse matrix or array_like, shape (n, n)
        One-step transition probabilities ``p_ij = Pr[X_{t+1} = j | X_t = i]``; rows are the
        from-state. Must be square, finite, non-negative, and every row must sum to one within
        ``1e-9``. Stored as canonical CSR in :attr:`P` (explicit zeros dropped); do not modify it.

    Raises
    ------
    ValueError
        For a matrix that is not 2-D or not square, an empty matrix, NaN, infinite or negative
        entries (naming the first offending ``(row, col)``), or rows that do not sum to one
        (naming the first offending rows and their sums).

    Notes
    -----
    The communicating classes are the strongly connected components of the graph with an edge
    ``i -> j`` wherever ``p_ij > 0`` (definition 2.1.1); a class is *closed* when no edge leaves
    it. In a finite chain the closed classes are exactly the recurrent classes, every other
    state is transient, and every recurrent state is positive recurrent (definition 2.1.4).
    The stationary distributions are the convex combinations of one distribution per closed
    class, so ``pi`` is unique exactly when there is one closed class.

    Examples
    --------
    >>> import numpy as np
    >>> mc = MarkovChain([[0.9, 0.1], [0.5, 0.5]])
    >>> mc.is_irreducible, mc.period(), mc.is_ergodic
    (True, 1, True)
    >>> np.round(mc.stationary_distribution(), 6).tolist()
    [0.833333, 0.166667]
    >>> np.round(mc.distribution(0, 2), 6).tolist()
    [0.86, 0.14]
    """

    def __init__(self, P: ArrayLike | sp.spmatrix) -> None:
        eps = input_eps(P)
        P = _as_csr(P, "P")
        if P.shape[0] == 0:
            raise ValueError("P has no states")
        check_stochastic(P, eps=eps)
        self.P: sp.csr_matrix = P
        self.n_states: int = P.shape[0]

    def __repr__(self) -> str:
        return (
            f"MarkovChain(n_states={self.n_states}, nnz={self.P.nnz}, "
            f"n_classes={self._n_classes}, n_closed={int(self._closed.sum())})"
        )

    # ------------------------------------------------------------------ n-step distribution
    def distribution(self, initial: int | ArrayLike, n: int) -> np.ndarray:
        """The distribution ``lambda^T P^n`` after ``n`` steps from ``lambda = initial``.

        Parameters
        ----------
        initial : int or array_like, shape (n_states,)
            A state index (the chain starts there with probability one) or a probability
            vector ``lambda`` (finite, non-negative, summing to one within ``1e-9``).
        n : int
            Number of steps, ``n >= 0``.

        Returns
        -------
        ndarray, shape (n_states,)
            ``lambda^T P^n``: in the essay's 1-based time, the distribution ``lambda(n+1)`` of
            ``X_{n+1}`` when ``X_1 ~ lambda(1)``.

        Raises
        ------
        ValueError
            For a state index out of range, a vector of the wrong shape, with NaN, infinite or
            negative entries or not summing to one, or a negative ``n``.
        TypeError
            For an ``initial`` that is neither an integer state nor a vector (a float, a bool)
            or an ``n`` that is not an integer.

        Notes
        -----
        Computed as ``n`` sparse products ``x <- P^T x`` (the recursion
        ``lambda(t+1)^T = lambda(t)^T P`` of section 2.1): ``O(n * nnz(P))`` time, no power of
        ``P`` is formed.

        Examples
        --------
        >>> mc = MarkovChain([[0.0, 1.0], [1.0, 0.0]])
        >>> mc.distribution(0, 3).tolist()
        [0.0, 1.0]
        """
        steps = _check_steps(n)
        x = self._initial(initial)
        PT = self._PT
        for _ in range(steps):
            x = PT @ x
        return x

    def _initial(self, initial) -> np.ndarray:
        n = self.n_states
        if _is_index(initial):
            i = int(initial)
            if not 0 <= i < n:
                raise ValueError(f"initial state {i} is out of range for a chain with {n} states")
            x = np.zeros(n)
            x[i] = 1.0
            return x
        if isinstance(initial, (bool, np.bool_)) or np.ndim(initial) == 0:
            raise TypeError(f"initial must be a state index or a probability vector of shape ({n},), got {initial!r}")
        try:
            x = np.array(initial, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("initial must be a state index or a probability vector of numbers") from None
        if x.shape != (n,):
            raise ValueError(
                f"initial must be a state index or a probability vector of shape ({n},), got shape {x.shape}"
            )
        for what, mask in (("NaN", np.isnan(x)), ("infinite", np.isinf(x)), ("negative", x < 0)):
            bad = np.flatnonzero(mask)
            if bad.size:
                raise ValueError(f"initial has {bad.size} {what} entries, first: {_first(bad)}")
        total = x.sum()
        if abs(total - 1.0) > ROW_SUM_TOL:
            raise ValueError(f"initial does not sum to 1 (tolerance {ROW_SUM_TOL:g}): sum {total:.12g}")
        return x

    @cached_property
    def _PT(self) -> sp.csr_matrix:
        return self.P.T.tocsr()

    # ------------------------------------------------------------------ classes (definition 2.1.1)
    @cached_property
    def _labels(self) -> np.ndarray:
        """Class label of every state; classes are numbered in order of their smallest state."""
        _, raw = csgraph.connected_components(self.P, directed=True, connection="strong")
        _, first, inv = np.unique(raw, return_index=True, return_inverse=True)
        rank = np.empty(first.size, dtype=np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(first.size)
        labels = rank[inv.ravel()]
        labels.setflags(write=False)
        return labels

    @property
    def _n_classes(self) -> int:
        return int(self._labels.max()) + 1

    @cached_property
    def _edges(self) -> tuple[np.ndarray, np.ndarray]:
        """``(u, v)`` for every edge ``u -> v`` with ``p_uv > 0``."""
        P = self.P
        return np.repeat(np.arange(self.n_states, dtype=np.int64), np.diff(P.indptr)), P.indices.astype(np.int64)

    @cached_property
    def _closed(self) -> np.ndarray:
        """Mask over classes: True where no edge leaves the class."""
        u, v = self._edges
        lab = self._labels
        leaves = lab[u] != lab[v]
        closed = np.ones(self._n_classes, dtype=bool)
        closed[lab[u[leaves]]] = False
        return closed

    def _classes(self, which: np.ndarray) -> list[np.ndarray]:
        lab = self._labels
        order = np.argsort(lab, kind="stable")
        groups = np.split(order, np.cumsum(np.bincount(lab, minlength=self._n_classes))[:-1])
        return [groups[c] for c in np.flatnonzero(which)]

    def communicating_classes(self) -> list[np.ndarray]:
        """The communicating classes (definition 2.1.1).

        Returns
        -------
        list of ndarray
            One sorted array of states per class, classes ordered by their smallest state.
            States ``i`` and ``j`` share a class when each is accessible from the other.

        Notes
        -----
        The strongly connected components of the graph of ``P``
        (:func:`scipy.sparse.csgraph.connected_components`, ``connection="strong"``).

        Examples
        --------
        >>> mc = MarkovChain([[0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5]])
        >>> [c.tolist() for c in mc.communicating_classes()]
        [[0, 1], [2]]
        """
        return self._classes(np.ones(self._n_classes, dtype=bool))

    def closed_classes(self) -> list[np.ndarray]:
        """The closed (recurrent) classes (definitions 2.1.1, 2.1.4): communicating classes that no edge leaves.

        Returns
        -------
        list of ndarray
            One sorted array of states per closed class, ordered by their smallest state. A
            finite chain has at least one.

        Examples
        --------
        >>> mc = MarkovChain([[0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5]])
        >>> [c.tolist() for c in mc.closed_classes()]
        [[0, 1]]
        """
        return self._classes(self._closed)

    @property
    def transient_states(self) -> np.ndarray:
        """Sorted states outside every closed class: those the chain eventually leaves for good."""
        return np.flatnonzero(~self._closed[self._labels])

    @property
    def is_irreducible(self) -> bool:
        """Whether every state is accessible from every other (definition 2.1.1): one class."""
        return self._n_classes == 1

    # ------------------------------------------------------------------ periods (definition 2.1.2)
    @cached_property
    def _periods(self) -> np.ndarray:
        """Period of every class; 0 for a class without a cycle (a state that never returns).

        BFS levels from one root per class over the edges inside classes; the period of a
        strongly connected class is the gcd of ``level[u] + 1 - level[v]`` over its edges.
        """
        n = self.n_states
        u, v = self._edges
        lab = self._labels
        inside = lab[u] == lab[v]
        u, v = u[inside], v[inside]
        _, roots = np.unique(lab, return_index=True)
        # one BFS from a super-source (node n) joined to the root of every class
        indptr = np.concatenate([np.searchsorted(u, np.arange(n + 1)), [u.size + roots.size]])
        indices = np.concatenate([v, roots])
        G = sp.csr_matrix((np.ones(indices.size), indices, indptr), shape=(n + 1, n + 1))
        level = csgraph.dijkstra(G, directed=True, indices=n, unweighted=True).astype(np.int64)
        periods = np.zeros(self._n_classes, dtype=np.int64)
        np.gcd.at(periods, lab[u], level[u] + 1 - level[v])
        periods.setflags(write=False)
        return periods

    def period(self, state: int | None = None) -> int:
        """The period ``gcd{n >= 1 : Pr[X_{n+1} = i | X_1 = i] > 0}`` (definition 2.1.2).

        Parameters
        ----------
        state : int, optional
            The state ``i``. Without it, the period of an irreducible chain (all its states
            share one period).

        Returns
        -------
        int
            The period of ``state``'s communicating class (period is a class property);
            ``0`` when the state can never return to itself (the set is empty, the period is
            undefined: a transient class of one state without a self-loop).

        Raises
        ------
        ValueError
            For a state out of range, or no ``state`` on a reducible chain.
        TypeError
            For a state that is not an integer (a float, a bool).

        Notes
        -----
        One breadth-first search per class gives levels ``level``; the period is the gcd of
        ``level[u] + 1 - level[v]`` over the edges ``u -> v`` inside the class. ``O(nnz(P))``.

        Examples
        --------
        >>> MarkovChain([[0, 1, 0], [0, 0, 1], [1, 0, 0]]).period()
        3
        """
        if state is None:
            if not self.is_irreducible:
                raise ValueError(
                    f"P is reducible ({self._n_classes} communicating classes) and the period is a property of "
                    "a class: pass state= to get the period of that state's class"
                )
            return int(self._periods[0])
        return int(self._periods[self._labels[self._check_state(state, "state")]])

    @property
    def is_aperiodic(self) -> bool:
        """Whether every state that can return to itself has period 1 (definition 2.1.2).

        States that never return (period undefined, see :meth:`period`) are ignored.
        """
        p = self._periods
        return bool(np.all(p[p > 0] == 1))

    @property
    def is_ergodic(self) -> bool:
        """Irreducible and aperiodic (definition 2.1.5): finite irreducible chains are positive recurrent."""
        return self.is_irreducible and self.is_aperiodic

    # ------------------------------------------------------------------ stationary distributions
    @cached_property
    def _class_stationary(self) -> np.ndarray:
        """Zero on transient states; on each closed class, that class's stationary distribution."""
        n = self.n_states
        P = self.P
        lab = self._labels
        closed = self._closed[lab]
        _, firsts = np.unique(lab, return_index=True)
        reps = firsts[self._closed]
        is_rep = np.zeros(n, dtype=bool)
        is_rep[reps] = True
        rest = np.flatnonzero(closed & ~is_rep)
        pi = np.zeros(n)
        pi[reps] = 1.0
        if rest.size:
            # pi_j = sum_i pi_i p_ij over j in a closed class C with pi_r = 1 at its representative r:
            # (I - P_{C-r, C-r})^T x = P_{r, C-r}^T; closed classes do not touch, so one block-diagonal solve
            A = self._I_minus_P(rest).T
            b = np.asarray(P[reps][:, rest].sum(axis=0)).ravel()
            pi[rest] = np.maximum(_solve(A, b), 0.0)
        mass = np.bincount(lab, weights=pi, minlength=self._n_classes)
        pi[closed] /= mass[lab[closed]]
        pi.setflags(write=False)
        return pi

    def stationary_distributions(self) -> np.ndarray:
        """One stationary distribution ``pi^T P = pi^T`` (section 2.1) per closed class, zero elsewhere.

        Returns
        -------
        ndarray, shape (k, n_states)
            Row ``c`` is the unique stationary distribution supported on the ``c``-th closed
            class of :meth:`closed_classes`; every stationary distribution of the chain is a
            convex combination of the rows. Dense: ``k * n_states`` floats.

        Examples
        --------
        >>> mc = MarkovChain([[1.0, 0.0, 0.0], [0.25, 0.5, 0.25], [0.0, 0.0, 1.0]])
        >>> mc.stationary_distributions().tolist()
        [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
        """
        classes = self.closed_classes()
        out = np.zeros((len(classes), self.n_states))
        pi = self._class_stationary
        for c, members in enumerate(classes):
            out[c, members] = pi[members]
        return out

    def stationary_distribution(self) -> np.ndarray:
        """The unique ``pi`` with ``pi^T P = pi^T``, ``pi >= 0``, ``sum(pi) = 1`` (section 2.1).

        Returns
        -------
        ndarray, shape (n_states,)
            Positive everywhere for an irreducible chain (up to underflow: in a large, strongly
            biased chain some ``pi_i`` may be below the smallest double); for a reducible chain
            with a single closed class (the rest transient), zero on the transient states.

        Raises
        ------
        ValueError
            When there are ``k > 1`` closed classes, so that ``pi`` is not unique; use
            :meth:`stationary_distributions`.

        Notes
        -----
        One equation of ``(I - P)^T pi = 0`` is replaced by fixing ``pi_r = 1`` at one state
        ``r`` of the class, leaving the non-singular sparse system
        ``(I - P_{-r,-r})^T x = P_{r,-r}^T`` (an M-matrix: every state reaches ``r``). The
        diagonal ``1 - p_ii`` is taken as ``sum_{j != i} p_ij``, which keeps full relative
        accuracy when ``p_ii`` is close to 1 (as in GTH elimination). It is solved by sparse LU
        with one step of iterative refinement and normalised to sum one; all closed classes are
        solved at once (their blocks do not touch), which is what
        :meth:`stationary_distributions` uses too.

        Examples
        --------
        >>> mc = MarkovChain([[0.7, 0.3], [0.6, 0.4]])
        >>> np.round(mc.stationary_distribution(), 12).tolist()
        [0.666666666667, 0.333333333333]
        """
        k = int(self._closed.sum())
        if k != 1:
            raise ValueError(
                f"P is reducible with {k} closed classes, so the stationary distribution is not unique; "
                f"use stationary_distributions() for one per closed class (first states: "
                f"{_first([c[0] for c in self.closed_classes()])})"
            )
        return self._class_stationary.copy()

    # ------------------------------------------------------------------ reversibility (2.1.3)
    def is_reversible(self, tol: float = 1e-10) -> bool:
        """Whether detailed balance ``pi_i p_ij = pi_j p_ji`` holds for all ``i, j`` (2.1.3).

        Parameters
        ----------
        tol : float, optional
            Absolute tolerance on ``|pi_i p_ij - pi_j p_ji|`` (the flows sum to one). Default 1e-10.

        Returns
        -------
        bool

        Raises
        ------
        ValueError
            When the stationary distribution is not unique (see :meth:`stationary_distribution`)
            or ``tol`` is negative (or a string that is not a number).
        TypeError
            When ``tol`` is not a number (None, a list).

        Notes
        -----
        The flow matrix ``F = diag(pi) P`` is compared with its transpose on the union of
        their sparsity patterns.

        Examples
        --------
        >>> MarkovChain([[0.5, 0.5, 0.0], [0.25, 0.5, 0.25], [0.0, 0.5, 0.5]]).is_reversible()
        True
        """
        tol = _check_tol(tol)
        pi = self.stationary_distribution()
        F = sp.diags(pi) @ self.P
        D = (F - F.T).tocsr()
        return bool(np.abs(D.data).max(initial=0.0) <= tol)

    # ------------------------------------------------------------------ recurrence and passage (2.1.4)
    def mean_recurrence_times(self) -> np.ndarray:
        """Mean recurrence times ``M_i = E[T_i]``, the expected return time to ``i`` (2.1.4).

        Returns
        -------
        ndarray, shape (n_states,)
            ``1 / pi_i`` for a state of a closed class (``pi`` that class's stationary
            distribution): finite, since every recurrent state of a finite chain is positive
            recurrent. ``inf`` for a transient state (it fails to return with positive
            probability). For an irreducible chain, ``1 / stationary_distribution()``
            (``inf`` where ``pi_i`` underflows).

        Notes
        -----
        Kac's formula: ``M_i = 1 + sum_j p_ij m_ji`` with ``m_ji`` the mean first passage time
        from ``j`` to ``i`` (:meth:`mean_first_passage_times`).

        Examples
        --------
        >>> MarkovChain([[0, 1, 0], [0, 0, 1], [1, 0, 0]]).mean_recurrence_times().tolist()
        [3.0, 3.0, 3.0]
        """
        closed = self._closed[self._labels]
        out = np.full(self.n_states, np.inf)
        out[closed] = 1.0 / self._class_stationary[closed]
        return out

    def mean_first_passage_times(self, target: int | ArrayLike) -> np.ndarray:
        """Expected hitting time ``m_i = E[min{t >= 0 : X_t in A} | X_0 = i]`` of a target set ``A``.

        Parameters
        ----------
        target : int, array_like of int, or array_like of bool, shape (n_states,)
            The target set ``A``: a state, a non-empty list of states, or a mask.

        Returns
        -------
        ndarray, shape (n_states,)
            ``0`` on ``A``; ``inf`` where ``A`` is reached with probability below one (it is
            unreachable, or the chain can get stuck where it is); elsewhere the finite solution
            of ``(I - P_SS) m_S = 1`` over those states ``S``.

        Raises
        ------
        ValueError
            For an empty target, states out of range, or a mask of the wrong shape.

        Notes
        -----
        ``m_i`` is infinite exactly when, avoiding ``A``, state ``i`` can reach a state from
        which ``A`` is unreachable; both sets come from breadth-first searches on the reversed
        graph. On the remaining states ``I - P_SS`` is a non-singular M-matrix; one sparse LU
        solve with one refinement step.

        Examples
        --------
        >>> mc = MarkovChain([[0.5, 0.5, 0.0], [0.25, 0.5, 0.25], [0.0, 0.5, 0.5]])
        >>> mc.mean_first_passage_times(2).tolist()
        [8.0, 6.0, 0.0]
        """
        A = self._target_mask(target)
        n = self.n_states
        P = self.P
        doomed = ~_reverse_reach(P, A)  # A unreachable
        open_rows = (sp.diags((~A).astype(np.float64)) @ P).tocsr()  # edges out of A removed
        open_rows.eliminate_zeros()
        stuck = _reverse_reach(open_rows, doomed)  # can reach a doomed state while avoiding A
        m = np.zeros(n)
        m[stuck] = np.inf
        S = np.flatnonzero(~A & ~stuck)
        if S.size:
            m[S] = _solve(self._I_minus_P(S), np.ones(S.size))
        return m

    @cached_property
    def _leave_rates(self) -> np.ndarray:
        """``sum_{j != i} p_ij``: ``1 - p_ii`` without the cancellation when ``p_ii`` is close to 1."""
        u, v = self._edges
        return np.bincount(u, weights=np.where(u != v, self.P.data, 0.0), minlength=self.n_states)

    def _I_minus_P(self, S: np.ndarray) -> sp.csr_matrix:
        """``I - P_SS`` with the diagonal taken from the off-diagonal row sums (as in GTH elimination)."""
        B = self.P[S][:, S].tocsr()
        B.setdiag(0.0)
        B.eliminate_zeros()
        return (sp.diags(self._leave_rates[S]) - B).tocsr()

    # ------------------------------------------------------------------ argument checks
    def _check_state(self, state, name: str) -> int:
        if not _is_index(state):
            raise TypeError(f"{name} must be an integer state index, got {state!r} ({type(state).__name__})")
        i = int(state)
        if not 0 <= i < self.n_states:
            raise ValueError(f"{name} {i} is out of range for a chain with {self.n_states} states")
        return i

    def _target_mask(self, target) -> np.ndarray:
        n = self.n_states
        if _is_index(target):
            return _mask(n, [self._check_state(target, "target")])
        t = np.asarray(target)
        if t.dtype == np.bool_ and t.ndim == 1:
            if t.shape != (n,):
                raise ValueError(f"target mask must have shape ({n},), got shape {t.shape}")
            A = t.copy()
        else:
            if t.ndim != 1 or (t.size and not np.issubdtype(t.dtype, np.integer)):
                raise ValueError(f"target must be a state, a list of states or a boolean mask of shape ({n},)")
            bad = np.flatnonzero((t < 0) | (t >= n))
            if bad.size:
                raise ValueError(
                    f"target has {bad.size} states out of range for a chain with {n} states, first: {_first(t[bad])}"
                )
            A = _mask(n, t)
        if not A.any():
            raise ValueError("target is empty: give at least one state")
        return A


# ---------------------------------------------------------------------- helpers
def _is_index(x) -> bool:
    return isinstance(x, Integral) and not isinstance(x, (bool, np.bool_))


def _check_steps(n) -> int:
    if not _is_index(n):
        raise TypeError(f"n must be a non-negative integer number of steps, got {n!r} ({type(n).__name__})")
    if int(n) < 0:
        raise ValueError(f"n must be a non-negative integer number of steps, got {n!r}")
    return int(n)


def _check_tol(tol) -> float:
    try:
        t = float(tol)
    except TypeError:
        raise TypeError(f"tol must be a non-negative number, got {tol!r}") from None
    except ValueError:
        raise ValueError(f"tol must be a non-negative number, got {tol!r}") from None
    if not t >= 0:  # also NaN
        raise ValueError(f"tol must be a non-negative number, got {tol!r}")
    return t


def _mask(n: int, states) -> np.ndarray:
    m = np.zeros(n, dtype=bool)
    m[np.asarray(states, dtype=np.int64)] = True
    return m


def _reverse_reach(P: sp.csr_matrix, sources: np.ndarray) -> np.ndarray:
    """Mask of states with a path (edges of ``P``, possibly empty) to some state in ``sources``."""
    n = P.shape[0]
    src = np.flatnonzero(sources)
    if src.size == 0:
        return np.zeros(n, dtype=bool)
    R = P.T.tocsr()
    # a super-source (node n) with an edge to every source; one BFS from it on the reversed graph
    G = sp.csr_matrix(
        (np.ones(R.nnz + src.size), np.concatenate([R.indices, src]), np.concatenate([R.indptr, [R.nnz + src.size]])),
        shape=(n + 1, n + 1),
    )
    order = csgraph.breadth_first_order(G, n, directed=True, return_predecessors=False)
    return _mask(n, order[order < n])


def _solve(A: sp.spmatrix, b: np.ndarray) -> np.ndarray:
    """Solve the non-singular sparse system ``A x = b`` by LU with one step of iterative refinement."""
    A = sp.csc_matrix(A)
    lu = splu(A)
    x = lu.solve(b)
    return x + lu.solve(b - A @ x)
