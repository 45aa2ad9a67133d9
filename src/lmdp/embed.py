"""Embedding a traditional MDP in an LMDP, and decoding the LMDP's policy into actions.

Todorov (2009, "Efficient computation of optimal actions", section "Embedding of
traditional MDPs") replaces every state's action set by the LMDP's continuous choice of a
next-state distribution ``u(.|s)``, at the price ``q(s) + KL(u || p(.|s))``. The embedding
picks the passive dynamics ``p`` and state costs ``q`` so that each MDP action, seen as the
control ``u = p_a = P(.|s, a)``, costs exactly what it costs in the MDP:

.. math::  q(s) + \\mathrm{KL}(p_a \\,\\|\\, p(\\cdot|s)) = \\ell(s, a) \\quad \\text{for every action } a.  \\tag{E1}

(with temperature ``tau``, ``q(s) + tau KL(p_a || p) = l(s, a)``). The LMDP is then a relaxation of the MDP (every MDP action is a feasible control at the same
cost), solved by one linear system, and its policy is mapped back to actions by
:func:`decode`. :func:`lmdp.planning.evaluate_policy` gives the exact value of the decoded policy on the MDP.
By default :func:`embed` chooses ``tau`` from the MDP's rewards (a short search, see its notes),
and :func:`decode` warns (:class:`EmbeddingWarning`) when its policy is far from the MDP optimum.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from numba import njit

from ._kernels import row_logsumexp
from ._validate import check_mdp, check_number
from ._validate import first as _first
from .mdp import MDP
from .model import LMDP
from .planning import evaluate_policy as _evaluate_policy
from .planning import policy_iteration, value_iteration
from .solve import Solution, solve

__all__ = ["EmbeddingReport", "EmbeddingWarning", "embed", "decode"]

#: Passive log-probabilities below this (``exp`` would be subnormal or 0) are carried by
#: transition rewards on a uniform passive row instead (see :func:`embed`, notes).
LOG_FLOOR = -700.0
#: Relative cut-off of singular values in the per-state least-squares problems.
RCOND = 1e-10
#: :func:`decode` warns (:class:`EmbeddingWarning`) when the decoded policy's value at the start
#: states falls short of the MDP's optimum by more than this fraction of ``|optimum|``.
DECODE_RTOL = 0.05
#: ``temperature="auto"``: rungs from the MDP's reward range down this many decades,
LADDER_DECADES = 6
#: this many rungs a decade,
LADDER_PER_DECADE = 2
#: then this many refinements around the best rung, each at half the previous spacing.
LADDER_REFINE = 3


from .errors import EmbeddingWarning  # noqa: E402,F401  (defined in lmdp.errors)


@njit(cache=True, nogil=True)
def _square_solve(D, b, c):
    """``D c = -b`` for square ``D`` by Gaussian elimination with partial pivoting; False (and
    ``c`` undefined) when a pivot is below ``1e-10``, i.e. ``D`` is (nearly) singular."""
    n = b.size
    M = D.copy()
    x = -b
    for col in range(n):
        piv = col
        big = abs(M[col, col])
        for r in range(col + 1, n):
            if abs(M[r, col]) > big:
                big = abs(M[r, col])
                piv = r
        if big <= 1e-10:
            return False
        if piv != col:
            for k in range(n):
                tmp = M[col, k]
                M[col, k] = M[piv, k]
                M[piv, k] = tmp
            tmp = x[col]
            x[col] = x[piv]
            x[piv] = tmp
        for r in range(col + 1, n):
            f = M[r, col] / M[col, col]
            if f != 0.0:
                for k in range(col, n):
                    M[r, k] -= f * M[col, k]
                x[r] -= f * x[col]
    for r in range(n - 1, -1, -1):
        acc = x[r]
        for k in range(r + 1, n):
            acc -= M[r, k] * c[k]
        c[r] = acc / M[r, r]
    return True


@njit(cache=True, nogil=True)
def _embed_states(indptr, indices, data, A, uptr, uind, cost, terminal, prune, logp, qt, resid, scale, dominated):
    """Solve (E1) state by state on the union support ``uptr/uind`` (see :func:`embed`, notes).

    ``cost[s * A + a] = l(s, a) / temperature``. Writes ``logp`` (log passive, aligned with
    ``uind``), ``qt = q / temperature``, ``resid`` (max over the kept actions of
    ``|q + KL - l|``, over temperature), ``scale`` (max over actions of ``|l| / temperature``)
    and ``dominated`` (actions dropped because another one has the same transition and a lower
    cost; only with ``prune``).
    """
    S = uptr.size - 1
    pos = np.full(S, -1, np.int64)
    for s in range(S):
        start = uptr[s]
        K = uptr[s + 1] - start
        dominated[s] = 0
        if terminal[s]:
            for k in range(start, start + K):
                logp[k] = 0.0
            qt[s] = 0.0
            resid[s] = 0.0
            scale[s] = 0.0
            continue
        for k in range(K):
            pos[uind[start + k]] = k
        Dall = np.zeros((A, K))
        ball = np.empty(A)
        mx = 0.0
        for a in range(A):
            row = s * A + a
            h = 0.0
            for t in range(indptr[row], indptr[row + 1]):
                p = data[t]
                if p > 0.0:
                    Dall[a, pos[indices[t]]] += p
                    h -= p * np.log(p)
            ball[a] = cost[row] + h  # b_a = l_a + H(p_a): q - sum_j p_a(j) m_j = b_a
            if abs(cost[row]) > mx:
                mx = abs(cost[row])
        scale[s] = mx
        keep = np.ones(A, np.bool_)
        if prune:
            for a in range(A):
                ca = cost[s * A + a]
                for a2 in range(A):
                    if a2 == a:
                        continue
                    c2 = cost[s * A + a2]
                    if c2 > ca or (c2 == ca and a2 > a):
                        continue
                    same = True
                    for k in range(K):
                        if abs(Dall[a, k] - Dall[a2, k]) > 1e-13:
                            same = False
                            break
                    if same:
                        keep[a] = False
                        if c2 < ca:
                            dominated[s] += 1
                        break
        Ak = 0
        for a in range(A):
            if keep[a]:
                Ak += 1
        D = np.empty((Ak, K))
        b = np.empty(Ak)
        c = np.empty(K)
        i = 0
        for a in range(A):
            if keep[a]:
                D[i, :] = Dall[a, :]
                b[i] = ball[a]
                i += 1
        if Ak == K and K > 1 and _square_solve(D, b, c):
            # as many independent actions as successors: the unique solution of D c = -b
            cmax = c.max()
            acc = 0.0
            for k in range(K):
                acc += np.exp(c[k] - cmax)
            lse = cmax + np.log(acc)
            for k in range(K):
                logp[start + k] = c[k] - lse
            q = -lse
        else:
            w = np.zeros(K)
            if K > 1 and Ak > 1:
                # centre over actions: the common offset t of c = w + t 1 drops out (D 1 = 1)
                Dc = np.empty((Ak, K))
                for k in range(K):
                    cm = 0.0
                    for a in range(Ak):
                        cm += D[a, k]
                    cm /= Ak
                    for a in range(Ak):
                        Dc[a, k] = D[a, k] - cm
                bm = 0.0
                for a in range(Ak):
                    bm += b[a]
                bm /= Ak
                rhs = np.empty(Ak)
                for a in range(Ak):
                    rhs[a] = bm - b[a]
                w = np.linalg.lstsq(Dc, rhs, RCOND)[0]
            # t = -mean_a (b_a + (D w)_a): least squares in the offset
            tsum = 0.0
            for a in range(Ak):
                acc = b[a]
                for k in range(K):
                    acc += D[a, k] * w[k]
                tsum += acc
            t = -tsum / Ak
            wmax = w.max()
            acc = 0.0
            for k in range(K):
                acc += np.exp(w[k] - wmax)
            lse = wmax + np.log(acc)
            for k in range(K):
                logp[start + k] = w[k] - lse  # m = c + q with sum_j exp(m_j) = 1
            q = -t - lse
        qt[s] = q
        r = 0.0
        for a in range(Ak):
            acc = q - b[a]
            for k in range(K):
                acc -= D[a, k] * logp[start + k]
            if abs(acc) > r:
                r = abs(acc)
        resid[s] = r
        for k in range(K):
            pos[uind[start + k]] = -1


@njit(cache=True, nogil=True)
def _decode_kl(indptr, indices, data, A, reward, lptr, lind, loglam, u, terminal, action, kl_out):
    """Per state, the action minimising ``KL(p_a || u*)`` with ``log u*`` computed in log form;
    ties (actions with the same transition) go to the larger reward, then the lower index."""
    S = lptr.size - 1
    logu = np.full(S, -np.inf)
    for s in range(S):
        action[s] = 0
        kl_out[s] = 0.0
        if terminal[s]:
            continue
        mx, acc = row_logsumexp(lptr[s], lptr[s + 1], loglam, np.zeros(0), lind, u, 1.0, -np.inf)
        if mx > -np.inf:
            lse = mx + np.log(acc)
            for k in range(lptr[s], lptr[s + 1]):
                logu[lind[k]] = loglam[k] + u[lind[k]] - lse
        best = np.inf
        best_r = -np.inf
        best_a = -1
        best_mass = -1.0
        mass_a = 0
        for a in range(A):
            row = s * A + a
            kl = 0.0
            mass = 0.0
            for t in range(indptr[row], indptr[row + 1]):
                p = data[t]
                if p <= 0.0:
                    continue
                lu = logu[indices[t]]
                if lu == -np.inf:
                    kl = np.inf
                else:
                    kl += p * (np.log(p) - lu)
                    mass += p
            tie = kl < np.inf and abs(kl - best) <= 1e-12 * (1.0 + abs(kl))
            if (kl < best and not tie) or (tie and reward[row] > best_r):
                best = kl
                best_r = reward[row]
                best_a = a
            if mass > best_mass:
                best_mass = mass
                mass_a = a
        if best_a < 0:  # every action leaves the support of u*: most mass inside it
            best_a = mass_a
        action[s] = best_a
        kl_out[s] = best
        for k in range(lptr[s], lptr[s + 1]):
            logu[lind[k]] = -np.inf


@dataclass(frozen=True, eq=False)
class EmbeddingReport:
    """What :func:`embed` did, state by state, and how to read the LMDP's values.

    Attributes
    ----------
    state_cost : ndarray, shape (S,)
        The embedded state costs ``q(s)`` of (E1) in reward units (0 on terminal states).
        The LMDP's state rewards are ``-q(s) + offset``.
    residual : ndarray, shape (S,)
        ``max_a |q(s) + temperature * KL(p_a || p(.|s)) - l(s, a)|``, the largest violation of
        (E1) over the actions of ``s`` that are not dominated (0 on terminal states).
    exact : ndarray of bool, shape (S,)
        ``residual <= tol * (1 + max_a |l(s, a)|)``: every action of ``s`` is a feasible control of
        the LMDP at exactly its MDP cost (a dominated one at its cheaper twin's).
    support_size : ndarray of int, shape (S,)
        Size of the union of the actions' supports (the passive row's support).
    dominated : ndarray of int, shape (S,)
        Actions left out of (E1) because another action has the same transition and a lower
        cost (``prune_dominated``); for them ``q + tau KL(p_a || p)`` is the cheaper twin's cost.
    terminal : ndarray of bool, shape (S,)
        The MDP's terminal states.
    discount : float or None
        What to pass to :func:`lmdp.solve` as ``discount``: the MDP's ``gamma`` when it is below
        1, None for the first-exit (undiscounted) problem.
    offset : float
        Constant added to every non-terminal reward (and ``offset / (1 - gamma)`` to the
        terminal ones) so that the LMDP, whose constructor checks the first-exit problem, accepts
        a discounted embedding with non-negative state rewards. It shifts every value by
        ``offset / (1 - gamma)`` and changes no policy; 0 when not needed.
    temperature : float
        The LMDP's temperature ``tau``: (E1) reads ``q + tau KL = l``.
    rescaled : ndarray of int
        States whose passive row has probabilities below ``exp(-700)``: the LMDP stores a
        uniform passive row there and carries ``tau * log(p / uniform)`` as transition
        rewards, which is the same LMDP (3.2.4) without underflow.
    seconds : float
        Wall-clock time of :func:`embed` (with ``temperature="auto"``, of the whole search).
    tol : float
        The tolerance behind ``exact``.
    search : tuple of (float, float)
        ``temperature="auto"``: the ``(temperature, value)`` pairs tried, in order, where
        ``value`` is the decoded policy's value at the start states (``nan`` where that
        temperature gives no embedding, e.g. an unbounded first-exit LMDP). Empty when the
        temperature was given.
    decoded_value : float
        ``temperature="auto"``: the value at the start states of the policy decoded at the
        chosen temperature (``rule="kl"``); ``nan`` when the temperature was given.
    optimal_value : float
        ``temperature="auto"``: the MDP's optimal value at the start states; ``nan`` when the
        temperature was given.
    """

    state_cost: np.ndarray = field(repr=False)
    residual: np.ndarray = field(repr=False)
    exact: np.ndarray = field(repr=False)
    support_size: np.ndarray = field(repr=False)
    dominated: np.ndarray = field(repr=False)
    terminal: np.ndarray = field(repr=False)
    discount: float | None
    offset: float
    temperature: float
    rescaled: np.ndarray = field(repr=False)
    seconds: float
    tol: float
    search: tuple = ()
    decoded_value: float = float("nan")
    optimal_value: float = float("nan")

    @property
    def inexact(self) -> np.ndarray:
        """Non-terminal states where (E1) cannot hold for every action (least-squares fit)."""
        return np.flatnonzero(~self.exact & ~self.terminal)

    @property
    def single_successor(self) -> np.ndarray:
        """Non-terminal states whose actions all lead to one state: ``p`` is that point mass,
        every KL is 0 and ``q`` is the cheapest action's cost (the mean without pruning)."""
        return np.flatnonzero((self.support_size == 1) & ~self.terminal)

    @property
    def max_residual(self) -> float:
        """The largest residual of (E1) over all states."""
        return float(self.residual.max(initial=0.0))

    def value(self, solution: Solution) -> np.ndarray:
        """The LMDP's optimal value in the MDP's convention (terminal states worth 0).

        ``solution.V - offset / (1 - gamma)``; an upper bound of the MDP's optimal value where
        every state is exact (the LMDP may also mix the actions' transitions, and more).

        Parameters
        ----------
        solution : Solution
            The solution of the embedded LMDP.

        Returns
        -------
        ndarray, shape (S,)
        """
        if self.offset == 0.0:
            return np.array(solution.V)
        return np.asarray(solution.V) - self.offset / (1.0 - float(self.discount))

    def __repr__(self) -> str:
        n = int((~self.terminal).sum())
        return (
            f"EmbeddingReport(states={self.terminal.size}, inexact={self.inexact.size}/{n}, "
            f"single_successor={self.single_successor.size}, dominated={int(self.dominated.sum())}, "
            f"max_residual={self.max_residual:.3g}, "
            f"discount={self.discount}, offset={self.offset:g}, rescaled={self.rescaled.size}, "
            f"temperature={self.temperature:.4g}"
            + (f" (auto: {len(self.search)} tried, decoded {self.decoded_value:.4g}, optimal {self.optimal_value:.4g})"
               if self.search else "")
            + f", seconds={self.seconds:.4g})"
        )


