"""solve(): every method against the independent references in reference.py."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given
from hypothesis import strategies as st

import reference as ref
from conftest import Case, lmdp_cases
from lmdp.model import LMDP
from lmdp.solve import ACCEPT_RESIDUAL, Solution, solve

EXACT = ("direct", "stable", "newton", "auto")
#: Tolerance for comparisons with the reference: the iterative methods stop on a per-sweep change,
#: whose error bound is about tol / (1 - rho); the default tol is checked on its own below.
TIGHT = 1e-13
ITERATIVE = ("power", "krylov", "stable", "newton")


def assert_values_match(V, V_ref, *, rtol=1e-8, atol=1e-10, what=""):
    V = np.asarray(V)
    np.testing.assert_array_equal(np.isneginf(V), np.isneginf(V_ref), err_msg=f"{what}: -inf pattern")
    fin = np.isfinite(V_ref)
    np.testing.assert_allclose(V[fin], V_ref[fin], rtol=rtol, atol=atol, err_msg=what)


def z_residual_check(case: Case, z, *, elementwise: bool, rtol=1e-10):
    """``z_T = q_T`` and ``z_N = Q_N Lambda_NN z_N + Q_N Lambda_NT z_T`` (3.1.19-3.1.20, 3.2.4)."""
    A, B, qT = ref.system_blocks(case.P, case.rewards, case.terminal, case.tau, case.R)
    np.testing.assert_allclose(z[case.T], qT, rtol=1e-14, atol=0)
    zN = z[case.N]
    rhs = A @ zN + B @ qT
    scale = max(float(np.max(z, initial=0.0)), 1e-300)
    assert np.max(np.abs(zN - rhs), initial=0.0) <= rtol * scale
    if elementwise:
        np.testing.assert_allclose(zN, rhs, rtol=rtol, atol=1e-300)


# ------------------------------------------------------------------ first exit, random models
@given(case=lmdp_cases())
def test_z_satisfies_partitioned_bellman_equation(case):
    for method in EXACT:
        sol = solve(case.model, method=method, tol=TIGHT)
        z_residual_check(case, sol.z, elementwise=method in ("stable", "newton"))
        assert sol.residual <= 1e-8, method


@given(case=lmdp_cases())
def test_value_matches_reference_value_iteration(case):
    V_ref = case.V_ref
    for method in EXACT:
        sol = solve(case.model, method=method, tol=TIGHT)
        assert_values_match(sol.V, V_ref, what=method)


@given(case=lmdp_cases())
def test_default_tolerance_is_accurate_to_tol_over_one_minus_rho(case):
    """With the default ``tol = 1e-10`` the error in ``log z`` is within a small multiple of
    ``tol / (1 - rho)`` (a sweep-change stopping rule) and relatively within 1e-8 for large |V|."""
    A, _, _ = ref.system_blocks(case.P, case.rewards, case.terminal, case.tau)
    rho = ref.spectral_radius(A)
    V_ref = case.V_ref
    fin = np.isfinite(V_ref)
    bound = 10 * 1e-10 / (1.0 - rho) * case.tau + 1e-8 * np.abs(V_ref[fin])
    for method in EXACT:
        sol = solve(case.model, method=method)
        np.testing.assert_array_equal(np.isneginf(sol.V), np.isneginf(V_ref), err_msg=method)
        err = np.abs(sol.V[fin] - V_ref[fin])
        assert np.all(err <= bound), (method, err.max(), rho)


@given(case=lmdp_cases())
def test_power_and_krylov_match_reference_loosely(case):
    V_ref = case.V_ref
    with np.errstate(divide="ignore", under="ignore"):
        z_ref = np.exp(V_ref / case.tau)
    scale = float(np.max(z_ref))
    for method, kw in (("power", dict(tol=1e-12)), ("krylov", dict(tol=1e-12))):
        sol = solve(case.model, method=method, **kw)
        # a norm-wise stop can leave tiny z inaccurate: then the solution must say so
        assert sol.converged or sol.residual > ACCEPT_RESIDUAL, (method, sol.residual)
        assert sol.method == method
        np.testing.assert_array_equal(np.isneginf(sol.V), np.isneginf(V_ref), err_msg=method)
        np.testing.assert_allclose(sol.z, z_ref, rtol=0, atol=1e-7 * scale, err_msg=method)


@given(case=lmdp_cases(neg_inf=True, closed_class=True))
def test_states_without_a_rewarding_terminal_get_exactly_minus_inf(case):
    valued = ref.reachable_value_mask(case.P, case.rewards, case.terminal)
    for method in ("direct", "power", "krylov", "stable", "newton", "auto"):
        sol = solve(case.model, method=method, tol=1e-9)
        np.testing.assert_array_equal(np.isfinite(sol.V), valued, err_msg=method)
        assert np.all(sol.V[~valued] == -np.inf), method
        assert np.all(sol.z[~valued] == 0.0), method
        assert np.all(sol.z[valued] > 0.0), method


@given(
    case=lmdp_cases(neg_inf=False),
    data=st.data(),
)
def test_linearity_in_terminal_desirability(case, data):
    """(3.1.19): the solution for ``q_T = a q1 + b q2`` is ``a z1 + b z2`` (same P, q_N)."""
    T = case.T
    r2_T = np.array(data.draw(st.lists(st.floats(-2.0, 2.0), min_size=T.size, max_size=T.size)))
    a = data.draw(st.floats(0.1, 3.0))
    b = data.draw(st.floats(0.1, 3.0))
    q1 = np.exp(case.rewards[T] / case.tau)
    q2 = np.exp(r2_T / case.tau)
    r2 = case.rewards.copy()
    r2[T] = r2_T
    r12 = case.rewards.copy()
    r12[T] = case.tau * np.log(a * q1 + b * q2)
    c2, c12 = case.with_rewards(r2), case.with_rewards(r12)
    for method in ("direct", "stable", "newton"):
        z1 = solve(case.model, method=method, tol=TIGHT).z
        z2 = solve(c2.model, method=method, tol=TIGHT).z
        z12 = solve(c12.model, method=method, tol=TIGHT).z
        np.testing.assert_allclose(z12, a * z1 + b * z2, rtol=1e-8, atol=0, err_msg=method)


@given(case=lmdp_cases(transition_rewards=True))
def test_transition_rewards_match_reference(case):
    """Section 3.2: ``Lambda = P exp(R / tau)``; values against the reference with R."""
    V_ref = case.V_ref
    for method in EXACT:
        sol = solve(case.model, method=method, tol=TIGHT)
        assert_values_match(sol.V, V_ref, what=method)
        z_residual_check(case, sol.z, elementwise=method in ("stable", "newton"))


def test_transition_rewards_hand_example():
    # 0 -> 0 (p=.5, R=-1), 0 -> 1 (terminal, p=.5, R=+.5); r0 = -1, r1 = .3, tau = 2
    P = np.array([[0.5, 0.5], [0.0, 1.0]])
    R = sp.csr_matrix(np.array([[-1.0, 0.5], [0.0, 0.0]]))
    tau = 2.0
    m = LMDP(P, [-1.0, 0.3], [False, True], temperature=tau, transition_rewards=R)
    # z0 = q0 (.5 e^{-1/2} z0 + .5 e^{1/4} z1), z1 = e^{.15}
    q0, z1 = np.exp(-0.5), np.exp(0.15)
    z0 = q0 * 0.5 * np.exp(0.25) * z1 / (1 - q0 * 0.5 * np.exp(-0.5))
    for method in ("direct", "stable", "newton", "power", "krylov"):
        sol = solve(m, method=method, tol=1e-13)
        np.testing.assert_allclose(sol.V, [tau * np.log(z0), 0.3], rtol=1e-10, err_msg=method)


# ------------------------------------------------------------------ discounted (3.1.22)
@given(case=lmdp_cases(), gamma=st.floats(0.3, 0.95))
def test_discounted_matches_reference(case, gamma):
    V_ref = ref.discounted_value_iteration(case.P, case.rewards, case.terminal, gamma, case.tau)
    for method in ("newton", "power", "auto"):
        sol = solve(case.model, method=method, discount=gamma, tol=1e-12)
        assert sol.converged, method
        assert sol.discount == gamma
        assert sol.method == ("newton" if method == "auto" else method)
        assert_values_match(sol.V, V_ref, rtol=1e-8, atol=1e-9, what=method)


@given(case=lmdp_cases(transition_rewards=True), gamma=st.floats(0.3, 0.95))
def test_discounted_with_transition_rewards_matches_reference(case, gamma):
    V_ref = ref.discounted_value_iteration(case.P, case.rewards, case.terminal, gamma, case.tau, case.R)
    for method in ("newton", "power"):
        sol = solve(case.model, method=method, discount=gamma, tol=1e-12)
        assert_values_match(sol.V, V_ref, rtol=1e-8, atol=1e-9, what=method)


def test_discounted_closed_class_has_finite_value():
    # a non-terminal state that never ends: first-exit value -inf, discounted value r / (1 - gamma)
    P = np.array([[1.0, 0.0], [0.0, 1.0]])
    m = LMDP(P, [-1.0, 0.0], [False, True])
    assert solve(m).V[0] == -np.inf
    for method in ("newton", "power"):
        sol = solve(m, method=method, discount=0.5, tol=1e-13)
        np.testing.assert_allclose(sol.V[0], -2.0, rtol=1e-10)


@pytest.mark.parametrize("method", ["newton", "power", "auto"])
def test_discounted_nonzero_terminal_reward_follows_3_1_22(method):
    """Terminal successors enter (3.1.22) as ``z_T^gamma``: V0 = -1 + log(.5 e^{g V0} + .5 e^{-2 g})."""
    P = np.array([[0.5, 0.5], [0.0, 1.0]])
    m = LMDP(P, [-1.0, -2.0], [False, True])
    gamma = 0.9
    V_ref = ref.discounted_value_iteration(P, [-1.0, -2.0], [False, True], gamma)
    v = 0.0
    for _ in range(5000):
        v = -1.0 + np.log(0.5 * np.exp(gamma * v) + 0.5 * np.exp(-2.0 * gamma))
    assert abs(V_ref[0] - v) < 1e-12
    sol = solve(m, method=method, discount=gamma, tol=1e-13)
    np.testing.assert_allclose(sol.V, [v, -2.0], rtol=1e-10)


# ------------------------------------------------------------------ Solution fields
@given(case=lmdp_cases())
def test_solution_fields_are_sensible(case):
    for method in ("direct", "power", "krylov", "stable", "newton", "auto"):
        sol = solve(case.model, method=method, tol=1e-11)
        assert isinstance(sol, Solution)
        assert sol.model is case.model
        assert isinstance(sol.converged, (bool, np.bool_))
        if method in ("power", "krylov"):  # norm-wise stopping rules: converged only if element-wise too
            assert sol.converged or sol.residual > ACCEPT_RESIDUAL, (method, sol.residual)
        else:
            assert sol.converged, method
        if method == "auto":
            assert sol.method in ("direct", "stable")
        else:
            assert sol.method == method
        assert isinstance(sol.n_iter, int) and sol.n_iter >= 0
        assert isinstance(sol.trace, np.ndarray)
        if sol.method in ITERATIVE:
            assert sol.trace.size == sol.n_iter, method
            assert np.all(np.isfinite(sol.trace)) and np.all(sol.trace >= 0)
        assert 0.0 <= sol.residual < np.inf, (method, sol.residual)
        if sol.method not in ("power", "krylov"):  # those two are only norm-wise accurate in z
            assert sol.residual <= 1e-7, (method, sol.residual)
        assert 0.0 <= sol.seconds < 30.0
        assert sol.discount is None
        assert sol.underflow == 0
        assert sol.z.shape == sol.V.shape == (case.n,)
        assert not sol.V.flags.writeable and not sol.z.flags.writeable
        fin = np.isfinite(sol.V)
        np.testing.assert_allclose(sol.log_z[fin], sol.V[fin] / case.tau, rtol=1e-15)
        np.testing.assert_allclose(np.log(sol.z[fin]), sol.V[fin] / case.tau, rtol=1e-12, atol=1e-12)


def test_iteration_limit_and_callback_stop_report_not_converged():
    P = np.array([[0.5, 0.4, 0.1], [0.6, 0.2, 0.2], [0.0, 0.0, 1.0]])
    m = LMDP(P, [-0.5, -0.1, 0.0], [False, False, True])
    for method in ("power", "stable", "newton"):
        sol = solve(m, method=method, tol=1e-14, max_iter=1)
        assert not sol.converged, method
        assert sol.n_iter == 1 and sol.trace.size == 1, method
        assert solve(m, method=method, tol=1e-12).converged, method
    calls = []

    def stop(progress):
        calls.append(progress)
        return True

    sol = solve(m, method="power", tol=1e-14, callback=stop)
    assert not sol.converged and sol.n_iter == 1
    assert len(calls) == 1 and calls[0].done == 1 and calls[0].value == pytest.approx(sol.trace[0])
    assert calls[0].stage == "solve" and calls[0].detail == "power"
    # a callback that never stops changes nothing
    seen = []
    sol = solve(m, method="power", tol=1e-12, callback=lambda p: seen.append(p.done))
    assert sol.converged and seen == list(range(1, sol.n_iter))
    # the older two-argument form: (k, value), deprecated
    old = []
    with pytest.warns(DeprecationWarning, match="two arguments is deprecated"):
        solve(m, method="power", tol=1e-12, callback=lambda k, v: old.append((k, v)))
    assert [k for k, _ in old] == seen


def test_krylov_respects_max_iter():
    n = 60  # a chain 0 <- 1 <- ... <- 59, goal 0: GMRES needs many iterations
    P = np.zeros((n, n))
    P[0, 0] = 1.0
    for i in range(1, n):
        P[i, i - 1] = 0.5
        P[i, min(i + 1, n - 1)] += 0.5
    m = LMDP(P, np.r_[0.0, -0.01 * np.ones(n - 1)], np.r_[True, np.zeros(n - 1, bool)])
    sol = solve(m, method="krylov", tol=1e-14, max_iter=3)
    assert sol.n_iter <= 3
    assert not sol.converged
    for k in (1, 7, 120):
        assert solve(m, method="krylov", tol=1e-14, max_iter=k).n_iter <= k
    assert solve(m, method="krylov", tol=1e-12).converged


@given(case=lmdp_cases(neg_inf=False, closed_class=False))
def test_power_trace_is_figure_5_6_residual(case):
    """``trace[k] = ||z_{k+1} - z_k||_inf`` of (3.1.21) from ``z_0 = 1``: non-increasing (q_N <= 1)."""
    A, B, qT = ref.system_blocks(case.P, case.rewards, case.terminal, case.tau)
    sol = solve(case.model, method="power", tol=1e-12)
    tr = sol.trace
    assert sol.converged and tr[-1] <= 1e-12 and np.all(tr[:-1] > 1e-12)
    assert np.all(tr[1:] <= tr[:-1] * (1 + 1e-12) + 1e-15)
    z = np.ones(case.N.size)
    expect = []
    for _ in range(min(15, tr.size)):
        z_new = A @ z + B @ qT
        expect.append(np.max(np.abs(z_new - z)))
        z = z_new
    np.testing.assert_allclose(tr[: len(expect)], expect, rtol=1e-9, atol=1e-14 * max(1.0, np.max(z)))


# ------------------------------------------------------------------ numerical stability
def corridor(length=2500, pocket=20, tau=1.0):
    """Cells 0..length-1 (0 is the goal), reward -1 per step, passive stay/left/right (walls turn a
    blocked move into stay), plus a walled-off pocket of ``pocket`` cells that never reaches the goal."""
    n = length + pocket
    rows, cols, vals = [], [], []

    def segment(lo, hi):  # cells lo..hi-1 with walls outside
        for i in range(lo, hi):
            nxt = {}
            for j in (i - 1, i, i + 1):
                j = min(max(j, lo), hi - 1)
                nxt[j] = nxt.get(j, 0.0) + 1.0 / 3.0
            for j, p in nxt.items():
                rows.append(i), cols.append(j), vals.append(p)

    rows.append(0), cols.append(0), vals.append(1.0)
    # cell 1's "left" is the goal, the right end is a wall
    for i in range(1, length):
        nxt = {i - 1: 1.0 / 3.0, i: 1.0 / 3.0}
        j = min(i + 1, length - 1)
        nxt[j] = nxt.get(j, 0.0) + 1.0 / 3.0
        for j, p in nxt.items():
            rows.append(i), cols.append(j), vals.append(p)
    segment(length, n)
    P = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    r = -np.ones(n)
    r[0] = 0.0
    terminal = np.zeros(n, dtype=bool)
    terminal[0] = True
    return LMDP(P, r, terminal, temperature=tau)


def corridor_exact_V(length, tau):
    """``V`` on cells 0..length-1 by the ratio recursion ``rho_i = z_i / z_{i-1}`` from the far end:
    ``z_i = q/3 (z_{i-1} + z_i + z_{i+1})`` gives ``rho_i = 1 / (3/q - 1 - rho_{i+1})`` and at the wall
    ``rho = 1 / (3/q - 2)``; every term is positive, nothing underflows."""
    c = 3.0 / np.exp(-1.0 / tau)
    rho = np.empty(length)
    rho[0] = 1.0
    rho[length - 1] = 1.0 / (c - 2.0)
    for i in range(length - 2, 0, -1):
        rho[i] = 1.0 / (c - 1.0 - rho[i + 1])
    return tau * np.cumsum(np.log(rho))


@pytest.fixture(scope="module")
def corridor_case():
    length, tau = 2500, 1.0
    return corridor(length, 20, tau), corridor_exact_V(length, tau), length


@pytest.mark.parametrize("method", ["stable", "newton", "auto"])
def test_corridor_is_elementwise_accurate(corridor_case, method):
    m, V_exact, length = corridor_case
    sol = solve(m, method=method)
    assert sol.converged
    assert V_exact[-1] < -4000  # z = exp(V) is far below the smallest double
    rel = np.abs(sol.V[:length] - V_exact) / np.maximum(np.abs(V_exact), 1.0)
    assert rel.max() <= 1e-8, (method, rel.max(), int(rel.argmax()))
    assert np.all(sol.V[length:] == -np.inf)
    assert sol.underflow == 0 and sol.residual <= 1e-8
    if method == "auto":
        assert sol.method == "stable"


def test_corridor_direct_underflows(corridor_case):
    m, V_exact, length = corridor_case
    sol = solve(m, method="direct")
    lost = sol.z[:length] == 0.0
    assert lost.any() and not lost[:50].any()
    assert sol.underflow > 0 and sol.underflow >= int(lost[1:].sum())
    assert sol.residual == np.inf
    assert np.all(sol.V[length:] == -np.inf)
    near = slice(1, 200)
    np.testing.assert_allclose(sol.V[near], V_exact[near], rtol=1e-8)


# ------------------------------------------------------------------ errors
@pytest.fixture(scope="module")
def small():
    P = np.array([[0.5, 0.5], [0.0, 1.0]])
    return LMDP(P, [-1.0, 0.0], [False, True])


@pytest.mark.parametrize("method", ["Direct", "lu", "", None, "value_iteration"])
def test_unknown_method(small, method):
    with pytest.raises(ValueError, match="unknown method"):
        solve(small, method=method)


@pytest.mark.parametrize("tol", [0, 0.0, -1e-6, np.nan, np.inf])
def test_bad_tol(small, tol):
    with pytest.raises(ValueError, match="tol must be a positive"):
        solve(small, tol=tol)


@pytest.mark.parametrize("tol", ["1e-6", None, True, [1e-6]])
def test_tol_of_a_wrong_type(small, tol):
    with pytest.raises(TypeError, match="tol must be a positive number"):
        solve(small, tol=tol)


@pytest.mark.parametrize("discount", [0, 0.0, 1, 1.0, -0.5, 1.5, np.nan])
def test_discount_outside_unit_interval(small, discount):
    with pytest.raises(ValueError, match=r"discount must be in \(0, 1\)"):
        solve(small, method="newton", discount=discount)


@pytest.mark.parametrize("method", ["direct", "stable", "krylov"])
def test_method_incompatible_with_discount(small, method):
    with pytest.raises(ValueError, match="first-exit problem only"):
        solve(small, method=method, discount=0.9)


@pytest.mark.parametrize("max_iter, error", [(0, ValueError), (-1, ValueError), (1.5, TypeError), (3.0, TypeError)])
def test_bad_max_iter(small, max_iter, error):
    with pytest.raises(error, match="max_iter must be an integer >= 1"):
        solve(small, method="power", max_iter=max_iter)


def test_no_nonterminal_states():
    m = LMDP(np.eye(2), [0.5, -1.0], [True, True])
    for method in ("direct", "power", "krylov", "stable", "newton", "auto"):
        sol = solve(m, method=method)
        np.testing.assert_allclose(sol.V, [0.5, -1.0])


def test_no_rewarding_terminal_gives_minus_inf_everywhere():
    P = np.array([[0.5, 0.5, 0.0], [0.2, 0.3, 0.5], [0.0, 0.0, 1.0]])
    m = LMDP(P, [-1.0, -1.0, -np.inf], [False, False, True])
    for method in ("direct", "power", "krylov", "stable", "newton", "auto"):
        sol = solve(m, method=method)
        assert np.all(sol.V == -np.inf) and np.all(sol.z == 0.0), method
        assert sol.converged and sol.underflow == 0, method
    # the discounted value stays finite where some successor is finite (z = Q P z^gamma, 0^gamma = 0)
    V_ref = ref.discounted_value_iteration(P, [-1.0, -1.0, -np.inf], [False, False, True], 0.5)
    assert np.isfinite(V_ref[:2]).all()
    assert_values_match(solve(m, method="newton", discount=0.5, tol=1e-13).V, V_ref, what="discounted")


def test_minus_inf_transition_reward_forbids_the_transition():
    # 0 -> 1 (terminal, r = 1) is forbidden by R = -inf; 0 -> 2 (terminal, r = 0) remains
    P = np.array([[0.25, 0.5, 0.25], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    R = sp.csr_matrix(np.array([[0.0, -np.inf, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    m = LMDP(P, [-1.0, 1.0, 0.0], [False, True, True], transition_rewards=R)
    z0 = np.exp(-1.0) * 0.25 / (1 - np.exp(-1.0) * 0.25)
    V_ref = ref.value_iteration(P, [-1.0, 1.0, 0.0], [False, True, True], 1.0, R)
    np.testing.assert_allclose(V_ref[0], np.log(z0), rtol=1e-12)
    for method in EXACT + ("power", "krylov"):
        sol = solve(m, method=method, tol=1e-13)
        np.testing.assert_allclose(sol.V, [np.log(z0), 1.0, 0.0], rtol=1e-10, err_msg=method)
        assert solve(m, method=method).policy[0, 1] == 0.0


def test_converged_means_accurate_element_wise():
    """A norm-wise stop is no accuracy claim: power and krylov stop early on paper, and say so."""
    from lmdp.domains import GridWorld

    m = GridWorld.named("paper").to_lmdp()
    ref = solve(m, method="newton", tol=1e-13)
    for method in ("power", "krylov"):
        sol = solve(m, method=method)
        assert not sol.converged and sol.residual > 1e-6
    for method in ("stable", "newton", "direct", "auto"):
        sol = solve(m, method=method)
        assert sol.converged and sol.residual <= 1e-6
        fin = np.isfinite(ref.V)
        np.testing.assert_allclose(sol.V[fin], ref.V[fin], rtol=1e-8)
    long = GridWorld.from_text("$" + "." * 1200).to_lmdp()
    d = solve(long, method="direct")
    assert d.underflow > 0 and not d.converged


def test_temperature_too_small_for_the_rewards():
    with pytest.raises(ValueError, match="overflows"):
        LMDP(np.array([[0.5, 0.5], [0.0, 1.0]]), [-1.0, 10.0], [False, True], temperature=1e-310)


def test_solve_needs_an_lmdp():
    with pytest.raises(TypeError, match="lmdp.LMDP"):
        solve(np.eye(2))


# ------------------------------------------------------------------ slow mixing, extreme rewards
@pytest.mark.parametrize("length, tau", [(5000, 1e4), (5000, 1e5), (5000, 1e6), (1000, 1e4)])
def test_auto_converges_where_the_walk_mixes_slowly(length, tau):
    """A corridor at a high temperature: Gauss-Seidel would need ~10^6 sweeps; ``auto`` must still
    return the closed-form value, converged (stable alone stopped at 100,000 sweeps 8% off)."""
    m = corridor(length, 5, tau)
    sol = solve(m)
    V = corridor_exact_V(length, tau)
    assert sol.converged and sol.method in ("direct", "newton")
    rel = np.abs(sol.V[:length] - V) / np.maximum(np.abs(V), 1.0)
    assert rel.max() <= 1e-8, (sol.method, rel.max())


def _open_grid(rows, cols, tau):
    from lmdp import GridWorld

    text = "\n".join(["X" + "." * (cols - 1)] + ["." * cols] * (rows - 2) + ["." * (cols - 1) + "$"])
    return GridWorld.load(text, temperature=tau)


def test_auto_stops_slow_sweeps_on_a_large_model_and_factorizes():
    """30 x 1000 (more states than auto solves directly up front) at T = 1e5: the sweep watch
    stops ``stable`` early and factorizes; the value equals a direct solve."""
    m = _open_grid(30, 1000, 1e5).to_lmdp()
    sol = solve(m)
    ref_V = solve(m, method="direct").V
    assert sol.converged and sol.method in ("direct", "newton")
    assert sol.n_iter < 20_000  # stable's sweeps before the watch gave up, plus the factorization
    fin = np.isfinite(ref_V)
    np.testing.assert_allclose(sol.V[fin], ref_V[fin], rtol=1e-9)


def test_auto_says_when_it_did_not_converge():
    m = _open_grid(30, 1000, 1e5).to_lmdp()
    sol = solve(m, max_iter=5)
    assert not sol.converged and sol.n_iter <= 5


def test_newton_cannot_be_fooled_by_a_lower_bound_far_below_the_solution():
    """A hole of reward -1e9 beside the start puts the first lower bound 1e9 below the value:
    Newton's step must not carry rounding of that size (it gave NaN in 7 of 9 states)."""
    from lmdp import GridWorld

    for name, hole in (("tiny", -1e9), ("paper", -1e10), ("paper", -1e15)):
        m = GridWorld.named(name, hole_reward=hole).to_lmdp()
        ref_V = solve(m, method="stable").V
        sol = solve(m, method="newton")
        assert sol.converged and not np.any(np.isnan(sol.V)), (name, hole)
        assert_values_match(sol.V, ref_V, rtol=1e-9, what=f"{name} hole {hole}")


