"""What the environments share: reading a map, checking a start state, drawing a grid.

Nothing here imports gymnasium, so that the drawing can be tested and reused on its own.
"""

from __future__ import annotations

import operator
from functools import cached_property

import numpy as np

from ..domains.gridworld import GridWorld

#: Keyword parameters of :class:`~lmdp.GridWorld` that the environments pass through.
GRID_PARAMS = ("step_reward", "goal_reward", "hole_reward", "stay_weight", "temperature")

#: The character that marks the agent in ``ansi`` renderings (not a map character).
AGENT = "@"

#: RGB colour of each map character in ``rgb_array`` renderings, and of the agent.
COLOURS = {
    ".": (236, 236, 236),  # free
    "#": (96, 96, 96),  # obstacle
    "O": (30, 50, 130),  # hole
    "$": (60, 170, 75),  # goal
    "X": (170, 205, 250),  # start
    "S": (245, 215, 120),  # subtask
}
AGENT_COLOUR = (215, 40, 40)
GRID_LINE = (200, 200, 200)
#: Default ``rgb_array`` size: cells are at most this many pixels wide ...
MAX_CELL = 32
#: ... and the longer side of the image at most this many pixels (at least one pixel per cell).
TARGET_SIDE = 512


def start_option(options) -> object | None:
    """The ``start`` entry of reset's ``options`` (None when absent); other keys are errors."""
    if options is None:
        return None
    if not isinstance(options, dict):
        raise TypeError(f"options must be a dict, got {type(options).__name__}")
    unknown = set(options) - {"start"}
    if unknown:
        raise ValueError(f"unknown reset options {sorted(map(str, unknown))}; the only option is 'start'")
    return options.get("start")


def reset_state(env, options, n_states: int) -> int:
    """The first state of an episode: ``options["start"]``, else the env's fixed start, else a
    non-terminal state drawn from ``env.np_random`` (the env has ``_terminal``, ``_start``,
    ``_starts`` and ``grid``)."""
    start = start_option(options)
    if start is not None:
        return resolve_state(start, n_states, env._terminal, grid=env.grid, name="options['start']")
    if env._start is not None:
        return env._start
    return int(env._starts[env.np_random.integers(env._starts.size)])


def resolve_state(spec, n_states: int, terminal: np.ndarray, *, grid: GridWorld | None = None,
                  name: str = "start") -> int:
    """A non-terminal state index from an int (or, with ``grid``, a ``(row, col)`` pair)."""
    if grid is not None and isinstance(spec, (tuple, list, np.ndarray)) and np.ndim(spec) == 1:
        if len(spec) != 2:
            raise ValueError(f"{name} must be a state index or a (row, col) pair, got {spec!r}")
        try:
            r, c = (operator.index(x) for x in spec)
        except TypeError:
            raise TypeError(f"{name} must be a state index or a (row, col) pair of integers, got {spec!r}") from None
        s = grid.state_of(r, c)
    else:
        if isinstance(spec, (bool, np.bool_)):
            raise TypeError(f"{name} must be a state index, got {spec!r}")
        try:
            s = operator.index(spec)
        except TypeError:
            what = "a state index or a (row, col) pair" if grid is not None else "a state index (an integer)"
            raise TypeError(f"{name} must be {what}, got {spec!r}") from None
        if not 0 <= s < n_states:
            raise ValueError(f"{name} state {s} is out of range [0, {n_states})")
    if terminal[s]:
        raise ValueError(f"{name} state {s} is terminal")
    return int(s)


def warn_no_render_mode(env, default_id: str, mode: str) -> None:
    """Gymnasium's warning for ``render()`` on an environment without a render mode (``render``
    then returns None): ``gym.make(<its id, else default_id>, render_mode=mode)`` is the hint."""
    import gymnasium as gym  # here, not above: the drawing helpers do not need gymnasium

    spec = getattr(env.spec, "id", None) or default_id
    gym.logger.warn(
        "You are calling render method without specifying any render mode. "
        "You can specify the render_mode at initialization, "
        f'e.g. gym.make("{spec}", render_mode="{mode}")'
    )