def embed(mdp: MDP, *, temperature: float | str = "auto", tol: float = 1e-9, prune_dominated: bool = True,
          start: int | Sequence[int] | np.ndarray | None = None,
          return_report: bool = False) -> LMDP | tuple[LMDP, EmbeddingReport]:
    """Embed an MDP in an LMDP (Todorov 2009): passive dynamics and state costs per state.

    Parameters
    ----------
    mdp : MDP
        The MDP; its expected rewards ``R(s, a)`` become the costs ``l(s, a) = -R(s, a)``.
    temperature : float or "auto", optional
        The LMDP's temperature ``tau`` (KL is priced ``tau`` reward units per nat). Default
        ``"auto"``: chosen from the MDP's reward scale by a short search that embeds, solves and
        decodes at a few temperatures and keeps the one whose decoded policy is best (see the
        notes, *Temperature*). A number embeds at that temperature only (no search, no solve);
        ``temperature=1`` is the former default.
    tol : float, optional
        A state is *exact* when ``residual <= tol * (1 + max_a |l(s, a)|)``. Default 1e-9.
    prune_dominated : bool, optional
        Leave out of (E1) every action whose transition equals another action's and costs more
        (a wall bump with a penalty, Taxi's illegal pick-up): it is never strictly optimal, and
        its cheaper twin offers the same transition. Default True; False fits every action.
    start : int, array_like of int, or array_like of float with shape (S,), optional
        Where ``temperature="auto"`` compares decoded policies: one state, several states (equal
        weights) or a distribution over states (gymnasium's,
        :func:`lmdp.interop.start_distribution`). Default: every non-terminal state (that can
        end, undiscounted) with equal weight. Checked but unused when the temperature is given.
    return_report : bool, optional
        Also return an :class:`EmbeddingReport`.

    Returns
    -------
    LMDP, or (LMDP, EmbeddingReport)
        The LMDP on the same states and terminal states. Solve it with
        ``lmdp.solve(model, discount=report.discount)`` (``discount=mdp.discount`` if below 1).

    Raises
    ------
    TypeError
        For an ``mdp`` that is not an :class:`MDP`, or a temperature or tolerance that is not a
        number.
    ValueError
        For a bad temperature, tolerance or ``start``, or an undiscounted MDP whose embedding is
        an unbounded first-exit LMDP (see the notes; with ``temperature="auto"``, at every
        temperature tried).

    Notes
    -----
    *The equations* (Todorov 2009, "Embedding of traditional MDPs"). For a non-terminal state
    ``s`` let ``J`` be the union of the actions' supports, ``D[a, j] = P(j|s, a)`` on ``J`` (rows
    sum to 1) and ``m_j = log p(j|s)``. (E1) divided by ``tau`` is linear in ``(q, m)``:

    .. math::  q - \\sum_j D_{aj} m_j = b_a, \\qquad b_a = \\ell(s, a)/\\tau + H(p_a),  \\tag{E2}

    with the entropy ``H(p_a) = -sum_j D_aj log D_aj`` (``0 log 0 = 0``). With ``c = m - q 1``
    and ``D 1 = 1`` this is ``D c = -b``; the normalisation ``sum_j exp(m_j) = 1`` then fixes
    ``q = -log sum_j exp(c_j)`` and ``m = c + q`` (Todorov's construction).

    *Which solution.* ``D c = -b`` has ``|A|`` equations in ``|J|`` unknowns. Writing
    ``c = w + t 1`` with ``w`` orthogonal to ``1``, the offset ``t`` enters every equation
    equally, so we solve the action-centred system ``(D - 1 mean(D)) w = mean(b) - b`` by
    minimum-norm least squares (LAPACK ``gelsd``) and set ``t = -mean(b + D w)``. This gives
    the least-squares solution of (E2) when it is over-determined (more independent actions
    than successors: the state is *inexact*, ``residual`` says by how much) and, when it is
    under-determined (fewer actions than successors), the solution whose ``log p`` is
    flattest (``||w||`` minimal), i.e. passive dynamics as close to uniform as the actions
    allow. Unlike the minimum-norm ``c`` (``pinv(D) @ -b``), this choice does not depend on the
    cost level: adding a constant to every ``l(s, .)`` adds it to ``q(s)`` and leaves ``p``
    unchanged. A state whose actions all lead to one state gets ``p = 1`` there and ``q`` the
    cheapest cost (the mean without ``prune_dominated``). Each state is a tiny dense problem;
    a compiled loop solves them all (a 118 x 118 grid, 13,924 states, in well under a second).

    *Dominated actions.* Two actions with the same transition but different costs make (E2)
    inconsistent (``q`` would need two values), though only the cheaper one can be optimal.
    With ``prune_dominated`` the dearer one is left out, so such states (CliffWalking's wall
    bumps next to the cliff, Taxi's illegal pick-ups and drop-offs) stay exact; the LMDP then
    offers that transition at the cheaper cost, as the MDP does.

    *Rewards and terminal states.* MDP rewards ``R(s, a, s')`` are folded into the expected
    reward ``R(s, a) = sum_s' P(s'|s, a) R(s, a, s')``, which is all the Bellman equation sees;
    terminal states stay terminal (absorbing) with reward 0, the MDP's convention.

    *Discount.* (E1) matches the immediate cost of each action, so an MDP with ``gamma < 1``
    maps to the discounted LMDP (3.1.22), ``V = r + max_u [-tau KL(u||p) + gamma E_u V]``: solve
    with ``discount=gamma``. The LMDP's state rewards ``-q(s) = R(s, a) + tau KL(p_a||p)`` are at
    least every action's reward and may be positive even where every MDP reward is negative
    (or zero, as in FrozenLake): the passive walk is rewarded for not committing to an
    action. Undiscounted, that makes the first-exit LMDP unbounded unless the step costs
    outweigh the KL terms; this raises a ValueError (use ``discount < 1`` or a smaller
    temperature: a deterministic MDP whose actions all cost ``c``, with ``K`` successors per
    state, embeds with ``q = c - tau log K``, a negative LMDP reward iff ``tau < c / log K``). Discounted, the
    value is finite; since the :class:`LMDP` constructor checks the first-exit problem, the
    rewards are then shifted by a constant ``offset`` (see :class:`EmbeddingReport`), which
    changes no policy.

    *Temperature.* ``tau`` prices a nat of control in reward units. The relaxation is loose
    where ``tau KL(p_a || p)`` is large against the task's rewards: with ``tau = 1`` (Todorov's
    choice in cost units, and this function's default before ``"auto"``) the "indecision
    reward" summed over the horizon outweighs FrozenLake's goal (reward 1) and the paper grid's,
    and the decoded policy never arrives (FrozenLake 4x4 at ``gamma = 0.95``: value 0 against
    the optimum 0.1805). As ``tau -> 0`` a deterministic MDP's LMDP tends to the MDP itself
    (every successor can be chosen at its action's cost), and the decoded policy becomes
    optimal; for stochastic MDPs the LMDP stays optimistic (it can avoid an outcome that every
    action risks), and the decoded policy's value is not monotone in ``tau`` (FrozenLake 4x4 at
    ``gamma = 0.99`` decodes best for ``tau`` in about 0.03-0.06 and worse below).

    So ``temperature="auto"`` searches. With ``r`` the range ``max R - min R`` of the expected
    rewards ``R(s, a)`` over the non-terminal states (``max |R|`` if that is 0, and 1 if both
    are), it tries ``tau_k = r 10^(-k/2)`` for ``k = 0, 1, ..., 12`` (half-decade rungs from
    ``r`` down six decades: ``LADDER_PER_DECADE``, ``LADDER_DECADES``), largest first. At each
    it solves the LMDP (:func:`lmdp.solve`, ``discount=`` the MDP's when below 1), decodes
    (``rule="kl"``) and evaluates the policy exactly (:func:`lmdp.planning.evaluate_policy`). It stops at the
    first temperature whose policy is optimal on the MDP (greedy on its own value, to ``1e-9``
    relative). Otherwise it keeps the temperature whose policy has the largest value at
    ``start`` and refines around the best so far three times (``LADDER_REFINE``), at
    ``tau 10^(+-1/4)``, then ``10^(+-1/8)``, then ``10^(+-1/16)``: the decoded value is a step
    function of ``tau``, and the good steps can be narrow (FrozenLake 8x8 at ``gamma = 0.99``:
    2.8 % short of the optimum at ``tau = 0.028``, 8 % at ``0.033``, nothing at ``0.045``). Ties
    go to the larger temperature, or to a policy optimal everywhere; temperatures whose embedding
    is an unbounded first-exit LMDP are skipped. Scaling every reward by ``c > 0`` scales every
    temperature tried by ``c`` and changes no decoded policy (the embedding at ``c tau`` of
    ``c R`` is the one at ``tau`` of ``R``, its values times ``c``). It costs at most 19
    embed-solve-decode-evaluate rounds (often a few) and, when no rung is optimal, one policy
    iteration (started from the best policy) for the optimum; pass a number to embed once. The
    report's ``search``, ``decoded_value`` and ``optimal_value`` say what it found.
    ``benchmarks/bench_embed.py`` compares it with fixed temperatures.

    Whatever the temperature, :func:`decode` warns (:class:`EmbeddingWarning`) when the policy
    it returns is more than ``DECODE_RTOL`` (5 %) short of the MDP's optimum at the start states.

    References
    ----------
    .. [1] E. Todorov, "Efficient computation of optimal actions", PNAS 106(28):11478-11483
       (2009), section "Embedding of traditional MDPs".

    Examples
    --------
    One state, two actions to two terminal states, costs 1 and 2 (rewards -1 and -2):
    (E1) gives ``p = (e/(1+e), 1/(1+e))`` towards the cheaper one and ``q = 1 - log(1 + e^-1)``.

    >>> import numpy as np, lmdp
    >>> P = [np.array([[0, 1, 0], [0, 1, 0], [0, 0, 1.]]), np.array([[0, 0, 1], [0, 1, 0], [0, 0, 1.]])]
    >>> mdp = lmdp.MDP(P, R=[[-1.0, -2.0], [0, 0], [0, 0]], terminal=[False, True, True])
    >>> model, rep = embed(mdp, temperature=1.0, return_report=True)
    >>> model.P[0].toarray().round(4), round(-float(model.rewards[0]), 4), rep.inexact.tolist()
    (array([[0.    , 0.7311, 0.2689]]), 0.6867, [])

    The default searches; here its first rung, the reward range 1, already decodes optimally:

    >>> rep = embed(mdp, return_report=True)[1]
    >>> rep.temperature, rep.search, rep.decoded_value == rep.optimal_value
    (1.0, ((1.0, -1.0),), True)
    """
    t0 = time.perf_counter()
    mdp = check_mdp(mdp, "embed")
    tol = check_number("tol", tol, 0.0, np.inf, lo_open=True)
    if not np.isfinite(tol):
        raise ValueError(f"tol must be a positive finite number, got {tol!r}")
    if isinstance(temperature, str):
        if temperature != "auto":
            raise ValueError(f"temperature must be a positive finite number or 'auto', got {temperature!r}")
        d0 = _start_weights(mdp, start)
        model, rep = _search(mdp, d0, tol, bool(prune_dominated))
    else:
        tau = check_number("temperature", temperature, 0.0, np.inf, lo_open=True)
        if not np.isfinite(tau):
            raise ValueError(f"temperature must be a positive finite number or 'auto', got {temperature!r}")
        if start is not None:
            _start_weights(mdp, start)  # checked, though only the search uses it
        model, rep = _embed_at(mdp, tau, tol, bool(prune_dominated))
    rep = replace(rep, seconds=time.perf_counter() - t0)
    return (model, rep) if return_report else model


