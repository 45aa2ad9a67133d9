"""Online Z-learning (essay 3.2.6-3.2.7), passive and importance-sampled greedy, compiled.

:func:`z_update` is the pure rule (3.2.7) and :func:`log_z_update` its log-domain twin;
:func:`z_learning` runs the latter in a numba loop over samples, with the explicit generator of
:mod:`._rng` so that the same seed gives the same run, and measures the error of ``V`` against
the exact solution as it learns (:class:`LearningCurve`). The two Z-learning variants and
tabular Q-learning side by side on one grid world with one sample budget are an experiment:
:func:`lmdp.experiments.z_vs_q.compare_with_q_learning`.

The two variants (``sampling=``):

- ``sampling="passive"``: the next state is drawn from the passive dynamics ``P`` (3.2.7): the
  agent does not act, it only watches the uncontrolled walk;
  ``z_i <- (1 - a) z_i + a q_i Lambda_ij/P_ij z_j``.
- ``sampling="greedy"``: off-policy Z-learning with importance sampling (Todorov 2009): the
  next state is drawn from the greedy controlled policy of the current estimate,
  ``u(j|i) ~ Lambda_ij z_j`` (3.1.13), and the update is weighted by ``P_ij / u(j|i)`` so that
  it still estimates ``E_P[...]`` (3.2.6). Note that with ``u`` computed exactly from the
  current ``z`` the weighted target ``q_i Lambda_ij z_j P_ij / u(j|i)`` equals
  ``q_i sum_k Lambda_ik z_k`` whatever ``j`` was drawn: the variant is asynchronous
  Z-iteration (3.1.21) along greedy trajectories, noise-free in the target, and it uses ``P``
  itself (the passive dynamics are known in an LMDP; only ``z`` is learned).

Samples to 1 % error, measured (2-core CPU,
``compare_with_q_learning(budget=10_000_000, eval_every=1000)``, seeds 0-2; "to 1 %" is the
first measurement with normalised max error below 0.01):

| map, restarts            | Z passive       | Z greedy        | Q-learning (alpha 0.1, eps 1 -> 0.01) |
| ------------------------ | --------------- | --------------- | ------------------------------------- |
| paper, random            | 0.60M - 0.96M   | 25k - 26k       | 355k, then never (stuck at 6.5 %)     |
| 30 x 30 (seed 1), random | 5.8M - 7.2M     | 143k - 195k     | never (stuck at 4.6 %)                |
| paper, at ``X``          | never (18 %)    | never [#]_      | never (23 %)                          |

.. [#] From ``X`` the greedy walk learns the states it needs: the error at ``X`` itself is
   below 1 % after 10k samples on ``paper`` (47k on the 30 x 30 map; Q-learning 129k and
   670k), but cells off the optimal route near holes stay unvisited. The passive walk from
   ``X`` dies in a hole after ~44 steps and never reaches the goal's corner of ``paper``
   (``z(X) = e^-73.6`` is a rare-event expectation under ``P``). Passive Z-learning runs at
   about 47 ns a sample, greedy at about 140 ns (row-wise policy and draw).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from .._kernels import row_cumsum, row_logsumexp
from ..model import LMDP
from .._callbacks import Callback, notifier
from .._validate import RngLike, check_count, check_state
from ._env import learner_rng, sample_row
from ._rng import new_state, uniform
from ._moved import module_getattr

if TYPE_CHECKING:
    from ..domains.gridworld import GridWorld
    from ..solve import Solution

__all__ = [
    "LearningCurve",
    "ZLearningResult",
    "error_scales",
    "log_z_update",
    "z_learning",
    "z_update",
    "SAMPLINGS",
    "SCHEDULES",
]

#: Names that moved, and where to (importable here with a DeprecationWarning).
__getattr__ = module_getattr(__name__, {
    "QLearningComparison": "lmdp.experiments.z_vs_q",
    "compare_with_q_learning": "lmdp.experiments.z_vs_q",
})

#: Where the next state comes from.
SAMPLINGS = ("passive", "greedy")
#: Learning-rate schedules by name: ``k`` counts the updates of the state being updated,
#: ``t`` all samples, this one included (both are 1 at the first update, so ``alpha < 1``).
SCHEDULES = ("c/(c+k)", "c/(c+t)")
_CONSTANT, _PER_STATE, _GLOBAL = 0, 1, 2
_NEG_INF = -np.inf


# ---------------------------------------------------------------------------- update rules
@njit(cache=True)
def z_update(z_i: float, r_i: float, z_j: float, alpha: float, temperature: float = 1.0,
             weight: float = 1.0) -> float:
    """One Z-learning step (3.2.7): ``(1 - alpha) z_i + alpha exp(r_i / T) z_j weight``.

    Parameters
    ----------
    z_i : float
        Current estimate of ``z`` at the visited state ``i``.
    r_i : float
        Reward of state ``i`` (``-inf`` allowed: ``q_i = 0``).
    z_j : float
        Current estimate at the sampled next state ``j`` (``q_j`` if ``j`` is terminal).
    alpha : float
        Learning rate in (0, 1].
    temperature : float, optional
        ``q = exp(r / T)``. Default 1.
    weight : float, optional
        Importance weight ``P_ij / u(j|i)`` when ``j`` was drawn from a policy ``u`` other
        than the passive dynamics (times ``exp(R_ij / T)`` with transition rewards). Default 1.

    Returns
    -------
    float
        The updated ``z_i``. May underflow to 0 on large maps: the loop uses
        :func:`log_z_update`.

    References
    ----------
    .. [1] E. Todorov, "Linearly-solvable Markov decision problems", NIPS 19 (2007).
    """
    return (1.0 - alpha) * z_i + alpha * math.exp(r_i / temperature) * z_j * weight


@njit(cache=True)
def log_z_update(u_i: float, r_i: float, u_j: float, alpha: float, temperature: float = 1.0,
                 log_weight: float = 0.0) -> float:
    """:func:`z_update` (3.2.7) in logs: ``log z_i`` after the step, from ``u = log z``.

    ``logaddexp(log(1 - alpha) + u_i, log(alpha) + r_i / T + u_j + log_weight)``: nothing
    under- or overflows, ``-inf`` (``z = 0``) is exact.

    Parameters
    ----------
    u_i, u_j : float
        ``log z`` at the visited and at the next state.
    r_i, alpha, temperature : float
        As in :func:`z_update`.
    log_weight : float, optional
        ``log`` of the importance weight. Default 0.

    Returns
    -------
    float
        The updated ``log z_i``.
    """
    a = math.log1p(-alpha) + u_i if alpha < 1.0 else _NEG_INF
    b = math.log(alpha) + r_i / temperature + u_j + log_weight
    if a == _NEG_INF and b == _NEG_INF:
        return _NEG_INF
    if a > b:
        return a + math.log1p(math.exp(b - a))
    return b + math.log1p(math.exp(a - b))


# ---------------------------------------------------------------------------- compiled loop
@njit(cache=True)
def _errors(u, temperature, Vstar, finite_idx, norm, start, start_norm):
    worst = 0.0
    for s in finite_idx:
        v = temperature * u[s]
        d = abs(v - Vstar[s]) if v > _NEG_INF else np.inf
        if not d <= worst:
            worst = d
    e_start = np.nan
    if start >= 0:
        v = temperature * u[start]
        e_start = abs(v - Vstar[start]) / start_norm if v > _NEG_INF else np.inf
    return worst / norm, e_start


@njit(cache=True)
def _greedy_draw(indptr, indices, logP, logx, u, s, x):
    """Draw from ``u(j|s) ~ Lambda_sj z_j``: the CSR entry and ``log(P_sj / u(j|s)) + logx``.

    Returns ``(-1, 0)`` when every ``Lambda_sj z_j`` is 0 (the caller falls back on ``P``).
    """
    a = indptr[s]
    b = indptr[s + 1]
    mx, tot = row_logsumexp(a, b, logP, logx, indices, u, 1.0, _NEG_INF)
    if mx == _NEG_INF:
        return -1, 0.0
    target = x * tot
    acc = 0.0
    pick = -1
    for t in range(a, b):
        v = logP[t] + logx[t] + u[indices[t]]
        if v > _NEG_INF:
            acc += math.exp(v - mx)
            pick = t
            if acc > target:
                break
    lse = mx + math.log(tot)
    # log(P/u) + log(Lambda/P) = lse - u_j: the weighted target is q_s sum_k Lambda_sk z_k
    return pick, lse - u[indices[pick]]


@njit(cache=True)
def _run(indptr, indices, cum, logP, logx, rewards, terminal, u, restart_states, start, samples,
         kind, alpha0, c, greedy, max_steps, temperature, rng, eval_every, Vstar, finite_idx, norm,
         eval_start, start_norm, visits, err_max, err_start, at, first, count, carry):
    """Samples ``first .. first + count - 1`` of ``samples``; ``carry`` holds what a later call
    continues from: ``[state, steps in the episode, episodes, measurements]``."""
    n_restart = restart_states.size
    if first == 0:
        e1, e2 = _errors(u, temperature, Vstar, finite_idx, norm, eval_start, start_norm)
        err_max[0] = e1
        err_start[0] = e2
        at[0] = 0
        n_eval = 1
        episodes = 1
        s = start if start >= 0 else restart_states[int(uniform(rng) * n_restart)]
        steps = 0
    else:
        s, steps, episodes, n_eval = carry[0], carry[1], carry[2], carry[3]
    for k in range(first, first + count):
        if terminal[s] or (max_steps > 0 and steps >= max_steps):
            s = start if start >= 0 else restart_states[int(uniform(rng) * n_restart)]
            steps = 0
            episodes += 1
        x = uniform(rng)
        t = -1
        logw = 0.0
        if greedy:
            t, logw = _greedy_draw(indptr, indices, logP, logx, u, s, x)
        if t < 0:
            t = sample_row(indptr, cum, s, x)
            logw = logx[t]
        j = indices[t]
        if kind == _CONSTANT:
            alpha = alpha0
        elif kind == _PER_STATE:
            alpha = c / (c + visits[s] + 1.0)
        else:
            alpha = c / (c + k + 1.0)
        u[s] = log_z_update(u[s], rewards[s], u[j], alpha, temperature, logw)
        visits[s] += 1
        s = j
        steps += 1
        if (k + 1) % eval_every == 0 or k + 1 == samples:
            e1, e2 = _errors(u, temperature, Vstar, finite_idx, norm, eval_start, start_norm)
            err_max[n_eval] = e1
            err_start[n_eval] = e2
            at[n_eval] = k + 1
            n_eval += 1
    carry[0] = s
    carry[1] = steps
    carry[2] = episodes
    carry[3] = n_eval
    return n_eval, episodes


# ---------------------------------------------------------------------------- results
def _first_below(samples: np.ndarray, err: np.ndarray, threshold: float, sustained: bool) -> int | None:
    below = err < threshold
    if sustained:
        if not below.size or not below[-1]:
            return None
        above = np.flatnonzero(~below)
        k = 0 if not above.size else int(above[-1]) + 1
        return int(samples[k])
    hit = np.flatnonzero(below)
    return int(samples[hit[0]]) if hit.size else None


@dataclass(frozen=True, eq=False)
class LearningCurve:
    """Error of a learned ``V`` against the exact one, as a function of the samples spent.

    Attributes
    ----------
    name : str
    samples : ndarray of int
        Transitions (updates) spent at each measurement, 0 first.
    error : ndarray
        Normalised max error ``max_s |V_hat(s) - V*(s)| / max_s |V*(s)|`` over the states
        with a finite ``V*`` (terminal ones included).
    start_error : ndarray
        Relative error at the start state ``|V_hat - V*| / |V*|`` (``/ 1`` where ``V* = 0``;
        NaN without a start state).
    seconds : float
        Wall-clock time of the learning run, measurements included.
    """

    name: str
    samples: np.ndarray = field(repr=False)
    error: np.ndarray = field(repr=False)
    start_error: np.ndarray = field(repr=False)
    seconds: float

    def samples_to(self, threshold: float = 0.01, *, which: str = "max", sustained: bool = False) -> int | None:
        """First sample count at which the error is below ``threshold`` (None if never).

        Parameters
        ----------
        threshold : float
            Default 0.01 (1 %).
        which : {"max", "start"}
            The normalised max error (default) or the relative error at the start state.
        sustained : bool
            Count only a drop below ``threshold`` that lasts to the end of the curve.
        """
        if which not in ("max", "start"):
            raise ValueError(f"which must be 'max' or 'start', got {which!r}")
        err = self.error if which == "max" else self.start_error
        return _first_below(self.samples, err, float(threshold), sustained)


@dataclass(frozen=True, eq=False)
class ZLearningResult:
    """What :func:`z_learning` learned, and its error curve.

    Attributes
    ----------
    log_z : ndarray, shape (n,)
        The learned ``log z`` (``q_T``'s log on terminal states).
    samples : int
        Updates performed (one per transition).
    episodes : int
        Episodes begun (restarts + 1).
    visits : ndarray of int, shape (n,)
        Updates of each state.
    eval_samples, error, start_error : ndarray
        The error curve (see :class:`LearningCurve`).
    seconds : float
        Wall-clock time of the compiled loop, error measurements included.
    params : dict
        Parameters used (samples, alpha, c, sampling, seed (the ``rng`` given: an int seed or
        None, else its repr), start, restart, eval_every, z0, max_steps).
    temperature : float
    """

    log_z: np.ndarray = field(repr=False)
    samples: int
    episodes: int
    visits: np.ndarray = field(repr=False)
    eval_samples: np.ndarray = field(repr=False)
    error: np.ndarray = field(repr=False)
    start_error: np.ndarray = field(repr=False)
    seconds: float
    params: dict = field(repr=False)
    temperature: float = 1.0

    @property
    def z(self) -> np.ndarray:
        """The learned desirability ``exp(log_z)`` (may underflow; use :attr:`V`)."""
        with np.errstate(under="ignore", over="ignore"):
            return np.exp(self.log_z)

    @property
    def V(self) -> np.ndarray:
        """The learned value ``T log z``."""
        return self.temperature * self.log_z

    @property
    def final_error(self) -> float:
        """Normalised max error at the end of the run."""
        return float(self.error[-1])

    @property
    def curve(self) -> LearningCurve:
        """The error curve as a :class:`LearningCurve` named after the sampling."""
        name = f"Z-learning ({self.params['sampling']})"
        return LearningCurve(name, self.eval_samples, self.error, self.start_error, self.seconds)

    def samples_to(self, threshold: float = 0.01, *, which: str = "max", sustained: bool = False) -> int | None:
        """First sample count where the error is below ``threshold``.

        Parameters
        ----------
        threshold, which, sustained
            As in :meth:`LearningCurve.samples_to`.

        Returns
        -------
        int or None
        """
        return self.curve.samples_to(threshold, which=which, sustained=sustained)


# ---------------------------------------------------------------------------- checks
def _schedule(alpha, c) -> tuple[int, float, float]:
    if isinstance(alpha, str):
        if alpha not in SCHEDULES:
            raise ValueError(f"unknown learning-rate schedule {alpha!r}; choose a number in (0, 1] or one of "
                             + ", ".join(repr(s) for s in SCHEDULES))
        try:
            cf = float(c)
        except (TypeError, ValueError):
            raise ValueError(f"c must be a positive number, got {c!r}") from None
        if not (np.isfinite(cf) and cf > 0):
            raise ValueError(f"c must be a positive number, got {c!r}")
        return (_PER_STATE if alpha == "c/(c+k)" else _GLOBAL), 1.0, cf
    if isinstance(alpha, bool):
        raise ValueError(f"alpha must be a number in (0, 1] or a schedule name, got {alpha!r}")
    try:
        a = float(alpha)
    except (TypeError, ValueError):
        raise ValueError(f"alpha must be a number in (0, 1] or one of {', '.join(SCHEDULES)}, got {alpha!r}") from None
    if not 0.0 < a <= 1.0:
        raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
    return _CONSTANT, a, 1.0


def _as_lmdp(env, start):
    if isinstance(env, LMDP):
        return env, (None if start is None else check_state("start", start, env.n_states))
    if hasattr(env, "to_lmdp"):
        if start is None:
            start = getattr(env, "start", None)
        model = env.to_lmdp()
        return model, (None if start is None else check_state("start", start, model.n_states))
    raise TypeError(f"expected an LMDP or a domain with to_lmdp(), got {type(env).__name__}")


def _exact_V(model: LMDP, exact) -> np.ndarray:
    if exact is None:
        from ..solve import solve

        return np.asarray(solve(model).V, dtype=np.float64)
    V = getattr(exact, "V", exact)
    V = np.asarray(V, dtype=np.float64)
    if V.shape != (model.n_states,):
        raise ValueError(f"exact must be a Solution or a V array of shape ({model.n_states},), got shape {V.shape}")
    if np.any(np.isnan(V)):
        raise ValueError("exact V contains NaN")
    return V


def error_scales(V: np.ndarray, start: int = -1) -> tuple[np.ndarray, float, float]:
    """The states and scales of the error measures of a :class:`LearningCurve`.

    Parameters
    ----------
    V : ndarray, shape (n,)
        The exact values, ``-inf`` where there is no finite value.
    start : int, optional
        The start state, or -1 for none.

    Returns
    -------
    finite : ndarray of int
        The states with a finite ``V``, over which the max error is taken.
    norm : float
        ``max |V|`` over them (1 where that is 0): the max error is divided by it.
    start_norm : float
        ``|V(start)|`` (1 where it is 0, not finite, or there is no start): the start error is
        divided by it.

    Examples
    --------
    >>> error_scales(np.array([-4.0, -np.inf, 0.0]), start=0)
    (array([0, 2]), 4.0, 4.0)
    """
    finite_idx = np.flatnonzero(np.isfinite(V)).astype(np.int64)
    norm = float(np.max(np.abs(V[finite_idx]), initial=0.0))
    norm = norm if norm > 0 else 1.0
    start_norm = 1.0
    if start >= 0:
        start_norm = abs(float(V[start])) if np.isfinite(V[start]) and V[start] != 0 else 1.0
    return finite_idx, norm, start_norm


# ---------------------------------------------------------------------------- the learner
def z_learning(
    env: LMDP | GridWorld,
    *,
    samples: int = 100_000,
    alpha: float | str = "c/(c+k)",
    c: float = 100.0,
    sampling: str = "passive",
    rng: RngLike = None,
    start: int | None = None,
    restart: str | None = None,
    eval_every: int = 1000,
    exact: Solution | np.ndarray | None = None,
    z0: float = 1.0,
    max_steps: int | None = None,
    callback: Callback | None = None,
    seed: RngLike = None,
) -> ZLearningResult:
    """Online Z-learning (3.2.7) on an LMDP, with its error curve against the exact solution.

    Parameters
    ----------
    env : LMDP or GridWorld
        A grid world is converted with ``to_lmdp()`` and starts at its ``X``.
    samples : int
        Transitions to learn from (one update each), ``>= 1``.
    alpha : float or {"c/(c+k)", "c/(c+t)"}
        Learning rate: a constant in (0, 1], or ``c / (c + k)`` with ``k`` the number of
        updates *of the state being updated* (default; each state gets its own
        Robbins-Monro sequence, so rarely visited states are not frozen by a global clock), or
        ``c / (c + t)`` with ``t`` the number of samples so far. ``k`` and ``t`` count the
        current update (1 on the first), so ``alpha < 1`` always: a first sample that lands
        in a hole (``z = 0``) leaves ``z_i = z0 / (c + 1)``, not 0.
    c : float
        The constant of the schedules, ``> 0``. Ignored for a constant ``alpha``.
    sampling : {"passive", "greedy"}
        Next state from ``P`` (3.2.7), or from the greedy policy ``u(j|i) ~ Lambda_ij z_j`` with
        the importance weight ``P_ij / u(j|i)`` (Todorov 2009); see the module notes.
    rng : int, numpy.random.Generator or None
        Randomness (SPEC 7): same seed, same run.
    start : int, optional
        Start state; a grid world's ``X`` by default.
    restart : {"start", "random"}, optional
        Where an episode begins again after a terminal state (or ``max_steps``): at ``start``
        (the default when there is one) or at a state drawn uniformly among the non-terminal
        states with a finite value (default without a start state). Finite means a path
        through states with ``q > 0`` to a terminal with ``q > 0``: a property of ``P`` and
        ``q``, not of the solution. States without one would trap the walk (there is no
        rewarding way out, and under ``greedy`` no way out at all while ``z`` of the holes
        is 0), spending samples on a value already known to be ``-inf``.
    eval_every : int
        Measure the error every this many samples (and at 0 and at the end).
    exact : Solution or array_like, optional
        The exact solution (or its ``V``) to measure against; ``lmdp.solve(model)`` if omitted.
    z0 : float
        Initial ``z`` on the non-terminal states, ``> 0``; default 1 (``V = 0``, optimistic for
        negative step rewards). Terminal states are fixed at ``z_T = q_T``.
    max_steps : int, optional
        Most transitions of an episode before a restart (default: no limit).
    callback : callable, optional
        ``callback(progress)`` with an :class:`lmdp.Progress` (stage ``"z_learning"``, ``done``
        samples of ``total``) every 1% of the samples, for progress bars; the run is the same
        with or without it. Returning True stops the run there: the result then holds the
        samples done, with a last measurement at the stop. The older ``callback(done, total)``
        still works (DeprecationWarning).
    seed : int, numpy.random.Generator or None
        Deprecated name of ``rng``.

    Returns
    -------
    ZLearningResult

    Raises
    ------
    ValueError
        For a bad ``alpha``, ``c``, ``sampling``, ``restart``, ``samples < 1``,
        ``eval_every < 1``, ``z0 <= 0``, a terminal or out-of-range start, or an ``exact`` of
        the wrong shape.

    Notes
    -----
    The loop keeps ``u = log z`` and applies :func:`log_z_update`, so ``z`` never underflows
    however far the goal is. With transition rewards the sample target carries
    ``exp(R_ij / T)`` (that is ``Lambda_ij / P_ij``) in the weight.

    Examples
    --------
    >>> import lmdp
    >>> from lmdp.learning.zlearning import z_learning
    >>> res = z_learning(lmdp.GridWorld.named("paper"), samples=50_000, sampling="greedy", c=1000,
    ...                  restart="random", rng=0)
    >>> res.final_error < 0.01, res.samples_to(0.05) < 50_000
    (True, True)
    """
    gen, recorded = learner_rng(rng, seed, where="z_learning")
    notify = notifier(callback, "z_learning")
    model, start = _as_lmdp(env, start)
    n = model.n_states
    samples = check_count("samples", samples, 1)
    eval_every = check_count("eval_every", eval_every, 1)
    kind, alpha0, cf = _schedule(alpha, c)
    if sampling not in SAMPLINGS:
        raise ValueError(f"unknown sampling {sampling!r}; choose one of {', '.join(SAMPLINGS)}")
    if restart is None:
        restart = "start" if start is not None else "random"
    if restart not in ("start", "random"):
        raise ValueError(f"restart must be 'start' or 'random', got {restart!r}")
    if start is not None:
        start = check_count("start", start, 0)
        if start >= n:
            raise ValueError(f"start state {start} is out of range [0, {n})")
        if model.terminal[start]:
            raise ValueError(f"start state {start} is terminal")
    elif restart == "start":
        raise ValueError("restart='start' needs a start state: pass start= (or restart='random')")
    if model.N.size == 0:
        raise ValueError("the model has no non-terminal state to learn")
    try:
        z0f = float(z0)
    except (TypeError, ValueError):
        raise ValueError(f"z0 must be a positive number, got {z0!r}") from None
    if not (np.isfinite(z0f) and z0f > 0):
        raise ValueError(f"z0 must be a positive finite number, got {z0!r}")
    ms = 0 if max_steps is None else check_count("max_steps", max_steps, 1)
    V = _exact_V(model, exact)

    P = model.P
    T = model.temperature
    with np.errstate(divide="ignore"):
        logP = np.log(P.data)
    logx = np.asarray(model.log_Lambda_data, dtype=np.float64) - logP  # R_ij / T, 0 without transition rewards
    cum = row_cumsum(P.indptr, P.data)
    u = np.full(n, math.log(z0f))
    with np.errstate(invalid="ignore"):
        u[model.T] = model.rewards[model.T] / T
    eval_start = -1 if start is None else start
    finite_idx, norm, start_norm = error_scales(V, eval_start)
    n_evals = samples // eval_every + 2
    err_max = np.empty(n_evals)
    err_start = np.empty(n_evals)
    at = np.empty(n_evals, dtype=np.int64)
    visits = np.zeros(n, dtype=np.int64)
    loop_start = eval_start if restart == "start" else -1
    # random restarts: states with a path through q > 0 to a terminal with q > 0 (structure only);
    # the others would trap a greedy walk (z -> 0 there but never reaches it) and waste samples
    restart_states = np.sort(model.N[model.valued_order]).astype(np.int64)
    if restart == "random" and restart_states.size == 0:
        raise ValueError("restart='random': no non-terminal state can reach a rewarding terminal state")
    t0 = time.perf_counter()
    state = new_state(gen)
    carry = np.zeros(4, dtype=np.int64)
    chunk = samples if callback is None else max(1, samples // 100)
    indptr, indices = P.indptr.astype(np.int64), P.indices.astype(np.int64)
    rewards, terminal = np.asarray(model.rewards, dtype=np.float64), np.asarray(model.terminal)
    done = 0
    for first in range(0, samples, chunk):
        count = min(chunk, samples - first)
        m, episodes = _run(indptr, indices, cum, logP, logx, rewards, terminal, u, restart_states, loop_start,
                           samples, kind, alpha0, cf, sampling == "greedy", ms, T, state, eval_every, V, finite_idx,
                           norm, eval_start, start_norm, visits, err_max, err_start, at, first, count, carry)
        done = first + count
        if notify(done, samples) and done < samples:  # stopped: measure where the run ends
            if at[m - 1] != done:
                err_max[m], err_start[m] = _errors(u, T, V, finite_idx, norm, eval_start, start_norm)
                at[m] = done
                m += 1
            break
    seconds = time.perf_counter() - t0
    params = {
        "samples": samples, "alpha": alpha if isinstance(alpha, str) else alpha0, "c": cf if kind else None,
        "sampling": sampling, "seed": recorded, "start": start, "restart": restart, "eval_every": eval_every,
        "z0": z0f, "max_steps": max_steps,
    }
    for arr in (u, visits):
        arr.setflags(write=False)
    return ZLearningResult(u, done, int(episodes), visits, at[:m].copy(), err_max[:m].copy(),
                           err_start[:m].copy(), seconds, params, T)
