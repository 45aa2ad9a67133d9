"""Every error and warning type of the library, in one place.

All are importable from the package root (``lmdp.FormatError``, ...) and, as before, from the
modules that raise them (``lmdp.io.FormatError``, ``lmdp.domains.MapError``, ...).

Besides these, the library raises the built-in types with one meaning each:

- :class:`TypeError`: an argument of the wrong type (a float where a count is expected, a bool
  where a number is expected, an MDP where an LMDP is expected);
- :class:`ValueError`: an argument of the right type with a wrong value (a negative count, a
  matrix that is not row-stochastic, a map that cannot be read). :class:`FormatError` and
  :class:`MapError` are ValueErrors;
- :class:`RuntimeError`: a computation that could not finish (:class:`PresolveError`,
  :class:`SweepError`).

The gymnasium environments raise ``lmdp.envs.InvalidActionError`` (a
:class:`gymnasium.error.InvalidAction` that is also a ValueError) for an action outside the
action space. It needs gymnasium (``pip install 'lmdp[gym]'``) and is therefore defined in
:mod:`lmdp.envs`; ``lmdp.errors.InvalidActionError`` is the same class, imported on first use.

Examples
--------
>>> import lmdp
>>> issubclass(lmdp.FormatError, ValueError), issubclass(lmdp.PresolveError, RuntimeError)
(True, True)
"""

from __future__ import annotations

__all__ = ["BlendWarning", "EmbeddingWarning", "FormatError", "MapError", "PresolveError", "SweepError"]


# ---------------------------------------------------------------------------- errors
class FormatError(ValueError):
    """A file that cannot be loaded: not an lmdp file, truncated, corrupted, too new, or the wrong kind.

    Raised by :func:`lmdp.load`. The message starts with the file's path. A subclass of ValueError.
    """


class MapError(ValueError):
    """A map that cannot be read, with the place where reading stopped.

    Raised by :class:`lmdp.GridWorld` (``from_text``, ``from_file``, ``builtin``). A subclass
    of ValueError.

    Parameters
    ----------
    reason : str
        What is wrong, without the location.
    source : str
        The file name (or ``"<text>"``, ``"maps/NAME.txt"``) the map came from.
    line, column : int or None
        1-based location; ``line`` counts every line of the file, comment lines included.
        None where the error has no single place (an empty map, a map without a goal).
    char : str or None
        The offending character, where there is one.

    Examples
    --------
    >>> from lmdp import GridWorld, MapError
    >>> try:
    ...     GridWorld.from_text("X.q$", source="maps/foo.txt")
    ... except MapError as exc:
    ...     print(exc)
    ...     print(exc.line, exc.column, exc.char)
    maps/foo.txt:1:3: unknown character 'q' (allowed: . # O $ X S)
    1 3 q
    """

    def __init__(
        self,
        reason: str,
        *,
        source: str,
        line: int | None = None,
        column: int | None = None,
        char: str | None = None,
    ):
        self.reason = reason
        self.source = source
        self.line = line
        self.column = column
        self.char = char
        where = ":".join(str(part) for part in (source, line, column) if part is not None)
        super().__init__(f"{where}: {reason}")


class PresolveError(RuntimeError):
    """A presolve of a basis could not finish: workers lost too often, the cluster gone, or the
    scheduler unreachable.

    Raised by the distributed presolves (``presolve(client=...)`` of the multitask and
    hierarchical LMDPs, :mod:`lmdp.distributed`).
    """


class SweepError(RuntimeError):
    """A sweep could not finish (a run's workers died too often, or the cluster went away).

    Raised by :mod:`lmdp.experiments.sweep` (``lmdp sweep``).
    """


# ---------------------------------------------------------------------------- warnings
class BlendWarning(UserWarning):
    """The task's terminal rewards lie outside the span of the basis (4.1.2): the blend is approximate.

    Issued by :class:`lmdp.MultitaskLMDP` when a task is solved as a blend of the basis.
    """


class EmbeddingWarning(UserWarning):
    """The policy decoded from an LMDP is far from the MDP's optimum (see :func:`lmdp.decode`):
    the embedding's temperature prices control too high (or too low) for the MDP's rewards."""


def __getattr__(name: str):
    if name == "InvalidActionError":  # needs gymnasium: defined in lmdp.envs, imported on first use
        from .envs.gridworld import InvalidActionError

        globals()[name] = InvalidActionError
        return InvalidActionError
    raise AttributeError(f"module 'lmdp.errors' has no attribute {name!r}")
