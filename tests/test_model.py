"""LMDP: input validation and the partitioned blocks of (3.1.19)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from lmdp.model import LMDP

P2 = np.array([[0.5, 0.5], [0.0, 1.0]])
R2 = [-1.0, 0.0]
T2 = [False, True]


def make(P=P2, rewards=R2, terminal=T2, **kw):
    return LMDP(P, rewards, terminal, **kw)


# ------------------------------------------------------------------ P: shape and type
@pytest.mark.parametrize(
    "P, match",
    [
        (np.zeros((2, 2, 2)), r"P must be 2-D, got an array of shape \(2, 2, 2\)"),
        (np.ones(2) / 2, r"P must be 2-D"),
        (np.ones((2, 3)) / 3, r"P must be square, got shape \(2, 3\)"),
        (sp.csr_matrix(np.ones((2, 3)) / 3), r"P must be square, got shape \(2, 3\)"),
        ([["a", "b"], ["c", "d"]], r"P must be a scipy.sparse matrix or a 2-D array of numbers"),
        (np.zeros((0, 0)), r"P has no states"),
    ],
)
def test_P_shape_and_type(P, match):
    with pytest.raises(ValueError, match=match):
        make(P=P)


def test_P_of_other_size_than_rewards():
    with pytest.raises(ValueError, match=r"rewards must have shape \(3,\), got \(2,\)"):
        make(P=np.eye(3), rewards=[0.0, 0.0], terminal=[True, True, True])


# ------------------------------------------------------------------ P: entries
@pytest.mark.parametrize(
    "P, what, where",
    [
        ([[1.5, -0.5], [0.0, 1.0]], "negative", r"\(0, 1\)"),
        ([[np.nan, 1.0], [0.0, 1.0]], "NaN", r"\(0, 0\)"),
        ([[0.5, np.inf], [0.0, 1.0]], "infinite", r"\(0, 1\)"),
        ([[0.5, -np.inf], [0.0, 1.0]], "infinite", r"\(0, 1\)"),
    ],
)
@pytest.mark.parametrize("fmt", [np.array, sp.csr_matrix])
def test_bad_probabilities(P, what, where, fmt):
    with pytest.raises(ValueError, match=rf"P has 1 {what} probabilities, first at \(row, col\) {where}"):
        make(P=fmt(np.array(P)))


def test_bad_probabilities_counts_all_of_them():
    P = np.array([[1.5, -0.25, -0.25], [-1.0, 2.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match=r"P has 3 negative probabilities, first at \(row, col\) \(0, 1\), \(0, 2\), \(1, 0\)"):
        make(P=P, rewards=[-1.0, -1.0, 0.0], terminal=[False, False, True])


@pytest.mark.parametrize("off", [2e-9, -2e-9, 1e-6, -0.5, 0.5])
def test_row_not_summing_to_one_is_rejected(off):
    P = np.array([[0.5, 0.5 + off], [0.0, 1.0]])
    with pytest.raises(ValueError, match=r"P is not row-stochastic: 1 rows do not sum to 1 \(tolerance 1e-09\), first: 0"):
        make(P=P)


def test_row_sum_error_lists_first_rows():
    P = np.array([[0.6, 0.6, 0.0], [0.0, 0.3, 0.3], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match=r"2 rows do not sum to 1 .*first: 0, 1 \(sums 1.2, 0.6\)"):
        make(P=P, rewards=[-1.0, -1.0, 0.0], terminal=[False, False, True])


def test_empty_row_is_rejected():
    P = sp.csr_matrix(np.array([[0.0, 0.0], [0.0, 1.0]]))
    with pytest.raises(ValueError, match=r"1 rows do not sum to 1.*first: 0 \(sums 0\)"):
        make(P=P)


@pytest.mark.parametrize("off", [1e-12, -1e-12, 9e-10, -9e-10])
def test_row_sum_within_tolerance_is_accepted(off):
    P = np.array([[0.5, 0.5 + off], [0.0, 1.0]])
    m = make(P=P)
    assert m.P[0, 1] == 0.5 + off  # taken as given, not renormalised


def test_duplicate_coo_entries_are_summed():
    P = sp.coo_matrix((np.array([0.25, 0.25, 0.5, 1.0]), (np.array([0, 0, 0, 1]), np.array([0, 0, 1, 1]))), shape=(2, 2))
    m = make(P=P)
    np.testing.assert_array_equal(m.P.toarray(), P2)
    np.testing.assert_array_equal(m.P_NN.toarray(), [[0.5]])


# ------------------------------------------------------------------ rewards
@pytest.mark.parametrize("rewards", [[0.0], [0.0, 0.0, 0.0], [[0.0], [0.0]], 0.0, None])
def test_rewards_shape(rewards):
    with pytest.raises(ValueError, match=r"rewards must have shape \(2,\)"):
        make(rewards=rewards)


def test_rewards_not_numbers():
    with pytest.raises(ValueError, match="rewards must be an array of numbers"):
        make(rewards=["a", "b"])


def test_rewards_nan():
    P = np.array([[0.5, 0.0, 0.5], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match=r"rewards are NaN in 2 states, first: 1, 2"):
        LMDP(P, [-1.0, np.nan, np.nan], [False, False, True])


def test_rewards_plus_inf():
    with pytest.raises(ValueError, match=r"rewards are \+inf in 1 states, first: 1"):
        make(rewards=[-1.0, np.inf])


def test_rewards_minus_inf_allowed_and_read_only():
    m = make(rewards=[-np.inf, 0.0])
    assert m.rewards[0] == -np.inf and m.q[0] == 0.0
    assert not m.rewards.flags.writeable


# ------------------------------------------------------------------ terminal
@pytest.mark.parametrize("terminal", [[False], [False, True, True], [[False, True]], None, True])
def test_terminal_shape(terminal):
    with pytest.raises(ValueError, match=r"terminal must be a boolean mask of shape \(2,\)"):
        make(terminal=terminal)


@pytest.mark.parametrize("terminal, error", [([0, 2], ValueError), ([0.5, 1.0], ValueError), (["no", "yes"], TypeError)])
def test_terminal_not_boolean(terminal, error):
    with pytest.raises(error, match=r"terminal must be a boolean mask \(True for terminal states\)"):
        make(terminal=terminal)


def test_terminal_as_zero_one_integers():
    m = make(terminal=np.array([0, 1]))
    assert m.terminal.dtype == bool and m.terminal.tolist() == [False, True]
    assert not m.terminal.flags.writeable


@pytest.mark.parametrize(
    "P",
    [
        [[0.5, 0.5], [0.5, 0.5]],  # terminal row leaks
        [[0.5, 0.5], [1.0, 0.0]],  # terminal row moves elsewhere with probability one
    ],
)
def test_terminal_row_not_absorbing(P):
    with pytest.raises(ValueError, match=r"terminal states must be absorbing \(P\[t, t\] = 1\): 1 are not, first: 1"):
        make(P=np.array(P))


def test_terminal_rows_not_absorbing_lists_them():
    P = np.array([[1.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5]])
    with pytest.raises(ValueError, match=r"2 are not, first: 1, 2"):
        LMDP(P, [0.0, 0.0, 0.0], [True, True, True])


# ------------------------------------------------------------------ transition rewards
def test_transition_rewards_outside_pattern():
    R = sp.csr_matrix(np.array([[0.0, 0.0], [0.3, 0.0]]))
    with pytest.raises(ValueError, match=r"transition_rewards has 1 entries where P is 0, first at \(row, col\) \(1, 0\)"):
        make(transition_rewards=R)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_transition_rewards_nan_or_plus_inf(bad):
    R = sp.csr_matrix(np.array([[bad, 0.1], [0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"transition_rewards has 1 NaN or \+inf entries"):
        make(transition_rewards=R)


def test_transition_rewards_shape():
    with pytest.raises(ValueError, match=r"transition_rewards has shape \(3, 3\), expected \(2, 2\)"):
        make(transition_rewards=sp.csr_matrix((3, 3)))


def test_transition_rewards_give_Lambda():
    R = sp.csr_matrix(np.array([[-1.0, 0.5], [0.0, 0.0]]))
    m = make(transition_rewards=R, temperature=2.0)
    np.testing.assert_allclose(m.Lambda.toarray(), [[0.5 * np.exp(-0.5), 0.5 * np.exp(0.25)], [0.0, 1.0]], rtol=1e-15)


# ------------------------------------------------------------------ singular systems
def _closed_class_model(n_extra=3, start=2):
    """0 -> terminal 1; states start..start+n_extra-1 form a closed cycle with reward 0."""
    n = start + n_extra
    P = np.zeros((n, n))
    P[0, 0], P[0, 1] = 0.5, 0.5
    P[1, 1] = 1.0
    cyc = list(range(start, n))
    for a, b in zip(cyc, cyc[1:] + cyc[:1]):
        P[a, b] = 1.0
    r = np.zeros(n)
    r[0] = -1.0
    term = np.zeros(n, bool)
    term[1] = True
    return P, r, term


def test_singular_closed_class_names_count_and_states():
    P, r, term = _closed_class_model(3)
    with pytest.raises(ValueError, match=r"singular system: a closed class of 3 non-terminal states with reward 0 .*first: 2, 3, 4"):
        LMDP(P, r, term)


def test_singular_closed_class_lists_first_five():
    P, r, term = _closed_class_model(7)
    with pytest.raises(ValueError, match=r"closed class of 7 non-terminal states .*first: 2, 3, 4, 5, 6;"):
        LMDP(P, r, term)


def test_singular_self_loop_in_the_middle():
    # 0 -> {1, 2}, 1 terminal, 2 stays at 2 forever with reward 0
    P = np.array([[0.0, 0.5, 0.5, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"closed class of 1 non-terminal states with reward 0 .*first: 2"):
        LMDP(sp.csr_matrix(P), [-1.0, 0.0, 0.0, -1.0], [False, True, False, False])


def test_closed_class_with_negative_reward_is_fine():
    P, r, term = _closed_class_model(3)
    r[2:] = -0.1
    m = LMDP(P, r, term)
    assert not m.reaches_terminal[2:].any() and m.reaches_terminal[:2].all()


def test_closed_class_leaking_into_minus_inf_state_is_fine():
    # 2 <-> 3 with reward 0, but 3 leaks into 4 whose reward is -inf: z = 0 there, not singular
    P = np.zeros((5, 5))
    P[0, 1] = 1.0
    P[1, 1] = 1.0
    P[2, 3] = 1.0
    P[3, 2], P[3, 4] = 0.5, 0.5
    P[4, 4] = 1.0
    r = [-1.0, 0.0, 0.0, 0.0, -np.inf]
    with pytest.raises(ValueError, match=r"closed class of 1 non-terminal states with reward 0 .*first: 4;"):
        LMDP(P, [-1.0, 0.0, 0.0, 0.0, 0.0], [False, True, False, False, False])
    m = LMDP(P, r, [False, True, False, False, False])
    assert m.reaches_terminal.tolist() == [True, True, False, False, False]


def test_positive_rewards_that_do_not_decay():
    # reaches the terminal, but q * P_00 = e^{0.1} * 0.99 > 1: the value is unbounded
    P = np.array([[0.99, 0.01], [0.0, 1.0]])
    with pytest.raises(ValueError, match=r"singular system: .*1 non-terminal states with rewards that do not decay.*first: 0"):
        LMDP(P, [0.1, 0.0], [False, True])
    LMDP(P, [0.001, 0.0], [False, True])  # e^{0.001} * 0.99 < 1: bounded


def test_positive_transition_reward_that_does_not_decay():
    P = np.array([[0.5, 0.5], [0.0, 1.0]])
    R = sp.csr_matrix(np.array([[1.0, 0.0], [0.0, 0.0]]))  # 0.5 e^1 > 1
    with pytest.raises(ValueError, match=r"singular system"):
        LMDP(P, [0.0, 0.0], [False, True], transition_rewards=R)


# ------------------------------------------------------------------ temperature
@pytest.mark.parametrize("tau", [0, 0.0, -1.0, np.nan, np.inf, -np.inf])
def test_bad_temperature_value(tau):
    with pytest.raises(ValueError, match=r"temperature must be a positive finite number"):
        make(temperature=tau)


@pytest.mark.parametrize("tau, error", [("abc", ValueError), (None, TypeError), ([1.0, 2.0], TypeError)])
def test_bad_temperature_type(tau, error):
    with pytest.raises(error, match=r"temperature must be a positive"):
        make(temperature=tau)


# ------------------------------------------------------------------ blocks (3.1.19)
@pytest.fixture
def five():
    #        0    1    2    3    4
    P = np.array([
        [0.1, 0.2, 0.3, 0.0, 0.4],
        [0.0, 1.0, 0.0, 0.0, 0.0],  # terminal
        [0.0, 0.0, 0.5, 0.25, 0.25],
        [0.6, 0.4, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 1.0],  # terminal
    ])
    r = np.array([-1.0, 2.0, -0.5, 0.0, -3.0])
    term = np.array([False, True, False, False, True])
    return P, r, term


@pytest.mark.parametrize("fmt", [np.array, sp.csr_matrix, sp.csc_matrix, sp.coo_matrix, lambda a: a.tolist()])
def test_blocks_against_hand_built_arrays(five, fmt):
    P, r, term = five
    tau = 0.5
    m = LMDP(fmt(P), r, term, temperature=tau)
    assert m.n_states == 5
    np.testing.assert_array_equal(m.N, [0, 2, 3])
    np.testing.assert_array_equal(m.T, [1, 4])
    assert sp.issparse(m.P_NN) and sp.issparse(m.P_NT)
    np.testing.assert_array_equal(m.P_NN.toarray(), [[0.1, 0.3, 0.0], [0.0, 0.5, 0.25], [0.6, 0.0, 0.0]])
    np.testing.assert_array_equal(m.P_NT.toarray(), [[0.2, 0.4], [0.0, 0.25], [0.4, 0.0]])
    np.testing.assert_allclose(m.q_N, [np.exp(-2.0), np.exp(-1.0), 1.0], rtol=1e-15)
    np.testing.assert_allclose(m.q_T, [np.exp(4.0), np.exp(-6.0)], rtol=1e-15)
    np.testing.assert_array_equal(m.P.toarray(), P)
    assert m.temperature == 0.5
    assert m.transition_rewards is None
    assert m.Lambda is m.P or np.array_equal(m.Lambda.toarray(), P)
    assert m.reaches_terminal.tolist() == [True] * 5


def test_model_copies_its_inputs(five):
    P, r, term = five
    Ps = sp.csr_matrix(P)
    m = LMDP(Ps, r, term)
    Ps.data[:] = 0.0
    r[:] = 7.0
    term[:] = False
    np.testing.assert_array_equal(m.P.toarray(), P)
    assert m.rewards[1] == 2.0
    assert m.terminal.tolist() == [False, True, False, False, True]


def test_repr_mentions_sizes(five):
    m = LMDP(*five)
    assert "n_states=5" in repr(m) and "n_terminal=2" in repr(m)


# ------------------------------------------------------------------ explicitly stored zeros
# (the pattern of P is where it is nonzero: a stored 0.0 is no transition)
def _csr(data, indices, indptr, n):
    return sp.csr_matrix((np.array(data, float), np.array(indices), np.array(indptr)), shape=(n, n))


def test_explicit_zero_in_terminal_row_is_still_absorbing():
    # row 1 stores (1, 0) = 0.0 and (1, 1) = 1.0
    P = _csr([0.5, 0.5, 0.0, 1.0], [0, 1, 0, 1], [0, 2, 4], 2)
    m = LMDP(P, [-1.0, 0.0], [False, True])
    np.testing.assert_array_equal(m.P.toarray(), P2)


def test_explicit_zero_edge_does_not_hide_a_singular_class():
    # 0 -> {1: .5, 2: .5}; 1 -> 1 (closed, reward 0) with a stored 0.0 to terminal 2
    P = _csr([0.5, 0.5, 1.0, 0.0, 1.0], [1, 2, 1, 2, 2], [0, 2, 4, 5], 3)
    with pytest.raises(ValueError, match=r"singular system: a closed class of 1 non-terminal states"):
        LMDP(P, [0.0, 0.0, 0.0], [False, False, True])


def test_explicit_zero_transition_reward_outside_pattern_is_ignored():
    R = _csr([0.0], [0], [0, 0, 1], 2)
    m = make(transition_rewards=R)
    np.testing.assert_array_equal(m.Lambda.toarray(), P2)


def test_explicit_zeros_in_transient_rows_change_nothing():
    from lmdp.solve import solve

    P = np.array([[0.2, 0.3, 0.5, 0.0], [0.0, 0.4, 0.0, 0.6], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    r = [-0.5, -1.0, 0.0, -0.2]
    term = [False, False, True, True]
    C = sp.csr_matrix(P)  # plus stored zeros at (1, 0) and (0, 3)
    rows = np.repeat(np.arange(4), np.diff(C.indptr))
    data = np.r_[C.data, 0.0, 0.0]
    ii = np.r_[rows, 1, 0]
    jj = np.r_[C.indices, 0, 3]
    Z = sp.csr_matrix((data, (ii, jj)), shape=(4, 4))
    assert Z.nnz == C.nnz + 2
    a, b = LMDP(P, r, term), LMDP(Z, r, term)
    assert b.P.nnz == C.nnz
    np.testing.assert_array_equal(b.P_NN.toarray(), a.P_NN.toarray())
    np.testing.assert_array_equal(solve(b).V, solve(a).V)
    np.testing.assert_array_equal(solve(b).policy.toarray(), solve(a).policy.toarray())


def test_complex_matrix_and_boolean_temperature_are_refused():
    with pytest.raises(ValueError, match="complex"):
        LMDP(np.array([[1 + 1j, 0], [0, 1]]), [-1.0, 0.0], [False, True])
    with pytest.raises(TypeError, match="temperature"):
        LMDP(np.eye(2), [-1.0, 0.0], [False, True], temperature=True)


@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_low_precision_P_is_accepted_at_its_precision(dtype):
    """Rows of 1/3 in float32 sum to 1.0000000298: within float32's precision, so accepted, and
    renormalised once in float64; the solution equals the float64 model's."""
    P64 = np.array([[1 / 3, 1 / 3, 1 / 3], [0, 1, 0], [0, 0, 1]])
    r, term = [-1.0, 0.0, -5.0], [False, True, True]
    m = LMDP(P64.astype(dtype), r, term)
    assert m.P.dtype == np.float64
    np.testing.assert_allclose(np.asarray(m.P.sum(axis=1)).ravel(), 1.0, rtol=0, atol=1e-15)
    from lmdp.solve import solve

    np.testing.assert_allclose(solve(m).V, solve(LMDP(P64, r, term)).V, rtol=1e-12)
    if dtype == np.float32:  # scipy.sparse has no float16
        np.testing.assert_array_equal(LMDP(sp.csr_matrix(P64.astype(dtype)), r, term).P.toarray(), m.P.toarray())


def test_low_precision_rows_that_really_do_not_sum_to_one_are_refused():
    P = np.array([[0.3, 0.3, 0.401], [0, 1, 0], [0, 0, 1]], dtype=np.float32)
    with pytest.raises(ValueError, match="not row-stochastic"):
        LMDP(P, [-1.0, 0.0, 0.0], [False, True, True])
    with pytest.raises(ValueError, match="not row-stochastic"):  # float64 keeps its 1e-9 tolerance
        LMDP(np.array([[0.5, 0.5 + 1e-8], [0.0, 1.0]]), [-1.0, 0.0], [False, True])


@pytest.mark.parametrize("temperature", [1e308, 1e300])
def test_a_temperature_that_loses_the_rewards_is_refused(temperature):
    P = np.array([[0.5, 0.5], [0.0, 1.0]])
    with pytest.raises(ValueError, match="temperature .* too large"):
        LMDP(P, [-1e-10, 0.0], [False, True], temperature=temperature)


def test_rewards_in_the_underflow_range_are_the_user_s_own():
    P = np.array([[0.5, 0.5], [0.0, 1.0]])
    LMDP(P, [-5e-324, 0.0], [False, True], temperature=2.0)  # already subnormal: nothing lost by dividing
