"""lagnet_envs.sb3.SB3VecEnv: an SB3 VecEnv over the native vector env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from lagnet_envs.sb3 import SB3VecEnv

N = 2


def make(env_id: str, *, mode: str = "SameStep", **kwargs) -> SB3VecEnv:
    return SB3VecEnv(
        gym.make_vec(env_id, num_envs=N, vectorization_mode="vector_entry_point", autoreset_mode=mode, **kwargs)
    )


def test_needs_same_step() -> None:
    venv = gym.make_vec("LagPendulum-v0", num_envs=N, vectorization_mode="vector_entry_point")
    with pytest.raises(ValueError, match=r'autoreset_mode=SAME_STEP.*autoreset_mode="SameStep"'):
        SB3VecEnv(venv)


@pytest.mark.parametrize("env_id", ["LagPendulumPixel-v0", "LagAcrobot-v0"])
def test_vecenv_api(env_id: str) -> None:
    venv = make(env_id, max_episode_steps=4)
    assert isinstance(venv, VecEnv) and venv.num_envs == N
    single = gym.make(env_id, max_episode_steps=4)
    assert venv.observation_space == single.observation_space
    assert venv.action_space == single.action_space
    venv.seed(7)
    obs = venv.reset()
    assert obs.shape == (N, *single.observation_space.shape) and obs.dtype == single.observation_space.dtype
    for i in range(N):  # SB3's seed(7) means seeds 7, 8, ... as for single envs
        np.testing.assert_array_equal(obs[i], single.reset(seed=7 + i)[0])
    assert len(venv.reset_infos) == N and all("state" in info for info in venv.reset_infos)
    saw_done = False
    for t in range(1, 9):
        actions = np.stack([venv.action_space.sample() for _ in range(N)])
        obs, rewards, dones, infos = venv.step(actions)
        assert obs.shape == (N, *single.observation_space.shape)
        assert rewards.shape == (N,) and rewards.dtype == np.float32
        assert dones.shape == (N,) and dones.dtype == bool
        assert isinstance(infos, list) and len(infos) == N
        for done, info in zip(dones, infos, strict=True):
            assert "state" in info
            if done:
                saw_done = True
                term_obs = info["terminal_observation"]
                assert term_obs.shape == single.observation_space.shape
                assert term_obs.dtype == single.observation_space.dtype
                assert info["TimeLimit.truncated"] is True  # the 4-step time limit, not a termination
            else:
                assert "terminal_observation" not in info
        assert dones.all() == (t % 4 == 0)
    assert saw_done
    assert venv.get_attr("num_envs") == [N] * N
    assert venv.env_is_wrapped(gym.Wrapper) == [False] * N
    venv.close()


def test_vec_monitor_records_episodes() -> None:
    venv = VecMonitor(make("LagPendulum-v0", max_episode_steps=5))
    venv.reset()
    infos = []
    for _ in range(5):
        *_, infos = venv.step(np.zeros((N, 1), np.float32))
    assert all(info["episode"]["l"] == 5 for info in infos)


@pytest.mark.parametrize("env_id", ["LagPendulumPixel-v0", "LagAcrobot-v0"])
def test_ppo_smoke(env_id: str) -> None:
    """A tiny PPO run end to end (MlpPolicy: SB3's default NatureCNN needs images >= 36 px)."""
    venv = make(env_id, max_episode_steps=10)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, n_epochs=1, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=2 * 16 * N)
    assert model.num_timesteps == 2 * 16 * N
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape[0] == N
