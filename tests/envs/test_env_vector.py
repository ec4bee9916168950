"""The native vector env reproduces N single envs with seeds seed + i, step for step, exactly,
including across autoresets (NEXT_STEP and SAME_STEP semantics)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from envs_testutil import mixed_ending_kwargs, task_of
from gymnasium.vector import AutoresetMode, VectorEnv

from lagnet_envs import LagVectorEnv

N = 3
# A short time limit and a motor strong enough that a short run sees both truncations and
# terminations, hence autoresets of either kind.
EPISODE = 25
STEPS = 90


def run_kwargs(env_id: str) -> dict:
    return {"max_episode_steps": EPISODE, **mixed_ending_kwargs(env_id, EPISODE)}


def make_both(env_id: str, **vec_kwargs):
    kwargs = run_kwargs(env_id)
    venv = gym.make_vec(env_id, num_envs=N, vectorization_mode="vector_entry_point", **kwargs, **vec_kwargs)
    envs = [gym.make(env_id, **kwargs) for _ in range(N)]
    return venv, envs


def test_make_vec_is_native(env_id: str) -> None:
    venv = gym.make_vec(env_id, num_envs=4, vectorization_mode="vector_entry_point")
    assert isinstance(venv, LagVectorEnv) and isinstance(venv, VectorEnv)
    assert venv.num_envs == 4
    assert venv.max_episode_steps == gym.spec(env_id).max_episode_steps  # the registered limit
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    single = gym.make(env_id)
    assert venv.single_observation_space == single.observation_space
    assert venv.single_action_space == single.action_space
    obs, info = venv.reset(seed=0)
    assert obs.shape == (4, *single.observation_space.shape) and obs.dtype == single.observation_space.dtype
    assert obs in venv.observation_space
    assert info["state"].shape == (4, single.unwrapped.params.state_dim)


def test_next_step_matches_single_envs(env_id: str) -> None:
    """NEXT_STEP: the step after an episode's end resets that sub-env (reward 0, not done) and ignores its action."""
    venv, envs = make_both(env_id)
    seed = 11
    obs, info = venv.reset(seed=seed)
    for i, env in enumerate(envs):
        o, inf = env.reset(seed=seed + i)
        np.testing.assert_array_equal(obs[i], o)
        np.testing.assert_array_equal(info["state"][i], inf["state"])
    venv.action_space.seed(seed)
    ended = np.zeros(N, dtype=bool)
    counts = {"terminated": 0, "truncated": 0, "autoreset": 0}
    for _ in range(STEPS):
        actions = venv.action_space.sample()
        obs, rew, term, trunc, info = venv.step(actions)
        for i, env in enumerate(envs):
            if ended[i]:
                o, inf = env.reset()
                r, te, tr = 0.0, False, False
                counts["autoreset"] += 1
            else:
                o, r, te, tr, inf = env.step(actions[i])
            np.testing.assert_array_equal(obs[i], o)
            np.testing.assert_array_equal(info["state"][i], inf["state"])
            assert rew[i] == r  # exactly
            assert (term[i], trunc[i]) == (te, tr)
            ended[i] = te or tr
            counts["terminated"] += te
            counts["truncated"] += tr
    assert counts["truncated"] > 0 and counts["autoreset"] > 0
    if task_of(env_id).terminates:
        assert counts["terminated"] > 0, counts


