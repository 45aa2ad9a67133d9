"""Average-cost LMDP on a torus grid with a reward landscape: ``solve_average_cost`` against scipy ``eigs``.

The model: an ``size x size`` torus (4-neighbour moves and staying, uniform passive dynamics),
rewards ``-1 + 0.8 exp(-d^2 / (size/6)^2) + 0.1 N(0, 1)`` (one hill, seeded noise), temperature
``--temperature``. Each solver runs in its own process (peak memory its own) on the same
matrix ``M = Q P``; for ``eigs`` (ARPACK, the eigenvalue of largest real part, ``tol=1e-12``)
the element-wise residual is the same log-domain Collatz-Wielandt half-width that
``solve_average_cost`` reports, ``inf`` where ARPACK's vector has entries that are 0 or
negative (``z`` beyond its precision). Prints seconds, residual, average reward, peak RSS and
the speed ratio of the two runs.

Run: ``.venv/bin/python benchmarks/bench_average.py [--size 1000] [--temperature 1.0] [--methods auto,krylov]``
(the default size, 500, keeps a 2-core machine under a minute; 1000 is the 10^6-state case).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import peak_rss_mib, run_child  # noqa: E402


def torus(size: int, temperature: float):
    import scipy.sparse as sp

    n = size * size
    idx = np.arange(n).reshape(size, size)
    nbrs = [idx, np.roll(idx, 1, 0), np.roll(idx, -1, 0), np.roll(idx, 1, 1), np.roll(idx, -1, 1)]
    rows = np.repeat(np.arange(n), 5)
    cols = np.stack([a.ravel() for a in nbrs], axis=1).ravel()
    P = sp.csr_matrix((np.full(5 * n, 0.2), (rows, cols)), shape=(n, n))
    yy, xx = np.mgrid[0:size, 0:size]
    d2 = ((xx - size / 3) ** 2 + (yy - size / 2) ** 2) / (size / 6) ** 2
    r = (-1 + 0.8 * np.exp(-d2) + 0.1 * np.random.default_rng(0).standard_normal((size, size))).ravel()
    return P, r


def residual(P, r, tau, log_z) -> float:
    """The Collatz-Wielandt half-width of log(lambda) at z = exp(log_z) (inf where z is not positive)."""
    from lmdp.average import _Dynamics, _log_matrix, _ratios

    if not np.all(np.isfinite(log_z)):
        return float("inf")
    L = _log_matrix(_Dynamics(P, r, tau, np.log(P.data)))
    lo, hi = _ratios(L, log_z, np.empty(log_z.size))
    return 0.5 * (hi - lo)


def child(which: str, size: int, tau: float) -> None:
    import json

    import lmdp

    lmdp.solve_average_cost(*torus(8, tau)[:1], rewards=torus(8, tau)[1], temperature=tau)  # compiled kernels
    P, r = torus(size, tau)
    if which == "eigs":
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        M = sp.diags(np.exp(r / tau)) @ P
        t = time.perf_counter()
        vals, vecs = spla.eigs(M, k=1, which="LR", tol=1e-12)
        secs = time.perf_counter() - t
        y = vecs[:, 0].real
        y = y * np.sign(y[np.argmax(np.abs(y))])
        with np.errstate(divide="ignore", invalid="ignore"):
            log_z = np.log(y)
        bad = int(np.sum(~(y > 0)))
        out = {"seconds": secs, "average_reward": tau * float(np.log(vals[0].real)),
               "residual": residual(P, r, tau, log_z), "not_positive": bad, "method": "scipy eigs"}
    else:
        t = time.perf_counter()
        sol = lmdp.solve_average_cost(P, rewards=r, temperature=tau, method=which, tol=1e-10)
        secs = time.perf_counter() - t
        out = {"seconds": secs, "average_reward": sol.average_reward, "residual": sol.residual,
               "not_positive": int(np.sum(~np.isfinite(sol.V))), "method": sol.method, "n_iter": sol.n_iter,
               "converged": sol.converged, "log_z_span": float(-sol.log_z.min())}
    out["peak_rss_mib"] = peak_rss_mib()
    print(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=500, help="torus side (states: size^2; 1000 for 10^6)")
    ap.add_argument("--temperature", type=float, default=1.0)
    ap.add_argument("--methods", default="auto", help="comma-separated solve_average_cost methods")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], int(args.child[1]), float(args.child[2]))
        return
    n = args.size ** 2
    print(f"torus {args.size} x {args.size} ({n:,} states, {5 * n:,} transitions), temperature {args.temperature:g}")
    results = {}
    for which in [*args.methods.split(","), "eigs"]:
        res = run_child(__file__, "--child", which, str(args.size), str(args.temperature))
        results[which] = res
        extra = f", {res['n_iter']} steps, log z spans {res['log_z_span']:.4g} nats" if "n_iter" in res else ""
        print(f"  {res['method']:>14}: {res['seconds']:8.3f} s  residual {res['residual']:.3g}  "
              f"average reward {res['average_reward']:.10f}  states without a finite value: {res['not_positive']:,}  "
              f"peak RSS {res['peak_rss_mib']:.0f} MiB{extra}")
    e = results["eigs"]
    for which in args.methods.split(","):
        s = results[which]
        print(f"  eigs / {which}: {e['seconds'] / s['seconds']:.2f}x time; |average reward difference| "
              f"{abs(e['average_reward'] - s['average_reward']):.3g}")


if __name__ == "__main__":
    main()
