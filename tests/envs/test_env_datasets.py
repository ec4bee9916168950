"""lagnet_envs.datasets: shapes of the public API, reproducibility, agreement with the env
(pixel-exact), splits, and the .npz round trip with its failure modes."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from envs_testutil import SYSTEMS, default_pixel_id, torque_to_action

from lagnet_envs import datasets, physics, systems

N, T = 12, 6


@pytest.fixture(scope="module")
def random_sets() -> dict[str, datasets.Dataset]:
    return {s: datasets.generate(s, N, T, policy="random", seed=3) for s in SYSTEMS}


def test_shapes_and_dtypes(system: str, random_sets) -> None:
    d = random_sets[system]
    dim = systems.get(system).state_dim
    assert len(d) == N and d.horizon == T and d.system == system
    expected = {
        "obs": ((N, T, 3, 32, 32), np.uint8),
        "actions": ((N, T - 1, 1), np.float32),
        "rewards": ((N, T - 1), np.float32),
        "terminated": ((N, T - 1), np.bool_),
        "states": ((N, T, dim), np.float64),
        "frames": ((N, T + 2, 32, 32), np.uint8),
    }
    for name, (shape, dtype) in expected.items():
        arr = getattr(d, name)
        assert arr.shape == shape and arr.dtype == dtype, name
    # obs t holds frames t-2, t-1, t (a view, so obs t's newest frame is obs t+1's middle one)
    np.testing.assert_array_equal(d.obs[:, 1:, :2], d.obs[:, :-1, 1:])
    np.testing.assert_array_equal(d.obs[:, :, 2], d.frames[:, 2:])


def test_default_sizes() -> None:
    """The paper's sizes for its two systems; every system's from its declaration."""
    assert datasets.DEFAULT_SIZES["pendulum"] == (10_000, 10) and datasets.DEFAULT_SIZES["acrobot"] == (10_000, 2)
    for name in SYSTEMS:
        assert datasets.DEFAULT_SIZES[name] == systems.get(name).default_size
    d = datasets.generate("acrobot", num_trajectories=3, seed=0)  # the default horizon
    assert d.horizon == 2


def test_same_seed_same_data_other_seed_other_data(system: str, random_sets) -> None:
    a, b = random_sets[system], datasets.generate(system, N, T, policy="random", seed=3)
    for name in ("frames", "actions", "rewards", "terminated", "states"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.meta == b.meta
    c = datasets.generate(system, N, T, policy="random", seed=4)
    for name in ("frames", "actions", "states"):
        assert not np.array_equal(getattr(a, name), getattr(c, name)), name


@pytest.mark.parametrize("init", datasets.INITS)
def test_replay_in_env_is_pixel_exact(system: str, init: str) -> None:
    """Reset the env at states[:, 0], apply the stored actions: every obs, state and reward agrees.

    Observations pixel-exact, states bit-exact; rewards to float32 rounding (stored float32).
    """
    d = datasets.generate(system, 6, 8, policy="random", init=init, seed=1)
    env = gym.make(default_pixel_id(system), max_episode_steps=-1).unwrapped
    for i in range(len(d)):
        obs, info = env.reset(options={"state": d.states[i, 0]})
        np.testing.assert_array_equal(obs, d.obs[i, 0])
        for t in range(d.horizon - 1):
            obs, reward, terminated, _, info = env.step(torque_to_action(float(d.actions[i, t, 0]), env))
            np.testing.assert_array_equal(obs, d.obs[i, t + 1])
            np.testing.assert_array_equal(info["state"], d.states[i, t + 1])
            assert np.float32(reward) == d.rewards[i, t]
            assert terminated == d.terminated[i, t]


@pytest.mark.parametrize("init", datasets.INITS)
def test_cartpole_swingup_replay_is_pixel_exact(init: str) -> None:
    """The swing-up's Box actions are the force over 10 N: the stored forces replay exactly too."""
    d = datasets.generate("cartpole", 6, 8, policy="random", init=init, task="swingup", seed=1)
    assert d.meta["task"] == "swingup" and d.meta["continuous"] is True
    env = gym.make("LagCartPoleSwingupPixel-v0", max_episode_steps=-1).unwrapped
    for i in range(len(d)):
        obs, _ = env.reset(options={"state": d.states[i, 0]})
        np.testing.assert_array_equal(obs, d.obs[i, 0])
        for t in range(d.horizon - 1):
            action = torque_to_action(float(d.actions[i, t, 0]), env)
            assert np.float64(action[0]) * 10.0 == d.actions[i, t, 0]  # the action and the force both exact
            obs, reward, terminated, _, info = env.step(action)
            np.testing.assert_array_equal(obs, d.obs[i, t + 1])
            np.testing.assert_array_equal(info["state"], d.states[i, t + 1])
            assert np.float32(reward) == d.rewards[i, t] and not terminated


