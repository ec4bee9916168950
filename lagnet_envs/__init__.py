"""Pixel pendulum, acrobot and cartpole environments for physics-aware world models.

Importing the package registers the environment ids with gymnasium::

    import gymnasium as gym
    import lagnet_envs

    env = gym.make("LagPendulumPixel-v0")   # obs (3, 32, 32) uint8
    venv = gym.make_vec("LagPendulumPixel-v0", num_envs=256, vectorization_mode="vector_entry_point")
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from lagnet_envs import datasets, physics, render, tasks
from lagnet_envs.envs import (
    FRAMES,
    LagAcrobotEnv,
    LagAcrobotPixelEnv,
    LagCartPoleEnv,
    LagCartPolePixelEnv,
    LagCartPoleSwingupEnv,
    LagCartPoleSwingupPixelEnv,
    LagPendulumEnv,
    LagPendulumPixelEnv,
)
from lagnet_envs.tasks import EPISODE_STEPS
from lagnet_envs.vector import LagVectorEnv

__all__ = [
    "physics",
    "render",
    "tasks",
    "datasets",
    "LagPendulumEnv",
    "LagPendulumPixelEnv",
    "LagAcrobotEnv",
    "LagAcrobotPixelEnv",
    "LagCartPoleEnv",
    "LagCartPolePixelEnv",
    "LagCartPoleSwingupEnv",
    "LagCartPoleSwingupPixelEnv",
    "LagVectorEnv",
    "ENV_IDS",
    "EPISODE_STEPS",
    "FRAMES",
]

__version__ = "0.1.0"

#: The ids of the real environments (the dream, ``LagDream-v0``, is registered too).
ENV_IDS = (
    "LagPendulumPixel-v0",
    "LagAcrobotPixel-v0",
    "LagPendulum-v0",
    "LagAcrobot-v0",
    "LagCartPolePixel-v0",
    "LagCartPole-v0",
    "LagCartPoleSwingupPixel-v0",
    "LagCartPoleSwingup-v0",
)

_SPECS = {  # id: (entry point class, vector entry point, system)
    "LagPendulumPixel-v0": ("LagPendulumPixelEnv", "pendulum_pixel", "pendulum"),
    "LagAcrobotPixel-v0": ("LagAcrobotPixelEnv", "acrobot_pixel", "acrobot"),
    "LagPendulum-v0": ("LagPendulumEnv", "pendulum_state", "pendulum"),
    "LagAcrobot-v0": ("LagAcrobotEnv", "acrobot_state", "acrobot"),
    "LagCartPolePixel-v0": ("LagCartPolePixelEnv", "cartpole_pixel", "cartpole"),
    "LagCartPole-v0": ("LagCartPoleEnv", "cartpole_state", "cartpole"),
    "LagCartPoleSwingupPixel-v0": ("LagCartPoleSwingupPixelEnv", "cartpole_swingup_pixel", "cartpole"),
    "LagCartPoleSwingup-v0": ("LagCartPoleSwingupEnv", "cartpole_swingup_state", "cartpole"),
}

for _id, (_cls, _vec, _system) in _SPECS.items():
    if _id not in registry:
        register(
            id=_id,
            entry_point=f"lagnet_envs.envs:{_cls}",
            vector_entry_point=f"lagnet_envs.vector:{_vec}",
            max_episode_steps=EPISODE_STEPS[_system],
        )

if "LagDream-v0" not in registry:
    # No max_episode_steps here: the episode length is the checkpoint's system's
    # (EPISODE_STEPS), so the dream env truncates itself; gym.make(...,
    # max_episode_steps=N) still adds a TimeLimit.
    register(
        id="LagDream-v0",
        entry_point="world_model.dream:LagDreamEnv",
        vector_entry_point="world_model.dream:make_dream_vec",
    )
