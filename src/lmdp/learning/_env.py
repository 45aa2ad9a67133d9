"""What the learning loops share: turning a domain into an MDP, sampling a CSR row, greedy paths."""

from __future__ import annotations

import numpy as np
from numba import njit

from .._kernels import draw_entry as sample_row  # noqa: F401 - the loops' name for it
from .._validate import RngLike, check_count, check_number, check_state, resolve_rng, rng_or_seed
from ..mdp import MDP


def as_mdp(env, start: int | None) -> tuple[MDP, int]:
    """``(mdp, start)`` from an MDP (``start`` required) or a domain with ``to_mdp()`` and ``start``."""
    if isinstance(env, MDP):
        mdp = env
    elif hasattr(env, "to_mdp"):
        mdp = env.to_mdp()
        if start is None:
            start = getattr(env, "start", None)
    else:
        raise TypeError(f"expected an MDP or a domain with to_mdp(), got {type(env).__name__}")
    if start is None:
        raise ValueError("no start state: pass start= (the map has no 'X')")
    start = check_state("start", start, mdp.n_states)
    if mdp.terminal[start]:
        raise ValueError(f"start state {start} is terminal")
    return mdp, start


@njit(cache=True)
def greedy_path(indptr, indices, cum, terminal, Q, start, buf):
    """Follow ``argmax Q`` and the most likely successor from ``start`` into ``buf``.

    Stops at a terminal state or when a state repeats (a greedy loop). Returns the length.
    """
    S, A = Q.shape
    seen = np.zeros(S, np.bool_)
    s = start
    n = 0
    while True:
        buf[n] = s
        n += 1
        if terminal[s] or seen[s] or n > S:
            break
        seen[s] = True
        best = 0
        for a in range(1, A):
            if Q[s, a] > Q[s, best]:
                best = a
        row = s * A + best
        t_best = indptr[row]
        p_best = -1.0
        prev = 0.0
        for t in range(indptr[row], indptr[row + 1]):
            p = cum[t] - prev
            prev = cum[t]
            if p > p_best:
                p_best = p
                t_best = t
        s = indices[t_best]
    return n


@njit(cache=True)
def path_return(indptr, indices, cum, rdata, path, n, A, Q):
    """Sum of the rewards of the greedy actions along ``path[:n]`` (at the taken successors)."""
    total = 0.0
    for i in range(n - 1):
        s = path[i]
        best = 0
        for a in range(1, A):
            if Q[s, a] > Q[s, best]:
                best = a
        row = s * A + best
        for t in range(indptr[row], indptr[row + 1]):
            if indices[t] == path[i + 1]:
                total += rdata[t]
                break
    return total


def learner_rng(rng: RngLike, seed: RngLike, *, where: str) -> tuple[np.random.Generator, object]:
    """The Generator a learner draws from (``rng``, or the deprecated ``seed=`` in its place) and
    what its ``params`` record: the seed itself (an int or None), else the repr of the object.

    An integer seed gives the numbers it gave as ``seed=``: the compiled loop's xoshiro state
    is drawn from ``numpy.random.default_rng(seed)`` either way."""
    rng = rng_or_seed(rng, seed, where=where, stacklevel=4)
    gen = resolve_rng(rng, where=where)
    return gen, (rng if rng is None or isinstance(rng, (int, np.integer)) else repr(rng))


def epsilon_greedy_params(episodes, alpha, discount, epsilon, epsilon_decay, epsilon_min, max_steps, seed) -> dict:
    """Validated parameters of an epsilon-greedy learner, as the result's ``params`` record them."""
    return {
        "episodes": check_count("episodes", episodes, 1),
        "alpha": check_number("alpha", alpha, 0.0, 1.0, lo_open=True),
        "discount": check_number("discount", discount, 0.0, 1.0, lo_open=True),
        "epsilon": check_number("epsilon", epsilon, 0.0, 1.0),
        "epsilon_decay": check_number("epsilon_decay", epsilon_decay, 0.0, 1.0),
        "epsilon_min": check_number("epsilon_min", epsilon_min, 0.0, 1.0),
        "max_steps": check_count("max_steps", max_steps, 1),
        "seed": seed,
    }
