"""Helpers for the environment tests (not a test module)."""

from __future__ import annotations

import numpy as np

from lagnet_envs import physics

SYSTEMS = ("pendulum", "acrobot")
PIXEL_IDS = ("LagPendulumPixel-v0", "LagAcrobotPixel-v0")


def system_of(env_id: str) -> str:
    return "pendulum" if "Pendulum" in env_id else "acrobot"


def random_states(
    params: physics.Params, n: int, rng: np.random.Generator, *, q_max: float, qd_max: float
) -> np.ndarray:
    """``(n, state_dim)`` states with angles in ``+-q_max`` (rad) and velocities in ``+-qd_max`` (rad/s)."""
    q = rng.uniform(-q_max, q_max, size=(n, params.q_dim))
    qd = rng.uniform(-qd_max, qd_max, size=(n, params.q_dim))
    return np.concatenate([q, qd], axis=1)


def torque_to_action(torque: float, env) -> np.ndarray | int:
    """The env action that applies ``torque`` (an index for a discrete acrobot)."""
    task = env.unwrapped.task
    if task.continuous:
        return np.array([torque], dtype=np.float32)
    return int(round(torque / task.params.max_torque)) + 1
