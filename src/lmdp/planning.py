"""Dynamic programming for MDPs: value iteration and policy iteration (essay 2.3.5, 2.3.6), and
the exact value of a given policy (:func:`evaluate_policy`).

Both handle the undiscounted first-exit (stochastic shortest path) case: value iteration by
Gauss-Seidel sweeps in order of hop distance to the terminal states, policy iteration by
starting from a proper policy (one that surely ends) and keeping it proper.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ._kernels import _reverse_bfs, bellman_rows, hop_distance, mdp_layout, reverse_reach
from ._positive import MIN_BLOCK_ROWS, sweep_blocks
from ._threads import check_workers, pipelined
from ._validate import check_count, check_mdp, check_number, first
from .mdp import MDP

__all__ = ["PlanningResult", "evaluate_policy", "value_iteration", "policy_iteration"]


@dataclass(frozen=True, eq=False)
class PlanningResult:
    """Optimal values and a greedy policy of an MDP, and how they were obtained.

    Attributes
    ----------
    V : ndarray, shape (S,)
        State values (0 on terminal states).
    Q : ndarray, shape (S, A)
        Action values ``R + gamma P V`` (2.3.5).
    policy : ndarray of int, shape (S,)
        A greedy action per state (0 on terminal states).
    converged : bool
    n_iter : int
        Sweeps (value iteration) or policy evaluations (policy iteration).
    residual : float
        Bellman residual ``max_s |max_a Q[s, a] - V[s]|`` of the returned ``V``.
    method : str
    seconds : float
    """

    V: np.ndarray = field(repr=False)
    Q: np.ndarray = field(repr=False)
    policy: np.ndarray = field(repr=False)
    converged: bool
    n_iter: int
    residual: float
    method: str
    seconds: float


def _sweep_order(mdp: MDP) -> tuple[np.ndarray, int, np.ndarray]:
    """Non-terminal states by hop distance to a terminal state, then the others (index order),
    how many of the first kind there are, and their hop distances."""
    U = mdp.union_graph()
    order, dist = _reverse_bfs(U.indptr, U.indices, mdp.terminal.copy(), np.ones(mdp.n_states, np.bool_))
    seen = np.zeros(mdp.n_states, bool)
    seen[order] = True
    order = order[~mdp.terminal[order]]
    rest = np.flatnonzero(~seen & ~mdp.terminal)
    return np.concatenate([order, rest]).astype(np.int64), order.size, dist[order]


def _finish(mdp: MDP, V: np.ndarray, converged: bool, n_iter: int, method: str, t0: float) -> PlanningResult:
    Q = mdp.q_values(V)
    greedy = np.argmax(Q, axis=1)
    greedy[mdp.terminal] = 0
    TV = Q.max(axis=1)
    TV[mdp.terminal] = 0.0
    live = ~mdp.dead
    residual = float(np.max(np.abs(TV[live] - V[live]), initial=0.0))
    for arr in (V, Q, greedy):
        arr.setflags(write=False)
    return PlanningResult(V, Q, greedy, converged, n_iter, residual, method, time.perf_counter() - t0)


def value_iteration(mdp: MDP, *, tol: float = 1e-10, max_iter: int = 100_000,
                    V0: np.ndarray | Sequence[float] | None = None, workers: int | None = None) -> PlanningResult:
    """Value iteration (2.3.6) by Gauss-Seidel sweeps in order of hop distance to the terminals.

    Parameters
    ----------
    mdp : MDP
    tol : float
        Target for the error of ``V``: sweeps stop when no value changes by more than
        ``tol * (1 - gamma)`` (``tol`` when ``gamma = 1``).
    max_iter : int
        Most sweeps.
    V0 : array_like, optional
        Initial values. Default for a deterministic MDP: a lower bound (``-inf`` on states that
        can reach a terminal state, which the first sweep makes finite), so the sweeps rise
        monotonically. Otherwise the worst reward (if negative) once per hop to a terminal
        state, and at least ``min(R) / (1 - gamma)``: from 0, values of a problem with
        negative rewards start too high and fall by about one step's reward per sweep, one
        sweep per hop of the state space's diameter.
    workers : int, optional
        Threads for the sweeps (default: the CPUs this process may use). A large MDP whose
        states in sweep order reach only nearby states (a grid) is cut into a fixed number of
        blocks swept side by side with exactly the values of one sweep over all states in order,
        so the result is the same, bit for bit, for every ``workers``.

    Returns
    -------
    PlanningResult

    Notes
    -----
    The MDP is laid out in sweep order once (kept with it), so that a sweep reads memory in
    order. Updating states in place, nearest to a terminal first, propagates a terminal reward
    through the whole state space in one sweep, where synchronous (Jacobi) value iteration
    needs one iteration per step of distance. Undiscounted problems converge when every
    policy that never ends has value ``-inf`` (negative step rewards), as in the grid worlds.

    Examples
    --------
    >>> import lmdp
    >>> res = lmdp.value_iteration(lmdp.GridWorld.named("tiny").to_mdp())
    >>> res.converged
    True
    """
    tol = check_number("tol", tol, 0.0, np.inf, lo_open=True)
    if not np.isfinite(tol):
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    max_iter = check_count("max_iter", max_iter, 1)
    t0 = time.perf_counter()
    S, A, g = mdp.n_states, mdp.n_actions, mdp.discount
    r = mdp.R.ravel()
    order, n_reach, hops, deterministic, (pptr, pind, pdata, pr, blocks) = _layout(mdp)
    r_min = min(float(r.min(initial=0.0)), 0.0)
    floor = r_min / (1.0 - g) if g < 1.0 else 0.0
    if V0 is None and deterministic:
        # deterministic: start from a lower bound, -inf where a terminal is reachable (the first
        # sweep, nearest first, makes it finite) and the worst discounted reward elsewhere
        V = np.full(S, -np.inf)
        V[order[n_reach:]] = floor
    elif V0 is None:
        # stochastic: the worst reward once per hop to a terminal (at least the discounted
        # floor). From 0 a negative-reward problem starts optimistic, and every sweep can lower
        # a value only by about one step's reward: a sweep per hop of the diameter.
        # (finite: a -inf start would never rise where every action may slip onto it)
        V = np.full(S, max(floor, -np.finfo(np.float64).max))
        with np.errstate(over="ignore"):
            start = np.maximum(r_min * hops, floor) if g < 1.0 else r_min * hops
        V[order[:n_reach]] = np.maximum(start, -np.finfo(np.float64).max)
    else:
        V = np.array(V0, dtype=np.float64)
        if V.shape != (S,):
            raise ValueError(f"V0 must have shape ({S},), got {V.shape}")
        if not np.all(np.isfinite(V)):
            raise ValueError("V0 must be finite")
    V[mdp.terminal] = 0.0
    V[mdp.dead] = -np.inf
    stop = tol * (1.0 - g) if g < 1.0 else tol
    w = check_workers(workers)
    Vk = V[order]  # in sweep order
    k = 0
    converged = False
    if blocks is False:
        for k in range(1, int(max_iter) + 1):
            if bellman_rows(pptr, pind, pdata, pr, A, Vk, g, 0, order.size)[0] <= stop:
                converged = True
                break
    else:
        def done(sweep: int, change: float) -> bool:
            nonlocal converged
            converged = change <= stop
            return converged

        k, _ = pipelined(lambda lo, hi: bellman_rows(pptr, pind, pdata, pr, A, Vk, g, lo, hi), *blocks,
                         max_sweeps=int(max_iter), workers=w, done=done)
    V[order] = Vk
    return _finish(mdp, V, converged, k, "value-iteration (gauss-seidel)", t0)


class _Layout(NamedTuple):
    """An MDP laid out for :func:`value_iteration`'s sweeps (see :func:`_layout`)."""

    order: np.ndarray  # the live states in sweep order (by hop distance to a terminal, then the rest)
    n_reach: int  # how many of them reach a terminal state
    hops: np.ndarray  # their hop distances (float)
    deterministic: bool  # every non-terminal row has one successor
    arrays: tuple  # (pptr, pind, pdata, pr, blocks): lmdp._kernels.mdp_layout and its sweep blocks


