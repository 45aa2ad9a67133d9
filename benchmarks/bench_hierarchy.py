"""Both hierarchies of section 4.2 measured: on random maps, on path length, and in the scaling of 4.3.

Three parts (``--part``, default all):

- ``maps``: ``--maps N`` random maps (default 200) of 10 x 10 to 60 x 80 cells, obstacles 0-35%,
  holes 0-8% (:func:`lmdp.experiments.random_maps.draw_maps`); on each, both hierarchies with
  automatic and with explicit subtasks (random free cells, dead regions included), ``--map-runs``
  episodes each; the table of outcomes over the maps where the flat LMDP reaches the goal from
  the start with probability >= 0.99 (success rates, maps below 95%, failures by cause).
- ``paths``: mean episode length over ``--runs`` runs (default 100) of :class:`lmdp.HierarchicalLMDP`
  with its defaults, with the essay's passive layer above (``layer_above="passive"``, the
  earlier default), with ``replan="obliged"`` and of :class:`lmdp.LocalHierarchicalLMDP`, against
  the flat LMDP's, on rooms maps and on ``paper``.
- ``scaling``: the O(n log n) claim of section 4.3: rooms maps of 9 x 9 rooms joined by doorways
  (the subtask states), n from about 10^3 to 10^6 cells. The local hierarchy solves each basis
  task on its neighbourhood; the flat basis (:class:`lmdp.MultitaskLMDP` on the same augmented
  layer) solves every task on the whole map, so it stops at the sizes that fit in the time
  budget. Prints seconds, fitted exponents (log-log least squares) and, on the largest map, the
  HLMDP success rate over ``--runs`` runs.

Run: ``.venv/bin/python benchmarks/bench_hierarchy.py [--part maps|paths|scaling] [--maps 200] [--map-runs 10]
[--runs 100] [--max-rooms 100] [--flat-max 10]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import lmdp
from lmdp.experiments.random_maps import draw_maps, hierarchy_outcome, outcome_table
from lmdp.hierarchy import HierarchicalLMDP, LocalHierarchicalLMDP, augment


def fit(ns, ts) -> float:
    return float(np.polyfit(np.log(ns), np.log(ts), 1)[0])


def random_maps(n_maps: int, runs: int) -> None:
    """The table of outcomes on ``n_maps`` random maps."""
    t = time.perf_counter()
    outcomes = []
    for k, spec in enumerate(draw_maps(n_maps, rng=2024)):
        outcomes.append(hierarchy_outcome(spec, runs=runs))
        if (k + 1) % 25 == 0:
            print(f"  {k + 1} of {n_maps} maps, {time.perf_counter() - t:.0f} s", flush=True)
    print(f"random maps ({runs} runs per hierarchy, placement and map; {time.perf_counter() - t:.0f} s):")
    print(outcome_table(outcomes))


PATH_MAPS = (("rooms(4, 5)", lambda: lmdp.GridWorld.rooms(4, 5, rng=3)),
             ("rooms(6, 7)", lambda: lmdp.GridWorld.rooms(6, 7, rng=3)),
             ("rooms(10, 9)", lambda: lmdp.GridWorld.rooms(10, 9, rng=3)),
             ("rooms(14, 9)", lambda: lmdp.GridWorld.rooms(14, 9, rng=3)),
             ("paper", lambda: lmdp.GridWorld.named("paper")))


def path_lengths(runs: int) -> None:
    """Mean episode lengths of the hierarchies against the flat LMDP's."""
    agents = (("HLMDP (defaults)", lambda g: HierarchicalLMDP.from_grid(g)),
              ("HLMDP passive layer above", lambda g: HierarchicalLMDP.from_grid(g, layer_above="passive")),
              ("HLMDP replan='obliged'", lambda g: HierarchicalLMDP.from_grid(g, replan="obliged")),
              ("local HLMDP", lambda g: LocalHierarchicalLMDP.from_grid(g)))
    print(f"mean episode length over {runs} runs (ratio to the flat LMDP's sampled mean; success):")
    print(f"{'map':<13} {'cells':>6} {'flat':>7}  " + "  ".join(f"{name:>28}" for name, _ in agents))
    for name, make in PATH_MAPS:
        g = make()
        flat = lmdp.solve(g.to_lmdp())
        fl = float(np.mean([len(flat.sample(g.start, rng=s)) - 1 for s in range(runs)]))
        cells = []
        for _, build in agents:
            h = build(g).presolve()
            rs = [h.run(rng=s) for s in range(runs)]
            mean = float(np.mean([r.steps for r in rs]))
            cells.append(f"{mean:8.1f} ({mean / fl:4.2f}x; {sum(r.reached_goal for r in rs):>3}/{runs})")
        print(f"{name:<13} {g.n_states:>6} {fl:7.1f}  " + "  ".join(f"{c:>28}" for c in cells), flush=True)
    print("target: HLMDP (defaults) within 1.25x of the flat LMDP on every map")


def scaling(max_rooms: int, flat_max: int, runs: int) -> None:
    """Presolve time of the local hierarchy from 10^3 to 10^6 cells against the flat basis."""
    sizes = [m for m in (3, 6, 10, 18, 32, 56, 100) if m <= max_rooms]
    LocalHierarchicalLMDP.from_grid(lmdp.GridWorld.rooms(2, 9, rng=0)).presolve()  # load the kernels
    rows = []
    for m in sizes:
        g = lmdp.GridWorld.rooms(m, 9, rng=m)
        h = LocalHierarchicalLMDP.from_grid(g)
        h.presolve()
        t_flat = None
        if m <= flat_max:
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
    if big.sum() >= 2:
        print(f"fitted exponent, hierarchy presolve (n >= 5,000): {fit(ns[big], th[big]):.2f}  (target <= 1.2)")
    flat = [(r[0], r[5]) for r in rows if r[5]]
    if len(flat) >= 2:
        print(f"fitted exponent, flat basis presolve: {fit(*zip(*flat)):.2f}")
    n, _, _, _, _, _, g, h = rows[-1]
    t = time.perf_counter()
    done = [h.run(rng=s) for s in range(runs)]
    wall = time.perf_counter() - t
    print(f"HLMDP on rooms({sizes[-1]}, 9), {n:,} cells: {sum(r.reached_goal for r in done)} of {runs} runs reach "
          f"the goal, mean {np.mean([r.steps for r in done]):.0f} steps, {wall / runs:.3f} s per run")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("all", "maps", "paths", "scaling"), default="all")
    ap.add_argument("--maps", type=int, default=200, help="random maps of the outcome table")
    ap.add_argument("--map-runs", type=int, default=10, help="runs per hierarchy, placement and random map")
    ap.add_argument("--max-rooms", type=int, default=100)
    ap.add_argument("--flat-max", type=int, default=10, help="largest rooms-per-side for the flat basis")
    ap.add_argument("--runs", type=int, default=100)
    a = ap.parse_args()
    if a.part in ("all", "maps"):
        random_maps(a.maps, a.map_runs)
    if a.part in ("all", "paths"):
        path_lengths(a.runs)
    if a.part in ("all", "scaling"):
        scaling(a.max_rooms, a.flat_max, a.runs)


if __name__ == "__main__":
    main()
