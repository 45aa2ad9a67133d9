"""Tests of MAXQ-Q on Taxi (Dietterich 2000; essay 2.4.2): the task graph, the exact decomposition, learning.

The flat baseline is tested in test_flatq.py, the Figure 2.4 experiment in tests/experiments/test_taxi.py."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from lmdp.domains.taxi import IN_TAXI, LANDMARKS
from lmdp.learning.maxq import (
    maxq_dynamic_programming,
    maxq_greedy_returns,
    maxq_q_learning,
    maxq_value,
)
from lmdp.learning.flatq import flat_q_learning
from lmdp.learning.taskgraph import TAXI_NODES, taxi_hierarchy
from lmdp.planning import value_iteration

MOVES = ((1, 0), (-1, 0), (0, 1), (0, -1))


@pytest.fixture(scope="module")
def learned(taxi):
    return maxq_q_learning(taxi, episodes=1000, rng=0)


def nav_distance(taxi):
    """Shortest number of moves from every cell to every landmark, by BFS on the taxi's own move table."""
    step = {}
    for r in range(5):
        for c in range(5):
            s = taxi.encode(r, c, 0, 1)
            step[(r, c)] = [taxi.decode(int(taxi.next_states[s, a]))[:2] for a in range(4)]
    out = {}
    for lm in LANDMARKS:
        dist = {lm: 0}
        todo = deque([lm])
        while todo:  # reverse BFS: predecessors of x
            x = todo.popleft()
            for cell, succ in step.items():
                if cell not in dist and x in succ:
                    dist[cell] = dist[x] + 1
                    todo.append(cell)
        out[lm] = dist
    return out


# ---------------------------------------------------------------------------- the exact decomposition
def test_decomposition_by_hand_equals_flat_optimum(taxi, V_star):
    """Recursive optimality by hand: Navigate(t) costs its shortest path, Get = navigate to the passenger and
    pick up, Put = navigate to the destination and put down, Root = Get then Put; V(Root) = V* everywhere."""
    d = nav_distance(taxi)
    tables = maxq_dynamic_programming(taxi)
    for s in np.flatnonzero(~taxi.terminal):
        s = int(s)
        r, c, p, dest = taxi.decode(s)
        if p == IN_TAXI:
            v_get, v_put = 0.0, 20.0 - d[LANDMARKS[dest]][(r, c)]
        else:
            v_get = -d[LANDMARKS[p]][(r, c)] - 1.0
            v_put = 20.0 - d[LANDMARKS[dest]][LANDMARKS[p]]
            assert maxq_value(tables, s, "get") == v_get
            # C(Root, s, Get) is the value of Put from where Get leaves the taxi
            assert tables.C[TAXI_NODES.index("root"), s, 0] == v_put
        assert maxq_value(tables, s) == v_get + v_put == V_star[s], taxi.decode(s)
        for t, lm in enumerate(LANDMARKS):
            if (r, c) != lm:
                assert maxq_value(tables, s, f"navigate({'RGYB'[t]})") == -d[lm][(r, c)]


def test_dynamic_programming_matches_value_iteration_vectorised(taxi, V_star):
    live = np.flatnonzero(~taxi.terminal)
    for abstraction in (False, True):
        v = maxq_value(maxq_dynamic_programming(taxi, abstraction=abstraction), live)
        np.testing.assert_array_equal(v, V_star[live])
    g = 0.9
    Vg = value_iteration(taxi.to_mdp(discount=g)).V
    np.testing.assert_allclose(maxq_value(maxq_dynamic_programming(taxi, discount=g), live), Vg[live], atol=1e-9)
    # the greedy hierarchical policy of the exact tables is optimal from every start
    ret, ok = maxq_greedy_returns(maxq_dynamic_programming(taxi), taxi)
    assert ok.all()
    np.testing.assert_array_equal(ret, V_star[taxi.initial_states()])


def test_hierarchy_structure(taxi):
    h = taxi_hierarchy(taxi)
    assert h.names[h.root] == "root" and h.n_nodes == 13
    kids = lambda name: [h.names[j] for j in h.children[h.names.index(name), :h.n_children[h.names.index(name)]]]
    assert kids("root") == ["get", "put"]
    assert kids("get") == ["navigate(R)", "navigate(G)", "navigate(Y)", "navigate(B)", "pickup"]
    assert kids("put")[-1] == "putdown" and kids("navigate(Y)") == ["south", "north", "east", "west"]
    _, _, p, _ = taxi.decode(np.arange(500))
    assert np.array_equal(h.terminated[h.names.index("get")], (p == IN_TAXI) | taxi.terminal)
    assert np.array_equal(h.terminated[h.names.index("put")], p != IN_TAXI)
    s = taxi.encode(4, 0, 1, 2)
    assert h.terminated[h.names.index("navigate(Y)"), s] and not h.terminated[h.names.index("navigate(R)"), s]


