"""Helpers for the environment tests (not a test module)."""

from __future__ import annotations

import numpy as np

from lagnet_envs import physics

SYSTEMS = ("pendulum", "acrobot", "cartpole")
PIXEL_IDS = ("LagPendulumPixel-v0", "LagAcrobotPixel-v0", "LagCartPolePixel-v0", "LagCartPoleSwingupPixel-v0")
#: The cartpole's balance ids: Discrete(2) actions (no zero force) and a termination near rest.
BALANCE_IDS = ("LagCartPolePixel-v0", "LagCartPole-v0")


def system_of(env_id: str) -> str:
    if "CartPole" in env_id:
        return "cartpole"
    return "pendulum" if "Pendulum" in env_id else "acrobot"


def random_states(
    params: physics.Params, n: int, rng: np.random.Generator, *, q_max: float, qd_max: float
) -> np.ndarray:
    """``(n, state_dim)`` states with coordinates in ``+-q_max`` (rad, or m for the cart) and velocities in
    ``+-qd_max`` (rad/s, m/s)."""
    q = rng.uniform(-q_max, q_max, size=(n, params.q_dim))
    qd = rng.uniform(-qd_max, qd_max, size=(n, params.q_dim))
    return np.concatenate([q, qd], axis=1)


def torque_to_action(torque: float, env) -> np.ndarray | int:
    """The env action that applies the input ``torque`` (a force for the cartpole; an index for a
    discrete task, a fraction of ``max_force`` for the cartpole's Box)."""
    task = env.unwrapped.task
    t = task.params.max_input
    if task.continuous:
        return np.array([torque / t if task.normalized else torque], dtype=np.float32)
    return int(round((torque / t + 1.0) * (task.num_discrete - 1) / 2.0))


def rest_state(env_id: str) -> np.ndarray | None:
    """A start that a zero input keeps at rest forever (the cartpole's upright equilibrium), else None."""
    return np.zeros(4) if env_id in BALANCE_IDS else None


def zero_input_kwargs(env_id: str) -> dict:
    """``gym.make`` kwargs under which an action applies no input (the balance task's Box)."""
    return {"continuous": True} if env_id in BALANCE_IDS else {}
