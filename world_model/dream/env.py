"""``LagDream-v0``: a trained LagNetViP as a gymnasium environment, single and batched.

An agent acts in the model's imagination: ``reset`` encodes a real first observation,
``step`` maps the action to generalized forces, integrates the latent state with the
learned Euler-Lagrange equations and decodes the next observation; the reward (and the
termination of the acrobot and of the cartpole's balance) come from heads trained with the
model, for the task the dream imitates (``task=``: the cartpole's ``"balance"``, the default, or
``"swingup"``).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices

from lagnet_envs.envs import LagEnv
from lagnet_envs.render import to_rgb
from lagnet_envs.sb3 import SB3VecEnv
from lagnet_envs.tasks import Task, task_for
from lagnet_envs.vector import LagVectorEnv, final_obs_array
from world_model.device import resolve_device
from world_model.dream.divergence import divergence_bound, speed_bound
from world_model.model.checkpoint import resolve_model
from world_model.model.heads import task_heads, task_name
from world_model.model.lagnetvip import LagNetViP
from world_model.model.lagrangian import array_module
from world_model.threads import small_batch

__all__ = ["LagDreamEnv", "DreamVectorEnv", "DreamVecEnv", "make_dream_vec", "resolve_model", "reward_range",
           "OBS_TYPES"]

OBS_TYPES = ("pixels", "latent")


def _inward_float32(x: float) -> float:
    """The float32 nearest to ``x`` on the side of 0: a bound that float32 clipping keeps."""
    f = np.float32(x)
    if abs(float(f)) > abs(x):
        f = np.nextafter(f, np.float32(0))
    return float(f)


def reward_range(task: Task, max_speed: float) -> tuple[float, float]:
    """The rewards a dream of ``task`` hands out when it represents states up to ``max_speed`` (each
    joint's speed, the system's units; :func:`world_model.dream.divergence.speed_bound`): from the real
    reward at the worst such state, ``task.reward_floor(max_speed)``, to the real task's upper bound
    (the declaration's ``reward_range``), as float32 values nearest them on the side of 0 (the reward
    head's dtype, so that a clipped reward lies inside in float32 and float64 alike).

    Every reward the real environment pays at a state of speeds up to ``max_speed`` lies in this
    range: clipping to it never bites on a state the dream represents. For tasks whose reward is
    bounded (the acrobot's -1 or 0, the cartpole's) it is the declared range itself; the pendulum's
    is unbounded below and its floor is the reward of ``theta = pi`` at ``max_speed`` under the full torque.
    """
    return _inward_float32(task.reward_floor(max_speed)), _inward_float32(task.reward_range[1])


def _check_obs_type(obs_type: str) -> None:
    if obs_type not in OBS_TYPES:
        raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")


def _is_number(x: object) -> bool:
    return not isinstance(x, (bool, np.bool_)) and isinstance(x, (int, float, np.floating, np.integer))


def _check_dream_options(clip_reward: object, latent_noise: object, divergence_threshold: object) -> None:
    if not isinstance(clip_reward, (bool, np.bool_)):
        raise TypeError(f"clip_reward must be True or False, got {clip_reward!r}")
    if not _is_number(latent_noise):
        raise TypeError(f"latent_noise must be a number (rad/s per step), got {latent_noise!r}")
    if not np.isfinite(latent_noise) or latent_noise < 0:
        raise ValueError(f"latent_noise must be finite and >= 0 (rad/s per step), got {latent_noise!r}")
    if divergence_threshold is None:
        return
    if not _is_number(divergence_threshold):
        raise TypeError(
            f"divergence_threshold must be None (the model's default bound) or a number, got {divergence_threshold!r}"
        )
    if not (np.isfinite(divergence_threshold) and divergence_threshold > 0):
        raise ValueError(
            "divergence_threshold must be None (the model's default bound) or a finite number > 0 "
            f"(the largest |latent| a dream may reach), got {divergence_threshold!r}"
        )


def _to_uint8(x):
    """Decoded intensities (1 = white, unclamped; a tensor or an array) -> uint8 images, rounded."""
    if isinstance(x, np.ndarray):
        return np.clip(x * np.float32(255.0) + np.float32(0.5), 0, 255).astype(np.uint8)
    return x.mul(255.0).add_(0.5).clamp_(0, 255).to(torch.uint8).cpu().numpy()


class _DreamCore:
    """The batched imagination step shared by the single and the vector env.

    The dream's state is the latent ``z (B, L)`` and, for angle models, the two previous
    configurations ``history (B, 2, n)``, so that a pixel observation shows the last three
    configurations of the imagined motion (euclidean models decode ``z`` alone and ignore it).
    The state is a torch batch (the vector env) or numpy arrays (a single dream, which steps
    on numpy copies of the weights, :meth:`LagNetViP.step`); the same code runs on both.

    An angle model's pixel observation after a step reuses the two newer frames of the
    previous one and decodes only the new configuration, with the decoder's fast path (see
    :meth:`LagNetViP.decode_configurations`), so each frame is drawn once.
    """

    def __init__(
        self, model: LagNetViP, *, task: str, obs_type: str, divergence_threshold: float | None,
        clip_reward: bool = True, latent_noise: float = 0.0,
    ) -> None:
        _check_dream_options(clip_reward, latent_noise, divergence_threshold)
        self.model = model
        self.obs_type = obs_type
        self.heads = task_heads(model, task)
        self.threshold = float(divergence_threshold) if divergence_threshold is not None else divergence_bound(model)
        #: The fastest joint speed of a state the dream represents (its divergence bound, in the system's units).
        self.speed_bound = speed_bound(model, self.threshold)
        represented = reward_range(task_for(model.config.system, task=task), self.speed_bound)
        #: The range of the rewards this dream pays: the real rewards of the states it represents
        #: (``clip_reward``), or anything the head says.
        self.reward_range = represented if clip_reward else (-np.inf, np.inf)
        #: What a diverged step pays: the real reward at the worst state the dream still represents,
        #: whether or not rewards are clipped, so that leaving the model's domain never pays more than
        #: staying in it, and never less than the real env pays there.
        self.diverged_reward = represented[0]
        self.latent_noise = float(latent_noise)
        self.generator = torch.Generator().manual_seed(0)
        self.latent_space = spaces.Box(-np.inf, np.inf, (model.observation_dim,), np.float32)
        self.device = next(model.parameters()).device

    def empty(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.model.config
        return (torch.zeros(batch, c.latent_dim, device=self.device),
                torch.zeros(batch, c.frames - 1, c.q_dim, device=self.device))

    @torch.inference_mode()
    def encode(self, obs: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Real observations ``(B, 3, 32, 32)`` uint8 -> ``z (B, L)``, ``history (B, 2, n)``."""
        return self.model.encode_window(torch.from_numpy(obs).to(self.device))

    def observe(self, z, history, previous: np.ndarray | None = None) -> np.ndarray:
        """The observations of ``z``, ``history``; ``previous``: the observations before the step
        that led there (an angle model's pixels then decode the newest frame only)."""
        if isinstance(z, np.ndarray) and (self.obs_type == "latent" or (self.model.angles and previous is not None)):
            return self._observe(z, history, previous)  # numpy throughout (the single dream's step)
        with torch.inference_mode():
            return self._observe(z, history, previous)

    def _observe(self, z, history, previous: np.ndarray | None) -> np.ndarray:
        if self.obs_type == "latent":
            features = self.model.latent_observation(z)
            if isinstance(features, np.ndarray):
                return np.asarray(features, dtype=np.float32)
            return features.cpu().numpy()
        if previous is None or not self.model.angles:
            return _to_uint8(self.model.decode_window(_tensor(z), _tensor(history), fast=True))  # (B, 3, 32, 32)
        newest = _to_uint8(self.newest_frames(z))  # (B, 1, 32, 32)
        return np.concatenate([previous[:, 1:], newest], axis=1)

    def newest_frames(self, z):
        """The frame of ``z``'s own configuration, ``(B, 1, 32, 32)`` unclamped (a euclidean model:
        the newest frame of its decoded observation)."""
        if not self.model.angles:
            return self.model.decode_window(_tensor(z), None)[:, -1:]
        return self.model.decode_configurations(z[:, None, : self.model.config.q_dim], fast=True)

    def seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))

    def step(self, z, history, torque: np.ndarray):
        """``z (B, L)``, ``history``, ``torque (B,)`` -> next ``z``, next history, reward, terminated,
        diverged (numpy float64 rewards and bools; states as ``z``: tensors or numpy arrays).

        The reward is clipped to the real task's range (``clip_reward``); ``latent_noise`` adds
        Gaussian noise of that standard deviation (rad/s per step) to the velocities, so that
        an agent cannot rely on the model's exact trajectories.
        """
        if not isinstance(z, np.ndarray):
            with torch.inference_mode():
                return self._step(z, history, torque)
        return self._step(z, history, torque)

    def _step(self, z, history, torque: np.ndarray):
        xp = array_module(z)
        u = torque.astype(np.float32)[:, None]  # (B, 1)
        u = u if xp is np else torch.from_numpy(u).to(z.device)
        lo, hi = self.reward_range
        reward = xp.minimum(xp.maximum(self.heads.reward(z, u), lo), hi) if xp is np else \
            self.heads.reward(z, u).clamp(lo, hi)  # in float32, as reward_range
        nz = self.model.step(z, u)
        n = self.model.config.q_dim
        if self.latent_noise > 0:
            noise = torch.randn(nz.shape[0], n, generator=self.generator) * self.latent_noise
            nz = xp.concatenate([nz[:, :n], nz[:, n:] + (noise.numpy() if xp is np else noise.to(z.device))], axis=-1)
        # not (|z| <= bound) is also true of NaN
        largest = abs(nz).max(-1) if xp is np else nz.abs().amax(-1)
        diverged = ~(largest <= self.threshold) | ~xp.isfinite(reward)
        nhist = xp.concatenate([history[:, 1:], z[:, None, :n]], axis=1)
        if diverged.any():  # keep the last finite state: never hand out a non-finite one
            nz = xp.where(diverged[:, None], z, nz)
            nhist = xp.where(diverged[:, None, None], history, nhist)
            reward = xp.where(diverged, xp.full_like(reward, self.diverged_reward), reward)
        if self.heads.termination_logit is None:  # no termination (the pendulum)
            terminated = np.zeros(len(diverged), dtype=bool)
        else:
            terminated = (self.heads.termination_logit(nz) > 0) & ~diverged
        if xp is torch:
            reward, diverged = reward.cpu().numpy(), diverged.cpu().numpy()
            terminated = terminated if isinstance(terminated, np.ndarray) else terminated.cpu().numpy()
        return nz, nhist, reward.astype(np.float64), terminated, diverged

    def render(self, z, history, size: int) -> np.ndarray:
        """The newest decoded frame, enlarged: ``(B, size, size, 3)`` uint8."""
        with torch.inference_mode():
            x = _tensor(self.newest_frames(z))  # (B, 1, 32, 32)
            big = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
        return to_rgb(_to_uint8(big[:, 0]))


