"""lagnet_envs.sb3.SB3VecEnv: an SB3 VecEnv over the native vector env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecFrameStack, VecMonitor, VecNormalize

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


@pytest.mark.parametrize("env_id", ["LagPendulumPixel-v0", "LagAcrobot-v0", "LagCartPoleSwingupPixel-v0"])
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


@pytest.mark.parametrize("env_id", ["LagPendulumPixel-v0", "LagAcrobot-v0", "LagCartPolePixel-v0"])
def test_ppo_smoke(env_id: str) -> None:
    """A tiny PPO run end to end (MlpPolicy: SB3's default NatureCNN needs images >= 36 px)."""
    venv = make(env_id, max_episode_steps=10)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, n_epochs=1, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=2 * 16 * N)
    assert model.num_timesteps == 2 * 16 * N
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape[0] == N


# --------------------------------------------------------------------------- SB3's VecEnv contract, per sub-env

N3 = 3


def make_pair(env_id: str, **kwargs) -> tuple[SB3VecEnv, DummyVecEnv]:
    """SB3VecEnv over the native batch and SB3's DummyVecEnv over the same single envs, both seeded 3, 4, 5."""
    ours = SB3VecEnv(gym.make_vec(env_id, num_envs=N3, vectorization_mode="vector_entry_point",
                                  autoreset_mode="SameStep", **kwargs))  # fmt: skip
    dummy = DummyVecEnv([lambda: gym.make(env_id, **kwargs) for _ in range(N3)])
    for venv in (ours, dummy):
        venv.seed(3)
    return ours, dummy


def assert_same(a, b) -> None:
    """Equal values (arrays exactly, generators by state, spaces and params by ==)."""
    if isinstance(a, np.random.Generator):
        assert a.bit_generator.state == b.bit_generator.state
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), (a.keys(), b.keys())
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(a, b)
        assert np.asarray(a).dtype == np.asarray(b).dtype
    else:
        assert a == b, (a, b)


def step_both(ours, dummy, actions) -> None:
    for x, y in zip(ours.step(actions), dummy.step(actions), strict=True):
        assert_same(x, y)


ATTRS = ("render_mode", "params", "pixels", "size", "arm_width", "render_size", "observation_space",
         "action_space", "state", "np_random")  # fmt: skip
INDICES = (None, 1, [0, 2], [2, 0, 2], range(1, 3))


@pytest.mark.parametrize("env_id", ["LagPendulumPixel-v0", "LagAcrobot-v0", "LagCartPolePixel-v0"])
def test_call_by_call_like_dummy_vec_env(env_id: str) -> None:
    """reset, step (with autoresets), get_attr, set_attr, env_method and env_is_wrapped, call by call."""
    ours, dummy = make_pair(env_id, max_episode_steps=4)
    assert_same(ours.reset(), dummy.reset())
    assert_same(ours.reset_infos, dummy.reset_infos)
    ours.action_space.seed(0)
    for _ in range(9):  # two autoresets
        step_both(ours, dummy, np.stack([ours.action_space.sample() for _ in range(N3)]))
        assert_same(ours.reset_infos, dummy.reset_infos)
    for name in ATTRS:
        for indices in INDICES:
            assert_same(ours.get_attr(name, indices), dummy.get_attr(name, indices))
    assert ours.has_attr("params") and not ours.has_attr("bogus") and not dummy.has_attr("bogus")
    with pytest.raises(AttributeError, match="bogus"):
        ours.get_attr("bogus")

    # per-env attributes: the indexed sub-envs change, the others do not
    dim = ours.get_attr("params")[0].state_dim
    ours.set_attr("state", np.full(dim, 0.5), indices=[0, 2])
    # DummyVecEnv's set_attr sets the attribute on the outermost gymnasium wrapper, where the
    # env never reads it (np_random excepted: wrappers forward it); set_wrapper_attr reaches the env.
    dummy.env_method("set_wrapper_attr", "state", np.full(dim, 0.5), indices=[0, 2])
    for venv in (ours, dummy):
        venv.set_attr("np_random", np.random.default_rng(99), indices=1)
    assert_same(ours.get_attr("state"), dummy.get_attr("state"))
    assert_same(ours.get_attr("np_random"), dummy.get_attr("np_random"))
    step_both(ours, dummy, np.stack([ours.action_space.sample() for _ in range(N3)]))

    # env_method: per sub-env, with its own arguments and results
    assert_same(ours.env_method("reset", seed=11, indices=[1]), dummy.env_method("reset", seed=11, indices=[1]))
    assert_same(ours.env_method("reset", indices=1), dummy.env_method("reset", indices=1))  # from np_random
    assert_same(ours.get_attr("state"), dummy.get_attr("state"))
    assert_same(ours.env_method("get_wrapper_attr", "size"), dummy.env_method("get_wrapper_attr", "size"))
    for cls in (Monitor, gym.wrappers.RecordEpisodeStatistics):
        for indices in INDICES:
            assert ours.env_is_wrapped(cls, indices) == dummy.env_is_wrapped(cls, indices)
    with pytest.raises(IndexError, match=r"indices \[3\] out of range for 3 environments"):
        ours.get_attr("state", [0, 3])