def _embed_at(mdp: MDP, tau: float, tol: float, prune_dominated: bool) -> tuple[LMDP, EmbeddingReport]:
    """The embedding at one temperature (the body of :func:`embed`)."""
    t0 = time.perf_counter()
    S, A, g = mdp.n_states, mdp.n_actions, mdp.discount
    st = mdp.P_stack
    U = mdp.union_graph()
    terminal = mdp.terminal
    cost = np.ascontiguousarray((-mdp.R / tau).ravel())
    logp = np.empty(U.nnz)
    qt = np.empty(S)
    resid = np.empty(S)
    scale = np.empty(S)
    dominated = np.empty(S, np.int64)
    _embed_states(st.indptr.astype(np.int64), st.indices.astype(np.int64), st.data, A,
                  U.indptr.astype(np.int64), U.indices.astype(np.int64), cost, terminal, bool(prune_dominated),
                  logp, qt, resid, scale, dominated)
    support = np.diff(U.indptr)
    # passive rows: exp(m) where representable, else uniform + transition rewards tau (m + log K)
    row_of = np.repeat(np.arange(S), support)
    row_min = np.minimum.reduceat(logp, U.indptr[:-1]) if U.nnz else np.zeros(0)
    low = (row_min < LOG_FLOOR) & ~terminal
    data = np.exp(logp)
    TR = None
    if low.any():
        on = low[row_of]
        logK = np.log(support.astype(np.float64))[row_of]
        data[on] = np.exp(-logK[on])
        tr = np.where(on, tau * (logp + logK), 0.0)
        TR = sp.csr_matrix((tr, U.indices.copy(), U.indptr.copy()), shape=(S, S))
        TR.eliminate_zeros()
    data /= np.bincount(row_of, weights=data, minlength=S)[row_of]
    P = sp.csr_matrix((data, U.indices.copy(), U.indptr.copy()), shape=(S, S))
    state_cost = np.where(terminal, 0.0, tau * qt)
    rewards = -state_cost
    offset = 0.0
    N = ~terminal
    # (transition rewards need no shift: exp(TR / tau) * P sums to 1 on every row)
    if g < 1.0 and N.any() and rewards[N].max() >= 0.0:
        # the discounted value is finite, but the LMDP constructor checks the first-exit problem
        offset = -float(rewards[N].max()) - tau
        rewards = np.where(N, rewards + offset, offset / (1.0 - g))
    try:
        model = LMDP(P, rewards, terminal, temperature=tau, transition_rewards=TR)
    except ValueError as exc:
        if g < 1.0 or "singular system" not in str(exc):
            raise
        pos = np.flatnonzero(N & (rewards >= 0))
        raise ValueError(
            "the undiscounted embedding is an unbounded first-exit LMDP: its state rewards "
            "-q(s) = R(s, a) + temperature * KL(p_a || p) are >= 0 in "
            f"{pos.size} non-terminal states (first: {_first(pos)}), so the passive walk earns reward forever; "
            "embed a discounted MDP (discount < 1), use a smaller temperature, or give the MDP larger step costs "
            f"(LMDP said: {exc})"
        ) from None
    residual = tau * resid
    exact = residual <= tol * (1.0 + tau * scale)
    exact[terminal] = True
    rescaled = np.flatnonzero(low)
    for arr in (state_cost, residual, exact, support, dominated, rescaled):
        arr.setflags(write=False)
    rep = EmbeddingReport(
        state_cost=state_cost, residual=residual, exact=exact, support_size=support, dominated=dominated,
        terminal=terminal, discount=g if g < 1.0 else None, offset=offset, temperature=tau, rescaled=rescaled,
        seconds=time.perf_counter() - t0, tol=tol,
    )
    return model, rep


