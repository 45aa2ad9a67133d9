"""The log-domain basis solves on a Dask cluster, in blocks of columns (:func:`lmdp.distributed.solve_basis_on`)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from ..model import LMDP
from ._common import Notify, Raw, sources
from .exact import Exact
from .truncated import Truncated

__all__ = ["OnDask", "compute"]


@dataclass(frozen=True)
class OnDask:
    """Solve the basis in blocks of columns on the workers of a Dask cluster.

    The log system travels to every worker once and each block is solved where it lands, with
    the same compiled kernel as on one machine: the result equals the local ``stable`` one.
    Nothing of Dask is imported until a presolve runs with this strategy.

    Parameters
    ----------
    client : distributed.Client
    keep : {"gather", "dask"}
        Bring the basis back (default), or leave it in the workers' memory as a
        :class:`dask.array.Array` (``Basis.log_Z_N``): blends then run on the cluster, and
        :meth:`lmdp.Basis.gather` brings it back later.
    blocks : int, optional
        The number of blocks of columns (default four per worker thread).
    truncation : Truncated, optional
        Solve the truncated basis instead of the exact one (kept as entries when gathered).

    Examples
    --------
    .. code-block:: python

        from lmdp.distributed import cluster

        with cluster(workers=8) as client:
            basis = lmdp.presolve(model, lmdp.OnDask(client, truncation=lmdp.Truncated(margin=50)))
    """

    client: Any
    keep: str = "gather"
    blocks: Optional[int] = None
    truncation: Optional[Truncated] = None

    def __post_init__(self):
        if self.client is None:
            raise ValueError("OnDask needs a distributed.Client")
        if not callable(getattr(self.client, "scatter", None)) or not callable(getattr(self.client, "submit", None)):
            raise TypeError(f"OnDask needs a distributed.Client, got {type(self.client).__name__}")
        if self.keep not in ("gather", "dask"):
            raise ValueError(f"keep must be 'gather' or 'dask', got {self.keep!r}")
        if self.truncation is not None and not isinstance(self.truncation, Truncated):
            raise TypeError(f"truncation must be an lmdp.Truncated, got {type(self.truncation).__name__}")

    def _solve(self, model: LMDP, Q_T: np.ndarray | None, *, tol: float, workers: int | None,
               notify: Notify) -> Raw:
        from ..distributed import solve_basis_on

        if workers is not None:
            raise ValueError("workers= sets the local threads; an OnDask presolve runs on the cluster's workers")
        cut = self.truncation
        if cut is not None:
            ptr, rows, logb, hops, floor, missed = cut._inputs(model, Q_T, tol)
        else:
            (ptr, rows, logb), hops, floor, missed = sources(model, Q_T), None, None, 0
        res = solve_basis_on(self.client, model.log_system, ptr, rows, logb, tol=tol, max_hops=hops, floor=floor,
                             dense=cut is None or self.keep == "dask", blocks=self.blocks, keep=self.keep,
                             callback=notify)
        return Raw(res.log_X, Exact("stable") if cut is None else cut, "stable", int(res.sweeps),
                   int(res.unconverged) + missed, int(res.entries), len(self.client.nthreads()), tuple(res.inputs))


def compute(x) -> np.ndarray:
    """A dask result as a NumPy array, with the loss of a block (and of what it needs) said plainly."""
    from concurrent.futures import CancelledError

    from ..distributed import PresolveError

    for attempt in range(3):  # a computation caught by a worker's death is cancelled: run it again
        try:
            return np.asarray(x.compute())
        except CancelledError as e:
            if attempt == 2:
                raise PresolveError(f"the basis kept on the Dask cluster lost blocks it cannot recompute ({e}); "
                                    "presolve again") from e
            time.sleep(0.5 * (attempt + 1))
    raise AssertionError("unreachable")  # pragma: no cover