def _layout(mdp: MDP) -> _Layout:
    """:func:`_sweep_order` without the dead states, whether every non-terminal row has one
    successor, and the stacked MDP in that order (:func:`lmdp._kernels.mdp_layout`) with its
    blocks (:func:`lmdp._positive.sweep_blocks`), made once and kept with the MDP."""
    got = mdp.__dict__.get("_sweep_layout")
    if got is not None:
        return got
    st = mdp.P_stack
    A = mdp.n_actions
    order, n_reach, hops = _sweep_order(mdp)
    live = ~mdp.dead[order]
    order, n_reach, hops = order[live], int(live[:n_reach].sum()), hops[live[:n_reach]]
    deterministic = bool(np.all(np.diff(st.indptr)[np.repeat(mdp.N * A, A) + np.tile(np.arange(A), mdp.N.size)] == 1))
    pos = np.full(mdp.n_states, -1, np.int64)
    pos[order] = np.arange(order.size)
    pptr, pind, pdata, pr = mdp_layout(st.indptr, st.indices, st.data, mdp.R.ravel(), mdp.n_actions, order, pos,
                                       mdp.dead)
    if pptr[-1] < 2**32 - 1:  # unsigned 32-bit positions (pind is): see bellman_rows
        pptr = pptr.astype(np.uint32)
    blocks = sweep_blocks(np.ascontiguousarray(pptr[::A]), pind, min_rows=max(1, MIN_BLOCK_ROWS // A))
    got = _Layout(order, n_reach, hops.astype(np.float64), deterministic, (pptr, pind, pdata, pr, blocks))
    mdp.__dict__["_sweep_layout"] = got
    return got


def _proper_policy(mdp: MDP) -> np.ndarray:
    """Per state, the action most likely to step closer (in hops) to a terminal state."""
    S, A = mdp.n_states, mdp.n_actions
    U = mdp.union_graph()
    dist = hop_distance(U.indptr, U.indices, mdp.terminal.copy(), np.ones(S, np.bool_))
    dist[dist < 0] = np.iinfo(np.int64).max // 2
    st = mdp.P_stack
    rows = np.repeat(np.arange(S * A), np.diff(st.indptr))
    closer = (dist[st.indices] < dist[rows // A]) * st.data
    p_closer = np.bincount(rows, weights=closer, minlength=S * A).reshape(S, A)
    pol = np.argmax(p_closer, axis=1)
    pol[mdp.terminal] = 0
    return pol


def policy_iteration(mdp: MDP, *, max_iter: int = 1_000,
                     policy: np.ndarray | Sequence[int] | None = None) -> PlanningResult:
    """Policy iteration (Howard; essay 2.3, for 2.3.5): exact evaluation by a sparse solve, greedy improvement.

    Parameters
    ----------
    mdp : MDP
    max_iter : int
        Most evaluations.
    policy : array_like of int, optional
        Initial policy. Default: in each state the action most likely to move closer to a
        terminal state, which surely ends, so undiscounted evaluation is well-posed.

    Returns
    -------
    PlanningResult

    Notes
    -----
    Evaluation solves ``(I - gamma P_pi) V = R_pi`` on the non-terminal states. Improvement
    keeps the current action unless another is better by more than ``1e-12`` (relative), so
    the iteration cannot cycle between equally good policies; a policy that improves on a
    proper one is proper too when improper policies have value ``-inf``.
    """
    max_iter = check_count("max_iter", max_iter, 1)
    t0 = time.perf_counter()
    S, A, g = mdp.n_states, mdp.n_actions, mdp.discount
    N = mdp.N[~mdp.dead[mdp.N]]
    pol = _proper_policy(mdp) if policy is None else np.array(policy, dtype=np.int64)
    if pol.shape != (S,) or pol.min(initial=0) < 0 or pol.max(initial=0) >= A:
        raise ValueError(f"policy must be {S} action indices in [0, {A})")
    V = np.zeros(S)
    V[mdp.dead] = -np.inf
    I = sp.identity(N.size, format="csc")
    converged = False
    k = 0
    for k in range(1, int(max_iter) + 1):
        P_pi = mdp.P_stack[N * A + pol[N]][:, N]
        r_pi = mdp.R[N, pol[N]]
        with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", spla.MatrixRankWarning)
            V[N] = spla.spsolve((I - g * P_pi).tocsc(), r_pi) if N.size > 1 else r_pi / (1 - g * P_pi.toarray().ravel())
        if not np.all(np.isfinite(V[N])):
            raise ValueError(
                "policy evaluation has no finite solution: a policy that never ends collects rewards >= 0 "
                "(undiscounted with a non-negative cycle?); the value is unbounded or undefined"
            )
        Q = mdp.q_values(V)
        best = Q.max(axis=1)
        keep = Q[np.arange(S), pol] >= best - 1e-12 * (1.0 + np.abs(best))
        new = np.where(keep, pol, np.argmax(Q, axis=1))
        new[mdp.terminal] = 0
        if np.array_equal(new, pol):
            converged = True
            break
        pol = new
    return _finish(mdp, V, converged, k, "policy-iteration", t0)


def evaluate_policy(mdp: MDP, policy: np.ndarray | Sequence[int]) -> np.ndarray:
    """The exact value of a deterministic policy on an MDP.

    Parameters
    ----------
    mdp : MDP
        The problem.
    policy : array_like of int, shape (S,)
        An action per state (ignored on terminal states).

    Returns
    -------
    ndarray, shape (S,)
        ``V = R_pi + gamma P_pi V`` (0 on terminal states). Undiscounted, a state from which the
        policy never ends is worth ``-inf`` or ``+inf`` when the recurrent class it ends in has a
        negative or positive average reward, 0 when its rewards are all 0 (FrozenLake's
        "walk into the wall forever"), and ``nan`` when the total is undefined.

    Raises
    ------
    ValueError
        For a wrong type or a policy of the wrong shape or range.

    Examples
    --------
    >>> import lmdp
    >>> mdp = lmdp.GridWorld.from_text("X..$").to_mdp()
    >>> evaluate_policy(mdp, [3, 3, 3, 0]).tolist()    # right, right, right: 3 steps, +10
    [7.0, 8.0, 9.0, 0.0]
    >>> float(evaluate_policy(mdp, [4, 3, 3, 0])[0])  # stay forever
    -inf
    """
    mdp = check_mdp(mdp, "evaluate_policy")
    S, A, g = mdp.n_states, mdp.n_actions, mdp.discount
    try:
        pol = np.asarray(policy)
    except (TypeError, ValueError):
        raise ValueError(f"policy must be {S} action indices in [0, {A})") from None
    if pol.shape != (S,) or (pol.size and pol.dtype.kind not in "iub"):
        raise ValueError(f"policy must be {S} integer action indices in [0, {A}), got shape {pol.shape}, dtype {pol.dtype}")
    pol = pol.astype(np.int64)
    T = mdp.terminal
    pol = np.where(T, 0, pol)
    if pol.size and (pol.min() < 0 or pol.max() >= A):
        bad = np.flatnonzero((pol < 0) | (pol >= A))
        raise ValueError(f"policy has actions outside [0, {A}) in states {first(bad)}")
    Ppi = mdp.P_stack[np.arange(S) * A + pol].tocsr()
    r = mdp.R[np.arange(S), pol].copy()
    r[T] = 0.0
    V = np.zeros(S)
    N = np.flatnonzero(~T)
    if N.size == 0:
        return V
    if g < 1.0:
        M = (sp.identity(N.size, format="csc") - g * Ppi[N][:, N]).tocsc()
        V[N] = _solve(M, r[N])
        return V
    from scipy.sparse.csgraph import connected_components

    ncomp, label = connected_components(Ppi, directed=True, connection="strong")
    rows = np.repeat(np.arange(S), np.diff(Ppi.indptr))
    leaves = np.zeros(ncomp, bool)
    leaves[label[rows[label[rows] != label[Ppi.indices]]]] = True
    closed = ~leaves[label] & ~T  # states in a recurrent class that never ends
    cls_value = {}
    for c in np.unique(label[closed]):
        members = np.flatnonzero(label == c)
        rc = r[members]
        if np.all(rc == 0):
            cls_value[c] = 0.0
        elif np.all(rc <= 0):
            cls_value[c] = -np.inf
        elif np.all(rc >= 0):
            cls_value[c] = np.inf
        else:
            avg = _average_reward(Ppi[members][:, members], rc)
            cls_value[c] = np.nan if abs(avg) <= 1e-12 * np.abs(rc).max() else np.copysign(np.inf, avg)
    vals = np.zeros(S)
    for c, v in cls_value.items():
        vals[label == c] = v
    passable = np.ones(S, np.bool_)
    pinf = reverse_reach(Ppi.indptr, Ppi.indices, closed & (vals == np.inf), passable)
    ninf = reverse_reach(Ppi.indptr, Ppi.indices, closed & (vals == -np.inf), passable)
    undef = reverse_reach(Ppi.indptr, Ppi.indices, closed & np.isnan(vals), passable) | (pinf & ninf)
    V[pinf] = np.inf
    V[ninf] = -np.inf
    V[undef] = np.nan
    F = np.flatnonzero(~T & ~closed & ~pinf & ~ninf & ~undef)
    if F.size:
        # absorbed with probability 1 into terminal states or zero-reward classes (value 0)
        M = (sp.identity(F.size, format="csc") - Ppi[F][:, F]).tocsc()
        V[F] = _solve(M, r[F])
    V[closed & np.isfinite(vals)] = 0.0
    return V


def _solve(M: sp.csc_matrix, b: np.ndarray) -> np.ndarray:
    if b.size <= 600:
        return np.linalg.solve(M.toarray(), b)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", spla.MatrixRankWarning)
        return spla.spsolve(M, b)


def _average_reward(Pc: sp.csr_matrix, rc: np.ndarray) -> float:
    """``pi . r`` for the stationary distribution ``pi`` of an irreducible chain."""
    n = rc.size
    M = (Pc.T - sp.identity(n)).tolil()
    M[n - 1, :] = np.ones(n)
    e = np.zeros(n)
    e[-1] = 1.0
    pi = _solve(M.tocsc(), e)
    return float(pi @ rc)
