"""The one callback protocol of the library: ``callback(progress) -> bool | None``.

Every long computation that takes ``callback=`` (the solvers, the basis presolve, the learners,
the essay's experiment, sweeps) calls it with a :class:`Progress` as it goes. Returning True
asks the computation to stop early where it can (the solvers and the learners say so in their
results: ``converged=False``, fewer episodes); elsewhere the return value is ignored.

Callbacks of the older two-argument forms (``callback(k, value)`` of ``solve`` and
``callback(done, total)`` of the rest) still work, with a ``DeprecationWarning``.
"""

from __future__ import annotations

import inspect
import math
import warnings
from dataclasses import dataclass
from typing import Callable, Literal, Optional

__all__ = ["Progress", "Callback", "notifier"]


@dataclass(frozen=True)
class Progress:
    """What a computation reports to its callback.

    Attributes
    ----------
    stage : str
        What is running: ``"solve"``, ``"presolve"``, ``"q_learning"``, ``"z_learning"``,
        ``"paper"``, ``"sweep"``, ...
    done : int
        Units done so far: iterations (sweeps, Newton steps), blocks of basis columns, episodes,
        samples, runs.
    total : int or None
        Units planned (``max_iter`` for the solvers), or None where it is open.
    value : float
        The computation's convergence measure where it has one (a solver's change or residual),
        else NaN.
    detail : str
        More on the stage, e.g. the method of a solver or of a run of the experiment.
    """

    stage: str
    done: int
    total: Optional[int] = None
    value: float = math.nan
    detail: str = ""

    @property
    def fraction(self) -> float:
        """``done / total`` (NaN when the total is open)."""
        return self.done / self.total if self.total else math.nan


Callback = Callable[[Progress], Optional[bool]]


def _positional_arity(fn) -> int:
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return 1
    n = 0
    for p in sig.parameters.values():
        if p.kind is p.VAR_POSITIONAL:
            return 1
        if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is p.empty:
            n += 1
    return n


def notifier(callback, stage: str, *, legacy: Literal["total", "value"] = "total",
             detail: str = "") -> Callable[..., bool]:
    """``notify(done, total=None, value=nan) -> bool`` that calls ``callback`` with a Progress.

    ``None`` gives a no-op returning False. A callable of two required positional arguments is
    the older form: it gets ``(done, total)`` or, with ``legacy="value"``, ``(done, value)``
    (``solve``'s form), and a ``DeprecationWarning`` once.
    """
    if callback is None:
        return lambda done, total=None, value=math.nan: False
    if not callable(callback):
        raise TypeError(f"callback must be callable, got {type(callback).__name__}")
    if _positional_arity(callback) == 2:
        warnings.warn(
            "a callback of two arguments is deprecated: take one lmdp.Progress (fields stage, done, total, "
            "value, detail)", DeprecationWarning, stacklevel=3)

        def notify_legacy(done, total=None, value=math.nan) -> bool:
            return bool(callback(done, value if legacy == "value" else total))

        return notify_legacy

    def notify(done, total=None, value=math.nan) -> bool:
        return bool(callback(Progress(stage, int(done), None if total is None else int(total), float(value), detail)))

    return notify
