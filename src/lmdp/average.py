"""The average-cost LMDP (Todorov 2009): the desirability is a Perron-Frobenius eigenvector.

Beyond the essay, which treats the first-exit, discounted and finite-horizon formulations
(section 3.1): in the *average-cost* (here average-reward) formulation there are no terminal
states and the agent maximises the long-run mean of ``r(s) - temperature * KL(pi(.|s) || p(.|s))``.
Its Bellman equation ``rho + V(s) = r(s) + temperature * log sum_s' p(s'|s) exp(V(s') / temperature)``
becomes, with ``z = exp(V / temperature)``, the eigenvalue problem

    lambda z = Q Lambda z,    rho = temperature * log(lambda),

(Todorov 2009, eq. 6): ``z`` is the principal (Perron-Frobenius) eigenvector of the non-negative
matrix ``M = Q Lambda`` (``Lambda = P``, or ``P * exp(R / temperature)`` with transition rewards,
3.2.4), positive and unique up to scale when ``M`` is irreducible, and the optimal policy is
(3.1.13) with that ``z``: ``pi(s'|s) = Lambda(s, s') z(s') / sum_k Lambda(s, k) z(k)``.

The methods (``method=``):

- ``"power"``: power iteration, element-wise accurate in any range (``log z`` may span
  thousands of nats, far beyond the doubles). It runs in blocks: within a block, plain
  floating-point products with the similarity-rescaled matrix ``A = D^-1 M D / lambda0``
  (``D = diag(z)`` at the block's start), whose entries are bounded by the Collatz-Wielandt
  ratio ``(M z)_i / z_i / lambda0``; a block is short enough that its vector stays in range,
  and every product adds non-negative terms, so each entry keeps its relative accuracy (as in
  log form, at the cost of a sparse product per step, about 10x cheaper than a log-sum-exp).
  Periodic chains get the lazy shift ``(A + theta I) / 2`` (plain power iteration cycles there),
  and so does any chain whose residual has not halved over 1,000 steps (nearly periodic: an
  eigenvalue close to the spectral circle but not near ``lambda``).
  It converges at the rate ``|lambda_2| / lambda_1``: the mixing of the optimal controlled
  chain (which is ``D^-1 M D / lambda``).
- ``"krylov"``: implicitly restarted Arnoldi (ARPACK, :func:`scipy.sparse.linalg.eigs`, the
  eigenvalue of largest real part) on the rescaled matrix ``A``, after power steps to a
  half-width of 1e-2 (so that the eigenvector sought is in range and close to all ones),
  rescaled again up to 4 times until element-wise accurate; small systems (at most 20 live
  states) by a dense eigendecomposition of ``A``. Power steps polish a result that is still
  short of ``tol`` (``method`` then says ``"krylov+power"``). Fewer matrix products than
  ``power`` where the chain mixes slowly, but each ARPACK restart costs more than the
  products it saves on the grids measured (``benchmarks/bench_average.py``).
- ``"auto"`` (default): ``power``, the faster of the two on every torus grid measured (90,000
  to 10^6 states: ARPACK's restarts at the tolerance that element-wise accuracy needs cost
  more than the products they save). On a small model (at most ``AUTO_SMALL`` live states),
  where power steps have not converged after ``AUTO_POWER_STEPS``, ``krylov`` goes on from
  their vector (``method`` then says ``"power+krylov"``): a slowly mixing small chain (a ring
  of 30 states: power steps were still at 4.7e-9 after 10^6 steps, 50 s) is then solved in
  well under a second.

Every method reports the same measure. For any positive ``z`` the Collatz-Wielandt bounds
``min_i (M z)_i / z_i <= lambda <= max_i (M z)_i / z_i`` hold, so the returned
:attr:`AverageCostSolution.average_reward_bounds` bracket the true optimal average reward, and
:attr:`~AverageCostSolution.residual` is half the width of that bracket in log form,
``(max_i g_i - min_i g_i) / 2`` with ``g_i = log (M z)_i - log z_i``: the error of
``log(lambda)`` is at most ``residual``, that of the average reward at most
``temperature * residual``. ``converged`` means ``residual <= tol``.

References
----------
.. [1] E. Todorov, "Efficient computation of optimal actions", PNAS 106(28):11478-11483 (2009).
.. [2] E. Todorov, "Linearly-solvable Markov decision problems", NIPS 19 (2007).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from . import _kernels
from ._callbacks import Callback, notifier
from ._validate import RngLike, as_csr, check_count, check_state, check_stochastic, check_tol, input_eps, resolve_rng
from ._validate import first as _first
from .model import LMDP

__all__ = ["AverageCostSolution", "solve_average_cost", "AVERAGE_METHODS"]

AVERAGE_METHODS = ("auto", "power", "krylov")

#: Live states up to this many are solved by a dense eigendecomposition in ``krylov``.
DENSE_EIG_LIMIT = 20
#: Log-domain power steps before the Krylov solve (the rescaling ``u0``).
WARM_STEPS = 100_000
#: ... until the Collatz-Wielandt half-width is below this.
WARM_TOL = 1e-2
#: ``power`` runs blocks of at most this many floating-point steps ...
BLOCK_STEPS = 64
#: ... and of at most this many nats of spread (the entries of a block's vector stay in range).
BLOCK_SPREAD = 200.0
#: ``power`` turns the lazy shift on when the residual has not halved over this many steps.
LAZY_CHECK = 1000
#: Rescaled eigensolves of ``krylov`` before it polishes by power steps.
KRYLOV_PASSES = 4
_DEFAULT_MAX_ITER = {"power": 1_000_000, "krylov": 100_000, "auto": 1_000_000}
#: ``auto`` on at most this many live states hands power steps that have not converged ...
AUTO_SMALL = 10_000
#: ... after this many to ``krylov``.
AUTO_POWER_STEPS = 5_000


@dataclass(frozen=True)
class _Dynamics:
    """What the solver needs of the model: ``P``, the rewards, ``log Lambda`` on ``P``'s pattern."""

    P: sp.csr_matrix
    rewards: np.ndarray
    temperature: float
    log_Lambda_data: np.ndarray