def _tensor(x) -> torch.Tensor:
    return torch.from_numpy(x) if isinstance(x, np.ndarray) else x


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
    Terminated when the task's termination head says so (acrobot; cartpole: balance, and the
    swing-up's cart leaving the rail); truncated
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
    step, rad/s; 0 by default; seeded by ``reset(seed=...)``); ``device`` (None or ``"cpu"``; ``"auto"`` is the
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
        device: str | None = None,
    ) -> None:
        _check_obs_type(obs_type)
        if device not in (None, "auto") and resolve_device(device).type != "cpu":
            raise ValueError(f"device {device!r}: a single dream steps on numpy copies of the weights, on the CPU; "
                             "the batched dream runs on other devices: gym.make_vec('LagDream-v0', num_envs=N, "
                             f"vectorization_mode='vector_entry_point', device={device!r})")
        self.model = resolve_model(checkpoint)
        self.system = self.model.config.system
        task = task_name(self.system, task)
        self.core = _DreamCore(self.model, task=task, obs_type=obs_type, divergence_threshold=divergence_threshold,
                               clip_reward=clip_reward, latent_noise=latent_noise)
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
        # The state as numpy arrays: a single dream steps on numpy (see _DreamCore).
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


class DreamVectorEnv(VectorEnv):
    """``num_envs`` dreams stepped as one torch batch (a native gymnasium ``VectorEnv``).

    Start observations come from a :class:`lagnet_envs.vector.LagVectorEnv`, so sub-env
    ``i`` reset with ``seed`` starts exactly where ``LagDreamEnv`` reset with ``seed + i`` does.

    Args:
        num_envs: batch size.
        checkpoint, task, obs_type, max_episode_steps, divergence_threshold: as :class:`LagDreamEnv`.
        device: where the model and the batch live (:func:`world_model.device.resolve_device`; None: the
            model's own); the model is moved there.
        autoreset_mode: gymnasium's ``NEXT_STEP`` (default) or ``SAME_STEP`` (for SB3).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        checkpoint: str | os.PathLike | LagNetViP = "pendulum",
        *,
        task: str | None = None,
        obs_type: str = "pixels",
        max_episode_steps: int | None = None,
        divergence_threshold: float | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        render_size: int = 256,
        clip_reward: bool = True,
        latent_noise: float = 0.0,
        device: str | None = None,
    ) -> None:
        _check_obs_type(obs_type)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"the dream vector env renders 'rgb_array' only, got {render_mode!r}")
        where = None if device is None else resolve_device(device)  # ValueError before any work
        self.model = resolve_model(checkpoint)
        if where is not None:
            self.model = self.model.to(where)
        self.system = self.model.config.system
        task = task_name(self.system, task)
        self.core = _DreamCore(self.model, task=task, obs_type=obs_type, divergence_threshold=divergence_threshold,
                               clip_reward=clip_reward, latent_noise=latent_noise)
        self.real = LagVectorEnv(self.system, num_envs=num_envs, pixels=True, task=task)
        #: The real task the dreams imitate, as the real vector env's.
        self.task = self.real.task
        #: The rewards these dreams pay, as :class:`LagDreamEnv`'s.
        self.reward_range = self.core.reward_range
        self.num_envs = self.real.num_envs
        self.render_mode, self.render_size = render_mode, render_size
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode,
                         "render_fps": self.real.metadata["render_fps"]}
        self.max_episode_steps = max_episode_steps or self.task.max_episode_steps
        self.single_action_space = self.real.single_action_space
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = (
            self.real.single_observation_space if obs_type == "pixels" else self.core.latent_space
        )
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.z, self.history = self.core.empty(self.num_envs)
        self._obs = np.zeros(self.observation_space.shape, self.observation_space.dtype)
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        # Rows whose z was set from outside: their next observation decodes all three frames.
        self._stale = np.zeros(self.num_envs, dtype=bool)

    def _restart(self, mask: np.ndarray, seed=None) -> None:
        if not mask.any():
            return
        obs, _ = self.real.reset(seed=seed, options={"reset_mask": mask})
        idx = torch.from_numpy(np.flatnonzero(mask))
        z, history = self.core.encode(obs[mask])
        self.z[idx], self.history[idx] = z, history
        self._obs[mask] = self.core.observe(z, history)
        self._elapsed[mask] = 0
        self._needs_reset[mask] = False
        self._stale[mask] = False

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        mask = np.ones(self.num_envs, dtype=bool)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=bool)
        if seed is not None:
            first = seed if isinstance(seed, (int, np.integer)) else next((x for x in seed if x is not None), 0)
            self.core.seed(int(first) + 7_919)
        self._restart(mask, seed=seed)
        return self._obs.copy(), {"diverged": np.zeros(self.num_envs, dtype=bool)}

    def step(self, actions):
        torque = self.real.task.torque(actions, batch=(self.num_envs,))
        live = ~self._needs_reset
        z, history, reward, terminated, diverged = self.core.step(self.z, self.history, torque)
        live_t = torch.from_numpy(live).unsqueeze(-1).to(self.z.device)
        self.z = torch.where(live_t, z, self.z)
        self.history = torch.where(live_t.unsqueeze(-1), history, self.history)
        reward = np.where(live, reward, 0.0)
        terminated &= live
        diverged &= live
        self._elapsed += live
        # As gymnasium's TimeLimit: a terminating last step is reported as both.
        truncated = live & (diverged | (self._elapsed >= self.max_episode_steps))
        ok = live & ~diverged
        if ok.any():
            self._observe(ok)
        self._restart(~live)
        done = terminated | truncated
        info: dict[str, Any] = {"diverged": diverged, "_diverged": np.ones(self.num_envs, dtype=bool)}
        if self.autoreset_mode == AutoresetMode.SAME_STEP and done.any():
            final = self._obs.copy()
            self._restart(done)
            info["final_obs"] = final_obs_array(final, done)
            info["final_info"] = {"diverged": diverged.copy()}
            info["_final_obs"] = info["_final_info"] = done
        else:
            self._needs_reset = done
        return self._obs.copy(), reward, terminated, truncated, info

    def _observe(self, rows: np.ndarray) -> None:
        """New observations of ``rows`` after a step: the newest frame decoded, the older two kept
        (all three for rows whose ``z`` was set from outside)."""
        if rows.all() and not self._stale.any():  # the usual case: no masked copies
            self._obs[:] = self.core.observe(self.z, self.history, self._obs)
            return
        for mask, previous in ((rows & ~self._stale, True), (rows & self._stale, False)):
            if mask.any():
                idx = torch.from_numpy(mask)
                before = self._obs[mask] if previous else None
                self._obs[mask] = self.core.observe(self.z[idx], self.history[idx], before)
        self._stale &= ~rows

    def set_latent(self, rows, z) -> None:
        """Set the latent state of ``rows`` (indices) to ``z`` (broadcast to ``(len(rows), L)``)."""
        idx = torch.as_tensor(rows, dtype=torch.long)
        self.z[idx] = torch.as_tensor(z, dtype=self.z.dtype, device=self.z.device).reshape(1, -1).expand(len(idx), -1)
        self._stale[np.asarray(rows, dtype=np.int64)] = True

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode")
            return None
        return tuple(self.core.render(self.z, self.history, self.render_size))


def make_dream_vec(num_envs: int = 1, **kwargs: Any) -> DreamVectorEnv:
    """``vector_entry_point`` of ``LagDream-v0``."""
    return DreamVectorEnv(num_envs=num_envs, **kwargs)


class DreamVecEnv(SB3VecEnv):
    """An SB3 ``VecEnv`` of ``num_envs`` batched dreams (same-step autoreset, as SB3 expects).

    Args:
        num_envs, checkpoint, **kwargs: as :class:`DreamVectorEnv`.

    The sub-environments are the rows of one :class:`DreamVectorEnv` batch. SB3's
    per-environment calls (``base_vec_env.VecEnv``) answer for each index in ``indices`` as
    ``DummyVecEnv`` over lone :class:`LagDreamEnv` would:

    - ``get_attr(name)``: a value given to that env by ``set_attr``; else the row's own
      (``observation_space`` / ``action_space``: the single spaces, ``z`` / ``history``: its
      ``(1, L)`` latent state and ``(1, 2, q_dim)`` configuration history); else the
      batch's, which all rows share (``model``, ``max_episode_steps``, ``render_mode``, ...);
      else ``AttributeError``.
    - ``set_attr(name, value)``: an attribute of the batch is shared by every row, so it can
      be set only for all of them (``indices=None``), and then takes effect; ``z`` sets the
      rows' latent states; any other name is stored per env.
    - ``env_method(name, ...)``: ``reset(seed=, options=)`` restarts only that row and returns
      its ``(obs, info)``; ``render()`` its frame; ``get_wrapper_attr``, ``set_wrapper_attr``
      and ``has_wrapper_attr`` act on that env's attributes as above. Other methods (``step``,
      ``close``) act on the whole batch and are refused.
    - ``env_is_wrapped(cls)``: ``False`` for each env: rows carry no gymnasium wrappers (the
      time limit is built in).
    """

    #: What each row answers itself, as a lone LagDreamEnv would.
    ROW_ATTRS = ("observation_space", "action_space", "z", "history")
    #: Per-environment methods of a row.
    ROW_METHODS = ("reset", "render", "get_wrapper_attr", "set_wrapper_attr", "has_wrapper_attr")

    def __init__(self, num_envs: int = 1024, checkpoint: str | os.PathLike | LagNetViP = "pendulum",
                 **kwargs: Any) -> None:
        venv = DreamVectorEnv(num_envs, checkpoint, autoreset_mode=AutoresetMode.SAME_STEP, **kwargs)
        self._env_attrs: list[dict[str, Any]] = [{} for _ in range(venv.num_envs)]
        super().__init__(venv)

    def _indices(self, indices) -> list[int]:
        rows = range(self.num_envs)
        return [rows[i] for i in self._get_indices(indices)]  # IndexError out of range, as DummyVecEnv's

    def _row_attr(self, name: str, i: int) -> Any:
        if name in self._env_attrs[i]:
            return self._env_attrs[i][name]
        if name == "observation_space":
            return self.venv.single_observation_space
        if name == "action_space":
            return self.venv.single_action_space
        if name in ("z", "history"):
            return getattr(self.venv, name)[i : i + 1].clone()
        try:
            return getattr(self.venv, name)
        except AttributeError:
            raise AttributeError(f"dream env {i} has no attribute {name!r}") from None

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [self._row_attr(attr_name, i) for i in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        rows = self._indices(indices)
        if attr_name == "z":
            self.venv.set_latent(rows, value)
        elif attr_name in self.ROW_ATTRS:
            raise ValueError(f"{attr_name} is fixed by the model or follows from z; it cannot be set per env")
        elif hasattr(self.venv, attr_name):
            if rows and sorted(set(rows)) != list(range(self.num_envs)):
                raise ValueError(
                    f"{attr_name!r} is shared by all {self.num_envs} batched dreams; set it for all (indices=None)"
                )
            if rows:
                setattr(self.venv, attr_name, value)
        else:
            for i in rows:
                self._env_attrs[i][attr_name] = value

    def _reset_row(self, i: int, seed: int | None = None, options: dict[str, Any] | None = None):
        seeds: list[int | None] = [None] * self.num_envs
        seeds[i] = seed
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[i] = True
        obs, _ = self.venv.reset(seed=seeds, options={**(options or {}), "reset_mask": mask})
        return obs[i], {"real_state": self.venv.real.state[i].copy(), "diverged": False}

    def _row_method(self, name: str, i: int, args: tuple, kwargs: dict[str, Any]) -> Any:
        if name == "reset":
            return self._reset_row(i, *args, **kwargs)
        if name == "render":
            frames = self.venv.render()
            return None if frames is None else frames[i]
        if name == "get_wrapper_attr":
            return self._row_attr(*args, i, **kwargs)
        if name == "has_wrapper_attr":
            try:
                self._row_attr(*args, i, **kwargs)
            except AttributeError:
                return False
            return True
        if name == "set_wrapper_attr":
            attr, value = args[:2]
            self.set_attr(attr, value, indices=[i])
            return True
        raise AttributeError(
            f"{name!r} is not a per-environment method of the batched dream; per env: {', '.join(self.ROW_METHODS)} "
            "(step, close and the rest act on the whole DreamVecEnv)"
        )

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        return [self._row_method(method_name, i, method_args, method_kwargs) for i in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]
