"""MarkovChain (essay section 2.1): known chains, dense brute-force references, error paths."""

from __future__ import annotations

from math import gcd

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given
from hypothesis import strategies as st

from lmdp.markov import MarkovChain

FORMATS = {
    "dense": np.array,
    "list": lambda M: np.asarray(M).tolist(),
    "csr": sp.csr_matrix,
    "csc": sp.csc_matrix,
    "coo": sp.coo_matrix,
}

CYCLE3 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])

# {0, 1} closed and aperiodic, {2, 3} closed with period 2, 4 transient (to 0 or 2, or stays)
REDUCIBLE = np.array(
    [
        [0.5, 0.5, 0.0, 0.0, 0.0],
        [0.3, 0.7, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0, 0.0, 0.0],
        [0.25, 0.0, 0.25, 0.0, 0.5],
    ]
)

# hitting 2: m0 = 1 + m0/2 + m1/2, m1 = 1 + m0/4 + m1/2  =>  m = (8, 6, 0); 3 falls into 4 half the time
PASSAGE = np.array(
    [
        [0.5, 0.5, 0.0, 0.0, 0.0],
        [0.25, 0.5, 0.25, 0.0, 0.0],
        [0.0, 0.5, 0.5, 0.0, 0.0],
        [0.0, 0.0, 0.5, 0.0, 0.5],
        [0.0, 0.0, 0.0, 0.0, 1.0],
    ]
)


def biased_cycle(p: float) -> np.ndarray:
    """Clockwise with probability p, anticlockwise with 1 - p: doubly stochastic."""
    return p * np.roll(np.eye(3), 1, axis=1) + (1 - p) * np.roll(np.eye(3), -1, axis=1)


def birth_death(n: int, up: float, down: float) -> np.ndarray:
    P = np.zeros((n, n))
    i = np.arange(n - 1)
    P[i, i + 1] = up
    P[i + 1, i] = down
    P[np.arange(n), np.arange(n)] = 1.0 - P.sum(axis=1)
    return P


def grid_adjacency(rows: int, cols: int) -> np.ndarray:
    n = rows * cols
    A = np.zeros((n, n))
    for r in range(rows):
        for c in range(cols):
            s = r * cols + c
            if c + 1 < cols:
                A[s, s + 1] = A[s + 1, s] = 1
            if r + 1 < rows:
                A[s, s + cols] = A[s + cols, s] = 1
    return A


# ---------------------------------------------------------------------- dense brute-force references
def reach(P: np.ndarray) -> np.ndarray:
    """reach[i, j]: j is accessible from i in k >= 0 steps."""
    R = np.eye(len(P), dtype=bool) | (P > 0)
    for _ in range(len(P)):
        R = (R.astype(int) @ R.astype(int)) > 0
    return R


def ref_classes(P: np.ndarray) -> tuple[list[list[int]], list[list[int]]]:
    R = reach(P)
    C = R & R.T
    classes = sorted({tuple(np.flatnonzero(C[i])) for i in range(len(P))})
    closed = [c for c in classes if set(np.flatnonzero(R[c[0]])) <= set(c)]
    return [list(c) for c in classes], [list(c) for c in closed]


def ref_period(P: np.ndarray, i: int) -> int:
    """gcd of return times k <= 4n (enough: closed walks through i cover every cycle of its class)."""
    B = (P > 0).astype(int)
    M = np.eye(len(P), dtype=int)
    g = 0
    for k in range(1, 4 * len(P) + 1):
        M = ((M @ B) > 0).astype(int)
        if M[i, i]:
            g = gcd(g, k)
    return g


