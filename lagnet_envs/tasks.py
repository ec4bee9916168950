"""Tasks: what an episode is (start, actions, reward, termination), apart from physics.

As in dm_control, the physics (:mod:`lagnet_envs.physics`) knows nothing of rewards; a
task turns a physical system into gymnasium's Pendulum-v1, Acrobot-v1 or CartPole-v1, or
dm_control's cartpole swing-up. All functions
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
from lagnet_envs.physics import (
    PRISMATIC,
    SCALAR_ERRORS,
    SCALAR_EXACT,
    AcrobotParams,
    CartPoleParams,
    Params,
    PendulumParams,
    ScalarMath,
)

__all__ = [
    "Task",
    "PendulumTask",
    "AcrobotTask",
    "CartPoleBalanceTask",
    "CartPoleSwingupTask",
    "TASKS",
    "task_for",
    "tolerance",
    "EPISODE_STEPS",
]


#: Steps after which ``TimeLimit`` truncates an episode, as gymnasium's Pendulum-v1 / Acrobot-v1 /
#: CartPole-v1. Both cartpole tasks last 500 steps: CartPole-v1's limit, and for the swing-up
#: dm_control's 10 s episode (1,000 steps of 0.01 s there, 500 of CartPole-v1's 0.02 s here).
EPISODE_STEPS = {"pendulum": 200, "acrobot": 500, "cartpole": 500}
#: CartPole-v1's bound on ``|theta|`` (rad), 12 degrees, in gymnasium's expression.
THETA_THRESHOLD = 12 * 2 * math.pi / 360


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


_SIGMOIDS = ("gaussian", "quadratic")


def tolerance(
    x: float | np.ndarray,
    *,
    bounds: tuple[float, float] = (0.0, 0.0),
    margin: float,
    sigmoid: str = "gaussian",
    value_at_margin: float = 0.1,
    xp=np,
) -> float | np.ndarray:
    """dm_control's ``rewards.tolerance``: 1 inside ``bounds``, falling smoothly outside.

    At a distance ``d`` from the nearest bound the value is ``sigmoid(d / margin)``, which is 1 at 0
    and ``value_at_margin`` at 1: ``gaussian``, ``value_at_margin ** (d / margin)^2``; ``quadratic``,
    ``max(1 - (1 - value_at_margin) (d / margin)^2, 0)`` (zero from ``d = margin / sqrt(1 -
    value_at_margin)`` on). Only the two sigmoids the cartpole's reward uses are written here.

    Args:
        x: the value(s); floats (with ``xp=ScalarMath``) or arrays.
        bounds: ``(lower, upper)``, the interval where the value is 1.
        margin: the scale of the fall, > 0.
        sigmoid: ``"gaussian"`` or ``"quadratic"``.
        value_at_margin: in ``(0, 1)`` for ``gaussian``, ``[0, 1)`` for ``quadratic``.

    Raises:
        ValueError: an unknown sigmoid, ``lower > upper``, ``margin <= 0`` or ``value_at_margin`` out of range.
    """
    lower, upper = bounds
    if sigmoid not in _SIGMOIDS:
        raise ValueError(f"unknown sigmoid {sigmoid!r}; expected one of {_SIGMOIDS}")
    if not lower <= upper:
        raise ValueError(f"bounds must be (lower, upper) with lower <= upper, got {bounds!r}")
    if not margin > 0:
        raise ValueError(f"margin must be > 0, got {margin!r}")
    if not (0 <= value_at_margin < 1 if sigmoid == "quadratic" else 0 < value_at_margin < 1):
        interval = "[0, 1)" if sigmoid == "quadratic" else "(0, 1)"
        raise ValueError(f"value_at_margin of the {sigmoid} sigmoid must be in {interval}, got {value_at_margin!r}")
    d = xp.maximum(xp.maximum(lower - x, x - upper), 0.0) / margin  # 0 inside the bounds
    if sigmoid == "gaussian":
        s = d * math.sqrt(-2.0 * math.log(value_at_margin))
        return xp.exp(-0.5 * (s * s))
    s = d * math.sqrt(1.0 - value_at_margin)
    return xp.maximum(1.0 - s * s, 0.0)


def cartpole_fell(x: float | np.ndarray, th: float | np.ndarray, rail: float) -> bool | np.ndarray:
    """CartPole-v1's termination: the cart beyond ``+-rail`` or the pole beyond 12 degrees (nan: False)."""
    return (x < -rail) | (x > rail) | (th < -THETA_THRESHOLD) | (th > THETA_THRESHOLD)


