"""Import tabular models from other libraries: gymnasium's toy-text environments.

gymnasium is an optional extra (``pip install lmdp[gym]``). Nothing here imports it: an
environment is read through its model ``env.unwrapped.P``, the dictionary that FrozenLake,
CliffWalking and Taxi keep, ``P[s][a] = [(prob, next_state, reward, terminated), ...]``.
"""

from __future__ import annotations

import operator
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
import scipy.sparse as sp

from ._validate import first as _first
from .mdp import MDP

__all__ = ["from_gymnasium", "start_distribution"]


def _model_of(env):
    """``env.unwrapped.P`` (or ``env.P``), or a ValueError saying why there is none."""
    base = getattr(env, "unwrapped", env)
    P = getattr(base, "P", None)
    name = type(base).__name__
    if P is None:
        raise ValueError(
            f"{name} has no tabular model: from_gymnasium needs env.unwrapped.P, the toy-text dictionary "
            "P[s][a] = [(prob, next_state, reward, terminated), ...] (FrozenLake, CliffWalking, Taxi); "
            "environments without one (Blackjack, Atari, continuous control) cannot be imported"
        )
    if not isinstance(P, Mapping):
        raise TypeError(
            f"{name}.P is a {type(P).__name__}, not a dictionary P[s][a] = [(prob, next_state, reward, terminated), ...]"
        )
    return base, P, name


def _space_size(space, what: str, fallback: int) -> int:
    n = getattr(space, "n", None)
    if n is None:
        return fallback
    try:
        return operator.index(n)
    except TypeError:
        raise TypeError(f"the {what} space must be Discrete (an integer n), got n={n!r}") from None


def _index(x, what: str) -> int:
    try:
        return operator.index(x)
    except TypeError:
        raise TypeError(f"{what} must be an integer, got {x!r}") from None


def start_distribution(env: Any) -> np.ndarray | None:
    """The start-state distribution of a toy-text environment, or None if it does not say.

    Parameters
    ----------
    env : gymnasium.Env
        FrozenLake, CliffWalking and Taxi keep it in ``env.unwrapped.initial_state_distrib``.

    Returns
    -------
    ndarray of float, shape (S,), or None

    Examples
    --------
    >>> class Env:  # any object with a toy-text model will do
    ...     P = {0: {0: [(1.0, 0, 0.0, True)]}}
    ...     initial_state_distrib = [1.0]
    >>> start_distribution(Env()).tolist()
    [1.0]
    """
    base = getattr(env, "unwrapped", env)
    d = getattr(base, "initial_state_distrib", None)
    if d is None:
        return None
    d = np.array(d, dtype=np.float64).ravel()
    if d.size == 0 or np.any(d < 0) or not np.isfinite(d).all() or abs(d.sum() - 1.0) > 1e-9:
        raise ValueError("initial_state_distrib is not a probability distribution")
    return d