def test_same_step_matches_single_envs(env_id: str) -> None:
    """SAME_STEP: a finished sub-env is reset at once; its last observation is in info["final_obs"]."""
    venv, envs = make_both(env_id, autoreset_mode="SameStep")
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    seed = 4
    venv.reset(seed=seed)
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    venv.action_space.seed(seed)
    finals = 0
    for _ in range(STEPS):
        actions = venv.action_space.sample()
        obs, rew, term, trunc, info = venv.step(actions)
        done = term | trunc
        if done.any():
            np.testing.assert_array_equal(info["_final_obs"], done)
            assert info["final_obs"].shape == (N,) and info["final_obs"].dtype == object  # N observations
            assert all((o is None) != d for o, d in zip(info["final_obs"], done, strict=True))
        else:
            assert "final_obs" not in info
        for i, env in enumerate(envs):
            o, r, te, tr, inf = env.step(actions[i])
            assert rew[i] == r and (term[i], trunc[i]) == (te, tr)
            if te or tr:
                finals += 1
                assert info["final_obs"][i].dtype == o.dtype and info["final_obs"][i].shape == o.shape
                np.testing.assert_array_equal(info["final_obs"][i], o)
                np.testing.assert_array_equal(info["final_info"]["state"][i], inf["state"])
                o, inf = env.reset()
            np.testing.assert_array_equal(obs[i], o)
            np.testing.assert_array_equal(info["state"][i], inf["state"])
    assert finals > 0


def test_seed_list_and_reset_mask() -> None:
    venv = gym.make_vec("LagPendulum-v0", num_envs=N, vectorization_mode="vector_entry_point")
    _, info = venv.reset(seed=[7, None, 9])
    for i in (0, 2):
        np.testing.assert_array_equal(
            info["state"][i], gym.make("LagPendulum-v0").reset(seed=[7, None, 9][i])[1]["state"]
        )
    before = info["state"].copy()
    _, info = venv.reset(seed=20, options={"reset_mask": np.array([False, True, False])})
    np.testing.assert_array_equal(info["state"][[0, 2]], before[[0, 2]])  # untouched
    np.testing.assert_array_equal(info["state"][1], gym.make("LagPendulum-v0").reset(seed=21)[1]["state"])
    with pytest.raises(ValueError, match=r"got 2 seeds for 3 environments"):
        venv.reset(seed=[1, 2])
    with pytest.raises(ValueError, match=r"options\['reset_mask'\] must have shape \(3,\)"):
        venv.reset(options={"reset_mask": [True]})


def test_vector_render_rgb_array() -> None:
    venv = gym.make_vec(
        "LagAcrobotPixel-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        render_mode="rgb_array",
        render_size=48,
    )
    venv.reset(seed=0)
    frames = venv.render()
    assert len(frames) == 2 and all(f.shape == (48, 48, 3) and f.dtype == np.uint8 for f in frames)


