"""Tasks: what an episode is (start, actions, reward, termination), apart from physics.

As in dm_control, the physics (:mod:`lagnet_envs.physics`) knows nothing of rewards; a
task turns a physical system into an episode (gymnasium's Pendulum-v1, Acrobot-v1 or
CartPole-v1, dm_control's cartpole swing-up, ...). Each system's tasks are
:class:`Task` subclasses in its declaration module (:mod:`lagnet_envs.systems`); this module
holds what they share: the action conventions, the observation layout per joint, and the
helpers (:func:`tolerance`, :func:`angle_normalize`, :func:`check_step`). All functions take
batched numpy arrays with any leading dimensions; one unbatched state or action (a single
env's step) runs the same formula on Python floats, so its results are bit-identical to the
batched ones (see :mod:`lagnet_envs.physics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from lagnet_envs import physics, systems
from lagnet_envs.physics import PRISMATIC, Params, ScalarMath

__all__ = [
    "Task",
    "TASKS",
    "task_for",
    "tolerance",
    "angle_normalize",
    "check_step",
    "checked_speed",
    "is_one_state",
    "EPISODE_STEPS",
    "STEP_STATE_MAX",
    "NORMALIZED_ACTION_GRID",
]

#: Random Box actions in ``[-1, 1]`` (a ``normalized`` task's) are drawn on this grid by the data
#: policies: the input, the action times ``max_input``, is then exact in float32 for a
#: ``max_input`` of few significant bits (10 N), so a stored float32 input replays as an exact action.
NORMALIZED_ACTION_GRID = 2.0**-20


#: Steps after which ``TimeLimit`` truncates an episode of each system's default task (a live
#: view of the registry; every task states its own, :attr:`Task.episode_steps`).
EPISODE_STEPS = systems.view(lambda s: s.tasks[0].episode_steps)
#: The task classes of each system by name, the default first (a live view of the registry).
TASKS = systems.view(lambda s: {t.name: t for t in s.tasks})


def is_one_state(state: object, dim: int) -> bool:
    """Whether ``state`` is one unbatched float64 state ``(dim,)`` (a single env's step: the
    tasks then compute on Python floats, with the bits of the batched formula)."""
    return type(state) is np.ndarray and state.shape == (dim,) and state.dtype == np.float64


def angle_normalize(x: float | np.ndarray) -> float | np.ndarray:
    """Wrap angles to ``[-pi, pi)`` (Python's float ``%`` rounds as numpy's)."""
    return (x + np.pi) % (2 * np.pi) - np.pi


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
    value_at_margin)`` on). Only these two sigmoids are written here.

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


def checked_speed(max_speed: object) -> float:
    """``max_speed`` of :meth:`Task.reward_floor` as a float; ``ValueError`` unless a finite number >= 0."""
    if isinstance(max_speed, (bool, np.bool_)) or not isinstance(max_speed, (int, float, np.integer, np.floating)) \
            or not (math.isfinite(max_speed) and max_speed >= 0):
        raise ValueError(f"max_speed must be a finite number >= 0 (a joint speed), got {max_speed!r}")
    return float(max_speed)


@dataclass(frozen=True)
class Task:
    """The episode rules of one system; each system's module subclasses it once per task.

    A subclass implements :meth:`initial_state`, :meth:`reward` and (if it ends episodes)
    :meth:`terminated`, each with a scalar path of Python floats for one state
    (:func:`is_one_state`) bit-identical to the batched one, and :attr:`reward_range`; it sets
    the class attributes below and the default of ``params``. Its docstring holds the
    gymnasium-style sections of its environments' documentation (Description, Action Space,
    Rewards, Starting State, Episode End, Version History); the Observation Space and Arguments
    sections are written from the declaration.

    Attributes:
        params: the physical system.
        continuous: Box actions; else ``Discrete(num_discrete)``.

    Class attributes:
        name: the task's name within its system (``"swingup"``, ``"balance"``).
        env_ids: its gym ids, ``(pixels, state)``: observed as stacked frames, or as the state.
        episode_steps: the registered time limit (``TimeLimit`` truncates; ``step`` never does).
        terminates: whether :meth:`terminated` can ever be true.
        discrete_ok: whether ``continuous=False`` is allowed (a Discrete action space).
        num_discrete: the discrete actions, mapped evenly onto ``[-max_input, max_input]``.
        normalized: a Box action in ``[-1, 1]`` scaled by ``max_input`` (dm_control's actuator
            convention), instead of a Box in the input's own units ``[-max_input, max_input]``.
        goal_state: the state at rest the task drives toward, where the learned potential's maximum
            does not say it (a cart's place on its rail); controllers are shown it as an observation.
            None: the potential's maximum is the goal (the upright pendulum or acrobot).
        random_correlation: the correlation time (s) of the random actions that explore the task before
            anything has been learnt (the model-based loop's first episodes): a clipped Ornstein-Uhlenbeck
            input that keeps its sign for about that long, for a task whose input must pump energy in over
            many steps (an underactuated swing-up, where i.i.d. inputs average out). 0: i.i.d. uniform.
    """

    params: Params
    continuous: bool = True

    name: ClassVar[str] = ""
    env_ids: ClassVar[tuple[str, str]] = ("", "")
    episode_steps: ClassVar[int] = 0
    terminates: ClassVar[bool] = False
    discrete_ok: ClassVar[bool] = True
    num_discrete: ClassVar[int] = 3
    normalized: ClassVar[bool] = False
    goal_state: ClassVar[tuple[float, ...] | None] = None
    random_correlation: ClassVar[float] = 0.0

    @property
    def system(self) -> str:
        """The name of the physical system."""
        return self.params.name

    @property
    def declaration(self) -> systems.System:
        return self.params.declaration

    @property
    def max_episode_steps(self) -> int:
        """The registered time limit, :attr:`episode_steps`."""
        return self.episode_steps

    @property
    def reward_range(self) -> tuple[float, float]:
        """``(lo, hi)``: the bounds of one step's reward under these parameters, over every state
        the physics can reach (documented by each task); ``lo`` is ``-inf`` for a reward that is
        unbounded below (the pendulum's: no velocity is clipped), and then the task defines
        :meth:`reward_floor`."""
        raise NotImplementedError

    def reward_floor(self, max_speed: float) -> float:
        """The lowest reward of a step from any state whose joint speeds are each at most ``max_speed``
        (the joints' units per second), under any input: what a bounded model of the task (a dream
        that ends where its latent state leaves its bound) may pay at worst without ever paying
        less than the real environment would.

        The default is ``reward_range[0]``, which must then be finite; a task whose reward is
        unbounded below overrides it.

        Raises:
            ValueError: ``max_speed`` is not a finite number >= 0.
            NotImplementedError: the reward is unbounded below and the task does not override this.
        """
        checked_speed(max_speed)
        lo = self.reward_range[0]
        if not math.isfinite(lo):
            raise NotImplementedError(
                f"{type(self).__name__}'s reward is unbounded below (reward_range {self.reward_range}): "
                "it must define reward_floor(max_speed)")
        return float(lo)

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
        """One start state ``(state_dim,)`` float64, drawn from ``rng``."""
        raise NotImplementedError

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        """The reward of the step from ``state`` under the input ``torque`` to ``next_state``."""
        raise NotImplementedError

    def terminated(self, state: np.ndarray) -> np.ndarray:
        """Whether ``state (..., state_dim)`` ends the episode: ``(...)`` bool."""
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
    """The task ``task`` (by default the system's first) of ``system``, with physical-parameter overrides.

    Raises:
        TypeError: an unknown parameter name, a wrongly typed value, or a ``continuous`` that is not a bool.
        ValueError: an unknown system or task, a value out of range, or ``continuous=False`` for a
            task with continuous actions only.
    """
    if continuous is not None and not isinstance(continuous, (bool, np.bool_)):
        raise TypeError(f"continuous must be a bool, got {continuous!r}")
    p = physics.params_for(system, **params)
    cls = p.declaration.task(task)
    if continuous is False and not cls.discrete_ok:
        raise ValueError(f"the {system} has continuous actions only; drop continuous=False")
    if continuous is None:
        return cls(p)
    return cls(p, continuous=bool(continuous))


def __getattr__(name: str) -> Any:
    """Names that moved into a system's declaration module (``pendulum_reward``, ``THETA_THRESHOLD``, ...)."""
    return systems.moved(name, __name__)
