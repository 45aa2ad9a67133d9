"""The finite-horizon LMDP (3.1.23): time-indexed desirability and policies.

``z(t) = Q P(t) z(t + 1)``: the passive dynamics may change with time (``P=`` of
:func:`solve_finite_horizon`, a sequence of matrices or a callable ``t -> P(t)``), the model's
``P`` at every step by default. The discounted form (3.1.22) is :func:`lmdp.solve` with
``discount=``.
"""

from __future__ import annotations

import numbers
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Optional, Tuple, Union

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from . import _kernels
from ._logspace import inverse_index, segment_logsumexp
from ._validate import RngLike, as_csr, check_stochastic, first, input_eps, positions
from .model import LMDP
from .policy import controlled_policy

#: What ``solve_finite_horizon(P=...)`` takes: one matrix per step, or a function of the step.
Dynamics = Union[Sequence, Callable[[int], object]]

__all__ = ["FiniteHorizonSolution", "solve_finite_horizon"]


@dataclass(frozen=True, eq=False)
class FiniteHorizonSolution:
    """Time-indexed solution of (3.1.23), ``z(t) = Q P z(t + 1)``, ``t = horizon - 1, ..., 0``.

    Attributes
    ----------
    model : LMDP
    horizon : int
        Number of decision steps ``H``.
    V : ndarray, shape (H + 1, n)
        ``V[t]`` is the optimal value with ``H - t`` steps to go; ``V[H]`` is the final value.
    z : ndarray, shape (H + 1, n)
        ``exp(V / temperature)`` (may underflow; use ``V``).
    method : str
        ``"backward"`` (log-domain backward recursion).
    seconds : float
    converged : bool
        Always True: the recursion is exact after ``H`` steps.
    n_iter : int
        ``H``.
    dynamics : tuple of scipy.sparse.csr_matrix or None
        ``P(t)`` for ``t = 0, ..., H - 1`` as solved (canonical float64 CSR), or None: the
        model's ``P`` at every step.
    """

    model: LMDP
    horizon: int
    V: np.ndarray = field(repr=False)
    z: np.ndarray = field(repr=False)
    method: str = "backward"
    seconds: float = 0.0
    converged: bool = True
    n_iter: int = 0
    dynamics: Optional[Tuple[sp.csr_matrix, ...]] = field(default=None, repr=False)
    _log_lambda: Optional[Tuple[np.ndarray, ...]] = field(default=None, repr=False)

    def policy(self, t: int) -> sp.csr_matrix:
        """Controlled transitions at time ``t`` (``0 <= t < horizon``): ``pi_t ~ P(t) z(t + 1)`` (3.1.13 with 3.1.23).

        Parameters
        ----------
        t : int
            The time step.

        Returns
        -------
        scipy.sparse.csr_matrix
            Row-stochastic, with ``P(t)``'s sparsity pattern (see :func:`lmdp.controlled_policy`).
        """
        if not 0 <= t < self.horizon:
            raise ValueError(f"t must be in [0, {self.horizon}), got {t}")
        if self.dynamics is None:
            return controlled_policy(self.model, self.V[t + 1] / self.model.temperature)
        P, logd = self.dynamics[t], self._log_lambda[t]
        data = np.empty(P.nnz)
        _kernels.log_policy_data(P.indptr, P.indices, logd, self.V[t + 1] / self.model.temperature, P.data, data)
        return sp.csr_matrix((data, P.indices.copy(), P.indptr.copy()), shape=P.shape)

    def sample(self, start: int, *, rng: RngLike = None) -> np.ndarray:
        """Sample ``start, s_1, ..., s_k`` following ``pi_t``; stops at a terminal state or at ``horizon``.

        Parameters
        ----------
        start : int
            First state (at time 0).
        rng : numpy.random.Generator, int or None
            Source of randomness (``numpy.random.default_rng(rng)``).

        Returns
        -------
        ndarray of int
            The visited states, ``start`` first: at most ``horizon + 1`` of them.
        """
        from .policy import sample_trajectory

        from ._validate import check_state

        rng = np.random.default_rng(rng)
        path = [check_state("start", start, self.model.n_states)]
        for t in range(self.horizon):
            s = path[-1]
            if self.model.terminal[s]:
                break
            step = sample_trajectory(self.policy(t), s, self.model.terminal, rng=rng, max_steps=1)
            path.append(int(step[-1]))
        return np.asarray(path, dtype=np.int64)


