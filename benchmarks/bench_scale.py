"""10^6 and 10^7 states: ``lmdp.solve`` of open grids, each size in a fresh process (issue 14, target 4).

For each size (an open ``side x side`` grid, goal in a corner): ``to_lmdp`` seconds (median of
``--builds`` builds, the first, on fresh memory, included; each model is dropped before the next
is built) and the same in SpMVs of ``P`` (the median of 5 ``P @ x`` after each build, in the same
process; also as a ratio of thread CPU times, which a busy machine disturbs less),
``lmdp.solve`` seconds (median of ``--repeat``; the ratio of the sizes is printed in process CPU
time too) and the part of them spent building the sweep order the solve keeps with the model
(``order s``: :attr:`lmdp.LMDP.valued_order`, :attr:`~lmdp.LMDP.ordered_system`,
:attr:`~lmdp.LMDP.sweep_blocks`, the log right-hand side; ``rest s``: the sweeps, the residual
check and the :class:`lmdp.Solution`), sweeps, method, whether V is finite everywhere and the process's peak RSS (the builds
hold one model at a time, so they do not raise it). Then the ratio of the largest size's solve
to the smallest's, against the ratio of their states.

Targets: the 10^7 solve within 12x the 10^6 one, peak RSS <= 3 GB at 10^7, ``to_lmdp`` of the 10^6
grid within 25 SpMVs of ``P``.

Run: ``.venv/bin/python benchmarks/bench_scale.py [--sides 1000,3162] [--repeat 1] [--builds 3]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import peak_rss_mib, run_child  # noqa: E402


def child(side: int, repeat: int, builds: int) -> None:
    import lmdp

    grid = lmdp.GridWorld.open(side, side, goal=(0, 0))
    lmdp.solve(lmdp.GridWorld.open(20, 20, goal=(0, 0)).to_lmdp())  # kernels loaded
    x = np.ones(grid.n_states)
    build, spmv, build_cpu, spmv_cpu, model = [], [], [], [], None
    for _ in range(builds):  # builds and SpMVs interleaved: a change of load hits both
        model = None  # one model at a time
        t, c = time.perf_counter(), time.thread_time()
        model = grid.to_lmdp()
        build.append(time.perf_counter() - t)
        build_cpu.append(time.thread_time() - c)
        for _ in range(5):
            t, c = time.perf_counter(), time.thread_time()
            model.P @ x
            spmv.append(time.perf_counter() - t)
            spmv_cpu.append(time.thread_time() - c)
    times, cpu, setup, sol = [], [], [], None
    for _ in range(repeat):
        m = grid.to_lmdp() if sol is not None else model  # a fresh model each time: nothing cached
        t, c = time.perf_counter(), time.process_time()
        # what the solve builds before its first sweep, timed apart (the solve then finds it kept)
        m.log_rhs(1.0), m.valued_order, m.ordered_system, m.sweep_blocks
        setup.append(time.perf_counter() - t)
        sol = lmdp.solve(m)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    print(json.dumps({"states": model.n_states, "build": statistics.median(build), "builds": build,
                      "spmv": statistics.median(spmv),
                      "cpu_ratio": statistics.median(build_cpu) / statistics.median(spmv_cpu),
                      "solve": statistics.median(times), "setup": statistics.median(setup), "solve_cpu": statistics.median(cpu), "sweeps": sol.n_iter, "method": sol.method,
                      "converged": bool(sol.converged), "finite": bool(np.all(np.isfinite(sol.V))),
                      "peak_mib": peak_rss_mib()}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sides", default="1000,3162")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--builds", type=int, default=3, help="to_lmdp calls timed per size (median)")
    ap.add_argument("--child", type=int)
    a = ap.parse_args()
    if a.child:
        child(a.child, a.repeat, a.builds)
        return
    rows = [run_child(__file__, "--child", side, "--repeat", str(a.repeat), "--builds", str(a.builds))
            for side in a.sides.split(",")]
    print(f"# open grids, goal in a corner; each size in a fresh process; load average {os.getloadavg()[0]:.2f}")
    print(f"{'states':>12}{'to_lmdp s':>11}{'= SpMVs':>9}{'1st s':>7}{'solve s':>9}{'order s':>9}{'rest s':>8}{'cpu s':>7}"
          f"{'sweeps':>8}  {'method':<10}{'V finite':>9}{'peak MiB':>10}")
    for r in rows:
        print(f"{r['states']:>12,}{r['build']:>11.2f}{r['build'] / r['spmv']:>9.0f}{r['builds'][0]:>7.2f}"
              f"{r['solve']:>9.2f}{r['setup']:>9.2f}{r['solve'] - r['setup']:>8.2f}{r['solve_cpu']:>7.2f}{r['sweeps']:>8}  "
              f"{r['method']:<10}{str(r['finite'] and r['converged']):>9}{r['peak_mib']:>10.0f}")
    if len(rows) >= 2:
        lo, hi = rows[0], rows[-1]
        ratio = hi["solve"] / lo["solve"]
        print(f"solve, {hi['states']:,} against {lo['states']:,} states: {ratio:.1f}x the time for "
              f"{hi['states'] / lo['states']:.1f}x the states (process CPU time, all threads: "
              f"{hi['solve_cpu'] / lo['solve_cpu']:.1f}x); target <= 12x: {'OK' if ratio <= 12 else 'MISSED'}; "
              f"peak RSS {hi['peak_mib']:.0f} MiB, target <= 3072: {'OK' if hi['peak_mib'] <= 3072 else 'MISSED'}")
        print(f"  of which the sweep order (valued_order, ordered_system, sweep_blocks, log_rhs) "
              f"{hi['setup'] / lo['setup']:.1f}x, the rest (sweeps, residual, Solution) "
              f"{(hi['solve'] - hi['setup']) / (lo['solve'] - lo['setup']):.1f}x for "
              f"{hi['sweeps'] / lo['sweeps']:.2f}x the sweeps")
    spmvs = rows[0]["build"] / rows[0]["spmv"]
    print(f"to_lmdp of {rows[0]['states']:,} states: {spmvs:.0f} SpMVs of P (median of {a.builds} builds; the "
          f"first, on fresh memory: {rows[0]['builds'][0] / rows[0]['spmv']:.0f}; in thread CPU time: "
          f"{rows[0]['cpu_ratio']:.0f}); target <= 25: {'OK' if spmvs <= 25 else 'MISSED'}")


if __name__ == "__main__":
    main()
