"""Tasks: what an episode is (start, actions, reward, termination), apart from physics.

As in dm_control, the physics (:mod:`lagnet_envs.physics`) knows nothing of rewards; a
task turns a physical system into gymnasium's Pendulum-v1 or Acrobot-v1. All functions
take batched numpy arrays with any leading dimensions; one unbatched state or action (a
single env's step) runs the same formula on Python floats, so its results are
bit-identical to the batched ones (see :mod:`lagnet_envs.physics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from lagnet_envs import physics
from lagnet_envs.physics import SCALAR_ERRORS, SCALAR_EXACT, AcrobotParams, Params, PendulumParams, ScalarMath

__all__ = ["Task", "PendulumTask", "AcrobotTask", "task_for", "EPISODE_STEPS"]


#: Steps after which ``TimeLimit`` truncates an episode, as gymnasium's Pendulum-v1 / Acrobot-v1.
EPISODE_STEPS = {"pendulum": 200, "acrobot": 500}


def _is_float64_state(state: object, dim: int) -> bool:
    return type(state) is np.ndarray and state.shape == (dim,) and state.dtype == np.float64


def angle_normalize(x: float | np.ndarray) -> float | np.ndarray:
    """Wrap angles to ``[-pi, pi)`` (Python's float ``%`` rounds as numpy's)."""
    return (x + np.pi) % (2 * np.pi) - np.pi


def pendulum_reward(th: float | np.ndarray, thd: float | np.ndarray, u: float | np.ndarray) -> float | np.ndarray:
    """Pendulum-v1's reward ``-(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)``, ``theta`` wrapped.

    ``x * x``, not ``x**2``: numpy's scalar power can differ from the array square by one ulp.
    """
    th = angle_normalize(th)
    return -(th * th + 0.1 * (thd * thd) + 0.001 * (u * u))


def acrobot_tip_up(t1: float | np.ndarray, t2: float | np.ndarray, xp=np) -> bool | np.ndarray:
    """Acrobot-v1's goal: the tip more than one link length above the pivot."""
    return -xp.cos(t1) - xp.cos(t1 + t2) > 1.0


def acrobot_reward(done: bool | np.ndarray) -> float | np.ndarray:
    """Acrobot-v1's reward: -1 per step, 0 on the step that reaches the goal."""
    return done - 1.0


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

    @property
    def max_episode_steps(self) -> int:
        """The registered time limit, :data:`EPISODE_STEPS` of the system."""
        return EPISODE_STEPS[self.system]

    # ----------------------------------------------------------------- actions
    def action_space(self) -> spaces.Space:
        t = np.float32(self.params.max_torque)
        return spaces.Box(-t, t, shape=(1,), dtype=np.float32)

    def torque(self, action: np.ndarray | int, *, batch: tuple[int, ...] = ()) -> np.ndarray:
        """Validate ``action`` (one per batch element) and map it to the input torque ``u``.

        Box actions are clipped to the bounds (as gymnasium's Pendulum-v1 does); a wrong
        shape, a non-finite value or an invalid discrete index raises ``ValueError``.

        Returns:
            ``batch``-shaped float64 torques.
        """
        a = None if batch else self._scalar_action(action)
        if a is not None:  # one action of the usual types, without numpy's per-call cost
            return np.float64(self._action_torque(a, ScalarMath))
        return self._action_torque(self._array_action(action, batch), np)

    def _action_torque(self, a: float | np.ndarray, xp) -> float | np.ndarray:
        """The torque of validated float64 action values: clipped Box values, or Discrete(3) indices."""
        t = self.params.max_torque
        if self.continuous:
            return xp.minimum(xp.maximum(a, -t), t)  # np.clip, for finite values
        return (a - 1.0) * t

    def _scalar_action(self, action: object) -> float | None:
        """One action as a validated Python float, if it has one of the usual types; else None."""
        if self.continuous:
            if type(action) is not np.ndarray or action.shape != (1,) or action.dtype.kind not in "fiu":
                return None
            u = float(action[0])
            if not math.isfinite(u):
                raise ValueError(f"action must be finite, got {action!r}")
            return u
        if not isinstance(action, (int, np.integer)) or isinstance(action, bool):
            return None
        if not 0 <= action <= 2:
            raise ValueError(f"action out of the action space Discrete(3): {action!r}")
        return float(action)

    def _array_action(self, action: object, batch: tuple[int, ...]) -> np.ndarray:
        """Actions as a validated ``batch``-shaped float64 array (indices for Discrete(3))."""
        a = np.asarray(action)
        if self.continuous:
            if a.shape != batch + (1,) and not (batch == () and a.shape == ()):
                raise ValueError(f"action must have shape {batch + (1,)}, got shape {a.shape}")
            if a.dtype.kind not in "fiu":
                raise ValueError(f"action must be numeric, got dtype {a.dtype}")
            a = a.reshape(batch).astype(np.float64)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"action must be finite, got {action!r}")
            return a
        if a.shape != batch or a.dtype.kind not in "iu":
            raise ValueError(
                f"action must be an integer of shape {batch} in Discrete(3), got {action!r} "
                f"(shape {a.shape}, dtype {a.dtype})"
            )
        if np.any((a < 0) | (a > 2)):
            raise ValueError(f"action out of the action space Discrete(3): {action!r}")
        # in float64: an unsigned integer array minus 1 would wrap around at index 0
        return a.astype(np.float64)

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

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(low=[-np.pi, -1.0], high=[np.pi, 1.0])

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        if _is_float64_state(state, 2) and isinstance(torque, float):  # np.float64 is a float
            th, thd = state.tolist()
            return np.float64(pendulum_reward(th, thd, float(torque)))
        return pendulum_reward(state[..., 0], state[..., 1], torque)

    def observation_space(self) -> spaces.Box:
        high = np.array([1.0, 1.0, np.inf], dtype=np.float32)
        return spaces.Box(-high, high, dtype=np.float32)


@dataclass(frozen=True)
class AcrobotTask(Task):
    """Gymnasium's Acrobot-v1: raise the tip above one link length; -1 per step until then."""

    params: AcrobotParams = AcrobotParams()
    continuous: bool = False
    system = "acrobot"

    def action_space(self) -> spaces.Space:
        return super().action_space() if self.continuous else spaces.Discrete(3)

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(low=-0.1, high=0.1, size=(4,))

    def terminated(self, state: np.ndarray) -> np.ndarray:
        if SCALAR_EXACT and _is_float64_state(state, 4):
            t1, t2 = state.tolist()[:2]
            try:
                return np.bool_(acrobot_tip_up(t1, t2, ScalarMath))
            except SCALAR_ERRORS:  # math.cos(inf); numpy returns nan, hence False
                pass
        return acrobot_tip_up(state[..., 0], state[..., 1])

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        done = self.terminated(next_state)
        if done.ndim == 0:  # one state: a Python bool, as numpy's scalar arithmetic costs more
            return np.float64(acrobot_reward(bool(done)))
        return acrobot_reward(done)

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
        values = state.tolist()
        # a finite sum means no nan or inf (a few values <= STEP_STATE_MAX cannot overflow it)
        if math.isfinite(reward + sum(values)) and max(map(abs, values)) <= STEP_STATE_MAX:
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
