"""Re-planning after a change of a grid world: the one place that chooses how.

With the solution before the change, :func:`lmdp.resolve` (the incremental re-solve), with the
states of the old grid mapped onto the new one (:meth:`lmdp.GridWorld.state_map`); without it, a
full :func:`lmdp.solve` of the changed grid's LMDP.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .domains.gridworld import GridWorld
    from .solve import Solution


def replan(previous: Solution | None, grid_before: GridWorld | None, grid_after: GridWorld, *,
           method: str = "auto", tol: float = 1e-10) -> Solution:
    """The optimal LMDP solution of ``grid_after``, re-using ``previous`` (of ``grid_before``) where it can
    (``method`` is that of a full solve: the first one, or where ``resolve`` falls back on its own)."""
    from .resolve import resolve
    from .solve import solve

    model = grid_after.to_lmdp()
    if previous is not None and grid_before is not None:
        return resolve(previous, model, states=grid_before.state_map(grid_after), tol=tol)
    return solve(model, method=method, tol=tol)
