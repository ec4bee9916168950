"""The single environments: gymnasium and SB3 checkers, registration, determinism, pickling,
time limits, observations, rendering and input validation, parametrised over every id."""

from __future__ import annotations

import dataclasses
import os
import pickle
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from envs_testutil import PIXEL_IDS, rest_state, sample_state, system_of, task_of, zero_action, zero_input_kwargs
from gymnasium import spaces
from gymnasium.envs.classic_control.acrobot import AcrobotEnv
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import lagnet_envs
from lagnet_envs import physics, render, systems, tasks
from lagnet_envs.envs import history_states

REPO = Path(__file__).resolve().parents[2]

# Both checkers advise normalised actions / finite bounds / >= 36 px images for SB3's default
# CnnPolicy; the spaces are gymnasium's on purpose, so only those advisories are silenced.
CHECKER_WARNINGS = [
    "ignore:.*symmetric and normalized.*:UserWarning",
    "ignore:.*Box observation space (minimum|maximum) value is.*infinity.*:UserWarning",
    "ignore:.*minimal resolution for an image is 36x36.*:UserWarning",
]


def rollout(env: gym.Env, seed: int, steps: int) -> list:
    """``(obs, reward, terminated, truncated, info["state"])`` of a seeded run with seeded random actions."""
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [(obs, info["state"])]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        out.append((obs, r, term, trunc, info["state"]))
        if term or trunc:
            obs, info = env.reset()
            out.append((obs, info["state"]))
    return out


def assert_same(a: list, b: list) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert len(x) == len(y)
        for u, v in zip(x, y, strict=True):
            np.testing.assert_array_equal(u, v)  # exactly, not approximately


