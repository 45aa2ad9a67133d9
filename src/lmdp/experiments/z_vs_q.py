"""Z-learning against Q-learning on one grid world with one sample budget (essay 3.2 and 5).

:func:`compare_with_q_learning` runs passive and greedy Z-learning
(:func:`lmdp.learning.zlearning.z_learning`) and tabular Q-learning
(:func:`lmdp.learning.qlearning.q_learning`) from the same start, each measured against its
own problem's optimum as it learns (:class:`~lmdp.learning.zlearning.LearningCurve`).
``benchmarks/bench_zlearning.py`` prints the table of the :mod:`lmdp.learning.zlearning` notes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._validate import RngLike, check_count, resolve_rng, rng_or_seed, seed_of
from ..domains.gridworld import GridWorld
from ..learning.qlearning import q_learning
from ..learning.zlearning import LearningCurve, error_scales, z_learning
from ..planning import value_iteration
from ..solve import solve

__all__ = ["QLearningComparison", "compare_with_q_learning"]


def _seed_sequence(rng) -> np.random.SeedSequence:
    """The SeedSequence the three learners' seeds are spawned from (see compare_with_q_learning)."""
    if isinstance(rng, np.random.SeedSequence):
        return rng
    gen = resolve_rng(rng, where="compare_with_q_learning")  # the checks of every rng
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.SeedSequence(None if rng is None else int(rng))
    return np.random.SeedSequence(seed_of(gen))


@dataclass(frozen=True, eq=False)
class QLearningComparison:
    """Error-vs-samples curves of Z-learning (both variants) and Q-learning on one map.

    Attributes
    ----------
    curves : dict of str to LearningCurve
        ``"z_passive"``, ``"z_greedy"`` (error of ``V = T log z`` against the LMDP's exact
        ``V``) and ``"q_learning"`` (error of ``max_a Q`` against value iteration's ``V*`` of
        ``grid.to_mdp()``). Each is measured against its own problem's optimum.
    budget : int
        Transitions given to each learner (Q-learning may overshoot by its last chunk).
    params : dict
    """

    curves: dict
    budget: int
    params: dict = field(repr=False)

    def samples_to(self, threshold: float = 0.01, *, which: str = "max", sustained: bool = False) -> dict:
        """``{name: first sample count with error < threshold, or None}``.

        Parameters
        ----------
        threshold, which, sustained
            As in :meth:`LearningCurve.samples_to <lmdp.learning.zlearning.LearningCurve.samples_to>`.

        Returns
        -------
        dict
        """
        return {k: c.samples_to(threshold, which=which, sustained=sustained) for k, c in self.curves.items()}

    def summary(self, threshold: float = 0.01) -> str:
        """A small table: samples to ``threshold`` (max and start error), final error, seconds.

        Parameters
        ----------
        threshold : float
            Default 0.01 (1 %).

        Returns
        -------
        str
        """
        lines = [f"{'method':<12} {'to max<thr':>12} {'to start<thr':>13} {'final max':>10} {'seconds':>8}"]
        for k, c in self.curves.items():
            a = c.samples_to(threshold)
            b = c.samples_to(threshold, which="start")
            lines.append(f"{k:<12} {('never' if a is None else str(a)):>12} {('never' if b is None else str(b)):>13} "
                         f"{c.error[-1]:>10.4g} {c.seconds:>8.3f}")
        return "\n".join(lines)


def _q_learning_curve(grid, *, budget: int, seed: int, eval_every: int, start: int, restart: str, mask: np.ndarray,
                      restart_states: np.ndarray, q_kwargs: dict) -> LearningCurve:
    mdp = grid.to_mdp(**q_kwargs.pop("mdp_kwargs", {}))
    Vstar = value_iteration(mdp).V
    V_masked = np.where(mask, Vstar, -np.inf)
    finite_idx, norm, start_norm = error_scales(V_masked, start)
    eps = float(q_kwargs.pop("epsilon", 1.0))
    decay = float(q_kwargs.get("epsilon_decay", 0.99))
    eps_min = float(q_kwargs.get("epsilon_min", 0.01))
    rng = np.random.default_rng(seed)

    def errors(Q):
        Vh = Q.max(axis=1)
        e = float(np.max(np.abs(Vh[finite_idx] - Vstar[finite_idx]), initial=0.0)) / norm
        return e, abs(float(Vh[start]) - float(Vstar[start])) / start_norm

    Q = np.zeros((mdp.n_states, mdp.n_actions))
    e1, e2 = errors(Q)
    at, e_max, e_start = [0], [e1], [e2]
    spent = 0
    episodes = 0
    last_eval = 0
    seconds = 0.0
    while spent < budget:
        if restart == "random":  # one episode per call, each from its own state
            n_ep = 1
            s0 = int(restart_states[rng.integers(restart_states.size)])
        else:  # about eval_every transitions per call (one episode until a mean length is known)
            mean = spent / episodes if episodes else 0.0
            n_ep = max(1, int(min(eval_every, budget - spent) / mean)) if mean > 0 else 1
            s0 = start
        res = q_learning(mdp, episodes=n_ep, start=s0, rng=int(rng.integers(2**63)), Q0=Q, epsilon=eps,
                         **q_kwargs)
        seconds += res.seconds
        Q = res.Q
        spent += int(res.steps.sum())
        episodes += n_ep
        eps = max(eps_min, eps * decay**n_ep)  # where a single long run would have left it
        if spent - last_eval >= eval_every or spent >= budget:
            last_eval = spent
            e1, e2 = errors(Q)
            at.append(spent)
            e_max.append(e1)
            e_start.append(e2)
    return LearningCurve("q_learning", np.asarray(at, dtype=np.int64), np.asarray(e_max), np.asarray(e_start),
                         seconds)


