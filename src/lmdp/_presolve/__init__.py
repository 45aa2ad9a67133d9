"""The strategies of :func:`lmdp.presolve`, one module each (as SciPy keeps ``_isolve/<method>.py``).

- :mod:`.exact`: :class:`Exact`, the whole basis (one sparse LU and all right-hand sides,
  log-domain solves where ``z`` underflows).
- :mod:`.truncated`: :class:`Truncated`, each task solved on its region only (a hop radius, or a
  competitive margin against all tasks together).
- :mod:`.dask`: :class:`OnDask`, the log-domain solves in blocks of columns on a Dask cluster.
- :mod:`._common`: what they share (the right-hand sides by support, the result record).

Every strategy is a small immutable value with one method, ``_solve(model, Q_T, *, tol,
workers, notify) -> Raw``; :func:`lmdp.basis.presolve` checks the inputs, times the call and
turns the :class:`~lmdp._presolve._common.Raw` into a :class:`lmdp.Basis`.
"""

from __future__ import annotations

from .dask import OnDask
from .exact import Exact
from .truncated import Truncated

__all__ = ["Exact", "OnDask", "Truncated"]
