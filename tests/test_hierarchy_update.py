"""LocalHierarchicalLMDP.update (issue 13): after a change of the map only the local tasks whose
neighbourhood the change reaches are solved again, and the result is the fresh presolve."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from lmdp import GridWorld, LMDP
from lmdp._changes import compare
from lmdp.hierarchy import (LocalHierarchicalLMDP, _cell_states, _grid_patch, _patched_grid_model, _s_states,
                            composed_layer)
from lmdp.model import LMDP as _LMDP


def assert_same_hierarchy(up: LocalHierarchicalLMDP, fresh: LocalHierarchicalLMDP) -> None:
    """The same sites, the same local basis (structure and values) and the same layer above."""
    assert np.array_equal(up.sites, fresh.sites)
    assert up.radius == fresh.radius
    assert up.base.n_states == fresh.base.n_states
    assert np.array_equal(up.aug.terminal, fresh.aug.terminal)
    assert (up.aug.P != fresh.aug.P).nnz == 0
    # first as the layer above and the runs read it (an updated basis not merged yet), then its arrays
    V, W = up.subtask_values(), fresh.subtask_values()
    assert np.array_equal(V, W)
    E, F = up.basis.log_Z_N, fresh.basis.log_Z_N
    assert E.nnz == F.nnz and np.array_equal(E.column_counts(), np.bincount(F.indices, minlength=F.shape[1]))
    rows = np.arange(F.shape[0])
    for x, y in zip(E.row_entries(rows), F.row_entries(rows)):
        assert np.array_equal(x, y)
    A, B = up.log_Z, fresh.log_Z
    assert A.shape == B.shape
    assert np.array_equal(A.indptr, B.indptr) and np.array_equal(A.indices, B.indices)
    assert np.array_equal(A.data, B.data)  # the same solves: the same numbers, to the last bit
    assert up.basis.converged
    assert np.array_equal(up.subtask_values(), V)


def fresh_of(grid: GridWorld, h: LocalHierarchicalLMDP, **kw) -> LocalHierarchicalLMDP:
    return LocalHierarchicalLMDP.from_grid(grid, radius=h.radius, **kw).presolve()


@pytest.fixture(scope="module")
def rooms():
    g = GridWorld.rooms(6, 4, rng=1)  # radius 12, 61 tasks
    return g, LocalHierarchicalLMDP.from_grid(g).presolve()


def test_a_closed_door_removes_its_subtask_and_resolves_few_tasks(rooms):
    g, h = rooms
    door = (14, 16)
    closed = g.edit(block=[door])
    up = h.update(closed)
    assert up.sites.size == h.sites.size - 1 and g.state_of(*door) in h.sites
    assert up.basis.n_tasks == h.basis.n_tasks - 1  # the door's column dropped
    assert 0 < up.recomputed < up.basis.n_tasks // 2  # a local change: a few neighbourhoods
    assert up.grid is closed and up.is_presolved
    assert_same_hierarchy(up, fresh_of(closed, h))
    assert up.run(rng=0).reached_goal


def test_an_opened_door_adds_a_subtask(rooms):
    g, h = rooms
    opened = g.edit(subtask=[(4, 1)])  # a wall cell between two rooms becomes a doorway S
    up = h.update(opened)
    assert up.sites.size == h.sites.size + 1
    assert up.basis.n_tasks == h.basis.n_tasks + 1
    assert up.recomputed < up.basis.n_tasks // 2
    assert_same_hierarchy(up, fresh_of(opened, h))
    assert up.run(rng=0).reached_goal


def test_a_gap_without_a_subtask_keeps_the_sites(rooms):
    g, h = rooms
    gap = g.edit(free=[(4, 1)])
    up = h.update(gap)
    assert up.sites.size == h.sites.size
    assert_same_hierarchy(up, fresh_of(gap, h))


def test_an_obstacle_inside_a_room(rooms):
    g, h = rooms
    new = g.edit(block=[(6, 6)])
    up = h.update(new)
    assert np.array_equal(up.sites, fresh_of(new, h).sites)
    assert 0 < up.recomputed < up.basis.n_tasks // 2
    assert_same_hierarchy(up, fresh_of(new, h))
    assert up.run(rng=0).reached_goal


def test_a_moved_goal(rooms):
    g, h = rooms
    goal = g.cell_of(int(g.to_lmdp().T[0]))
    moved = g.edit(free=[goal], goal=[(27, 20)])
    up = h.update(moved)
    assert up.basis.n_tasks == h.basis.n_tasks  # one goal's column dropped, one added
    assert_same_hierarchy(up, fresh_of(moved, h))
    run = up.run(rng=0)
    assert run.reached_goal and moved.cell_of(int(run.trajectory[-1])) == (27, 20)


def test_no_change_solves_nothing_and_the_original_is_unchanged(rooms):
    g, h = rooms
    basis, sites = h.basis, h.sites.copy()
    same = h.update(g)
    assert same.recomputed == 0 and h.recomputed is None
    assert_same_hierarchy(same, h)
    h.update(g.edit(block=[(14, 16)]))
    assert h.basis is basis and np.array_equal(h.sites, sites) and h.grid is g


def test_an_update_of_an_update_is_the_fresh_presolve(rooms):
    g, h = rooms
    g1 = g.edit(block=[(14, 16)])
    g2 = g1.edit(subtask=[(9, 7)], block=[(1, 1)])
    up = h.update(g1).update(g2)
    assert_same_hierarchy(up, fresh_of(g2, h))


def test_update_from_a_model_maps_the_sites_through_states(rooms):
    g, h = rooms
    new = g.edit(block=[(14, 16), (2, 2)])
    states = g.state_map(new)
    up = h.update(new.to_lmdp(), states=states)
    assert up.grid is None
    kept = states[h.sites]
    assert np.array_equal(up.sites, kept[kept >= 0])
    assert_same_hierarchy(up, fresh_of(new, h))
    assert up.run(start=int(states[g.start]), rng=0).reached_goal
    # explicit subtasks: states of the changed model
    chosen = up.sites[::2]
    up2 = h.update(new.to_lmdp(), states=states, subtasks=chosen)
    assert np.array_equal(up2.sites, chosen)
    assert_same_hierarchy(up2, LocalHierarchicalLMDP(new.to_lmdp(), chosen, radius=h.radius).presolve())


def test_placed_sites_follow_the_state_map():
    g = GridWorld.from_text("X.......\n.##.....\n........\n.....#..\n.......$")
    h = LocalHierarchicalLMDP.from_grid(g).presolve()  # no S: placed sites
    assert not g.subtasks
    new = g.edit(block=[(2, 2)])
    up = h.update(new)
    to = g.state_map(new)[h.sites]
    assert np.array_equal(up.sites, to[to >= 0])
    cells = [new.cell_of(int(s)) for s in up.sites]
    assert_same_hierarchy(up, fresh_of(new, h, subtasks=cells))
    assert up.run(rng=0).reached_goal


def test_explicit_subtask_cells_on_a_grid(rooms):
    g, h = rooms
    new = g.edit(block=[(14, 16)])
    cells = g.subtasks[:3]
    up = h.update(new, subtasks=cells)
    assert np.array_equal(up.sites, [new.state_of(*c) for c in cells])
    assert_same_hierarchy(up, fresh_of(new, h, subtasks=cells))


def test_reordered_subtasks_build_the_augmented_model(rooms):
    """Subtasks in another order: the augmented states' map is not monotone, so the changed
    augmented model is built (the base still made from the old rows) and compared row by row."""
    from lmdp.hierarchy import _PatchedLMDP

    g, h = rooms
    new = g.edit(block=[(14, 16)])
    cells = g.subtasks[::-1][:5]
    up = h.update(new, subtasks=cells)
    assert type(up.aug) is _LMDP and isinstance(up.base, _PatchedLMDP)
    assert_same_hierarchy(up, fresh_of(new, h, subtasks=cells))
    same = h.update(new)  # the default sites keep their order: both models made from the old rows
    assert isinstance(same.aug, _PatchedLMDP) and isinstance(same.base, _PatchedLMDP)


def test_a_goal_on_a_site_drops_the_site():
    g = GridWorld.from_text("X.......\n........\n........\n.......$")
    h = LocalHierarchicalLMDP.from_grid(g).presolve()
    cell = g.cell_of(int(h.sites[0]))
    new = g.edit(goal=[cell])
    up = h.update(new)
    assert up.sites.size == h.sites.size - 1 and new.state_of(*cell) not in up.sites
    assert_same_hierarchy(up, fresh_of(new, h, subtasks=[new.cell_of(int(s)) for s in up.sites]))


def test_update_errors(rooms):
    g, h = rooms
    with pytest.raises(ValueError, match="not presolved"):
        LocalHierarchicalLMDP.from_grid(g).update(g)
    with pytest.raises(TypeError, match="GridWorld or an LMDP"):
        h.update("map")
    with pytest.raises(ValueError, match="states"):
        h.update(g.edit(block=[(14, 16)]).to_lmdp())  # another state count and no states=
    with pytest.raises(ValueError):
        h.update(g, subtasks=[(0, 4)])  # a wall


def _rooms_edit(data, g: GridWorld):
    """A random edit of a rooms map: a door closed, a door opened, an obstacle, a gap, a goal moved."""
    cells = np.asarray(g.cells)
    h, w = cells.shape
    start = g.cell_of(g.start)
    free = [(r, c) for r in range(h) for c in range(w) if cells[r, c] == "." and (r, c) != start]
    walls = [(r, c) for r in range(1, h - 1) for c in range(1, w - 1) if cells[r, c] == "#"
             and ((cells[r - 1, c] != "#" and cells[r + 1, c] != "#") or (cells[r, c - 1] != "#" and cells[r, c + 1] != "#"))]
    goals = [(r, c) for r in range(h) for c in range(w) if cells[r, c] == "$"]
    kinds = ["close", "obstacle", "goal"] + (["open", "gap"] if walls else [])
    kind = data.draw(st.sampled_from(kinds))
    if kind == "close" and len(g.subtasks) > 1:
        return g.edit(block=[data.draw(st.sampled_from(g.subtasks))])
    if kind == "open":
        return g.edit(subtask=[data.draw(st.sampled_from(walls))])
    if kind == "gap":
        return g.edit(free=[data.draw(st.sampled_from(walls))])
    if kind == "goal":
        return g.edit(free=goals, goal=[data.draw(st.sampled_from(free))])
    k = data.draw(st.integers(1, 3))
    return g.edit(block=data.draw(st.lists(st.sampled_from(free), min_size=k, max_size=k, unique=True)))


@given(n=st.integers(2, 3), size=st.integers(3, 5), seed=st.integers(0, 2**16), steps=st.integers(1, 2),
       data=st.data())
@settings(max_examples=30, deadline=None)
def test_random_edits_of_random_rooms_maps(n, size, seed, steps, data):
    g = GridWorld.rooms(n, size, rng=seed)
    h = LocalHierarchicalLMDP.from_grid(g).presolve()
    up, cur = h, g
    for _ in range(steps):
        cur = _rooms_edit(data, cur)
        up = up.update(cur)
    assert_same_hierarchy(up, fresh_of(cur, h))
    assert up.recomputed <= up.basis.n_tasks


def test_a_local_change_on_a_larger_map_resolves_a_small_fraction():
    g = GridWorld.rooms(8, 5, rng=0)
    h = LocalHierarchicalLMDP.from_grid(g).presolve()
    door = g.subtasks[len(g.subtasks) // 2]
    up = h.update(g.edit(block=[door]))
    assert up.recomputed <= 0.25 * up.basis.n_tasks
    assert_same_hierarchy(up, fresh_of(g.edit(block=[door]), h))


def test_lmdp_import_for_type_check():
    assert isinstance(GridWorld.rooms(2, 3, rng=0).to_lmdp(), LMDP)
    assert composed_layer is not None


# ---------------------------------------------------------------------------- the changed model from the old rows
def assert_same_model(m: LMDP, f: LMDP) -> None:
    """The same model to the last bit: P's arrays (and their types), rewards, terminal flags."""
    for name in ("indptr", "indices", "data"):
        a, b = getattr(m.P, name), getattr(f.P, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert m.P.shape == f.P.shape
    assert np.array_equal(m.rewards, f.rewards) and np.array_equal(m.terminal, f.terminal)
    assert np.array_equal(m.N, f.N) and np.array_equal(m.T, f.T) and m.temperature == f.temperature


def assert_same_log_system(m: LMDP) -> None:
    """``m``'s log system (carried over by update) is the one a checked model of its arrays computes."""
    f = _LMDP(m.P, m.rewards, m.terminal, temperature=m.temperature)
    a, b = m.log_system, f.log_system
    for name in ("indptr", "indices", "logdata", "logb"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    for x, y in zip(m.terminal_edges, f.terminal_edges):
        assert x.dtype == y.dtype and np.array_equal(x, y)
    assert np.array_equal(m.log_Lambda_data, f.log_Lambda_data)


def _any_edit(data, g: GridWorld) -> GridWorld:
    """A random edit of any kind, anywhere (the border included), of one to three cells near each other."""
    h, w = g.shape
    r, c = data.draw(st.tuples(st.integers(0, h - 1), st.integers(0, w - 1)))
    near = st.tuples(st.integers(max(r - 2, 0), min(r + 2, h - 1)), st.integers(max(c - 2, 0), min(c + 2, w - 1)))
    cells = data.draw(st.lists(near, min_size=1, max_size=3, unique=True))
    kinds = data.draw(st.lists(st.sampled_from(["block", "free", "goal", "hole", "subtask"]), min_size=len(cells),
                               max_size=len(cells)))
    edit: dict = {}
    for cell, kind in zip(cells, kinds):
        edit.setdefault(kind, []).append(cell)
    start = g.cell_of(g.start) if g.start is not None else None
    edit = {k: [c for c in v if c != start] for k, v in edit.items()}  # the start cell stays as it is
    try:
        return g.edit(**edit)
    except ValueError:  # an edit the map refuses
        assume(False)


@given(n=st.integers(2, 3), size=st.integers(3, 5), seed=st.integers(0, 2**16), data=st.data(),
       stay=st.sampled_from([1.0, 0.5, 0.0, 1 / 3]), step=st.sampled_from([-1.0, -0.3]))
@settings(max_examples=40, deadline=None)
def test_the_changed_model_from_the_old_rows_is_to_lmdp(n, size, seed, data, stay, step):
    g = GridWorld.rooms(n, size, rng=seed)
    g = GridWorld(g.cells, stay_weight=stay, step_reward=step)
    new = _any_edit(data, g)
    try:
        fresh = new.to_lmdp()
    except ValueError:
        return
    out = _patched_grid_model(g, g.to_lmdp(), new, g.state_map(new))
    assert out is not None
    model, rows = out
    assert_same_model(model, fresh)
    # what the constructor's checks read, from the patch's one pass: as computed from the fresh model
    p = _grid_patch(g, g.to_lmdp(), new, g.state_map(new))
    r, term = fresh.rewards, fresh.terminal
    assert p.r_abs == float(np.max(np.abs(r), where=np.isfinite(r), initial=0.0))
    assert p.r_max_N == float(np.max(r, where=~term, initial=-np.inf))
    assert p.longest == int(np.max(np.diff(fresh.P.indptr), initial=1))
    assert p.indptr.dtype == fresh.P.indptr.dtype
    # every state whose row differs was built again
    states = g.state_map(new)
    ch = compare(g.to_lmdp(), fresh, states)
    assert np.all(np.isin(np.flatnonzero(ch.changed_new), rows))


def test_the_changed_model_where_the_old_rows_do_not_apply():
    g = GridWorld.rooms(3, 4, rng=0)
    base = g.to_lmdp()
    other = GridWorld(g.cells, step_reward=-2.0)
    assert _patched_grid_model(g, base, other, g.state_map(other)) is None  # other parameters
    big = GridWorld.rooms(12, 9, rng=0)
    h, w = big.shape
    spread = big.edit(block=[(1, 1), (h - 2, w - 2)])  # changed cells over the whole map
    assert _patched_grid_model(big, big.to_lmdp(), spread, big.state_map(spread)) is None
    # a step reward of 0: the model is checked (here valid: every region reaches the goal)
    z = GridWorld(g.cells, step_reward=0.0)
    zn = z.edit(block=[z.subtasks[0]])
    model, _ = _patched_grid_model(z, z.to_lmdp(), zn, z.state_map(zn))
    assert_same_model(model, zn.to_lmdp())
    assert "reaches_terminal" in model.__dict__  # the constructor's checks ran


def test_a_zero_step_reward_and_a_closed_region_is_the_error_of_to_lmdp():
    g = GridWorld.from_text("X....\n..#..\n..#.$", step_reward=0.0)
    h = LocalHierarchicalLMDP.from_grid(g, radius=8).presolve()
    closed = g.edit(block=[(0, 2)])  # the left side cut off from the goal: a closed class of reward 0
    with pytest.raises(ValueError) as fresh:
        closed.to_lmdp()
    with pytest.raises(ValueError) as up:
        h.update(closed)
    assert type(up.value) is type(fresh.value) and "singular" in str(up.value)


def test_the_grid_update_does_not_build_the_changed_model(rooms, monkeypatch):
    g, h = rooms
    closed = g.edit(block=[(14, 16)])
    built = []
    real = GridWorld.to_lmdp

    def spy(self):
        built.append(self.shape)
        return real(self)

    monkeypatch.setattr(GridWorld, "to_lmdp", spy)
    up = h.update(closed)
    monkeypatch.undo()
    assert all(shape != g.shape for shape in built)  # only windows of the map were built
    # neither model is written by the update (their P and the log system come at the first read)
    assert not {"P", "log_system"} & set(up.aug.__dict__) and "P" not in up.base.__dict__
    assert_same_model(up.base, closed.to_lmdp())
    assert_same_log_system(up.aug)  # carried over from the old model's, at the first read
    assert "_patch" not in up.aug.__dict__ and "_patch" not in up.base.__dict__  # the old models let go
    assert_same_hierarchy(up, fresh_of(closed, h))


@given(n=st.integers(2, 3), size=st.integers(3, 5), seed=st.integers(0, 2**16), steps=st.integers(1, 3),
       data=st.data())
@settings(max_examples=30, deadline=None)
def test_random_edits_anywhere_are_the_fresh_presolve_to_the_last_bit(n, size, seed, steps, data):
    g = GridWorld.rooms(n, size, rng=seed)
    h = LocalHierarchicalLMDP.from_grid(g).presolve()
    up, cur = h, g
    for _ in range(steps):
        nxt = _any_edit(data, cur)
        try:
            nxt.to_lmdp()
            fresh = fresh_of(nxt, h)
        except ValueError:  # e.g. no goal left, or no subtask: nothing to compare with
            continue
        up, cur = up.update(nxt), nxt
        assert_same_model(up.base, cur.to_lmdp())
        assert_same_log_system(up.aug)
        assert_same_hierarchy(up, fresh)


def test_compare_on_given_rows_is_the_full_compare(rooms):
    g, _ = rooms
    new = g.edit(block=[(14, 16), (6, 6)], free=[(4, 1)])
    a, b = g.to_lmdp(), new.to_lmdp()
    states = g.state_map(new)
    full = compare(a, b, states)
    near = np.flatnonzero(full.changed_new)
    some = compare(a, b, states, rows=np.union1d(near, [0, 5]))
    assert np.array_equal(some.changed_new, full.changed_new) and np.array_equal(some.changed_old, full.changed_old)
    none = compare(a, b, states, rows=np.zeros(0, np.int64))  # only the new states (none here) are changed
    assert np.array_equal(none.changed_new, full.old_of_new < 0)


def test_the_states_of_the_s_cells_at_once():
    for seed in range(3):
        g = GridWorld.rooms(4, 3 + seed, rng=seed)
        assert np.array_equal(_s_states(g), _cell_states(g, g.subtasks))
    assert _s_states(GridWorld.from_text("X..$")).size == 0


# ---------------------------------------------------------------------------- the merge of the basis deferred
def test_the_layer_above_and_a_run_read_the_updated_basis_without_merging_it(rooms):
    from lmdp._presolve._update import MergedLogBasis

    g, h = rooms
    closed = g.edit(block=[(14, 16)])
    up, fresh = h.update(closed), fresh_of(closed, h)
    E = up.basis.log_Z_N
    assert isinstance(E, MergedLogBasis) and not E.merged
    assert up.basis_entries == fresh.basis_entries == up.basis.entries
    assert np.array_equal(up.subtask_values(), fresh.subtask_values())  # to the last bit, before any merge
    a, b = up.run(rng=3), fresh.run(rng=3)
    assert np.array_equal(a.trajectory, b.trajectory) and a.reached_goal
    assert not E.merged  # the layer above and the walk read only their rows
    assert_same_hierarchy(up, fresh)  # log_Z: the arrays, merged once
    assert E.merged


def test_an_unmerged_basis_pickles_as_its_entries(rooms):
    import pickle

    from lmdp.basis import SparseLogBasis

    g, h = rooms
    up = h.update(g.edit(block=[(14, 16)]))
    E = up.basis.log_Z_N
    F = pickle.loads(pickle.dumps(E))
    assert type(F) is SparseLogBasis
    assert np.array_equal(F.indptr, E.indptr) and np.array_equal(F.indices, E.indices)
    assert np.array_equal(F.data, E.data)


def test_the_layer_above_is_the_positive_system_of_the_sites_rows(rooms):
    """``_top``'s CSR of ``Z(sites, S)``, built from the rows as they come, against the same system
    assembled independently (dense, by the tasks' states) and solved by the same solver."""
    import scipy.sparse as sp

    from lmdp._positive import solve_positive_system

    g, h = rooms
    for hh in (h, h.update(g.edit(block=[(14, 16)], subtask=[(9, 7)]))):
        aug, n0, K = hh.aug, hh.base.n_states, hh.sites.size
        posN = np.full(aug.n_states, -1)
        posN[aug.N] = np.arange(aug.N.size)
        tpos = np.full(aug.n_states, -1)
        tpos[aug.T] = np.arange(aug.T.size)
        L = hh.basis.toarray()[posN[hh.sites]]  # dense rows of the sites, every task
        A = L[:, tpos[n0 + np.arange(K)]]
        r_T = hh.base.rewards[hh.base.T]
        with np.errstate(divide="ignore"):
            logb = np.logaddexp.reduce(L[:, tpos[hh.base.T]] + r_T / hh.base.temperature, axis=1)
        M = sp.csr_matrix(np.isfinite(A).astype(float))  # the structure (a stored log z may be 0), then the logs
        C = sp.csr_matrix((A[np.isfinite(A)], M.indices, M.indptr), shape=A.shape)
        want = solve_positive_system(C.indptr.astype(np.int64), C.indices.astype(np.int64), C.data, logb,
                                     tol=1e-12).log_x
        assert np.array_equal(hh.subtask_values() / aug.temperature, want)


# ---------------------------------------------------------------------------- the changed system read through the patch
def _spied_update(h: LocalHierarchicalLMDP, new: GridWorld, monkeypatch):
    """``h.update(new)`` and the PatchedSystem it made (None if it made none)."""
    from lmdp._presolve import _local

    made = []
    real = _local.PatchedSystem.__init__

    def spy(self, *args, **kwargs):
        real(self, *args, **kwargs)
        made.append(self)

    monkeypatch.setattr(_local.PatchedSystem, "__init__", spy)
    up = h.update(new)
    monkeypatch.undo()
    return up, (made[0] if made else None)


@given(n=st.integers(2, 3), size=st.integers(3, 5), seed=st.integers(0, 2**16), data=st.data(),
       hops=st.integers(-1, 14))
@settings(max_examples=40, deadline=None)
def test_the_patched_system_is_the_changed_system(n, size, seed, data, hops):
    """PatchedSystem (the changed augmented system read from the old one and the rows built again)
    against the log system of the changed model built whole: its rows, the tasks' sources, the
    terminals reached from some states, and tasks solved on their regions (radius_columns on the
    whole system), all to the last bit."""
    import pytest as _pytest

    from lmdp import _kernels
    from lmdp._presolve._common import select, task_sources
    from lmdp._presolve._local import _compact
    from lmdp._presolve.truncated import radius_columns

    g = GridWorld.rooms(n, size, rng=seed)
    h = LocalHierarchicalLMDP.from_grid(g).presolve()
    new = _any_edit(data, g)
    try:
        new.to_lmdp()
        fresh_of(new, h)
    except ValueError:
        return
    with _pytest.MonkeyPatch.context() as mp:
        up, ps = _spied_update(h, new, mp)
    assert ps is not None  # a grid edit: the changed models made from the old rows
    A = up.aug
    F = _LMDP(A.P, A.rewards, A.terminal, temperature=A.temperature)  # built whole, checked
    s = F.log_system
    nN = F.N.size
    # every row, in order (the union of all states)
    ball = np.arange(nN, dtype=np.int64)
    ptr, ind, logd, ok = _compact(ball, ball.copy(), ps.o_ptr, ps.o_ind, ps.o_log, ps.nN_of_oN, ps.oN_of_nN, ps.rd_at,
                                  ps.r_ptr, ps.r_ind, ps.r_log)
    assert ok and np.array_equal(ptr, s.indptr) and np.array_equal(ind, s.indices) and np.array_equal(logd, s.logdata)
    # the sources of every task, and of some in another order
    want = task_sources(F)
    got = ps.sources(np.arange(F.T.size))
    for x, y in zip(got, want):
        assert np.array_equal(x, y)
    tasks = np.asarray(data.draw(st.lists(st.integers(0, F.T.size - 1), min_size=1, max_size=5, unique=True)))
    for x, y in zip(ps.sources(tasks), select(*want, tasks)):
        assert np.array_equal(x, y)
    # the terminals reached within hops of some states
    start = np.asarray(data.draw(st.lists(st.integers(0, nN - 1), min_size=1, max_size=4, unique=True)), np.int64)
    mask = np.zeros(nN, np.bool_)
    mask[start] = True
    _, dist = _kernels.reverse_bfs_t(s.indptr, s.indices, mask, np.ones(nN, np.bool_), hops)
    e = F.terminal_edges
    hit = np.zeros(F.T.size, bool)
    hit[e.cols[(e.logc > -np.inf) & (dist[e.rows] >= 0)]] = True
    assert np.array_equal(ps.reached_terminals(start, hops), hit)
    # tasks solved on their regions: the union's system, the same numbers as the whole system's
    r = max(hops, 1)
    L, sw, un = ps.solve(tasks, r, tol=1e-11, workers=1)
    M, sw2, un2 = radius_columns(s, *select(*want, tasks), r, tol=1e-11, workers=2)
    assert (sw, un) == (sw2, un2)
    for x, y in zip((L.indptr, L.indices, L.data), (M.indptr, M.indices, M.data)):
        assert np.array_equal(x, y)
    assert np.array_equal(L.column_counts(), M.column_counts())


def test_an_updated_hierarchy_pickles_and_runs_as_the_fresh_one(rooms):
    import pickle

    from lmdp.hierarchy import _PatchedLMDP

    g, h = rooms
    closed = g.edit(block=[(14, 16)])
    up = h.update(closed)
    assert isinstance(up.aug, _PatchedLMDP) and "P" not in up.aug.__dict__
    back = pickle.loads(pickle.dumps(up))
    assert type(back.aug) is _LMDP and type(back.base) is _LMDP  # the models written, as plain LMDPs
    fresh = fresh_of(closed, h)
    assert_same_model(back.base, fresh.base)
    a, b = back.run(rng=5), fresh.run(rng=5)
    assert np.array_equal(a.trajectory, b.trajectory) and a.reached_goal
    assert_same_hierarchy(back, fresh)


def test_an_updated_hierarchy_lets_the_old_models_go_once_its_own_are_written():
    """A patched model holds the old one only until its own P is written (the augmented layer,
    which carries its log system over, then only the old row pointer and log Lambda), and two
    threads reading P at once get the one written matrix."""
    import gc
    import threading
    import weakref

    g = GridWorld.rooms(6, 4, rng=1)  # its own (the module's fixture keeps its hierarchy)
    h = LocalHierarchicalLMDP.from_grid(g).presolve()
    up = h.update(g.edit(block=[(14, 16)]))
    old_aug, old_base = weakref.ref(up.aug.__dict__["_patch"][0]), weakref.ref(up.base.__dict__["_patch"][0])
    assert old_aug() is h.aug and old_base() is h.base
    seen = []
    threads = [threading.Thread(target=lambda: seen.append(up.aug.P)) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(seen) == 4 and all(P is seen[0] for P in seen)
    up.base.P  # noqa: B018 - written
    fresh = fresh_of(g.edit(block=[(14, 16)]), h)
    del h
    gc.collect()
    assert old_base() is None and old_aug() is None
    assert_same_model(up.aug, fresh.aug)
    a, b = up.aug.log_system, fresh.aug.log_system  # carried over from what was kept
    for name in ("indptr", "indices", "logdata", "logb"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


# ---------------------------------------------------------------------------- the update's compiled passes
@given(n_old=st.integers(1, 40), seed=st.integers(0, 2**16), p_keep=st.floats(0.0, 1.0))
@settings(max_examples=60, deadline=None)
def test_the_update_passes_are_their_numpy_forms(n_old, seed, p_keep):
    from lmdp._changes import _change_masks
    from lmdp._presolve._local import _spread_ptr
    from lmdp._presolve._update import _positions_in_N, _unmapped

    rng = np.random.default_rng(seed)
    # a monotone map of the old states onto new ones, some removed, some new states inserted
    keep = rng.random(n_old) < p_keep
    gaps = rng.integers(0, 3, n_old)
    new_of_old = np.where(keep, np.cumsum(gaps + keep) - 1, -1).astype(np.int64)
    n_new = int(max(new_of_old.max(initial=-1) + 1 + rng.integers(0, 3), 1))
    old_of_new = np.full(n_new, -1, np.int64)
    old_of_new[new_of_old[keep]] = np.flatnonzero(keep)
    changed = rng.random(n_new) < 0.3
    terminal = rng.random(n_new) < 0.3
    # _change_masks: new states without an old one changed, old ones removed or mapped onto a changed one
    c_new = changed.copy()
    c_old = _change_masks(new_of_old, old_of_new, c_new)
    assert np.array_equal(c_new, changed | (old_of_new < 0))
    expect_old = ~keep
    expect_old[keep] = c_new[new_of_old[keep]]
    assert np.array_equal(c_old, expect_old)
    # _positions_in_N: searchsorted(N, flatnonzero(mask & ~terminal))
    N = np.flatnonzero(~terminal)
    assert np.array_equal(_positions_in_N(changed, terminal), np.searchsorted(N, np.flatnonzero(changed & ~terminal)))
    # _unmapped: the old rows no new row comes from
    gone = np.ones(n_old, bool)
    gone[old_of_new[old_of_new >= 0]] = False
    assert np.array_equal(_unmapped(old_of_new, n_old), np.flatnonzero(gone))
    # _spread_ptr: the rows ``ball`` of a small CSR spread over all rows, the others empty
    ball = np.flatnonzero(changed)
    ptr = np.concatenate([[0], np.cumsum(rng.integers(0, 4, ball.size))]).astype(np.int64)
    full = np.zeros(n_new + 1, np.int64)
    full[ball + 1] = np.diff(ptr)
    assert np.array_equal(_spread_ptr(ball, ptr, n_new), np.cumsum(full))
