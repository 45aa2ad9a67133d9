"""Solution.from_log_z: the one constructor of every Solution, against solve()'s results."""

from __future__ import annotations

import numpy as np
import pytest

from lmdp.basis import presolve
from lmdp.domains import GridWorld
from lmdp.model import LMDP
from lmdp.multitask import MultitaskLMDP
from lmdp.solve import Solution, solve

FIELDS = ("converged", "n_iter", "residual", "method", "discount", "underflow")


@pytest.mark.parametrize("kw", [{}, {"method": "direct"}, {"method": "newton", "discount": 0.9},
                                {"method": "power", "discount": 0.8}, {"method": "stable"}], ids=str)
def test_it_rebuilds_what_solve_returns(kw):
    m = GridWorld.named("paper").to_lmdp()
    ref = solve(m, **kw)
    sol = Solution.from_log_z(m, ref.log_z, converged=ref.converged, n_iter=ref.n_iter, trace=ref.trace,
                              method=ref.method, seconds=ref.seconds, discount=ref.discount)
    for f in FIELDS:
        assert getattr(sol, f) == getattr(ref, f), f
    np.testing.assert_array_equal(sol.V, ref.V)
    np.testing.assert_array_equal(sol.z, ref.z)
    np.testing.assert_array_equal(sol.trace, ref.trace)
    assert not sol.V.flags.writeable and not sol.z.flags.writeable
    again = Solution.from_log_z(m, ref.log_z[m.N], converged=True, n_iter=1, method="x", seconds=0.0,
                                discount=ref.discount)  # log z over N only
    np.testing.assert_array_equal(again.V, ref.V)


def test_terminal_values_are_exact_and_unreachable_states_are_minus_inf():
    P = np.array([[0.5, 0.25, 0.25, 0], [0, 0.5, 0, 0.5], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    m = LMDP(P, np.array([-0.3, -0.7, 0.1, -np.inf]), [False, False, True, True], temperature=0.3)
    u = np.array([5.0, 7.0])  # state 1 reaches only the q = 0 terminal: valued -inf whatever u says
    sol = Solution.from_log_z(m, u, converged=True, n_iter=0, method="test", seconds=0.0)
    assert sol.V[2] == 0.1 and sol.V[3] == -np.inf and sol.V[1] == -np.inf and not sol.converged
    assert np.isfinite(sol.residual) and sol.residual > 1


def test_unchecked_has_no_residual_and_a_bad_shape_is_an_error():
    m = GridWorld.named("tiny").to_lmdp()
    ref = solve(m)
    sol = Solution.from_log_z(m, ref.log_z, converged=False, n_iter=3, method="m", seconds=1.0, check=False)
    assert np.isnan(sol.residual) and sol.underflow == 0 and not sol.converged and sol.n_iter == 3
    with pytest.raises(ValueError, match="log_z must have shape"):
        Solution.from_log_z(m, np.zeros(m.n_states + 1), converged=True, n_iter=0, method="m", seconds=0.0)


def test_solve_task_builds_its_solution_the_same_way():
    m = GridWorld.named("paper").to_lmdp()
    sol = MultitaskLMDP(presolve(m)).solve_task(m.rewards[m.T])
    again = Solution.from_log_z(m, sol.log_z, converged=True, n_iter=0, method="multitask", seconds=0.0)
    for f in FIELDS:
        if f != "residual":
            assert getattr(sol, f) == getattr(again, f), f
    # the compiled check (lmdp._compose) computes the same residual in the basis's row scaling:
    # equal up to the rounding of log z (64 ulps of its largest value), not bit for bit
    u = sol.log_z[np.isfinite(sol.log_z)]
    assert abs(sol.residual - again.residual) <= 64 * np.finfo(float).eps * np.max(np.abs(u)) + 1e-15
    np.testing.assert_array_equal(sol.V, again.V)
    np.testing.assert_allclose(sol.z, again.z, rtol=64 * np.finfo(float).eps * np.max(np.abs(u)), atol=0)
