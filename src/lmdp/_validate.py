"""Input checks shared by the models (LMDP, MDP, MarkovChain): one wording for every error."""

from __future__ import annotations

from typing import Union

import numpy as np
import scipy.sparse as sp

#: What an ``rng=`` keyword takes (SPEC 7): a seed, a SeedSequence, a Generator, or None.
RngLike = Union[None, int, np.integer, np.random.SeedSequence, np.random.Generator]

#: Rows of a transition matrix must sum to one within this tolerance.
ROW_SUM_TOL = 1e-9


def first(items, k: int = 5) -> str:
    """The first ``k`` indices of ``items``, comma-separated (for error messages)."""
    return ", ".join(str(int(i)) for i in np.asarray(items).ravel()[:k])


def as_csr(P, name: str, shape: tuple[int, int] | None = None) -> sp.csr_matrix:
    """``P`` as canonical float64 CSR: sorted indices, no duplicates, no stored zeros."""
    try:
        raw = P.data if sp.issparse(P) else np.asarray(P)
    except (TypeError, ValueError):
        raw = None  # reported below
    if raw is not None and np.iscomplexobj(raw) and np.any(np.imag(raw) != 0):
        raise ValueError(f"{name} has complex entries: it must be real")
    if sp.issparse(P):
        M = sp.csr_matrix(P, dtype=np.float64, copy=True)
    else:
        try:
            arr = np.asarray(P, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be a scipy.sparse matrix or a 2-D array of numbers: {exc}") from None
        if arr.ndim != 2:
            raise ValueError(f"{name} must be 2-D, got an array of shape {arr.shape}")
        M = sp.csr_matrix(arr)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"{name} must be square, got shape {M.shape}")
    if shape is not None and M.shape != shape:
        raise ValueError(f"{name} has shape {M.shape}, expected {shape}")
    M.sum_duplicates()
    M.eliminate_zeros()  # the pattern is where the matrix is nonzero, not what happens to be stored
    M.sort_indices()
    return M


def input_eps(P) -> float:
    """The machine epsilon of ``P``'s own floating dtype (float64's for integers and objects)."""
    dt = getattr(P, "dtype", None)
    if dt is None:
        try:
            dt = np.asarray(P).dtype
        except (TypeError, ValueError):
            dt = None
    if dt is not None and np.issubdtype(dt, np.floating):
        return float(np.finfo(dt).eps)
    return float(np.finfo(np.float64).eps)


def check_stochastic(P: sp.csr_matrix, name: str = "P", eps: float | None = None) -> None:
    """Raise ValueError naming the first bad entries unless ``P`` (canonical CSR) is row-stochastic.

    ``eps`` is the precision the probabilities were given in (:func:`input_eps`): rows must sum
    to one within ``max(ROW_SUM_TOL, 4 * longest row * eps)``, and rows given in less than
    double precision (float32: 1/3 is 0.3333333433) are then divided by their sums once, so that
    the float64 model is stochastic to double precision.
    """
    data = P.data
    rows = np.repeat(np.arange(P.shape[0]), np.diff(P.indptr))
    for what, mask in (("NaN", np.isnan(data)), ("infinite", np.isinf(data)), ("negative", data < 0)):
        k = np.flatnonzero(mask)
        if k.size:
            raise ValueError(
                f"{name} has {k.size} {what} probabilities, first at (row, col) "
                + ", ".join(f"({i}, {j})" for i, j in zip(rows[k[:5]], P.indices[k[:5]]))
            )
    sums = np.bincount(rows, weights=data, minlength=P.shape[0])
    eps64 = float(np.finfo(np.float64).eps)
    eps = eps64 if eps is None else max(float(eps), eps64)
    longest = int(np.diff(P.indptr).max(initial=1))
    tol = max(ROW_SUM_TOL, 4.0 * longest * eps)
    bad = np.flatnonzero(np.abs(sums - 1.0) > tol)
    if bad.size:
        raise ValueError(
            f"{name} is not row-stochastic: {bad.size} rows do not sum to 1 (tolerance {tol:g}), "
            f"first: {first(bad)} (sums {', '.join(f'{s:.12g}' for s in sums[bad[:5]])})"
        )
    if eps > eps64 and data.size:
        P.data /= sums[rows]


def check_mask(mask, n: int, name: str = "terminal") -> np.ndarray:
    """A read-only boolean mask of shape ``(n,)`` from bools or 0/1 numbers.

    Entries that are not bools or numbers (strings, objects) are a TypeError; a wrong shape or
    numbers other than 0 and 1 a ValueError.
    """
    t = np.asarray(mask)
    if t.shape != (n,):
        raise ValueError(f"{name} must be a boolean mask of shape ({n},), got shape {t.shape}")
    if t.dtype != np.bool_:
        if not np.issubdtype(t.dtype, np.number):
            raise TypeError(f"{name} must be a boolean mask (True for {name} states), got an array of {t.dtype}")
        if not np.isin(t, (0, 1)).all():
            raise ValueError(f"{name} must be a boolean mask (True for {name} states)")
        t = t.astype(bool)
    t = t.copy()
    t.setflags(write=False)
    return t


