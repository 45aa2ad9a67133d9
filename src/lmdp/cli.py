"""The ``lmdp`` command: parses arguments and calls the library, nothing more."""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING

import numpy as np

from ._version import __version__
from ._files import check_destination
from .errors import PresolveError

if TYPE_CHECKING:
    from .domains.gridworld import GridWorld


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr and exit code 2."""

    def error(self, message: str):  # pragma: no cover - exercised through main()
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _seed(text: str) -> int:
    """An argparse type: a non-negative integer seed."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}")
    return value


def _temperature(text: str) -> float:
    """An argparse type: a positive finite temperature."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return value


def _count(lo: int, hi: int):
    """An argparse type: an integer in ``[lo, hi]`` (``hi`` keeps arrays of that length in memory)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer from {lo} to {hi:,}, got {text}")
        return value

    parse.__name__ = "count"
    return parse


def load_grid(spec: str, **params: float | None) -> GridWorld:
    """A grid world from a map file path, a built-in map name or map text (:meth:`GridWorld.load`).

    Parameters
    ----------
    spec : str
        What ``MAP_OR_NAME`` names.
    **params
        Keyword parameters of :class:`~lmdp.domains.gridworld.GridWorld` (None: the default).

    Returns
    -------
    GridWorld
    """
    from .domains import GridWorld

    return GridWorld.load(spec, **params)


def _grid_params(args) -> dict:
    return {"temperature": args.temperature}


def _solve_grid(args):
    from .solve import solve

    grid = load_grid(args.map, **_grid_params(args))
    if grid.start is None:
        raise ValueError(f"{args.map}: the map has no start cell 'X'")
    model = grid.to_lmdp()
    sol = solve(model, method=args.method, tol=args.tol)
    return grid, model, sol


def _cmd_solve(args) -> int:
    grid, model, sol = _solve_grid(args)
    s = grid.start
    goal_mask = np.zeros(model.n_states, dtype=bool)
    goal_mask[grid.goals] = True
    finite = bool(np.isfinite(sol.V[s]))
    notes = []
    if not sol.converged:
        notes.append(f"the {sol.method} solver did not converge (residual {sol.residual:.3g} after {sol.n_iter} "
                     "iterations): the values may be inaccurate; try --method newton or direct")
    steps, p_goal = float("nan"), (float("nan") if finite else 0.0)
    if finite:  # secondary statistics: a failure here never loses the values
        try:
            steps = float(sol.expected_steps()[s])
            p_goal = float(sol.absorption_probability(goal_mask)[s])
        except ValueError as exc:
            notes.append(f"expected steps and P(reach goal) not computed: {exc}")
    for note in notes:
        print(f"lmdp: warning: {note}", file=sys.stderr)
    report = {
        "map": args.map,
        "shape": list(grid.shape),
        "n_states": model.n_states,
        "start": list(grid.cell_of(s)),
        "value_of_start": float(sol.V[s]),
        "expected_steps": steps,
        "probability_of_goal": p_goal,
        "method": sol.method,
        "converged": sol.converged,
        "iterations": sol.n_iter,
        "residual": sol.residual,
        "seconds": sol.seconds,
    }
    if args.json:
        print(_json(report))
        return 0
    print(f"map               {args.map} ({grid.shape[0]} x {grid.shape[1]}, {model.n_states} states)")
    print(f"value of start    {report['value_of_start']:.10g}")
    print(f"expected steps    {steps:.6g}")
    print(f"P(reach goal)     {p_goal:.6g}")
    print(f"method            {sol.method} (converged={sol.converged}, iterations={sol.n_iter}, "
          f"residual={sol.residual:.3g})")
    print(f"seconds           {sol.seconds:.6f}")
    return 0


def _cmd_show(args) -> int:
    from .policy import most_likely_path

    grid, model, sol = _solve_grid(args)
    targets = np.zeros(model.n_states, dtype=bool)
    targets[grid.goals] = True
    path = most_likely_path(sol.policy, grid.start, targets)
    print(grid.render(path=path))
    reached = bool(targets[path[-1]])
    print(f"most likely path: {len(path) - 1} steps, {'reaches the goal' if reached else 'does not reach the goal'}")
    return 0


