"""Tests of the Taxi domain (Dietterich 2000; essay 2.4.2, Figure 2.3): encoding, walls, rewards, MDP, values."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from lmdp.domains.taxi import ACTIONS, IN_TAXI, LANDMARKS, Taxi
from lmdp.planning import policy_iteration

# the walls of the classic map, written out by hand: pairs of horizontally adjacent cells
WALLS = {((0, 1), (0, 2)), ((1, 1), (1, 2)), ((3, 0), (3, 1)), ((4, 0), (4, 1)), ((3, 2), (3, 3)), ((4, 2), (4, 3))}
DELTA = {"south": (1, 0), "north": (-1, 0), "east": (0, 1), "west": (0, -1)}


def move(cell, name):
    (r, c), (dr, dc) = cell, DELTA[name]
    nr, nc = r + dr, c + dc
    if not (0 <= nr < 5 and 0 <= nc < 5):
        return cell
    if ((r, min(c, nc)), (r, max(c, nc))) in WALLS and dr == 0:
        return cell
    return (nr, nc)


def reference_step(r, c, p, d):
    """Successor and reward of every action, from the rules of the class docstring."""
    out = []
    if p == d:  # delivered: absorbing
        return [((r, c, p, d), 0.0)] * 6
    for name in ACTIONS:
        if name in DELTA:
            out.append(((*move((r, c), name), p, d), -1.0))
        elif name == "pickup":
            ok = p < 4 and LANDMARKS[p] == (r, c)
            out.append(((r, c, 4, d), -1.0) if ok else ((r, c, p, d), -10.0))
        else:
            ok = p == 4 and LANDMARKS[d] == (r, c)
            out.append(((r, c, d, d), 20.0) if ok else ((r, c, p, d), -10.0))
    return out


def bfs(src):
    dist = {src: 0}
    todo = deque([src])
    while todo:
        x = todo.popleft()
        for name in DELTA:
            y = move(x, name)
            if y not in dist:
                dist[y] = dist[x] + 1
                todo.append(y)
    return dist


def test_encode_decode_round_trip(taxi):
    s = np.arange(500)
    r, c, p, d = taxi.decode(s)
    assert np.array_equal(taxi.encode(r, c, p, d), s)
    assert taxi.encode(0, 0, 0, 0) == 0 and taxi.encode(4, 4, 4, 3) == 499
    assert taxi.encode(2, 3, 1, 2) == ((2 * 5 + 3) * 5 + 1) * 4 + 2
    assert taxi.decode(taxi.encode(3, 1, 4, 2)) == (3, 1, 4, 2)
    assert all(isinstance(x, int) for x in taxi.decode(7))
    # every tuple is hit once
    assert len({tuple(x) for x in np.stack(taxi.decode(s), axis=1).tolist()}) == 500


@pytest.mark.parametrize("args", [(5, 0, 0, 0), (0, -1, 0, 0), (0, 0, 5, 0), (0, 0, 0, 4), (0.5, 0, 0, 0)])
def test_encode_rejects_out_of_range(args):
    with pytest.raises(TypeError if 0.5 in args else ValueError):  # a float is not an index: TypeError
        Taxi.encode(*args)


@pytest.mark.parametrize("state, error", [(-1, ValueError), (500, ValueError), (2.0, TypeError)])
def test_decode_rejects_bad_state(state, error):
    with pytest.raises(error):
        Taxi.decode(state)


def test_dynamics_match_the_rules_everywhere(taxi):
    for s in range(500):
        ref = reference_step(*taxi.decode(s))
        for a, (nxt, rew) in enumerate(ref):
            assert taxi.next_states[s, a] == taxi.encode(*nxt), (taxi.decode(s), ACTIONS[a])
            assert taxi.rewards[s, a] == rew, (taxi.decode(s), ACTIONS[a])
            s2, r2, done = taxi.step(s, a)
            assert (s2, r2, done) == (taxi.encode(*nxt), rew, nxt[2] == nxt[3])


def test_walls(taxi):
    def goes(cell, name):
        s2, _, _ = taxi.step(taxi.encode(*cell, 0, 1), ACTIONS.index(name))
        return taxi.decode(s2)[:2]

    for (a, b) in WALLS:
        assert goes(a, "east") == a and goes(b, "west") == b
    assert goes((2, 1), "east") == (2, 2) and goes((2, 2), "west") == (2, 1)
    assert goes((0, 0), "north") == (0, 0) and goes((4, 4), "south") == (4, 4)
    assert goes((0, 0), "west") == (0, 0) and goes((1, 4), "east") == (1, 4)
    assert goes((0, 2), "east") == (0, 3) and goes((3, 1), "east") == (3, 2)


def test_transition_counts(taxi):
    live = ~taxi.terminal
    assert taxi.terminal.sum() == 100 and live.sum() == 400
    moves = taxi.next_states[:, :4]
    stay = moves == np.arange(500)[:, None]
    # 20 border sides + 6 walls x 2 directions = 32 blocked (cell, move) pairs, 16 live states per cell
    assert stay[live].sum() == 32 * 16
    pick = taxi.next_states[:, 4] != np.arange(500)
    put = taxi.next_states[:, 5] != np.arange(500)
    assert pick.sum() == 12  # passenger at landmark p, taxi there, 3 destinations each
    assert put.sum() == 4  # taxi at the destination with the passenger inside
    assert taxi.terminal[taxi.next_states[put, 5]].all()
    assert (taxi.rewards[live][:, :4] == -1).all()
    assert np.count_nonzero(taxi.rewards == 20) == 4
    assert np.count_nonzero(taxi.rewards == -10) == 2 * 400 - 12 - 4
    assert (taxi.rewards[taxi.terminal] == 0).all()
    assert (taxi.next_states[taxi.terminal] == np.flatnonzero(taxi.terminal)[:, None]).all()


def test_to_mdp(taxi):
    mdp = taxi.to_mdp()
    assert (mdp.n_states, mdp.n_actions, mdp.discount) == (500, 6, 1.0)
    assert np.array_equal(mdp.terminal, taxi.terminal)
    assert mdp.P_stack.nnz == 3000
    np.testing.assert_array_equal(mdp.P_stack.indices, taxi.next_states.ravel())
    np.testing.assert_array_equal(mdp.R[~taxi.terminal], taxi.rewards[~taxi.terminal])
    assert taxi.to_mdp(discount=0.9).discount == 0.9
    with pytest.raises(ValueError):
        taxi.to_mdp(discount=0.0)


def test_optimal_values_hand_checked(taxi, V_star):
    # at R with the passenger, to G: pickup, 8 moves around the wall, putdown -> -1 - 8 + 20
    assert V_star[taxi.encode(0, 0, 0, 1)] == 11.0
    # at Y with the passenger, to B: pickup, up to row 2, across, down: 7 moves
    assert V_star[taxi.encode(4, 0, 2, 3)] == 12.0
    # at the destination with the passenger inside: putdown
    assert V_star[taxi.encode(4, 3, IN_TAXI, 3)] == 20.0
    # centre, passenger at B, to R: 3 moves to B (around the wall), pickup, 7 to R, putdown
    assert V_star[taxi.encode(2, 2, 3, 0)] == 20 - 3 - 1 - 7
    assert np.all(V_star[taxi.terminal] == 0)
    assert V_star[taxi.initial_states()].mean() == pytest.approx(7.93)


def test_optimal_values_equal_shortest_paths(taxi, V_star):
    dist = {lm: bfs(lm) for lm in LANDMARKS}
    for s in np.flatnonzero(~taxi.terminal):
        r, c, p, d = taxi.decode(int(s))
        if p == IN_TAXI:
            expect = 20 - dist[LANDMARKS[d]][(r, c)]
        else:
            expect = 20 - dist[LANDMARKS[p]][(r, c)] - 1 - dist[LANDMARKS[d]][LANDMARKS[p]]
        assert V_star[s] == expect, taxi.decode(int(s))
    pi = policy_iteration(taxi.to_mdp())
    np.testing.assert_allclose(pi.V, V_star, atol=1e-9)


def test_initial_states_and_sampling(taxi):
    init = taxi.initial_states()
    assert init.size == 300
    _, _, p, d = taxi.decode(init)
    assert np.all(p < IN_TAXI) and np.all(p != d)
    draws = [taxi.sample_start(np.random.default_rng(3)) for _ in range(2)]
    assert draws[0] == draws[1] and draws[0] in set(init.tolist())
    rng = np.random.default_rng(0)
    many = {taxi.sample_start(rng) for _ in range(3000)}
    assert many <= set(init.tolist()) and len(many) > 250


def test_render(taxi):
    text = taxi.render(taxi.encode(2, 2, 0, 1))
    lines = text.split("\n")
    assert len(lines) == 8 and lines[0] == "+---------+"
    assert lines[3][5] == "T" and lines[1][1] == "r"
    assert "destination G" in lines[-1]
    inside = taxi.render(taxi.encode(4, 3, IN_TAXI, 3)).split("\n")
    assert inside[5][7] == "@" and "in the taxi" in inside[-1]
    assert "delivered" in taxi.render(taxi.encode(0, 4, 1, 1))
    with pytest.raises(ValueError):
        taxi.render(500)


def test_custom_rewards_and_validation():
    t = Taxi(delivery_reward=19, illegal_reward=-11)
    assert t.rewards[t.encode(0, 0, IN_TAXI, 0), 5] == 19 and t.rewards[t.encode(1, 1, 0, 1), 4] == -11
    for bad in (dict(step_reward=float("nan")), dict(delivery_reward=float("inf")), dict(illegal_reward="x")):
        with pytest.raises(ValueError):
            Taxi(**bad)
    for bad in (dict(step_reward=True), dict(illegal_reward=None)):
        with pytest.raises(TypeError):
            Taxi(**bad)
    with pytest.raises(ValueError):
        Taxi().step(0, 6)


def test_sample_start_takes_a_seed_or_a_generator(taxi):
    assert taxi.sample_start(5) == taxi.sample_start(np.random.default_rng(5))
    with pytest.raises(TypeError, match="Taxi.sample_start: rng must be"):
        taxi.sample_start("5")
