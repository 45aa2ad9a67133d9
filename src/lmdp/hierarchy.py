"""Hierarchical LMDPs (essay section 4.2, Algorithm 3; Saxe, Earle and Rosman 2017).

Each layer is an *augmented* multitask LMDP: the states of the layer below plus one new
terminal *subtask state* per subtask, entered from the subtask's site with probability
``exit_probability`` (``P_NS``). The layer above has the subtask states as its non-terminal
states and the original terminal states as its terminals, with the passive dynamics of
(4.2.1) and (4.2.2): from subtask ``i``, started at its site, where does the walk of the
layer below leave - through which subtask state, or which terminal state?

:class:`HierarchicalLMDP` builds that stack with full basis solves and runs Algorithm 3 as
written. :class:`LocalHierarchicalLMDP` is the scalable form of section 4.3: each basis task
is solved on its neighbourhood only, the layer above is composed from that basis, and the
base policy is evaluated lazily where the agent is.

Both share one interface: construction builds the layers (cheap; ``from_grid`` passes the grid
to the constructor), ``presolve(tol=1e-11, workers=None, client=None, callback=None)`` solves
every layer's :class:`lmdp.Basis` (``bases``) and returns the object, and ``run(r_T=None, *,
start=None, rng=None, max_steps=100_000)`` samples one episode, only once presolved (else a
``ValueError``: ``run`` never presolves by itself).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Optional

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike

from . import _kernels
from ._callbacks import notifier
from ._positive import solve_positive_system, support_order
from ._validate import check_count, check_state, resolve_rng
from .basis import Basis, Exact, OnDask, Truncated, presolve_with
from .model import LMDP
from .multitask import MultitaskLMDP
from .policy import controlled_policy

if TYPE_CHECKING:
    from .domains import GridWorld

__all__ = ["HierarchicalLMDP", "HierarchyRun", "Layer", "LocalHierarchicalLMDP", "augment", "higher_layer", "place_subtasks"]


def augment(model: LMDP, sites: ArrayLike, *, exit_probability: float = 0.1) -> LMDP:
    """The augmented LMDP of (4.2): ``model`` plus one terminal subtask state per site.

    Parameters
    ----------
    model : LMDP
    sites : array_like of int
        Non-terminal states of ``model``; subtask ``k`` is entered from ``sites[k]``.
    exit_probability : float
        ``P_NS[sites[k], k]``; the site's other transitions are scaled by ``1 - exit_probability``.

    Returns
    -------
    LMDP
        States ``0 .. n-1`` as in ``model``, then the subtask states ``n .. n + K - 1``
        (terminal, absorbing, reward 0 until a task sets it).
    """
    sites = np.asarray(sites, dtype=np.int64)
    n, K = model.n_states, sites.size
    if K == 0:
        raise ValueError("a layer needs at least one subtask site")
    if np.unique(sites).size != K or sites.min() < 0 or sites.max() >= n:
        raise ValueError(f"sites must be {K} distinct states in [0, {n})")
    if model.terminal[sites].any():
        raise ValueError(f"subtask sites must be non-terminal, got terminal states {sites[model.terminal[sites]][:5].tolist()}")
    if not 0.0 < exit_probability < 1.0:
        raise ValueError(f"exit_probability must be in (0, 1), got {exit_probability}")
    scale = np.ones(n)
    scale[sites] = 1.0 - exit_probability
    P = sp.diags(scale) @ model.P
    exits = sp.csr_matrix((np.full(K, exit_probability), (sites, np.arange(K))), shape=(n, K))
    top = sp.hstack([P, exits])
    bottom = sp.hstack([sp.csr_matrix((K, n)), sp.identity(K)])
    Paug = sp.vstack([top, bottom]).tocsr()
    rewards = np.concatenate([model.rewards, np.zeros(K)])
    terminal = np.concatenate([model.terminal, np.ones(K, dtype=bool)])
    R = None
    if model.transition_rewards is not None:
        R = sp.block_diag([model.transition_rewards, sp.csr_matrix((K, K))]).tocsr()
    return LMDP(Paug, rewards, terminal, temperature=model.temperature, transition_rewards=R)


def higher_layer(aug: LMDP, n_base: int, sites: ArrayLike, *, step_reward: float = -1.0) -> tuple[LMDP, sp.csr_matrix]:
    """The layer above an augmented LMDP: passive dynamics (4.2.1) and (4.2.2).

    Parameters
    ----------
    aug : LMDP
        An augmented LMDP from :func:`augment` (its last ``K`` states are the subtask states).
    n_base : int
        Number of states of the un-augmented model.
    sites : array_like of int
        The subtask sites (as given to :func:`augment`).
    step_reward : float
        Reward of every non-terminal state of the higher layer (one higher-level step).

    Returns
    -------
    model : LMDP
        States ``0 .. K-1`` the subtasks (non-terminal), then the terminal states of the base
        model in their order. Row ``i`` is ``e_{site_i}^T (I - P_NN)^{-1} [P_NS, P_NT]``: the
        distribution of where the passive walk of the layer below, started at the site of
        subtask ``i``, ends.
    exit_matrix : scipy.sparse.csr_matrix
        The same rows as one (K, K + |T_base|) matrix.
    """
    sites = np.asarray(sites, dtype=np.int64)
    K = sites.size
    base_T = np.flatnonzero(aug.terminal[:n_base])
    # only the states with a path to a terminal: a closed group of states without one (walled-in
    # cells, a region with no goal and no site) would make I - P_NN singular; a walk that enters
    # such a group never exits, and the rows below are conditioned on exiting
    P0 = aug.P
    N = aug.N[_kernels.reverse_reach(P0.indptr, P0.indices, aug.terminal, np.ones(aug.n_states, np.bool_))[aug.N]]
    pos = np.full(aug.n_states, -1)
    pos[N] = np.arange(N.size)
    PN = aug.P[N]
    A = (sp.identity(N.size, format="csc") - PN[:, N]).tocsc()
    E = np.zeros((N.size, K))
    E[pos[sites], np.arange(K)] = 1.0
    # Y = (I - P_NN)^-T E: row i of Y^T is e_site_i^T (I - P_NN)^-1
    Y = spla.splu(A.T.tocsc()).solve(E) if N.size > 1 else E / A.toarray()[0, 0]
    exits = PN[:, np.concatenate([np.arange(n_base, n_base + K), base_T])]
    H = np.asarray(exits.T @ Y).T  # (K, K + |T|)
    H = np.maximum(H, 0.0)
    H /= H.sum(axis=1, keepdims=True)
    H[H < 1e-15] = 0.0
    H /= H.sum(axis=1, keepdims=True)
    nT = base_T.size
    P = sp.bmat([[sp.csr_matrix(H)], [sp.hstack([sp.csr_matrix((nT, K)), sp.identity(nT)])]]).tocsr()
    rewards = np.concatenate([np.full(K, float(step_reward)), aug.rewards[base_T]])
    terminal = np.concatenate([np.zeros(K, dtype=bool), np.ones(nT, dtype=bool)])
    return LMDP(P, rewards, terminal, temperature=aug.temperature), sp.csr_matrix(H)


def place_subtasks(model: LMDP, *, spacing: int | None = None) -> np.ndarray:
    """One subtask site every ``spacing`` non-terminal states, in order of hop distance to the
    terminal states (section 4.3: ``spacing ~ log n`` by default).

    Parameters
    ----------
    model : LMDP
        The base model.
    spacing : int, optional
        Non-terminal states per site (default ``max(2, round(log n))``).

    Returns
    -------
    ndarray of int
        The sites, sorted.
    """
    n = model.n_states
    s = max(2, int(round(np.log(n)))) if spacing is None else int(spacing)
    if s < 1:
        raise ValueError(f"spacing must be >= 1, got {spacing}")
    P = model.P
    order = support_order(P.indptr, P.indices, np.where(model.terminal, 0.0, -np.inf))
    order = order[~model.terminal[order]]
    return np.sort(order[s // 2 :: s])


@dataclass(frozen=True, eq=False)
class Layer:
    """One layer of the hierarchy: an augmented multitask LMDP and where its subtasks sit.

    Attributes
    ----------
    model : LMDP
        The augmented LMDP (the layer's own states, then its subtask states).
    n_base : int
        States before augmentation.
    sites : ndarray
        ``sites[k]``: the state (of this layer) from which subtask ``k`` is entered.
    multitask : MultitaskLMDP or None
        The composition of the layer's presolved basis over its terminal states (``Q_T = I``);
        None until :meth:`HierarchicalLMDP.presolve`.
    """

    model: LMDP
    n_base: int
    sites: np.ndarray
    multitask: Optional[MultitaskLMDP] = None

    @property
    def n_subtasks(self) -> int:
        return self.sites.size

    @property
    def base_terminals(self) -> np.ndarray:
        """Terminal states of this layer that are not subtask states."""
        return np.flatnonzero(self.model.terminal[: self.n_base])


@dataclass(frozen=True, eq=False)
class HierarchyRun:
    """One episode of Algorithm 3.

    Attributes
    ----------
    trajectory : ndarray of int
        Base-layer states visited (the start first).
    events : list of tuple
        ``(step, layer, subtask)`` each time a subtask state was entered and the layer above
        was consulted.
    total_reward : float
        Sum of the base rewards along the trajectory (the final state's reward included).
    reached_goal : bool
        Whether the episode ended in a terminal state with a finite reward (a goal, not a
        hole of reward ``-inf``).
    steps : int
    seconds : float
    reached_terminal : bool
        Whether the episode ended in a terminal state at all (not at ``max_steps``); the same
        name as :attr:`lmdp.QLearningResult.reached_terminal`.
    """

    trajectory: np.ndarray = field(repr=False)
    events: list = field(repr=False)
    total_reward: float
    reached_goal: bool
    steps: int
    seconds: float
    reached_terminal: bool = False


class _Hierarchy:
    """The interface both hierarchies share: construct (cheap: the layers' models), :meth:`presolve`
    (every layer's :class:`lmdp.Basis`), :meth:`run` (one episode; only once presolved)."""

    #: default tolerance of the layers' log-domain basis solves
    TOL = 1e-11

    base: LMDP
    grid: object
    presolve_seconds: Optional[float]

    @property
    def is_presolved(self) -> bool:
        """Whether :meth:`presolve` has run (then :meth:`run` can)."""
        return self.presolve_seconds is not None

    @property
    def bases(self) -> tuple[Basis, ...]:
        """The presolved basis of every layer, bottom first (empty before :meth:`presolve`)."""
        raise NotImplementedError

    def _strategy(self, client) -> Exact | Truncated | OnDask:
        raise NotImplementedError

    def _models(self) -> list[LMDP]:
        """The model of each layer whose basis :meth:`presolve` solves."""
        raise NotImplementedError

    def _install(self, bases: list[Basis]) -> None:
        raise NotImplementedError

    def presolve(self, *, tol: float = TOL, workers: int | None = None, client=None, callback=None):
        """Presolve the basis of every layer (Algorithm 3, lines 2-4); returns ``self``.

        Parameters
        ----------
        tol : float
            Tolerance of the log-domain basis solves (default 1e-11).
        workers : int, optional
            Threads that solve blocks of basis columns side by side (default: the CPUs this
            process may use).
        client : distributed.Client, optional
            Solve them on a Dask cluster instead (:class:`lmdp.OnDask`; not with ``workers``).
        callback : callable, optional
            ``callback(progress)`` with an :class:`lmdp.Progress` (stage ``"presolve"``,
            ``detail`` the layer, ``done`` and ``total`` its blocks of basis columns); the older
            ``callback(done, total)`` still works, with a ``DeprecationWarning``.

        Returns
        -------
        self
            With :attr:`bases` set; a presolve that fails leaves the object as it was.
        """
        if client is not None and workers is not None:
            raise ValueError("give workers (local threads) or client (a Dask cluster), not both")
        t0 = time.perf_counter()
        models = self._models()
        bases = []
        for l, model in enumerate(models):
            notify = None if callback is None else notifier(callback, "presolve", detail=f"layer {l + 1} of {len(models)}")
            bases.append(presolve_with(model, self._strategy(client), tol=tol, workers=workers, notify=notify))
        self._install(bases)
        self.presolve_seconds = time.perf_counter() - t0
        return self

    def run(self, r_T=None, *, start: int | None = None, rng=None, max_steps: int = 100_000,
            seed=None) -> HierarchyRun:
        """Sample one episode from ``start`` until a terminal state or ``max_steps`` steps.

        Parameters
        ----------
        r_T : array_like, optional
            Rewards of the base terminal states (default: the base model's own).
        start : int, optional
            Base start state (default: the grid's ``X``).
        rng : int, numpy.random.Generator or None
            Randomness (SPEC 7): the same seed gives the same episode.
        max_steps : int
            Most base-layer steps (default 100,000).
        seed : int, numpy.random.Generator or None
            Deprecated name of ``rng``.

        Returns
        -------
        HierarchyRun

        Raises
        ------
        ValueError
            Before :meth:`presolve` (``run`` never presolves by itself), and for bad inputs.
        """
        gen = resolve_rng(rng, seed, where=f"{type(self).__name__}.run")
        r_T, state = _run_inputs(self, r_T, start, max_steps)
        if not self.is_presolved:
            raise ValueError(f"this {type(self).__name__} is not presolved: call presolve() first "
                             f"({type(self).__name__}.from_grid(grid).presolve().run())")
        t0 = time.perf_counter()
        traj, events, steps = self._episode(r_T, state, gen, max_steps)
        base = self.base
        traj = np.asarray(traj, dtype=np.int64)
        end = int(traj[-1])
        total = float(np.sum(base.rewards[traj]))
        reached = bool(base.terminal[end] and base.rewards[end] > -np.inf)
        return HierarchyRun(traj, events, total, reached, steps, time.perf_counter() - t0,
                            reached_terminal=bool(base.terminal[end]))

    def _episode(self, r_T: np.ndarray, state: int, rng: np.random.Generator, max_steps: int):
        """``(trajectory, events, steps)`` of one episode (the inputs checked)."""
        raise NotImplementedError


class HierarchicalLMDP(_Hierarchy):
    """A stack of multitask LMDPs, solved once and run online by Algorithm 3 (section 4.2).

    Parameters
    ----------
    base : LMDP
        The problem's LMDP (layer 1 before augmentation).
    sites : sequence of array_like
        ``sites[l]``: the subtask sites of layer ``l + 1`` (states of that layer); each layer
        above is built from the one below by (4.2.1) and (4.2.2).
    exit_probability : float
        ``P_NS`` mass at each site (default 0.1).
    subtask_rewards : {"value", "policy"}
        How the layer above sets the subtask rewards ``r_S`` of the layer below after subtask
        ``k`` was entered. ``"value"`` (default): ``r_S = V^{l+1}``, the higher layer's value of
        each subtask (Algorithm 3: "reward of next level <- log z"). ``"policy"``: the text's
        ``r_S = subtask_scale * (pi^{l+1}(.|k) - p^{l+1}(.|k))``; with the self-transition
        suppressed every neighbouring subtask gains, so the agent can shuttle between two of
        them (measured on ``rooms(4, 5)``: 13 of 20 runs reach the goal within 10,000 steps,
        against 20 of 20 with ``"value"``). Either way the subtask just entered gets ``-inf``.
    subtask_scale : float
        The factor of ``"policy"`` subtask rewards.
    forget_visited : bool
        Give every subtask already entered in this episode the reward ``-inf`` on the base
        layer (default True), so that the agent never shuttles between two subtasks.
    initial_subtask_reward : float
        Reward of every subtask state before the layer above has been consulted ("small
        rewards to encourage exploration"); default -1.
    higher_step_reward : float
        Reward of one step between subtasks in every higher layer (default -1).
    grid : GridWorld, optional
        The grid the base model comes from (:meth:`from_grid` passes it): its ``X`` is the
        default start of :meth:`run`, and figures draw on it.

    Notes
    -----
    Construction builds the layers (cheap); :meth:`presolve` solves one exact multitask basis
    per layer (``|T| + K`` tasks on the base layer, :class:`lmdp.Exact`); afterwards every task
    and every re-planning is a blend (section 4.1). :meth:`run` before :meth:`presolve` is a
    ``ValueError``.
    """

    def __init__(self, base: LMDP, sites: Sequence[ArrayLike], *, exit_probability: float = 0.1,
                 subtask_rewards: str = "value", subtask_scale: float = 5.0, initial_subtask_reward: float = -1.0,
                 higher_step_reward: float = -1.0, forget_visited: bool = True, grid: GridWorld | None = None) -> None:
        if len(sites) == 0:
            raise ValueError("a hierarchy needs the subtask sites of at least one layer")
        if subtask_rewards not in ("value", "policy"):
            raise ValueError(f"subtask_rewards must be 'value' or 'policy', got {subtask_rewards!r}")
        self.subtask_rewards = subtask_rewards
        self.forget_visited = bool(forget_visited)
        self.base = base
        self.grid = grid
        self.exit_probability = float(exit_probability)
        self.subtask_scale = float(subtask_scale)
        self.initial_subtask_reward = float(initial_subtask_reward)
        self.higher_step_reward = float(higher_step_reward)
        t0 = time.perf_counter()
        self.layers: list[Layer] = []
        model = base
        for s in sites:
            s = np.asarray(s, dtype=np.int64)
            aug = augment(model, s, exit_probability=self.exit_probability)
            self.layers.append(Layer(aug, model.n_states, s))
            model, _ = higher_layer(aug, model.n_states, s, step_reward=self.higher_step_reward)
        self.top = model
        self.build_seconds = time.perf_counter() - t0
        self.presolve_seconds: float | None = None

    @classmethod
    def from_grid(cls, grid: GridWorld, *, subtasks: Sequence[tuple[int, int]] | None = None,
                  layers: int | None = None, spacing: int | None = None,
                  **params) -> HierarchicalLMDP:
        """A hierarchy over a grid world: subtasks at the map's ``S`` cells (or placed).

        Parameters
        ----------
        grid : GridWorld
        subtasks : sequence of (row, col), optional
            Subtask cells of the first layer; default the map's ``S`` cells, or, if it has
            none, one every ``spacing ~ log n`` states (:func:`place_subtasks`).
        layers : int, optional
            Number of subtask layers (default 1; 2 or more stack further layers, each with
            automatically placed subtasks).
        spacing : int, optional
            Spacing of automatically placed subtasks.
        **params
            Keyword parameters of :class:`HierarchicalLMDP`.
        """
        base = grid.to_lmdp()
        if subtasks is None:
            subtasks = grid.subtasks
        first = (np.array([grid.state_of(r, c) for r, c in subtasks], dtype=np.int64) if len(subtasks)
                 else place_subtasks(base, spacing=spacing))
        sites = [first]
        n_layers = 1 if layers is None else int(layers)
        if n_layers < 1:
            raise ValueError(f"layers must be >= 1, got {layers}")
        h = cls(base, sites, grid=grid, **params)
        for _ in range(n_layers - 1):
            nxt = place_subtasks(h.top, spacing=spacing)
            if nxt.size == 0:
                break
            sites.append(nxt)
            h = cls(base, sites, grid=grid, **params)
        return h

    @property
    def bases(self) -> tuple[Basis, ...]:
        """The exact basis of every layer, bottom first (empty before :meth:`presolve`)."""
        return tuple(layer.multitask.basis for layer in self.layers if layer.multitask is not None)

    def _models(self) -> list[LMDP]:
        return [layer.model for layer in self.layers]

    def _strategy(self, client):
        return Exact() if client is None else OnDask(client)

    def _install(self, bases: list[Basis]) -> None:
        self.layers = [replace(layer, multitask=MultitaskLMDP(b)) for layer, b in zip(self.layers, bases)]

    # ------------------------------------------------------------------ Algorithm 3
    def _solve_layer(self, l: int, r_T: np.ndarray, r_S: np.ndarray):
        """Blend layer ``l``'s basis for base terminal rewards ``r_T`` and subtask rewards ``r_S``."""
        layer = self.layers[l]
        m = layer.model
        r = np.empty(m.T.size)
        tpos = np.full(m.n_states, -1)
        tpos[m.T] = np.arange(m.T.size)
        r[tpos[layer.base_terminals]] = r_T
        r[tpos[np.arange(layer.n_base, m.n_states)]] = r_S
        return layer.multitask.solve_task(r)

    def _subtask_rewards(self, l: int, k: int, r_T: np.ndarray, r_S_above: list) -> np.ndarray:
        """``r_S`` of layer ``l`` after entering its subtask ``k``: ``scale (pi^{l+1} - p^{l+1})``."""
        if l + 1 < len(self.layers):
            above = self.layers[l + 1]
            hit = np.flatnonzero(above.sites == k)
            if hit.size:  # subtask k is itself a site of the layer above: that layer re-plans first
                r_S_above[l + 1] = self._subtask_rewards(l + 1, int(hit[0]), r_T, r_S_above)
            sol = self._solve_layer(l + 1, r_T, r_S_above[l + 1])
            model = above.model
        else:
            model = self.top.with_terminal_rewards(r_T)
            from .solve import solve

            sol = solve(model)
        K = self.layers[l].n_subtasks
        if self.subtask_rewards == "value":
            r_S = sol.V[:K].copy()  # Algorithm 3: the reward of the next level is log z of its states
        else:
            pi = controlled_policy(model, sol.log_z)
            r_S = self.subtask_scale * (pi[k].toarray().ravel() - model.P[k].toarray().ravel())[:K]
        r_S[k] = -np.inf  # just left it: do not re-enter at once
        return r_S

    def _episode(self, r_T: np.ndarray, state: int, rng: np.random.Generator, max_steps: int):
        """Algorithm 3 online: sample the base policy; on entering a subtask state go up, re-plan,
        come back down."""
        base = self.base
        r_S = [np.full(layer.n_subtasks, self.initial_subtask_reward) for layer in self.layers]
        sol = self._solve_layer(0, r_T, r_S[0])
        pi = sol.policy
        traj = [state]
        events = []
        visited = np.zeros(self.layers[0].n_subtasks, dtype=bool)
        n0 = self.layers[0].n_base
        steps = 0
        while steps < max_steps and not base.terminal[state]:
            a, b = pi.indptr[state], pi.indptr[state + 1]
            w = pi.data[a:b]
            nxt = int(pi.indices[a + rng.choice(b - a, p=w / w.sum())])
            if nxt < n0:
                state = nxt
                traj.append(state)
                steps += 1
                continue
            k = nxt - n0  # entered subtask state k: go up, re-plan, come back down
            events.append((steps, 1, k))
            visited[k] = True
            r_S[0] = self._subtask_rewards(0, k, r_T, r_S)
            if self.forget_visited:
                r_S[0][visited] = -np.inf
            pi = self._solve_layer(0, r_T, r_S[0]).policy
        return traj, events, steps


def _run_inputs(h, r_T, start, max_steps) -> tuple[np.ndarray, int]:
    """The checked inputs of ``run``: terminal rewards of the base model's shape and a start state
    (the grid's ``X`` when not given); ``max_steps`` a count >= 0."""
    base = h.base
    check_count("max_steps", max_steps, 0)
    if r_T is None:
        r_T = base.rewards[base.T]
    else:
        try:
            r_T = np.asarray(r_T, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"r_T must be an array of {base.T.size} numbers (one per terminal state)") from None
        if r_T.shape != (base.T.size,):
            raise ValueError(f"r_T must have shape ({base.T.size},) (one reward per terminal state), got {r_T.shape}")
        if np.any(np.isnan(r_T)) or np.any(r_T == np.inf):
            raise ValueError("r_T must not contain NaN or +inf")
    if start is None:
        start = getattr(h.grid, "start", None)
        if start is None:
            raise ValueError("no start state: pass start= (the map has no 'X')")
    return r_T, check_state("start", start, base.n_states)


# ---------------------------------------------------------------------------- local (scalable) form
class LocalHierarchicalLMDP(_Hierarchy):
    """A two-layer hierarchy whose presolve and execution touch only neighbourhoods (section 4.3).

    Every basis task of the augmented base layer (one per subtask state and per terminal
    state) is solved only on the states within ``radius`` hops of its terminal
    (:class:`lmdp.Truncated`, ``radius=``), so the presolve costs ``O(n r^2)`` for subtasks
    every ``~r`` states instead of the ``O(n^2 / r)`` of full basis solves. The layer above is
    composed from that basis: by linearity (4.1.1) the desirability of subtask ``i``'s site
    satisfies ``z_S(i) = sum_j Z(site_i, S_j) z_S(j) + sum_t Z(site_i, t) q_t``, a positive
    system over the subtasks alone. Its solution sets the subtask rewards
    ``r_S = temperature * log z_S`` of the base layer (Algorithm 3's "reward of the next
    level <- log z"), and the base policy is evaluated lazily, only where the agent is.

    Parameters
    ----------
    base : LMDP
    sites : array_like of int
        Subtask sites (non-terminal states of ``base``).
    radius : int
        Hop radius of the local solves; every state must lie within it of some subtask site
        or terminal state (:meth:`from_grid` chooses it).
    exit_probability : float
        ``P_NS`` at each site, as in :func:`augment`.
    grid : GridWorld, optional
        The grid the base model comes from (:meth:`from_grid` passes it): its ``X`` is the
        default start of :meth:`run`.

    Notes
    -----
    Construction builds the augmented layer (cheap); :meth:`presolve` solves its local basis;
    :meth:`run` before :meth:`presolve` is a ``ValueError``, as are :attr:`log_Z` and
    :attr:`basis_entries`.
    """

    def __init__(self, base: LMDP, sites: ArrayLike, *, radius: int, exit_probability: float = 0.1,
                 grid: GridWorld | None = None) -> None:
        self.base = base
        self.grid = grid
        self.sites = np.asarray(sites, dtype=np.int64)
        self.radius = check_count("radius", radius, 1)
        self.aug = augment(base, self.sites, exit_probability=exit_probability)
        self.basis: Basis | None = None
        self.presolve_seconds: float | None = None
        self._log_Z: sp.csr_matrix | None = None

    @classmethod
    def from_grid(cls, grid: GridWorld, *, radius: int | None = None, **params) -> LocalHierarchicalLMDP:
        """On a grid world's ``S`` cells (or automatically placed sites).

        Parameters
        ----------
        grid : GridWorld
            The map; its LMDP is the base model.
        radius : int, optional
            Hops of every local task; default twice the largest hop distance from any state to
            its nearest site or rewarding terminal.
        **params
            Passed to the constructor (``exit_probability``).
        """
        from . import _kernels

        base = grid.to_lmdp()
        sites = np.array([grid.state_of(r, c) for r, c in grid.subtasks], dtype=np.int64)
        if sites.size == 0:
            sites = place_subtasks(base)
        if radius is None:
            src = np.zeros(base.n_states, bool)
            src[sites] = True
            src[base.T[base.rewards[base.T] > -np.inf]] = True  # a hole's task never carries weight
            P = base.P
            d = _kernels.hop_distance(P.indptr, P.indices, src, np.ones(base.n_states, np.bool_))
            radius = 2 * int(max(d.max(), 1))
        return cls(base, sites, radius=radius, grid=grid, **params)

    @property
    def bases(self) -> tuple[Basis, ...]:
        """``(basis,)``: the local basis of the base layer (empty before :meth:`presolve`)."""
        return () if self.basis is None else (self.basis,)

    def _models(self) -> list[LMDP]:
        return [self.aug]

    def _strategy(self, client):
        cut = Truncated(radius=self.radius)
        return cut if client is None else OnDask(client, truncation=cut)

    def _install(self, bases: list[Basis]) -> None:
        self.basis = bases[0]
        E = self.basis.log_Z_N
        self._log_Z = sp.csr_matrix((E.data, E.indices, E.indptr), shape=E.shape)  # states x tasks, log z

    @property
    def presolve_converged(self) -> bool:
        """Whether every local solve met ``tol``."""
        return self._presolved_basis().converged

    def _presolved_basis(self) -> Basis:
        if self.basis is None:
            raise ValueError("this LocalHierarchicalLMDP is not presolved: call presolve() first")
        return self.basis

    @property
    def log_Z(self) -> sp.csr_matrix:
        """``log Z`` of the local basis, states by tasks (CSR of the entries: a stored 0 is ``z = 1``)."""
        self._presolved_basis()
        return self._log_Z

    @property
    def basis_entries(self) -> int:
        """Stored entries of the local basis (its memory is 12 bytes each)."""
        return self._presolved_basis().log_Z_N.nnz

    def _top(self, r_T: np.ndarray) -> np.ndarray:
        """``log z_S`` of every subtask for base terminal rewards ``r_T`` (the composed layer above)."""
        aug, n0, K = self.aug, self.base.n_states, self.sites.size
        tpos = np.full(aug.n_states, -1)
        tpos[aug.T] = np.arange(aug.T.size)
        col_kind = np.full(aug.T.size, -1)  # task column -> subtask index, or -1 for a base terminal
        col_kind[tpos[n0:]] = np.arange(K)
        logq = np.full(aug.T.size, -np.inf)
        logq[tpos[self.base.T]] = r_T / self.base.temperature
        posN = np.full(aug.n_states, -1)
        posN[aug.N] = np.arange(aug.N.size)
        Z = self.log_Z[posN[self.sites]].tocoo()  # rows: subtasks (their sites), columns: tasks
        to_S = col_kind[Z.col] >= 0
        A = sp.csr_matrix((Z.data[to_S], (Z.row[to_S], col_kind[Z.col[to_S]])), shape=(K, K))
        A.sum_duplicates()
        A.sort_indices()
        bt = Z.data[~to_S] + logq[Z.col[~to_S]]
        logb = np.full(K, -np.inf)
        np.logaddexp.at(logb, Z.row[~to_S], bt)
        return solve_positive_system(A.indptr.astype(np.int64), A.indices.astype(np.int64), A.data, logb,
                                     tol=1e-12).log_x

    def _log_z_rows(self, states: np.ndarray, logw: np.ndarray) -> np.ndarray:
        """``log z`` of the blended task at the given non-terminal (N-index) states only."""
        L = self.log_Z
        out = np.full(states.size, -np.inf)
        for n, i in enumerate(states):
            a, b = L.indptr[i], L.indptr[i + 1]
            x = L.data[a:b] + logw[L.indices[a:b]]
            mx = x.max(initial=-np.inf)
            if mx > -np.inf:
                out[n] = mx + np.log(np.exp(x - mx).sum())
        return out

    def _episode(self, r_T: np.ndarray, start: int, rng: np.random.Generator, max_steps: int):
        """The base policy of the blend ``[r_T, r_S]``, evaluated where the agent is; each entry
        into a subtask state is an event (the layer above has already fixed ``r_S``; the subtask
        just entered is not re-entered before another)."""
        base, aug = self.base, self.aug
        n0 = base.n_states
        tpos = np.full(aug.n_states, -1)
        tpos[aug.T] = np.arange(aug.T.size)
        logw = np.full(aug.T.size, -np.inf)  # log q of every augmented terminal: the blend weights
        logw[tpos[base.T]] = r_T / base.temperature
        log_zS = self._top(r_T)
        logw[tpos[n0:]] = log_zS
        posN = np.full(aug.n_states, -1)
        posN[aug.N] = np.arange(aug.N.size)
        P, logL = aug.P, aug.log_Lambda_data
        state = int(start)
        traj, events, steps, last = [state], [], 0, -1
        while steps < max_steps and not base.terminal[state]:
            a, b = P.indptr[state], P.indptr[state + 1]
            nb = P.indices[a:b]
            term = aug.terminal[nb]
            u = np.empty(nb.size)
            u[term] = logw[tpos[nb[term]]]
            u[~term] = self._log_z_rows(posN[nb[~term]], logw)
            x = logL[a:b] + u
            mx = x.max()
            if mx == -np.inf:  # outside every neighbourhood: move passively, never into q = 0
                x = np.where(np.isneginf(u) & term, -np.inf, np.log(P.data[a:b]))
                mx = x.max()
            p = np.exp(x - mx)
            nxt = int(nb[rng.choice(nb.size, p=p / p.sum())])
            if nxt < n0:
                state = nxt
                traj.append(state)
                steps += 1
                continue
            k = nxt - n0
            events.append((steps, 1, k))
            if last >= 0:
                logw[tpos[n0 + last]] = log_zS[last]
            logw[tpos[n0 + k]] = -np.inf
            last = k
        return traj, events, steps