def test_shared_attributes_are_set_for_all_or_refused() -> None:
    ours, dummy = make_pair("LagPendulumPixel-v0")
    ours.reset()
    with pytest.raises(ValueError, match=r"'arm_width' is shared by all 3 sub-environments .* not for indices \[0\]"):
        ours.set_attr("arm_width", 0.5, indices=[0])
    assert ours.get_attr("arm_width") == [0.25] * N3  # nothing changed
    ours.set_attr("arm_width", 0.5, indices=[2, 0, 1])  # all of them, in any order
    ours.set_attr("render_size", 64)
    assert ours.get_attr("arm_width") == [0.5] * N3 and ours.get_attr("render_size") == [64] * N3
    with pytest.raises(ValueError, match=r"state must be finite with shape \(2,\)"):
        ours.set_attr("state", np.zeros(3), indices=0)
    with pytest.raises(TypeError, match="np_random must be a numpy.random.Generator"):
        ours.set_attr("np_random", 7, indices=0)
    with pytest.raises(AttributeError, match="'elapsed_steps' of a LagSubEnv is read-only"):
        ours.set_attr("elapsed_steps", 3, indices=0)
    with pytest.raises(AttributeError, match=r"'close' is not a per-environment method"):
        ours.env_method("close", indices=0)
    with pytest.raises(TypeError, match="steps with its batch"):
        ours.env_method("step", np.zeros(1, np.float32), indices=0)
    assert ours.get_attr("elapsed_steps") == [0] * N3
    ours.step(np.zeros((N3, 1), np.float32))
    assert ours.get_attr("elapsed_steps", [1]) == [1]


def test_env_method_render_per_sub_env() -> None:
    ours, dummy = make_pair("LagAcrobotPixel-v0", render_mode="rgb_array", render_size=48)
    ours.reset()
    dummy.reset()
    for indices in (None, [2], 0):
        assert_same(ours.env_method("render", indices=indices), dummy.env_method("render", indices=indices))
    assert_same(ours.get_images(), dummy.get_images())


def test_sync_vector_env_sub_envs_are_the_real_envs() -> None:
    sync = gym.make_vec("LagPendulum-v0", num_envs=2, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": "SameStep"})  # fmt: skip
    venv = SB3VecEnv(sync)
    venv.reset()
    assert venv.env_is_wrapped(gym.wrappers.TimeLimit) == [True, True]
    venv.set_attr("arm_width", 0.5, indices=1)  # real envs: per env
    assert venv.get_attr("arm_width") == [0.25, 0.5]


def wrapper_stacks(ours: VecEnv, dummy: VecEnv):
    yield VecMonitor(ours), VecMonitor(dummy)
    yield VecFrameStack(ours, n_stack=2), VecFrameStack(dummy, n_stack=2)
    yield VecNormalize(ours, gamma=0.9), VecNormalize(dummy, gamma=0.9)
    yield VecNormalize(VecFrameStack(VecMonitor(ours), 3)), VecNormalize(VecFrameStack(VecMonitor(dummy), 3))


@pytest.mark.parametrize("env_id", ["LagPendulumPixel-v0", "LagAcrobot-v0", "LagCartPole-v0"])
def test_sb3_wrappers_on_top_match_dummy_vec_env(env_id: str) -> None:
    """VecMonitor, VecFrameStack and VecNormalize see the same observations, rewards and
    infos (episode statistics included, but their wall-clock times) as over DummyVecEnv."""
    for ours, dummy in wrapper_stacks(*make_pair(env_id, max_episode_steps=5)):
        ours.seed(3)
        dummy.seed(3)
        assert_same(ours.reset(), dummy.reset())
        rng = np.random.default_rng(0)
        episodes = 0
        for _ in range(12):
            if env_id in ("LagAcrobot-v0", "LagCartPole-v0"):
                actions = rng.integers(0, ours.action_space.n, size=N3)
            else:
                actions = rng.uniform(-2, 2, size=(N3, 1)).astype(np.float32)
            (o1, r1, d1, i1), (o2, r2, d2, i2) = ours.step(actions), dummy.step(actions)
            for a, b in zip(i1, i2, strict=True):
                for info in (a, b):
                    if "episode" in info:
                        info["episode"].pop("t")  # seconds since the wrapper was made
                        episodes += 1
            assert_same((o1, r1, d1, i1), (o2, r2, d2, i2))
        if isinstance(ours, VecNormalize):
            np.testing.assert_array_equal(ours.obs_rms.mean, dummy.obs_rms.mean)
            assert_same(ours.get_original_obs(), dummy.get_original_obs())
        assert episodes == 0 or episodes == 2 * 2 * N3