def _cmd_learn(args) -> int:
    from .planning import value_iteration

    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.map == "taxi" or args.agent == "maxq":
        return _learn_taxi(args)
    grid = load_grid(args.map, **_grid_params(args))
    if grid.start is None:
        raise ValueError(f"{args.map}: the map has no start cell 'X'")
    if args.agent == "q":
        from .learning.qlearning import q_learning

        from ._progress import progress_bar

        mdp = grid.to_mdp()
        with progress_bar("Q-learning", quiet=args.quiet, unit="episode") as bar:
            res = q_learning(mdp, start=grid.start, episodes=args.episodes, rng=args.seed, callback=bar)
        best = float(value_iteration(mdp).V[grid.start])
        report = {
            "agent": "q", "map": args.map, "episodes": args.episodes, "seed": args.seed,
            "greedy_value_of_start": float(res.V[grid.start]), "optimal_value_of_start": best,
            "greedy_path_steps": int(len(res.greedy_path) - 1), "reaches_goal": bool(res.reached_terminal and
                                                                                   res.greedy_path[-1] in grid.goals),
            "mean_return_last_100": float(res.returns[-100:].mean()), "total_steps": int(res.steps.sum()),
            "stable_episode": res.stable_episode, "value_stable_episode": res.value_stable_episode,
            "seconds": res.seconds,
        }
        path = res.greedy_path
    else:
        from .learning.zlearning import z_learning
        from .solve import solve

        model = grid.to_lmdp()
        exact = solve(model)
        from ._progress import progress_bar

        with progress_bar("Z-learning", quiet=args.quiet, unit="sample") as bar:
            res = z_learning(model, samples=args.samples, sampling=args.sampling, start=grid.start, rng=args.seed,
                             exact=exact, callback=bar)
        report = {
            "agent": "z", "map": args.map, "sampling": args.sampling, "samples": int(res.samples),
            "episodes_completed": int(res.episodes), "seed": args.seed,
            "learned_value_of_start": float(res.V[grid.start]), "optimal_value_of_start": float(exact.V[grid.start]),
            "relative_error_at_start": float(res.start_error[-1]), "normalised_max_error": float(res.final_error),
            "seconds": res.seconds,
        }
        path = None
    return _report(args, report, grid.render(path=path) if path is not None else None)


def _learn_taxi(args) -> int:
    if args.map != "taxi":
        raise ValueError(f"--agent maxq needs the hierarchical Taxi domain: use 'lmdp learn taxi --agent maxq', "
                         f"not {args.map!r}")
    if args.agent == "z":
        raise ValueError("Taxi is an MDP with discrete actions: use --agent q or --agent maxq")
    from .domains.taxi import Taxi
    from .planning import value_iteration

    taxi = Taxi()
    starts = taxi.initial_states()
    if args.agent == "maxq":
        from .learning.maxq import maxq_greedy_returns, maxq_q_learning

        res = maxq_q_learning(taxi, episodes=args.episodes, rng=args.seed)
        greedy, _ = maxq_greedy_returns(res, taxi, starts)
    else:
        from .learning.flatq import flat_greedy_returns, flat_q_learning

        res = flat_q_learning(taxi, episodes=args.episodes, rng=args.seed)
        greedy = flat_greedy_returns(res, taxi, starts)
    optimal = value_iteration(taxi.to_mdp()).V[starts]
    report = {
        "agent": args.agent, "map": "taxi", "episodes": args.episodes, "seed": args.seed,
        "mean_return_last_100": float(np.mean(res.returns[-100:])), "total_steps": int(np.sum(res.steps)),
        "greedy_mean_return": float(np.mean(greedy)), "optimal_mean_return": float(np.mean(optimal)),
        "starts_where_greedy_is_optimal": float(np.mean(np.isclose(greedy, optimal))),
        "seconds": res.seconds,
    }
    return _report(args, report, None)


def _json(report: dict) -> str:
    """Strict JSON: a value that is not finite (-inf for an unreachable goal, nan) becomes null."""
    clean = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in report.items()}
    return json.dumps(clean, indent=2, allow_nan=False)


def _report(args, report: dict, drawing: str | None) -> int:
    if args.json:
        print(_json(report))
        return 0
    if drawing:
        print(drawing)
    width = max(map(len, report))
    for k, v in report.items():
        print(f"{k.replace('_', ' '):<{width}}  {v:.6g}" if isinstance(v, float) else f"{k.replace('_', ' '):<{width}}  {v}")
    return 0


