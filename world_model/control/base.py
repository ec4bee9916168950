"""What every controller of :mod:`world_model.control` shares: the task it acts in, the score it
plans for, the joints it reads, observations to latents and SB3's ``predict``.

Nothing here names a system: the controllers read the joint types (revolute, on the circle;
prismatic, on the line) of the model's system and the task's action rules (:mod:`lagnet_envs.tasks`).
The encoded velocity uses the torques that were actually applied between the history frames (the
controller applied them; zero before the episode's first action, as the environments' reset
frames are free motion).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from lagnet_envs import systems
from lagnet_envs.tasks import Task, task_for
from world_model.model.coordinates import wrap_angle
from world_model.model.heads import task_heads
from world_model.model.lagnetvip import LagNetViP

__all__ = ["EncoderFn", "RewardFn", "TaskScore", "model_score", "revolute_joints", "deviation", "model_device",
           "check_positive", "resolve_task", "ModelController"]

RewardFn = Callable[[Tensor, Tensor], Tensor]
#: ``encoder(obs (N, ...) numpy, torques (N, 2, m) Tensor) -> z (N, L)``: observations to latents.
EncoderFn = Callable[[np.ndarray, Tensor], Tensor]


class TaskScore(NamedTuple):
    """What a planner maximises, on latents.

    Attributes:
        reward: ``reward(z (B, L), u (B, m), z_next (B, L)) -> (B,)``, the reward of applying ``u``
            in ``z`` (a head of ``(z, u)`` ignores ``z_next``; dm_control's tasks reward the state reached).
        alive: ``alive(z_next (B, L)) -> (B,)`` in ``[0, 1]``, the probability that the episode has not
            terminated on arriving in ``z_next``; None: episodes do not terminate.
    """

    reward: Callable[[Tensor, Tensor, Tensor], Tensor]
    alive: Callable[[Tensor], Tensor] | None = None


def model_score(model: LagNetViP, task: str | None = None) -> TaskScore:
    """The model's learned reward head of ``task`` (None: its system's first) and, if it has one, its
    termination head (``alive = sigmoid(-logit)``); see :func:`world_model.model.heads.task_heads`."""
    heads = task_heads(model, task)
    logit = heads.termination_logit
    alive = (lambda z: torch.sigmoid(-logit(z))) if logit is not None else None
    return TaskScore(lambda z, u, z_next: heads.reward(z, u), alive)


def revolute_joints(model: LagNetViP) -> tuple[bool, ...]:
    """Per configuration coordinate of ``model``: True for a revolute joint (an angle, wrapped on the
    circle), False for a prismatic one (a position on the line); read off its system's declaration."""
    return tuple(kind == systems.REVOLUTE for kind in systems.get(model.config.system).joint_kinds)


def _wrap_joints(dq: Tensor, revolute: Tensor) -> Tensor:
    """Configuration differences ``(..., n)`` with the revolute columns wrapped to ``[-pi, pi)``."""
    return torch.where(revolute, wrap_angle(dq), dq)


def deviation(z: Tensor, z_goal: Tensor, revolute: Tensor) -> Tensor:
    """``z - z_goal`` ``(N, L)``, the differences of the revolute coordinates (``revolute (n,)``) wrapped."""
    n = revolute.shape[0]
    dz = z - z_goal
    return torch.cat([_wrap_joints(dz[..., :n], revolute), dz[..., n:]], dim=-1)