@pytest.mark.parametrize("goal", [1e10, 1e12, 1e17, 1e200])
def test_converged_is_judged_relative_to_the_size_of_the_value(goal):
    """Values near 1e10 carry a residual of one ulp of log z (2e-6): still converged; from 1e17
    on, ``stable`` must not run all its sweeps on changes below the rounding of log z."""
    from lmdp import GridWorld

    m = GridWorld.named("paper", goal_reward=goal).to_lmdp()
    for method in ("auto", "stable", "newton"):
        sol = solve(m, method=method)
        assert sol.converged, (method, sol)
        assert sol.n_iter < 100, (method, sol)
        fin = np.isfinite(sol.V)
        near = fin & (sol.V > 0)  # the goal and every state that reaches it (holes pay -100 once)
        assert np.all(np.abs(sol.V[near] - goal) <= 1e-9 * goal + 1e3)


@pytest.mark.parametrize("method", ["direct", "power", "krylov"])
def test_z_space_methods_refuse_z_beyond_the_double_range(method):
    from lmdp import GridWorld

    m = GridWorld.named("paper", goal_reward=1e4).to_lmdp()
    with pytest.raises(ValueError, match="double range"):
        solve(m, method=method)


def test_a_huge_max_iter_allocates_nothing_up_front():
    from lmdp import GridWorld

    m = GridWorld.named("paper").to_lmdp()
    for method in ("stable", "power", "newton"):
        sol = solve(m, method=method, max_iter=10**18)
        assert sol.trace.size == sol.n_iter < 1000
        assert sol.converged or method == "power"  # power stops norm-wise on z of about e^-40


