"""MAXQ-Q against flat Q-learning on Taxi 5 x 5: the throughput curves of the essay's Figure 2.4.

Mean episode return (moving average) against primitive time steps, averaged over seeds, and
where each method's curve reaches and stays near the optimum. Also SMDP Q-learning with
go-to-subgoal options on the `paper` grid (2.4.1).

Run: ``.venv/bin/python benchmarks/bench_maxq.py [--episodes 3000] [--seeds 10] [--figure fig2_4.png]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import lmdp
from lmdp.experiments.taxi import throughput_curves
from lmdp.learning import smdp_q_learning


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3000)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--figure", help="also save the curves as a PNG (needs matplotlib)")
    a = ap.parse_args()
    taxi = lmdp.Taxi()
    t = time.perf_counter()
    tc = throughput_curves(taxi, episodes=a.episodes, seeds=tuple(range(a.seeds)))
    wall = time.perf_counter() - t
    print(f"# Taxi 5 x 5: MAXQ-Q vs flat Q-learning, {a.episodes} episodes x {a.seeds} seeds ({wall:.1f} s wall)")
    print(f"optimal mean return from the 300 start states: {tc.optimal:.3f}")
    print(f"{'primitive steps':>16}{'MAXQ-Q':>10}{'flat Q':>10}")
    for x in (5_000, 10_000, 20_000, 40_000, 60_000, 80_000):
        i = int(np.searchsorted(tc.steps, x))
        if i < tc.steps.size:
            print(f"{int(tc.steps[i]):>16,}{tc.maxq[i]:>10.2f}{tc.flat[i]:>10.2f}")
    for level in (0.0, tc.optimal - 1.0):
        reach = tc.steps_to_reach(level)
        fmt = lambda v: "never" if v is None else f"{v:,}"  # noqa: E731
        print(f"steps until the curve stays >= {level:.2f}: MAXQ {fmt(reach['maxq'])}, flat {fmt(reach['flat'])}")
    if a.figure:
        from lmdp import plot

        plot.save(plot.plot_throughput(tc), a.figure)
        print(f"figure written to {a.figure}")
    area = tc.area(20_000)
    print(f"mean height up to 20,000 steps: MAXQ {area['maxq']:.1f}, flat {area['flat']:.1f}")
    g = lmdp.GridWorld.named("paper")
    res = smdp_q_learning(g, episodes=500, rng=0)
    print(f"options on paper: SMDP Q-learning, 500 episodes, {res.seconds:.3f} s; greedy option path "
          f"{len(res.greedy_path) - 1} steps, reaches goal: {res.reached_goal}; V*(X) = "
          f"{lmdp.value_iteration(g.to_mdp()).V[g.start]:.1f}")


if __name__ == "__main__":
    main()
