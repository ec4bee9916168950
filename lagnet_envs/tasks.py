"""Tasks: what an episode is (start, actions, reward, termination), apart from physics.

As in dm_control, the physics (:mod:`lagnet_envs.physics`) knows nothing of rewards; a
task turns a physical system into gymnasium's Pendulum-v1 or Acrobot-v1. All functions
take batched numpy arrays with any leading dimensions; one unbatched state or action (a
single env's step) takes a Python-float path with the same float64 operations, so its
results are bit-identical to the batched ones (see :mod:`lagnet_envs.physics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from lagnet_envs import physics
from lagnet_envs.physics import _SCALAR_EXACT, AcrobotParams, Params, PendulumParams

__all__ = ["Task", "PendulumTask", "AcrobotTask", "task_for", "check_step", "angle_normalize", "STEP_STATE_MAX"]


def _is_float64_state(state: object, dim: int) -> bool:
    return type(state) is np.ndarray and state.shape == (dim,) and state.dtype == np.float64


def angle_normalize(x: np.ndarray) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``."""
    return (x + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Task:
    """The episode rules of one system.

    Attributes:
        params: the physical system.
        continuous: Box torque actions (always true for the pendulum).
    """

    params: Params
    continuous: bool = True

    system = ""
    max_episode_steps = 0

    # ----------------------------------------------------------------- actions
    def action_space(self) -> spaces.Space:
        t = np.float32(self.params.max_torque)
        return spaces.Box(-t, t, shape=(1,), dtype=np.float32)

    def torque(self, action: np.ndarray, *, batch: tuple[int, ...] = ()) -> np.ndarray:
        """Validate ``action`` (one per batch element) and map it to the input torque ``u``.

        Box actions are clipped to the bounds (as gymnasium's Pendulum-v1 does); a wrong
        shape, a non-finite value or an invalid discrete index raises ``ValueError``.

        Returns:
            ``batch``-shaped float64 torques.
        """
        if not batch:
            u = self._scalar_torque(action)
            if u is not None:
                return u
        a = np.asarray(action)
        if self.continuous:
            if a.shape != batch + (1,) and not (batch == () and a.shape == ()):
                raise ValueError(f"action must have shape {batch + (1,)}, got shape {a.shape}")
            if a.dtype.kind not in "fiu":
                raise ValueError(f"action must be numeric, got dtype {a.dtype}")
            a = a.reshape(batch).astype(np.float64)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"action must be finite, got {action!r}")
            t = self.params.max_torque
            return np.clip(a, -t, t)
        if a.shape != batch or a.dtype.kind not in "iu":
            raise ValueError(
                f"action must be an integer of shape {batch} in Discrete(3), got {action!r} "
                f"(shape {a.shape}, dtype {a.dtype})"
            )
        if np.any((a < 0) | (a > 2)):
            raise ValueError(f"action out of the action space Discrete(3): {action!r}")
        # in float64: an unsigned integer array minus 1 would wrap around at index 0
        return (a.astype(np.float64) - 1.0) * self.params.max_torque

    def _scalar_torque(self, action: object) -> np.float64 | None:
        """:meth:`torque` of one action of the usual types, without numpy's per-call cost; else None."""
        t = self.params.max_torque
        if self.continuous:
            if type(action) is not np.ndarray or action.shape != (1,) or action.dtype.kind not in "fiu":
                return None
            u = float(action[0])
            if not math.isfinite(u):
                raise ValueError(f"action must be finite, got {action!r}")
            return np.float64(min(max(u, -t), t))  # np.clip, for a finite u
        if not isinstance(action, (int, np.integer)) or isinstance(action, bool):
            return None
        i = int(action)
        if not 0 <= i <= 2:
            raise ValueError(f"action out of the action space Discrete(3): {action!r}")
        return np.float64((float(i) - 1.0) * t)

    # ----------------------------------------------------------------- episodes
    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def terminated(self, state: np.ndarray) -> np.ndarray:
        return np.zeros(state.shape[:-1], dtype=bool)

    def observation_space(self) -> spaces.Box:
        raise NotImplementedError

    def observe(self, state: np.ndarray) -> np.ndarray:
        """The state observation (angles as cos/sin, velocities), float32."""
        n = self.params.q_dim
        q, qd = state[..., :n], state[..., n:]
        trig = np.stack([np.cos(q), np.sin(q)], axis=-1).reshape(q.shape[:-1] + (2 * n,))
        return np.concatenate([trig, qd], axis=-1).astype(np.float32)


