"""The flat baseline of the essay's Figure 2.4: epsilon-greedy Q-learning on Taxi, compiled.

One table over the 500 x 6 state-action pairs and no hierarchy, with the same update as
:func:`lmdp.learning.qlearning.q_learning` and the same start states and exploration as
:func:`lmdp.learning.maxq.maxq_q_learning` for the same ``rng``; :func:`flat_greedy_returns`
runs the greedy policy of what it learned.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numba import njit

from .._kernels import row_cumsum
from ..domains.taxi import Taxi
from .._validate import RngLike
from ._env import epsilon_greedy_params, learner_rng
from ._episodes import EpisodeLog, taxi_episodes
from .qlearning import episode

__all__ = ["FlatQResult", "flat_greedy_returns", "flat_q_learning"]


@njit(cache=True)
def _flat_run(indptr, indices, cum, rdata, terminal, Q, starts, max_steps, alpha, gamma, eps0, eps_decay, eps_min,
              rng, returns, steps):
    eps = eps0
    for ep in range(starts.size):
        returns[ep], steps[ep] = episode(indptr, indices, cum, rdata, terminal, Q, starts[ep], max_steps, alpha,
                                         gamma, eps, rng)
        eps = max(eps_min, eps * eps_decay)


@dataclass(frozen=True, eq=False)
class FlatQResult(EpisodeLog):
    """What :func:`flat_q_learning` learned and how.

    Attributes
    ----------
    Q : ndarray, shape (500, 6)
    returns, steps, starts : ndarray, shape (episodes,)
        As in :class:`lmdp.learning.maxq.MaxQResult`.
    seconds : float
    params : dict
    """

    Q: np.ndarray = field(repr=False, kw_only=True)


def flat_q_learning(taxi: Taxi, *, episodes: int = 1000, alpha: float = 0.25, discount: float = 1.0,
                    epsilon: float = 1.0, epsilon_decay: float = 0.99, epsilon_min: float = 0.01,
                    max_steps: int = 1000, rng: RngLike = None, seed: RngLike = None) -> FlatQResult:
    """Flat epsilon-greedy Q-learning (2.3.7) on ``taxi.to_mdp()`` from a random start per episode.

    The baseline of Figure 2.4: the same update as :func:`lmdp.learning.qlearning.q_learning`
    (:func:`~lmdp.learning.qlearning.q_update`), the same start states and exploration
    schedule as :func:`lmdp.learning.maxq.maxq_q_learning` for the same arguments, but one table over the
    500 x 6 state-action pairs and no hierarchy.

    Parameters
    ----------
    taxi : Taxi
        The domain.
    episodes, alpha, discount, epsilon, epsilon_decay, epsilon_min, max_steps, rng
        As in :func:`lmdp.learning.maxq.maxq_q_learning` (epsilon-greedy over the six actions).
    seed : int, numpy.random.Generator or None
        Deprecated name of ``rng``.

    Returns
    -------
    FlatQResult

    Examples
    --------
    >>> from lmdp.domains.taxi import Taxi
    >>> res = flat_q_learning(Taxi(), episodes=200, rng=0)
    >>> res.Q.shape, res.starts.shape
    ((500, 6), (200,))
    """
    if not isinstance(taxi, Taxi):
        raise TypeError(f"expected a Taxi, got {type(taxi).__name__}")
    gen, recorded = learner_rng(rng, seed, where="flat_q_learning")
    params = epsilon_greedy_params(episodes, alpha, discount, epsilon, epsilon_decay, epsilon_min, max_steps, recorded)
    mdp = taxi.to_mdp(discount=params["discount"])
    starts, state, returns, steps = taxi_episodes(taxi, gen, params["episodes"])
    st = mdp.P_stack
    cum = row_cumsum(st.indptr, st.data)
    Q = np.zeros((mdp.n_states, mdp.n_actions))
    _flat_run(st.indptr, st.indices, cum, mdp.R_stack, mdp.terminal, Q, starts[:0], 1, 0.5, 1.0, 0.0, 1.0, 0.0,
              state.copy(), returns[:0], steps[:0])  # compile outside the timing
    t0 = time.perf_counter()
    _flat_run(st.indptr, st.indices, cum, mdp.R_stack, mdp.terminal, Q, starts, params["max_steps"], params["alpha"],
              params["discount"], params["epsilon"], params["epsilon_decay"], params["epsilon_min"], state, returns,
              steps)
    seconds = time.perf_counter() - t0
    for arr in (Q, returns, steps, starts):
        arr.setflags(write=False)
    return FlatQResult(returns, steps, starts, seconds, params, Q=Q)


def flat_greedy_returns(result: FlatQResult | np.ndarray, taxi: Taxi, states: Sequence[int] | np.ndarray | None = None, *,
                        max_steps: int = 200) -> np.ndarray:
    """Undiscounted return of the greedy policy ``argmax_a Q(s, a)`` (first on ties) from start states.

    Taxi is deterministic, so each start has one return.

    Parameters
    ----------
    result : FlatQResult or ndarray, shape (500, 6)
        What :func:`flat_q_learning` learned, or a ``Q`` table.
    taxi : Taxi
        The domain.
    states : array_like of int, optional
        Start states, default :meth:`Taxi.initial_states`.
    max_steps : int, optional
        Cut-off for a policy that loops (its return so far is reported). Default 200.

    Returns
    -------
    ndarray, shape (n,)

    Examples
    --------
    >>> from lmdp.domains.taxi import Taxi
    >>> import numpy as np
    >>> taxi = Taxi()
    >>> float(flat_greedy_returns(np.zeros((500, 6)), taxi, [taxi.encode(0, 0, 0, 1)], max_steps=3)[0])
    -3.0
    """
    Q = np.asarray(result.Q if isinstance(result, FlatQResult) else result, dtype=np.float64)
    if Q.shape != (taxi.n_states, taxi.next_states.shape[1]):
        raise ValueError(f"Q must have shape ({taxi.n_states}, {taxi.next_states.shape[1]}), got {Q.shape}")
    starts = taxi.initial_states() if states is None else np.asarray(states, dtype=np.int64).ravel()
    out = np.empty(starts.size)
    for n, s in enumerate(starts):
        total, s = 0.0, int(s)
        for _ in range(int(max_steps)):
            if taxi.terminal[s]:
                break
            a = int(np.argmax(Q[s]))
            total += float(taxi.rewards[s, a])
            s = int(taxi.next_states[s, a])
        out[n] = total
    return out
