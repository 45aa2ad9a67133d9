"""Solvers for the first-exit (3.1.20, 3.1.21) and discounted (3.1.22) LMDP, and the Solution.

The methods (``method=``):

- ``"direct"``: sparse LU (dense LAPACK for small systems) of
  ``(I - Q_N Lambda_NN) z_N = Q_N Lambda_NT z_T`` (3.1.20). Exact, but ``z`` underflows to 0
  beyond about 745 nats of value.
- ``"power"``: Z-iteration (3.1.21) from ``z_N = 1`` (3.1.18), keeping the residual of every
  iteration (the essay's Figure 5.6). Converges at the rate ``rho(Q_N Lambda_NN)`` (3.2.9,
  3.2.10); underflows as ``direct``.
- ``"krylov"``: restarted GMRES on (3.1.20). Norm-wise accurate; underflows as ``direct``.
- ``"stable"``: rescaled Gauss-Seidel. States are ordered by hop distance to the rewarding
  terminals, one log-domain sweep gives a lower bound ``phi`` of ``log z``, and Gauss-Seidel
  sweeps then solve for the bounded ratio ``y = z / exp(phi)`` (re-centring ``phi`` whenever
  ``y`` drifts). Every update adds non-negative terms, so ``V`` is element-wise accurate for
  every state, however small its ``z``. The ordered system is kept with the model; a large one
  whose states read only nearby states (a grid) is swept in a fixed number of blocks side by
  side, block ``p`` one sweep behind block ``p - 1``, with exactly the values of plain sweeps
  (``workers`` threads; the result is the same for every ``workers``).
- ``"newton"``: Newton's method on the log-domain Bellman equation ``log z = log(Q Lambda z)``
  (3.1.16, 3.2.5); each step solves a sparse system in the (well-scaled) controlled dynamics,
  i.e. soft policy iteration. Element-wise accurate; also solves the discounted form (3.1.22).
- ``"auto"``: ``direct`` when the rewards are weak (``max_i q_i sum_j Lambda_ij > 0.9``: the
  controlled walk is diffusive and Gauss-Seidel needs many sweeps), the system has at most
  20,000 non-terminal states and no terminal ``z`` overflows; its element-wise residual is
  checked (underflow shows there). Otherwise ``stable``, watched: every 10 sweeps the
  contraction per sweep ``rho`` is estimated from the observed changes, and when the sweeps
  still needed (until a change of ``tol * (1 - rho)``, which bounds the error by ``tol``) would
  exceed ``max(2000, 20 sqrt(n))``, ``auto`` stops it and factorizes instead: ``direct`` where
  the current iterate (a lower bound) shows that ``z`` is representable, ``newton`` (started
  from that iterate) otherwise. ``newton`` for the discounted form. Measured on a 2-core
  machine: the `paper` map 0.13 ms (stable) against 0.32 ms (direct); a 100 x 100 grid 3 ms
  against 27 ms; a 1 x 1000 corridor with step reward -0.1, 0.9 ms (direct) against 3.9 ms
  (stable, 756 sweeps); a 1 x 5000 corridor at temperature 1e4: stable would need about 10^6
  sweeps, ``auto`` stops it after 100 and solves directly in 40 ms.

Every method reports the same residual: the largest element-wise residual of the Bellman
equation in log form, ``max_i |log z_i - log (Q Lambda z)_i|``, over the states with a finite
value (``inf`` where ``z`` underflowed to 0 although the value is finite). ``converged`` judges
what lies beyond the rounding of the value itself: ``|log z_i - log (Q Lambda z)_i| <= 1e-6 +
64 eps |log z_i|``, so that values near ``1e10`` (where one ulp of ``log z`` is ``2e-6``) are
not reported unconverged, while a residual of ``1e-2`` at ``|log z| = 1e8`` (a million ulps)
is.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike

from . import _kernels, _threads
from ._callbacks import notifier
from ._logspace import inverse_index
from .model import LMDP
from ._positive import SlowWatch, solve_positive_system, sweep_budget
from ._validate import RngLike, check_count, check_tol
from .policy import controlled_policy, sample_trajectory

__all__ = ["Solution", "solve", "METHODS"]

METHODS = ("auto", "direct", "power", "krylov", "stable", "newton")

#: Systems up to this many non-terminal states are solved densely by ``direct``.
DENSE_LIMIT = 600
#: ``auto`` considers ``direct`` only up to this many non-terminal states ...
AUTO_DIRECT_LIMIT = 20_000
#: ... and only when Z-iteration's per-step factor bound ``max q_i sum_j Lambda_ij`` exceeds this.
AUTO_GROWTH = 0.9
#: ``Solution.converged`` also requires every log-domain residual to be at most this beyond the
#: rounding of ``log z`` (``ROUNDING * |log z_i|``).
ACCEPT_RESIDUAL = 1e-6
#: ``auto`` falls back from ``direct`` when a log-domain residual exceeds this (beyond rounding).
AUTO_RESIDUAL = 1e-9
#: The rounding of ``log z_i`` and of its Bellman update: 64 ulps of ``|log z_i|``.
ROUNDING = 64 * np.finfo(np.float64).eps
#: log(z) below this is at risk of underflow in z-space methods (exp(-700) ~ 1e-304).
_LOG_Z_FLOOR = -700.0

Callback = Callable[[int, float], "bool | None"]


class PolicyMatrix(sp.csr_matrix):
    """A controlled policy as a CSR matrix (rows: from-states), :attr:`Solution.policy`.

    Calling it, as the older method ``Solution.policy`` was called, returns it with a
    DeprecationWarning.
    """

    def __call__(self) -> PolicyMatrix:
        warnings.warn("Solution.policy is an attribute now: use solution.policy, not solution.policy",
                      DeprecationWarning, stacklevel=2)
        return self


@dataclass(frozen=True, eq=False)
class Solution:
    """The result of :func:`solve`: the desirability, the value and how they were obtained.

    Attributes
    ----------
    model : LMDP
        The model solved.
    z : ndarray, shape (n,)
        Desirability ``exp(V / temperature)`` (3.1.15); may underflow to 0 (use ``V``).
    V : ndarray, shape (n,)
        Optimal value, ``temperature * log z``, computed in log form (``-inf`` where no
        rewarding terminal state can be reached).
    converged : bool
        Whether the method met its tolerance *and* every element-wise residual is at most
        ``ACCEPT_RESIDUAL`` (1e-6) beyond the rounding of ``log z_i`` (64 ulps): a norm-wise
        stopping rule alone is no accuracy claim.
    n_iter : int
        Iterations (sweeps, Newton steps, Krylov iterations; 1 for ``direct``).
    residual : float
        Largest element-wise log-domain Bellman residual (see the module notes).
    trace : ndarray
        Per-iteration convergence measure of the method (for ``power``: ``||z_k - z_{k-1}||_inf``).
    method : str
        The method that produced the result (``auto`` names its choice).
    seconds : float
        Wall-clock time of the solve.
    discount : float or None
        The discount factor of (3.1.22), or None for the first-exit problem (3.1.20).
    underflow : int
        States whose ``z`` underflowed to 0 although their value is finite (0 for the
        log-domain methods).
    touched : int or None
        For :func:`lmdp.resolve`: the non-terminal states whose value was recomputed (the
        region the change moved; all of ``N`` after a full solve). None from :func:`solve`.
    """

    model: LMDP
    z: np.ndarray = field(repr=False)
    V: np.ndarray = field(repr=False)
    converged: bool
    n_iter: int
    residual: float
    trace: np.ndarray = field(repr=False)
    method: str
    seconds: float
    discount: float | None = None
    underflow: int = 0
    touched: int | None = None

    @classmethod
    def from_log_z(cls, model: LMDP, log_z: ArrayLike, *, converged: bool, n_iter: int, trace: ArrayLike | None = None,
                   method: str,
                   seconds: float, discount: float | None = None, check: bool = True) -> Solution:
        """The Solution of ``model`` whose desirability is ``exp(log_z)``: the one constructor of every solver's result.

        It computes ``z``, ``V`` (``V_T = r_T`` exactly, not ``(r_T / tau) tau``), the element-wise
        residual and the underflow count, and judges ``converged``.

        Parameters
        ----------
        model : LMDP
            The model solved.
        log_z : array_like
            ``log z`` of the non-terminal states ``model.N`` (shape ``(|N|,)``), or of every state
            (shape ``(n,)``; the terminal entries are then ignored): terminal states always get
            ``log z_T = r_T / temperature``.
        converged : bool
            Whether the method met its own tolerance; the result's ``converged`` also requires
            the element-wise residual to be at most ``ACCEPT_RESIDUAL`` (with ``check``).
        n_iter : int
            Iterations of the method.
        trace : array_like, optional
            The method's per-iteration convergence measure (default empty).
        method : str
            The name the result carries.
        seconds : float
            Wall-clock time of the solve.
        discount : float, optional
            The discount factor of (3.1.22), or None for the first-exit problem.
        check : bool
            Compute the residual (default). In the first-exit form, states that reach no
            rewarding terminal get ``V = -inf`` exactly; in the discounted form the states whose
            ``log z`` is not finite. Without it ``residual`` is NaN, ``underflow`` 0 and
            ``converged`` is the method's own.

        Raises
        ------
        ValueError
            For ``log_z`` of another shape, or a value that overflows the double range
            (``temperature * log z``).
        """
        u_N = np.asarray(log_z, dtype=np.float64)
        if u_N.shape == (model.n_states,) and model.N.size != model.n_states:
            u_N = u_N[model.N]
        if u_N.shape != (model.N.size,):
            raise ValueError(f"log_z must have shape ({model.N.size},) (the non-terminal states) or "
                             f"({model.n_states},), got {u_N.shape}")
        ok = bool(converged)
        if check:
            gamma = 1.0 if discount is None else float(discount)
            valued = _valued_mask(model) if discount is None else np.isfinite(u_N)
            residual, beyond, underflow = _residual(model, u_N, valued, gamma)
            ok = ok and beyond <= ACCEPT_RESIDUAL
            u_N = np.where(valued, u_N, -np.inf)
        else:
            residual, underflow = float("nan"), 0
        u = np.empty(model.n_states)
        u[model.N] = u_N
        u[model.T] = model.rewards[model.T] / model.temperature
        with np.errstate(under="ignore", over="ignore"):
            z = np.exp(u)
            V = u * model.temperature
        V[model.T] = model.rewards[model.T]  # exactly, not (r / tau) * tau
        lost = np.flatnonzero(np.isfinite(u) & ~np.isfinite(V))
        if lost.size:
            raise ValueError(f"the value overflows the double range in {lost.size} states (temperature "
                             f"{model.temperature:g} times log z): use a smaller temperature")
        for arr in (z, V):
            arr.setflags(write=False)
        trace = np.zeros(0) if trace is None else np.array(trace, dtype=np.float64)  # its own copy
        trace.setflags(write=False)
        return cls(model=model, z=z, V=V, converged=ok, n_iter=int(n_iter), residual=residual, trace=trace,
                   method=method, seconds=float(seconds), discount=discount, underflow=underflow)

    @property
    def log_z(self) -> np.ndarray:
        """``log z = V / temperature`` (3.1.15), finite wherever the value is."""
        return self.V / self.model.temperature

    @cached_property
    def policy(self) -> PolicyMatrix:
        """Optimal controlled transitions (3.1.13) as CSR with ``P``'s sparsity pattern.

        An attribute, like the ``policy`` of every other result (computed on first use). The
        older call ``solution.policy`` still works, with a DeprecationWarning.
        """
        gamma = 1.0 if self.discount is None else self.discount
        return PolicyMatrix(controlled_policy(self.model, self.log_z, gamma=gamma))

    def sample(self, start: int, *, rng: RngLike = None, max_steps: int = 10_000) -> np.ndarray:
        """Sample a trajectory of the optimal policy (3.1.13) from ``start`` until a terminal state.

        Parameters
        ----------
        start : int
            Initial state.
        rng : numpy.random.Generator or int or None
            Randomness; same seed, same trajectory.
        max_steps : int
            Most transitions.

        Returns
        -------
        ndarray of int
            Visited states, ``start`` first.
        """
        return sample_trajectory(self.policy, start, self.model.terminal, rng=rng, max_steps=max_steps)

    def expected_steps(self) -> np.ndarray:
        """Expected number of transitions to a terminal state under the optimal policy.

        0 on terminal states and ``nan`` on states without a finite value.
        """
        from ._absorbing import expected_steps

        return expected_steps(self.policy, self.model.terminal, np.isfinite(self.V))

    def absorption_probability(self, targets: ArrayLike) -> np.ndarray:
        """Probability of ending in the terminal states ``targets`` (a mask) under the optimal policy."""
        from ._absorbing import absorption_probability

        return absorption_probability(self.policy, self.model.terminal, np.asarray(targets, bool), np.isfinite(self.V))

    def __repr__(self) -> str:
        return (
            f"Solution(method={self.method!r}, converged={self.converged}, n_iter={self.n_iter}, "
            f"residual={self.residual:.3g}, seconds={self.seconds:.4g}, underflow={self.underflow}"
            + ("" if self.touched is None else f", touched={self.touched}") + ")"
        )


# ---------------------------------------------------------------------------- helpers
@dataclass
class _Raw:
    """What a method returns: log z over N and its bookkeeping."""

    u_N: np.ndarray
    converged: bool
    n_iter: int
    trace: np.ndarray


def _lower_bound(model: LMDP) -> np.ndarray | None:
    """One log-domain Gauss-Seidel sweep in hop order: a lower bound of log z_N (None if unbounded)."""
    logb = model.log_rhs(1.0)
    order = model.valued_order
    pptr, pind, plog, logdiag = model.ordered_system
    u = np.full(order.size, -np.inf)
    if not _kernels.log_sweep(pptr, pind, plog, logdiag, logb[order], u):
        return None
    out = np.full(logb.size, -np.inf)
    out[order] = u
    return out


def _from_z(z_N: np.ndarray) -> np.ndarray:
    if np.any(z_N < 0):
        bad = np.flatnonzero(z_N < -1e-12 * max(1.0, float(np.abs(z_N).max())))
        if bad.size:
            raise ValueError(
                "the solution has negative desirability: the value is unbounded (positive rewards on a "
                f"cycle whose spectral radius is >= 1?), first non-terminal indices: {bad[:5].tolist()}"
            )
        z_N = np.maximum(z_N, 0.0)
    with np.errstate(divide="ignore"):
        return np.log(z_N)


def _notify(callback: Callback | None, k: int, value: float) -> bool:
    return bool(callback is not None and callback(k, value))


def _check_z_space(model: LMDP, method: str) -> None:
    """Refuse a z-space method where ``z_T`` or a coefficient ``q_i Lambda_ij`` overflows."""
    hi = _log_z_peak(model)
    if hi > -_LOG_Z_FLOOR:
        raise ValueError(f"method {method!r} works with z itself, and z or q * Lambda reaches exp({hi:.4g}), beyond "
                         "the double range (rewards / temperature too large): use method='stable' or 'newton', "
                         "which work in log form")


def _direct(model: LMDP, **_) -> _Raw:
    _check_z_space(model, "direct")
    M = model.system_matrix()
    b = model.system_rhs()
    m = b.size
    if m == 0:
        return _Raw(np.zeros(0), True, 0, np.zeros(0))
    if m <= DENSE_LIMIT:
        A = -M.toarray()
        A[np.diag_indices(m)] += 1.0
        z = np.linalg.solve(A, b)
    else:
        A = (sp.identity(m, format="csc") - M).tocsc()
        z = spla.spsolve(A, b)
    return _Raw(_from_z(z), True, 1, np.zeros(0))


def _power(model: LMDP, *, tol, max_iter, callback, **_) -> _Raw:
    _check_z_space(model, "power")
    M = model.system_matrix()
    b = model.system_rhs()
    z = np.ones(b.size)
    trace = []
    converged = False
    for k in range(1, max_iter + 1):
        z_new = M @ z + b
        d = float(np.max(np.abs(z_new - z), initial=0.0))
        trace.append(d)
        z = z_new
        if d <= tol:
            converged = True
            break
        if _notify(callback, k, d):
            break
    return _Raw(_from_z(z), converged, len(trace), np.asarray(trace))


def _krylov(model: LMDP, *, tol, max_iter, callback, **_) -> _Raw:
    _check_z_space(model, "krylov")
    M = model.system_matrix()
    b = model.system_rhs()
    m = b.size
    if m == 0:
        return _Raw(np.zeros(0), True, 0, np.zeros(0))
    A = (sp.identity(m, format="csr") - M).tocsr()
    trace: list[float] = []

    def cb(rk):
        trace.append(float(rk))
        _notify(callback, len(trace), float(rk))

    restart = min(50, m, max_iter)  # max_iter counts inner iterations: whole restart cycles fit in it
    z, info = spla.gmres(A, b, rtol=tol, atol=0.0, restart=restart, maxiter=max_iter // restart,
                         callback=cb, callback_type="pr_norm")
    if info < 0:
        raise ValueError(f"GMRES failed (scipy info={info}): the system is ill-posed")
    return _Raw(_from_z(z), info == 0, len(trace), np.asarray(trace))


def _stable(model: LMDP, *, tol, max_iter, callback, every: int = 10, first: int | None = None,
            u0: np.ndarray | None = None, workers: int | None = None, **_) -> _Raw:
    # the system in sweep order only (the model keeps it): not the log system over N as well
    res = solve_positive_system(None, None, None, model.log_rhs(1.0), tol=tol, max_iter=max_iter,
                                callback=callback, order=model.valued_order, every=every, first=first, x0=u0,
                                permuted=model.ordered_system, workers=workers, blocks=model.sweep_blocks)
    return _Raw(res.log_x, res.converged, res.n_iter, res.trace)


def _newton(model: LMDP, *, tol, max_iter, callback, gamma: float = 1.0, u0: np.ndarray | None = None,
            **_) -> _Raw:
    """Newton's method on ``F(u) = u - G(u)``, ``G(u) = log(b + Q Lambda_NN exp(gamma u))``.

    ``G`` is convex and increasing, so from a sub-solution the iterates rise monotonically to
    the solution (soft policy iteration). Each step evaluates the current soft policy ``pi``
    (3.1.13) exactly: it solves ``(I - gamma pi_NN) u' = G(u) - gamma pi_NN u`` for the new
    iterate itself, not for the step ``u' - u``. Both are Newton's step; this form keeps the
    rounding of ``pi`` (relative ``eps |u|``) from being multiplied by the step's size, which
    decides the answer when a lower bound is ``1e9`` below the solution (a state next to a
    terminal of reward ``-1e9``). ``pi`` has entries in [0, 1]: nothing underflows. ``u0`` is a
    sub-solution to start from (``stable``'s iterate when ``auto`` switches).
    """
    s = model.log_system
    logb = model.log_rhs(gamma)
    m = logb.size
    if u0 is not None:
        u = np.array(u0, dtype=np.float64)
    elif gamma == 1.0:
        u = _lower_bound(model)
        if u is None:
            raise ValueError("the value is unbounded: some state has q_i * P_ii >= 1 (a rewarding self-loop)")
    else:
        # value iteration until the set of -inf values (every path ends in q = 0) stops growing
        u = np.zeros(m)
        G = np.empty(m)
        while True:
            _kernels.log_bellman(s.indptr, s.indices, s.logdata, logb, u, gamma, G)
            done = np.array_equal(np.isfinite(G), np.isfinite(u))
            u = G.copy()
            if done:
                break
    fin = np.flatnonzero(np.isfinite(u))
    # the sub-system over the finite states
    rows = np.repeat(np.arange(m), np.diff(s.indptr))
    G = np.empty(m)
    trace = []
    converged = False
    pos = inverse_index(fin, m)
    keep = (pos[rows] >= 0) & (pos[s.indices] >= 0)
    r_k, c_k = pos[rows[keep]], pos[s.indices[keep]]
    I = sp.identity(fin.size, format="csc")
    step = np.inf
    for k in range(1, max_iter + 1):
        _kernels.log_bellman(s.indptr, s.indices, s.logdata, logb, u, gamma, G)
        F = G[fin] - u[fin]
        err = float(np.max(np.abs(F) - ROUNDING * np.abs(u[fin]), initial=0.0))  # beyond rounding
        trace.append(err)
        if not np.isfinite(err):
            break  # a step went wrong: stop, converged=False
        # A small residual alone is no small error where the chain mixes slowly (the error is the
        # residual times the expected time to exit); after a step of size d the error is O(d^2).
        if err == 0.0 or (err <= tol and step <= np.sqrt(tol)):
            converged = True
            break
        if _notify(callback, k, err):
            break
        W, rhs = _soft_policy(s.logdata[keep], u[s.indices[keep]] * gamma - G[rows[keep]], r_k, c_k,
                              logb[fin] - G[fin], G[fin], fin.size)
        J = I - gamma * W
        if fin.size > 1:
            with warnings.catch_warnings():
                warnings.simplefilter("error", spla.MatrixRankWarning)
                try:
                    new = spla.spsolve(J, rhs)
                except spla.MatrixRankWarning:
                    break  # the policy's chain does not end in floating point: stop, converged=False
        else:
            new = rhs / J.toarray().ravel()
        if not np.all(np.isfinite(new)):
            break
        step = float(np.max(np.abs(new - u[fin]) - ROUNDING * np.abs(u[fin]), initial=0.0))
        u[fin] = new
    return _Raw(u, converged, len(trace), np.asarray(trace))


def _soft_policy(l, gu_minus_G, r_k, c_k, logb_minus_G, G, m):
    """The soft policy of a Newton step and the right side of its evaluation.

    ``log pi_ij = l_ij + gamma u_j - G_i`` (and ``logb_i - G_i`` for the exit into ``T``) are
    renormalised per row, so that each row sums to one to rounding although ``G`` carries the
    rounding of ``|u|``; ``c_i = sum_j pi_ij (l_ij - log pi_ij) + pi_iT (logb_i - log pi_iT)``
    is summed from the moderate terms ``G_i - gamma u_j``, never from ``G_i - sum pi u``.
    Returns ``(pi_NN as CSC, c)``.
    """
    with np.errstate(invalid="ignore", under="ignore", over="ignore"):
        lw = l + gu_minus_G
        lw_T = logb_minus_G
        S = np.bincount(r_k, weights=np.exp(lw), minlength=m) + np.exp(lw_T)
        log_S = np.log(S)
        lw = lw - log_S[r_k]
        lw_T = lw_T - log_S
        w, w_T = np.exp(lw), np.exp(lw_T)
        # l - log pi = G - gamma u_j + log S (edges); logb - log pi_T = G + log S (the exit)
        c = np.bincount(r_k, weights=np.where(w > 0, w * (log_S[r_k] - gu_minus_G), 0.0), minlength=m)
        c += np.where(w_T > 0, w_T * (G + log_S), 0.0)
    return sp.csc_matrix((w, (r_k, c_k)), shape=(m, m)), c


_IMPL = {"direct": _direct, "power": _power, "krylov": _krylov, "stable": _stable, "newton": _newton}
_DEFAULT_MAX_ITER = {"direct": 1, "power": 100_000, "krylov": 1_000, "stable": 100_000, "newton": 100}


def _direct_worthwhile(model: LMDP) -> bool:
    """Whether ``auto`` tries ``direct`` first: weak rewards (a diffusive walk), a small system and
    no terminal ``z`` or coefficient out of the double range (underflow of ``z_N`` shows in the
    residual check)."""
    m = model.N.size
    if m == 0 or m > AUTO_DIRECT_LIMIT or _log_growth(model) <= np.log(AUTO_GROWTH):
        return False
    return _z_in_range(model)


def _auto(model: LMDP, *, tol: float, max_iter: int | None, callback: Callback | None) -> tuple[str, _Raw]:
    """The first-exit method of ``auto`` and its result (see the module notes)."""
    tried_direct = False
    if _direct_worthwhile(model):
        raw = _direct(model)
        if _beyond_rounding(model, raw.u_N, _valued_mask(model), 1.0) <= AUTO_RESIDUAL:
            return "direct", raw
        tried_direct = True
    m = model.N.size
    watch = SlowWatch(tol, sweep_budget(m, max_iter or _DEFAULT_MAX_ITER["stable"]), callback)
    limit = max_iter or _DEFAULT_MAX_ITER["stable"]
    raw = _stable(model, tol=tol, max_iter=limit, callback=watch, every=watch.every, first=watch.first)
    if raw.converged and not watch.accurate(raw.trace):
        # met tol, but at this contraction a change of tol leaves an error of tol / (1 - rho):
        # sweep on from where it stopped (a lower bound) to tol (1 - rho), if that fits the budget
        rho = watch.rho_of(raw.trace)
        more = np.log(1.0 - rho) / np.log(rho) if 0.0 < rho < 1.0 else np.inf
        if raw.n_iter + more <= min(watch.budget, limit):
            again = _stable(model, tol=tol * (1.0 - rho), max_iter=max(1, limit - raw.n_iter), callback=callback,
                            u0=raw.u_N)
            raw = _Raw(again.u_N, again.converged, raw.n_iter + again.n_iter, np.concatenate([raw.trace, again.trace]))
        else:
            watch.slow = True
            raw = _Raw(raw.u_N, False, raw.n_iter, raw.trace)
    if raw.converged:
        return "stable", raw
    if not watch.slow and not raw.converged:
        return "stable", raw  # the user's callback stopped it, or max_iter was met
    # ``stable`` would take too long: factorize. ``direct`` costs one factorization, ``newton`` a
    # few (from stable's iterate, a lower bound: a sub-solution).
    if not tried_direct and _z_in_range(model):
        d = _direct(model)
        if _beyond_rounding(model, d.u_N, _valued_mask(model), 1.0) <= AUTO_RESIDUAL:
            return "direct", _Raw(d.u_N, True, raw.n_iter + 1, raw.trace)
    n = _newton(model, tol=tol, max_iter=_DEFAULT_MAX_ITER["newton"], callback=callback, u0=raw.u_N)
    return "newton", _Raw(n.u_N, n.converged, raw.n_iter + n.n_iter, np.concatenate([raw.trace, n.trace]))


def _z_in_range(model: LMDP) -> bool:
    """Whether ``z_T``, the terminal part ``b`` and the coefficients ``q_i Lambda_ij`` are doubles
    (not over- or underflowing): then ``direct`` can only fail by ``z_N`` underflowing, which its
    residual shows."""
    s = model.log_system
    return _log_z_peak(model) <= -_LOG_Z_FLOOR and float(np.min(s.logdata, initial=0.0)) >= _LOG_Z_FLOOR


def _log_z_peak(model: LMDP) -> float:
    """The largest ``log`` of ``z_T``, ``b_i`` or ``q_i Lambda_ij``: above ~709 they overflow."""
    s = model.log_system
    u_T = model.rewards[model.T] / model.temperature
    return max(float(np.max(u_T[np.isfinite(u_T)], initial=-np.inf)), float(np.max(s.logb, initial=-np.inf)),
               float(np.max(s.logdata, initial=-np.inf)))


def _log_growth(model: LMDP) -> float:
    """``log max_i q_i sum_j Lambda_ij`` over N: a bound on the per-step factor of Z-iteration."""
    L = model.Lambda
    with np.errstate(divide="ignore"):
        rows = np.log(np.asarray(L.sum(axis=1)).ravel()[model.N]) + model.rewards[model.N] / model.temperature
    return float(np.max(rows, initial=-np.inf))


def solve(
    model: LMDP,
    *,
    method: str = "auto",
    tol: float = 1e-10,
    max_iter: int | None = None,
    callback: Callback | None = None,
    discount: float | None = None,
    workers: int | None = None,
) -> Solution:
    """Solve an LMDP for its desirability ``z``, value ``V`` and optimal policy.

    Parameters
    ----------
    model : LMDP
        The problem.
    method : {"auto", "direct", "power", "krylov", "stable", "newton"}
        See the module notes. ``auto`` picks the fastest accurate one.
    tol : float
        Stopping tolerance of the iterative methods: ``||z_k - z_{k-1}||_inf`` for ``power``,
        the relative residual for ``krylov``, the largest relative change of a sweep for
        ``stable`` and the largest log-domain residual for ``newton``.
    max_iter : int, optional
        Most iterations (method-specific default).
    callback : callable, optional
        ``callback(progress)`` with an :class:`lmdp.Progress` (stage ``"solve"``, ``done`` the
        iterations so far, ``total`` the iteration limit, ``value`` the method's convergence
        measure, ``detail`` the method) after each iteration; returning True stops the
        iteration (the result then says ``converged=False``), except for ``krylov``, whose SciPy
        loop cannot be stopped from inside. ``stable`` reports every 10 sweeps. The older
        ``callback(k, value)`` still works, with a DeprecationWarning.
    discount : float, optional
        Solve the discounted form ``z = Q P z^gamma`` (3.1.22) with ``0 < gamma < 1``.
    workers : int, optional
        Threads for the sweeps of ``stable`` and the residual check (default: the CPUs this
        process may use). A large model in hop order (at least 100,000 valued states whose rows
        read only nearby states, as a grid's) is cut into a fixed number of blocks swept side by
        side with exactly the values of one sweep over all states in order, so the result is
        the same, bit for bit, for every ``workers``.

    Returns
    -------
    Solution

    Raises
    ------
    TypeError
        For a ``model`` that is not an :class:`~lmdp.LMDP`.
    ValueError
        For an unknown method, a bad tolerance or discount, or an unbounded value.

    Notes
    -----
    Terminal states keep ``z_T = q_T`` (3.1.19): they are absorbing and pay ``r_T`` once. In the
    discounted form every next state's desirability enters as ``z^gamma``, terminal ones
    included, so stepping into terminal ``t`` is worth ``gamma * r_t``. In the first-exit form,
    states that cannot reach a rewarding terminal state get ``V = -inf`` exactly; in the
    discounted form only states whose every path ends in ``q = 0`` do.

    References
    ----------
    .. [1] E. Todorov, "Efficient computation of optimal actions", PNAS 106 (2009).

    Examples
    --------
    >>> import lmdp
    >>> sol = lmdp.solve(lmdp.GridWorld.named("paper").to_lmdp())
    >>> sol.converged, sol.method
    (True, 'stable')
    """
    if not isinstance(model, LMDP):
        raise TypeError(f"model must be an lmdp.LMDP, got {type(model).__name__} (build one with lmdp.LMDP(P, ...))")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if isinstance(tol, str):
        raise TypeError(f"tol must be a positive number, got {tol!r} (str)")
    tol = check_tol("tol", tol)
    gamma = 1.0
    if discount is not None:
        try:
            gamma = float(discount) if not isinstance(discount, (str, bool, np.bool_)) else np.nan
        except (TypeError, ValueError):
            gamma = np.nan
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"discount must be in (0, 1), got {discount!r}")
        if method not in ("auto", "newton", "power"):
            raise ValueError(f"method {method!r} solves the first-exit problem only; use 'newton' or 'power' with discount")
    if max_iter is not None:
        max_iter = check_count("max_iter", max_iter, 1)
    workers = _threads.check_workers(workers)
    with _threads.limited(workers):
        return _solve(model, method, tol, max_iter, callback, discount, gamma)


def _solve(model: LMDP, method: str, tol: float, max_iter: int | None, callback: Callback | None,
           discount: float | None, gamma: float) -> Solution:
    t0 = time.perf_counter()
    if callback is not None:  # the methods call cb(k, value): one Progress protocol for the user
        limit = None if max_iter is None else int(max_iter)
        notify = notifier(callback, "solve", legacy="value", detail=method)
        callback = lambda k, value: notify(k, limit, value)  # noqa: E731
    if method == "auto" and discount is None:
        chosen, raw = _auto(model, tol=tol, max_iter=None if max_iter is None else int(max_iter), callback=callback)
    else:
        chosen = "newton" if method == "auto" else method
        impl = _discounted_power if discount is not None and chosen == "power" else _IMPL[chosen]
        iters = int(max_iter) if max_iter is not None else _DEFAULT_MAX_ITER[chosen]
        raw = impl(model, tol=tol, max_iter=iters, callback=callback, gamma=gamma)
    return Solution.from_log_z(model, raw.u_N, converged=raw.converged, n_iter=raw.n_iter, trace=raw.trace,
                               method=chosen, seconds=time.perf_counter() - t0, discount=discount)


def _valued_mask(model: LMDP) -> np.ndarray:
    mask = np.zeros(model.N.size, dtype=bool)
    mask[model.valued_order] = True
    return mask


def _residual(model: LMDP, u_N: np.ndarray, valued: np.ndarray, gamma: float) -> tuple[float, float, int]:
    """``(residual, beyond_rounding, underflow)``: the largest log-domain Bellman residual over
    the valued states; the largest part of a residual beyond the rounding of ``log z`` itself,
    ``max_i (|u_i - G_i| - ROUNDING |u_i|)`` (what ``converged`` judges: a residual of a few
    ulps of a value near 1e10 is 2e-6, and no method can do better); and the valued states whose
    ``u`` is not finite (both residuals ``inf`` then).

    In the first-exit form (``gamma = 1``, ``valued`` the states of ``model.valued_order``) with
    the system in sweep order already built, the residual is computed on that system
    (:func:`lmdp._kernels.ordered_bellman_rows`, bit for bit the same), so that a ``stable``
    solve never needs the log system over N as well."""
    if gamma == 1.0 and "ordered_system" in model.__dict__:
        return _ordered_residual(model, u_N)
    s = model.log_system
    G = np.empty(u_N.size)
    logb, u = model.log_rhs(gamma), np.where(valued, u_N, -np.inf)
    parts = _threads.row_parts(u_N.size)
    _threads.each(lambda p: _kernels.log_bellman_rows(s.indptr, s.indices, s.logdata, logb, u, gamma, G, p[0], p[1]),
                  list(zip(parts[:-1].tolist(), parts[1:].tolist())))
    lost = valued & ~np.isfinite(u_N)
    if lost.any():
        return float("inf"), float("inf"), int(lost.sum())
    if not valued.any():
        return 0.0, 0.0, 0
    d = np.abs(u_N[valued] - G[valued])
    return float(np.max(d)), float(np.max(d - ROUNDING * np.abs(u_N[valued]), initial=0.0)), 0


def _ordered_residual(model: LMDP, u_N: np.ndarray) -> tuple[float, float, int]:
    """:func:`_residual` of the first-exit form on :attr:`LMDP.ordered_system` (the valued states only)."""
    order = model.valued_order
    pptr, pind, plog, logdiag = model.ordered_system
    u = u_N[order]
    lost = int(np.count_nonzero(~np.isfinite(u)))
    if lost:
        return float("inf"), float("inf"), lost
    if not order.size:
        return 0.0, 0.0, 0
    lb = model.log_rhs(1.0)[order]
    G = np.empty(order.size)
    parts = _threads.row_parts(order.size)
    _threads.each(lambda p: _kernels.ordered_bellman_rows(pptr, pind, plog, logdiag, lb, u, order, G, p[0], p[1]),
                  list(zip(parts[:-1].tolist(), parts[1:].tolist())))
    d = np.abs(np.subtract(u, G, out=G), out=G)  # in place: a 10^7-state model's arrays are 80 MB each
    worst = float(np.max(d))
    d -= np.multiply(np.abs(u, out=lb), ROUNDING, out=lb)
    return worst, float(np.max(d, initial=0.0)), 0


def _beyond_rounding(model: LMDP, u_N: np.ndarray, valued: np.ndarray, gamma: float) -> float:
    """The largest residual beyond the rounding of ``log z`` (see :func:`_residual`)."""
    return _residual(model, u_N, valued, gamma)[1]


def _discounted_power(model: LMDP, *, tol, max_iter, callback, gamma, **_) -> _Raw:
    """Z-iteration for (3.1.22) in log form: ``log z <- log(Q P z^gamma)``, a gamma-contraction."""
    s = model.log_system
    logb = model.log_rhs(gamma)
    u = np.zeros(logb.size)
    G = np.empty_like(u)
    trace = []
    converged = False
    for k in range(1, max_iter + 1):
        _kernels.log_bellman(s.indptr, s.indices, s.logdata, logb, u, gamma, G)
        both = np.isfinite(G) & np.isfinite(u)
        d = float(np.max(np.abs(G[both] - u[both]), initial=0.0))
        if np.any(np.isfinite(u) != np.isfinite(G)):
            d = max(d, np.inf)
        trace.append(d)
        u, G = G.copy(), u
        if d <= tol:
            converged = True
            break
        if _notify(callback, k, d):
            break
    return _Raw(u, converged, len(trace), np.asarray(trace))
