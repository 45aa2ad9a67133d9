"""Gymnasium environments: the chapter-5 grid world (MDP actions), LMDPs with concurrent actions, and a
grid world that changes while the agent walks it.

Importing this module registers, in the ``lmdp`` namespace:

==============================  ====================================================  =================
id                              environment                                           max_episode_steps
==============================  ====================================================  =================
``lmdp/GridWorld-v0``           :class:`GridWorldEnv`, ``map="paper"``                500
``lmdp/GridWorldLMDP-v0``       :class:`GridWorldLMDPEnv`, ``map="paper"``            500
``lmdp/LMDP-v0``                :class:`LMDPEnv` (pass ``model=``)                    none
``lmdp/DynamicGridWorld-v0``    :class:`DynamicGridWorldEnv`, ``map="detour"``        500
==============================  ====================================================  =================

``gymnasium.make("lmdp.envs:lmdp/GridWorld-v0")`` imports this module itself. gymnasium
(1.x has no plugin entry points) is an optional dependency: ``pip install lmdp[gym]``;
``import lmdp`` does not import it.

Examples
--------
>>> import gymnasium as gym
>>> import lmdp.envs
>>> env = gym.make("lmdp/GridWorld-v0", map="paper")
>>> env.observation_space, env.action_space
(Discrete(165), Discrete(5))
"""

try:
    import gymnasium as _gym
except ImportError as exc:  # pragma: no cover - exercised in a subprocess by the tests
    raise ImportError(
        "lmdp.envs needs gymnasium, an optional dependency: pip install lmdp[gym] "
        "(or pip install 'gymnasium>=1.0')",
        name=exc.name,
    ) from exc

from .concurrent import GridWorldLMDPEnv, LMDPEnv
from .dynamic import DynamicGridWorldEnv
from .gridworld import GridWorldEnv, InvalidActionError

__all__ = ["DynamicGridWorldEnv", "GridWorldEnv", "GridWorldLMDPEnv", "InvalidActionError", "LMDPEnv", "ENV_IDS"]

#: The ids this module registers.
ENV_IDS = ("lmdp/GridWorld-v0", "lmdp/GridWorldLMDP-v0", "lmdp/LMDP-v0", "lmdp/DynamicGridWorld-v0")

_SPECS = (
    ("lmdp/GridWorld-v0", "lmdp.envs.gridworld:GridWorldEnv", 500, {"map": "paper"}),
    ("lmdp/GridWorldLMDP-v0", "lmdp.envs.concurrent:GridWorldLMDPEnv", 500, {"map": "paper"}),
    ("lmdp/LMDP-v0", "lmdp.envs.concurrent:LMDPEnv", None, {}),
    ("lmdp/DynamicGridWorld-v0", "lmdp.envs.dynamic:DynamicGridWorldEnv", 500, {"map": "detour"}),
)


def _register() -> None:
    for env_id, entry_point, steps, kwargs in _SPECS:
        if env_id not in _gym.registry:  # importing twice (e.g. a reload) must not warn
            _gym.register(id=env_id, entry_point=entry_point, max_episode_steps=steps, kwargs=kwargs)


_register()
