"""The essay's Figure 2.4: MAXQ-Q against flat Q-learning on Taxi, in primitive time steps.

For each seed both learners (:func:`lmdp.learning.maxq.maxq_q_learning` and
:func:`lmdp.learning.flatq.flat_q_learning`) run the same episodes from the same start
states; :func:`throughput_curves` averages their moving-average returns on a common grid of
primitive steps, and :func:`lmdp.plot.plot_throughput` draws them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .._validate import check_count, check_number
from ..domains.taxi import Taxi
from ..learning.flatq import flat_q_learning
from ..learning.maxq import maxq_q_learning
from ..planning import value_iteration

__all__ = ["ThroughputCurves", "throughput_curves"]


@dataclass(frozen=True, eq=False)
class ThroughputCurves:
    """Throughput against primitive time steps, averaged over seeds (essay Figure 2.4).

    Attributes
    ----------
    steps : ndarray of int, shape (G,)
        The common grid of primitive time steps (x-axis).
    maxq, flat : ndarray, shape (G,)
        Mean over seeds of the moving average (over ``window`` episodes) of the episode
        return, read at the episode in progress at each grid step (y-axis).
    maxq_runs, flat_runs : ndarray, shape (n_seeds, G)
        The same per seed.
    optimal : float
        Mean optimal return over the start states (value iteration), the level both curves
        approach.
    seconds : dict
        Learning time of each method summed over the seeds.
    params : dict
        episodes, seeds, window, n_points and the learning parameters.
    """

    steps: np.ndarray = field(repr=False)
    maxq: np.ndarray = field(repr=False)
    flat: np.ndarray = field(repr=False)
    maxq_runs: np.ndarray = field(repr=False)
    flat_runs: np.ndarray = field(repr=False)
    optimal: float
    seconds: dict
    params: dict = field(repr=False)

    def area(self, upto: int | None = None) -> dict:
        """Mean height of each curve over the grid steps ``<= upto`` (all by default).

        Parameters
        ----------
        upto : int, optional
            The last primitive step counted.

        Returns
        -------
        dict
            ``{"maxq": float, "flat": float}``.
        """
        m = np.ones(self.steps.size, bool) if upto is None else self.steps <= upto
        return {"maxq": float(self.maxq[m].mean()), "flat": float(self.flat[m].mean())}

    def steps_to_reach(self, level: float) -> dict:
        """First grid step from which each curve stays ``>= level`` (None if never).

        Parameters
        ----------
        level : float
            A mean return.

        Returns
        -------
        dict
            ``{"maxq": int or None, "flat": int or None}``.
        """
        out = {}
        for name, y in (("maxq", self.maxq), ("flat", self.flat)):
            below = np.flatnonzero(y < level)
            if below.size == 0:
                out[name] = int(self.steps[0])
            elif below[-1] == y.size - 1:
                out[name] = None
            else:
                out[name] = int(self.steps[below[-1] + 1])
        return out


def _moving_average(x: np.ndarray, window: int) -> np.ndarray:
    c = np.concatenate([[0.0], np.cumsum(x)])
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def _on_grid(returns: np.ndarray, steps: np.ndarray, grid: np.ndarray, window: int) -> np.ndarray:
    ends = np.cumsum(steps)
    ep = np.minimum(np.searchsorted(ends, grid, side="left"), ends.size - 1)
    return _moving_average(np.asarray(returns, dtype=np.float64), window)[ep]


def throughput_curves(
    taxi: Taxi,
    *,
    episodes: int = 1000,
    seeds: Sequence[int] | int = (0, 1, 2, 3, 4),
    window: int = 20,
    n_points: int = 200,
    alpha: float = 0.25,
    discount: float = 1.0,
    epsilon: float = 1.0,
    epsilon_decay: float = 0.99,
    epsilon_min: float = 0.01,
    max_steps: int = 1000,
    abstraction: bool = True,
) -> ThroughputCurves:
    """The data of the essay's Figure 2.4: MAXQ-Q against flat Q-learning in primitive steps.

    For each seed both methods run ``episodes`` episodes with the same parameters and the
    same start states (:func:`~lmdp.learning.maxq.maxq_q_learning`,
    :func:`~lmdp.learning.flatq.flat_q_learning`, both with ``rng=seed``).

    Parameters
    ----------
    taxi : Taxi
        The domain.
    episodes : int
        Episodes of each run.
    seeds : sequence of int, or int
        The seeds, one pair of runs each (an int ``n`` means ``range(n)``).
    window : int
        Episodes of the trailing moving average of the returns.
    n_points : int
        Size of the step grid: ``n_points`` equal steps up to the smallest total number of
        primitive steps of all runs (so every curve is defined on the whole grid).
    alpha, discount, epsilon, epsilon_decay, epsilon_min, max_steps, abstraction
        As in :func:`~lmdp.learning.maxq.maxq_q_learning`.

    Returns
    -------
    ThroughputCurves

    Examples
    --------
    >>> from lmdp.domains.taxi import Taxi
    >>> cur = throughput_curves(Taxi(), episodes=300, seeds=2)
    >>> a = cur.area(upto=int(cur.steps[len(cur.steps) // 4]))
    >>> bool(a["maxq"] > a["flat"])
    True
    """
    seeds = list(range(seeds)) if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool) else list(seeds)
    if not seeds:
        raise ValueError("seeds must not be empty")
    window = check_count("window", window, 1)
    n_points = check_count("n_points", n_points, 2)
    kw = dict(episodes=episodes, alpha=alpha, discount=discount, epsilon=epsilon, epsilon_decay=epsilon_decay,
              epsilon_min=epsilon_min, max_steps=max_steps)
    runs = {"maxq": [], "flat": []}
    seconds = {"maxq": 0.0, "flat": 0.0}
    for seed in seeds:
        m = maxq_q_learning(taxi, abstraction=abstraction, rng=seed, **kw)
        f = flat_q_learning(taxi, rng=seed, **kw)
        runs["maxq"].append(m)
        runs["flat"].append(f)
        seconds["maxq"] += m.seconds
        seconds["flat"] += f.seconds
    total = min(int(r.steps.sum()) for rs in runs.values() for r in rs)
    grid = np.unique(np.linspace(0, total, n_points + 1)[1:].round().astype(np.int64))
    curves = {name: np.stack([_on_grid(r.returns, r.steps, grid, window) for r in rs]) for name, rs in runs.items()}
    V = value_iteration(taxi.to_mdp(discount=check_number("discount", discount, 0.0, 1.0, lo_open=True))).V
    optimal = float(V[taxi.initial_states()].mean())
    params = {**runs["maxq"][0].params, "seeds": seeds, "window": window, "n_points": n_points}
    params.pop("seed")
    out = [grid, curves["maxq"].mean(axis=0), curves["flat"].mean(axis=0), curves["maxq"], curves["flat"]]
    for arr in out:
        arr.setflags(write=False)
    return ThroughputCurves(*out, optimal, seconds, params)
