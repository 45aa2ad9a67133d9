"""Logical composition of tasks: OR exactly, AND and NOT approximately, each with its bracket.

Beyond the essay, which uses the linearity of (3.1.19) only to blend tasks (section 4.1).
Tasks here share the passive dynamics and the non-terminal rewards and differ in their terminal
rewards ``r_T``, as in a multitask basis. A :class:`TaskAlgebra` makes :class:`Task` objects,
each standing for the task whose terminal rewards it records, and composes them with
``|``, ``&`` and ``~``:

- ``a | b`` (:func:`disjunction`): the task whose desirability is the sum, terminal rewards
  ``tau log(exp(r_a / tau) + exp(r_b / tau))``. Its value is *exactly*
  ``V = tau log(exp(V_a / tau) + exp(V_b / tau))`` (linearity: ``z = z_a + z_b``), van Niekerk et
  al. (2019, Theorem 2) for entropy-regularised RL; weights give ``z = sum_k w_k z_k``. Against
  the Boolean OR of Nangue Tasse et al. (2020), the task with terminal rewards ``max(r_a, r_b)``,
  it errs by at most ``tau log K`` for ``K`` tasks: ``V_max <= V_OR <= V_max + tau log K``
  (``max <= sum <= K max`` of the ``q``, and ``z`` is linear and monotone in ``q_T``); it
  equals it where the goal sets are disjoint and the other terminals are ``-inf``.
- ``a & b`` (:func:`conjunction`): the task with terminal rewards ``min(r_a, r_b)``
  (Nangue Tasse et al. 2020), estimated by ``min(V_a, V_b)``. Approximate: ``z`` is monotone in
  ``q_T`` (``Z_N >= 0``), so ``min(V_a, V_b)`` is an *upper* bound of the true value.
- ``~a`` (:func:`negation`): the task with terminal rewards ``r_max + r_min - r_a`` (the goals
  swapped for binary tasks, the algebra's ``r_min`` and ``r_max``), estimated by
  ``V_top + V_bottom - V_a`` (Nangue Tasse et al. 2020), where ``top`` and ``bottom`` reward every
  terminal with ``r_max`` and ``r_min``. Approximate; ``V_bottom <= V_NOT <= V_top`` for terminal
  rewards in ``[r_min, r_max]``. (Exact in desirability for binary tasks: ``z_top + z_bottom - z``.)

Every task carries a bracket ``lower <= V* <= upper`` of the true optimal value of the task it
stands for (its :attr:`Task.error_bound` is the widest gap over the states with a finite
value); an estimate outside its bracket is clipped into it (which can only reduce its error). The upper bounds propagate by monotonicity as above. The lower bound is the value of
a policy, which no optimal value can fall below: the policy (3.1.13) of the composed estimate
itself, evaluated exactly on the composed task's rewards (one sparse solve), so it says how good
acting on the composition is. :meth:`Task.solve` solves the composed task directly (a blend on
the basis, or :func:`lmdp.solve`), the check that the bracket holds.

The composition works on values only (no basis needed), so a hierarchy that has solved its
subtasks can compose them: ``TaskAlgebra(model).task(solution)`` wraps a :class:`lmdp.Solution`.

References
----------
.. [1] B. van Niekerk, S. James, A. Earle, B. Rosman, "Composing value functions in
   reinforcement learning", ICML 2019.
.. [2] G. Nangue Tasse, S. James, B. Rosman, "A Boolean task algebra for reinforcement
   learning", NeurIPS 2020.
.. [3] E. Todorov, "Compositionality of optimal control laws", NIPS 2009.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike

from .model import LMDP

if TYPE_CHECKING:
    from .basis import Basis
    from .domains import GridWorld
    from .multitask import MultitaskLMDP
    from .solve import Solution

__all__ = ["Task", "TaskAlgebra", "conjunction", "disjunction", "negation", "plot_composition"]


class TaskAlgebra:
    """Tasks over one model, composed by ``|`` (OR), ``&`` (AND) and ``~`` (NOT).

    Parameters
    ----------
    source : Basis, MultitaskLMDP or LMDP
        Where tasks are solved: a presolved :class:`lmdp.Basis` (or the :class:`lmdp.MultitaskLMDP`
        of one), whose blends solve any terminal rewards at once, or an :class:`lmdp.LMDP`
        (then :func:`lmdp.solve` solves each task).
    r_min, r_max : float, optional
        The least and the greatest terminal reward of the algebra's tasks (Nangue Tasse et al.
        2020), needed by NOT only: ``~a`` rewards terminal ``t`` with ``r_max + r_min - r_a(t)``.
        Both finite, ``r_min < r_max``.

    Examples
    --------
    >>> import numpy as np, lmdp
    >>> grid = lmdp.GridWorld.from_text("$...$\\n.....\\n$...$")
    >>> model = grid.to_lmdp()
    >>> alg = lmdp.TaskAlgebra(lmdp.presolve(model), r_min=-5.0, r_max=0.0)
    >>> top = alg.task(np.where(np.isin(model.T, grid.goals[:2]), 0.0, -5.0))
    >>> left = alg.task(np.where(np.isin(model.T, grid.goals[[0, 2]]), 0.0, -5.0))
    >>> both = top & left
    >>> exact = both.solve()
    >>> bool(np.all(both.lower <= exact.V + 1e-9) and np.all(exact.V <= both.upper + 1e-9))
    True
    >>> either = top | left
    >>> bool(np.allclose(either.V, either.solve().V)), either.exact
    (True, True)
    """

    def __init__(self, source: Basis | MultitaskLMDP | LMDP, *, r_min: float | None = None, r_max: float | None = None) -> None:
        from .basis import Basis
        from .multitask import MultitaskLMDP

        if isinstance(source, Basis):
            self._multitask = MultitaskLMDP(source)
        elif isinstance(source, MultitaskLMDP):
            if source.basis is None:
                raise ValueError("the MultitaskLMDP has no basis: pass lmdp.presolve(model), or the LMDP itself")
            self._multitask = source
        elif isinstance(source, LMDP):
            self._multitask = None
        else:
            raise TypeError(f"TaskAlgebra takes an lmdp.Basis, MultitaskLMDP or LMDP, got {type(source).__name__}")
        self.model: LMDP = source if isinstance(source, LMDP) else self._multitask.model
        if self.model.T.size == 0:
            raise ValueError("tasks differ in their terminal rewards: the model has no terminal states")
        for name, v in (("r_min", r_min), ("r_max", r_max)):
            if v is not None and (isinstance(v, (bool, np.bool_)) or not np.isfinite(float(v))):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        if r_min is not None and r_max is not None and not float(r_min) < float(r_max):
            raise ValueError(f"r_min must be below r_max, got {r_min!r} and {r_max!r}")
        self.r_min = None if r_min is None else float(r_min)
        self.r_max = None if r_max is None else float(r_max)

    # ------------------------------------------------------------------ tasks
    def task(self, task: ArrayLike | object, *, name: str | None = None) -> Task:
        """A task solved exactly: from its terminal rewards, or a :class:`lmdp.Solution` of this model.

        Parameters
        ----------
        task : array_like, shape (n_terminal,), or Solution
            Terminal rewards ``r_T`` (``-inf`` allowed), solved on the basis (or by
            :func:`lmdp.solve`); or a first-exit Solution of a model with the same ``P``, the
            same non-terminal rewards and temperature (e.g. a hierarchy's subtask solution).
        name : str, optional
            For the task's :attr:`~Task.expression` (default ``"task<k>"``).

        Returns
        -------
        Task
            With ``lower = upper = V`` (exact).
        """
        from .solve import Solution

        if isinstance(task, Solution):
            sol = task
            m = sol.model
            if (m.n_states != self.model.n_states or m.temperature != self.model.temperature
                    or not np.array_equal(m.terminal, self.model.terminal)
                    or not np.array_equal(m.rewards[m.N], self.model.rewards[self.model.N])
                    or m.P.nnz != self.model.P.nnz or not np.array_equal(m.P.data, self.model.P.data)):
                raise ValueError("the solution is of another model: a task of the algebra shares P, the terminal "
                                 "states, the non-terminal rewards and the temperature")
            if sol.discount is not None:
                raise ValueError("the algebra composes first-exit tasks: the solution is of the discounted form")
            r_T = np.array(m.rewards[m.T])
        else:
            r_T = self._check_r_T(task)
            sol = self._solve(r_T)
        self._count = getattr(self, "_count", 0) + 1
        V = np.array(sol.V)
        return Task(self, r_T, V, V, V, True, name or f"task{self._count}", sol)

    def constant(self, reward: float) -> Task:
        """The task that rewards every terminal state with ``reward`` (``top``/``bottom`` of NOT).

        Parameters
        ----------
        reward : float
            The terminal reward.

        Returns
        -------
        Task
        """
        return self.task(np.full(self.model.T.size, float(reward)), name=f"const({float(reward):g})")

    @cached_property
    def top(self) -> Task:
        """The task rewarding every terminal with ``r_max``."""
        self._need_bounds("top")
        return self.constant(self.r_max)

    @cached_property
    def bottom(self) -> Task:
        """The task rewarding every terminal with ``r_min``."""
        self._need_bounds("bottom")
        return self.constant(self.r_min)

    def _need_bounds(self, what: str) -> None:
        if self.r_min is None or self.r_max is None:
            raise ValueError(f"{what} needs the algebra's reward range: TaskAlgebra(..., r_min=, r_max=) (finite)")

    def _check_r_T(self, r_T) -> np.ndarray:
        r = np.array(r_T, dtype=np.float64)
        if r.shape != (self.model.T.size,):
            raise ValueError(f"terminal rewards must have shape ({self.model.T.size},), got {r.shape}")
        if np.any(np.isnan(r)) or np.any(r == np.inf):
            raise ValueError("terminal rewards must not be NaN or +inf")
        return r

    def _solve(self, r_T: np.ndarray):
        from .solve import solve

        if self._multitask is not None:
            return self._multitask.solve_task(r_T)
        return solve(self.model.with_terminal_rewards(r_T))

    def __repr__(self) -> str:
        where = "basis" if self._multitask is not None else "solve"
        return f"TaskAlgebra({self.model!r}, {where}, r_min={self.r_min}, r_max={self.r_max})"


@dataclass(frozen=True, eq=False)
class Task:
    """A task of a :class:`TaskAlgebra`: the terminal rewards it stands for and its estimated value.

    Attributes
    ----------
    algebra : TaskAlgebra
        The algebra it belongs to.
    r_T : ndarray, shape (n_terminal,)
        Terminal rewards of the task it stands for (the composed rewards for a composition).
    V : ndarray, shape (n,)
        Its estimated optimal value (exact for solved tasks and their disjunctions);
        ``V_T = r_T`` on the terminal states.
    lower, upper : ndarray, shape (n,)
        A bracket of the true optimal value: ``lower <= V* <= upper`` (see the module notes).
    exact : bool
        Whether ``V`` is the optimal value (to the solver's accuracy).
    expression : str
        How it was made, e.g. ``"(task1 | task2) & ~task3"``.
    solution : Solution or None
        The solution of a task made by :meth:`TaskAlgebra.task`.
    """

    algebra: TaskAlgebra = field(repr=False)
    r_T: np.ndarray = field(repr=False)
    V: np.ndarray = field(repr=False)
    lower: np.ndarray = field(repr=False)
    upper: np.ndarray = field(repr=False)
    exact: bool
    expression: str
    solution: object = field(default=None, repr=False)

    def __post_init__(self):
        for name in ("r_T", "V", "lower", "upper"):
            a = np.array(getattr(self, name), dtype=np.float64)
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def __or__(self, other: Task) -> Task:
        return disjunction(self, other)

    def __and__(self, other: Task) -> Task:
        return conjunction(self, other)

    def __invert__(self) -> Task:
        return negation(self)

    @property
    def model(self) -> LMDP:
        """The model of the task it stands for (the algebra's model with terminal rewards ``r_T``)."""
        return self.algebra.model.with_terminal_rewards(self.r_T)

    @property
    def error_bound(self) -> float:
        """``max (upper - lower)`` over the states whose bracket is finite: ``|V - V*|`` is at most this."""
        fin = np.isfinite(self.lower) & np.isfinite(self.upper)
        return float(np.max(self.upper[fin] - self.lower[fin], initial=0.0))

    @cached_property
    def policy(self) -> sp.csr_matrix:
        """The policy (3.1.13) of the estimate ``V``, as CSR with ``P``'s pattern."""
        from .policy import controlled_policy

        return controlled_policy(self.algebra.model, self.V / self.algebra.model.temperature)

    def solve(self) -> Solution:
        """The task it stands for, solved directly (blend on the basis, or :func:`lmdp.solve`).

        Returns
        -------
        Solution
        """
        if self.solution is not None:
            return self.solution
        return self.algebra._solve(self.r_T)

    def __repr__(self) -> str:
        return f"Task({self.expression!r}, exact={self.exact}, error_bound={self.error_bound:.3g})"


def _same_algebra(tasks: Sequence[Task]) -> TaskAlgebra:
    if not tasks:
        raise ValueError("compose at least one task")
    for t in tasks:
        if not isinstance(t, Task):
            raise TypeError(f"tasks must be lmdp.logic.Task objects, got {type(t).__name__}")
    alg = tasks[0].algebra
    if any(t.algebra is not alg for t in tasks):
        raise ValueError("the tasks belong to different algebras (different models): compose tasks of one algebra")
    return alg


def _lse(stack: np.ndarray, tau: float, logw: np.ndarray) -> np.ndarray:
    from scipy.special import logsumexp

    with np.errstate(invalid="ignore"):
        return tau * logsumexp(stack / tau + logw[:, None], axis=0)


def disjunction(*tasks: Task, weights: ArrayLike | None = None) -> Task:
    """OR: the task whose desirability is ``sum_k w_k z_k``; its value exactly (van Niekerk et al. 2019).

    Parameters
    ----------
    *tasks : Task
        Tasks of one algebra.
    weights : array_like, optional
        Positive weights ``w_k`` (default all 1): terminal rewards
        ``tau log sum_k w_k exp(r_k / tau)``, value ``tau log sum_k w_k exp(V_k / tau)``.

    Returns
    -------
    Task
        Exact when every operand is; the bracket is the same log-sum-exp of the operands'
        brackets (monotone), raised to the value of its own policy where that is higher.

    Notes
    -----
    With ``q_T = sum_k w_k q_k`` the linear equation (3.1.20) gives ``z_N = sum_k w_k z_k``.
    Against the Boolean OR (terminal rewards ``max_k r_k``) the value is at most
    ``tau log K`` too high and never too low.
    """
    alg = _same_algebra(tasks)
    tau = alg.model.temperature
    w = np.ones(len(tasks)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(tasks),) or not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError(f"weights must be {len(tasks)} positive finite numbers, got {weights!r}")
    logw = np.log(w)
    r_T = _lse(np.stack([t.r_T for t in tasks]), tau, logw)
    V = _lse(np.stack([t.V for t in tasks]), tau, logw)
    lower = _lse(np.stack([t.lower for t in tasks]), tau, logw)
    upper = _lse(np.stack([t.upper for t in tasks]), tau, logw)
    exact = all(t.exact for t in tasks)
    ws = "" if weights is None else f" w={np.round(w, 4).tolist()}"
    expr = "(" + " | ".join(t.expression for t in tasks) + ")" + ws
    if exact:
        return Task(alg, r_T, V, V, V, True, expr)
    return _composed(alg, r_T, V, upper, expr, extra_lower=lower)


def conjunction(*tasks: Task) -> Task:
    """AND: the task with terminal rewards ``min_k r_k``, estimated by ``min_k V_k`` (Nangue Tasse et al. 2020).

    Parameters
    ----------
    *tasks : Task
        Tasks of one algebra.

    Returns
    -------
    Task
        Approximate. ``upper = min_k upper_k`` (the value is monotone in the terminal rewards,
        ``Z_N >= 0``); ``lower`` the value of the estimate's own policy on the AND task.

    Notes
    -----
    Exact where one operand's optimal policy surely ends at terminals where its reward is
    already the minimum (then ``min_k V_k`` is that operand's value, and its policy achieves
    it). Otherwise the gap ``min_k V_k - V*`` is the entropy-regularised cost of giving up the
    goals that only some operands reward; :attr:`Task.error_bound` reports it a posteriori.
    """
    alg = _same_algebra(tasks)
    r_T = np.min(np.stack([t.r_T for t in tasks]), axis=0)
    V = np.min(np.stack([t.V for t in tasks]), axis=0)
    upper = np.min(np.stack([t.upper for t in tasks]), axis=0)
    return _composed(alg, r_T, V, upper, "(" + " & ".join(t.expression for t in tasks) + ")")


def negation(task: Task, *, form: str = "auto") -> Task:
    """NOT: the task with terminal rewards ``r_max + r_min - r``, estimated by ``V_top + V_bottom - V``
    (Nangue Tasse et al. 2020).

    Parameters
    ----------
    task : Task
        A task with finite terminal rewards (for binary tasks, ``r_min`` off its goals and
        ``r_max`` on them: NOT swaps them).
    form : {"auto", "value"}
        ``"value"``: the paper's ``V_top + V_bottom - V``. ``"auto"`` (default): that, except
        for an exact binary task (every terminal reward ``r_min`` or ``r_max``), whose NOT is
        exact in desirability, ``tau log(z_top + z_bottom - z)`` (see the notes).

    Returns
    -------
    Task
        Approximate. The bracket by monotonicity: between the values of the tasks that reward
        every terminal with the least and with the greatest of the NOT task's terminal rewards
        (``V_bottom`` and ``V_top`` when ``r`` lies in ``[r_min, r_max]``), the lower end raised to
        the value of the estimate's own policy where that is higher.

    Raises
    ------
    ValueError
        Without the algebra's ``r_min``/``r_max``, or for ``-inf`` terminal rewards (their NOT
        would be ``+inf``).

    Notes
    -----
    Exact in desirability for binary tasks: ``q_NOT = q_max + q_min - q`` elementwise, so
    ``z_NOT = z_top + z_bottom - z`` by linearity (3.1.20); the value-space form of the paper
    replaces that by ``V_top + V_bottom - V``, which is exact in the deterministic, zero
    temperature limit and approximate otherwise.
    """
    alg = _same_algebra([task])
    alg._need_bounds("NOT")
    if not np.all(np.isfinite(task.r_T)):
        raise ValueError(f"NOT needs finite terminal rewards: {task.expression} has -inf ones (NOT of those is +inf); "
                         "give the non-goals the algebra's r_min instead")
    if form not in ("auto", "value"):
        raise ValueError(f"unknown form {form!r}; choose auto or value")
    top, bottom = alg.top, alg.bottom
    r_T = alg.r_max + alg.r_min - task.r_T
    binary = bool(np.all((task.r_T == alg.r_min) | (task.r_T == alg.r_max)))
    if form == "auto" and binary and task.exact:
        tau = alg.model.temperature
        with np.errstate(invalid="ignore", divide="ignore"):
            # z_top + z_bottom - z in log form, shifted by z_top's log (the largest of the three)
            a, b, c = top.V / tau, bottom.V / tau, task.V / tau
            s_ = np.exp(b - a) - np.expm1(c - a)
            V = tau * (a + np.log(s_))
        V = np.where(np.isfinite(V), V, -np.inf)
        V[alg.model.T] = r_T
        return Task(alg, r_T, V, V, V, True, "~" + task.expression)
    with np.errstate(invalid="ignore"):
        V = top.V + bottom.V - task.V
    V = np.where(np.isfinite(V), V, -np.inf)
    hi, lo = float(r_T.max()), float(r_T.min())
    upper = top.V if hi == alg.r_max else alg.constant(hi).V
    floor = bottom.V if lo == alg.r_min else alg.constant(lo).V
    return _composed(alg, r_T, V, upper, "~" + task.expression, extra_lower=floor)


def _composed(alg: TaskAlgebra, r_T: np.ndarray, V: np.ndarray, upper: np.ndarray, expr: str, *,
              extra_lower: np.ndarray | None = None) -> Task:
    """The composed Task: ``V_T = r_T``, the bracket's lower end the value of ``V``'s policy."""
    m = alg.model
    V = np.array(V, dtype=np.float64)
    V[m.T] = r_T
    upper = np.array(upper, dtype=np.float64)
    upper[m.T] = r_T
    lower = policy_value(m, r_T, V)
    if extra_lower is not None:
        lower = np.maximum(lower, extra_lower)
    lower[m.T] = r_T
    lower = np.minimum(lower, upper)  # rounding of the two solves: the bracket stays a bracket
    with np.errstate(invalid="ignore"):
        V = np.where(np.isfinite(upper), np.clip(V, lower, upper), -np.inf)  # V* lies in it: so may the estimate
    return Task(alg, r_T, V, lower, upper, False, expr)


def policy_value(model: LMDP, r_T: ArrayLike, V: ArrayLike) -> np.ndarray:
    """The value, on the task with terminal rewards ``r_T``, of the policy (3.1.13) of the estimate ``V``.

    Parameters
    ----------
    model : LMDP
        Passive dynamics, non-terminal rewards and temperature.
    r_T : array_like, shape (n_terminal,)
        The task's terminal rewards.
    V : array_like, shape (n,)
        The estimate whose policy ``pi_ij ~ Lambda_ij exp(V_j / tau)`` is evaluated.

    Returns
    -------
    ndarray, shape (n,)
        ``E_pi[sum_t (r(s_t) + R(s_t, s_t+1) - tau KL(pi || p)) + r_T(exit)]``: a lower bound of
        the task's optimal value at every state (no policy does better than the optimal one).
        ``-inf`` where the policy may fail to end or its value is not finite.
    """
    tau = model.temperature
    P = model.P
    u = np.asarray(V, dtype=np.float64) / tau
    from . import _kernels

    pi = np.empty(P.nnz)
    _kernels.log_policy_data(P.indptr, P.indices, model.log_Lambda_data, u, P.data, pi)
    rows = np.repeat(np.arange(P.shape[0]), np.diff(P.indptr))
    with np.errstate(divide="ignore", invalid="ignore"):
        # r_i - tau sum_j pi_ij log(pi_ij / Lambda_ij): reward, transition rewards and control cost
        cost = np.where(pi > 0, pi * (np.log(pi) - model.log_Lambda_data), 0.0)
    c = model.rewards - tau * np.bincount(rows, weights=cost, minlength=P.shape[0])
    out = np.full(P.shape[0], -np.inf)
    r_full = np.full(P.shape[0], -np.inf)
    r_full[model.T] = r_T
    out[model.T] = r_T
    S = np.flatnonzero(~model.terminal & np.isfinite(u) & np.isfinite(c))
    if S.size == 0:
        return out
    Pi = sp.csr_matrix((pi, P.indices, P.indptr), shape=P.shape)
    A = Pi[S]
    inS = np.zeros(P.shape[0], bool)
    inS[S] = True
    # the mass that leaves S for a state that is neither in S nor a terminal of finite reward: -inf value
    ok_cols = inS | (model.terminal & np.isfinite(r_full))
    leak = np.asarray(A[:, ~ok_cols].sum(axis=1)).ravel() > 0
    AT = A[:, model.T]
    fin_T = np.isfinite(r_T)
    b = c[S] + (AT[:, np.flatnonzero(fin_T)] @ np.asarray(r_T)[fin_T] if fin_T.any() else 0.0)
    M = (sp.identity(S.size, format="csc") - A[:, S]).tocsc()
    with warnings.catch_warnings():
        warnings.simplefilter("error", spla.MatrixRankWarning)
        try:
            h = spla.spsolve(M, b) if S.size > 1 else b / M.toarray().ravel()
        except spla.MatrixRankWarning:
            return out
    h = np.asarray(h, dtype=np.float64).ravel()
    if not np.all(np.isfinite(h)) or np.max(np.abs(M @ h - b), initial=0.0) > 1e-6 * max(1.0, np.abs(h).max()):
        return out  # the policy does not end from some states: no finite lower bound
    if leak.any():  # states that may reach a state of value -inf: their value is -inf too
        ASS = A[:, S].tocsr()
        ASS.eliminate_zeros()
        h[_kernels.reverse_reach(ASS.indptr, ASS.indices, leak.copy(), np.ones(S.size, dtype=np.bool_))] = -np.inf
    out[S] = h
    return out


def plot_composition(grid: GridWorld, tasks: dict[str, Any], path: str | os.PathLike, *, title: str | None = None) -> None:
    """Value maps of tasks and their compositions side by side (one panel per entry of ``tasks``).

    Parameters
    ----------
    grid : GridWorld
        The grid whose states the values are of.
    tasks : dict of str to Task (or array_like of values)
        Panel title -> task (its estimate ``V`` is drawn) or a value vector.
    path : str or os.PathLike
        The file to write (``.png``, ``.pdf``, ``.svg``).
    title : str, optional
        The figure's title.

    Examples
    --------
    >>> import lmdp, numpy as np, tempfile, os
    >>> grid = lmdp.GridWorld.from_text("$..\\n...\\n..$")
    >>> alg = lmdp.TaskAlgebra(grid.to_lmdp())
    >>> a, b = alg.task([0.0, -np.inf]), alg.task([-np.inf, 0.0])
    >>> out = os.path.join(tempfile.mkdtemp(), "or.png")
    >>> plot_composition(grid, {"A": a, "B": b, "A or B": a | b}, out)
    >>> os.path.getsize(out) > 0
    True
    """
    import matplotlib

    if not os.environ.get("MPLBACKEND") and matplotlib.get_backend().lower() not in ("agg", "pdf", "svg"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = grid.shape
    index = np.full(h * w, -1, dtype=np.int64)
    for s in range(grid.n_states):
        r, c = grid.cell_of(s)
        index[r * w + c] = s
    k = len(tasks)
    fig, axes = plt.subplots(1, k, figsize=(3.2 * k + 0.6, 3.2 * h / max(w, 1) + 0.9), squeeze=False)
    finite_all = np.concatenate([np.asarray(t.V if isinstance(t, Task) else t, dtype=float) for t in tasks.values()])
    finite_all = finite_all[np.isfinite(finite_all)]
    vmin, vmax = (float(finite_all.min()), float(finite_all.max())) if finite_all.size else (0.0, 1.0)
    im = None
    for ax, (label, t) in zip(axes[0], tasks.items()):
        V = np.asarray(t.V if isinstance(t, Task) else t, dtype=float)
        img = np.full(h * w, np.nan)
        ok = index >= 0
        img[ok] = V[index[ok]]
        img[~np.isfinite(img)] = np.nan
        cmap = plt.get_cmap("viridis").with_extremes(bad="black")
        im = ax.imshow(img.reshape(h, w), cmap=cmap, vmin=vmin, vmax=vmax, interpolation="nearest")
        sub = label
        if isinstance(t, Task) and not t.exact:
            sub += f"\n(approx., bound {t.error_bound:.2g})"
        ax.set_title(sub, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        for g in grid.goals:
            r, c = grid.cell_of(int(g))
            ax.text(c, r, "$", ha="center", va="center", color="white", fontsize=8)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="V")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
