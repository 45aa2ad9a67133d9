"""MAXQ-Q learning on the Taxi hierarchy (essay 2.4.2, Figure 2.2), compiled.

The hierarchy of Figure 2.2 (Dietterich 2000, Figure 2) is :mod:`lmdp.learning.taskgraph`'s
:func:`~lmdp.learning.taskgraph.taxi_hierarchy`. The value of a subtask decomposes as ``V(i, s) = max_a Q(i, s, a)`` with
``Q(i, s, a) = V(a, s) + C(i, s, a)``: the value of the child plus the *completion function*,
the reward earned after the child ends until ``i`` ends; for a primitive ``V(a, s)`` is its
expected reward. :func:`maxq_q_learning` learns ``V`` of the primitives and ``C`` of the
composite subtasks (MAXQ-Q, Dietterich 2000, Table 4) with an epsilon-greedy exploration in
every subtask; :func:`maxq_dynamic_programming` computes the same tables exactly;
:func:`maxq_value` evaluates the decomposition and :func:`maxq_greedy_returns` runs its greedy
policy. The flat baseline is :mod:`lmdp.learning.flatq`; the essay's Figure 2.4, MAXQ-Q
against it in primitive time steps, is :func:`lmdp.experiments.taxi.throughput_curves`.

References
----------
.. [1] T. G. Dietterich, "Hierarchical reinforcement learning with the MAXQ value function
   decomposition", Journal of Artificial Intelligence Research 13 (2000) 227-303.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numba import njit

from ..domains.taxi import Taxi
from .._validate import RngLike
from ._env import epsilon_greedy_params, learner_rng
from ._episodes import EpisodeLog, taxi_episodes
from ._rng import uniform
from .taskgraph import TAXI_NODES, Hierarchy, taxi_hierarchy  # noqa: F401 - importable here as before
from ._moved import module_getattr

__all__ = [
    "MaxQResult",
    "MaxQTables",
    "maxq_dynamic_programming",
    "maxq_greedy_returns",
    "maxq_q_learning",
    "maxq_value",
]

#: Names that moved, and where to (importable here with a DeprecationWarning).
__getattr__ = module_getattr(__name__, {
    "FlatQResult": "lmdp.learning.flatq",
    "flat_q_learning": "lmdp.learning.flatq",
    "ThroughputCurves": "lmdp.experiments.taxi",
    "throughput_curves": "lmdp.experiments.taxi",
})

# ============================================================================ the tables
@dataclass(frozen=True, eq=False)
class MaxQTables:
    """The MAXQ value decomposition: ``V`` of the primitives and completion functions ``C``.

    Attributes
    ----------
    hierarchy : Hierarchy
    V : ndarray, shape (n_nodes, S)
        ``V[a, s]``: expected reward of primitive ``a`` in ``s`` (rows of composite nodes
        are 0: their values are computed by :func:`maxq_value`).
    C : ndarray, shape (n_nodes, S, max_children)
        ``C[i, s, k]``: completion value of composite ``i`` after its ``k``-th child started
        in ``s`` (expanded to all states through the abstraction).
    discount : float
    """

    hierarchy: Hierarchy = field(repr=False)
    V: np.ndarray = field(repr=False)
    C: np.ndarray = field(repr=False)
    discount: float = 1.0

    def node_values(self, state: int) -> np.ndarray:
        """``V(i, s)`` for every node ``i`` at ``s`` (0 for composite nodes terminated at ``s``).

        Parameters
        ----------
        state : int
            A state of the domain.

        Returns
        -------
        ndarray, shape (n_nodes,)
        """
        h = self.hierarchy
        out = np.zeros(h.n_nodes)
        _node_values(int(state), h.children, h.n_children, h.terminated, self.V, self.C, out, h.n_primitive)
        return out

    def q(self, node: int | str, state: int) -> np.ndarray:
        """``Q(i, s, k) = V(child_k, s) + C(i, s, k)`` over the children of ``node``; ``-inf``
        for children not executable in ``s`` (terminated composite children).

        Parameters
        ----------
        node : int or str
            A composite node (:meth:`Hierarchy.index <lmdp.learning.taskgraph.Hierarchy.index>`).
        state : int
            A state of the domain.

        Returns
        -------
        ndarray, shape (n_children,)

        Raises
        ------
        ValueError
            For a primitive or unknown node.
        """
        h = self.hierarchy
        i = h.index(node)
        if i < h.n_primitive:
            raise ValueError(f"node {h.names[i]!r} is primitive: it has no children")
        vals = self.node_values(state)
        out = np.full(int(h.n_children[i]), -np.inf)
        for k in range(out.size):
            j = h.children[i, k]
            if j < h.n_primitive or not h.terminated[j, state]:
                out[k] = vals[j] + self.C[i, state, k]
        return out


@njit(cache=True)
def _node_values(s, children, n_children, term, V, C, out, n_prim):
    """``out[i] = V(i, s)`` for all nodes, children first: ``max_k V(child_k, s) + C(i, s, k)``
    over the executable children (0 where ``i`` is terminated at ``s``)."""
    for i in range(children.shape[0]):
        if i < n_prim:
            out[i] = V[i, s]
        elif term[i, s]:
            out[i] = 0.0
        else:
            best = -np.inf
            for k in range(n_children[i]):
                j = children[i, k]
                if j >= n_prim and term[j, s]:
                    continue
                q = out[j] + C[i, s, k]
                if q > best:
                    best = q
            out[i] = best


@njit(cache=True)
def _node_values_abs(s, children, n_children, term, amap, V, C, out, n_prim):
    """:func:`_node_values` on abstract tables (rows through ``amap``)."""
    for i in range(children.shape[0]):
        if i < n_prim:
            out[i] = V[i, amap[i, 0, s]]
        elif term[i, s]:
            out[i] = 0.0
        else:
            best = -np.inf
            for k in range(n_children[i]):
                j = children[i, k]
                if j >= n_prim and term[j, s]:
                    continue
                q = out[j] + C[i, amap[i, k, s], k]
                if q > best:
                    best = q
            out[i] = best


def maxq_value(tables: MaxQTables | MaxQResult, state: int | Sequence[int] | np.ndarray,
               node: int | str | None = None) -> float | np.ndarray:
    """The decomposed value ``V(i, s) = max_a [V(a, s) + C(i, s, a)]`` (essay 2.4.2; Dietterich 2000).

    Parameters
    ----------
    tables : MaxQTables or MaxQResult
    state : int or array_like of int
        States; 0 is returned where ``node`` is terminated.
    node : int or str, optional
        The subtask, default the root (``V(root, s)``, the value of the whole task).

    Returns
    -------
    float or ndarray
        Float for an int state, else an array of the states' shape.

    Raises
    ------
    ValueError
        For an unknown node or a state out of range.

    Examples
    --------
    >>> from lmdp.domains.taxi import Taxi
    >>> taxi = Taxi()
    >>> maxq_value(maxq_dynamic_programming(taxi), taxi.encode(0, 0, 0, 1))
    11.0
    """
    t = tables.tables if isinstance(tables, MaxQResult) else tables
    if not isinstance(t, MaxQTables):
        raise TypeError(f"expected MaxQTables or MaxQResult, got {type(tables).__name__}")
    h = t.hierarchy
    i = h.root if node is None else h.index(node)
    S = t.V.shape[1]
    s = np.asarray(state)
    if s.dtype.kind not in "iu":
        raise ValueError(f"state must be integers, got dtype {s.dtype}")
    if s.size and (s.min() < 0 or s.max() >= S):
        raise ValueError(f"state must be in [0, {S})")
    out = np.empty(s.shape)
    buf = np.zeros(h.n_nodes)
    for idx, x in np.ndenumerate(s):
        _node_values(int(x), h.children, h.n_children, h.terminated, t.V, t.C, buf, h.n_primitive)
        out[idx] = buf[i]
    return float(out) if s.ndim == 0 else out


# ============================================================================ exact DP
def maxq_dynamic_programming(taxi: Taxi, *, discount: float = 1.0, abstraction: bool = False) -> MaxQTables:
    """The recursively optimal MAXQ tables of Taxi (essay 2.4.2), exactly, by dynamic programming.

    Solves the subtasks bottom-up (recursive optimality, Dietterich 2000): each composite ``i`` is a
    semi-Markov problem over its children, whose durations and outcomes are those of their
    own (already solved) greedy policies; ``C(i, s, a) = gamma^N V(i, s')`` with ``s'`` and
    ``N`` the state and steps at which child ``a`` started in ``s`` ends (0 where ``i`` is
    then terminated). Each subproblem is a deterministic shortest path, solved by Bellman
    sweeps from ``-inf`` until nothing changes.

    Parameters
    ----------
    taxi : Taxi
    discount : float, optional
        ``0 < gamma <= 1``, default 1.
    abstraction : bool, optional
        Only records which :class:`Hierarchy` the tables refer to; the tables are exact on
        every state either way (the Taxi abstractions are safe, Dietterich 2000).

    Returns
    -------
    MaxQTables
        ``maxq_value(tables, s)`` equals the optimal value ``V*(s)`` of
        ``taxi.to_mdp(discount=discount)`` on every live state, since the Taxi hierarchy
        contains an optimal policy and has no pseudo-rewards.

    Notes
    -----
    Ties between children are broken in favour of the first; in Taxi every optimal child
    leads to the same outcome state, so the tables do not depend on the tie-breaking.
    """
    if not isinstance(taxi, Taxi):
        raise TypeError(f"expected a Taxi, got {type(taxi).__name__}")
    g = float(discount)
    if not 0.0 < g <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount!r}")
    h = taxi_hierarchy(taxi, abstraction=abstraction)
    S, n, P = taxi.n_states, h.n_nodes, h.n_primitive
    nxt, rew = taxi.next_states, taxi.rewards
    V = np.zeros((n, S))  # value of every node (composite rows filled as solved)
    res = np.zeros((n, S), dtype=np.int64)  # outcome state of running node from s
    dur = np.zeros((n, S), dtype=np.int64)  # primitive steps it takes
    C = np.zeros((n, S, h.children.shape[1]))
    for a in range(P):
        V[a], res[a], dur[a] = rew[:, a], nxt[:, a], 1
    states = np.arange(S)
    for i in range(P, n):
        kids = h.children[i, :h.n_children[i]]
        live = ~h.terminated[i]
        ok = np.stack([np.ones(S, bool) if j < P else ~h.terminated[j] for j in kids], axis=1) & live[:, None]
        out_state = res[kids].T  # (S, K)
        steps = dur[kids].T
        child_v = V[kids].T
        gk = g ** steps
        Vi = np.where(live, -np.inf, 0.0)
        for _ in range(4 * S + 10):
            cont = np.where(h.terminated[i][out_state], 0.0, Vi[out_state])
            with np.errstate(invalid="ignore"):
                Q = np.where(ok, child_v + gk * cont, -np.inf)
            new = np.where(live, Q.max(axis=1), 0.0)
            if np.array_equal(new, Vi):
                break
            Vi = new
        else:  # pragma: no cover - Taxi's subproblems are proper
            raise RuntimeError(f"dynamic programming for {h.names[i]!r} did not converge")
        cont = np.where(h.terminated[i][out_state], 0.0, Vi[out_state])
        C[i, :, :kids.size] = np.where(ok, gk * cont, 0.0)
        V[i] = Vi
        # outcome and duration of running i greedily from each live state
        pol = np.argmax(Q, axis=1)
        for s in states[live]:
            x, k = s, 0
            while not h.terminated[i, x]:
                j = kids[pol[x]]
                k += dur[j, x]
                x = res[j, x]
                if k > 100 * S:  # pragma: no cover
                    raise RuntimeError(f"greedy policy of {h.names[i]!r} does not terminate from state {s}")
            res[i, s], dur[i, s] = x, k
        res[i, ~live], dur[i, ~live] = states[~live], 0
    Vout = np.zeros((n, S))
    Vout[:P] = V[:P]
    for arr in (Vout, C):
        arr.setflags(write=False)
    return MaxQTables(h, Vout, C, g)


# ============================================================================ MAXQ-Q
@njit(cache=True)
def _choose(i, s, children, n_children, term, amap, C, vals, n_prim, eps, rng):
    """Epsilon-greedy child slot of ``i`` in ``s`` among its executable children."""
    K = n_children[i]
    n_ok = 0
    best_k = -1
    best = -np.inf
    for k in range(K):
        j = children[i, k]
        if j >= n_prim and term[j, s]:
            continue
        n_ok += 1
        q = vals[j] + C[i, amap[i, k, s], k]
        if best_k < 0 or q > best:
            best, best_k = q, k
    if eps > 0.0 and uniform(rng) < eps:
        m = int(uniform(rng) * n_ok)
        for k in range(K):
            j = children[i, k]
            if j >= n_prim and term[j, s]:
                continue
            if m == 0:
                return k
            m -= 1
    return best_k


@njit(cache=True)
def _maxq_run(nxt, rew, children, n_children, term, amap, V, C, starts, max_steps, alpha, gamma,
              eps0, eps_decay, eps_min, rng, returns, steps, n_prim, root):
    """MAXQ-Q (Dietterich 2000, Table 4) with an explicit stack instead of recursion.

    ``buf`` holds the states at which each primitive of the episode started; the frame of a
    composite node remembers its current child and where in ``buf`` that child started, so
    that when the child ends every state it visited gets the completion update with its own
    ``gamma^N`` (the "all states" updates of Table 4)."""
    n_nodes = children.shape[0]
    node_stack = np.zeros(n_nodes + 1, np.int64)
    slot_stack = np.zeros(n_nodes + 1, np.int64)
    start_stack = np.zeros(n_nodes + 1, np.int64)
    buf = np.zeros(max_steps + 1, np.int64)
    vals = np.zeros(n_nodes)
    gpow = np.ones(max_steps + 2)
    for k in range(1, max_steps + 2):
        gpow[k] = gpow[k - 1] * gamma
    eps = eps0
    for ep in range(starts.size):
        s = starts[ep]
        pos = 0
        total = 0.0
        d = 0
        node_stack[0] = root
        returning = False
        while True:
            i = node_stack[d]
            if returning:
                # the child in slot k of node i ended in s: update C(i, ., k) on its states
                k = slot_stack[d]
                target = 0.0
                if not term[i, s]:
                    _node_values_abs(s, children, n_children, term, amap, V, C, vals, n_prim)
                    target = vals[i]
                for t in range(start_stack[d], pos):
                    row = amap[i, k, buf[t]]
                    C[i, row, k] += alpha * (gpow[pos - t] * target - C[i, row, k])
                returning = False
            if i < n_prim:
                if pos >= max_steps:
                    break
                row = amap[i, 0, s]
                r = rew[s, i]
                V[i, row] += alpha * (r - V[i, row])
                buf[pos] = s
                pos += 1
                total += r
                s = nxt[s, i]
                d -= 1
                returning = True
                continue
            if term[i, s]:
                if d == 0:
                    break
                d -= 1
                returning = True
                continue
            if pos >= max_steps:
                break
            _node_values_abs(s, children, n_children, term, amap, V, C, vals, n_prim)
            k = _choose(i, s, children, n_children, term, amap, C, vals, n_prim, eps, rng)
            slot_stack[d] = k
            start_stack[d] = pos
            d += 1
            node_stack[d] = children[i, k]
        returns[ep] = total
        steps[ep] = pos
        eps = max(eps_min, eps * eps_decay)


@njit(cache=True)
def _greedy_run(nxt, rew, children, n_children, term, V, C, start, max_steps, n_prim, root):
    """Return and steps of the recursively greedy hierarchical policy (hierarchical execution)."""
    n_nodes = children.shape[0]
    node_stack = np.zeros(n_nodes + 1, np.int64)
    vals = np.zeros(n_nodes)
    s = start
    total = 0.0
    pos = 0
    d = 0
    node_stack[0] = root
    while True:
        i = node_stack[d]
        if i < n_prim:
            if pos >= max_steps:
                break
            total += rew[s, i]
            s = nxt[s, i]
            pos += 1
            d -= 1
            continue
        if term[i, s]:
            if d == 0:
                break
            d -= 1
            continue
        if pos >= max_steps:
            break
        _node_values(s, children, n_children, term, V, C, vals, n_prim)
        best_k = -1
        best = -np.inf
        for k in range(n_children[i]):
            j = children[i, k]
            if j >= n_prim and term[j, s]:
                continue
            q = vals[j] + C[i, s, k]
            if best_k < 0 or q > best:
                best, best_k = q, k
        d += 1
        node_stack[d] = children[i, best_k]
    return total, pos, s


def maxq_greedy_returns(tables: MaxQTables | MaxQResult, taxi: Taxi, states: Sequence[int] | np.ndarray | None = None, *,
                        max_steps: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Returns of the recursively greedy hierarchical policy of ``tables`` from start states.

    Each subtask runs its greedy child (``argmax_a V(a, s) + C(i, s, a)``, first on ties)
    until it terminates (hierarchical execution, Dietterich 2000).

    Parameters
    ----------
    tables : MaxQTables or MaxQResult
    taxi : Taxi
    states : array_like of int, optional
        Start states, default :meth:`Taxi.initial_states`.
    max_steps : int, optional
        Cut-off for a policy that loops (its return so far is reported).

    Returns
    -------
    returns : ndarray, shape (n,)
        Undiscounted returns.
    delivered : ndarray of bool, shape (n,)
        Whether the episode ended with the delivery within ``max_steps``.
    """
    t = tables.tables if isinstance(tables, MaxQResult) else tables
    h = t.hierarchy
    starts = taxi.initial_states() if states is None else np.asarray(states, dtype=np.int64).ravel()
    out = np.empty(starts.size)
    ok = np.empty(starts.size, dtype=bool)
    for n, s in enumerate(starts):
        total, _, end = _greedy_run(taxi.next_states, taxi.rewards, h.children, h.n_children, h.terminated,
                                    t.V, t.C, int(s), int(max_steps), h.n_primitive, h.root)
        out[n], ok[n] = total, taxi.terminal[end]
    return out, ok


@dataclass(frozen=True, eq=False)
class MaxQResult(EpisodeLog):
    """What :func:`maxq_q_learning` learned and how.

    Attributes
    ----------
    tables : MaxQTables
        Learned ``V`` (primitives) and ``C`` (composite nodes), expanded to all states.
    returns : ndarray, shape (episodes,)
        Undiscounted return of each episode (with exploration).
    steps : ndarray of int, shape (episodes,)
        Primitive actions of each episode; ``np.cumsum(steps)`` is the x-axis of Figure 2.4.
    starts : ndarray of int, shape (episodes,)
        The start state of each episode.
    seconds : float
        Time of the compiled learning loop (compilation excluded).
    params : dict
        episodes, alpha, discount, epsilon schedule, max_steps, abstraction, seed (the ``rng``
        given: an int seed or None, else its repr).
    """

    tables: MaxQTables = field(repr=False, kw_only=True)


def maxq_q_learning(
    taxi: Taxi,
    *,
    episodes: int = 1000,
    alpha: float = 0.25,
    discount: float = 1.0,
    epsilon: float = 1.0,
    epsilon_decay: float = 0.99,
    epsilon_min: float = 0.01,
    max_steps: int = 1000,
    abstraction: bool = True,
    rng: RngLike = None,
    seed: RngLike = None,
) -> MaxQResult:
    """MAXQ-Q learning on the Taxi hierarchy (essay 2.4.2; Dietterich 2000, Table 4).

    Parameters
    ----------
    taxi : Taxi
    episodes : int
        Number of episodes, each from a start drawn uniformly from
        :meth:`Taxi.initial_states`.
    alpha : float
        Learning rate in (0, 1], the same for every node.
    discount : float
        ``gamma`` in (0, 1]; default 1 (Taxi is episodic).
    epsilon, epsilon_decay, epsilon_min : float
        Epsilon-greedy exploration inside every subtask: with probability ``epsilon`` a
        child drawn uniformly among the executable ones, else the greedy child
        ``argmax_a V(a, s) + C(i, s, a)`` (first on ties). ``epsilon`` is multiplied by
        ``epsilon_decay`` after each episode, down to ``epsilon_min``.
    max_steps : int
        Most primitive actions per episode (the episode is cut there, without updates
        for the unfinished subtasks).
    abstraction : bool
        Dietterich's state abstractions (see :func:`taxi_hierarchy`), default True.
    rng : int, numpy.random.Generator or None
        Randomness of the start states and the exploration (SPEC 7): same seed, same run.
    seed : int, numpy.random.Generator or None
        Deprecated name of ``rng``.

    Returns
    -------
    MaxQResult

    Raises
    ------
    ValueError
        For a parameter out of range.

    Notes
    -----
    Tables start at 0. A primitive ``a`` executed in ``s`` with reward ``r`` updates
    ``V(a, s) += alpha (r - V(a, s))``. When child ``a`` of ``i``, started in ``s``, ends in
    ``s'`` after ``N`` steps, *every* state ``x`` visited during that child (``N_x`` steps
    before ``s'``) gets ``C(i, x, a) += alpha (gamma^N_x V(i, s') - C(i, x, a))`` with
    ``V(i, s') = max_a' V(a', s') + C(i, s', a')`` (0 if ``i`` ends in ``s'``), as in Table 4
    of Dietterich (2000). With all pseudo-rewards zero (as here) Table 4's second completion
    function ``C~`` equals ``C``, so only ``C`` is kept. The recursion of Table 4 is run with
    an explicit stack in a compiled loop; the random numbers come from the same
    xoshiro256** generator as :func:`lmdp.learning.qlearning.q_learning`.

    References
    ----------
    .. [1] T. G. Dietterich, "Hierarchical reinforcement learning with the MAXQ value
       function decomposition", JAIR 13 (2000) 227-303, Table 4.

    Examples
    --------
    >>> from lmdp.domains.taxi import Taxi
    >>> res = maxq_q_learning(Taxi(), episodes=500, rng=0)
    >>> res.returns.shape, bool(res.returns[-50:].mean() > 0)
    ((500,), True)
    """
    if not isinstance(taxi, Taxi):
        raise TypeError(f"expected a Taxi, got {type(taxi).__name__}")
    gen, recorded = learner_rng(rng, seed, where="maxq_q_learning")
    params = epsilon_greedy_params(episodes, alpha, discount, epsilon, epsilon_decay, epsilon_min, max_steps, recorded)
    params["abstraction"] = bool(abstraction)
    h = taxi_hierarchy(taxi, abstraction=abstraction)
    S = taxi.n_states
    starts, state, returns, steps = taxi_episodes(taxi, gen, params["episodes"])
    V = np.zeros((h.n_nodes, S))
    C = np.zeros((h.n_nodes, S, h.children.shape[1]))
    args = (taxi.next_states, taxi.rewards, h.children, h.n_children, h.terminated, h.abstraction, V, C)
    _maxq_run(*args, starts[:0], 1, 0.5, 1.0, 0.0, 1.0, 0.0, state.copy(), returns[:0], steps[:0], 0, 0)  # compile
    t0 = time.perf_counter()
    _maxq_run(*args, starts, params["max_steps"], params["alpha"], params["discount"], params["epsilon"],
              params["epsilon_decay"], params["epsilon_min"], state, returns, steps, h.n_primitive, h.root)
    seconds = time.perf_counter() - t0
    # expand the abstract tables to every state
    s = np.arange(S)
    Vfull = np.zeros((h.n_nodes, S))
    for a in range(h.n_primitive):
        Vfull[a] = V[a, h.abstraction[a, 0]]
    Cfull = np.zeros_like(C)
    for i in range(h.n_primitive, h.n_nodes):
        for k in range(h.n_children[i]):
            Cfull[i, s, k] = C[i, h.abstraction[i, k], k]
    for arr in (Vfull, Cfull, returns, steps, starts):
        arr.setflags(write=False)
    return MaxQResult(returns, steps, starts, seconds, params, tables=MaxQTables(h, Vfull, Cfull, params["discount"]))


