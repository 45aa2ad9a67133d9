"""Compiled loops shared by the solvers (numba, cached on disk after the first call).

Everything here works on raw CSR arrays (``indptr``, ``indices``, data) so that the callers
decide what the matrices mean. Log-domain kernels take ``logdata = log(q_i Lambda_ij)`` and
``logb = log(q_i Lambda_iT z_T)``: nothing in them can over- or underflow.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_NEG_INF = -np.inf
_EPS8 = 8 * np.finfo(np.float64).eps  #: a change of log z below this times |log z| is rounding


@njit(cache=True, nogil=True)
def transpose_as(indptr, indices, itype):
    """The transpose ``(tptr, tind)`` of a square CSR structure, ``tind`` of dtype ``itype``
    (int32 halves the memory of a large model's transpose)."""
    n = indptr.size - 1
    tptr = np.zeros(n + 1, np.int64)
    for k in range(indices.size):
        tptr[indices[k] + 1] += 1
    for j in range(n):
        tptr[j + 1] += tptr[j]
    tind = np.empty(indices.size, itype)
    fill = tptr[:-1].copy()
    for i in range(n):
        for k in range(indptr[i], indptr[i + 1]):
            j = indices[k]
            tind[fill[j]] = i
            fill[j] += 1
    return tptr, tind


@njit(cache=True, nogil=True)
def reverse_bfs_t(tptr, tind, sources, passable, max_hops=-1):
    """Breadth-first search from ``sources`` along the reversed edges of a CSR structure,
    given its transpose ``(tptr, tind)``. Returns ``(order, dist)`` (dist -1 where unreached)."""
    n = tptr.size - 1
    dist = np.full(n, -1, np.int64)
    order = np.empty(n, np.int64)
    tail = 0
    for s in range(n):
        if sources[s]:
            dist[s] = 0
            order[tail] = s
            tail += 1
    head = 0
    while head < tail:
        j = order[head]
        head += 1
        if max_hops >= 0 and dist[j] >= max_hops:
            continue
        for k in range(tptr[j], tptr[j + 1]):
            i = tind[k]
            if dist[i] < 0 and passable[i]:
                dist[i] = dist[j] + 1
                order[tail] = i
                tail += 1
    return order[:tail], dist


@njit(cache=True, nogil=True)
def transpose_structure(indptr, indices):
    """The transpose ``(tptr, tind)`` of a square CSR structure."""
    return transpose_as(indptr, indices, np.int64)


@njit(cache=True, nogil=True)
def _reverse_bfs(indptr, indices, sources, passable, max_hops=-1):
    tptr, tind = transpose_as(indptr, indices, np.int64)
    return reverse_bfs_t(tptr, tind, sources, passable, max_hops)


@njit(cache=True, nogil=True)
def reverse_bfs_order(indptr, indices, sources, passable, max_hops=-1):
    """States that can reach a source along CSR edges ``i -> j``, in order of hop distance.

    ``sources`` and ``passable`` are boolean masks; a non-passable state is never entered
    (it blocks paths through it). Sources come first. With ``max_hops >= 0`` only states
    within that many edges of a source are returned.
    """
    return _reverse_bfs(indptr, indices, sources, passable, max_hops)[0]


@njit(cache=True, nogil=True)
def hop_distance(indptr, indices, sources, passable):
    """Fewest CSR edges ``i -> j`` from each state to a source (-1 where none is reachable)."""
    return _reverse_bfs(indptr, indices, sources, passable)[1]


@njit(cache=True, nogil=True)
def reverse_reach(indptr, indices, sources, passable):
    """Boolean mask of the states :func:`reverse_bfs_order` reaches."""
    order = reverse_bfs_order(indptr, indices, sources, passable)
    out = np.zeros(indptr.size - 1, np.bool_)
    for s in order:
        out[s] = True
    return out


@njit(cache=True, nogil=True)
def permute_system(indptr, indices, logdata, order):
    """Restrict a square CSR system to ``order`` and renumber it so that row ``k`` is ``order[k]``.

    Returns the off-diagonal part (``pptr``, ``pind``, ``plog``) and the log of the diagonal
    (``-inf`` where there is none). Columns outside ``order`` are dropped.
    """
    inv = np.full(indptr.size - 1, -1, np.int64)
    for k in range(order.size):
        inv[order[k]] = k
    return _region_system(indptr, indices, logdata, order, order.size, inv)


@njit(cache=True, nogil=True)
def log_sweep(pptr, pind, plog, logdiag, logb, u):
    """One Gauss-Seidel sweep of (3.1.21) in log form, rows in their order, updating ``u`` in place.

    Each row solves its own self-loop exactly: ``z = q (p_ii z + s)`` gives
    ``log z = log s - log(1 - q p_ii)``. From ``u = -inf`` in hop order the result is a lower
    bound of the solution, finite on every row with a path to a source; from a lower bound it
    stays one. Returns ``False`` if some ``q_i p_ii >= 1`` (the value is unbounded).
    """
    m = u.size
    for k in range(m):
        mx = logb[k]
        for t in range(pptr[k], pptr[k + 1]):
            v = plog[t] + u[pind[t]]
            if v > mx:
                mx = v
        if mx == _NEG_INF:
            u[k] = _NEG_INF
            continue
        s = np.exp(logb[k] - mx) if logb[k] > _NEG_INF else 0.0
        for t in range(pptr[k], pptr[k + 1]):
            v = plog[t] + u[pind[t]]
            if v > _NEG_INF:
                s += np.exp(v - mx)
        d = np.exp(logdiag[k])
        if d >= 1.0:
            return False
        u[k] = mx + np.log(s) - np.log1p(-d)
    return True


@njit(cache=True, nogil=True)
def rescaled_gauss_seidel(pptr, pind, plog, logdiag, logb, u, tol, max_iter, trace):
    """Gauss-Seidel on ``z = exp(phi) * y`` for the permuted system, starting from ``phi = u``.

    The scaled system ``y_k = sum_j a_kj y_j + b_k`` with ``a_kj = q_k Lambda_kj exp(phi_j - phi_k)
    / (1 - q_k P_kk)`` (:func:`scale_rows`: the self-loop solved exactly) has entries of order one, and so has ``y`` as long as ``phi`` is close to ``log z``.
    ``u`` must be a lower bound of the solution (a sub-solution): then ``y >= 1`` only grows, and
    ``phi`` is re-centred (``phi += log y``) whenever ``y`` exceeds ``1e100`` after a sweep.
    Every update is a sum of non-negative terms, so the iteration is monotone and element-wise
    accurate. Stops when the largest relative change of a sweep is ``<= tol``; changes below
    ``8 eps |phi_k|``, the rounding of ``log z`` itself (values beyond about ``1e15``), count as none.

    ``u`` (log z) is updated in place. Returns ``(n_sweeps, status)``: status 1 converged,
    0 ran out of sweeps, 2 stopped because a single sweep would overflow ``y`` (the bound was
    too far below the solution: make a :func:`log_sweep` and call again). ``trace[k]`` is the
    largest relative change of sweep ``k``.
    """
    m = u.size
    phi = u.copy()
    a = np.empty(plog.size)
    b = np.empty(m)
    scale_rows(pptr, pind, plog, logdiag, logb, phi, a, b, 0, m)
    y = np.ones(m)
    n_sweeps = 0
    status = 0
    while n_sweeps < max_iter:
        change, big, stop = scaled_rows(pptr, pind, a, b, phi, y, 0, m)
        if stop >= 0:
            status = 2
            break
        trace[n_sweeps] = change
        n_sweeps += 1
        if change <= tol:
            status = 1
            break
        if big > 1e100:  # y only grows (the start is a lower bound): re-centre before it overflows
            recentre_rows(phi, y, 0, m)
            scale_rows(pptr, pind, plog, logdiag, logb, phi, a, b, 0, m)
    for k in range(m):
        u[k] = phi[k] + np.log(y[k])
    return n_sweeps, status


@njit(cache=True, nogil=True)
def sorted_segment_logsumexp(values, segments, out):
    """``out[k] = log(sum_{i: segments[i] = k} exp(values_i))`` for segments sorted ascending
    (a model's edges by row), ``-inf`` for a group without terms or with ``-inf`` terms only:
    :func:`lmdp._logspace.segment_logsumexp`'s 1-d case in one pass over each group."""
    out[:] = -np.inf
    m = values.size
    i = 0
    while i < m:
        k = segments[i]
        j = i
        mx = -np.inf
        while j < m and segments[j] == k:
            mx = max(mx, values[j])
            j += 1
        if mx == np.inf:
            out[k] = np.inf
        elif mx > -np.inf:
            acc = 0.0
            for t in range(i, j):
                acc += np.exp(values[t] - mx)
            out[k] = mx + np.log(acc)
        i = j


@njit(cache=True, nogil=True)
def row_logsumexp(lo, hi, logw, extra, indices, u, gamma, base):
    """``(mx, s)`` with ``log(exp(base) + sum_{lo <= t < hi} exp(logw_t + extra_t + gamma u_{indices_t}))
    = mx + log(s)``: the one compiled log-sum-exp of a CSR row (``extra`` may be empty: no term).

    ``mx`` is the largest term (``-inf`` when every term is, and then ``s = 0``); terms of
    ``-inf`` add nothing. Callers that draw from the row use ``exp(term - mx) / s``.
    """
    has_extra = extra.size > 0
    mx = base
    for t in range(lo, hi):
        v = logw[t] + gamma * u[indices[t]]
        if has_extra:
            v += extra[t]
        if v > mx:
            mx = v
    if mx == _NEG_INF:
        return mx, 0.0
    s = np.exp(base - mx) if base > _NEG_INF else 0.0
    for t in range(lo, hi):
        v = logw[t] + gamma * u[indices[t]]
        if has_extra:
            v += extra[t]
        if v > _NEG_INF:
            s += np.exp(v - mx)
    return mx, s



@njit(cache=True, nogil=True)
def log_bellman(indptr, indices, logdata, logb, u, gamma, out):
    """``out_i = log(exp(logb_i) + sum_j exp(logdata_ij + gamma * u_j))``: the right side of (3.1.21)
    (or of (3.1.22) with ``gamma < 1``) in log form, for a CSR system over N."""
    m = indptr.size - 1
    none = np.zeros(0)
    for i in range(m):
        mx, s = row_logsumexp(indptr[i], indptr[i + 1], logdata, none, indices, u, gamma, logb[i])
        out[i] = _NEG_INF if mx == _NEG_INF else mx + np.log(s)
    return out


@njit(cache=True, nogil=True)
def log_policy_data(indptr, indices, logdata, u, passive, out):
    """Row-normalised ``exp(logdata_ij + u_j)``: the controlled transitions of (3.1.13) / (3.2.3).

    A row whose every ``u_j`` is ``-inf`` (no value anywhere ahead) gets ``passive`` (the
    entries of ``P``), i.e. keeps the passive dynamics. Returns ``out``.
    """
    n = indptr.size - 1
    none = np.zeros(0)
    for i in range(n):
        mx, s = row_logsumexp(indptr[i], indptr[i + 1], logdata, none, indices, u, 1.0, _NEG_INF)
        for t in range(indptr[i], indptr[i + 1]):
            if mx == _NEG_INF:
                out[t] = passive[t]
            else:
                v = logdata[t] + u[indices[t]]
                out[t] = (np.exp(v - mx) if v > _NEG_INF else 0.0) / s
    return out


@njit(cache=True, nogil=True)
def draw_entry(indptr, cum, row, u):
    """Index into the CSR data of the entry of ``row`` drawn with the uniform ``u``.

    ``cum`` holds each row's running sums (:func:`row_cumsum`); zero-probability entries
    are never drawn.
    """
    lo = indptr[row]
    hi = indptr[row + 1] - 1
    x = u * cum[hi]
    while lo < hi:
        mid = (lo + hi) // 2
        if cum[mid] > x:
            hi = mid
        else:
            lo = mid + 1
    return lo


@njit(cache=True, nogil=True)
def sample_path(indptr, indices, cumdata, stop, start, uniforms):
    """Walk a row-stochastic CSR matrix from ``start``; ``cumdata`` holds each row's running sums.

    Stops on entering a state with ``stop`` set or after ``uniforms.size`` steps. Returns the
    visited states, ``start`` first.
    """
    path = np.empty(uniforms.size + 1, np.int64)
    path[0] = start
    s = start
    n = 1
    for k in range(uniforms.size):
        if stop[s]:
            break
        s = indices[draw_entry(indptr, cumdata, s, uniforms[k])]
        path[n] = s
        n += 1
    return path[:n]


@njit(cache=True, nogil=True)
def row_cumsum(indptr, data):
    """Running sums of ``data`` restarted at every CSR row (for :func:`sample_path`)."""
    out = np.empty(data.size)
    for i in range(indptr.size - 1):
        s = 0.0
        for t in range(indptr[i], indptr[i + 1]):
            s += data[t]
            out[t] = s
    return out


@njit(cache=True, nogil=True, inline="always")
def _row_bound(i, indptr, indices, logdata, loc, bound, lbi):
    """``log z_i`` from one Gauss-Seidel update over the region's rows (``loc >= 0``), with the
    self-loop solved exactly; returns ``(value, q_i P_ii)``."""
    mx = lbi
    d = 0.0
    for e in range(indptr[i], indptr[i + 1]):
        j = indices[e]
        if j == i:
            d = np.exp(logdata[e])
        elif loc[j] >= 0:
            v = logdata[e] + bound[loc[j]]
            if v > mx:
                mx = v
    if mx == _NEG_INF or d >= 1.0:
        return _NEG_INF, d
    acc = np.exp(lbi - mx) if lbi > _NEG_INF else 0.0
    for e in range(indptr[i], indptr[i + 1]):
        j = indices[e]
        if j != i and loc[j] >= 0:
            acc += np.exp(logdata[e] + bound[loc[j]] - mx)
    return mx + np.log(acc) - np.log1p(-d), d


@njit(cache=True, nogil=True, inline="always")
def enqueue_predecessors(i, dist, tptr, tind, queue, tail, max_hops):
    """One step of a breadth-first search along the reversed edges (``tptr``/``tind``): queue the
    unseen predecessors of ``i`` at ``queue[tail:]`` with their hop distance (none once ``i`` is
    ``max_hops`` away; ``max_hops < 0``: no limit); returns the new tail."""
    if max_hops < 0 or dist[i] < max_hops:
        for e in range(tptr[i], tptr[i + 1]):
            p = tind[e]
            if dist[p] < 0:
                dist[p] = dist[i] + 1
                queue[tail] = p
                tail += 1
    return tail


@njit(cache=True, nogil=True, inline="always")
def _join(i, m, loc, region, bound, val, dist, tptr, tind, queue, tail, max_hops):
    """Add state ``i`` to the region with bound ``val`` and queue its unseen predecessors."""
    loc[i] = m
    region[m] = i
    bound[m] = val
    return enqueue_predecessors(i, dist, tptr, tind, queue, tail, max_hops)


@njit(cache=True, nogil=True, inline="always")
def sweep_region(pptr, pind, plog, logdiag, lbl, u, tol, max_sweeps, total, trace):
    """A task's region solved in place from the lower bound ``u`` (:func:`rescaled_gauss_seidel`,
    lifted by a :func:`log_sweep` where the bound is far below the solution) until converged or
    ``max_sweeps`` sweeps in all (``total`` already made); returns ``(total, status)``."""
    status = 0
    while total < max_sweeps and status != 1:
        done, status = rescaled_gauss_seidel(pptr, pind, plog, logdiag, lbl, u, tol, max_sweeps - total, trace)
        total += done
        if status == 2:  # the bound is far below the solution somewhere: lift it in log form
            log_sweep(pptr, pind, plog, logdiag, lbl, u)
            total += 1
    return total, status


@njit(cache=True, nogil=True)
def _region_system(indptr, indices, logdata, region, m, loc):
    """The system on the states ``region[:m]`` (``loc`` their positions, -1 elsewhere), rows in
    region order: the off-diagonal CSR and the log diagonal."""
    pptr = np.zeros(m + 1, np.int64)
    for a in range(m):
        i = region[a]
        c = 0
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            if j != i and loc[j] >= 0:
                c += 1
        pptr[a + 1] = pptr[a] + c
    pind = np.empty(pptr[m], np.int64)
    plog = np.empty(pptr[m])
    logdiag = np.full(m, _NEG_INF)
    for a in range(m):
        i = region[a]
        w = pptr[a]
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            if j == i:
                logdiag[a] = logdata[e]
            elif loc[j] >= 0:
                pind[w] = loc[j]
                plog[w] = logdata[e]
                w += 1
    return pptr, pind, plog, logdiag


@njit(cache=True, nogil=True)
def basis_block(indptr, indices, logdata, tptr, tind, src_ptr, src_rows, src_logb, max_hops, floor, tol,
                max_sweeps, out, out_col):
    """Solve many positive systems ``x = A x + b_k`` in log form, each on its own region.

    Task ``k``'s support (the rows with ``b_k > 0``) is given CSR by task in ``src_ptr`` /
    ``src_rows`` / ``src_logb``. Its region grows breadth-first from that support along the
    reversed edges (``tptr``/``tind``, the transpose of the structure), computing on the way the
    lower bound of one log-domain Gauss-Seidel sweep in that order (:func:`log_sweep`). A state
    joins the region if it lies within ``max_hops`` edges of the support (``max_hops < 0``: no
    limit) and its lower bound is at least ``floor[i]`` (an empty ``floor``: no floor, the
    region is the breadth-first search and its bound one sweep in that order); a state that
    fails the floor is not expanded. The task is then solved on its region (``x = 0`` beyond)
    from that bound by :func:`rescaled_gauss_seidel` until no entry changes by more than
    ``tol`` (relative). With a floor, the states that failed it are then tried again with one
    update from the solved region (a far better bound than the first sweep's); those that now
    pass join, the region grows on from them, and the task is solved again, until none does.

    Work and memory are proportional to the regions: the buffers are reset only where a task
    touched them. The release of the GIL lets threads solve blocks of tasks side by side.

    Results go to ``out[:, out_col + k]`` (``log x``, ``-inf`` off the region) when ``out`` has
    columns (``col_ptr`` then counts each task's entries, ``rows`` and ``log_x`` are empty), else
    into the returned CSC structure. Returns ``(col_ptr, rows, log_x, sweeps,
    unconverged, status)``: ``sweeps`` the largest sweep count of a task, ``unconverged`` the
    tasks that ran out of sweeps, ``status`` 0, or 1 if some ``q_i P_ii >= 1`` (no bounded
    solution; the results are then incomplete).
    """
    n = indptr.size - 1
    K = src_ptr.size - 1
    dense = out.shape[1] > 0
    use_floor = floor.size > 0
    dist = np.full(n, -1, np.int64)
    loc = np.full(n, -1, np.int64)
    lb = np.full(n, -np.inf)
    queue = np.empty(n, np.int64)
    region = np.empty(n, np.int64)
    bound = np.empty(n)
    trace = np.empty(max_sweeps + 1)
    rows_out = np.empty(0 if dense else 1 << 16, np.int64)
    vals_out = np.empty(0 if dense else 1 << 16, np.float64)  # (col_ptr counts the entries either way)
    col_ptr = np.zeros(K + 1, np.int64)
    nnz = 0
    most = 0
    unconverged = 0
    for k in range(K):
        tail = 0
        for t in range(src_ptr[k], src_ptr[k + 1]):
            s = src_rows[t]
            if src_logb[t] == _NEG_INF:  # b = 0 there: not part of the support
                continue
            if dist[s] < 0:
                dist[s] = 0
                queue[tail] = s
                tail += 1
                lb[s] = src_logb[t]
            else:
                lb[s] = np.logaddexp(lb[s], src_logb[t])
        head = 0
        m = 0
        total = 0
        status = 0
        while True:
            if use_floor:
                while head < tail:  # grow the region, with the lower bound of one sweep in this order
                    i = queue[head]
                    head += 1
                    val, d = _row_bound(i, indptr, indices, logdata, loc, bound, lb[i])
                    if d >= 1.0:
                        return col_ptr, rows_out[:0 if dense else nnz], vals_out[:0 if dense else nnz], most, unconverged, 1
                    if val > _NEG_INF and val >= floor[i]:
                        tail = _join(i, m, loc, region, bound, val, dist, tptr, tind, queue, tail, max_hops)
                        m += 1
            else:  # the region is the breadth-first search; the bound comes from one sweep below
                while head < tail:
                    i = queue[head]
                    head += 1
                    tail = _join(i, m, loc, region, bound, _NEG_INF, dist, tptr, tind, queue, tail, max_hops)
                    m += 1
            pptr, pind, plog, logdiag = _region_system(indptr, indices, logdata, region, m, loc)
            lbl = np.empty(m)
            for a in range(m):
                lbl[a] = lb[region[a]]
            u = bound[:m]  # solved in place: the bound becomes the solution
            if not use_floor:
                u[:] = _NEG_INF
                if not log_sweep(pptr, pind, plog, logdiag, lbl, u):
                    return col_ptr, rows_out[:0 if dense else nnz], vals_out[:0 if dense else nnz], most, unconverged, 1
            total, status = sweep_region(pptr, pind, plog, logdiag, lbl, u, tol, max_sweeps, total, trace)
            if status != 1 or not use_floor:
                break
            joined = 0
            for a in range(tail):  # the states that failed the floor, against the solved region
                i = queue[a]
                if loc[i] < 0:
                    val, d = _row_bound(i, indptr, indices, logdata, loc, bound, lb[i])
                    if val > _NEG_INF and val >= floor[i]:
                        tail = _join(i, m, loc, region, bound, val, dist, tptr, tind, queue, tail, max_hops)
                        m += 1
                        joined += 1
            if joined == 0:
                break
        if status != 1:
            unconverged += 1
        if total > most:
            most = total
        if dense:
            for a in range(m):
                out[region[a], out_col + k] = bound[a]
            nnz += m  # counted, not stored here
        else:
            if nnz + m > rows_out.size:
                grow = max(rows_out.size * 2, nnz + m)
                r2 = np.empty(grow, np.int64)
                v2 = np.empty(grow, np.float64)
                r2[:nnz] = rows_out[:nnz]
                v2[:nnz] = vals_out[:nnz]
                rows_out, vals_out = r2, v2
            for a in range(m):
                rows_out[nnz] = region[a]
                vals_out[nnz] = bound[a]
                nnz += 1
        col_ptr[k + 1] = nnz
        for a in range(tail):  # reset only what this task touched
            i = queue[a]
            loc[i] = -1
            dist[i] = -1
            lb[i] = _NEG_INF
    return col_ptr, rows_out[:0 if dense else nnz], vals_out[:0 if dense else nnz], most, unconverged, 0


# ---------------------------------------------------------------- sweeps over row ranges (threads)
@njit(cache=True, nogil=True)
def scale_rows(pptr, pind, plog, logdiag, logb, phi, a, b, lo, hi):
    """Rows ``[lo, hi)`` of the scaled system of :func:`scaled_rows` around ``phi``, the self-loop
    folded in: ``a_kj = q_k Lambda_kj exp(phi_j - phi_k) / (1 - q_k P_kk)`` and
    ``b_k = b_k exp(-phi_k) / (1 - q_k P_kk)``."""
    for k in range(lo, hi):
        c = -phi[k] - np.log1p(-np.exp(logdiag[k]))
        for t in range(pptr[k], pptr[k + 1]):
            a[t] = np.exp(plog[t] + phi[pind[t]] + c)
        b[k] = np.exp(logb[k] + c) if logb[k] > _NEG_INF else 0.0


@njit(cache=True, nogil=True)
def scaled_rows(pptr, pind, a, b, phi, y, lo, hi):
    """One Gauss-Seidel pass over rows ``[lo, hi)`` of ``y = A y + b`` (scaled by
    :func:`scale_rows`), in place: ``y_k = b_k + sum_j a_kj y_j``.

    Returns ``(change, big, stop)``: the largest relative change of the pass (changes below
    ``8 eps |phi_k|``, the rounding of ``log z``, count as none), the largest new ``y`` and
    ``-1``, or the row at which the pass stopped, unwritten, because its ``y`` would exceed
    ``1e250`` (the bound was too far below the solution there)."""
    change = 0.0
    big = 0.0
    # unsigned positions: numba then checks no index for wrap-around (a third of the time)
    one = np.uint64(1)
    k = np.uint64(lo)
    end = np.uint64(hi)
    t = np.uint64(pptr[k])
    while k < end:
        s = b[k]
        e = np.uint64(pptr[k + one])
        while t < e:
            s += a[t] * y[pind[t]]
            t += one
        if not s <= 1e250:
            return change, big, np.int64(k)
        d = abs(s - y[k])
        if d > change * s and d > _EPS8 * abs(phi[k]) * s:
            change = d / s
        y[k] = s
        if s > big:
            big = s
        k += one
    return change, big, -1


@njit(cache=True, nogil=True)
def recentre_rows(phi, y, lo, hi):
    """``phi += log y``, ``y = 1`` on rows ``[lo, hi)`` (the same ``z = exp(phi) y``)."""
    for k in range(lo, hi):
        phi[k] += np.log(y[k])
        y[k] = 1.0


@njit(cache=True, nogil=True)
def block_plan(pptr, pind, cuts):
    """How the rows ``[cuts[p], cuts[p+1])`` of a system in sweep order may be swept block by block
    side by side with exactly the values of one Gauss-Seidel sweep over all rows in order.

    Returns ``(head_end, tail_start, ok)``. Block ``p``'s head ``[cuts[p], head_end[p])`` holds
    its rows that read block ``p-1`` and the rows block ``p-1`` reads; its tail
    ``[tail_start[p], cuts[p+1])`` those for block ``p+1``. ``ok`` is False when a row reads a
    block beyond its neighbours or a block's head and tail overlap (no such schedule then).
    """
    B = cuts.size - 1
    head_end = cuts[:-1].copy()
    tail_start = cuts[1:].copy()
    ok = True
    p = 0
    for i in range(cuts[B]):
        while i >= cuts[p + 1]:
            p += 1
        for t in range(pptr[i], pptr[i + 1]):
            j = np.int64(pind[t])
            if cuts[p] <= j < cuts[p + 1]:
                continue
            if p + 1 < B and cuts[p + 1] <= j < cuts[p + 2]:
                tail_start[p] = min(tail_start[p], i)
                head_end[p + 1] = max(head_end[p + 1], j + 1)
            elif p > 0 and cuts[p - 1] <= j < cuts[p]:
                head_end[p] = max(head_end[p], i + 1)
                tail_start[p - 1] = min(tail_start[p - 1], j)
            else:
                ok = False
    for p in range(B):
        if head_end[p] > tail_start[p]:
            ok = False
    return head_end, tail_start, ok


@njit(cache=True, nogil=True)
def log_bellman_rows(indptr, indices, logdata, logb, u, gamma, out, lo, hi):
    """Rows ``[lo, hi)`` of :func:`log_bellman`."""
    none = np.zeros(0)
    for i in range(lo, hi):
        mx, s = row_logsumexp(indptr[i], indptr[i + 1], logdata, none, indices, u, gamma, logb[i])
        out[i] = _NEG_INF if mx == _NEG_INF else mx + np.log(s)


@njit(cache=True, nogil=True)
def mdp_layout(indptr, indices, data, r, A, order, pos, dead):
    """The stacked MDP ``(S * A, S)`` CSR restricted to the states ``order`` and laid out in that
    order: row ``k * A + a`` is action ``a`` of ``order[k]``, columns are positions in ``order``
    (``pos``, -1 elsewhere). Entries into other states are dropped (terminals are worth 0); a
    row with a positive probability of entering a ``dead`` state gets reward ``-inf``.
    Returns ``(pptr, pind, pdata, pr)``."""
    m = order.size
    pptr = np.zeros(m * A + 1, np.int64)
    for k in range(m):
        for a in range(A):
            row = order[k] * A + a
            c = 0
            for t in range(indptr[row], indptr[row + 1]):
                if pos[indices[t]] >= 0:
                    c += 1
            pptr[k * A + a + 1] = pptr[k * A + a] + c
    pind = np.empty(pptr[m * A], np.uint32)
    pdata = np.empty(pptr[m * A])
    pr = np.empty(m * A)
    for k in range(m):
        for a in range(A):
            row = order[k] * A + a
            w = pptr[k * A + a]
            rr = r[row]
            for t in range(indptr[row], indptr[row + 1]):
                j = indices[t]
                if pos[j] >= 0:
                    pind[w] = pos[j]
                    pdata[w] = data[t]
                    w += 1
                elif dead[j] and data[t] > 0:
                    rr = _NEG_INF
            pr[k * A + a] = rr
    return pptr, pind, pdata, pr


@njit(cache=True, nogil=True)
def bellman_rows(pptr, pind, pdata, r, A, V, gamma, lo, hi):
    """One Gauss-Seidel pass of the Bellman optimality backup (2.3.6) over states ``[lo, hi)`` of
    an :func:`mdp_layout`, in place. Returns ``(change, 0.0, -1)``: the largest ``|change|``."""
    change = 0.0
    one = np.uint64(1)
    nA = np.uint64(A)
    k = np.uint64(lo)
    end = np.uint64(hi)
    row = k * nA
    t = np.uint64(pptr[row])
    while k < end:  # unsigned positions, as in scaled_rows
        best = _NEG_INF
        for _ in range(A):
            acc = 0.0
            e = np.uint64(pptr[row + one])
            while t < e:
                acc += pdata[t] * V[pind[t]]
                t += one
            q = r[row] + gamma * acc
            if q > best:
                best = q
            row += one
        d = abs(best - V[k])
        if d > change:
            change = d
        V[k] = best
        k += one
    return change, 0.0, -1


# ---------------------------------------------------------------- systems built from P itself (no copies)
@njit(cache=True, nogil=True)
def grid_entries(state_index, terminal, stay_weight):
    """The number of entries of :func:`grid_passive`'s arrays, to allocate them."""
    h, w = state_index.shape
    nnz = 0
    for r in range(h):
        for c in range(w):
            if state_index[r, c] < 0:
                continue
            if terminal[r, c]:
                nnz += 1
                continue
            moves = 0
            if r > 0 and state_index[r - 1, c] >= 0:
                moves += 1
            if c > 0 and state_index[r, c - 1] >= 0:
                moves += 1
            if c + 1 < w and state_index[r, c + 1] >= 0:
                moves += 1
            if r + 1 < h and state_index[r + 1, c] >= 0:
                moves += 1
            nnz += moves + (1 if moves == 0 or stay_weight > 0.0 else 0)
    return nnz


@njit(cache=True, nogil=True, inline="always")
def _grid_entry(indices, data, t, j, weight, total):
    """Entry ``t`` of a grid row: column ``j``, probability ``weight / total``, if ``weight > 0``;
    returns the next entry's position."""
    if weight > 0.0:
        indices[t] = j
        data[t] = weight / total
        return t + 1
    return t


@njit(cache=True, nogil=True)
def grid_passive(state_index, terminal, stay_weight, indptr, indices, data):
    """The passive dynamics of a grid world written into CSR arrays ``(indptr, indices, data)``
    (sized by :func:`grid_entries`; the caller allocates them, as numpy arrays of the index
    dtype it wants) in one pass over the cells (:meth:`lmdp.GridWorld.to_lmdp`).

    ``state_index`` is the ``(h, w)`` state of each cell (-1: obstacle), numbered row-major;
    ``terminal`` the ``(h, w)`` mask of holes and goals. A terminal row is its own state with
    probability 1; a free cell's row holds its admissible moves (a neighbour that is a state)
    with weight 1 and the stay with weight ``stay_weight`` (1 where no move is admissible),
    divided by their sum (summed in column order: up, left, stay, right, down, which is also
    the order of the state indices), entries of weight 0 left out.
    """
    h, w = state_index.shape
    indptr[0] = 0
    t = 0
    for r in range(h):  # states are numbered row-major: row i is written after row i - 1
        for c in range(w):
            i = state_index[r, c]
            if i < 0:
                continue
            if terminal[r, c]:
                indices[t] = i
                data[t] = 1.0
                t += 1
                indptr[i + 1] = t
                continue
            up = state_index[r - 1, c] if r > 0 else -1
            left = state_index[r, c - 1] if c > 0 else -1
            right = state_index[r, c + 1] if c + 1 < w else -1
            down = state_index[r + 1, c] if r + 1 < h else -1
            wu, wl = (1.0 if up >= 0 else 0.0), (1.0 if left >= 0 else 0.0)
            wr, wd = (1.0 if right >= 0 else 0.0), (1.0 if down >= 0 else 0.0)
            stay = stay_weight if wu + wl + wr + wd > 0.0 else 1.0
            s = wu + wl + stay + wr + wd  # in column order, as numpy sums a row of the five weights
            t = _grid_entry(indices, data, t, up, wu, s)
            t = _grid_entry(indices, data, t, left, wl, s)
            t = _grid_entry(indices, data, t, i, stay, s)
            t = _grid_entry(indices, data, t, right, wr, s)
            t = _grid_entry(indices, data, t, down, wd, s)
            indptr[i + 1] = t


@njit(cache=True, nogil=True)
def terminal_edge_entries(indptr, indices, terminal):
    """``(rows, entries)`` of the stored entries of ``P`` from a non-terminal state into a
    terminal one, in CSR order: the row's index in N and the entry's position in ``P.data``."""
    n = indptr.size - 1
    count = 0
    for i in range(n):
        if not terminal[i]:
            for e in range(indptr[i], indptr[i + 1]):
                if terminal[indices[e]]:
                    count += 1
    rows = np.empty(count, np.int64)
    entries = np.empty(count, np.int64)
    t = 0
    k = 0  # i's index in N
    for i in range(n):
        if terminal[i]:
            continue
        for e in range(indptr[i], indptr[i + 1]):
            if terminal[indices[e]]:
                rows[t] = k
                entries[t] = e
                t += 1
        k += 1
    return rows, entries


@njit(cache=True, nogil=True)
def nn_transpose(indptr, indices, u, terminal):
    """The transpose ``(tptr, tind)``, over the non-terminal states, of the edges ``i -> j`` of
    ``P`` (stored entries, all positive) between non-terminal states with ``u_i > -inf``: the
    structure of :attr:`lmdp.LMDP.log_system` without transition rewards, transposed
    (:func:`transpose_as`; ``tind`` of ``indices``' dtype), read from ``P`` itself."""
    n = indptr.size - 1
    pos = np.empty(n, np.int64)  # index in N
    m = 0
    for i in range(n):
        pos[i] = -1 if terminal[i] else m
        m += not terminal[i]
    tptr = np.zeros(m + 1, np.int64)
    for i in range(n):
        if terminal[i] or u[i] == _NEG_INF:
            continue
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            if not terminal[j]:
                tptr[pos[j] + 1] += 1
    for j in range(m):
        tptr[j + 1] += tptr[j]
    tind = np.empty(tptr[m], indices.dtype)
    for i in range(n):  # tptr[j] is where column j's next entry goes, then column j + 1's start
        if terminal[i] or u[i] == _NEG_INF:
            continue
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            if not terminal[j]:
                tind[tptr[pos[j]]] = pos[i]
                tptr[pos[j]] += 1
    for j in range(m, 0, -1):  # back to column starts
        tptr[j] = tptr[j - 1]
    tptr[0] = 0
    return tptr, tind


@njit(cache=True, nogil=True)
def ordered_lengths(indptr, indices, logw, u, loc, pptr):
    """Row lengths of :func:`ordered_fill`'s system into ``pptr[1:]`` (the caller allocates it
    zeroed and sums it), in one pass over ``P`` in its own row order."""
    for i in range(indptr.size - 1):
        k = loc[i]
        if k < 0:
            continue
        c = 0
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            if j != i and loc[j] >= 0 and u[i] + logw[e] > _NEG_INF:
                c += 1
        pptr[k + 1] = c


@njit(cache=True, nogil=True)
def ordered_fill(indptr, indices, logw, u, loc, pptr, pind, plog, logdiag):
    """:func:`permute_system` of :attr:`lmdp.LMDP.log_system` in sweep order, read from ``P``
    itself without building the log system, into arrays the caller allocates (``pptr`` from
    :func:`ordered_lengths`, ``logdiag`` filled with ``-inf``).

    ``loc[i]`` is state ``i``'s row in sweep order (-1 for a terminal state or one without a
    value); the coefficient of an entry is ``u_i + logw_e`` (``log(q_i Lambda_ij)``), and
    entries into terminal states or of coefficient ``-inf`` are left out, as the log system
    leaves them. One pass over ``P`` in its own row order (each row written at its place in
    sweep order), entries in ``P``'s column order: the arrays of :func:`permute_system`.
    """
    for i in range(indptr.size - 1):
        k = loc[i]
        if k < 0:
            continue
        t = pptr[k]
        for e in range(indptr[i], indptr[i + 1]):
            v = u[i] + logw[e]
            if v == _NEG_INF:
                continue
            j = indices[e]
            if j == i:
                logdiag[k] = v
            elif loc[j] >= 0:
                pind[t] = loc[j]
                plog[t] = v
                t += 1


@njit(cache=True, nogil=True)
def ordered_bellman_rows(pptr, pind, plog, logdiag, lb, u, order, out, lo, hi):
    """Rows ``[lo, hi)`` of :func:`log_bellman` (``gamma = 1``) on a system in sweep order
    (:func:`permute_system`'s ``order``; ``lb`` and ``u`` in that order too), the terms summed in
    exactly the order :func:`log_bellman` sums them on the system over N: the right side first,
    then the row's entries by column in N, the diagonal among them where its column falls
    (``order`` gives each row's column in N). Columns outside ``order`` hold ``u = -inf`` there
    and add nothing, so the result is bit for bit the same."""
    for k in range(lo, hi):
        own = order[k]
        dk = logdiag[k] + u[k]
        mx = lb[k]
        if dk > mx:
            mx = dk
        for t in range(pptr[k], pptr[k + 1]):
            v = plog[t] + u[pind[t]]
            if v > mx:
                mx = v
        if mx == _NEG_INF:
            out[k] = _NEG_INF
            continue
        s = np.exp(lb[k] - mx) if lb[k] > _NEG_INF else 0.0
        diag = dk > _NEG_INF
        for t in range(pptr[k], pptr[k + 1]):
            j = pind[t]
            if diag and order[j] > own:
                s += np.exp(dk - mx)
                diag = False
            v = plog[t] + u[j]
            if v > _NEG_INF:
                s += np.exp(v - mx)
        if diag:
            s += np.exp(dk - mx)
        out[k] = mx + np.log(s)