def test_vector_bad_input() -> None:
    venv = gym.make_vec("LagPendulumPixel-v0", num_envs=N, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(3, 1\), got shape \(2, 1\)"):
        venv.step(np.zeros((2, 1), np.float32))
    with pytest.raises(ValueError, match="action must be finite"):
        venv.step(np.array([[0.0], [np.nan], [0.0]], np.float32))
    acro = gym.make_vec("LagAcrobot-v0", num_envs=N, vectorization_mode="vector_entry_point")
    acro.reset(seed=0)
    with pytest.raises(ValueError, match=r"out of the action space Discrete\(3\)"):
        acro.step(np.array([0, 1, 5]))
    with pytest.raises(ValueError, match="num_envs must be a positive int, got 0"):
        LagVectorEnv("pendulum", num_envs=0)
    with pytest.raises(ValueError, match="renders 'rgb_array' only"):
        LagVectorEnv("pendulum", render_mode="human")
    with pytest.raises(TypeError, match=r"\['bogus'\]"):
        gym.make_vec("LagPendulum-v0", num_envs=2, vectorization_mode="vector_entry_point", bogus=1)
    with pytest.raises(ValueError, match=r"\.g must be a finite positive number"):
        gym.make_vec("LagAcrobot-v0", num_envs=2, vectorization_mode="vector_entry_point", g=-1.0)
    cart = gym.make_vec("LagCartPolePixel-v0", num_envs=N, vectorization_mode="vector_entry_point")
    cart.reset(seed=0)
    with pytest.raises(ValueError, match=r"out of the action space Discrete\(2\)"):
        cart.step(np.array([0, 1, 2]))
    with pytest.raises(ValueError, match=r"action must be an integer of shape \(3,\) in Discrete\(2\)"):
        cart.step(np.array([0.0, 1.0, 1.0]))
    swing = gym.make_vec("LagCartPoleSwingup-v0", num_envs=N, vectorization_mode="vector_entry_point")
    swing.reset(seed=0)
    with pytest.raises(ValueError, match="action must be finite"):
        swing.step(np.array([[0.0], [np.nan], [0.0]], np.float32))
    with pytest.raises(ValueError, match=r"unknown cartpole task 'juggle'; expected one of \['balance', 'swingup'\]"):
        LagVectorEnv("cartpole", task="juggle")


@pytest.mark.parametrize(
    "env_id", ["LagPendulum-v0", "LagAcrobot-v0", "LagCartPole-v0", "LagCartPoleSwingup-v0"]
)
def test_task_batch_equals_single(env_id: str) -> None:
    """Rewards, terminations and observations of a batch are bit-identical to one-at-a-time.

    (Regression: ``x**2`` on a numpy scalar and on an array can differ by one ulp; the swing-up's
    reward calls exp, whose scalar and array results must agree too.)
    """
    env = gym.make(env_id, continuous=True)
    task = env.unwrapped.task
    rng = np.random.default_rng(0)
    n = 2000
    params = task.params
    s = np.concatenate([rng.uniform(-7, 7, (n, params.q_dim)), rng.uniform(-9, 9, (n, params.q_dim))], 1)
    nxt = rng.uniform(-7, 7, s.shape)
    u = task.torque(rng.uniform(-3, 3, (n, 1)).astype(np.float32), batch=(n,))
    rew, term, obs = task.reward(s, u, nxt), task.terminated(nxt), task.observe(s)
    for i in range(n):
        assert task.reward(s[i], u[i], nxt[i]) == rew[i]
        assert task.terminated(nxt[i]) == term[i]
        np.testing.assert_array_equal(task.observe(s[i]), obs[i])


def run_against_sync(env_id: str, mode: AutoresetMode, steps: int = STEPS):
    """Step the native vector env and gymnasium's ``SyncVectorEnv`` of the same single envs side by side.

    Yields ``(native step, sync step)`` for every step; when ``mode`` is DISABLED, the sub-envs
    that ended are reset through ``reset(options={"reset_mask": done})`` in both.
    """
    kwargs = run_kwargs(env_id)
    ours = gym.make_vec(env_id, N, vectorization_mode="vector_entry_point", autoreset_mode=mode, **kwargs)
    sync = gym.make_vec(env_id, N, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode}, **kwargs)
    for a, b in zip(ours.reset(seed=5), sync.reset(seed=5), strict=True):
        yield a, b
    ours.action_space.seed(5)
    for _ in range(steps):
        actions = ours.action_space.sample()
        a, b = ours.step(actions), sync.step(actions)
        yield a, b
        done = a[2] | a[3]
        if mode == AutoresetMode.DISABLED and done.any():
            (obs, info), (sync_obs, sync_info) = (
                ours.reset(options={"reset_mask": done}),
                sync.reset(options={"reset_mask": done}),
            )
            # gymnasium gives the info of the reset sub-envs only; ours, every sub-env's state
            np.testing.assert_array_equal(sync_info["_state"], done)
            np.testing.assert_array_equal(info["state"][done], sync_info["state"][done])
            yield (obs,), (sync_obs,)


