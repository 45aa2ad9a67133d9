"""Logical composition (lmdp.logic): every composition against a direct lmdp.solve of its rewards."""

from __future__ import annotations

import numpy as np
import pytest

import lmdp
from lmdp.logic import conjunction, disjunction, negation, plot_composition, policy_value

CORNERS = "$.......$\n.........\n....#....\n.........\n$.......$"


@pytest.fixture(scope="module")
def corners():
    grid = lmdp.GridWorld.from_text(CORNERS, step_reward=-0.2)
    model = grid.to_lmdp()
    return grid, model, lmdp.TaskAlgebra(lmdp.presolve(model), r_min=-5.0, r_max=0.0)


def goal_task(alg, model, goals, name=None):
    return alg.task(np.where(np.isin(model.T, goals), alg.r_max, alg.r_min), name=name)


def direct(model, r_T):
    return lmdp.solve(model.with_terminal_rewards(r_T), tol=1e-13)


def assert_brackets(task, model, slack=1e-8):
    ref = direct(model, task.r_T)
    fin = np.isfinite(ref.V)
    np.testing.assert_array_equal(np.isfinite(task.upper), fin)
    assert np.all(task.lower[fin] <= ref.V[fin] + slack), task
    assert np.all(ref.V[fin] <= task.upper[fin] + slack), task
    err = np.max(np.abs(task.V[fin] - ref.V[fin]))
    assert err <= task.error_bound + slack, task
    return ref, err


def test_or_is_exact_and_its_rewards_are_the_log_sum_exp(corners):
    grid, model, alg = corners
    rng = np.random.default_rng(0)
    a, b, c = (alg.task(rng.uniform(-5, 0, model.T.size)) for _ in range(3))
    for composed, weights in ((a | b, None), (disjunction(a, b, c, weights=[0.2, 1.0, 3.0]), [0.2, 1.0, 3.0])):
        tasks = (a, b) if weights is None else (a, b, c)
        w = np.ones(len(tasks)) if weights is None else np.asarray(weights)
        r_T = np.log(sum(wk * np.exp(t.r_T) for wk, t in zip(w, tasks)))
        np.testing.assert_allclose(composed.r_T, r_T, rtol=1e-12)
        ref = direct(model, r_T)
        assert composed.exact and composed.error_bound == 0.0
        np.testing.assert_allclose(composed.V, ref.V, atol=1e-8)


def test_or_is_within_tau_log_k_of_the_boolean_or(corners):
    grid, model, alg = corners
    tasks = [goal_task(alg, model, grid.goals[k:k + 2]) for k in range(3)]  # overlapping goal sets
    soft = disjunction(*tasks)
    boolean = direct(model, np.max([t.r_T for t in tasks], axis=0))
    tau_log_k = model.temperature * np.log(3)
    assert np.all(boolean.V <= soft.V + 1e-9)
    assert np.all(soft.V <= boolean.V + tau_log_k + 1e-9)
    assert np.max(soft.V - boolean.V) > 0.1  # overlapping goals: the bound is not vacuous here


def test_and_brackets_the_direct_solve(corners):
    grid, model, alg = corners
    top = goal_task(alg, model, grid.goals[:2], "top")
    left = goal_task(alg, model, grid.goals[[0, 2]], "left")
    both = top & left
    assert not both.exact and both.expression == "(top & left)"
    np.testing.assert_array_equal(both.r_T, np.minimum(top.r_T, left.r_T))
    np.testing.assert_array_equal(both.upper, np.minimum(top.V, left.V))  # monotone upper bound
    ref, err = assert_brackets(both, model)
    assert err > 1e-3  # approximate indeed (the test would catch an accidental exact solve)
    assert both.error_bound < 5.0


def test_not_value_form_brackets_and_binary_form_is_exact(corners):
    grid, model, alg = corners
    top = goal_task(alg, model, grid.goals[:2], "top")
    swapped = alg.r_max + alg.r_min - top.r_T
    exact = ~top
    assert exact.exact
    np.testing.assert_allclose(exact.r_T, swapped)
    np.testing.assert_allclose(exact.V, direct(model, swapped).V, atol=1e-8)
    approx = negation(top, form="value")
    assert not approx.exact
    _, err = assert_brackets(approx, model)
    assert err > 1e-3
    np.testing.assert_allclose(approx.upper[model.N], alg.top.V[model.N])