# ---------------------------------------------------------------------------- temperature search
def _start_weights(mdp: MDP, start) -> np.ndarray:
    """``start`` as weights over the states summing to 1 (all 0 when no state qualifies)."""
    S = mdp.n_states
    if start is None:
        live = ~mdp.terminal & ~mdp.dead
        n = int(live.sum())
        return live / n if n else np.zeros(S)
    what = (f"start must be a state index, an array of state indices in [0, {S}) or a distribution over "
            f"the {S} states")
    if isinstance(start, (bool, np.bool_)):
        raise ValueError(f"{what}, got {start!r}")
    try:
        arr = np.asarray(start)
    except (TypeError, ValueError):
        raise ValueError(f"{what}, got {start!r}") from None
    if arr.dtype.kind in "iu":
        idx = arr.ravel().astype(np.int64)
        if idx.size == 0 or idx.min() < 0 or idx.max() >= S:
            raise ValueError(f"{what}, got {start!r}")
        w = np.bincount(idx, minlength=S).astype(np.float64)
        return w / w.sum()
    if arr.dtype.kind == "f" and arr.shape == (S,):
        if not np.all(np.isfinite(arr)) or arr.min() < 0 or arr.sum() <= 0:
            raise ValueError("a start distribution must be finite and non-negative, with a positive sum")
        return arr / arr.sum()
    raise ValueError(f"{what}, got an array of shape {arr.shape} and dtype {arr.dtype}")