# ---------------------------------------------------------------------------- MAXQ-Q learning
def test_maxq_q_learning_reaches_the_optimum(taxi, V_star, learned):
    """Tolerance: after 1,000 episodes (seed 0) the greedy hierarchical policy is optimal from at least 98% of the
    300 starts and its mean return is within 0.2 of the optimum 7.93; the learned V(Root, s) is within 0.5 of V*
    on 95% of the starts."""
    init = taxi.initial_states()
    ret, ok = maxq_greedy_returns(learned, taxi)
    assert (ret == V_star[init]).mean() >= 0.98
    assert ret.mean() >= V_star[init].mean() - 0.2
    assert ok.mean() >= 0.98
    err = np.abs(maxq_value(learned, init) - V_star[init])
    assert np.quantile(err, 0.95) < 0.5
    # the last episodes (epsilon about 0.01) are close to optimal too
    assert learned.returns[-200:].mean() > V_star[init].mean() - 1.5
    assert learned.returns[:20].mean() < 0  # and the first ones were not
    assert learned.seconds < 5.0
    assert learned.params["episodes"] == 1000 and learned.params["seed"] == 0


def test_maxq_q_learning_is_reproducible(taxi, learned):
    again = maxq_q_learning(taxi, episodes=1000, rng=0)
    np.testing.assert_array_equal(again.returns, learned.returns)
    np.testing.assert_array_equal(again.steps, learned.steps)
    np.testing.assert_array_equal(again.tables.C, learned.tables.C)
    other = maxq_q_learning(taxi, episodes=1000, rng=1)
    assert not np.array_equal(other.steps, learned.steps)


def test_learned_tables_respect_the_abstraction(taxi, learned):
    C = learned.tables.C
    nav = TAXI_NODES.index("navigate(G)")
    a, b = taxi.encode(2, 2, 0, 1), taxi.encode(2, 2, 3, 2)  # same taxi cell, other passenger and destination
    np.testing.assert_array_equal(C[nav, a], C[nav, b])
    root = TAXI_NODES.index("root")
    a, b = taxi.encode(0, 3, 2, 1), taxi.encode(4, 4, 2, 1)  # C(Root, ., Get) ignores the taxi cell
    assert C[root, a, 0] == C[root, b, 0]
    assert (C[root, :, 1] == 0).all()  # Put ends Root
    full = maxq_q_learning(taxi, episodes=50, rng=0, abstraction=False)
    assert full.params["abstraction"] is False
    assert np.unique(full.tables.C[nav, :, 0]).size > 25  # no sharing without the abstraction


def test_completion_updates_cover_every_state_of_the_child(taxi):
    """Table 4 updates C(i, x, a) at every state x the child a visited, not only where it started: after 20
    episodes without abstraction, C(Root, ., Get) has been moved at more states than there were Get runs."""
    res = maxq_q_learning(taxi, episodes=20, rng=0, abstraction=False)
    assert np.count_nonzero(res.tables.C[TAXI_NODES.index("root"), :, 0]) > 20


def test_maxq_value_forms(taxi, learned):
    s = int(taxi.initial_states()[7])
    v = maxq_value(learned, s)
    assert isinstance(v, float)
    assert v == maxq_value(learned.tables, s) == learned.tables.node_values(s)[-1]
    assert v == pytest.approx(learned.tables.q("root", s).max())
    arr = maxq_value(learned, np.array([[s, s]]))
    assert arr.shape == (1, 2) and np.all(arr == v)
    assert maxq_value(learned, int(np.flatnonzero(taxi.terminal)[0])) == 0.0
    with pytest.raises(ValueError):
        maxq_value(learned, 500)
    with pytest.raises(ValueError):
        maxq_value(learned, s, "fly")
    with pytest.raises(ValueError):
        learned.tables.q("north", s)


@pytest.mark.parametrize("kw", [dict(alpha=0.0), dict(alpha=1.5), dict(episodes=0), dict(epsilon=2.0),
                                dict(discount=0.0), dict(max_steps=0), dict(episodes=10.0)])
def test_parameters_are_checked(taxi, kw):
    error = TypeError if kw == dict(episodes=10.0) else ValueError  # a float count is a wrong type
    with pytest.raises(error):
        maxq_q_learning(taxi, **kw)
    with pytest.raises(error):
        flat_q_learning(taxi, **kw)


def test_wrong_domain_is_rejected():
    with pytest.raises(TypeError, match="Taxi"):
        maxq_q_learning("taxi")
    with pytest.raises(TypeError, match="Taxi"):
        maxq_dynamic_programming(None)


def test_hierarchy_index_by_name_or_number(taxi):
    h = taxi_hierarchy(taxi)
    assert h.index("root") == h.root == 12 and h.index(4) == 4 and h.names[h.index("get")] == "get"
    with pytest.raises(ValueError, match="unknown node 'fly'"):
        h.index("fly")
    with pytest.raises(ValueError, match=r"node must be in \[0, 13\)"):
        h.index(13)


def test_rng_is_the_one_keyword_and_seed_its_deprecated_name(taxi):
    a = maxq_q_learning(taxi, episodes=30, rng=4)
    with pytest.warns(DeprecationWarning, match="maxq_q_learning: seed= is deprecated"):
        b = maxq_q_learning(taxi, episodes=30, seed=4)
    np.testing.assert_array_equal(a.tables.C, b.tables.C)
    c = maxq_q_learning(taxi, episodes=30, rng=np.random.default_rng(4))
    d = maxq_q_learning(taxi, episodes=30, rng=np.random.default_rng(4))
    np.testing.assert_array_equal(c.tables.C, d.tables.C)
    assert c.params["seed"].startswith("Generator(")
    with pytest.raises(TypeError, match="give rng= only"):
        maxq_q_learning(taxi, episodes=3, rng=1, seed=1)