@pytest.mark.parametrize("seed", range(6))
def test_nested_compositions_bracket_the_direct_solve(corners, seed):
    grid, model, alg = corners
    rng = np.random.default_rng(seed)
    a, b, c = (alg.task(rng.choice([alg.r_min, alg.r_max, -2.0], model.T.size)) for _ in range(3))
    for composed in ((a | b) & c, ~(a & b), (~a) & (b | c), conjunction(a, b, c), ~(a | b)):
        assert_brackets(composed, model)


def test_algebra_without_basis_and_from_solutions(corners):
    grid, model, alg = corners
    plain = lmdp.TaskAlgebra(model, r_min=-5.0, r_max=0.0)
    r1 = np.where(np.isin(model.T, grid.goals[:2]), 0.0, -5.0)
    r2 = np.where(np.isin(model.T, grid.goals[1:3]), 0.0, -5.0)
    x = plain.task(r1) & plain.task(r2)
    y = alg.task(r1) & alg.task(r2)
    np.testing.assert_allclose(x.V, y.V, atol=1e-8)
    np.testing.assert_allclose(x.lower, y.lower, atol=1e-6)
    # a hierarchy's solutions: wrapped as exact tasks
    sol = direct(model, r1)
    t = plain.task(sol)
    assert t.exact and t.solve() is sol
    other = lmdp.GridWorld.named("paper").to_lmdp()
    with pytest.raises(ValueError, match="another model"):
        plain.task(lmdp.solve(other))


def test_policy_value_of_the_optimal_value_is_the_value(corners):
    grid, model, alg = corners
    r_T = np.where(np.isin(model.T, grid.goals[:1]), 0.0, -5.0)
    ref = direct(model, r_T)
    np.testing.assert_allclose(policy_value(model, r_T, ref.V), ref.V, atol=1e-8)
    worse = policy_value(model, r_T, ref.V + np.random.default_rng(1).normal(0, 1.0, model.n_states))
    assert np.all(worse <= ref.V + 1e-9) and np.max(ref.V - worse) > 1e-3


def test_paper_map_or_of_goal_and_subtask_states():
    """On the paper map (holes -inf): a task per terminal, composed with the OR of the hierarchy."""
    grid = lmdp.GridWorld.named("paper")
    model = grid.to_lmdp()
    alg = lmdp.TaskAlgebra(lmdp.presolve(model))
    goal = alg.task(model.rewards[model.T])
    rng = np.random.default_rng(4)
    other = alg.task(np.where(np.isfinite(model.rewards[model.T]), -np.inf, rng.uniform(-3, 0, model.T.size)))
    both = goal | other
    np.testing.assert_allclose(both.V, direct(model, both.r_T).V, atol=1e-8)
    with pytest.raises(ValueError, match="r_min"):
        ~goal


def test_bad_compositions_are_refused(corners):
    grid, model, alg = corners
    a = goal_task(alg, model, grid.goals[:1])
    other = lmdp.TaskAlgebra(model, r_min=-5.0, r_max=0.0)
    with pytest.raises(ValueError, match="different algebras"):
        a | other.task(a.r_T)
    with pytest.raises(ValueError, match="weights"):
        disjunction(a, a, weights=[1.0, -1.0])
    with pytest.raises(TypeError, match="Task"):
        conjunction(a, np.zeros(3))
    with pytest.raises(ValueError, match="finite terminal rewards"):
        ~alg.task(np.where(np.isin(model.T, grid.goals[:1]), 0.0, -np.inf))
    with pytest.raises(ValueError, match="r_min must be below"):
        lmdp.TaskAlgebra(model, r_min=1.0, r_max=0.0)
    with pytest.raises(ValueError, match="shape"):
        alg.task([0.0])
    with pytest.raises(TypeError):
        lmdp.TaskAlgebra("grid")


def test_figure_writes_a_file(corners, tmp_path):
    grid, model, alg = corners
    top = goal_task(alg, model, grid.goals[:2])
    left = goal_task(alg, model, grid.goals[[0, 2]])
    out = tmp_path / "composition.png"
    plot_composition(grid, {"top": top, "left": left, "top OR left": top | left, "top AND left": top & left}, out,
                     title="two tasks, their OR and their AND")
    assert out.stat().st_size > 5000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