def _at(d0: np.ndarray, V: np.ndarray) -> float:
    """``d0 . V`` over the support of ``d0`` (so that ``0 * -inf`` elsewhere does not count)."""
    m = d0 > 0
    if not m.any():
        return 0.0
    with np.errstate(invalid="ignore"):
        return float(d0[m] @ V[m])


def _is_optimal(mdp: MDP, V: np.ndarray) -> bool:
    """Whether a policy of value ``V`` is optimal: no action improves on ``V`` by more than ``1e-9``
    relative (exact for discounted MDPs; undiscounted, for policies of finite value)."""
    live = ~mdp.terminal & ~mdp.dead
    if not live.any():
        return True
    Vl = V[live]
    if not np.all(np.isfinite(Vl)):
        return False
    with np.errstate(invalid="ignore"):
        Q = mdp.q_values(V)
    gain = np.nanmax(Q[live], axis=1) - Vl
    return bool(np.max(gain) <= 1e-9 * (1.0 + np.abs(Vl).max()))


def _optimal_values(mdp: MDP, policy: np.ndarray, V: np.ndarray) -> np.ndarray | None:
    """The MDP's optimal values: policy iteration from ``policy`` where its value is finite, else from
    the default proper policy, else value iteration; None when none of them converges."""
    live = ~mdp.terminal & ~mdp.dead
    starts = ([policy] if np.all(np.isfinite(V[live])) else []) + [None]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for p0 in starts:
            try:
                res = policy_iteration(mdp, policy=p0)
            except ValueError:
                continue
            if res.converged and np.all(np.isfinite(res.V[live])):
                return np.asarray(res.V)
        try:
            res = value_iteration(mdp, max_iter=10_000)
        except ValueError:
            return None
    return np.asarray(res.V) if res.converged else None