def test_cartpole_wide_starts_and_actions() -> None:
    """Wide starts: uniform in +-WIDE_CARTPOLE per state variable; random actions: +-10 N for balance,
    uniform forces in [-10, 10] N for the swing-up; balance's terminations and rewards recorded."""
    d = datasets.generate("cartpole", 3000, 3, policy="random", seed=0)
    assert d.meta["task"] == "balance" and d.meta["continuous"] is False
    s0 = d.states[:, 0]
    high = np.array(systems.get("cartpole").wide.high)
    assert np.all(np.abs(s0) <= high) and np.all(np.abs(s0).max(0) > 0.99 * high)
    assert set(np.unique(d.actions)) == {-10.0, 10.0}
    np.testing.assert_array_equal(d.rewards, 1.0)
    assert d.terminated.mean() > 0.9  # from anywhere on the circle, the pole is almost never within 12 degrees
    swing = datasets.generate("cartpole", 3000, 3, policy="random", task="swingup", seed=0)
    assert np.abs(swing.actions).max() <= 10.0 and len(np.unique(swing.actions)) > 100
    assert np.all((swing.rewards >= 0) & (swing.rewards <= 1)) and not swing.terminated.any()
    env_starts = datasets.generate("cartpole", 500, 2, init="env", task="swingup", seed=0).states[:, 0]
    assert np.abs(env_starts[:, 1] - np.pi).max() < 0.06  # hanging down, N(0, 0.01^2) noise


def test_continuous_acrobot_and_terminations() -> None:
    d = datasets.generate("acrobot", 40, 12, policy="random", continuous=True, seed=0, max_torque=10.0)
    assert d.meta["continuous"] is True
    assert np.all(np.abs(d.actions) <= 10.0) and len(np.unique(d.actions)) > 3  # not just -10, 0, 10
    assert d.terminated.any()  # a strong motor raises the tip
    np.testing.assert_array_equal(d.rewards, np.where(d.terminated, 0.0, -1.0))
    env = gym.make("LagAcrobotPixel-v0", continuous=True, max_torque=10.0).unwrapped
    env.reset(options={"state": d.states[0, 0]})
    for t in range(d.horizon - 1):
        obs, *_ = env.step(d.actions[0, t])
        np.testing.assert_array_equal(obs, d.obs[0, t + 1])


def test_zero_policy_is_free_motion(system: str) -> None:
    d = datasets.generate(system, 5, 4, policy="zero", seed=0)
    assert d.meta["policy"] == "zero"
    np.testing.assert_array_equal(d.actions, np.zeros_like(d.actions))
    params = physics.params_for(system)
    np.testing.assert_array_equal(d.states, physics.rollout(d.states[:, 0], np.zeros((5, 3)), params))


def test_wide_init_covers_the_circle() -> None:
    d = datasets.generate("pendulum", 2000, 2, seed=0)
    q0, qd0 = d.states[:, 0, 0], d.states[:, 0, 1]
    assert q0.min() < -3.0 and q0.max() > 3.0  # angles uniform on (-pi, pi)
    v = systems.get("pendulum").wide.high[1]
    assert np.abs(qd0).max() <= v and np.abs(qd0).max() > 0.9 * v
    env_init = datasets.generate("pendulum", 2000, 2, init="env", seed=0)
    assert np.abs(env_init.states[:, 0, 1]).max() <= 1.0  # Pendulum-v1's U(-1, 1)