def _use_agg() -> None:
    """Figures from the command line go to files: the non-interactive backend, whatever the session."""
    import matplotlib

    matplotlib.use("Agg")


def _cmd_paper(args) -> int:
    from ._progress import progress_bar
    from .experiments.paper import run_paper

    try:
        _use_agg()
    except ImportError:
        raise ValueError("lmdp paper draws figures and needs matplotlib: pip install lmdp[plot]") from None
    with progress_bar("paper experiment", quiet=args.quiet, unit="run") as bar:
        res = run_paper(args.out, runs=args.runs, rng=args.seed, callback=bar)
    print(res.markdown)
    print(f"wrote {len(res.files)} files to {args.out}/ in {res.seconds:.1f} s")
    return 0


def _cmd_run(args) -> int:
    if args.agent != "hlmdp" and (args.workers is not None or args.scheduler is not None):
        raise ValueError("--workers and --scheduler apply to --agent hlmdp (its presolve) only")
    if args.out is not None:
        _check_figure_out(args.out)
    grid = load_grid(args.map, **_grid_params(args))
    if grid.start is None:
        raise ValueError(f"{args.map}: the map has no start cell 'X'")
    if grid.schedule or args.out is not None:
        return _run_changing(args, grid)
    rewards = grid.to_lmdp().rewards
    events = None
    if args.agent == "lmdp":
        from .solve import solve

        path = solve(grid.to_lmdp()).sample(grid.start, rng=args.seed, max_steps=args.max_steps)
    elif args.agent == "hlmdp":
        from .hierarchy import HierarchicalLMDP

        from .distributed import cluster

        with cluster(args.workers, args.scheduler) as client:
            h = HierarchicalLMDP.from_grid(grid).presolve(client=client)
        run = h.run(rng=args.seed, max_steps=args.max_steps)
        path, events = run.trajectory, run.events
    else:
        from .learning.qlearning import q_learning

        path = q_learning(grid, episodes=args.episodes, rng=args.seed).greedy_path
    print(grid.render(path=path))
    reached = bool(path[-1] in set(grid.goals.tolist()))
    extra = f", {len(events)} subtask events" if events is not None else ""
    if args.agent == "hlmdp" and run.outcome == "unreachable":
        extra += " (no goal can be reached from where it stopped)"
    print(f"{args.agent}: {len(path) - 1} steps, return {float(np.sum(rewards[path])):.6g}, "
          f"{'reaches the goal' if reached else 'does not reach the goal'}{extra}")
    return 0


def _check_figure_out(out, needs: str = "--out draws a figure and needs") -> None:
    """``--out`` names a figure file this command can write (and matplotlib is there: else
    ``"<needs> matplotlib"``)."""
    from pathlib import Path

    path = Path(out)
    if path.suffix.lower() not in PLOT_FORMATS:
        what = repr(path.suffix) if path.suffix else "(no suffix)"
        raise ValueError(f"--out {out}: unsupported figure format {what}; use {', '.join(PLOT_FORMATS)}")
    check_destination(path)
    try:
        _use_agg()
        from . import plot

        plot._plt()
    except ImportError:
        raise ValueError(f"{needs} matplotlib: pip install lmdp[plot]") from None


