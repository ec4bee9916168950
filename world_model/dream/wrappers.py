"""Wrappers that connect the real pixel environments to a trained world model."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from world_model.model.lagnetvip import LagNetViP
from world_model.threads import small_batch

__all__ = ["EncodeObservation"]


class EncodeObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Replace a real pixel observation by the model's latent observation: ``z = (q, q_dot)``, or
    for an angle model ``(cos q, sin q, q_dot)`` per joint (as ``LagDream-v0``'s ``obs_type="latent"``).

    A policy trained in ``LagDream-v0`` with ``obs_type="latent"`` then acts in the real
    environment: ``EncodeObservation(gym.make("LagPendulumPixel-v0"))`` (the shipped model of the env's
    system), or ``EncodeObservation(env, "run/checkpoint.safetensors")``.

    Args:
        env: a pixel env with observations ``(3, 32, 32)`` uint8.
        checkpoint: the model, a path, or a shipped name (a system's); None: the shipped model of the
            env's system (a Lag env's ``task.system``).

    Raises:
        ValueError: no ``checkpoint`` for an env that does not say its system, a model of another system
            than the env's, or observations of another shape than the model reads.
    """

    def __init__(self, env: gym.Env, checkpoint: str | os.PathLike | LagNetViP | None = None) -> None:
        from world_model.model.checkpoint import resolve_model

        # Recorded so that env.spec can re-make the wrapped env (gymnasium's check_env does).
        gym.utils.RecordConstructorArgs.__init__(self, checkpoint=checkpoint)
        gym.ObservationWrapper.__init__(self, env)
        env_system = getattr(getattr(env.unwrapped, "task", None), "system", None)
        if checkpoint is None and env_system is None:
            raise ValueError("EncodeObservation: the env does not say its system (no task.system); pass checkpoint= "
                             "(a model, a path or a shipped name)")
        self.model = resolve_model(env_system if checkpoint is None else checkpoint)
        c = self.model.config
        expected = (c.frames, c.image_size, c.image_size)
        if env.observation_space.shape != expected:
            raise ValueError(
                f"EncodeObservation needs pixel observations of shape {expected}, got {env.observation_space.shape}"
            )
        # Every system has (3, 32, 32) frames: only the task tells one from another.
        if env_system is not None and env_system != c.system:
            raise ValueError(f"EncodeObservation got a model of the {c.system} for an environment of the {env_system}")
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.model.observation_dim,), np.float32)

    @small_batch
    @torch.inference_mode()
    def observation(self, observation: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.asarray(observation)[None]).to(next(self.model.parameters()).device)
        return self.model.latent_observation(self.model.encode(x))[0].cpu().numpy().astype(np.float32)
