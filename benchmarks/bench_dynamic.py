"""Incremental re-solves (``lmdp.resolve``) against full solves on a changing 1000 x 1000 grid (issue 13).

The map: ``--size`` x ``--size`` cells (default 1000), 15% obstacles drawn with a fixed seed, no
holes, the goal near the top-left corner (20, 20), step reward -1, goal +10; in the far corner a
20 x 20 room behind a wall, entered by a corridor of 5 cells. The previous solution is a full
``lmdp.solve`` of it. For each change the changed map is built (``GridWorld`` + ``to_lmdp``, timed
apart: "build s") and solved twice, in alternation, ``--repeat`` times each (median of the
process CPU time, and of the wall-clock time):

- ``full``: ``lmdp.solve(changed)``, the baseline;
- ``resolve``: ``lmdp.resolve(previous, changed, states=old_to_new)``.

The changes: the six of issue 13 (an obstacle far from the goal, behind the room; one next to the
goal; the room's corridor closed, which cuts the room off: ``V = -inf`` there; a second door
into the room opened, a shortcut out of it; a goal added next to the start; the goal's reward
10 -> 12) and an obstacle in the middle of the map, whose shadow (the states behind it, seen
from the goal) is some 10% of the map.

Each call gets a fresh copy of the changed model (the validated arrays, none of the cached
systems), so neither reuses what the other computed. The table gives both medians, the speed-up,
the fraction of non-terminal states whose value moved (``|Delta log z| > 1e-9``, the old value
carried through the state map, new states and a changed ``-inf`` pattern included: the
change's own size, from the two full solves), the fraction ``resolve`` touched, the worst
relative error of its V against the full solve (``|V - V_full| / max(1, |V_full|)`` over the
finite values; the ``-inf`` pattern is checked to be identical), its method and the target of
issue 13 that applies: >= 20x faster where the change moves V on <= 1% of the states,
<= 1.1x a full solve's time elsewhere; an error <= 1e-8 always. Peak RSS at the end.

Run: ``.venv/bin/python benchmarks/bench_dynamic.py [--size 1000] [--repeat 7]``
(about 4 minutes at the default size on 2 cores, most of it full solves and map builds).

``--part rooms`` (also part of the default ``--part all``): ``LocalHierarchicalLMDP.update`` on
``GridWorld.rooms(--rooms, 9, rng=0)`` (default 30 x 30 rooms, 74,640 states, 1,740 doorways) when
one door closes (the doorway ``S`` cell in the middle of the list is blocked: its subtask goes).
The previous hierarchy is ``from_grid(grid).presolve()``; each of ``--repeat`` rounds times, in
alternation: ``fresh``, the full presolve of the changed map, ``from_grid(closed,
radius=h.radius)`` then ``presolve()`` (the radius kept, as the update keeps it); ``update``,
``h.update(closed)`` from the grid (the changed model made from the previous one's rows, with
``to_lmdp`` of a window around the changed cells only, its arrays written only when read: the
tasks are solved on the union of their regions, read from the previous system and the rows
built again); and ``update(model)``,
``h.update(model, states=state_map)`` given the changed model (the map build apart, as in the
grid part), each followed by ``subtask_values()``: the layer above composed for the map's goal.
Medians of the process CPU time and of the wall-clock time; the tasks solved again; apart,
the time of the one merge of the updated basis into a single CSR (``MergedLogBasis``: the
layer above and the runs read only their rows, the first read of the arrays, e.g. ``log_Z``,
writes them all); and the update against the fresh presolve: the same sites, the same basis
entries (structure, worst ``|Delta log z|``), the same values of the layer above, a run that
reaches the goal. Target of issue 13: >= 50x faster than the full presolve.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import peak_rss_mib  # noqa: E402

GOAL = (20, 20)
ROOM = 20  #: side of the room in the far corner
CORRIDOR = 5  #: length of its entrance corridor


def draw_map(size: int, seed: int = 0) -> np.ndarray:
    """15% obstacles, the goal at (20, 20), the start in the middle of the bottom row, a room
    with one corridor in the far corner (its cells listed by :func:`room_cells`)."""
    rng = np.random.default_rng(seed)
    cells = np.where(rng.random((size, size)) < 0.15, "#", ".")
    r0 = c0 = size - ROOM - 3  # the room's top-left free cell; walls one cell thick around it
    cells[r0 - 1:r0 + ROOM + 1, c0 - 1:c0 + ROOM + 1] = "#"
    cells[r0:r0 + ROOM, c0:c0 + ROOM] = "."
    cells[r0 + ROOM // 2, c0 - CORRIDOR:c0] = "."  # the corridor leaves the room to the left
    cells[r0 + ROOM // 2 - 1, c0 - CORRIDOR:c0 - 1] = "#"  # with walls along it
    cells[r0 + ROOM // 2 + 1, c0 - CORRIDOR:c0 - 1] = "#"
    cells[GOAL] = "$"
    cells[size - 1, size // 2] = "X"
    return cells


def room_corner(size: int) -> int:
    return size - ROOM - 3


def changes(cells: np.ndarray) -> list[tuple[str, dict, dict | None]]:
    """``(name, cell edits, reward edits)`` of the benchmark."""
    size = cells.shape[0]
    r0 = room_corner(size)

    def free_near(r, c):
        while cells[r, c] != ".":
            c += 1
        return r, c

    far = free_near(size - 2, size - 40)  # behind the room, as far from the goal as it gets
    corridor = (r0 + ROOM // 2, r0 - 2)  # a cell of the corridor
    door = (r0 - 1, r0 + ROOM // 2)  # a second door in the room's top wall, towards the goal
    start = (size - 1, size // 2)
    return [
        ("obstacle far from the goal", {far: "#"}, None),
        ("obstacle next to the goal", {(GOAL[0] + 1, GOAL[1]): "#"}, None),
        ("obstacle in the middle", {free_near(size // 2, size // 2): "#"}, None),
        ("corridor closed (room cut off)", {corridor: "#"}, None),
        ("shortcut opened (2nd door)", {door: "."}, None),
        ("goal added next to the start", {(start[0] - 1, start[1]): "$"}, None),
        ("goal reward 10 -> 12", {}, {GOAL: 12.0}),
    ]


def state_index(cells: np.ndarray) -> np.ndarray:
    """State of every cell in GridWorld's numbering (row-major over the non-obstacle cells), -1 on obstacles."""
    free = cells != "#"
    return np.where(free, np.cumsum(free).reshape(cells.shape) - 1, -1)


