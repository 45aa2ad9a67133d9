"""The truncated basis: each task solved on its region only (a hop radius, or a competitive margin)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .._positive import solve_basis, solve_positive_system
from ..model import LMDP
from ._common import Notify, Raw, sources
from .._validate import check_count, check_tol

__all__ = ["Truncated"]


@dataclass(frozen=True)
class Truncated:
    """Solve each basis task only where it can matter, ``z = 0`` beyond: the basis is stored by
    its entries (:class:`lmdp.basis.SparseLogBasis`), 12 bytes each.

    Parameters
    ----------
    margin : float, optional
        Competitive truncation, in nats: solve task ``k`` only where its desirability is at
        least ``exp(-margin)`` times that of all basis tasks together, ``z_all = Z_N 1`` (one
        extra solve), and set it to 0 beyond. Each state keeps only the tasks that can matter
        there, so the cost follows the tasks' regions, not ``n K``. See Notes.
    radius : int, optional
        Truncate every task to the states within ``radius`` hops of its sources (the states
        that step into its terminal). The values near the boundary of a neighbourhood are
        slightly low (paths that leave it are cut).

    Notes
    -----
    At least one of ``margin`` and ``radius``; with both, a state must pass both tests.

    With ``margin``, task ``k``'s region grows from its terminal and a state joins it when a
    lower bound of ``z_k`` there is at least ``exp(-margin) z_all`` (first the bound of one
    sweep, then, for the states that failed, one update from the solved region). If beyond the
    region ``z_k <= c exp(-margin) z_all``, then ``0 <= z_k - z_k^trunc <= c exp(-margin) z_all``
    everywhere: the truncated paths are those that leave the region, and from there on ``z_k``
    is at most that fraction of ``z_all``. Since membership is tested on lower bounds, ``c`` is
    a small factor above 1 (2 to 4 measured on grid worlds). A blend with weights ``w >= 0``
    then has relative error at most ``c exp(-margin) K max(w) / min(w)``; for blends that put
    little weight near some states, :meth:`lmdp.MultitaskLMDP.solve_task` notices by its
    residual check and solves the task flat instead.

    Examples
    --------
    >>> import lmdp
    >>> model = lmdp.GridWorld.open(30, 30, goal=(0, 0)).to_lmdp()
    >>> basis = lmdp.presolve(model, lmdp.Truncated(radius=5))
    >>> basis.method, basis.truncated, basis.entries < model.N.size
    ('stable', True, True)
    """

    margin: Optional[float] = None
    radius: Optional[int] = None

    def __post_init__(self):
        if self.margin is None and self.radius is None:
            raise ValueError("Truncated needs margin= (nats) or radius= (hops)")
        if self.radius is not None:
            object.__setattr__(self, "radius", check_count("radius", self.radius, 0))
        if self.margin is not None:
            if isinstance(self.margin, (str, complex)) or not np.isrealobj(self.margin):
                raise TypeError(f"margin must be a positive number of nats, got {self.margin!r}")
            object.__setattr__(self, "margin", check_tol("margin", self.margin))

    @property
    def label(self) -> str:
        """``"radius R"`` or ``"margin M"`` (the radius first when both are set)."""
        return f"radius {self.radius}" if self.radius is not None else f"margin {self.margin:g}"

    def _inputs(self, model: LMDP, Q_T: np.ndarray | None, tol: float):
        """The tasks' sources, the hop limit, the margin's floor of ``log z`` and the unconverged
        count of its solve of all tasks together (shared with :class:`lmdp.OnDask`)."""
        s = model.log_system
        ptr, rows, logb = sources(model, Q_T)
        floor, missed = None, 0
        if self.margin is not None:
            logb_all = np.full(s.logb.size, -np.inf)
            np.logaddexp.at(logb_all, rows, logb)
            z_all = solve_positive_system(s.indptr, s.indices, s.logdata, logb_all, tol=tol)
            floor = z_all.log_x - self.margin
            missed = 0 if z_all.converged else 1
        hops = None if self.radius is None else min(self.radius, s.logb.size)  # no path has more hops than states
        return ptr, rows, logb, hops, floor, missed

    def _solve(self, model: LMDP, Q_T: np.ndarray | None, *, tol: float, workers: int | None,
               notify: Notify) -> Raw:
        ptr, rows, logb, hops, floor, missed = self._inputs(model, Q_T, tol)
        res = solve_basis(model.log_system, ptr, rows, logb, tol=tol, max_hops=hops, floor=floor, dense=False,
                          workers=workers, callback=notify)
        return Raw(res.log_X, self, "stable", int(res.sweeps), int(res.unconverged) + missed, int(res.entries))
