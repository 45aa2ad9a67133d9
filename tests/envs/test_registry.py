"""Every environment id the library registers passes gymnasium's ``check_env``.

The ids are read from gymnasium's registry after ``import lmdp.envs`` (every id in the ``lmdp``
namespace, and every id whose entry point is in ``lmdp``), not from a list kept by hand, so a new
environment cannot escape the check: registered without an entry in :data:`MAKE_KWARGS`, it is
made with its registered defaults, and fails here if those do not make a valid environment.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import lmdp  # noqa: E402
import lmdp.envs  # noqa: E402 - registers the ids

#: Keywords for ``gymnasium.make`` where the registered defaults do not make an environment.
MAKE_KWARGS = {
    "lmdp/LMDP-v0": lambda: {"model": lmdp.GridWorld.named("tiny", hole_reward=-10.0).to_lmdp()},
}


def _entry_module(spec) -> str:
    entry = spec.entry_point
    return entry.split(":")[0] if isinstance(entry, str) else getattr(entry, "__module__", "")


def _registered() -> list[str]:
    return sorted(env_id for env_id, spec in gym.registry.items()
                  if env_id.startswith("lmdp/") or _entry_module(spec).split(".")[0] == "lmdp")


REGISTERED = _registered()


def test_the_registry_holds_exactly_the_documented_ids():
    assert REGISTERED, "import lmdp.envs registered no environment"
    assert set(REGISTERED) == set(lmdp.envs.ENV_IDS)
    for env_id in REGISTERED:
        assert env_id.startswith("lmdp/"), f"{env_id}: lmdp environments live in the lmdp namespace"
        assert _entry_module(gym.spec(env_id)).startswith("lmdp.envs"), env_id
    assert set(MAKE_KWARGS) <= set(REGISTERED), "MAKE_KWARGS names an id that is not registered"


@pytest.mark.parametrize("env_id", REGISTERED)
def test_check_env_on_every_registered_id(env_id):
    """check_env on the unwrapped env of ``gym.make`` (it carries the spec, so check_env also
    re-makes it in every render mode of its metadata), with every warning an error."""
    kwargs = MAKE_KWARGS.get(env_id, dict)()
    env = gym.make(env_id, **kwargs)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(env.unwrapped)
        # and the wrapped env runs an episode step through gymnasium's own wrappers
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and np.ndim(reward) == 0
    finally:
        env.close()