def test_uniform_starts_init_draws_in_its_half_ranges_and_says_so() -> None:
    starts = systems.UniformStarts((2.7, 0.3, 1.0, 1.0))
    d = datasets.generate("cartpole", 400, 2, init=starts, seed=3)
    x0, th0 = d.states[:, 0, 0], d.states[:, 0, 1]
    assert np.abs(x0).max() <= 2.7 and np.abs(x0).max() > 2.5  # beyond the wide starts' 2 m
    assert np.abs(th0).max() <= 0.3
    assert d.meta["init"] == "uniform" and d.meta["starts"] == [2.7, 0.3, 1.0, 1.0]
    again = datasets.generate("cartpole", 400, 2, init=systems.UniformStarts((2.7, 0.3, 1.0, 1.0)), seed=3)
    np.testing.assert_array_equal(d.frames, again.frames)
    with pytest.raises(ValueError, match=r"needs 4 finite half-ranges >= 0 .*got \(1.0, 2.0\)"):
        datasets.generate("cartpole", 2, 2, init=systems.UniformStarts((1.0, 2.0)))
    with pytest.raises(ValueError, match="unknown init 'wider'"):
        datasets.generate("cartpole", 2, 2, init="wider")


def test_split_is_reproducible_80_20() -> None:
    d = datasets.generate("pendulum", 50, 3, seed=0)
    train, test = d.split()
    assert (len(train), len(test)) == (40, 10)
    train2, test2 = d.split(0.2)
    np.testing.assert_array_equal(train.states, train2.states)
    np.testing.assert_array_equal(test.obs, test2.obs)
    np.testing.assert_array_equal(np.concatenate([train.states, test.states]), d.states)
    assert train.meta == d.meta
    with pytest.raises(ValueError, match=r"test_fraction must be in \(0, 1\), got 1.5"):
        d.split(1.5)


def test_save_load_round_trip(tmp_path, system: str, random_sets) -> None:
    d = random_sets[system]
    path = d.save(tmp_path / "sub" / "data.npz")
    assert path == tmp_path / "sub" / "data.npz" and path.exists()
    assert [p.name for p in path.parent.iterdir()] == ["data.npz"]  # no temporary file left behind
    e = datasets.load(path)
    for name in ("frames", "actions", "rewards", "terminated", "states", "obs"):
        a, b = getattr(d, name), getattr(e, name)
        assert a.dtype == b.dtype, name
        np.testing.assert_array_equal(a, b)
    assert e.meta == d.meta and e.system == system
    assert d.save(tmp_path / "noext") == tmp_path / "noext.npz"  # the suffix is added


