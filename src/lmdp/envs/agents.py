"""Agents that walk a changing grid world (:class:`~lmdp.envs.DynamicGridWorldEnv`) step by step.

Two kinds, as in the essay's last chapter:

- planners, which know the map and re-plan the moment it changes: :class:`LMDPAgent` (the
  optimal LMDP policy of the map as it is, re-solved after each change; with
  ``hierarchical=True`` the hierarchical LMDP of Algorithm 3, presolved again);
- learners, which only see cells and rewards and have to relearn: :class:`QLearningAgent`
  (epsilon-greedy tabular Q-learning, 2.3.7) and :class:`ZLearningAgent` (Z-learning, 3.2.7,
  with greedy sampling and importance weights; it knows the passive dynamics and the terminal
  rewards, as :func:`lmdp.z_learning` does, and learns the desirability of the other cells).

Every table is indexed by the environment's observations, the cell indices ``row * width +
col``, so a learner's table needs no remapping when walls appear (the state numbering of the
grid changes; its cells do not). :func:`run_episode` runs one episode of any of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from .._replan import replan
from .._validate import RngLike, check_number, resolve_rng
from ..domains.gridworld import GridWorld
from ..learning.qlearning import q_update
from .dynamic import DynamicGridWorldEnv

__all__ = ["Episode", "LMDPAgent", "QLearningAgent", "ZLearningAgent", "action_towards", "run_episode"]

_STAY = 4


def _state_at(grid: GridWorld, cell: int) -> int:
    """The state of ``grid`` at cell index ``cell`` (``row * width + col``)."""
    return grid.state_of(*divmod(int(cell), grid.shape[1]))


def _next_index(nxt: np.ndarray, p: np.ndarray, s: int, rng: np.random.Generator, explore: bool,
                mass: float = 1.0) -> int:
    """Which of the successors ``nxt`` of state ``s`` to go to: one drawn from ``p`` (summing to
    ``mass``; ``explore``) or the most likely one bar staying put (ties: the first)."""
    if explore:
        return min(int(np.searchsorted(np.cumsum(p), rng.random() * mass, side="right")), nxt.size - 1)
    return int(np.argmax(np.where(nxt == s, -1.0, p)))


def action_towards(width: int, cell: int, next_cell: int) -> int:
    """The action of :data:`~lmdp.domains.gridworld.ACTIONS` that moves from one cell index to a neighbour.

    Parameters
    ----------
    width : int
        The grid's width (cell index ``row * width + col``).
    cell, next_cell : int
        Cell indices, the same or 4-neighbours.

    Returns
    -------
    int
        0 up, 1 down, 2 left, 3 right, 4 stay.

    Raises
    ------
    ValueError
        If the cells are not neighbours.

    Examples
    --------
    >>> action_towards(10, 73, 63), action_towards(10, 73, 74), action_towards(10, 73, 73)
    (0, 3, 4)
    """
    (r, c), (r2, c2) = divmod(int(cell), width), divmod(int(next_cell), width)
    move = {(-1, 0): 0, (1, 0): 1, (0, -1): 2, (0, 1): 3, (0, 0): _STAY}.get((r2 - r, c2 - c))
    if move is None:
        raise ValueError(f"cells {(r, c)} and {(r2, c2)} are not neighbours")
    return move


class LMDPAgent:
    """The optimal LMDP policy of the map as it is, re-planned after every change.

    Parameters
    ----------
    hierarchical : bool, optional
        Follow the hierarchical LMDP of Algorithm 3 (:class:`lmdp.HierarchicalLMDP` on the
        map's ``S`` cells or automatically placed subtasks), presolved again after each change,
        instead of the flat optimal policy. Default False.
    rng : int, numpy.random.Generator or None, optional
        Randomness of the sampled next states: same seed, same walk.
    method : str, optional
        Solver of :func:`lmdp.solve` for the flat agent. Default ``"auto"``.
    tol : float, optional
        Its tolerance. Default 1e-10.

    Attributes
    ----------
    replans : int
        How many times the agent planned (the first plan included; a map it planned for
        lately, such as the map a new episode starts on again, is not planned again).
    plan_seconds : float
        Seconds spent planning, all plans together.

    Notes
    -----
    The flat agent samples the next state from ``u(.|s)`` (3.1.13) (``explore=True``) or
    takes the most likely one (``explore=False``) and moves there. Re-planning is
    :func:`lmdp._replan.replan`: the incremental :func:`lmdp.resolve` from the previous
    solution (a full solve for the first plan). The hierarchical
    agent samples one episode of Algorithm 3 from where it stands and follows it; it samples
    again after a change or when a slip took it off its path.
    """

    def __init__(self, *, hierarchical: bool = False, rng: RngLike = None, method: str = "auto",
                 tol: float = 1e-10) -> None:
        self.hierarchical = bool(hierarchical)
        self.rng = resolve_rng(rng, where="LMDPAgent")
        self.method, self.tol = method, tol
        self.replans = 0
        self.plan_seconds = 0.0
        self._grid: GridWorld | None = None
        self._solution = None
        self._hierarchy = None
        self._path: list[int] = []
        self._plans: dict[tuple, tuple] = {}  # the last few maps planned, for episodes that go back to one

    def _plan(self, grid: GridWorld) -> None:
        import time

        key = (grid.shape, grid.cells.tobytes(), tuple(grid._params().values()))
        cached = self._plans.get(key)
        if cached is not None:  # back on a map planned before (a new episode on it)
            self._solution, self._hierarchy = cached
            self._grid, self._path = grid, []
            return
        t0 = time.perf_counter()
        if self.hierarchical:
            from ..hierarchy import HierarchicalLMDP

            self._hierarchy = HierarchicalLMDP.from_grid(grid).presolve()
        else:
            self._solution = replan(self._solution, self._grid, grid, method=self.method, tol=self.tol)
        self._grid = grid
        self._path = []
        self.replans += 1
        self.plan_seconds += time.perf_counter() - t0
        if len(self._plans) >= 4:
            self._plans.pop(next(iter(self._plans)))
        self._plans[key] = (self._solution, self._hierarchy)

    def begin(self, env: DynamicGridWorldEnv) -> None:
        """Start an episode on ``env`` (its unwrapped :class:`~lmdp.envs.DynamicGridWorldEnv`).

        Parameters
        ----------
        env : DynamicGridWorldEnv
        """
        self._env = env
        if env.grid is not self._grid:
            self._plan(env.grid)
        self._path = []

    def act(self, obs: int, *, explore: bool = True) -> int:
        """The action from cell ``obs``, re-planning first if the map changed.

        Parameters
        ----------
        obs : int
            The agent's cell index.
        explore : bool, optional
            Sample the next state (True, the policy itself) or take the most likely one.

        Returns
        -------
        int
        """
        grid = self._env.grid
        if grid is not self._grid:
            self._plan(grid)
        w = grid.shape[1]
        s = _state_at(grid, obs)
        if self.hierarchical:
            if len(self._path) < 2 or self._path[0] != obs:
                run = self._hierarchy.run(start=s, rng=self.rng, max_steps=10 * grid.n_states + 100)
                self._path = [int(grid._cell_index[t]) for t in run.trajectory]
            if len(self._path) < 2:
                return _STAY
            self._path.pop(0)
            return action_towards(w, obs, self._path[0])
        pol = self._solution.policy
        lo, hi = pol.indptr[s], pol.indptr[s + 1]
        nxt, p = pol.indices[lo:hi], pol.data[lo:hi]
        j = nxt[_next_index(nxt, p, s, self.rng, explore, p.sum())]
        return action_towards(w, obs, int(grid._cell_index[j]))

    def observe(self, obs: int, action: int, reward: float, next_obs: int, terminated: bool, *,
                learn: bool = True) -> None:
        """A planner learns nothing from a step (it re-plans when the map changes).

        Parameters
        ----------
        obs, action, reward, next_obs, terminated, learn
            The step, as for the learners.
        """


class QLearningAgent:
    """Epsilon-greedy tabular Q-learning (2.3.7) over the environment's cells.

    Parameters
    ----------
    n_cells : int
        The size of the observation space (``height * width``).
    alpha : float, optional
        Learning rate in (0, 1]. Default 0.1.
    discount : float, optional
        Default 1 (the episodes end).
    epsilon, epsilon_decay, epsilon_min : float, optional
        Exploration: ``epsilon`` (default 1) times ``epsilon_decay`` (0.99) after each episode,
        down to ``epsilon_min`` (0.01), as :func:`lmdp.q_learning`.
    rng : int, numpy.random.Generator or None, optional
        Randomness of exploration.

    Attributes
    ----------
    Q : ndarray, shape (n_cells, 5)
        The table; rows of cells never visited stay 0.
    epsilon : float
        The exploration rate of the next episode.
    """

    def __init__(self, n_cells: int, *, alpha: float = 0.1, discount: float = 1.0, epsilon: float = 1.0,
                 epsilon_decay: float = 0.99, epsilon_min: float = 0.01, rng: RngLike = None) -> None:
        self.Q = np.zeros((int(n_cells), 5))
        self.alpha = check_number("alpha", alpha, 0.0, 1.0, lo_open=True)
        self.discount = check_number("discount", discount, 0.0, 1.0, lo_open=True)
        self.epsilon = check_number("epsilon", epsilon, 0.0, 1.0)
        self.epsilon_decay = check_number("epsilon_decay", epsilon_decay, 0.0, 1.0)
        self.epsilon_min = check_number("epsilon_min", epsilon_min, 0.0, 1.0)
        self.rng = resolve_rng(rng, where="QLearningAgent")
        self._episodes = 0

    def begin(self, env: DynamicGridWorldEnv) -> None:
        """Start an episode (epsilon decays once per episode after the first).

        Parameters
        ----------
        env : DynamicGridWorldEnv
        """
        if self._episodes:
            self.epsilon = max(self.epsilon_min, self.epsilon * self.epsilon_decay)
        self._episodes += 1

    def act(self, obs: int, *, explore: bool = True) -> int:
        """Epsilon-greedy (``explore``) or greedy action (first on ties, as :func:`lmdp.q_learning`).

        Parameters
        ----------
        obs : int
            The cell index.
        explore : bool, optional
            Default True.

        Returns
        -------
        int
        """
        if explore and self.rng.random() < self.epsilon:
            return int(self.rng.integers(5))
        return int(np.argmax(self.Q[obs]))

    def observe(self, obs: int, action: int, reward: float, next_obs: int, terminated: bool, *,
                learn: bool = True) -> None:
        """One Q-learning update (:func:`lmdp.learning.q_update`).

        Parameters
        ----------
        obs, action, reward, next_obs, terminated
            The step taken.
        learn : bool, optional
            False: no update (an evaluation run).
        """
        if learn:
            nxt = 0.0 if terminated else float(self.Q[next_obs].max())
            self.Q[obs, action] = q_update(float(self.Q[obs, action]), float(reward), nxt, self.alpha, self.discount)


class ZLearningAgent:
    """Z-learning (3.2.7) over the environment's cells, acting greedily on what it learned.

    Parameters
    ----------
    n_cells : int
        The size of the observation space (``height * width``).
    alpha : float, optional
        Constant learning rate in (0, 1] (a changing world needs one that does not decay).
        Default 0.1.
    rng : int, numpy.random.Generator or None, optional
        Randomness of the sampled next states.

    Attributes
    ----------
    log_z : ndarray, shape (n_cells,)
        ``log z`` of each cell: 0 (``z = 1``, optimistic) until learned.

    Notes
    -----
    In a cell ``i`` the agent draws the next cell from ``u(j|i) ~ p(j|i) z_j`` over the passive
    successors ``p(.|i)`` of the map as it is (a terminal ``j`` counts ``z_j = q_j``), moves
    there and updates ``z_i <- (1 - alpha) z_i + alpha exp(R / T) z_j' p(j'|i) / u(j'|i)``
    for the cell ``j'`` it reached and the reward ``R`` it was paid (``z_j' = 1`` on entering a
    terminal cell, whose reward is in ``R``), in log space (:func:`lmdp.learning.log_z_update`'s
    arithmetic).
    """

    def __init__(self, n_cells: int, *, alpha: float = 0.1, rng: RngLike = None) -> None:
        self.log_z = np.zeros(int(n_cells))
        self.alpha = check_number("alpha", alpha, 0.0, 1.0, lo_open=True)
        self.rng = resolve_rng(rng, where="ZLearningAgent")
        self._grid = None
        self._u = None

    def _model(self, grid: GridWorld):
        if grid is not self._grid:
            m = grid.to_lmdp()
            self._grid, self._P, self._T = grid, m.P, m.temperature
            self._terminal = m.terminal
            self._cells = grid._cell_index  # the cell of each state
            with np.errstate(divide="ignore"):
                self._log_q = m.rewards / m.temperature
        return self._grid

    def begin(self, env: DynamicGridWorldEnv) -> None:
        """Start an episode on ``env``.

        Parameters
        ----------
        env : DynamicGridWorldEnv
        """
        self._env = env
        self._model(env.grid)

    def act(self, obs: int, *, explore: bool = True) -> int:
        """A next cell drawn from ``u(.|i) ~ p(.|i) z`` (``explore``) or the most likely one, as an action.

        Parameters
        ----------
        obs : int
            The cell index.
        explore : bool, optional
            Default True.

        Returns
        -------
        int
        """
        grid = self._model(self._env.grid)
        s = _state_at(grid, obs)
        lo, hi = self._P.indptr[s], self._P.indptr[s + 1]
        nxt = self._P.indices[lo:hi]
        cells = self._cells[nxt]
        with np.errstate(divide="ignore"):
            logw = np.log(self._P.data[lo:hi]) + np.where(self._terminal[nxt], self._log_q[nxt], self.log_z[cells])
        top = logw.max()
        if not np.isfinite(top):
            u = self._P.data[lo:hi] / self._P.data[lo:hi].sum()
        else:
            u = np.exp(logw - top)
            u /= u.sum()
        self._u = (s, nxt, u)
        k = _next_index(nxt, u, s, self.rng, explore)
        return action_towards(grid.shape[1], obs, int(cells[k]))

    def observe(self, obs: int, action: int, reward: float, next_obs: int, terminated: bool, *,
                learn: bool = True) -> None:
        """One Z-learning update of ``obs``'s desirability from the step taken.

        Parameters
        ----------
        obs, action, reward, next_obs, terminated
            The step taken.
        learn : bool, optional
            False: no update (an evaluation run).
        """
        if not learn or self._u is None:
            return
        s, nxt, u = self._u
        grid = self._grid
        j = int(grid._state_index.ravel()[next_obs])  # -1: a wall
        hit = np.flatnonzero(nxt == j)
        if hit.size == 0 or u[hit[0]] == 0.0:
            return
        k = int(hit[0])
        p = self._P.data[self._P.indptr[s] + k]
        target = reward / self._T + (0.0 if terminated else self.log_z[next_obs]) + math.log(p / u[k])
        a = self.alpha
        self.log_z[obs] = np.logaddexp(math.log1p(-a) + self.log_z[obs] if a < 1 else -np.inf, math.log(a) + target)


@dataclass(frozen=True, eq=False)
class Episode:
    """One episode of :func:`run_episode`.

    Attributes
    ----------
    cells : ndarray of int
        Cell indices visited, the start first.
    total_reward : float
        Sum of the rewards.
    steps : int
    reached_goal : bool
        Whether it ended in a goal.
    changes : list of int
        The steps after which the map changed.
    grids : list of GridWorld
        The map at the start and after each change (``len(changes) + 1`` of them).
    """

    cells: np.ndarray = field(repr=False)
    total_reward: float
    steps: int
    reached_goal: bool
    changes: list = field(default_factory=list)
    grids: list = field(default_factory=list, repr=False)


def run_episode(env: gym.Env, agent: LMDPAgent | QLearningAgent | ZLearningAgent, *, learn: bool = True, explore: bool = True, seed: int | None = None,
                options: dict | None = None, max_steps: int | None = None) -> Episode:
    """Run one episode of ``agent`` on ``env`` (a :class:`~lmdp.envs.DynamicGridWorldEnv`, wrapped or not).

    Parameters
    ----------
    env : gymnasium.Env
        ``gymnasium.make("lmdp/DynamicGridWorld-v0", ...)`` or the class itself.
    agent : LMDPAgent, QLearningAgent or ZLearningAgent
    learn : bool, optional
        Let a learner update its table. Default True.
    explore : bool, optional
        Sample / explore (True) or act greedily. Default True.
    seed : int, optional
        Passed to ``env.reset``.
    options : dict, optional
        Passed to ``env.reset``.
    max_steps : int, optional
        Most steps (beside the environment's own time limit).

    Returns
    -------
    Episode

    Examples
    --------
    >>> import gymnasium as gym
    >>> import lmdp.envs
    >>> env = gym.make("lmdp/DynamicGridWorld-v0")
    >>> ep = run_episode(env, LMDPAgent(rng=0), seed=0)
    >>> ep.reached_goal, ep.changes
    (True, [5])
    """
    base = env.unwrapped
    obs, info = env.reset(seed=seed, options=options)
    agent.begin(base)
    cells, total, steps, changes, grids = [int(obs)], 0.0, 0, [], [base.grid]
    terminated = truncated = False
    while not (terminated or truncated) and (max_steps is None or steps < max_steps):
        a = agent.act(obs, explore=explore)
        nxt, reward, terminated, truncated, info = env.step(a)
        agent.observe(obs, a, reward, nxt, terminated, learn=learn)
        total += float(reward)
        steps += 1
        cells.append(int(nxt))
        if info["changed"]:
            changes.append(steps)
            grids.append(base.grid)
        obs = nxt
    reached = bool(terminated and base.grid.cells.ravel()[obs] == "$")
    return Episode(np.asarray(cells, dtype=np.int64), total, steps, reached, changes, grids)