def from_gymnasium(env: Any, *, discount: float = 1.0) -> MDP:
    """The MDP of a tabular gymnasium environment (FrozenLake, CliffWalking, Taxi).

    Parameters
    ----------
    env : gymnasium.Env or any object with ``unwrapped.P`` (or ``P``)
        ``P[s][a]`` is a list of ``(prob, next_state, reward, terminated)`` for every state
        ``s`` and action ``a``; wrappers (TimeLimit, OrderEnforcing, ...) are looked through.
    discount : float, optional
        Discount factor of the MDP, ``0 < gamma <= 1``. Default 1 (total reward until the
        episode ends, the environments' own criterion).

    Returns
    -------
    MDP
        ``S = observation_space.n`` states and ``A = action_space.n`` actions, with per-transition
        rewards ``R[a][s, s']``.

    Raises
    ------
    ValueError
        For an environment without a tabular model (Blackjack, Atari: no ``P``), a state or
        action missing from ``P``, a malformed entry, or a model the :class:`MDP` rejects
        (probabilities that do not sum to 1, non-finite rewards, or, undiscounted, states that
        cannot end and have a reward >= 0).

    Warns
    -----
    UserWarning
        When a state entered with ``terminated=True`` is also entered with ``terminated=False``
        from a state reachable from the start distribution (the import then ends the episode
        there in both cases; see the notes).

    Notes
    -----
    - *Duplicates.* Toy-text models list one entry per outcome, so the same next state can
      appear several times (FrozenLake's slippery moves into a wall); their probabilities are
      summed and their rewards averaged with the probabilities as weights, which keeps the
      expected reward ``R(s, a) = sum_s' P(s'|s, a) R(s, a, s')`` exact.
    - *Terminal states.* A state is terminal when some transition into it has ``terminated``
      set: the episode ends on entering it, the reward of that transition is kept, and the
      state is made absorbing with reward 0 (the MDP's convention, whatever ``P`` lists for
      it). Taxi also lists transitions into its terminal states with ``terminated=False``,
      from states where the passenger already sits at the destination; those are unreachable
      from the start distribution, so only reachable conflicts are warned about.
    - *Time limits.* ``TimeLimit`` truncation (FrozenLake 100 steps, Taxi 200) is not part
      of the model: the MDP is the untruncated problem.

    Examples
    --------
    A two-state chain (any object with ``P`` will do; gymnasium is not needed):

    >>> class Env:
    ...     P = {0: {0: [(0.5, 1, 1.0, True), (0.5, 0, 0.0, False)]}, 1: {0: [(1.0, 1, 0.0, True)]}}
    >>> m = from_gymnasium(Env(), discount=0.9)
    >>> m.n_states, m.n_actions, m.terminal.tolist(), float(m.R[0, 0])
    (2, 1, [False, True], 0.5)
    """
    base, P, name = _model_of(env)
    keys = [_index(s, "a state of P") for s in P]
    S = _space_size(getattr(base, "observation_space", None), "observation", max(keys, default=-1) + 1)
    if S < 1:
        raise ValueError(f"{name}.P has no states")
    missing = np.setdiff1d(np.arange(S), keys)
    if missing.size:
        raise ValueError(f"{name}.P has no entry for {missing.size} of the {S} states, first: {_first(missing)}")
    extra = [k for k in keys if not 0 <= k < S]
    if extra:
        raise ValueError(f"{name}.P has states outside [0, {S}): {_first(extra)}")
    first_row = P[next(iter(P))]
    if not isinstance(first_row, Mapping):
        raise TypeError(f"{name}.P[s] must be a dictionary of actions, got {type(first_row).__name__}")
    A = _space_size(getattr(base, "action_space", None), "action", len(first_row))
    if A < 1:
        raise ValueError(f"{name} has no actions")

    rows, cols, probs, rews = [], [], [], []
    into_terminal = np.zeros(S, dtype=bool)
    into_continuing = []  # (source, next) of transitions with terminated=False
    for s, acts in P.items():
        s = int(s)
        if not isinstance(acts, Mapping):
            raise TypeError(f"{name}.P[{s}] must be a dictionary of actions, got {type(acts).__name__}")
        for a in range(A):
            outcomes = acts.get(a)
            if outcomes is None:
                raise ValueError(f"{name}.P[{s}] has no entry for action {a} (actions are 0..{A - 1})")
            if len(outcomes) == 0:
                raise ValueError(f"{name}.P[{s}][{a}] is empty: every action needs at least one outcome")
            for entry in outcomes:
                try:
                    p, s2, r, term = entry
                except (TypeError, ValueError):
                    raise ValueError(
                        f"{name}.P[{s}][{a}] has {entry!r}; expected (prob, next_state, reward, terminated)"
                    ) from None
                s2 = _index(s2, f"the next state in {name}.P[{s}][{a}]")
                if not 0 <= s2 < S:
                    raise ValueError(f"{name}.P[{s}][{a}] moves to state {s2}, outside [0, {S})")
                rows.append(s * A + a)
                cols.append(s2)
                probs.append(float(p))
                rews.append(float(r))
                if float(p) > 0:
                    if term:
                        into_terminal[s2] = True
                    else:
                        into_continuing.append((s, s2))
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    probs = np.asarray(probs, dtype=np.float64)
    rews = np.asarray(rews, dtype=np.float64)
    if np.any(probs < 0) or not np.isfinite(probs).all():
        bad = np.flatnonzero((probs < 0) | ~np.isfinite(probs))
        raise ValueError(f"{name}.P has negative or non-finite probabilities, first in states {_first(rows[bad] // A)}")
    if not np.isfinite(rews).all():
        bad = np.flatnonzero(~np.isfinite(rews))
        raise ValueError(
            f"{name}.P has non-finite rewards, first in states {_first(rows[bad] // A)}; "
            "use a large finite penalty instead of -inf"
        )

    # sum duplicate (s, a, s') entries; rewards averaged with the probabilities as weights
    keys, inv = np.unique(rows * S + cols, return_inverse=True)
    p_sum = np.bincount(inv, weights=probs, minlength=keys.size)
    w_sum = np.bincount(inv, weights=probs * rews, minlength=keys.size)
    u_rows, u_cols = keys // S, keys % S
    with np.errstate(invalid="ignore", divide="ignore"):
        r_avg = np.where(p_sum > 0, w_sum / p_sum, 0.0)

    terminal = into_terminal
    _warn_conflicts(base, name, terminal, into_continuing, u_rows, u_cols, p_sum, A)
    # terminal states: absorbing, reward 0, whatever P lists for them; zero-probability outcomes dropped
    keep = ~terminal[u_rows // A] & (p_sum > 0)
    T = np.flatnonzero(terminal)
    t_rows = (T[:, None] * A + np.arange(A)).ravel()
    all_rows = np.concatenate([u_rows[keep], t_rows])
    all_cols = np.concatenate([u_cols[keep], np.repeat(T, A)])
    all_p = np.concatenate([p_sum[keep], np.ones(t_rows.size)])
    all_r = np.concatenate([r_avg[keep], np.zeros(t_rows.size)])
    P_list, R_list = [], []
    act = all_rows % A
    state = all_rows // A
    for a in range(A):
        m = act == a
        P_list.append(sp.csr_matrix((all_p[m], (state[m], all_cols[m])), shape=(S, S)))
        R_list.append(sp.csr_matrix((all_r[m], (state[m], all_cols[m])), shape=(S, S)))
    # a transition whose reward is exactly 0 is not stored in R: it is 0 by default
    for Ra in R_list:
        Ra.eliminate_zeros()
    return MDP(P_list, R_list, terminal, discount=discount)


def _warn_conflicts(base, name: str, terminal: np.ndarray, continuing: list, rows, cols, probs, A: int) -> None:
    """Warn when a terminal state is also entered with ``terminated=False`` from a reachable state."""
    if not continuing or not terminal.any():
        return
    S = terminal.size
    try:
        d0 = start_distribution(base)
    except ValueError:
        d0 = None
    if d0 is not None and d0.size == S and np.any((d0 > 0) & terminal):
        starts = np.flatnonzero((d0 > 0) & terminal)
        warnings.warn(
            f"{name}: start states {_first(starts)} are also entered with terminated=True, so the MDP makes them "
            "terminal (absorbing, value 0) although episodes begin there: its values from those states are not "
            "the environment's",
            UserWarning,
            stacklevel=3,
        )
    pairs = np.asarray(continuing, dtype=np.int64)
    start_states = np.zeros(S, bool) if d0 is None or d0.size != S else d0 > 0
    hit = terminal[pairs[:, 1]] & (~terminal[pairs[:, 0]] | start_states[pairs[:, 0]])
    if not hit.any():
        return
    sources = pairs[hit, 0]
    if d0 is not None and d0.size == S:
        # states reachable from the start without passing through a terminal state (a start state
        # counts as visited even if it is marked terminal)
        on = probs > 0
        G = sp.csr_matrix((np.ones(int(on.sum())), (rows[on] // A, cols[on])), shape=(S, S))
        seen = d0 > 0
        frontier = np.flatnonzero(seen)
        while frontier.size:
            nxt = np.unique(G[frontier].indices)
            new = nxt[~seen[nxt]]
            seen[new] = True
            frontier = new[~terminal[new]]
        sources = sources[seen[sources]]
    if sources.size:
        warnings.warn(
            f"{name}: {sources.size} transitions from reachable states enter a terminal state with "
            f"terminated=False (first from states {_first(np.unique(sources))}); the MDP ends the episode there "
            "as well",
            UserWarning,
            stacklevel=3,
        )
