"""lmdp/DynamicGridWorld-v0: a grid world whose map changes on a schedule or by apply(), and the
agents that walk it."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import lmdp  # noqa: E402
import lmdp.envs  # noqa: E402
from lmdp.domains import GridChange, GridWorld  # noqa: E402
from lmdp.envs import DynamicGridWorldEnv  # noqa: E402
from lmdp.envs.agents import (  # noqa: E402
    LMDPAgent,
    QLearningAgent,
    ZLearningAgent,
    action_towards,
    run_episode,
)

UP, DOWN, LEFT, RIGHT, STAY = range(5)


@pytest.mark.parametrize("kwargs", [
    {},
    {"clock": "total"},
    {"map": "tiny", "schedule": {1: GridChange(hole=[(0, 1)])}},
    {"map": "paper", "schedule": (), "slip": 0.2, "render_mode": "rgb_array"},
    {"map": ";  no start: random starts\n..#\n.O$", "schedule": {2: GridChange(block=[(0, 1)])}},
])
def test_check_env_passes_without_warnings(kwargs):
    env = gym.make("lmdp/DynamicGridWorld-v0", **kwargs)  # the unwrapped env carries the spec
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()


def test_observations_are_cells_and_the_detour_closes_after_step_5():
    env = DynamicGridWorldEnv(render_mode="ansi")
    h, w = env.grid.shape
    assert env.observation_space == gym.spaces.Discrete(h * w)
    obs, info = env.reset(seed=0)
    assert obs == 7 * w + 3 and info["position"] == (7, 3) and not info["changed"] and info["n_states"] == 38
    for k in range(1, 6):
        obs, reward, terminated, truncated, info = env.step(UP)
        assert obs == (7 - k) * w + 3 and reward == -1.0 and not terminated
        assert info["step"] == k and info["changed"] == (k == 5)
    assert info["n_states"] == 37 and env.grid.cells[1, 3] == "#"
    assert env.render().split("\n")[1] == ".########."
    obs, *_ , info = env.step(UP)  # into the new wall: no move
    assert obs == 2 * w + 3 and not info["changed"]
    obs, info = env.reset()  # clock="episode": the next episode starts on the map as drawn
    assert info["changed"] and env.grid.cells[1, 3] == "." and info["n_states"] == 38


def test_total_clock_keeps_changes_across_episodes():
    env = DynamicGridWorldEnv(clock="total")
    env.reset(seed=0)
    for _ in range(3):
        env.step(STAY)
    env.reset()
    assert env.grid.cells[1, 3] == "."
    *_, info = env.step(STAY)
    assert not info["changed"]
    *_, info = env.step(STAY)  # the fifth step of the environment's life
    assert info["changed"] and info["step"] == 2 and env.steps == 5
    env.reset()
    assert env.grid.cells[1, 3] == "#" and env.reset()[1]["changed"] is False


def test_apply_changes_the_map_now_and_for_later_episodes():
    env = DynamicGridWorldEnv("X...$", schedule=())
    env.reset(seed=0)
    g = env.unwrapped.apply(GridChange(hole=[(0, 2)]))
    assert str(g) == "X.O.$" and env.grid is g
    obs, reward, terminated, *_ = env.step(RIGHT)
    obs, reward, terminated, *_ = env.step(RIGHT)
    assert obs == 2 and terminated and reward == -1.0 - 1000.0
    env.reset()
    assert str(env.grid) == "X.O.$"
    with pytest.raises(ValueError, match="where the agent stands"):
        env.apply(GridChange(block=[(0, 0)], start=(0, 1)))
    with pytest.raises(TypeError, match="GridChange"):
        env.apply([(0, 1)])


def test_a_wall_waits_until_the_agent_has_left_its_cell():
    env = DynamicGridWorldEnv("X...$", schedule={1: GridChange(block=[(0, 1)], hole=[(0, 3)])})
    env.reset(seed=0)
    obs, _, _, _, info = env.step(RIGHT)  # the agent stands on (0, 1) after step 1: the hole comes, not the wall
    assert obs == 1 and info["changed"] and str(env.grid) == "X..O$" and env.pending == {(0, 1): "#"}
    obs, _, _, _, info = env.step(LEFT)
    assert obs == 0 and info["changed"] and str(env.grid) == "X#.O$" and env.pending == {}


def test_states_follow_the_map_and_start_arguments():
    env = DynamicGridWorldEnv("detour", start=(0, 0))
    obs, info = env.reset(seed=0)
    assert obs == 0 and env.state == 0
    obs, info = env.reset(options={"start": 13})
    assert obs == 13 and info["position"] == (1, 3) and env.state == env.grid.state_of(1, 3)
    with pytest.raises(ValueError, match="obstacle"):
        env.reset(options={"start": (1, 1)})
    with pytest.raises(ValueError, match="terminal"):
        DynamicGridWorldEnv(start=(0, 3))
    with pytest.raises(ValueError, match="out of range"):
        DynamicGridWorldEnv(start=1000)
    with pytest.raises(TypeError, match="cell index"):
        DynamicGridWorldEnv(start=1.5)
    with pytest.raises(ValueError, match="clock must be one of episode, total"):
        DynamicGridWorldEnv(clock="wall")
    with pytest.raises(ValueError, match="leaves no goal"):
        DynamicGridWorldEnv("X.$", schedule={2: GridChange(free=[(0, 2)])})


def test_registered_and_made_with_a_time_limit():
    env = gym.make("lmdp/DynamicGridWorld-v0")
    assert env.spec.max_episode_steps == 500 and isinstance(env.unwrapped, DynamicGridWorldEnv)
    assert env.unwrapped.schedule == GridWorld.named("detour").schedule


def test_rgb_array_background_follows_the_map():
    env = DynamicGridWorldEnv(render_mode="rgb_array", cell_size=4)
    env.reset(seed=0)
    before = env.render()
    for _ in range(5):
        env.step(STAY)
    after = env.render()
    assert before.shape == after.shape == (8 * 4, 10 * 4, 3)
    assert not np.array_equal(before[4:8, 12:16], after[4:8, 12:16])  # cell (1, 3) turned into a wall


# ---------------------------------------------------------------------------- agents
def test_action_towards():
    assert [action_towards(5, 7, t) for t in (2, 12, 6, 8, 7)] == [UP, DOWN, LEFT, RIGHT, STAY]
    with pytest.raises(ValueError, match="not neighbours"):
        action_towards(5, 7, 9)


def test_the_lmdp_agent_replans_at_the_change_and_takes_the_detour():
    env = gym.make("lmdp/DynamicGridWorld-v0")
    agent = LMDPAgent(rng=0)
    ep = run_episode(env, agent, explore=False, seed=0)
    # most likely moves: 5 up the short corridor, the wall, 5 back down and the 13-step detour
    assert ep.changes == [5] and ep.reached_goal and ep.steps == 23 and ep.total_reward == -13.0
    assert agent.replans == 2 and len(ep.grids) == 2 and ep.grids[1].n_states == 37
    path = [divmod(int(c), 10) for c in ep.cells]
    assert path[5] == (2, 3) and path[10] == (7, 3) and path[-1] == (0, 3) and (1, 3) not in path
    sampled = run_episode(env, agent, seed=1)  # sampled next states: seeded
    assert sampled.reached_goal and agent.replans == 2  # both maps planned already
    again = run_episode(env, LMDPAgent(rng=0), seed=1)
    assert again.cells.tolist() == run_episode(env, LMDPAgent(rng=0), seed=1).cells.tolist()


def test_the_hierarchical_agent_presolves_again_after_a_change():
    env = gym.make("lmdp/DynamicGridWorld-v0")
    agent = LMDPAgent(hierarchical=True, rng=0)
    ep = run_episode(env, agent, seed=0)
    assert ep.reached_goal and ep.changes == [5] and agent.replans == 2
    assert (1, 3) not in [divmod(int(c), 10) for c in ep.cells[6:]]


def test_learners_relearn_after_a_change():
    env = DynamicGridWorldEnv("X...\n.##.\n...$", schedule=())
    n = env.observation_space.n
    for agent in (QLearningAgent(n, rng=0, epsilon_decay=0.9), ZLearningAgent(n, rng=0, alpha=0.3)):
        for _ in range(150):
            run_episode(env, agent)
        greedy = run_episode(env, agent, learn=False, explore=False, max_steps=50)
        assert greedy.reached_goal and greedy.total_reward == 10 - 5
        env.apply(GridChange(block=[(0, 3)]))  # the top route closes
        blocked = run_episode(env, agent, learn=False, explore=False, max_steps=50)
        for _ in range(150):
            run_episode(env, agent)
        recovered = run_episode(env, agent, learn=False, explore=False, max_steps=50)
        assert recovered.reached_goal and recovered.total_reward == 10 - 5 and blocked.total_reward <= 5
        env.apply(GridChange(free=[(0, 3)]))


def test_learner_arguments():
    with pytest.raises(ValueError, match="alpha"):
        QLearningAgent(4, alpha=0.0)
    with pytest.raises(ValueError, match="alpha"):
        ZLearningAgent(4, alpha=1.5)
    assert QLearningAgent(4, rng=0).Q.shape == (4, 5) and np.all(ZLearningAgent(4).log_z == 0)
