"""LagDream-v0's options against exploitation: reward clipping and latent noise."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from wm_testutil import CHECKER_WARNINGS

import lagnet_envs  # noqa: F401
from lagnet_envs.tasks import task_for
from world_model.dream.env import DreamVectorEnv, LagDreamEnv, reward_range


def run(env: gym.Env, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    seen, rewards = [obs], []
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(env.action_space.sample())
        seen.append(obs)
        rewards.append(r)
        if term or trunc:
            break
    return np.array(seen), np.array(rewards)


def test_rewards_clipped_to_the_real_range(broken_ckpt: Path, tiny_ckpt: Path, system: str) -> None:
    """Even a model whose dynamics explode hands out rewards inside the real task's range only."""
    ckpt = broken_ckpt if system == "pendulum" else tiny_ckpt
    lo, hi = reward_range(task_for(system))
    _, rewards = run(LagDreamEnv(ckpt, obs_type="latent"), 50)
    assert rewards.min() >= lo and rewards.max() <= hi


def test_clip_reward_off_gives_the_raw_head(pendulum_ckpt: Path) -> None:
    a = LagDreamEnv(pendulum_ckpt, obs_type="latent", clip_reward=False)
    b = LagDreamEnv(pendulum_ckpt, obs_type="latent")
    _, ra = run(a, 20)
    _, rb = run(b, 20)
    np.testing.assert_array_equal(np.clip(ra, *reward_range(task_for("pendulum"))), rb)


def test_latent_noise_is_seeded_and_changes_the_dream(pendulum_ckpt: Path) -> None:
    a, _ = run(LagDreamEnv(pendulum_ckpt, obs_type="latent", latent_noise=0.05), 20, seed=3)
    b, _ = run(LagDreamEnv(pendulum_ckpt, obs_type="latent", latent_noise=0.05), 20, seed=3)
    c, _ = run(LagDreamEnv(pendulum_ckpt, obs_type="latent", latent_noise=0.05), 20, seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[1:], c[1:])
    quiet3, _ = run(LagDreamEnv(pendulum_ckpt, obs_type="latent"), 20, seed=3)
    np.testing.assert_array_equal(a[0], quiet3[0])  # same start, different motion
    assert not np.array_equal(a[1:], quiet3[1:])


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"latent_noise": -0.1}, ValueError, "latent_noise must be finite and >= 0"),
        ({"latent_noise": float("nan")}, ValueError, "latent_noise must be finite"),
        ({"latent_noise": "0.1"}, TypeError, "latent_noise must be a number"),
        ({"clip_reward": "yes"}, TypeError, "clip_reward must be True or False"),
    ],
)
def test_bad_options_say_which(pendulum_ckpt: Path, kwargs: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        LagDreamEnv(pendulum_ckpt, **kwargs)
    with pytest.raises(error, match=match):
        DreamVectorEnv(2, pendulum_ckpt, **kwargs)


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
@pytest.mark.parametrize("kwargs", [{"latent_noise": 0.3}, {"clip_reward": False}])
def test_checker_passes_with_options(pendulum_ckpt: Path, kwargs: dict) -> None:
    check_env(LagDreamEnv(pendulum_ckpt, obs_type="latent", **kwargs), skip_render_check=True)