def solve_finite_horizon(model: LMDP, horizon: int, *, final: ArrayLike | None = None,
                         P: Dynamics | None = None) -> FiniteHorizonSolution:
    """Solve the finite-horizon LMDP (3.1.23) by backward recursion in log form.

    Parameters
    ----------
    model : LMDP
        Rewards, terminal states, temperature and transition rewards; its ``P`` is the passive
        dynamics of every step unless ``P`` is given.
    horizon : int
        Number of steps ``H >= 0``.
    final : array_like, shape (n,), optional
        Final value ``V[H]`` of the non-terminal states (default 0: no cost after the horizon;
        ``-inf`` forbids ending outside a terminal state). Terminal states keep ``V = r_T``
        at every time: they are absorbing and pay their reward once (3.1.19).
    P : sequence of matrices, or callable, optional
        Time-varying passive dynamics ``P(t)``, ``t = 0, ..., H - 1``: a sequence of ``H``
        matrices (scipy.sparse or 2-D arrays; a 3-D array of shape ``(H, n, n)`` too) or a
        function ``t -> P(t)``, called once for each ``t`` in ``H - 1, ..., 0``. ``P(t)`` takes
        the state at time ``t`` to the state at time ``t + 1``. Each is checked as the model's
        ``P`` is: shape ``(n, n)``, row-stochastic, and the model's terminal states absorbing
        (``P(t)[s, s] = 1``: the terminal pattern cannot change with time). Transition rewards
        of the model apply where ``P(t)`` has an entry that ``model.transition_rewards`` has too
        (0 elsewhere). The same matrix object given for several steps is prepared once.

    Returns
    -------
    FiniteHorizonSolution
        With ``dynamics`` the ``P(t)`` used (None without ``P``); ``policy(t)`` follows ``P(t)``.

    Raises
    ------
    ValueError
        For a horizon that is not a non-negative integer, ``final`` of another shape or with NaN
        or ``+inf``, a sequence whose length is not the horizon, or a ``P(t)`` of another shape,
        not stochastic, or whose terminal rows are not absorbing (the message names ``t``).
    TypeError
        For a horizon of another type, or ``P`` neither a sequence nor a callable (a single
        matrix: leave ``P`` out to use the model's at every step).

    Notes
    -----
    ``log z_t(i) = r_i / temperature + log sum_j Lambda_t(i, j) z_{t+1}(j)`` for ``i`` in N,
    ``Lambda_t = P(t) exp(R / temperature)`` (3.2.4), computed with a max-shifted
    log-sum-exp, so no step underflows.

    Examples
    --------
    >>> import lmdp
    >>> m = lmdp.GridWorld.named("tiny").to_lmdp()
    >>> sol = lmdp.solve_finite_horizon(m, 5)
    >>> sol.V.shape[0], sol.horizon
    (6, 5)

    Dynamics that change with time, here the model's ``P`` on even steps and staying put on odd
    ones (the terminal rows are absorbing in both):

    >>> import scipy.sparse as sp
    >>> stay = sp.identity(m.n_states, format="csr")
    >>> tv = lmdp.solve_finite_horizon(m, 5, P=lambda t: m.P if t % 2 == 0 else stay)
    >>> len(tv.dynamics), bool((tv.V[0] <= sol.V[0] + 1e-12).all())
    (5, True)
    """
    if isinstance(horizon, (bool, np.bool_)) or not isinstance(horizon, numbers.Real):
        raise TypeError(f"horizon must be a non-negative integer, got {horizon!r} ({type(horizon).__name__})")
    try:
        ok = int(horizon) == horizon and horizon >= 0  # 3.0 is accepted, 1.5 is not
    except (ValueError, OverflowError):  # nan, inf
        ok = False
    if not ok:
        raise ValueError(f"horizon must be a non-negative integer, got {horizon!r}")
    horizon = int(horizon)
    t0 = time.perf_counter()
    n, tau = model.n_states, model.temperature
    fin = np.zeros(n) if final is None else np.array(final, dtype=np.float64)
    if fin.shape != (n,):
        raise ValueError(f"final must have shape ({n},), got {fin.shape}")
    if np.isnan(fin).any() or (fin == np.inf).any():
        raise ValueError("final values must not be NaN or +inf")
    steps = None if P is None else _Steps(model, P, horizon)
    s = model.log_system
    u = np.empty((horizon + 1, n))
    u[:, model.T] = model.rewards[model.T] / tau
    u[horizon, model.N] = fin[model.N] / tau
    buf = np.empty(model.N.size)
    for t in range(horizon - 1, -1, -1):
        indptr, indices, logdata, logb = (s.indptr, s.indices, s.logdata, s.logb) if steps is None else steps.system(t)
        _kernels.log_bellman(indptr, indices, logdata, logb, u[t + 1, model.N], 1.0, buf)
        u[t, model.N] = buf
    with np.errstate(under="ignore", over="ignore"):
        z = np.exp(u)
    V = u * tau
    V[:, model.T] = model.rewards[model.T]  # exactly, not (r / tau) * tau
    V[horizon, model.N] = fin[model.N]
    dyn = None if steps is None else tuple(steps.P)
    logl = None if steps is None else tuple(steps.logd)
    return FiniteHorizonSolution(model, horizon, V, z, seconds=time.perf_counter() - t0, n_iter=horizon,
                                 dynamics=dyn, _log_lambda=logl)


