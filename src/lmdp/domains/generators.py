"""Maps made by a program: random maps, rooms joined by doorways, open grids.

Each generator returns a :class:`~lmdp.domains.maps.Map` (cells and a title), built with array
operations only; :meth:`GridWorld.random <lmdp.domains.gridworld.GridWorld.random>`,
:meth:`~lmdp.domains.gridworld.GridWorld.rooms` and
:meth:`~lmdp.domains.gridworld.GridWorld.open` turn it into a grid world. Randomness follows
SPEC 7: ``rng`` is a seed or a ``numpy.random.Generator``; the same seed gives the same map.
"""

from __future__ import annotations

import operator

import numpy as np
from scipy import ndimage

from .._validate import RngLike, resolve_rng
from .maps import FREE, GOAL, HOLE, OBSTACLE, START, SUBTASK, Map
from ._checks import cell, number, size

__all__ = ["open_map", "random_map", "rooms_map"]


def _seed_note(rng) -> str:
    """``", seed=N"`` for a title when ``rng`` is an integer seed."""
    return f", seed={rng}" if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) else ""


def random_map(height: int, width: int, *, p_obstacle: float = 0.2, p_hole: float = 0.05, rng: RngLike = None,
               max_attempts: int = 1000) -> Map:
    """A random map whose goal is reachable from the start.

    Every cell is independently an obstacle (probability ``p_obstacle``), a hole
    (``p_hole``) or free; the start ``X`` and the goal ``$`` are two distinct free cells
    drawn uniformly. Maps where the goal cannot be reached from the start through free
    cells are redrawn with the same generator (chapter 5 tests the methods "on any
    randomly created grid-world with specified probabilities").

    Parameters
    ----------
    height, width : int
        Size, at least two cells in all.
    p_obstacle, p_hole : float, optional
        Cell probabilities, ``>= 0`` with ``p_obstacle + p_hole < 1``.
    rng : int, numpy.random.Generator or None, optional
        Randomness (``numpy.random.default_rng(rng)``); the same seed gives the same map, a
        Generator is advanced in place.
    max_attempts : int, optional
        Most maps drawn before giving up. Default 1000.

    Returns
    -------
    Map
        Source ``"<random>"``, titled with the size, the probabilities and an integer seed.

    Raises
    ------
    ValueError
        For bad sizes or probabilities, or when ``max_attempts`` maps all failed.
    TypeError
        For an ``rng`` that is neither a seed nor a Generator.

    Examples
    --------
    >>> m = random_map(3, 4, rng=2)
    >>> m.shape, m.title
    ((3, 4), 'random 3 x 4 map, p_obstacle=0.2, p_hole=0.05, seed=2')
    """
    h, w = size(height, width)
    if h * w < 2:
        raise ValueError(f"a random map needs at least 2 cells (start and goal), got {h} x {w}")
    po = number("p_obstacle", p_obstacle, minimum=0.0)
    ph = number("p_hole", p_hole, minimum=0.0)
    if po + ph >= 1.0:
        raise ValueError(f"p_obstacle + p_hole must be < 1, got {po} + {ph}")
    attempts = operator.index(max_attempts)
    if attempts < 1:
        raise ValueError(f"max_attempts must be >= 1, got {max_attempts!r}")
    gen = resolve_rng(rng, where="random_map")
    for _ in range(attempts):
        u = gen.random((h, w))
        codes = np.full((h, w), ord(FREE), dtype="<u4")
        codes[u < po] = ord(OBSTACLE)
        codes[(u >= po) & (u < po + ph)] = ord(HOLE)
        free = np.flatnonzero(codes == ord(FREE))
        if free.size < 2:
            continue
        s, g = gen.choice(free, size=2, replace=False)
        codes.flat[s], codes.flat[g] = ord(START), ord(GOAL)
        labels, _ = ndimage.label((codes != ord(OBSTACLE)) & (codes != ord(HOLE)))
        if labels.flat[s] == labels.flat[g]:
            title = f"random {h} x {w} map, p_obstacle={po:g}, p_hole={ph:g}{_seed_note(rng)}"
            return Map.from_codes(codes, title=title, source="<random>")
    raise ValueError(
        f"no {h} x {w} map with the goal reachable from the start in {attempts} attempts "
        f"(p_obstacle={po:g}, p_hole={ph:g}); lower the probabilities or raise max_attempts"
    )