def _ladder(mdp: MDP) -> np.ndarray:
    """The temperatures ``temperature="auto"`` tries first: ``r 10^(-k/2)``, ``k = 0..2 LADDER_DECADES``."""
    R = mdp.R[mdp.N]
    r = float(np.ptp(R)) if R.size else 0.0
    if not r > 0.0:
        r = float(np.abs(R).max(initial=0.0)) or 1.0
    return r * 10.0 ** (-np.arange(LADDER_PER_DECADE * LADDER_DECADES + 1) / LADDER_PER_DECADE)


@dataclass
class _Rung:
    tau: float
    model: LMDP
    rep: EmbeddingReport
    policy: np.ndarray
    V: np.ndarray
    value: float
    optimal: bool


def _rung(mdp: MDP, tau: float, tol: float, prune: bool, d0: np.ndarray):
    """Embed, solve, decode and evaluate at ``tau``: a :class:`_Rung`, or the exception that stopped it."""
    try:
        model, rep = _embed_at(mdp, tau, tol, prune)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = solve(model, discount=rep.discount)
            pol = decode(sol, mdp, check=False)
            V = _evaluate_policy(mdp, pol)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        return exc
    value = _at(d0, V)
    return _Rung(tau, model, rep, pol, V, -np.inf if np.isnan(value) else value, _is_optimal(mdp, V))


