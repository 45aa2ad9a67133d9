"""The essay's 10 x 19 map: build + solve + policy, median in-process time.

The essay reports 31.3 ms for the LMDP in MATLAB (chapter 5). Targets: <= 1 ms, and within 3x of a
bare ``scipy.sparse.linalg.spsolve`` of the same (3.1.20) system built from the same arrays (same run).

Run: ``.venv/bin/python benchmarks/bench_paper.py [--repeat 500]``
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

sys.path.insert(0, os.path.dirname(__file__))
from _common import median_time  # noqa: E402

import lmdp  # noqa: E402

ESSAY_SECONDS = 0.0313


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=500)
    a = ap.parse_args()
    text = lmdp.GridWorld.named("paper").to_text()

    def end_to_end():
        model = lmdp.GridWorld.from_text(text).to_lmdp()
        sol = lmdp.solve(model)
        return sol, sol.policy

    t_all, (sol, pi) = median_time(end_to_end, repeat=a.repeat, warmup=20)
    grid = lmdp.GridWorld.from_text(text)
    t_build, model = median_time(grid.to_lmdp, repeat=a.repeat, warmup=5)
    t_parse, _ = median_time(lambda: lmdp.GridWorld.from_text(text), repeat=a.repeat, warmup=5)
    t_solve, sol = median_time(lambda: lmdp.solve(model), repeat=a.repeat, warmup=5)
    P, r, term, T = model.P, np.asarray(model.rewards), model.terminal, model.temperature

    def bare():  # (3.1.20) from the same arrays: (I - Q_N P_NN) z_N = Q_N P_NT z_T, one spsolve
        N, Tm = np.flatnonzero(~term), np.flatnonzero(term)
        q = np.exp(r / T)
        PN = P[N]
        A = sp.identity(N.size, format="csc") - sp.diags(q[N]) @ PN[:, N]
        return spla.spsolve(A.tocsc(), q[N] * (PN[:, Tm] @ q[Tm]))

    t_bare, z_bare = median_time(bare, repeat=a.repeat, warmup=5)
    gap = float(np.max(np.abs(np.log(z_bare) - sol.V[model.N] / T)))
    print(f"# paper map {grid.shape[0]} x {grid.shape[1]}, {model.n_states} states, method {sol.method}, "
          f"{sol.n_iter} iteration(s), residual {sol.residual:.1e}")
    print(f"{'step':<34}{'median ms':>10}")
    print(f"{'parse map':<34}{1e3 * t_parse:>10.3f}")
    print(f"{'to_lmdp (build + validate)':<34}{1e3 * t_build:>10.3f}")
    print(f"{'solve':<34}{1e3 * t_solve:>10.3f}")
    print(f"{'parse + build + solve + policy':<34}{1e3 * t_all:>10.3f}")
    print(f"{'bare scipy spsolve of (3.1.20)':<34}{1e3 * t_bare:>10.3f}   (system built from the same arrays; "
          f"max |log z - log z_spsolve| {gap:.1e})")
    print(f"essay (MATLAB): {1e3 * ESSAY_SECONDS:.1f} ms -> {ESSAY_SECONDS / t_all:.0f}x faster; "
          f"target <= 1 ms: {'OK' if t_all <= 1e-3 else 'MISSED'}")
    print(f"pipeline / bare spsolve: {t_all / t_bare:.2f}x; target <= 3x: {'OK' if t_all <= 3 * t_bare else 'MISSED'}")


if __name__ == "__main__":
    main()
