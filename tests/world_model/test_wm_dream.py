"""LagDream-v0: the dream as a gymnasium env (checkers, determinism, validation, divergence,
memory), batched as a native VectorEnv and as an SB3 VecEnv, on tiny trained checkpoints."""

from __future__ import annotations

import os
import re
import tracemalloc
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from safetensors.torch import save_file
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import VecEnv
from wm_testutil import CHECKER_WARNINGS

import lagnet_envs  # noqa: F401 - registers the ids
import world_model as wm
from world_model.cli.dream_gif import dream_gif, paired_rollout
from world_model.dream.env import DreamVecEnv, DreamVectorEnv, LagDreamEnv
from world_model.model.checkpoint import CheckpointError

OBS_TYPES = ("pixels", "latent")
REAL_IDS = {"pendulum": "LagPendulumPixel-v0", "acrobot": "LagAcrobotPixel-v0"}
LATENT = {"pendulum": 4, "acrobot": 6}
N = 3


# The tiny test models are barely trained: their dreams soon leave the default bound (3x the
# latent range of real data), so tests about episodes use a fixed magnitude bound instead.
LOOSE = {"divergence_threshold": 1e3}


def make(ckpt: Path, obs_type: str = "pixels", **kwargs) -> gym.Env:
    return gym.make("LagDream-v0", checkpoint=str(ckpt), obs_type=obs_type, **{**LOOSE, **kwargs})


def make_vec(ckpt: Path, obs_type: str = "pixels", num_envs: int = N, **kwargs) -> DreamVectorEnv:
    return gym.make_vec(
        "LagDream-v0",
        num_envs=num_envs,
        vectorization_mode="vector_entry_point",
        checkpoint=str(ckpt),
        obs_type=obs_type,
        **{**LOOSE, **kwargs},
    )


def run(env: gym.Env, seed: int, steps: int) -> list:
    """``(obs, reward, terminated, truncated)`` of a seeded run with seeded random actions, resetting at the end."""
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [(obs,)]
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(env.action_space.sample())
        out.append((obs, r, term, trunc))
        if term or trunc:
            out.append((env.reset()[0],))
    return out


# --------------------------------------------------------------------------- checkers and spaces


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_gymnasium_check_env(tiny_ckpt: Path, obs_type: str) -> None:
    check_env(make(tiny_ckpt, obs_type).unwrapped)
    check_env(make(tiny_ckpt, obs_type, render_mode="rgb_array", render_size=64).unwrapped, skip_render_check=False)


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_sb3_check_env(tiny_ckpt: Path, obs_type: str) -> None:
    sb3_check_env(make(tiny_ckpt, obs_type), warn=True)
    sb3_check_env(make(tiny_ckpt, obs_type).unwrapped, warn=True)


@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_spaces_and_reset(tiny_ckpt: Path, system: str, obs_type: str) -> None:
    env = make(tiny_ckpt, obs_type)
    real = gym.make(REAL_IDS[system])
    assert env.action_space == real.action_space
    if obs_type == "pixels":  # the real env's space, so a pixel policy transfers
        assert env.observation_space == real.observation_space
    else:
        assert env.observation_space == spaces.Box(-np.inf, np.inf, (LATENT[system],), np.float32)
    obs, info = env.reset(seed=4)
    assert obs in env.observation_space
    assert info["diverged"] is False
    real_obs, real_info = real.reset(seed=4)
    np.testing.assert_array_equal(info["real_state"], real_info["state"])  # the same start as the real env
    if obs_type == "latent":  # the encoded real first observation
        with torch.no_grad():
            z = wm.load(tiny_ckpt).encode(real_obs[None])[0].numpy()
        np.testing.assert_allclose(obs, z, rtol=0, atol=1e-6)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs in env.observation_space
    assert isinstance(reward, float) and np.isfinite(reward)
    assert type(terminated) is bool and type(truncated) is bool and info["diverged"] is False


def test_default_episode_length(pendulum_ckpt: Path) -> None:
    env = make(pendulum_ckpt, "latent")
    env.reset(seed=0)
    zero = np.zeros(1, np.float32)
    for t in range(1, 201):
        _, _, term, trunc, _ = env.step(zero)
        assert not term and trunc == (t == 200)


def test_acrobot_dream_episode_length(acrobot_ckpt: Path) -> None:
    """The episode length follows the checkpoint's system (no registered TimeLimit of 200)."""
    assert make(acrobot_ckpt, "latent").unwrapped.max_episode_steps == 500
    assert make_vec(acrobot_ckpt, "latent").max_episode_steps == 500


