"""Multitask LMDPs (essay section 4.1, Algorithm 2): a basis of terminal-reward tasks, solved
once, from which any task in its span is solved by a blend.

Tasks share ``P`` and the non-terminal rewards and differ only in the terminal rewards. By
linearity (3.1.19), the desirability of ``q_T = Q_T w`` is ``z_N = Z_N w`` (4.1.1).
:func:`lmdp.presolve` solves the basis into a :class:`lmdp.Basis` (a value, see
:mod:`lmdp.basis`); :class:`MultitaskLMDP` takes it and composes: :meth:`~MultitaskLMDP.blend`,
:meth:`~MultitaskLMDP.solve_task` and, for many tasks at once, :meth:`~MultitaskLMDP.solve_tasks`
(a :class:`TaskBatch`). The composition and its residual check are compiled
(:mod:`lmdp._compose`): one read of the row-scaled basis and one sparse product over ``P``'s
entries per task.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any, Optional, Tuple

import numpy as np
import scipy.optimize as sopt
import scipy.sparse as sp
from numpy.typing import ArrayLike

from ._presolve._common import task_sources  # noqa: F401  (imported from here by the hierarchy and tests)
from ._callbacks import Callback, notifier
from .basis import Basis, Exact, OnDask, SparseLogBasis, Truncated, check_tasks, presolve_with
from . import _buffers, _compose
from ._threads import each, side_by_side
from .model import LMDP
from ._kernels import sorted_segment_logsumexp
from ._logspace import inverse_index, segment_logsumexp
from ._validate import check_count
from .solve import ACCEPT_RESIDUAL, ROUNDING, Solution, solve

__all__ = ["BlendWarning", "MultitaskLMDP", "PresolveInfo", "SparseLogBasis", "TaskBatch", "release_kept_results"]

_CACHE_LOCK = threading.Lock()
_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)

#: Reads of the completion flag :meth:`MultitaskLMDP._composed` spins on for the other threads' last
#: parts (about 0.2 ms at most; a part of a truncated or small basis takes less, a longer one is then
#: waited for the ordinary way).
SPINS = 200_000
_NO_GRID = (np.zeros(0, np.int64), np.zeros(0, np.uint8), np.zeros(0))
_EMPTY_W = np.zeros(0)  # an empty u for compose_parts: z and V alone (written nowhere)

#: A blend whose relative residual ``||Q_T w - q_T|| / ||q_T||`` exceeds this is out of the span.
SPAN_TOL = 1e-9
#: Tasks per block of :meth:`MultitaskLMDP.solve_tasks` at most (the product with the basis is
#: efficient from about a hundred), and the most bytes of a block's product (one row per task).
CHUNK = 256
CHUNK_BYTES = 128 << 20
#: Seconds the memory of a dropped :meth:`MultitaskLMDP.solve_tasks` result is kept for the next
#: result of the same size (:mod:`lmdp._buffers`; at most two kept); 0: none kept.
RESULT_DECAY_S = 5.0


def release_kept_results() -> None:
    """Give back now the memory kept from dropped :meth:`MultitaskLMDP.solve_tasks` results
    (:data:`RESULT_DECAY_S`)."""
    _buffers.release()


from .errors import BlendWarning  # noqa: E402,F401  (defined in lmdp.errors)


@dataclass(frozen=True)
class PresolveInfo:
    """How the basis was solved, in the older summary form (the :class:`lmdp.Basis` fields say more).

    Attributes
    ----------
    method : str
        :attr:`lmdp.Basis.description`: ``"direct"`` (one sparse LU, all right-hand sides),
        ``"stable"`` (one element-wise accurate log-domain solve per basis task),
        ``"direct+stable"``, with the truncation and the Dask workers when there were any.
    seconds : float
    n_tasks : int
    memory_bytes : int
        Memory of the stored ``log Z_N``.
    converged : bool
        Every basis task met the tolerance.
    entries : int
        Entries of ``Z_N`` that are not exactly 0 (after truncation, the basis's real size).
    """

    method: str
    seconds: float
    n_tasks: int
    memory_bytes: int
    converged: bool
    entries: int


def _legacy_strategy(method: str, radius, margin, client, keep: str, blocks):
    """The strategy of the deprecated ``MultitaskLMDP.presolve`` keywords (checked as they were)."""
    if method not in ("auto", "direct", "stable"):
        raise ValueError(f"unknown presolve method {method!r}; choose auto, direct or stable")
    cut = Truncated(margin=margin, radius=radius) if radius is not None or margin is not None else None
    if keep not in ("gather", "dask") or (keep == "dask" and client is None):
        raise ValueError(f"keep must be 'gather', or 'dask' with a client; got {keep!r}")
    if method == "direct" and (cut is not None or client is not None):
        raise ValueError("radius, margin and client use the stable solves; method='direct' cannot take them")
    if client is not None:
        return OnDask(client, keep=keep, blocks=blocks, truncation=cut)
    return cut if cut is not None else Exact(method)


@dataclass(frozen=True, eq=False)
class TaskBatch:
    """The solutions of a batch of new tasks, from :meth:`MultitaskLMDP.solve_tasks`: one row per task.

    The values are kept as one array (``z`` is not stored: it is ``exp(V / temperature)``);
    :meth:`solution` (or indexing, or iteration) gives task ``i`` as a :class:`lmdp.Solution`.

    Attributes
    ----------
    model : LMDP
        The basis's model: the tasks differ from it in their terminal rewards alone.
    r_T : ndarray, shape (B, n_terminal)
        The terminal rewards of the tasks (read-only).
    V : ndarray, shape (B, n_states) or (B, len(states))
        Row ``i``: the value of task ``i`` (at ``states`` only, when given); ``V_T = r_T`` exactly.
    states : ndarray of int or None
        The states of ``V``'s columns, or None for every state.
    residual : ndarray, shape (B,)
        Each task's largest element-wise log-domain Bellman residual, as :func:`lmdp.solve`
        reports it (NaN without the check).
    converged : ndarray of bool, shape (B,)
        As :attr:`lmdp.Solution.converged`, task by task.
    underflow : ndarray of int, shape (B,)
        As :attr:`lmdp.Solution.underflow`.
    methods : tuple of str
        ``"multitask"``, or the method of the flat :func:`lmdp.solve` that took a task the
        truncated basis missed.
    seconds : float
        Wall-clock time of the whole batch.
    """

    model: LMDP
    r_T: np.ndarray = field(repr=False)
    V: np.ndarray = field(repr=False)
    states: Optional[np.ndarray] = field(repr=False)
    residual: np.ndarray = field(repr=False)
    converged: np.ndarray = field(repr=False)
    underflow: np.ndarray = field(repr=False)
    methods: Tuple[str, ...] = field(repr=False)
    seconds: float

    def __len__(self) -> int:
        return int(self.V.shape[0])

    def solution(self, i: int) -> Solution:
        """Task ``i`` as a :class:`lmdp.Solution` (its policy, sampling, ...); needs every state's value.

        Parameters
        ----------
        i : int
            The task (row of :attr:`r_T`).
        """
        if self.states is not None:
            raise ValueError("this batch holds the values at some states only (states=...): no Solution")
        i = range(len(self))[i]
        task = self.model.with_terminal_rewards(self.r_T[i])
        sol = Solution.from_log_z(task, self.V[i] / task.temperature, converged=True, n_iter=0,
                                  method=self.methods[i], seconds=0.0, check=False)
        return replace(sol, V=self.V[i], residual=float(self.residual[i]), converged=bool(self.converged[i]),
                       underflow=int(self.underflow[i]))

    def __getitem__(self, i: int) -> Solution:
        return self.solution(i)

    def __iter__(self) -> Iterator[Solution]:
        return (self.solution(i) for i in range(len(self)))

    def __repr__(self) -> str:
        return (f"TaskBatch({len(self)} tasks, {int(np.count_nonzero(self.converged))} converged, "
                f"max residual {float(np.max(self.residual, initial=0.0)):.3g}, seconds={self.seconds:.4g})")


class MultitaskLMDP:
    """A library of LMDP tasks that differ in their terminal rewards (4.1, Algorithm 2).

    Parameters
    ----------
    model : Basis or LMDP
        A presolved :class:`lmdp.Basis` (from :func:`lmdp.presolve`): the object composes it,
        and its model and tasks are the basis's. Or an :class:`~lmdp.LMDP` whose basis is not
        solved: :meth:`blend` works, :meth:`solve_task` needs a basis (the deprecated
        :meth:`presolve` makes one in place).
    basis : array_like, shape (n_terminal, K), optional
        With an LMDP only: ``Q_T``, each column the exponentiated terminal rewards ``q_T`` of
        one basis task, non-negative (default the identity: task ``k`` rewards terminal ``T[k]``
        alone). :func:`lmdp.presolve` takes it as ``Q_T=``.

    Examples
    --------
    >>> import lmdp
    >>> grid = lmdp.GridWorld.named("paper")
    >>> model = grid.to_lmdp()
    >>> mt = lmdp.MultitaskLMDP(lmdp.presolve(model))
    >>> sol = mt.solve_task(model.rewards[model.T])
    >>> bool(abs(sol.V[grid.start] - lmdp.solve(model).V[grid.start]) < 1e-8)
    True
    """

    def __init__(self, model: Basis | LMDP, basis: ArrayLike | None = None) -> None:
        if isinstance(model, Basis):
            if basis is not None:
                raise TypeError("MultitaskLMDP(basis) takes a presolved Basis alone: its tasks are basis.Q_T")
            self.model = model.model
            self._tasks = model.Q_T
            self._basis: Basis | None = model
        elif isinstance(model, LMDP):
            if isinstance(basis, Basis):
                raise TypeError("pass a presolved Basis alone: MultitaskLMDP(basis)")
            if model.T.size == 0:
                raise ValueError("a multitask LMDP needs terminal states: the model has none")
            self.model = model
            self._tasks = check_tasks(basis, model.T.size)
            self._basis = None
        else:
            raise TypeError(f"MultitaskLMDP takes an lmdp.Basis (or an LMDP), got {type(model).__name__}")
        self._eye: np.ndarray | None = None
        self._scaled: tuple | None = None  # a basis on a cluster: row maxima of log Z_N, Z_N scaled by them
        self._composer: _compose.Composer | None = None  # a local basis: see lmdp._compose
        self._valued_masks: dict[bytes, np.ndarray] = {}
        self._brow: tuple | None = None
        self._local = threading.local()  # this thread's scratch arrays (see _scratch)

    @property
    def basis(self) -> Basis | None:
        """The presolved :class:`lmdp.Basis`, or None."""
        return self._basis

    @property
    def Q_T(self) -> np.ndarray:
        """The tasks ``Q_T``, shape ``(n_terminal, K)`` (the identity as an array when it is one)."""
        if self._tasks is not None:
            return self._tasks
        if self._eye is None:
            self._eye = np.eye(self.model.T.size)
            self._eye.setflags(write=False)
        return self._eye

    @property
    def identity(self) -> bool:
        """Whether the tasks are the identity (one per terminal state)."""
        return self._tasks is None

    @property
    def n_tasks(self) -> int:
        """Number of basis tasks ``K``."""
        return self.model.T.size if self._tasks is None else self._tasks.shape[1]

    @property
    def info(self) -> PresolveInfo | None:
        """How the basis was solved (None without one); the :attr:`basis` fields say more."""
        B = self._basis
        if B is None:
            return None
        return PresolveInfo(B.description, B.seconds, B.n_tasks, B.memory_bytes, B.converged, B.entries)

    def _require(self) -> Basis:
        if self._basis is None:
            raise ValueError("this MultitaskLMDP has no basis: make it from one, MultitaskLMDP(lmdp.presolve(model)), "
                             "or call presolve() first (deprecated)")
        return self._basis

    def presolve(self, *, method: str = "auto", tol: float = 1e-10, radius: int | None = None,
                 margin: float | None = None, workers: int | None = None, client: Any = None, keep: str = "gather",
                 blocks: int | None = None, callback: Callback | None = None) -> MultitaskLMDP:
        """Solve the basis in place (deprecated: use ``MultitaskLMDP(lmdp.presolve(model, strategy))``).

        The keywords map to the strategies of :func:`lmdp.presolve`: ``method`` to
        ``Exact(method)``, ``radius`` and ``margin`` to ``Truncated(margin=, radius=)``, ``client``,
        ``keep`` and ``blocks`` to ``OnDask(client, keep=, blocks=, truncation=)``; ``tol``,
        ``workers`` and ``callback`` are :func:`lmdp.presolve`'s. If the presolve fails, the
        object is left as it was.

        Parameters
        ----------
        method, tol, radius, margin, workers, client, keep, blocks, callback
            As the strategies and keywords of :func:`lmdp.presolve` (above).

        Returns
        -------
        MultitaskLMDP
            ``self``, with :attr:`basis` set.
        """
        warnings.warn(
            "MultitaskLMDP.presolve() is deprecated: use MultitaskLMDP(lmdp.presolve(model, strategy, Q_T=...)) "
            "with strategy lmdp.Exact(method), lmdp.Truncated(margin=..., radius=...) or "
            "lmdp.OnDask(client, keep=..., blocks=...)", DeprecationWarning, stacklevel=2)
        strategy = _legacy_strategy(method, radius, margin, client, keep, blocks)
        notify = None if callback is None else notifier(callback, "presolve")
        self._basis = presolve_with(self.model, strategy, Q_T=self._tasks, tol=tol,
                                    workers=None if client is not None else workers, notify=notify)
        self._drop_composer()
        return self

    def update(self, model: LMDP, *, states: ArrayLike | None = None, workers: int | None = None) -> MultitaskLMDP:
        """The multitask LMDP of a changed model: :meth:`lmdp.Basis.updated` of its basis.

        Only the basis tasks whose desirability the change moves are solved again; a new goal
        (terminal state) is a new basis column, a removed goal drops one. ``self`` is unchanged.

        Parameters
        ----------
        model : LMDP
            The changed model (rows of ``P``, non-terminal rewards, states or goals changed).
        states : array_like of int, optional
            ``states[i]``: the index in ``model`` of old state ``i``, or -1 where it was removed;
            None: the same numbering.
        workers : int, optional
            Threads for the log-domain solves.

        Returns
        -------
        MultitaskLMDP
            On the updated basis; ``basis.recomputed`` says how many tasks were solved again.

        Examples
        --------
        >>> import lmdp
        >>> grid = lmdp.GridWorld.named("paper")
        >>> mt = lmdp.MultitaskLMDP(lmdp.presolve(grid.to_lmdp()))
        >>> mt.update(grid.to_lmdp()).basis.recomputed  # nothing changed: nothing solved
        0
        """
        return MultitaskLMDP(self._require().updated(model, states=states, workers=workers))

    @property
    def is_truncated(self) -> bool:
        """Whether the basis was truncated (an :class:`lmdp.Truncated` strategy)."""
        return self._basis is not None and self._basis.truncated

    @property
    def on_cluster(self) -> bool:
        """Whether the basis was left on a Dask cluster (``OnDask(client, keep="dask")``)."""
        return self._basis is not None and self._basis.on_cluster

    def gather(self) -> MultitaskLMDP:
        """Bring a basis kept on a Dask cluster into local memory (a no-op otherwise); ``self``.

        The object then holds :meth:`lmdp.Basis.gather`'s new basis (the old value is unchanged).
        """
        if self.on_cluster:
            self._basis = self._basis.gather()
            self._drop_composer()
        return self

    def _drop_composer(self) -> None:
        """Forget the composer of the previous basis and all that holds it (its plan, each
        thread's temporaries), so that the old scaled basis is freed now."""
        self._scaled = self._composer = None
        self.__dict__.pop("_plan_of", None)
        self._local = threading.local()

    def _comp(self) -> _compose.Composer:
        """The row-scaled basis and the check's coefficients (built on first use, for a local basis)."""
        if self._composer is None:
            self._composer = _compose.composer(self.model, self._require().log_Z_N)
        return self._composer

    def _exact_rows(self, rows: np.ndarray, w: np.ndarray) -> np.ndarray:
        """``log(Z_N w)`` of the given rows by an exact signed log-sum-exp."""
        L = self._require().log_Z_N
        if isinstance(L, SparseLogBasis):
            return L.signed_logsumexp(rows, w)
        return _signed_logsumexp(L[rows], w)

    def _compose(self, w: np.ndarray, shift: float, valued: np.ndarray | None):
        """``(u, a, z, V)`` of the blend ``w`` (one compiled pass over the basis, see :mod:`lmdp._compose`):
        ``u = shift + log(Z_N w)`` over N, the scaled blend ``a = Zr w``, and arrays ``z``, ``V``
        over every state filled at N (``V = temperature u``). With ``valued``, ``u = -inf`` and
        ``a = 0`` off it. ``u`` and ``a`` are this thread's scratch arrays (the next call
        overwrites them); ``z`` and ``V`` are new."""
        return self._composed(w, shift, valued, None)[:4]

    def _composed(self, w: np.ndarray, shift: float, valued: np.ndarray | None,
                  logb: np.ndarray | Callable[[], np.ndarray] | None, z_T: np.ndarray | None = None, *,
                  zV: tuple[np.ndarray, np.ndarray] | None = None, meanwhile: Callable[[], object] | None = None,
                  lean: bool = False):
        """:meth:`_compose`'s ``(u, a, z, V)`` and ``checked``.

        With ``logb`` (the task's, as :meth:`_check` sets it, or a function that returns it, called
        only where rows need it; ``valued`` given too), ``checked`` is
        the residual check's ``(residual, beyond, lost)``, the same as :meth:`_check` afterwards:
        each thread checks the rows of its part whose check reads only that part's values
        (:attr:`lmdp._compose.Part.inner`) in the same pass, the thread that completes the last
        part the rows left between the parts; where a row needed the exact path (``redo``,
        ``odd``) the whole check is made again afterwards. Without ``logb``, ``checked`` is None.
        With ``z_T`` too (the task's ``exp(r_T / temperature)``, written into ``z`` first) and a
        grid layout (:func:`lmdp._compose._grid_layout`), the check reads ``z`` itself
        (:func:`lmdp._compose.grid_ratios`). ``zV``: the arrays ``z`` and ``V`` to fill (their
        terminal entries already set, ``z_T`` among them; ``w`` then a C-contiguous float64 array),
        instead of new ones. ``meanwhile()``
        runs in this thread after the helper threads are handed their calls
        (:func:`lmdp._threads.side_by_side`), before this thread's own.

        Without the check, or with it in ``z``, the parts are one compiled call per thread
        (:func:`lmdp._compose.compose_parts`); the check by the scaled sums (no grid layout)
        takes the parts one call each (:func:`lmdp._threads.each`). ``lean`` (what
        :meth:`solve_task` wants: ``z``, ``V`` and ``checked``): there, ``u`` and ``a`` are not
        kept (None is returned for them), unless a row needed more than the plain pass (a value
        recomputed, a row left by the check): the pass is then made again in full (the same
        result as without ``lean``).
        """
        c = self._comp()
        m = self.model
        sc = self._scratch()
        a, u = sc.a, sc.u  # temporaries, kept: the next call overwrites them
        if zV is None:
            z, V = np.empty(m.n_states), np.empty(m.n_states)
            w = np.ascontiguousarray(w, dtype=np.float64)
        else:  # solve_task's own arrays (w too)
            z, V = zV
        try:
            eshift = math.exp(shift)  # 0.0 where it underflows
        except OverflowError:
            eshift = math.inf
        mask = c.every if valued is None else valued
        in_z = logb is not None and (z_T is not None or zV is not None) and c.grid is not None
        if in_z and zV is None:
            z[m.T] = z_T
        if c.parts and (logb is None or in_z):
            pl = self._plan()
            k = pl.bounds.size - 1
            out, bout, summary = sc.results(k, pl.between.shape[0])
            offsets, gmask, pc = c.grid if c.grid is not None else _NO_GRID
            for keep in ((False, True) if lean else (True,)):  # lean: again in full where rows need more
                state = np.zeros(3 + pl.between.shape[0], np.int64)  # a pass's own (bound below): a helper's call
                ua = (u, a) if keep else (_EMPTY_W, _EMPTY_W)                   # that starts late finds it spent

                def run(state: np.ndarray = state, ua: tuple = ua) -> None:
                    _compose.compose_parts(state, pl.kind, pl.bounds, pl.inner, pl.dense, pl.indptr, pl.indices,
                                           pl.data, pl.ptrs, pl.row0, pl.start, pl.length, w, ua[1], pl.s, pl.es, shift,
                                           eshift, m.temperature, mask, c.runs, ua[0], z, V, in_z, c.reach, offsets,
                                           gmask, pl.pc if pl.pc.size else pc, sc.rows, pl.between, pl.by_part, pl.need, pl.local,
                                           state[3:], out, bout, summary)

                side_by_side(run, k, meanwhile=meanwhile, settled=lambda: _compose.settle(state, SPINS))
                meanwhile = None
                redo, odd, left, low, high = summary.tolist()
                if keep or not (redo or odd or (in_z and left)):
                    break
            redo, odd = int(redo), int(odd)
            if not keep:
                u = a = None
            if redo or odd:
                self._finished(w, shift, u, a, z, V, redo, odd)
            if logb is None:
                return u, a, z, V, None
            if redo or odd:  # rows filled in after the pass: their check again, whole
                return u, a, z, V, _compose.residual(c, logb() if callable(logb) else logb, shift, u, a, valued,
                                                     ROUNDING, sc)
            if not left:  # every valued row within NEAR_ONE: conclude's result without its passes
                return u, a, z, V, _within(low, high)
            done = [(int(i0), int(n), lo_r, hi_r) for (i0, _), (_, _, n, lo_r, hi_r) in
                    zip(pl.inner.tolist(), out.tolist())]
            done += [(int(b0), int(n), lo_r, hi_r) for (b0, _), (n, lo_r, hi_r) in zip(pl.between.tolist(),
                                                                                   bout.tolist())]
            return u, a, z, V, _compose.conclude(c, logb, shift, u, ROUNDING, sc, done, False)
        if meanwhile is not None:
            meanwhile()

        def part(p: _compose.Part) -> tuple:  # the blend and its logarithm, rows [lo, hi); their check inside
            if isinstance(c.Zr, np.ndarray):
                _compose.blend_dense(c.Zr, w, a, p.lo, p.hi)
            elif p.by_task is not None:
                _compose.blend_runs(*p.by_task, w, a, p.lo, p.hi)
            else:
                _compose.blend_sparse(c.Zr.indptr, c.Zr.indices, c.Zr.data, w, a, p.lo, p.hi)
            out = _compose.finish(a, c.s, c.es, shift, eshift, m.temperature, mask, p.runs, u, z, V, p.lo, p.hi)
            return out + (_compose.check_rows(c, sc, valued, p.inner)[0],)

        done = each(part, c.parts) if logb is not None else []
        redo, odd = sum(d[0] for d in done), sum(d[1] for d in done)
        self._finished(w, shift, u, a, z, V, redo, odd)
        if logb is None:  # no rows (no parts)
            return u, a, z, V, None
        if redo or odd:  # rows filled in after the pass: their check again, whole
            checked = _compose.residual(c, logb() if callable(logb) else logb, shift, u, a, valued, ROUNDING, sc)
        else:
            rest = _compose.check_rows(c, sc, valued, c.between)
            checked = _compose.conclude(c, logb, shift, u, ROUNDING, sc, [d[2] for d in done] + rest)
        return u, a, z, V, checked

    def _plan(self) -> _compose.Plan:
        """The composer's parts as flat arrays (:func:`lmdp._compose.plan`), made once per composer."""
        c = self._comp()
        held = self.__dict__.get("_plan_of")
        if held is None or held[0] is not c:
            held = (c, _compose.plan(c))
            self._plan_of = held
        return held[1]

    def _finished(self, w: np.ndarray, shift: float, u: np.ndarray, a: np.ndarray, z: np.ndarray, V: np.ndarray,
                  redo: int, odd: int) -> None:
        """The rows :func:`lmdp._compose.finish` left (its counts ``redo`` and ``odd``), filled in."""
        m = self.model
        if redo:  # zero weight on every column that matters, signed weights that cancel, subnormals
            idx = np.flatnonzero(np.isnan(u))
            u[idx] = self._exact_rows(idx, w) + shift
            self._fill(idx, u, a, z, V, shift)
        if odd:  # z out of the product's safe range, or V overflowing: from u itself
            k = m.N
            idx = np.flatnonzero(np.isfinite(u) & ~((z[k] > 1e-300) & (z[k] < 1e300) & np.isfinite(V[k])))
            self._fill(idx, u, a, z, V, shift)
        if (redo or odd) and np.any(np.isfinite(u) & ~np.isfinite(V[m.N])):
            _overflow(m)

    def _fill(self, idx: np.ndarray, u: np.ndarray, a: np.ndarray, z: np.ndarray, V: np.ndarray, shift: float) -> None:
        """``a``, ``z`` and ``V`` of the rows ``idx`` from their ``u``."""
        k = self.model.N[idx]
        with np.errstate(under="ignore", over="ignore", invalid="ignore"):
            a[idx] = np.exp(u[idx] - self._comp().s[idx] - shift)
            z[k] = np.exp(u[idx])
            V[k] = u[idx] * self.model.temperature

    def _blend_log(self, w: np.ndarray) -> np.ndarray:
        """``log(Z_N w)`` row by row: one product with the row-scaled basis (sparse for a truncated one), exact fallback.

        ``Z_N = exp(r) * Zr`` with ``r`` the row maxima of ``log Z_N``, so ``Zr`` lies in
        ``[0, 1]`` with a 1 in every row and ``log(Z_N w) = r + log(Zr w)``. Rows where that
        product is not safely positive (zero weight on every column that matters, signed weights
        that cancel, or a subnormal result) are recomputed by an exact signed log-sum-exp.
        """
        B = self._require()
        if not B.on_cluster:
            return self._compose(w, 0.0, None)[0].copy()
        from ._presolve.dask import compute

        import dask.array as da

        L = B.log_Z_N
        if self._scaled is None:  # row maxima come back; the scaled basis stays on the cluster
            r = compute(L.max(axis=1))
            safe = np.where(np.isfinite(r), r, 0.0)
            self._scaled = (safe, da.exp(L - safe[:, None]).persist())
        safe, Zr = self._scaled
        acc = compute(Zr @ w)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = safe + np.log(acc)
        redo = ~(acc > _compose.TINY)  # also where the product lost precision in subnormal numbers
        if redo.any():
            idx = np.flatnonzero(redo)
            out[redo] = _signed_logsumexp(compute(L[idx]), w)
        return out

    def _scratch(self) -> _compose.Scratch:
        """This thread's temporaries of a composition (:class:`lmdp._compose.Scratch`)."""
        local = self._local
        c = self._comp()
        held = getattr(local, "held", None)
        if held is None or held[0] is not c:  # checked for a composer once, not at every call
            held = local.held = (c, _compose.scratch_for(c, getattr(local, "scratch", None)))
            local.scratch = held[1]
        return held[1]

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        del state["_local"]  # per-thread temporaries: not state
        state.pop("_plan_of", None)  # the composer's parts as flat arrays: made again on first use
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._local = threading.local()
        c = self.__dict__.get("_composer")
        if c is not None and getattr(c, "between", None) is None:  # pickled by an older version: built again
            # (one pickled before ``fused_parts`` reads its default, 0: the parts as they are)
            self._composer = None
        if self.__dict__.get("_brow") is not None and len(self._brow) != 4:
            self._brow = None

    def _valued(self, task: LMDP, r: np.ndarray) -> np.ndarray:
        """The states with a finite value in ``task`` (``solve``'s: a path to a rewarding terminal).

        It depends only on which terminal rewards are finite: kept for the last few patterns.
        """
        key = np.isfinite(r).tobytes()
        mask = self._valued_masks.get(key)
        if mask is None:
            mask = np.zeros(task.N.size, dtype=bool)
            mask[task.valued_order] = True
            mask.setflags(write=False)
            with _CACHE_LOCK:  # solve_task may run in several threads
                if len(self._valued_masks) >= 8:
                    self._valued_masks.pop(next(iter(self._valued_masks)))
                self._valued_masks[key] = mask
        return mask

    def _check(self, r_T: np.ndarray, u: np.ndarray, a: np.ndarray, shift: float, valued: np.ndarray):
        """``(residual, beyond, lost)`` of the blend ``u`` of the task ``r_T`` (:func:`lmdp._compose.residual`)."""
        return _compose.residual(self._comp(), self._logb(r_T), shift, u, a, valued, ROUNDING, self._scratch())

    def _logb(self, r_T: np.ndarray) -> np.ndarray:
        """The check's ``log b`` of the task ``r_T``: this thread's array, ``-inf`` but at the rows
        with terminal edges."""
        logb = self._scratch().extra(self.model.n_states).logb
        rows, edges, at, by_row = self._terminal_rows()
        if rows.size:  # one task: its terms as one array, the edges by row (one compiled pass)
            values = edges.logc + (r_T / self.model.temperature)[edges.cols]
            if by_row:
                out = np.empty(rows.size)
                sorted_segment_logsumexp(values, at, out)
                logb[rows] = out
            else:
                logb[rows] = segment_logsumexp(values, at, rows.size)
        return logb

    @property
    def log_Z_N(self) -> np.ndarray:
        """``log Z_N``, shape (|N|, K): element-wise accurate where ``Z_N`` itself underflows.

        A truncated basis is stored by its entries (:attr:`log_Z_N_entries`); this builds the
        dense array from them (``-inf`` elsewhere). A basis kept on a Dask cluster is a
        :class:`dask.array.Array`.
        """
        L = self._require().log_Z_N
        return L.toarray() if isinstance(L, SparseLogBasis) else L

    @property
    def log_Z_N_entries(self) -> SparseLogBasis | None:
        """The entries of a truncated basis (:class:`lmdp.basis.SparseLogBasis`), or None for a dense one."""
        L = self._require().log_Z_N
        return L if isinstance(L, SparseLogBasis) else None

    @property
    def Z_N(self) -> np.ndarray:
        """The desirability matrix ``Z_N = [z_N^1, ..., z_N^K]`` (may underflow; see ``log_Z_N``)."""
        with np.errstate(under="ignore"):
            return np.exp(self.log_Z_N)

    def truncated(self, rtol: float = 1e-12) -> sp.csc_matrix:
        """``Z_N`` as a sparse matrix without the entries below ``rtol`` times their column's largest.

        For large domains most of a basis column is negligible next to its peak (z decays
        exponentially with the distance to the task's terminal): this keeps memory near the
        support that matters. Returns a CSC matrix (columns = tasks).
        """
        E = self.log_Z_N_entries
        if E is not None:  # straight from the entries
            rows = E.rows()
            peak = np.full(E.shape[1], -np.inf)
            np.maximum.at(peak, E.indices, E.data)
            keep = E.data >= peak[E.indices] + np.log(rtol)
            with np.errstate(under="ignore"):
                data = np.exp(E.data[keep])
            return sp.csc_matrix((data, (rows[keep], E.indices[keep])), shape=E.shape)
        L = np.asarray(self.log_Z_N)  # a basis on a cluster comes back here
        peak = np.max(L, axis=0, initial=-np.inf)
        keep = L >= peak + np.log(rtol)
        rows, cols = np.nonzero(keep)
        with np.errstate(under="ignore"):
            data = np.exp(L[rows, cols])
        return sp.csc_matrix((data, (rows, cols)), shape=L.shape)

    # ------------------------------------------------------------------ new tasks
    def blend(self, q_T: ArrayLike, method: str = "pinv") -> tuple[np.ndarray, float]:
        """Weights ``w`` with ``Q_T w ~ q_T`` (4.1.1, 4.1.2) and the residual ``||Q_T w - q_T||``.

        Parameters
        ----------
        q_T : array_like, shape (n_terminal,)
            Exponentiated terminal rewards of the new task (non-negative).
        method : {"pinv", "nnls"}
            ``pinv``: Moore-Penrose least squares ``w = Q_T^+ q_T`` (the essay's choice);
            ``nnls``: non-negative least squares, so that ``Q_T w >= 0`` holds (the constraint
            of 4.1.2) and every blended ``z`` stays non-negative.

        Returns
        -------
        w : ndarray, shape (K,)
        residual : float

        Warns
        -----
        BlendWarning
            When ``q_T`` lies outside the span of the basis (relative residual above 1e-9).
        """
        q = np.asarray(q_T, dtype=np.float64)
        if q.shape != (self.Q_T.shape[0],):
            raise ValueError(f"q_T must have shape ({self.Q_T.shape[0]},), got {q.shape}")
        if not np.all(np.isfinite(q)) or np.any(q < 0):
            raise ValueError("q_T must be finite and non-negative (it is exp(r_T))")
        _check_blend_method(method)
        if self._tasks is None:  # Q_T = I: both methods give w = q_T exactly
            return q.copy(), 0.0
        w = np.linalg.lstsq(self.Q_T, q, rcond=None)[0] if method == "pinv" else sopt.nnls(self.Q_T, q)[0]
        residual = float(np.linalg.norm(self.Q_T @ w - q))
        if residual > SPAN_TOL * max(float(np.linalg.norm(q)), 1e-300):
            warnings.warn(
                f"q_T lies outside the span of the {self.n_tasks} basis tasks: residual {residual:.3g} "
                f"(relative {residual / max(float(np.linalg.norm(q)), 1e-300):.3g}); the solution is approximate",
                BlendWarning,
                stacklevel=2,
            )
        return w, residual

    def solve_task(self, r_T: ArrayLike, *, method: str = "pinv", check: bool = True) -> Solution:
        """Solve the task with terminal rewards ``r_T`` by blending the basis: ``z_N = Z_N w``.

        Parameters
        ----------
        r_T : array_like, shape (n_terminal,)
            Terminal rewards (``-inf`` allowed); ``q_T = exp(r_T / temperature)``.
        method : {"pinv", "nnls"}
            How to compute the blend (see :meth:`blend`).
        check : bool
            Compute the element-wise residual of the blended solution against the task's
            Bellman equation (default): the residual and ``converged`` that :func:`lmdp.solve`
            reports (equal to them up to the rounding of ``log z``), computed in the basis's row
            scaling by one compiled sparse product over ``P``'s entries (:mod:`lmdp._compose`).
            Without it, ``residual`` is NaN and ``converged`` only says that the presolve
            converged: the blend itself is then one read of the basis.
            With a truncated basis (an :class:`lmdp.Truncated` strategy) a residual above 1e-6
            means the truncation matters for this task: it is then solved flat (with a
            :class:`BlendWarning`), and the result is that flat :func:`lmdp.solve`'s, its
            ``method`` included.

        Returns
        -------
        Solution
            With ``method="multitask"``; its ``policy`` is (3.1.13) for the blended ``z``.

        See Also
        --------
        solve_tasks : many tasks at once, by blocks (a matrix-matrix product per block).
        """
        t0 = time.perf_counter()
        B = self._require()
        got = None
        if self._tasks is None and (self._composer is not None or not B.on_cluster):  # a composer: a local basis
            got = self._solve_identity(r_T, method, check, t0)
        sol, task, missed = self._solve_general(r_T, method, check, t0) if got is None else got
        if missed and B.truncated:  # a relative residual above ACCEPT_RESIDUAL
            warnings.warn(
                f"the truncated basis ({B.description}) misses this task (blend residual {sol.residual:.3g}): "
                "it puts little weight near some states; solving it flat instead",
                BlendWarning,
                stacklevel=2,
            )
            return solve(task)
        return sol

    def _solve_general(self, r_T: ArrayLike, method: str, check: bool, t0: float) -> tuple[Solution, LMDP, bool]:
        """:meth:`solve_task`'s ``(solution, task, missed)``: any basis (custom tasks, on a cluster,
        weights that underflow); ``missed``: the check found the blend off (above ``ACCEPT_RESIDUAL``)."""
        B = self._basis
        m = self.model
        r = self._check_rewards(r_T)
        task = m.with_terminal_rewards(r)
        # scale q_T by its largest entry so that huge or tiny rewards stay representable
        with np.errstate(over="ignore"):
            u_T = r / m.temperature
        shift = float(np.max(u_T))
        if shift == np.inf:  # a finite reward over the temperature beyond the double range
            _overflow(m)
        with np.errstate(under="ignore"):
            q = np.exp(u_T - shift)
        _check_blend_method(method)
        logged = self.identity and float(np.min(u_T - shift)) < -700.0 and bool(np.any(np.isfinite(u_T) & (q == 0.0)))
        w = None if logged else (q if self.identity else self.blend(q, method=method)[0])  # Q_T = I: w = q_T
        if B.on_cluster:  # the generic path: the blend comes back, the check is solve()'s own
            u_N = self._log_blend_identity(u_T) if logged else self._blend_log(w) + shift
            sol = Solution.from_log_z(task, u_N, converged=True, n_iter=0, method="multitask", seconds=0.0,
                                      check=check)
            missed = check and not sol.converged
            sol = replace(sol, converged=sol.converged and B.converged, seconds=time.perf_counter() - t0)
        else:
            valued = self._valued(task, r) if check else None
            if logged:  # some weights underflow next to the largest: blend in log form, exactly (w = q_T)
                u, z, V = self._log_blend_identity(u_T), np.empty(m.n_states), np.empty(m.n_states)
                if check:
                    u[~valued] = -np.inf
                a = np.empty_like(u)
                self._fill(np.arange(u.size), u, a, z, V, shift)
                if np.any(np.isfinite(u) & ~np.isfinite(V[m.N])):
                    _overflow(m)
                checked = self._check(r, u, a, shift, valued) if check else None
            else:
                z_T = None
                if check:
                    with np.errstate(under="ignore", over="ignore"):
                        z_T = np.exp(r / m.temperature)  # as _solution writes it
                logb = (lambda: self._logb(r)) if check else None  # read only for rows the check leaves
                u, a, z, V, checked = self._composed(w, shift, valued, logb, z_T, lean=True)
            missed = check and not checked[1] <= ACCEPT_RESIDUAL
            sol = _solution(task, r, z, V, checked, B.converged, t0)
        return sol, task, missed

    def _solve_identity(self, r_T: ArrayLike, method: str, check: bool,
                        t0: float) -> tuple[Solution, LMDP, bool] | None:
        """:meth:`_solve_general` for a local basis of one task per terminal state (``w = q_T``), with the
        fewest steps outside compiled code: the rewards checked, the weights and the Solution's
        terminal entries made in one pass (:func:`lmdp._compose.terminal_weights`), the task's
        model made once the helper threads have their calls; the same result as the general path. None where
        a weight underflows (the general path blends those in log form)."""
        m = self.model
        r = np.array(r_T, dtype=np.float64)  # a copy: the caller's array may change afterwards
        if r.shape != (m.T.size,):
            raise ValueError(f"r_T must have shape ({m.T.size},), got {r.shape}")
        z, V = np.empty(m.n_states), np.empty(m.n_states)
        # the weights in this thread's scratch once a composer is made (not made for rewards refused)
        w = self._scratch().weights(m.T.size) if self._composer is not None else np.empty(m.T.size)
        status, shift, finite, logged = _compose.terminal_weights(r, m.temperature, m.T, z, V, w)
        if status:
            _refuse_rewards(status, m)
        _check_blend_method(method)
        if logged:
            return None
        made: list[LMDP] = []
        valued = None
        if check:
            valued = self._valued_masks.get(b"\x01" * m.T.size) if finite else None
            if valued is None:  # a pattern of finite rewards not seen lately: its states by the task's model
                made.append(m._with_checked_terminal_rewards(r))
                valued = self._valued(made[0], r)
        logb = (lambda: self._logb(r)) if check else None  # read only for rows the check leaves
        meanwhile = None if made else lambda: made.append(m._with_checked_terminal_rewards(r))
        u, a, z, V, checked = self._composed(w, shift, valued, logb, zV=(z, V), lean=True, meanwhile=meanwhile)
        sol = _solution(made[0], r, z, V, checked, self._basis.converged, t0, terminal=False)
        return sol, made[0], check and not checked[1] <= ACCEPT_RESIDUAL

    def solve_tasks(self, R_T: ArrayLike, *, method: str = "pinv", check: bool = True,
                    states: ArrayLike | None = None, chunk: int | None = None,
                    out: np.ndarray | None = None) -> TaskBatch:
        """Solve many tasks at once: :meth:`solve_task` for every row of ``R_T``, by blocks of tasks.

        A block of ``chunk`` tasks is one matrix-matrix product with the basis, ``W^T Zr^T``
        (weights ``W`` of every task of the block; a row per task): the basis is read once per
        block, not once per task. The product is written into the result's own rows (each task's
        first ``|N|`` entries) and each task is then finished in place, the tasks side by side on
        the machine's cores: its logarithm and values, then its residual check, by the kernels
        of :meth:`solve_task`. No working memory beyond a few ``|N|`` arrays per thread (with
        ``states=``, one ``(chunk, |N|)`` buffer for the products).

        Parameters
        ----------
        R_T : array_like, shape (B, n_terminal)
            Terminal rewards, one task per row (``-inf`` allowed), as :meth:`solve_task` takes
            them.
        method : {"pinv", "nnls"}
            How to compute the blends (see :meth:`blend`).
        check : bool
            Compute every task's residual (default), as :meth:`solve_task` does; a truncated
            basis's tasks that miss it are solved flat (one :class:`BlendWarning` for them all).
        states : array_like of int, optional
            Keep the values at these states only: the result is ``(B, len(states))`` instead of
            ``(B, n_states)`` (the check still covers every state).
        chunk : int, optional
            Tasks per block (default: all of them where the result's rows hold the products, else
            256, fewer where a block's product would exceed 128 MiB; at least 1).
        out : ndarray, optional
            A C-contiguous float64 array of the result's shape to write the values into (it
            becomes the batch's ``V``, left writeable): batches of a stream can reuse one buffer
            instead of allocating (and first touching) a new one each time.

        Returns
        -------
        TaskBatch
            The values, residuals and verdicts, one row per task; ``batch[i]`` is task ``i``'s
            :class:`lmdp.Solution`, equal to ``solve_task(R_T[i])``'s.

        Warns
        -----
        BlendWarning
            Once, for the tasks outside the span of the basis, and once for the tasks a truncated
            basis missed.

        Notes
        -----
        Without ``out``, the memory of a dropped result of 16 MiB or more is kept for
        :data:`RESULT_DECAY_S` seconds (5; at most two results) and the next result of the same
        shape takes it (:mod:`lmdp._buffers`): on a virtual machine that reports free memory to
        its host, new memory costs more to first touch than the batch's products (0.4-0.8 s for
        762 MiB on the benchmarks' VM). ``lmdp.multitask.RESULT_DECAY_S = 0`` keeps none of the
        results made from then on; :func:`release_kept_results` gives back what is kept now.
        """
        t0 = time.perf_counter()
        B = self._require()
        m = self.model
        R = np.array(R_T, dtype=np.float64)
        if R.ndim != 2 or R.shape[1] != m.T.size:
            raise ValueError(f"R_T must have shape (B, {m.T.size}) (one task per row), got {R.shape}")
        if np.any(np.isnan(R)) or np.any(R == np.inf):
            raise ValueError("R_T must not hold NaN or +inf")
        if R.shape[0] and not np.all(np.any(R > -np.inf, axis=1)):
            raise ValueError(f"tasks {np.flatnonzero(~np.any(R > -np.inf, axis=1))[:5].tolist()} reward no "
                             "terminal state (all -inf): every value would be -inf")
        _check_blend_method(method)
        if chunk is not None:
            chunk = check_count("chunk", chunk, 1)
        cols = None if states is None else self._state_columns(states)
        R.setflags(write=False)
        n_tasks = R.shape[0]
        shape = (n_tasks, m.n_states if cols is None else cols[0].size)
        if out is None:
            V = _buffers.take(shape, RESULT_DECAY_S)
        elif not (isinstance(out, np.ndarray) and out.shape == shape and out.dtype == np.float64
                  and out.flags.c_contiguous and out.flags.writeable):
            raise ValueError(f"out must be a writeable C-contiguous float64 array of shape {shape}")
        else:
            V = out
        residual = np.full(n_tasks, np.nan)
        converged = np.ones(n_tasks, dtype=bool)
        underflow = np.zeros(n_tasks, dtype=np.int64)
        methods = ["multitask"] * n_tasks
        U_T = R / m.temperature
        shifts = np.max(U_T, axis=1, initial=-np.inf)
        with np.errstate(under="ignore", invalid="ignore"):
            Q = np.exp(U_T - shifts[:, None])
        one_by_one = np.isfinite(U_T) & (Q == 0.0)  # weights that underflow: the exact log-form blend
        one_by_one = np.any(one_by_one, axis=1) if self.identity else np.zeros(n_tasks, dtype=bool)
        if B.on_cluster:
            one_by_one[:] = True
        for i in np.flatnonzero(one_by_one):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", BlendWarning)  # said once below
                sol = self.solve_task(R[i], method=method, check=check)
            V[i] = sol.V if cols is None else sol.V[cols[0]]
            residual[i], converged[i], underflow[i], methods[i] = sol.residual, sol.converged, sol.underflow, sol.method
        rest = np.flatnonzero(~one_by_one)
        W = self._weights(Q[rest].T, method) if rest.size else np.zeros((self.n_tasks, 0))
        missed: list[int] = []
        patterns, group = np.unique(np.isfinite(R[rest]), axis=0, return_inverse=True)
        buffered = chunk or max(1, min(CHUNK, (CHUNK_BYTES // 8) // max(m.N.size, 1)))
        work: list = []  # a (chunk, |N|) product buffer where the result's rows cannot hold it, made once
        for g in range(patterns.shape[0]):
            members = np.flatnonzero(group.ravel() == g)
            valued = self._valued(m.with_terminal_rewards(R[rest[members[0]]]), R[rest[members[0]]]) if check else None
            span = rest[members]
            # the products straight into the result's rows: one block (no memory beyond the result, and
            # the threads of the product's library, which keep spinning a while after it, slow one
            # block's finishing passes only)
            size = chunk or (members.size if cols is None and span[-1] - span[0] + 1 == span.size else buffered)
            for lo in range(0, members.size, size):
                sel = members[lo:lo + size]
                idx = rest[sel]
                contiguous = idx[-1] - idx[0] + 1 == idx.size
                dest = V[idx[0]:idx[-1] + 1] if contiguous else np.empty((idx.size, V.shape[1]))
                res = self._solve_block(W[:, sel], shifts[idx], R[idx], valued, dest, cols, work)
                if not contiguous:
                    V[idx] = dest
                if res is not None:
                    residual[idx], beyond, underflow[idx] = res
                    converged[idx] = beyond <= ACCEPT_RESIDUAL
        if check and B.truncated and not np.all(converged):
            missed = np.flatnonzero(~converged).tolist()
            warnings.warn(f"the truncated basis ({B.description}) misses {len(missed)} of the {n_tasks} tasks "
                          f"(first: {missed[:5]}): solving them flat instead", BlendWarning, stacklevel=2)
            for i in missed:
                sol = solve(m.with_terminal_rewards(R[i]))
                V[i] = sol.V if cols is None else sol.V[cols[0]]
                residual[i], converged[i], underflow[i], methods[i] = sol.residual, sol.converged, sol.underflow, \
                    sol.method
        if not B.converged:
            converged[[mt == "multitask" for mt in methods]] = False
        for a in (residual, converged, underflow) if out is not None else (V, residual, converged, underflow):
            a.setflags(write=False)
        return TaskBatch(m, R, V, None if cols is None else cols[0], residual, converged, underflow, tuple(methods),
                         time.perf_counter() - t0)

    def _weights(self, Q: np.ndarray, method: str) -> np.ndarray:
        """Blend weights of many tasks (a column each, ``Q`` the exponentiated terminal rewards):
        :meth:`blend` column by column, with one :class:`BlendWarning` for those outside the span."""
        if self._tasks is None:
            return np.ascontiguousarray(Q)
        if method == "pinv":
            W = np.linalg.lstsq(self.Q_T, Q, rcond=None)[0]
        else:
            W = np.stack([sopt.nnls(self.Q_T, q)[0] for q in Q.T], axis=1) if Q.shape[1] else np.zeros((self.n_tasks, 0))
        gap = np.linalg.norm(self.Q_T @ W - Q, axis=0)
        out = gap > SPAN_TOL * np.maximum(np.linalg.norm(Q, axis=0), 1e-300)
        if out.any():
            warnings.warn(f"{int(out.sum())} of the {Q.shape[1]} tasks lie outside the span of the {self.n_tasks} "
                          f"basis tasks (largest residual {float(gap.max()):.3g}): their solutions are approximate",
                          BlendWarning, stacklevel=3)
        return np.ascontiguousarray(W)

    def _state_columns(self, states: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(states, rows, terminals)`` for ``solve_tasks(states=...)``: state ``states[k]`` is row
        ``rows[k]`` of N, or terminal ``terminals[k]`` (-1 for the other)."""
        m = self.model
        st = np.asarray(states)
        if st.ndim != 1 or not np.issubdtype(st.dtype, np.integer) or np.any((st < 0) | (st >= m.n_states)):
            raise ValueError(f"states must be a 1-d array of state indices in 0..{m.n_states - 1}")
        st = st.astype(np.int64)
        st.setflags(write=False)
        return st, inverse_index(m.N, m.n_states)[st], inverse_index(m.T, m.n_states)[st]

    def _solve_block(self, W: np.ndarray, shifts: np.ndarray, R: np.ndarray, valued: np.ndarray | None,
                     out: np.ndarray, cols, work: list) -> tuple | None:
        """One block of :meth:`solve_tasks`: the values of the tasks ``R`` (one per row) into ``out``
        (their rows of the result); their ``(residual, beyond, lost)``, or None without the check.

        The block's product is transposed, ``W^T Zr^T`` (a row per task, each contiguous), and
        written into ``out``'s own rows where they hold it (every state kept: the first ``|N|``
        entries of each row), else into ``work``'s buffer. Then each task is finished on its own,
        the tasks side by side on the machine's cores: its row copied into the thread's scratch
        (:meth:`_scratch`), the logarithm and the values written into its row of ``out``
        (:func:`lmdp._compose.finish`, as :meth:`solve_task`), and its residual check while the
        row is still in the core's cache: on a grid's uniform dynamics in ``z`` itself, in the same
        pass (:func:`lmdp._compose.finish_check`, ``z`` in the thread's scratch), as
        :meth:`solve_task` checks; else, or where a row needs the exact path, by the scaled sums
        (:func:`lmdp._compose.residual`).
        """
        c = self._comp()
        m = self.model
        n, width = m.N.size, W.shape[1]
        direct = cols is None and out.shape[1] >= n
        if direct:
            prod = out[:, :n]
        else:
            if not work or work[0].shape[0] < width:
                work[:] = [np.empty((width, n))]
            prod = work[0][:width]
        if isinstance(c.Zr, np.ndarray):
            np.matmul(W.T, c.Zr.T, out=prod)  # one read of the basis for the block
        else:
            prod[:] = (c.Zr @ W).T
        tau = m.temperature
        mask = c.every if valued is None else valued
        in_z = False
        if valued is not None:
            rows = self._terminal_rows()[0]
            logB = self._terminal_logb(R)
            in_z = c.grid is not None  # the check in z itself, as solve_task's (its z over every state)
            if in_z:
                with np.errstate(over="ignore", under="ignore"):
                    Z_T = np.exp(R / tau)  # as _solution writes a task's z_T
                whole = np.array([[0, n]], dtype=np.int64)
        with np.errstate(over="ignore", under="ignore"):
            eshifts = np.exp(shifts)
        one = (_compose.whole(c),)  # a task's check in one pass, by its thread: the tasks are side by side already

        def task(b: int) -> tuple | None:
            sc = self._scratch()
            a, u = sc.a, sc.u
            a[:] = prod[b]
            extra = sc.extra(m.n_states)
            row = out[b] if direct else extra.row
            shift = float(shifts[b])
            checked = None
            if valued is not None and in_z:  # z, V and the check in one pass (z not kept: the thread's scratch)
                extra.z[m.T] = Z_T[b]
                redo, odd, left, low, high = _compose.finish_check(
                    a, c.s, c.es, shift, eshifts[b], tau, mask, c.runs, _EMPTY_W, extra.z, row, 0, n, whole,
                    c.reach, *c.grid, sc.rows)
                if not (redo or odd or left):  # every valued row within NEAR_ONE (the usual case)
                    checked = _within(low, high)
                elif not (redo or odd):  # rows left: u and a too, then those rows (as solve_task's)
                    _compose.finish(a, c.s, c.es, shift, eshifts[b], tau, mask, c.runs, u, extra.z, row, 0, n)
                    extra.logb[rows] = logB[:, b]
                    checked = _compose.conclude(c, extra.logb, shift, u, ROUNDING, sc, [(0, int(left), low, high)],
                                                False)
            if checked is None:
                redo, over = _compose.finish(a, c.s, c.es, shift, eshifts[b], tau, mask, c.runs, u, _compose.NO_Z,
                                             row, 0, n)
                if over:
                    _overflow(m)
                self._finished(W[:, b], shift, u, a, extra.z, row, redo, 0)  # z is not kept
            row[m.T] = R[b]
            if not direct:
                out[b] = row if cols is None else row[cols[0]]
            if valued is None:
                return None
            if checked is None:
                extra.logb[rows] = logB[:, b]
                checked = _compose.residual(c, extra.logb, shift, u, a, valued, ROUNDING, sc, one)
            return checked

        done = each(task, range(width))
        if valued is None:
            return None
        return tuple(np.array([d[k] for d in done]) for k in range(3))

    def _terminal_logb(self, R: np.ndarray) -> np.ndarray:
        """``log b_i = log sum_j q_i Lambda_ij exp(r_j / tau)`` over the terminal edges, at the rows
        of :meth:`_terminal_rows` (a row each) for the tasks ``R`` (a column each): what the check
        needs of the task's right-hand side, not the whole ``log_rhs``."""
        rows, edges, at, _ = self._terminal_rows()
        return segment_logsumexp(edges.logc[:, None] + (R / self.model.temperature)[:, edges.cols].T, at, rows.size)

    def _terminal_rows(self):
        """``(rows, edges, at, by_row)``: the rows of N with terminal edges (sorted), the model's
        terminal edges, each edge's row's position in ``rows`` and whether the edges are by row."""
        if self._brow is None:
            e = self.model.terminal_edges
            rows = np.unique(e.rows)
            at = np.searchsorted(rows, e.rows)
            self._brow = (rows, e, at, bool(np.all(at[1:] >= at[:-1])))
        return self._brow

    def _check_rewards(self, r_T: ArrayLike) -> np.ndarray:
        m = self.model
        r = np.asarray(r_T, dtype=np.float64)
        if r.shape != (m.T.size,):
            raise ValueError(f"r_T must have shape ({m.T.size},), got {r.shape}")
        top = r.max()  # NaN if any is (one pass, not three)
        if np.isnan(top) or top == np.inf:
            _refuse_rewards(1, m)
        if top == -np.inf:
            _refuse_rewards(2, m)
        return r

    def _log_blend_identity(self, u_T: np.ndarray) -> np.ndarray:
        """``log(Z_N exp(u_T))`` with the weights given by their logs (an identity basis), exactly."""
        E = self.log_Z_N_entries
        if E is None:
            return _log_weighted_logsumexp(np.asarray(self.log_Z_N), u_T)
        x = E.data + np.where(np.isfinite(u_T), u_T, -np.inf)[E.indices]
        mx = E.row_reduce(np.maximum, x, -np.inf)
        safe = np.where(np.isfinite(mx), mx, 0.0)
        with np.errstate(under="ignore", invalid="ignore"):
            acc = E.row_reduce(np.add, np.nan_to_num(np.exp(x - safe[E.rows()]), nan=0.0), 0.0)
        with np.errstate(divide="ignore"):
            return np.where(acc > 0, safe + np.log(np.where(acc > 0, acc, 1.0)), -np.inf)


def _within(low: float, high: float) -> tuple[float, float, int]:
    """The check's ``(residual, beyond, lost)`` from the extremes ``[low, high]`` of the valued rows'
    ratios ``z_i / g_i`` where the pass left no row (:func:`lmdp._compose.conclude`'s result then)."""
    return max(0.0, math.log(high) if high < math.inf else math.inf, -math.log(low) if low > 0 else math.inf), 0.0, 0


def _check_blend_method(method: str) -> None:
    if method not in ("pinv", "nnls"):
        raise ValueError(f"unknown blend method {method!r}; choose pinv or nnls")


def _refuse_rewards(status: int, model: LMDP) -> None:
    """The error of terminal rewards refused, by :func:`lmdp._compose.terminal_weights`'
    ``status``: 1 NaN or ``+inf``, 2 all ``-inf``, 3 ``r / temperature`` overflows."""
    if status == 1:
        raise ValueError("r_T must not be NaN or +inf")
    if status == 2:
        raise ValueError("r_T rewards no terminal state (all -inf): every value would be -inf")
    _overflow(model)


def _overflow(model: LMDP):
    raise ValueError(f"the value overflows the double range (temperature {model.temperature:g} times log z): "
                     "use a smaller temperature")


def _solution(task: LMDP, r_T: np.ndarray, z: np.ndarray, V: np.ndarray, checked, basis_converged: bool,
              t0: float, terminal: bool = True) -> Solution:
    """The Solution ``Solution.from_log_z`` makes of a blend, from its ``z`` and ``V`` at N (filled
    in here at T, the task's terminal rewards ``r_T``: ``V_T = r_T`` exactly; ``terminal=False``:
    they are already) and the check's ``(residual, beyond, lost)`` (or None); ``converged`` also
    says that the basis did, ``seconds`` count from ``t0``."""
    if terminal:
        T = task.T
        with np.errstate(under="ignore", over="ignore"):
            z[T] = np.exp(r_T / task.temperature)
        V[T] = r_T
    z.setflags(write=False)
    V.setflags(write=False)
    if checked is None:
        residual, converged, lost = float("nan"), True, 0
    else:
        residual, beyond, lost = checked
        converged = bool(beyond <= ACCEPT_RESIDUAL)
    return Solution(model=task, z=z, V=V, converged=converged and basis_converged, n_iter=0, residual=float(residual),
                    trace=_EMPTY, method="multitask", seconds=time.perf_counter() - t0, underflow=int(lost))


def _signed_logsumexp(L: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``log(sum_k w_k exp(L[:, k]))`` row by row, for weights of any sign (-inf where <= 0)."""
    nz = np.flatnonzero(w)
    L, w = L[:, nz], w[nz]
    with np.errstate(divide="ignore", invalid="ignore", under="ignore"):
        mx = np.max(L, axis=1, initial=-np.inf)
        safe = np.where(np.isfinite(mx), mx, 0.0)
        acc = np.exp(L - safe[:, None]) @ w  # every exponent <= 0: no overflow
        out = np.where(acc > 0, safe + np.log(np.where(acc > 0, acc, 1.0)), -np.inf)
    return out


def _log_weighted_logsumexp(L: np.ndarray, logw: np.ndarray) -> np.ndarray:
    """``log(sum_k exp(logw_k + L[:, k]))`` row by row, for weights given by their logs."""
    keep = np.isfinite(logw)
    X = L[:, keep] + logw[keep]
    with np.errstate(invalid="ignore", under="ignore"):
        mx = np.max(X, axis=1, initial=-np.inf)
        safe = np.where(np.isfinite(mx), mx, 0.0)
        acc = np.exp(X - safe[:, None]).sum(axis=1)
    return np.where(np.isfinite(mx), safe + np.log(np.where(acc > 0, acc, 1.0)), -np.inf)
