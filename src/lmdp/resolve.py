"""Exact incremental re-solves of a changed first-exit LMDP (the essay's future work, chapter 6).

When the world changes (a cell blocked or freed, a goal added or moved, a reward changed, rows
of ``P`` replaced, states added or removed), most of the value function stays where it was:
the change travels backwards along the dynamics and fades by the probability that the optimal
policy passes through it. :func:`resolve` starts from the previous ``log z`` and re-solves the
Bellman equation (3.1.20) in log form only on the region whose value moves:

1. **The changed states** are found by comparing the two models: a state of the new model
   whose old counterpart (through ``states``) has another reward, another terminal flag or
   another row of ``P`` (columns compared through the same mapping; ``log Lambda`` with
   transition rewards), and every new state. The region ``R`` starts as the changed
   non-terminal states and the non-terminal predecessors of the changed terminal ones.
2. **The region is solved exactly** with the values outside it held at their previous values:
   ``z_R = Q_R Lambda_RR z_R + Q_R Lambda_R,out z_out`` is a positive system of the same form as
   (3.1.20), solved as the ``stable`` method solves the whole model (rows in hop order from
   the states that see the outside, one log-domain sweep from ``log z = -inf``, a lower bound,
   then rescaled Gauss-Seidel up to the fixed point). Solving from below is what makes
   decreases exact: a value that falls (a corridor closed, a goal removed) is rebuilt from
   below, never approached from above (where Gauss-Seidel needs as many sweeps as the value
   falls in nats, and never reaches ``-inf``); states that can reach no reward get ``-inf``
   exactly. When every changed row only gains (``G(u_0) >= u_0`` there: a shortcut, a new
   goal), the previous values are a lower bound and the region is solved from them instead.
3. **The boundary is checked**: every non-terminal predecessor ``j`` of the region outside it
   gets the residual ``G_j(u) - u_j`` of its (unchanged) Bellman row with the new values inside.
   Where it exceeds ``tol + 64 eps |u_j|``, the change reaches ``j``: the region grows by those
   states and, breadth-first along the reversed edges from them, to twice its size, and is
   solved again. When no boundary residual exceeds the tolerance, the region holds every value
   that moves by more than it; every row of the result then satisfies its Bellman equation to
   the tolerance (the rows far away exactly as in ``previous``).
4. **A change that moves most values** (a new goal next to the start) makes the region grow past
   ``max_fraction`` of the non-terminal states; a full :func:`lmdp.solve` is then cheaper and
   is made instead (its method is reported as ``"resolve(<method>)"``). So is one for a change of
   temperature, an unconverged ``previous`` (or one less accurate than ``10 tol``), or a region
   whose sweeps would exceed ``stable``'s budget (``max(2000, 20 sqrt(m))`` sweeps: a diffusive
   walk, which ``auto`` solves by factorization). A discounted ``previous`` is an error.

The work is proportional to the region (plus one pass over the rows of both models to find the
changes and the transposed structure of the new one), not to the model.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np
from numba import njit
from numpy.typing import ArrayLike

from . import _kernels
from ._callbacks import notifier
from ._changes import compare
from ._positive import SlowWatch, solve_positive_system, sweep_budget
from ._validate import check_count, check_number, check_tol
from .model import LMDP
from .solve import ACCEPT_RESIDUAL, ROUNDING, Solution, solve

__all__ = ["resolve", "MAX_FRACTION"]

#: Beyond this fraction of the non-terminal states the region is abandoned for a full solve.
MAX_FRACTION = 0.02
#: The region grows to at least this many states in a round.
_MIN_GROWTH = 64
_NEG_INF = -np.inf


# ---------------------------------------------------------------------------- compiled loops
@njit(cache=True, nogil=True)
def _carry(inv, old_V, old_z, tau, n_r, n_term, V, z, u):
    """The previous values in the new numbering: ``V``, ``z`` and ``log z = V / tau`` (-inf, 0 for
    new states; terminal states get their own reward)."""
    for s in range(inv.size):
        if n_term[s]:
            V[s] = n_r[s]
            u[s] = n_r[s] / tau
            z[s] = np.exp(u[s])
        elif inv[s] >= 0:
            V[s] = old_V[inv[s]]
            z[s] = old_z[inv[s]]
            u[s] = V[s] / tau
        else:
            V[s] = _NEG_INF
            z[s] = 0.0
            u[s] = _NEG_INF


@njit(cache=True, nogil=True, inline="always")
def _logw(e, data, logw):
    """``log Lambda`` of CSR entry ``e``: ``logw[e]`` with transition rewards, else ``log P``."""
    if logw.size > 0:
        return logw[e]
    return np.log(data[e])


@njit(cache=True, nogil=True)
def _bellman(i, indptr, indices, data, logw, ru, u):
    """``log(q_i sum_j Lambda_ij z_j)``: the right side of (3.1.21) for row ``i`` in log form."""
    if ru[i] == _NEG_INF:
        return _NEG_INF
    mx = _NEG_INF
    for e in range(indptr[i], indptr[i + 1]):
        v = _logw(e, data, logw) + u[indices[e]]
        if v > mx:
            mx = v
    if mx == _NEG_INF:
        return _NEG_INF
    s = 0.0
    for e in range(indptr[i], indptr[i + 1]):
        v = _logw(e, data, logw) + u[indices[e]]
        if v > _NEG_INF:
            s += np.exp(v - mx)
    return ru[i] + mx + np.log(s)


@njit(cache=True, nogil=True, inline="always")
def _add(s, region, loc, m):
    """Append state ``s`` to the region of ``m`` states (``loc[s]``: its position plus one); the new size."""
    region[m] = s
    loc[s] = m + 1
    return m + 1


@njit(cache=True, nogil=True)
def _seed(changed, term, tptr, tind, loc, region):
    """Start the region: the changed non-terminal states and the non-terminal predecessors of the
    changed terminal ones (``loc[i]`` is ``i``'s position in ``region`` plus one, 0 outside)."""
    m = 0
    for s in range(changed.size):
        if not changed[s]:
            continue
        if not term[s]:
            if loc[s] == 0:
                m = _add(s, region, loc, m)
            continue
        for t in range(tptr[s], tptr[s + 1]):
            p = tind[t]
            if loc[p] == 0 and not term[p]:
                m = _add(p, region, loc, m)
    return m


@njit(cache=True, nogil=True)
def _lowest_gain(indptr, indices, data, logw, ru, u, region, m, tol, rounding):
    """Whether every row of the region has ``G_i(u) >= u_i`` to the tolerance (then ``u`` is a lower bound)."""
    for a in range(m):
        i = region[a]
        g = _bellman(i, indptr, indices, data, logw, ru, u)
        if g < u[i] - tol - rounding * abs(u[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def _region_system(indptr, indices, data, logw, ru, u, region, m, loc):
    """The system of the region's rows with the values outside held: CSR over the region (log
    coefficients, diagonal included, ``-inf`` ones dropped) and ``log b`` from the outside."""
    lptr = np.zeros(m + 1, np.int64)
    for a in range(m):
        i = region[a]
        c = 0
        if ru[i] > _NEG_INF:
            for e in range(indptr[i], indptr[i + 1]):
                if loc[indices[e]] > 0 and _logw(e, data, logw) > _NEG_INF:
                    c += 1
        lptr[a + 1] = lptr[a] + c
    lind = np.empty(lptr[m], np.int64)
    ldat = np.empty(lptr[m])
    logb = np.full(m, _NEG_INF)
    for a in range(m):
        i = region[a]
        ri = ru[i]
        if ri == _NEG_INF:
            continue
        w = lptr[a]
        mx = _NEG_INF
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            lw = _logw(e, data, logw)
            if loc[j] > 0:
                if lw > _NEG_INF:
                    lind[w] = loc[j] - 1
                    ldat[w] = ri + lw
                    w += 1
            else:
                v = lw + u[j]
                if v > mx:
                    mx = v
        if mx > _NEG_INF:
            s = 0.0
            for e in range(indptr[i], indptr[i + 1]):
                j = indices[e]
                if loc[j] == 0:
                    v = _logw(e, data, logw) + u[j]
                    if v > _NEG_INF:
                        s += np.exp(v - mx)
            logb[a] = ri + mx + np.log(s)
    return lptr, lind, ldat, logb


@njit(cache=True, nogil=True)
def _boundary(indptr, indices, data, logw, ru, term, u, tptr, tind, region, m, loc, seen, stamp, tol, rounding,
              flagged):
    """Residuals ``G_j(u) - u_j`` of the non-terminal predecessors ``j`` of the region outside it.

    Those beyond ``tol + rounding |u_j|`` (or where one side is ``-inf`` and the other not) go to
    ``flagged``. Returns ``(count flagged, checked, largest residual of the others, the same beyond
    rounding)``.
    """
    nf = 0
    checked = 0
    worst = 0.0
    beyond = 0.0
    for a in range(m):
        i = region[a]
        for t in range(tptr[i], tptr[i + 1]):
            p = tind[t]
            if loc[p] > 0 or term[p] or seen[p] == stamp:
                continue
            seen[p] = stamp
            checked += 1
            g = _bellman(p, indptr, indices, data, logw, ru, u)
            up = u[p]
            if g == up:
                continue
            if g == _NEG_INF or up == _NEG_INF:
                flagged[nf] = p
                nf += 1
                continue
            d = abs(g - up)
            r = rounding * abs(up)
            if d > tol + r:
                flagged[nf] = p
                nf += 1
            else:
                worst = max(worst, d)
                beyond = max(beyond, d - r)
    return nf, checked, worst, beyond


@njit(cache=True, nogil=True)
def _region_residual(indptr, indices, data, logw, ru, u, region, m, rounding):
    """``(largest |u_i - G_i(u)|, the same beyond rounding, states with G finite but u not)`` over the region."""
    worst = 0.0
    beyond = 0.0
    lost = 0
    for a in range(m):
        i = region[a]
        g = _bellman(i, indptr, indices, data, logw, ru, u)
        ui = u[i]
        if g == ui:
            continue
        if ui == _NEG_INF or g == _NEG_INF:
            lost += 1
            continue
        d = abs(g - ui)
        worst = max(worst, d)
        beyond = max(beyond, d - rounding * abs(ui))
    return worst, beyond, lost


@njit(cache=True, nogil=True)
def _grow(tptr, tind, term, loc, region, m, flagged, nf, target):
    """Add the flagged states to the region, then their predecessors breadth-first until the
    region has ``target`` states (or no state is left to add). Returns the new size."""
    start = m
    for k in range(nf):
        p = flagged[k]
        if loc[p] == 0:
            m = _add(p, region, loc, m)
    head = start
    while head < m and m < target:
        i = region[head]
        head += 1
        for t in range(tptr[i], tptr[i + 1]):
            p = tind[t]
            if loc[p] == 0 and not term[p]:
                m = _add(p, region, loc, m)
                if m >= target:
                    break
    return m


# ---------------------------------------------------------------------------- the function
def resolve(
    previous: Solution,
    model: LMDP,
    *,
    states: ArrayLike | None = None,
    tol: float = 1e-10,
    max_iter: int | None = None,
    callback: Callable | None = None,
    max_fraction: float = MAX_FRACTION,
) -> Solution:
    """Solve a changed LMDP from the solution of the model before the change, re-solving only where values move.

    Parameters
    ----------
    previous : Solution
        A converged first-exit solution of ``previous.model`` (from :func:`lmdp.solve` or an
        earlier :func:`resolve`).
    model : LMDP
        The changed model (same temperature; otherwise a full solve is made).
    states : array_like of int, optional
        Where the states went: ``states[i]`` is the index in ``model`` of state ``i`` of
        ``previous.model``, or -1 if it was removed (shape ``(previous.model.n_states,)``, one to
        one). States of ``model`` that are no image count as changed. Default: the same
        numbering (then both models must have as many states). ``GridWorld.state_map`` gives
        it for an edited map.
    tol : float
        Tolerance: of the region's Gauss-Seidel sweeps (largest relative change of ``z`` in a
        sweep, as :func:`lmdp.solve`'s ``stable``), and of the boundary, where a residual of the
        log Bellman equation above ``tol`` (beyond the rounding of ``log z``) makes the region grow.
    max_iter : int, optional
        Most sweeps of one region solve, and ``max_iter`` of a full solve. Default: for a region
        of ``m`` states ``max(2000, 20 sqrt(m))`` sweeps (up to 20,000 states; 100,000 above),
        and a region that needs more is left to a full solve (a slowly mixing walk, which
        ``auto`` factorizes); with ``max_iter`` given, a region that needs more ends the call
        with ``converged=False``.
    callback : callable, optional
        ``callback(progress)`` with an :class:`lmdp.Progress` (stage ``"resolve"``, ``done`` the
        rounds so far, ``value`` the number of boundary states still changing, by which the
        region grows) after each round; returning True stops (the result then says
        ``converged=False``). A full solve reports as :func:`lmdp.solve` does.
    max_fraction : float
        In ``(0, 1]``: a region larger than this fraction of the non-terminal states is given
        up for a full solve (default :data:`MAX_FRACTION`, 2%: the rounds of a region cost about
        twice its size in sweeps, so a change that moves everything costs a full solve and a few
        per cent more; a change that moves up to about 1% of the values is solved in place).

    Returns
    -------
    Solution
        Of ``model``, with ``touched`` the number of non-terminal states whose value was
        recomputed (``model.N.size`` after a full solve), ``method`` ``"resolve"`` (or
        ``"resolve(<method of the full solve>)"``), ``n_iter`` the sweeps of every round
        summed, ``seconds`` the whole call (the change detection included). ``residual`` is
        the largest log-domain Bellman residual over the region and its boundary and
        ``previous.residual`` elsewhere (whose rows and successors did not change).

    Raises
    ------
    TypeError
        For ``previous`` not a Solution, ``model`` not an LMDP, or ``states`` not integers.
    ValueError
        For a discounted ``previous`` (the first-exit form only), a ``states`` map of the wrong
        shape, out of range or not one to one, different state counts without ``states``, or a
        bad ``tol``, ``max_iter`` or ``max_fraction``.

    Notes
    -----
    The result equals ``lmdp.solve(model)`` to the solver's tolerance element-wise, with
    ``V = -inf`` exactly where no rewarding terminal state can be reached any more: the region
    is solved exactly (3.1.20) from a lower bound (3.1.21 in log form, as the ``stable`` method),
    and outside it every Bellman row holds to ``tol``. Outside the region, the values are
    ``previous``'s (its accuracy carries over: a previous solution less accurate than ``10 tol``
    is not used).

    References
    ----------
    .. [1] E. Todorov, "Efficient computation of optimal actions", PNAS 106 (2009).
    .. [2] G. Ramalingam and T. Reps, "An incremental algorithm for a generalization of the
       shortest-path problem", J. Algorithms 21 (1996): the same idea for hard minima.

    Examples
    --------
    >>> import lmdp
    >>> before = lmdp.GridWorld.from_text("X....\\n.....\\n....$")
    >>> after = lmdp.GridWorld.from_text("X....\\n...#.\\n....$")
    >>> sol = lmdp.solve(before.to_lmdp())
    >>> cells = [before.cell_of(s) for s in range(before.n_states)]
    >>> old_to_new = [-1 if after.cells[c] == "#" else after.state_of(*c) for c in cells]
    >>> new = lmdp.resolve(sol, after.to_lmdp(), states=old_to_new, max_fraction=1.0)
    >>> new.method, new.touched, bool(abs(new.V - lmdp.solve(after.to_lmdp()).V).max() < 1e-9)
    ('resolve', 13, True)
    """
    t0 = time.perf_counter()
    if not isinstance(previous, Solution):
        raise TypeError(f"previous must be an lmdp.Solution, got {type(previous).__name__}")
    if not isinstance(model, LMDP):
        raise TypeError(f"model must be an lmdp.LMDP, got {type(model).__name__}")
    if previous.discount is not None:
        raise ValueError("resolve re-solves first-exit solutions (3.1.20) only; previous is discounted: use lmdp.solve")
    old = previous.model
    change = compare(old, model, states, dtype_error=TypeError)  # checks states (a full solve needs them right too)
    tol = check_tol("tol", tol)
    if max_iter is not None:
        max_iter = check_count("max_iter", max_iter, 1)
    max_fraction = check_number("max_fraction", max_fraction, 0.0, 1.0, lo_open=True, kind="a number",
                                rule="in (0, 1]")
    notify = notifier(callback, "resolve")

    def full(sweeps: int = 0) -> Solution:
        """A full solve of ``model`` (after ``sweeps`` sweeps of regions), reported as the re-solve's result."""
        sol = solve(model, tol=tol, max_iter=max_iter, callback=callback)
        return dataclasses.replace(sol, method=f"resolve({sol.method})", n_iter=sol.n_iter + sweeps,
                                   seconds=time.perf_counter() - t0, touched=int(model.N.size))

    if model.temperature != old.temperature:  # every coefficient q_i Lambda_ij changed
        return full()
    if not previous.converged or not previous.residual <= 10 * tol or previous.underflow:
        return full()  # the values outside the region would not be accurate
    tau = model.temperature
    n = model.n_states
    P = model.P
    ru = model.rewards / tau
    term = model.terminal
    plain = old.transition_rewards is None and model.transition_rewards is None
    logw = np.zeros(0) if plain else model.log_Lambda_data  # empty: log P
    changed, inv = change.changed_new, change.old_of_new
    # the previous values in the new numbering (-inf for new states), log z = V / tau
    V, z, u = np.empty(n), np.empty(n), np.empty(n)
    with np.errstate(under="ignore", over="ignore"):
        _carry(inv, previous.V, previous.z, tau, model.rewards, term, V, z, u)

    n_changed = int(np.count_nonzero(changed))
    tptr = tind = None
    m = 0
    region = np.empty(n, np.int64)
    loc = np.zeros(n, np.int64)
    if n_changed:
        tptr, tind = _kernels.transpose_structure(P.indptr, P.indices)
        m = _seed(changed, term, tptr, tind, loc, region)
    limit = max_fraction * model.N.size
    rounds = sweeps = 0
    traces: list[np.ndarray] = []
    converged = True
    stopped = False
    worst_b = beyond_b = 0.0
    seen = np.zeros(n, np.int64)
    flagged = np.empty(n, np.int64)
    while m:
        if m > limit:
            return full(sweeps)  # the change moves too much: a full solve is cheaper
        r = region[:m]
        # the values now are a lower bound of the region's solution where no row loses: start there
        warm = _lowest_gain(P.indptr, P.indices, P.data, logw, ru, u, r, m, tol, ROUNDING)
        lptr, lind, ldat, logb = _region_system(P.indptr, P.indices, P.data, logw, ru, u, r, m, loc)
        budget = max_iter if max_iter is not None else int(sweep_budget(m))
        res = solve_positive_system(lptr, lind, ldat, logb, tol=tol, max_iter=budget,
                                    x0=u[r] if warm else None)
        if res.converged:
            watch = SlowWatch(tol, budget, None)
            if not watch.accurate(res.trace):  # met tol, but at this contraction the error is tol / (1 - rho)
                rho = watch.rho_of(res.trace)
                again = solve_positive_system(lptr, lind, ldat, logb, tol=tol * (1.0 - rho),
                                              max_iter=max(1, budget - res.n_iter), x0=res.log_x)
                res = dataclasses.replace(again, n_iter=res.n_iter + again.n_iter,
                                          trace=np.concatenate([res.trace, again.trace]))
        sweeps += res.n_iter
        traces.append(res.trace)
        if not res.converged:
            if max_iter is None:
                return full(sweeps)  # a diffusive region: auto factorizes instead
            converged = False
        u[r] = res.log_x
        rounds += 1
        nf, _, worst_b, beyond_b = _boundary(P.indptr, P.indices, P.data, logw, ru, term, u, tptr, tind, r, m, loc,
                                             seen, rounds, tol, ROUNDING, flagged)
        if notify(rounds, None, nf):
            stopped = True
            break
        if nf == 0 or not converged:
            break
        m = _grow(tptr, tind, term, loc, region, m, flagged, nf, max(2 * m, m + _MIN_GROWTH))
    r = region[:m]
    worst_r, beyond_r, lost = _region_residual(P.indptr, P.indices, P.data, logw, ru, u, r, m, ROUNDING)
    residual = float(max(previous.residual, worst_r, worst_b)) if not lost else float("inf")
    ok = (converged and not stopped and previous.converged and lost == 0
          and max(beyond_r, beyond_b) <= ACCEPT_RESIDUAL)
    with np.errstate(under="ignore", over="ignore"):
        z[r] = np.exp(u[r])
    V[r] = u[r] * tau
    for arr in (z, V):
        arr.setflags(write=False)
    trace = np.concatenate(traces) if traces else np.zeros(0)
    trace.setflags(write=False)
    return Solution(model=model, z=z, V=V, converged=bool(ok), n_iter=int(sweeps), residual=residual, trace=trace,
                    method="resolve", seconds=time.perf_counter() - t0, discount=None, underflow=0, touched=int(m))
