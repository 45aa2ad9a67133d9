"""Re-planning after a change of a grid world: the one place that chooses how.

Today a full :func:`lmdp.solve` of the changed grid's LMDP; where the library has an incremental
``lmdp.resolve(previous, model, *, states=...)``, that, from the previous solution, with the
states of the old grid mapped onto the new one (:meth:`lmdp.GridWorld.state_map`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .domains.gridworld import GridWorld
    from .solve import Solution


def replan(previous: Solution | None, grid_before: GridWorld | None, grid_after: GridWorld, *,
           method: str = "auto", tol: float = 1e-10) -> Solution:
    """The optimal LMDP solution of ``grid_after``, re-using ``previous`` (of ``grid_before``) where it can."""
    import lmdp

    model = grid_after.to_lmdp()
    if previous is not None and grid_before is not None and hasattr(lmdp, "resolve"):
        return lmdp.resolve(previous, model, states=grid_before.state_map(grid_after))
    return lmdp.solve(model, method=method, tol=tol)
