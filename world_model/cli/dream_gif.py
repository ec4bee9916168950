"""``lagnet dream``: the real environment and the dream side by side under the same actions."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from world_model.dream.env import LagDreamEnv
from world_model.model.checkpoint import atomic_paths, resolve_model
from world_model.training.evaluate import write_gif

__all__ = ["dream_gif", "paired_rollout"]


def paired_rollout(checkpoint, *, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step the real pixel env and the dream from the same start with the same random actions.

    Returns:
        real frames ``(steps + 1, 32, 32)`` uint8, dream frames ``(steps + 1, 32, 32)`` uint8 and
        per-step pixel MSE ``(steps,)`` (images in [0, 1]).
    """
    from lagnet_envs.envs import LagEnv

    model = resolve_model(checkpoint)
    dream = LagDreamEnv(model)
    real = LagEnv(model.config.system, pixels=True)
    real_obs, _ = real.reset(seed=seed)
    dream_obs, _ = dream.reset(seed=seed)
    real.action_space.seed(seed)
    reals, dreams = [real_obs[-1]], [dream_obs[-1]]
    for _ in range(steps):
        a = real.action_space.sample()
        real_obs, *_ = real.step(a)
        dream_obs, _, _, truncated, info = dream.step(a)
        reals.append(real_obs[-1])
        dreams.append(dream_obs[-1])
        if info["diverged"]:
            break
    r, d = np.stack(reals), np.stack(dreams)
    mse = ((r[1:].astype(np.float32) - d[1:].astype(np.float32)) / 255.0) ** 2
    return r, d, mse.mean(axis=(1, 2))


def dream_gif(checkpoint: str | os.PathLike | None = None, out: str | os.PathLike = "dream.gif", *,
              steps: int = 60, seed: int = 0) -> Path:
    """Write a GIF (atomically): left the real env, right the dream, under the same random actions
    (``checkpoint``: a model, a path or a shipped name; None: the first declared system's shipped model)."""
    if checkpoint is None:
        from lagnet_envs import systems

        checkpoint = systems.names()[0]
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    real, dream, _ = paired_rollout(checkpoint, steps=steps, seed=seed)
    out = Path(out)
    with atomic_paths(out) as (tmp,):
        write_gif(tmp, [real, dream], scale=6, fps=10)
    return out
