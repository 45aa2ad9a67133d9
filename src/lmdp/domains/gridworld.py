"""Grid worlds as LMDPs: the environment of the essay's chapter 5 (Figure 5.1).

A grid world is a map (:mod:`lmdp.domains.maps`: the text format, ``. # O $ X S``, read and
checked with ``file:line:col`` errors) with rewards and passive dynamics:

======  ===================================================================
``.``   free cell (reward ``step_reward``)
``#``   obstacle: not a state at all, blocks moves
``O``   hole: terminal, reward ``hole_reward`` (``-inf``: never entered)
``$``   goal: terminal, reward ``goal_reward``
``X``   the agent's start, a free cell (at most one)
``S``   a subtask state of the hierarchical method; a free cell for flat methods
======  ===================================================================

The passive dynamics of a free cell are uniform over staying (weight ``stay_weight``) and
each move up, down, left or right that the border and the obstacles allow (weight 1); a
blocked move is dropped, not turned into a stay. Chapter 5 gives every step (moving or
staying) the reward -1, a hole -inf and the goal +10: these are the defaults. Maps made by a
program (random, rooms, open) come from :mod:`lmdp.domains.generators`.
"""

from __future__ import annotations

import math
import operator
import os
from os import PathLike
from typing import Sequence

import numpy as np
import scipy.sparse as sp

from .._validate import RngLike, rng_or_seed
from ..mdp import MDP
from ..model import LMDP
from . import generators
from ._checks import number as _number
from .maps import GOAL, HOLE, LEGEND, OBSTACLE, START, SUBTASK, GridChange, Map, MapError, names

__all__ = ["ACTIONS", "GridChange", "GridWorld"]  # LEGEND and MapError are importable here too (defined in .maps)

#: The MDP actions of :meth:`GridWorld.to_mdp`, in order (essay chapter 5).
ACTIONS = ("up", "down", "left", "right", "stay")