CORRUPTIONS = {
    "truncated": lambda good: good[: len(good) // 2],
    "tail-cut": lambda good: good[:-10],
    "empty": lambda good: b"",
    "text": lambda good: b"not a dataset at all\n",
    "flipped-bytes": lambda good: good[:300] + bytes(b ^ 0xFF for b in good[300:600]) + good[600:],
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_load_rejects_corrupt_files(tmp_path, kind: str) -> None:
    good = datasets.generate("pendulum", 3, 3, seed=0).save(tmp_path / "good.npz").read_bytes()
    path = tmp_path / "bad.npz"
    path.write_bytes(CORRUPTIONS[kind](good))
    with pytest.raises(ValueError, match=r"cannot read dataset .*bad\.npz"):
        datasets.load(path)


def test_load_missing_file(tmp_path) -> None:
    with pytest.raises(ValueError, match=r"cannot read dataset .*missing\.npz"):
        datasets.load(tmp_path / "missing.npz")


def test_load_rejects_non_datasets(tmp_path) -> None:
    d = datasets.generate("pendulum", 3, 3, seed=0)
    np.save(tmp_path / "array.npy", np.zeros(3))
    with pytest.raises(ValueError, match=r"not a lagnet dataset: expected an \.npz archive"):
        datasets.load(tmp_path / "array.npy")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match=r"not a lagnet dataset: missing arrays \['frames'"):
        datasets.load(tmp_path / "other.npz")
    arrays = {k: getattr(d, k) for k in ("frames", "actions", "rewards", "terminated", "states")}
    np.savez(tmp_path / "badmeta.npz", meta=np.array("{oops"), **arrays)
    with pytest.raises(ValueError, match="cannot read dataset"):
        datasets.load(tmp_path / "badmeta.npz")
    np.savez(tmp_path / "listmeta.npz", meta=np.array("[1, 2]"), **arrays)
    with pytest.raises(ValueError, match="meta is not a JSON object"):
        datasets.load(tmp_path / "listmeta.npz")
    np.savez(tmp_path / "pickled.npz", meta=np.array([{"a": 1}], dtype=object), **arrays)
    with pytest.raises(ValueError, match="cannot read dataset"):
        datasets.load(tmp_path / "pickled.npz")  # never unpickles
    np.savez(tmp_path / "shapes.npz", meta=np.array("{}"), **{**arrays, "rewards": np.zeros((3, 7), np.float32)})
    with pytest.raises(ValueError, match=r"dataset array 'rewards' has shape \(3, 7\), expected \(3, 2\)"):
        datasets.load(tmp_path / "shapes.npz")


def test_generate_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match=r"unknown policy 'greedy'; expected one of \('zero', 'random', 'centred'"):
        datasets.generate("pendulum", 2, 2, policy="greedy")
    with pytest.raises(ValueError, match=r"policy 'centred' is not one of the pendulum's: expected one of \['zero', "):
        datasets.generate("pendulum", 2, 2, policy="centred")
    with pytest.raises(ValueError, match="unknown init 'tight'"):
        datasets.generate("pendulum", 2, 2, init="tight")
    with pytest.raises(ValueError, match="unknown system 'segway'"):
        datasets.generate("segway", 2, 2)
    with pytest.raises(ValueError, match=r"unknown cartpole task 'juggle'; expected one of \['balance', 'swingup'\]"):
        datasets.generate("cartpole", 2, 2, task="juggle")
    with pytest.raises(ValueError, match=r"unknown pendulum task 'balance'; expected one of \['swingup'\]"):
        datasets.generate("pendulum", 2, 2, task="balance")
    with pytest.raises(ValueError, match="need num_trajectories >= 1 and horizon >= 2, got 2, 1"):
        datasets.generate("pendulum", 2, 1)
    with pytest.raises(TypeError, match=r"\['bogus'\]"):
        datasets.generate("pendulum", 2, 2, bogus=1.0)


def _save_edited(tmp_path, name: str, **edits) -> object:
    """A valid pendulum dataset saved with some arrays (or ``meta``, a dict) replaced."""
    d = datasets.generate("pendulum", 3, 3, seed=0)
    arrays = {k: getattr(d, k) for k in ("frames", "actions", "rewards", "terminated", "states")}
    meta = edits.pop("meta", d.meta)
    arrays.update(edits)
    path = tmp_path / f"{name}.npz"
    np.savez(path, meta=np.array(json.dumps(meta)), **arrays)
    return path


def _nan_at(a: np.ndarray, index: tuple) -> np.ndarray:
    a = a.copy()
    a[index] = np.nan
    return a