class _Walker:
    """One agent of ``lmdp run`` on a map that changes: walks up to ``k`` steps, re-plans after a change."""

    def __init__(self, args, grid: GridWorld, client) -> None:
        self.args, self.client = args, client
        self.rng = np.random.default_rng(args.seed)
        self.seconds = 0.0
        self._plan(None, None, grid)

    def _plan(self, old: GridWorld | None, states: np.ndarray | None, grid: GridWorld) -> None:
        import time

        from ._replan import replan

        t0 = time.perf_counter()
        agent = self.args.agent
        if agent == "lmdp":
            self.solution = replan(getattr(self, "solution", None), old, grid)
        elif agent == "hlmdp":
            from .hierarchy import HierarchicalLMDP

            self.h = HierarchicalLMDP.from_grid(grid).presolve(client=self.client)  # presolved again, whole
        else:
            from .learning.qlearning import q_learning

            Q0 = None
            if old is not None:  # the table so far, its rows moved to the new numbering (new cells: 0)
                Q0 = np.zeros((grid.n_states, self.Q.shape[1]))
                kept = states >= 0
                Q0[states[kept]] = self.Q[kept]
            start = grid.start if old is None else int(states[self.state])  # where it stands, renumbered
            res = q_learning(grid.to_mdp(), start=start, episodes=self.args.episodes, Q0=Q0,
                             rng=int(self.rng.integers(2**63)))
            self.Q, self.mdp = res.Q, grid.to_mdp()
        self.grid = grid
        self.seconds += time.perf_counter() - t0

    def replan(self, new: GridWorld, states: np.ndarray, state: int) -> None:
        """Plan for ``new``; ``states`` maps the old states onto it, the agent stands on old ``state``."""
        self.state = state
        self._plan(self.grid, states, new)

    def walk(self, state: int, k: int) -> np.ndarray:
        """States visited from ``state`` in at most ``k`` steps (fewer at a terminal state)."""
        agent = self.args.agent
        if agent == "lmdp":
            return self.solution.sample(state, rng=self.rng, max_steps=k)
        if agent == "hlmdp":
            run = self.h.run(start=state, rng=self.rng, max_steps=k)
            self.unreachable = run.outcome == "unreachable"
            return run.trajectory
        # q: the greedy action and its most likely successor, k times
        st = self.mdp.P_stack
        A = self.Q.shape[1]
        path = [state]
        for _ in range(k):
            s = path[-1]
            if self.mdp.terminal[s]:
                break
            row = s * A + int(np.argmax(self.Q[s]))
            lo, hi = st.indptr[row], st.indptr[row + 1]
            path.append(int(st.indices[lo + int(np.argmax(st.data[lo:hi]))]))
        return np.asarray(path, dtype=np.int64)


def _run_changing(args, grid: GridWorld) -> int:
    """``lmdp run`` on a map with a schedule: walk, and re-plan at each change (``_replan``)."""
    from .distributed import cluster
    from .domains._timeline import Timeline
    from .domains.maps import GridChange

    timeline = Timeline(grid.at_step(0), grid.schedule)
    g = timeline.grid
    segments: list[tuple] = []
    with cluster(args.workers, args.scheduler) if args.agent == "hlmdp" else _nullcontext() as client:
        walker = _Walker(args, g, client)
        state, t, path = int(g.start), 0, [int(g.start)]
        while t < args.max_steps and not g.to_lmdp().terminal[state]:
            nxt = timeline.next_step
            k = args.max_steps - t if nxt is None else min(max(nxt - t, 1), args.max_steps - t)
            if timeline.pending:
                k = 1
            seg = walker.walk(state, k)
            path += [int(x) for x in seg[1:]]
            t += len(seg) - 1
            state = int(seg[-1])
            if len(seg) - 1 < k or (nxt is None and not timeline.pending):
                break  # at a terminal state, stopped (no goal reachable), or no change to come
            new = timeline.advance(t, g.cell_of(state))
            if new is not None:
                states = g.state_map(new)
                segments.append((g, path, t))
                walker.replan(new, states, state)
                g, state, path = new, int(states[state]), [int(states[state])]
    segments.append((g, path, t))
    total = 0.0
    for k, (sg, sp_, _) in enumerate(segments):
        r = sg.to_lmdp().rewards[np.asarray(sp_, dtype=np.int64)]
        total += float(np.sum(r if k == 0 else r[1:]))
        head = "the map as drawn" if k == 0 else f"after the change at step {segments[k - 1][2]}: " + ", ".join(
            f"{rc[0]},{rc[1]} -> {ch}" for *rc, ch in GridChange.between(segments[k - 1][0], sg).edits)
        print(f"[{head}]")
        print(sg.render(path=sp_))
    reached = bool(g.cells[g.cell_of(state)] == "$")
    n_changes = len(segments) - 1
    print(f"{args.agent}: {t} steps, return {total:.6g}, {'reaches the goal' if reached else 'does not reach the goal'}"
          f", {n_changes} change{'s' if n_changes != 1 else ''} of the map, re-planned {n_changes} "
          f"time{'s' if n_changes != 1 else ''} ({walker.seconds:.3g} s planning in all)")
    if args.out is not None:
        from . import plot

        name = grid.title.split(":")[0] if grid.title else args.map
        ax = plot.plot_detour([(sg, sp_) for sg, sp_, _ in segments],
                              title=f"{args.agent} on {name}: re-planning when the map changes")
        plot.save(ax, args.out)
        print(args.out)
    return 0


