"""The essay's 10 x 19 map: build + solve + policy, median in-process time.

The essay reports 31.3 ms for the LMDP in MATLAB (chapter 5). Target: <= 1 ms.

Run: ``.venv/bin/python benchmarks/bench_paper.py [--repeat 500]``
"""

from __future__ import annotations

import argparse
import os
import sys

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
    print(f"# paper map {grid.shape[0]} x {grid.shape[1]}, {model.n_states} states, method {sol.method}, "
          f"{sol.n_iter} iteration(s), residual {sol.residual:.1e}")
    print(f"{'step':<34}{'median ms':>10}")
    print(f"{'parse map':<34}{1e3 * t_parse:>10.3f}")
    print(f"{'to_lmdp (build + validate)':<34}{1e3 * t_build:>10.3f}")
    print(f"{'solve':<34}{1e3 * t_solve:>10.3f}")
    print(f"{'parse + build + solve + policy':<34}{1e3 * t_all:>10.3f}")
    print(f"essay (MATLAB): {1e3 * ESSAY_SECONDS:.1f} ms -> {ESSAY_SECONDS / t_all:.0f}x faster; "
          f"target <= 1 ms: {'OK' if t_all <= 1e-3 else 'MISSED'}")


if __name__ == "__main__":
    main()
