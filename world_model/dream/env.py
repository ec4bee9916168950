"""``LagDream-v0``: a trained LagNetViP as a gymnasium environment, single and batched.

An agent acts in the model's imagination: ``reset`` encodes a real first observation,
``step`` maps the action to generalized forces, integrates the latent state with the
learned Euler-Lagrange equations and decodes the next observation; the reward (and the
acrobot's termination) come from heads trained with the model, the cartpole's terminations from
its tasks' own rules on the latent's states (:mod:`world_model.dream.termination`), for the task
the dream imitates (``task=``: the cartpole's ``"balance"``, the default, or
``"swingup"``).

This module holds the single dream, :class:`LagDreamEnv`; the batched ones are
:class:`~world_model.dream.vector.DreamVectorEnv` (gymnasium) and
:class:`~world_model.dream.sb3.DreamVecEnv` (SB3), and the step all three take is
:class:`~world_model.dream.core.DreamCore`. Their names are importable from here too.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from lagnet_envs.envs import LagEnv
from world_model.device import resolve_device
from world_model.dream.core import OBS_TYPES, DreamCore, check_obs_type, reward_range
from world_model.dream.core import to_uint8 as _to_uint8  # noqa: F401 - the name this module had
from world_model.dream.sb3 import DreamVecEnv
from world_model.dream.vector import DreamVectorEnv, make_dream_vec
from world_model.model.checkpoint import resolve_model
from world_model.model.heads import task_name
from world_model.model.lagnetvip import LagNetViP
from world_model.threads import small_batch

__all__ = ["LagDreamEnv", "DreamVectorEnv", "DreamVecEnv", "make_dream_vec", "resolve_model", "reward_range",
           "OBS_TYPES"]


class LagDreamEnv(gym.Env):
    """A dream of a real Lag environment, stepped by a trained LagNetViP.

    ## Action Space
    The real environment's (pendulum ``Box(-2, 2, (1,))``, acrobot ``Discrete(3)``, cartpole balance
    ``Discrete(2)``, swing-up ``Box(-1, 1, (1,))``).

    ## Observation Space
    ``obs_type="pixels"``: the real env's ``Box(0, 255, (3, 32, 32), uint8)``, decoded frames;
    ``obs_type="latent"``: ``Box(-inf, inf, (size,), float32)``: the latent ``(q, q_dot)`` of a
    euclidean model; for an angle model ``(cos q, sin q, q_dot)`` per joint, the layout of
    ``LagPendulum-v0`` / ``LagAcrobot-v0`` (so a policy can be compared with one trained there).

    ## Rewards
    The model's reward head ``r(z, u)`` of the task, trained on the real task's rewards, clipped
    (unless ``clip_reward=False``) to the real rewards of the states the dream represents
    (:func:`reward_range`; the attribute ``reward_range``, through wrappers
    ``env.unwrapped.reward_range``): from the real reward at the worst such state (the task's
    ``reward_floor`` at the dream's ``speed_bound``, the largest speed inside its divergence bound) to
    the task's best. For the acrobot and the cartpole that is the task's declared ``reward_range``; the
    pendulum's real reward is unbounded below (no velocity clipping), and the shipped model's dream
    pays down to about -76.6, the real reward of ``theta = pi`` at 25.8 rad/s, so a fast spin costs
    in the dream what it costs in the real env. A diverged step (see Episode End) pays that floor.

    ## Starting State
    A real first observation drawn from the matching pixel environment of the task with the given
    seed, encoded; ``info["real_state"]`` is that environment's true state.

    ## Episode End
    Terminated when the task's termination head says so (the acrobot), and (``termination="auto"``
    where the task declares a goal state: the cartpole) also when the task's own rule does on the
    state the latent stands for (balance: the pole beyond 12 degrees or the cart off the rail;
    swing-up: the cart off the rail); truncated
    after ``max_episode_steps`` (200 pendulum, 500 acrobot and cartpole), or as soon as the latent state is
    non-finite or exceeds ``divergence_threshold`` in magnitude (default: 3 times the largest
    latent magnitude of real observations, beyond which the model only extrapolates and an
    agent would exploit its errors): then ``info["diverged"]``
    is ``True``, the observation is the last finite one, and the step pays the real reward at the
    worst state the dream represents (the lower bound of :func:`reward_range`, with ``clip_reward``
    or without), so an agent never gains by driving the model out of its domain.

    ## Arguments
    ``checkpoint``: a path or ``"pendulum"`` / ``"acrobot"`` (shipped; default pendulum) or a
    loaded model; ``task``: the system's task to imitate (None: its first; the cartpole's
    ``"balance"`` or ``"swingup"``; another name is a ``ValueError`` that lists them); ``obs_type``;
    ``render_mode`` (``rgb_array``: the decoded frame enlarged to ``render_size``; ``human``: a pygame
    window); ``max_episode_steps``; ``divergence_threshold``;
    ``clip_reward``; ``latent_noise`` (std of Gaussian noise added to the latent velocities each
    step, rad/s; 0 by default; seeded by ``reset(seed=...)``); ``termination`` (``"auto"``,
    ``"learned"``, ``"declared"`` or ``"either"``, see Episode End); ``device`` (None or ``"cpu"``; ``"auto"`` is the
    CPU here: one dream steps on numpy, and the batched dream of ``gym.make_vec`` takes any device of
    :func:`world_model.device.resolve_device`, moving the model there).

    ## Version History
    * v0: initial version.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array", "human"], "render_fps": 20}

    def __init__(
        self,
        checkpoint: str | os.PathLike | LagNetViP = "pendulum",
        *,
        task: str | None = None,
        obs_type: str = "pixels",
        render_mode: str | None = None,
        max_episode_steps: int | None = None,
        divergence_threshold: float | None = None,
        render_size: int = 256,
        clip_reward: bool = True,
        latent_noise: float = 0.0,
        termination: str = "auto",
        device: str | None = None,
    ) -> None:
        check_obs_type(obs_type)
        if device not in (None, "auto") and resolve_device(device).type != "cpu":
            raise ValueError(f"device {device!r}: a single dream steps on numpy copies of the weights, on the CPU; "
                             "the batched dream runs on other devices: gym.make_vec('LagDream-v0', num_envs=N, "
                             f"vectorization_mode='vector_entry_point', device={device!r})")
        self.model = resolve_model(checkpoint)
        self.system = self.model.config.system
        task = task_name(self.system, task)
        self.core = DreamCore(self.model, task=task, obs_type=obs_type, divergence_threshold=divergence_threshold,
                               clip_reward=clip_reward, latent_noise=latent_noise, termination=termination)
        self.real = LagEnv(self.system, pixels=True, task=task, render_mode=render_mode, render_size=render_size)
        #: The real task the dream imitates (its ``system``, action rules and time limit), as the real envs'.
        self.task = self.real.task
        #: The rewards this dream pays (see Rewards), inside the real task's ``task.reward_range``.
        self.reward_range = self.core.reward_range
        self.render_mode = render_mode
        self.render_size = render_size
        self.metadata = {**self.metadata, "render_fps": self.real.metadata["render_fps"]}
        self.action_space = self.real.action_space
        self.observation_space = self.real.observation_space if obs_type == "pixels" else self.core.latent_space
        self.max_episode_steps = max_episode_steps or self.task.max_episode_steps
        # The state as numpy arrays: a single dream steps on numpy (see DreamCore).
        self._z, self._history = (x.numpy() for x in self.core.empty(1))
        self._elapsed = 0
        self._last_obs: np.ndarray | None = None

    @property
    def z(self) -> torch.Tensor:
        """The latent state ``(1, L)`` (a tensor sharing the env's memory)."""
        return torch.from_numpy(self._z)

    @z.setter
    def z(self, value) -> None:
        self._z = np.array(value, dtype=np.float32).reshape(self._z.shape)

    @property
    def history(self) -> torch.Tensor:
        """The two previous configurations ``(1, 2, q_dim)``."""
        return torch.from_numpy(self._history)

    @small_batch
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        # The real env draws the start from its own generator, seeded from ours.
        real_seed = int(self.np_random.integers(2**31)) if seed is None else seed
        obs, info = self.real.reset(seed=real_seed, options=options)
        self.core.seed(int(self.np_random.integers(2**31)))
        self._z, self._history = (x.numpy() for x in self.core.encode(obs[None]))
        self._elapsed = 0
        self._last_obs = self.core.observe(self._z, self._history)[0]
        if self.render_mode == "human":
            self.render()
        return self._last_obs.copy(), {"real_state": info["state"], "diverged": False}

    @small_batch
    def step(self, action):
        if self._last_obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        torque = self.real.task.torque(action)  # validates shape, NaN and range
        z, history, reward, terminated, diverged = self.core.step(self._z, self._history, np.asarray(torque).reshape(1))
        self._z, self._history = z, history
        self._elapsed += 1
        if not diverged[0]:
            self._last_obs = self.core.observe(z, history, self._last_obs[None])[0]
        truncated = bool(diverged[0]) or self._elapsed >= self.max_episode_steps
        if self.render_mode == "human":
            self.render()
        return self._last_obs.copy(), float(reward[0]), bool(terminated[0]), truncated, {"diverged": bool(diverged[0])}

    @small_batch
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        frame = self.core.render(self._z, self._history, self.render_size)[0]
        if self.render_mode == "rgb_array":
            return frame
        self.real.show(frame)
        return None

    def close(self) -> None:
        self.real.close()
