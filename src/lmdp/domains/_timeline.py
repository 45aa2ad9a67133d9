"""A grid world as it changes on its schedule while an agent walks it (the environments' and the
``lmdp run`` command's shared clock)."""

from __future__ import annotations

from typing import Sequence

from .gridworld import GridWorld
from .maps import FREE, GOAL, HOLE, OBSTACLE, START, GridChange

#: What a change may not make of the cell the agent stands on until the agent has left it.
_NOT_UNDER_THE_AGENT = (OBSTACLE, HOLE, GOAL)


class Timeline:
    """The grid of one walk: the scheduled changes made as the steps go by.

    A change due at step ``t`` is made after the agent's ``t``-th step. A part of it that
    would make the agent's own cell a wall, a hole or a goal waits until the agent has left
    that cell (it is made after the first step that takes the agent elsewhere): a wall never
    falls on the agent and the ground never turns into a goal under it.

    Parameters
    ----------
    grid : GridWorld
        The grid at step 0.
    schedule : sequence of (int, GridChange)
        Increasing steps (``grid.schedule`` by default).
    """

    def __init__(self, grid: GridWorld, schedule: Sequence[tuple[int, GridChange]] | None = None) -> None:
        self.grid = grid
        self._events = list(grid.schedule if schedule is None else schedule)
        self._next = 0
        self._pending: dict[tuple[int, int], str] = {}

    @property
    def pending(self) -> dict[tuple[int, int], str]:
        """Cells whose change waits for the agent to leave them: ``{(row, col): char}``."""
        return dict(self._pending)

    @property
    def next_step(self) -> int | None:
        """The step of the next scheduled change not yet due, or None."""
        return self._events[self._next][0] if self._next < len(self._events) else None

    def advance(self, step: int, agent_cell: tuple[int, int] | None) -> GridWorld | None:
        """Make the changes due after ``step`` steps, the agent standing on ``agent_cell``.

        Returns the new grid if the map changed, else None.
        """
        edits = dict(self._pending)
        self._pending = {}
        while self._next < len(self._events) and self._events[self._next][0] <= step:
            for r, c, ch in self._events[self._next][1].edits:
                edits[(r, c)] = ch
            self._next += 1
        if not edits:
            return None
        now = {}
        for cell, ch in edits.items():
            if cell == agent_cell and ch in _NOT_UNDER_THE_AGENT:
                self._pending[cell] = ch
            else:
                now[cell] = ch
        cells = self.grid.cells
        now = {cell: ch for cell, ch in now.items()
               if not (cells[cell] == ch or (ch == FREE and cells[cell] == START))}
        if not now:
            return None
        self.grid = self.grid.apply(GridChange.from_edits((r, c, ch) for (r, c), ch in now.items()))
        return self.grid
