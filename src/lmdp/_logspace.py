"""Log-space helpers shared by the modules: grouped log-sum-exp and inverse index maps.

One implementation, tested once against :func:`scipy.special.logsumexp` on the edge cases
(``-inf`` terms, empty groups, a single term, terms far apart), instead of the same lines
in every module.
"""

from __future__ import annotations

import numpy as np

__all__ = ["segment_logsumexp", "segment_max", "inverse_index"]


def segment_max(values: np.ndarray, segments: np.ndarray, n: int) -> np.ndarray:
    """``out[k] = max(values[segments == k])`` along the first axis (``values`` may have more
    axes: one group per row of ``segments``), ``-inf`` for an empty group."""
    out = np.full((n,) + np.shape(values)[1:], -np.inf)
    if values.size:
        np.maximum.at(out, segments, values)
    return out


def segment_logsumexp(values: np.ndarray, segments: np.ndarray, n: int, *,
                      weights: np.ndarray | None = None) -> np.ndarray:
    """``out[k] = log(sum_{i: segments[i] = k} weights_i exp(values_i))`` for ``k < n``, along
    the first axis of ``values`` (further axes are kept: columns summed separately).

    Groups with no term, or only ``-inf`` terms (or zero weights), give ``-inf`` exactly; no
    warning is raised and nothing over- or underflows (each group is shifted by its maximum).
    ``weights`` must be ``>= 0`` (a signed sum is not a logarithm).
    """
    values = np.asarray(values, dtype=np.float64)
    segments = np.asarray(segments)
    if (values.ndim == 1 and weights is None and segments.shape == values.shape and values.size
            and np.issubdtype(segments.dtype, np.integer) and segments[0] >= 0 and segments[-1] < n
            and np.all(segments[1:] >= segments[:-1])):  # sorted (a model's edges by row): one compiled pass
        from ._kernels import sorted_segment_logsumexp

        out = np.empty(n)
        sorted_segment_logsumexp(values, segments, out)
        return out
    if 0 < 8 * np.shape(values)[0] < n:  # few terms for many groups (a task's terminal edges): on the groups used
        return _few_terms(values, segments, n, weights)
    mx = segment_max(values, segments, n)
    fin = np.isfinite(mx)
    acc = np.zeros(mx.shape)
    if values.size:
        shift = np.where(fin, mx, 0.0)[segments]
        with np.errstate(invalid="ignore", under="ignore"):
            terms = np.exp(values - shift)
        terms[~np.isfinite(values)] = 0.0  # -inf terms (and the shift of an all -inf group)
        if weights is not None:
            terms = terms * np.asarray(weights, dtype=np.float64)
        np.add.at(acc, segments, terms)
    out = np.full(mx.shape, -np.inf)
    ok = fin & (acc > 0)
    out[ok] = mx[ok] + np.log(acc[ok])
    return out


def _few_terms(values: np.ndarray, segments: np.ndarray, n: int, weights) -> np.ndarray:
    """:func:`segment_logsumexp` over the groups that have terms only (then one array of ``n``)."""
    if segments.ndim == 1 and np.all(segments[1:] >= segments[:-1]):  # sorted (a model's edges by row): no sort
        first = np.empty(segments.size, dtype=bool)
        first[:1] = True
        np.not_equal(segments[1:], segments[:-1], out=first[1:])
        used, at = segments[first], np.cumsum(first) - 1
    else:
        used, at = np.unique(segments, return_inverse=True)
    out = np.full((n,) + values.shape[1:], -np.inf)
    out[used] = segment_logsumexp(values, at.reshape(segments.shape), used.size, weights=weights)
    return out


def inverse_index(idx: np.ndarray, n: int) -> np.ndarray:
    """``pos`` of length ``n`` with ``pos[idx[k]] = k`` and ``-1`` elsewhere (int64)."""
    pos = np.full(n, -1, dtype=np.int64)
    pos[np.asarray(idx)] = np.arange(np.size(idx), dtype=np.int64)
    return pos
