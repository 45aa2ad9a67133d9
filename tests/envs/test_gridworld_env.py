"""Tests of lmdp.envs.GridWorldEnv (lmdp/GridWorld-v0): the gymnasium API over GridWorld.to_mdp."""

from __future__ import annotations

import importlib
import subprocess
import sys
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.error import InvalidAction, ResetNeeded  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import lmdp  # noqa: E402
import lmdp.envs  # noqa: E402
from lmdp.domains import GridWorld  # noqa: E402
from lmdp.domains.gridworld import ACTIONS  # noqa: E402
from lmdp.envs import GridWorldEnv, InvalidActionError  # noqa: E402
from lmdp.envs._common import AGENT_COLOUR, COLOURS  # noqa: E402

UP, DOWN, LEFT, RIGHT, STAY = range(5)
TINY = "X..\n.O.\n..$"  # states 0..8 in row-major order: 4 is the hole, 8 the goal


def checked(env_id: str, **kwargs) -> None:
    """check_env on the unwrapped environment of ``gym.make`` with every warning an error.

    The unwrapped env carries a spec, so check_env also re-makes it in every render mode;
    checking the wrapped one would only add check_env's own "is wrapped" warning.
    """
    env = gym.make(env_id, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()


# ---------------------------------------------------------------------------- registration, check_env
@pytest.mark.parametrize("kwargs", [
    {},
    {"map": "paper", "slip": 0.2},
    {"map": "tiny", "render_mode": "ansi"},
    {"map": "rooms4", "render_mode": "rgb_array", "slip": 1.0},
    {"map": ";  no start: random starts\n..#\n.O$"},
    {"map": "X.O.$", "hole_penalty": -5.0, "step_reward": -0.5, "goal_reward": 3.0},
])
def test_check_env_passes_without_warnings(kwargs):
    checked("lmdp/GridWorld-v0", **kwargs)


def test_registration():
    spec = gym.spec("lmdp/GridWorld-v0")
    assert spec.max_episode_steps == 500
    assert spec.kwargs == {"map": "paper"}
    assert set(lmdp.envs.ENV_IDS) <= set(gym.registry)
    env = gym.make("lmdp/GridWorld-v0", map="paper")
    assert isinstance(env.unwrapped, GridWorldEnv)
    assert env.unwrapped.grid.shape == (10, 19)
    # the module:id form imports lmdp.envs itself
    env2 = gym.make("lmdp.envs:lmdp/GridWorld-v0", map="tiny")
    assert env2.unwrapped.grid.n_states == 9


def test_reimport_does_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(lmdp.envs)
    assert gym.spec("lmdp/GridWorldLMDP-v0").max_episode_steps == 500


def test_time_limit_truncates():
    env = gym.make("lmdp/GridWorld-v0", map="tiny", max_episode_steps=3)
    env.reset(seed=0)
    out = [env.step(STAY) for _ in range(3)]
    assert [o[3] for o in out] == [False, False, True]
    assert not any(o[2] for o in out)


@pytest.mark.slow
def test_gymnasium_is_optional():
    """``import lmdp`` must not import gymnasium; without it ``lmdp.envs`` names the extra to install."""
    code = (
        "import sys\n"
        "import lmdp\n"
        "assert 'gymnasium' not in sys.modules, 'import lmdp imported gymnasium'\n"
        "sys.modules['gymnasium'] = None  # as if it were not installed\n"
        "try:\n"
        "    import lmdp.envs\n"
        "except ImportError as exc:\n"
        "    print(exc)\n"
        "else:\n"
        "    raise SystemExit('lmdp.envs imported without gymnasium')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "pip install lmdp[gym]" in out.stdout


# ---------------------------------------------------------------------------- maps and parameters
def test_map_by_name_text_file_and_gridworld(tmp_path):
    named = GridWorldEnv("tiny")
    text = GridWorldEnv(TINY)
    path = tmp_path / "m.txt"
    path.write_text("; a map file\n" + TINY + "\n")
    from_path = GridWorldEnv(path)
    from_str_path = GridWorldEnv(str(path))
    grid = GridWorld.named("tiny")
    from_grid = GridWorldEnv(grid)
    for env in (text, from_path, from_str_path, from_grid):
        assert env.grid.cells.tolist() == named.grid.cells.tolist()
    assert from_grid.grid is grid
    one_row = GridWorldEnv("X..$")
    assert one_row.grid.shape == (1, 4)


def test_grid_parameters_reach_the_mdp():
    env = GridWorldEnv("tiny", step_reward=-2.0, goal_reward=5.0, hole_penalty=-50.0, slip=0.1)
    mdp = GridWorld.named("tiny", step_reward=-2.0, goal_reward=5.0).to_mdp(slip=0.1, hole_penalty=-50.0)
    np.testing.assert_array_equal(env.mdp.R, mdp.R)
    assert (env.mdp.P_stack != mdp.P_stack).nnz == 0
    # a GridWorld keeps its own rewards unless they are given
    grid = GridWorld.named("tiny", step_reward=-3.0)
    assert GridWorldEnv(grid).grid.step_reward == -3.0
    assert GridWorldEnv(grid, goal_reward=1.0).grid.step_reward == -3.0
    assert GridWorldEnv(grid, goal_reward=1.0).grid.goal_reward == 1.0


def test_spaces_and_metadata():
    env = GridWorldEnv("paper")
    assert env.observation_space == gym.spaces.Discrete(env.grid.n_states)
    assert env.action_space == gym.spaces.Discrete(len(ACTIONS)) == gym.spaces.Discrete(5)
    assert env.metadata["render_modes"] == ["ansi", "rgb_array"]
    assert env.metadata["render_fps"] > 0


# ---------------------------------------------------------------------------- dynamics and rewards
def test_hand_checked_rewards_on_tiny():
    env = GridWorldEnv(TINY)
    obs, info = env.reset(seed=0)
    assert (obs, info) == (0, {"position": (0, 0), "prob": 1.0})
    assert env.step(UP)[:4] == (0, -1.0, False, False)  # the border: stays, pays the step
    assert env.step(LEFT)[:4] == (0, -1.0, False, False)
    assert env.step(RIGHT)[:4] == (1, -1.0, False, False)
    obs, reward, terminated, truncated, info = env.step(DOWN)  # into the hole
    assert (obs, reward, terminated, truncated) == (4, -1.0 - 1000.0, True, False)
    assert info["position"] == (1, 1)
    env.reset(options={"start": (1, 2)})
    assert env.step(DOWN)[:3] == (8, -1.0 + 10.0, True)  # into the goal


def test_terminal_states_are_absorbing():
    env = GridWorldEnv(TINY)
    env.reset(options={"start": 5})
    assert env.step(DOWN)[:3] == (8, 9.0, True)
    for a in range(5):
        obs, reward, terminated, truncated, info = env.step(a)
        assert (obs, reward, terminated, truncated) == (8, 0.0, True, False)
        assert info == {"position": (2, 2), "prob": 1.0}


@pytest.mark.parametrize("slip", [0.0, 0.3])
def test_table_P_matches_to_mdp(slip):
    env = GridWorldEnv("paper", slip=slip, hole_penalty=-100.0)
    assert "P" not in env.__dict__  # lazy
    mdp = GridWorld.named("paper").to_mdp(slip=slip, hole_penalty=-100.0)
    P = env.P
    assert env.P is P
    assert set(P) == set(range(mdp.n_states))
    dense = [Pa.toarray() for Pa in mdp.P]
    for s, row in P.items():
        assert set(row) == set(range(5))
        for a, outcomes in row.items():
            probs = np.zeros(mdp.n_states)
            expected = 0.0
            for prob, nxt, reward, terminated in outcomes:
                assert isinstance(nxt, int) and isinstance(terminated, bool)
                assert terminated == bool(mdp.terminal[nxt])
                probs[nxt] += prob
                expected += prob * reward
            np.testing.assert_allclose(probs, dense[a][s], atol=1e-15)
            assert expected == pytest.approx(mdp.R[s, a], abs=1e-12)
        if mdp.terminal[s]:
            assert all(out == [(1.0, s, 0.0, True)] for out in row.values())


def test_value_iteration_on_table_P_matches_the_library():
    """A tabular tool that only knows the toy-text format finds the library's optimal values."""
    env = GridWorldEnv("paper", slip=0.1)
    P = env.P
    V = np.zeros(len(P))
    for _ in range(2000):
        Q = np.array([[sum(p * (r + (0.0 if t else V[n])) for p, n, r, t in P[s][a]) for a in range(5)]
                      for s in range(len(P))])
        V_new = Q.max(axis=1)
        if np.max(np.abs(V_new - V)) < 1e-11:
            break
        V = V_new
    ref = lmdp.value_iteration(env.mdp).V
    np.testing.assert_allclose(V_new, ref, atol=1e-8)


def test_greedy_rollout_earns_the_optimal_value():
    env = GridWorldEnv("paper")
    res = lmdp.value_iteration(env.mdp)
    Q = env.mdp.q_values(res.V)
    obs, _ = env.reset(seed=0)
    total, done, steps = 0.0, False, 0
    while not done:
        obs, reward, done, _, _ = env.step(int(np.argmax(Q[obs])))
        total += reward
        steps += 1
        assert steps < 200
    assert total == pytest.approx(res.V[env.grid.start], abs=1e-9)
    assert obs in env.grid.goals


def test_slip_frequencies():
    """With slip s, action a does b with probability (1 - s) [a == b] + s / 5."""
    env = GridWorldEnv("; open\n...\n.X.\n..$", slip=0.5)  # from the centre every move is admissible
    env.reset(seed=3)
    counts = np.zeros(env.grid.n_states)
    n = 4000
    for _ in range(n):
        env.reset(options={"start": 4})
        counts[env.step(UP)[0]] += 1
    expected = np.zeros(env.grid.n_states)
    expected[[1, 7, 3, 5, 4]] = [0.6, 0.1, 0.1, 0.1, 0.1]  # up, down, left, right, stay
    # binomial standard errors; 4.5 sigma keeps this fixed-seed check far from a flaky edge
    sigma = np.sqrt(expected * (1 - expected) / n)
    assert np.all(np.abs(counts / n - expected) <= 4.5 * sigma + 1e-12)


# ---------------------------------------------------------------------------- seeding and starts
def trajectory(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated))
        if terminated:
            obs, _ = env.reset()
            out.append(obs)
    return out


def test_same_seed_same_trajectory():
    actions = np.random.default_rng(0).integers(0, 5, size=300).tolist()
    a = trajectory(GridWorldEnv("paper", slip=0.5), 7, actions)
    b = trajectory(GridWorldEnv("paper", slip=0.5), 7, actions)
    c = trajectory(GridWorldEnv("paper", slip=0.5), 8, actions)
    assert a == b
    assert a != c


def test_random_start_without_x_is_seeded_and_uniform_over_non_terminal():
    env, other = GridWorldEnv("...\n.O.\n..$"), GridWorldEnv("...\n.O.\n..$")
    starts = [env.reset(seed=s)[0] for s in range(200)]
    assert starts == [other.reset(seed=s)[0] for s in range(200)]
    assert set(starts) == set(np.flatnonzero(~env.mdp.terminal).tolist())
    env.reset(seed=0)
    unseeded = [env.reset()[0] for _ in range(50)]
    other.reset(seed=0)
    assert unseeded == [other.reset()[0] for _ in range(50)]


def test_start_argument_and_reset_option():
    env = GridWorldEnv(TINY, start=(2, 0))
    assert env.reset()[0] == 6
    assert env.reset(options={"start": 2})[0] == 2
    assert env.reset(options={"start": (0, 1)})[0] == 1
    assert env.reset(options={"start": None})[0] == 6
    assert env.reset(options={})[0] == 6
    assert GridWorldEnv(TINY, start=np.int64(3)).reset()[0] == 3


@pytest.mark.parametrize("start, match", [
    (4, "terminal"),
    ((1, 1), "terminal"),
    (9, "out of range"),
    (-1, "out of range"),
    ((5, 0), "outside"),
    ((0, 0, 0), "pair"),
    (1.5, "state index"),
    (True, "state index"),
])
def test_bad_start(start, match):
    error = TypeError if isinstance(start, (bool, float)) else ValueError  # not an integer: a wrong type
    with pytest.raises(error, match=match):
        GridWorldEnv(TINY, start=start)
    env = GridWorldEnv(TINY)
    with pytest.raises(error, match=match):
        env.reset(options={"start": start})


def test_obstacle_start_and_unknown_option():
    with pytest.raises(ValueError, match="obstacle"):
        GridWorldEnv("X#$", start=(0, 1))
    with pytest.raises(ValueError, match="unknown reset options"):
        GridWorldEnv(TINY).reset(options={"strat": 1})


# ---------------------------------------------------------------------------- rendering
def test_ansi_marks_the_agent():
    env = GridWorldEnv(TINY, render_mode="ansi")
    env.reset()
    assert env.render() == "@..\n.O.\n..$\n"
    env.step(RIGHT)
    assert env.render() == "X@.\n.O.\n..$\n"
    env.step(RIGHT)
    env.step(DOWN)
    env.step(DOWN)
    assert env.render() == "X..\n.O.\n..@\n"  # on the goal


def test_ansi_paper_map_rows():
    env = gym.make("lmdp/GridWorld-v0", map="paper", render_mode="ansi")
    env.reset(seed=0)
    text = env.render()
    rows = text.splitlines()
    assert len(rows) == 10 and all(len(r) == 19 for r in rows)
    assert rows[0].startswith("@.....#")
    assert text.replace("@", "X", 1) == env.unwrapped.grid.render() + "\n"


def test_rgb_array_shape_and_content():
    env = GridWorldEnv(TINY, render_mode="rgb_array", cell_size=10)
    env.reset()
    img = env.render()
    assert img.shape == (30, 30, 3) and img.dtype == np.uint8
    assert tuple(img[15, 15]) == COLOURS["O"]  # the hole's centre
    assert tuple(img[25, 25]) == COLOURS["$"]
    assert tuple(img[5, 5]) == AGENT_COLOUR  # the agent on the start cell
    assert tuple(img[1, 1]) == COLOURS["X"]  # the start cell's corner, around the agent
    env.step(RIGHT)
    img2 = env.render()
    assert tuple(img2[5, 5]) == COLOURS["X"] and tuple(img2[5, 15]) == AGENT_COLOUR
    assert not np.shares_memory(img, img2)
    img2[:] = 0  # the caller owns the frame
    assert tuple(env.render()[5, 15]) == AGENT_COLOUR


def test_rgb_array_default_size():
    env = GridWorldEnv("paper", render_mode="rgb_array")
    env.reset()
    h, w, c = env.render().shape
    assert c == 3 and h == 10 * env.cell_size and w == 19 * env.cell_size
    assert max(h, w) <= 512
    big = GridWorldEnv(GridWorld.open(600, 300, goal=(0, 0), start=(5, 5)), render_mode="rgb_array")
    big.reset()
    assert big.render().shape == (600, 300, 3)  # one pixel per cell: the agent is a red pixel
    assert tuple(big.render()[5, 5]) == AGENT_COLOUR


def test_render_without_mode_warns_and_returns_none():
    env = GridWorldEnv(TINY)
    env.reset()
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("kwargs, error, match", [
    ({"render_mode": "human"}, ValueError, "render_mode must be None or one of 'ansi', 'rgb_array'"),
    ({"slip": 1.5}, ValueError, "slip"),
    ({"slip": -0.1}, ValueError, "slip"),
    ({"hole_penalty": float("-inf")}, ValueError, "hole_penalty"),
    ({"cell_size": 0}, ValueError, "cell_size"),
    ({"cell_size": 2.5}, TypeError, "cell_size"),
    ({"map": "nonesuch"}, ValueError, "built-in"),
    ({"map": 3}, TypeError, "map must be"),
    ({"map": "X..q$\n....."}, lmdp.MapError, "unknown character"),
])
def test_bad_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        GridWorldEnv(**kwargs)


def test_missing_map_file():
    with pytest.raises(FileNotFoundError):
        GridWorldEnv("no/such/map.txt")


@pytest.mark.parametrize("action", [5, -1, 1.5, True, "up", None, np.array([1, 2])])
def test_bad_actions(action):
    env = GridWorldEnv(TINY)
    env.reset()
    with pytest.raises(InvalidActionError) as info:
        env.step(action)
    assert isinstance(info.value, InvalidAction) and isinstance(info.value, ValueError)


def test_numpy_actions_and_step_before_reset():
    env = GridWorldEnv(TINY)
    with pytest.raises(ResetNeeded):
        env.step(0)
    env.reset()
    assert env.step(np.int64(RIGHT))[0] == 1
    assert env.step(np.array(DOWN))[0] == 4
    assert env.state == 4 and env.last_action == DOWN
