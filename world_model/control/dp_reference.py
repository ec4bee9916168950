"""The physical limit of a 1-DOF task: finite-horizon dynamic programming on the true physics and reward.

:func:`reference_tables` runs :func:`world_model.control.dp.value_iteration` on
:func:`lagnet_envs.physics.rk4_step` and the task's reward (for the pendulum, Pendulum-v1's)
over a grid of the true ``(theta, theta_dot)``, the torques of the action space and the task's
episode length. :class:`ReferencePolicy` is its greedy one-step lookahead from the true state;
:func:`reference_returns` plays it on real episodes, and :func:`expected_optimum` is the table's
optimal return averaged over the task's start distribution. Controllers are judged by their
regret to it on the same episodes (``benchmarks/control_seeds.py``, method ``dp-true``).

This is a reference, not a controller of the pixel env: it reads the true state and the true
reward. :class:`world_model.control.dp.DPController` is the same computation in a learned
model's coordinates, from pixels.
"""

from __future__ import annotations

import numpy as np

from lagnet_envs import physics
from lagnet_envs.tasks import Task, task_for
from world_model.control.dp import (
    ANGLE_POINTS,
    TORQUE_POINTS,
    VELOCITY_MARGIN,
    VELOCITY_POINTS,
    Grid,
    StepFn,
    TransitionReward,
    ValueTables,
    free_motion_speed,
    value_iteration,
)

__all__ = ["true_model", "reference_tables", "ReferencePolicy", "reference_returns", "expected_optimum",
           "default_system"]


def default_system() -> str:
    """The system the functions here default to: the first declared system of one revolute joint."""
    from lagnet_envs import systems

    for name in systems.names():
        if tuple(j.kind for j in systems.get(name).joints) == (physics.REVOLUTE,):
            return name
    raise ValueError("no declared system has one revolute joint; pass system=")


def true_model(task: Task) -> tuple[StepFn, TransitionReward]:
    """The task's true step (RK4 of the physics over one control period) and reward, batched."""
    if task.params.q_dim != 1 or task.params.joints[0] != physics.REVOLUTE:
        raise ValueError(f"dynamic programming on a grid needs one revolute joint; the {task.system} has "
                         f"joints {task.params.joints}")

    def step(states: np.ndarray, torques: np.ndarray) -> np.ndarray:
        return physics.rk4_step(np.asarray(states, dtype=np.float64), np.asarray(torques, dtype=np.float64),
                                task.params)

    def reward(states: np.ndarray, torques: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        return np.asarray(task.reward(states, torques, next_states), dtype=np.float64)

    return step, reward


def _torques(task: Task, count: int) -> np.ndarray:
    if not task.continuous:
        return np.array([float(task.torque(i)) for i in range(task.num_discrete)])
    t = task.params.max_input
    return np.linspace(-t, t, count)


def reference_tables(system: str | None = None, *, angles: int = ANGLE_POINTS, velocities: int = VELOCITY_POINTS,
                     torques: int = TORQUE_POINTS, horizon: int | None = None, velocity_bound: float | None = None,
                     progress: bool = False) -> ValueTables:
    """The optimal value tables of ``system``'s default task on its true physics.

    Args:
        system: a system of one revolute joint (default: :func:`default_system`).
        angles, velocities: the grid's points.
        torques: evenly spaced torques over the action bounds (a Discrete task: its choices).
        horizon: steps (default: the task's episode length).
        velocity_bound: the grid's (default: ``VELOCITY_MARGIN`` times :func:`free_motion_speed`).
        progress: progress bars.
    """
    task = task_for(system or default_system())
    step, reward = true_model(task)
    horizon = task.max_episode_steps if horizon is None else horizon
    if velocity_bound is None:
        velocity_bound = VELOCITY_MARGIN * free_motion_speed(step, angles=angles, steps=horizon)
    grid = Grid(float(velocity_bound), angles, velocities)
    return value_iteration(step, reward, grid, _torques(task, torques), horizon, progress=progress)


class ReferencePolicy:
    """The greedy one-step lookahead of ``tables`` on the true state: call :meth:`reset` at an
    episode's start, then ``policy(state) -> torque`` once per step (``horizon - t`` steps to go at
    step ``t``; after the horizon, the longest table). ``system``: the tables' (default: :func:`default_system`)."""

    def __init__(self, tables: ValueTables, system: str | None = None) -> None:
        self.tables = tables
        self.task = task_for(system or default_system())
        self.step, self.reward = true_model(self.task)
        self.t = 0

    def reset(self) -> None:
        self.t = 0

    def __call__(self, state: np.ndarray) -> float:
        h = self.tables.horizon
        remaining = min(max(h - self.t, 1), h)
        self.t += 1
        return float(self.tables.lookahead(self.step, self.reward, np.asarray(state, dtype=np.float64)[None],
                                           remaining)[0])


def reference_returns(tables: ValueTables, seeds: list[int], system: str | None = None) -> list[float]:
    """Returns of :class:`ReferencePolicy` on the real env's episodes with these seeds (the state env;
    its episodes start where the pixel env's of the same seeds do)."""
    import gymnasium as gym

    from lagnet_envs.envs import LagEnv

    policy = ReferencePolicy(tables, system)
    env = gym.wrappers.TimeLimit(LagEnv(policy.task.system, pixels=False), policy.task.max_episode_steps)
    returns = []
    for seed in seeds:
        _, info = env.reset(seed=seed)
        policy.reset()
        state, done, total = info["state"], False, 0.0
        while not done:
            _, reward, terminated, truncated, info = env.step(np.array([policy(state)], dtype=np.float32))
            state = info["state"]
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return returns


def expected_optimum(tables: ValueTables, system: str | None = None, *, samples: int = 100_000,
                     seed: int = 0) -> float:
    """The mean of ``V_horizon`` (interpolated) over ``samples`` draws of the task's start distribution
    (``system``: the tables', default :func:`default_system`)."""
    task = task_for(system or default_system())
    rng = np.random.default_rng(seed)
    starts = np.stack([task.initial_state(rng) for _ in range(samples)])
    return float(tables.value(starts, tables.horizon).mean())
