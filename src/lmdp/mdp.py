"""The finite MDP (essay section 2.2-2.3): one sparse transition matrix per action.

The baselines (value and policy iteration, Q-learning, MAXQ) work on this model; the LMDP
solvers know nothing of it.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import scipy.sparse as sp
from collections.abc import Sequence
from numpy.typing import ArrayLike

from ._validate import as_csr as _as_csr
from ._validate import check_mask, check_number, check_stochastic, input_eps, positions as _positions
from ._validate import first as _first

__all__ = ["MDP"]


class MDP:
    """A finite Markov decision process with terminal (absorbing) states.

    Parameters
    ----------
    P : sequence of scipy.sparse matrices or array_like, shape (A, S, S)
        ``P[a][s, s']`` is the probability of moving from ``s`` to ``s'`` under action ``a``
        (rows = from-state, row-stochastic).
    R : array_like, shape (S, A), or sequence of A sparse (S, S) matrices
        Rewards: ``R[s, a]`` for taking ``a`` in ``s``, or per transition ``R[a][s, s']`` (only
        where ``P[a][s, s'] > 0``). Must be finite: model a forbidden outcome by a large finite
        penalty, not ``-inf``.
    terminal : array_like of bool, shape (S,)
        Terminal states: absorbing under every action, worth 0 once entered (their rewards are
        ignored).
    discount : float, optional
        ``0 < gamma <= 1``. With ``gamma = 1`` (first-exit, total reward) a state from which no
        policy reaches a terminal state (``dead``, e.g. a walled-in cell) must have negative
        rewards only: its value is ``-inf``.

    Raises
    ------
    ValueError
        For wrong shapes, invalid probabilities, rows not summing to 1, non-finite rewards,
        terminal states that are not absorbing, a bad discount, or (undiscounted) states that
        can never end and have a reward >= 0.
    TypeError
        For a discount that is not a number (a bool, None) or a terminal mask that is not bools
        or numbers.

    Notes
    -----
    Stored as one CSR matrix ``P_stack`` of shape ``(S * A, S)`` whose row ``s * A + a`` is
    ``P[a][s]``, and the rewards ``R_stack`` aligned with its entries, so that
    ``Q = R + gamma * (P_stack @ V).reshape(S, A)`` is one sparse product (2.3.5).

    Examples
    --------
    >>> import numpy as np
    >>> P = [np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([[0.0, 1.0], [0.0, 1.0]])]
    >>> m = MDP(P, R=[[-1.0, -1.0], [0.0, 0.0]], terminal=[False, True])
    >>> m.n_states, m.n_actions
    (2, 2)
    """

    def __init__(self, P: Sequence | np.ndarray, R: ArrayLike, terminal: ArrayLike, *, discount: float = 1.0) -> None:
        mats = self._check_P(P)
        S, A = mats[0].shape[0], len(mats)
        self.n_states, self.n_actions = S, A
        self.terminal = check_mask(terminal, S)
        self.discount = self._check_discount(discount)
        blocks = [m.tocoo() for m in mats]
        rows = np.concatenate([b.row.astype(np.int64) * A + a for a, b in enumerate(blocks)])
        cols = np.concatenate([b.col for b in blocks])
        vals = np.concatenate([b.data for b in blocks])
        stack = sp.csr_matrix((vals, (rows, cols)), shape=(S * A, S))
        stack.sum_duplicates()
        stack.sort_indices()
        self.P_stack: sp.csr_matrix = stack
        self.R_stack = self._check_R(R, mats)
        self._check_absorbing()
        self.N = np.flatnonzero(~self.terminal)
        self.T = np.flatnonzero(self.terminal)
        #: States that no policy can bring to a terminal state; undiscounted, their value is -inf.
        self.dead = np.zeros(S, dtype=bool)
        if self.discount == 1.0:
            self._check_proper()

    @classmethod
    def _from_stack(cls, P_stack: sp.csr_matrix, R_stack: np.ndarray, terminal: np.ndarray, *, n_actions: int,
                    discount: float = 1.0) -> MDP:
        """An MDP from its stacked arrays, built by the library (a domain's ``to_mdp``): the
        stochastic rows, absorbing terminals and rewards are right by construction, so only the
        discount is checked and, undiscounted, the states that cannot end (as the constructor)."""
        self = object.__new__(cls)
        S = P_stack.shape[1]
        self.n_states, self.n_actions = S, int(n_actions)
        self.terminal = np.asarray(terminal, dtype=bool)
        self.discount = cls._check_discount(discount)
        self.P_stack, self.R_stack = P_stack, R_stack
        self.N = np.flatnonzero(~self.terminal)
        self.T = np.flatnonzero(self.terminal)
        self.dead = np.zeros(S, dtype=bool)
        if self.discount == 1.0:
            self._check_proper()
        return self

    # ------------------------------------------------------------------ validation
    @staticmethod
    def _check_P(P) -> list[sp.csr_matrix]:
        if sp.issparse(P) or (isinstance(P, np.ndarray) and P.ndim == 2):
            raise ValueError("P must be a sequence of per-action (S, S) matrices or an (A, S, S) array")
        try:
            P = list(P)
            eps = [input_eps(Pa) for Pa in P]
            mats = [_as_csr(Pa, f"P[{a}]") for a, Pa in enumerate(P)]
        except TypeError:
            raise ValueError("P must be a sequence of per-action (S, S) matrices or an (A, S, S) array") from None
        if not mats:
            raise ValueError("P has no actions")
        S = mats[0].shape[0]
        for a, Pa in enumerate(mats):
            if Pa.shape != (S, S):
                raise ValueError(f"P[{a}] has shape {Pa.shape}, expected ({S}, {S}) like P[0]")
            check_stochastic(Pa, f"P[{a}]", eps=eps[a])
        return mats

    @staticmethod
    def _check_discount(discount) -> float:
        return check_number("discount", discount, 0.0, 1.0, lo_open=True, kind="a number in (0, 1]",
                            rule="in (0, 1]")

    def _check_R(self, R, mats: list[sp.csr_matrix]) -> np.ndarray:
        S, A = self.n_states, self.n_actions
        stack = self.P_stack
        if isinstance(R, (list, tuple)) and R and (sp.issparse(R[0]) or np.ndim(R[0]) == 2):
            if len(R) != A:
                raise ValueError(f"per-transition R must have one (S, S) matrix per action ({A}), got {len(R)}")
            out = np.zeros(stack.nnz)
            for a, Ra in enumerate(R):
                Ra = _as_csr(Ra, f"R[{a}]", shape=(S, S))
                if not np.all(np.isfinite(Ra.data)):
                    raise ValueError(f"R[{a}] has non-finite rewards: use a large finite penalty instead of -inf")
                coo = Ra.tocoo()
                keys = sp.csr_matrix((coo.data, (coo.row.astype(np.int64) * A + a, coo.col)), shape=(S * A, S))
                keys.sort_indices()
                pos, found = _positions(stack, keys)
                if not found.all():
                    raise ValueError(f"R[{a}] has {int((~found).sum())} rewards on transitions with probability 0")
                out[pos] = keys.data
            return out
        try:
            Rsa = np.array(R, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("R must be an (S, A) array of numbers or a sequence of per-action (S, S) matrices") from None
        if Rsa.shape != (S, A):
            raise ValueError(f"R must have shape ({S}, {A}) (states, actions), got {Rsa.shape}")
        bad = np.flatnonzero(~np.isfinite(Rsa).all(axis=1))
        if bad.size:
            raise ValueError(
                f"R has non-finite rewards in {bad.size} states, first: {_first(bad)}; "
                "use a large finite penalty instead of -inf"
            )
        rows = np.repeat(np.arange(S * A), np.diff(stack.indptr))
        return Rsa.ravel()[rows]

    def _check_absorbing(self) -> None:
        T = np.flatnonzero(self.terminal)
        if T.size == 0:
            return
        A = self.n_actions
        rows = (T[:, None] * A + np.arange(A)).ravel()
        st = self.P_stack
        lens = np.diff(st.indptr)[rows]
        first = st.indices[np.minimum(st.indptr[rows], max(st.nnz - 1, 0))]
        ok = ((lens == 1) & (first == np.repeat(T, A))).reshape(T.size, A).all(axis=1)
        if not ok.all():
            bad = T[~ok]
            raise ValueError(
                f"terminal states must be absorbing under every action: {bad.size} are not, first: {_first(bad)}"
            )

    def _check_proper(self) -> None:
        """Undiscounted: states that cannot end must be worth ``-inf`` (every reward there negative)."""
        from ._kernels import reverse_reach

        U = self.union_graph()
        reach = reverse_reach(U.indptr, U.indices, self.terminal.copy(), np.ones(self.n_states, np.bool_))
        dead = ~reach
        if dead.any():
            worst = self.R[dead].max(axis=1)
            bad = np.flatnonzero(dead)[worst >= 0]
            if bad.size:
                raise ValueError(
                    f"undiscounted MDP: {bad.size} states cannot reach a terminal state under any actions and "
                    f"have an action with reward >= 0 (their value is undefined), first: {_first(bad)}; add a path "
                    "to a terminal state, make their rewards negative or use discount < 1"
                )
        dead.setflags(write=False)
        self.dead = dead

    # ------------------------------------------------------------------ views
    def union_graph(self) -> sp.csr_matrix:
        """(S, S) pattern of the transitions possible under some action."""
        st = self.P_stack
        rows = np.repeat(np.arange(self.n_states * self.n_actions) // self.n_actions, np.diff(st.indptr))
        G = sp.csr_matrix((np.ones(st.nnz), (rows, st.indices)), shape=(self.n_states, self.n_states))
        G.sum_duplicates()
        G.sort_indices()
        return G

    @cached_property
    def R(self) -> np.ndarray:
        """Expected reward ``R[s, a] = sum_s' P[a][s, s'] R(s, a, s')``, shape (S, A); 0 on terminals."""
        st = self.P_stack
        out = np.zeros(st.shape[0])
        w = st.data * self.R_stack
        nz = np.diff(st.indptr) > 0
        out[nz] = np.add.reduceat(w, st.indptr[:-1][nz]) if w.size else 0.0
        out = out.reshape(self.n_states, self.n_actions)
        out[self.terminal] = 0.0
        return out

    @property
    def P(self) -> list[sp.csr_matrix]:
        """The per-action transition matrices ``P[a]`` (CSR, built on demand)."""
        A = self.n_actions
        return [self.P_stack[a::A].tocsr() for a in range(A)]

    def q_values(self, V: np.ndarray) -> np.ndarray:
        """``Q[s, a] = R[s, a] + gamma * sum_s' P[a][s, s'] V[s']`` (2.3.5), 0 on terminals."""
        Q = self.R + self.discount * (self.P_stack @ V).reshape(self.n_states, self.n_actions)
        Q[self.terminal] = 0.0
        return Q

    def __repr__(self) -> str:
        return (
            f"MDP(n_states={self.n_states}, n_actions={self.n_actions}, n_terminal={int(self.terminal.sum())}, "
            f"discount={self.discount:g})"
        )