def cartpole_swingup_reward(x, th, thd, u, xp=np):
    """dm_control's smooth cartpole reward, in ``[0, 1]``: ``upright * centered * small_control * small_velocity``.

    ``upright = (cos theta + 1) / 2``; ``centered = (1 + tolerance(x, margin=2)) / 2``;
    ``small_control = (4 + tolerance(u, margin=1, value_at_margin=0, sigmoid="quadratic")) / 5``
    with ``u`` the action in ``[-1, 1]`` (the force over ``max_force``); ``small_velocity = (1 +
    tolerance(theta_dot, margin=5)) / 2``. Multiplied in dm_control's order.
    """
    upright = (xp.cos(th) + 1.0) / 2.0
    centered = (1.0 + tolerance(x, margin=2.0, xp=xp)) / 2.0
    small_control = (4.0 + tolerance(u, margin=1.0, value_at_margin=0.0, sigmoid="quadratic", xp=xp)) / 5.0
    small_velocity = (1.0 + tolerance(thd, margin=5.0, xp=xp)) / 2.0
    return upright * small_control * small_velocity * centered


@dataclass(frozen=True)
class Task:
    """The episode rules of one system.

    Attributes:
        params: the physical system.
        continuous: Box actions (always true for the pendulum); else ``Discrete(num_discrete)``.

    Class attributes:
        system: the name of the physical system, a key of :data:`physics.SYSTEMS`.
        name: the task's name within the system, a value of :data:`TASKS`.
        num_discrete: the discrete actions, mapped evenly onto ``[-max_input, max_input]``.
        normalized: a Box action in ``[-1, 1]`` scaled by ``max_input`` (dm_control's actuator
            convention), instead of a Box in the input's own units ``[-max_input, max_input]``.
    """

    params: Params
    continuous: bool = True

    system = ""
    name = ""
    num_discrete = 3
    normalized = False

    @property
    def max_episode_steps(self) -> int:
        """The registered time limit, :data:`EPISODE_STEPS` of the system."""
        return EPISODE_STEPS[self.system]

    # ----------------------------------------------------------------- actions
    def action_space(self) -> spaces.Space:
        if not self.continuous:
            return spaces.Discrete(self.num_discrete)
        t = np.float32(1.0 if self.normalized else self.params.max_input)
        return spaces.Box(-t, t, shape=(1,), dtype=np.float32)

    def torque(self, action: np.ndarray | int, *, batch: tuple[int, ...] = ()) -> np.ndarray:
        """Validate ``action`` (one per batch element) and map it to the input ``u`` (a torque or a force).

        Box actions are clipped to the bounds (as gymnasium's Pendulum-v1 does); a wrong
        shape, a non-finite value or an invalid discrete index raises ``ValueError``.

        Returns:
            ``batch``-shaped float64 inputs.
        """
        a = None if batch else self._scalar_action(action)
        if a is not None:  # one action of the usual types, without numpy's per-call cost
            return np.float64(self._action_torque(a, ScalarMath))
        return self._action_torque(self._array_action(action, batch), np)

    def _action_torque(self, a: float | np.ndarray, xp) -> float | np.ndarray:
        """The input of validated float64 action values: clipped Box values, or discrete indices
        ``0 .. n - 1`` spread evenly over ``[-max_input, max_input]`` (Discrete(3): -1, 0, +1 times it)."""
        t = self.params.max_input
        if self.continuous:
            if self.normalized:
                return xp.minimum(xp.maximum(a, -1.0), 1.0) * t
            return xp.minimum(xp.maximum(a, -t), t)  # np.clip, for finite values
        return (2.0 * a / (self.num_discrete - 1) - 1.0) * t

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
        if not 0 <= action < self.num_discrete:
            raise ValueError(f"action out of the action space Discrete({self.num_discrete}): {action!r}")
        return float(action)

    def _array_action(self, action: object, batch: tuple[int, ...]) -> np.ndarray:
        """Actions as a validated ``batch``-shaped float64 array (indices for a Discrete space)."""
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
        n = self.num_discrete
        if a.shape != batch or a.dtype.kind not in "iu":
            raise ValueError(
                f"action must be an integer of shape {batch} in Discrete({n}), got {action!r} "
                f"(shape {a.shape}, dtype {a.dtype})"
            )
        if np.any((a < 0) | (a >= n)):
            raise ValueError(f"action out of the action space Discrete({n}): {action!r}")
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
        """Bounds of :meth:`observe`: +-1 for cos/sin, unbounded for prismatic coordinates and velocities."""
        high: list[float] = []
        for joint in self.params.joints:
            high += [np.inf] if joint == PRISMATIC else [1.0, 1.0]
        high = np.array(high + [np.inf] * self.params.q_dim, dtype=np.float32)
        return spaces.Box(-high, high, dtype=np.float32)

    def observe(self, state: np.ndarray) -> np.ndarray:
        """The state observation, float32: per joint ``(cos q, sin q)`` if revolute (an angle is
        observed on the circle, never wrapped by hand), ``q`` itself if prismatic; then the velocities."""
        n = self.params.q_dim
        parts = []
        for i, joint in enumerate(self.params.joints):
            q = state[..., i : i + 1]
            parts += [q] if joint == PRISMATIC else [np.cos(q), np.sin(q)]
        return np.concatenate([*parts, state[..., n:]], axis=-1).astype(np.float32)


