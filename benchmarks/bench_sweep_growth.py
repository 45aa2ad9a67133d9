"""Why the sweeps of ``stable`` grow with the grid: backward steps of the optimal chain (issue 14, target 4).

``stable`` sweeps the states in hop order from the rewarding terminals. Linearised about the
solution, the relative error of a sweep obeys ``e <- (I - F)^-1 B e``, where ``F`` and ``B`` are the
optimal controlled policy's steps towards lower and higher hop distance: one sweep follows any
number of steps towards the goal but only one step away from it. So after ``k`` sweeps the
relative error at state ``i`` is (to first order) the probability that the optimal chain from
``i`` makes more than ``k`` steps away from the goal before it ends, and the sweep count is the
``tol`` quantile of that number for the worst state, whatever the start (a better start only
scales the error; over-relaxation or Krylov acceleration built from sweeps reach one more
backward step per sweep as well).

For each open ``side x side`` grid (goal in a corner) this prints the sweeps of ``lmdp.solve``
and, measured independently by sampling ``--walks`` paths of the solved policy
(:attr:`lmdp.Solution.policy`) from the state farthest from the goal, the mean and spread of
their steps that increase the hop distance, and the ``tol`` upper quantile of a Poisson law
of that mean: the predicted sweep count. The mean grows in proportion to the side (the paths'
length), which is what makes the 10^7-state solve take more than 12x the 10^6 one.

Run: ``.venv/bin/python benchmarks/bench_sweep_growth.py [--sides 100,300,1000] [--walks 400]``
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from scipy import stats

import lmdp
from lmdp import _kernels


def backward_steps(model: lmdp.LMDP, sol: lmdp.Solution, walks: int, seed: int) -> tuple[np.ndarray, int]:
    """Steps away from the terminals (hop distance up) of ``walks`` paths of ``sol``'s policy from
    the state farthest from them, and that state's hop distance."""
    P, terminal = model.P, np.asarray(model.terminal)
    hops = _kernels.hop_distance(P.indptr, P.indices, terminal, ~terminal)
    far = int(np.argmax(hops))
    pi = sol.policy
    cum = _kernels.row_cumsum(pi.indptr, pi.data)  # once: the compiled walk of lmdp.sample_trajectory
    rng = np.random.default_rng(seed)
    counts = np.empty(walks, dtype=np.int64)
    for w in range(walks):
        path = _kernels.sample_path(pi.indptr, pi.indices, cum, terminal, far, rng.random(100 * int(hops[far]) + 100))
        if not terminal[path[-1]]:
            raise RuntimeError(f"a path from state {far} did not end within {path.size - 1} steps")
        h = hops[path]
        counts[w] = np.count_nonzero(h[1:] > h[:-1])
    return counts, int(hops[far])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sides", default="100,300,1000")
    ap.add_argument("--walks", type=int, default=400, help="sampled paths per size")
    ap.add_argument("--tol", type=float, default=1e-10, help="tol of lmdp.solve")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    lmdp.solve(lmdp.GridWorld.open(20, 20, goal=(0, 0)).to_lmdp())  # kernels loaded
    print(f"# open grids, goal in a corner; tol {a.tol:g}; {a.walks} paths per size; "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"{'side':>6}{'states':>12}{'solve s':>9}{'sweeps':>8}{'far hops':>10}{'back mean':>11}{'sd':>6}"
          f"{'max':>6}{'predicted':>11}")
    for side in (int(s) for s in a.sides.split(",")):
        model = lmdp.GridWorld.open(side, side, goal=(0, 0)).to_lmdp()
        t = time.perf_counter()
        sol = lmdp.solve(model, tol=a.tol)
        seconds = time.perf_counter() - t
        counts, far = backward_steps(model, sol, a.walks, a.seed)
        predicted = stats.poisson.isf(a.tol, counts.mean())
        print(f"{side:>6}{model.n_states:>12,}{seconds:>9.2f}{sol.n_iter:>8}{far:>10}{counts.mean():>11.1f}"
              f"{counts.std():>6.1f}{counts.max():>6}{predicted:>11.0f}")


if __name__ == "__main__":
    main()