# --------------------------------------------------------------------------- checkers


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
def test_gymnasium_check_env(env_id: str) -> None:
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
def test_sb3_check_env(env_id: str) -> None:
    env = gym.make(env_id)
    sb3_check_env(env, warn=True)
    env.close()


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
def test_gymnasium_check_env_rgb_array(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array", render_size=64)
    check_env(env.unwrapped, skip_render_check=False)


def test_make_without_import() -> None:
    """``gym.make("lagnet_envs:...")`` imports the package itself (a fresh interpreter)."""
    code = (
        "import gymnasium as gym, sys\n"
        "assert 'lagnet_envs' not in sys.modules\n"
        "env = gym.make('lagnet_envs:LagPendulumPixel-v0')\n"
        "obs, info = env.reset(seed=0)\n"
        "assert obs.shape == (3, 32, 32) and obs.dtype.name == 'uint8', obs.shape\n"
        "print('ok')\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"


def test_registration(env_id: str) -> None:
    spec = gym.spec(env_id)
    assert spec.max_episode_steps == task_of(env_id).episode_steps
    assert isinstance(spec.entry_point, str) and spec.entry_point.startswith("lagnet_envs.envs:")
    assert isinstance(spec.vector_entry_point, str) and spec.vector_entry_point.startswith("lagnet_envs.vector:")
    assert set(lagnet_envs.ENV_IDS) <= set(gym.registry)


# --------------------------------------------------------------------------- determinism, pickling


def test_seeded_rollouts_identical(env_id: str) -> None:
    steps = 60
    assert_same(rollout(gym.make(env_id), 123, steps), rollout(gym.make(env_id), 123, steps))
    first_state = [rollout(gym.make(env_id), seed, 0)[0][1] for seed in (123, 124)]
    assert not np.array_equal(*first_state)  # and another seed, another start


def test_pickle_continues_identically(env_id: str) -> None:
    env = gym.make(env_id)
    env.reset(seed=5)
    env.action_space.seed(5)
    for _ in range(7):
        env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    actions = [env.action_space.sample() for _ in range(20)]
    for a in actions:
        (*out1, info1), (*out2, info2) = env.step(a), clone.step(np.copy(a))
        for u, v in zip([*out1, info1["state"]], [*out2, info2["state"]], strict=True):
            np.testing.assert_array_equal(u, v)
    # the RNG is carried over too: the next unseeded reset draws the same start
    np.testing.assert_array_equal(env.reset()[1]["state"], clone.reset()[1]["state"])


def test_pickle_human_mode() -> None:
    env = gym.make("LagPendulumPixel-v0", render_mode="human")
    env.reset(seed=0)  # opens the (dummy-driver) window
    clone = pickle.loads(pickle.dumps(env))
    assert clone.unwrapped._window is None
    env.close()
    clone.close()


# --------------------------------------------------------------------------- episodes


def test_time_limit_truncates(env_id: str) -> None:
    """The registered TimeLimit truncates at the task's episode length; the env's own step never truncates."""
    env = gym.make(env_id, **zero_input_kwargs(env_id))
    rest = rest_state(env.unwrapped.params)
    env.reset(seed=0, options=None if rest is None else {"state": rest})
    zero = zero_action(env)
    limit = task_of(env_id).episode_steps
    for t in range(1, limit + 1):
        _, _, term, trunc, _ = env.step(zero)
        assert not term  # at rest in an equilibrium, without input, nothing ever ends the episode
        assert trunc == (t == limit)
    assert gym.make(env_id, max_episode_steps=3).spec.max_episode_steps == 3


def test_info_state_and_observations(env_id: str) -> None:
    env = gym.make(env_id)
    params = env.unwrapped.params
    obs, info = env.reset(seed=1)
    for _ in range(5):
        assert info["state"].shape == (params.state_dim,) and info["state"].dtype == np.float64
        assert obs in env.observation_space
        if env_id in PIXEL_IDS:
            assert obs.shape == (3, 32, 32) and obs.dtype == np.uint8
            # the newest frame is the current state
            np.testing.assert_array_equal(obs[-1], render.draw(info["state"], params, size=32, arm_width=0.25))
        else:
            np.testing.assert_array_equal(obs, env.unwrapped.task.observe(info["state"]))
        obs, _, _, _, info = env.step(env.action_space.sample())
    info["state"][0] += 1.0  # a copy: mutating it does not touch the env
    assert not np.array_equal(info["state"], env.unwrapped.state)


@pytest.mark.parametrize("env_id", PIXEL_IDS)
def test_frame_stack_holds_the_last_three_states(env_id: str) -> None:
    env = gym.make(env_id)
    params = env.unwrapped.params
    _, info = env.reset(seed=3)
    env.action_space.seed(3)
    states = list(history_states(info["state"], params))  # t-2, t-1, t at reset
    for _ in range(6):
        obs, _, _, _, info = env.step(env.action_space.sample())
        states.append(info["state"])
        expected = render.draw(np.stack(states[-3:]), params, size=32, arm_width=0.25)
        np.testing.assert_array_equal(obs, expected)


def test_reset_from_state_is_physically_consistent(env_id: str) -> None:
    """``reset(options={"state": s})``: the two older frames are the free motion leading to ``s``."""
    env = gym.make(env_id)
    params = env.unwrapped.params
    s = 0.5 * sample_state(system_of(env_id))  # a state of the wide starts, well inside their range
    obs, info = env.reset(seed=0, options={"state": s})
    np.testing.assert_array_equal(info["state"], s)
    hist = history_states(s, params)  # (3, state_dim), oldest first, hist[-1] = s
    np.testing.assert_array_equal(hist[-1], s)
    # forwards with zero torque, the history reaches s again (RK4 round trip, O(dt^5)), to within
    # a few times the backward step's own error (estimated from a step of two substeps)
    fine = dataclasses.replace(params, substeps=2)
    for a, b in ((hist[0], hist[1]), (hist[1], s)):
        local = np.abs(physics.rk4_step(b, 0.0, params, dt=-params.dt) - physics.rk4_step(b, 0.0, fine, dt=-params.dt))
        np.testing.assert_allclose(physics.rk4_step(a, 0.0, params), b, atol=4.0 * local.max() + 1e-12)
    if env_id in PIXEL_IDS:
        np.testing.assert_array_equal(obs, render.draw(hist, params, size=32, arm_width=0.25))
    else:
        np.testing.assert_array_equal(obs, env.unwrapped.task.observe(s))


def test_pendulum_reward_is_pendulum_v1() -> None:
    """Same state and torque -> the same reward as gymnasium's Pendulum-v1.

    Pendulum-v1 squares the float32 torque in float32, hence rel = 1e-6, not 1e-12.
    """
    ours, theirs = gym.make("LagPendulum-v0").unwrapped, PendulumEnv()
    ours.reset(seed=0)
    theirs.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        s = np.array([rng.uniform(-7, 7), rng.uniform(-7, 7)])
        u = np.array([rng.uniform(-3, 3)], np.float32)  # beyond the bounds too: both clip
        ours.reset(options={"state": s})
        theirs.state = s.copy()
        assert ours.step(u)[1] == pytest.approx(theirs.step(u)[1], rel=1e-6)


def test_acrobot_observation_termination_reward_are_acrobot_v1() -> None:
    ours, theirs = gym.make("LagAcrobot-v0").unwrapped, AcrobotEnv()
    theirs.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(200):
        s = np.concatenate([rng.uniform(-np.pi, np.pi, 2), rng.uniform(-1, 1, 2)])
        obs, _ = ours.reset(options={"state": s})
        theirs.state = s.copy()
        np.testing.assert_allclose(obs, theirs._get_ob(), rtol=1e-6)
        assert bool(ours.task.terminated(s)) == theirs._terminal()
        _, r, term, _, info = ours.step(1)
        theirs.state = info["state"]
        assert term == theirs._terminal() and r == (0.0 if term else -1.0)


# --------------------------------------------------------------------------- spaces, rendering


def test_spaces() -> None:
    assert gym.make("LagPendulum-v0").action_space == spaces.Box(-2.0, 2.0, (1,), np.float32)
    assert gym.make("LagAcrobot-v0").action_space == spaces.Discrete(3)
    for env_id in ("LagAcrobot-v0", "LagAcrobotPixel-v0"):
        env = gym.make(env_id, continuous=True)
        assert env.action_space == spaces.Box(-1.0, 1.0, (1,), np.float32)
        env.reset(seed=0)
        env.step(np.array([0.5], np.float32))
    for env_id in PIXEL_IDS:
        assert gym.make(env_id).observation_space == spaces.Box(0, 255, (3, 32, 32), np.uint8)
    assert gym.make("LagPendulumPixel-v0", size=16).observation_space.shape == (3, 16, 16)
    assert gym.make("LagCartPolePixel-v0", size=64).observation_space.shape == (3, 64, 64)
    high = np.array([np.inf, 1, 1, np.inf, np.inf], np.float32)
    box = spaces.Box(-1.0, 1.0, (1,), np.float32)  # the force over max_force, as dm_control's control
    for env_id, action_space in (("LagCartPole-v0", spaces.Discrete(2)), ("LagCartPoleSwingup-v0", box)):
        env = gym.make(env_id)
        assert env.action_space == action_space
        assert env.observation_space == spaces.Box(-high, high, dtype=np.float32)
    assert gym.make("LagCartPole-v0", continuous=True).action_space == box
    assert gym.make("LagCartPoleSwingupPixel-v0", continuous=False).action_space == spaces.Discrete(2)


def test_render_rgb_array(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array")
    _, info = env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    gray = render.draw(info["state"], env.unwrapped.params, size=256, arm_width=0.25)
    np.testing.assert_array_equal(frame, render.to_rgb(gray))
    small = gym.make(env_id, render_mode="rgb_array", render_size=64)
    small.reset(seed=0)
    assert small.render().shape == (64, 64, 3)


def test_render_without_mode_warns() -> None:
    env = gym.make("LagPendulum-v0")
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.unwrapped.render() is None


@pytest.mark.parametrize("env_id", ["LagPendulumPixel-v0", "LagAcrobot-v0"])
def test_render_human_dummy_driver(env_id: str) -> None:
    assert os.environ["SDL_VIDEODRIVER"] == "dummy"  # tests/conftest.py
    env = gym.make(env_id, render_mode="human", render_size=64)
    env.reset(seed=0)
    for _ in range(2):
        env.step(env.action_space.sample())
    assert env.unwrapped._window is not None
    env.close()
    assert env.unwrapped._window is None


# --------------------------------------------------------------------------- bad input


def test_bad_actions() -> None:
    pend = gym.make("LagPendulumPixel-v0")
    pend.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(1,\), got shape \(2,\)"):
        pend.step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match="action must be finite"):
        pend.step(np.array([np.nan], np.float32))
    with pytest.raises(ValueError, match="action must be finite"):
        pend.step(np.array([np.inf], np.float32))
    with pytest.raises(ValueError, match="action must be numeric"):
        pend.step(np.array(["a"]))
    acro = gym.make("LagAcrobot-v0")
    acro.reset(seed=0)
    for bad in (3, -1):
        with pytest.raises(ValueError, match=r"out of the action space Discrete\(3\)"):
            acro.step(bad)
    with pytest.raises(ValueError, match="action must be an integer"):
        acro.step(1.5)
    with pytest.raises(ValueError, match="action must be an integer"):
        acro.step(np.array([1]))


@pytest.mark.parametrize("env_id", ["LagCartPolePixel-v0", "LagCartPole-v0"])
def test_bad_cartpole_balance_actions(env_id: str) -> None:
    env = gym.make(env_id).unwrapped  # the bare env: gymnasium's checker wrapper asserts first otherwise
    _, info = env.reset(seed=0)
    for bad in (2, -1, np.int64(5)):
        with pytest.raises(ValueError, match=r"action out of the action space Discrete\(2\)"):
            env.step(bad)
    for bad in (0.5, np.array([1]), "1", np.array([np.nan])):
        with pytest.raises(ValueError, match=r"action must be an integer of shape \(\) in Discrete\(2\)"):
            env.step(bad)
    np.testing.assert_array_equal(env.state, info["state"])  # nothing moved
    for good in (0, 1, np.int64(1), np.uint8(0)):
        env.step(good)


@pytest.mark.parametrize("env_id", ["LagCartPoleSwingupPixel-v0", "LagCartPoleSwingup-v0"])
def test_bad_cartpole_swingup_actions(env_id: str) -> None:
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(1,\), got shape \(2,\)"):
        env.step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match=r"action must have shape \(1,\), got shape \(1, 1\)"):
        env.step(np.zeros((1, 1), np.float32))
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match="action must be finite"):
            env.step(np.array([bad], np.float32))
    with pytest.raises(ValueError, match="action must be numeric"):
        env.step(np.array(["a"]))
    # out of the box: clipped to +-1, i.e. +-max_force (as Pendulum-v1 clips its torque)
    assert env.task.torque(np.array([3.0], np.float32)) == 10.0
    assert env.task.torque(np.array([-0.25], np.float32)) == -2.5


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"bogus": 1}, TypeError, r"unknown .* parameter\(s\) \['bogus'\]"),
        ({"g": -1.0}, ValueError, r"\.g must be a finite positive number in \[.*\], got -1\.0"),
        ({"dt": 0.0}, ValueError, r"\.dt must be a finite positive number in \[.*\], got 0\.0"),
        ({"size": 3}, ValueError, r"size must be an int >= 8 \(pixels\), got 3"),
        ({"render_size": 4.5}, TypeError, r"render_size must be an int >= 8"),
        ({"arm_width": 0.0}, ValueError, r"arm_width must be a real number in \(0, 1\]"),
        ({"substeps": 0}, ValueError, r"substeps must be an int in \[1, 1000\], got 0"),
        ({"substeps": 10**9}, ValueError, r"substeps must be an int in \[1, 1000\], got 1000000000 .*smaller dt"),
        ({"size": 100_000}, ValueError, r"size must be an int in \[8, 4096\] \(pixels\), got 100000"),
        ({"render_size": 10**6}, ValueError, r"render_size must be an int in \[8, 4096\] \(pixels\)"),
    ],
)
def test_bad_kwargs(env_id: str, kwargs: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        gym.make(env_id, **kwargs)


@pytest.mark.filterwarnings("ignore:.*render_mode.*not in the possible render_modes.*:UserWarning")
def test_bad_render_mode_and_continuous() -> None:
    with pytest.raises(ValueError, match="render_mode must be None, 'rgb_array' or 'human', got 'ansi'"):
        gym.make("LagPendulum-v0", render_mode="ansi")
    with pytest.raises(ValueError, match="continuous actions only; drop continuous=False"):
        gym.make("LagPendulum-v0", continuous=False)


def test_bad_reset_state(env_id: str) -> None:
    env = gym.make(env_id)
    dim = env.unwrapped.params.state_dim
    with pytest.raises(ValueError, match=rf"options\['state'\] must be finite with shape \({dim},\)"):
        env.reset(options={"state": np.zeros(dim + 1)})
    with pytest.raises(ValueError, match=r"options\['state'\] must be finite"):
        env.reset(options={"state": np.full(dim, np.nan)})


def test_reset_state_is_copied(env_id: str) -> None:
    """``options={"state": s}`` copies ``s``: changing ``s`` afterwards does not move the env."""
    env = gym.make(env_id)
    dim = env.unwrapped.params.state_dim
    s = np.full(dim, 0.25)
    env.reset(seed=0, options={"state": s})
    s[:] = 3.0
    np.testing.assert_array_equal(env.unwrapped.state, np.full(dim, 0.25))
    env.step(env.action_space.sample())
    np.testing.assert_array_equal(s, np.full(dim, 3.0))  # and the env does not write into it


def test_raw_step_before_reset_raises(env_id: str) -> None:
    """The bare env (no OrderEnforcing wrapper) refuses to step from a state nobody set."""
    env = gym.make(env_id).unwrapped
    action = env.action_space.sample()
    with pytest.raises(gym.error.ResetNeeded, match=r"call reset\(\) before step\(\)"):
        env.step(action)
    env.reset(seed=0)
    env.step(action)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"g": "10"}, TypeError, r"\.g must be a real number, got '10'"),
        ({"g": True}, TypeError, r"\.g must be a real number, got True"),
        ({"g": None}, TypeError, r"\.g must be a real number, got None"),
        ({"dt": [0.1]}, TypeError, r"\.dt must be a real number"),
        ({"g": 1e308}, ValueError, r"\.g must be a finite positive number in \[1e-06, 1e\+06\], got 1e\+308"),
        ({"dt": 1e-300}, ValueError, r"\.dt must be a finite positive number in \[1e-06, 1e\+06\]"),
        ({"substeps": True}, TypeError, r"\.substeps must be an int in \[1, 1000\], got True"),
        ({"substeps": "2"}, TypeError, r"\.substeps must be an int in \[1, 1000\], got '2'"),
        ({"size": "32"}, TypeError, r"size must be an int >= 8 \(pixels\), got '32'"),
        ({"arm_width": "0.3"}, TypeError, r"arm_width must be a real number in \(0, 1\]"),
        ({"render_size": True}, TypeError, r"render_size must be an int >= 8"),
    ],
)
def test_wrong_typed_or_out_of_range_kwargs(env_id: str, kwargs: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        gym.make(env_id, **kwargs)


def test_numpy_scalar_params_are_plain_floats() -> None:
    params = gym.make("LagPendulum-v0", g=np.float32(9.5), substeps=np.int64(2)).unwrapped.params
    assert type(params.g) is float and params.g == 9.5
    assert type(params.substeps) is int and params.substeps == 2


@pytest.mark.parametrize("env_id", ["LagAcrobot-v0", "LagAcrobotPixel-v0", "LagCartPole-v0", "LagCartPoleSwingup-v0"])
@pytest.mark.parametrize("continuous", ["no", 1, 0.0])
def test_continuous_must_be_a_bool(env_id: str, continuous: object) -> None:
    with pytest.raises(TypeError, match=rf"continuous must be a bool, got {continuous!r}"):
        gym.make(env_id, continuous=continuous)


def test_huge_reset_state_is_refused(env_id: str) -> None:
    env = gym.make(env_id)
    dim = env.unwrapped.params.state_dim
    for value in (1e300, -2e6):
        with pytest.raises(ValueError, match=r"options\['state'\] must be finite with shape \(\d,\) and within \+-"):
            env.reset(options={"state": np.full(dim, value)})


def test_diverging_step_raises_instead_of_nan() -> None:
    """A step whose state would leave float32's range (the observation's) raises; the env keeps its last state.

    The acrobot's centrifugal terms are quadratic in the velocities, so a fast start blows up
    within a few RK4 steps. (The pendulum's acceleration is bounded: it cannot diverge within
    the parameter range, so its check is tested on ``check_step`` below.)
    """
    env = gym.make("LagAcrobot-v0")
    env.reset(seed=0, options={"state": np.array([0.0, 1.0, 1e5, -1e5])})
    with pytest.raises(ValueError, match=r"integration diverged in the step from state .* smaller dt or more substeps"):
        for _ in range(50):
            obs, reward, *_ = env.step(1)
            assert np.isfinite(reward) and np.all(np.isfinite(env.unwrapped.state)) and np.all(np.isfinite(obs))
    assert np.all(np.abs(env.unwrapped.state) < np.finfo(np.float32).max)


def test_diverging_history_raises_at_reset() -> None:
    """A pixel env draws the free motion before the start state: if that diverges, reset says so."""
    env = gym.make("LagAcrobotPixel-v0")
    with pytest.raises(ValueError, match=r"the free motion that leads to the start state diverges"):
        env.reset(seed=0, options={"state": np.array([0.0, 1.0, 1e5, -1e5])})
    env.reset(seed=0, options={"state": np.array([0.0, 1.0, 1.0, -1.0])})


def test_check_step() -> None:
    prev = np.zeros(2)
    tasks.check_step(prev, np.array([1.0, 2.0]), -1.0)
    for state, reward in (([np.nan, 0.0], -1.0), ([0.0, np.inf], -1.0), ([0.0, 1e39], -1.0), ([0.0, 0.0], -np.inf)):
        with pytest.raises(ValueError, match=r"the integration diverged in the step from state \[0\.0, 0\.0\]"):
            tasks.check_step(prev, np.array(state), reward)
    batch = np.zeros((3, 2))
    tasks.check_step(batch, batch + 1.0, np.zeros(3))
    with pytest.raises(ValueError, match=r"diverged in the step of sub-environments \[1\] from state \[\[0\.0, 0\.0"):
        tasks.check_step(batch, np.array([[0.0, 0.0], [np.nan, 0.0], [0.0, 0.0]]), np.zeros(3))
    with pytest.raises(ValueError, match=r"sub-environments \[0, 2\]"):
        tasks.check_step(batch, batch, np.array([np.nan, 0.0, -np.inf]))


def test_one_home_for_episode_lengths_and_frames(env_id: str) -> None:
    """register(), the tasks and the vector env read the task's episode length (declared once), and FRAMES."""
    assert lagnet_envs.FRAMES == 3
    system, steps = system_of(env_id), task_of(env_id).episode_steps
    assert lagnet_envs.EPISODE_STEPS[system] == systems.get(system).tasks[0].episode_steps
    assert gym.spec(env_id).max_episode_steps == steps
    env = gym.make(env_id).unwrapped
    assert env.task.max_episode_steps == steps
    spec = systems.env_spec(env_id)
    assert lagnet_envs.LagVectorEnv(system, task=spec.task).max_episode_steps == steps
    if env_id in PIXEL_IDS:
        assert env.observation_space.shape[0] == lagnet_envs.FRAMES


def test_public_homes_of_shared_helpers() -> None:
    """What other modules use has a public name (the old private ones stay as aliases where world_model used them)."""
    assert isinstance(physics.SCALAR_EXACT, bool)
    assert lagnet_envs.envs.LagEnv._show is lagnet_envs.envs.LagEnv.show
    assert set(lagnet_envs.__all__) >= {"EPISODE_STEPS", "FRAMES", "LagVectorEnv", "datasets", "physics"}
