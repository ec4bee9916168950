"""The dream's SB3 adapter (``DreamVecEnv``) honours SB3's ``VecEnv`` contract per sub-environment:
each call compared with ``DummyVecEnv`` over lone ``LagDream-v0`` envs, and SB3's own wrappers on top."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecMonitor, VecNormalize
from wm_testutil import CHECKER_WARNINGS

import lagnet_envs  # noqa: F401 - registers LagDream-v0
from lagnet_envs.sb3 import SB3VecEnv
from world_model.dream.env import DreamVecEnv

N = 3
KW = {"obs_type": "latent", "render_mode": "rgb_array", "render_size": 48}
pytestmark = [pytest.mark.filterwarnings(w) for w in CHECKER_WARNINGS]


@pytest.fixture(scope="module")
def pair(pendulum_ckpt: Path):
    """The batched adapter and the reference, both seeded 0 and reset."""
    ours = DreamVecEnv(N, str(pendulum_ckpt), **KW)
    ref = DummyVecEnv([lambda: gym.make("LagDream-v0", checkpoint=str(pendulum_ckpt), **KW) for _ in range(N)])
    for venv in (ours, ref):
        venv.seed(0)
    np.testing.assert_allclose(ours.reset(), ref.reset(), atol=1e-5)  # sub-env i seeded 0 + i in both
    yield ours, ref
    ours.close()
    ref.close()


def both(pair, method: str, *args, **kwargs) -> tuple:
    ours, ref = pair
    return getattr(ours, method)(*args, **kwargs), getattr(ref, method)(*args, **kwargs)


def test_is_an_sb3_vec_env(pair) -> None:
    ours, _ = pair
    assert isinstance(ours, SB3VecEnv) and ours.num_envs == N


@pytest.mark.parametrize("indices", [None, 1, [2, 0], -1, range(2)])
@pytest.mark.parametrize("name", ["render_mode", "render_size", "max_episode_steps", "system", "observation_space",
                                  "action_space"])
def test_get_attr(pair, name: str, indices) -> None:
    a, b = both(pair, "get_attr", name, indices=indices)
    assert a == b and len(a) == len(b)


@pytest.mark.parametrize(("name", "shape"), [("z", (1, 4)), ("history", (1, 2, 2))])
def test_get_attr_of_each_latent_state(pair, name: str, shape: tuple) -> None:
    a, b = both(pair, "get_attr", name)
    assert len(a) == N and all(x.shape == shape for x in a)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=0)
    if name == "z":
        assert not torch.equal(a[0], a[1])  # per env, not the batch's first row repeated


def test_missing_attributes_and_bad_indices(pair) -> None:
    ours, ref = pair
    for venv in pair:
        with pytest.raises(AttributeError):
            venv.get_attr("no_such_attribute")
        with pytest.raises(IndexError):
            venv.get_attr("render_mode", indices=[N])
        with pytest.raises(IndexError):
            venv.env_is_wrapped(Monitor, indices=N)


def test_set_attr_per_env(pair) -> None:
    ours, ref = pair
    for venv in pair:
        venv.set_attr("tag", "second", indices=[1])
        venv.set_attr("tag", "third", indices=2)
    a, b = both(pair, "get_attr", "tag", indices=[1, 2])
    assert a == b == ["second", "third"]
    for venv in pair:
        with pytest.raises(AttributeError):
            venv.get_attr("tag", indices=0)  # set for envs 1 and 2 only
    assert both(pair, "env_method", "get_wrapper_attr", "tag", indices=[2]) == (["third"], ["third"])
    assert both(pair, "env_method", "has_wrapper_attr", "tag") == ([False, True, True],) * 2


def test_set_attr_of_the_batch(pendulum_ckpt: Path) -> None:
    """A batch attribute is shared: settable for all envs at once, where it takes effect."""
    venv = DreamVecEnv(N, str(pendulum_ckpt), obs_type="latent")
    venv.seed(0)
    venv.reset()
    with pytest.raises(ValueError, match="'max_episode_steps' is shared by all 3 batched dreams; set it for all"):
        venv.set_attr("max_episode_steps", 3, indices=[0])
    for name in ("observation_space", "history"):
        with pytest.raises(ValueError, match="cannot be set per env"):
            venv.set_attr(name, None)
    venv.set_attr("max_episode_steps", 3)
    assert venv.get_attr("max_episode_steps") == [3] * N
    actions = np.zeros((N, 1), np.float32)
    dones = [venv.step(actions)[2] for _ in range(3)]
    assert not dones[0].any() and not dones[1].any() and dones[2].all()
    venv.close()


def test_set_attr_of_one_latent_state(pendulum_ckpt: Path) -> None:
    venv = DreamVecEnv(N, str(pendulum_ckpt), obs_type="latent")
    venv.seed(0)
    venv.reset()
    before = venv.get_attr("z")
    venv.set_attr("z", torch.full((1, 4), 0.25), indices=[1])
    after = venv.get_attr("z")
    assert torch.equal(after[1], torch.full((1, 4), 0.25))
    assert torch.equal(after[0], before[0]) and torch.equal(after[2], before[2])
    venv.close()


def test_env_method_reset_one_env(pair) -> None:
    (obs_a,), (obs_b,) = both(pair, "env_method", "reset", seed=11, indices=[1])
    (o1, info1), (o2, info2) = obs_a, obs_b
    np.testing.assert_allclose(o1, o2, atol=1e-5)
    np.testing.assert_allclose(info1["real_state"], info2["real_state"], rtol=0, atol=1e-12)
    assert info1["diverged"] is info2["diverged"] is False
    a, b = both(pair, "get_attr", "z")  # env 1 restarted; envs 0 and 2 left where they were
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=0)


def test_env_method_render(pair) -> None:
    a, b = both(pair, "env_method", "render", indices=[0, 2])
    assert len(a) == len(b) == 2
    for x, y in zip(a, b, strict=True):
        assert x.shape == y.shape == (48, 48, 3) and x.dtype == y.dtype == np.uint8
        assert np.abs(x.astype(int) - y.astype(int)).max() <= 1


def test_env_method_of_the_whole_batch_is_refused(pair) -> None:
    ours, _ = pair
    with pytest.raises(AttributeError, match="'step' is not a per-environment method of the batched dream"):
        ours.env_method("step", np.zeros(1, np.float32), indices=[0])


def test_env_is_wrapped(pair) -> None:
    assert both(pair, "env_is_wrapped", Monitor) == ([False] * N,) * 2
    assert both(pair, "env_is_wrapped", Monitor, indices=[1]) == ([False],) * 2


def test_sb3_wrappers_on_top(pendulum_ckpt: Path) -> None:
    """VecNormalize, VecFrameStack and VecMonitor over the adapter, as over any SB3 VecEnv."""
    base = DreamVecEnv(4, str(pendulum_ckpt), obs_type="latent", max_episode_steps=5)
    venv = VecMonitor(VecFrameStack(VecNormalize(base, norm_reward=True), n_stack=2))
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (4, 8) and np.isfinite(obs).all()
    episodes = []
    for _ in range(10):
        obs, reward, done, infos = venv.step(np.zeros((4, 1), np.float32))
        assert np.isfinite(obs).all() and np.isfinite(reward).all()
        episodes += [info["episode"] for info in infos if "episode" in info]
        assert all(info["terminal_observation"].shape == (8,) for info, d in zip(infos, done, strict=True) if d)
    assert len(episodes) == 8 and {e["l"] for e in episodes} == {5}
    assert venv.get_attr("max_episode_steps", indices=[3]) == [5]  # forwarded through the wrappers

    class Zero:  # the one method evaluate_policy calls
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.zeros((len(obs), 1), np.float32), None

    monitored = VecMonitor(DreamVecEnv(2, str(pendulum_ckpt), obs_type="latent", max_episode_steps=5))
    _, lengths = evaluate_policy(Zero(), monitored, n_eval_episodes=4, return_episode_rewards=True)
    assert lengths == [5, 5, 5, 5]
    venv.close()
    monitored.close()
