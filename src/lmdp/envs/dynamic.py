"""A grid world that changes while the agent walks it: walls appear, corridors close, goals move.

The environment of the essay's closing chapter ("dynamic environments when the number of states
... are not fixed"): the map changes on a schedule (the map file's ``@ STEP: ROW,COL -> CHAR``
section, or the ``schedule`` argument) or when ``env.unwrapped.apply(change)`` is called. The
dynamics between changes are those of :class:`lmdp.envs.GridWorldEnv`.
"""

from __future__ import annotations

import operator
from os import PathLike
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..domains._timeline import Timeline
from ..domains.gridworld import ACTIONS, GridWorld
from ..domains.maps import GOAL, HOLE, OBSTACLE, GridChange, Map
from ._common import check_cell_size, check_render_mode, start_option
from .gridworld import _GridWalk

__all__ = ["CLOCKS", "DynamicGridWorldEnv"]

#: How the schedule's steps are counted: from each ``reset``, or over the environment's life.
CLOCKS = ("episode", "total")


class DynamicGridWorldEnv(_GridWalk, gym.Env):
    """The chapter-5 grid world whose map changes during the run (the essay's chapter 6).

    ## Description

    The grid world of :class:`lmdp.envs.GridWorldEnv` (actions up, down, left, right, stay;
    the transitions and rewards of :meth:`lmdp.GridWorld.to_mdp`) on a map that changes: a
    scheduled change ``@ t: ...`` of the map (see :mod:`lmdp.domains.maps`) is made after
    the agent's ``t``-th step, and :meth:`apply` makes one at once. The default map,
    ``detour``, is Tolman's detour: the short corridor to the goal closes after step 5.

    ## Action Space

    ``Discrete(5)``, in the order of :data:`lmdp.domains.gridworld.ACTIONS`: up, down,
    left, right, stay.

    ## Observation Space

    ``Discrete(height * width)``: the agent's **cell index** ``row * width + col``, not a
    state index, so that the space stays fixed while cells turn into walls and back (the
    state numbering of a grid world changes with every wall; see
    :meth:`lmdp.GridWorld.state_map`). Obstacle cells are never observed.

    ## Rewards

    As :class:`lmdp.envs.GridWorldEnv`: ``step_reward`` (default -1) for every action in
    a non-terminal cell, plus ``goal_reward`` (+10) on entering a goal and ``hole_penalty``
    (-1000) on entering a hole, on the map as it is when the step is taken.

    ## Starting State

    The map's ``X`` (its position after the changes made so far that outlive an episode),
    or the ``start`` argument (a cell index or ``(row, col)``). Without either, a
    non-terminal cell drawn uniformly with ``np_random``. ``reset(options={"start": s})``
    starts one episode elsewhere.

    ## Episode End

    The episode terminates on entering a goal or a hole; ``gymnasium.make`` adds a
    ``TimeLimit`` of 500 steps for ``lmdp/DynamicGridWorld-v0``. A step from a terminal
    cell keeps the agent there with reward 0 and ``terminated=True``.

    ## Changes

    With ``clock="episode"`` (the default) every episode starts on the map as it was before
    its schedule (with the changes of :meth:`apply`) and replays the schedule, counting the
    episode's steps: the same world each episode, as in Tolman's experiment. With
    ``clock="total"`` the steps are counted over the environment's life (across resets,
    from its construction) and a change, once made, stays. A part of a change that would
    make the agent's own cell a wall, a hole or a goal waits until the agent has left that
    cell. :meth:`apply` changes the map now and for every later episode. With
    ``clock="total"`` two episodes from the same seed can differ (the world does not start
    over), by design.

    ## Information

    ``info["position"]``: the agent's ``(row, col)``; ``info["prob"]``: the probability of
    the transition taken (1 after ``reset``); ``info["step"]``: the steps of this episode (the
    schedule's clock is :attr:`steps`);
    ``info["changed"]``: whether the map changed after this step (or at this reset);
    ``info["n_states"]``: the number of states of the map as it is now.

    ## Arguments

    Parameters
    ----------
    map : str, os.PathLike, Map or GridWorld, optional
        A built-in map name, map text, a map file, a Map or a GridWorld. Default ``"detour"``.
    schedule : dict or sequence of (int, GridChange), optional
        The changes, ``{step: change}``; default the map's own schedule (``()``: none).
    clock : {"episode", "total"}, optional
        How steps are counted (see Changes). Default ``"episode"``.
    render_mode : {None, "ansi", "rgb_array"}, optional
        As :class:`lmdp.envs.GridWorldEnv`.
    slip : float, optional
        Probability in ``[0, 1]`` that an action is replaced by a uniformly drawn one. Default 0.
    hole_penalty : float, optional
        Finite reward added on entering a hole. Default -1000.
    step_reward, goal_reward : float, optional
        Rewards of :class:`lmdp.GridWorld`; None keeps the map's.
    start : int or (int, int), optional
        Start cell (a cell index or ``(row, col)``) instead of the map's ``X``.
    cell_size : int, optional
        Pixels per cell of ``rgb_array`` frames.

    Attributes
    ----------
    grid : GridWorld
        The map as it is now.
    mdp : MDP
        ``grid.to_mdp(slip=slip, hole_penalty=hole_penalty)`` of the map as it is now.

    Raises
    ------
    ValueError
        For an unknown map, a bad ``schedule``, ``clock``, ``slip``, ``start``, ``cell_size``
        or ``render_mode``.
    TypeError
        For a ``start`` that is not a cell index or a pair of integers.

    Examples
    --------
    >>> import gymnasium as gym
    >>> import lmdp.envs
    >>> env = gym.make("lmdp/DynamicGridWorld-v0", render_mode="ansi")
    >>> obs, info = env.reset(seed=0)
    >>> divmod(obs, env.unwrapped.grid.shape[1]), info["n_states"]
    ((7, 3), 38)
    >>> for _ in range(5):
    ...     obs, reward, terminated, truncated, info = env.step(0)  # up the short corridor
    >>> info["changed"], info["n_states"], info["position"]
    (True, 37, (2, 3))
    >>> print(env.render().split("\\n")[1])
    .########.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}
    _env_id = "lmdp/DynamicGridWorld-v0"

    def __init__(
        self,
        map: str | PathLike | Map | GridWorld = "detour",
        *,
        schedule: dict | Sequence[tuple[int, GridChange]] | None = None,
        clock: str = "episode",
        render_mode: str | None = None,
        slip: float = 0.0,
        hole_penalty: float = -1000.0,
        step_reward: float | None = None,
        goal_reward: float | None = None,
        start: int | tuple[int, int] | None = None,
        cell_size: int | None = None,
    ) -> None:
        self.render_mode = check_render_mode(render_mode, self.metadata)
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
        self.clock = clock
        grid = GridWorld.load(map, step_reward=step_reward, goal_reward=goal_reward)
        if schedule is not None:  # checked against the map as a Map checks its own
            grid = GridWorld(Map(grid.cells, grid.comments, grid.source, schedule=schedule), **grid._params())
        self._schedule = grid.schedule
        self._base = grid.at_step(0)  # the map episodes start from (apply() changes it)
        self.slip = float(slip)
        self.hole_penalty = float(hole_penalty)
        self.cell_size = check_cell_size(cell_size, grid.shape)
        h, w = grid.shape
        self.observation_space = spaces.Discrete(h * w)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._start_cell = None if start is None else self._cell(start, "start")
        self._timeline = Timeline(self._base, self._schedule)
        self._install(self._base)
        if self._start_cell is not None:
            self._check_start(self._start_cell, "start")
        self._clock = 0
        self._episode_steps = 0
        self._state: int | None = None
        self.last_action: int | None = None

    # ------------------------------------------------------------------ the map as it is now
    def _install(self, grid: GridWorld) -> None:
        self.grid = grid
        self.mdp = grid.to_mdp(slip=self.slip, hole_penalty=self.hole_penalty)
        self._load(self.mdp)
        self._cells = grid._cell_index  # the cell of each state
        self.__dict__.pop("_background", None)  # the rgb_array background of the old map

    def _cell(self, spec, name: str) -> tuple[int, int]:
        """``(row, col)`` of a cell index or a ``(row, col)`` pair."""
        h, w = self.grid.shape if hasattr(self, "grid") else self._base.shape
        if isinstance(spec, (tuple, list, np.ndarray)) and np.ndim(spec) == 1:
            if len(spec) != 2:
                raise ValueError(f"{name} must be a cell index or a (row, col) pair, got {spec!r}")
            try:
                if any(isinstance(x, (bool, np.bool_)) for x in spec):
                    raise TypeError
                r, c = (operator.index(x) for x in spec)
            except TypeError:
                raise TypeError(f"{name} must be a cell index or a (row, col) pair of integers, got {spec!r}") from None
        else:
            if isinstance(spec, (bool, np.bool_)) or not isinstance(spec, (int, np.integer)):
                raise TypeError(f"{name} must be a cell index (row * width + col) or a (row, col) pair, got {spec!r}")
            if not 0 <= spec < h * w:
                raise ValueError(f"{name} cell {int(spec)} is out of range [0, {h * w})")
            r, c = divmod(int(spec), w)
        if not (0 <= r < h and 0 <= c < w):
            raise ValueError(f"{name} cell ({r}, {c}) is outside the {h} x {w} grid")
        return r, c

    def _check_start(self, cell: tuple[int, int], name: str) -> int:
        ch = self.grid.cells[cell]
        if ch == OBSTACLE:
            raise ValueError(f"{name} cell {cell} is an obstacle")
        if ch in (HOLE, GOAL):
            raise ValueError(f"{name} cell {cell} is terminal")
        return self.grid.state_of(*cell)

    @property
    def state(self) -> int | None:
        """The agent's state index in :attr:`grid` as it is now (None before the first :meth:`reset`)."""
        return self._state

    @property
    def cell(self) -> tuple[int, int] | None:
        """The agent's ``(row, col)`` (None before the first :meth:`reset`)."""
        return None if self._state is None else self.grid.cell_of(self._state)

    @property
    def steps(self) -> int:
        """The schedule's clock: steps of this episode (``clock="episode"``) or of the environment's life."""
        return self._clock

    @property
    def schedule(self) -> tuple[tuple[int, GridChange], ...]:
        """The scheduled changes, ``(step, change)`` pairs."""
        return self._schedule

    @property
    def pending(self) -> dict[tuple[int, int], str]:
        """Cells whose scheduled change waits for the agent to leave them: ``{(row, col): char}``."""
        return self._timeline.pending

    def apply(self, change: GridChange) -> GridWorld:
        """Change the map now, for the rest of this episode and for every later one.

        Parameters
        ----------
        change : GridChange
            What the cells become.

        Returns
        -------
        GridWorld
            The map as it is now.

        Raises
        ------
        ValueError
            As :meth:`lmdp.GridWorld.apply`, and for a change that makes the agent's own cell
            a wall, a hole or a goal during an episode.
        TypeError
            For a ``change`` that is not a :class:`~lmdp.domains.GridChange`.
        """
        if not isinstance(change, GridChange):
            raise TypeError(f"expected a GridChange, got {type(change).__name__}")
        here = self.cell
        if here is not None and not self._terminal[self._state]:
            for r, c, ch in change.edits:
                if (r, c) == here and ch in (OBSTACLE, HOLE, GOAL):
                    raise ValueError(f"cell {(r, c)} is where the agent stands: it cannot become {ch!r} during an "
                                     "episode (apply it between episodes, or schedule it)")
        self._base = self._base.apply(change)
        self._move_to(self.grid.apply(change))
        self._timeline.grid = self.grid
        return self.grid

    def _move_to(self, grid: GridWorld) -> None:
        """Install ``grid``, keeping the agent on its cell."""
        cell = self.cell
        self._install(grid)
        if cell is not None:
            self._state = grid.state_of(*cell)

    # ------------------------------------------------------------------ the gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[int, dict[str, Any]]:
        """Start an episode.

        Parameters
        ----------
        seed : int, optional
            Seeds ``self.np_random``.
        options : dict, optional
            ``{"start": s}``: start this episode in cell ``s`` (index or ``(row, col)``).

        Returns
        -------
        observation : int
            The cell index.
        info : dict
        """
        super().reset(seed=seed)
        spec = start_option(options)
        changed = False
        if self.clock == "episode":
            changed = self.grid is not self._base  # the episode before changed the map: back to the base
            self._timeline = Timeline(self._base, self._schedule)
            self._clock = 0
            if self.grid is not self._base:
                self._install(self._base)
        if spec is not None:
            s = self._check_start(self._cell(spec, "options['start']"), "options['start']")
        elif self._start_cell is not None:
            s = self._check_start(self._start_cell, "start")
        elif self.grid.start is not None:
            s = self.grid.start
        else:
            starts = np.flatnonzero(~self._terminal)
            s = int(starts[self.np_random.integers(starts.size)])
        self._state = int(s)
        self.last_action = None
        self._episode_steps = 0
        return int(self._cells[s]), self._info(1.0, changed)

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        """Take one of the five actions on the map as it is; then make the changes now due.

        Parameters
        ----------
        action : int
            Index into :data:`~lmdp.domains.gridworld.ACTIONS`.

        Returns
        -------
        observation : int
            The cell index.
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
            For an action that is not an integer in ``[0, 5)``.
        """
        s, reward, prob = self._walk(action)
        terminated = bool(self._terminal[s])
        self._clock += 1
        self._episode_steps += 1
        changed = False
        if not terminated:
            new = self._timeline.advance(self._clock, self.grid.cell_of(s))
            if new is not None:
                if self.clock == "total":
                    self._base = new
                self._move_to(new)
                changed = True
        return int(self._cells[self._state]), reward, terminated, False, self._info(prob, changed)

    def _info(self, prob: float, changed: bool) -> dict:
        return {"position": self.grid.cell_of(self._state), "prob": prob, "step": self._episode_steps,
                "changed": bool(changed), "n_states": self.grid.n_states}