@dataclass(frozen=True)
class PendulumTask(Task):
    """Gymnasium's Pendulum-v1: swing up and balance; reward in ``[-16.27, 0]``."""

    params: PendulumParams = PendulumParams()
    system = "pendulum"
    name = "swingup"

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(low=[-np.pi, -1.0], high=[np.pi, 1.0])

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        if _is_float64_state(state, 2) and isinstance(torque, float):  # np.float64 is a float
            th, thd = state.tolist()
            return np.float64(pendulum_reward(th, thd, float(torque)))
        return pendulum_reward(state[..., 0], state[..., 1], torque)


@dataclass(frozen=True)
class AcrobotTask(Task):
    """Gymnasium's Acrobot-v1: raise the tip above one link length; -1 per step until then."""

    params: AcrobotParams = AcrobotParams()
    continuous: bool = False
    system = "acrobot"
    name = "swingup"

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


@dataclass(frozen=True)
class CartPoleTask(Task):
    """What the cartpole's two tasks share: two discrete actions (push left, push right, at
    ``max_force``) or a Box action in ``[-1, 1]`` times ``max_force`` (dm_control's gear)."""

    params: CartPoleParams = CartPoleParams()
    system = "cartpole"
    num_discrete = 2
    normalized = True


@dataclass(frozen=True)
class CartPoleBalanceTask(CartPoleTask):
    """Gymnasium's CartPole-v1: keep the pole within 12 degrees and the cart within the rail; +1 per step."""

    continuous: bool = False
    name = "balance"

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        # CartPole-v1 draws (x, x_dot, theta, theta_dot) ~ U(-0.05, 0.05) in that order: the same
        # draws, reordered to (x, theta, x_dot, theta_dot), so a seed starts where CartPole-v1's does.
        x, xd, th, thd = rng.uniform(low=-0.05, high=0.05, size=(4,))
        return np.array([x, th, xd, thd])

    def terminated(self, state: np.ndarray) -> np.ndarray:
        if _is_float64_state(state, 4):
            x, th = state.tolist()[:2]
            return np.bool_(cartpole_fell(x, th, self.params.rail))
        return cartpole_fell(state[..., 0], state[..., 1], self.params.rail)

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        """1 for every step, the one that ends the episode included (CartPole-v1's default reward)."""
        if next_state.ndim == 1:
            return np.float64(1.0)
        return np.ones(next_state.shape[:-1])


@dataclass(frozen=True)
class CartPoleSwingupTask(CartPoleTask):
    """dm_control's cartpole swing-up: start hanging down, reward :func:`cartpole_swingup_reward`, no termination."""

    continuous: bool = True
    name = "swingup"

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """dm_control's swing-up start: ``x, theta - pi, x_dot, theta_dot ~ N(0, 0.01^2)`` each."""
        noise = 0.01 * rng.standard_normal(4)
        return np.array([noise[0], np.pi + noise[1], noise[2], noise[3]])

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        """The reward of the state reached (dm_control rewards the state after the step) and of the action."""
        t = self.params.max_input
        if _is_float64_state(next_state, 4) and isinstance(torque, float) and SCALAR_EXACT:
            x, th, _, thd = next_state.tolist()
            try:
                return np.float64(cartpole_swingup_reward(x, th, thd, float(torque) / t, ScalarMath))
            except SCALAR_ERRORS:  # math.cos(inf); numpy returns nan
                pass
        s = next_state
        return cartpole_swingup_reward(s[..., 0], s[..., 1], s[..., 3], torque / t)


#: The tasks of each system by name, the default first.
TASKS: dict[str, dict[str, type[Task]]] = {
    "pendulum": {"swingup": PendulumTask},
    "acrobot": {"swingup": AcrobotTask},
    "cartpole": {"balance": CartPoleBalanceTask, "swingup": CartPoleSwingupTask},
}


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


def task_for(system: str, *, task: str | None = None, continuous: bool | None = None, **params: float) -> Task:
    """The task ``task`` (by default the first of :data:`TASKS` ``[system]``) of ``system``, with
    physical-parameter overrides.

    Raises:
        TypeError: an unknown parameter name, a wrongly typed value, or a ``continuous`` that is not a bool.
        ValueError: an unknown system or task, a value out of range, or ``continuous=False`` for the pendulum.
    """
    if continuous is not None and not isinstance(continuous, (bool, np.bool_)):
        raise TypeError(f"continuous must be a bool, got {continuous!r}")
    p = physics.params_for(system, **params)
    tasks = TASKS[system]
    if task is None:
        task = next(iter(tasks))
    if task not in tasks:
        raise ValueError(f"unknown {system} task {task!r}; expected one of {sorted(tasks)}")
    cls = tasks[task]
    if system == "pendulum" and continuous is False:
        raise ValueError("the pendulum has continuous actions only; drop continuous=False")
    if continuous is None:
        return cls(p)
    return cls(p, continuous=bool(continuous))