def _better(a: float, b: float) -> bool:
    return a > b + 1e-12 * (1.0 + abs(b)) if np.isfinite(b) else a > b


def _search(mdp: MDP, d0: np.ndarray, tol: float, prune: bool) -> tuple[LMDP, EmbeddingReport]:
    """``temperature="auto"`` (see :func:`embed`, notes): the ladder, then two refinements."""
    ladder = _ladder(mdp)
    tried: list[tuple[float, float]] = []
    best: _Rung | None = None
    last_exc: Exception | None = None

    def attempt(tau: float) -> bool:
        nonlocal best, last_exc
        r = _rung(mdp, float(tau), tol, prune, d0)
        if isinstance(r, Exception):
            tried.append((float(tau), float("nan")))
            last_exc = r
            return False
        tried.append((float(tau), r.value))
        # better at the start states, or as good there and optimal everywhere
        if best is None or _better(r.value, best.value) or (
                r.optimal and not best.optimal and not _better(best.value, r.value)):
            best = r
        return r.optimal

    done = any(attempt(tau) for tau in ladder)  # stops at the first optimal rung
    if not done and best is not None:
        for level in range(1, LADDER_REFINE + 1):
            step = 1.0 / (LADDER_PER_DECADE * 2**level)
            centre = best.tau
            if attempt(centre * 10.0**step) or attempt(centre * 10.0**-step):
                break
    if best is None:
        raise ValueError(
            f"{last_exc} [temperature='auto' tried {len(tried)} temperatures from {ladder[0]:g} down to "
            f"{ladder[-1]:g}; none gave a solvable embedding]"
        ) from None
    if best.optimal:
        optimum = best.value
    else:
        Vstar = _optimal_values(mdp, best.policy, best.V)
        optimum = _at(d0, Vstar) if Vstar is not None else float("nan")
    rep = replace(best.rep, search=tuple(tried), decoded_value=best.value, optimal_value=optimum)
    return best.model, rep


def _warn_if_far(mdp: MDP, action: np.ndarray, d0: np.ndarray, tau: float) -> None:
    """:class:`EmbeddingWarning` when the decoded policy is far from the MDP optimum at ``d0``."""
    V = _evaluate_policy(mdp, action)
    if _is_optimal(mdp, V):
        return
    Vstar = _optimal_values(mdp, action, V)
    if Vstar is None:
        return
    v, opt = _at(d0, V), _at(d0, Vstar)
    if not np.isfinite(opt):
        return
    gap = np.inf if np.isnan(v) else opt - v
    if gap <= DECODE_RTOL * abs(opt) + 1e-9 * (1.0 + abs(opt)):
        return
    rel = gap / abs(opt) if opt != 0 else np.inf
    warnings.warn(
        f"the decoded policy is worth {v:.4g} at the start states against the MDP's optimum {opt:.4g} "
        f"(short by {gap:.3g}, {rel:.1%} of |optimum|, more than {DECODE_RTOL:.0%}): the LMDP at temperature "
        f"{tau:g} is a loose relaxation of this MDP (usually because its KL price outweighs the rewards). "
        "Embed with a smaller temperature: embed(mdp) with the default temperature='auto' searches for the best "
        "one (the report's search lists what it tried; if it chose this one, no temperature tried decodes "
        "better, and the MDP's own optimal policy, lmdp.policy_iteration(mdp).policy, is the answer)",
        EmbeddingWarning,
        stacklevel=3,
    )


def _solution_gamma(solution: Solution, mdp: MDP) -> float:
    sd = solution.discount
    if mdp.discount < 1.0:
        if sd is None or not np.isclose(float(sd), mdp.discount, rtol=0, atol=1e-15):
            raise ValueError(
                f"the MDP has discount {mdp.discount:g} but the solution solved "
                + ("the first-exit problem" if sd is None else f"discount {float(sd):g}")
                + f": use lmdp.solve(model, discount={mdp.discount:g})"
            )
        return mdp.discount
    if sd is not None:
        raise ValueError(
            f"the MDP is undiscounted (first exit) but the solution solved discount {float(sd):g}: "
            "use lmdp.solve(model) without discount, or give the MDP that discount"
        )
    return 1.0


