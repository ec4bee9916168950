"""The batched dream: ``num_envs`` dreams of ``LagDream-v0`` stepped as one torch batch, a native
gymnasium ``VectorEnv`` (``gym.make_vec("LagDream-v0", num_envs=N, vectorization_mode="vector_entry_point")``)."""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from lagnet_envs.vector import LagVectorEnv, final_obs_array
from world_model.device import resolve_device
from world_model.dream.core import DreamCore, check_obs_type
from world_model.model.checkpoint import resolve_model
from world_model.model.heads import task_name
from world_model.model.lagnetvip import LagNetViP

__all__ = ["DreamVectorEnv", "make_dream_vec"]


class DreamVectorEnv(VectorEnv):
    """``num_envs`` dreams stepped as one torch batch (a native gymnasium ``VectorEnv``).

    Start observations come from a :class:`lagnet_envs.vector.LagVectorEnv`, so sub-env
    ``i`` reset with ``seed`` starts exactly where ``LagDreamEnv`` reset with ``seed + i`` does.

    Args:
        num_envs: batch size.
        checkpoint, task, obs_type, max_episode_steps, divergence_threshold: as
            :class:`~world_model.dream.env.LagDreamEnv`.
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
        termination: str = "auto",
        device: str | None = None,
    ) -> None:
        check_obs_type(obs_type)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"the dream vector env renders 'rgb_array' only, got {render_mode!r}")
        where = None if device is None else resolve_device(device)  # ValueError before any work
        self.model = resolve_model(checkpoint)
        if where is not None:
            self.model = self.model.to(where)
        self.system = self.model.config.system
        task = task_name(self.system, task)
        self.core = DreamCore(self.model, task=task, obs_type=obs_type, divergence_threshold=divergence_threshold,
                               clip_reward=clip_reward, latent_noise=latent_noise, termination=termination)
        self.real = LagVectorEnv(self.system, num_envs=num_envs, pixels=True, task=task)
        #: The real task the dreams imitate, as the real vector env's.
        self.task = self.real.task
        #: The rewards these dreams pay, as :class:`~world_model.dream.env.LagDreamEnv`'s.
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