def assert_same_nested(a, b) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same_nested(a[k], b[k])
    elif isinstance(a, np.ndarray) and a.dtype == object:
        assert a.shape == b.shape
        for x, y in zip(a, b, strict=True):
            assert (x is None) == (y is None)
            if x is not None:
                np.testing.assert_array_equal(x, y)
    else:
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("mode", [AutoresetMode.DISABLED, AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
def test_matches_gymnasium_sync_vector_env(env_id: str, mode: AutoresetMode) -> None:
    """Every output of every step, infos included (SAME_STEP's ``final_info`` masked to the done
    sub-envs), equals gymnasium's ``SyncVectorEnv`` over the single envs, exactly."""
    ended = 0
    for a, b in run_against_sync(env_id, mode):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same_nested(x, y)
        if len(a) == 5:
            ended += int((a[2] | a[3]).sum())
    assert ended > 0


def test_disabled_mode_does_not_autoreset() -> None:
    venv = gym.make_vec("LagPendulum-v0", N, vectorization_mode="vector_entry_point", max_episode_steps=3,
                        autoreset_mode=AutoresetMode.DISABLED)  # fmt: skip
    assert venv.metadata["autoreset_mode"] == AutoresetMode.DISABLED
    venv.reset(seed=0)
    actions = np.zeros((N, 1), np.float32)
    for _ in range(3):
        obs, _, _, trunc, info = venv.step(actions)
    assert trunc.all()
    with pytest.raises(gym.error.ResetNeeded, match=r"sub-environments \[0, 1, 2\] ended.*reset_mask"):
        venv.step(actions)
    np.testing.assert_array_equal(venv.state, info["state"])  # nothing moved
    obs2, info2 = venv.reset(options={"reset_mask": np.array([True, False, False])})
    np.testing.assert_array_equal(obs2[1:], obs[1:])
    with pytest.raises(gym.error.ResetNeeded, match=r"sub-environments \[1, 2\] ended"):
        venv.step(actions)
    venv.reset(options={"reset_mask": np.array([False, True, True])})
    venv.step(actions)


def test_step_before_reset_raises() -> None:
    venv = LagVectorEnv("acrobot", num_envs=2)
    with pytest.raises(gym.error.ResetNeeded, match=r"call reset\(\) before step\(\)"):
        venv.step(np.ones(2, dtype=np.int64))
    venv.reset(seed=0)
    venv.step(np.ones(2, dtype=np.int64))


def test_vector_divergence_names_the_sub_env() -> None:
    venv = LagVectorEnv("acrobot", num_envs=3, pixels=False)
    venv.reset(seed=0)
    venv.state[1] = [0.0, 1.0, 1e5, -1e5]
    with pytest.raises(ValueError, match=r"diverged in the step of sub-environments \[1\]"):
        for _ in range(50):
            venv.step(np.ones(3, dtype=np.int64))
    assert np.all(np.isfinite(venv.state))


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"continuous": "no"}, TypeError, "continuous must be a bool, got 'no'"),
        ({"g": "10"}, TypeError, r"\.g must be a real number, got '10'"),
        ({"g": 1e308}, ValueError, r"\.g must be a finite positive number in"),
        ({"max_episode_steps": 0}, ValueError, "max_episode_steps must be a positive int or None, got 0"),
        ({"max_episode_steps": 2.5}, TypeError, "max_episode_steps must be a positive int or None, got 2.5"),
        ({"autoreset_mode": "Sometimes"}, ValueError, r"autoreset_mode must be one of .*'NextStep'.*got 'Sometimes'"),
        ({"arm_width": "0.3"}, TypeError, r"arm_width must be a real number"),
        ({"render_mode": "human"}, ValueError, r"render_mode must be None or 'rgb_array', got 'human'"),
        ({"render_mode": "ansi"}, ValueError, r"render_mode must be None or 'rgb_array', got 'ansi'"),
    ],
)
def test_vector_bad_kwargs(kwargs: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        LagVectorEnv("acrobot", num_envs=2, **kwargs)


def test_step_after_partial_first_reset_raises() -> None:
    venv = LagVectorEnv("pendulum", num_envs=2, pixels=False)
    venv.reset(seed=0, options={"reset_mask": np.array([True, False])})
    with pytest.raises(gym.error.ResetNeeded, match=r"call reset\(\) before step\(\)"):
        venv.step(np.zeros((2, 1), np.float32))
    venv.reset(options={"reset_mask": np.array([False, True])})
    venv.step(np.zeros((2, 1), np.float32))


# --------------------------------------------------------------------------- reset options


def test_reset_from_given_states_as_single_envs(env_id: str) -> None:
    """``options={"state": s}`` starts every sub-env from ``s``, as it does a single env and as
    gymnasium's ``SyncVectorEnv`` (which passes the same options to each) does; one state per
    sub-env ``(N, state_dim)`` starts each from its own; with ``reset_mask``, only those reset."""
    params = gym.make(env_id).unwrapped.params
    s = 0.3 * np.arange(1, params.state_dim + 1, dtype=np.float64)
    ours = gym.make_vec(env_id, N, vectorization_mode="vector_entry_point")
    sync = gym.make_vec(env_id, N, vectorization_mode="sync")
    obs, info = ours.reset(seed=0, options={"state": s})
    sync_obs, sync_info = sync.reset(seed=0, options={"state": s})
    np.testing.assert_array_equal(info["state"], np.tile(s, (N, 1)))
    np.testing.assert_array_equal(obs, sync_obs)
    np.testing.assert_array_equal(info["state"], sync_info["state"])
    single_obs, _ = gym.make(env_id).reset(seed=0, options={"state": s})
    np.testing.assert_array_equal(obs[1], single_obs)
    rows = s + np.arange(N)[:, None] * 0.1
    _, info = ours.reset(options={"state": rows})
    np.testing.assert_array_equal(info["state"], rows)
    mask = np.array([False, True, False])
    _, info = ours.reset(options={"state": np.zeros((N, params.state_dim)), "reset_mask": mask})
    np.testing.assert_array_equal(info["state"][~mask], rows[~mask])  # untouched
    np.testing.assert_array_equal(info["state"][1], np.zeros(params.state_dim))
    ours.step(np.stack([ours.single_action_space.sample() for _ in range(N)]))


def test_bad_reset_options_are_refused() -> None:
    """Unknown keys and states of the wrong shape are refused, by the single and the vector env alike
    (they used to be ignored by the vector env, which then drew random states)."""
    venv = LagVectorEnv("acrobot", num_envs=N, pixels=False)
    env = gym.make("LagAcrobot-v0").unwrapped
    for target, known in ((venv, r"\['state', 'reset_mask'\]"), (env, r"\['state'\]")):
        with pytest.raises(ValueError, match=rf"unknown reset option\(s\) \['stat'\]; known: {known}"):
            target.reset(options={"stat": np.zeros(4)})
        with pytest.raises(TypeError, match=r"reset options must be a dict or None, got list"):
            target.reset(options=[("state", np.zeros(4))])
    with pytest.raises(ValueError, match=r"options\['state'\] must be one state \(4,\) for every sub-environment, "
                                         r"or one per sub-environment \(3, 4\)"):  # fmt: skip
        venv.reset(options={"state": np.zeros((2, 4))})
    with pytest.raises(ValueError, match=r"options\['state'\]\[1\] must be finite with shape \(4,\)"):
        venv.reset(options={"state": np.array([[0.0] * 4, [np.nan] * 4, [0.0] * 4])})
    with pytest.raises(ValueError, match=r"options\['state'\] must be finite with shape \(4,\)"):
        venv.reset(options={"state": np.full(4, 1e300)})
    venv.reset(options={})  # empty options: a plain reset
    env.reset(options={})


def test_sub_env_reset_from_a_state() -> None:
    """SB3's ``env_method("reset", options=...)`` on a sub-environment honours ``"state"`` as a single env."""
    venv = LagVectorEnv("pendulum", num_envs=N, pixels=True)
    venv.reset(seed=0)
    before = venv.state.copy()
    obs, info = venv.sub_env(2).reset(options={"state": np.array([0.5, -0.25])})
    np.testing.assert_array_equal(info["state"], [0.5, -0.25])
    np.testing.assert_array_equal(venv.state[:2], before[:2])
    single = gym.make("LagPendulumPixel-v0")
    np.testing.assert_array_equal(obs, single.reset(options={"state": np.array([0.5, -0.25])})[0])
    with pytest.raises(ValueError, match=r"unknown reset option\(s\) \['reset_mask'\]; known: \['state'\]"):
        venv.sub_env(0).reset(options={"reset_mask": np.ones(N, bool)})
