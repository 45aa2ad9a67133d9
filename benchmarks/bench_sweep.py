"""One sweep against one SpMV of the same matrix, and the solves on 1 thread against 2 (issue 14, targets 2, 3).

Prints, every baseline in the same run (medians of interleaved rounds) and the load average
(``os.getloadavg()``) before and after each part: on a machine whose cores other processes use,
a 2-thread speed-up cannot show.

1. A ``stable`` sweep (:func:`lmdp._kernels.scaled_rows` over the ordered system of the open
   ``--size`` x ``--size`` grid's LMDP) against one scipy SpMV of that matrix (and of ``P``), and
   a value-iteration sweep (:func:`lmdp._kernels.bellman_rows` over the MDP laid out in sweep
   order) against one SpMV of that matrix (and of ``P_stack``).
2. ``lmdp.solve`` of that LMDP (warm: its ordering kept with the model) with ``workers=1`` and
   ``workers=2``: times, ratio, sweeps, ``max |V1 - V2|``.
3. ``lmdp.value_iteration`` likewise on the grid's deterministic MDP and on a slip-0.2
   ``--slip-size`` grid.

Run: ``PYTHONPATH=src .venv/bin/python benchmarks/bench_sweep.py [--size 1000] [--slip-size 300] [--rounds 5]``
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import scipy.sparse as sp

sys.path.insert(0, os.path.dirname(__file__))
from _common import interleaved  # noqa: E402

import lmdp  # noqa: E402
from lmdp import _kernels, _threads  # noqa: E402


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def sweeps_vs_spmv(size: int, rounds: int) -> None:
    model = lmdp.GridWorld.open(size, size).to_lmdp()
    pptr, pind, plog, logdiag = model.ordered_system
    m = pptr.size - 1
    lb = model.log_system.logb[model.valued_order]
    u = np.full(m, -np.inf)
    _kernels.log_sweep(pptr, pind, plog, logdiag, lb, u)
    phi, a, b, y = u.copy(), np.empty(plog.size), np.empty(m), np.ones(m)
    _kernels.scale_rows(pptr, pind, plog, logdiag, lb, phi, a, b, 0, m)
    M = sp.csr_matrix((a, pind, pptr), shape=(m, m))
    P = model.P.tocsr()
    x, xP = np.random.default_rng(0).random(m), np.random.default_rng(1).random(P.shape[0])

    mdp = lmdp.GridWorld.open(size, size).to_mdp()
    lmdp.value_iteration(mdp, max_iter=1)  # lays it out
    lay = mdp.__dict__["_sweep_layout"]
    order, (vptr, vind, vdata, vr, _) = lay.order, lay.arrays
    A = mdp.n_actions
    V = np.zeros(order.size)
    L = sp.csr_matrix((vdata, vind, vptr), shape=(vptr.size - 1, order.size))
    st = mdp.P_stack
    xS = np.random.default_rng(2).random(st.shape[1])
    print(f"## one sweep against one SpMV, open {size} x {size} grid ({load()})")
    t = interleaved({
        "stable sweep": lambda: _kernels.scaled_rows(pptr, pind, a, b, phi, y, 0, m),
        "SpMV ordered system": lambda: M @ x,
        "SpMV P": lambda: P @ xP,
        "VI sweep": lambda: _kernels.bellman_rows(vptr, vind, vdata, vr, A, V, mdp.discount, 0, order.size),
        "SpMV VI layout": lambda: L @ V,
        "SpMV P_stack": lambda: st @ xS,
    }, rounds=max(rounds, 9))
    print(f"stable sweep {t['stable sweep'] * 1e3:.2f} ms ({M.nnz} entries); SpMV of the same matrix "
          f"{t['SpMV ordered system'] * 1e3:.2f} ms: ratio {t['stable sweep'] / t['SpMV ordered system']:.2f} "
          f"(SpMV of P, {P.nnz} entries: {t['SpMV P'] * 1e3:.2f} ms, ratio {t['stable sweep'] / t['SpMV P']:.2f})")
    print(f"VI sweep {t['VI sweep'] * 1e3:.2f} ms ({L.nnz} entries); SpMV of the same matrix "
          f"{t['SpMV VI layout'] * 1e3:.2f} ms: ratio {t['VI sweep'] / t['SpMV VI layout']:.2f} "
          f"(SpMV of P_stack, {st.nnz} entries: {t['SpMV P_stack'] * 1e3:.2f} ms, "
          f"ratio {t['VI sweep'] / t['SpMV P_stack']:.2f})")
    print(f"({load()})")


def one_vs_two(name: str, solve, rounds: int) -> None:
    out = {}

    def run(w):
        def f():
            out[w] = solve(w)
        return f

    print(f"## {name} ({load()})")
    t = interleaved({1: run(1), 2: run(2)}, rounds=rounds)
    r1, r2 = out[1], out[2]
    V1, V2 = np.asarray(r1.V), np.asarray(r2.V)
    both = np.isfinite(V1) & np.isfinite(V2)
    same_inf = bool(np.array_equal(np.isfinite(V1), np.isfinite(V2)))
    print(f"1 thread {t[1]:.3f} s, 2 threads {t[2]:.3f} s: ratio {t[1] / t[2]:.2f}; sweeps {r1.n_iter} / {r2.n_iter}; "
          f"max |V1 - V2| {np.max(np.abs(V1[both] - V2[both]), initial=0.0):.3g} (same -inf states: {same_inf}); "
          f"converged {r1.converged} / {r2.converged}")
    print(f"({load()})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1000)
    ap.add_argument("--slip-size", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    print(f"cores: {_threads.cores()}")
    sweeps_vs_spmv(args.size, args.rounds)
    model = lmdp.GridWorld.open(args.size, args.size).to_lmdp()
    lmdp.solve(model)  # the ordering, kept with the model, and the compiled kernels
    one_vs_two(f"lmdp.solve, open {args.size} x {args.size} grid LMDP ({model.N.size} states)",
               lambda w: lmdp.solve(model, workers=w), args.rounds)
    mdp = lmdp.GridWorld.open(args.size, args.size).to_mdp()
    one_vs_two(f"lmdp.value_iteration, open {args.size} x {args.size} grid MDP (deterministic)",
               lambda w: lmdp.value_iteration(mdp, workers=w), args.rounds)
    slip = lmdp.GridWorld.open(args.slip_size, args.slip_size).to_mdp(slip=0.2)
    one_vs_two(f"lmdp.value_iteration, open {args.slip_size} x {args.slip_size} grid MDP, slip 0.2",
               lambda w: lmdp.value_iteration(slip, workers=w), max(3, args.rounds // 2))
    t = time.perf_counter()
    fresh = lmdp.GridWorld.open(args.size, args.size).to_lmdp()
    build = time.perf_counter() - t
    t = time.perf_counter()
    sol = lmdp.solve(fresh)
    print(f"## a fresh model: to_lmdp {build:.2f} s, first solve (ordering included) {time.perf_counter() - t:.2f} s, "
          f"{sol.n_iter} sweeps ({load()})")


if __name__ == "__main__":
    main()