def positions(P: sp.csr_matrix, S: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Index into ``P.data`` of each entry of ``S`` (both canonical CSR) and whether P has it."""
    n = np.int64(P.shape[1])
    keyP = np.repeat(np.arange(P.shape[0], dtype=np.int64), np.diff(P.indptr)) * n + P.indices
    keyS = np.repeat(np.arange(S.shape[0], dtype=np.int64), np.diff(S.indptr)) * n + S.indices
    pos = np.searchsorted(keyP, keyS)
    posc = np.minimum(pos, max(keyP.size - 1, 0))
    found = (keyP.size > 0) & (keyP[posc] == keyS) if keyS.size else np.zeros(0, dtype=bool)
    return posc, np.asarray(found, dtype=bool)


def check_number(name: str, v, lo: float, hi: float, *, lo_open: bool = False, kind: str = "a number",
                 rule: str | None = None) -> float:
    """``v`` as a float in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``).

    What ``float`` does not take (None, a list) and a bool are a TypeError naming it; a string
    that is not a number, a number out of the interval or NaN a ValueError (as ``float("x")``).
    The messages say "``name`` must be ``kind``" (a wrong type) and "``name`` must be ``rule``"
    (out of range; default "in [lo, hi]").
    """
    if isinstance(v, (bool, np.bool_)):
        raise TypeError(f"{name} must be {kind}, got {v!r}")
    try:
        x = float(v)
    except TypeError:
        raise TypeError(f"{name} must be {kind}, got {v!r} ({type(v).__name__})") from None
    except ValueError:
        raise ValueError(f"{name} must be {kind}, got {v!r}") from None
    if not (lo < x <= hi if lo_open else lo <= x <= hi):
        shown = rule if rule is not None else f"in {'(' if lo_open else '['}{lo}, {hi}]"
        raise ValueError(f"{name} must be {shown}, got {v!r}")
    return x


def check_mdp(mdp, what: str):
    """``mdp`` if it is an :class:`lmdp.MDP`, else a TypeError saying how to build one (``what``: the caller)."""
    from .mdp import MDP

    if not isinstance(mdp, MDP):
        raise TypeError(
            f"{what} needs an lmdp.MDP, got {type(mdp).__name__}; build one with lmdp.MDP(P, R, terminal, "
            "discount=...) or lmdp.from_gymnasium(env)"
        )
    return mdp


def check_tol(name: str, v) -> float:
    """``v`` as a positive finite float: a bool or a non-number is a TypeError, a number that
    is not positive and finite (0, -1, NaN, inf) or a string that is no number a ValueError."""
    x = check_number(name, v, 0.0, np.inf, lo_open=True, kind="a positive number", rule="a positive number")
    if not np.isfinite(x):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    return x


def check_count(name: str, v, lo: int) -> int:
    """``v`` as an int ``>= lo``: not an integer type (a float, even ``2.0``, a bool) is a
    TypeError naming it, an integer below ``lo`` a ValueError."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise TypeError(f"{name} must be an integer >= {lo}, got {v!r} ({type(v).__name__})")
    if v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def check_state(name: str, s, n: int) -> int:
    """``s`` as a state index in ``[0, n)``: an integer (Python or numpy, or a 0-d integer array).

    Floats (even ``2.0``), bools, None and NaN are a ``TypeError``: a state is never rounded or
    taken from a truth value. Negative indices are a ``ValueError`` like any other index out of
    range, never counted from the end.
    """
    if isinstance(s, np.ndarray) and s.ndim == 0:
        s = s[()]
    if isinstance(s, (bool, np.bool_)) or not isinstance(s, (int, np.integer)):
        raise TypeError(f"{name} must be an integer state index, got {s!r} ({type(s).__name__})")
    if not 0 <= s < n:
        raise ValueError(f"{name} {int(s)} is out of range: states are numbered 0 to {n - 1}")
    return int(s)


def rng_or_seed(rng, seed, *, where: str, stacklevel: int = 3, default=None):
    """``rng``, or the deprecated ``seed=`` given in its place (a DeprecationWarning; a TypeError
    for both). For functions that need the value itself (an integer seed for a title, a
    ``SeedSequence``) rather than :func:`resolve_rng`'s Generator. ``default`` is the
    function's own default of ``rng`` (e.g. 0), which a ``seed=`` replaces."""
    if seed is None:
        return rng
    if rng is not None and not (default is not None and type(rng) is type(default) and rng == default):
        raise TypeError(f"{where}: give rng= only (seed= is its deprecated name)")
    import warnings

    warnings.warn(f"{where}: seed= is deprecated, use rng= (a seed or a numpy.random.Generator)",
                  DeprecationWarning, stacklevel=stacklevel)
    return seed


def resolve_rng(rng=None, seed=None, *, where: str) -> np.random.Generator:
    """``numpy.random.default_rng(rng)``: the ``rng`` keyword of SPEC 7 (None, an int seed, a
    SeedSequence or a Generator), with the older ``seed=`` keyword folded in (DeprecationWarning).

    ``where`` names the function in the messages.
    """
    rng = rng_or_seed(rng, seed, where=where, stacklevel=4)
    if isinstance(rng, (bool, np.bool_)) or not (rng is None or isinstance(rng, (int, np.integer, np.random.Generator,
                                                                                  np.random.SeedSequence))):
        raise TypeError(f"{where}: rng must be None, an integer seed, a SeedSequence or a numpy.random.Generator, "
                        f"got {type(rng).__name__}")
    if isinstance(rng, (int, np.integer)) and rng < 0:
        raise ValueError(f"{where}: a seed must be >= 0, got {rng}")
    return np.random.default_rng(rng)


def seed_of(gen: np.random.Generator) -> int:
    """A 63-bit integer seed drawn from ``gen``, for compiled loops with a generator of their own."""
    return int(gen.integers(0, 2**63 - 1))
