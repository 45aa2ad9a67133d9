"""What the two Taxi learners (MAXQ-Q and the flat baseline) share: their per-episode log and
the start states and generator they draw from the same ``rng``."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..domains.taxi import Taxi
from ._rng import new_state


@dataclass(frozen=True, eq=False)
class EpisodeLog:
    """Per-episode records shared by the Taxi learners' results (see their docstrings)."""

    returns: np.ndarray = field(repr=False)
    steps: np.ndarray = field(repr=False)
    starts: np.ndarray = field(repr=False)
    seconds: float
    params: dict = field(repr=False)

    @property
    def cumulative_steps(self) -> np.ndarray:
        """Primitive steps taken by the end of each episode."""
        return np.cumsum(self.steps)


def taxi_episodes(taxi: Taxi, gen: np.random.Generator,
                  episodes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What both Taxi learners start from for the same generator: the start state of every
    episode (uniform over :meth:`Taxi.initial_states`), the compiled loop's generator state,
    and the per-episode return and step buffers."""
    init = taxi.initial_states()
    starts = init[gen.integers(init.size, size=episodes)].astype(np.int64)
    return starts, new_state(gen), np.zeros(episodes), np.zeros(episodes, dtype=np.int64)
