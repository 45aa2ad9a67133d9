"""The chapter-5 grid world as a gymnasium environment with the MDP actions of :data:`~lmdp.domains.gridworld.ACTIONS`.

The dynamics and rewards are those of :meth:`lmdp.GridWorld.to_mdp`; this module only adds
the gymnasium interface (seeding, spaces, rendering, the toy-text ``P`` table).
"""

from __future__ import annotations

from functools import cached_property
from os import PathLike
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import InvalidAction, ResetNeeded

from .._kernels import draw_entry, row_cumsum
from ..domains.gridworld import ACTIONS, GridWorld
from ..mdp import MDP
from ._common import (
    GridFrames,
    check_cell_size,
    check_render_mode,
    reset_state,
    resolve_state,
    warn_no_render_mode,
)

__all__ = ["GridWorldEnv", "InvalidActionError"]


class InvalidActionError(InvalidAction, ValueError):
    """An action outside the action space: a :class:`gymnasium.error.InvalidAction` that is also a ValueError."""


class _GridWalk(GridFrames):
    """What the grid environments share (:class:`GridWorldEnv`, :class:`~lmdp.envs.dynamic.DynamicGridWorldEnv`):
    the walk on the stacked transitions of ``self.mdp`` (one row per state and action) and the
    frames of ``self.grid`` (``_env_id``: the id the no-render-mode warning names)."""

    _env_id = "lmdp/GridWorld-v0"

    def _load(self, mdp: MDP) -> None:
        """Sample ``mdp``'s transitions from now on."""
        st = mdp.P_stack
        self._indptr, self._indices, self._prob = st.indptr, st.indices, st.data
        self._cum = row_cumsum(st.indptr, st.data)
        self._reward = mdp.R_stack
        self._terminal = mdp.terminal

    def _walk(self, action) -> tuple[int, float, float]:
        """Take ``action`` (checked) from ``self._state``: ``(next state, reward, probability)`` of the transition drawn."""
        if self._state is None:
            raise ResetNeeded("call reset() before step()")
        a = _discrete_action(action, self.action_space.n)
        row = self._state * self.action_space.n + a
        t = int(draw_entry(self._indptr, self._cum, row, self.np_random.random()))
        s = int(self._indices[t])
        self._state = s
        self.last_action = a
        return s, float(self._reward[t]), float(self._prob[t])

    def render(self) -> str | np.ndarray | None:
        """The current frame: map text (``ansi``, the agent as ``@``) or an ``(H, W, 3)`` uint8 image (``rgb_array``).

        Returns None, with a gymnasium warning, when the environment has no render mode.
        """
        if self.render_mode is None:
            return warn_no_render_mode(self, self._env_id, "rgb_array")
        return self._frame()