def compare_with_q_learning(
    grid: GridWorld,
    *,
    budget: int,
    rng: RngLike = 0,
    eval_every: int | None = None,
    restart: str = "start",
    alpha: float | str = "c/(c+k)",
    c: float = 100.0,
    c_greedy: float = 1000.0,
    q_kwargs: dict | None = None,
    seed: RngLike = None,
) -> QLearningComparison:
    """Run Z-learning (passive and greedy) and Q-learning on ``grid`` with the same sample budget.

    Parameters
    ----------
    grid : GridWorld
        Needs a start ``X``, and ``grid.to_mdp()`` must succeed (every free cell able to reach
        a terminal cell: random maps with walled-in cells fail there).
    budget : int
        Transitions per learner.
    rng : int, numpy.random.SeedSequence, numpy.random.Generator or None
        Seeds all three learners, one seed each spawned from ``SeedSequence(rng)`` (an int
        seed gives the runs it gave as ``seed=``; default 0, reproducible). A Generator gives
        that SeedSequence one integer drawn from it: the same Generator state gives the same
        comparison. None: fresh entropy.
    eval_every : int, optional
        Measurement spacing in transitions; default ``budget // 500`` (at least 1).
    restart : {"start", "random"}
        Where every learner begins its episodes: the ``X``, or a state drawn uniformly among
        the non-terminal states with a finite LMDP value (see :func:`z_learning`).
    alpha : float or str
        Learning rate of both Z-learning runs (see :func:`z_learning`).
    c, c_greedy : float
        Schedule constants of passive and greedy Z-learning (defaults: the best of 100, 1000,
        10000 on ``paper`` with random restarts).
    q_kwargs : dict, optional
        Extra keywords of :func:`lmdp.learning.qlearning.q_learning` (``alpha``, ``epsilon``,
        ``epsilon_decay``, ``epsilon_min``, ``max_steps``, ``discount``), and ``mdp_kwargs``
        for ``grid.to_mdp``.
    seed : int, numpy.random.Generator or None
        Deprecated name of ``rng``.

    Returns
    -------
    QLearningComparison

    Notes
    -----
    Q-learning has no hook inside its loop, so it runs in chunks of episodes (about
    ``eval_every`` transitions each; one episode per chunk with random restarts), each
    continuing from the previous ``Q`` (``Q0``) with the exploration rate where the previous
    chunk left it; its error is measured between chunks, its sample count is the number of
    transitions (the sum of the episodes' steps) and may pass the budget by its last chunk.
    All three errors are taken over the same states: those with a finite LMDP value (the
    MDP gives walled-in-by-holes cells a finite value through its hole penalty; the LMDP
    does not). Each learner is measured against its own problem's optimum: the LMDP's ``V``
    and the MDP's ``V*`` are different numbers.

    Examples
    --------
    >>> import lmdp
    >>> cmp = compare_with_q_learning(lmdp.GridWorld.named("paper"), budget=4_000, rng=0)
    >>> sorted(cmp.curves), cmp.budget
    (['q_learning', 'z_greedy', 'z_passive'], 4000)
    """
    rng = rng_or_seed(rng, seed, where="compare_with_q_learning", default=0)
    ss = _seed_sequence(rng)
    budget = check_count("budget", budget, 1)
    start = getattr(grid, "start", None)
    if start is None:
        raise ValueError("the grid has no start state 'X'")
    if restart not in ("start", "random"):
        raise ValueError(f"restart must be 'start' or 'random', got {restart!r}")
    ev = max(1, budget // 500) if eval_every is None else check_count("eval_every", eval_every, 1)
    model = grid.to_lmdp()
    sol = solve(model)
    mask = np.isfinite(sol.V)
    restart_states = np.sort(model.N[model.valued_order]).astype(np.int64)
    s_pass, s_greedy, s_q = (int(x.generate_state(1, np.uint64)[0] >> np.uint64(1)) for x in ss.spawn(3))
    curves = {}
    for name, sampling, sd, cc in (("z_passive", "passive", s_pass, c), ("z_greedy", "greedy", s_greedy, c_greedy)):
        r = z_learning(model, samples=budget, alpha=alpha, c=cc, sampling=sampling, rng=sd, eval_every=ev,
                       start=int(start), restart=restart, exact=sol)
        curves[name] = LearningCurve(name, r.eval_samples, r.error, r.start_error, r.seconds)
    curves["q_learning"] = _q_learning_curve(grid, budget=budget, seed=s_q, eval_every=ev, start=int(start),
                                             restart=restart, mask=mask, restart_states=restart_states,
                                             q_kwargs=dict(q_kwargs or {}))
    recorded = rng if rng is None or isinstance(rng, (int, np.integer)) else repr(rng)
    params = {"budget": budget, "seed": recorded, "eval_every": ev, "restart": restart, "alpha": alpha, "c": c,
              "c_greedy": c_greedy, "q_kwargs": dict(q_kwargs or {})}
    return QLearningComparison(curves, budget, params)