class _nullcontext:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def _cmd_basis(args) -> int:
    from . import io
    from ._progress import progress_bar
    from .basis import Exact, OnDask, Truncated, presolve
    from .distributed import cluster
    from .multitask import MultitaskLMDP

    if not str(args.out).lower().endswith(".npz"):
        raise ValueError(f"--out {args.out}: the basis is saved as .npz")
    check_destination(args.out)
    grid = load_grid(args.map, **_grid_params(args))
    model = grid.to_lmdp()
    truncation = None if args.margin is None and args.radius is None else Truncated(margin=args.margin,
                                                                                    radius=args.radius)
    with cluster(args.workers, args.scheduler) as client, progress_bar("presolve", quiet=args.quiet,
                                                                        unit="block") as bar:
        if client is not None:
            strategy = OnDask(client, truncation=truncation)
        else:
            strategy = Exact() if truncation is None else truncation
        mt = MultitaskLMDP(presolve(model, strategy, tol=args.tol, callback=bar))
    path = io.save(args.out, mt)
    info = mt.info
    report = {
        "states": model.n_states,
        "tasks": info.n_tasks,
        "method": info.method,
        "seconds": info.seconds,
        "converged": info.converged,
        "entries": info.entries,
        "entries_kept": info.entries / max(1, info.n_tasks * model.N.size),
        "memory_MiB": info.memory_bytes / 2**20,
        "file": str(path),
    }
    return _report(args, report, None)


#: Most seeds ``lmdp sweep --seeds`` takes (each is a run per map, temperature and agent).
MAX_SWEEP_SEEDS = 1_000_000


