"""Z-learning against Q-learning: samples needed to bring the error of V under 1%.

On `paper` and on a 30 x 30 random map (seed 1), each learner is measured against its own
problem's optimum (Z-learning: the LMDP's exact V; Q-learning: value iteration's V* of the
grid's MDP). Two error measures: the normalised max error over all states with a finite
value, and the relative error at the start state; with episodes restarting at X and, for the
max error, at random states (so that every state gets visited).

Run: ``.venv/bin/python benchmarks/bench_zlearning.py [--budget 2000000] [--seeds 3]``
"""

from __future__ import annotations

import argparse

import numpy as np

import lmdp
from lmdp.experiments.z_vs_q import compare_with_q_learning


def _fmt(values) -> str:
    vals = [v for v in values if v is not None]
    if not vals:
        return "never"
    med = f"{np.median(vals):,.0f}"
    return med if len(vals) == len(values) else f"{med} ({len(vals)}/{len(values)} seeds)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=int, default=2_000_000)
    ap.add_argument("--seeds", type=int, default=3)
    a = ap.parse_args()
    maps = {"paper": lmdp.GridWorld.named("paper"), "random 30x30 (seed 1)": lmdp.GridWorld.random(30, 30, rng=1)}
    print(f"# samples (transitions) until the error of V is below 1%: median over {a.seeds} seeds, budget {a.budget:,}")
    print(f"{'map':<24}{'restart':<9}{'error':<7}{'Z passive':>22}{'Z greedy':>22}{'Q-learning':>22}")
    for name, grid in maps.items():
        for restart, which in (("start", "start"), ("random", "max")):
            runs = [compare_with_q_learning(grid, budget=a.budget, rng=s, restart=restart) for s in range(a.seeds)]
            hits = {k: [r.samples_to(0.01, which=which)[k] for r in runs] for k in ("z_passive", "z_greedy", "q_learning")}
            print(f"{name:<24}{restart:<9}{which:<7}{_fmt(hits['z_passive']):>22}{_fmt(hits['z_greedy']):>22}"
                  f"{_fmt(hits['q_learning']):>22}")
    print("Z greedy samples from its current controlled policy with importance weights (Todorov 2009).")


if __name__ == "__main__":
    main()
