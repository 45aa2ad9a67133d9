"""``GridWorld.to_lmdp``'s compiled, trusted build (issue 14) against the checked public one.

The grid's CSR arrays come from one compiled pass (:func:`lmdp._kernels.grid_passive`) and
the model from :meth:`lmdp.LMDP._trusted`, which skips the O(nnz) checks the grid makes
unnecessary. Here both are compared, array for array and bit for bit, with the numpy build
the library used before (written out below) passed through the public constructor, and the
errors of a bad grid are the constructor's.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import lmdp
from lmdp import LMDP
from lmdp.domains import GridWorld
from lmdp.domains.maps import GOAL, HOLE, OBSTACLE


def numpy_build(grid: GridWorld) -> LMDP:
    """The grid's LMDP as built before the compiled pass: (h, w, 5) neighbours and weights, then
    the checked public constructor."""
    codes = grid.cells.view("<u4")
    terminal = (codes == ord(HOLE)) | (codes == ord(GOAL))
    free = (codes != ord(OBSTACLE)) & ~terminal
    nb = grid._neighbours()  # (h, w, 5) state of each cell's neighbours: up, left, self, right, down
    weight = ((nb >= 0) & free[:, :, None]).astype(np.float64)
    n_moves = weight.sum(axis=2) - free
    weight[:, :, 2] = np.where(terminal | (n_moves == 0), 1.0, grid.stay_weight)
    cells = np.flatnonzero(codes.ravel() != ord(OBSTACLE))
    W = weight.reshape(-1, 5)[cells]
    cols = nb.reshape(-1, 5)[cells]
    keep = W > 0
    indptr = np.zeros(cells.size + 1, dtype=np.int64)
    np.cumsum(keep.sum(axis=1), out=indptr[1:])
    data = (W / W.sum(axis=1, keepdims=True))[keep]
    P = sp.csr_matrix((data, cols[keep], indptr), shape=(cells.size, cells.size))
    rewards = np.full(codes.size, grid.step_reward)
    flat = codes.ravel()
    rewards[flat == ord(GOAL)] = grid.goal_reward
    rewards[flat == ord(HOLE)] = grid.hole_reward
    return LMDP(P, rewards[cells], terminal.ravel()[cells], temperature=grid.temperature)


GRIDS = [
    lambda: GridWorld.named("paper"),
    lambda: GridWorld.named("tiny"),
    lambda: GridWorld.from_text("X.#\n.O.\n..$"),
    lambda: GridWorld.from_text("$"),
    lambda: GridWorld.from_text("$#.\n##.\n..."),  # a free cell walled in: it stays
    lambda: GridWorld.random(17, 23, rng=3),
    lambda: GridWorld.rooms(3, 4, rng=1),
    lambda: GridWorld.open(9, 31, goal=(4, 30), start=(0, 0)),
]


@pytest.mark.parametrize("make", GRIDS)
@pytest.mark.parametrize("params", [{}, {"stay_weight": 0.0}, {"stay_weight": 0.1}, {"stay_weight": 3.7},
                                    {"stay_weight": 1e-3, "temperature": 2.5, "step_reward": -0.3},
                                    {"hole_reward": -5.0, "goal_reward": 0.0}, {"stay_weight": 1e308}, {"stay_weight": 1e-320}])
def test_compiled_trusted_build_equals_the_checked_numpy_build(make, params):
    g = make()
    grid = GridWorld(g.map, **params)
    new, old = grid.to_lmdp(), numpy_build(grid)
    assert new.P.indices.dtype == np.int32 and new.P.indptr.dtype == np.int32
    for a, b in ((new.P.indptr, old.P.indptr), (new.P.indices, old.P.indices)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(new.P.data, old.P.data)  # bit for bit, the row sums as numpy sums them
    assert new.P.has_canonical_format and new.P.has_sorted_indices
    for name in ("rewards", "terminal", "N", "T"):
        np.testing.assert_array_equal(getattr(new, name), getattr(old, name))
        assert getattr(new, name).dtype == getattr(old, name).dtype
    assert not new.rewards.flags.writeable and not new.terminal.flags.writeable
    assert new.temperature == old.temperature and new.transition_rewards is None
    sn, so = lmdp.solve(new), lmdp.solve(old)
    np.testing.assert_array_equal(sn.V, so.V)
    assert (sn.n_iter, sn.method, sn.converged) == (so.n_iter, so.method, so.converged)


def test_singular_grid_raises_the_constructors_error():
    # step reward 0 and a region walled off from every terminal: a singular system
    grid = GridWorld.from_text("$#..\n.#..", step_reward=0.0)
    with pytest.raises(ValueError, match="singular system") as new:
        grid.to_lmdp()
    with pytest.raises(ValueError, match="singular system") as old:
        numpy_build(grid)
    assert str(new.value) == str(old.value)


@pytest.mark.parametrize("params, match", [({"temperature": 1e-310}, "overflows"),
                                           ({"step_reward": -1e-290, "goal_reward": 1e-290, "temperature": 1e30},
                                            "too large for these rewards")])
def test_scale_errors_are_the_constructors(params, match):
    grid = GridWorld.from_text("..$", **params)
    with pytest.raises(ValueError, match=match) as new:
        grid.to_lmdp()
    with pytest.raises(ValueError, match=match) as old:
        numpy_build(grid)
    assert str(new.value) == str(old.value)


def test_positive_step_reward_still_runs_the_full_check():
    # a positive step reward: the fast exit of the nonsingularity check does not apply
    grid = GridWorld.from_text("...$", step_reward=0.5)
    with pytest.raises(ValueError) as new:
        grid.to_lmdp()
    with pytest.raises(ValueError) as old:
        numpy_build(grid)
    assert str(new.value) == str(old.value)