class GridWorldEnv(_GridWalk, gym.Env):
    """The grid world of the essay's chapter 5 (Figure 5.1) with the actions up, down, left, right, stay.

    ## Description

    An agent walks on a map of free cells ``.``, obstacles ``#``, holes ``O`` and goals ``$``
    (see :class:`lmdp.GridWorld` for the map format) from the start ``X`` until it enters a
    goal or a hole. The transitions and rewards are exactly those of
    :meth:`lmdp.GridWorld.to_mdp`, so tabular results (value iteration, Q-learning) of the
    library and of this environment agree.

    ## Action Space

    ``Discrete(5)``, in the order of :data:`lmdp.domains.gridworld.ACTIONS`:

    - 0: up
    - 1: down
    - 2: left
    - 3: right
    - 4: stay

    A move into the border or an obstacle leaves the agent where it is. With ``slip > 0`` the
    chosen action is replaced, with probability ``slip``, by one of the five drawn uniformly.

    ## Observation Space

    ``Discrete(n_states)``: the state index of the agent's cell. States are the non-obstacle
    cells numbered in row-major order (:meth:`lmdp.GridWorld.state_of`,
    :meth:`lmdp.GridWorld.cell_of`); ``info["position"]`` gives the ``(row, col)``.

    ## Rewards

    Every action taken in a non-terminal cell earns ``step_reward`` (default -1); entering a
    goal adds ``goal_reward`` (default +10) and entering a hole adds ``hole_penalty``
    (default -1000: the LMDP's ``-inf`` has no finite counterpart, see
    :meth:`lmdp.GridWorld.to_mdp`).

    ## Starting State

    The map's ``X``, or the ``start`` argument. A map without ``X`` and without ``start``
    starts each episode in a non-terminal state drawn uniformly with ``np_random``.
    ``reset(options={"start": s})`` starts one episode elsewhere (a state index or a
    ``(row, col)`` pair).

    ## Episode End

    The episode terminates on entering a goal or a hole. It is truncated by the
    ``TimeLimit`` wrapper that :func:`gymnasium.make` adds: ``max_episode_steps=500`` for
    ``lmdp/GridWorld-v0`` (pass ``max_episode_steps=`` to ``make`` for larger maps). A step
    from a terminal state keeps the agent there with reward 0 and ``terminated=True``
    (terminal states are absorbing, as in the MDP).

    ## Information

    ``info["position"]`` is the agent's ``(row, col)``; ``info["prob"]`` the probability of
    the transition just taken (1 after ``reset``).

    ## Arguments

    Parameters
    ----------
    map : str, os.PathLike or GridWorld, optional
        A built-in map name (``"paper"``, ``"tiny"``, ... see :meth:`lmdp.GridWorld.names`),
        map text, a map file or a :class:`lmdp.GridWorld`. Default ``"paper"``.
    render_mode : {None, "ansi", "rgb_array"}, optional
        ``"ansi"``: :meth:`render` returns the map text with the agent drawn as ``@``;
        ``"rgb_array"``: an ``(H, W, 3)`` uint8 image.
    slip : float, optional
        Probability in ``[0, 1]`` that an action is replaced by a uniformly drawn one.
        Default 0 (deterministic moves).
    hole_penalty : float, optional
        Finite reward added on entering a hole. Default -1000.
    step_reward, goal_reward : float, optional
        Rewards of :class:`lmdp.GridWorld`; None (the default) keeps the map's (-1 and +10,
        or those of a GridWorld passed as ``map``).
    start : int or (int, int), optional
        Start state (index or ``(row, col)``) instead of the map's ``X``.
    cell_size : int, optional
        Pixels per cell of ``rgb_array`` frames; by default at most 32 and small enough for
        the longer side of the image to stay near 512 pixels (at least 1).

    Attributes
    ----------
    grid : GridWorld
        The map.
    mdp : MDP
        ``grid.to_mdp(slip=slip, hole_penalty=hole_penalty)``, whose transitions ``step`` samples.
    P : dict
        The toy-text table ``P[s][a] = [(prob, next_state, reward, terminated), ...]``
        (built on first access).

    Raises
    ------
    ValueError
        For an unknown map, a bad ``slip``, ``hole_penalty``, ``start``, ``cell_size`` or
        ``render_mode``.
    TypeError
        For a ``start`` that is not an integer state or a pair of integers, or a ``cell_size``
        that is not an integer.

    Examples
    --------
    >>> import gymnasium as gym
    >>> import lmdp.envs
    >>> env = gym.make("lmdp/GridWorld-v0", map="tiny", render_mode="ansi")
    >>> obs, info = env.reset(seed=0)
    >>> obs, info["position"]
    (0, (0, 0))
    >>> obs, reward, terminated, truncated, info = env.step(3)  # right
    >>> obs, reward, terminated, info["position"]
    (1, -1.0, False, (0, 1))
    >>> print(env.render(), end="")
    X@.
    .O.
    ..$
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}

    def __init__(
        self,
        map: str | PathLike | GridWorld = "paper",
        *,
        render_mode: str | None = None,
        slip: float = 0.0,
        hole_penalty: float = -1000.0,
        step_reward: float | None = None,
        goal_reward: float | None = None,
        start: int | tuple[int, int] | None = None,
        cell_size: int | None = None,
    ) -> None:
        self.render_mode = check_render_mode(render_mode, self.metadata)
        self.grid: GridWorld = GridWorld.load(map, step_reward=step_reward, goal_reward=goal_reward)
        self.mdp: MDP = self.grid.to_mdp(slip=slip, hole_penalty=hole_penalty)
        self.slip = float(slip)
        self.hole_penalty = float(hole_penalty)
        n = self.grid.n_states
        self.observation_space = spaces.Discrete(n)
        self.action_space = spaces.Discrete(len(ACTIONS))
        terminal = self.mdp.terminal
        self._starts = np.flatnonzero(~terminal)
        if self._starts.size == 0:
            raise ValueError("the map has no non-terminal cell to start from")
        if start is not None:
            self._start = resolve_state(start, n, terminal, grid=self.grid)
        else:
            self._start = self.grid.start
        self.cell_size = check_cell_size(cell_size, self.grid.shape)
        self._load(self.mdp)
        self._state: int | None = None
        self.last_action: int | None = None

    # ------------------------------------------------------------------ the tabular model
    @cached_property
    def P(self) -> dict[int, dict[int, list[tuple[float, int, float, bool]]]]:
        """The toy-text transition table ``P[s][a] = [(prob, next_state, reward, terminated)]``.

        The format of gymnasium's FrozenLake, Taxi and CliffWalking, built from :attr:`mdp`
        on first access. Terminal states are absorbing: ``[(1.0, s, 0.0, True)]``.
        """
        A = len(ACTIONS)
        ptr = self._indptr.tolist()
        nxt = self._indices.tolist()
        prob = self._prob.tolist()
        rew = self._reward.tolist()
        term = self._terminal.tolist()
        table: dict[int, dict[int, list]] = {}
        for s in range(self.grid.n_states):
            row = {}
            for a in range(A):
                k = s * A + a
                row[a] = [(prob[t], nxt[t], rew[t], term[nxt[t]]) for t in range(ptr[k], ptr[k + 1])]
            table[s] = row
        return table

    @property
    def state(self) -> int | None:
        """The agent's state index (None before the first :meth:`reset`)."""
        return self._state

    # ------------------------------------------------------------------ the gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[int, dict[str, Any]]:
        """Start an episode.

        Parameters
        ----------
        seed : int, optional
            Seeds ``self.np_random`` (gymnasium convention).
        options : dict, optional
            ``{"start": s}``: start this episode in state ``s`` (index or ``(row, col)``).

        Returns
        -------
        observation : int
        info : dict
        """
        super().reset(seed=seed)
        s = reset_state(self, options, self.grid.n_states)
        self._state = s
        self.last_action = None
        return s, self._info(s, 1.0)

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        """Take one of the five actions.

        Parameters
        ----------
        action : int
            Index into :data:`~lmdp.domains.gridworld.ACTIONS`.

        Returns
        -------
        observation : int
        reward : float
        terminated : bool
        truncated : bool
            Always False (time limits come from the ``TimeLimit`` wrapper).
        info : dict

        Raises
        ------
        gymnasium.error.ResetNeeded
            Before the first :meth:`reset`.
        InvalidActionError
            For an action that is not an integer in ``[0, 5)`` (a
            :class:`gymnasium.error.InvalidAction` and a ValueError).
        """
        s, reward, prob = self._walk(action)
        return s, reward, bool(self._terminal[s]), False, self._info(s, prob)

    def _info(self, s: int, prob: float) -> dict:
        return {"position": self.grid.cell_of(s), "prob": prob}


def _discrete_action(action, n: int) -> int:
    """``action`` as an int in ``[0, n)``, else InvalidActionError."""
    if isinstance(action, np.ndarray) and action.shape == ():
        action = action[()]
    if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
        raise InvalidActionError(f"action must be an integer in [0, {n}), got {action!r}")
    if not 0 <= action < n:
        raise InvalidActionError(f"action {int(action)} is out of range [0, {n}) (actions: {', '.join(ACTIONS)})")
    return int(action)