def model_device(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


def check_positive(name: str, value: object, kind: type = float) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    if kind is int:
        ok = ok and float(value).is_integer()
    if not ok:
        raise ValueError(f"{name} must be a {'positive integer' if kind is int else 'finite number > 0'}, "
                         f"got {value!r}")


def resolve_task(system: str, task: Task | str | None = None, action_space: gym.Space | None = None) -> Task:
    """The task a controller acts in: a :class:`lagnet_envs.tasks.Task` of ``system`` as given, or by
    name (None: the system's first), with Box or Discrete actions as ``action_space`` has them.

    Raises:
        TypeError: ``task`` is neither a name nor a Task.
        ValueError: a task of another system, or an unknown task name (the message lists the system's tasks).
    """
    if isinstance(task, Task):
        if task.system != system:
            raise ValueError(f"the task is one of the {task.system}, the model one of the {system}")
        return task
    if task is not None and not isinstance(task, str):
        raise TypeError(f"task must be a task name or a lagnet_envs.tasks.Task, got {task!r}")
    continuous = None if action_space is None else not isinstance(action_space, gym.spaces.Discrete)
    return task_for(system, task=task, continuous=continuous)


class _Inputs(NamedTuple):
    """The inputs (torques or forces) an action space applies, and back to actions."""

    choices: Tensor | None  # (k,): the discrete actions' inputs; None for a Box
    low: Tensor  # (1,)
    high: Tensor  # (1,)
    scale: float  # a Box action times this is its input (dm_control's normalized actions: max_input)


def _action_inputs(space: gym.Space, task: Task, device: torch.device) -> _Inputs:
    if isinstance(space, gym.spaces.Discrete):
        values = torch.tensor([float(task.torque(i)) for i in range(int(space.n))], device=device)
        return _Inputs(values, values.min().view(1), values.max().view(1), 1.0)
    if isinstance(space, gym.spaces.Box) and space.shape == (1,):
        high = float(space.high[0])
        scale = float(task.torque(np.array([high], np.float32))) / high
        low_t, high_t = (torch.as_tensor(b * scale, dtype=torch.float32, device=device)
                         for b in (space.low, space.high))
        return _Inputs(None, low_t, high_t, scale)
    raise ValueError(f"the controllers act in Box((1,)) or Discrete action spaces, got {space}")


class ModelController:
    """What every controller shares: observations to latents, the applied inputs, SB3's ``predict``.

    Args:
        model: a trained LagNetViP (or :class:`world_model.control.analytic.AnalyticModel`).
        task: the task acted in (:func:`resolve_task`; default: the system's first).
        action_space: the real env's (default: the task's).
        encoder: observations -> latents (default: the model's encoder on ``(3, 32, 32)`` frames,
            with the applied torques for the velocity).
        observer: settings of a :class:`world_model.control.observer.Observer` (``position_noise``,
            ``acceleration_noise``) that filters the encoded latents with the model's prediction;
            None: the encodings as they are.
        seed: seeds the ``torch.Generator`` of the sampling planners.
    """

    def __init__(self, model: LagNetViP, *, task: Task | str | None = None, action_space: gym.Space | None = None,
                 encoder: EncoderFn | None = None, observer: dict[str, float] | None = None, seed: int = 0) -> None:
        self.model = model.eval()
        self.task = resolve_task(model.config.system, task, action_space)
        self.action_space = action_space if action_space is not None else self.task.action_space()
        self.device = model_device(model)
        self.choices, self.low, self.high, self._scale = _action_inputs(self.action_space, self.task, self.device)
        self.encoder = encoder or self._encode_pixels
        self.generator = torch.Generator(device=self.device).manual_seed(int(seed))
        self.observer = None
        if observer is not None:
            from world_model.control.observer import Observer

            self.observer = Observer(model, **observer)
        self._torques: Tensor | None = None  # (N, 2, m): held from frame t-2 to t-1, and t-1 to t
        self.last_z: Tensor | None = None  # the latent the last action was chosen for, (N, L)

    def reset(self, seed: int | None = None) -> None:
        """Forget the episode (applied torques, warm start); reseed the generator if ``seed`` is given."""
        if seed is not None:
            self.generator.manual_seed(int(seed))
        self._torques = None
        self._forget(None)
        if self.observer is not None:
            self.observer.reset()

    def prepare(self) -> None:
        """Do the per-model work the controller needs before its first action (none by default;
        the dp controller's value tables): called before the episodes, so that it is not timed as one."""

    def _forget(self, rows: np.ndarray | None) -> None:
        """Drop per-episode state of the rows ``rows`` (all if None): the subclass's warm start."""

    @torch.no_grad()
    def _encode_pixels(self, obs: np.ndarray, torques: Tensor) -> Tensor:
        m = self.model
        if not m.angles:
            return m.encode(torch.from_numpy(np.ascontiguousarray(obs)).to(self.device))
        x = torch.from_numpy(np.ascontiguousarray(obs)).to(self.device)
        x = x.float().div_(255.0) if x.dtype == torch.uint8 else x.float()
        q, extra = m.encode_frames(x)
        return m.window_latents(q, extra, torques)[:, 0]

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        """SB3's policy interface: ``observation`` (one, or ``(N, ...)`` from a ``VecEnv``) -> actions.

        ``episode_start (N,)`` marks envs whose episode begins with this observation (their
        applied-torque history restarts at zero). Planning is deterministic given the
        controller's seed, so ``deterministic`` changes nothing; ``state`` is returned as None
        (the controller keeps its own per-env state).
        """
        obs = np.asarray(observation)
        single = obs.ndim in (1, 3)  # one pixel (3, 32, 32) or state (d,) observation; else a batch
        batch = obs[None] if single else obs
        n = batch.shape[0]
        if self._torques is None or self._torques.shape[0] != n:
            self._torques = torch.zeros(n, 2, self.model.config.action_dim, device=self.device)
            self._forget(None)
            if self.observer is not None:
                self.observer.reset()
        elif episode_start is not None and np.any(episode_start):
            rows = np.flatnonzero(np.asarray(episode_start, dtype=bool).reshape(n))
            self._torques[rows] = 0.0
            self._forget(rows)
            if self.observer is not None:
                self.observer.reset(rows)
        with torch.no_grad():
            z = self.encoder(batch, self._torques)
            if self.observer is not None:
                z = self.observer.filter(z, self._torques[:, -1])
            self.last_z = z
            torque = self.act(z)  # (N, m)
        action, applied = self._to_actions(torque)
        self._torques = torch.cat([self._torques[:, 1:], applied[:, None]], dim=1)
        return (action[0] if single else action), None

    def _to_actions(self, torque: Tensor) -> tuple[np.ndarray, Tensor]:
        """Torques ``(N, m)`` -> the actions, and the inputs they apply (clipped; the nearest discrete one)."""
        if self.choices is None:
            applied = torque.clamp(self.low, self.high)
            action = applied if self._scale == 1.0 else applied / self._scale
            return action.cpu().numpy().astype(np.float32), applied
        index = (torque - self.choices).abs().argmin(-1)
        return index.cpu().numpy().astype(np.int64), self.choices[index].view(-1, 1).to(torque.dtype)

    def act(self, z: Tensor) -> Tensor:
        """Latents ``(N, L)`` -> torques ``(N, m)`` (for a discrete space, one of its choices)."""
        raise NotImplementedError
