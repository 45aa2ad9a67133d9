"""Multitask LMDP on a 316 x 316 grid with K = 100 terminal states (4.1), and HLMDP success.

- presolve of the K basis tasks against K separate flat solves (same run);
- a new task by composition (a blend of the basis) with and without its residual check,
  against the time to read the basis once (``np.sum`` over the basis array, the memory floor)
  and a fresh flat solve; the same from a margin-truncated basis;
- many new tasks at once (``MultitaskLMDP.solve_tasks``, a batch of 1,000) against one
  ``solve_task`` call per task;
- HLMDP (Algorithm 3) success over 100 runs on `paper` and on a rooms map.

Timings are medians of interleaved repeats (the floor, the compositions and the flat solve take
turns, so that a busy machine slows them alike; the batches five times); every ratio compares
figures of this run.

Run: ``.venv/bin/python benchmarks/bench_multitask.py [--size 316] [--tasks 100] [--batch 1000]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import interleaved, median_time, peak_rss_mib  # noqa: E402

import lmdp  # noqa: E402


def grid_with_goals(size: int, k: int, seed: int = 0) -> lmdp.GridWorld:
    rng = np.random.default_rng(seed)
    cells = np.full((size, size), ".")
    flat = rng.choice(size * size, size=k, replace=False)
    cells.flat[flat] = "$"
    return lmdp.GridWorld.from_text("\n".join("".join(r) for r in cells))


def max_rel(a: np.ndarray, b: np.ndarray) -> float:
    fin = np.isfinite(b)
    assert np.array_equal(fin, np.isfinite(a))
    return float(np.max(np.abs(a[fin] - b[fin]) / np.maximum(np.abs(b[fin]), 1e-300), initial=0.0))


def ok(flag: bool) -> str:
    return "OK" if flag else "MISSED"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=316)
    ap.add_argument("--tasks", type=int, default=100)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--batch", type=int, default=1000, help="tasks of the solve_tasks batch")
    ap.add_argument("--rounds", type=int, default=21, help="interleaved rounds of the per-task timings")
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
    print(f"# {a.size} x {a.size} grid, {model.n_states:,} states, K = {K} basis tasks (one per terminal)")
    print(f"presolve ({mt.info.method}, exact): {t_pre:.3f} s with {os.cpu_count()} threads, {t_one:.3f} s with one; "
          f"{K} separate flat solves (from {probe}): {t_sep:.2f} s -> {t_sep / t_pre:.1f}x; basis memory "
          f"{mt.info.memory_bytes / 2**20:.0f} MiB")

    rng = np.random.default_rng(1)
    r_T = rng.uniform(-5, 10, K)
    L = mt.basis.log_Z_N
    loc = lmdp.MultitaskLMDP(lmdp.presolve(model, lmdp.Truncated(margin=50)))
    fresh = lambda: lmdp.solve(model.with_terminal_rewards(r_T))  # noqa: E731
    t = interleaved({"floor": lambda: np.sum(L), "check": lambda: mt.solve_task(r_T),
                     "no check": lambda: mt.solve_task(r_T, check=False), "margin": lambda: loc.solve_task(r_T),
                     "margin no check": lambda: loc.solve_task(r_T, check=False), "flat": fresh}, a.rounds)
    ref = fresh()
    sol, s_loc = mt.solve_task(r_T), loc.solve_task(r_T)
    err, err_loc = max_rel(sol.V, ref.V), max_rel(s_loc.V, ref.V)
    ms = {k: 1e3 * v for k, v in t.items()}
    check_cost = t["check"] / t["no check"] - 1.0
    print(f"reading the basis once (np.sum over the {L.nbytes / 2**20:.0f} MiB log Z_N): {ms['floor']:.2f} ms median "
          f"({L.nbytes / t['floor'] / 1e9:.1f} GB/s)")
    print(f"new task by composition, exact basis: {ms['check']:.2f} ms median with its residual check "
          f"(residual {sol.residual:.1e}, converged {sol.converged}), {ms['no check']:.2f} ms without -> "
          f"{t['check'] / t['floor']:.2f}x the floor, the check costs {check_cost:.0%} of the composition; "
          f"fresh flat solve {ms['flat']:.1f} ms -> {t['flat'] / t['check']:.1f}x; max relative difference of V {err:.1e}")
    print(f"new task by composition, margin-50 basis ({loc.info.entries / (K * model.N.size):.1%} of the entries "
          f"kept): {ms['margin']:.3f} ms median with its check ({s_loc.method}, residual {s_loc.residual:.1e}), "
          f"{ms['margin no check']:.3f} ms without (the check costs {t['margin'] / t['margin no check'] - 1:.0%}) -> "
          f"{t['flat'] / t['margin']:.1f}x faster than the fresh flat solve; max relative error of V {err_loc:.1e}")

    # many tasks at once
    R = np.random.default_rng(2).uniform(-5, 10, (a.batch, K))
    buf = np.empty((a.batch, model.n_states))
    mt.solve_tasks(R[:8])
    one, many, into = [], [], []
    for _ in range(5):  # interleaved: a batch, one task at a time, a batch into a reused buffer
        t0 = time.perf_counter()
        batch = mt.solve_tasks(R)
        many.append(time.perf_counter() - t0)
        for i in range(20):
            t0 = time.perf_counter()
            mt.solve_task(R[i])
            one.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        mt.solve_tasks(R, out=buf)
        into.append(time.perf_counter() - t0)
    t_one_task = statistics.median(one)
    per, per_into = statistics.median(many) / a.batch, statistics.median(into) / a.batch
    Zr, n = mt._comp().Zr, model.N.size  # the batch's matrix product alone, into the reused buffer: its floor
    Wq = np.exp(R - R.max(axis=1, keepdims=True))
    t_prod, _ = median_time(lambda: np.matmul(Wq, Zr.T, out=buf[:, :n]), repeat=3)
    worst = max(max_rel(batch.V[i], mt.solve_task(R[i]).V) for i in range(0, a.batch, max(1, a.batch // 10)))
    chk = batch.solution(0)
    flat0 = lmdp.solve(model.with_terminal_rewards(R[0]))
    print(f"solve_tasks, a batch of {a.batch:,} new tasks: {1e3 * per:.2f} ms per task ({statistics.median(many):.2f} s "
          f"median, the {batch.V.nbytes / 2**20:.0f} MiB result included), {1e3 * per_into:.2f} ms per task into a "
          f"reused buffer (out=); one solve_task call {1e3 * t_one_task:.2f} ms median -> {t_one_task / per:.1f}x "
          f"({t_one_task / per_into:.1f}x), of which the product W^T Zr^T alone {1e3 * t_prod / a.batch:.2f} ms; "
          f"{int(batch.converged.sum())} of {a.batch} converged, max residual "
          f"{np.max(batch.residual):.1e}; V against solve_task max relative {worst:.1e}, against a flat solve "
          f"{max_rel(chk.V, flat0.V):.1e}; the batches with a new result, in turn: "
          f"{', '.join(f'{x:.2f}' for x in many)} s (the first two map memory this process never had; from the "
          f"third on a result takes a dropped one's memory, kept {lmdp.multitask.RESULT_DECAY_S:g} s by lmdp._buffers)")
    print(f"targets: check <= 30% of the composition -> {check_cost:.0%} {ok(check_cost <= 0.3)}; composition "
          f"(with check) <= 1.5x the floor -> {t['check'] / t['floor']:.2f}x {ok(t['check'] <= 1.5 * t['floor'])}; "
          f"margin-50 composition (with check) >= 50x the flat solve -> {t['flat'] / t['margin']:.1f}x "
          f"{ok(t['flat'] >= 50 * t['margin'])}, V within 1e-10 -> {err_loc:.1e} {ok(err_loc <= 1e-10)}; solve_tasks "
          f">= 4x below solve_task per task -> {t_one_task / per:.1f}x {ok(t_one_task >= 4 * per)}")
    print(f"peak RSS {peak_rss_mib():.0f} MiB")
    for name, grid in (("paper", lmdp.GridWorld.named("paper")), ("rooms(10, 9)", lmdp.GridWorld.rooms(10, 9, rng=3))):
        h = lmdp.HierarchicalLMDP.from_grid(grid).presolve()
        runs = [h.run(rng=s) for s in range(a.runs)]
        print(f"HLMDP on {name} ({grid.shape[0]} x {grid.shape[1]}, {h.layers[0].n_subtasks} subtasks): "
              f"{sum(r.reached_goal for r in runs)} of {a.runs} runs reach the goal, mean {np.mean([r.steps for r in runs]):.0f} "
              f"steps, presolve {h.presolve_seconds:.2f} s")


if __name__ == "__main__":
    main()
