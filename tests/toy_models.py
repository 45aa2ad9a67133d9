"""Small models shared by the multitask, strategy, composition, cluster, average-cost and inverse tests."""

from __future__ import annotations

import numpy as np

from lmdp.domains import GridWorld
from lmdp.model import LMDP
from lmdp.solve import solve


def random_model(seed: int, n: int = 9, n_T: int = 3, *, terminal_rewards: bool = False,
                 unreachable: bool = False) -> LMDP:
    """A dense random LMDP whose last ``n_T`` states are terminal; every other state can end.

    ``terminal_rewards`` draws terminal rewards in [-2, 2] (else 0); ``unreachable`` makes
    state 0 a self-loop that no state enters (no value). Same seed, same model.
    """
    rng = np.random.default_rng(seed)
    P = rng.random((n, n)) * (rng.random((n, n)) < 0.6)
    P[: n - n_T, n - n_T:] += 0.05  # every non-terminal state can end
    terminal = np.arange(n) >= n - n_T
    if unreachable:  # state 0 loops on itself: no value
        P[0] = 0.0
        P[0, 0] = 1.0
        P[1:, 0] = 0.0
    P[terminal] = 0.0
    P[terminal, terminal] = 1.0
    P /= P.sum(axis=1, keepdims=True)
    r_T = rng.uniform(-2, 2, n) if terminal_rewards else 0.0
    r = np.where(terminal, r_T, -rng.uniform(0.1, 2, n))
    if unreachable:
        r[0] = -1.0
    return LMDP(P, r, terminal, temperature=float(rng.uniform(0.5, 2)))


def goals_grid(size: int, k: int, seed: int) -> GridWorld:
    rng = np.random.default_rng(seed)
    cells = np.full((size, size), ".")
    cells.flat[rng.choice(size * size, size=k, replace=False)] = "$"
    return GridWorld.from_text("\n".join("".join(r) for r in cells))


def flat_columns(model: LMDP, Q_T: np.ndarray | None = None) -> np.ndarray:
    """``log Z_N`` by one flat Newton solve per basis task (the reference)."""
    K = model.T.size if Q_T is None else Q_T.shape[1]
    out = np.empty((model.N.size, K))
    for k in range(K):
        q = np.eye(model.T.size)[:, k] if Q_T is None else Q_T[:, k]
        with np.errstate(divide="ignore"):
            r_T = np.log(q) * model.temperature
        out[:, k] = solve(model.with_terminal_rewards(r_T), method="newton", tol=1e-14).V[model.N] / model.temperature
    return out


def ring(n: int) -> np.ndarray:
    """Dense passive dynamics of a ring of ``n`` states: each one stays or steps to either
    neighbour with probability 1/3 (irreducible, slowly mixing for large ``n``)."""
    P = np.zeros((n, n))
    for i in range(n):
        P[i, [i - 1, i, (i + 1) % n]] = 1.0 / 3.0
    return P
