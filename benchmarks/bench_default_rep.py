"""Piray & Daw's default representation (``lmdp.DefaultRepresentation``) under change.

- A 50 x 50 maze (walls with gaps, about 2,400 states; Piray & Daw's largest environment is
  2,500 states): a barrier of 10 cells blocked (transitions into them removed, the rows of
  their neighbours renormalised) by a Woodbury update of rank k, against a fresh dense inverse
  ``numpy.linalg.inv`` of the same changed matrix ``A' = diag(exp(-r_N/T)) - P'_NN`` (same run,
  medians of interleaved repeats). Also: the update followed by a new solution ``z = M' P_NT
  q_T``, and the update with ``M'`` materialized (the dense matrix itself). Equality: the largest
  entry of ``|M'_woodbury - inv(A')|`` relative to ``max |inv(A')|``, and the values against a
  fresh ``lmdp.solve``.
- The sparse route on a larger open grid (default 300 x 300, 90,000 states): a barrier of 1 and
  of 10 cells by Woodbury on a sparse LU (capacitance matrix) against a fresh
  ``scipy.sparse.linalg.splu`` of the changed matrix (with the representation's ordering, and
  with SciPy's default), each followed by the solve ``z = M' b``; the default update (which
  factorizes again when ``k`` solves would cost more) and the Woodbury update forced.

Peak memory: the largest Python-side allocation (``tracemalloc``, NumPy's arrays included,
SuperLU's factors not) of each operation, and the process's peak RSS.

Run: ``.venv/bin/python benchmarks/bench_default_rep.py [--size 50] [--sparse-size 300] [--rounds 7]``
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

sys.path.insert(0, os.path.dirname(__file__))
from _common import interleaved, peak_rss_mib  # noqa: E402

import lmdp  # noqa: E402
from lmdp.domains import GridWorld  # noqa: E402


def maze(size: int) -> GridWorld:
    """A ``size x size`` grid with a wall every 10 rows and columns, each with gaps, goal in a corner."""
    cells = np.full((size, size), ".")
    rng = np.random.default_rng(0)
    for k in range(10, size - 1, 10):
        cells[k, :] = "#"
        cells[:, k] = "#"
    for k in range(10, size - 1, 10):  # two gaps in every wall segment between crossings
        for lo in range(0, size, 10):
            hi = min(lo + 10, size)
            for g in rng.choice(np.arange(lo, hi), size=2, replace=False):
                if g % 10:
                    cells[k, g] = "."
                    cells[g, k] = "."
    cells[0, 0] = "$"
    return GridWorld(cells)


def barrier(grid: GridWorld, row: int, col: int, length: int) -> tuple[GridWorld, np.ndarray]:
    """The grid with the first ``length`` free cells from ``(row, col)`` rightwards blocked, and the state map."""
    blocked = [(row, c) for c in range(col, grid.shape[1]) if grid.cells[row, c] == "."][:length]
    assert len(blocked) == length, "the row has too few free cells for the barrier"
    new = grid.edit(block=blocked)
    return new, grid.state_map(new)


def system(model: lmdp.LMDP) -> sp.csr_matrix:
    return (sp.diags(np.exp(-model.rewards[model.N] / model.temperature)) - model.P_NN).tocsr()


def peak_mib(fn) -> float:
    tracemalloc.start()
    tracemalloc.reset_peak()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 2**20


def dense_part(size: int, rounds: int) -> bool:
    grid = maze(size)
    model = grid.to_lmdp()
    new_grid, states = barrier(grid, size // 2, size // 2 - 4, 10)
    new_model = new_grid.to_lmdp()
    t = time.perf_counter()
    dr = lmdp.DefaultRepresentation(model, method="dense")
    build = time.perf_counter() - t
    A_new = system(new_model).toarray()
    up = dr.update(new_model, states=states)
    print(f"dense: {size} x {size} maze, {model.n_states} states ({model.N.size} non-terminal), barrier of 10 cells: "
          f"{up.how} (k = {up.last_rank}); the first inverse took {build:.3f} s")
    fns = {
        "fresh inverse (numpy inv of A')": lambda: np.linalg.inv(A_new),
        "woodbury update": lambda: dr.update(new_model, states=states),
        "woodbury update + solve": lambda: dr.update(new_model, states=states).solve(),
        "woodbury update + materialized M'": lambda: dr.update(new_model, states=states).M,
    }
    med = interleaved(fns, rounds)
    base = med["fresh inverse (numpy inv of A')"]
    mem = {name: peak_mib(f) for name, f in fns.items()}
    for name, sec in med.items():
        print(f"  {name:38s} {sec * 1e3:10.3f} ms   {base / sec:8.1f}x   peak {mem[name]:7.1f} MiB")
    M_ref = np.linalg.inv(A_new)
    err = float(np.max(np.abs(up.M - M_ref)) / np.max(np.abs(M_ref)))
    V, V_ref = up.solve().V, lmdp.solve(new_model, method="direct").V
    ok = np.isfinite(V_ref)
    v_err = float(np.max(np.abs(V[ok] - V_ref[ok])))
    ratio = base / med["woodbury update"]
    ratio_solve = base / med["woodbury update + solve"]
    ratio_mat = base / med["woodbury update + materialized M'"]
    print(f"  max |M'_woodbury - inv(A')| / max |inv(A')| = {err:.2e};  max |V - V_solve| = {v_err:.2e}")
    met = ratio >= 50 and err <= 1e-10
    print(f"  target: woodbury >= 50x a fresh inverse, equal to 1e-10: update {ratio:.0f}x, update + solve "
          f"{ratio_solve:.0f}x, materialized {ratio_mat:.1f}x"
          f" -> {'met' if met else 'NOT met'}")
    return met


def sparse_part(size: int, rounds: int) -> None:
    grid = GridWorld.open(size, size, goal=(0, 0))
    model = grid.to_lmdp()
    t = time.perf_counter()
    dr = lmdp.DefaultRepresentation(model, method="sparse")
    build = time.perf_counter() - t
    forced = lmdp.DefaultRepresentation(model, method="sparse", max_rank=512)
    print(f"sparse: {size} x {size} open grid, {model.N.size} non-terminal states; the first LU took {build:.3f} s, "
          f"break-even rank {dr._break_even:.0f} (factorization time / one solve)")
    for length in (1, 10):
        new_grid, states = barrier(grid, size // 2, size // 2 - 5, length)
        new_model = new_grid.to_lmdp()
        A_new = system(new_model).tocsc()
        b = new_model.P_NT @ new_model.q_T
        up, up_forced = dr.update(new_model, states=states), forced.update(new_model, states=states)
        print(f"  a barrier of {length} cell{'s' if length > 1 else ''}: k = {up_forced.last_rank}; the default "
              f"update: {up.how}")
        fns = {
            "fresh splu (same ordering) + solve": lambda: spla.splu(A_new, permc_spec="MMD_AT_PLUS_A").solve(b),
            "fresh splu (scipy default) + solve": lambda: spla.splu(A_new).solve(b),
            "update (default) + solve": lambda: dr.update(new_model, states=states).solve(),
            "woodbury on the LU + solve": lambda: forced.update(new_model, states=states).solve(),
        }
        med = interleaved(fns, rounds)
        base = med["fresh splu (same ordering) + solve"]
        mem = {name: peak_mib(f) for name, f in fns.items()}
        for name, sec in med.items():
            print(f"    {name:36s} {sec * 1e3:10.3f} ms   {base / sec:8.2f}x   peak {mem[name]:7.1f} MiB")
        z_ref = spla.splu(A_new).solve(b)
        for label, rep in (("default", up), ("woodbury", up_forced)):
            z = rep.solve().z[new_model.N]
            print(f"    {label}: max |z - z_splu| / max z = {float(np.max(np.abs(z - z_ref)) / np.max(z_ref)):.2e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=50)
    ap.add_argument("--sparse-size", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    dense_part(args.size, args.rounds)
    sparse_part(args.sparse_size, args.rounds)
    print(f"peak RSS {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
