"""Options over a grid world and SMDP Q-learning (essay 2.4.1 and the reduction of 2.4.2), compiled.

An option ``<I, pi, beta>`` (Sutton, Precup and Singh 1999) has an initiation set ``I``, a
policy ``pi`` and a termination condition ``beta``. :func:`build_options` makes one
"go to cell" option per subtask cell ``S`` and per goal ``$`` of a :class:`~lmdp.GridWorld`,
whose policy follows a shortest path to its cell, plus the primitive actions as one-step
options. :func:`smdp_q_learning` learns ``Q(s, o)`` over them with the SMDP Q-learning rule

    Q(s, o) <- Q(s, o) + alpha [R + gamma^k max_o' Q(s', o') - Q(s, o)],

where the option ran ``k`` primitive steps from ``s`` to ``s'`` and ``R`` is the discounted
reward it earned on the way (the semi-Markov Bellman equation 2.4.1 reduced to an MDP, 2.4.2).

References
----------
.. [1] R. S. Sutton, D. Precup and S. Singh, "Between MDPs and semi-MDPs: a framework for
   temporal abstraction in reinforcement learning", Artificial Intelligence 112 (1999) 181-211.
.. [2] S. J. Bradtke and M. O. Duff, "Reinforcement learning methods for continuous-time
   Markov decision problems", NIPS 7 (1995).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .._kernels import row_cumsum
from ..domains.gridworld import ACTIONS, GridWorld
from .._validate import check_number
from .._validate import RngLike
from ._env import epsilon_greedy_params, learner_rng, sample_row
from ._rng import new_state, uniform
from .qlearning import q_update

__all__ = ["Option", "SMDPResult", "build_options", "smdp_q_learning"]

_MOVES = (0, 1, 2, 3)  # up, down, left, right of gridworld.ACTIONS (not "stay")


@dataclass(frozen=True, eq=False)
class Option:
    """An option ``<I, pi, beta>`` over the states of a grid world (essay 2.4.1).

    Attributes
    ----------
    name : str
        ``"up"`` ... ``"stay"`` for a primitive, ``"to S(r, c)"`` or ``"to $(r, c)"`` for a
        subgoal option.
    kind : str
        ``"primitive"``, ``"subtask"`` (an ``S`` cell) or ``"goal"``.
    target : int
        The state the option drives to (-1 for a primitive).
    initiation : ndarray of bool, shape (S,)
        ``I``: where the option can be started.
    policy : ndarray of int, shape (S,)
        ``pi``: the action (index into :data:`lmdp.domains.gridworld.ACTIONS`) in each state,
        -1 where undefined (outside ``I``, at the target, on terminals).
    termination : ndarray of bool, shape (S,)
        ``beta``: True where the option stops (deterministic termination). A primitive
        stops after one step everywhere.
    distance : ndarray of int, shape (S,)
        Steps of ``pi`` to the target (-1 where it cannot be reached without crossing a
        terminal cell; 1 everywhere for a primitive).
    """

    name: str
    kind: str
    target: int
    initiation: np.ndarray = field(repr=False)
    policy: np.ndarray = field(repr=False)
    termination: np.ndarray = field(repr=False)
    distance: np.ndarray = field(repr=False)


def _successors(grid: GridWorld) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic successor table ``(S, 5)`` of ``grid.to_mdp()`` and its terminal mask."""
    mdp = grid.to_mdp(discount=0.5)  # the moves only; a discount < 1 admits maps with unreachable goals
    st = mdp.P_stack
    A = mdp.n_actions
    nxt = st.indices[st.indptr[:-1]].reshape(mdp.n_states, A).astype(np.int64)
    return nxt, np.asarray(mdp.terminal)


