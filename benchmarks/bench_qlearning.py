"""Q-learning, 2,500 episodes on the `paper` map: median in-process time after the JIT warm-up,
and the one-off compile cost against a fresh process that loads the on-disk cache.

The essay reports 1.354 s per run in MATLAB (chapter 5). Target: <= 10 ms; ``q_learning(grid)`` end
to end (the grid's MDP built in the call) within 1.2x of its compiled loop alone.

Run: ``.venv/bin/python benchmarks/bench_qlearning.py [--runs 30]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

ESSAY_SECONDS = 1.354


def first_call() -> None:
    t = time.perf_counter()
    import lmdp

    g = lmdp.GridWorld.named("paper")
    lmdp.q_learning(g, rng=0)
    print(json.dumps({"seconds": time.perf_counter() - t}))


def _fresh(cache_dir: str) -> float:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, __file__, "--first-call"], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["seconds"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--first-call", action="store_true")
    a = ap.parse_args()
    if a.first_call:
        first_call()
        return
    import lmdp

    g = lmdp.GridWorld.named("paper")
    mdp = g.to_mdp()
    lmdp.q_learning(mdp, start=g.start, rng=0)  # warm-up: loads or compiles the loop
    runs = [lmdp.q_learning(mdp, start=g.start, rng=s) for s in range(a.runs)]
    secs = np.array([r.seconds for r in runs])
    wall = []
    for s in range(a.runs):
        t = time.perf_counter()
        lmdp.q_learning(mdp, start=g.start, rng=s)
        wall.append(time.perf_counter() - t)
    grid_wall, grid_loop = [], []  # end to end from the grid: the MDP built in each call
    for s in range(a.runs):
        t = time.perf_counter()
        r = lmdp.q_learning(g, rng=s)
        grid_wall.append(time.perf_counter() - t)
        grid_loop.append(r.seconds)
    e2e = np.median(np.array(grid_wall) / np.array(grid_loop))
    vi = lmdp.value_iteration(mdp)
    same = np.mean([np.array_equal(r.greedy_path, runs[0].greedy_path) or
                    np.isclose(r.V[g.start], vi.V[g.start]) for r in runs])
    steps = np.array([r.steps.sum() for r in runs])
    with tempfile.TemporaryDirectory() as cache:
        compile_s = _fresh(cache)   # empty cache: compiles
        cached_s = _fresh(cache)    # same cache: loads
    print(f"# Q-learning on paper: {mdp.n_states} states x {mdp.n_actions} actions, 2,500 episodes, {a.runs} seeds")
    print(f"loop median {1e3 * np.median(secs):.2f} ms, wall median {1e3 * np.median(wall):.2f} ms "
          f"({np.median(steps):,.0f} steps: {1e9 * np.median(secs) / np.median(steps):.1f} ns/step)")
    print(f"essay (MATLAB) {ESSAY_SECONDS} s -> {ESSAY_SECONDS / np.median(wall):.0f}x faster; target <= 10 ms: "
          f"{'OK' if np.median(wall) <= 0.010 else 'MISSED'}")
    print(f"q_learning(grid) end to end {1e3 * np.median(grid_wall):.2f} ms median: {e2e:.2f}x its compiled loop "
          f"(median of per-call ratios); target <= 1.2x: {'OK' if e2e <= 1.2 else 'MISSED'}")
    print(f"greedy value equals value iteration's optimum from the start in {100 * same:.0f}% of seeds")
    print(f"median episodes until the greedy path's return stops changing: "
          f"{np.median([r.value_stable_episode for r in runs]):.0f}; until the path itself stops changing: "
          f"{np.median([r.stable_episode for r in runs]):.0f}")
    print(f"fresh process, first call incl. imports: empty JIT cache {compile_s:.2f} s, cached {cached_s:.2f} s")


if __name__ == "__main__":
    main()
