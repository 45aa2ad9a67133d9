"""The optimal controlled transitions (3.1.13, 3.2.3) and sampling from them.

The policy is a sparse matrix with exactly ``P``'s sparsity pattern: ``O(nnz(P))`` memory
instead of the dense ``O(|S|^2)`` matrix that the essay's future-work section worries about.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from . import _kernels
from ._validate import RngLike, check_count, check_state
from .model import LMDP

__all__ = ["controlled_policy", "most_likely_path", "sample_trajectory"]


def controlled_policy(model: LMDP, log_z: np.ndarray, *, gamma: float = 1.0) -> sp.csr_matrix:
    """Optimal controlled transitions ``pi_ij = Lambda_ij z_j^gamma / sum_k Lambda_ik z_k^gamma``.

    Parameters
    ----------
    model : LMDP
    log_z : ndarray, shape (n,)
        ``log z = V / temperature`` for every state (``-inf`` allowed).
    gamma : float, optional
        Discount factor; 1 for the first-exit problem (3.1.13), ``< 1`` for (3.1.22).

    Returns
    -------
    scipy.sparse.csr_matrix
        Row-stochastic, with ``P``'s sparsity pattern (entries may be exactly 0 where
        ``z_j = 0``). Terminal rows stay absorbing. A row from which no state with a finite
        value can be reached keeps the passive dynamics.

    Notes
    -----
    Computed in log form, ``pi_ij = exp(log Lambda_ij + gamma log z_j - logsumexp_k(...))``,
    so it is exact where ``z`` itself underflows. With transition rewards this is (3.2.3).
    """
    P = model.P
    u = np.asarray(log_z, dtype=np.float64) * gamma if gamma != 1.0 else np.asarray(log_z, dtype=np.float64)
    data = np.empty(P.nnz)
    _kernels.log_policy_data(P.indptr, P.indices, model.log_Lambda_data, u, P.data, data)
    return sp.csr_matrix((data, P.indices.copy(), P.indptr.copy()), shape=P.shape)


def sample_trajectory(
    policy: sp.csr_matrix, start: int, stop: np.ndarray, *, rng: RngLike = None, max_steps: int = 10_000
) -> np.ndarray:
    """Sample a state trajectory from a row-stochastic CSR matrix.

    Parameters
    ----------
    policy : scipy.sparse.csr_matrix
        Transition matrix to follow, rows = from-state.
    start : int
        First state.
    stop : ndarray of bool
        The walk ends on entering a state with ``stop`` set (terminal states).
    rng : numpy.random.Generator, int or None
        Source of randomness (``numpy.random.default_rng(rng)``).
    max_steps : int
        Most transitions to take.

    Returns
    -------
    ndarray of int
        The visited states, ``start`` first.
    """
    start = check_state("start", start, policy.shape[0])
    max_steps = check_count("max_steps", max_steps, 0)
    rng = np.random.default_rng(rng)
    cum = _kernels.row_cumsum(policy.indptr, policy.data)
    stop = np.asarray(stop, dtype=np.bool_)
    if max_steps > _CHECK_ENDS_ABOVE:
        _check_walk_can_end(policy, start, stop, max_steps)
    # Uniforms are drawn in growing chunks, not max_steps of them up front: a 6-step path with
    # max_steps=10**12 costs 6 draws' memory. Consecutive draws continue one stream, so the path
    # equals the one from a single draw of max_steps uniforms (same seed, same path).
    parts, s, left, chunk = [np.array([start], dtype=np.int64)], start, max_steps, 64
    while left > 0 and not stop[s]:
        k = min(chunk, left)
        path = _kernels.sample_path(policy.indptr, policy.indices, cum, stop, s, rng.random(k))
        parts.append(path[1:])
        s, left, chunk = int(path[-1]), left - (path.size - 1), min(2 * chunk, 1 << 20)
        if path.size - 1 < k:  # stopped inside the chunk
            break
    return np.concatenate(parts)


#: ``sample_trajectory`` checks that a walk can end before it may take more steps than this.
_CHECK_ENDS_ABOVE = 10_000_000


def _check_walk_can_end(policy: sp.csr_matrix, start: int, stop: np.ndarray, max_steps: int) -> None:
    """Refuse a walk that can never enter ``stop`` and so would fill ``max_steps`` states of memory."""
    from scipy.sparse.csgraph import breadth_first_order

    seen = breadth_first_order(policy, start, directed=True, return_predecessors=False)
    if not stop[seen].any():
        raise ValueError(
            f"the walk from state {start} can never reach a terminal state, so it would take all max_steps="
            f"{max_steps:,} steps ({8 * (max_steps + 1) / 2**30:.3g} GiB of states): give a smaller max_steps"
        )


def most_likely_path(policy: sp.csr_matrix, start: int, targets: ArrayLike) -> np.ndarray:
    """The single most probable trajectory from ``start`` into any state of ``targets``.

    Maximises the product of ``policy`` entries along the path (Dijkstra on ``-log pi``);
    self-loops never help and are ignored.

    Parameters
    ----------
    policy : scipy.sparse.csr_matrix
        Transition matrix to follow, rows = from-state (e.g. :meth:`lmdp.Solution.policy`).
    start : int
        First state.
    targets : array_like of bool, shape (n_states,)
        The states to reach (e.g. the model's ``terminal`` mask).

    Returns
    -------
    ndarray of int
        States from ``start`` to the first target reached, or just ``[start]`` when no target
        can be reached.
    """
    from scipy.sparse.csgraph import dijkstra

    W = policy.tocsr(copy=True)
    W.setdiag(0.0)
    W.eliminate_zeros()
    with np.errstate(divide="ignore"):
        W.data = -np.log(W.data) + 1e-300  # keep probability-one moves as edges
    dist, pred = dijkstra(W, indices=int(start), return_predecessors=True)
    tg = np.flatnonzero(np.asarray(targets, dtype=bool) & np.isfinite(dist))
    if tg.size == 0:
        return np.array([int(start)], dtype=np.int64)
    end = int(tg[np.argmin(dist[tg])])
    path = [end]
    while path[-1] != start:
        path.append(int(pred[path[-1]]))
    return np.asarray(path[::-1], dtype=np.int64)
