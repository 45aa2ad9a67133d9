"""Multitask LMDP on a 316 x 316 grid with K = 100 terminal states (4.1), and HLMDP success.

- presolve of the K basis tasks against K separate flat solves (same run);
- a new task by composition (a blend of the basis) against a fresh flat solve;
- HLMDP (Algorithm 3) success over 100 runs on `paper` and on a rooms map.

Run: ``.venv/bin/python benchmarks/bench_multitask.py [--size 316] [--tasks 100]``
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import median_time, peak_rss_mib  # noqa: E402

import lmdp  # noqa: E402


def grid_with_goals(size: int, k: int, seed: int = 0) -> lmdp.GridWorld:
    rng = np.random.default_rng(seed)
    cells = np.full((size, size), ".")
    flat = rng.choice(size * size, size=k, replace=False)
    cells.flat[flat] = "$"
    return lmdp.GridWorld.from_text("\n".join("".join(r) for r in cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=316)
    ap.add_argument("--tasks", type=int, default=100)
    ap.add_argument("--runs", type=int, default=100)
    a = ap.parse_args()
    g = grid_with_goals(a.size, a.tasks)
    model = g.to_lmdp()
    lmdp.solve(model)  # kernels loaded, log system cached
    t_pre, mt = median_time(lambda: lmdp.MultitaskLMDP(lmdp.presolve(model)), repeat=1)
    t_one, _ = median_time(lambda: lmdp.presolve(model, workers=1), repeat=1)
    # K separate flat solves of the basis tasks (each: one terminal rewarding, the others -inf)
    K = mt.n_tasks
    probe = min(K, 10)
    t = time.perf_counter()
    for k in range(probe):
        r_T = np.full(K, -np.inf)
        r_T[k] = 0.0
        lmdp.solve(model.with_terminal_rewards(r_T))
    t_sep = (time.perf_counter() - t) * K / probe
    rng = np.random.default_rng(1)
    r_T = rng.uniform(-5, 10, K)
    t_blend, sol = median_time(lambda: mt.solve_task(r_T), repeat=9)
    t_fast, _ = median_time(lambda: mt.solve_task(r_T, check=False), repeat=9)
    t_flat, ref = median_time(lambda: lmdp.solve(model.with_terminal_rewards(r_T)), repeat=3)
    err = float(np.max(np.abs(sol.V - ref.V) / np.maximum(np.abs(ref.V), 1e-300)))
    t_sp, _ = median_time(lambda: lmdp.solve(model.with_terminal_rewards(r_T), method="direct"), repeat=1, warmup=0)
    print(f"# {a.size} x {a.size} grid, {model.n_states:,} states, K = {K} basis tasks (one per terminal)")
    print(f"presolve ({mt.info.method}, exact): {t_pre:.3f} s with {os.cpu_count()} threads, {t_one:.3f} s with one; "
          f"{K} separate flat solves (from {probe}): {t_sep:.2f} s -> {t_sep / t_pre:.1f}x; basis memory {mt.info.memory_bytes / 2**20:.0f} MiB, peak RSS {peak_rss_mib():.0f} MiB")
    print(f"new task by composition: {1e3 * t_blend:.2f} ms median with its residual check, {1e3 * t_fast:.2f} ms "
          f"without; fresh flat solve {1e3 * t_flat:.1f} ms -> {t_flat / t_blend:.1f}x / {t_flat / t_fast:.1f}x; "
          f"max relative difference of V {err:.1e}")
    t_margin = {}
    for label, kw in (("margin 50 nats", {"margin": 50}), ("margin 30 nats", {"margin": 30}),
                      ("radius 160 hops", {"radius": 160})):
        t_loc, loc = median_time(lambda: lmdp.MultitaskLMDP(lmdp.presolve(model, lmdp.Truncated(**kw))), repeat=3)
        t_margin[label] = t_loc
        t_c, s_loc = median_time(lambda: loc.solve_task(r_T, check=False), repeat=9)
        t_margin[label + " composition"] = t_c
        e = float(np.max(np.abs(s_loc.V - ref.V) / np.maximum(np.abs(ref.V), 1e-300)))
        print(f"presolve truncated ({label}): {t_loc:.3f} s median, {loc.info.entries / (K * model.N.size):.1%} of "
              f"the entries kept, {'converged' if loc.info.converged else 'NOT converged'}; the task above "
              f"composed in {1e3 * t_c:.2f} ms, max relative error of V {e:.1e}")
    print(f"a fresh flat solve by sparse LU (spsolve, what the issue's 33 s for 100 solves measures): {t_sp:.3f} s "
          f"-> composition {t_sp / t_fast:.0f}x faster")
    best = t_margin["margin 50 nats"]
    print(f"targets: presolve <= 0.5 s -> exact {t_pre:.2f} s {'OK' if t_pre <= 0.5 else 'MISSED'}, "
          f"margin 50 {best:.3f} s {'OK' if best <= 0.5 else 'MISSED'}; composition >= 100x a fresh flat solve -> "
          f"{t_sp / t_fast:.0f}x against spsolve {'OK' if t_sp / t_fast >= 100 else 'MISSED'}, "
          f"{t_flat / t_fast:.1f}x against lmdp's stable solve; with the margin-50 basis "
          f"{t_sp / t_margin['margin 50 nats composition']:.0f}x and "
          f"{t_flat / t_margin['margin 50 nats composition']:.1f}x")
    for name, grid in (("paper", lmdp.GridWorld.named("paper")), ("rooms(10, 9)", lmdp.GridWorld.rooms(10, 9, rng=3))):
        h = lmdp.HierarchicalLMDP.from_grid(grid).presolve()
        runs = [h.run(rng=s) for s in range(a.runs)]
        print(f"HLMDP on {name} ({grid.shape[0]} x {grid.shape[1]}, {h.layers[0].n_subtasks} subtasks): "
              f"{sum(r.reached_goal for r in runs)} of {a.runs} runs reach the goal, mean {np.mean([r.steps for r in runs]):.0f} "
              f"steps, presolve {h.presolve_seconds:.2f} s")


if __name__ == "__main__":
    main()
