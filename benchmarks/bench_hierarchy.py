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
  (the subtask states), from 1,320 cells to 829,800 (``--max-rooms 100``, the default) or
  10,166,800 (``--max-rooms 350``). The local hierarchy solves each basis task on its
  neighbourhood. Each size runs in a fresh process: the presolve's seconds (median of several
  at the small sizes) and CPU seconds, the process's peak memory, the success of ``--runs``
  episodes and their mean length against the flat LMDP's (``--flat-runs`` sampled episodes
  of ``lmdp.solve``'s policy, in a process of its own); the flat basis
  (:class:`lmdp.MultitaskLMDP` on the same augmented layer, every task on the whole map) up to
  ``--flat-max`` rooms per side. Then the fitted exponent (log-log least squares) over all
  sizes. ``--max-rooms 350`` takes about 15 minutes on 2 cores and 8 GB at its largest size.

Run: ``.venv/bin/python benchmarks/bench_hierarchy.py [--part maps|paths|scaling] [--maps 200] [--map-runs 10]
[--runs 100] [--max-rooms 100] [--flat-max 10] [--flat-runs 100]``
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


#: rooms per side of the scaling table: 1,320 to 10,166,800 cells (9 x 9 rooms)
SCALING_ROOMS = (4, 6, 8, 11, 16, 22, 32, 45, 64, 90, 128, 180, 250, 350)


def _repeats(n: int) -> int:
    """Presolves timed per size (the median is reported): small sizes are noisy."""
    return 7 if n < 10**5 else 3 if n < 10**6 else 1


def scaling_child(m: int, runs: int) -> None:
    """One size of :func:`scaling`, in a fresh interpreter (its peak memory its own): builds the
    local hierarchy of ``rooms(m, 9)``, times its presolve (median of :func:`_repeats`), samples
    ``runs`` episodes; prints one JSON line."""
    import gc
    import json
    import resource

    from _common import peak_rss_mib

    LocalHierarchicalLMDP.from_grid(lmdp.GridWorld.rooms(2, 9, rng=0)).presolve().run(rng=0)  # load the kernels
    g = lmdp.GridWorld.rooms(m, 9, rng=m)
    times, cpus = [], []
    for _ in range(_repeats(g.n_states)):
        h = None
        gc.collect()
        h = LocalHierarchicalLMDP.from_grid(g)
        u0 = resource.getrusage(resource.RUSAGE_SELF)
        h.presolve()
        u1 = resource.getrusage(resource.RUSAGE_SELF)
        times.append(h.presolve_seconds)
        cpus.append(u1.ru_utime + u1.ru_stime - u0.ru_utime - u0.ru_stime)
    t = time.perf_counter()
    done = [h.run(rng=s, max_steps=10**7) for s in range(runs)]
    run_s = time.perf_counter() - t
    print(json.dumps(dict(n=g.n_states, K=int(h.sites.size), radius=int(h.radius), entries=int(h.basis_entries),
                          seconds=float(np.median(times)), cpu=float(np.median(cpus)), mib=peak_rss_mib(),
                          success=int(sum(r.reached_goal for r in done)),
                          steps=float(np.mean([r.steps for r in done])), run_s=run_s / runs)))


def flat_child(m: int, runs: int) -> None:
    """The flat LMDP of ``rooms(m, 9)``: solve, then the mean length of ``runs`` sampled episodes
    from the start (one JSON line)."""
    import json

    from _common import peak_rss_mib

    g = lmdp.GridWorld.rooms(m, 9, rng=m)
    t = time.perf_counter()
    sol = lmdp.solve(g.to_lmdp())
    solve_s = time.perf_counter() - t
    steps = [len(sol.sample(g.start, rng=s, max_steps=10**7)) - 1 for s in range(runs)]
    print(json.dumps(dict(steps=float(np.mean(steps)), solve_s=solve_s, mib=peak_rss_mib())))


