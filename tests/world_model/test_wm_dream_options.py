"""LagDream-v0's options against exploitation: reward clipping and latent noise."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from wm_testutil import CHECKER_WARNINGS

import lagnet_envs  # noqa: F401
import world_model as wm
from lagnet_envs.tasks import pendulum_reward, task_for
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
    env = LagDreamEnv(ckpt, obs_type="latent")
    lo, hi = reward_range(task_for(system), env.core.speed_bound)
    assert env.reward_range == (lo, hi)
    _, rewards = run(env, 50)
    assert rewards.min() >= lo and rewards.max() <= hi


def test_clip_reward_off_gives_the_raw_head(pendulum_ckpt: Path) -> None:
    a = LagDreamEnv(pendulum_ckpt, obs_type="latent", clip_reward=False)
    b = LagDreamEnv(pendulum_ckpt, obs_type="latent")
    _, ra = run(a, 20)
    _, rb = run(b, 20)
    assert a.reward_range == (-np.inf, np.inf)
    np.testing.assert_array_equal(np.clip(ra, *b.reward_range), rb)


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


# --------------------------------------------------------------------------- one reward bound


def _exact_head(true_task):
    """The task's true reward as a reward head ``(z, u) -> (B,)`` on an AnalyticModel's latents (true states)."""

    def reward(z, u, *, task=None):  # task=: the heads of a model with per-task outputs are called so
        zn = z.detach().double().numpy() if isinstance(z, torch.Tensor) else np.asarray(z, np.float64)
        un = u.detach().double().numpy() if isinstance(u, torch.Tensor) else np.asarray(u, np.float64)
        r = np.asarray(true_task.reward(zn, un[:, 0], zn), np.float32)
        return torch.from_numpy(r) if isinstance(z, torch.Tensor) else r

    return reward


@pytest.fixture()
def exact_dream():
    """A pendulum dream on the true physics whose reward head is the true reward, bound 30 rad/s."""
    from world_model.control.analytic import AnalyticModel

    model = AnalyticModel("pendulum")
    model.reward = _exact_head(task_for("pendulum"))
    venv = DreamVectorEnv(256, model, obs_type="latent", divergence_threshold=30.0)
    venv.reset(seed=0)
    return venv


def test_a_fast_spin_pays_in_the_dream_what_it_pays_in_the_real_env(exact_dream) -> None:
    """Every state the dream represents (speeds up to its bound) pays the real reward: the clip never bites.
    With Pendulum-v1's clip, a spin at 20 rad/s paid -16.27 in the dream and -49 in the real env."""
    venv = exact_dream
    assert venv.core.speed_bound == 30.0
    rng = np.random.default_rng(0)
    z = np.stack([rng.uniform(-np.pi, np.pi, 256), rng.uniform(-25, 25, 256)], axis=1).astype(np.float32)
    z[0] = (3.0, 20.0)
    venv.set_latent(np.arange(256), 0.0)
    for i in range(256):
        venv.set_latent([i], z[i])
    u = rng.uniform(-2, 2, (256, 1)).astype(np.float32)
    u[0] = 2.0
    _, reward, _, _, info = venv.step(u)
    assert not info["diverged"].any()
    real = pendulum_reward(z[:, 0].astype(np.float64), z[:, 1].astype(np.float64), u[:, 0].astype(np.float64))
    np.testing.assert_allclose(reward, real, rtol=1e-5, atol=1e-5)
    assert reward[0] == pytest.approx(-(9.0 + 40.0 + 0.004), abs=1e-4)
    assert (reward >= venv.reward_range[0]).all() and real.min() < -16.28  # far below Pendulum-v1's floor


def test_no_dream_reward_is_below_what_the_real_env_pays_there(exact_dream, pendulum_ckpt: Path) -> None:
    """The dream's floor is what the real env pays at the worst state the dream still represents (theta = pi
    at the bound's speed, the full torque), the real env agrees, and a diverged step pays exactly that."""
    venv = exact_dream
    lo, hi = venv.reward_range
    real = gym.make("LagPendulum-v0").unwrapped
    real.reset(seed=0)
    real.state = np.array([-np.pi, 30.0])
    _, paid, *_ = real.step(np.array([2.0], np.float32))
    assert paid <= lo < paid + 1e-5 and hi == 0.0  # float32 on the side of 0: never below the real reward
    venv.set_latent(np.arange(256), [0.2, 29.9])  # falling from the top: gravity and torque speed it up
    _, reward, _, truncated, info = venv.step(np.full((256, 1), 2.0, np.float32))  # past 30 rad/s
    assert info["diverged"].all() and truncated.all()
    np.testing.assert_array_equal(reward, lo)
    # a learned head that explodes pays no less than the floor at the dream's own bound
    model = wm.load(pendulum_ckpt)
    with torch.no_grad():
        model.reward_std.fill_(1e4)
    env = LagDreamEnv(model, obs_type="latent")
    _, rewards = run(env, 40)
    floor = task_for("pendulum").reward_floor(env.core.speed_bound)
    assert rewards.min() >= floor and rewards.min() == env.reward_range[0]


def test_lagdream_reward_range_is_the_real_envs_within_its_bound() -> None:
    """``gym.make("LagDream-v0")``'s ``reward_range``: the real env's rewards at the states it represents
    (the shipped pendulum: speeds up to its divergence bound), inside the real task's declared range."""
    env = gym.make("LagDream-v0")
    dream = env.unwrapped
    task = gym.make("LagPendulum-v0").unwrapped.task
    assert task.reward_range == (-np.inf, 0.0)
    assert env.get_wrapper_attr("reward_range") == dream.reward_range
    lo, hi = dream.reward_range
    assert dream.core.speed_bound == dream.core.threshold  # an angle model: the latent velocity's bound
    assert lo == pytest.approx(task.reward_floor(dream.core.speed_bound), abs=1e-5) and hi == task.reward_range[1]
    assert task.reward_range[0] <= lo < -16.28  # below Pendulum-v1's floor: a fast spin costs what it costs
    acro = gym.make("LagDream-v0", checkpoint="acrobot").unwrapped
    assert acro.reward_range == gym.make("LagAcrobot-v0").unwrapped.task.reward_range == (-1.0, 0.0)
