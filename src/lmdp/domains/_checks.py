"""Parameter checks of the grid worlds and their generators: one wording for every message."""

from __future__ import annotations

import math
import operator


def number(name: str, value, *, allow_neg_inf: bool = False, minimum: float | None = None,
           positive: bool = False) -> float:
    """``value`` as a float, finite (or -inf where allowed) and within the stated bound."""
    if isinstance(value, bool):
        raise TypeError(f"{name} must be a number, got {value!r}")
    try:
        x = float(value)
    except TypeError:
        raise TypeError(f"{name} must be a number, got {value!r}") from None
    except ValueError:  # a string that is no number: a wrong value, as float("x") says
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if math.isnan(x) or x == math.inf or (x == -math.inf and not allow_neg_inf):
        allowed = "a finite number or -inf" if allow_neg_inf else "a finite number"
        raise ValueError(f"{name} must be {allowed}, got {value!r}")
    if minimum is not None and x < minimum:
        raise ValueError(f"{name} must be >= {minimum:g}, got {value!r}")
    if positive and x <= 0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    return x


def size(height, width) -> tuple[int, int]:
    """``(height, width)`` as positive integers."""
    try:
        h, w = operator.index(height), operator.index(width)
    except TypeError:
        raise TypeError(f"height and width must be integers, got {height!r} and {width!r}") from None
    if h < 1 or w < 1:
        raise ValueError(f"height and width must be positive, got {h} x {w}")
    return h, w


def cell(name: str, where, shape: tuple[int, int]) -> tuple[int, int]:
    """``(row, col)`` of a cell inside a grid of ``shape``."""
    try:
        r, c = (operator.index(x) for x in where)
    except TypeError:  # not iterable, or not integers
        raise TypeError(f"{name} must be a (row, col) pair of integers, got {where!r}") from None
    except ValueError:  # not two of them
        raise ValueError(f"{name} must be a (row, col) pair of integers, got {where!r}") from None
    if not (0 <= r < shape[0] and 0 <= c < shape[1]):
        raise ValueError(f"{name} {(r, c)} is outside the {shape[0]} x {shape[1]} grid")
    return r, c
