"""Both hierarchies on random grid worlds (chapter 5: "any randomly created grid-world ... they
work perfectly").

:func:`draw_maps` draws map specifications of assorted sizes and densities,
:func:`hierarchy_outcome` builds :class:`lmdp.HierarchicalLMDP` and
:class:`lmdp.LocalHierarchicalLMDP` on one of them, with automatically placed and with explicit
subtasks (random free cells: walled-in ones and cells of regions that reach no goal included),
runs each a few times and counts how the episodes ended, beside the flat LMDP's probability
of reaching the goal from the start; :func:`outcome_table` prints the outcomes of many maps.
``benchmarks/bench_hierarchy.py --maps N`` prints that table; ``tests/test_hierarchy.py``
checks its claim: wherever the flat LMDP reaches the goal with probability >= 0.99, both
hierarchies do in >= 95% of runs.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from .._validate import RngLike, check_count, resolve_rng
from ..domains.gridworld import GridWorld
from ..hierarchy import HierarchicalLMDP, LocalHierarchicalLMDP
from ..solve import solve

__all__ = ["CAUSES", "HIERARCHIES", "MapOutcome", "MapSpec", "draw_maps", "explicit_subtasks", "hierarchy_outcome",
           "outcome_table"]

#: The hierarchies compared, by the names the outcomes use.
HIERARCHIES = {"hlmdp": HierarchicalLMDP, "local": LocalHierarchicalLMDP}

#: How an episode can end (:attr:`lmdp.HierarchyRun.outcome`), then ``"error"``: the hierarchy
#: could not be built, presolved or run.
CAUSES = ("goal", "terminal", "max_steps", "unreachable", "error")


@dataclass(frozen=True)
class MapSpec:
    """One random map: :meth:`lmdp.GridWorld.random`'s arguments.

    Attributes
    ----------
    height, width : int
    p_obstacle, p_hole : float
    seed : int
    """

    height: int
    width: int
    p_obstacle: float
    p_hole: float
    seed: int

    def grid(self) -> GridWorld:
        """The map."""
        return GridWorld.random(self.height, self.width, p_obstacle=self.p_obstacle, p_hole=self.p_hole,
                                rng=self.seed)


@dataclass(frozen=True, eq=False)
class MapOutcome:
    """The episodes of both hierarchies on one map, with both kinds of subtasks.

    Attributes
    ----------
    spec : MapSpec
    n_states : int
    flat_probability : float
        The flat LMDP's probability of reaching a goal from the start under its optimal policy.
    flat_steps : float
        Its expected episode length from the start.
    counts : dict
        ``counts[(hierarchy, placement)]``: a :class:`collections.Counter` of the runs' outcomes
        (:data:`CAUSES`), for ``hierarchy`` in :data:`HIERARCHIES` and ``placement`` in
        ``("auto", "explicit")``.
    steps : dict
        ``steps[(hierarchy, placement)]``: the mean episode length of the runs that reached the goal.
    errors : dict
        ``errors[(hierarchy, placement)]``: the exception's text, where there was one.
    """

    spec: MapSpec
    n_states: int
    flat_probability: float
    flat_steps: float
    counts: dict = field(repr=False)
    steps: dict = field(repr=False)
    errors: dict = field(default_factory=dict, repr=False)

    def success_rate(self, hierarchy: str, placement: str) -> float:
        """Fraction of the runs of ``hierarchy`` (with ``placement`` subtasks) that reached the goal.

        Parameters
        ----------
        hierarchy : {"hlmdp", "local"}
        placement : {"auto", "explicit"}
        """
        c = self.counts[(hierarchy, placement)]
        return c["goal"] / max(sum(c.values()), 1)


def draw_maps(n: int, *, rng: RngLike = None, sizes: tuple[tuple[int, int], tuple[int, int]] = ((10, 10), (60, 80)),
              obstacles: tuple[float, float] = (0.0, 0.35), holes: tuple[float, float] = (0.0, 0.08)) -> list[MapSpec]:
    """``n`` random map specifications: sizes and densities drawn uniformly from the ranges.

    Parameters
    ----------
    n : int
        Number of maps.
    rng : int, numpy.random.Generator or None
        Randomness; the same seed gives the same maps.
    sizes : ((int, int), (int, int))
        Smallest and largest ``(height, width)`` (default 10 x 10 to 60 x 80).
    obstacles, holes : (float, float)
        Ranges of ``p_obstacle`` (default 0-35%) and ``p_hole`` (0-8%).

    Returns
    -------
    list of MapSpec
    """
    gen = resolve_rng(rng, where="draw_maps")
    (h0, w0), (h1, w1) = sizes
    out = []
    for _ in range(check_count("n", n, 0)):
        out.append(MapSpec(int(gen.integers(h0, h1 + 1)), int(gen.integers(w0, w1 + 1)),
                           round(float(gen.uniform(*obstacles)), 3), round(float(gen.uniform(*holes)), 3),
                           int(gen.integers(2**31))))
    return out


def explicit_subtasks(grid: GridWorld, rng: RngLike = None) -> list[tuple[int, int]]:
    """As many random free cells as automatic placement would give (one per ``~log n`` states),
    wherever they are: walled in, in regions that reach no goal, next to holes.

    Parameters
    ----------
    grid : GridWorld
    rng : int, numpy.random.Generator or None
    """
    gen = resolve_rng(rng, where="explicit_subtasks")
    m = grid.to_lmdp()
    free = np.flatnonzero(~m.terminal)
    k = max(1, free.size // max(2, int(round(np.log(m.n_states)))))
    return [grid.cell_of(int(s)) for s in np.sort(gen.choice(free, size=min(k, free.size), replace=False))]


def hierarchy_outcome(spec: MapSpec, *, runs: int = 10, max_steps: int | None = None,
                      hierarchies: tuple[str, ...] = ("hlmdp", "local")) -> MapOutcome:
    """Build, presolve and run both hierarchies on one map, with automatic and explicit subtasks.

    Parameters
    ----------
    spec : MapSpec
    runs : int
        Episodes per hierarchy and placement (seeds ``0 .. runs - 1``).
    max_steps : int, optional
        Most steps of an episode (default ``20 * n_states + 1000``).
    hierarchies : tuple of str
        Names in :data:`HIERARCHIES`.

    Returns
    -------
    MapOutcome
        Exceptions are caught and counted as ``"error"`` (every run of that hierarchy).
    """
    grid = spec.grid()
    m = grid.to_lmdp()
    flat = solve(m)
    goal = m.terminal & (m.rewards > -np.inf)
    p = float(flat.absorption_probability(goal)[grid.start])
    flat_steps = float(flat.expected_steps()[grid.start])
    limit = 20 * m.n_states + 1000 if max_steps is None else int(max_steps)
    placements = {"auto": None, "explicit": explicit_subtasks(grid, rng=spec.seed)}
    counts, steps, errors = {}, {}, {}
    for name in hierarchies:
        for placement, subtasks in placements.items():
            key = (name, placement)
            c: Counter = Counter()
            try:
                h = HIERARCHIES[name].from_grid(grid, subtasks=subtasks).presolve()
                done = [h.run(rng=s, max_steps=limit) for s in range(runs)]
            except Exception as exc:  # noqa: BLE001 - an outcome to count, not to hide: the text is kept
                c["error"] = runs
                errors[key] = f"{type(exc).__name__}: {exc}"
                steps[key] = float("nan")
            else:
                c.update(r.outcome for r in done)
                good = [r.steps for r in done if r.reached_goal]
                steps[key] = float(np.mean(good)) if good else float("nan")
            counts[key] = c
    return MapOutcome(spec, m.n_states, p, flat_steps, counts, steps, errors)


def outcome_table(outcomes: list[MapOutcome], *, threshold: float = 0.99) -> str:
    """The table of many maps' outcomes: sizes, densities, success rates, failures by cause.

    Parameters
    ----------
    outcomes : list of MapOutcome
    threshold : float
        The maps counted are those where the flat LMDP reaches the goal with at least this
        probability (default 0.99); the others are listed apart.

    Returns
    -------
    str
    """
    ok = [o for o in outcomes if o.flat_probability >= threshold]
    lines = []
    if outcomes:
        hw = np.array([(o.spec.height, o.spec.width) for o in outcomes])
        po = np.array([o.spec.p_obstacle for o in outcomes])
        ph = np.array([o.spec.p_hole for o in outcomes])
        ns = np.array([o.n_states for o in outcomes])
        lines.append(f"{len(outcomes)} maps, {hw[:, 0].min()}-{hw[:, 0].max()} x {hw[:, 1].min()}-{hw[:, 1].max()} "
                     f"cells ({ns.min():,}-{ns.max():,} states), obstacles {po.min():.0%}-{po.max():.0%}, "
                     f"holes {ph.min():.0%}-{ph.max():.0%}; {len(ok)} where the flat LMDP reaches the goal "
                     f"with probability >= {threshold}")
    keys = sorted({k for o in outcomes for k in o.counts})
    head = f"{'hierarchy':<8} {'subtasks':<9} {'runs':>6} {'success':>8} {'maps < 95%':>10} {'steps / flat':>12}  " + \
        "  ".join(f"{c:>11}" for c in CAUSES[1:])
    lines += [head, "-" * len(head)]
    for key in keys:
        total: Counter = Counter()
        for o in ok:
            total.update(o.counts[key])
        n = sum(total.values())
        low = sum(o.success_rate(*key) < 0.95 for o in ok)
        ratios = [o.steps[key] / o.flat_steps for o in ok if np.isfinite(o.steps[key]) and o.flat_steps > 0]
        ratio = f"{np.median(ratios):.2f}" if ratios else "-"
        lines.append(f"{key[0]:<8} {key[1]:<9} {n:>6} {total['goal'] / max(n, 1):>8.1%} {low:>10} {ratio:>12}  "
                     + "  ".join(f"{total[c]:>11}" for c in CAUSES[1:]))
    lines.append("steps / flat: median over the maps of the mean episode reaching the goal against the flat "
                 "LMDP's expected one")
    if ok:
        lines += ["", _breakdown(ok, keys)]
    errors = [(o.spec, k, e) for o in outcomes for k, e in o.errors.items()]
    for spec, k, e in errors[:10]:
        lines.append(f"error {k[0]}/{k[1]} on {spec}: {e}")
    return "\n".join(lines)


def _breakdown(ok: list[MapOutcome], keys: list) -> str:
    """Success rates by size and by density (the maps counted in :func:`outcome_table`)."""
    groups = {
        "states": lambda o: o.n_states, "obstacles": lambda o: o.spec.p_obstacle, "holes": lambda o: o.spec.p_hole}
    edges = {"states": (0, 500, 1500, 3000, np.inf), "obstacles": (0, 0.12, 0.24, 1.0), "holes": (0, 0.04, 1.0)}
    names = [f"{k[0]}/{k[1]}" for k in keys]
    head = f"{'maps by':<10} {'range':<13} {'maps':>5}  " + "  ".join(f"{n:>14}" for n in names)
    lines = [head, "-" * len(head)]
    for g, value in groups.items():
        e = edges[g]
        for lo, hi in zip(e[:-1], e[1:]):
            sel = [o for o in ok if lo <= value(o) < hi]
            if not sel:
                continue
            label = (f"{lo:,.0f}-{hi:,.0f}" if np.isfinite(hi) else f">= {lo:,.0f}") if g == "states" \
                else f"{lo:.0%}-{min(hi, 0.35 if g == 'obstacles' else 0.08):.0%}"
            rates = []
            for key in keys:
                c: Counter = Counter()
                for o in sel:
                    c.update(o.counts[key])
                rates.append(f"{c['goal'] / max(sum(c.values()), 1):>14.1%}")
            lines.append(f"{g:<10} {label:<13} {len(sel):>5}  " + "  ".join(rates))
    return "\n".join(lines)
