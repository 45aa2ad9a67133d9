"""The essay's experiment (chapter 5): Q-learning, LMDP and HLMDP on the `paper` map.

Each method is run ``runs`` times from the start ``X``:

- **Q-learning**: 2,500 epsilon-greedy episodes on the grid's MDP (a new seed per run), then
  the greedy path;
- **LMDP**: build the LMDP, solve it (3.1.20) and sample a trajectory of the optimal
  controlled policy (3.1.13);
- **HLMDP**: build the two-layer hierarchy on the map's ``S`` cells, presolve it and run
  Algorithm 3 online.

A run's time covers all of that. Its return is the sum of the state rewards along its path
(-1 per step, +10 at the goal), its length the number of moves. The table puts the essay's
MATLAB times beside ours; the figures are those of chapter 5.

A second table measures what the essay could only state (chapter 6: a new task's policy "is
composed of previous policies with negligible computational cost"): after one presolve of the
hierarchy, the cost of each *new* task, on ``paper`` and on ``GridWorld.rooms(10, 9)``, for
HLMDP by composition (:meth:`lmdp.MultitaskLMDP.solve_task` on the first layer's basis)
against a fresh flat LMDP solve and a fresh Q-learning run:

- **a new goal reward**: the goal's reward drawn anew (uniform in [1, 20]); composition blends
  the first layer's basis with it, the flat LMDP solves the map's LMDP with it, Q-learning
  learns the map with it (2,500 episodes);
- **a new subtask-layer task**: new rewards of the subtask states (uniform in [-10, 0], what
  Algorithm 3 sets when it re-plans); composition blends the same basis, the flat LMDP solves
  the augmented layer with them. Q-learning has no layers: any new task is a fresh run.

Each figure is a median over the new tasks (``min(runs, 20)`` of each kind, ``min(runs, 3)``
Q-learning runs per map); ``max rel. error`` compares the composed values of the first three
tasks with a flat solve of the same task (tolerance 1e-13), and ``break-even`` is the number of new tasks after which the one presolve
has cost less than the flat solves it saves.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .._callbacks import Callback, notifier
from .._files import atomic_folder, atomic_write_text, check_folder_destination
from .._validate import RngLike, check_count, resolve_rng, rng_or_seed, seed_of
from ..convergence import convergence_rate
from ..domains import GridWorld
from ..hierarchy import HierarchicalLMDP
from ..learning.qlearning import q_learning
from ..solve import solve

__all__ = ["ESSAY_SECONDS", "FIGURES", "NEW_TASK_MAPS", "PaperResult", "new_task_costs", "run_paper"]

#: Mean run times reported in the essay (MATLAB, chapter 5).
ESSAY_SECONDS = {"Q-learning": 1.3540, "LMDP": 0.0313, "HLMDP": 0.0310}

#: The figure files written, by essay figure number.
FIGURES = {
    "5.1": "fig5_1_map.png",
    "5.2": "fig5_2_q_learning_rates.png",
    "5.3": "fig5_3_q_trajectory.png",
    "5.4": "fig5_4_q_rewards.png",
    "5.5": "fig5_5_q_path.png",
    "5.6": "fig5_6_lmdp_convergence.png",
    "5.7": "fig5_7_lmdp_path.png",
    "5.8": "fig5_8_hlmdp_path.png",
}


#: The maps of the new-task table: name -> how to make the grid.
NEW_TASK_MAPS = {"paper": lambda: GridWorld.named("paper"), "rooms(10, 9)": lambda: GridWorld.rooms(10, 9, rng=3)}


@dataclass(frozen=True, eq=False)
class PaperResult:
    """The table of the experiment and where its files are.

    Attributes
    ----------
    table : dict
        ``{method: {"seconds", "success_rate", "mean_return", "mean_length", "essay_seconds"}}``.
    new_tasks : dict
        The cost of a new task after one presolve: ``{map: {"presolve_seconds", "tasks":
        {kind: {"composition_seconds", "flat_seconds", "q_learning_seconds",
        "max_relative_error", "break_even"}}}}`` (``kind``: ``"new goal reward"``, ``"new
        subtask-layer task"``; medians over the new tasks).
    markdown : str
        Both tables as Markdown.
    files : list of Path
        Every file written.
    runs : int
    seconds : float
        Wall time of the whole experiment.
    """

    table: dict
    new_tasks: dict = field(repr=False)
    markdown: str = field(repr=False)
    files: list = field(repr=False)
    runs: int
    seconds: float


def _path_return(grid: GridWorld, rewards: np.ndarray, path: np.ndarray) -> float:
    return float(np.sum(rewards[np.asarray(path, dtype=np.int64)]))


def _first_seed(rng) -> int:
    """The seed of the first run: ``rng`` itself when it is an integer, else one drawn from it."""
    gen = resolve_rng(rng, where="run_paper")  # the checks of every rng
    if isinstance(rng, (int, np.integer)):
        return int(rng)
    return seed_of(gen)


def run_paper(out_dir: str | os.PathLike = "results", *, runs: int = 100, rng: RngLike = 0, episodes: int = 2500,
              callback: Callback | None = None, seed: int | None = None,
              progress: Callable[[str, int, int], object] | None = None) -> PaperResult:
    """Run the chapter-5 experiment and write ``paper.md``, ``paper.json`` and the figures.

    Parameters
    ----------
    out_dir : path
        Folder for the files (created). Its files are replaced as a set: an interrupted or
        failed run leaves the folder as it was (and no folder where there was none), files
        of other names in it are kept (see :func:`lmdp._files.atomic_folder`).
    runs : int
        Runs per method (the essay: 100).
    rng : int, numpy.random.Generator or None
        The seed of the first run: run ``i`` of each method uses ``rng + i`` (default 0). A
        Generator (or None: fresh entropy) gives the first seed as one integer drawn from it;
        ``paper.json`` records it.
    episodes : int
        Q-learning episodes per run (the essay: 2,500).
    callback : callable, optional
        ``callback(progress)`` with an :class:`lmdp.Progress` after each run: stage
        ``"paper"``, ``done`` runs of ``total = 3 * runs``, ``detail`` the method
        (``"Q-learning"``, ``"LMDP"``, ``"HLMDP"``); the return value is ignored.
    seed : int, optional
        Deprecated name of ``rng``.
    progress : callable, optional
        Deprecated: ``progress(method, i, runs)`` after each run; use ``callback``.

    Returns
    -------
    PaperResult
    """
    rng = rng_or_seed(rng, seed, where="run_paper", default=0)
    if progress is not None:
        if callback is not None:
            raise TypeError("run_paper: give callback= only (progress= is its deprecated form)")
        warnings.warn("run_paper: progress=(method, i, runs) is deprecated, use callback= (an lmdp.Progress: stage "
                      "'paper', detail the method)", DeprecationWarning, stacklevel=2)
    notify = {m: notifier(callback, "paper", detail=m) for m in ESSAY_SECONDS}
    runs = check_count("runs", runs, 1)
    seed = _first_seed(rng)
    t_all = time.perf_counter()
    out = Path(out_dir)
    check_folder_destination(out)  # a file in the way fails now, not after the runs

    def report(method: str, i: int) -> None:
        k = list(ESSAY_SECONDS).index(method)
        notify[method](k * runs + i, 3 * runs)
        if progress is not None:
            progress(method, i, runs)

    grid = GridWorld.named("paper")
    text = grid.to_text()
    rewards = grid.to_lmdp().rewards
    goals = set(int(g) for g in grid.goals)
    stats: dict[str, dict[str, list]] = {m: {"t": [], "ok": [], "ret": [], "len": []} for m in ESSAY_SECONDS}

    def record(method, secs, path):
        s = stats[method]
        s["t"].append(secs)
        s["ok"].append(int(path[-1]) in goals)
        s["ret"].append(_path_return(grid, rewards, path))
        s["len"].append(len(path) - 1)

    # warm the compiled kernels once, outside the timings (they are cached on disk anyway)
    q_learning(grid, rng=seed, episodes=10)
    HierarchicalLMDP.from_grid(grid).presolve().run(rng=seed)
    q_first = lmdp_first = h_first = None
    for i in range(int(runs)):
        t = time.perf_counter()
        res = q_learning(GridWorld.from_text(text), rng=seed + i, episodes=episodes)
        record("Q-learning", time.perf_counter() - t, res.greedy_path)
        q_first = q_first or res
        report("Q-learning", i + 1)
    for i in range(int(runs)):
        t = time.perf_counter()
        g = GridWorld.from_text(text)
        sol = solve(g.to_lmdp())
        path = sol.sample(g.start, rng=seed + i)
        record("LMDP", time.perf_counter() - t, path)
        lmdp_first = lmdp_first or (sol, path)
        report("LMDP", i + 1)
    for i in range(int(runs)):
        t = time.perf_counter()
        h = HierarchicalLMDP.from_grid(GridWorld.from_text(text)).presolve()
        run = h.run(rng=seed + i)
        record("HLMDP", time.perf_counter() - t, run.trajectory)
        h_first = h_first or run
        report("HLMDP", i + 1)

    table = {
        m: {
            "seconds": float(np.mean(s["t"])),
            "essay_seconds": ESSAY_SECONDS[m],
            "success_rate": float(np.mean(s["ok"])),
            "mean_return": float(np.mean(s["ret"])),
            "mean_length": float(np.mean(s["len"])),
        }
        for m, s in stats.items()
    }
    new_tasks = {name: new_task_costs(make(), tasks=min(runs, 20), q_runs=min(runs, 3), episodes=episodes, rng=seed)
                 for name, make in NEW_TASK_MAPS.items()}
    md = _markdown(table, runs, episodes) + "\n" + _new_task_markdown(new_tasks)
    with atomic_folder(out) as tmp:  # every file or none: written into a new folder that replaces out whole
        written = [atomic_write_text(tmp / "paper.md", md),
                   atomic_write_text(tmp / "paper.json", json.dumps({"runs": runs, "seed": seed, "episodes": episodes,
                                                                     "table": table, "new_tasks": new_tasks},
                                                                    indent=2) + "\n")]
        written += _figures(tmp, grid, q_first, lmdp_first, h_first)
    files = [out / p.name for p in written]
    return PaperResult(table, new_tasks, md, files, int(runs), time.perf_counter() - t_all)


def new_task_costs(grid: GridWorld, *, tasks: int = 20, q_runs: int = 3, episodes: int = 2500,
                   rng: int = 0) -> dict:
    """The cost of a new task on ``grid`` after one presolve of its hierarchy (the second table).

    Parameters
    ----------
    grid : GridWorld
        A map with one goal or more and a start.
    tasks : int
        New tasks of each kind (their median is reported).
    q_runs : int
        Fresh Q-learning runs, each on a new goal reward.
    episodes : int
        Episodes of each Q-learning run.
    rng : int
        Seed of the new rewards and of the Q-learning runs.

    Returns
    -------
    dict
        ``{"presolve_seconds", "tasks": {kind: {...}}}`` as :attr:`PaperResult.new_tasks`.
    """
    tasks, q_runs = check_count("tasks", tasks, 1), check_count("q_runs", q_runs, 1)
    gen = np.random.default_rng(rng)
    base = grid.to_lmdp()
    t = time.perf_counter()
    h = HierarchicalLMDP.from_grid(grid).presolve()
    presolve_seconds = time.perf_counter() - t
    layer = h.layers[0]
    mt, model = layer.multitask, layer.model
    goal = np.isin(base.T, np.asarray(grid.goals, dtype=np.int64))  # the base terminals that are goals
    tpos = np.full(model.n_states, -1)
    tpos[model.T] = np.arange(model.T.size)
    at_base, at_sub = tpos[layer.base_terminals], tpos[np.arange(layer.n_base, model.n_states)]
    r_base = base.rewards[base.T]
    text = grid.to_text()
    params = {k: getattr(grid, k) for k in ("step_reward", "hole_reward", "stay_weight", "temperature")}

    def layer_task(r_T, r_S):
        r = np.empty(model.T.size)
        r[at_base], r[at_sub] = r_T, r_S
        return r

    # the subtask states' rewards of a new goal task: the hierarchy's initial ones, or the
    # essay's small -1 where the layer above sets them (initial_subtask_reward=None)
    r_sub = -1.0 if h.initial_subtask_reward is None else h.initial_subtask_reward
    goal_rewards = gen.uniform(1.0, 20.0, tasks)
    kinds = {"new goal reward": [], "new subtask-layer task": []}
    for g in goal_rewards:
        r_T = np.where(goal, g, r_base)
        kinds["new goal reward"].append((layer_task(r_T, r_sub), base.with_terminal_rewards(r_T)))
    for _ in range(tasks):
        r = layer_task(r_base, gen.uniform(-10.0, 0.0, layer.n_subtasks))
        kinds["new subtask-layer task"].append((r, model.with_terminal_rewards(r)))
    q_seconds = []
    for i, g in enumerate(goal_rewards[:q_runs]):
        t = time.perf_counter()
        q_learning(GridWorld.from_text(text, goal_reward=float(g), **params), rng=rng + i, episodes=episodes)
        q_seconds.append(time.perf_counter() - t)
    out = {"presolve_seconds": presolve_seconds, "map": f"{grid.shape[0]} x {grid.shape[1]}",
           "states": int(base.n_states), "subtasks": int(layer.n_subtasks), "tasks": {}}
    for kind, todo in kinds.items():
        comp, flat, err = [], [], 0.0
        for i, (r, flat_task) in enumerate(todo):
            t = time.perf_counter()
            sol = mt.solve_task(r)
            comp.append(time.perf_counter() - t)
            t = time.perf_counter()
            solve(flat_task)
            flat.append(time.perf_counter() - t)
            if i < 3:  # the same task flat, for the accuracy
                ref = solve(model.with_terminal_rewards(r), tol=1e-13)
                fin = np.isfinite(ref.V)
                rel = np.abs(sol.V[fin] - ref.V[fin]) / np.maximum(np.abs(ref.V[fin]), 1e-300)
                err = max(err, float(np.max(rel, initial=0.0)))
        c, f = float(np.median(comp)), float(np.median(flat))
        out["tasks"][kind] = {"composition_seconds": c, "flat_seconds": f, "q_learning_seconds": float(np.median(q_seconds)),
                              "max_relative_error": err,
                              "break_even": int(np.ceil(presolve_seconds / (f - c))) if f > c else None}
    return out


def _new_task_markdown(new_tasks: dict) -> str:
    lines = [
        "## The cost of a new task after one presolve (chapter 6, measured)",
        "",
        "HLMDP composes a new task from the first layer's presolved basis (Algorithm 2); the flat LMDP solves "
        "it afresh; Q-learning learns it afresh. Medians over the new tasks; Q-learning has no layer tasks "
        "(any new task is a fresh run).",
        "",
        "| map | presolve (s) | new task | HLMDP composition (ms) | flat LMDP solve (ms) | Q-learning run (ms) "
        "| vs flat | vs Q-learning | max rel. error | break-even (tasks) |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, m in new_tasks.items():
        for kind, r in m["tasks"].items():
            c, f, q = r["composition_seconds"], r["flat_seconds"], r["q_learning_seconds"]
            lines.append(f"| {name} ({m['map']}, {m['subtasks']} subtasks) | {m['presolve_seconds']:.3f} | {kind} "
                         f"| {1e3 * c:.3f} | {1e3 * f:.3f} | {1e3 * q:.1f} | {f / c:.1f}x | {q / c:.0f}x "
                         f"| {r['max_relative_error']:.1e} | {r['break_even'] if r['break_even'] else '-'} |")
    return "\n".join(lines) + "\n"


def _markdown(table: dict, runs: int, episodes: int) -> str:
    lines = [
        f"# The essay's experiment on the `paper` map ({runs} runs per method)",
        "",
        f"Q-learning: {episodes} epsilon-greedy episodes per run, then the greedy path. LMDP: build, solve, "
        "sample. HLMDP: build the hierarchy, presolve, run Algorithm 3. Return: -1 per step, +10 at the goal.",
        "",
        "| method | mean run time (s) | essay, MATLAB (s) | speed-up | success rate | mean return | mean path length |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for m, r in table.items():
        lines.append(f"| {m} | {r['seconds']:.5f} | {r['essay_seconds']:.4f} | {r['essay_seconds'] / r['seconds']:.0f}x "
                     f"| {100 * r['success_rate']:.0f}% | {r['mean_return']:.2f} | {r['mean_length']:.2f} |")
    return "\n".join(lines) + "\n"


def _figures(out: Path, grid: GridWorld, q, lmdp_first, h_run) -> list[Path]:
    from .. import plot

    files = []

    def save(ax, key):
        path = out / FIGURES[key]
        plot.save(ax, path)
        files.append(path)

    save(plot.plot_map(grid, title="Figure 5.1: the 10 x 19 grid world"), "5.1")

    def curve(values, key, *, ylabel, title, x=None, xlabel="episode"):
        window = 50 if len(values) >= 50 else 1  # a moving average of 50 episodes, where there are as many
        save(plot.plot_learning_curves({ylabel: values}, x=x, band=None, raw=True, window=window, xlabel=xlabel,
                                       ylabel=ylabel, title=title), key)

    curve(q.returns, "5.2", ylabel="return per episode", title="Figure 5.2: learning rate of Q-learning")
    curve(q.steps, "5.3", ylabel="steps per episode", title="Figure 5.3: Q-learning trajectory lengths")
    curve(q.returns, "5.4", x=np.cumsum(q.steps), xlabel="time step", ylabel="return of episode",
          title="Figure 5.4: Q-learning rewards over time steps")
    save(plot.plot_map(grid, path=q.greedy_path, label="greedy Q-learning path",
                       title="Figure 5.5: optimal path of Q-learning"), "5.5")
    sol, path = lmdp_first
    power = solve(sol.model, method="power", tol=1e-10)
    residual = r"$\|z_k - z_{k-1}\|_\infty$"
    save(plot.plot_convergence_traces({residual: power.trace}, rates={residual: convergence_rate(sol.model)},
                                      ylabel="residual",
                                      title=f"Figure 5.6: LMDP convergence ({power.n_iter} iterations)"), "5.6")
    save(plot.plot_map(grid, path=path, label="LMDP sample", title="Figure 5.7: LMDP optimal path"), "5.7")
    save(plot.plot_map(grid, path=h_run.trajectory, label="HLMDP sample",
                       title=f"Figure 5.8: HLMDP path ({len(h_run.events)} subtask events)"), "5.8")
    return files