@pytest.mark.parametrize(
    ("name", "edit", "match"),
    [
        ("float-frames", lambda d: {"frames": d.frames / np.float32(255)}, r"'frames' must be uint8, got float32"),
        ("int-actions", lambda d: {"actions": d.actions.astype(np.int64)}, r"'actions' must be float32, got int64"),
        ("nan-actions", lambda d: {"actions": _nan_at(d.actions, (1, 0, 0))}, r"'actions' must be finite"),
        ("inf-rewards", lambda d: {"rewards": d.rewards + np.float32(np.inf)}, r"'rewards' must be finite"),
        ("nan-states", lambda d: {"states": _nan_at(d.states, (0, 1, 1))}, r"'states' must be finite"),
        ("int-terminated", lambda d: {"terminated": d.terminated.astype(np.int8)}, r"'terminated' must be bool"),
        ("flat-states", lambda d: {"states": d.states[..., 0]}, r"'states' must have shape \(N, T, 2\).*got \(3, 3\)"),
        ("acrobot-states", lambda d: {"states": np.zeros((3, 3, 4))}, r"'states' must have shape \(N, T, 2\) for"),
        ("flat-frames", lambda d: {"frames": d.frames[:, :, 0]}, r"'frames' must have shape \(N, T \+ 2, H, W\)"),
        ("no-system", lambda d: {"meta": {k: v for k, v in d.meta.items() if k != "system"}}, r"meta has no 'system'"),
        ("bad-system", lambda d: {"meta": {**d.meta, "system": "segway"}}, r"meta\['system'\] must be one of"),
    ],
)
def test_load_rejects_inconsistent_fields(tmp_path, name: str, edit, match: str) -> None:
    d = datasets.generate("pendulum", 3, 3, seed=0)
    path = _save_edited(tmp_path, name, **edit(d))
    with pytest.raises(ValueError, match=match):
        datasets.load(path)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"size": 4}, ValueError, r"size must be an int >= 8 \(pixels\), got 4"),
        ({"size": 32.0}, TypeError, r"size must be an int >= 8"),
        ({"arm_width": 0.0}, ValueError, r"arm_width must be a real number in \(0, 1\]"),
        ({"arm_width": 1.5}, ValueError, r"arm_width must be a real number in \(0, 1\]"),
        ({"arm_width": float("nan")}, ValueError, r"arm_width must be a real number in \(0, 1\]"),
        ({"arm_width": "0.3"}, TypeError, r"arm_width must be a real number"),
        ({"continuous": "yes"}, TypeError, r"continuous must be a bool"),
        ({"g": "10"}, TypeError, r"\.g must be a real number"),
        ({"num_trajectories": 2.5}, TypeError, r"num_trajectories must be an int >= 1, got 2\.5"),
        ({"horizon": True}, TypeError, r"horizon must be an int >= 2, got True"),
        ({"seed": -1}, ValueError, r"seed must be an int >= 0, got -1"),
        ({"chunk": 0}, ValueError, r"chunk must be an int >= 1, got 0"),
    ],
)
def test_generate_rejects_what_the_envs_reject(kwargs: dict, error: type, match: str) -> None:
    """generate() validates its drawing arguments with the envs' own check (one function)."""
    args = {"num_trajectories": 2, "horizon": 2, **kwargs}
    with pytest.raises(error, match=match):
        datasets.generate("pendulum", **args)
    env_kwargs = {k: v for k, v in kwargs.items() if k in ("size", "arm_width", "continuous", "g")}
    if env_kwargs:
        env_id = "LagAcrobotPixel-v0" if "continuous" in env_kwargs else "LagPendulumPixel-v0"
        with pytest.raises(error, match=match):
            gym.make(env_id, **env_kwargs)


@pytest.mark.parametrize("task", ["balance", "swingup"])
def test_cartpole_collection_policy_keeps_the_cart_in_view(task: str) -> None:
    """The cartpole's collection policy (random forces plus a weak pull to the rail's centre) keeps
    the cart in view over 100-step trajectories from wide starts, where random forces drive it out.

    Observed over 1,000 trajectories (docs/cartpole.md): the cart whole in view (|x| <= 2.5 m) in
    99.8 % (balance) / 100 % (swing-up) of frames, against 92.6 % / 96.8 % with random forces.
    """
    assert systems.get("cartpole").collection_policy == "centred"
    out = {}
    for policy in ("random", "centred"):
        d = datasets.generate("cartpole", 300, 100, policy=policy, task=task, seed=0, size=8)
        out[policy] = (np.abs(d.states[..., 0]) <= 2.5).mean()  # frames with the whole cart in view
    assert out["centred"] > 0.995 and out["random"] < 0.98, out


def test_cartpole_collection_policy_replays_exactly() -> None:
    """Its forces are closed loop (they depend on the state reached), stored as float32, and replay exactly."""
    for task, env_id in (("swingup", "LagCartPoleSwingupPixel-v0"), ("balance", "LagCartPolePixel-v0")):
        d = datasets.generate("cartpole", 3, 12, policy="centred", task=task, seed=2)
        assert d.meta["policy"] == "centred"
        env = gym.make(env_id, max_episode_steps=-1).unwrapped
        for i in range(len(d)):
            obs, _ = env.reset(options={"state": d.states[i, 0]})
            for t in range(d.horizon - 1):
                obs, reward, terminated, _, info = env.step(torque_to_action(float(d.actions[i, t, 0]), env))
                np.testing.assert_array_equal(info["state"], d.states[i, t + 1])
                np.testing.assert_array_equal(obs, d.obs[i, t + 1])