def scaling(max_rooms: int, flat_max: int, runs: int, flat_runs: int) -> None:
    """Presolve time and peak memory of the local hierarchy from 10^3 to (with ``--max-rooms 350``)
    10^7 cells, its success and episode length against the flat LMDP's, and the flat basis."""
    from _common import run_child

    sizes = [m for m in SCALING_ROOMS if m <= max_rooms]
    print(f"local HLMDP on rooms(m, 9) maps (doorways = subtasks); each size in a fresh process; presolve: median "
          f"of 7 (n < 1e5), 3 (n < 1e6) or 1 presolves (wall s; cpu s of all threads); MiB: peak RSS of that "
          f"process (build, presolve, {runs} runs); success and mean episode over {runs} runs; flat: the flat "
          f"LMDP's mean over {flat_runs} sampled episodes (its own process)")
    head = (f"{'cells':>11} {'rooms':>5} {'subtasks':>8} {'radius':>6} {'entries':>12} {'presolve s':>10} "
            f"{'cpu s':>8} {'MiB':>7} {'success':>8} {'HLMDP steps':>11} {'flat steps':>10} {'ratio':>6} "
            f"{'s/run':>6} {'flat basis s':>12}")
    print(head)
    rows = []
    for m in sizes:
        r = run_child(__file__, "--child", "scaling", "--rooms", str(m), "--runs", str(runs))
        f = run_child(__file__, "--child", "flat", "--rooms", str(m), "--runs", str(flat_runs))
        t_flat = None
        if m <= flat_max:
            g = lmdp.GridWorld.rooms(m, 9, rng=m)
            aug = augment(g.to_lmdp(), LocalHierarchicalLMDP.from_grid(g).sites)
            t = time.perf_counter()
            lmdp.presolve(aug, lmdp.Exact("stable"))
            t_flat = time.perf_counter() - t
        rows.append((r["n"], r["seconds"], r["mib"], r["success"]))
        print(f"{r['n']:>11,} {m:>5} {r['K']:>8,} {r['radius']:>6} {r['entries']:>12,} {r['seconds']:>10.3f} "
              f"{r['cpu']:>8.2f} {r['mib']:>7.0f} {r['success']:>4}/{runs:<3} {r['steps']:>11.1f} {f['steps']:>10.1f} "
              f"{r['steps'] / f['steps']:>6.2f} {r['run_s']:>6.3f} " + (f"{t_flat:>12.2f}" if t_flat else f"{'':>12}"),
              flush=True)
    ns = np.array([r[0] for r in rows], float)
    th = np.array([r[1] for r in rows])
    if ns.size >= 2:
        print(f"fitted exponent, hierarchy presolve seconds vs cells, all {ns.size} sizes "
              f"({ns.min():,.0f} to {ns.max():,.0f} cells): {fit(ns, th):.2f}  (target <= 1.1)")
        big = ns >= 5e3
        if big.sum() >= 2 and big.sum() < ns.size:
            print(f"fitted exponent, n >= 5,000: {fit(ns[big], th[big]):.2f}")
    print(f"peak memory at {rows[-1][0]:,} cells: {rows[-1][2]:,.0f} MiB (target <= 8 GB at 10^7); "
          f"success >= 95/{runs} at every size: {all(r[3] >= 0.95 * runs for r in rows)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("all", "maps", "paths", "scaling"), default="all")
    ap.add_argument("--maps", type=int, default=200, help="random maps of the outcome table")
    ap.add_argument("--map-runs", type=int, default=10, help="runs per hierarchy, placement and random map")
    ap.add_argument("--max-rooms", type=int, default=100,
                    help="largest rooms per side of the scaling table (100: 829,800 cells; 350: 10^7)")
    ap.add_argument("--flat-max", type=int, default=10, help="largest rooms-per-side for the flat basis")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--flat-runs", type=int, default=100, help="sampled flat-LMDP episodes per size (scaling)")
    ap.add_argument("--child", choices=("scaling", "flat"), help=argparse.SUPPRESS)
    ap.add_argument("--rooms", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child == "scaling":
        return scaling_child(a.rooms, a.runs)
    if a.child == "flat":
        return flat_child(a.rooms, a.runs)
    if a.part in ("all", "maps"):
        random_maps(a.maps, a.map_runs)
    if a.part in ("all", "paths"):
        path_lengths(a.runs)
    if a.part in ("all", "scaling"):
        scaling(a.max_rooms, a.flat_max, a.runs, a.flat_runs)


if __name__ == "__main__":
    main()
