"""The LMDP model: passive dynamics, state rewards, terminal states (essay section 3.1).

The model knows nothing of solvers. It validates its input once, then hands out the
blocks of the essay's partitioned form (3.1.19) - ``P_NN``, ``P_NT``, ``q_N``, ``q_T`` -
and the log-domain system that the solvers share.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from ._logspace import inverse_index, segment_logsumexp
from ._validate import as_csr as _as_csr
from ._validate import check_mask, check_number, check_stochastic, input_eps, positions as _positions
from ._validate import first as _first

__all__ = ["LMDP"]

@dataclass(frozen=True)
class LogSystem:
    """The non-terminal system ``z_N = Q_N Lambda_NN z_N + Q_N Lambda_NT z_T`` in log form.

    ``indptr``/``indices`` are the CSR structure of ``Lambda_NN`` (indices into N, entries whose
    coefficient is exactly zero removed) and ``logdata`` holds ``log(q_i Lambda_ij)``;
    ``logb[i] = log(sum_j q_i Lambda_ij z_j)`` over terminal ``j``. Everything is kept in logs so
    that neither ``q`` nor ``z`` over- or underflows, whatever the temperature.
    """

    indptr: np.ndarray
    indices: np.ndarray
    logdata: np.ndarray
    logb: np.ndarray


class TerminalEdges(NamedTuple):
    """The transitions from non-terminal into terminal states, aligned arrays."""

    rows: np.ndarray  #: row in N
    cols: np.ndarray  #: column in T
    logc: np.ndarray  #: log(q_i Lambda_ij)


class LMDP:
    """A first-exit linearly-solvable MDP (essay section 3.1).

    Parameters
    ----------
    P : scipy.sparse matrix or array_like, shape (n, n)
        Passive (uncontrolled) dynamics; row ``i`` is the distribution of the next state from
        state ``i``. Must be row-stochastic; terminal rows must be absorbing. Any real
        dtype: converted to float64 once, rows checked to the precision of the given dtype
        (``max(1e-9, 4 * longest row * eps)``), and rows given in less than double precision
        (float32, float16) divided by their sums after the check.
    rewards : array_like, shape (n,)
        State rewards ``r(s)``. ``-inf`` is allowed (``q = 0``: the state is never entered by
        the optimal policy); NaN and ``+inf`` are not.
    terminal : array_like of bool, shape (n,)
        Mask of terminal (absorbing) states, the set ``T``; the others form ``N``.
    temperature : float, optional
        ``q = exp(r / temperature)`` and ``V = temperature * log z``. Default 1.
    transition_rewards : scipy.sparse matrix, shape (n, n), optional
        Transition-dependent rewards ``R(s, s')`` of section 3.2, only where ``P > 0``;
        the solvers then use ``Lambda = P * exp(R / temperature)`` (3.2.4).

    Raises
    ------
    ValueError
        For a wrong shape, a negative, NaN or infinite probability, a row that does not sum to
        one, a NaN or ``+inf`` reward, a terminal row that is not absorbing, or a singular
        system (a closed class of non-terminal states with reward 0 that never ends).
    TypeError
        For a temperature that is not a number (a bool, None) or a terminal mask that is not
        bools or numbers.

    Notes
    -----
    Blocks follow (3.1.19): ``P_NN``, ``P_NT``, ``q_N``, ``q_T``; ``N`` and ``T`` are index arrays
    computed once. The desirability ``z = exp(V / temperature)`` satisfies
    ``z_N = Q_N P_NN z_N + Q_N P_NT z_T`` (3.1.20) and ``z_T = q_T``.

    Examples
    --------
    >>> import numpy as np, scipy.sparse as sp
    >>> P = sp.csr_matrix([[0.5, 0.5], [0.0, 1.0]])
    >>> m = LMDP(P, rewards=[-1.0, 0.0], terminal=[False, True])
    >>> m.n_states, m.N.tolist(), m.T.tolist()
    (2, [0], [1])
    """

    def __init__(self, P: ArrayLike | sp.spmatrix, rewards: ArrayLike, terminal: ArrayLike, *, temperature: float = 1.0,
                 transition_rewards: sp.spmatrix | ArrayLike | None = None) -> None:
        eps = input_eps(P)
        P = _as_csr(P, "P")
        n = P.shape[0]
        if n == 0:
            raise ValueError("P has no states")
        self.P: sp.csr_matrix = P
        self.n_states: int = n
        self.temperature = self._check_temperature(temperature)
        self.rewards = self._check_rewards(rewards, n)
        self.terminal = check_mask(terminal, n)
        self._check_scale()
        check_stochastic(P, eps=eps)
        self.N = np.flatnonzero(~self.terminal)
        self.T = np.flatnonzero(self.terminal)
        self._check_absorbing()
        self.transition_rewards = None
        if transition_rewards is not None:
            self.transition_rewards = self._check_transition_rewards(transition_rewards)
        self._check_nonsingular()

    @classmethod
    def _trusted(cls, P: sp.csr_matrix, rewards: np.ndarray, terminal: np.ndarray, *,
                 temperature: float = 1.0) -> LMDP:
        """An LMDP from arrays the library built right by construction (a domain's ``to_lmdp``).

        ``P`` must be canonical float64 CSR (sorted indices, no duplicates, every stored entry
        positive) with rows that sum to one to rounding and absorbing terminal rows, ``rewards``
        float64 without NaN or ``+inf``, ``terminal`` a boolean mask: the O(nnz) passes that
        check these (and the canonicalising copy of ``P``) are skipped, and ``P``, ``rewards``
        and ``terminal`` are kept, not copied (``rewards`` and ``terminal`` are made read-only).
        What depends on the temperature (:meth:`_check_scale`) and the nonsingularity check are
        run as by the constructor, so such a model raises the constructor's errors.
        """
        self = object.__new__(cls)
        self.P = P
        self.n_states = int(P.shape[0])
        self.temperature = cls._check_temperature(temperature)
        rewards.setflags(write=False)
        terminal.setflags(write=False)
        self.rewards, self.terminal = rewards, terminal
        self._check_scale()
        self.N = np.flatnonzero(~terminal)
        self.T = np.flatnonzero(terminal)
        self.transition_rewards = None
        self._check_nonsingular()
        return self

    # ------------------------------------------------------------------ validation
    @staticmethod
    def _check_temperature(temperature) -> float:
        t = check_number("temperature", temperature, 0.0, np.inf, lo_open=True, kind="a positive number",
                         rule="a positive finite number")
        if not np.isfinite(t):
            raise ValueError(f"temperature must be a positive finite number, got {temperature!r}")
        return t

    def _check_scale(self, r_max: float | None = None) -> None:
        """Reject rewards that overflow, or are lost to underflow, once divided by the temperature.

        Both depend on the largest finite ``|r|`` only (division is monotone), found in one pass
        (``r_max``, where the caller has it); the states that overflow are looked for only when
        the largest one does.
        """
        r = self.rewards
        if r_max is None:
            r_max = float(np.max(np.abs(r), where=np.isfinite(r), initial=0.0))
        with np.errstate(over="ignore"):
            overflows = not np.isfinite(r_max / self.temperature)
        if overflows:
            with np.errstate(over="ignore"):
                bad = np.flatnonzero(np.isfinite(r) & ~np.isfinite(r / self.temperature))
            raise ValueError(
                f"rewards / temperature overflows in {bad.size} states (temperature {self.temperature:g}), first: "
                f"{_first(bad)}; use a larger temperature"
            )
        # The largest reward of ordinary size (not itself near the underflow range) must stay a
        # normal double once divided by the temperature: else the rewards are lost to rounding.
        small = np.finfo(np.float64).tiny
        if r_max >= small * 2.0**52 and r_max / self.temperature < small:
            raise ValueError(
                f"temperature {self.temperature:g} is too large for these rewards: the largest, {r_max:g}, divided "
                f"by the temperature underflows, so the rewards would be lost; use a temperature below "
                f"{r_max / small:.3g}"
            )

    @staticmethod
    def _check_rewards(rewards, n: int) -> np.ndarray:
        try:
            r = np.array(rewards, dtype=np.float64).reshape(-1) if np.ndim(rewards) else None
        except (TypeError, ValueError):
            raise ValueError("rewards must be an array of numbers") from None
        if r is None or np.shape(rewards) != (n,):
            raise ValueError(f"rewards must have shape ({n},), got {np.shape(rewards)}")
        bad = np.flatnonzero(np.isnan(r))
        if bad.size:
            raise ValueError(f"rewards are NaN in {bad.size} states, first: {_first(bad)}")
        bad = np.flatnonzero(r == np.inf)
        if bad.size:
            raise ValueError(f"rewards are +inf in {bad.size} states, first: {_first(bad)}")
        r.setflags(write=False)
        return r

    def _check_absorbing(self) -> None:
        P = self.P
        T = self.T
        if T.size == 0:
            return
        lens = np.diff(P.indptr)[T]
        # a terminal row is absorbing when its only entry is the diagonal (value 1 by the row-sum check)
        first = P.indices[np.minimum(P.indptr[T], P.indices.size - 1)]
        ok = (lens == 1) & (first == T)
        bad = T[~ok]
        if bad.size:
            raise ValueError(
                f"terminal states must be absorbing (P[t, t] = 1): {bad.size} are not, first: {_first(bad)}"
            )

    def _check_transition_rewards(self, R) -> sp.csr_matrix:
        R = _as_csr(R, "transition_rewards", shape=self.P.shape)
        bad = np.isnan(R.data) | (R.data == np.inf)
        if bad.any():
            raise ValueError(f"transition_rewards has {int(bad.sum())} NaN or +inf entries")
        pos, found = _positions(self.P, R)
        if not found.all():
            rows = np.repeat(np.arange(R.shape[0]), np.diff(R.indptr))[~found]
            cols = R.indices[~found]
            raise ValueError(
                f"transition_rewards has {int((~found).sum())} entries where P is 0, first at (row, col) "
                + ", ".join(f"({i}, {j})" for i, j in zip(rows[:5], cols[:5]))
            )
        return R

    def _check_nonsingular(self) -> None:
        """Reject closed classes of non-terminal states whose z-iteration matrix has spectral radius >= 1."""
        from scipy.sparse.csgraph import connected_components

        if self._rows_contract():
            return
        reach = self.reaches_terminal
        stuck = self.N[~reach[self.N] & (self.q[self.N] > 0)]
        if stuck.size == 0 and not self._has_positive_rewards:
            return
        M = self.system_matrix()  # Q_N Lambda_NN on N
        cand = np.flatnonzero(~reach[self.N]) if not self._has_positive_rewards else np.arange(self.N.size)
        if cand.size == 0:
            return
        sub = M[cand][:, cand]
        ncomp, labels = connected_components(sub, directed=True, connection="strong")
        rowsum = np.asarray(sub.sum(axis=1)).ravel()
        for c in range(ncomp):
            members = np.flatnonzero(labels == c)
            block = sub[members][:, members]
            inner = np.asarray(block.sum(axis=1)).ravel()
            if inner.max(initial=0.0) < 1.0 - 1e-12:
                continue  # row sums below one: spectral radius below one
            if members.size == 1:
                rho = inner[0]
            elif inner.min() >= 1.0 - 1e-12 and np.allclose(inner, rowsum[members]):
                rho = inner.min()
            else:
                rho = _spectral_radius(block)
            if rho >= 1.0 - 1e-12:
                states = self.N[cand[members]]
                why = "reward 0" if np.all(self.rewards[states] == 0) else "rewards that do not decay"
                raise ValueError(
                    f"singular system: a closed class of {states.size} non-terminal states with {why} never "
                    f"reaches a terminal state (spectral radius {rho:.6g} >= 1), first: {_first(states)}; "
                    "give these states a negative reward or a path to a terminal state"
                )

    def _rows_contract(self) -> bool:
        """Whether every row of ``Q_N Lambda_NN`` provably sums to less than ``1 - 1e-12``, the
        threshold of :meth:`_check_nonsingular`, which then has nothing to find.

        Without positive transition rewards ``Lambda <= P``, whose rows sum to at most ``1 + tol``
        (the row-sum tolerance of :func:`~lmdp._validate.check_stochastic`, at most
        ``max(1e-9, 4 L eps)`` for rows of ``L`` entries), so a row of ``Q_N Lambda_NN`` sums to
        at most ``q_max (1 + tol)`` plus the rounding of its sum (``L eps``): below the
        threshold when ``q_max (1 + 2 tol) <= 1 - 1e-9``, with ``tol = max(1e-9, 8 L eps)``.
        One pass over the rewards, where the full check needs a search of the graph.
        """
        R = self.transition_rewards
        if R is not None and bool(np.any(R.data > 0)):
            return False
        r_max = float(np.max(self.rewards, where=~self.terminal, initial=-np.inf))
        return _contracts(r_max, int(np.max(np.diff(self.P.indptr), initial=1)), self.temperature)

    @cached_property
    def _has_positive_rewards(self) -> bool:
        if np.any(self.rewards[self.N] > 0):
            return True
        R = self.transition_rewards
        return R is not None and bool(np.any(R.data > 0))

    # ------------------------------------------------------------------ the essay's blocks
    @cached_property
    def q(self) -> np.ndarray:
        """Exponentiated rewards ``q = exp(r / temperature)``, the diagonal of ``Q`` (3.1.17).

        May overflow for huge r; the solvers use logs.
        """
        with np.errstate(over="ignore"):
            return np.exp(self.rewards / self.temperature)

    @property
    def q_N(self) -> np.ndarray:
        """``q`` on the non-terminal states, the diagonal of ``Q_N`` (3.1.19)."""
        return self.q[self.N]

    @property
    def q_T(self) -> np.ndarray:
        """``q`` on the terminal states: ``z_T = q_T`` (3.1.19)."""
        return self.q[self.T]

    @cached_property
    def Lambda(self) -> sp.csr_matrix:
        """``Lambda = P * exp(R / temperature)`` (3.2.4); ``P`` itself without transition rewards."""
        if self.transition_rewards is None:
            return self.P
        E = self.transition_rewards.copy()
        E.data = np.expm1(E.data / self.temperature)
        return (self.P + self.P.multiply(E)).tocsr()

    @cached_property
    def log_Lambda_data(self) -> np.ndarray:
        """``log Lambda`` on ``P``'s sparsity pattern (entries aligned with ``P.data``)."""
        logd = _log(self.P.data)
        R = self.transition_rewards
        if R is not None:
            pos, _ = _positions(self.P, R)
            logd = logd.copy()
            logd[pos] += R.data / self.temperature
        return logd

    @cached_property
    def _blocks(self) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        P = self.P
        PN = P[self.N]
        return PN[:, self.N].tocsr(), PN[:, self.T].tocsr()

    @property
    def P_NN(self) -> sp.csr_matrix:
        """Passive transitions among non-terminal states (3.1.19)."""
        return self._blocks[0]

    @property
    def P_NT(self) -> sp.csr_matrix:
        """Passive transitions from non-terminal to terminal states (3.1.19)."""
        return self._blocks[1]

    @cached_property
    def log_system(self) -> LogSystem:
        """The system of (3.1.20) over ``N`` in log form (see :class:`LogSystem`)."""
        base = self.__dict__.get("_log_base")
        if base is not None:  # a model of other terminal rewards (with_terminal_rewards): the same matrix
            return LogSystem(base.indptr, base.indices, base.logdata, self.log_rhs(1.0))
        n = self.n_states
        P = self.P
        u = self.rewards / self.temperature
        rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(P.indptr))
        logc = u[rows] + self.log_Lambda_data  # log(q_i Lambda_ij)
        pos = inverse_index(self.N, n)
        from_N = ~self.terminal[rows]
        to_N = ~self.terminal[P.indices]
        with np.errstate(invalid="ignore"):
            keep = from_N & to_N & (logc > -np.inf)
        # Lambda_NN part
        kN = keep
        counts = np.bincount(pos[rows[kN]], minlength=self.N.size)
        indptr = np.zeros(self.N.size + 1, dtype=np.int64)
        np.cumsum(counts, out=indptr[1:])
        indices = pos[P.indices[kN]]
        logdata = logc[kN]
        return LogSystem(indptr, indices.astype(np.int64), logdata, self.log_rhs(1.0))

    @cached_property
    def _terminal_edges(self) -> TerminalEdges:
        from ._kernels import terminal_edge_entries

        P = self.P
        rows, at = terminal_edge_entries(P.indptr, P.indices, self.terminal)
        cols = np.searchsorted(self.T, P.indices[at]).astype(np.int64)
        logw = self.log_Lambda_data[at] if self.transition_rewards is not None else _log(P.data[at])
        return TerminalEdges(rows, cols, self.rewards[self.N[rows]] / self.temperature + logw)

    @property
    def terminal_edges(self) -> TerminalEdges:
        """The transitions from N into T (kept per edge so that the discounted form can use
        ``z_T^gamma``): row in N, column in T, ``log(q_i Lambda_ij)``."""
        return self._terminal_edges

    @cached_property
    def _logb(self) -> np.ndarray:
        """``log(Q_N Lambda_NT z_T)`` over N (:meth:`log_rhs` of ``gamma = 1``), read-only: it is kept
        with the model and shared by every solve."""
        logb = self._log_rhs(1.0)
        logb.setflags(write=False)
        return logb

    def with_terminal_rewards(self, r_T: ArrayLike) -> LMDP:
        """The same model with other terminal rewards (a new task of section 4.1), without re-validation.

        Terminal rewards cannot make a valid model invalid, so ``P``, the blocks and the
        non-terminal system are shared; only ``q_T`` and what depends on it change. The new
        ``rewards`` array is written on first use (a composed task's solution never reads it).
        """
        r = np.array(r_T, dtype=np.float64)  # a copy: the caller's array may change afterwards
        if r.shape != (self.T.size,):
            raise ValueError(f"r_T must have shape ({self.T.size},), got {r.shape}")
        if np.any(np.isnan(r)) or np.any(r == np.inf):
            raise ValueError("terminal rewards must not be NaN or +inf")
        return self._with_checked_terminal_rewards(r)

    def _with_checked_terminal_rewards(self, r: np.ndarray) -> LMDP:
        """:meth:`with_terminal_rewards` of ``r``, already a float64 array of the caller's own of shape
        ``(|T|,)`` without NaN or ``+inf`` (a composed task's, checked in one compiled pass)."""
        new = object.__new__(LMDP)
        keep = {"P", "n_states", "temperature", "terminal", "N", "T", "transition_rewards", "Lambda",
                "log_Lambda_data", "_blocks", "reaches_terminal", "_terminal_edges"}
        self.terminal_edges  # noqa: B018 - share the computed edges
        new.__dict__.update({k: v for k, v in self.__dict__.items() if k in keep})
        new._lazy_rewards = (self.rewards, self.T, r)
        new._log_base = self.log_system  # the new system shares its matrix; its right-hand side on first use
        return new

    @cached_property
    def rewards(self) -> np.ndarray:
        """State rewards ``r(s)`` (read-only). Set by the constructor; a model made by
        :meth:`with_terminal_rewards` writes its array here at the first read (a composed
        task's solution never reads it)."""
        lazy = self.__dict__.get("_lazy_rewards")
        if lazy is None:
            raise AttributeError("this LMDP has no rewards (made without its constructor)")
        base, T, r = lazy
        rewards = base.copy()
        rewards[T] = r
        rewards.setflags(write=False)
        return rewards

    @cached_property
    def valued_order(self) -> np.ndarray:
        """Non-terminal states (indices into ``N``) with a finite first-exit value, by hop distance.

        A state has a finite value when some path through states with ``q > 0`` reaches a
        terminal state with ``q > 0``; every other state has ``V = -inf``.
        """
        from ._positive import support_order

        if "log_system" in self.__dict__ or self.transition_rewards is not None:
            s = self.log_system
            return support_order(s.indptr, s.indices, s.logb)
        # the same search on P's own structure (the log system's, transposed), not building it
        from ._kernels import nn_transpose, reverse_bfs_t

        P = self.P
        tptr, tind = nn_transpose(P.indptr, P.indices, self.rewards / self.temperature, self.terminal)
        logb = self._logb
        return reverse_bfs_t(tptr, tind, logb > -np.inf, np.ones(logb.size, np.bool_), -1)[0]

    @cached_property
    def ordered_system(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The log system of :attr:`valued_order`'s states, rows and columns laid out in that order
        once: ``(indptr, indices, log data without the diagonal, log diagonal)``, what every sweep
        of ``stable`` and ``newton``'s lower bound reads (:func:`lmdp._kernels.permute_system`).

        Without transition rewards, and unless :attr:`log_system` is already built, it is read
        from ``P`` itself (:func:`lmdp._kernels.ordered_fill`, the same arrays): a first-exit
        ``stable`` solve then never holds the log system and its ordered copy side by side.
        """
        from ._kernels import ordered_fill, ordered_lengths, permute_system

        if "log_system" in self.__dict__ or self.transition_rewards is not None:
            s = self.log_system
            pptr, pind, plog, logdiag = permute_system(s.indptr, s.indices, s.logdata, self.valued_order)
            if pptr[-1] < 2**32 - 1:  # unsigned 32-bit positions: a sweep reads a third less
                pptr, pind = pptr.astype(np.uint32), pind.astype(np.uint32)
            return pptr, pind, plog, logdiag
        P = self.P
        order = self.valued_order
        m = order.size
        loc = np.full(self.n_states, -1, dtype=np.int64)  # each state's row in sweep order
        loc[self.N[order]] = np.arange(m)
        logw, u = _log(P.data), self.rewards / self.temperature
        itype = np.uint32 if P.nnz < 2**32 - 1 else np.int64  # at most P's entries
        pptr = np.zeros(m + 1, dtype=itype)
        ordered_lengths(P.indptr, P.indices, logw, u, loc, pptr)
        np.cumsum(pptr, out=pptr)
        # allocated here, not in the kernel: numpy asks for huge pages (fewer page faults)
        pind, plog, logdiag = np.empty(int(pptr[-1]), dtype=itype), np.empty(int(pptr[-1])), np.full(m, -np.inf)
        ordered_fill(P.indptr, P.indices, logw, u, loc, pptr, pind, plog, logdiag)
        return pptr, pind, plog, logdiag

    @cached_property
    def sweep_blocks(self) -> "tuple[np.ndarray, np.ndarray] | bool":
        """How :attr:`ordered_system`'s rows are cut into blocks that threads sweep side by side
        (:func:`lmdp._positive.sweep_blocks`; False for a small system or one whose rows read
        far-off rows)."""
        from ._positive import sweep_blocks

        pptr, pind, _, _ = self.ordered_system
        return sweep_blocks(pptr, pind)

    def log_rhs(self, gamma: float = 1.0) -> np.ndarray:
        """``log(Q_N Lambda_NT z_T^gamma)`` over N: the terminal part of (3.1.21), or of (3.1.22)
        (for ``gamma = 1`` the array kept with the model, :attr:`log_system`'s ``logb``)."""
        if gamma == 1.0:
            return self._logb
        return self._log_rhs(gamma)

    def _log_rhs(self, gamma: float) -> np.ndarray:
        e = self.terminal_edges
        lazy = self.__dict__.get("_lazy_rewards") if "rewards" not in self.__dict__ else None
        r_T = self.rewards[self.T] if lazy is None else lazy[2]  # a task's own r_T: its rewards not written
        vals = e.logc + gamma * (r_T / self.temperature)[e.cols]
        return segment_logsumexp(vals, e.rows, self.N.size)

    def system_matrix(self) -> sp.csr_matrix:
        """``Q_N Lambda_NN`` as CSR over N (the iteration matrix of 3.1.21; entries may underflow)."""
        s = self.log_system
        with np.errstate(under="ignore"):
            data = np.exp(s.logdata)
        m = self.N.size
        return sp.csr_matrix((data, s.indices, s.indptr), shape=(m, m))

    def system_rhs(self) -> np.ndarray:
        """``Q_N Lambda_NT z_T`` over N, the right-hand side of (3.1.20) (may underflow)."""
        with np.errstate(under="ignore"):
            return np.exp(self.log_system.logb)

    @cached_property
    def reaches_terminal(self) -> np.ndarray:
        """Mask of states with a positive-probability path (under P) to some terminal state."""
        from ._kernels import reverse_reach

        P = self.P
        return reverse_reach(P.indptr, P.indices, self.terminal.copy(), np.ones(self.n_states, dtype=np.bool_))

    def __repr__(self) -> str:
        return (
            f"LMDP(n_states={self.n_states}, n_terminal={self.T.size}, nnz={self.P.nnz}, "
            f"temperature={self.temperature:g}, transition_rewards={self.transition_rewards is not None})"
        )


def _contracts(r_max: float, longest: int, temperature: float) -> bool:
    """:meth:`LMDP._rows_contract`'s test from the largest non-terminal reward ``r_max`` and the
    longest row ``longest`` (entries) of a model without positive transition rewards."""
    tol = max(1e-9, 8.0 * longest * float(np.finfo(np.float64).eps))
    return bool(r_max / temperature <= np.log1p(-1e-9) - np.log1p(2.0 * tol))  # log q_max, no overflow


def _log(data: np.ndarray) -> np.ndarray:
    """``log`` of probabilities (``-inf`` for 0, without a warning): ``log Lambda`` without
    transition rewards, computed as :attr:`LMDP.log_Lambda_data` computes it."""
    with np.errstate(divide="ignore"):
        return np.log(data)


def _spectral_radius(M: sp.spmatrix) -> float:
    n = M.shape[0]
    if n <= 1500:
        return float(np.max(np.abs(np.linalg.eigvals(M.toarray())))) if n else 0.0
    from scipy.sparse.linalg import eigs

    vals = eigs(M.astype(np.float64), k=1, which="LM", return_eigenvectors=False, tol=1e-10, maxiter=10 * n)
    return float(np.abs(vals[0]))
