"""Epsilon-greedy tabular Q-learning (essay 2.3.7 and chapter 5), compiled.

:func:`q_update` is the pure update rule; :func:`q_learning` runs it in a numba loop over
episodes, with an explicit random generator so that the same seed gives the same curves.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np
from numba import njit

from .._callbacks import Callback, notifier
from .._kernels import row_cumsum
from .._validate import RngLike
from ..mdp import MDP
from ._env import as_mdp, epsilon_greedy_params, greedy_path, learner_rng, path_return, sample_row
from ._rng import new_state, uniform

if TYPE_CHECKING:
    from ..domains.gridworld import GridWorld

__all__ = ["QLearningResult", "q_learning", "q_learning_returns", "q_update"]


@njit(cache=True)
def q_update(q_sa: float, reward: float, q_next_max: float, alpha: float, gamma: float) -> float:
    """One Q-learning step (2.3.7): ``Q(s, a) + alpha (r + gamma max_a' Q(s', a') - Q(s, a))``.

    Parameters
    ----------
    q_sa : float
        Current ``Q(s, a)``.
    reward : float
        Reward of the transition.
    q_next_max : float
        ``max_a' Q(s', a')`` (0 when ``s'`` is terminal).
    alpha, gamma : float
        Learning rate and discount.

    Returns
    -------
    float
        The updated ``Q(s, a)``.

    References
    ----------
    .. [1] C. Watkins and P. Dayan, "Q-learning", Machine Learning 8 (1992).
    """
    return q_sa + alpha * (reward + gamma * q_next_max - q_sa)


@njit(cache=True)
def _argmax_row(Q, s):
    A = Q.shape[1]
    best = 0
    for a in range(1, A):
        if Q[s, a] > Q[s, best]:
            best = a
    return best


@njit(cache=True)
def episode(indptr: np.ndarray, indices: np.ndarray, cum: np.ndarray, rdata: np.ndarray, terminal: np.ndarray,
            Q: np.ndarray, s: int, max_steps: int, alpha: float, gamma: float, eps: float,
            rng: np.ndarray) -> tuple[float, int]:
    """One epsilon-greedy Q-learning episode from ``s`` on a stacked MDP, updating ``Q`` in place (compiled).

    Shared by :func:`q_learning` and the flat baseline (:mod:`lmdp.learning.flatq`).

    Parameters
    ----------
    indptr, indices, cum, rdata : ndarray
        The MDP's stacked transitions (``P_stack``: row ``s * A + a``), their cumulative
        probabilities per row and their rewards (``R_stack``).
    terminal : ndarray of bool
        Terminal states: the episode ends on entering one.
    Q : ndarray, shape (S, A)
        The table, updated in place.
    s : int
        The start state.
    max_steps : int
        Most transitions.
    alpha, gamma, eps : float
        Learning rate, discount, exploration rate.
    rng : ndarray of uint64, shape (4,)
        The xoshiro256** state (:mod:`lmdp.learning._rng`), advanced in place.

    Returns
    -------
    (float, int)
        The total reward and the number of transitions.
    """
    A = Q.shape[1]
    total = 0.0
    k = 0
    while k < max_steps and not terminal[s]:
        if uniform(rng) < eps:
            a = int(uniform(rng) * A)
        else:
            a = _argmax_row(Q, s)
        t = sample_row(indptr, cum, s * A + a, uniform(rng))
        s2 = indices[t]
        r = rdata[t]
        nxt = 0.0
        if not terminal[s2]:
            nxt = Q[s2, _argmax_row(Q, s2)]
        Q[s, a] = q_update(Q[s, a], r, nxt, alpha, gamma)
        total += r
        s = s2
        k += 1
    return total, k


@njit(cache=True)
def _run(indptr, indices, cum, rdata, terminal, Q, start, first, episodes, max_steps, alpha, gamma,
         track, eps_decay, eps_min, rng, returns, steps, path_buf):
    """Episodes ``first .. first + episodes - 1``; ``track`` carries what a later call continues
    from: ``[epsilon, last path change, last value change, previous path length, previous value]``."""
    S, A = Q.shape
    eps = track[0]
    last_change = int(track[1])
    last_value_change = int(track[2])
    prev_len = int(track[3])
    prev_value = track[4]
    for ep in range(first, first + episodes):
        total, k = episode(indptr, indices, cum, rdata, terminal, Q, start, max_steps, alpha, gamma, eps, rng)
        returns[ep] = total
        steps[ep] = k
        eps = max(eps_min, eps * eps_decay)
        # has the greedy path from the start changed in this episode?
        n = greedy_path(indptr, indices, cum, terminal, Q, start, path_buf[ep % 2])
        other = path_buf[(ep + 1) % 2]
        same = n == prev_len
        if same:
            for i in range(n):
                if path_buf[ep % 2, i] != other[i]:
                    same = False
                    break
        if not same:
            last_change = ep
        prev_len = n
        value = path_return(indptr, indices, cum, rdata, path_buf[ep % 2], n, A, Q)
        if value != prev_value:
            last_value_change = ep
        prev_value = value
    track[0] = eps
    track[1] = last_change
    track[2] = last_value_change
    track[3] = prev_len
    track[4] = prev_value


@dataclass(frozen=True, eq=False)
class QLearningResult:
    """What :func:`q_learning` learned and how.

    Attributes
    ----------
    Q : ndarray, shape (S, A)
        The learned action values.
    returns : ndarray, shape (episodes,)
        Sum of rewards of each episode (undiscounted).
    steps : ndarray of int, shape (episodes,)
        Transitions of each episode.
    stable_episode : int
        Episodes after which the greedy path from the start no longer changed, state by state
        (with ties between equally short paths this can be late).
    value_stable_episode : int
        Episodes after which the return of that greedy path no longer changed (the essay saw
        convergence after about 300 episodes on its map).
    greedy_path : ndarray of int
        States visited by the greedy policy from the start (most likely successor each step).
    reached_terminal : bool
        Whether that path ends in a terminal state.
    seconds : float
    params : dict
        The parameters used (episodes, alpha, discount, epsilon schedule, max_steps, seed: the
        ``rng`` given, an int seed or None, else its repr).
    """

    Q: np.ndarray = field(repr=False)
    returns: np.ndarray = field(repr=False)
    steps: np.ndarray = field(repr=False)
    stable_episode: int
    value_stable_episode: int
    greedy_path: np.ndarray = field(repr=False)
    reached_terminal: bool
    seconds: float
    params: dict = field(repr=False)

    @property
    def V(self) -> np.ndarray:
        """Greedy values ``max_a Q[s, a]``."""
        return self.Q.max(axis=1)

    @property
    def policy(self) -> np.ndarray:
        """Greedy actions ``argmax_a Q[s, a]`` (first on ties)."""
        return self.Q.argmax(axis=1)


def q_learning(
    env: MDP | GridWorld,
    *,
    episodes: int = 2500,
    alpha: float = 0.1,
    discount: float | None = None,
    epsilon: float = 1.0,
    epsilon_decay: float = 0.99,
    epsilon_min: float = 0.01,
    max_steps: int = 1000,
    start: int | None = None,
    rng: RngLike = None,
    Q0: np.ndarray | None = None,
    callback: Callback | None = None,
    seed: RngLike = None,
) -> QLearningResult:
    """Epsilon-greedy tabular Q-learning (2.3.7) with a per-episode decaying epsilon.

    Parameters
    ----------
    env : MDP or GridWorld
        A grid world is converted with ``to_mdp()`` and starts at its ``X``.
    episodes : int
        Number of episodes (the essay: 2,500).
    alpha : float
        Learning rate in (0, 1].
    discount : float, optional
        Discount of the update; default the MDP's own.
    epsilon, epsilon_decay, epsilon_min : float
        Exploration: ``epsilon`` starts at 1 (all exploration, as in chapter 5) and is
        multiplied by ``epsilon_decay`` after each episode, down to ``epsilon_min``.
    max_steps : int
        Most transitions per episode.
    start : int, optional
        Start state (required for an MDP; a grid world's ``X`` by default).
    rng : int, numpy.random.Generator or None
        Randomness (SPEC 7): same seed, same run.
    Q0 : array_like, optional
        Initial table (default zeros, as in chapter 5).
    callback : callable, optional
        ``callback(progress)`` with an :class:`lmdp.Progress` (stage ``"q_learning"``, ``done``
        episodes of ``total``) every 1% of the episodes, for progress bars; the run is the same
        with or without it. Returning True stops the run there: ``returns`` and ``steps`` then
        hold the episodes done. The older ``callback(done, total)`` still works
        (DeprecationWarning).
    seed : int, numpy.random.Generator or None
        Deprecated name of ``rng``.

    Returns
    -------
    QLearningResult

    Examples
    --------
    >>> import lmdp
    >>> res = lmdp.q_learning(lmdp.GridWorld.named("paper"), rng=0)
    >>> res.reached_terminal, res.returns.shape
    (True, (2500,))
    """
    gen, recorded = learner_rng(rng, seed, where="q_learning")
    notify = notifier(callback, "q_learning")
    mdp, start = as_mdp(env, start)
    params = epsilon_greedy_params(episodes, alpha, mdp.discount if discount is None else discount, epsilon,
                                   epsilon_decay, epsilon_min, max_steps, recorded)
    S, A = mdp.n_states, mdp.n_actions
    Q = np.zeros((S, A)) if Q0 is None else np.array(Q0, dtype=np.float64)
    if Q.shape != (S, A):
        raise ValueError(f"Q0 must have shape ({S}, {A}), got {Q.shape}")
    if not np.all(np.isfinite(Q)):
        raise ValueError("Q0 must be finite")
    st = mdp.P_stack
    cum = row_cumsum(st.indptr, st.data)
    returns = np.zeros(params["episodes"])
    steps = np.zeros(params["episodes"], dtype=np.int64)
    path_buf = np.zeros((2, S + 1), dtype=np.int64)
    t0 = time.perf_counter()
    total = params["episodes"]
    track = np.array([params["epsilon"], 0.0, 0.0, -1.0, np.nan])
    state = new_state(gen)
    chunk = total if callback is None else max(1, total // 100)
    done = 0
    for first in range(0, total, chunk):
        count = min(chunk, total - first)
        _run(st.indptr, st.indices, cum, mdp.R_stack, mdp.terminal, Q, start, first, count, params["max_steps"],
             params["alpha"], params["discount"], track, params["epsilon_decay"], params["epsilon_min"], state,
             returns, steps, path_buf)
        done = first + count
        if notify(done, total):
            break
    returns, steps = returns[:done], steps[:done]
    last, last_value = int(track[1]), int(track[2])
    seconds = time.perf_counter() - t0
    buf = np.zeros(S + 1, dtype=np.int64)
    n = greedy_path(st.indptr, st.indices, cum, mdp.terminal, Q, start, buf)
    path = buf[:n].copy()
    return QLearningResult(Q, returns, steps, int(last) + 1, int(last_value) + 1, path, bool(mdp.terminal[path[-1]]),
                           seconds, params)


def q_learning_returns(env: MDP | GridWorld, *, alphas: Sequence[float] = (0.1, 0.5), seeds: Sequence[int] | int = 5,
                       episodes: int = 1000, start: int | None = None, **kwargs: float) -> dict[float, np.ndarray]:
    """Per-episode returns of :func:`q_learning` for several learning rates, one run per seed.

    The data of a learning-rate figure (``lmdp plot learning``; essay Figure 5.2 for one rate).

    Parameters
    ----------
    env : MDP or GridWorld
        As in :func:`q_learning`.
    alphas : sequence of float
        Learning rates. Default 0.1 and 0.5.
    seeds : sequence of int, or int
        The ``rng`` of each run (an int ``k`` means ``range(k)``). Default 5 seeds.
    episodes : int
        Episodes per run.
    start : int, optional
        As in :func:`q_learning`.
    **kwargs
        Other keywords of :func:`q_learning` (``epsilon``, ``max_steps``, ...).

    Returns
    -------
    dict of float to ndarray
        ``{alpha: returns}``, ``returns`` of shape ``(len(seeds), episodes)``.

    Examples
    --------
    >>> import lmdp
    >>> curves = q_learning_returns(lmdp.GridWorld.named("tiny"), alphas=[0.1], seeds=[0, 1], episodes=20)
    >>> curves[0.1].shape
    (2, 20)
    """
    seeds = list(range(seeds)) if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool) else list(seeds)
    if not seeds:
        raise ValueError("seeds must not be empty")
    return {float(a): np.stack([q_learning(env, episodes=episodes, alpha=a, start=start, rng=s, **kwargs).returns
                                for s in seeds]) for a in alphas}
