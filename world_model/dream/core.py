"""The dream's imagination step, shared by the single, the vector and the SB3 dream: a batch of latent
states stepped by a trained LagNetViP, the reward clipped to the range of the states it represents,
the observations decoded (or the latent features), and the dream's options checked.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces

from lagnet_envs.render import to_rgb
from lagnet_envs.tasks import Task, task_for
from world_model.dream.divergence import divergence_bound, speed_bound
from world_model.dream.termination import resolve_termination
from world_model.model.arrays import array_module
from world_model.model.heads import task_heads
from world_model.model.lagnetvip import LagNetViP

__all__ = ["DreamCore", "OBS_TYPES", "reward_range", "check_obs_type", "to_uint8"]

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


def check_obs_type(obs_type: str) -> None:
    """A ``ValueError`` naming the choices unless ``obs_type`` is one of :data:`OBS_TYPES`."""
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


def to_uint8(x):
    """Decoded intensities (1 = white, unclamped; a tensor or an array) -> uint8 images, rounded."""
    if isinstance(x, np.ndarray):
        return np.clip(x * np.float32(255.0) + np.float32(0.5), 0, 255).astype(np.uint8)
    return x.mul(255.0).add_(0.5).clamp_(0, 255).to(torch.uint8).cpu().numpy()


class DreamCore:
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
        clip_reward: bool = True, latent_noise: float = 0.0, termination: str = "auto",
    ) -> None:
        _check_dream_options(clip_reward, latent_noise, divergence_threshold)
        self.model = model
        self.obs_type = obs_type
        self.heads = task_heads(model, task)
        #: The task's declared termination on the latent's states (None: not used), and whether the
        #: learned head ends episodes too (:mod:`world_model.dream.termination`).
        self.declared, self.use_head = resolve_termination(termination, model, task_for(model.config.system, task=task))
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
            return to_uint8(self.model.decode_window(_tensor(z), _tensor(history), fast=True))  # (B, 3, 32, 32)
        newest = to_uint8(self.newest_frames(z))  # (B, 1, 32, 32)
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
        if self.heads.termination_logit is None or not self.use_head:  # no head (the pendulum), or not used
            terminated = np.zeros(len(diverged), dtype=bool)
        else:
            terminated = self.heads.termination_logit(nz) > 0
            terminated = terminated if isinstance(terminated, np.ndarray) else terminated.cpu().numpy()
        if xp is torch:
            reward, diverged = reward.cpu().numpy(), diverged.cpu().numpy()
        if self.declared is not None:  # the task's own rule (see world_model.dream.termination)
            terminated = terminated | self.declared(nz)
        terminated = terminated & ~diverged
        return nz, nhist, reward.astype(np.float64), terminated, diverged

    def render(self, z, history, size: int) -> np.ndarray:
        """The newest decoded frame, enlarged: ``(B, size, size, 3)`` uint8."""
        with torch.inference_mode():
            x = _tensor(self.newest_frames(z))  # (B, 1, 32, 32)
            big = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
        return to_rgb(to_uint8(big[:, 0]))


def _tensor(x) -> torch.Tensor:
    return torch.from_numpy(x) if isinstance(x, np.ndarray) else x