class _Steps:
    """The checked ``P(t)`` of :func:`solve_finite_horizon` and their log systems over N (built
    on first use, once per distinct matrix object)."""

    def __init__(self, model: LMDP, P, horizon: int) -> None:
        self.model = model
        if callable(P) and not sp.issparse(P) and not isinstance(P, np.ndarray):
            self._get = P
            self._given = None
        else:
            if sp.issparse(P) or (isinstance(P, np.ndarray) and P.ndim != 3) or not isinstance(P, (Sequence,
                                                                                                    np.ndarray)):
                raise TypeError(
                    f"P must be a sequence of {horizon} transition matrices (one per step) or a callable t -> P(t), "
                    f"got {type(P).__name__}" + ("; for the same P at every step leave P out (the model's is used)"
                                                 if sp.issparse(P) or isinstance(P, np.ndarray) else ""))
            if len(P) != horizon:
                raise ValueError(f"P must hold one matrix per step: {horizon} (the horizon), got {len(P)}")
            self._given = P
        self.P: list = [None] * horizon
        self.logd: list = [None] * horizon
        self._systems: list = [None] * horizon
        self._memo: dict = {}  # id(object given) -> (P, logd, system), for objects given at several steps
        self._keep: list = []  # the objects memoised, so that their ids stay theirs

    def system(self, t: int):
        raw = self._given[t] if self._given is not None else self._get(t)
        hit = self._memo.get(id(raw))
        if hit is None:
            hit = self._prepare(raw, t)
            self._memo[id(raw)] = hit
            self._keep.append(raw)
        self.P[t], self.logd[t], sys_t = hit
        return sys_t

    def _prepare(self, raw, t: int):
        m = self.model
        n = m.n_states
        name = f"P({t})"
        eps = input_eps(raw)
        Pt = as_csr(raw, name, shape=(n, n))
        check_stochastic(Pt, name, eps=eps)
        T = m.T
        if T.size:
            lens = np.diff(Pt.indptr)[T]
            firsts = Pt.indices[np.minimum(Pt.indptr[T], max(Pt.indices.size - 1, 0))] if Pt.nnz else np.full(T.size,
                                                                                                               -1)
            bad = T[~((lens == 1) & (firsts == T))]
            if bad.size:
                raise ValueError(f"{name}: the model's terminal states must stay absorbing ({name}[s, s] = 1): "
                                 f"{bad.size} are not, first: {first(bad)}")
        with np.errstate(divide="ignore"):
            logd = np.log(Pt.data)
        R = m.transition_rewards
        if R is not None and R.nnz and Pt.nnz:
            pos, found = positions(R, Pt)
            logd[found] += R.data[pos[found]] / m.temperature
        # the log system of (3.1.23)'s step t over N, as LMDP.log_system builds it
        u = m.rewards / m.temperature
        rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(Pt.indptr))
        logc = u[rows] + logd
        pos = inverse_index(m.N, n)
        from_N = ~m.terminal[rows]
        to_N = ~m.terminal[Pt.indices]
        with np.errstate(invalid="ignore"):
            keep = from_N & to_N & (logc > -np.inf)
        counts = np.bincount(pos[rows[keep]], minlength=m.N.size)
        indptr = np.zeros(m.N.size + 1, dtype=np.int64)
        np.cumsum(counts, out=indptr[1:])
        indices = pos[Pt.indices[keep]].astype(np.int64)
        kT = from_N & ~to_N
        tpos = inverse_index(T, n)
        vals = logc[kT] + (m.rewards[T] / m.temperature)[tpos[Pt.indices[kT]]]
        logb = segment_logsumexp(vals, pos[rows[kT]], m.N.size)
        Pt.data.setflags(write=False)
        logd.setflags(write=False)
        return Pt, logd, (indptr, indices, logc[keep], logb)
