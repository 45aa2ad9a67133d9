"""LocalHierarchicalLMDP.update (issue 13): after a change of the map only the local tasks whose
neighbourhood the change reaches are solved again, and the result is the fresh presolve."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lmdp import GridWorld, LMDP
from lmdp.hierarchy import LocalHierarchicalLMDP, composed_layer


def assert_same_hierarchy(up: LocalHierarchicalLMDP, fresh: LocalHierarchicalLMDP) -> None:
    """The same sites, the same local basis (structure and values) and the same layer above."""
    assert np.array_equal(up.sites, fresh.sites)
    assert up.radius == fresh.radius
    assert up.base.n_states == fresh.base.n_states
    assert np.array_equal(up.aug.terminal, fresh.aug.terminal)
    assert (up.aug.P != fresh.aug.P).nnz == 0
    A, B = up.log_Z, fresh.log_Z
    assert A.shape == B.shape
    assert np.array_equal(A.indptr, B.indptr) and np.array_equal(A.indices, B.indices)
    np.testing.assert_allclose(A.data, B.data, rtol=0, atol=1e-9)
    assert up.basis.converged
    V, W = up.subtask_values(), fresh.subtask_values()
    assert np.array_equal(np.isfinite(V), np.isfinite(W))
    np.testing.assert_allclose(V[np.isfinite(V)], W[np.isfinite(W)], rtol=1e-9, atol=1e-9)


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
