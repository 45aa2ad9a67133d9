"""The finite-horizon LMDP (3.1.23): time-indexed desirability and policies.

The discounted form (3.1.22) is :func:`lmdp.solve` with ``discount=``.
"""

from __future__ import annotations

import numbers
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from . import _kernels
from ._validate import RngLike
from .model import LMDP
from .policy import controlled_policy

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
    """

    model: LMDP
    horizon: int
    V: np.ndarray = field(repr=False)
    z: np.ndarray = field(repr=False)
    method: str = "backward"
    seconds: float = 0.0
    converged: bool = True
    n_iter: int = 0

    def policy(self, t: int) -> sp.csr_matrix:
        """Controlled transitions at time ``t`` (``0 <= t < horizon``): ``pi_t ~ P z(t + 1)`` (3.1.13 with 3.1.23)."""
        if not 0 <= t < self.horizon:
            raise ValueError(f"t must be in [0, {self.horizon}), got {t}")
        return controlled_policy(self.model, self.V[t + 1] / self.model.temperature)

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


def solve_finite_horizon(model: LMDP, horizon: int, *, final: ArrayLike | None = None) -> FiniteHorizonSolution:
    """Solve the finite-horizon LMDP (3.1.23) by backward recursion in log form.

    Parameters
    ----------
    model : LMDP
    horizon : int
        Number of steps ``H >= 0``.
    final : array_like, shape (n,), optional
        Final value ``V[H]`` of the non-terminal states (default 0: no cost after the horizon;
        ``-inf`` forbids ending outside a terminal state). Terminal states keep ``V = r_T``
        at every time: they are absorbing and pay their reward once (3.1.19).

    Returns
    -------
    FiniteHorizonSolution

    Notes
    -----
    ``log z_t(i) = r_i / temperature + log sum_j Lambda_ij z_{t+1}(j)`` for ``i`` in N, computed
    with a max-shifted log-sum-exp, so no step underflows.

    Examples
    --------
    >>> import lmdp
    >>> m = lmdp.GridWorld.named("tiny").to_lmdp()
    >>> sol = lmdp.solve_finite_horizon(m, 5)
    >>> sol.V.shape[0], sol.horizon
    (6, 5)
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
    s = model.log_system
    u = np.empty((horizon + 1, n))
    u[:, model.T] = model.rewards[model.T] / tau
    u[horizon, model.N] = fin[model.N] / tau
    buf = np.empty(model.N.size)
    for t in range(horizon - 1, -1, -1):
        _kernels.log_bellman(s.indptr, s.indices, s.logdata, s.logb, u[t + 1, model.N], 1.0, buf)
        u[t, model.N] = buf
    with np.errstate(under="ignore", over="ignore"):
        z = np.exp(u)
    V = u * tau
    V[:, model.T] = model.rewards[model.T]  # exactly, not (r / tau) * tau
    V[horizon, model.N] = fin[model.N]
    return FiniteHorizonSolution(model, horizon, V, z, seconds=time.perf_counter() - t0, n_iter=horizon)