# --------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_seeded_episodes_repeat_exactly(tiny_ckpt: Path, obs_type: str) -> None:
    """Seeded runs of 230 steps (across the 200-step limit and an unseeded reset) are identical."""
    a, b = run(make(tiny_ckpt, obs_type), 7, 230), run(make(tiny_ckpt, obs_type), 7, 230)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        for u, v in zip(x, y, strict=True):
            np.testing.assert_array_equal(u, v)
    other = run(make(tiny_ckpt, obs_type), 8, 0)
    assert not np.array_equal(a[0][0], other[0][0])


# --------------------------------------------------------------------------- batched dreams


def test_make_vec_is_native(tiny_ckpt: Path) -> None:
    venv = make_vec(tiny_ckpt, num_envs=4)
    single = make(tiny_ckpt)
    assert isinstance(venv, DreamVectorEnv) and venv.num_envs == 4
    assert venv.single_observation_space == single.observation_space
    assert venv.single_action_space == single.action_space
    obs, info = venv.reset(seed=0)
    assert obs.shape == (4, 3, 32, 32) and obs.dtype == np.uint8 and obs in venv.observation_space
    assert info["diverged"].shape == (4,) and not info["diverged"].any()


@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_vector_matches_single_envs(tiny_ckpt: Path, obs_type: str) -> None:
    """Sub-env i reset with seed matches LagDreamEnv reset with seed + i for 25 steps under the same
    actions: latents within 1e-5 absolute (float32 batched vs unbatched matmuls), pixels within one
    grey level, rewards within 1e-5 relative + 1e-5 absolute, the same terminations and truncations."""
    venv = make_vec(tiny_ckpt, obs_type)
    envs = [make(tiny_ckpt, obs_type) for _ in range(N)]
    seed = 5
    obs, _ = venv.reset(seed=seed)
    singles = [env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]
    venv.action_space.seed(seed)

    def close(batch: np.ndarray, ones: list[np.ndarray]) -> None:
        if obs_type == "latent":
            np.testing.assert_allclose(batch, np.stack(ones), rtol=0, atol=1e-5)
        else:
            assert np.abs(batch.astype(np.int16) - np.stack(ones).astype(np.int16)).max() <= 1

    close(obs, singles)
    for _ in range(25):
        actions = venv.action_space.sample()
        obs, rew, term, trunc, info = venv.step(actions)
        res = [env.step(actions[i]) for i, env in enumerate(envs)]
        close(obs, [r[0] for r in res])
        np.testing.assert_allclose(rew, [r[1] for r in res], rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(term, [r[2] for r in res])
        np.testing.assert_array_equal(trunc, [r[3] for r in res])
        assert not info["diverged"].any()


def test_vector_next_step_autoreset(pendulum_ckpt: Path) -> None:
    """NEXT_STEP: after the time limit, the next step restarts (reward 0, not done) and ignores the action."""
    venv = make_vec(pendulum_ckpt, "latent", max_episode_steps=3)
    venv.reset(seed=0)
    a = np.zeros((N, 1), np.float32)
    for t in range(1, 4):
        _, _, term, trunc, _ = venv.step(a)
        assert not term.any() and trunc.all() == (t == 3)
    obs, rew, term, trunc, _ = venv.step(a)
    assert not (term | trunc).any() and np.all(rew == 0.0)
    assert obs in venv.observation_space


def test_dream_vec_env_for_sb3(pendulum_ckpt: Path) -> None:
    venv = DreamVecEnv(4, str(pendulum_ckpt), obs_type="latent", max_episode_steps=5)
    assert isinstance(venv, VecEnv) and venv.num_envs == 4
    assert venv.observation_space == spaces.Box(-np.inf, np.inf, (4,), np.float32)
    venv.seed(3)
    obs = venv.reset()
    assert obs.shape == (4, 4) and obs.dtype == np.float32
    for t in range(1, 11):
        obs, rewards, dones, infos = venv.step(np.zeros((4, 1), np.float32))
        assert obs.shape == (4, 4) and rewards.shape == (4,) and rewards.dtype == np.float32
        assert dones.shape == (4,) and dones.all() == (t % 5 == 0)
        for done, info in zip(dones, infos, strict=True):
            assert not info["diverged"]
            if done:
                assert info["terminal_observation"].shape == (4,)
                assert info["TimeLimit.truncated"] is True
    venv.close()


def test_ppo_learns_in_the_dream(pendulum_ckpt: Path) -> None:
    """A tiny PPO run in batched latent dreams (MlpPolicy), end to end."""
    venv = DreamVecEnv(4, str(pendulum_ckpt), obs_type="latent", max_episode_steps=20)
    agent = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu", verbose=0)
    agent.learn(total_timesteps=2 * 16 * 4)
    action, _ = agent.predict(venv.reset(), deterministic=True)
    assert action.shape == (4, 1)


# --------------------------------------------------------------------------- divergence


@pytest.mark.parametrize("which", ["exploding", "nan"])
@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_divergence_truncates_without_nan(broken_ckpt: Path, nan_ckpt: Path, which: str, obs_type: str) -> None:
    ckpt = broken_ckpt if which == "exploding" else nan_ckpt
    env = make(ckpt, obs_type, render_mode="rgb_array", render_size=32)
    for seed in range(3):
        obs0, _ = env.reset(seed=seed)
        frame0 = env.render()
        obs, reward, terminated, truncated, info = env.step(np.ones(1, np.float32))
        assert info["diverged"] is True and truncated is True and terminated is False
        assert np.all(np.isfinite(obs)) and np.isfinite(reward)
        np.testing.assert_array_equal(obs, obs0)  # the last finite observation
        assert obs in env.observation_space
        # the env keeps the last finite latent state: rendering shows it, not a NaN image
        assert torch.isfinite(env.unwrapped.z).all()
        np.testing.assert_array_equal(env.render(), frame0)


@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_divergence_in_a_batch(broken_ckpt: Path, nan_ckpt: Path, obs_type: str) -> None:
    for ckpt in (broken_ckpt, nan_ckpt):
        venv = make_vec(ckpt, obs_type)
        venv.reset(seed=0)
        for t in range(6):  # diverge, restart (NEXT_STEP), diverge, ...
            obs, rew, term, trunc, info = venv.step(np.ones((N, 1), np.float32))
            assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
            assert not term.any()
            np.testing.assert_array_equal(info["diverged"], t % 2 == 0)
            np.testing.assert_array_equal(trunc, t % 2 == 0)
            assert torch.isfinite(venv.unwrapped.z).all()


def test_divergence_through_sb3(broken_ckpt: Path) -> None:
    venv = DreamVecEnv(N, str(broken_ckpt), obs_type="latent")
    venv.reset()
    obs, rewards, dones, infos = venv.step(np.ones((N, 1), np.float32))
    assert dones.all() and np.all(np.isfinite(obs)) and np.all(np.isfinite(rewards))
    for info in infos:
        assert info["diverged"] and info["TimeLimit.truncated"] is True
        assert np.all(np.isfinite(info["terminal_observation"]))


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.array([np.nan], np.float32), "action must be finite"),
        (np.array([np.inf], np.float32), "action must be finite"),
        (np.zeros(2, np.float32), r"action must have shape \(1,\), got shape \(2,\)"),
        (np.zeros((1, 1), np.float32), r"action must have shape \(1,\)"),
        (np.array(["a"]), "action must be numeric"),
    ],
)
def test_bad_pendulum_actions(pendulum_ckpt: Path, action: np.ndarray, match: str) -> None:
    env = make(pendulum_ckpt, "latent")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


