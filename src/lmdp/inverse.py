"""Inverse optimal control for LMDPs (Dvijotham & Todorov 2010, "OptV"): values from observed behaviour.

Beyond the essay, which solves LMDPs forwards (rewards to values to policy). Here the passive
dynamics ``P`` are known and the rewards are not; what is observed is transitions ``(s, s')``
of an agent acting optimally, ``pi(s'|s) = p(s'|s) exp(v(s')) / sum_k p(k|s) exp(v(k))`` (3.1.13,
``v = V / temperature``). The log-likelihood of the observations,

    l(v) = sum over observed (s, s') of [ v(s') - log sum_k p(k|s) exp(v(k)) ]  (+ sum log p(s'|s)),

is *concave* in ``v`` (linear minus log-sum-exp; Dvijotham & Todorov 2010, "OptV"): the
maximum-likelihood value is one convex problem, no forward solve inside. With ``c(s, s')`` the
number of times each pair was seen, ``a(k) = sum_s c(s, k)`` (arrivals) and ``n(s) = sum_k c(s, k)``
(departures), ``l(v) = a . v - n . log(P exp(v))``, so one evaluation costs ``O(nnz(P))`` whatever
the number of observations. Its gradient is ``a - Pi^T n`` (observed arrivals minus the arrivals
the current policy ``Pi`` predicts) and its Hessian ``-(diag(Pi^T n) - Pi^T diag(n) Pi)``, sparse
with the pattern of ``P^T P``.

What the data identify
----------------------
``l`` depends on ``v`` only through the differences ``v(k) - v(k')`` between successors of
the same observed source: ``v`` is identified up to an additive constant on each connected
part of that relation, and not at all on states that are never a possible successor of an
observed source. A possible successor that is never observed drives the unregularised
maximum to ``v = -inf``. So :func:`infer_rewards` maximises the penalised likelihood

    l(v) - (regularization / 2) sum_s sum_s' p(s'|s) (v(s) - v(s'))^2,

a Laplacian (smoothness) penalty over the passive graph, in nats squared: still concave, now
with a finite maximiser, unique up to one constant per (weakly) connected component of ``P``.
A state without data takes the value that makes the penalty stationary there: the average of
its neighbours' values weighted by the passive probabilities in both directions,
``v(s) = (sum_k p(k|s) v(k) + sum_k p(s|k) v(k)) / (1 + sum_k p(s|k))`` (harmonic interpolation;
never NaN). Where data exist the penalty is a bias of order ``regularization / n(s)`` against a
sampling error of order ``1 / sqrt(n(s))``; the default weight ``0.1`` counts for about a
tenth of one observation per edge, and was the best of 0.01, 0.1, 1, 3 and 10 in value error
and policy KL on the 100 x 100 grid of ``benchmarks/bench_inverse.py`` at 10^5 and 10^6
transitions (0.01 overfits the rarely visited states, 1 and more flatten ``V``).

The constant is then fixed by normalisation, ``max V = 0`` on each connected component of the
passive graph, and the rewards are those that make ``V`` optimal (the Bellman equation 3.1.12
solved for ``r``):

- ``form="first-exit"``: ``r(s) = V(s) - T log sum_k p(k|s) exp(V(k) / T)`` on the non-terminal
  states, which does *not* depend on the constant, and ``r(t) = V(t)`` on the terminal states,
  which does: terminal rewards are identified only up to one common constant (and only as far
  as the data reach them: a terminal state the agent avoids, such as a hole of reward
  ``-inf``, gets a finite, regularised reward, as low as the penalty allows). Shift ``V`` and
  the terminal rewards together by any constant to match a known terminal reward. The form
  needs a terminal state; states with no path to one have no first-exit value and get
  ``V = -inf`` and reward ``-inf`` (never entered; the policy keeps the passive dynamics there).
- ``form="average"`` (Todorov 2009; no terminal states): ``r = V - T log(P exp(V / T)) + c``,
  where ``c`` is the optimal average reward, which the data cannot identify (adding a
  constant to every reward changes no policy): it is ``average_reward`` (default 0), so that
  ``lmdp.solve_average_cost(P, rewards=r)`` gives back ``V`` and the average reward ``c``.

In both forms, the LMDP with the returned rewards has the returned ``V`` as its optimal value
(up to the solver's tolerance): its optimal policy is the maximum-likelihood policy.

The methods (``method=``): ``"newton"`` (default), an inexact Newton method with the sparse
Hessian and a backtracking (Armijo) line search. It starts from the Newton step taken as if the
policy were the observed frequencies (smoothed towards ``P`` by half an observation per
source): a weighted least-squares fit of the value to the empirical log-ratios
``log(c(s, s') / (n(s) p(s'|s)))``, solved to a relative residual of ``1e-2``. Every system
(the start's, each Newton step's, solved to the relative residual ``|g| / |g_start|``,
superlinear) is solved by conjugate gradients preconditioned with a two-level cycle, no
factorisation of the Hessian, the whole iteration one compiled loop: a Gauss-Seidel sweep
smooths, and a coarse correction on aggregates of strongly coupled states (the Hessian summed over
each aggregate, factorised by SuperLU) removes the smooth error of the potential ``v`` across the
graph that the sweeps leave (on the 100 x 100 grid of ``benchmarks/bench_inverse.py``: about 1400
aggregates of 9000 states, and 3 to 3.5 CG iterations per decade of residual against 24 to 27
with symmetric Gauss-Seidel alone). The cycle is kept for later steps while CG converges within
12 iterations with it, and a system on which CG stalls
is factorised and solved directly. ``"lbfgs"``, scipy's L-BFGS-B with the analytic gradient.

Stopping rule
-------------
With ``tol=None`` (default), Newton's method stops on the Newton decrement of its latest
direction ``d = H^-1 g``, ``lambda^2 = g . d`` (``g`` the gradient of the penalised
log-likelihood, ``H`` minus its Hessian: the observed Fisher information, plus the penalty):
once ``lambda^2 <= 1e-4 d_id``, ``d_id`` the number of identified states, that step is taken
and the iteration ends. ``lambda`` is the distance to the maximum in the metric of ``H``
(``lambda^2 / 2`` the objective still to gain), and the sampling error of the
maximum-likelihood ``v`` in that metric is about ``sqrt(d_id)`` (its square about a chi-square
with ``d_id`` degrees of freedom): the test bounds the optimisation error by 1% of the sampling
error before the last step, which (Newton's, quadratic) shrinks it further. The test is made
on a direction solved to a relative residual of at most ``0.1`` (CG's ``g . d`` approaches
``lambda^2`` from below): where the forcing term asks for a finer one, CG ends at ``0.1`` if
its iterate there passes the test. Measured against a tight solve (the visit-weighted RMS of
``v - v_tight`` over the sampling error of ``v_tight``): ``3e-5`` to ``2e-3`` on small grids
(``tests/test_inverse.py``), and on the 100 x 100 grid at 10^5 and 10^6 transitions ``4e-3``
and ``1.5e-3``, a largest ``|V - V_tight|`` of 0.07 and 0.02 nats (value errors against the
truth: 2.0 and 0.44 nats), the objective within ``3e-7 d_id`` and the policy KL to the truth
within ``2e-4`` (relative), in 5 Newton steps against the tight solve's 7. A number ``tol``
stops on the gradient instead, for a tight solve (``tol=1e-12``).

References
----------
.. [1] K. Dvijotham, E. Todorov, "Inverse optimal control with linearly-solvable MDPs",
   ICML 2010.
.. [2] E. Todorov, "Efficient computation of optimal actions", PNAS 106(28):11478-11483 (2009).
.. [3] B. D. Ziebart, A. Maas, J. A. Bagnell, A. K. Dey, "Maximum entropy inverse
   reinforcement learning", AAAI 2008 (the baseline of ``benchmarks/bench_inverse.py``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from numba import njit
from numpy.typing import ArrayLike

from ._validate import as_csr, check_count, check_mask, check_number, check_stochastic, check_tol, input_eps
from ._validate import first as _first
from .model import LMDP

__all__ = ["InverseResult", "ObservedCounts", "infer_rewards", "INVERSE_METHODS", "FORMS"]

INVERSE_METHODS = ("newton", "lbfgs")
FORMS = ("first-exit", "average")

#: Default weight of the Laplacian penalty (nats squared per unit of passive probability).
DEFAULT_REGULARIZATION = 0.1
#: The Newton system is shifted by this times its largest diagonal entry (the constant directions).
_SHIFT = 1e-12
_DEFAULT_MAX_ITER = {"newton": 200, "lbfgs": 20_000}
#: The default ``tol`` of ``method="lbfgs"`` (the largest gradient entry per observed transition).
_LBFGS_TOL = 1e-9
#: The statistical stopping rule of Newton's method (``tol=None``): the Newton decrement ``g' H^-1 g``
#: at most this times the number of identified states (module notes, "Stopping rule").
_DECREMENT = 1e-4


@dataclass(frozen=True)
class ObservedCounts:
    """What was observed: the transition counts behind an :class:`InverseResult`.

    Attributes
    ----------
    n_transitions : int
        Observed transitions ``(s, s')`` in all.
    n_pairs : int
        Distinct observed pairs.
    departures : ndarray of int, shape (n,)
        ``n(s)``: how often each state was observed as a source.
    arrivals : ndarray of int, shape (n,)
        ``a(s)``: how often each state was observed as a successor.
    n_sources : int
        States observed as a source at least once.
    n_identified : int
        States that are a possible successor (``p(s'|s) > 0``) of some observed source: the
        states that enter the likelihood. The others take the regularised value only.
    n_unobserved : int
        States never observed, neither as a source nor as a successor.
    """

    n_transitions: int
    n_pairs: int
    departures: np.ndarray = field(repr=False)
    arrivals: np.ndarray = field(repr=False)
    n_sources: int
    n_identified: int
    n_unobserved: int


@dataclass(frozen=True, eq=False)
class InverseResult:
    """The result of :func:`infer_rewards`: the maximum-likelihood value and the rewards it implies.

    Attributes
    ----------
    P : scipy.sparse.csr_matrix
        The passive dynamics.
    terminal : ndarray of bool, shape (n,)
        The terminal states (all False in the average form).
    temperature : float
        ``v = V / temperature``.
    form : str
        ``"first-exit"`` or ``"average"``.
    V : ndarray, shape (n,)
        The maximum-likelihood value (penalised, see the module notes), normalised to
        ``max V = 0`` on each weakly connected component of ``P``; ``-inf`` in the first-exit
        form on states with no path to a terminal state.
    rewards : ndarray, shape (n,)
        The rewards that make ``V`` optimal (module notes): ``V - T log(P exp(V / T))`` on the
        non-terminal states (plus ``average_reward`` in the average form), ``V`` on the
        terminal states.
    average_reward : float or None
        The optimal average reward of the returned rewards (average form), None otherwise.
    log_likelihood : float
        ``sum log pi(s'|s)`` over the observed transitions at ``V``, the ``log p(s'|s)`` terms
        included (the log-probability of the observed successors given the sources).
    penalty : float
        The Laplacian penalty at ``V`` (the objective maximised is ``log_likelihood - penalty``).
    regularization : float
        The penalty's weight.
    n_iter : int
        Newton steps, or L-BFGS iterations.
    converged : bool
        Whether the stopping rule held: the statistical rule (``tol=None``, module notes) or the
        largest gradient entry, per observed transition, at most ``tol``.
    method : str
        ``"newton"`` or ``"lbfgs"``.
    seconds : float
        Wall-clock time, counting included.
    gradient_norm : float
        The largest entry of the gradient of the penalised objective at ``V`` (units:
        transitions).
    trace : ndarray
        ``gradient_norm`` after each iteration.
    counts : ObservedCounts
        The observations, summarised.
    """

    P: sp.csr_matrix = field(repr=False)
    terminal: np.ndarray = field(repr=False)
    temperature: float
    form: str
    V: np.ndarray = field(repr=False)
    rewards: np.ndarray = field(repr=False)
    average_reward: float | None
    log_likelihood: float
    penalty: float
    regularization: float
    n_iter: int
    converged: bool
    method: str
    seconds: float
    gradient_norm: float
    trace: np.ndarray = field(repr=False)
    counts: ObservedCounts = field(repr=False)

    @property
    def log_z(self) -> np.ndarray:
        """``log z = V / temperature``, the quantity the likelihood identifies."""
        return self.V / self.temperature

    @property
    def n_states(self) -> int:
        """Number of states."""
        return self.P.shape[0]

    @cached_property
    def policy(self) -> sp.csr_matrix:
        """The maximum-likelihood policy ``pi(s'|s) = p(s'|s) z(s') / sum_k p(k|s) z(k)`` (3.1.13),
        CSR with ``P``'s sparsity pattern: the optimal policy of the returned rewards."""
        from ._kernels import log_policy_data

        P = self.P
        with np.errstate(divide="ignore"):
            logp = np.log(P.data)
        pi = log_policy_data(P.indptr, P.indices, logp, self.log_z, P.data, np.empty(P.nnz))  # passive where no value
        return sp.csr_matrix((pi, P.indices.copy(), P.indptr.copy()), shape=P.shape)

    def to_lmdp(self) -> LMDP:
        """The first-exit LMDP with the inferred rewards (solve it forwards with :func:`lmdp.solve`).

        Returns
        -------
        LMDP
            ``LMDP(P, rewards, terminal, temperature=temperature)``.

        Raises
        ------
        ValueError
            In the average form (use ``lmdp.solve_average_cost(result.P, rewards=result.rewards,
            temperature=result.temperature)``), or where :class:`~lmdp.LMDP` refuses the model.
        """
        if self.form != "first-exit":
            raise ValueError("an average-form result has no first-exit LMDP: use lmdp.solve_average_cost(result.P, "
                             "rewards=result.rewards, temperature=result.temperature)")
        return LMDP(self.P, self.rewards, self.terminal, temperature=self.temperature)

    def __repr__(self) -> str:
        return (f"InverseResult(form={self.form!r}, method={self.method!r}, n_transitions="
                f"{self.counts.n_transitions}, converged={self.converged}, n_iter={self.n_iter}, "
                f"gradient_norm={self.gradient_norm:.3g}, seconds={self.seconds:.4g})")


# ---------------------------------------------------------------------------- input
def _passive(P, terminal, temperature, form):
    """``(P, terminal mask, temperature)`` from an LMDP or a matrix, checked."""
    if form not in FORMS:
        raise ValueError(f"unknown form {form!r}; choose one of {', '.join(FORMS)}")
    if isinstance(P, LMDP):
        if terminal is not None:
            raise TypeError("infer_rewards(model): terminal= is the model's own; pass it only with a transition "
                            "matrix P")
        tau = P.temperature if temperature is None else LMDP._check_temperature(temperature)
        term = P.terminal
        if form == "average" and term.any():
            raise ValueError(f"the model has {int(term.sum())} terminal states (first: {_first(np.flatnonzero(term))})"
                             ": the average-cost form has none; use form='first-exit'")
        return P.P, term, tau
    eps = input_eps(P)
    M = as_csr(P, "P")
    n = M.shape[0]
    if n == 0:
        raise ValueError("P has no states")
    check_stochastic(M, eps=eps)
    tau = LMDP._check_temperature(1.0 if temperature is None else temperature)
    if form == "average":
        term = np.zeros(n, dtype=bool) if terminal is None else check_mask(terminal, n)
        if term.any():
            raise ValueError(f"the average-cost form has no terminal states; terminal marks {int(term.sum())} "
                             f"(first: {_first(np.flatnonzero(term))})")
    elif terminal is None:
        term = _absorbing(M)
    else:
        term = check_mask(terminal, n)
        bad = np.flatnonzero(term & ~_absorbing(M))
        if bad.size:
            raise ValueError(f"terminal states must be absorbing (P[t, t] = 1): {bad.size} are not, first: "
                             f"{_first(bad)}")
    if form == "first-exit" and not term.any():
        raise ValueError("the first-exit form needs a terminal state (an absorbing row of P, or terminal=): without "
                         "one every first-exit value is -inf; use form='average' for behaviour that never ends")
    term = np.array(term, dtype=bool)
    term.setflags(write=False)
    return M, term, tau


def _absorbing(P: sp.csr_matrix) -> np.ndarray:
    """Mask of the rows whose only entry is the diagonal."""
    n = P.shape[0]
    lens = np.diff(P.indptr)
    firsts = P.indices[np.minimum(P.indptr[:-1], max(P.indices.size - 1, 0))] if P.nnz else np.zeros(n, np.int64)
    return (lens == 1) & (firsts == np.arange(n))


def _integers(a, what: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
                                   or arr.dtype == np.bool_):
        raise TypeError(f"{what} must hold integer state indices, got an array of {arr.dtype}")
    if arr.dtype == np.bool_:
        raise TypeError(f"{what} must hold integer state indices, got booleans")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise TypeError(f"{what} must hold integer state indices, got non-integral numbers")
    return arr.astype(np.int64, copy=False)


def _pairs(transitions, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(sources, targets)`` from an (m, 2) array, an array (k, L) of trajectories or a sequence of them."""
    if isinstance(transitions, (str, bytes)) or transitions is None or np.isscalar(transitions):
        raise TypeError(f"transitions must be an (m, 2) array of (s, s') pairs or a list of trajectories, got "
                        f"{type(transitions).__name__}")
    if isinstance(transitions, np.ndarray) and transitions.ndim == 2:
        arr = _integers(transitions, "transitions")
        if arr.shape[1] < 2:
            raise ValueError(f"transitions must have shape (m, 2) (pairs) or (k, L) with L >= 2 (trajectories), got "
                             f"{arr.shape}")
        if arr.shape[1] == 2:  # pairs (views: the counting reads them in place)
            src, dst = arr[:, 0], arr[:, 1]
        else:
            src, dst = arr[:, :-1].ravel(), arr[:, 1:].ravel()
    else:
        try:
            trajs = list(transitions)
        except TypeError:
            raise TypeError(f"transitions must be an (m, 2) array of (s, s') pairs or a list of trajectories, got "
                            f"{type(transitions).__name__}") from None
        src_parts, dst_parts = [], []
        for i, t in enumerate(trajs):
            a = _integers(t, f"trajectory {i}")
            if a.ndim != 1:
                raise ValueError(f"trajectory {i} must be a 1-D sequence of states, got shape {a.shape}")
            src_parts.append(a[:-1])
            dst_parts.append(a[1:])
        src = np.concatenate(src_parts) if src_parts else np.zeros(0, np.int64)
        dst = np.concatenate(dst_parts) if dst_parts else np.zeros(0, np.int64)
    if src.size == 0:
        raise ValueError("no transitions observed: give at least one (s, s') pair (a trajectory of two states)")
    return src, dst


def _check_range(src: np.ndarray, dst: np.ndarray, n: int) -> None:
    """A ValueError naming the first observed transition with a state out of range (sources first)."""
    for what, a in (("source", src), ("successor", dst)):
        bad = np.flatnonzero((a < 0) | (a >= n))
        if bad.size:
            raise ValueError(f"{bad.size} observed transitions have a {what} state out of range (states are "
                             f"numbered 0 to {n - 1}), first: transition {int(bad[0])} = "
                             f"({int(src[bad[0]])}, {int(dst[bad[0]])})")


#: Rows of at most this many entries are counted through a padded table (:func:`_count_pairs`).
_PAD = 8


@njit(cache=True, nogil=True)
def _count_pairs(indptr, indices, src, dst):
    """Counts of the pairs ``(src[i], dst[i])`` aligned with a CSR structure with sorted indices, in one pass;
    ``(counts, ok)``, ``ok`` False where a state is out of range or a pair is not stored (then the counts are
    incomplete: the caller reports).

    Where every row has at most ``_PAD`` entries (a grid's), each row is first copied into a slot of ``_PAD`` of a
    table, padded with ``n`` (above every state), and each pair is found by a branch-free binary search of its slot
    (three comparisons, one cache line) and counted there; otherwise by a linear scan of short rows and a binary
    search of long ones.
    """
    n = indptr.size - 1
    width = 0
    for s in range(n):
        width = max(width, indptr[s + 1] - indptr[s])
    if width <= _PAD and src.size < 2**31 and n < 2**31 - 1:
        return _count_pairs_padded(indptr, indices, src, dst)
    c = np.zeros(indices.size)
    for i in range(src.size):
        s = src[i]
        d = dst[i]
        if s < 0 or s >= n or d < 0 or d >= n:
            return c, False
        lo = indptr[s]
        hi = indptr[s + 1]
        if hi - lo <= 16:
            while lo < hi and indices[lo] < d:
                lo += 1
        else:
            while lo < hi:
                mid = (lo + hi) // 2
                if indices[mid] < d:
                    lo = mid + 1
                else:
                    hi = mid
            hi = indptr[s + 1]
        if lo == hi or indices[lo] != d:
            return c, False
        c[lo] += 1.0
    return c, True


@njit(cache=True, nogil=True)
def _count_pairs_padded(indptr, indices, src, dst):
    """:func:`_count_pairs` for rows of at most ``_PAD`` (= 8) entries, through the padded table."""
    n = indptr.size - 1
    tab = np.full(n * _PAD, n, np.int32)
    for s in range(n):
        lo = indptr[s]
        for k in range(lo, indptr[s + 1]):
            tab[s * _PAD + k - lo] = indices[k]
    cnt = np.zeros(n * _PAD, np.int32)
    bad = False
    for i in range(src.size):
        s = src[i]
        d = dst[i]
        if s < 0 or s >= n or d < 0 or d >= n:
            return np.zeros(indices.size), False
        # the first slot position whose entry is >= d (entries sorted, padding n > d)
        q = s * _PAD
        q += 4 if tab[q + 3] < d else 0
        q += 2 if tab[q + 1] < d else 0
        q += 1 if tab[q] < d else 0
        bad |= tab[q] != d
        cnt[q] += 1
    c = np.empty(indices.size)
    for s in range(n):
        lo = indptr[s]
        for k in range(lo, indptr[s + 1]):
            c[k] = cnt[s * _PAD + k - lo]
    return c, not bad


def _counts(P: sp.csr_matrix, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Counts aligned with ``P.data``; a ValueError naming the first transition with a state out of range, or
    the pairs with ``p(s'|s) = 0`` (the first five)."""
    c, ok = _count_pairs(P.indptr, P.indices, src, dst)
    if ok:
        return c
    n = P.shape[0]
    _check_range(src, dst, n)
    key = src * np.int64(n) + dst
    keys = np.unique(key)
    keyP = np.repeat(np.arange(n, dtype=np.int64), np.diff(P.indptr)) * np.int64(n) + P.indices
    posc = np.minimum(np.searchsorted(keyP, keys), keyP.size - 1)
    bad = keys[keyP[posc] != keys]
    pairs = ", ".join(f"({int(k // n)}, {int(k % n)})" for k in bad[:5])
    raise ValueError(f"{bad.size} observed pairs (s, s') have passive probability p(s'|s) = 0, which no LMDP "
                     f"policy can take (3.1.13), first: {pairs}; check the state numbering against P")


def _counts_from_matrix(P: sp.csr_matrix, C) -> np.ndarray:
    C = sp.csr_matrix(C)
    if C.shape != P.shape:
        raise ValueError(f"a count matrix must have P's shape {P.shape}, got {C.shape}")
    C = C.astype(np.float64)
    C.sum_duplicates()
    C.eliminate_zeros()
    C.sort_indices()
    if np.any(C.data < 0) or np.any(C.data != np.round(C.data)) or not np.all(np.isfinite(C.data)):
        raise ValueError("a count matrix must hold non-negative integers")
    rows = np.repeat(np.arange(C.shape[0], dtype=np.int64), np.diff(C.indptr))
    return _counts(P, np.repeat(rows, C.data.astype(np.int64)), np.repeat(C.indices.astype(np.int64),
                                                                         C.data.astype(np.int64)))


# ---------------------------------------------------------------------------- the objective
@njit(cache=True, nogil=True, inline="always")
def _row_exp(lo, hi, indices, logp, v, out):
    """``out[k] = p(k|s) exp(v(k) - mx)`` over one row's entries ``lo:hi`` (``logp = log p``), ``mx`` the row's largest
    ``log p(k|s) + v(k)``: ``(mx, sum of out)``."""
    mx = -np.inf
    for k in range(lo, hi):
        x = logp[k] + v[indices[k]]
        out[k] = x
        if x > mx:
            mx = x
    tot = 0.0
    for k in range(lo, hi):
        e = np.exp(out[k] - mx)
        out[k] = e
        tot += e
    return mx, tot


@njit(cache=True, nogil=True)
def _row_softmax(indptr, indices, logp, v):
    """``(lse, pi)``: per row ``log sum_k p(k|s) exp(v(k))`` and the policy ``p(k|s) exp(v(k) - lse(s))`` (3.1.13),
    aligned with the CSR arrays (rows non-empty)."""
    n = indptr.size - 1
    lse = np.empty(n)
    pi = np.empty(indices.size)
    for s in range(n):
        lo, hi = indptr[s], indptr[s + 1]
        mx, tot = _row_exp(lo, hi, indices, logp, v, pi)
        for k in range(lo, hi):
            pi[k] /= tot
        lse[s] = mx + np.log(tot)
    return lse, pi


#: :func:`_evaluate` takes a row's softmax from the shared ``exp(v - max v)`` where the row's largest successor value
#: is within this of ``max v`` (no underflow: ``exp(-500)`` is a normal number), else from the row's own maximum.
_SHARED_EXP = 500.0


@njit(cache=True, nogil=True)
def _evaluate(indptr, indices, logp, pdata, a, nd, colsum1, lam, v):
    """One pass over ``P`` for the penalised log-likelihood ``f(v) = a.v - n.lse - (lam / 2) v'Lv`` (module notes):
    ``(f, lse, pi, g, v'Lv)``, with :func:`_row_softmax`'s ``lse`` and ``pi`` and the gradient
    ``g = a - Pi^T n - lam L v`` (not projected), ``L = diag(colsum1) - P - P^T`` (:func:`_laplacian`) never
    formed.

    The exponentials are taken once per state, ``e = exp(v - max v)``, and each row's softmax is
    ``p(k|s) e(k) / sum_k p(k|s) e(k)``, where the row's largest term ``log p(k|s) + v(k)`` is within
    ``_SHARED_EXP`` of ``max v``; a row further below takes its own maximum (as :func:`_row_softmax`), so that
    no row's largest term underflows (a shared row's terms more than 745 nats below ``max v``, at most
    ``exp(-245)`` of the row's largest, are 0).
    """
    n = indptr.size - 1
    lse = np.empty(n)
    pi = np.empty(indices.size)
    g = a.copy()
    Lv = colsum1 * v
    top = -np.inf
    for j in range(n):
        if v[j] > top:
            top = v[j]
    ev = np.empty(n)
    for j in range(n):
        ev[j] = np.exp(v[j] - top)
    nlse = 0.0
    for s in range(n):
        lo, hi = indptr[s], indptr[s + 1]
        mv = -np.inf
        for k in range(lo, hi):
            t = logp[k] + v[indices[k]]
            if t > mv:
                mv = t
        if mv - top >= -_SHARED_EXP:
            tot = 0.0
            for k in range(lo, hi):
                e = pdata[k] * ev[indices[k]]
                pi[k] = e
                tot += e
            ls = top + np.log(tot)
        else:
            mx, tot = _row_exp(lo, hi, indices, logp, v, pi)
            ls = mx + np.log(tot)
        lse[s] = ls
        ns = nd[s]
        vs = v[s]
        pv = 0.0
        for k in range(lo, hi):
            j = indices[k]
            q = pi[k] / tot
            pi[k] = q
            g[j] -= ns * q
            pd = pdata[k]
            pv += pd * v[j]
            Lv[j] -= pd * vs
        Lv[s] -= pv
        if ns != 0.0:
            nlse += ns * ls
    vlv = v @ Lv
    f = a @ v - nlse - 0.5 * lam * vlv
    for j in range(n):
        g[j] -= lam * Lv[j]
    return f, lse, pi, g, vlv


@njit(cache=True, nogil=True, inline="always")
def _sort_row(idx, lo, hi, data, with_data):
    """Sort ``idx[lo:hi]`` (and ``data[lo:hi]`` alongside when ``with_data``): insertion sort for a short row."""
    if hi - lo > 32:
        order = np.argsort(idx[lo:hi])
        idx[lo:hi] = idx[lo:hi][order]
        if with_data:
            data[lo:hi] = data[lo:hi][order]
        return
    for a in range(lo + 1, hi):
        key = idx[a]
        val = data[a] if with_data else 0.0
        b = a - 1
        while b >= lo and idx[b] > key:
            idx[b + 1] = idx[b]
            if with_data:
                data[b + 1] = data[b]
            b -= 1
        idx[b + 1] = key
        if with_data:
            data[b + 1] = val


@njit(cache=True, nogil=True, inline="always")
def _visit(j, i, mark, indices, cnt, fill):
    """Column ``j`` of row ``i`` once (``mark``), written at ``cnt`` when ``fill``; the next ``cnt``."""
    if mark[j] == i:
        return cnt
    mark[j] = i
    if fill:
        indices[cnt] = j
    return cnt + 1


@njit(cache=True, nogil=True)
def _hessian_structure(pptr, pind, tptr, tind, observed):
    """The Hessian's pattern ``(indptr, indices)``, sorted: row ``i`` holds ``i``, its successors and
    predecessors under ``P`` (``L``), and the successors of each observed predecessor (``Pi^T diag(n) Pi``).
    ``(tptr, tind)`` is the transpose of ``P``'s structure ``(pptr, pind)``."""
    n = pptr.size - 1
    cap = 0  # an upper bound of the pattern's size: each row's visits below, repeats included, and at most n
    for i in range(n):
        visits = 1 + pptr[i + 1] - pptr[i] + tptr[i + 1] - tptr[i]
        for k in range(tptr[i], tptr[i + 1]):
            if observed[tind[k]]:
                visits += pptr[tind[k] + 1] - pptr[tind[k]]
        cap += min(visits, n)
    buf = np.empty(cap, np.int64)
    indptr = np.zeros(n + 1, np.int64)
    mark = np.full(n, -1, np.int64)
    for i in range(n):  # one pass: each row written once, each state once (mark), then sorted
        cnt = _visit(i, i, mark, buf, indptr[i], True)
        for k in range(pptr[i], pptr[i + 1]):
            cnt = _visit(pind[k], i, mark, buf, cnt, True)
        for k in range(tptr[i], tptr[i + 1]):
            src = tind[k]
            cnt = _visit(src, i, mark, buf, cnt, True)
            if observed[src]:
                for e in range(pptr[src], pptr[src + 1]):
                    cnt = _visit(pind[e], i, mark, buf, cnt, True)
        _sort_row(buf, indptr[i], cnt, buf, False)
        indptr[i + 1] = cnt
    indices = buf[:indptr[n]].copy()
    return indptr, indices


@njit(cache=True, nogil=True)
def _hessian_data(indptr, indices, base, pptr, pind, tptr, tind, nd, pi):
    """``base`` plus the data of ``diag(Pi^T n) - Pi^T diag(n) Pi`` on the pattern of :func:`_hessian_structure`.

    Row ``i`` gathers, from each observed predecessor ``s`` (``pi`` aligned with ``P``'s CSR arrays
    ``pptr``, ``pind``), ``n(s) pi(i|s)`` on the diagonal and ``-n(s) pi(i|s) pi(j|s)`` at each
    successor ``j`` of ``s``.
    """
    n = indptr.size - 1
    out = base.copy()
    where = np.empty(n, np.int64)
    for i in range(n):
        for k in range(indptr[i], indptr[i + 1]):
            where[indices[k]] = k
        for k in range(tptr[i], tptr[i + 1]):
            src = tind[k]
            ns = nd[src]
            if ns == 0.0:
                continue
            e1 = pptr[src]
            while pind[e1] != i:
                e1 += 1
            wi = ns * pi[e1]
            if wi == 0.0:
                continue
            out[where[i]] += wi
            for e in range(pptr[src], pptr[src + 1]):
                out[where[pind[e]]] -= wi * pi[e]
    return out


@njit(cache=True, nogil=True)
def _penalty_on_pattern(indptr, indices, pptr, pind, pdata, tptr, tind, lam):
    """``lam L`` (:func:`_laplacian`: ``diag(1 + colsum P) - P - P^T``) on the Hessian's pattern, and the positions
    of its diagonal."""
    n = indptr.size - 1
    base = np.zeros(indices.size)
    diag = np.empty(n, np.int64)
    where = np.empty(n, np.int64)
    for i in range(n):
        for k in range(indptr[i], indptr[i + 1]):
            where[indices[k]] = k
        diag[i] = where[i]
        base[where[i]] += lam
        for k in range(pptr[i], pptr[i + 1]):
            base[where[pind[k]]] -= lam * pdata[k]
        for k in range(tptr[i], tptr[i + 1]):
            src = tind[k]
            e = pptr[src]
            while pind[e] != i:
                e += 1
            base[where[i]] += lam * pdata[e]  # the column sum
            base[where[src]] -= lam * pdata[e]
    return base, diag


@njit(cache=True, nogil=True)
def _hessian_times_into(pptr, pind, pdata, nd, pi, colsum1, lam, shift, x, out):
    """``out = (diag(Pi^T n) - Pi^T diag(n) Pi + lam L + shift I) x``, row by row of ``P`` (``L`` as in
    :func:`_laplacian`, ``colsum1 = 1 + sum_s p(k|s)``)."""
    n = pptr.size - 1
    for j in range(n):
        out[j] = (lam * colsum1[j] + shift) * x[j]
    for s in range(n):
        lo, hi = pptr[s], pptr[s + 1]
        ns = nd[s]
        xs = x[s]
        acc = 0.0  # the penalty's -lam sum_k p(k|s) x_k of row s
        if ns > 0.0:
            mean = 0.0
            for k in range(lo, hi):
                mean += pi[k] * x[pind[k]]
            for k in range(lo, hi):
                j = pind[k]
                lp = lam * pdata[k]
                xj = x[j]
                acc += lp * xj
                out[j] += ns * pi[k] * (xj - mean) - lp * xs
        else:
            for k in range(lo, hi):
                j = pind[k]
                lp = lam * pdata[k]
                acc += lp * x[j]
                out[j] -= lp * xs
        out[s] -= acc


@njit(cache=True, nogil=True)
def _hessian_times(pptr, pind, pdata, nd, pi, colsum1, lam, shift, x):
    """:func:`_hessian_times_into` into a new array."""
    out = np.empty(pptr.size - 1)
    _hessian_times_into(pptr, pind, pdata, nd, pi, colsum1, lam, shift, x, out)
    return out


@njit(cache=True, nogil=True)
def _hessian_diag_max(pptr, pind, pdata, nd, pi, colsum1, lam):
    """The largest diagonal entry of ``diag(Pi^T n) - Pi^T diag(n) Pi + lam L``."""
    n = pptr.size - 1
    dg = lam * colsum1.copy()
    for s in range(n):
        for k in range(pptr[s], pptr[s + 1]):
            j = pind[k]
            if j == s:
                dg[j] -= 2.0 * lam * pdata[k]
            dg[j] += nd[s] * pi[k] * (1.0 - pi[k])
    return dg.max()


@dataclass
class _Problem:
    """The penalised log-likelihood over ``v = V / T``: ``f(v) = a.v - n.log(P e^v) - (lam/2) v'Lv``."""

    P: sp.csr_matrix
    logp: np.ndarray
    rows: np.ndarray
    c: np.ndarray  #: counts aligned with P.data
    a: np.ndarray  #: arrivals
    nd: np.ndarray  #: departures
    lam: float
    L: sp.csr_matrix | None  #: the Laplacian sum_s sum_k p(k|s) (v_s - v_k)^2 = v' L v (None: built on use)
    labels: np.ndarray  #: weak components of P
    n_comp: int

    def evaluate(self, v: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """``(f, lse, pi, projected gradient)`` in one pass (:func:`_evaluate`)."""
        P = self.P
        f, lse, pi, g, _ = _evaluate(P.indptr, P.indices, self.logp, P.data, self.a, self.nd, self._colsum1,
                                     float(self.lam), np.ascontiguousarray(v, dtype=np.float64))
        return float(f), lse, pi, self._project(g)

    def value(self, v: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """``(f, lse, pi)``."""
        f, lse, pi, _ = self.evaluate(v)
        return f, lse, pi

    def gradient(self, v: np.ndarray, pi: np.ndarray) -> np.ndarray:
        """The projected gradient at ``v``, ``pi`` the policy there (independent of :meth:`evaluate`)."""
        n = self.P.shape[0]
        pred = np.bincount(self.P.indices, weights=self.nd[self.rows] * pi, minlength=n)
        return self._project(self.a - pred - self.lam * (self.laplacian @ v))

    def penalty(self, v: np.ndarray) -> float:
        """``(lam / 2) v'Lv = (lam / 2) (v' diag(1 + colsum P) v - 2 v'Pv)``."""
        return 0.5 * self.lam * float(v @ (self._colsum1 * v) - 2.0 * (v @ (self.P @ v)))

    @property
    def laplacian(self) -> sp.csr_matrix:
        """``L`` (:func:`_laplacian`), built on first use where not given."""
        if self.L is None:
            self.L = _laplacian(self.P)
        return self.L

    def hessian(self, pi: np.ndarray, shifted: bool = False) -> sp.csc_matrix:
        """``-`` the Hessian of ``f``: ``diag(Pi^T n) - Pi^T diag(n) Pi + lam L`` (positive semi-definite);
        CSC with the fixed pattern of :attr:`_pattern` (symmetric). ``shifted``: plus ``_SHIFT`` times its
        largest diagonal entry (at least 1) on the diagonal, positive definite (Newton's system)."""
        indptr, indices, diag, base, tptr, tind = self._pattern
        data = _hessian_data(indptr, indices, base, self.P.indptr, self.P.indices, tptr, tind, self.nd, pi)
        if shifted:
            data[diag] += _SHIFT * max(1.0, float(data[diag].max()))
        n = self.P.shape[0]
        return sp.csc_matrix((data, indices, indptr), shape=(n, n))

    def hessian_op(self, pi: np.ndarray) -> tuple:
        """The arguments of :func:`_hessian_times_into` for the product with :meth:`hessian` ``(pi, shifted=True)``,
        computed from ``pi`` and ``P`` without assembling it (``O(nnz(P))`` a product)."""
        P, nd, lam = self.P, self.nd, self.lam
        colsum1 = self._colsum1
        shift = _SHIFT * max(1.0, _hessian_diag_max(P.indptr, P.indices, P.data, nd, pi, colsum1, lam))
        return (P.indptr, P.indices, P.data, nd, pi, colsum1, float(lam), float(shift))

    def hessian_times(self, pi: np.ndarray):
        """The product with :meth:`hessian` ``(pi, shifted=True)``, computed from ``pi`` and ``P`` without
        assembling it (``O(nnz(P))`` a product)."""
        op = self.hessian_op(pi)

        def times(x):
            return _hessian_times(*op, np.ascontiguousarray(np.ravel(x), dtype=np.float64))

        return times

    @cached_property
    def _colsum1(self) -> np.ndarray:
        """``1 + sum_s p(k|s)``: the diagonal of the Laplacian before its self-loops."""
        return 1.0 + np.bincount(self.P.indices, weights=self.P.data, minlength=self.P.shape[0])

    @cached_property
    def _pattern(self) -> tuple[np.ndarray, ...]:
        """The Hessian's sparsity, the same at every ``v``: ``(indptr, indices, diagonal positions, lam L there,
        tptr, tind)``, the last two the transpose of ``P``'s structure.

        The union of the patterns of ``P^T diag(n > 0) P``, of ``L`` and of the identity, with
        sorted indices (symmetric, so that the CSR arrays are also the CSC arrays).
        """
        from ._kernels import transpose_structure

        P = self.P
        n = P.shape[0]
        tptr, tind = transpose_structure(P.indptr, P.indices)
        indptr, indices = _hessian_structure(P.indptr, P.indices, tptr, tind, self.nd > 0)
        base, diag = _penalty_on_pattern(indptr, indices, P.indptr, P.indices, P.data, tptr, tind, self.lam)
        if indices.size < np.iinfo(np.int32).max:  # scipy's own index type: no conversion per Hessian
            indptr, indices = indptr.astype(np.int32), indices.astype(np.int32)
        return indptr, indices, diag, base, tptr, tind

    def _project(self, g: np.ndarray) -> np.ndarray:
        """``g`` less its mean on each component (the objective is flat along their constants)."""
        if self.n_comp == 1:
            return g - g.mean()
        return _less_component_means(np.ascontiguousarray(g, dtype=np.float64), self.labels, self._comp_sizes)

    @cached_property
    def _comp_sizes(self) -> np.ndarray:
        return np.bincount(self.labels, minlength=self.n_comp).astype(np.float64)


@njit(cache=True, nogil=True)
def _less_component_means(g, labels, sizes):
    """``g`` less its mean over each component (``labels``, of ``sizes`` states)."""
    means = np.zeros(sizes.size)
    for i in range(g.size):
        means[labels[i]] += g[i]
    for c in range(sizes.size):
        means[c] /= sizes[c]
    out = np.empty(g.size)
    for i in range(g.size):
        out[i] = g[i] - means[labels[i]]
    return out


@njit(cache=True, nogil=True)
def _component_max(v, labels, count):
    """The largest ``v`` of each component (``labels``, ``count`` of them)."""
    top = np.full(count, -np.inf)
    for i in range(v.size):
        if v[i] > top[labels[i]]:
            top[labels[i]] = v[i]
    return top


def _weak_components(G: sp.csr_matrix) -> tuple[np.ndarray, int]:
    """The weakly connected components of the graph of ``G`` (scipy's ``connected_components``):
    ``(labels, count)``, the labels numbered in the order of each component's first state."""
    count, labels = connected_components(G, directed=True, connection="weak")
    return labels.astype(np.int64, copy=False), int(count)


def _laplacian(P: sp.csr_matrix) -> sp.csr_matrix:
    n = P.shape[0]
    colsum = np.bincount(P.indices, weights=P.data, minlength=n)
    return (sp.diags(1.0 + colsum) - P - P.T).tocsr()


#: Inexact Newton (module notes): CG with a fresh two-level cycle may take at most this many iterations before
#: the Newton system is factorised and solved directly (3 to 3.5 iterations per decade of residual on the 100 x 100
#: grid of ``benchmarks/bench_inverse.py``).
_CG_MAX_ITER = 40
#: ... and with the kept preconditioner (built for an earlier system) at most this many, before one is built
#: for the current system.
_CG_REUSE_ITER = 12
#: Pseudo-observations per source, spread by the passive dynamics, in the smoothed frequencies of :func:`_start`.
_START_PRIOR = 0.5
#: The relative residual to which the start's least-squares system is solved.
_START_RTOL = 1e-2
#: The largest forcing term (relative residual) of an inexact Newton step.
_FORCING = 0.5
#: The decrement rule is tested on a direction of relative residual at most this (CG's g'd approaches lambda^2
#: from below); CG on a finer forcing term ends there where its iterate passes the test.
_DECIDE = 0.1
#: A Newton step whose predicted gain is below this times ``|f|`` (rounding) is accepted where it reduces the gradient.
_ROUNDING = 1e-13


@njit(cache=True, nogil=True)
def _aggregate(indptr, indices, data, theta, max_size):
    """Aggregates of the graph of a symmetric matrix with non-positive off-diagonal entries: ``(labels, count)``.

    A state none of whose strong neighbours (``-a_ij >= theta sqrt(a_ii a_jj)``) is taken yet seeds an
    aggregate with its untaken strong neighbours (at most ``max_size`` states); each state left joins the
    aggregate of its strongest neighbour, or is an aggregate of its own.
    """
    n = indptr.size - 1
    agg = np.full(n, -1, np.int64)
    d = np.ones(n)
    for i in range(n):
        for k in range(indptr[i], indptr[i + 1]):
            if indices[k] == i and data[k] > 0.0:
                d[i] = data[k]
    nc = 0
    for i in range(n):
        if agg[i] >= 0:
            continue
        free = True
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            if j != i and agg[j] >= 0 and -data[k] >= theta * np.sqrt(d[i] * d[j]):
                free = False
                break
        if not free:
            continue
        agg[i] = nc
        size = 1
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            if size < max_size and j != i and agg[j] < 0 and -data[k] >= theta * np.sqrt(d[i] * d[j]):
                agg[j] = nc
                size += 1
        nc += 1
    for i in range(n):
        if agg[i] >= 0:
            continue
        best, label = 0.0, -1
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            if j != i and agg[j] >= 0 and -data[k] > best:
                best, label = -data[k], agg[j]
        if label < 0:
            label = nc
            nc += 1
        agg[i] = label
    return agg, nc


@njit(cache=True, nogil=True)
def _galerkin(indptr, indices, data, agg, nc, shift):
    """The aggregated matrix ``R A R^T`` (``R[I, i] = 1`` where state ``i`` is in aggregate ``I``), its diagonal
    times ``1 + shift``, as CSR arrays with sorted indices."""
    n = indptr.size - 1
    start = np.zeros(nc + 1, np.int64)
    for i in range(n):
        start[agg[i] + 1] += 1
    for a in range(nc):
        start[a + 1] += start[a]
    members = np.empty(n, np.int64)
    fill = start[:-1].copy()
    for i in range(n):
        members[fill[agg[i]]] = i
        fill[agg[i]] += 1
    where = np.full(nc, -1, np.int64)
    cptr = np.zeros(nc + 1, np.int64)
    cind = np.empty(indices.size, np.int64)
    cdat = np.empty(indices.size)
    cnt = 0
    for a in range(nc):
        row0 = cnt
        for q in range(start[a], start[a + 1]):
            i = members[q]
            for k in range(indptr[i], indptr[i + 1]):
                b = agg[indices[k]]
                if where[b] < row0:
                    where[b] = cnt
                    cind[cnt] = b
                    cdat[cnt] = data[k]
                    cnt += 1
                else:
                    cdat[where[b]] += data[k]
        cdat[where[a]] *= 1.0 + shift
        _sort_row(cind, row0, cnt, cdat, True)
        cptr[a + 1] = cnt
    return cptr, cind[:cnt], cdat[:cnt]


@njit(cache=True, nogil=True)
def _split_diagonal(indptr, indices, data):
    """A triangular factor's CSC arrays as ``(indptr, indices, data)`` of its off-diagonal entries, and its diagonal."""
    n = indptr.size - 1
    ptr = np.zeros(n + 1, np.int64)
    ind = np.empty(indices.size, np.int64)
    dat = np.empty(indices.size)
    diag = np.zeros(n)
    cnt = 0
    for j in range(n):
        for k in range(indptr[j], indptr[j + 1]):
            if indices[k] == j:
                diag[j] = data[k]
            else:
                ind[cnt] = indices[k]
                dat[cnt] = data[k]
                cnt += 1
        ptr[j + 1] = cnt
    return ptr, ind[:cnt], dat[:cnt], diag


@njit(cache=True, nogil=True)
def _coarse_solve(pre, b, y, out):
    """``out = A_c^-1 b`` from SuperLU's factors of the coarse matrix, ``Pr A_c Pc = L U`` (CSC, each split into its
    diagonal and the rest: see :class:`_TwoLevel`); ``y`` is work space."""
    lptr, lind, ldat, ldg, uptr, uind, udat, udg, perm_r, perm_c = pre[5:15]
    n = b.size
    for i in range(n):
        y[perm_r[i]] = b[i]
    for j in range(n):  # L y' = y, column by column
        yj = y[j] / ldg[j]
        y[j] = yj
        for k in range(lptr[j], lptr[j + 1]):
            y[lind[k]] -= ldat[k] * yj
    for j in range(n - 1, -1, -1):  # U y'' = y'
        yj = y[j] / udg[j]
        y[j] = yj
        for k in range(uptr[j], uptr[j + 1]):
            y[uind[k]] -= udat[k] * yj
    for i in range(n):
        out[i] = y[perm_c[i]]


@njit(cache=True, nogil=True)
def _diagonal_positions(indptr, indices):
    """The position of each row's diagonal entry in CSR arrays, ``-1`` where a row stores none."""
    n = indptr.size - 1
    dg = np.full(n, -1, np.int64)
    for i in range(n):
        for k in range(indptr[i], indptr[i + 1]):
            if indices[k] == i:
                dg[i] = k
    return dg


@njit(cache=True, nogil=True)
def _cycle(pre, r, z, rc, yc, wc):
    """``z = B r``, the symmetric two-level cycle of :class:`_TwoLevel` (``pre``, its arrays), on ``A = D + L + U``
    (diagonal, strictly lower and upper parts, CSR with sorted indices): a forward Gauss-Seidel sweep from
    ``z = 0``, ``(D + L) z = r``; the coarse correction ``z += R^T A_c^-1 R (r - A z)``, where after that sweep
    ``r - A z = -U z``; a backward Gauss-Seidel sweep, ``z += (D + U)^-1 (r - A z)``. The second sweep is the
    transpose of the first, so that ``B`` is symmetric. ``rc``, ``yc`` and ``wc`` (coarse) are work space."""
    indptr, indices, data, dg, agg = pre[0:5]
    rdiag = pre[15]
    n = r.size
    for i in range(n):
        acc = r[i]
        for k in range(indptr[i], dg[i]):
            acc -= data[k] * z[indices[k]]
        z[i] = acc * rdiag[i]
    rc[:] = 0.0
    for i in range(n):
        acc = 0.0
        for k in range(dg[i] + 1, indptr[i + 1]):
            acc -= data[k] * z[indices[k]]
        rc[agg[i]] += acc
    _coarse_solve(pre, rc, wc, yc)
    for i in range(n):
        z[i] += yc[agg[i]]
    for i in range(n - 1, -1, -1):
        acc = r[i]
        for k in range(indptr[i], indptr[i + 1]):
            acc -= data[k] * z[indices[k]]
        z[i] += acc * rdiag[i]


@njit(cache=True, nogil=True)
def _pcg(free, op, csr, pre, b, rtol, max_iter, early_rtol, early_slope):
    """Conjugate gradients on ``A x = b`` preconditioned by the two-level cycle ``pre`` (:func:`_cycle`), from ``x = 0``
    until ``|b - A x| <= rtol |b|`` (the recursive residual): ``(x, iterations, converged)``.

    ``A x`` is the matrix-free Newton product (:func:`_hessian_times_into` with the arguments ``op``) where ``free``,
    else the product with the CSR arrays ``csr``. Not converged after ``max_iter`` iterations, or where ``p' A p``
    is not positive (rounding in a system that is not definite). An early end, converged: at the first iterate
    with ``|b - A x| <= early_rtol |b|`` (``early_rtol > rtol``), if ``b'x <= early_slope`` there (the Newton
    decrement rule: that iterate passes it, and is taken).
    """
    n = b.size
    nc = pre[5].size - 1
    x = np.zeros(n)
    r = b.copy()
    z = np.empty(n)
    q = np.empty(n)
    rc = np.empty(nc)
    yc = np.empty(nc)
    wc = np.empty(nc)
    bn = np.sqrt(b @ b)
    tol = rtol * bn
    early = early_rtol * bn if early_rtol > rtol else -1.0  # checked once, at the first iterate within it
    if np.sqrt(r @ r) <= tol:
        return x, 0, True
    _cycle(pre, r, z, rc, yc, wc)
    p = z.copy()
    rz = r @ z
    for it in range(1, max_iter + 1):
        if free:
            _hessian_times_into(op[0], op[1], op[2], op[3], op[4], op[5], op[6], op[7], p, q)
        else:
            indptr, indices, data = csr
            for i in range(n):
                acc = 0.0
                for k in range(indptr[i], indptr[i + 1]):
                    acc += data[k] * p[indices[k]]
                q[i] = acc
        pq = p @ q
        if not pq > 0.0:
            return x, it, False
        alpha = rz / pq
        rr = 0.0
        for i in range(n):
            x[i] += alpha * p[i]
            r[i] -= alpha * q[i]
            rr += r[i] * r[i]
        if np.sqrt(rr) <= tol:
            return x, it, True
        if np.sqrt(rr) <= early:
            if b @ x <= early_slope:
                return x, it, True
            early = -1.0
        _cycle(pre, r, z, rc, yc, wc)
        rz_new = r @ z
        beta = rz_new / rz
        rz = rz_new
        for i in range(n):
            p[i] = z[i] + beta * p[i]
    return x, max_iter, False


#: The two-level preconditioner of the Newton systems (:class:`_TwoLevel`): strength threshold and largest
#: aggregate (on the 100 x 100 grid of ``benchmarks/bench_inverse.py``: about 1400 aggregates of 9000 states,
#: 3 to 3.5 preconditioned CG iterations per decade of residual against 24 to 27 with symmetric Gauss-Seidel alone).
_AGG_THETA = 0.05
_AGG_SIZE = 9
#: The coarse matrix's diagonal is scaled by ``1 + _COARSE_SHIFT``: the objective is flat along each
#: component's constant, which the projected residuals do not carry (only a preconditioner changes).
_COARSE_SHIFT = 1e-8


class _TwoLevel:
    """A two-level preconditioner of a symmetric positive definite M-matrix ``A`` (the Newton system).

    The smoother is a Gauss-Seidel sweep, forward before the coarse correction and backward after it
    (:func:`_cycle`); the coarse space is piecewise constant on aggregates of strongly coupled states
    (:func:`_aggregate`), where ``R A R^T`` is factorised (SuperLU, its factors then solved by the
    compiled :func:`_coarse_solve`): the smooth, slowly converging error of the potential ``v`` over
    the whole graph is what the sweeps leave and the aggregates carry. Applied as the symmetric
    multiplicative two-level cycle (smooth, coarse correction, smooth), it is symmetric positive
    definite (Gauss-Seidel converges on a symmetric positive definite ``A``), a preconditioner for
    conjugate gradients. ``A`` must store its diagonal (positive) and sort each row's indices.
    """

    def __init__(self, A: sp.csr_matrix):
        import scipy.sparse.linalg as spla

        self.A = A
        dg = _diagonal_positions(A.indptr, A.indices)
        if dg.size and (dg.min() < 0 or not np.all(A.data[dg] > 0)):
            raise ValueError("the two-level cycle needs a positive stored diagonal")
        agg, nc = _aggregate(A.indptr, A.indices, A.data, _AGG_THETA, _AGG_SIZE)
        # the diagonal scaled by 1 + _COARSE_SHIFT: definite along each component's constant
        cptr, cind, cdat = _galerkin(A.indptr, A.indices, A.data, agg, nc, _COARSE_SHIFT)
        Ac = sp.csc_matrix((cdat, cind, cptr), shape=(nc, nc))  # symmetric: the CSR arrays are the CSC ones
        clu = spla.splu(Ac, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
        # Pr Ac Pc = L U: each factor as (the off-diagonal CSC arrays, the diagonal), solved by _coarse_solve
        factors = []
        for F in (clu.L, clu.U):
            factors += list(_split_diagonal(F.indptr, F.indices, F.data))
        self.arrays = (A.indptr, A.indices, A.data, dg, agg, *factors, clu.perm_r.astype(np.int64),
                       clu.perm_c.astype(np.int64), 1.0 / A.data[dg])
        self.n_coarse = nc

    @property
    def agg(self) -> np.ndarray:
        """The aggregate of each state."""
        return self.arrays[4]

    def __call__(self, r: np.ndarray) -> np.ndarray:
        nc = self.n_coarse
        z = np.empty(r.size)
        _cycle(self.arrays, np.ascontiguousarray(r, dtype=np.float64), z, np.empty(nc), np.empty(nc), np.empty(nc))
        return z


class _NewtonSystem:
    """The Newton systems ``(H + shift I) d = g`` of successive steps, solved by preconditioned CG.

    Each system is solved by conjugate gradients to the relative residual ``rtol`` the caller asks
    for, preconditioned by the two-level cycle (:class:`_TwoLevel`) of an earlier system while CG
    converges within ``_CG_REUSE_ITER`` iterations with it (``H`` changes little between steps
    near the optimum), else by a cycle built for the current one (``_CG_MAX_ITER`` iterations).
    Where CG stalls even so, or ``rtol = 0``, the system is factorised (SuperLU in symmetric mode:
    diagonal pivots, a minimum-degree ordering of ``H + H^T``, kept for every later factorisation:
    the sparsity pattern of ``H`` is that of ``P^T P`` at every step) and solved directly.
    """

    def __init__(self, n: int):
        self.n = n
        self.perm: np.ndarray | None = None  #: the fill-reducing symmetric ordering, from the first factorisation
        self.lu = None
        self.n_factor = 0
        self.n_cg = 0
        self.pre: _TwoLevel | None = None  #: the latest two-level preconditioner
        self.n_pre = 0

    def _factor(self, A: sp.csc_matrix) -> None:
        import scipy.sparse.linalg as spla

        opts = {"SymmetricMode": True}
        if self.perm is None:
            lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", options=opts)
            self.perm = lu.perm_c.copy()
            self.iperm = np.argsort(self.perm)
            self.lu = lu
            self.solve = lu.solve
        else:  # the kept ordering: factorise A[q][:, q], q = iperm (so that perm_c is the identity)
            q = self.iperm
            lu = spla.splu(A[q][:, q].tocsc(), permc_spec="NATURAL", options=opts)
            self.lu = lu

            def solve(b, lu=lu, q=q, perm=self.perm):
                return lu.solve(b[q])[perm]

            self.solve = solve
        self.n_factor += 1

    def direction(self, A, g: np.ndarray, rtol: float, op: tuple | None = None,
                  early: tuple[float, float] | None = None) -> np.ndarray:
        """An approximate solution of ``A d = g`` (``A`` symmetric positive definite): residual at most ``rtol |g|``
        (``rtol = 0``: factorise ``A`` and solve exactly; the factors are kept for the next direct solve).

        ``A`` is the sparse matrix, or a function that assembles it, called only where a cycle is
        built or a factorisation made; ``op`` (optional) are the arguments of the matrix-free product
        :func:`_hessian_times_into` that computes ``A x`` without it (:meth:`_Problem.hessian_op`);
        ``early = (early_rtol, early_slope)`` (optional) ends CG at the residual ``early_rtol |g|``
        where ``g'd <= early_slope`` there (:func:`_pcg`)."""
        cache = {}

        def matrix():
            if "A" not in cache:
                cache["A"] = A if sp.issparse(A) else A()
            return cache["A"]

        if rtol <= 0:
            self._factor(matrix())
            return self.solve(g)
        d, ok = self._pcg(matrix, op, g, rtol, early)
        if ok:
            return d
        self._factor(matrix())
        return self.solve(g)

    def _pcg(self, matrix, op, b: np.ndarray, rtol: float,
             early: tuple[float, float] | None = None) -> tuple[np.ndarray, bool]:
        """Conjugate gradients on ``A x = b`` (:func:`_pcg`) preconditioned by the kept two-level cycle, and failing
        that by one built for ``A = matrix()`` (:class:`_TwoLevel`); ``(x, converged)``."""
        b = np.ascontiguousarray(b, dtype=np.float64)
        free = op is not None
        if free:
            csr = _NO_CSR
        else:
            M = matrix()  # symmetric: the CSC arrays of the assembled Hessian are its CSR arrays
            M = M if M.format in ("csr", "csc") else M.tocsr()
            csr = (M.indptr, M.indices, np.ascontiguousarray(M.data, dtype=np.float64))
            op = _NO_OP
        early_rtol, early_slope = (0.0, 0.0) if early is None else (float(early[0]), float(early[1]))
        for fresh in (False, True):
            if self.pre is None or fresh:
                self.pre = _TwoLevel(matrix())
                self.n_pre += 1
            x, it, ok = _pcg(free, op, csr, self.pre.arrays, b, float(rtol),
                             _CG_REUSE_ITER if not fresh else _CG_MAX_ITER, early_rtol, early_slope)
            self.n_cg += it
            if ok:
                return x, True
        return x, False


#: Placeholders for the product :func:`_pcg` does not use (matrix-free, or CSR).
_NO_CSR = (np.zeros(1, np.int32), np.zeros(0, np.int32), np.zeros(0))
_NO_OP = (np.zeros(1, np.int32), np.zeros(0, np.int32), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), 0.0, 0.0)


@njit(cache=True, nogil=True)
def _start_system(indptr, indices, pdata, logp, c, nd, prior):
    """The smoothed frequencies ``q(s'|s) = (c(s, s') + prior p(s'|s)) / (n(s) + prior)`` (``p`` where ``n(s) = 0``)
    and the right-hand side of :func:`_start`'s normal equations, ``b(k) = sum_s n(s) q(k|s) (y(s, k) - ybar(s))``,
    ``y = log(q / p)``, ``ybar(s) = sum_k q(k|s) y(s, k)`` (not projected)."""
    n = indptr.size - 1
    q = pdata.copy()
    b = np.zeros(n)
    for s in range(n):
        ns = nd[s]
        if ns == 0.0:  # q = p: y = 0, no contribution
            continue
        lo, hi = indptr[s], indptr[s + 1]
        ybar = 0.0
        for k in range(lo, hi):
            qk = (c[k] + prior * pdata[k]) / (ns + prior)
            q[k] = qk
            ybar += qk * (np.log(qk) - logp[k])
        for k in range(lo, hi):
            qk = q[k]
            b[indices[k]] += ns * qk * (np.log(qk) - logp[k] - ybar)
    return q, b


def _start(prob: _Problem, system: _NewtonSystem) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, np.ndarray]:
    """The start of Newton's method, ``(v, f(v), lse, policy and gradient at v)`` (:meth:`_Problem.evaluate`): the
    Newton step from the smoothed empirical policy (CG to ``_START_RTOL``).

    Where the data are plentiful the maximum-likelihood policy is close to the observed
    frequencies, smoothed here towards the passive dynamics by ``_START_PRIOR`` pseudo-observations
    per source, ``q(s'|s) = (c(s, s') + alpha p(s'|s)) / (n(s) + alpha)``. Taking ``q`` for the
    policy, the log-likelihood's quadratic model in ``v`` is a weighted least-squares fit of
    ``v(s') - log Z(s)`` to ``log(q(s'|s) / p(s'|s))`` (weights ``n(s) q(s'|s)``); with the
    normaliser ``log Z(s)`` eliminated and the penalty added, its normal equations are
    ``(H(q) + shift I) v = b``, ``H`` being :meth:`_Problem.hessian` at ``q`` and ``b`` the weighted
    residual arrivals below, solved by :class:`_NewtonSystem` (whose two-level cycle of ``H(q)``, close
    to the Hessian at the maximum, then serves the first Newton steps). Where this start is worse than
    ``v = 0`` (little data), ``v = 0`` is returned instead; either way the iteration after it is
    the same globally convergent Newton method, and only its cost depends on the start.
    """
    P, rows, nd = prob.P, prob.rows, prob.nd
    n = P.shape[0]
    q, b = _start_system(P.indptr, P.indices, P.data, prob.logp, prob.c, nd, _START_PRIOR)
    b = prob._project(b)
    v = prob._project(system.direction(prob.hessian(q, shifted=True), b, _START_RTOL))
    f, lse, pi, g = prob.evaluate(v)
    # f(0) = -sum_s n(s) log(sum_k p(k|s)), within rounding of 0: evaluated only where it could exceed f(v)
    f0_above = float(nd @ np.abs(np.log(np.bincount(rows, weights=P.data, minlength=n)))) + 1e-12 * float(nd.sum())
    if f >= f0_above:
        return v, f, lse, pi, g
    zero = np.zeros(n)
    f0, lse0, pi0, g0 = prob.evaluate(zero)
    return (v, f, lse, pi, g) if f >= f0 else (zero, f0, lse0, pi0, g0)


def _newton(prob: _Problem, *, tol_abs: float | None, decrement: float | None, max_iter: int,
            trace: list) -> tuple[np.ndarray, int, bool, tuple]:
    """Inexact Newton with a backtracking (Armijo) line search, from :func:`_start`; ``(v, steps, converged,
    evaluation)``, the last the :meth:`_Problem.evaluate` of ``v``.

    Two stopping rules: ``tol_abs``, the largest gradient entry; or ``decrement`` (the statistical rule of
    :func:`infer_rewards`), the Newton decrement ``lambda^2 = g' H^-1 g`` of the latest direction, which
    is then taken (so that the value returned is one Newton step past the test).
    """
    system = _NewtonSystem(prob.P.shape[0])
    v, f, lse, pi, g = _start(prob, system)
    g0 = None
    k = 0
    while True:
        gn = float(np.max(np.abs(g)))
        trace.append(gn)
        if gn == 0.0 or (tol_abs is not None and gn <= tol_abs):  # exactly at the maximum: nothing to do
            return v, k, True, (f, lse, pi, g)
        if k >= max_iter:
            return v, k, False, (f, lse, pi, g)
        if g0 is None:
            g0 = gn
        # forcing term of the inexact step: superlinear (|g| / |g_start|), and no finer than the tolerance needs
        # (a residual of 2-norm tol_abs / 10 leaves the linear model's gradient within the tolerance, entrywise);
        # under the decrement rule at most _DECIDE once the test may pass (CG's g'd approaches lambda^2 from below)
        rtol = min(_FORCING, gn / g0)
        if tol_abs is not None:
            rtol = max(rtol, 0.1 * tol_abs / float(np.linalg.norm(g)))
        # under the decrement rule CG may end at the residual _DECIDE |g|, where that iterate passes the test
        early = (_DECIDE, decrement) if decrement is not None and rtol < _DECIDE else None
        d = prob._project(system.direction(lambda pi=pi: prob.hessian(pi, shifted=True), g, rtol,
                                           op=prob.hessian_op(pi), early=early))
        slope = float(g @ d)
        newton_slope = slope if slope > 0 else None  # the decrement lambda^2 (before any gradient fallback)
        done = decrement is not None and rtol <= _DECIDE and 0 < slope <= decrement
        if not slope > 0:  # no ascent (rounding at the optimum): take the gradient instead
            d, slope = g, float(g @ g)
        t = 1.0
        while True:
            v_new = v + t * d
            f_new, lse_new, pi_new, g_new = prob.evaluate(v_new)
            if f_new >= f + 1e-4 * t * slope or t < 1e-12:
                break
            if t == 1.0 and slope <= _ROUNDING * abs(f):  # the full step's gain is below f's rounding: judged
                if np.max(np.abs(g_new)) < gn:  # by the gradient instead
                    break
            t *= 0.5
        k += 1
        if not f_new >= f and t < 1e-12:  # stalled at rounding: converged if the Newton decrement passed
            trace.append(gn)
            return (v, k, decrement is not None and newton_slope is not None and newton_slope <= decrement,
                    (f, lse, pi, g))
        v, f, lse, pi, g = v_new, f_new, lse_new, pi_new, g_new
        if done:
            trace.append(float(np.max(np.abs(g))))
            return v, k, True, (f, lse, pi, g)


def _lbfgs(prob: _Problem, *, tol_abs: float, max_iter: int, trace: list) -> tuple[np.ndarray, int, bool]:
    from scipy.optimize import minimize

    v = np.zeros(prob.P.shape[0])
    scale = 1.0 / max(tol_abs, 1e-300)  # the objective in units of the tolerance: gtol = 1

    def fun(x):
        f, _, _, g = prob.evaluate(x)
        return -f * scale, -g * scale

    def cb(xk):
        trace.append(float(np.max(np.abs(prob.evaluate(xk)[3]))))

    res = minimize(fun, v, jac=True, method="L-BFGS-B", callback=cb,
                   options={"maxiter": max_iter, "gtol": 1.0, "ftol": 1e-15, "maxcor": 20, "maxls": 50})
    v = res.x
    return v, int(res.nit), bool(np.max(np.abs(prob.evaluate(v)[3])) <= tol_abs)


# ---------------------------------------------------------------------------- the entry point
def infer_rewards(P: LMDP | sp.spmatrix | ArrayLike, transitions: ArrayLike | Sequence[ArrayLike] | sp.spmatrix, *,
                  terminal: ArrayLike | None = None, temperature: float | None = None, form: str = "first-exit",
                  regularization: float = DEFAULT_REGULARIZATION, average_reward: float = 0.0,
                  method: str = "newton", tol: float | None = None, max_iter: int | None = None) -> InverseResult:
    """The maximum-likelihood value and rewards behind observed optimal behaviour (OptV, Dvijotham & Todorov 2010).

    Parameters
    ----------
    P : LMDP, or scipy.sparse matrix or array_like of shape (n, n)
        The known passive dynamics: a row-stochastic matrix, or an :class:`lmdp.LMDP` whose
        ``P``, terminal states and temperature are used (its rewards, and transition rewards,
        are ignored).
    transitions : array_like or sequence of array_like or scipy.sparse matrix
        The observations: an array of shape ``(m, 2)`` of ``(s, s')`` pairs; a sequence of
        trajectories (1-D sequences of states, each giving its consecutive pairs; an array of
        shape ``(k, L)`` is ``k`` trajectories, so that ``(m, 2)`` reads either way); or an
        ``(n, n)`` sparse matrix of counts. Every pair must have ``p(s'|s) > 0``.
    terminal : array_like of bool, shape (n,), optional
        With a matrix ``P`` only: the terminal states of the first-exit form (absorbing rows).
        Default: every absorbing state (``P[s, s] = 1``) in the first-exit form, none in the
        average form.
    temperature : float, optional
        ``V = temperature * v``; default the model's, or 1 with a matrix.
    form : {"first-exit", "average"}
        How the rewards follow from ``V`` (module notes): the first-exit form (terminal states
        have ``r = V``) or the average-cost form (no terminal states).
    regularization : float
        Weight (``> 0``) of the Laplacian penalty
        ``(regularization / 2) sum_s sum_s' p(s'|s) (v(s) - v(s'))^2`` in nats squared, which keeps
        the estimate finite where the data do not reach (module notes). Default 0.1.
    average_reward : float
        Average form only: the optimal average reward the returned rewards are given (the data
        cannot identify it). Default 0.
    method : {"newton", "lbfgs"}
        Newton's method with the sparse Hessian (default), or scipy's L-BFGS-B.
    tol : float, optional
        Stop when the largest entry of the gradient of the penalised log-likelihood, divided
        by the number of observed transitions, is at most ``tol`` (a tight solve: ``1e-12``).
        Default (None): with ``method="newton"``, the statistical rule of the notes below
        (the optimisation error at most about 1% of the sampling error); with ``"lbfgs"``,
        ``tol = 1e-9``.
    max_iter : int, optional
        Most iterations (default 200 Newton steps, 20,000 L-BFGS iterations).

    Returns
    -------
    InverseResult
        ``V``, ``rewards``, ``log_likelihood``, ``n_iter``, ``converged``, ``method``,
        ``seconds``, ``gradient_norm``, ``counts``, ``policy``, ``to_lmdp()``.

    Raises
    ------
    ValueError
        For no observations, a state out of range, an observed pair with ``p(s'|s) = 0`` (the
        first five named), a terminal state that is not absorbing, terminal states in the
        average form, none in the first-exit form, or a bad parameter.
    TypeError
        For observations that are not integer states, or ``terminal`` with an LMDP.

    Notes
    -----
    The log-likelihood of (3.1.13) in ``v = V / T`` is concave; with the counts it is
    ``a . v - n . log(P exp(v))`` (module notes), ``O(nnz(P))`` per evaluation; Newton's
    Hessian has the pattern of ``P^T P``. ``V`` is unique up to one additive constant per
    weakly connected component of ``P`` and returned with ``max V = 0`` on each. First-exit
    rewards of non-terminal states do not depend on that constant; terminal rewards do (they
    are identified up to one common constant); states the data do not reach get the
    penalty's harmonic interpolation of their neighbours. The default stopping rule leaves an
    optimisation error of at most 1% of the sampling error of ``V`` in the metric of the Fisher
    information (module notes, "Stopping rule"); pass ``tol=1e-12`` for the maximum to rounding.

    References
    ----------
    .. [1] K. Dvijotham, E. Todorov, "Inverse optimal control with linearly-solvable MDPs",
       ICML 2010.

    Examples
    --------
    A two-state chain with a terminal state: from 0 the agent moved on 3 times of 4, where
    the passive dynamics move on half the time, so ``pi(1|0) = 1 / (1 + exp(v0 - v1)) = 3/4``:

    >>> import numpy as np, lmdp
    >>> P = np.array([[0.5, 0.5], [0.0, 1.0]])
    >>> res = lmdp.infer_rewards(P, [[0, 1], [0, 1], [0, 1], [0, 0]], regularization=1e-9, tol=1e-12)
    >>> res.converged, bool(np.isclose(res.V[0] - res.V[1], -np.log(3), atol=1e-6))
    (True, True)
    >>> bool(np.allclose(lmdp.solve(res.to_lmdp()).V, res.V))
    True
    """
    t0 = time.perf_counter()
    if method not in INVERSE_METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(INVERSE_METHODS)}")
    if isinstance(tol, str):
        raise TypeError(f"tol must be a positive number or None, got {tol!r} (str)")
    if tol is not None:
        tol = check_tol("tol", tol)
    elif method == "lbfgs":
        tol = _LBFGS_TOL
    lam = check_number("regularization", regularization, 0.0, np.inf, lo_open=True, kind="a positive number",
                       rule="a positive finite number")
    if not np.isfinite(lam):
        raise ValueError(f"regularization must be a positive finite number, got {regularization!r}")
    c_avg = check_number("average_reward", average_reward, -np.inf, np.inf)
    if not np.isfinite(c_avg):
        raise ValueError(f"average_reward must be finite, got {average_reward!r}")
    iters = _DEFAULT_MAX_ITER[method] if max_iter is None else check_count("max_iter", max_iter, 1)
    M, term, tau = _passive(P, terminal, temperature, form)
    n = M.shape[0]
    if sp.issparse(transitions):
        c = _counts_from_matrix(M, transitions)
    else:
        c = _counts(M, *_pairs(transitions, n))
    m_total = float(c.sum())
    if m_total == 0:
        raise ValueError("no transitions observed: the count matrix is empty")
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(M.indptr))
    logp = np.log(M.data)
    a = np.bincount(M.indices, weights=c, minlength=n)
    nd = np.bincount(rows, weights=c, minlength=n)
    labels, n_comp = _weak_components(M)
    prob = _Problem(M, logp, rows, c, a, nd, lam, None, labels, int(n_comp))
    trace: list = []
    ident = np.zeros(n, dtype=bool)  # the possible successors of the observed sources: the states in l(v)
    ident[M.indices[nd[rows] > 0]] = True
    tol_abs = None if tol is None else tol * m_total
    if method == "newton":
        decrement = _DECREMENT * max(int(ident.sum()), 1) if tol is None else None
        v, k, ok, (f, lse, pi, g) = _newton(prob, tol_abs=tol_abs, decrement=decrement, max_iter=iters, trace=trace)
    else:
        v, k, ok = _lbfgs(prob, tol_abs=tol_abs, max_iter=iters, trace=trace)
        f, lse, pi, g = prob.evaluate(v)
    # the constant of each component: max V = 0. The objective, the policy and the gradient do not change (the
    # successors of a state share its component, and arrivals and departures balance on each), lse(s) moves with v
    top = _component_max(v, labels, n_comp)
    v = v - top[labels]
    lse = lse - top[labels]
    gn = float(np.max(np.abs(g)))
    penalty = prob.penalty(v)
    loglik = f + penalty + float(c @ logp)
    V = tau * v
    r = tau * (v - lse)
    if form == "average":
        r = r + c_avg
    else:
        r[term] = V[term]
        if isinstance(P, LMDP):
            reach = P.reaches_terminal
        else:
            from ._kernels import reverse_reach

            reach = reverse_reach(M.indptr, M.indices, term.copy(), np.ones(n, dtype=np.bool_))
        stuck = ~reach  # no first-exit value: V = -inf, never entered (3.1.13 keeps p there)
        V[stuck] = -np.inf
        r[stuck] = -np.inf
    for arr in (V, r):
        arr.setflags(write=False)
    observed = (nd > 0) | (a > 0)
    dep, arr_ = nd.astype(np.int64), a.astype(np.int64)
    dep.setflags(write=False)
    arr_.setflags(write=False)
    counts = ObservedCounts(n_transitions=int(m_total), n_pairs=int(np.count_nonzero(c)), departures=dep,
                            arrivals=arr_, n_sources=int(np.count_nonzero(nd)), n_identified=int(ident.sum()),
                            n_unobserved=int(n - observed.sum()))
    tr = np.asarray(trace, dtype=np.float64)
    tr.setflags(write=False)
    return InverseResult(P=M, terminal=term, temperature=tau, form=form, V=V, rewards=r,
                         average_reward=c_avg if form == "average" else None, log_likelihood=loglik,
                         penalty=penalty, regularization=lam, n_iter=k,
                         converged=ok if tol is None else bool(gn <= tol_abs),
                         method=method, seconds=time.perf_counter() - t0, gradient_norm=gn, trace=tr, counts=counts)