def check_render_mode(render_mode, metadata: dict) -> str | None:
    """``render_mode`` if it is None or one of ``metadata["render_modes"]``, else a ValueError."""
    modes = metadata["render_modes"]
    if render_mode is not None and render_mode not in modes:
        raise ValueError(
            f"render_mode must be None or one of {', '.join(repr(m) for m in modes)}, got {render_mode!r}"
        )
    return render_mode


def check_cell_size(cell_size, shape: tuple[int, int]) -> int:
    """Pixels per cell: ``cell_size`` (a positive int) or, for None, a size that keeps the image small."""
    if cell_size is None:
        return int(max(1, min(MAX_CELL, TARGET_SIDE // max(shape))))
    if isinstance(cell_size, (bool, np.bool_)) or not isinstance(cell_size, (int, np.integer)):
        raise TypeError(f"cell_size must be a positive integer (pixels per cell) or None, got {cell_size!r}")
    if cell_size < 1:
        raise ValueError(f"cell_size must be a positive integer (pixels per cell) or None, got {cell_size!r}")
    return int(cell_size)


def render_ansi(grid: GridWorld, state: int | None) -> str:
    """The map rows with the agent's cell shown as ``@``, newline-terminated."""
    rows = grid.render().split("\n")
    if state is not None:
        r, c = grid.cell_of(state)
        rows[r] = rows[r][:c] + AGENT + rows[r][c + 1:]
    return "\n".join(rows) + "\n"


def grid_background(grid: GridWorld, cell_size: int) -> np.ndarray:
    """The map as an ``(h * cell_size, w * cell_size, 3)`` uint8 image, without the agent."""
    codes = grid.cells.view("<u4")
    lut = np.zeros((max(ord(ch) for ch in COLOURS) + 1, 3), dtype=np.uint8)
    for ch, rgb in COLOURS.items():
        lut[ord(ch)] = rgb
    img = np.repeat(np.repeat(lut[codes], cell_size, axis=0), cell_size, axis=1)
    if cell_size >= 4:  # a one-pixel line between cells
        img[cell_size - 1::cell_size, :] = GRID_LINE
        img[:, cell_size - 1::cell_size] = GRID_LINE
    img.setflags(write=False)
    return img


def agent_mask(cell_size: int) -> np.ndarray:
    """A ``(cell_size, cell_size)`` boolean disc, the agent's marker (the whole cell when tiny)."""
    if cell_size < 3:
        return np.ones((cell_size, cell_size), dtype=bool)
    c = (cell_size - 1) / 2.0
    yy, xx = np.ogrid[:cell_size, :cell_size]
    return (yy - c) ** 2 + (xx - c) ** 2 <= (0.35 * cell_size) ** 2


def render_rgb(background: np.ndarray, grid: GridWorld, state: int | None, cell_size: int,
               mask: np.ndarray) -> np.ndarray:
    """A fresh copy of ``background`` with the agent drawn on ``state``'s cell."""
    img = background.copy()
    if state is not None:
        r, c = grid.cell_of(state)
        block = img[r * cell_size:(r + 1) * cell_size, c * cell_size:(c + 1) * cell_size]
        block[mask] = AGENT_COLOUR
    return img


class GridFrames:
    """The rendering the grid environments share: ``ansi`` text or an ``rgb_array`` image of
    ``self.grid`` with the agent at ``self._state`` (cells ``self.cell_size`` pixels wide)."""

    def _frame(self):
        if self.render_mode == "ansi":
            return render_ansi(self.grid, self._state)
        return render_rgb(self._background, self.grid, self._state, self.cell_size, self._agent_mask)

    @cached_property
    def _background(self) -> np.ndarray:
        return grid_background(self.grid, self.cell_size)

    @cached_property
    def _agent_mask(self) -> np.ndarray:
        return agent_mask(self.cell_size)
