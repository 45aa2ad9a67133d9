"""What a change of an LMDP is, for the incremental updates: the state numbering after it and
the states whose equation of (3.1.20) differs.

A changed model comes with ``states``: an int array of length ``old.n_states``, ``states[i]``
the new index of old state ``i`` or ``-1`` where the state was removed (None: the same
numbering). New states are those of the new model that no old state maps to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from .model import LMDP

__all__ = ["Change", "check_states", "compare"]


def check_states(states: ArrayLike | None, n_old: int, n_new: int) -> np.ndarray:
    """``states`` as an int64 array ``new_of_old`` (length ``n_old``, values in ``[-1, n_new)``,
    no new index twice); None is the identity, which needs ``n_old == n_new``."""
    if states is None:
        if n_old != n_new:
            raise ValueError(f"the changed model has {n_new} states, the old one {n_old}: give states= (an int array "
                             f"of length {n_old}, the new index of each old state or -1 where it was removed)")
        return np.arange(n_old, dtype=np.int64)
    s = np.asarray(states)
    if s.shape != (n_old,) or not (np.issubdtype(s.dtype, np.integer) or s.size == 0):
        raise ValueError(f"states must be an int array of shape ({n_old},) (the new index of each old state, -1 "
                         f"where it was removed), got {s.dtype} of shape {s.shape}")
    s = s.astype(np.int64)
    bad = np.flatnonzero((s < -1) | (s >= n_new))
    if bad.size:
        raise ValueError(f"states must hold new indices in [0, {n_new}) or -1: {bad.size} do not, first at old "
                         f"state {int(bad[0])} ({int(s[bad[0]])})")
    kept = s[s >= 0]
    hits = np.bincount(kept, minlength=n_new)  # one pass, not a sort (np.unique)
    if kept.size and hits.max() > 1:
        dup = np.flatnonzero(hits > 1)
        raise ValueError(f"states maps two old states to the same new state {int(dup[0])}")
    return s


@dataclass(frozen=True)
class Change:
    """A change from ``old`` to ``new``.

    ``new_of_old`` (length old n) and ``old_of_new`` (length new n) map the states (-1: none);
    ``changed_old`` / ``changed_new`` are masks of the states whose equation differs, in the
    old and the new numbering: removed or added states, states that became or stopped being
    terminal, and non-terminal states whose reward or row of ``Lambda`` (``P`` with the
    transition rewards of 3.2.4, columns mapped) is not the same to the last bit. Terminal
    rewards are not part of the equation of a basis task and are ignored.
    """

    new_of_old: np.ndarray
    old_of_new: np.ndarray
    changed_old: np.ndarray
    changed_new: np.ndarray


def compare(old: LMDP, new: LMDP, states: ArrayLike | None = None) -> Change:
    """The :class:`Change` from ``old`` to ``new`` (``states`` as :func:`check_states`)."""
    n_old, n_new = old.n_states, new.n_states
    new_of_old = check_states(states, n_old, n_new)
    old_of_new = np.full(n_new, -1, dtype=np.int64)
    kept = np.flatnonzero(new_of_old >= 0)
    old_of_new[new_of_old[kept]] = kept
    changed_new = old_of_new < 0  # added states
    changed_old = new_of_old < 0  # removed states
    if old.temperature != new.temperature:
        changed_old[:] = True
        changed_new[:] = True
        return Change(new_of_old, old_of_new, changed_old, changed_new)
    # states kept: terminal status, and for non-terminal ones the reward and the row
    flip = old.terminal[kept] != new.terminal[new_of_old[kept]]
    both_N = kept[~old.terminal[kept] & ~new.terminal[new_of_old[kept]]]
    diff = np.zeros(n_old, dtype=bool)
    diff[kept[flip]] = True
    diff[both_N] |= old.rewards[both_N] != new.rewards[new_of_old[both_N]]
    # rows of Lambda: map the old rows of both_N into the new numbering and subtract
    L_old, L_new = old.Lambda, new.Lambda
    sel = np.zeros(n_old, dtype=bool)
    sel[both_N] = True
    rows = np.repeat(np.arange(n_old), np.diff(L_old.indptr))
    take = sel[rows]
    r, c, v = rows[take], L_old.indices[take], L_old.data[take]
    c_new = new_of_old[c]
    lost = c_new < 0  # an entry into a removed state
    diff[np.unique(r[lost])] = True
    keep = ~lost
    mapped = sp.csr_matrix((v[keep], (new_of_old[r[keep]], c_new[keep])), shape=(n_new, n_new))
    sel_new = np.zeros(n_new, dtype=bool)
    sel_new[new_of_old[both_N]] = True
    L_sel = sp.diags(sel_new.astype(np.float64)) @ L_new
    D = (mapped - L_sel).tocsr()
    D.eliminate_zeros()
    moved_new = np.flatnonzero(np.diff(D.indptr))
    diff[old_of_new[moved_new]] = True
    changed_old |= diff
    changed_new[new_of_old[kept]] |= diff[kept]
    return Change(new_of_old, old_of_new, changed_old, changed_new)
