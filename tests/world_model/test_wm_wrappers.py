"""world_model.dream.wrappers.EncodeObservation (real pixels -> latent) and policies.SmallCNN (SB3 on 32x32)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from wm_testutil import CHECKER_WARNINGS

import lagnet_envs  # noqa: F401 - registers the ids
import world_model as wm
from lagnet_envs.sb3 import SB3VecEnv
from world_model.dream.env import DreamVecEnv
from world_model.dream.policies import SmallCNN
from world_model.dream.wrappers import EncodeObservation

REAL_IDS = {"pendulum": "LagPendulumPixel-v0", "acrobot": "LagAcrobotPixel-v0"}
LATENT = {"pendulum": 4, "acrobot": 6}


@pytest.mark.filterwarnings(*CHECKER_WARNINGS, "ignore:.*is different from the unwrapped version:UserWarning")
def test_encode_observation(tiny_ckpt: Path, system: str) -> None:
    env = EncodeObservation(gym.make(REAL_IDS[system]), tiny_ckpt)
    assert env.observation_space == spaces.Box(-np.inf, np.inf, (LATENT[system],), np.float32)
    check_env(env.unwrapped)  # the real env underneath
    check_env(env)  # the wrapper itself (re-made from env.spec, as the checker does)
    again = env.spec.make()
    assert isinstance(again, EncodeObservation) and again.observation_space == env.observation_space
    sb3_check_env(env, warn=True)
    model = wm.load(tiny_ckpt)
    raw = gym.make(REAL_IDS[system])
    obs, info = env.reset(seed=2)
    raw_obs, raw_info = raw.reset(seed=2)
    assert obs.shape == (LATENT[system],) and obs.dtype == np.float32
    np.testing.assert_array_equal(info["state"], raw_info["state"])
    with torch.no_grad():
        np.testing.assert_allclose(obs, model.encode(raw_obs[None])[0].numpy(), rtol=0, atol=1e-6)
    action = env.action_space.sample()
    obs, *_ = env.step(action)
    raw_obs, *_ = raw.step(action)
    with torch.no_grad():
        np.testing.assert_allclose(obs, model.encode(raw_obs[None])[0].numpy(), rtol=0, atol=1e-6)


def test_encode_observation_accepts_a_loaded_model(pendulum_ckpt: Path) -> None:
    env = EncodeObservation(gym.make("LagPendulumPixel-v0"), wm.load(pendulum_ckpt))
    assert env.reset(seed=0)[0].shape == (4,)


def test_encode_observation_rejects_mismatches(pendulum_ckpt: Path, acrobot_ckpt: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"needs pixel observations of shape \(3, 32, 32\), got \(3,\)"):
        EncodeObservation(gym.make("LagPendulum-v0"), pendulum_ckpt)
    # both systems draw (3, 32, 32) frames: the model's system must be the env's
    with pytest.raises(ValueError, match="got a model of the acrobot for an environment of the pendulum"):
        EncodeObservation(gym.make("LagPendulumPixel-v0"), acrobot_ckpt)
    with pytest.raises(ValueError, match="got a model of the pendulum for an environment of the acrobot"):
        EncodeObservation(gym.make("LagAcrobotPixel-v0"), pendulum_ckpt)
    with pytest.raises(FileNotFoundError, match="neither a shipped model"):
        EncodeObservation(gym.make("LagPendulumPixel-v0"), tmp_path / "nope.safetensors")


def test_latent_policy_acts_in_the_real_env(pendulum_ckpt: Path) -> None:
    """A policy trained in latent dreams takes the real env's encoded observations as they are."""
    venv = DreamVecEnv(2, str(pendulum_ckpt), obs_type="latent", max_episode_steps=8)
    agent = PPO("MlpPolicy", venv, n_steps=8, batch_size=16, n_epochs=1, seed=0, device="cpu", verbose=0)
    agent.learn(total_timesteps=16)
    real = EncodeObservation(gym.make("LagPendulumPixel-v0"), pendulum_ckpt)
    obs, _ = real.reset(seed=0)
    for _ in range(5):
        action, _ = agent.predict(obs, deterministic=True)
        assert action in real.action_space
        obs, *_ = real.step(action)


def test_small_cnn_features() -> None:
    space = spaces.Box(0, 255, (3, 32, 32), np.uint8)
    cnn = SmallCNN(space, features_dim=24)
    assert cnn.features_dim == 24
    assert cnn(torch.rand(5, 3, 32, 32)).shape == (5, 24)


def test_small_cnn_with_ppo() -> None:
    """SB3 PPO with CnnPolicy on the real (3, 32, 32) frames, SmallCNN as features extractor."""
    venv = SB3VecEnv(
        gym.make_vec(
            "LagPendulumPixel-v0",
            num_envs=2,
            vectorization_mode="vector_entry_point",
            autoreset_mode="SameStep",
            max_episode_steps=8,
        )
    )
    kwargs = {"features_extractor_class": SmallCNN, "features_extractor_kwargs": {"features_dim": 32}}
    agent = PPO(
        "CnnPolicy", venv, policy_kwargs=kwargs, n_steps=8, batch_size=16, n_epochs=1, seed=0, device="cpu", verbose=0
    )
    assert isinstance(agent.policy.features_extractor, SmallCNN)
    agent.learn(total_timesteps=2 * 8 * 2)
    action, _ = agent.predict(venv.reset(), deterministic=True)
    assert action.shape == (2, 1)