def _seed_list(text: str) -> list[int]:
    """An argparse type: seeds as ``0-9`` (inclusive), ``0,3,5`` or a mix (``0-4,10``)."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise argparse.ArgumentTypeError(f"seeds must look like 0-9 or 0,3,5; got {text!r}") from None
        if a < 0 or b < a:
            raise argparse.ArgumentTypeError(f"seed ranges must be non-negative and increasing, got {part!r}")
        if len(seeds) + (b - a + 1) > MAX_SWEEP_SEEDS:
            raise argparse.ArgumentTypeError(f"at most {MAX_SWEEP_SEEDS:,} seeds, got {text!r}")
        seeds.extend(range(a, b + 1))
    return seeds


def _float_list(text: str) -> list[float]:
    try:
        return [float(t) for t in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None


def _cmd_sweep(args) -> int:
    from ._progress import progress_bar
    from .distributed import cluster
    from .experiments.sweep import SweepError, sweep

    with cluster(args.workers, args.scheduler) as client, progress_bar("sweep", quiet=args.quiet,
                                                                        unit="run") as bar:
        try:
            rows = sweep(args.maps.split(","), args.temperatures, args.seeds, args.agents.split(","), client=client,
                         episodes=args.episodes, max_steps=args.max_steps, out=args.out, callback=bar)
        except SweepError as e:
            raise ValueError(str(e)) from e
    failed = sum(r["error"] is not None for r in rows)
    print(f"wrote {len(rows)} runs ({failed} failed) to {args.out}")
    return 0


PLOT_KINDS = ("value", "desirability", "policy", "trajectories", "learning", "convergence", "hierarchy")
PLOT_FORMATS = (".png", ".pdf", ".svg")
_TRACE_MEASURES = {
    "power": r"power: $\|z_k - z_{k-1}\|_\infty$",
    "stable": "stable: largest relative change of a sweep",
    "newton": "newton: log-domain Bellman residual",
    "krylov": "krylov: GMRES relative residual",
}


def _cmd_plot(args) -> int:
    from pathlib import Path

    out = Path(args.out)
    _check_figure_out(args.out, "lmdp plot needs")
    from . import plot

    if args.samples is not None and args.samples < 1:
        raise ValueError(f"--samples must be >= 1, got {args.samples}")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.layers < 1:
        raise ValueError(f"--layers must be >= 1, got {args.layers}")
    grid = load_grid(args.map, **_grid_params(args))
    name = grid.title.split(":")[0] if grid.title else args.map
    kind = args.kind
    if kind in ("trajectories", "learning") and grid.start is None:
        raise ValueError(f"{args.map}: the map has no start cell 'X'")
    if kind in ("value", "desirability", "policy", "trajectories"):
        from .solve import solve

        sol = solve(grid.to_lmdp(), method=args.method, tol=args.tol)
        if kind == "policy":
            ax = plot.plot_policy(grid, sol, title=f"Optimal LMDP policy on {name}: expected move per cell")
        elif kind == "trajectories":
            k = 5 if args.samples is None else args.samples
            paths = [sol.sample(grid.start, rng=args.seed + i) for i in range(k)]
            ax = plot.plot_trajectories(grid, paths, labels=[f"seed {args.seed + i}" for i in range(k)],
                                        title=f"{k} trajector{'y' if k == 1 else 'ies'} of the optimal LMDP "
                                              f"policy on {name}")
        else:
            ax = plot.plot_value(grid, sol, kind=kind,
                                 title=f"Optimal {'value' if kind == 'value' else 'desirability'} on {name} "
                                       f"(temperature {grid.temperature:g})")
    elif kind == "learning":
        from .learning.qlearning import q_learning_returns
        from .planning import value_iteration

        k = 5 if args.samples is None else args.samples
        mdp = grid.to_mdp()
        returns = q_learning_returns(mdp, alphas=(0.1, 0.5), seeds=range(args.seed, args.seed + k),
                                     episodes=args.episodes, start=grid.start)
        curves = {rf"Q-learning, $\alpha$ = {alpha:g}": runs for alpha, runs in returns.items()}
        best = float(value_iteration(mdp).V[grid.start])
        ax = plot.plot_learning_curves(curves, window=max(1, args.episodes // 50), reference=best,
                                       reference_label="optimal return", legend_loc="center right",
                                       title=f"Epsilon-greedy Q-learning on {name}")
    elif kind == "convergence":
        from .convergence import convergence_rate
        from .solve import solve

        model = grid.to_lmdp()
        methods = ("power", "stable", "newton", "krylov") if args.method == "auto" else (args.method,)
        if methods == ("direct",):
            raise ValueError("--method direct has no iterations to plot; use power, stable, newton or krylov")
        traces = {_TRACE_MEASURES[m]: solve(model, method=m, tol=args.tol).trace for m in methods}
        rates = {_TRACE_MEASURES["power"]: convergence_rate(model)} if "power" in methods else None
        ax = plot.plot_convergence_traces(traces, tol=args.tol, rates=rates,
                                          ylabel="convergence measure (log scale)",
                                          title=f"Convergence of the LMDP solvers on {name}")
    else:  # hierarchy
        from .hierarchy import HierarchicalLMDP

        h = HierarchicalLMDP.from_grid(grid, layers=args.layers)
        run = h.presolve().run(rng=args.seed) if grid.start is not None else None
        ax = plot.plot_hierarchy(h, run=run, title=f"Hierarchical LMDP on {name}")
    plot.save(ax, out)
    print(out)
    return 0


def _options() -> dict[str, argparse.ArgumentParser]:
    """The options shared by several subcommands, one parent parser each (``parents=``)."""
    from .solve import METHODS

    def parent() -> argparse.ArgumentParser:
        return argparse.ArgumentParser(add_help=False)

    o = {name: parent() for name in ("map", "solver", "temperature", "seed", "json", "quiet", "scale_out")}
    o["map"].add_argument("map", metavar="MAP_OR_NAME", help="a map file (.txt) or a built-in map name, e.g. paper")
    o["solver"].add_argument("--method", default="auto", choices=METHODS, help="solver (default: auto)")
    o["solver"].add_argument("--tol", type=float, default=1e-10, help="solver tolerance (default: 1e-10)")
    o["temperature"].add_argument("--temperature", type=_temperature, default=1.0,
                                  help="LMDP temperature (default: 1)")
    o["seed"].add_argument("--seed", type=_seed, default=0,
                           help="random seed, a non-negative integer; several runs take SEED, SEED + 1, ... "
                                "(default: 0)")
    o["json"].add_argument("--json", action="store_true", help="print a JSON object instead of text")
    o["quiet"].add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    g = o["scale_out"].add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="start a local Dask cluster of N worker processes for the presolve")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="use the running Dask cluster at ADDRESS, e.g. tcp://10.0.0.5:8786")
    return o


def build_parser() -> argparse.ArgumentParser:
    """The ``lmdp`` argument parser: one subcommand per task, the shared options from one parent each.

    Returns
    -------
    argparse.ArgumentParser
    """
    p = _Parser(prog="lmdp", description="Linearly-solvable Markov decision processes.")
    p.add_argument("--version", action="version", version=f"lmdp {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    o = _options()

    def command(name: str, *parents: str, **kwargs) -> argparse.ArgumentParser:
        return sub.add_parser(name, parents=[o[k] for k in parents], **kwargs)

    s = command("solve", "map", "solver", "temperature", "json",
                help="solve a grid world and print the start state's value",
                description="Solve a grid world LMDP; print the value of the start state, the expected "
                            "number of steps to a terminal state, the probability of reaching the goal, "
                            "iterations and seconds.")
    s.set_defaults(func=_cmd_solve)

    sh = command("show", "map", "solver", "temperature", help="draw a map and its most likely optimal path",
                 description="Draw the map with the most likely path of the optimal LMDP policy.")
    sh.set_defaults(func=_cmd_show)

    le = command("learn", "seed", "temperature", "json", "quiet",
                 help="learn online with Q-learning, Z-learning or MAXQ-Q",
                 description="Run a learning agent: q (epsilon-greedy Q-learning on the grid's MDP), "
                             "z (online Z-learning on the grid's LMDP) or maxq (MAXQ-Q on the built-in "
                             "Taxi domain: MAP_OR_NAME taxi). Prints what it learned against the exact "
                             "optimum. --temperature applies to z; the progress bar to q and z.")
    le.add_argument("map", metavar="MAP_OR_NAME", help="a map file, a built-in map name, or taxi")
    le.add_argument("--agent", choices=("q", "z", "maxq"), default="q", help="the learner (default: q)")
    le.add_argument("--episodes", type=_count(1, 10**8), default=2500,
                    help="episodes for q and maxq (default: 2500, as in the essay)")
    le.add_argument("--samples", type=_count(1, 10**10), default=200_000, help="transitions for z (default: 200000)")
    le.add_argument("--sampling", choices=("greedy", "passive"), default="greedy",
                    help="z: sample from the current greedy policy with importance weights, or from P "
                         "(default: greedy)")
    le.set_defaults(func=_cmd_learn)

    pa = command("paper", "seed", "quiet", help="the essay's chapter-5 experiment: table and figures",
                 description="Run Q-learning, LMDP and HLMDP on the paper map, RUNS times each (run i with "
                             "seed SEED + i); write paper.md (the table, with the essay's times), paper.json and "
                             "the figures 5.1-5.8 as PNG files into OUT, as a set: an interrupted run leaves OUT as "
                             "it was (other files in it are kept).")
    pa.add_argument("--out", default="results", help="output folder (default: results)")
    pa.add_argument("--runs", type=_count(1, 10**6), default=100, help="runs per method (default: 100)")
    pa.set_defaults(func=_cmd_paper)

    ru = command("run", "map", "seed", "temperature", "scale_out", help="sample and draw one episode of an agent",
                 description="Sample one episode of the LMDP policy, of the hierarchical LMDP "
                             "(Algorithm 3) or of Q-learning's greedy path, and draw it on the map. On a map "
                             "with a schedule of changes ('@ STEP: ROW,COL -> CHAR' lines, e.g. the built-in "
                             "detour) the agent re-plans after each change: lmdp solves the changed map again, "
                             "hlmdp presolves its hierarchy again, q keeps learning (--episodes more episodes "
                             "from where it stands, from its table so far); the walk is drawn on each map.")
    ru.add_argument("--agent", choices=("lmdp", "hlmdp", "q"), default="lmdp", help="default: lmdp")
    ru.add_argument("--episodes", type=_count(1, 10**8), default=2500, help="Q-learning episodes (default: 2500)")
    ru.add_argument("--max-steps", type=_count(0, 10**12), default=10_000, help="longest episode (default: 10000)")
    ru.add_argument("--out", default=None, metavar="FILE",
                    help="also draw the walk, each stretch between two changes of the map in its own colour "
                         "(a detour figure): .png, .pdf or .svg (needs matplotlib)")
    ru.set_defaults(func=_cmd_run)

    ba = command("basis", "map", "temperature", "json", "quiet", "scale_out",
                 help="presolve the multitask basis of a map and save it (.npz)",
                 description="Presolve the multitask LMDP whose basis tasks are the map's terminal states "
                             "(Algorithm 2), locally, on a local Dask cluster (--workers) or on a running "
                             "one (--scheduler); save it with lmdp.save and print how it was obtained.")
    ba.add_argument("--out", required=True, metavar="FILE.npz", help="where to save the basis")
    ba.add_argument("--tol", type=float, default=1e-10, help="solver tolerance (default: 1e-10)")
    tr = ba.add_mutually_exclusive_group()
    tr.add_argument("--margin", type=float, default=None, help="competitive truncation, in nats (see presolve)")
    tr.add_argument("--radius", type=int, default=None, help="truncate every task to RADIUS hops")
    ba.set_defaults(func=_cmd_basis)

    sw = command("sweep", "quiet", "scale_out",
                 help="run a grid of experiments and write one tidy table (CSV or Parquet)",
                 description="Run every combination of --maps x --temperatures x --seeds x --agents once "
                             "(serially, on a local Dask cluster with --workers, or on a running one with "
                             "--scheduler) and write one row per run to --out: map, states, temperature, "
                             "seed, agent, reached_goal, return, steps, seconds, error. A run that fails "
                             "gets its error in its row; the table is written only when every run is done.")
    sw.add_argument("--maps", default="paper", help="comma-separated maps: names, files or map text (default: paper)")
    sw.add_argument("--temperatures", type=_float_list, default=[1.0], help="comma-separated, e.g. 0.5,1,2 "
                                                                              "(default: 1)")
    sw.add_argument("--seeds", type=_seed_list, default=[0], help="e.g. 0-9 or 0,3,5 (default: 0)")
    sw.add_argument("--agents", default="lmdp,hlmdp,q", help="comma-separated from lmdp, hlmdp, q (default: all)")
    sw.add_argument("--episodes", type=_count(1, 10**8), default=2500, help="Q-learning episodes (default: 2500)")
    sw.add_argument("--max-steps", type=_count(0, 10**12), default=10_000, help="longest LMDP/HLMDP episode (default: 10000)")
    sw.add_argument("--out", required=True, metavar="FILE", help="the table: .csv or .parquet")
    sw.set_defaults(func=_cmd_sweep)

    kind = argparse.ArgumentParser(add_help=False)  # before MAP_OR_NAME: lmdp plot KIND MAP_OR_NAME
    kind.add_argument("kind", metavar="KIND", choices=PLOT_KINDS, help=f"one of {', '.join(PLOT_KINDS)}")
    pl = sub.add_parser("plot", parents=[kind] + [o[k] for k in ("map", "solver", "temperature", "seed")],
                        help="draw a figure of a grid world into a file (needs matplotlib)",
                        description="Draw one figure of a grid world and write it to --out (.png, .pdf or .svg, "
                                    "atomically); print its path. KIND: value or desirability (heatmaps of the "
                                    "optimal solution), policy (flow arrows of the optimal policy over the value), "
                                    "trajectories (--samples sampled trajectories), learning (Q-learning returns, "
                                    "mean and 95% confidence band over --samples seeds), convergence (residual "
                                    "per iteration of the iterative solvers, or of --method alone), hierarchy "
                                    "(subtask states of --layers layers and the passive edges of the layer "
                                    "above, with one run of Algorithm 3). Needs matplotlib: pip install "
                                    "lmdp[plot].")
    pl.add_argument("--out", required=True, metavar="FILE", help="the figure file: .png, .pdf or .svg")
    pl.add_argument("--samples", type=_count(1, 10**4), default=None,
                    help="trajectories to sample (trajectories) or seeds (learning); default 5")
    pl.add_argument("--episodes", type=_count(1, 10**8), default=1000,
                    help="Q-learning episodes per seed (learning; default: 1000)")
    pl.add_argument("--layers", type=_count(1, 20), default=2, help="subtask layers (hierarchy; default: 2)")
    pl.set_defaults(func=_cmd_plot)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lmdp`` console command.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit code: 0, 2 for an error (one line on stderr), 130 for Ctrl-C.
    """
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        return args.func(args)
    except KeyboardInterrupt:
        print("lmdp: interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError, OSError, ImportError, PresolveError) as exc:
        print(f"lmdp: error: {exc}", file=sys.stderr)
        return 2
    except (MemoryError, OverflowError) as exc:  # a count too large for this machine
        print(f"lmdp: error: not enough memory for these sizes ({type(exc).__name__}: {exc}); use smaller "
              "counts", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
