"""Tests of the concurrent-action environments: lmdp.envs.LMDPEnv and GridWorldLMDPEnv (essay 3.1)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.sparse as sp

gym = pytest.importorskip("gymnasium")

from gymnasium.error import InvalidAction, ResetNeeded  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import lmdp  # noqa: E402
import lmdp.envs  # noqa: E402,F401 - registers the ids
from lmdp.domains import GridWorld  # noqa: E402
from lmdp.envs import GridWorldLMDPEnv, InvalidActionError, LMDPEnv  # noqa: E402
from lmdp.envs._common import AGENT_COLOUR  # noqa: E402

TINY = "X..\n.O.\n..$"  # states 0..8 row-major; 4 the hole, 8 the goal


def small_model(temperature: float = 0.5) -> lmdp.LMDP:
    """Three states, with transition rewards (section 3.2): 0 and 1 non-terminal, 2 terminal."""
    P = np.array([[0.5, 0.25, 0.25], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]])
    R = sp.csr_matrix(np.array([[0.0, 0.5, -1.0], [0.0, 0.0, 2.0], [0.0, 0.0, 0.0]]))
    return lmdp.LMDP(P, [-1.0, -2.0, 3.0], [False, False, True], temperature=temperature, transition_rewards=R)


def checked(env_id: str, **kwargs) -> None:
    """check_env on the unwrapped env of ``gym.make`` (it has a spec, so every render mode is tried).

    Every warning is an error: the Box action space is [0, 1] (no unbounded-space warning) and
    the rewards on check_env's short random walks are finite.
    """
    env = gym.make(env_id, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()


# ---------------------------------------------------------------------------- check_env, spaces
@pytest.mark.parametrize("kwargs", [
    {},
    {"map": "tiny", "render_mode": "ansi"},
    {"map": "rooms4", "render_mode": "rgb_array", "temperature": 2.0},
    {"map": "...\n.O$", "stay_weight": 0.0},  # no X: random starts
])
def test_gridworld_lmdp_check_env(kwargs):
    checked("lmdp/GridWorldLMDP-v0", **kwargs)


@pytest.mark.parametrize("model", [small_model(), GridWorld.named("tiny", hole_reward=-10.0).to_lmdp()])
@pytest.mark.parametrize("render_mode", [None, "ansi"])
def test_lmdp_check_env(model, render_mode):
    checked("lmdp/LMDP-v0", model=model, render_mode=render_mode)


def test_spaces_and_registration():
    env = gym.make("lmdp/GridWorldLMDP-v0")
    assert env.spec.max_episode_steps == 500
    u = env.unwrapped
    assert isinstance(u, GridWorldLMDPEnv) and u.grid.shape == (10, 19)
    assert u.width == int(np.diff(u.model.P.indptr).max()) == 5
    assert u.action_space == gym.spaces.Box(0.0, 1.0, shape=(5,), dtype=np.float64)
    assert u.observation_space == gym.spaces.Discrete(u.model.n_states)
    assert gym.spec("lmdp/LMDP-v0").max_episode_steps is None
    assert LMDPEnv.metadata["render_modes"] == ["ansi"]
    assert GridWorldLMDPEnv.metadata["render_modes"] == ["ansi", "rgb_array"]


def test_info_describes_the_passive_dynamics():
    model = GridWorld.named("paper").to_lmdp()
    env = LMDPEnv(model)
    P = model.P
    for seed in range(20):
        s, info = env.reset(seed=seed)
        assert not model.terminal[s]
        row = P[s]
        m = row.nnz
        np.testing.assert_array_equal(info["next_states"][:m], row.indices)
        assert np.all(info["next_states"][m:] == -1)
        np.testing.assert_array_equal(info["passive"][:m], row.data)
        assert np.all(info["passive"][m:] == 0)
        np.testing.assert_array_equal(info["action_mask"], np.arange(env.width) < m)
        assert info["action_mask"].dtype == bool and info["next_states"].dtype == np.int64
        nxt, p = env.support()
        np.testing.assert_array_equal(nxt, row.indices)
        np.testing.assert_array_equal(p, row.data)


# ---------------------------------------------------------------------------- rewards
def test_hand_checked_rewards_on_tiny():
    env = GridWorldLMDPEnv(TINY)  # hole_reward -1000 by default
    obs, info = env.reset(seed=0)
    assert obs == 0 and info["position"] == (0, 0)
    np.testing.assert_array_equal(info["next_states"], [0, 1, 3, -1])
    # the passive dynamics cost nothing
    obs, reward, terminated, _, info = env.step(info["passive"])
    assert reward == pytest.approx(-1.0, abs=1e-15) and info["kl"] == pytest.approx(0.0, abs=1e-15)
    env.reset(options={"start": 0})
    # surely right: KL(delta_1 || uniform over 3) = log 3
    obs, reward, terminated, _, info = env.step([0.0, 1.0, 0.0, 0.0])
    assert (obs, terminated) == (1, False)
    assert reward == pytest.approx(-1.0 - math.log(3))
    assert info["kl"] == pytest.approx(math.log(3)) and info["log_ratio"] == pytest.approx(math.log(3))
    assert info["position"] == (0, 1)
    # from (0, 1) the next states are 0, 1, 2 and the hole 4: surely down into the hole
    np.testing.assert_array_equal(info["next_states"], [0, 1, 2, 4])
    obs, reward, terminated, _, info = env.step([0.0, 0.0, 0.0, 1.0])
    assert (obs, terminated) == (4, True)
    assert reward == pytest.approx(-1.0 - math.log(4) - 1000.0)
    # into the goal from (1, 2): next states 2, 4, 5, 8
    env.reset(options={"start": (1, 2)})
    obs, reward, terminated, _, _ = env.step([0.0, 0.0, 0.0, 0.5])
    assert (obs, terminated) == (8, True)
    assert reward == pytest.approx(-1.0 - math.log(4) + 10.0)


def test_temperature_weighs_the_kl():
    env = GridWorldLMDPEnv(TINY, temperature=2.0, step_reward=-0.5)
    env.reset()
    _, reward, _, _, info = env.step([0.0, 1.0, 0.0, 0.0])
    assert reward == pytest.approx(-0.5 - 2.0 * math.log(3))
    u = np.array([0.5, 0.25, 0.25])  # half stay, a quarter right or down
    env.reset()
    _, reward, _, _, info = env.step(np.append(u, 0.0))
    kl = float(np.sum(u * np.log(u / (1 / 3))))
    assert info["kl"] == pytest.approx(kl)
    assert reward == pytest.approx(-0.5 - 2.0 * kl)


def test_transition_rewards_and_terminal_reward():
    env = LMDPEnv(small_model(temperature=0.5), start=0)
    env.reset(seed=0)
    obs, reward, terminated, _, info = env.step([1.0, 1.0, 0.0])  # u = (0.5, 0.5, 0)
    kl = 0.5 * math.log(2.0)
    assert info["kl"] == pytest.approx(kl)
    expected = {0: -1.0 + 0.0 - 0.5 * kl, 1: -1.0 + 0.5 - 0.5 * kl}
    assert reward == pytest.approx(expected[obs]) and not terminated
    env.reset(options={"start": 1})
    obs, reward, terminated, _, info = env.step([0.0, 1.0, 9.0])  # slot 2 is unused at state 1: ignored
    assert (obs, terminated) == (2, True)
    assert reward == pytest.approx(-2.0 + 2.0 - 0.5 * math.log(2.0) + 3.0)


def test_hole_reward_default_is_finite_and_minus_inf_is_honest():
    assert GridWorldLMDPEnv(TINY).model.rewards[4] == -1000.0
    assert GridWorldLMDPEnv(GridWorld.from_text(TINY)).model.rewards[4] == -1000.0
    env = GridWorldLMDPEnv(TINY, hole_reward=-math.inf)
    env.reset(options={"start": 1})
    obs, reward, terminated, _, _ = env.step([0.0, 0.0, 0.0, 1.0])
    assert (obs, reward, terminated) == (4, -math.inf, True)


def test_terminal_states_are_absorbing():
    env = GridWorldLMDPEnv(TINY)
    env.reset(options={"start": 5})
    assert env.step([0.0, 0.0, 0.0, 1.0])[:3] == (8, pytest.approx(9.0 - math.log(4)), True)
    for action in ([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]):  # only the shape is checked now
        obs, reward, terminated, truncated, info = env.step(action)
        assert (obs, reward, terminated, truncated) == (8, 0.0, True, False)
        np.testing.assert_array_equal(info["next_states"], [8, -1, -1, -1])
        assert info["kl"] == 0.0
    with pytest.raises(InvalidActionError, match="shape"):
        env.step([1.0])


# ---------------------------------------------------------------------------- the optimal policy
@pytest.mark.parametrize("make, episodes", [
    (lambda: GridWorldLMDPEnv("tiny"), 2000),
    (lambda: GridWorldLMDPEnv("paper"), 300),
    (lambda: LMDPEnv(small_model(), start=0), 2000),
], ids=["tiny", "paper", "transition-rewards"])
def test_optimal_policy_earns_the_solved_value(make, episodes):
    """The solved policy fed as the action: the mean return estimates V(start).

    Tolerance: the returns are i.i.d. with finite variance (episode lengths have geometric
    tails), so the mean is within 4 standard errors of V(start) except with probability
    about 6e-5; with the fixed seed the test is deterministic. Independently, the pathwise
    sum with the sampled log-ratio equals V(start) in every episode (to rounding).
    """
    env = make()
    model = env.model
    sol = lmdp.solve(model)
    policy = sol.policy
    actions: dict[int, np.ndarray] = {}
    start = env.reset(seed=12345)[0]
    v0 = sol.V[start]
    returns = np.empty(episodes)
    for ep in range(episodes):
        obs, _ = env.reset() if ep else (start, None)
        total, pathwise, done = 0.0, 0.0, False
        while not done:
            if obs not in actions:
                actions[obs] = env.to_action(policy[obs])
            prev = obs
            obs, reward, done, truncated, info = env.step(actions[obs])
            assert not truncated
            total += reward
            tr = 0.0 if model.transition_rewards is None else model.transition_rewards[prev, obs]
            pathwise += model.rewards[prev] + tr - model.temperature * info["log_ratio"]
        pathwise += model.rewards[obs]
        assert pathwise == pytest.approx(v0, abs=1e-8)
        returns[ep] = total
    se = returns.std(ddof=1) / math.sqrt(episodes)
    assert abs(returns.mean() - v0) <= 4.0 * se


def test_zero_weight_states_are_never_drawn_and_frequencies_follow_u():
    env = GridWorldLMDPEnv(TINY)
    env.reset(seed=5)
    u = np.array([0.2, 0.8, 0.0, 0.0])  # stay or right, never down
    counts = {0: 0, 1: 0, 3: 0}
    n = 4000
    for _ in range(n):
        env.reset(options={"start": 0})
        counts[env.step(u)[0]] += 1
    assert counts[3] == 0
    sigma = math.sqrt(0.2 * 0.8 / n)  # binomial standard error; 4.5 sigma for a fixed-seed check
    assert abs(counts[0] / n - 0.2) <= 4.5 * sigma


def test_weights_are_normalised():
    """Scaling the weights, or values in unused slots, change nothing (same seed, same outcome)."""
    outcomes = []
    for w in ([0.1, 0.3, 0.2, 0.0], [1.0, 3.0, 2.0, 0.0], [10.0, 30.0, 20.0, 0.0]):
        env = GridWorldLMDPEnv(TINY)
        env.reset(seed=11)
        first, second = env.step(w), env.step([1.0, 1.0, 1.0, 1.0])
        outcomes.append([first[0], first[1], second[0], second[1]])
    assert outcomes[0] == pytest.approx(outcomes[1]) and outcomes[1] == pytest.approx(outcomes[2])
    env = LMDPEnv(small_model(), start=1)
    env.reset(seed=3)
    a = env.step([0.0, 1.0, 1.0])
    env.reset(seed=3)
    b = env.step([0.0, 1.0, 0.0])  # slot 2 unused at state 1
    assert a[:3] == b[:3]


# ---------------------------------------------------------------------------- to_action
def test_to_action_from_policy_rows_and_vectors():
    model = GridWorld.named("tiny", hole_reward=-1000.0).to_lmdp()
    env = LMDPEnv(model, start=0)
    env.reset()
    policy = lmdp.solve(model).policy
    a = env.to_action(policy[0])
    assert a.shape == (env.width,) and a in env.action_space
    np.testing.assert_allclose(a[:3], policy[0].data)
    np.testing.assert_allclose(env.to_action(policy[0].toarray().ravel()), a)
    np.testing.assert_allclose(env.to_action(3.0 * policy[1].toarray().ravel(), state=1)[:4], policy[1].data)
    np.testing.assert_allclose(env.to_action(np.eye(9)[3]), [0.0, 0.0, 1.0, 0.0])


@pytest.mark.parametrize("distribution, match", [
    (np.eye(9)[8], "outside the passive support"),
    (np.zeros(9), "no weight"),
    (-np.eye(9)[0], "non-negative"),
    (np.full(9, np.nan), "non-negative and finite"),
    (np.ones(8), "shape"),
    (sp.csr_matrix(np.ones((2, 9))), "shape"),
    ("abc", "array of numbers"),
])
def test_to_action_errors(distribution, match):
    env = GridWorldLMDPEnv(TINY)
    env.reset()
    with pytest.raises(ValueError, match=match):
        env.to_action(distribution)


def test_to_action_needs_a_state():
    env = GridWorldLMDPEnv(TINY)
    with pytest.raises(ResetNeeded):
        env.to_action(np.eye(9)[0])
    assert env.to_action(np.eye(9)[0], state=0)[0] == 1.0
    with pytest.raises(ValueError, match="out of range"):
        env.to_action(np.eye(9)[0], state=9)


# ---------------------------------------------------------------------------- seeding and starts
def run(env, seed, steps=200):
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        out.append((obs, reward, terminated))
        if terminated:
            out.append(env.reset()[0])
    return out


def test_same_seed_same_trajectory():
    a = run(GridWorldLMDPEnv("paper"), 21)
    b = run(GridWorldLMDPEnv("paper"), 21)
    c = run(GridWorldLMDPEnv("paper"), 22)
    assert a == b and a != c
    m = GridWorld.named("rooms4").to_lmdp()
    assert run(LMDPEnv(m), 4) == run(LMDPEnv(m), 4)


def test_random_start_is_uniform_over_non_terminal_states():
    model = GridWorld.named("tiny").to_lmdp()
    env = LMDPEnv(model)
    starts = [env.reset(seed=s)[0] for s in range(300)]
    assert set(starts) == set(model.N.tolist())
    assert LMDPEnv(model, start=2).reset()[0] == 2
    assert env.reset(options={"start": 6})[0] == 6


@pytest.mark.parametrize("start, error, match", [(4, ValueError, "terminal"), (9, ValueError, "out of range"),
                                                 ((0, 1), TypeError, "state index"), (1.0, TypeError, "state index")])
def test_bad_start(start, error, match):
    model = GridWorld.named("tiny").to_lmdp()
    with pytest.raises(error, match=match):
        LMDPEnv(model, start=start)
    with pytest.raises(error, match=match):
        LMDPEnv(model).reset(options={"start": start})


def test_grid_start_by_cell():
    env = GridWorldLMDPEnv(TINY, start=(2, 1))
    assert env.reset()[0] == 7
    with pytest.raises(ValueError, match="terminal"):
        GridWorldLMDPEnv(TINY, start=(1, 1))


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("action, match", [
    ([1.0, 1.0, 1.0], "shape"),
    ([[1.0, 1.0, 1.0, 1.0]], "shape"),
    ([-0.1, 1.0, 1.0, 0.0], "non-negative"),
    ([np.nan, 1.0, 1.0, 0.0], "finite"),
    ([np.inf, 1.0, 1.0, 0.0], "finite"),
    ([0.0, 0.0, 0.0, 1.0], "no weight"),  # only the unused slot is positive
    (["a", "b", "c", "d"], "array of 4 weights"),
    (3, "shape"),
])
def test_bad_actions(action, match):
    env = GridWorldLMDPEnv(TINY)
    env.reset()
    with pytest.raises(InvalidActionError, match=match) as info:
        env.step(action)
    assert isinstance(info.value, InvalidAction) and isinstance(info.value, ValueError)
    assert env.state == 0  # nothing happened


def test_bad_arguments():
    with pytest.raises(TypeError, match="lmdp.LMDP"):
        LMDPEnv(GridWorld.named("tiny"))
    model = GridWorld.named("tiny").to_lmdp()
    with pytest.raises(ValueError, match="render_mode"):
        LMDPEnv(model, render_mode="rgb_array")
    with pytest.raises(ValueError, match="render_mode"):
        GridWorldLMDPEnv(TINY, render_mode="human")
    with pytest.raises(ValueError, match="cell_size"):
        GridWorldLMDPEnv(TINY, cell_size=-1)
    with pytest.raises(ValueError, match="no non-terminal"):
        LMDPEnv(lmdp.LMDP(np.eye(2), [0.0, 0.0], [True, True]))
    with pytest.raises(ResetNeeded):
        LMDPEnv(model).step(np.ones(4))


# ---------------------------------------------------------------------------- rendering
def test_render_modes():
    env = LMDPEnv(small_model(), start=0, render_mode="ansi")
    assert env.render() == "no state (call reset())\n"
    env.reset()
    assert env.render() == "state 0; passive next states {0: 0.5, 1: 0.25, 2: 0.25}\n"
    env.reset(options={"start": 1})
    env.step([0.0, 1.0, 0.0])  # slot 1 of state 1 is state 2
    assert env.render() == "state 2 (terminal)\n"

    grid = GridWorldLMDPEnv(TINY, render_mode="ansi")
    grid.reset()
    assert grid.render() == "@..\n.O.\n..$\n"
    grid.step([0.0, 1.0, 0.0, 0.0])
    assert grid.render() == "X@.\n.O.\n..$\n"

    rgb = GridWorldLMDPEnv(TINY, render_mode="rgb_array", cell_size=8)
    rgb.reset()
    img = rgb.render()
    assert img.shape == (24, 24, 3) and img.dtype == np.uint8
    assert tuple(img[4, 4]) == AGENT_COLOUR

    plain = LMDPEnv(small_model(), start=0)
    plain.reset()
    with pytest.warns(UserWarning, match="render_mode"):
        assert plain.render() is None