def _shortest_paths(nxt: np.ndarray, terminal: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Distances (in moves) to ``target`` through non-terminal cells, and a greedy move per state."""
    S = nxt.shape[0]
    moves = nxt[:, list(_MOVES)]
    INF = np.iinfo(np.int64).max // 4
    dist = np.full(S, INF, dtype=np.int64)
    dist[target] = 0
    src = ~terminal  # the cells that get a distance: non-terminal, not the target
    src[target] = False
    usable = ~terminal  # the cells a path may enter: non-terminal, or the target
    usable[target] = True
    for _ in range(S + 1):
        cand = np.where(usable[moves], dist[moves], INF)
        best = np.minimum(cand.min(axis=1) + 1, INF)
        new = np.where(src, np.minimum(dist, best), dist)
        if np.array_equal(new, dist):
            break
        dist = new
    cand = np.where(usable[moves], dist[moves], INF)
    pol = np.asarray(_MOVES)[np.argmin(cand, axis=1)]
    reach = src & (dist < INF)
    policy = np.where(reach, pol, -1)
    return np.where(dist < INF, dist, -1), policy


def build_options(grid: GridWorld, *, include_primitives: bool = True) -> tuple[Option, ...]:
    """The options of a grid world: "go to" each subtask cell and each goal, and the primitives.

    Parameters
    ----------
    grid : GridWorld
    include_primitives : bool, optional
        Append the five actions of :meth:`GridWorld.to_mdp` as one-step options
        (``I`` = the non-terminal states, ``beta = 1`` everywhere). Default True.

    Returns
    -------
    tuple of Option
        The subtask options in the order of ``grid.subtasks``, then one per goal in the
        order of ``grid.goals``, then the primitives.

    Raises
    ------
    ValueError
        If there are no options (no ``S`` cell, no goal, no primitives).

    Notes
    -----
    The policy of "go to ``c``" follows a shortest path (breadth-first distances on the
    deterministic moves of ``grid.to_mdp()``) that crosses no hole and no goal, ties
    broken in the order up, down, left, right. Its initiation set is every non-terminal
    state from which ``c`` can be reached that way, ``c`` itself excepted (the option
    would end at once); it terminates at ``c`` and at any terminal cell (a goal or a
    hole), and, as a safeguard, wherever ``c`` cannot be reached.

    Examples
    --------
    >>> from lmdp.domains import GridWorld
    >>> opts = build_options(GridWorld.named("paper"))
    >>> [o.name for o in opts][:4], len(opts)
    (['to S(1, 12)', 'to S(6, 17)', 'to S(8, 6)', 'to $(9, 18)'], 9)
    """
    if not isinstance(grid, GridWorld):
        raise TypeError(f"expected a GridWorld, got {type(grid).__name__}")
    nxt, terminal = _successors(grid)
    S = nxt.shape[0]
    targets = [("subtask", grid.state_of(r, c), f"to S({r}, {c})") for r, c in grid.subtasks]
    for g in grid.goals:
        r, c = grid.cell_of(int(g))
        targets.append(("goal", int(g), f"to $({r}, {c})"))
    out = []
    for kind, t, name in targets:
        dist, policy = _shortest_paths(nxt, terminal, t)
        init = (dist > 0) & ~terminal
        term = terminal | (dist < 0)
        term[t] = True
        for arr in (init, policy, term, dist):
            arr.setflags(write=False)
        out.append(Option(name, kind, t, init, policy, term, dist))
    if include_primitives:
        for a, name in enumerate(ACTIONS):
            init = ~terminal
            policy = np.where(init, a, -1)
            term = np.ones(S, dtype=bool)
            dist = np.ones(S, dtype=np.int64)
            for arr in (init, policy, term, dist):
                arr.setflags(write=False)
            out.append(Option(name, "primitive", -1, init, policy, term, dist))
    if not out:
        raise ValueError("no options: the map has no S cell and include_primitives is False")
    return tuple(out)


@njit(cache=True)
def _smdp_run(indptr, indices, cum, rdata, terminal, A, policy, term, Q, start, episodes, max_steps, alpha,
              gamma, eps0, eps_decay, eps_min, rng, returns, steps, decisions):
    S, O = Q.shape
    eps = eps0
    for ep in range(episodes):
        s = start
        total = 0.0
        k_total = 0
        n_dec = 0
        while k_total < max_steps and not terminal[s]:
            # epsilon-greedy over the options available in s (finite Q)
            best = -1
            n_ok = 0
            for o in range(O):
                if Q[s, o] > -np.inf:
                    n_ok += 1
                    if best < 0 or Q[s, o] > Q[s, best]:
                        best = o
            if n_ok == 0:  # no option can start here: the episode is stuck and ends
                break
            o = best
            if eps > 0.0 and uniform(rng) < eps:
                m = int(uniform(rng) * n_ok)
                for x in range(O):
                    if Q[s, x] > -np.inf:
                        if m == 0:
                            o = x
                            break
                        m -= 1
            s0 = s
            R = 0.0
            disc = 1.0
            while True:
                a = policy[o, s]
                t = sample_row(indptr, cum, s * A + a, uniform(rng))
                r = rdata[t]
                R += disc * r
                disc *= gamma
                total += r
                k_total += 1
                s = indices[t]
                if term[o, s] or terminal[s] or k_total >= max_steps:
                    break
            nxt = 0.0
            if not terminal[s]:
                nxt = -np.inf
                for x in range(O):
                    if Q[s, x] > nxt:
                        nxt = Q[s, x]
                if nxt == -np.inf:
                    nxt = 0.0
            Q[s0, o] = q_update(Q[s0, o], R, nxt, alpha, disc)
            n_dec += 1
        returns[ep] = total
        steps[ep] = k_total
        decisions[ep] = n_dec
        eps = max(eps_min, eps * eps_decay)


@dataclass(frozen=True, eq=False)
class SMDPResult:
    """What :func:`smdp_q_learning` learned and how.

    Attributes
    ----------
    Q : ndarray, shape (S, n_options)
        Option values; ``-inf`` where an option cannot be started (outside its initiation
        set, and on terminal states).
    options : tuple of Option
        The options, in the column order of ``Q``.
    returns : ndarray, shape (episodes,)
        Undiscounted sum of the primitive rewards of each episode.
    steps : ndarray of int, shape (episodes,)
        Primitive steps of each episode.
    decisions : ndarray of int, shape (episodes,)
        Options chosen in each episode.
    greedy_options : tuple of str
        Names of the options chosen by the greedy policy ``argmax_o Q(s, o)`` from the start.
    greedy_path : ndarray of int
        States visited (primitive steps) by that greedy option policy.
    reached_goal : bool
        Whether that path ends in a goal.
    seconds : float
        Time of the compiled learning loop (compilation excluded).
    params : dict
        episodes, alpha, discount, epsilon schedule, max_steps, include_primitives, seed (the
        ``rng`` given: an int seed or None, else its repr).
    """

    Q: np.ndarray = field(repr=False)
    options: tuple = field(repr=False)
    returns: np.ndarray = field(repr=False)
    steps: np.ndarray = field(repr=False)
    decisions: np.ndarray = field(repr=False)
    greedy_options: tuple
    greedy_path: np.ndarray = field(repr=False)
    reached_goal: bool
    seconds: float
    params: dict = field(repr=False)

    @property
    def V(self) -> np.ndarray:
        """``max_o Q(s, o)``, 0 on terminal states."""
        V = self.Q.max(axis=1)
        return np.where(np.isneginf(V), 0.0, V)

    @property
    def policy(self) -> np.ndarray:
        """Greedy option index per state (-1 where none can be started)."""
        pol = self.Q.argmax(axis=1)
        return np.where(np.isneginf(self.Q.max(axis=1)), -1, pol)


def _greedy(mdp_next, terminal, goals, Q, options, start, max_steps):
    policy = np.stack([o.policy for o in options])
    term = np.stack([o.termination for o in options])
    s = start
    path, chosen, seen = [s], [], set()
    while not terminal[s] and len(path) <= max_steps:
        if not np.isfinite(Q[s]).any() or s in seen:
            break
        seen.add(s)
        o = int(np.argmax(Q[s]))
        chosen.append(options[o].name)
        while True:
            s = int(mdp_next[s, policy[o, s]])
            path.append(s)
            if term[o, s] or terminal[s] or len(path) > max_steps:
                break
    return tuple(chosen), np.array(path, dtype=np.int64), bool(np.isin(s, goals))


def _finite(name, v) -> float:
    x = check_number(name, v, -np.inf, np.inf)
    if not np.isfinite(x):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    return x


def smdp_q_learning(
    grid: GridWorld,
    *,
    episodes: int = 500,
    alpha: float = 0.1,
    discount: float | None = None,
    epsilon: float = 1.0,
    epsilon_decay: float = 0.99,
    epsilon_min: float = 0.01,
    max_steps: int = 1000,
    rng: RngLike = None,
    include_primitives: bool = True,
    start: int | None = None,
    initial_value: float | None = None,
    seed: RngLike = None,
) -> SMDPResult:
    """SMDP Q-learning over the options of :func:`build_options` (essay 2.4.1, 2.4.2).

    Parameters
    ----------
    grid : GridWorld
        Its MDP (``grid.to_mdp()``: up, down, left, right, stay; -1 a step, the goal reward
        on entering ``$``, -1000 for a hole) is the environment.
    episodes : int
        Number of episodes, each from ``start``.
    alpha : float
        Learning rate in (0, 1].
    discount : float, optional
        ``gamma`` in (0, 1], also the discount of the MDP built; default 1 (which needs the
        goal reachable from every cell, see :class:`~lmdp.mdp.MDP`).
    epsilon, epsilon_decay, epsilon_min : float
        Epsilon-greedy choice among the options that can start in the current state,
        ``epsilon`` multiplied by ``epsilon_decay`` after each episode down to
        ``epsilon_min`` (the schedule of :func:`~lmdp.learning.qlearning.q_learning`).
    max_steps : int
        Most primitive steps per episode (an option running at the limit is cut there).
    rng : int, numpy.random.Generator or None
        Randomness (SPEC 7): same seed, same run.
    include_primitives : bool
        Whether the primitive actions are options too (default True). Without them the
        agent can only jump between the ``S`` cells and the goals.
    start : int, optional
        Start state; default the map's ``X``.
    initial_value : float, optional
        Initial ``Q`` of every available option. Default (None): the pessimistic
        ``max_steps * min(step_reward, 0)``, the return of an episode that wanders until it
        is cut off (-1000 for the defaults), so that an option that was tried and reached
        its target soon beats the untried ones. Pass 0 for the optimistic start of
        chapter 5's Q-learning; see the notes.
    seed : int, numpy.random.Generator or None
        Deprecated name of ``rng``.

    Returns
    -------
    SMDPResult

    Raises
    ------
    ValueError
        For a parameter out of range, a map without start, or a start where no option can
        begin.

    Notes
    -----
    When option ``o`` started in ``s`` ends in ``s'`` after ``k`` primitive steps with
    rewards ``r_1 .. r_k``, ``R = sum_j gamma^(j-1) r_j`` and
    ``Q(s, o) += alpha [R + gamma^k max_o' Q(s', o') - Q(s, o)]`` (the maximum over the
    options that can start in ``s'``; 0 if ``s'`` is terminal): Q-learning on the MDP to
    which the SMDP reduces (essay eq. 2.4.2; Bradtke and Duff 1995; Sutton, Precup and Singh 1999,
    section 3). Computed by :func:`~lmdp.learning.qlearning.q_update` with discount
    ``gamma^k``. A state where no option can start (possible without the primitives)
    ends the episode and counts as worth 0.

    The initial value matters more than with primitive actions alone. From ``Q = 0``,
    which is optimistic under a -1 step reward, every primitive option keeps looking
    better than "go to the goal" (worth -31 on ``paper``) until the flat values of all
    the states around have been learned below -31: the options then save nothing, and
    the greedy policy of 500 episodes (alpha 0.1) on ``paper`` still loops near the
    start. From the pessimistic default the tried "go to" options win at once: the greedy
    option policy from ``X`` reaches the goal on ``paper`` and ``rooms4`` after 50
    episodes for seeds 0-4. (In the rooms example of Sutton, Precup and Singh, with
    reward 0 per step and a discount below 1, ``Q = 0`` is pessimistic too.)

    References
    ----------
    .. [1] R. S. Sutton, D. Precup and S. Singh, "Between MDPs and semi-MDPs", Artificial
       Intelligence 112 (1999) 181-211.

    Examples
    --------
    >>> from lmdp.domains import GridWorld
    >>> res = smdp_q_learning(GridWorld.named("paper"), rng=0)
    >>> res.reached_goal
    True
    """
    if not isinstance(grid, GridWorld):
        raise TypeError(f"expected a GridWorld, got {type(grid).__name__}")
    gen, recorded = learner_rng(rng, seed, where="smdp_q_learning")
    mdp = grid.to_mdp(discount=1.0 if discount is None else check_number("discount", discount, 0.0, 1.0, lo_open=True))
    params = {
        **epsilon_greedy_params(episodes, alpha, mdp.discount, epsilon, epsilon_decay, epsilon_min, max_steps, recorded),
        "include_primitives": bool(include_primitives),
    }
    start = grid.start if start is None else start
    if start is None:
        raise ValueError("no start state: pass start= (the map has no 'X')")
    start = int(start)
    if not 0 <= start < mdp.n_states:
        raise ValueError(f"start state {start} is out of range [0, {mdp.n_states})")
    params["initial_value"] = (params["max_steps"] * min(grid.step_reward, 0.0) if initial_value is None
                               else _finite("initial_value", initial_value))
    options = build_options(grid, include_primitives=include_primitives)
    init = np.stack([o.initiation for o in options], axis=1)
    if mdp.terminal[start] or not init[start].any():
        raise ValueError(f"no option can start in state {start} (terminal, or no option available)")
    policy = np.ascontiguousarray(np.stack([o.policy for o in options]))
    term = np.ascontiguousarray(np.stack([o.termination for o in options]))
    Q = np.where(init, params["initial_value"], -np.inf)
    st = mdp.P_stack
    cum = row_cumsum(st.indptr, st.data)
    E = params["episodes"]
    returns = np.zeros(E)
    steps = np.zeros(E, dtype=np.int64)
    decisions = np.zeros(E, dtype=np.int64)
    state = new_state(gen)
    _smdp_run(st.indptr, st.indices, cum, mdp.R_stack, mdp.terminal, mdp.n_actions, policy, term, Q, start, 0,
              1, 0.5, 1.0, 0.0, 1.0, 0.0, state.copy(), returns, steps, decisions)  # compile outside the timing
    t0 = time.perf_counter()
    _smdp_run(st.indptr, st.indices, cum, mdp.R_stack, mdp.terminal, mdp.n_actions, policy, term, Q, start, E,
              params["max_steps"], params["alpha"], params["discount"], params["epsilon"], params["epsilon_decay"],
              params["epsilon_min"], state, returns, steps, decisions)
    seconds = time.perf_counter() - t0
    nxt, _ = _successors(grid)
    chosen, path, reached = _greedy(nxt, mdp.terminal, grid.goals, Q, options, start, params["max_steps"])
    for arr in (Q, returns, steps, decisions, path):
        arr.setflags(write=False)
    return SMDPResult(Q, options, returns, steps, decisions, chosen, path, reached, seconds, params)
