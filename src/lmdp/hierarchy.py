"""Hierarchical LMDPs (essay section 4.2, Algorithm 3; Saxe, Earle and Rosman 2017).

Each layer is an *augmented* multitask LMDP: the states of the layer below plus one new
terminal *subtask state* per subtask, entered from the subtask's site with probability
``exit_probability`` (``P_NS``). The layer above has the subtask states as its non-terminal
states and the original terminal states as its terminals: from subtask ``i``, started at its
site, where does the walk of the layer below leave - through which subtask state, or which
terminal state? :func:`higher_layer` answers with the passive dynamics of (4.2.1) and (4.2.2)
(the library reads (4.2.2) as ``P_NS^T (I - P_NN)^-1 P_NT``, not with the transposed inverse
the essay prints; see the essay map); :func:`composed_layer` weighs in the rewards of the walk,
from the presolved basis below, so that the values above are in the units of the base rewards.

:class:`HierarchicalLMDP` builds that stack with full basis solves and runs Algorithm 3 (the
layer above composed by default). :class:`LocalHierarchicalLMDP` is the scalable form of
section 4.3: each basis task is solved on its neighbourhood only, the layer above is composed
from that basis, and the base policy is evaluated lazily where the agent is. Both build on
every map the flat LMDP accepts (walled-in cells, regions that reach no goal, subtasks in
them), and a run from a state that can reach no goal ends at once (``outcome="unreachable"``).

Both share one interface: construction builds the layers (cheap; ``from_grid`` passes the grid
to the constructor), ``presolve(tol=1e-11, workers=None, client=None, callback=None)`` solves
every layer's :class:`lmdp.Basis` (``bases``) and returns the object, and ``run(r_T=None, *,
start=None, rng=None, max_steps=100_000)`` samples one episode, only once presolved (else a
``ValueError``: ``run`` never presolves by itself).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from types import SimpleNamespace
from typing import TYPE_CHECKING, NamedTuple, Optional

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit
from numpy.typing import ArrayLike

from . import _kernels
from ._callbacks import notifier
from ._changes import Change, _change_of, _changed_states, _invert
from ._positive import solve_positive_system, support_order
from ._validate import check_count, check_state, resolve_rng
from .basis import Basis, Exact, OnDask, Truncated, presolve_with
from ._presolve._update import _shrunk
from .model import LMDP, LogSystem, TerminalEdges, _contracts
from .multitask import MultitaskLMDP
from .policy import controlled_policy

if TYPE_CHECKING:
    from .domains import GridWorld

__all__ = ["HierarchicalLMDP", "HierarchyRun", "Layer", "LocalHierarchicalLMDP", "augment", "composed_layer", "higher_layer",
           "place_subtasks"]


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
    return _augment(model, sites, exit_probability)


def _augment(model: LMDP, sites: ArrayLike, exit_probability: float, _trusted: bool = False,
             _check_only: bool = False) -> LMDP | None:
    """:func:`augment`; with ``_trusted``, the augmented model (of a model without transition
    rewards) skips the constructor's passes over its entries (:meth:`LMDP._trusted`): the site
    rows scaled by ``1 - exit_probability`` and the exit columns appended keep ``P`` canonical
    and its rows summing to one, and the subtask states are absorbing. With ``_check_only``,
    only the checks of the sites and of ``exit_probability`` (their errors), and None."""
    sites = np.asarray(sites, dtype=np.int64)
    n, K = model.n_states, sites.size
    if K == 0:
        raise ValueError("a layer needs at least one subtask site")
    increasing = K == 1 or bool(np.all(sites[1:] > sites[:-1]))  # distinct without a sort (the S cells' order)
    if (not increasing and np.unique(sites).size != K) or sites.min() < 0 or sites.max() >= n:
        raise ValueError(f"sites must be {K} distinct states in [0, {n})")
    if model.terminal[sites].any():
        raise ValueError(f"subtask sites must be non-terminal, got terminal states {sites[model.terminal[sites]][:5].tolist()}")
    if not 0.0 < exit_probability < 1.0:
        raise ValueError(f"exit_probability must be in (0, 1), got {exit_probability}")
    if _check_only:
        return None
    P = model.P
    site_of = np.full(n, -1, np.int64)
    site_of[sites] = np.arange(K)
    nnz = P.nnz + 2 * K
    itype = np.int32 if n + K < 2**31 and nnz < 2**31 else np.int64
    indptr = np.empty(n + K + 1, itype)
    indices = np.empty(nnz, itype)
    data = np.empty(nnz)
    # [P (site rows scaled by 1 - exit_probability), P_NS; 0, I], written row by row (no COO copies)
    _augment_rows(P.indptr, P.indices, P.data, site_of, float(exit_probability), n, K, indptr, indices, data)
    Paug = sp.csr_matrix((data, indices, indptr), shape=(n + K, n + K))
    rewards = np.concatenate([model.rewards, np.zeros(K)])
    terminal = np.concatenate([model.terminal, np.ones(K, dtype=bool)])
    R = None
    if model.transition_rewards is not None:
        R = sp.block_diag([model.transition_rewards, sp.csr_matrix((K, K))]).tocsr()
    elif _trusted:
        return LMDP._trusted(Paug, rewards, terminal, temperature=model.temperature)
    return LMDP(Paug, rewards, terminal, temperature=model.temperature, transition_rewards=R)


@njit(cache=True, nogil=True)
def _augment_rows(indptr, indices, data, site_of, p_exit, n, K, out_ptr, out_ind, out_val):
    """The CSR arrays of :func:`augment`'s ``P``: row ``i`` of ``P`` (times ``1 - p_exit`` at a
    site, then its exit column ``n + k``), then the absorbing subtask rows."""
    w = 0
    for i in range(n):
        out_ptr[i] = w
        k = site_of[i]
        scale = 1.0 - p_exit if k >= 0 else 1.0
        for e in range(indptr[i], indptr[i + 1]):
            out_ind[w] = indices[e]
            out_val[w] = scale * data[e]
            w += 1
        if k >= 0:
            out_ind[w] = n + k
            out_val[w] = p_exit
            w += 1
    for k in range(K):
        out_ptr[n + k] = w
        out_ind[w] = n + k
        out_val[w] = 1.0
        w += 1
    out_ptr[n + K] = w


@njit(cache=True, nogil=True)
def _blend_rows(indptr, indices, data, logw, rows, out):
    """``out[a] = logsumexp_e(data[e] + logw[indices[e]])`` over the stored entries of CSR row
    ``rows[a]`` (``-inf`` where none is finite): the log desirability of a blend of a sparse basis."""
    for a in range(rows.size):
        i = rows[a]
        mx = -np.inf
        for e in range(indptr[i], indptr[i + 1]):
            x = data[e] + logw[indices[e]]
            if x > mx:
                mx = x
        if mx == -np.inf:
            out[a] = -np.inf
            continue
        acc = 0.0
        for e in range(indptr[i], indptr[i + 1]):
            x = data[e] + logw[indices[e]]
            if x > -np.inf:
                acc += np.exp(x - mx)
        out[a] = mx + np.log(acc)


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
        subtask ``i``, ends (``P_ST = P_NS^T (I - P_NN)^-1 P_NT`` up to the exit probability;
        the essay prints (4.2.2) with the inverse transposed). ``I - P_NN`` is solved on the
        states with a path to a terminal only, so that walled-in states and regions without a
        terminal or a site keep it regular; a row is conditioned on the walk's exiting.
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
    if order.size and order.size <= s // 2:  # fewer states than one spacing: one site in their middle
        return order[order.size // 2 : order.size // 2 + 1].copy()
    return np.sort(order[s // 2 :: s])


def composed_layer(aug: LMDP, n_base: int, sites: ArrayLike, basis: Basis) -> tuple[LMDP, sp.csr_matrix]:
    """The layer above an augmented LMDP, composed from its presolved basis (the default of
    :class:`HierarchicalLMDP`).

    Row ``i`` of the layer above is the basis at subtask ``i``'s site,
    ``Z(site_i, .) = e_site_i^T (I - Q_N P_NN)^-1 Q_N [P_NS, P_NT]`` over the subtask states and
    the base terminals: (4.2.1) and (4.2.2) with the rewards of the walk below weighed in
    (``Q_N = diag(exp(r_N / temperature))``; with ``r_N = 0`` the two coincide). As an LMDP,
    its passive dynamics are the rows normalised, ``P(i, .) = Z(site_i, .) / sum_j Z(site_i, j)``,
    and its reward ``r_i = temperature * log sum_j Z(site_i, j)``, so that its desirability
    solves ``z_S = Z(sites, S) z_S + Z(sites, T) q_T``: one step above is one whole walk below,
    priced in the rewards of the layer below (an option, as in section 2.4's SMDP). Its values
    are then exactly the base layer's at the sites, and the subtask rewards ``r_S = V`` they give
    (Algorithm 3) make the blended base policy follow the flat optimal one.

    Parameters
    ----------
    aug : LMDP
        An augmented LMDP from :func:`augment` (its last ``K`` states are the subtask states).
    n_base : int
        Number of states of the un-augmented model.
    sites : array_like of int
        The subtask sites (as given to :func:`augment`).
    basis : Basis
        ``lmdp.presolve(aug)``: one task per terminal state of ``aug`` (``Q_T = I``).

    Returns
    -------
    model : LMDP
        States ``0 .. K-1`` the subtasks (non-terminal), then the terminal states of the base
        model in their order (absorbing, with the base rewards).
    exit_matrix : scipy.sparse.csr_matrix
        ``P`` of the subtask rows, one (K, K + |T_base|) matrix.
    """
    sites = np.asarray(sites, dtype=np.int64)
    K = sites.size
    if not basis.identity:
        raise ValueError("composed_layer needs a basis of one task per terminal state (Q_T = I)")
    base_T = np.flatnonzero(aug.terminal[:n_base])
    tpos = np.full(aug.n_states, -1)
    tpos[aug.T] = np.arange(aug.T.size)
    posN = np.full(aug.n_states, -1)
    posN[aug.N] = np.arange(aug.N.size)
    cols = tpos[np.concatenate([np.arange(n_base, n_base + K), base_T])]
    L = _basis_rows(basis.log_Z_N, posN[sites])[:, cols]  # log Z(site_i, j)
    mx = np.max(L, axis=1)
    with np.errstate(under="ignore"):
        W = np.exp(L - mx[:, None])
    tot = W.sum(axis=1)
    W /= tot[:, None]
    lam = aug.temperature
    r = lam * (mx + np.log(tot))
    nT = base_T.size
    H = sp.csr_matrix(W)
    P = sp.bmat([[H], [sp.hstack([sp.csr_matrix((nT, K)), sp.identity(nT)])]]).tocsr()
    rewards = np.concatenate([r, aug.rewards[base_T]])
    terminal = np.concatenate([np.zeros(K, dtype=bool), np.ones(nT, dtype=bool)])
    return LMDP(P, rewards, terminal, temperature=lam), H


def _basis_rows(L, rows: np.ndarray) -> np.ndarray:
    """Rows of a stored ``log Z_N`` (dense, :class:`SparseLogBasis` or CSR of the logs) as a dense array."""
    rows = np.asarray(rows, dtype=np.int64)
    if isinstance(L, np.ndarray):
        return np.asarray(L[rows], dtype=np.float64)
    out = np.full((rows.size, L.shape[1]), -np.inf)
    for n, i in enumerate(rows):
        a, b = L.indptr[i], L.indptr[i + 1]
        out[n, L.indices[a:b]] = L.data[a:b]
    return out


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
    outcome : str
        How the episode ended: ``"goal"``; ``"terminal"`` (a terminal state of reward
        ``-inf``, a hole); ``"max_steps"``; or ``"unreachable"``: no terminal state of finite
        reward can be reached from where the agent stands (a start walled in, in a region
        without a goal), so the run stopped there instead of walking on.
    """

    trajectory: np.ndarray = field(repr=False)
    events: list = field(repr=False)
    total_reward: float
    reached_goal: bool
    steps: int
    seconds: float
    reached_terminal: bool = False
    outcome: str = "max_steps"


class _Walker:
    """Samples a layer's controlled policy (3.1.13) lazily: ``log z`` of a blend of its basis,
    ``log z = logsumexp_k(log Z_N[., k] + log w_k)``, only at the successors of the current state.

    ``L`` is the stored ``log Z_N`` (dense, :class:`lmdp.basis.SparseLogBasis` or a CSR of the
    logs, rows the non-terminal states, columns the terminal states in ``model.T`` order);
    ``reach`` marks the states from which a terminal of finite reward can be reached: where
    every successor has ``z = 0`` (only outside a truncated basis), the walker moves passively
    among those, and it stops where there is none.
    """

    def __init__(self, model: LMDP, L, reach: np.ndarray, tpos: np.ndarray | None = None,
                 posN: np.ndarray | None = None) -> None:
        self.model, self.L, self.reach = model, L, reach
        self.P, self.logL = model.P, model.log_Lambda_data
        if tpos is None:
            tpos = np.full(model.n_states, -1)
            tpos[model.T] = np.arange(model.T.size)
        if posN is None:
            posN = np.full(model.n_states, -1)
            posN[model.N] = np.arange(model.N.size)
        self.tpos, self.posN = tpos, posN
        self.dense = isinstance(L, np.ndarray)
        self._u = np.full(model.n_states, np.nan)  # log z of the states evaluated since the weights changed
        self._seen: list[np.ndarray] = []

    def set_weights(self, logw: np.ndarray) -> None:
        """``log w``: the log desirability of every terminal state (``model.T`` order)."""
        self.logw = np.asarray(logw, dtype=np.float64)
        if self.dense:
            self.cols = np.flatnonzero(np.isfinite(self.logw))
        for s in self._seen:
            self._u[s] = np.nan
        self._seen = []

    def _log_z(self, states: np.ndarray) -> np.ndarray:
        u = self._u[states]
        new = np.isnan(u)
        if new.any():
            todo = states[new]
            term = self.model.terminal[todo]
            v = np.empty(todo.size)
            v[term] = self.logw[self.tpos[todo[term]]]
            rows = self.posN[todo[~term]]
            if rows.size:
                if self.dense:
                    X = self.L[rows][:, self.cols] + self.logw[self.cols]
                    with np.errstate(invalid="ignore", under="ignore"):
                        mx = np.max(X, axis=1, initial=-np.inf)
                        safe = np.where(np.isfinite(mx), mx, 0.0)
                        acc = np.exp(X - safe[:, None]).sum(axis=1)
                    v[~term] = np.where(np.isfinite(mx), safe + np.log(np.where(acc > 0, acc, 1.0)), -np.inf)
                else:  # only the stored entries of these rows: O(entries), not O(tasks)
                    out = np.empty(rows.size)
                    if getattr(self.L, "merged", True):
                        _blend_rows(self.L.indptr, self.L.indices, self.L.data, self.logw, rows, out)
                    else:  # an updated basis not merged yet: these rows alone (MergedLogBasis)
                        ptr, ind, val = self.L.row_entries(rows)
                        _blend_rows(ptr, ind, val, self.logw, np.arange(rows.size), out)
                    v[~term] = out
            self._u[todo] = v
            self._seen.append(todo)
            u = self._u[states]
        return u

    def step(self, state: int, rng: np.random.Generator) -> int:
        """The next state drawn from the controlled policy at ``state``; -1 if no move leads towards a goal."""
        a, b = self.P.indptr[state], self.P.indptr[state + 1]
        nb = self.P.indices[a:b]
        x = self.logL[a:b] + self._log_z(nb)
        mx = x.max()
        if mx == -np.inf:  # z = 0 at every successor: outside a truncated basis; move passively
            x = np.where(self.reach[nb], self.logL[a:b], -np.inf)
            mx = x.max()
            if mx == -np.inf:
                return -1
        p = np.exp(x - mx)
        return int(nb[rng.choice(nb.size, p=p / p.sum())])


def _goal_reach(model: LMDP, rewarding: np.ndarray) -> np.ndarray:
    """Mask of the states of ``model`` with a path (under ``P``) to a terminal in ``rewarding``."""
    P = model.P
    src = np.zeros(model.n_states, np.bool_)
    src[rewarding] = True
    return _kernels.reverse_reach(P.indptr, P.indices, src, np.ones(model.n_states, np.bool_))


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

    def _n_bases(self) -> int:
        """Number of layers whose basis :meth:`presolve` solves."""
        raise NotImplementedError

    def _layer_model(self, l: int, bases: list[Basis]) -> LMDP:
        """The model of layer ``l``, given the bases of the layers below (solved first)."""
        raise NotImplementedError

    def _install(self, bases: list[Basis]) -> None:
        raise NotImplementedError

    @property
    def _augmented(self) -> LMDP:
        """The augmented base layer (the states the agent moves on, then the subtask states)."""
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
        n = self._n_bases()
        bases: list[Basis] = []
        for l in range(n):
            model = self._layer_model(l, bases)  # a composed layer needs the basis below it
            notify = None if callback is None else notifier(callback, "presolve", detail=f"layer {l + 1} of {n}")
            bases.append(presolve_with(model, self._strategy(client), tol=tol, workers=workers, notify=notify))
        self._install(bases)
        self.presolve_seconds = time.perf_counter() - t0
        return self

    def run(self, r_T=None, *, start: int | None = None, rng=None, max_steps: int = 100_000,
            seed=None) -> HierarchyRun:
        """Sample one episode from ``start`` until a terminal state or ``max_steps`` steps.

        An episode whose agent can reach no terminal state of finite reward (a start walled
        in, or in a region without a goal) ends at once, with ``outcome="unreachable"`` and
        ``reached_goal=False``: the agent does not walk on to ``max_steps``.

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
        base = self.base
        reach = self._reach(r_T)
        if base.terminal[state] or reach[state]:
            traj, events, steps = self._episode(r_T, state, gen, max_steps, reach)
        else:
            traj, events, steps = [state], [], 0
        traj = np.asarray(traj, dtype=np.int64)
        end = int(traj[-1])
        total = float(np.sum(base.rewards[traj]))
        reached = bool(base.terminal[end] and base.rewards[end] > -np.inf)
        if base.terminal[end]:
            outcome = "goal" if reached else "terminal"
        else:
            outcome = "unreachable" if not reach[end] or steps < max_steps else "max_steps"
        return HierarchyRun(traj, events, total, reached, steps, time.perf_counter() - t0,
                            reached_terminal=bool(base.terminal[end]), outcome=outcome)

    def _reach(self, r_T: np.ndarray) -> np.ndarray:
        """States of the augmented base layer with a path to a base terminal of finite reward ``r_T``."""
        key = np.isfinite(r_T).tobytes()
        cached = getattr(self, "_reach_cache", None)
        if cached is None or cached[0] != key:
            cached = (key, _goal_reach(self._augmented, self.base.T[np.isfinite(r_T)]))
            self._reach_cache = cached
        return cached[1]

    def _episode(self, r_T: np.ndarray, state: int, rng: np.random.Generator, max_steps: int, reach: np.ndarray):
        """``(trajectory, events, steps)`` of one episode (the inputs checked); ``reach`` as :meth:`_reach`."""
        raise NotImplementedError


class HierarchicalLMDP(_Hierarchy):
    """A stack of multitask LMDPs, solved once and run online by Algorithm 3 (section 4.2).

    Parameters
    ----------
    base : LMDP
        The problem's LMDP (layer 1 before augmentation).
    sites : sequence of array_like
        ``sites[l]``: the subtask sites of layer ``l + 1`` (states of that layer).
    exit_probability : float
        ``P_NS`` mass at each site (default 0.1).
    layer_above : {"composed", "passive"}
        How each layer above is built from the one below. ``"composed"`` (default): from the
        presolved basis below, :func:`composed_layer`: (4.2.1) and (4.2.2) with the rewards of
        the walk below weighed in, so that one step above costs what the walk below costs and
        the values above are the base layer's at the sites. ``"passive"``: the essay's formulas
        as printed, :func:`higher_layer`: the passive exit distributions, with
        ``higher_step_reward`` per step above whatever the walk below costs. The values of a
        passive layer above are not in the units of the base rewards: one step above (some 10
        base steps between doorways) costs 1, so the subtask rewards it sets differ by a few
        units from one subtask to the next, against ~10 units of walk between them, and the
        agent heads for the nearest subtask whichever way it lies (measured on
        ``rooms(10, 9)``: a mean episode of about 1,650 steps against the flat LMDP's 225).
    subtask_rewards : {"value", "policy"}
        How the layer above sets the subtask rewards ``r_S`` of the layer below after subtask
        ``k`` was entered. ``"value"`` (default): ``r_S = V^{l+1}``, the higher layer's value of
        each subtask (Algorithm 3: "reward of next level <- log z"). ``"policy"``: the text's
        ``r_S = subtask_scale * (pi^{l+1}(.|k) - p^{l+1}(.|k))``; with the self-transition
        suppressed every neighbouring subtask gains, so the agent can shuttle between two of
        them. Either way the subtask just entered gets ``-inf``.
    subtask_scale : float
        The factor of ``"policy"`` subtask rewards.
    forget_visited : bool
        Give every subtask already entered in this episode the reward ``-inf`` on the base
        layer (default True), so that the agent never shuttles between two subtasks.
    initial_subtask_reward : float or None
        Reward of every subtask state before a subtask state is entered. None (default): the
        layer above is consulted at the start, as at every entry (its values ``V^{l+1}``;
        Algorithm 3 has presolved it, line 2-4, before it samples, line 7). A number: the
        essay's "small rewards to encourage exploration" (the earlier default, -1), with which
        the agent first heads for the nearest subtask state.
    higher_step_reward : float
        Reward of each step of a ``"passive"`` layer above (default -1).
    replan : {"blend", "obliged"}
        What the agent does on entering a subtask state. ``"blend"`` (default): re-plan the
        base layer by blending its basis with the subtask rewards the layer above sets
        (``subtask_rewards``), then go on sampling; ``lmdp paper`` uses it. ``"obliged"``: the
        behaviour of chapter 5, "at each subtask the agent is obliged to reach the nearest
        subtask state ... then it starts to look for the next": the layer above names one
        target, the most probable next state of its optimal policy from the subtask just
        entered (among those of higher value, so that the targets climb to the goal; from the
        start, the state of the layer above whose term of the start's blend is largest), and
        the agent follows the basis task of that target alone until it enters it.
        ``subtask_rewards``, ``forget_visited`` and ``initial_subtask_reward`` do not apply.
    grid : GridWorld, optional
        The grid the base model comes from (:meth:`from_grid` passes it): its ``X`` is the
        default start of :meth:`run`, and figures draw on it.

    Attributes
    ----------
    layers : list of Layer
        Bottom first. Before :meth:`presolve` every layer above the first is augmented from
        the passive layer of (4.2.1) and (4.2.2); after it, with ``layer_above="composed"``,
        from the composed one (the same states and sites).
    top : LMDP
        The layer above the last one (passive before :meth:`presolve`, then as
        ``layer_above`` says).

    Notes
    -----
    Construction builds the layers (cheap); :meth:`presolve` solves one exact multitask basis
    per layer (``|T| + K`` tasks on the base layer, :class:`lmdp.Exact`), bottom first, and
    composes each layer above from the basis below it; afterwards every task and every
    re-planning is a blend (section 4.1). :meth:`run` evaluates the blended base policy only
    where the agent is (no solve of the whole base layer per re-planning); before
    :meth:`presolve` it is a ``ValueError``.

    It has no ``update`` for a changed map: in an exact basis every task's support is the
    whole connected region of its terminal, so a change anywhere moves nearly every task and
    :meth:`lmdp.Basis.updated` would solve them all again (and each layer above, composed and
    re-augmented, would follow). After a change build it again, or use
    :meth:`LocalHierarchicalLMDP.update`, which solves only the neighbourhoods the change
    reaches.
    """

    def __init__(self, base: LMDP, sites: Sequence[ArrayLike], *, exit_probability: float = 0.1,
                 layer_above: str = "composed", subtask_rewards: str = "value", subtask_scale: float = 5.0,
                 initial_subtask_reward: float | None = None, higher_step_reward: float = -1.0,
                 forget_visited: bool = True, replan: str = "blend", grid: GridWorld | None = None) -> None:
        if len(sites) == 0:
            raise ValueError("a hierarchy needs the subtask sites of at least one layer")
        if subtask_rewards not in ("value", "policy"):
            raise ValueError(f"subtask_rewards must be 'value' or 'policy', got {subtask_rewards!r}")
        if layer_above not in ("composed", "passive"):
            raise ValueError(f"layer_above must be 'composed' or 'passive', got {layer_above!r}")
        if replan not in ("blend", "obliged"):
            raise ValueError(f"replan must be 'blend' or 'obliged', got {replan!r}")
        self.subtask_rewards = subtask_rewards
        self.layer_above = layer_above
        self.replan = replan
        self.forget_visited = bool(forget_visited)
        self.base = base
        self.grid = grid
        self.exit_probability = float(exit_probability)
        self.subtask_scale = float(subtask_scale)
        self.initial_subtask_reward = None if initial_subtask_reward is None else float(initial_subtask_reward)
        self.higher_step_reward = float(higher_step_reward)
        t0 = time.perf_counter()
        self.layers: list[Layer] = []
        self._passive_tops: list[LMDP] = []
        model = base
        for s in sites:
            s = np.asarray(s, dtype=np.int64)
            aug = augment(model, s, exit_probability=self.exit_probability)
            self.layers.append(Layer(aug, model.n_states, s))
            model, _ = higher_layer(aug, model.n_states, s, step_reward=self.higher_step_reward)
            self._passive_tops.append(model)
        self._tops = list(self._passive_tops)  # the layer above each layer, un-augmented
        self.top = model
        self._cache: dict = {}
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
        first = _grid_sites(grid, base, subtasks, spacing)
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

    @property
    def _augmented(self) -> LMDP:
        return self.layers[0].model

    def _n_bases(self) -> int:
        return len(self.layers)

    def _composed(self, l: int, basis: Basis) -> LMDP:
        layer = self.layers[l]
        return composed_layer(basis.model, layer.n_base, layer.sites, basis)[0]

    def _layer_model(self, l: int, bases: list[Basis]) -> LMDP:
        if l == 0 or self.layer_above == "passive":
            return self.layers[l].model
        return augment(self._composed(l - 1, bases[l - 1]), self.layers[l].sites, exit_probability=self.exit_probability)

    def _strategy(self, client):
        return Exact() if client is None else OnDask(client)

    def _install(self, bases: list[Basis]) -> None:
        self.layers = [Layer(b.model, layer.n_base, layer.sites, MultitaskLMDP(b)) for layer, b in zip(self.layers, bases)]
        if self.layer_above == "composed":
            self._tops = [self._composed(l, b) for l, b in enumerate(bases)]
        self.top = self._tops[-1]
        self._cache = {}

    # ------------------------------------------------------------------ Algorithm 3
    def _log_weights(self, l: int, r_T: np.ndarray, r_S: np.ndarray) -> np.ndarray:
        """``log q`` of layer ``l``'s terminal states (``model.T`` order): base terminals ``r_T``, subtasks ``r_S``."""
        layer = self.layers[l]
        m = layer.model
        r = np.empty(m.T.size)
        tpos = np.full(m.n_states, -1)
        tpos[m.T] = np.arange(m.T.size)
        r[tpos[layer.base_terminals]] = r_T
        r[tpos[np.arange(layer.n_base, m.n_states)]] = r_S
        return r / m.temperature

    def _solve_layer(self, l: int, r_T: np.ndarray, r_S: np.ndarray):
        """Blend layer ``l``'s basis for base terminal rewards ``r_T`` and subtask rewards ``r_S``."""
        m = self.layers[l].model
        return self.layers[l].multitask.solve_task(self._log_weights(l, r_T, r_S) * m.temperature, check=False)

    def _top_solution(self, r_T: np.ndarray):
        """The solution of :attr:`top` for base terminal rewards ``r_T`` (cached) and its task."""
        key = ("top", r_T.tobytes())
        if key not in self._cache:
            from .solve import solve

            model = self.top.with_terminal_rewards(r_T)
            self._cache[key] = (solve(model), model)
        return self._cache[key]

    def _above(self, l: int, r_T: np.ndarray, r_S: list):
        """The solution of the layer above layer ``l`` (with its subtask rewards ``r_S[l + 1]``) and its task."""
        if l + 1 < len(self.layers):
            return self._solve_layer(l + 1, r_T, r_S[l + 1]), self.layers[l + 1].model
        return self._top_solution(r_T)

    def _plan(self, r_T: np.ndarray) -> list[np.ndarray]:
        """``r_S`` of every layer before any subtask was entered: the values of the layers above, top down."""
        key = ("plan", r_T.tobytes())
        if key not in self._cache:
            r_S: list = [None] * len(self.layers)
            for l in reversed(range(len(self.layers))):
                sol, _ = self._above(l, r_T, r_S)
                r_S[l] = sol.V[: self.layers[l].n_subtasks].copy()
            self._cache[key] = r_S
        return [r.copy() for r in self._cache[key]]

    def _subtask_rewards(self, l: int, k: int, r_T: np.ndarray, r_S_above: list) -> np.ndarray:
        """``r_S`` of layer ``l`` after entering its subtask ``k``: ``V^{l+1}`` or ``scale (pi^{l+1} - p^{l+1})``."""
        if l + 1 < len(self.layers):
            hit = np.flatnonzero(self.layers[l + 1].sites == k)
            if hit.size:  # subtask k is itself a site of the layer above: that layer re-plans first
                r_S_above[l + 1] = self._subtask_rewards(l + 1, int(hit[0]), r_T, r_S_above)
        sol, model = self._above(l, r_T, r_S_above)
        K = self.layers[l].n_subtasks
        if self.subtask_rewards == "value":
            r_S = sol.V[:K].copy()  # Algorithm 3: the reward of the next level is log z of its states
        else:
            pi = controlled_policy(model, sol.log_z)
            r_S = self.subtask_scale * (pi[k].toarray().ravel() - model.P[k].toarray().ravel())[:K]
        r_S[k] = -np.inf  # just left it: do not re-enter at once
        return r_S

    def _episode(self, r_T: np.ndarray, state: int, rng: np.random.Generator, max_steps: int, reach: np.ndarray):
        """Algorithm 3 online: sample the base policy; on entering a subtask state go up, re-plan,
        come back down."""
        layer = self.layers[0]
        walker = _Walker(layer.model, layer.multitask.basis.log_Z_N, reach)
        if self.replan == "obliged":
            return self._obliged_episode(walker, r_T, state, rng, max_steps)
        base = self.base
        if self.initial_subtask_reward is None:
            r_S = self._plan(r_T)
        else:
            r_S = [np.full(lay.n_subtasks, self.initial_subtask_reward) for lay in self.layers]
        walker.set_weights(self._log_weights(0, r_T, r_S[0]))
        traj, events = [state], []
        visited = np.zeros(layer.n_subtasks, dtype=bool)
        n0 = layer.n_base
        steps = 0
        while steps < max_steps and not base.terminal[state]:
            nxt = walker.step(state, rng)
            if nxt < 0:  # no goal can be reached from here
                break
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
            walker.set_weights(self._log_weights(0, r_T, r_S[0]))
        return traj, events, steps

    def _obliged_episode(self, walker: _Walker, r_T: np.ndarray, state: int, rng: np.random.Generator,
                         max_steps: int):
        """``replan="obliged"`` (chapter 5): one target at a time, named by the layer above."""
        base, layer = self.base, self.layers[0]
        aug, n0, K = layer.model, layer.n_base, layer.n_subtasks
        above = self._tops[0]
        # log z of the states of the layer above: the subtasks' values and the terminal rewards
        u_top = np.concatenate([self._plan(r_T)[0], r_T]) / aug.temperature
        aug_state = np.concatenate([np.arange(n0, n0 + K), layer.base_terminals])  # state above -> state of aug
        cols = walker.tpos[aug_state]

        def aim(j: int) -> None:
            w = np.full(aug.T.size, -np.inf)
            w[cols[j]] = 0.0
            walker.set_weights(w)

        def pick(x: np.ndarray, j: np.ndarray, floor: float) -> int:
            """The most probable ``j`` of log-weights ``x``: a subtask of value above ``floor`` if
            there is one (the next waypoint), else a terminal state (the goal)."""
            sub = (j < K) & (u_top[j] > floor)
            for keep in (sub, j >= K):
                y = np.where(keep, x, -np.inf)
                if np.isfinite(y.max(initial=-np.inf)):
                    return int(j[np.argmax(y)])
            return -1

        def first(s: int) -> int:  # from the start: its blend's largest term, among the waypoints ahead
            x = _basis_rows(walker.L, walker.posN[[s]])[0, cols] + u_top
            mx = x.max()
            floor = mx + np.log(np.exp(x - mx).sum()) if np.isfinite(mx) else np.inf  # log z(start)
            return pick(x, np.arange(x.size), floor)

        def after(k: int) -> int:  # from subtask k: the policy of the layer above
            a, b = above.P.indptr[k], above.P.indptr[k + 1]
            j = above.P.indices[a:b]
            with np.errstate(divide="ignore"):
                x = np.log(above.P.data[a:b]) + u_top[j]
            return pick(np.where(j == k, -np.inf, x), j, u_top[k])

        traj, events, steps = [state], [], 0
        target = -1 if base.terminal[state] else first(state)
        while target >= 0 and steps < max_steps and not base.terminal[state]:
            aim(target)
            nxt = state
            while steps < max_steps:
                nxt = walker.step(state, rng)
                if nxt < 0 or nxt >= n0:
                    break
                state = nxt
                traj.append(state)
                steps += 1
                if base.terminal[state]:
                    break
            if nxt < 0:
                break
            if nxt >= n0:
                k = nxt - n0
                events.append((steps, 1, k))
                target = after(k)
        return traj, events, steps


def _grid_sites(grid: GridWorld, base: LMDP, subtasks, spacing) -> np.ndarray:
    """The first layer's sites on a grid: ``subtasks`` cells, else the map's ``S`` cells, else placed."""
    if subtasks is None:
        subtasks = grid.subtasks
    if len(subtasks):
        return _cell_states(grid, subtasks)
    return place_subtasks(base, spacing=spacing)


def _patched_grid_model(old_grid: GridWorld, old_base: LMDP, new_grid: GridWorld,
                        new_of_old: np.ndarray) -> tuple[LMDP, np.ndarray] | None:
    """``new_grid.to_lmdp()`` made from ``old_base = old_grid.to_lmdp()`` where the grids differ in
    a few cells: ``(model, rows)``, ``rows`` the new states whose rows were built again; None
    where this does not apply (:func:`_grid_patch`), and the caller builds the model. The
    model's ``P`` is written at its first read (:class:`_PatchedLMDP`)."""
    patch = _grid_patch(old_grid, old_base, new_grid, new_of_old)
    return None if patch is None else (_PatchedLMDP._make(old_base, patch), patch.rows)


class _RowPatch(NamedTuple):
    """A model made from an old one's rows: new state ``s``'s row of ``P`` is the row given
    ``rep_at[s]`` (CSR ``r_ptr``, ``r_ind``, ``r_val``, columns in the new numbering) of the new
    states ``rows`` (sorted), else old state ``old_of_new[s]``'s row, its columns through
    ``new_of_old`` (a monotone map over the kept states, so the rows stay sorted). ``indptr``
    (of the index type of the model's ``P``), ``rewards``, ``terminal``, ``N`` and ``T`` are the
    new model's; ``r_abs`` its largest finite ``|r|``, ``r_max_N`` its largest non-terminal
    reward and ``longest`` its longest row (at least 1): what the constructor's checks read
    (:func:`_patch_layout`)."""

    old_of_new: np.ndarray
    new_of_old: np.ndarray
    rep_at: np.ndarray
    rows: np.ndarray
    r_ptr: np.ndarray
    r_ind: np.ndarray
    r_val: np.ndarray
    indptr: np.ndarray
    rewards: np.ndarray
    terminal: np.ndarray
    N: np.ndarray
    T: np.ndarray
    r_abs: float
    r_max_N: float
    longest: int


def _grid_patch(old_grid: GridWorld, old_base: LMDP, new_grid: GridWorld, new_of_old: np.ndarray) -> _RowPatch | None:
    """The :class:`_RowPatch` of ``new_grid.to_lmdp()`` from ``old_base = old_grid.to_lmdp()``
    where the grids differ in a few cells; None where this does not apply (another shape or
    parameters, changed cells whose window is more than an eighth of the map and 1,024 cells).

    A row of ``to_lmdp`` depends on its cell and its four neighbours only, a reward and a
    terminal flag on the cell alone. So the states within one step of a changed cell take their
    rows, rewards and flags from the arrays of ``to_lmdp`` of a window of ``new_grid`` around the
    changed cells (``GridWorld._passive_arrays``; two cells wider on each side, so that every
    neighbour of those states is in it; the same computation, so the same numbers), the columns
    renumbered into the new states; every other
    state keeps its old row, the columns renumbered through ``new_of_old``. The model skips the
    constructor's passes over its entries (:meth:`LMDP._trusted`, which still checks the reward
    scale and that the system is nonsingular).
    """
    from .domains.gridworld import _states_of
    from .domains.maps import GOAL, OBSTACLE

    if old_grid.shape != new_grid.shape or old_grid._params() != new_grid._params():
        return None
    codes0 = old_grid._map.cells.view("<u4")
    codes1 = new_grid._map.cells.view("<u4")
    n = new_grid.n_states
    old_of_new, _ = _invert(np.ascontiguousarray(new_of_old, dtype=np.int64), n)  # a grid's state map: one to one
    diff = np.stack(np.divmod(np.flatnonzero(codes0.ravel() != codes1.ravel()), codes1.shape[1]), axis=1)
    P0 = old_base.P
    rep_at = np.full(n, -1, np.int64)
    if diff.size:
        H, W = codes1.shape
        lo, hi = diff.min(axis=0), diff.max(axis=0)
        r0, c0 = max(int(lo[0]) - 2, 0), max(int(lo[1]) - 2, 0)
        r1, c1 = min(int(hi[0]) + 3, H), min(int(hi[1]) + 3, W)
        if (r1 - r0) * (c1 - c0) > max(1024, codes1.size // 8):
            return None
        # the window's to_lmdp arrays (GridWorld._passive_arrays, the border of the window being
        # alike to a wall), its outer ring's passable cells (beyond one step of the changed cells)
        # made goals: to the rows built, a neighbour is passable or not, whatever it holds. No
        # model of the window is checked: the changed model is, as the constructor checks it
        cut = codes1[r0:r1, c0:c1].copy()
        gr, gc = np.ogrid[r0:r1, c0:c1]
        outer = (gr < lo[0] - 1) | (gr > hi[0] + 1) | (gc < lo[1] - 1) | (gc > hi[1] + 1)
        cut[outer & (cut != ord(OBSTACLE))] = ord(GOAL)
        w_index, w_cells = _states_of(cut)
        w_ptr, w_ind, w_val, w_rew, w_term = new_grid._passive_arrays(cut, w_index, w_cells)
        wr, wc = np.divmod(w_cells, c1 - c0)
        wr, wc = wr + r0, wc + c0
        full = new_grid._state_index[wr, wc].astype(np.int64)  # window state -> new state
        near = (wr >= lo[0] - 1) & (wr <= hi[0] + 1) & (wc >= lo[1] - 1) & (wc <= hi[1] + 1)
        rows_w = np.flatnonzero(near)  # window states of the rows built again, in the new states' order
        rows = full[rows_w]
        rep_at[rows] = np.arange(rows.size)
        lens_w = np.diff(w_ptr)[rows_w]
        r_ptr = np.zeros(rows.size + 1, np.int64)
        np.cumsum(lens_w, out=r_ptr[1:])
        at = np.repeat(w_ptr[rows_w] - r_ptr[:-1], lens_w) + np.arange(int(r_ptr[-1]))
        r_ind = full[w_ind[at]]
        r_val = w_val[at]
        r_rew, r_term = w_rew[rows_w], w_term[rows_w]
    else:
        rows = np.zeros(0, np.int64)
        r_ptr, r_ind, r_val = np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0)
        r_rew, r_term = np.zeros(0), np.zeros(0, bool)
    # each new state's row, reward and terminal flag: the built row's where built, else the old
    # state's (one compiled pass); the index type scipy gives to_lmdp's matrix (int32 where it
    # fits), so that it takes these arrays as they are, without a scan of their contents and a copy
    layout = _layout(n, P0.indptr, old_base.rewards, old_base.terminal, old_of_new, rep_at, r_ptr, r_rew, r_term,
                     lambda nnz: max(n, nnz) < 2**31 - 1)
    if layout is None:
        return None  # pragma: no cover - a new state whose row was not built: never for a grid
    return _RowPatch(old_of_new, np.ascontiguousarray(new_of_old, dtype=np.int64), rep_at, rows, r_ptr, r_ind, r_val,
                     *layout)


def _layout(n: int, o_ptr, o_rew, o_term, old_of_new, rep_at, r_ptr, r_rew, r_term, fits32) -> tuple | None:
    """:func:`_patch_layout` of ``n`` new states, ``indptr`` of int32 where ``fits32(nnz)`` (the
    rule of the model built whole), else int64: the fields of :class:`_RowPatch` from ``indptr``
    on, or None where a new state has no row."""
    wide = not fits32(int(o_ptr[-1]) + int(r_ptr[-1]))  # the entries are at most the old ones and the built ones
    indptr = np.empty(n + 1, np.int64 if wide else np.int32)
    rewards = np.empty(n)
    terminal = np.empty(n, bool)
    ok, N, T, r_abs, r_max_N, longest = _patch_layout(o_ptr, o_rew, o_term, old_of_new, rep_at, r_ptr, r_rew, r_term,
                                                      indptr, rewards, terminal)
    if not ok:
        return None
    if wide and fits32(int(indptr[-1])):  # pragma: no cover - 2**31 entries or states
        indptr = indptr.astype(np.int32)
    return indptr, rewards, terminal, N, T, float(r_abs), float(r_max_N), int(longest)


class _PatchedLMDP(LMDP):
    """An LMDP made from another one's rows (a :class:`_RowPatch`), whose ``P`` is written at its
    first read: a change of a few cells of a grid renumbers every state after a removed one,
    and writing ``P`` again is a pass over every entry, which an update of the local hierarchy
    does not need (its solves read the changed system through a
    :class:`lmdp._presolve._local.PatchedSystem`, on their regions only).

    Everything but ``P`` (and what is computed from it) is set at once: ``rewards``,
    ``terminal``, ``N``, ``T``, the temperature, and the constructor's checks of
    :meth:`LMDP._trusted` (the reward scale; nonsingularity, from the row lengths where the
    rewards decide it, else on ``P``, written then). ``P`` is the one
    :func:`_patch_rows` writes (the same arrays as the model built whole); with ``carry``, the
    log system is then carried over from the old model's (:func:`_carry_log_system`, the same
    numbers) instead of computed from ``P``. The old model is kept until ``P`` is written; with
    ``carry``, only its row pointer and ``log Lambda`` entries after that (where it has them),
    until the log system is written. A pickle holds the written model.
    """

    def __init__(self, *args, **kwargs):  # pragma: no cover - made by _make only
        raise TypeError("_PatchedLMDP is made by LocalHierarchicalLMDP.update")

    @classmethod
    def _make(cls, old: LMDP, patch: _RowPatch, *, carry: bool = False) -> _PatchedLMDP:
        """The model of ``patch`` from ``old``'s rows (``carry``: see the class)."""
        self = object.__new__(cls)
        self.n_states = int(patch.indptr.size - 1)
        self.temperature = old.temperature
        patch.rewards.setflags(write=False)
        patch.terminal.setflags(write=False)
        self.rewards, self.terminal = patch.rewards, patch.terminal
        self._check_scale(patch.r_abs)
        self.N, self.T = patch.N, patch.T
        self.transition_rewards = None
        self.__dict__["_patch"] = (old, patch, bool(carry))
        self._check_nonsingular()
        return self

    @cached_property
    def P(self) -> sp.csr_matrix:
        """Passive dynamics (see :class:`LMDP`), written from the old model's rows at the first read."""
        with _PATCH_LOCK:  # one writer (cached_property takes no lock from Python 3.12)
            done = self.__dict__.get("P")
            if done is not None:
                return done
            old, p, carry = self.__dict__["_patch"]
            P0 = old.P
            ind = np.empty(int(p.indptr[-1]), p.indptr.dtype)
            val = np.empty(ind.size, np.float64)
            if not _patch_rows(P0.indptr, P0.indices, P0.data, p.old_of_new, p.new_of_old, p.rep_at, p.r_ptr,
                               p.r_ind, p.r_val, p.indptr, ind, val):
                raise RuntimeError("a kept row steps into a removed state")  # pragma: no cover - never for a patch
            n = self.n_states
            P = sp.csr_matrix((val, ind, p.indptr), shape=(n, n))  # the index types of the model built whole
            self.__dict__["P"] = P
            if not carry:
                self.__dict__.pop("_patch", None)  # the old model let go
            elif "log_Lambda_data" in old.__dict__:  # the carry reads only these of the old model: it is let go
                light = SimpleNamespace(P=SimpleNamespace(indptr=P0.indptr), log_Lambda_data=old.log_Lambda_data)
                self.__dict__["_patch"] = (light, p, True)
            return P

    @cached_property
    def log_system(self) -> LogSystem:
        """See :attr:`LMDP.log_system`; carried over from the old model's where made with ``carry``."""
        with _PATCH_LOCK:
            done = self.__dict__.get("log_system")
            if done is not None:
                return done
            patch = self.__dict__.get("_patch")
            if patch is None or not patch[2]:
                return LMDP.log_system.func(self)
            old, p, _ = patch
            redo = np.zeros(self.n_states, bool)
            redo[p.rows] = True
            _carry_log_system(old, self, p.old_of_new, redo)
            self.__dict__.pop("_patch", None)
            return self.__dict__["log_system"]

    def _rows_contract(self) -> bool:
        """:meth:`LMDP._rows_contract` from the patch's row lengths (``P`` not written)."""
        if "P" in self.__dict__:
            return super()._rows_contract()
        p = self.__dict__["_patch"][1]
        return _contracts(p.r_max_N, p.longest, self.temperature)

    def __reduce__(self):
        self.P  # noqa: B018 - written first
        return _plain_lmdp, ({k: v for k, v in self.__dict__.items() if k != "_patch"},)


#: Taken by the first reads of a :class:`_PatchedLMDP`'s ``P`` and log system (re-entrant: the log
#: system reads ``P``).
_PATCH_LOCK = threading.RLock()


def _plain_lmdp(state: dict) -> LMDP:
    """An :class:`LMDP` of these attributes (a :class:`_PatchedLMDP` unpickled)."""
    m = object.__new__(LMDP)
    m.__dict__.update(state)
    return m


def _aug_patch(old_base: LMDP, old_aug: LMDP, old_sites: np.ndarray, base: LMDP, bp: _RowPatch, sites: np.ndarray,
               aug_states: np.ndarray, exit_probability: float) -> _RowPatch | None:
    """The :class:`_RowPatch` of ``_augment(base, sites, exit_probability)`` from ``old_aug``, the
    augmented model of ``old_base`` with subtasks at ``old_sites``, where ``bp`` makes ``base``
    from ``old_base`` and ``aug_states`` maps the old augmented states to the new ones; None
    where that map is not monotone (subtasks reordered: the caller builds the model).

    The rows given: the base rows built again, the rows of the augmented model that differ
    otherwise (a state that gained or lost a site, or whose site is another subtask's: its
    exit), and the new subtask states (absorbing), written as :func:`_augment_rows` writes
    them (the same products, so the same numbers)."""
    n0, n1, K1 = old_base.n_states, base.n_states, sites.size
    n = n1 + K1
    # the inverse of aug_states: the base states' (bp.old_of_new), then the subtasks'
    sub_of_new, _ = _invert(aug_states[n0:] - n1, K1)
    old_of_new = np.concatenate([bp.old_of_new, np.where(sub_of_new >= 0, sub_of_new + n0, -1)])
    changed, ok = _site_changes(old_sites, sites, bp.new_of_old, aug_states, old_of_new, n0, n1)
    if not ok:
        return None
    rows = np.unique(np.concatenate([bp.rows, changed]))
    # the old base's rows are read only for a state whose site changed but not its base row
    # (else the old base, maybe itself a patch, is not written)
    extra = changed[changed < n1]
    at = np.minimum(np.searchsorted(bp.rows, extra), max(bp.rows.size - 1, 0))
    built = bp.rows.size > 0 and bool(np.all(bp.rows[at] == extra))
    P0 = old_base.P if extra.size and not built else sp.csr_matrix((n0, n0))
    r_ptr, r_ind, r_val, ok = _aug_rows(rows, n1, bp.rep_at, bp.r_ptr, bp.r_ind, bp.r_val, P0.indptr, P0.indices,
                                        P0.data, bp.old_of_new, bp.new_of_old, sites, float(exit_probability))
    if not ok:
        return None  # pragma: no cover - a base row neither built nor kept, or a kept one into a removed state
    base_row = rows < n1
    r_rew = np.zeros(rows.size)
    r_rew[base_row] = base.rewards[rows[base_row]]
    r_term = np.ones(rows.size, bool)
    r_term[base_row] = base.terminal[rows[base_row]]
    rep_at = np.full(n, -1, np.int64)
    rep_at[rows] = np.arange(rows.size)
    layout = _layout(n, old_aug.P.indptr, old_aug.rewards, old_aug.terminal, old_of_new, rep_at, r_ptr, r_rew, r_term,
                     lambda nnz: n < 2**31 and nnz < 2**31)  # the index type of _augment
    if layout is None:
        return None  # pragma: no cover - a new state without a row: never for a patch
    return _RowPatch(old_of_new, aug_states, rep_at, rows, r_ptr, r_ind, r_val, *layout)


@njit(cache=True, nogil=True)
def _patch_layout(o_ptr, o_rew, o_term, old_of_new, rep_at, r_ptr, r_rew, r_term, indptr, rewards, terminal):
    """Row pointer, reward and terminal flag of every new state of a :class:`_RowPatch`: of the
    built row ``rep_at[s]`` where built, else of old state ``old_of_new[s]``, into ``indptr``,
    ``rewards`` and ``terminal``. Returns ``(ok, N, T, r_abs, r_max_N, longest)``: ``ok`` False
    if a state has neither; the non-terminal and terminal states; what the constructor's checks
    read (the largest finite ``|r|``, from 0; the largest non-terminal reward, from ``-inf``;
    the longest row, from 1)."""
    n = rewards.size
    indptr[0] = 0
    w = 0
    n_T = 0
    r_abs = 0.0
    r_max_N = -np.inf
    longest = 1
    for s in range(n):
        k = rep_at[s]
        if k >= 0:
            c = r_ptr[k + 1] - r_ptr[k]
            r = r_rew[k]
            t = r_term[k]
        else:
            o = old_of_new[s]
            if o < 0:
                return False, np.empty(0, np.int64), np.empty(0, np.int64), r_abs, r_max_N, longest
            c = o_ptr[o + 1] - o_ptr[o]
            r = o_rew[o]
            t = o_term[o]
        w += c
        indptr[s + 1] = w
        rewards[s] = r
        terminal[s] = t
        if c > longest:
            longest = c
        if abs(r) < np.inf and abs(r) > r_abs:
            r_abs = abs(r)
        if t:
            n_T += 1
        elif r > r_max_N:
            r_max_N = r
    N = np.empty(n - n_T, np.int64)
    T = np.empty(n_T, np.int64)
    a = b = 0
    for s in range(n):
        if terminal[s]:
            T[b] = s
            b += 1
        else:
            N[a] = s
            a += 1
    return True, N, T, r_abs, r_max_N, longest


@njit(cache=True, nogil=True)
def _patch_rows(o_ptr, o_ind, o_val, old_of_new, new_of_old, rep_at, r_ptr, r_ind, r_val, indptr, ind, val):
    """The CSR rows of :func:`_patched_grid_model`: new state ``s``'s row is the built row
    ``rep_at[s]`` or old row ``old_of_new[s]`` with its columns through ``new_of_old``; False if
    such a column was removed."""
    for s in range(indptr.size - 1):
        w = indptr[s]
        k = rep_at[s]
        if k >= 0:
            for e in range(r_ptr[k], r_ptr[k + 1]):
                ind[w] = r_ind[e]
                val[w] = r_val[e]
                w += 1
            continue
        o = old_of_new[s]
        for e in range(o_ptr[o], o_ptr[o + 1]):
            j = new_of_old[o_ind[e]]
            if j < 0:
                return False
            ind[w] = j
            val[w] = o_val[e]
            w += 1
    return True


def _patch_change(old: LMDP, new: LMDP, p: _RowPatch) -> Change:
    """The :class:`lmdp._changes.Change` from ``old`` to ``new``, ``new`` made by ``p`` from
    ``old``'s rows: only the rows given are compared (:func:`lmdp._changes._changed_states`, as
    :func:`lmdp._changes.compare` with ``rows=``), against the old rows, without ``new.P``."""
    n = new.n_states
    # a CSR over the new states whose rows ``p.rows`` are the rows given (the others empty and
    # never read): rows given one after the other are contiguous in r_ptr, so no two agree
    nptr = np.zeros(n + 1, np.int64)
    nptr[p.rows + 1] = p.r_ptr[1:]
    nptr[p.rows] = p.r_ptr[:-1]
    P0 = old.P
    changed_new = _changed_states(P0.indptr, P0.indices, P0.data, nptr, p.r_ind, p.r_val, old.rewards, new.rewards,
                                  old.terminal, new.terminal, p.new_of_old, p.old_of_new, False, p.rows)
    return _change_of(p.new_of_old, p.old_of_new, changed_new)


@njit(cache=True, nogil=True)
def _site_changes(old_sites, sites, new_of_old, aug_states, old_of_new, n0, n1):
    """The states of :func:`_aug_patch` whose augmented row differs beyond their base row, and
    whether ``aug_states`` is monotone over the kept states: ``(states, ok)``. A kept old site
    whose subtask does not map to the subtask of its new state (none, or another), a new site
    whose subtask does not come from its state's old subtask (a new state included), and each
    new subtask state without an old one (absorbing)."""
    last = -1
    for a in range(aug_states.size):
        s = aug_states[a]
        if s >= 0:
            if s <= last:
                return np.empty(0, np.int64), False
            last = s
    out = np.empty(old_sites.size + 2 * sites.size, np.int64)
    m = 0
    for k in range(old_sites.size):
        s = new_of_old[old_sites[k]]
        if s >= 0:
            t = aug_states[n0 + k]
            if t < 0 or sites[t - n1] != s:
                out[m] = s
                m += 1
    for k in range(sites.size):
        a = old_of_new[n1 + k]
        if a < 0:
            out[m] = n1 + k  # a new subtask state
            m += 1
        if a < 0 or new_of_old[old_sites[a - n0]] != sites[k]:
            out[m] = sites[k]
            m += 1
    return out[:m].copy(), True


@njit(cache=True, nogil=True)
def _aug_rows(rows, n1, rep_at, b_ptr, b_ind, b_val, o_ptr, o_ind, o_val, old_of_new, new_of_old, sites, p_exit):
    """The rows ``rows`` of the augmented model of a patched base (:func:`_aug_patch`), as
    :func:`_augment_rows` writes them: a base row (built again ``rep_at[s]``, else the old base
    row ``old_of_new[s]`` renumbered), times ``1 - p_exit`` at a site ``sites[k]`` with its exit
    column ``n1 + k`` appended; a subtask state (``s >= n1``) absorbing. ``(ptr, ind, val,
    ok)``, ``ok`` False where a row is neither built nor kept or steps into a removed state."""
    site_of = np.full(n1, -1, np.int64)
    for k in range(sites.size):
        site_of[sites[k]] = k
    m = rows.size
    ptr = np.zeros(m + 1, np.int64)
    for a in range(m):
        s = rows[a]
        c = 1
        if s < n1:
            k = rep_at[s]
            if k >= 0:
                c = b_ptr[k + 1] - b_ptr[k]
            else:
                o = old_of_new[s]
                if o < 0:
                    return ptr, np.empty(0, np.int64), np.empty(0), False
                c = o_ptr[o + 1] - o_ptr[o]
            c += site_of[s] >= 0
        ptr[a + 1] = ptr[a] + c
    ind = np.empty(ptr[m], np.int64)
    val = np.empty(ptr[m])
    for a in range(m):
        s = rows[a]
        w = ptr[a]
        if s >= n1:
            ind[w] = s
            val[w] = 1.0
            continue
        k = site_of[s]
        scale = 1.0 - p_exit if k >= 0 else 1.0
        kk = rep_at[s]
        if kk >= 0:
            for e in range(b_ptr[kk], b_ptr[kk + 1]):
                ind[w] = b_ind[e]
                val[w] = scale * b_val[e]
                w += 1
        else:
            o = old_of_new[s]
            for e in range(o_ptr[o], o_ptr[o + 1]):
                j = new_of_old[o_ind[e]]
                if j < 0:
                    return ptr, ind, val, False
                ind[w] = j
                val[w] = scale * o_val[e]
                w += 1
        if k >= 0:
            ind[w] = n1 + k
            val[w] = p_exit
    return ptr, ind, val, True


def _carry_log_system(old: LMDP, new: LMDP, old_of_new: np.ndarray, redo: np.ndarray) -> None:
    """Give ``new`` its :attr:`LMDP.log_system` (and the terminal edges and ``log Lambda``
    entries it comes with) from ``old``'s, where ``new``'s rows are ``old``'s rows
    ``old_of_new`` renumbered except at the states ``redo`` (a mask; every state whose row,
    reward or terminal flag may differ, or that has a neighbour whose flag may): ``log P`` is
    taken from ``old`` on the kept rows and computed on the others, then the system is written
    as :attr:`LMDP.log_system` writes it (the same numbers, in one compiled pass instead of
    passes over every entry). Only for models without transition rewards."""
    P, P0 = new.P, old.P
    lens = np.diff(P.indptr)[redo]
    at = np.repeat(P.indptr[:-1][redo], lens) + (np.arange(int(lens.sum())) - np.repeat(np.cumsum(lens) - lens, lens))
    with np.errstate(divide="ignore"):
        r_lld = np.log(P.data[at])  # log Lambda = log P of the rows computed again
    u = new.rewards / new.temperature
    pos = np.full(new.n_states, -1, np.int64)
    pos[new.N] = np.arange(new.N.size)
    tpos = np.full(new.n_states, -1, np.int64)
    tpos[new.T] = np.arange(new.T.size)
    nnz = P.data.size
    lld = np.empty(nnz)
    indptr = np.zeros(new.N.size + 1, np.int64)
    # at most every entry on either side: written in one pass, then cut to size
    indices, logdata = np.empty(nnz, np.int64), np.empty(nnz)
    e_rows, e_cols, e_logc = np.empty(nnz, np.int64), np.empty(nnz, np.int64), np.empty(nnz)
    n_nn, n_t = _carry_log_rows(P.indptr, P.indices, P0.indptr, old.log_Lambda_data, old_of_new, redo, r_lld, u,
                                new.terminal, pos, tpos, lld, indptr, indices, logdata, e_rows, e_cols, e_logc)
    indices, logdata = _shrunk(indices, n_nn), _shrunk(logdata, n_nn)
    e_rows, e_cols, e_logc = _shrunk(e_rows, n_t), _shrunk(e_cols, n_t), _shrunk(e_logc, n_t)
    new.__dict__["log_Lambda_data"] = lld
    new.__dict__["_terminal_edges"] = TerminalEdges(e_rows, e_cols, e_logc)
    logb = new.log_rhs(1.0)  # from the terminal edges, as log_system computes it
    new.__dict__["log_system"] = LogSystem(indptr, indices, logdata, logb)


@njit(cache=True, nogil=True)
def _carry_log_rows(ptr, ind, o_ptr, o_lld, old_of_new, redo, r_lld, u, terminal, pos, tpos, lld, indptr, indices,
                    logdata, e_rows, e_cols, e_logc):
    """:func:`_carry_log_system`'s pass: ``lld`` (``log P`` of every entry: the old row's where
    kept, ``r_lld`` in order where not), then the system of :attr:`LMDP.log_system` from it:
    ``log(q_i P_ij)`` from non-terminal ``i`` to non-terminal ``j`` where finite (CSR over N)
    and every edge from non-terminal ``i`` into terminal ``j`` (row in N, column in T, the
    log). Returns the counts of both."""
    r = 0
    w = 0
    t = 0
    for s in range(ptr.size - 1):
        a, b = ptr[s], ptr[s + 1]
        if redo[s]:
            for e in range(a, b):
                lld[e] = r_lld[r]
                r += 1
        else:
            d = o_ptr[old_of_new[s]] - a
            for e in range(a, b):
                lld[e] = o_lld[e + d]
        if terminal[s]:
            continue
        i = pos[s]
        for e in range(a, b):
            c = u[s] + lld[e]
            j = ind[e]
            if terminal[j]:
                e_rows[t] = i
                e_cols[t] = tpos[j]
                e_logc[t] = c
                t += 1
            elif c > -np.inf:
                indices[w] = pos[j]
                logdata[w] = c
                w += 1
        indptr[i + 1] = w
    return w, t


@njit(cache=True, nogil=True)
def _split_site_rows(ptr, col, data, nT):
    """The sites' rows of the local basis (CSR ``ptr``, ``col``, ``data``; the task columns of
    the base terminals first, ``nT`` of them, then the subtasks') split, in one pass, into
    ``A = Z(sites, S)`` (CSR ``(A_ptr, A_ind, A_data)``, columns the subtasks) and the entries
    of the base terminals ``(rows, columns, log z)``."""
    K = ptr.size - 1
    A_ptr = np.zeros(K + 1, np.int64)
    nb = 0
    for i in range(K):
        c = 0
        for e in range(ptr[i], ptr[i + 1]):
            c += col[e] >= nT
        A_ptr[i + 1] = A_ptr[i] + c
        nb += ptr[i + 1] - ptr[i] - c
    A_ind = np.empty(A_ptr[K], np.int64)
    A_data = np.empty(A_ptr[K])
    b_row = np.empty(nb, np.int64)
    b_col = np.empty(nb, np.int64)
    b_data = np.empty(nb)
    w = t = 0
    for i in range(K):
        for e in range(ptr[i], ptr[i + 1]):
            if col[e] >= nT:
                A_ind[w] = col[e] - nT
                A_data[w] = data[e]
                w += 1
            else:
                b_row[t] = i
                b_col[t] = col[e]
                b_data[t] = data[e]
                t += 1
    return A_ptr, A_ind, A_data, b_row, b_col, b_data


def _s_states(grid: GridWorld) -> np.ndarray:
    """The states of ``grid.subtasks`` (its ``S`` cells, in row-major order as that list), from
    the map's codes at once rather than cell by cell."""
    from .domains.maps import SUBTASK

    flat = np.flatnonzero(grid._map.cells.view("<u4").ravel() == ord(SUBTASK))
    return grid._state_index.ravel()[flat].astype(np.int64)


def _cell_states(grid: GridWorld, cells) -> np.ndarray:
    """``grid.state_of`` of every cell, at once (its errors for a cell outside or an obstacle)."""
    try:
        rc = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        h, w = grid.shape
        if rc.size and (rc.min(axis=0) >= 0).all() and rc[:, 0].max() < h and rc[:, 1].max() < w:
            s = grid._state_index[rc[:, 0], rc[:, 1]].astype(np.int64)
            if (s >= 0).all():
                return s
    except (TypeError, ValueError):
        pass
    return np.array([grid.state_of(r, c) for r, c in cells], dtype=np.int64)


def _run_inputs(h, r_T, start, max_steps) -> tuple[np.ndarray, int]:
    """The checked inputs of ``run``: terminal rewards of the base model's shape and a start state
    (the grid's ``X`` when not given); ``max_steps`` a count >= 0."""
    check_count("max_steps", max_steps, 0)
    r_T = _terminal_rewards(h.base, r_T)
    if start is None:
        start = getattr(h.grid, "start", None)
        if start is None:
            raise ValueError("no start state: pass start= (the map has no 'X')")
    return r_T, check_state("start", start, h.base.n_states)


def _terminal_rewards(base: LMDP, r_T) -> np.ndarray:
    """``r_T`` checked: one reward per terminal state of ``base`` (default its own), no NaN or +inf."""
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
    return r_T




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

    Attributes
    ----------
    recomputed : int or None
        After :meth:`update`: the basis tasks it solved again (the others kept their
        columns); None after :meth:`presolve` (every task solved).

    Notes
    -----
    Construction builds the augmented layer (cheap); :meth:`presolve` solves its local basis;
    :meth:`run` before :meth:`presolve` is a ``ValueError``, as are :attr:`log_Z` and
    :attr:`basis_entries`. When the map changes, :meth:`update` returns the presolved
    hierarchy of the changed map, solving again only the tasks whose neighbourhood the
    change reaches.
    """

    def __init__(self, base: LMDP, sites: ArrayLike, *, radius: int, exit_probability: float = 0.1,
                 grid: GridWorld | None = None) -> None:
        self._setup(base, sites, radius, exit_probability, grid, None)

    def _setup(self, base: LMDP, sites: ArrayLike, radius: int, exit_probability: float, grid, aug) -> None:
        """The constructor's fields (``aug`` None: augmented here, checked)."""
        self.base = base
        self.grid = grid
        self.sites = np.asarray(sites, dtype=np.int64)
        self.radius = check_count("radius", radius, 1)
        self.exit_probability = float(exit_probability)
        self.aug = augment(base, self.sites, exit_probability=exit_probability) if aug is None else aug
        self.basis: Basis | None = None
        self.presolve_seconds: float | None = None
        self.recomputed: int | None = None
        self._top_cache: tuple | None = None
        #: whether ``base`` is ``grid.to_lmdp()`` (from_grid and update make it so): then update
        #: may build the changed model from this one's rows
        self._grid_model = False
        #: whether ``sites`` are known to be the states of ``grid.subtasks`` (from_grid with the map's
        #: ``S`` cells, and update from such a hierarchy): update need not compare them
        self._sites_of_S = False

    @classmethod
    def from_grid(cls, grid: GridWorld, *, subtasks: Sequence[tuple[int, int]] | None = None,
                  radius: int | None = None, spacing: int | None = None, **params) -> LocalHierarchicalLMDP:
        """On a grid world's ``S`` cells (or given cells, or automatically placed sites).

        Parameters
        ----------
        grid : GridWorld
            The map; its LMDP is the base model.
        subtasks : sequence of (row, col), optional
            Subtask cells; default the map's ``S`` cells, or, if it has none, one every
            ``spacing ~ log n`` states (:func:`place_subtasks`).
        radius : int, optional
            Hops of every local task; default twice the largest hop distance from any state to
            its nearest site or rewarding terminal.
        spacing : int, optional
            Spacing of automatically placed subtasks.
        **params
            Passed to the constructor (``exit_probability``).
        """
        base = grid.to_lmdp()
        sites = _grid_sites(grid, base, subtasks, spacing)
        if radius is None:
            src = np.zeros(base.n_states, bool)
            src[sites] = True
            src[base.T[base.rewards[base.T] > -np.inf]] = True  # a hole's task never carries weight
            P = base.P
            d = _kernels.hop_distance(P.indptr, P.indices, src, np.ones(base.n_states, np.bool_))
            radius = 2 * int(max(d.max(), 1))
        h = cls(base, sites, radius=radius, grid=grid, **params)
        h._grid_model = True
        h._sites_of_S = subtasks is None and len(grid.subtasks) > 0  # _grid_sites took the S cells
        return h

    def update(self, change: GridWorld | LMDP, *, states: ArrayLike | None = None,
               subtasks: Sequence[tuple[int, int]] | ArrayLike | None = None,
               workers: int | None = None) -> LocalHierarchicalLMDP:
        """The presolved hierarchy of a changed map: only the local tasks whose neighbourhood
        contains a changed state are solved again (issue 13; a door closed or opened, an
        obstacle, a goal moved).

        The augmented layer of the changed map is built (:func:`augment`, the same
        ``radius`` and ``exit_probability``; see Notes for how), and its local basis is :meth:`lmdp.Basis.updated`
        of this one: a task is solved again when its neighbourhood (its region within
        ``radius`` hops) contains a state whose equation changed, or when a changed state now
        reaches its terminal within the radius; a new subtask or goal is a new task, a removed
        one drops its task; every other task keeps its column as it is. The layer above is
        composed again from the updated basis (lazily, as after :meth:`presolve`, at the first
        :meth:`run` or :meth:`subtask_values` of each ``r_T``). ``self`` is unchanged, as
        :meth:`lmdp.MultitaskLMDP.update` leaves its object.

        How the subtasks follow the change: with ``subtasks`` given, they are the new
        subtasks, as :meth:`from_grid`'s ``subtasks`` (cells on a grid, states on a model).
        Else, on a grid, if this hierarchy's sites are its grid's ``S`` cells (what
        :meth:`from_grid` takes by default) and the changed grid has ``S`` cells, the sites
        are the changed grid's ``S`` cells, as :meth:`from_grid` would take them: closing a
        door (blocking its ``S`` cell) removes its subtask, opening one with
        ``grid.edit(subtask=[cell])`` adds one. Otherwise the sites are the old ones carried
        through ``states``, those removed (blocked) or turned terminal (a goal placed on a
        site) dropped, in their old order.

        Parameters
        ----------
        change : GridWorld or LMDP
            The changed map (a grid of the same shape as :attr:`grid`, e.g.
            ``grid.edit(block=[door])``), or the changed base model.
        states : array_like of int, optional
            ``states[i]``: the state of the changed model of old base state ``i``, or -1 where
            it was removed (as :meth:`lmdp.Basis.updated`). Default: on a grid,
            ``self.grid.state_map(change)``; on a model, the same numbering.
        subtasks : sequence, optional
            The subtasks of the changed hierarchy: ``(row, col)`` cells on a grid, base states
            on a model. Default: as described above.
        workers : int, optional
            Threads for the local solves (as :meth:`presolve`).

        Returns
        -------
        LocalHierarchicalLMDP
            Presolved, on the changed model (its :attr:`grid` the changed grid, None for a
            model), with :attr:`recomputed` the basis tasks solved again (of
            ``basis.n_tasks``) and ``presolve_seconds`` the time of the update. It equals
            ``LocalHierarchicalLMDP.from_grid(change, radius=self.radius).presolve()`` to the
            tolerance of the solves (the same sites in the same order, the same basis).

        Raises
        ------
        ValueError
            Before :meth:`presolve`, for ``states`` that do not fit, or for sites that are
            not non-terminal states of the changed model.
        TypeError
            For a ``change`` that is neither a GridWorld nor an LMDP.

        Notes
        -----
        The ``radius`` is kept: :meth:`from_grid` on the changed grid may choose another (a
        closed door can lengthen the way to the nearest site), so compare with
        ``from_grid(change, radius=self.radius)``. The cost is that of the tasks solved again,
        about ``recomputed / n_tasks`` of a presolve, plus a few passes over per-state arrays.
        Given a grid (with ``states`` left to its default), the changed model is neither built
        nor written whole: the rows of the states within one step of a changed cell come from
        ``to_lmdp`` of a small window of the changed grid around those cells (the same
        computation, so the same numbers), every other row is this model's, renumbered. The
        changed base and augmented models keep only those rows; their ``P`` (and the augmented
        layer's log-domain system, carried over from this one's) are written at the first read,
        e.g. by :meth:`run` (:class:`_PatchedLMDP`). The rows given are compared with the old
        ones, and the tasks are solved again on the union of their regions alone, read from
        this layer's system and the rows given
        (:class:`lmdp._presolve._local.PatchedSystem`; the same regions, systems and sweeps as
        on the whole changed system). The result is the same, bit for bit, as building the
        changed model (a step reward of 0 or more has the model checked as the constructor
        does; subtasks given in another order have the augmented model built). Given a model,
        it is compared with this one row by row. The updated basis is merged on demand
        (:meth:`lmdp.Basis.updated`): the layer above and :meth:`run` read only the rows they
        need, :attr:`log_Z` writes the whole CSR once. Where
        ``radius`` is large against the distance between sites, many tasks see one cell: on
        ``GridWorld.rooms(30, 9)`` (radius 32) one closed door re-solves 32 of 1,741 tasks
        (``benchmarks/bench_dynamic.py --part rooms``).

        Examples
        --------
        >>> import lmdp
        >>> g = lmdp.GridWorld.rooms(4, 5, rng=0)
        >>> h = lmdp.LocalHierarchicalLMDP.from_grid(g).presolve()
        >>> closed = g.edit(block=[g.subtasks[0]])  # close a door
        >>> h2 = h.update(closed)
        >>> h2.sites.size == h.sites.size - 1, h2.recomputed < h2.basis.n_tasks
        (True, True)
        >>> h2.run(rng=0).reached_goal
        True
        """
        from .domains import GridWorld

        from ._changes import check_states, compare
        from ._presolve._update import updated_basis

        t0 = time.perf_counter()
        basis = self._presolved_basis()
        old_base = self.base
        patch = None  # the _RowPatch of the base when made from this model's rows
        if isinstance(change, GridWorld):
            if states is None and self.grid is not None:
                states = self.grid.state_map(change)
                if self._grid_model:
                    patch = _grid_patch(self.grid, old_base, change, states)
            grid = change
            base = change.to_lmdp() if patch is None else _PatchedLMDP._make(old_base, patch)
        elif isinstance(change, LMDP):
            grid, base = None, change
        else:
            raise TypeError(f"change must be a GridWorld or an LMDP, got {type(change).__name__}")

        # the grid's own state map needs no check (a patch is made only from it)
        new_of_old = check_states(states, old_base.n_states, base.n_states) if patch is None else patch.new_of_old
        sites, sites_of_S = self._updated_sites(grid, base, new_of_old, subtasks)
        new = object.__new__(LocalHierarchicalLMDP)
        # the augmented states: base states as new_of_old, subtask k to its new subtask (or -1)
        site_pos = np.full(base.n_states, -1, np.int64)
        site_pos[sites] = np.arange(sites.size)
        to = new_of_old[self.sites]
        sub = np.where(to >= 0, site_pos[np.maximum(to, 0)], -1)
        n1 = base.n_states
        aug_states = np.concatenate([new_of_old, np.where(sub >= 0, n1 + sub, -1)])
        ap = None
        if patch is not None:
            _augment(base, sites, self.exit_probability, _check_only=True)  # its errors for bad sites
            ap = _aug_patch(old_base, self.aug, self.sites, base, patch, sites, aug_states, self.exit_probability)
        aug = None
        if ap is not None:
            aug = _PatchedLMDP._make(self.aug, ap, carry=True)
        elif patch is not None:
            aug = _augment(base, sites, self.exit_probability, _trusted=True)
        new._setup(base, sites, self.radius, self.exit_probability, grid, aug)
        new._sites_of_S = sites_of_S
        new._grid_model = grid is not None  # its base is to_lmdp of the grid (built, or made from rows bit for bit)
        if ap is not None:
            # only the rows given can differ; the solves read the changed system through them
            from ._presolve._local import PatchedSystem

            ch = _patch_change(self.aug, new.aug, ap)
            local = PatchedSystem(self.aug, new.aug, ap.new_of_old, ap.old_of_new, ap.rows, ap.r_ptr, ap.r_ind,
                                  ap.r_val)
            new.basis = updated_basis(basis, new.aug, workers=workers, change=ch, local=local)
        elif patch is None:
            new.basis = basis.updated(new.aug, states=aug_states, workers=workers)
        else:
            # subtasks reordered: the augmented model built, its rows that can differ compared: the
            # base rows built again, the sites old and new (their exits), the subtask states
            rows = np.unique(np.concatenate([patch.rows, sites, to[to >= 0], np.arange(n1, n1 + sites.size)]))
            ch = compare(self.aug, new.aug, aug_states, rows=rows)
            redo = np.zeros(new.aug.n_states, bool)
            redo[rows] = True
            _carry_log_system(self.aug, new.aug, ch.old_of_new, redo)
            new.basis = updated_basis(basis, new.aug, workers=workers, change=ch)
        new.recomputed = int(new.basis.recomputed)
        new.presolve_seconds = time.perf_counter() - t0
        return new

    def _updated_sites(self, grid, base: LMDP, new_of_old: np.ndarray, subtasks) -> tuple[np.ndarray, bool]:
        """The sites of :meth:`update`'s hierarchy (see there), and whether they are the changed
        grid's ``S`` cells (then the next update need not compare them)."""
        if subtasks is not None:
            if grid is not None:
                return _grid_sites(grid, base, subtasks, None), False
            return np.asarray(subtasks, dtype=np.int64).reshape(-1), False
        if grid is not None and self.grid is not None and grid._subtasks:
            if getattr(self, "_sites_of_S", False) or (len(self.grid._subtasks) == self.sites.size
                                    and np.array_equal(_s_states(self.grid), self.sites)):
                return _s_states(grid), True
        to = new_of_old[self.sites]
        keep = to >= 0
        keep[keep] = ~base.terminal[to[keep]]
        return to[keep], False

    @property
    def bases(self) -> tuple[Basis, ...]:
        """``(basis,)``: the local basis of the base layer (empty before :meth:`presolve`)."""
        return () if self.basis is None else (self.basis,)

    @property
    def _augmented(self) -> LMDP:
        return self.aug

    def _n_bases(self) -> int:
        return 1

    def _layer_model(self, l: int, bases: list[Basis]) -> LMDP:
        return self.aug

    def _strategy(self, client):
        cut = Truncated(radius=self.radius)
        return cut if client is None else OnDask(client, truncation=cut)

    def _install(self, bases: list[Basis]) -> None:
        self.basis = bases[0]  # its log_Z_N (CSR by state) is what the runs read: no second copy
        self.recomputed = None
        self._top_cache = None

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
        """``log Z`` of the local basis, states by tasks (CSR of the entries: a stored 0 is ``z = 1``).

        A new :class:`scipy.sparse.csr_matrix` on each access, built from ``basis.log_Z_N``
        (12 bytes an entry): the hierarchy itself keeps only the basis.
        """
        E = self._presolved_basis().log_Z_N
        return sp.csr_matrix((E.data, E.indices, E.indptr), shape=E.shape)

    @property
    def basis_entries(self) -> int:
        """Stored entries of the local basis (its memory is 12 bytes each)."""
        return self._presolved_basis().log_Z_N.nnz

    def _positions(self) -> tuple[np.ndarray, np.ndarray]:
        """``(tpos, posN)`` of the augmented layer: each state's column among its terminals and row
        among its non-terminals (-1 elsewhere), computed once."""
        cached = getattr(self, "_pos_cache", None)
        if cached is None:
            aug = self.aug
            tpos = np.full(aug.n_states, -1, np.int64)
            tpos[aug.T] = np.arange(aug.T.size)
            posN = np.full(aug.n_states, -1, np.int64)
            posN[aug.N] = np.arange(aug.N.size)
            cached = self._pos_cache = (tpos, posN)
        return cached

    def subtask_values(self, r_T: ArrayLike | None = None) -> np.ndarray:
        """The values of the layer above: ``V_S = temperature * log z_S`` of every subtask.

        Composed from the local basis (the positive system over the subtasks of the class
        docstring) for base terminal rewards ``r_T``; the last ``r_T``'s values are kept, and
        :meth:`run` uses the same ones as the subtask rewards of the base layer.

        Parameters
        ----------
        r_T : array_like, optional
            Rewards of the base terminal states (default: the base model's own).

        Returns
        -------
        ndarray, shape (K,)
            One value per subtask, in the order of :attr:`sites` (``-inf`` where no goal
            can be reached through the basis).

        Raises
        ------
        ValueError
            Before :meth:`presolve`, or for an ``r_T`` of the wrong shape.
        """
        self._presolved_basis()
        return self.aug.temperature * self._top(_terminal_rewards(self.base, r_T))

    def _top(self, r_T: np.ndarray) -> np.ndarray:
        """``log z_S`` of every subtask for base terminal rewards ``r_T`` (the composed layer above;
        the last one is kept: the runs of one task share it)."""
        key = np.asarray(r_T, np.float64).tobytes()
        if self._top_cache is not None and self._top_cache[0] == key:
            return self._top_cache[1]
        aug, K = self.aug, self.sites.size
        nT = aug.T.size - K  # the base terminals come first in T, then the K subtask states
        logq = r_T / self.base.temperature
        E = self._presolved_basis().log_Z_N
        # the sites' rows of the basis, subtasks by tasks (after an update, only these rows merged)
        ptr, col, data = E.row_entries(np.searchsorted(aug.N, self.sites))
        # A = Z(sites, S) in CSR as it comes: the subtask states follow the base states, so their
        # columns are the last K and increasing, and a row of the basis holds a task once
        A_ptr, A_ind, A_data, b_row, b_col, b_data = _split_site_rows(ptr, col, data, nT)
        logb = np.full(K, -np.inf)
        np.logaddexp.at(logb, b_row, b_data + logq[b_col])
        log_zS = solve_positive_system(A_ptr, A_ind, A_data, logb, tol=1e-12).log_x
        log_zS.setflags(write=False)
        self._top_cache = (key, log_zS)
        return log_zS

    def _episode(self, r_T: np.ndarray, start: int, rng: np.random.Generator, max_steps: int, reach: np.ndarray):
        """The base policy of the blend ``[r_T, r_S]``, evaluated where the agent is; each entry
        into a subtask state is an event (the layer above has already fixed ``r_S``; the subtask
        just entered is not re-entered before another)."""
        base, aug = self.base, self.aug
        n0 = base.n_states
        tpos, posN = self._positions()
        walker = _Walker(aug, self.basis.log_Z_N, reach, tpos, posN)
        logw = np.full(aug.T.size, -np.inf)  # log q of every augmented terminal: the blend weights
        logw[tpos[base.T]] = r_T / base.temperature
        log_zS = self._top(r_T)
        logw[tpos[n0:]] = log_zS
        walker.set_weights(logw)
        state = int(start)
        traj, events, steps, last = [state], [], 0, -1
        while steps < max_steps and not base.terminal[state]:
            nxt = walker.step(state, rng)
            if nxt < 0:  # no goal can be reached from here
                break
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
            walker.set_weights(logw)
        return traj, events, steps
