"""What a change of an LMDP is, for the incremental updates (:func:`lmdp.resolve`,
:meth:`lmdp.Basis.updated`, :meth:`lmdp.DefaultRepresentation.update`): the state numbering
after it and the states whose equation of (3.1.20) differs.

A changed model comes with ``states``: an int array of length ``old.n_states``, ``states[i]``
the new index of old state ``i`` or ``-1`` where the state was removed (None: the same
numbering). New states are those of the new model that no old state maps to.
:func:`check_states` checks it; :func:`compare` finds the changed states (one compiled pass
over the rows of both models).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import ArrayLike

from .model import LMDP

__all__ = ["Change", "check_states", "compare"]


def check_states(states: ArrayLike | None, n_old: int, n_new: int, *,
                 dtype_error: type[Exception] = ValueError) -> np.ndarray:
    """``states`` as a contiguous int64 array ``new_of_old``, checked.

    Length ``n_old``, values in ``[-1, n_new)``, no new index twice; None is the identity,
    which needs ``n_old == n_new``. An array that does not hold integers raises
    ``dtype_error`` (:func:`lmdp.resolve` documents a TypeError there, the updates of a basis
    and of a default representation a ValueError); every other mistake a ValueError.
    """
    return _checked(states, n_old, n_new, dtype_error)[0]


def _checked(states, n_old: int, n_new: int, dtype_error) -> tuple[np.ndarray, np.ndarray]:
    """:func:`check_states` and the inverse map ``old_of_new`` (-1: a new state)."""
    if states is None:
        if n_old != n_new:
            raise ValueError(f"the changed model has {n_new} states and the previous one {n_old}: give states= (an "
                             f"int array of length {n_old}, the new index of each old state or -1 where it was "
                             "removed)")
        ident = np.arange(n_old, dtype=np.int64)
        return ident, ident.copy()
    s = np.asarray(states)
    if s.size and (s.dtype == np.bool_ or not np.issubdtype(s.dtype, np.integer)):
        raise dtype_error(f"states must be an int array (integer state indices: the new index of each old state, -1 "
                          f"where it was removed), got an array of {s.dtype}")
    if s.shape != (n_old,):
        raise ValueError(f"states must be an int array of shape ({n_old},) (one entry per old state: its new index, "
                         f"-1 where it was removed), got shape {s.shape}")
    s = np.ascontiguousarray(s, dtype=np.int64)
    if s.size and (s.min() < -1 or s.max() >= n_new):
        bad = np.flatnonzero((s < -1) | (s >= n_new))
        raise ValueError(f"states must hold new indices in [0, {n_new}) or -1 (removed): {bad.size} do not, first "
                         f"states[{int(bad[0])}] = {int(s[bad[0]])}")
    inv, twice = _invert(s, n_new)
    if twice >= 0:
        raise ValueError(f"states must be one to one: it maps two old states to the same new state {twice}")
    return s, inv


@dataclass(frozen=True)
class Change:
    """A change from ``old`` to ``new``.

    ``new_of_old`` (length old n) and ``old_of_new`` (length new n) map the states (-1: none);
    ``changed_old`` / ``changed_new`` are masks of the states whose equation differs, in the
    old and the new numbering: removed or added states, states that became or stopped being
    terminal, states whose reward is not the same to the last bit, and non-terminal states
    whose row of ``P`` (``log Lambda`` with the transition rewards of 3.2.4; columns through
    the mapping) is not the same to the last bit. A basis task's equation has no terminal
    rewards: its update looks at the non-terminal states of the masks only.
    """

    new_of_old: np.ndarray
    old_of_new: np.ndarray
    changed_old: np.ndarray
    changed_new: np.ndarray


def compare(old: LMDP, new: LMDP, states: ArrayLike | None = None, *,
            dtype_error: type[Exception] = ValueError, rows: np.ndarray | None = None) -> Change:
    """The :class:`Change` from ``old`` to ``new`` (``states`` and ``dtype_error`` as :func:`check_states`).

    Another temperature changes every coefficient ``q_i Lambda_ij``: every state is changed.
    ``rows``, when the caller knows that only these new states can differ (those next to the
    changed cells of a grid: :meth:`lmdp.LocalHierarchicalLMDP.update`): only they are compared,
    the others are taken as unchanged (new states, with no old one, are always changed).
    """
    identity = states is None
    new_of_old, old_of_new = _checked(states, old.n_states, new.n_states, dtype_error)
    if old.temperature != new.temperature:
        changed_new = np.ones(new.n_states, dtype=bool)
    elif identity and new is old:
        changed_new = np.zeros(new.n_states, dtype=bool)
    else:
        if old.transition_rewards is None and new.transition_rewards is None:
            o_val, n_val = old.P.data, new.P.data
        else:
            o_val, n_val = old.log_Lambda_data, new.log_Lambda_data
        which = np.arange(new.n_states, dtype=np.int64) if rows is None else np.asarray(rows, dtype=np.int64)
        changed_new = _changed_states(old.P.indptr, old.P.indices, o_val, new.P.indptr, new.P.indices, n_val,
                                      old.rewards, new.rewards, old.terminal, new.terminal, new_of_old, old_of_new,
                                      identity, which)
    return _change_of(new_of_old, old_of_new, changed_new)


def _change_of(new_of_old: np.ndarray, old_of_new: np.ndarray, changed_new: np.ndarray) -> Change:
    """The :class:`Change` of the maps and the mask of the new states compared and found changed
    (``changed_new``, written in place: every new state without an old one is changed too):
    ``changed_old`` the removed old states and those whose new state changed (one compiled pass
    over each)."""
    return Change(new_of_old, old_of_new, _change_masks(new_of_old, old_of_new, changed_new), changed_new)


# ---------------------------------------------------------------------------- compiled loops
@njit(cache=True, nogil=True)
def _change_masks(new_of_old, old_of_new, changed_new):
    """:func:`_change_of`'s pass: ``changed_new[s] |= old_of_new[s] < 0``, then the old mask
    (removed, or mapped onto a changed new state)."""
    for s in range(changed_new.size):
        if old_of_new[s] < 0:
            changed_new[s] = True
    changed_old = np.empty(new_of_old.size, np.bool_)
    for o in range(new_of_old.size):
        s = new_of_old[o]
        changed_old[o] = s < 0 or changed_new[s]
    return changed_old


@njit(cache=True, nogil=True)
def _invert(states, n_new):
    """``inv[s]``: the old state that became new state ``s`` (-1: a new state); ``(inv, -1)``, or
    ``(inv, s)`` for the first new state ``s`` that two old states map onto."""
    inv = np.full(n_new, -1, np.int64)
    for i in range(states.size):
        s = states[i]
        if s >= 0:
            if inv[s] >= 0:
                return inv, s
            inv[s] = i
    return inv, -1


@njit(cache=True, nogil=True)
def _changed_states(optr, oind, oval, nptr, nind, nval, o_r, n_r, o_term, n_term, states, inv, identity, rows):
    """Mask of the new model's states that differ from their old counterparts (or have none),
    looking at the new states ``rows`` only (the others: False).

    ``states[i]`` is the new index of old state ``i`` (-1: removed; unused with ``identity``),
    ``inv`` its inverse; ``oval``/``nval`` the entries compared (``P`` or ``log Lambda``). Rows
    are compared entry by entry (a numbering that keeps the order of the columns), else as sets
    of (mapped column, value).
    """
    n_new = nptr.size - 1
    changed = np.zeros(n_new, np.bool_)
    stamp = np.full(0, -1, np.int64)  # for the comparison as sets: made at its first use
    val = np.empty(0)
    for s in rows:
        o = s if identity else inv[s]
        if o < 0 or n_term[s] != o_term[o] or n_r[s] != o_r[o]:
            changed[s] = True
            continue
        if n_term[s]:
            continue  # absorbing in both, same reward
        lo, hi = optr[o], optr[o + 1]
        if nptr[s + 1] - nptr[s] != hi - lo:
            changed[s] = True
            continue
        d = nptr[s] - lo
        same = True
        for e in range(lo, hi):
            j = oind[e] if identity else states[oind[e]]
            if j != nind[e + d] or oval[e] != nval[e + d]:
                same = False
                break
        if same or identity:
            changed[s] = not same
            continue
        same = True  # the numbering reorders the columns: compare as sets
        if stamp.size == 0:
            stamp = np.full(n_new, -1, np.int64)
            val = np.empty(n_new)
        for e in range(lo, hi):
            j = states[oind[e]]
            if j < 0:  # a successor was removed
                same = False
                break
            stamp[j] = s
            val[j] = oval[e]
        if same:
            for e in range(nptr[s], nptr[s + 1]):
                j = nind[e]
                if stamp[j] != s or val[j] != nval[e]:
                    same = False
                    break
        changed[s] = not same
    return changed