def test_huge_values_on_a_slowly_mixing_walk_are_accurate_beyond_rounding():
    """Goal reward 1e11 on a 300-cell corridor at T = 1e3: |log z| = 1e8, and a residual of a
    million ulps times the exit time once gave V[0] - V[-2] 46% wrong with converged=True."""
    from lmdp import GridWorld

    def corridor_grid(goal):
        return GridWorld.load("X" + "." * 298 + "$", temperature=1e3, goal_reward=goal).to_lmdp()

    ref = solve(corridor_grid(0.0), method="direct").V  # one goal: V(goal G) = V(goal 0) + G exactly
    gap = ref[0] - ref[-2]
    for method in ("auto", "stable", "newton"):
        sol = solve(corridor_grid(1e11), method=method)
        assert sol.converged, method
        assert abs((sol.V[0] - sol.V[-2]) - gap) <= 1e-4 * abs(gap), (method, sol.V[0] - sol.V[-2], gap)


def test_auto_on_a_reward_that_overflows_z_uses_a_log_method():
    m = LMDP(np.array([[0.0, 1.0], [0.0, 1.0]]), np.array([710.0, 0.0]), np.array([False, True]))
    sol = solve(m)
    assert sol.converged and sol.V.tolist() == [710.0, 0.0]


def test_watch_takes_a_run_that_ended_at_the_rounding_floor_as_exact():
    from lmdp._positive import SlowWatch

    w = SlowWatch(1e-10, 2000, None)
    assert w.accurate(np.r_[np.geomspace(1.0, 1e-7, 60), 0.0])  # the last change is below rounding
    assert not w.accurate(np.geomspace(1.0, 1e-10, 5000))  # rho = 0.9954: the error is 216 tol
    assert w.accurate(np.geomspace(1.0, 1e-11, 60))  # rho = 0.65: the change is the error


def test_every_array_of_a_solution_is_read_only():
    from lmdp import GridWorld

    tr = np.array([1.0, 0.5])
    sol = Solution.from_log_z(GridWorld.named("tiny").to_lmdp(), np.zeros(7), converged=True, n_iter=2, trace=tr,
                              method="x", seconds=0.0)
    tr[0] = 99.0
    assert sol.trace[0] == 1.0
    for a in (sol.z, sol.V, sol.trace, solve(GridWorld.named("paper").to_lmdp(), method="power").trace):
        assert not a.flags.writeable
