"""An LMDP as a gymnasium environment whose actions are next-state distributions (essay 3.1).

In an LMDP the agent does not pick one of a few discrete actions: it picks the whole
distribution ``u(.|s)`` of the next state, anywhere on the support of the passive dynamics
``p(.|s)``, and pays for it ``temperature * KL(u || p(.|s))`` (3.1.2-3.1.5). The essay calls
these "continuous concurrent actions" (after 3.1.21). :class:`LMDPEnv` exposes exactly that
interface for any :class:`~lmdp.LMDP`; :class:`GridWorldLMDPEnv` is the chapter-5 grid world
with it.
"""

from __future__ import annotations

from os import PathLike
from typing import Any

import gymnasium as gym
import numpy as np
import scipy.sparse as sp
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from numpy.typing import ArrayLike

from .._validate import positions
from ..domains.gridworld import GridWorld
from ..model import LMDP
from ._common import (
    GridFrames,
    check_cell_size,
    check_render_mode,
    reset_state,
    resolve_state,
    warn_no_render_mode,
)
from .gridworld import InvalidActionError

__all__ = ["GridWorldLMDPEnv", "LMDPEnv"]


class LMDPEnv(gym.Env):
    """A first-exit LMDP whose action in state ``s`` is the next-state distribution ``u(.|s)``.

    ## Description

    The environment of the essay's section 3.1: an agent in state ``s`` chooses any
    distribution ``u(.|s)`` over the states that the passive dynamics ``p(.|s) = P[s]`` can
    reach, the next state is drawn from ``u``, and the agent is paid the state reward minus
    the KL divergence from the passive dynamics (3.1.4). The optimal policy of
    :func:`lmdp.solve` (:meth:`lmdp.Solution.policy`, (3.1.13)) fed as the action earns, in
    expectation, the optimal value ``V(s)``.

    ## Action Space

    ``Box(0, 1, shape=(width,), float64)`` with ``width`` the largest number of next states of
    any state (the largest row count of ``P``). Slot ``k`` of the action is the
    (unnormalised) weight of the ``k``-th next state of the current state, in increasing
    state order: ``info["next_states"][k]``; ``info["action_mask"]`` marks the slots in use
    and the other slots are ignored. The weights are normalised, ``u = w / sum(w)``, so any
    non-negative vector with a positive weight on the support is a valid action and every
    sample of the action space is one (with probability 1); a weight may be 0 (that next
    state is then never drawn) and values above 1 are accepted. :meth:`to_action` turns a
    next-state distribution over all states (e.g. a row of :meth:`lmdp.Solution.policy`)
    into an action.

    ## Observation Space

    ``Discrete(n_states)``: the state index.

    ## Rewards

    From a non-terminal state ``s``, choosing ``u`` and moving to ``s'``::

        reward = r(s) + R(s, s') - temperature * KL(u || p(.|s)) + [s' terminal] * r(s')

    with ``r`` the model's state rewards, ``R`` its transition rewards (section 3.2; 0 when
    there are none) and ``KL(u || p) = sum_j u_j log(u_j / p_j)``. The expected return from
    ``s`` under the optimal policy is the first-exit value ``V(s) = temperature * log z(s)``
    of :func:`lmdp.solve` (the terminal value ``V(t) = r(t)`` is paid on entering ``t``).
    The KL term is the expectation over ``u``; ``info["log_ratio"]`` holds the sampled
    ``log(u(s')/p(s'|s))``, with which the per-episode sum
    ``sum(r(s) + R(s, s') - temperature * log_ratio) + r(s_T)`` equals ``V(s_0)`` exactly
    under the optimal policy. A reward of ``-inf`` (a model state with reward ``-inf``,
    e.g. a hole of :class:`lmdp.GridWorld`) is returned as ``-inf``.

    ## Starting State

    ``start``; without it, each episode starts in a non-terminal state drawn uniformly with
    ``np_random``. ``reset(options={"start": s})`` starts one episode in ``s``.

    ## Episode End

    The episode terminates on entering a terminal state. There is no time limit unless the
    environment is wrapped (``gymnasium.make(..., max_episode_steps=...)``). A step from a
    terminal state leaves it, with reward 0 and ``terminated=True``; the action is then
    only checked for its shape.

    ## Information

    After ``reset`` and every ``step``, for the state just observed: ``"next_states"``
    (``(width,)`` int64, -1 in unused slots), ``"passive"`` (``(width,)`` float64, ``p(.|s)``
    on the slots, 0 elsewhere) and ``"action_mask"`` (``(width,)`` bool). After a step
    also ``"kl"``, ``KL(u || p)`` of the action just taken, and ``"log_ratio"``.

    ## Arguments

    Parameters
    ----------
    model : LMDP
        The problem (first-exit; its temperature weighs the KL cost).
    start : int, optional
        Start state, non-terminal. Default: uniform over the non-terminal states.
    render_mode : {None, "ansi"}, optional
        ``"ansi"``: :meth:`render` returns a line with the state and its passive dynamics.

    Attributes
    ----------
    model : LMDP
    width : int
        Length of an action (the largest number of next states).

    Raises
    ------
    TypeError
        If ``model`` is not an :class:`~lmdp.LMDP`, or ``start`` is not an integer state (or
        a pair of integers).
    ValueError
        For a ``start`` out of range or terminal, a bad ``render_mode``, or a model without
        non-terminal states.

    Notes
    -----
    Why weights and not logits: a softmax over unbounded logits would need an unbounded
    ``Box`` (which gymnasium's checker flags) and could not express ``u_j = 0``, which an
    optimal policy needs wherever ``z_j = 0`` (a hole). Weights in ``[0, 1]`` express every
    distribution on the support (scale it so that its largest entry is 1).

    Examples
    --------
    >>> import numpy as np, lmdp
    >>> from lmdp.envs import LMDPEnv
    >>> model = lmdp.GridWorld.named("tiny", hole_reward=-1000.0).to_lmdp()
    >>> env = LMDPEnv(model, start=0)
    >>> env.width
    4
    >>> obs, info = env.reset(seed=0)
    >>> info["next_states"], info["passive"].round(3)
    (array([ 0,  1,  3, -1]), array([0.333, 0.333, 0.333, 0.   ]))
    >>> obs, reward, terminated, truncated, info = env.step([0.0, 1.0, 0.0, 0.0])  # surely right
    >>> obs, round(reward, 4), round(float(-1 - np.log(3)), 4)
    (1, -2.0986, -2.0986)
    >>> policy = lmdp.solve(model).policy
    >>> action = env.to_action(policy[obs])  # the optimal u(.|s) as an action
    >>> bool(np.isclose(action[info["action_mask"]].sum(), 1.0))
    True
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}
    #: The map of :class:`GridWorldLMDPEnv` (None here: plain state indices).
    grid: GridWorld | None = None

    def __init__(self, model: LMDP, *, start: int | None = None, render_mode: str | None = None):
        if not isinstance(model, LMDP):
            raise TypeError(f"model must be an lmdp.LMDP, got {type(model).__name__}")
        self.render_mode = check_render_mode(render_mode, self.metadata)
        self.model = model
        P = model.P  # canonical CSR: sorted indices, no stored zeros
        self._indptr, self._indices, self._p = P.indptr, P.indices, P.data
        with np.errstate(divide="ignore"):
            self._log_p = np.log(P.data)
        self._terminal = model.terminal
        self._rewards = model.rewards
        self._tau = float(model.temperature)
        self._tr = None
        if model.transition_rewards is not None:
            R = model.transition_rewards
            pos, _ = positions(P, R)  # the model checked that R lies on P's pattern
            self._tr = np.zeros(P.nnz)
            self._tr[pos] = R.data
        n = model.n_states
        self.width = int(np.diff(P.indptr).max())
        self.observation_space = spaces.Discrete(n)
        self.action_space = spaces.Box(0.0, 1.0, shape=(self.width,), dtype=np.float64)
        self._starts = model.N
        if self._starts.size == 0:
            raise ValueError("the model has no non-terminal state to start from")
        self._start = None if start is None else resolve_state(start, n, self._terminal, grid=self.grid)
        self._state: int | None = None

    @property
    def state(self) -> int | None:
        """The current state index (None before the first :meth:`reset`)."""
        return self._state

    # ------------------------------------------------------------------ actions
    def support(self, state: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The next states of ``state`` (default: the current one) and their passive probabilities.

        Parameters
        ----------
        state : int, optional
            A state index; default the current state.

        Returns
        -------
        next_states : ndarray of int
            Increasing; slot ``k`` of an action weighs ``next_states[k]``.
        passive : ndarray of float
            ``p(next_states | state)``, positive, summing to 1.
        """
        s = self._which(state)
        lo, hi = self._indptr[s], self._indptr[s + 1]
        return self._indices[lo:hi].astype(np.int64), self._p[lo:hi].copy()

    def to_action(self, distribution: ArrayLike | sp.spmatrix | sp.sparray, state: int | None = None) -> np.ndarray:
        """The action that chooses ``distribution`` as the next-state distribution of ``state``.

        Parameters
        ----------
        distribution : array_like of shape (n_states,) or scipy.sparse matrix of shape (1, n_states)
            Non-negative weights of the next states (normalised here), e.g. ``policy[s]`` for
            ``policy = solution.policy``. Weights outside the passive support of ``state``
            must be 0.
        state : int, optional
            Default: the current state.

        Returns
        -------
        ndarray, shape (width,)
            The normalised distribution on the slots of ``state`` (0 in unused slots): an
            element of :attr:`action_space`.

        Raises
        ------
        ValueError
            For a wrong shape, a negative or non-finite weight, weight outside the passive
            support (an infinite KL cost) or no weight at all.
        """
        s = self._which(state)
        n = self.model.n_states
        if sp.issparse(distribution):
            d = sp.csr_matrix(distribution)
            if d.shape != (1, n):
                raise ValueError(f"a sparse distribution must have shape (1, {n}), got {d.shape}")
            d.sum_duplicates()
            idx, val = d.indices.astype(np.int64), np.asarray(d.data, dtype=np.float64)
        else:
            try:
                arr = np.asarray(distribution, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError("distribution must be an array of numbers") from None
            if arr.shape != (n,):
                raise ValueError(f"distribution must have shape ({n},), got {arr.shape}")
            idx = np.flatnonzero(arr)
            val = arr[idx]
        if not np.all(np.isfinite(val)) or np.any(val < 0):
            raise ValueError("distribution must be non-negative and finite")
        lo, hi = self._indptr[s], self._indptr[s + 1]
        support = self._indices[lo:hi]
        slot = np.minimum(np.searchsorted(support, idx), support.size - 1)
        inside = support[slot] == idx
        outside = val[~inside] > 0
        if outside.any():
            bad = idx[~inside][outside]
            raise ValueError(
                f"distribution puts weight on {bad.size} states outside the passive support of state {s} "
                f"(an infinite KL cost), first: {', '.join(str(int(j)) for j in bad[:5])}"
            )
        out = np.zeros(self.width)
        np.add.at(out, slot[inside], val[inside])
        total = out.sum()
        if not total > 0:
            raise ValueError(f"distribution has no weight on the passive support of state {s}")
        return out / total

    def _which(self, state) -> int:
        if state is None:
            if self._state is None:
                raise ResetNeeded("no current state: call reset() first or pass state=")
            return self._state
        if isinstance(state, (bool, np.bool_)) or not isinstance(state, (int, np.integer)):
            raise TypeError(f"state must be a state index, got {state!r}")
        if not 0 <= state < self.model.n_states:
            raise ValueError(f"state {int(state)} is out of range [0, {self.model.n_states})")
        return int(state)

    def _weights(self, action, m: int) -> np.ndarray:
        """The first ``m`` entries of ``action``, checked: finite, non-negative, not all zero."""
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidActionError(f"action must be an array of {self.width} weights, got {action!r}") from None
        if a.shape != (self.width,):
            raise InvalidActionError(f"action must have shape ({self.width},), got {a.shape}")
        w = a[:m]
        if not np.all(np.isfinite(w)):
            raise InvalidActionError(f"action weights must be finite, got {w.tolist()} on the {m} slots in use")
        if np.any(w < 0):
            raise InvalidActionError(
                f"action weights must be non-negative, got {w.tolist()} on the {m} slots in use "
                "(weights, not logits: see the LMDPEnv notes)"
            )
        top = w.max()
        if not top > 0:
            raise InvalidActionError(
                f"action puts no weight on the {m} next states of the current state (slots 0..{m - 1}); "
                "at least one weight must be positive"
            )
        return w / top  # no overflow in the sum below

    # ------------------------------------------------------------------ the gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[int, dict[str, Any]]:
        """Start an episode.

        Parameters
        ----------
        seed : int, optional
            Seeds ``self.np_random``.
        options : dict, optional
            ``{"start": s}``: start this episode in state ``s``.

        Returns
        -------
        observation : int
        info : dict
        """
        super().reset(seed=seed)
        s = reset_state(self, options, self.model.n_states)
        self._state = s
        return s, self._info(s)

    def step(self, action: ArrayLike) -> tuple[int, float, bool, bool, dict[str, Any]]:
        """Move to a next state drawn from the chosen distribution.

        Parameters
        ----------
        action : array_like, shape (width,)
            Non-negative weights of the next states (see the class notes).

        Returns
        -------
        observation : int
        reward : float
        terminated : bool
        truncated : bool
            Always False.
        info : dict

        Raises
        ------
        gymnasium.error.ResetNeeded
            Before the first :meth:`reset`.
        InvalidActionError
            For an action of the wrong shape, with a negative or non-finite weight in a slot in
            use, or without positive weight (a :class:`gymnasium.error.InvalidAction` and a
            ValueError).
        """
        if self._state is None:
            raise ResetNeeded("call reset() before step()")
        s = self._state
        lo, hi = int(self._indptr[s]), int(self._indptr[s + 1])
        if self._terminal[s]:  # absorbing: the episode is over
            if np.shape(action) != (self.width,):
                raise InvalidActionError(f"action must have shape ({self.width},), got {np.shape(action)}")
            info = self._info(s)
            info.update(kl=0.0, log_ratio=0.0)
            return s, 0.0, True, False, info
        w = self._weights(action, hi - lo)
        u = w / w.sum()
        on = u > 0
        log_p = self._log_p[lo:hi]
        log_u = np.zeros_like(u)
        log_u[on] = np.log(u[on])
        kl = max(float(np.dot(u[on], log_u[on] - log_p[on])), 0.0)
        cum = np.cumsum(u)
        k = int(np.searchsorted(cum, self.np_random.random() * cum[-1], side="right"))
        if k >= u.size or not on[k]:  # rounding at the top end: the last slot with weight
            k = int(np.flatnonzero(on)[-1])
        t = lo + k
        s2 = int(self._indices[t])
        reward = self._rewards[s] - self._tau * kl
        if self._tr is not None:
            reward += self._tr[t]
        terminated = bool(self._terminal[s2])
        if terminated:
            reward += self._rewards[s2]
        self._state = s2
        info = self._info(s2)
        info.update(kl=kl, log_ratio=float(log_u[k] - log_p[k]))
        return s2, float(reward), terminated, False, info

    def render(self) -> str | np.ndarray | None:
        """The current frame for the render mode (None, with a gymnasium warning, without one)."""
        if self.render_mode is None:
            return warn_no_render_mode(self, "lmdp/LMDP-v0", self.metadata["render_modes"][0])
        return self._frame()

    def _frame(self):
        s = self._state
        if s is None:
            return "no state (call reset())\n"
        if self._terminal[s]:
            return f"state {s} (terminal)\n"
        nxt, p = self.support(s)
        pairs = ", ".join(f"{j}: {q:.3g}" for j, q in zip(nxt.tolist(), p.tolist()))
        return f"state {s}; passive next states {{{pairs}}}\n"

    def _info(self, s: int) -> dict:
        lo, hi = self._indptr[s], self._indptr[s + 1]
        m = hi - lo
        nxt = np.full(self.width, -1, dtype=np.int64)
        nxt[:m] = self._indices[lo:hi]
        passive = np.zeros(self.width)
        passive[:m] = self._p[lo:hi]
        mask = np.zeros(self.width, dtype=bool)
        mask[:m] = True
        return {"next_states": nxt, "passive": passive, "action_mask": mask}


class GridWorldLMDPEnv(GridFrames, LMDPEnv):
    """The chapter-5 grid world with the LMDP's concurrent actions (next-state distributions).

    ## Description

    :class:`LMDPEnv` on ``grid.to_lmdp()`` (:meth:`lmdp.GridWorld.to_lmdp`): in each cell the
    agent chooses the distribution of its next cell among staying and the admissible moves
    (the passive dynamics are uniform over them) and pays the KL divergence from the
    uniform choice. ``lmdp/GridWorld-v0`` is the same map with the five discrete MDP actions.

    ## Action Space

    ``Box(0, 1, shape=(width,), float64)``, ``width`` at most 5 (stay and four moves):
    weights of the next cells ``info["next_states"]`` in increasing state order, i.e. up,
    left, stay, right, down where admissible; see :class:`LMDPEnv`.

    ## Observation Space

    ``Discrete(n_states)``: the state index of the agent's cell; ``info["position"]`` is its
    ``(row, col)``.

    ## Rewards

    As in :class:`LMDPEnv`: ``step_reward - temperature * KL(u || p)`` per step, plus
    ``goal_reward`` or ``hole_reward`` on entering a goal or a hole.

    ## Starting State

    The map's ``X`` or ``start`` (a state index or ``(row, col)``); else uniform over the
    non-terminal cells. ``reset(options={"start": ...})`` as in :class:`LMDPEnv`.

    ## Episode End

    On entering a goal or a hole; truncation by ``TimeLimit``: ``max_episode_steps=500`` for
    ``lmdp/GridWorldLMDP-v0``.

    ## Arguments

    Parameters
    ----------
    map : str, os.PathLike or GridWorld, optional
        As for :class:`~lmdp.envs.GridWorldEnv`. Default ``"paper"``.
    render_mode : {None, "ansi", "rgb_array"}, optional
        As for :class:`~lmdp.envs.GridWorldEnv`.
    hole_reward : float, optional
        Reward of a hole. Default -1000, finite like the MDP environment's ``hole_penalty``
        (also for a GridWorld passed as ``map``); ``-inf`` gives the essay's forbidden holes,
        whose entry then returns a reward of ``-inf``.
    step_reward, goal_reward, stay_weight, temperature : float, optional
        Parameters of :class:`lmdp.GridWorld`; None (the default) keeps the map's
        (-1, +10, 1, 1, or those of a GridWorld passed as ``map``).
    start : int or (int, int), optional
        Start state instead of the map's ``X``.
    cell_size : int, optional
        Pixels per cell of ``rgb_array`` frames (see :class:`~lmdp.envs.GridWorldEnv`).

    Attributes
    ----------
    grid : GridWorld
        The map (with the parameters applied).
    model : LMDP
        ``grid.to_lmdp()``.

    Examples
    --------
    >>> import gymnasium as gym
    >>> import lmdp.envs
    >>> env = gym.make("lmdp/GridWorldLMDP-v0", map="tiny")
    >>> obs, info = env.reset(seed=0)
    >>> obs, info["position"], info["next_states"]
    (0, (0, 0), array([ 0,  1,  3, -1]))
    >>> obs, reward, terminated, truncated, info = env.step(info["passive"])  # the passive dynamics: KL 0
    >>> reward, info["kl"]
    (-1.0, 0.0)
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}

    def __init__(
        self,
        map: str | PathLike | GridWorld = "paper",
        *,
        render_mode: str | None = None,
        hole_reward: float = -1000.0,
        step_reward: float | None = None,
        goal_reward: float | None = None,
        stay_weight: float | None = None,
        temperature: float | None = None,
        start: int | tuple[int, int] | None = None,
        cell_size: int | None = None,
    ) -> None:
        check_render_mode(render_mode, self.metadata)
        self.grid = GridWorld.load(map, step_reward=step_reward, goal_reward=goal_reward, hole_reward=hole_reward,
                             stay_weight=stay_weight, temperature=temperature)
        self.cell_size = check_cell_size(cell_size, self.grid.shape)
        if start is None:
            start = self.grid.start
        super().__init__(self.grid.to_lmdp(), start=start, render_mode=render_mode)

    def _info(self, s: int) -> dict:
        info = super()._info(s)
        info["position"] = self.grid.cell_of(s)
        return info

