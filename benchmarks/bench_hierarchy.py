"""The O(n log n) claim of section 4.3, measured: hierarchy presolve against the flat basis.

Rooms maps of 9 x 9 rooms joined by doorways (the subtask states), n from about 10^3 to
10^6 cells. The hierarchy (:class:`lmdp.hierarchy.LocalHierarchicalLMDP`) solves each basis
task on its neighbourhood; the flat basis (:class:`lmdp.MultitaskLMDP` on the same
augmented layer) solves every task on the whole map, so it stops at the sizes that fit in
the time budget. Prints seconds, fitted exponents (log-log least squares) and, on the
largest map, the HLMDP success rate over 100 runs.

Run: ``.venv/bin/python benchmarks/bench_hierarchy.py [--max-rooms 100] [--flat-max 10] [--runs 100]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import lmdp
from lmdp.hierarchy import LocalHierarchicalLMDP, augment


def fit(ns, ts) -> float:
    return float(np.polyfit(np.log(ns), np.log(ts), 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-rooms", type=int, default=100)
    ap.add_argument("--flat-max", type=int, default=10, help="largest rooms-per-side for the flat basis")
    ap.add_argument("--runs", type=int, default=100)
    a = ap.parse_args()
    sizes = [m for m in (3, 6, 10, 18, 32, 56, 100) if m <= a.max_rooms]
    LocalHierarchicalLMDP.from_grid(lmdp.GridWorld.rooms(2, 9, rng=0)).presolve()  # load the kernels
    rows = []
    for m in sizes:
        g = lmdp.GridWorld.rooms(m, 9, rng=m)
        h = LocalHierarchicalLMDP.from_grid(g)
        h.presolve()
        t_flat = None
        if m <= a.flat_max:
            aug = augment(g.to_lmdp(), h.sites)
            t = time.perf_counter()
            lmdp.presolve(aug, lmdp.Exact("stable"))
            t_flat = time.perf_counter() - t
        rows.append((g.n_states, h.sites.size, h.radius, h.presolve_seconds, h.basis_entries, t_flat, g, h))
        print(f"n = {g.n_states:>9,}  subtasks {h.sites.size:>6,}  radius {h.radius}  hierarchy presolve "
              f"{h.presolve_seconds:8.3f} s  ({h.basis_entries:,} basis entries, "
              f"{12 * h.basis_entries / 2**20:.0f} MiB)" + (f"  flat basis {t_flat:8.2f} s" if t_flat else ""),
              flush=True)
    ns = np.array([r[0] for r in rows], float)
    th = np.array([r[3] for r in rows])
    big = ns >= 5e3  # below that, fixed costs dominate
    print(f"fitted exponent, hierarchy presolve (n >= 5,000): {fit(ns[big], th[big]):.2f}  (target <= 1.2)")
    flat = [(r[0], r[5]) for r in rows if r[5]]
    if len(flat) >= 2:
        print(f"fitted exponent, flat basis presolve: {fit(*zip(*flat)):.2f}")
    n, _, _, _, _, _, g, h = rows[-1]
    t = time.perf_counter()
    runs = [h.run(rng=s) for s in range(a.runs)]
    wall = time.perf_counter() - t
    print(f"HLMDP on rooms({sizes[-1]}, 9), {n:,} cells: {sum(r.reached_goal for r in runs)} of {a.runs} runs reach "
          f"the goal, mean {np.mean([r.steps for r in runs]):.0f} steps, {wall / a.runs:.3f} s per run")


if __name__ == "__main__":
    main()