@dataclass(frozen=True)
class PendulumTask(Task):
    """Gymnasium's Pendulum-v1: swing up and balance; reward in ``[-16.27, 0]``."""

    params: PendulumParams = PendulumParams()
    system = "pendulum"
    max_episode_steps = 200

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(low=[-np.pi, -1.0], high=[np.pi, 1.0])

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        if _is_float64_state(state, 2) and isinstance(torque, float):  # np.float64 is a float
            th, thd = state.tolist()
            u = float(torque)
            th = (th + math.pi) % (2 * math.pi) - math.pi  # angle_normalize: Python's % is numpy's
            return np.float64(-(th * th + 0.1 * (thd * thd) + 0.001 * (u * u)))
        th, thd = angle_normalize(state[..., 0]), state[..., 1]
        # x * x, not x**2: numpy's scalar power can differ from the array square by one ulp,
        # and a single env (scalars) must reproduce the vector env (arrays) exactly.
        return -(th * th + 0.1 * (thd * thd) + 0.001 * (torque * torque))

    def observation_space(self) -> spaces.Box:
        high = np.array([1.0, 1.0, np.inf], dtype=np.float32)
        return spaces.Box(-high, high, dtype=np.float32)


@dataclass(frozen=True)
class AcrobotTask(Task):
    """Gymnasium's Acrobot-v1: raise the tip above one link length; -1 per step until then."""

    params: AcrobotParams = AcrobotParams()
    continuous: bool = False
    system = "acrobot"
    max_episode_steps = 500

    def action_space(self) -> spaces.Space:
        return super().action_space() if self.continuous else spaces.Discrete(3)

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(low=-0.1, high=0.1, size=(4,))

    def terminated(self, state: np.ndarray) -> np.ndarray:
        if _SCALAR_EXACT and _is_float64_state(state, 4):
            t1, t2 = state.tolist()[:2]
            try:
                return np.bool_(-math.cos(t1) - math.cos(t1 + t2) > 1.0)
            except ValueError:  # math.cos(inf); numpy returns nan, hence False
                pass
        t1, t2 = state[..., 0], state[..., 1]
        return -np.cos(t1) - np.cos(t1 + t2) > 1.0

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        if type(next_state) is np.ndarray and next_state.ndim == 1:
            return np.float64(0.0 if self.terminated(next_state) else -1.0)
        return np.where(self.terminated(next_state), 0.0, -1.0)

    def observation_space(self) -> spaces.Box:
        high = np.array([1.0] * 4 + [np.inf] * 2, dtype=np.float32)
        return spaces.Box(-high, high, dtype=np.float32)


#: The largest state magnitude a step may reach: the state observations are float32.
STEP_STATE_MAX = float(np.finfo(np.float32).max)


def check_step(prev: np.ndarray, state: np.ndarray, reward: float | np.ndarray) -> None:
    """Raise ``ValueError`` if a step from ``prev`` diverged: a non-finite reward, or a state
    that is not finite or beyond :data:`STEP_STATE_MAX`.

    ``prev`` and ``state`` are ``(state_dim,)`` with a float ``reward`` (one env), or
    ``(N, state_dim)`` with ``(N,)`` rewards (a batch, whose message names the sub-envs).
    Checked after every step, so nothing downstream sees a NaN state or an infinite reward.
    """
    if state.ndim == 1:  # one env: Python floats beat numpy's per-call cost on 2 or 4 numbers
        if math.isfinite(reward) and all(-STEP_STATE_MAX <= x <= STEP_STATE_MAX for x in state.tolist()):
            return
        where, before, after = "", prev.tolist(), f"state {state.tolist()}, reward {reward}"
    else:
        bad = ~((np.abs(state) <= STEP_STATE_MAX).all(axis=-1) & np.isfinite(reward))
        if not bad.any():
            return
        i = np.flatnonzero(bad)
        where = f" of sub-environments {i.tolist()}"
        before, after = prev[i].tolist(), f"states {state[i].tolist()}, rewards {np.asarray(reward)[i].tolist()}"
    raise ValueError(
        f"the integration diverged in the step{where} from state {before} ({after}): "
        "use a smaller dt or more substeps, or a start state closer to rest"
    )


def task_for(system: str, *, continuous: bool | None = None, **params: float) -> Task:
    """The task of ``system`` with physical-parameter overrides.

    Raises:
        TypeError: an unknown parameter name, a wrongly typed value, or a ``continuous`` that is not a bool.
        ValueError: an unknown system, a value out of range, or ``continuous=False`` for the pendulum.
    """
    if continuous is not None and not isinstance(continuous, (bool, np.bool_)):
        raise TypeError(f"continuous must be a bool, got {continuous!r}")
    p = physics.params_for(system, **params)
    if system == "pendulum":
        if continuous is False:
            raise ValueError("the pendulum has continuous actions only; drop continuous=False")
        return PendulumTask(p)
    return AcrobotTask(p, continuous=bool(continuous))