class GridWorld:
    """A grid world of the essay's chapter 5 (Figure 5.1), convertible to an :class:`~lmdp.LMDP`.

    Parameters
    ----------
    cells : Map, or array_like of str, shape (height, width)
        A checked :class:`~lmdp.domains.maps.Map`, or one character per cell from the legend
        ``. # O $ X S`` (see the module notes). Usually built by :meth:`from_text`,
        :meth:`from_file`, :meth:`named`, :meth:`random`, :meth:`rooms` or :meth:`open`.
    step_reward : float, optional
        Reward of every non-terminal cell, paid for each step, moving or staying.
        Default -1 (chapter 5).
    goal_reward : float, optional
        Reward of a goal cell ``$``. Default 10 (chapter 5).
    hole_reward : float, optional
        Reward of a hole ``O``; finite or ``-inf``. Default ``-inf`` (chapter 5).
    stay_weight : float, optional
        Passive weight of staying relative to each admissible move (weight 1), ``>= 0``.
        With 0 a free cell stays only when it has no admissible move. Default 1.
    temperature : float, optional
        Temperature of the LMDP (``q = exp(r / temperature)``), positive. Default 1.
    comments : sequence of str, optional
        Comment lines (without the leading ``;``); the first one is the title. Default: a
        Map's own, else none.
    source : str, optional
        Where the map came from, for messages. Default: a Map's own, else ``"<array>"``.

    Raises
    ------
    MapError
        For an empty map, an unknown character, several ``X`` or no ``$``; line and column
        are counted from the first row of ``cells`` (from the file's first line for maps
        read from text).
    ValueError
        For a parameter out of range or ``cells`` that are not a 2-D array of characters.

    Notes
    -----
    States are the non-obstacle cells, numbered in row-major order. The passive dynamics
    of a free cell are uniform over staying (weight ``stay_weight``) and each admissible
    move up, down, left or right (weight 1); the border and obstacles block a move and a
    blocked move is dropped. Moves into holes and goals are admissible; holes and goals are
    absorbing. The chapter-5 agent "can move in the four directions ... or remain still".

    Examples
    --------
    >>> g = GridWorld.from_text("X.#\\n.O.\\n..$")
    >>> g.shape, g.n_states, g.start, g.goals.tolist(), g.holes.tolist()
    ((3, 3), 8, 0, [7], [3])
    >>> g.to_lmdp().P[0].toarray().round(3)
    array([[0.333, 0.333, 0.333, 0.   , 0.   , 0.   , 0.   , 0.   ]])
    """

    def __init__(
        self,
        cells: Map | np.ndarray | Sequence[Sequence[str]],
        *,
        step_reward: float = -1.0,
        goal_reward: float = 10.0,
        hole_reward: float = -math.inf,
        stay_weight: float = 1.0,
        temperature: float = 1.0,
        comments: Sequence[str] | None = None,
        source: str | None = None,
    ):
        self._step_reward = _number("step_reward", step_reward)
        self._goal_reward = _number("goal_reward", goal_reward)
        self._hole_reward = _number("hole_reward", hole_reward, allow_neg_inf=True)
        self._stay_weight = _number("stay_weight", stay_weight, minimum=0.0)
        self._temperature = _number("temperature", temperature, positive=True)
        if isinstance(cells, Map):
            m = cells
            if comments is not None or source is not None:
                m = Map(m.cells, m.comments if comments is None else comments, m.source if source is None else source,
                        schedule=m.schedule)
        else:
            m = Map(cells, () if comments is None else comments, "<array>" if source is None else source)
        self._map = m
        codes = m.cells.view("<u4")
        self._state_index, self._cell_index = _states_of(codes)
        flat_codes = codes.ravel()[self._cell_index]  # the code of every state
        x = np.flatnonzero(flat_codes == ord(START))
        self._start = int(x[0]) if x.size else None
        self._goals = np.flatnonzero(flat_codes == ord(GOAL))
        self._holes = np.flatnonzero(flat_codes == ord(HOLE))
        self._subtasks = [(int(r), int(c)) for r, c in np.argwhere(codes == ord(SUBTASK))]
        for arr in (self._state_index, self._cell_index, self._goals, self._holes):
            arr.setflags(write=False)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_text(cls, text: str, *, source: str = "<text>", **params: float) -> GridWorld:
        """Read a map from text (:meth:`Map.from_text <lmdp.domains.maps.Map.from_text>`).

        Parameters
        ----------
        text : str
            The map text (the format of :mod:`lmdp.domains.maps`).
        source : str, optional
            Name used in error messages. Default ``"<text>"``.
        **params
            Keyword parameters of :class:`GridWorld` (``step_reward``, ``goal_reward``,
            ``hole_reward``, ``stay_weight``, ``temperature``).

        Returns
        -------
        GridWorld

        Raises
        ------
        MapError
            At the line and column of the first problem in reading order (see
            :meth:`Map.from_text <lmdp.domains.maps.Map.from_text>`).
        TypeError
            If ``text`` is not a string.

        Examples
        --------
        >>> g = GridWorld.from_text("; a corridor\\nX...$\\n")
        >>> g.title, g.shape, g.goals.tolist()
        ('a corridor', (1, 5), [4])
        """
        return cls(Map.from_text(text, source=source), **params)

    @classmethod
    def from_file(cls, path: str | PathLike, **params: float) -> GridWorld:
        """Read a map file, UTF-8 (:meth:`Map.from_file <lmdp.domains.maps.Map.from_file>`).

        Parameters
        ----------
        path : str or os.PathLike
            The map file.
        **params
            Keyword parameters of :class:`GridWorld`.

        Returns
        -------
        GridWorld
            Its source is ``path``.

        Raises
        ------
        FileNotFoundError
            If there is no such file.
        MapError
            For a byte that is not UTF-8 and every error of :meth:`from_text`.
        """
        return cls(Map.from_file(path), **params)

    @staticmethod
    def names() -> list[str]:
        """Names of the built-in maps, sorted (:func:`lmdp.domains.maps.names`).

        Returns
        -------
        list of str

        Examples
        --------
        >>> GridWorld.names()
        ['corridor', 'detour', 'paper', 'rooms4', 'tiny']
        """
        return names()

    @classmethod
    def named(cls, name: str, **params: float) -> GridWorld:
        """A built-in map.

        Parameters
        ----------
        name : str
            One of :meth:`names`: ``paper`` (the 10 x 19 world in the spirit of Figure 5.1),
            ``corridor`` (1 x 30), ``rooms4`` (four rooms joined by doorways), ``tiny`` (3 x 3).
        **params
            Keyword parameters of :class:`GridWorld`.

        Returns
        -------
        GridWorld

        Raises
        ------
        ValueError
            For an unknown name.

        Examples
        --------
        >>> g = GridWorld.named("paper")
        >>> g.shape, len(g.subtasks), len(g.goals)
        ((10, 19), 3, 1)
        """
        return cls(Map.named(name), **params)

    @classmethod
    def load(cls, map: str | PathLike | GridWorld | Map, **params: float | None) -> GridWorld:
        """A grid world from whatever names one: a built-in name, map text, a file, a Map or a GridWorld.

        Parameters
        ----------
        map : str, os.PathLike, Map or GridWorld
            A built-in map name (:meth:`names`), map text (anything with a newline, or one
            line of map characters such as ``"X..$"``), a map file path, a
            :class:`~lmdp.domains.maps.Map`, or a :class:`GridWorld` (returned as it is, or
            rebuilt with ``params``).
        **params
            Keyword parameters of :class:`GridWorld`; None values are left out (the map's own,
            or the defaults).

        Returns
        -------
        GridWorld

        Raises
        ------
        ValueError
            For a string that is neither a map name, a file nor map text (:class:`MapError`
            for text that does not parse).
        FileNotFoundError
            For a map file that does not exist.
        TypeError
            For anything else.

        Examples
        --------
        >>> GridWorld.load("paper").shape, GridWorld.load("X.$").shape
        ((10, 19), (1, 3))
        """
        params = {k: v for k, v in params.items() if v is not None}
        if isinstance(map, GridWorld):
            if not params:
                return map
            merged = {k: getattr(map, k) for k in ("step_reward", "goal_reward", "hole_reward", "stay_weight",
                                                    "temperature")}
            merged.update(params)
            return cls(map.map, **merged)
        if isinstance(map, Map):
            return cls(map, **params)
        if isinstance(map, PathLike):
            return cls.from_file(map, **params)
        if not isinstance(map, str):
            raise TypeError(f"map must be a map name, map text, a file path or a GridWorld, got {type(map).__name__}")
        if "\n" in map.strip():
            return cls.from_text(map, **params)
        spec = map.strip()
        if spec in names():
            return cls.named(spec, **params)
        if os.path.exists(spec) or os.sep in spec or spec.endswith(".txt"):
            return cls.from_file(spec, **params)
        if spec and set(spec) <= set(LEGEND):
            return cls.from_text(spec, **params)  # a one-row map such as "X..$"
        raise ValueError(f"{map!r} is neither a map file nor a built-in map (built-in: {', '.join(names())}) "
                         f"nor map text")

    @classmethod
    def random(
        cls,
        height: int,
        width: int,
        *,
        p_obstacle: float = 0.2,
        p_hole: float = 0.05,
        rng: RngLike = None,
        max_attempts: int = 1000,
        seed: RngLike = None,
        **params: float,
    ) -> GridWorld:
        """A grid world on a random map whose goal is reachable from the start.

        The map is :func:`lmdp.domains.generators.random_map`'s: independent obstacle and hole
        cells, a start and a goal on free cells, redrawn until the goal can be reached.

        Parameters
        ----------
        height, width : int
            Size, at least two cells in all.
        p_obstacle, p_hole : float, optional
            Probabilities of an obstacle and of a hole in each cell.
        rng : int, numpy.random.Generator or None, optional
            The same seed gives the same map.
        max_attempts : int, optional
            Most maps drawn before giving up.
        seed : int, numpy.random.Generator or None, optional
            Deprecated name of ``rng``.
        **params
            Keyword parameters of :class:`GridWorld`.

        Returns
        -------
        GridWorld

        Raises
        ------
        ValueError
            As :func:`~lmdp.domains.generators.random_map`.

        Examples
        --------
        >>> g = GridWorld.random(8, 12, rng=1)
        >>> g.shape, g.start is not None, g.to_text() == GridWorld.random(8, 12, rng=1).to_text()
        ((8, 12), True, True)
        """
        rng = rng_or_seed(rng, seed, where="GridWorld.random")
        return cls(generators.random_map(height, width, p_obstacle=p_obstacle, p_hole=p_hole, rng=rng,
                                         max_attempts=max_attempts), **params)

    @classmethod
    def rooms(cls, n: int, room_size: int = 5, *, rng: RngLike = None, seed: RngLike = None,
              **params: float) -> GridWorld:
        """A grid world of ``n x n`` square rooms joined by doorways ``S`` (Saxe et al. 2017).

        The map is :func:`lmdp.domains.generators.rooms_map`'s: one-cell walls, a doorway at a
        random place between neighbouring rooms, the start in the top-left corner and the goal
        in the bottom-right one; ``rooms(100, 9)`` (999 x 999 cells) takes a fraction of a second.

        Parameters
        ----------
        n : int
            Rooms per side, at least 1.
        room_size : int, optional
            Free cells per room side, at least 2.
        rng : int, numpy.random.Generator or None
            Doorway positions (same seed, same map).
        seed : int, numpy.random.Generator or None
            Deprecated name of ``rng``.
        **params
            Keyword parameters of :class:`GridWorld`.

        Returns
        -------
        GridWorld

        Examples
        --------
        >>> g = GridWorld.rooms(2, 3, rng=0)
        >>> g.shape, len(g.subtasks)
        ((7, 7), 4)
        """
        rng = rng_or_seed(rng, seed, where="GridWorld.rooms")
        return cls(generators.rooms_map(n, room_size, rng=rng), **params)

    @classmethod
    def open(cls, height: int, width: int, *, goal: tuple[int, int] = (0, 0), start: tuple[int, int] | None = None,
             **params: float) -> GridWorld:
        """A grid world on an empty grid (:func:`lmdp.domains.generators.open_map`): free cells, one
        goal and optionally a start; a 1000 x 1000 grid takes milliseconds.

        Parameters
        ----------
        height, width : int
            Size.
        goal : (int, int), optional
            Cell of the goal. Default ``(0, 0)``.
        start : (int, int) or None, optional
            Cell of the start ``X``, or no start.
        **params
            Keyword parameters of :class:`GridWorld`.

        Returns
        -------
        GridWorld

        Examples
        --------
        >>> print(GridWorld.open(2, 3, goal=(0, 2), start=(1, 0)))
        ..$
        X..
        """
        return cls(generators.open_map(height, width, goal=goal, start=start), **params)

    # ------------------------------------------------------------------ properties
    @property
    def cells(self) -> np.ndarray:
        """The map characters, a read-only ``(height, width)`` array of ``str`` (``<U1``)."""
        return self._map.cells

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``."""
        return self._map.shape

    @property
    def n_states(self) -> int:
        """Number of LMDP states: the non-obstacle cells."""
        return int(self._cell_index.size)

    @property
    def start(self) -> int | None:
        """State index of the start ``X``, or None."""
        return self._start

    @property
    def goals(self) -> np.ndarray:
        """State indices of the goals ``$``, increasing."""
        return self._goals

    @property
    def holes(self) -> np.ndarray:
        """State indices of the holes ``O``, increasing."""
        return self._holes

    @property
    def subtasks(self) -> list[tuple[int, int]]:
        """``(row, col)`` of the subtask cells ``S``, in row-major order."""
        return list(self._subtasks)

    @property
    def comments(self) -> tuple[str, ...]:
        """The map's comment lines, without the leading ``;``."""
        return self._map.comments

    @property
    def title(self) -> str | None:
        """The first comment line, stripped, or None."""
        return self._map.title

    @property
    def source(self) -> str:
        """Where the map came from."""
        return self._map.source

    @property
    def step_reward(self) -> float:
        """Reward of each non-terminal cell."""
        return self._step_reward

    @property
    def goal_reward(self) -> float:
        """Reward of a goal cell."""
        return self._goal_reward

    @property
    def hole_reward(self) -> float:
        """Reward of a hole cell."""
        return self._hole_reward

    @property
    def stay_weight(self) -> float:
        """Passive weight of staying relative to each admissible move."""
        return self._stay_weight

    @property
    def temperature(self) -> float:
        """LMDP temperature."""
        return self._temperature

    # ------------------------------------------------------------------ states and cells
    def state_of(self, row: int, col: int) -> int:
        """State index of a cell.

        Parameters
        ----------
        row, col : int
            The cell (no negative indexing).

        Returns
        -------
        int

        Raises
        ------
        ValueError
            If the cell is outside the grid or an obstacle.

        Examples
        --------
        >>> GridWorld.from_text("X#$").state_of(0, 2)
        1
        """
        r, c = operator.index(row), operator.index(col)
        h, w = self.shape
        if not (0 <= r < h and 0 <= c < w):
            raise ValueError(f"cell ({r}, {c}) is outside the {h} x {w} grid")
        s = int(self._state_index[r, c])
        if s < 0:
            raise ValueError(f"cell ({r}, {c}) is an obstacle, not a state")
        return s

    def cell_of(self, state: int) -> tuple[int, int]:
        """``(row, col)`` of a state.

        Parameters
        ----------
        state : int
            A state index in ``[0, n_states)``.

        Returns
        -------
        (int, int)

        Raises
        ------
        ValueError
            If ``state`` is out of range.

        Examples
        --------
        >>> GridWorld.from_text("X#$").cell_of(1)
        (0, 2)
        """
        s = operator.index(state)
        if not 0 <= s < self.n_states:
            raise ValueError(f"state {s} is out of range [0, {self.n_states})")
        r, c = divmod(int(self._cell_index[s]), self.shape[1])
        return r, c

    # ------------------------------------------------------------------ changes
    @property
    def schedule(self) -> tuple[tuple[int, GridChange], ...]:
        """The map's scheduled changes, ``(step, change)`` pairs with increasing steps (empty for most maps)."""
        return self._map.schedule

    def _params(self) -> dict:
        return {k: getattr(self, k) for k in ("step_reward", "goal_reward", "hole_reward", "stay_weight",
                                              "temperature")}

    def apply(self, change: GridChange) -> GridWorld:
        """A new grid world: this one with ``change`` made, the same parameters (this one is unchanged).

        Parameters
        ----------
        change : GridChange
            What the cells become.

        Returns
        -------
        GridWorld
            Its states are numbered afresh, in row-major order of its non-obstacle cells (see
            Notes); :meth:`state_map` maps this grid's states onto them. It has no schedule.

        Raises
        ------
        ValueError
            For a cell outside the grid, a change that leaves no goal, or one that makes the
            start ``X`` a wall, goal, hole or subtask state without moving it (``start=``).
        TypeError
            For a ``change`` that is not a :class:`~lmdp.domains.GridChange`.

        Notes
        -----
        States are always the non-obstacle cells in row-major order, so blocking a cell
        removes its state and every later state's index drops by one; freeing an obstacle
        adds a state and every later index rises by one; turning a free cell into a goal or a
        hole (or back) keeps every index. ``state_of`` and ``cell_of`` of the new grid follow
        its own numbering.

        Examples
        --------
        >>> g = GridWorld.from_text("X..\\n...\\n..$")
        >>> g2 = g.apply(GridChange(block=[(0, 1)]))
        >>> g.n_states, g2.n_states, g2.state_of(0, 2), g.state_map(g2).tolist()
        (9, 8, 1, [0, -1, 1, 2, 3, 4, 5, 6, 7])
        """
        return GridWorld(self._map.apply(change), **self._params())

    def edit(self, *, block: Sequence[tuple[int, int]] = (), free: Sequence[tuple[int, int]] = (),
             goal: Sequence[tuple[int, int]] = (), hole: Sequence[tuple[int, int]] = (),
             subtask: Sequence[tuple[int, int]] = (), start: tuple[int, int] | None = None) -> GridWorld:
        """A new grid world with some cells changed: ``apply(GridChange(block=..., ...))``.

        Parameters
        ----------
        block : sequence of (int, int), optional
            Cells that become obstacles ``#``.
        free : sequence of (int, int), optional
            Cells that become free ``.`` (a freed goal or hole is removed; the start stays ``X``).
        goal : sequence of (int, int), optional
            Cells that become goals ``$``.
        hole : sequence of (int, int), optional
            Cells that become holes ``O``.
        subtask : sequence of (int, int), optional
            Cells that become subtask states ``S``.
        start : (int, int), optional
            Where the start ``X`` moves (the old one becomes ``.``).

        Returns
        -------
        GridWorld
            As :meth:`apply`.

        Raises
        ------
        ValueError
            As :meth:`apply`, and for a cell named twice.
        TypeError
            For a cell that is not a pair of integers.

        Examples
        --------
        >>> print(GridWorld.from_text("X..\\n..$").edit(block=[(0, 1)], hole=[(1, 1)]))
        X#.
        .O$
        """
        return self.apply(GridChange(block=block, free=free, goal=goal, hole=hole, subtask=subtask, start=start))

    def state_map(self, new: GridWorld) -> np.ndarray:
        """Where each state of this grid is in another grid of the same shape: the same cell's state, or -1.

        The interface between a change of the map and the solvers: ``lmdp.resolve`` and the
        learners carry values and tables over from this grid's states to ``new``'s with it.

        Parameters
        ----------
        new : GridWorld
            A grid of the same shape (e.g. ``self.apply(change)``).

        Returns
        -------
        ndarray of int64, shape (self.n_states,)
            Entry ``i`` is ``new.state_of(*self.cell_of(i))``, or -1 where that cell is an
            obstacle in ``new``. States of ``new`` that no entry names are new states (freed
            cells).

        Raises
        ------
        ValueError
            For grids of different shapes.
        TypeError
            For a ``new`` that is not a GridWorld.

        Examples
        --------
        >>> g = GridWorld.from_text("X.#\\n..$")
        >>> g.state_map(g.edit(block=[(0, 1)], free=[(0, 2)])).tolist()
        [0, -1, 2, 3, 4]
        """
        if not isinstance(new, GridWorld):
            raise TypeError(f"new must be a GridWorld, got {type(new).__name__}")
        if new.shape != self.shape:
            raise ValueError(f"grids of different shapes: {self.shape} and {new.shape}")
        return new._state_index.ravel()[self._cell_index].astype(np.int64)

    def at_step(self, step: int) -> GridWorld:
        """The grid world after its scheduled changes of steps ``<= step`` (without a schedule).

        Parameters
        ----------
        step : int
            Steps taken, ``>= 0``; 0 is the map as drawn (without its schedule).

        Returns
        -------
        GridWorld

        Raises
        ------
        ValueError
            For a negative step.

        Examples
        --------
        >>> g = GridWorld.named("detour")
        >>> [t for t, _ in g.schedule], g.at_step(0).n_states - g.at_step(g.schedule[-1][0]).n_states
        ([5], 1)
        """
        return GridWorld(self._map.at_step(step), **self._params())

    # ------------------------------------------------------------------ the LMDP
    def to_lmdp(self) -> LMDP:
        """The LMDP of this grid (passive dynamics, rewards, terminal states; essay chapter 5).

        Returns
        -------
        LMDP
            ``n_states`` states in row-major order of the non-obstacle cells. Rows of ``P``
            of free cells are uniform over staying (weight ``stay_weight``, or 1 when the
            cell has no admissible move) and the admissible moves (weight 1 each); holes and
            goals are absorbing. Rewards: ``step_reward`` on free cells, ``goal_reward`` and
            ``hole_reward`` on goals and holes.

        Raises
        ------
        ValueError
            From :class:`~lmdp.LMDP`, e.g. for ``step_reward=0`` with a region that never
            reaches a terminal cell (a singular system).

        Examples
        --------
        >>> m = GridWorld.named("tiny").to_lmdp()
        >>> m.n_states, m.T.tolist()
        (9, [4, 8])
        """
        indptr, indices, data, rewards, terminal = self._passive_arrays(self._map.cells.view("<u4"), self._state_index,
                                                                        self._cell_index)
        n = rewards.size
        P = sp.csr_matrix((data, indices, indptr), shape=(n, n))
        P.has_canonical_format = True  # sorted (up, left, stay, right, down), no duplicates, no zeros
        # right by construction: rows sum to one, terminals absorbing, rewards checked numbers
        # (LMDP._trusted skips those passes; tests/domains/test_gridworld_build.py compares)
        return LMDP._trusted(P, rewards, terminal, temperature=self._temperature)

    def _passive_arrays(self, codes: np.ndarray, state_index: np.ndarray, cells: np.ndarray) -> tuple:
        """The arrays of :meth:`to_lmdp` of the map of ``codes`` (its cells' characters as
        ``<u4``; ``state_index`` and ``cells`` as :func:`_states_of` gives them) with this grid's
        parameters: ``(indptr, indices, data, rewards, terminal)``. A changed map's few rows
        (:meth:`lmdp.LocalHierarchicalLMDP.update`) are built by it from a window of the map."""
        from .._kernels import grid_entries, grid_passive

        n = cells.size
        # the CSR arrays in one compiled pass over the cells, 32-bit indices where they fit
        # (at most 5 entries a row): no (h, w, 5) temporaries, no copy in scipy's constructor
        # (allocated here: numpy asks for huge pages; the kernel's own allocation faulted in 4 KiB pages,
        # 2-3x the time of the pass at 10^6 cells)
        itype = np.int32 if 5 * n < 2**31 else np.int64
        terminal = (codes == ord(HOLE)) | (codes == ord(GOAL))
        nnz = grid_entries(state_index, terminal, self._stay_weight)
        indptr, indices, data = np.empty(n + 1, itype), np.empty(nnz, itype), np.empty(nnz)
        grid_passive(state_index, terminal, self._stay_weight, indptr, indices, data)
        flat = codes.ravel()[cells]
        goal, hole = flat == ord(GOAL), flat == ord(HOLE)
        rewards = np.full(n, self._step_reward)
        rewards[goal] = self._goal_reward
        rewards[hole] = self._hole_reward
        return indptr, indices, data, rewards, goal | hole

    def _neighbours(self) -> np.ndarray:
        """State index (or -1) of each cell's neighbours in CSR column order: up, left, self, right, down."""
        idx = self._state_index
        h, w = idx.shape
        nb = np.full((h, w, 5), -1, dtype=np.int64)
        nb[1:, :, 0] = idx[:-1, :]
        nb[:, 1:, 1] = idx[:, :-1]
        nb[:, :, 2] = idx
        nb[:, :-1, 3] = idx[:, 1:]
        nb[:-1, :, 4] = idx[1:, :]
        return nb

    def to_mdp(self, *, slip: float = 0.0, hole_penalty: float = -1000.0, discount: float = 1.0) -> MDP:
        """The grid as an MDP with the actions of chapter 5: up, down, left, right, stay.

        Parameters
        ----------
        slip : float, optional
            Probability that the chosen action is replaced by one of the five drawn uniformly
            (0: deterministic, the default).
        hole_penalty : float, optional
            Reward for falling into a hole, which ends the episode. The LMDP's ``-inf`` has no
            finite MDP counterpart; the default -1000 outweighs any path shorter than about
            1000 steps, so the optimal policy avoids holes as the LMDP's does. Lower it for
            larger maps.
        discount : float, optional
            Discount factor of the MDP (1: total reward until the episode ends).

        Returns
        -------
        MDP
            States as in :meth:`to_lmdp`; action ``a`` of :data:`ACTIONS`. A move into the
            border or an obstacle leaves the agent where it is. Taking any action in a
            non-terminal cell earns ``step_reward``; entering the goal adds ``goal_reward``
            and entering a hole adds ``hole_penalty``.

        Examples
        --------
        >>> m = GridWorld.named("tiny").to_mdp()
        >>> m.n_states, m.n_actions
        (9, 5)
        """
        slip = _number("slip", slip, minimum=0.0)
        if slip > 1.0:
            raise ValueError(f"slip must be in [0, 1], got {slip}")
        hole_penalty = _number("hole_penalty", hole_penalty)
        codes = self._map.cells.view("<u4")
        cells = self._cell_index
        terminal = ((codes == ord(HOLE)) | (codes == ord(GOAL))).ravel()[cells]
        nb = self._neighbours().reshape(-1, 5)[cells]  # up, left, self, right, down
        own = nb[:, 2]
        # ACTIONS order: up, down, left, right, stay -> columns 0, 4, 1, 3, 2 of nb
        target = nb[:, [0, 4, 1, 3, 2]]
        target = np.where(target >= 0, target, own[:, None])
        target[terminal] = own[terminal, None]
        n, A = cells.size, len(ACTIONS)
        flat = codes.ravel()[cells]
        bonus = np.where(flat == ord(GOAL), self._goal_reward, np.where(flat == ord(HOLE), hole_penalty, 0.0))
        choice = (1.0 - slip) * np.eye(A) + slip / A  # choice[a, b]: probability that action a does b
        # the stacked rows (s, a) at once: each holds the A moves b with probability choice[a, b]
        # (a terminal cell: its own cell with probability 1), duplicates summed
        probs = np.broadcast_to(choice, (n, A, A)).copy()
        probs[terminal] = 0.0
        probs[terminal, :, 4] = 1.0
        to = np.broadcast_to(target[:, None, :], (n, A, A))
        rows = np.broadcast_to(np.arange(n * A).reshape(n, A, 1), (n, A, A))
        stack = sp.csr_matrix((probs.ravel(), (rows.ravel(), to.ravel())), shape=(n * A, n))
        stack.sum_duplicates()
        stack.eliminate_zeros()
        stack.sort_indices()
        src = np.repeat(np.arange(n * A) // A, np.diff(stack.indptr))
        R = np.where(terminal[src], 0.0, self._step_reward + bonus[stack.indices])
        return MDP._from_stack(stack, R, terminal, n_actions=A, discount=discount)

    # ------------------------------------------------------------------ text
    @property
    def map(self) -> Map:
        """The checked map: cells, comments, source (:class:`~lmdp.domains.maps.Map`)."""
        return self._map

    def render(self, path: Sequence[int] | np.ndarray | None = None, *, mark: str = "*") -> str:
        """The map as text, with the cells of a path marked.

        Parameters
        ----------
        path : sequence of int, optional
            State indices (e.g. from :meth:`lmdp.Solution.sample`).
        mark : str, optional
            One character drawn on the free cells ``.`` of the path; ``X``, ``$``, ``O``
            and ``S`` stay visible. Default ``"*"``.

        Returns
        -------
        str
            The rows joined by newlines (no comments, no trailing newline).

        Raises
        ------
        ValueError
            For a state out of range or a ``mark`` that is not one character.
        TypeError
            For a path that is not integers.

        Examples
        --------
        >>> g = GridWorld.from_text("X...$")
        >>> print(g.render([0, 1, 2, 3, 4]))
        X***$
        """
        if path is None:
            return self._map.render(mark=mark)
        states = np.asarray(path).ravel()
        if states.size and states.dtype.kind not in "iu":
            raise TypeError(f"path must be state indices (integers), got dtype {states.dtype}")
        states = states.astype(np.int64)
        bad = states[(states < 0) | (states >= self.n_states)]
        if bad.size:
            raise ValueError(f"path state {int(bad[0])} is out of range [0, {self.n_states})")
        return self._map.render(self._cell_index[states], mark=mark)

    def to_text(self) -> str:
        """The map file text: comment lines, then the rows; ``from_text`` reads it back.

        Returns
        -------
        str
            Ends with a newline.

        Examples
        --------
        >>> g = GridWorld.named("tiny")
        >>> GridWorld.from_text(g.to_text()).cells.tolist() == g.cells.tolist()
        True
        """
        return self._map.to_text()

    def __str__(self) -> str:
        return self.render()

    def __repr__(self) -> str:
        h, w = self.shape
        return (f"GridWorld({h} x {w}, n_states={self.n_states}, goals={self._goals.size}, "
                f"holes={self._holes.size}, source={self.source!r})")


def _states_of(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(state_index, cell_index)`` of a map's codes (``<u4``, ``(h, w)``): each cell's state in
    row-major order of the passable cells (-1 for an obstacle), and each state's flat cell."""
    h, w = codes.shape
    passable = codes != ord(OBSTACLE)
    return np.where(passable, np.cumsum(passable).reshape(h, w) - 1, -1), np.flatnonzero(passable)