def _dynamics(model, rewards, temperature) -> _Dynamics:
    if isinstance(model, LMDP):
        if rewards is not None or temperature is not None:
            raise TypeError("solve_average_cost(model): rewards= and temperature= are the model's own; pass them only "
                            "with a transition matrix P")
        if model.T.size:
            raise ValueError(
                f"the model has {model.T.size} terminal states (first: {_first(model.T)}): the average-cost problem "
                "has none (every state recurs); use lmdp.solve for the first-exit problem, or give a model with "
                "terminal=all False"
            )
        return _Dynamics(model.P, model.rewards, model.temperature, np.asarray(model.log_Lambda_data))
    if rewards is None:
        raise TypeError(f"solve_average_cost takes an lmdp.LMDP, or a transition matrix P with rewards=; got "
                        f"{type(model).__name__} without rewards")
    eps = input_eps(model)
    P = as_csr(model, "P")
    if P.shape[0] == 0:
        raise ValueError("P has no states")
    check_stochastic(P, eps=eps)
    tau = LMDP._check_temperature(1.0 if temperature is None else temperature)
    r = LMDP._check_rewards(rewards, P.shape[0])
    with np.errstate(over="ignore"):
        if np.any(np.isfinite(r) & ~np.isfinite(r / tau)):
            raise ValueError(f"rewards / temperature overflows (temperature {tau:g}); use a larger temperature")
    with np.errstate(divide="ignore"):
        logd = np.log(P.data)
    return _Dynamics(P, r, tau, logd)


@dataclass(frozen=True)
class _LogMatrix:
    """``M = Q Lambda`` over the live states (finite reward) as CSR with log entries."""

    live: np.ndarray  #: the live states (indices into the model)
    indptr: np.ndarray
    indices: np.ndarray
    logdata: np.ndarray  #: log(q_i Lambda_ij)
    period: int
    rows: np.ndarray  #: the row of every entry


