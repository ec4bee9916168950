"""Pixel environments of mechanical systems for physics-aware world models.

Each system (the pendulum, the acrobot, the cartpole, and any other) is one declaration in
:mod:`lagnet_envs.systems`; importing the package registers every declared id with gymnasium::

    import gymnasium as gym
    import lagnet_envs

    env = gym.make("LagPendulumPixel-v0")   # obs (3, 32, 32) uint8
    venv = gym.make_vec("LagPendulumPixel-v0", num_envs=256, vectorization_mode="vector_entry_point")
    lagnet_envs.systems.names()             # ('pendulum', 'acrobot', 'cartpole')
"""

from __future__ import annotations

from typing import Any

from gymnasium.envs.registration import register, registry

# First: the registry, whose declarations import the generic modules and register themselves
# (the generic modules look the declarations up in it, so it must exist before they are imported).
from lagnet_envs import systems

# isort: split
from lagnet_envs import datasets, envs, physics, render, tasks
from lagnet_envs.envs import FRAMES
from lagnet_envs.tasks import EPISODE_STEPS
from lagnet_envs.vector import LagVectorEnv

__version__ = "0.1.0"

#: The ids of the real environments, every registered system's (a live view; the dream,
#: ``LagDream-v0``, is registered too).
ENV_IDS = systems.LiveTuple(systems.env_ids)

__all__ = [
    "systems",
    "physics",
    "render",
    "tasks",
    "datasets",
    "LagVectorEnv",
    "ENV_IDS",
    "EPISODE_STEPS",
    "FRAMES",
    # and one env class per registered id (LagPendulumPixelEnv, ...), see lagnet_envs.envs
    *(systems.env_spec(i).class_name for i in systems.env_ids()),
]


def __getattr__(name: str) -> Any:
    """The env classes of the registered ids (``lagnet_envs.LagPendulumPixelEnv``, ...)."""
    return getattr(envs, name)


if "LagDream-v0" not in registry:
    # No max_episode_steps here: the episode length is the checkpoint's system's
    # (EPISODE_STEPS), so the dream env truncates itself; gym.make(...,
    # max_episode_steps=N) still adds a TimeLimit.
    register(
        id="LagDream-v0",
        entry_point="world_model.dream:LagDreamEnv",
        vector_entry_point="world_model.dream:make_dream_vec",
    )