def fresh(model):
    """A copy of a validated LMDP without its cached systems (what a newly built model has)."""
    from lmdp.model import LMDP

    new = object.__new__(LMDP)
    for k in ("P", "n_states", "temperature", "rewards", "terminal", "N", "T", "transition_rewards"):
        new.__dict__[k] = model.__dict__[k]
    return new


def build(cells: np.ndarray, rewards: dict | None):
    import lmdp
    from lmdp.model import LMDP

    g = lmdp.GridWorld(cells)
    model = g.to_lmdp()
    if rewards:
        idx = state_index(cells)
        r = model.rewards.copy()
        for cell, value in rewards.items():
            r[idx[cell]] = value
        model = LMDP(model.P, r, model.terminal, temperature=model.temperature)
    return model


def rooms_part(n_rooms: int, repeat: int) -> None:
    """The local hierarchy brought up to date after one door closes (see the module docstring)."""
    import lmdp
    from lmdp.hierarchy import LocalHierarchicalLMDP

    tiny = lmdp.GridWorld.rooms(3, 4, rng=0)  # load every compiled kernel through the same paths
    LocalHierarchicalLMDP.from_grid(tiny).presolve().update(tiny.edit(block=[tiny.subtasks[0]])).subtask_values()
    g = lmdp.GridWorld.rooms(n_rooms, 9, rng=0)
    h = LocalHierarchicalLMDP.from_grid(g).presolve()
    door = g.subtasks[len(g.subtasks) // 2]
    closed = g.edit(block=[door])
    t = time.perf_counter()
    model = closed.to_lmdp()
    t_build = time.perf_counter() - t
    states = g.state_map(closed)
    print(f"\n# GridWorld.rooms({n_rooms}, 9, rng=0): {g.n_states:,} states, {len(g.subtasks):,} doorways S, radius "
          f"{h.radius}, {h.basis.n_tasks:,} local tasks, {h.basis_entries:,} entries; door {door} closed; previous "
          f"presolve {h.presolve_seconds:.2f} s; changed map's to_lmdp {t_build:.3f} s; median of {repeat}")
    cpu: dict[str, list] = {"fresh": [], "update": [], "update(model)": []}
    wall: dict[str, list] = {k: [] for k in cpu}
    out: dict = {}
    for _ in range(repeat):  # alternate, so that all three see the same machine load
        for name in cpu:
            t, w = time.process_time(), time.perf_counter()
            if name == "fresh":
                r = LocalHierarchicalLMDP.from_grid(closed, radius=h.radius).presolve()
            elif name == "update":
                r = h.update(closed)
            else:
                r = h.update(model, states=states)
            r.subtask_values()
            cpu[name].append(time.process_time() - t)
            wall[name].append(time.perf_counter() - w)
            out[name] = r
    fresh, up = out["fresh"], out["update"]
    # the updated basis is merged on demand (MergedLogBasis): the timed rounds read only the rows
    # of the layer above; the first read of its arrays (here log_Z) writes the whole CSR once
    merges = []
    for _ in range(repeat):
        E = h.update(closed).basis.log_Z_N
        t = time.process_time()
        E.indptr
        merges.append(time.process_time() - t)
    A, B = up.log_Z, fresh.log_Z
    same_structure = bool(A.shape == B.shape and np.array_equal(A.indptr, B.indptr)
                          and np.array_equal(A.indices, B.indices))
    err = float(np.max(np.abs(A.data - B.data), initial=0.0)) if same_structure else float("nan")
    V, W = up.subtask_values(), fresh.subtask_values()
    fin = np.isfinite(W)
    v_err = float(np.max(np.abs(V[fin] - W[fin]), initial=0.0)) if np.array_equal(np.isfinite(V), fin) else float("nan")
    same_sites = bool(np.array_equal(up.sites, fresh.sites)) and bool(np.array_equal(out["update(model)"].sites, up.sites))
    reached = up.run(rng=0).reached_goal
    med = {k: (float(np.median(cpu[k])), float(np.median(wall[k]))) for k in cpu}
    head = f"{'':<16}{'CPU s':>9}{'wall s':>9}{'speed-up (CPU)':>16}{'(wall)':>8}"
    print(head)
    print("-" * len(head))
    for k in cpu:
        c, w = med[k]
        print(f"{k:<16}{c:>9.4f}{w:>9.4f}{med['fresh'][0] / c:>15.1f}x{med['fresh'][1] / w:>7.1f}x")
    speed = med["fresh"][0] / med["update"][0]
    ok = same_sites and same_structure and err <= 1e-9 and v_err <= 1e-9 and reached
    print(f"tasks solved again {up.recomputed} of {up.basis.n_tasks:,} (the solves' own ceiling: "
          f"{up.basis.n_tasks / max(up.recomputed, 1):.0f}x); sites {len(up.sites):,} (the door's gone), same as fresh: "
          f"{same_sites}; basis entries same structure: {same_structure}, worst |d log z| {err:.1e}; layer above worst "
          f"|d V_S| {v_err:.1e}; run reaches the goal: {reached}")
    print(f"the updated basis merged into one CSR at the first read of its arrays (not in the times above): "
          f"{np.median(merges) * 1e3:.1f} ms CPU, median of {repeat}")
    print(f"target >= 50x (update from the grid against the fresh presolve, CPU): {speed:.1f}x "
          f"{'met' if speed >= 50 and ok else 'NOT met'}; peak RSS {peak_rss_mib():.0f} MiB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--part", choices=("grid", "rooms", "all"), default="all")
    ap.add_argument("--rooms", type=int, default=30, help="rooms per side of the rooms part (default 30)")
    a = ap.parse_args()
    if a.part in ("grid", "all"):
        grid_part(a.size, a.repeat)
    if a.part in ("rooms", "all"):
        rooms_part(a.rooms, a.repeat)


def grid_part(size: int, repeat: int) -> None:
    """The seven changes of a ``size`` x ``size`` grid (see the module docstring)."""
    from types import SimpleNamespace

    a = SimpleNamespace(size=size, repeat=repeat)
    import lmdp

    tiny = draw_map(40)  # load every compiled kernel once (numba's cache), through the same paths
    tiny_new = tiny.copy()
    tiny_new[21, 20] = "#"
    i0, i1 = state_index(tiny), state_index(tiny_new)
    tiny_states = np.full(int((i0 >= 0).sum()), -1, np.int64)
    tiny_states[i0[i0 >= 0]] = i1[i0 >= 0]
    lmdp.resolve(lmdp.solve(build(tiny, None)), build(tiny_new, None), states=tiny_states, max_fraction=1.0)
    cells = draw_map(a.size)
    t = time.perf_counter()
    base = build(cells, None)
    t_base = time.perf_counter() - t
    previous = lmdp.solve(fresh(base))
    idx0 = state_index(cells)
    N = base.N.size
    print(f"# {a.size} x {a.size} grid, 15% obstacles, {base.n_states:,} states; previous: {previous.method}, "
          f"{previous.n_iter} sweeps, {previous.seconds:.2f} s; map build {t_base:.2f} s; median of {a.repeat}")
    head = (f"{'change':<32}{'build s':>8}{'full s':>8}{'resolve s':>10}{'speed-up':>9}{'wall':>15}{'moved':>8}"
            f"{'touched':>9}{'rel err':>9}  {'method':<16}{'target':>7}{'met':>5}")
    print(head)
    print("-" * len(head))
    rows = []
    for name, edits, rewards in changes(cells):
        new_cells = cells.copy()
        for cell, ch in edits.items():
            new_cells[cell] = ch
        t = time.perf_counter()
        model = build(new_cells, rewards)
        t_build = time.perf_counter() - t
        idx1 = state_index(new_cells)
        states = np.full(base.n_states, -1, np.int64)
        states[idx0[idx0 >= 0]] = idx1[idx0 >= 0]  # every old state's cell, in the new numbering (-1: blocked)
        t_full, t_inc, w_full, w_inc = [], [], [], []
        for _ in range(a.repeat):  # alternate, so that both see the same machine load
            m = fresh(model)
            t, w = time.process_time(), time.perf_counter()
            full = lmdp.solve(m)
            t_full.append(time.process_time() - t)
            w_full.append(time.perf_counter() - w)
            m = fresh(model)
            t, w = time.process_time(), time.perf_counter()
            inc = lmdp.resolve(previous, m, states=states)
            t_inc.append(time.process_time() - t)
            w_inc.append(time.perf_counter() - w)
        tf, ti = float(np.median(t_full)), float(np.median(t_inc))
        wf, wi = float(np.median(w_full)), float(np.median(w_inc))
        fin = np.isfinite(full.V)
        same_inf = bool(np.array_equal(fin, np.isfinite(inc.V)))
        err = float(np.max(np.abs(inc.V[fin] - full.V[fin]) / np.maximum(1.0, np.abs(full.V[fin])), initial=0.0))
        old_u = np.full(model.n_states, np.nan)
        old_u[states[states >= 0]] = previous.log_z[states >= 0]
        new_u = full.log_z
        with np.errstate(invalid="ignore"):
            moved = ~((old_u == new_u) | (np.abs(new_u - old_u) <= 1e-9))
        moved_frac = float(moved[model.N].mean())
        touched = inc.touched / model.N.size
        local = moved_frac <= 0.01
        met = (tf / ti >= 20 if local else ti <= 1.1 * tf) and err <= 1e-8 and same_inf and inc.converged
        rows.append(met)
        print(f"{name:<32}{t_build:>8.2f}{tf:>8.3f}{ti:>10.4f}{tf / ti:>8.1f}x{wf:>7.3f}/{wi:<7.4f}{moved_frac:>8.2%}"
              f"{touched:>9.2%}"
              f"{err:>9.1e}  {inc.method:<16}{'>=20x' if local else '<=1.1x':>7}{'yes' if met else 'NO':>5}"
              + ("" if same_inf else "  (-inf pattern differs!)"))
    print(f"peak RSS {peak_rss_mib():.0f} MiB; {N:,} non-terminal states; targets met on {sum(rows)} of {len(rows)} changes")
    print("full s / resolve s: medians of the process CPU time (both single-threaded; the CPU time is what a shared "
          "machine's load leaves least disturbed); wall: the medians of the wall-clock time, full/resolve")


if __name__ == "__main__":
    main()