def rooms_map(n: int, room_size: int = 5, *, rng: RngLike = None) -> Map:
    """An ``n x n`` arrangement of square rooms joined by doorways (Saxe et al. 2017).

    Rooms of ``room_size x room_size`` free cells are separated by one-cell walls; every
    pair of neighbouring rooms shares one doorway, an ``S`` cell (a subtask state for the
    hierarchy), at a random place along their wall. The start ``X`` is the top-left cell
    of the first room, the goal ``$`` the bottom-right cell of the last. ``rooms_map(100, 9)``
    (999 x 999 cells) takes a fraction of a second.

    Parameters
    ----------
    n : int
        Rooms per side, at least 1.
    room_size : int, optional
        Free cells per room side, at least 2.
    rng : int, numpy.random.Generator or None, optional
        Doorway positions (same seed, same map).

    Returns
    -------
    Map
        Source ``"<rooms>"``.

    Raises
    ------
    ValueError
        For ``n < 1`` or ``room_size < 2``.

    Examples
    --------
    >>> print(rooms_map(2, 2, rng=0).render())
    X.#..
    ..S..
    #S#S#
    ..#..
    ..S.$
    """
    n, k = size(n, room_size)
    if k < 2:
        raise ValueError(f"room_size must be at least 2, got {room_size}")
    side = n * k + (n - 1)
    codes = np.full((side, side), ord(FREE), dtype="<u4")
    walls = np.arange(k, side, k + 1)  # wall rows and columns
    codes[walls, :] = ord(OBSTACLE)
    codes[:, walls] = ord(OBSTACLE)
    gen = resolve_rng(rng, where="rooms_map")
    start = np.arange(n) * (k + 1)  # first free row/col of each room
    if n > 1:
        # vertical walls (between rooms i, j and i, j + 1): a door at a random row of room i
        rows = start[:, None] + gen.integers(0, k, size=(n, n - 1))
        codes[rows, np.broadcast_to(walls[None, :], rows.shape)] = ord(SUBTASK)
        # horizontal walls (between rooms i, j and i + 1, j): a door at a random column of room j
        cols = start[None, :] + gen.integers(0, k, size=(n - 1, n))
        codes[np.broadcast_to(walls[:, None], cols.shape), cols] = ord(SUBTASK)
    codes[0, 0] = ord(START)
    codes[side - 1, side - 1] = ord(GOAL)
    return Map.from_codes(codes, title=f"rooms: {n} x {n} rooms of {k} x {k}{_seed_note(rng)}", source="<rooms>")


def open_map(height: int, width: int, *, goal: tuple[int, int] = (0, 0), start: tuple[int, int] | None = None) -> Map:
    """An empty grid: free cells, one goal and optionally a start.

    Parameters
    ----------
    height, width : int
        Size.
    goal : (int, int), optional
        ``(row, col)`` of the goal. Default ``(0, 0)``, a corner.
    start : (int, int) or None, optional
        ``(row, col)`` of the start ``X``, distinct from the goal; None for no start.

    Returns
    -------
    Map
        Source ``"<open>"``.

    Raises
    ------
    ValueError
        For a bad size, or a goal or start outside the grid or on the same cell.

    Examples
    --------
    >>> print(open_map(2, 3, goal=(0, 2), start=(1, 0)).render())
    ..$
    X..
    """
    h, w = size(height, width)
    g = cell("goal", goal, (h, w))
    codes = np.full((h, w), ord(FREE), dtype="<u4")
    codes[g] = ord(GOAL)
    if start is not None:
        s = cell("start", start, (h, w))
        if s == g:
            raise ValueError(f"start and goal must be different cells, both are {s}")
        codes[s] = ord(START)
    return Map.from_codes(codes, title=f"open {h} x {w} grid", source="<open>")