def decode(solution: Solution, mdp: MDP, *, rule: str = "kl", start: int | Sequence[int] | np.ndarray | None = None,
           check: bool = True) -> np.ndarray:
    """Map the LMDP's optimal policy back to one MDP action per state.

    Parameters
    ----------
    solution : Solution
        The solved embedding (``lmdp.solve(embed(mdp), discount=...)``); any LMDP on the MDP's
        states will do.
    mdp : MDP
        The MDP whose actions to choose.
    rule : {"kl", "greedy"}, optional
        ``"kl"`` (default): in each state the action whose transition is closest to the LMDP's
        optimal controlled transition ``u*(.|s)`` (3.1.13), ``argmin_a KL(p_a || u*(.|s))``.
        ``"greedy"``: the action that is greedy on the MDP with the LMDP's value,
        ``argmax_a R(s, a) + gamma sum_s' P(s'|s, a) V_LMDP(s')`` (one step of policy
        improvement on the LMDP's value; invariant to the embedding's ``offset``).
    start : int, array_like of int, or array_like of float with shape (S,), optional
        Where ``check`` compares the decoded policy with the MDP's optimum: as in :func:`embed`
        (one state, several states with equal weights, or a distribution). Default: every
        non-terminal state (that can end, undiscounted) with equal weight.
    check : bool, optional
        Evaluate the decoded policy on the MDP and warn when it is far from optimal (see Warns).
        Default True; False skips the evaluation (one sparse solve, and a policy iteration when
        the policy is not optimal).

    Returns
    -------
    ndarray of int, shape (S,)
        Action per state; 0 on terminal states. Under ``"kl"``, actions with the same
        transition tie and the one with the larger reward wins; remaining ties go to the lowest
        action index.

    Raises
    ------
    TypeError
        For a ``solution`` that is not a :class:`~lmdp.Solution` or an ``mdp`` that is not an
        :class:`MDP`.
    ValueError
        For mismatched state counts, an unknown rule, a bad ``start``, or a solution whose
        discount differs from the MDP's.

    Warns
    -----
    EmbeddingWarning
        With ``check``, when the decoded policy's value at the start states,
        ``V_pi = sum_s d0(s) V_pi(s)`` (:func:`lmdp.planning.evaluate_policy`), falls short of the MDP's optimum
        ``V* = sum_s d0(s) V*(s)`` (policy iteration started from the decoded policy) by more than
        ``DECODE_RTOL * |V*|`` (5 %, plus ``1e-9 (1 + |V*|)`` for round-off). The message gives
        both values and the gap. The usual cause is a temperature too high for the rewards
        (FrozenLake at ``temperature=1``): embed with a smaller one, or with the default
        ``temperature="auto"``. Where that search already chose the temperature, no temperature
        it tried decodes better (a stochastic MDP the LMDP relaxes loosely) and the MDP's own
        optimal policy is the answer. Nothing is checked where the optimum at the start states is
        not finite.

    Notes
    -----
    Why KL. In the LMDP, following the control ``u`` from ``s`` is worth
    ``Q(u) = -q(s) - tau KL(u || p) + gamma E_u V``, and the standard identity
    ``-KL(u || p) + E_u[gamma V / tau] = log sum_j p_j z_j^gamma - KL(u || u*)`` gives

    .. math::  Q(u^*) - Q(p_a) = \\tau\\, \\mathrm{KL}(p_a \\,\\|\\, u^*).

    Where the embedding is exact, (E1) makes ``Q(p_a)`` the MDP's action value
    ``R(s, a) + gamma sum_s' P(s'|s, a) V(s')`` with the LMDP's ``V``, so the two rules pick the
    same action: the KL projection of ``u*`` onto the actions (Todorov 2009) *is* one step of
    policy improvement on the LMDP's value. Where the state is inexact they differ by the
    residual of (E1), which ``"greedy"`` takes into account and ``"kl"`` does not.
    ``log u*`` is computed in log form from ``log Lambda + gamma log z``, so the rule works where
    ``u*`` underflows. KL values within ``1e-12`` (relative) count as ties, which the larger
    reward breaks. Where every action puts mass outside the support of ``u*``
    (successors of value ``-inf``), the action with the most mass inside it is taken.

    Examples
    --------
    >>> import numpy as np, lmdp
    >>> P = [np.array([[0, 1, 0], [0, 1, 0], [0, 0, 1.]]), np.array([[0, 0, 1], [0, 1, 0], [0, 0, 1.]])]
    >>> mdp = lmdp.MDP(P, R=[[-1.0, -2.0], [0, 0], [0, 0]], terminal=[False, True, True])
    >>> decode(lmdp.solve(embed(mdp)), mdp).tolist()
    [0, 0, 0]
    """
    mdp = check_mdp(mdp, "decode")
    if not isinstance(solution, Solution):
        raise TypeError(f"solution must be an lmdp.Solution (from lmdp.solve), got {type(solution).__name__}")
    model = solution.model
    if model.n_states != mdp.n_states:
        raise ValueError(f"the solution has {model.n_states} states but the MDP has {mdp.n_states}")
    if rule not in ("kl", "greedy"):
        raise ValueError(f"unknown rule {rule!r}; choose 'kl' or 'greedy'")
    d0 = _start_weights(mdp, start)
    g = _solution_gamma(solution, mdp)
    action = _decode_greedy(solution, mdp, g) if rule == "greedy" else _decode_by_kl(solution, mdp, g)
    if check:
        _warn_if_far(mdp, action, d0, float(model.temperature))
    return action


def _decode_greedy(solution: Solution, mdp: MDP, g: float) -> np.ndarray:
    S, A = mdp.n_states, mdp.n_actions
    V = np.asarray(solution.V, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        Q = mdp.R + g * (mdp.P_stack @ V).reshape(S, A)
    Q = np.where(np.isnan(Q), -np.inf, Q)
    out = np.argmax(Q, axis=1)
    out[mdp.terminal] = 0
    return out.astype(np.int64)


def _decode_by_kl(solution: Solution, mdp: MDP, g: float) -> np.ndarray:
    S, A = mdp.n_states, mdp.n_actions
    model = solution.model
    st = mdp.P_stack
    L = model.P
    u = np.asarray(solution.log_z, dtype=np.float64) * g
    action = np.empty(S, np.int64)
    kl = np.empty(S)
    _decode_kl(st.indptr.astype(np.int64), st.indices.astype(np.int64), st.data, A,
               np.ascontiguousarray(mdp.R.ravel()), L.indptr.astype(np.int64),
               L.indices.astype(np.int64), np.asarray(model.log_Lambda_data, dtype=np.float64), u,
               mdp.terminal, action, kl)
    return action


def __getattr__(name: str):
    if name == "evaluate_policy":  # moved to lmdp.planning, with the other policy evaluations
        warnings.warn("lmdp.embed.evaluate_policy is deprecated: use lmdp.planning.evaluate_policy",
                      DeprecationWarning, stacklevel=2)
        return _evaluate_policy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