def _log_matrix(d: _Dynamics) -> _LogMatrix:
    from scipy.sparse.csgraph import connected_components

    from .markov import MarkovChain

    n = d.P.shape[0]
    live = np.flatnonzero(np.isfinite(d.rewards))
    if live.size == 0:
        raise ValueError("every reward is -inf: there is no state to live in")
    pos = np.full(n, -1, dtype=np.int64)
    pos[live] = np.arange(live.size)
    P = d.P
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(P.indptr))
    logc = d.rewards[rows] / d.temperature + d.log_Lambda_data
    keep = (pos[rows] >= 0) & (pos[P.indices] >= 0) & (logc > -np.inf)
    counts = np.bincount(pos[rows[keep]], minlength=live.size)
    indptr = np.zeros(live.size + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    indices = pos[P.indices[keep]].astype(np.int64)
    logdata = logc[keep]
    pattern = sp.csr_matrix((np.ones(indices.size), indices, indptr), shape=(live.size, live.size))
    empty = np.flatnonzero(counts == 0)
    if empty.size:
        raise ValueError(
            f"{empty.size} states with a finite reward can only move to states of reward -inf (first: "
            f"{_first(live[empty])}): the chain cannot go on forever there; the average-cost problem needs "
            "irreducible passive dynamics over the states of finite reward"
        )
    ncomp, labels = connected_components(pattern, directed=True, connection="strong")
    if ncomp > 1:
        firsts = [int(live[np.flatnonzero(labels == c)[0]]) for c in range(min(ncomp, 5))]
        raise ValueError(
            f"the passive dynamics over the states of finite reward are reducible: {ncomp} communicating classes "
            f"(a state of each of the first: {', '.join(map(str, firsts))}); the average-cost problem needs one "
            "(Perron-Frobenius: a unique positive z), so solve each closed class on its own or connect them"
        )
    rowsum = np.asarray(pattern.sum(axis=1)).ravel()
    period = MarkovChain(sp.diags(1.0 / rowsum) @ pattern).period()
    return _LogMatrix(live, indptr, indices, logdata, int(period), np.repeat(np.arange(live.size), counts))


@dataclass
class _Raw:
    u: np.ndarray  #: log z over the live states
    converged: bool
    n_iter: int
    trace: list
    method: str


def _ratios(L: _LogMatrix, u: np.ndarray, G: np.ndarray) -> tuple[float, float]:
    """``(lo, hi)``: the Collatz-Wielandt bounds of ``log(lambda)`` at ``z = exp(u)``."""
    _kernels.log_bellman(L.indptr, L.indices, L.logdata, _neg_inf(u.size), u, 1.0, G)
    g = G - u
    return float(np.min(g)), float(np.max(g))


_NEG = {}


def _neg_inf(m: int) -> np.ndarray:
    a = _NEG.get(m)
    if a is None:
        a = np.full(m, -np.inf)
        _NEG.clear()
        _NEG[m] = a
    return a


def _power(L: _LogMatrix, u: np.ndarray, *, tol: float, max_iter: int, notify, trace: list) -> tuple[np.ndarray, bool, int]:
    """Power iteration from ``z = exp(u)``, element-wise accurate in any range; ``(u, converged, steps)``.

    Blocks of steps run in floating point on the rescaled matrix ``A = D^-1 M D / lambda0``
    (``D = diag(exp(u))``), whose entries are at most ``exp(w)`` for the current half-width
    ``w``: a block is short enough (``2 w`` nats of spread per step) that nothing over- or
    underflows, and every product adds non-negative terms, so each entry keeps its relative
    accuracy, as in log form. Between blocks ``u`` takes up the block's vector.
    """
    G = np.empty(u.size)
    lazy = L.period > 1
    u = u - np.max(u)
    k = 0
    while True:
        lo, hi = _ratios(L, u, G)
        w = 0.5 * (hi - lo)
        if not np.isfinite(w):
            trace.append(w)
            return u, False, k
        if w <= tol:
            trace.append(w)
            return u, True, k
        if k >= max_iter:
            return u, False, k
        A = _rescaled(L, u, 0.5 * (lo + hi))
        block = int(min(BLOCK_STEPS, max_iter - k, max(1.0, BLOCK_SPREAD / (2.0 * w))))
        y = np.ones(u.size)
        for _ in range(block):
            Ay = A @ y
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = Ay / y
            r_lo, r_hi = float(np.min(ratio)), float(np.max(ratio))
            k += 1
            res = 0.5 * float(np.log(r_hi / r_lo)) if r_lo > 0 else np.inf
            trace.append(res)
            stop = notify(k, res)
            if res <= tol or stop:
                break
            if not lazy and k % LAZY_CHECK == 0 and len(trace) > LAZY_CHECK and res > 0.5 * trace[-1 - LAZY_CHECK]:
                lazy = True  # stalled: an eigenvalue near the spectral circle (a nearly periodic chain)
            if lazy:  # (A + theta I) / 2: the same eigenvector, no other eigenvalue on its circle
                Ay += np.sqrt(r_lo * r_hi) * y
            y = Ay / np.max(Ay)
        u = u + np.log(y)
        u -= np.max(u)
        if stop:
            return u, False, k


def _rescaled(L: _LogMatrix, u: np.ndarray, shift: float) -> sp.csr_matrix:
    """``D^-1 M D exp(-shift)`` with ``D = diag(exp(u))``: ``A_ij = M_ij z_j / z_i / lambda0``."""
    m = u.size
    with np.errstate(under="ignore"):
        data = np.exp(L.logdata + u[L.indices] - u[L.rows] - shift)
    return sp.csr_matrix((data, L.indices, L.indptr), shape=(m, m))


def _quiet_krylov(L: _LogMatrix, **kw) -> _Raw:
    """:func:`_krylov` with ARPACK's RuntimeWarnings silenced (its outcome is judged by the bracket)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return _krylov(L, **kw)


def _krylov(L: _LogMatrix, *, tol: float, max_iter: int, notify, trace: list, u: np.ndarray | None = None) -> _Raw:
    m = L.live.size
    n_iter = 0
    if u is None:
        u, done, n_iter = _power(L, np.zeros(m), tol=max(tol, WARM_TOL), max_iter=min(WARM_STEPS, max_iter),
                                 notify=notify, trace=trace)
        done = done and trace[-1] <= tol
        if done or n_iter >= max_iter:
            return _Raw(u, done, n_iter, trace, "krylov")
    G = np.empty(m)
    for _ in range(KRYLOV_PASSES):  # each pass rescales by the last: the vector sought nears all ones
        u, ok = _arnoldi(L, u, tol=tol, max_iter=max(1, max_iter - n_iter), G=G)
        n_iter += 1
        lo, hi = _ratios(L, u, G)
        res = 0.5 * (hi - lo)
        trace.append(res)
        if res <= tol:
            return _Raw(u - np.max(u), True, n_iter, trace, "krylov")
        if notify(n_iter, res):
            break
    u, ok, k = _power(L, u, tol=tol, max_iter=max(1, max_iter - n_iter), notify=notify, trace=trace)
    return _Raw(u, ok, n_iter + k, trace, "krylov+power")


def _arnoldi(L: _LogMatrix, u0: np.ndarray, *, tol: float, max_iter: int, G: np.ndarray) -> tuple[np.ndarray, bool]:
    """One eigensolve of ``D^-1 M D / lambda0`` (``D = diag(exp(u0))``): the new ``log z`` and
    whether the eigensolver returned a usable (positive) vector."""
    import scipy.linalg as sla
    import scipy.sparse.linalg as spla

    m = u0.size
    lo, hi = _ratios(L, u0, G)
    A = _rescaled(L, u0, 0.5 * (lo + hi))  # entries <= exp((hi - lo) / 2)
    if m <= DENSE_EIG_LIMIT:
        vals, vecs = sla.eig(A.toarray())
        y = vecs[:, int(np.argmax(vals.real))].real
    else:
        # ARPACK stops at ||A y - theta y|| <= t |theta| for a unit y: element-wise, relative to
        # entries near 1 / sqrt(m), that is t sqrt(m)
        t = max(tol / (4.0 * np.sqrt(m)), 4.0 * np.finfo(np.float64).eps)
        try:
            _, vecs = spla.eigs(A, k=1, which="LR", v0=np.ones(m), tol=t, maxiter=max_iter, ncv=min(m - 1, 32))
            y = vecs[:, 0].real
        except spla.ArpackNoConvergence as exc:  # keep what it found: the caller judges it
            if exc.eigenvectors.size == 0:
                return u0, False
            y = exc.eigenvectors[:, 0].real
    y = y * np.sign(y[np.argmax(np.abs(y))])
    good = y > 0
    if not good.any():
        return u0, False
    with np.errstate(divide="ignore"):
        u = u0 + np.log(np.where(good, y, np.min(y[good])))  # entries lost to rounding: the smallest found
    return u, bool(good.all())


class AverageCostPolicy(sp.csr_matrix):
    """The optimal controlled transitions of an average-cost LMDP (3.1.13), a CSR matrix."""


@dataclass(frozen=True, eq=False)
class AverageCostSolution:
    """The result of :func:`solve_average_cost`.

    Attributes
    ----------
    P : scipy.sparse.csr_matrix
        The passive dynamics solved.
    rewards : ndarray, shape (n,)
        The state rewards.
    temperature : float
        ``z = exp(V / temperature)``.
    z : ndarray, shape (n,)
        The principal eigenvector of ``Q Lambda`` (Todorov 2009, eq. 6), scaled so that its
        largest entry is 1; 0 on states of reward ``-inf``.
    V : ndarray, shape (n,)
        The differential (relative) value ``temperature * log z``: defined up to an additive
        constant, normalised here so that ``max V = 0`` (``-inf`` on states of reward ``-inf``).
        ``V(s) - V(s')`` is the difference in total reward, beyond the average, between starting
        in ``s`` and in ``s'``.
    average_reward : float
        The optimal long-run average of ``r(s) - temperature * KL(pi(.|s) || p(.|s))`` per
        step: ``temperature * log(lambda)``, the midpoint of :attr:`average_reward_bounds`.
    average_reward_bounds : tuple of float
        ``(lo, hi)`` with ``lo <= rho* <= hi`` guaranteed (Collatz-Wielandt bounds at the
        returned ``z``, to rounding).
    converged : bool
        Whether ``residual <= tol``.
    n_iter : int
        Iterations: power steps, plus one for the eigensolver call of ``krylov``.
    residual : float
        Half the width of the bracket of ``log(lambda)`` (see the module notes).
    trace : ndarray
        The residual after each power step (and after the eigensolve).
    method : str
        The method that produced the result.
    seconds : float
        Wall-clock time of the solve.
    period : int
        The period of the passive chain over the live states (1: aperiodic).
    """

    P: sp.csr_matrix = field(repr=False)
    rewards: np.ndarray = field(repr=False)
    temperature: float
    z: np.ndarray = field(repr=False)
    V: np.ndarray = field(repr=False)
    average_reward: float
    average_reward_bounds: tuple
    converged: bool
    n_iter: int
    residual: float
    trace: np.ndarray = field(repr=False)
    method: str
    seconds: float
    period: int = 1
    _log_Lambda_data: np.ndarray = field(default=None, repr=False)

    @property
    def log_z(self) -> np.ndarray:
        """``log z = V / temperature``."""
        return self.V / self.temperature

    @property
    def n_states(self) -> int:
        """Number of states."""
        return self.P.shape[0]

    @cached_property
    def policy(self) -> AverageCostPolicy:
        """The optimal controlled transitions ``pi(s'|s) = Lambda(s, s') z(s') / sum_k Lambda(s, k) z(k)``
        (3.1.13 with the eigenvector ``z``), as CSR with ``P``'s sparsity pattern."""
        P = self.P
        data = np.empty(P.nnz)
        _kernels.log_policy_data(P.indptr, P.indices, self._log_Lambda_data, self.log_z, P.data, data)
        return AverageCostPolicy((data, P.indices.copy(), P.indptr.copy()), shape=P.shape)

    def kl(self) -> np.ndarray:
        """``KL(pi(.|s) || p(.|s))`` per state, in nats (the control cost is ``temperature`` times it)."""
        P, pi = self.P, self.policy
        with np.errstate(divide="ignore", invalid="ignore"):
            terms = np.where(pi.data > 0, pi.data * (np.log(pi.data) - np.log(P.data)), 0.0)
        rows = np.repeat(np.arange(P.shape[0]), np.diff(P.indptr))
        return np.bincount(rows, weights=terms, minlength=P.shape[0])

    def step_reward(self) -> np.ndarray:
        """The expected reward per step from each state under the optimal policy:
        ``r(s) + E[R(s, s')] - temperature * KL(pi(.|s) || p(.|s))``.

        Its mean under :meth:`stationary_distribution` is :attr:`average_reward`.
        """
        P, pi = self.P, self.policy
        rows = np.repeat(np.arange(P.shape[0]), np.diff(P.indptr))
        with np.errstate(divide="ignore", invalid="ignore"):
            R = self.temperature * (self._log_Lambda_data - np.log(P.data))  # the transition rewards (0 without)
            extra = np.bincount(rows, weights=np.where(pi.data > 0, pi.data * R, 0.0), minlength=P.shape[0])
        return self.rewards + extra - self.temperature * self.kl()

    def stationary_distribution(self) -> np.ndarray:
        """The stationary distribution of the optimal controlled chain (:class:`lmdp.MarkovChain`).

        Returns
        -------
        ndarray, shape (n,)
            ``mu`` with ``mu^T pi = mu^T``; 0 on states of reward ``-inf`` (never entered).
            Equal to ``z * w`` normalised, with ``w`` the left principal eigenvector of
            ``Q Lambda`` (Todorov 2009).
        """
        from .markov import MarkovChain

        return MarkovChain(self.policy).stationary_distribution()

    def sample(self, start: int, n_steps: int, *, rng: RngLike = None) -> np.ndarray:
        """Sample ``n_steps`` transitions of the optimal policy from ``start`` (the chain never ends).

        Parameters
        ----------
        start : int
            Initial state.
        n_steps : int
            Transitions to take (``>= 0``).
        rng : numpy.random.Generator or int or None
            Randomness; same seed, same trajectory.

        Returns
        -------
        ndarray of int, shape (n_steps + 1,)
            Visited states, ``start`` first.
        """
        start = check_state("start", start, self.n_states)
        n_steps = check_count("n_steps", n_steps, 0)
        gen = resolve_rng(rng, where="AverageCostSolution.sample")
        pi = self.policy
        cum = _kernels.row_cumsum(pi.indptr, pi.data)
        stop = np.zeros(self.n_states, dtype=np.bool_)
        parts, s, left = [np.array([start], dtype=np.int64)], start, n_steps
        while left > 0:
            k = min(left, 1 << 22)
            path = _kernels.sample_path(pi.indptr, pi.indices, cum, stop, s, gen.random(k))
            parts.append(path[1:])
            s, left = int(path[-1]), left - k
        return np.concatenate(parts)

    def __repr__(self) -> str:
        return (f"AverageCostSolution(method={self.method!r}, average_reward={self.average_reward:.6g}, "
                f"converged={self.converged}, n_iter={self.n_iter}, residual={self.residual:.3g}, "
                f"seconds={self.seconds:.4g})")


def solve_average_cost(model: LMDP | sp.spmatrix | ArrayLike, rewards: ArrayLike | None = None, *,
                       temperature: float | None = None, method: str = "auto", tol: float = 1e-10,
                       max_iter: int | None = None, callback: Callback | None = None) -> AverageCostSolution:
    """Solve the average-cost LMDP: ``lambda z = Q Lambda z`` for the principal eigenvector (Todorov 2009).

    Parameters
    ----------
    model : LMDP, or scipy.sparse matrix or array_like of shape (n, n)
        An :class:`lmdp.LMDP` without terminal states (its transition rewards are used), or a
        row-stochastic passive transition matrix ``P`` (then give ``rewards``). A matrix is the
        way in for rewards that :class:`~lmdp.LMDP` refuses as a first-exit problem (rewards
        ``>= 0`` on a closed class): the average-cost problem is invariant to adding a
        constant to every reward (the average reward shifts by it, the policy stays).
    rewards : array_like, shape (n,), optional
        State rewards, with a matrix ``model`` only. ``-inf`` marks states never to be entered.
    temperature : float, optional
        With a matrix ``model`` only (default 1): ``q = exp(r / temperature)``.
    method : {"auto", "power", "krylov"}
        See the module notes.
    tol : float
        Stop when the Collatz-Wielandt bracket of ``log(lambda)`` has half-width ``<= tol``:
        the average reward is then within ``temperature * tol`` of the optimum.
    max_iter : int, optional
        Most power steps (default 1,000,000 for ``power``, 100,000 for ``krylov``, whose
        ARPACK restarts it also bounds).
    callback : callable, optional
        ``callback(progress)`` with an :class:`lmdp.Progress` (stage ``"average_cost"``,
        ``value`` the residual) after each power step; returning True stops the iteration
        (``converged=False``).

    Returns
    -------
    AverageCostSolution

    Raises
    ------
    ValueError
        For a model with terminal states, passive dynamics that are reducible over the states
        of finite reward (several communicating classes: no unique positive ``z``), an
        unknown method or a bad tolerance.
    TypeError
        For ``rewards``/``temperature`` given with an LMDP, or a matrix without ``rewards``.

    Notes
    -----
    The Bellman equation of the average-reward problem,
    ``rho + V(s) = max_pi { r(s) + E_pi[R(s, s') + V(s')] - temperature KL(pi || p) }``, is
    ``rho + V = r + temperature log(Lambda exp(V / temperature))`` at the optimal policy
    (3.1.13), that is ``exp(rho / temperature) z = Q Lambda z``. For an irreducible ``Q Lambda``
    the Perron-Frobenius theorem gives a unique positive eigenvector with the largest
    eigenvalue ``lambda``, hence ``rho = temperature log(lambda)``. Periodic chains are
    handled (the lazy shift of ``power``; ARPACK's largest-real-part eigenvalue).

    References
    ----------
    .. [1] E. Todorov, "Efficient computation of optimal actions", PNAS 106(28):11478-11483 (2009).

    Examples
    --------
    >>> import numpy as np, lmdp
    >>> P = np.array([[0.5, 0.5, 0.0], [0.25, 0.5, 0.25], [0.0, 0.5, 0.5]])
    >>> sol = lmdp.solve_average_cost(P, rewards=[0.0, -1.0, 1.0])
    >>> sol.converged, float(sol.V.max())
    (True, 0.0)
    >>> lo, hi = sol.average_reward_bounds
    >>> bool(lo <= sol.average_reward <= hi and hi - lo < 1e-9)
    True
    """
    t0 = time.perf_counter()
    if method not in AVERAGE_METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(AVERAGE_METHODS)}")
    if isinstance(tol, str):
        raise TypeError(f"tol must be a positive number, got {tol!r} (str)")
    tol = check_tol("tol", tol)
    chosen = method
    iters = _DEFAULT_MAX_ITER[chosen] if max_iter is None else check_count("max_iter", max_iter, 1)
    d = _dynamics(model, rewards, temperature)
    L = _log_matrix(d)
    notify_ = notifier(callback, "average_cost", detail=chosen)
    notify = lambda k, value: notify_(k, iters, value)  # noqa: E731
    trace: list = []
    small = chosen == "auto" and L.live.size <= AUTO_SMALL and iters > AUTO_POWER_STEPS
    if chosen in ("power", "auto"):
        u, ok, k = _power(L, np.zeros(L.live.size), tol=tol, max_iter=AUTO_POWER_STEPS if small else iters,
                          notify=notify, trace=trace)
        raw = _Raw(u, ok, k, trace, "power")
        if small and not ok and k >= AUTO_POWER_STEPS:  # out of steps (not stopped by the callback)
            more = _quiet_krylov(L, tol=tol, max_iter=iters - k, notify=notify, trace=trace, u=u)
            raw = _Raw(more.u, more.converged, k + more.n_iter, trace, "power+" + more.method)
    else:
        raw = _quiet_krylov(L, tol=tol, max_iter=iters, notify=notify, trace=trace)
    G = np.empty(L.live.size)
    u = raw.u - np.max(raw.u)
    lo, hi = _ratios(L, u, G)
    res = 0.5 * (hi - lo)
    n = d.P.shape[0]
    log_z = np.full(n, -np.inf)
    log_z[L.live] = u
    tau = d.temperature
    V = log_z * tau
    with np.errstate(under="ignore"):
        z = np.exp(log_z)
    for a in (z, V):
        a.setflags(write=False)
    tr = np.asarray(raw.trace, dtype=np.float64)
    tr.setflags(write=False)
    return AverageCostSolution(P=d.P, rewards=d.rewards, temperature=tau, z=z, V=V,
                               average_reward=0.5 * (lo + hi) * tau, average_reward_bounds=(lo * tau, hi * tau),
                               converged=bool(raw.converged and res <= tol), n_iter=raw.n_iter, residual=res,
                               trace=tr, method=raw.method, seconds=time.perf_counter() - t0, period=L.period,
                               _log_Lambda_data=d.log_Lambda_data)
