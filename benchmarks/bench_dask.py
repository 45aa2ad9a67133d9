"""Distributed presolve: K = 400 basis tasks over a 316 x 316 grid on 1 and 2 Dask workers.

Same run, same model:

- the serial presolve as it was before Dask support (one Python-level log-domain solve per task:
  support order, permutation, lower bound, rescaled Gauss-Seidel) against today's serial presolve
  (one compiled pass over the block of tasks), with one thread and with all;
- ``presolve(client=...)`` on a LocalCluster of 1 worker process and of 2 (one thread each);
- the per-task cost, and what it implies for 10^8 states x 10^4 tasks.

Run: ``.venv/bin/python benchmarks/bench_dask.py [--size 316] [--tasks 400]``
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
from lmdp import _kernels  # noqa: E402
from lmdp._positive import solve_positive_system, support_order  # noqa: E402
from lmdp.multitask import task_sources  # noqa: E402


def grid_with_goals(size: int, k: int, seed: int = 0) -> lmdp.GridWorld:
    rng = np.random.default_rng(seed)
    cells = np.full((size, size), ".")
    cells.flat[rng.choice(size * size, size=k, replace=False)] = "$"
    return lmdp.GridWorld.from_text("\n".join("".join(r) for r in cells))


def presolve_before(model: lmdp.LMDP, tol: float = 1e-10) -> np.ndarray:
    """The serial presolve before this change: a Python loop of per-task log-domain solves."""
    s = model.log_system
    ptr, rows, logb = task_sources(model)
    K = ptr.size - 1
    out = np.full((s.logb.size, K), -np.inf)
    tr = _kernels.transpose_structure(s.indptr, s.indices)
    for k in range(K):
        b = np.full(s.logb.size, -np.inf)
        b[rows[ptr[k]:ptr[k + 1]]] = logb[ptr[k]:ptr[k + 1]]
        order = support_order(s.indptr, s.indices, b, transpose=tr)
        out[:, k] = solve_positive_system(s.indptr, s.indices, s.logdata, b, tol=tol, order=order).log_x
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=316)
    ap.add_argument("--tasks", type=int, default=400)
    a = ap.parse_args()
    from lmdp.distributed import cluster

    model = grid_with_goals(a.size, a.tasks).to_lmdp()
    warm = grid_with_goals(30, 4).to_lmdp()
    lmdp.presolve(warm, lmdp.Exact("stable"))
    presolve_before(warm)
    K, n = model.T.size, model.N.size
    print(f"# {a.size} x {a.size} grid, {model.n_states:,} states, K = {K} basis tasks; "
          f"{os.cpu_count()} CPUs; median of 1 run each (every configuration takes tens of seconds)")
    t_before, ref = median_time(lambda: presolve_before(model), repeat=1, warmup=0)
    t_one, one = median_time(lambda: lmdp.MultitaskLMDP(lmdp.presolve(model, lmdp.Exact("stable"), workers=1)), repeat=1,
                             warmup=0)
    t_all, _ = median_time(lambda: lmdp.presolve(model, lmdp.Exact("stable")), repeat=1, warmup=0)
    same = np.array_equal(one.log_Z_N, ref)
    print(f"serial, before Dask support (Python loop of solves): {t_before:.2f} s")
    print(f"serial now, 1 thread: {t_one:.2f} s -> {t_before / t_one:.2f}x of before (target >= 1: no slower); "
          f"identical basis: {same}")
    print(f"serial now, {os.cpu_count()} threads: {t_all:.2f} s -> {t_one / t_all:.2f}x of 1 thread")
    times, kept_times = {}, {}
    for workers in (1, 2):
        with cluster(workers=workers) as client:
            lmdp.presolve(warm, lmdp.OnDask(client))  # workers load the compiled kernels
            t = time.perf_counter()
            mt = lmdp.MultitaskLMDP(lmdp.presolve(model, lmdp.OnDask(client)))
            times[workers] = time.perf_counter() - t
            err = float(np.max(np.abs(np.where(np.isfinite(ref), mt.log_Z_N - ref, 0.0))))
            t = time.perf_counter()
            kept = lmdp.MultitaskLMDP(lmdp.presolve(model, lmdp.OnDask(client, keep="dask")))
            kept_times[workers] = time.perf_counter() - t
            del kept
            print(f"Dask, {workers} worker process{'es' if workers > 1 else ''} (1 thread each): {times[workers]:.2f} s "
                  f"gathered, {kept_times[workers]:.2f} s kept on the cluster; {mt.info.method}, max |difference| "
                  f"from serial {err:.1e}, converged {mt.info.converged}")
    ratio = times[1] / times[2]
    print(f"2 workers against 1: {ratio:.2f}x gathered (target >= 1.6x) -> {'OK' if ratio >= 1.6 else 'MISSED'}; "
          f"{kept_times[1] / kept_times[2]:.2f}x kept on the cluster")
    per_task = t_one / K
    per_state_task = t_one / (K * n)
    print(f"per task: {1e3 * per_task:.1f} ms on one core for {n:,} states = {1e9 * per_state_task:.2f} ns per "
          f"state and task; basis {K * n * 8 / 2**20:.0f} MiB dense; peak RSS {peak_rss_mib():.0f} MiB")
    # the estimate of the docs: 10^8 states x 10^4 tasks, the same cost per state and task, and the
    # sweeps grow with the domain's diameter (here ~sqrt(n)); dense log Z_N at 8 bytes per entry
    big_n, big_k = 1e8, 1e4
    growth = np.sqrt(big_n / n)  # sweeps ~ diameter of a 2-D domain
    core_s = per_state_task * big_n * big_k * growth
    print(f"10^8 states x 10^4 tasks (full, exact basis): {core_s / 3600:.3g} core-hours if sweeps grow like the "
          f"diameter (x{growth:.0f}); {big_n * big_k * 8 / 2**40:.1f} TiB dense")


if __name__ == "__main__":
    main()