def ref_passage(P: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Hitting probabilities h by a dense solve; m = inf where h < 1, else (I - P_FF) m = 1."""
    can = reach(P)[:, A].any(axis=1)
    h = A.astype(float)
    Rs = np.flatnonzero(~A & can)
    if Rs.size:
        h[Rs] = np.linalg.solve(np.eye(Rs.size) - P[np.ix_(Rs, Rs)], P[np.ix_(Rs, np.flatnonzero(A))].sum(axis=1))
    m = np.where(A, 0.0, np.inf)
    F = np.flatnonzero(~A & (h > 1 - 1e-10))
    if F.size:
        m[F] = np.linalg.solve(np.eye(F.size) - P[np.ix_(F, F)], np.ones(F.size))
    assert np.all(np.isfinite(m) | (h < 1 - 1e-6))  # no borderline cases
    return m


# ---------------------------------------------------------------------- strategies
@st.composite
def chains(draw, *, irreducible: bool, min_states: int = 1, max_states: int = 6):
    """Random sparse chains: up to 3 random successors per row (+ a Hamiltonian cycle if irreducible).

    Weights in [0.2, 1] keep every positive probability above 0.06 so that the float references
    separate "reached surely" from "maybe never".
    """
    n = draw(st.integers(min_states, max_states))
    P = np.zeros((n, n))
    succ = [set(draw(st.lists(st.integers(0, n - 1), min_size=0 if irreducible else 1, max_size=3))) for _ in range(n)]
    if irreducible:
        perm = draw(st.permutations(range(n)))
        for k in range(n):
            succ[perm[k]].add(perm[(k + 1) % n])
    for i, targets in enumerate(succ):
        t = sorted(targets)
        w = np.array(draw(st.lists(st.floats(0.2, 1.0), min_size=len(t), max_size=len(t))))
        P[i, t] = w / w.sum()
    fmt = draw(st.sampled_from(["dense", "csr", "csc", "coo"]))
    return P, FORMATS[fmt](P)


# ---------------------------------------------------------------------- periodic 3-cycle
@pytest.mark.parametrize("fmt", FORMATS)
def test_three_cycle(fmt):
    mc = MarkovChain(FORMATS[fmt](CYCLE3))
    assert mc.n_states == 3
    assert mc.is_irreducible
    assert mc.period() == 3
    assert [mc.period(i) for i in range(3)] == [3, 3, 3]
    assert not mc.is_aperiodic
    assert not mc.is_ergodic
    np.testing.assert_allclose(mc.stationary_distribution(), [1 / 3] * 3, rtol=0, atol=1e-15)
    np.testing.assert_allclose(mc.mean_recurrence_times(), [3.0, 3.0, 3.0], rtol=1e-14)
    np.testing.assert_array_equal(mc.mean_first_passage_times(0), [0.0, 2.0, 1.0])
    assert mc.is_reversible() is False  # flow 1/3 on 0 -> 1, none back


def test_three_cycle_distribution_does_not_converge():
    mc = MarkovChain(CYCLE3)
    np.testing.assert_array_equal(mc.distribution(0, 0), [1, 0, 0])
    np.testing.assert_array_equal(mc.distribution(0, 1), [0, 1, 0])
    np.testing.assert_array_equal(mc.distribution(0, 299), [0, 0, 1])
    np.testing.assert_array_equal(mc.distribution(np.array([0.5, 0.5, 0.0]), 2), [0.5, 0.0, 0.5])


@pytest.mark.parametrize("k", [2, 4, 5])
def test_period_of_a_cycle_of_length_k(k):
    assert MarkovChain(np.roll(np.eye(k), 1, axis=1)).period() == k


def test_period_is_gcd_of_cycle_lengths():
    # cycles 0-1-2-3-0 (4) and 0-4-5-6-7-8-0 (6): period 2; add a 3-cycle 0-9-10-0: period 1
    def chain(cycles):
        n = 1 + sum(cycles)
        P = np.zeros((n, n))
        nxt = 1
        for length in cycles:
            path = [0, *range(nxt, nxt + length - 1), 0]
            nxt += length - 1
            for a, b in zip(path, path[1:]):
                P[a, b] = 1.0
        P[0] /= P[0].sum()
        return P[: nxt, : nxt]

    assert MarkovChain(chain([4, 6])).period() == 2
    assert MarkovChain(chain([4, 6, 3])).period() == 1
    assert MarkovChain(chain([6, 9])).period() == 3


# ---------------------------------------------------------------------- reducible chains
def test_reducible_classes():
    mc = MarkovChain(sp.csr_matrix(REDUCIBLE))
    assert [c.tolist() for c in mc.communicating_classes()] == [[0, 1], [2, 3], [4]]
    assert [c.tolist() for c in mc.closed_classes()] == [[0, 1], [2, 3]]
    assert mc.transient_states.tolist() == [4]
    assert not mc.is_irreducible
    assert not mc.is_ergodic
    assert [mc.period(i) for i in range(5)] == [1, 1, 2, 2, 1]  # 4 has a self-loop
    assert not mc.is_aperiodic  # {2, 3} has period 2


def test_reducible_stationary_distributions():
    mc = MarkovChain(REDUCIBLE)
    with pytest.raises(ValueError, match=r"P is reducible with 2 closed classes, so the stationary distribution is not "
                                         r"unique; use stationary_distributions\(\) .*first states: 0, 2"):
        mc.stationary_distribution()
    # {0, 1} is the two-state chain with a = 0.5, b = 0.3: (b, a) / (a + b)
    np.testing.assert_allclose(
        mc.stationary_distributions(),
        [[0.375, 0.625, 0, 0, 0], [0, 0, 0.5, 0.5, 0]],
        rtol=0,
        atol=1e-15,
    )
    with pytest.raises(ValueError, match=r"2 closed classes"):
        mc.is_reversible()


def test_reducible_recurrence_and_passage():
    mc = MarkovChain(REDUCIBLE)
    np.testing.assert_allclose(mc.mean_recurrence_times(), [1 / 0.375, 1 / 0.625, 2, 2, np.inf], rtol=1e-14)
    # 4 falls into {2, 3} with probability 1/2 before reaching {0, 1}
    np.testing.assert_array_equal(mc.mean_first_passage_times([0, 1]), [0, 0, np.inf, np.inf, np.inf])
    # leaving 4 is geometric with success probability 1/2
    np.testing.assert_allclose(mc.mean_first_passage_times([0, 1, 2, 3]), [0, 0, 0, 0, 2], rtol=1e-14)


def test_single_closed_class_with_transient_states_has_a_unique_pi():
    mc = MarkovChain([[0.5, 0.5, 0.0], [0.0, 0.2, 0.8], [0.0, 0.6, 0.4]])
    assert not mc.is_irreducible
    assert mc.transient_states.tolist() == [0]
    np.testing.assert_allclose(mc.stationary_distribution(), [0, 6 / 14, 8 / 14], rtol=1e-14, atol=0)
    assert mc.stationary_distribution()[0] == 0.0
    np.testing.assert_allclose(mc.mean_recurrence_times(), [np.inf, 14 / 6, 14 / 8], rtol=1e-14)
    assert mc.is_reversible()  # the closed part is a two-state chain; the transient state carries no flow


def test_state_that_never_returns_has_period_zero():
    mc = MarkovChain([[0.0, 1.0], [0.0, 1.0]])
    assert [mc.period(0), mc.period(1)] == [0, 1]
    assert mc.is_aperiodic  # only states that can return count
    # a transient class of period 2 makes the chain periodic (definition 2.1.2: all states)
    mc = MarkovChain([[0.0, 0.5, 0.5], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert [mc.period(i) for i in range(3)] == [2, 2, 1]
    assert not mc.is_aperiodic


def test_explicit_zeros_are_not_edges():
    # row 0 stores an explicit zero at (0, 1): 0 must still be a closed class on its own
    P = sp.csr_matrix((np.array([1.0, 0.0, 0.5, 0.5]), np.array([0, 1, 0, 1]), np.array([0, 2, 4])), shape=(2, 2))
    mc = MarkovChain(P)
    assert [c.tolist() for c in mc.closed_classes()] == [[0]]
    np.testing.assert_array_equal(mc.stationary_distribution(), [1.0, 0.0])


# ---------------------------------------------------------------------- reversibility
def test_birth_death_chain_is_reversible():
    up, down = 0.3, 0.5
    mc = MarkovChain(sp.csr_matrix(birth_death(6, up, down)))
    pi = (up / down) ** np.arange(6)
    np.testing.assert_allclose(mc.stationary_distribution(), pi / pi.sum(), rtol=1e-13)
    assert mc.is_reversible()
    assert mc.is_ergodic


def test_biased_cycle_is_not_reversible():
    mc = MarkovChain(biased_cycle(0.7))
    np.testing.assert_allclose(mc.stationary_distribution(), [1 / 3] * 3, rtol=1e-14)
    assert mc.is_irreducible and mc.period() == 1 and mc.is_ergodic  # cycles of length 2 and 3
    assert not mc.is_reversible()
    assert mc.is_reversible(tol=0.14)  # |pi_i p_ij - pi_j p_ji| = 0.4 / 3
    assert not mc.is_reversible(tol=0.13)
    assert MarkovChain(biased_cycle(0.5)).is_reversible()


# ---------------------------------------------------------------------- two states
@pytest.mark.parametrize("a, b", [(0.3, 0.1), (1.0, 1.0), (0.01, 0.99), (1e-6, 2e-6)])
def test_two_state_chain(a, b):
    P = np.array([[1 - a, a], [b, 1 - b]])
    mc = MarkovChain(P)
    np.testing.assert_allclose(mc.stationary_distribution(), [b / (a + b), a / (a + b)], rtol=1e-12)
    np.testing.assert_allclose(mc.mean_recurrence_times(), [(a + b) / b, (a + b) / a], rtol=1e-12)
    np.testing.assert_allclose(mc.mean_first_passage_times(1), [1 / a, 0.0], rtol=1e-12)
    for lam in ([1.0, 0.0], [0.2, 0.8]):
        for n in (0, 1, 2, 7, 40):
            np.testing.assert_allclose(
                mc.distribution(np.array(lam), n), np.array(lam) @ np.linalg.matrix_power(P, n), rtol=1e-12, atol=1e-15
            )
    np.testing.assert_allclose(mc.distribution(1, 5), np.linalg.matrix_power(P, 5)[1], rtol=1e-12)


def test_distribution_does_not_modify_the_initial_vector():
    lam = np.array([0.2, 0.8])
    MarkovChain([[0.5, 0.5], [0.1, 0.9]]).distribution(lam, 3)
    np.testing.assert_array_equal(lam, [0.2, 0.8])


# ---------------------------------------------------------------------- lazy random walk on a grid
def test_lazy_walk_on_grid():
    A = grid_adjacency(3, 4)
    deg = A.sum(axis=1)
    walk = A / deg[:, None]
    lazy = MarkovChain(sp.csr_matrix(0.5 * (np.eye(12) + walk)))
    assert lazy.is_irreducible and lazy.is_aperiodic and lazy.is_ergodic
    assert lazy.period() == 1
    assert lazy.is_reversible()
    pi = lazy.stationary_distribution()
    np.testing.assert_allclose(pi, deg / deg.sum(), rtol=1e-13)
    np.testing.assert_allclose(lazy.mean_recurrence_times(), deg.sum() / deg, rtol=1e-12)
    np.testing.assert_allclose(lazy.distribution(0, 400), pi, atol=1e-12)  # ergodic: converges to pi

    plain = MarkovChain(sp.csr_matrix(walk))  # a grid is bipartite
    assert plain.is_irreducible and plain.period() == 2 and not plain.is_aperiodic and not plain.is_ergodic
    np.testing.assert_allclose(plain.stationary_distribution(), deg / deg.sum(), rtol=1e-13)
    assert plain.is_reversible()


# ---------------------------------------------------------------------- mean first passage times
@pytest.mark.parametrize("target", [2, np.int64(2), [2], np.array([2, 2]), np.arange(5) == 2])
def test_mean_first_passage_hand_computed(target):
    m = MarkovChain(PASSAGE).mean_first_passage_times(target)
    np.testing.assert_allclose(m, [8.0, 6.0, 0.0, np.inf, np.inf], rtol=1e-13)


def test_mean_first_passage_to_a_set():
    m = MarkovChain(PASSAGE).mean_first_passage_times([2, 4])
    np.testing.assert_allclose(m, [8.0, 6.0, 0.0, 1.0, 0.0], rtol=1e-13)
    m = MarkovChain(PASSAGE).mean_first_passage_times(np.ones(5, dtype=bool))
    np.testing.assert_array_equal(m, np.zeros(5))


# ---------------------------------------------------------------------- properties of random chains
@given(chains(irreducible=True))
def test_random_irreducible_chain(case):
    P, Pin = case
    mc = MarkovChain(Pin)
    n = len(P)
    assert mc.is_irreducible
    pi = mc.stationary_distribution()
    assert pi.shape == (n,)
    assert np.all(pi > 0)
    assert abs(pi.sum() - 1.0) <= 1e-14
    assert np.max(np.abs(pi @ P - pi)) <= 1e-12
    # Kac: M_i = 1 + sum_j p_ij m_ji
    M = mc.mean_recurrence_times()
    np.testing.assert_allclose(M, 1.0 / pi, rtol=1e-13)
    kac = np.array([1.0 + P[i] @ mc.mean_first_passage_times(i) for i in range(n)])
    np.testing.assert_allclose(M, kac, rtol=1e-9)
    assert mc.period() == ref_period(P, 0)
    assert mc.is_ergodic == (mc.period() == 1)
    F = pi[:, None] * P
    assert mc.is_reversible() == bool(np.abs(F - F.T).max() <= 1e-10)


@given(chains(irreducible=False))
def test_random_chain_against_brute_force(case):
    P, Pin = case
    mc = MarkovChain(Pin)
    n = len(P)
    classes, closed = ref_classes(P)
    assert [c.tolist() for c in mc.communicating_classes()] == classes
    assert [c.tolist() for c in mc.closed_classes()] == closed
    assert mc.transient_states.tolist() == sorted(set(range(n)) - {i for c in closed for i in c})
    assert mc.is_irreducible == (len(classes) == 1)
    periods = [ref_period(P, i) for i in range(n)]
    assert [mc.period(i) for i in range(n)] == periods
    assert mc.is_aperiodic == all(p == 1 for p in periods if p > 0)

    S = mc.stationary_distributions()
    assert S.shape == (len(closed), n)
    for row, members in zip(S, closed):
        assert np.max(np.abs(row @ P - row)) <= 1e-12
        assert abs(row.sum() - 1.0) <= 1e-14
        assert np.all(row[members] > 0)
        assert np.all(np.delete(row, members) == 0)
    if len(closed) == 1:
        np.testing.assert_array_equal(mc.stationary_distribution(), S[0])
    else:
        with pytest.raises(ValueError, match=rf"P is reducible with {len(closed)} closed classes"):
            mc.stationary_distribution()

    # Kac, with infinite recurrence times on transient states
    M = mc.mean_recurrence_times()
    assert np.all(np.isinf(M) == np.isin(np.arange(n), mc.transient_states))
    for i in range(n):
        m = mc.mean_first_passage_times(i)
        np.testing.assert_allclose(m, ref_passage(P, np.arange(n) == i), rtol=1e-9)
        with np.errstate(invalid="ignore"):
            kac = 1.0 + np.sum(np.where(P[i] > 0, P[i] * m, 0.0))
        np.testing.assert_allclose(M[i], kac, rtol=1e-9)


@given(chains(irreducible=False), st.data())
def test_random_passage_to_sets(case, data):
    P, Pin = case
    n = len(P)
    A = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    if not A.any():
        A[data.draw(st.integers(0, n - 1))] = True
    mc = MarkovChain(Pin)
    np.testing.assert_allclose(mc.mean_first_passage_times(A), ref_passage(P, A), rtol=1e-9)
    np.testing.assert_allclose(mc.mean_first_passage_times(np.flatnonzero(A)), ref_passage(P, A), rtol=1e-9)


@given(chains(irreducible=False), st.integers(0, 12), st.data())
def test_random_distribution_against_matrix_power(case, steps, data):
    P, Pin = case
    n = len(P)
    w = np.array(data.draw(st.lists(st.floats(0.0, 1.0), min_size=n, max_size=n))) + 1e-3
    lam = w / w.sum()
    mc = MarkovChain(Pin)
    expected = lam @ np.linalg.matrix_power(P, steps)
    np.testing.assert_allclose(mc.distribution(lam, steps), expected, rtol=1e-12, atol=1e-15)
    i = data.draw(st.integers(0, n - 1))
    np.testing.assert_allclose(mc.distribution(i, steps), np.linalg.matrix_power(P, steps)[i], rtol=1e-12, atol=1e-15)


def test_larger_sparse_chain_is_accurate():
    # a ring of 2000 states with random forward/backward/stay probabilities plus a few random chords
    rng = np.random.default_rng(0)
    n = 2000
    i = np.arange(n)
    w = rng.uniform(0.1, 1.0, size=(n, 4))
    chords = rng.integers(0, n, size=n)
    rows = np.repeat(i, 4)
    cols = np.stack([(i + 1) % n, (i - 1) % n, i, chords], axis=1).ravel()
    P = sp.csr_matrix((w.ravel(), (rows, cols)), shape=(n, n))
    P = sp.diags(1.0 / np.asarray(P.sum(axis=1)).ravel()) @ P
    mc = MarkovChain(P)
    pi = mc.stationary_distribution()
    assert mc.is_ergodic
    assert np.max(np.abs(P.T @ pi - pi)) <= 1e-15
    assert abs(pi.sum() - 1) <= 1e-13


# ---------------------------------------------------------------------- validation of P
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
        MarkovChain(P)


@pytest.mark.parametrize(
    "P, what, where",
    [
        ([[1.5, -0.5], [0.0, 1.0]], "1 negative", r"\(0, 1\)"),
        ([[1.0, 0.0], [-0.25, 1.25]], "1 negative", r"\(1, 0\)"),
        ([[np.nan, 1.0], [0.0, 1.0]], "1 NaN", r"\(0, 0\)"),
        ([[0.5, 0.5], [np.nan, np.nan]], "2 NaN", r"\(1, 0\), \(1, 1\)"),
        ([[0.5, np.inf], [0.0, 1.0]], "1 infinite", r"\(0, 1\)"),
        ([[0.5, 0.5], [-np.inf, 1.0]], "1 infinite", r"\(1, 0\)"),
    ],
)
@pytest.mark.parametrize("fmt", ["dense", "csr", "coo"])
def test_bad_probabilities(P, what, where, fmt):
    with pytest.raises(ValueError, match=rf"P has {what} probabilities, first at \(row, col\) {where}"):
        MarkovChain(FORMATS[fmt](np.array(P)))


@pytest.mark.parametrize("fmt", ["dense", "csr"])
def test_rows_not_summing_to_one(fmt):
    P = np.eye(8)
    P[3] = [0.5, 0.4, 0, 0, 0, 0, 0, 0]
    P[7] = 0.0  # an empty row
    P[5, 5] = 1 + 2e-9
    with pytest.raises(
        ValueError,
        match=r"P is not row-stochastic: 3 rows do not sum to 1 \(tolerance 1e-09\), first: 3, 5, 7 "
        r"\(sums 0\.9, 1\.000000002, 0\)",
    ):
        MarkovChain(FORMATS[fmt](P))


def test_row_sums_within_tolerance_are_accepted():
    P = np.eye(3)
    P[1, 1] = 1 + 5e-10
    P[2, 2] = 1 - 5e-10
    assert MarkovChain(P).n_states == 3


# ---------------------------------------------------------------------- validation of arguments
@pytest.mark.parametrize(
    "initial, match",
    [
        (3, r"initial state 3 is out of range for a chain with 3 states"),
        (-1, r"initial state -1 is out of range"),
        (1.0, r"initial must be a state index or a probability vector of shape \(3,\), got 1\.0"),
        (True, r"initial must be a state index or a probability vector"),
        ([0.5, 0.5], r"initial must be a state index or a probability vector of shape \(3,\), got shape \(2,\)"),
        (np.ones((1, 3)) / 3, r"got shape \(1, 3\)"),
        (["a", "b", "c"], r"initial must be a state index or a probability vector of numbers"),
        ([0.5, np.nan, 0.5], r"initial has 1 NaN entries, first: 1"),
        ([np.inf, 0.0, 0.0], r"initial has 1 infinite entries, first: 0"),
        ([1.5, -0.25, -0.25], r"initial has 2 negative entries, first: 1, 2"),
        ([0.5, 0.4, 0.0], r"initial does not sum to 1 \(tolerance 1e-09\): sum 0\.9"),
    ],
)
def test_bad_initial(initial, match):
    scalar = isinstance(initial, (bool, float))  # neither an integer state nor a vector: a wrong type
    with pytest.raises(TypeError if scalar else ValueError, match=match):
        MarkovChain(CYCLE3).distribution(initial, 1)


@pytest.mark.parametrize("n, error", [(-1, ValueError), (1.5, TypeError), (2.0, TypeError), (None, TypeError),
                                      (True, TypeError), ("3", TypeError)])
def test_bad_number_of_steps(n, error):
    with pytest.raises(error, match=r"n must be a non-negative integer number of steps"):
        MarkovChain(CYCLE3).distribution(0, n)


def test_bad_period_arguments():
    with pytest.raises(ValueError, match=r"P is reducible \(3 communicating classes\) .* pass state="):
        MarkovChain(REDUCIBLE).period()
    with pytest.raises(ValueError, match=r"state 5 is out of range for a chain with 5 states"):
        MarkovChain(REDUCIBLE).period(5)
    with pytest.raises(TypeError, match=r"state must be an integer state index, got 1\.0"):
        MarkovChain(REDUCIBLE).period(1.0)


@pytest.mark.parametrize(
    "target, match",
    [
        ([], r"target is empty"),
        (np.zeros(5, dtype=bool), r"target is empty"),
        (5, r"target 5 is out of range for a chain with 5 states"),
        ([0, 7, -1], r"target has 2 states out of range for a chain with 5 states, first: 7, -1"),
        (np.ones(4, dtype=bool), r"target mask must have shape \(5,\), got shape \(4,\)"),
        ([0.5], r"target must be a state, a list of states or a boolean mask"),
        ([[0, 1]], r"target must be a state, a list of states or a boolean mask"),
        (True, r"target must be a state, a list of states or a boolean mask"),
    ],
)
def test_bad_target(target, match):
    with pytest.raises(ValueError, match=match):
        MarkovChain(PASSAGE).mean_first_passage_times(target)


@pytest.mark.parametrize("tol, error", [(-1e-3, ValueError), (np.nan, ValueError), ("x", ValueError), (None, TypeError)])
def test_bad_tolerance(tol, error):
    with pytest.raises(error, match=r"tol must be a non-negative number"):
        MarkovChain(CYCLE3).is_reversible(tol)


def test_repr():
    assert repr(MarkovChain(REDUCIBLE)) == "MarkovChain(n_states=5, nnz=9, n_classes=3, n_closed=2)"