@pytest.mark.parametrize("action", [3, -1, 1.5, np.array([1])])
def test_bad_acrobot_actions(acrobot_ckpt: Path, action) -> None:
    env = make(acrobot_ckpt, "latent")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"Discrete\(3\)"):
        env.step(action)


def test_bad_batched_actions(pendulum_ckpt: Path) -> None:
    venv = make_vec(pendulum_ckpt, "latent")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(3, 1\), got shape \(3,\)"):
        venv.step(np.zeros(N, np.float32))
    bad = np.zeros((N, 1), np.float32)
    bad[1] = np.nan
    with pytest.raises(ValueError, match="action must be finite"):
        venv.step(bad)


def test_step_before_reset(pendulum_ckpt: Path) -> None:
    with pytest.raises(gym.error.ResetNeeded):
        LagDreamEnv(pendulum_ckpt).step(np.zeros(1, np.float32))


def test_bad_checkpoints_say_what_is_wrong(tmp_path: Path, pendulum_ckpt: Path) -> None:
    missing = tmp_path / "missing.safetensors"
    named = rf"checkpoint '{re.escape(str(missing))}' is neither a shipped model .* nor an existing file"
    with pytest.raises(FileNotFoundError, match=named):
        make(missing)
    with pytest.raises(FileNotFoundError, match="neither a shipped model"):
        make_vec(missing)
    pickled = tmp_path / "model.pt"
    torch.save(wm.load(pendulum_ckpt).state_dict(), pickled)
    with pytest.raises(CheckpointError, match="pickle"):
        make(pickled)
    plain = tmp_path / "plain.safetensors"
    save_file({"x": torch.zeros(2)}, str(plain))
    with pytest.raises(CheckpointError, match="not a lagnet checkpoint"):
        make(plain)
    with pytest.raises(ValueError, match=r"obs_type must be one of \('pixels', 'latent'\), got 'rgb'"):
        make(pendulum_ckpt, "rgb")


def test_fresh_model_dreams() -> None:
    """A freshly built model declares its run config, so the dream works with it untrained."""
    env = LagDreamEnv(wm.LagNetViP(wm.preset("tiny-pendulum").model), obs_type="latent")
    obs, _ = env.reset(seed=0)
    assert np.isfinite(env.step(env.action_space.sample())[0]).all() and obs.shape == (4,)


def test_loaded_model_as_checkpoint(pendulum_ckpt: Path) -> None:
    model = wm.load(pendulum_ckpt)
    a, b = LagDreamEnv(model, obs_type="latent"), LagDreamEnv(pendulum_ckpt, obs_type="latent")
    np.testing.assert_array_equal(a.reset(seed=1)[0], b.reset(seed=1)[0])


# --------------------------------------------------------------------------- rendering


def test_render(pendulum_ckpt: Path) -> None:
    env = make(pendulum_ckpt, render_mode="rgb_array", render_size=48)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (48, 48, 3) and frame.dtype == np.uint8
    venv = make_vec(pendulum_ckpt, render_mode="rgb_array", render_size=40)
    venv.reset(seed=0)
    frames = venv.render()
    assert len(frames) == N and all(f.shape == (40, 40, 3) for f in frames)
    human = make(pendulum_ckpt, render_mode="human", render_size=32)  # SDL dummy driver (tests/conftest.py)
    human.reset(seed=0)
    human.step(np.zeros(1, np.float32))
    human.close()


def test_dream_gif(pendulum_ckpt: Path, tmp_path: Path) -> None:
    real, dream, mse = paired_rollout(pendulum_ckpt, steps=6, seed=0)
    assert real.shape == dream.shape == (7, 32, 32) and real.dtype == dream.dtype == np.uint8
    assert mse.shape == (6,) and np.all((mse >= 0) & (mse <= 1))
    path = dream_gif(pendulum_ckpt, tmp_path / "d" / "dream.gif", steps=4, seed=0)
    assert path.read_bytes()[:6] in (b"GIF87a", b"GIF89a")


# --------------------------------------------------------------------------- memory


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="needs /proc for the resident set size")
def test_soak_does_not_grow_memory(pendulum_ckpt: Path) -> None:
    """3,000 pixel dream steps (15 episodes) after a 300-step warm-up: Python heap growth < 256 kB
    (tracemalloc; observed ~10 kB; leaking one observation per step would be 9 MB) and resident
    set growth < 16 MB (torch's tensors live outside tracemalloc's view)."""
    env = make(pendulum_ckpt)
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(3300)]

    def steps(acts) -> None:
        for a in acts:
            obs, reward, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()

    steps(actions[:300])
    ignore = [tracemalloc.Filter(False, tracemalloc.__file__)]
    tracemalloc.start()
    try:
        rss0 = rss_mb()
        before = tracemalloc.take_snapshot().filter_traces(ignore)
        steps(actions[300:])
        after = tracemalloc.take_snapshot().filter_traces(ignore)
        rss1 = rss_mb()
    finally:
        tracemalloc.stop()
    growth = sum(s.size_diff for s in after.compare_to(before, "filename"))
    assert growth < 256 * 1024, after.compare_to(before, "lineno")[:5]
    assert rss1 - rss0 < 16.0


def test_default_divergence_bound_comes_from_real_latents(pendulum_ckpt: Path) -> None:
    """The default bound is 3x the largest |z| of a seeded sample of real observations."""
    from world_model.dream.divergence import latent_bound

    env = gym.make("LagDream-v0", checkpoint=str(pendulum_ckpt), obs_type="latent").unwrapped
    bound = latent_bound(env.model)
    assert np.isfinite(bound) and bound > 0
    assert env.core.threshold == bound == latent_bound(env.model)  # deterministic
    obs, _ = env.reset(seed=0)
    assert np.abs(obs).max() <= bound / 3 * 1.5  # a real start lies well inside it
