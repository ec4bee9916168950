"""Dynamic programming: the value iteration, the true-physics reference and the dp controller."""

from __future__ import annotations

import itertools
import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_wm_control import state_encoder, true_pendulum_model, true_pendulum_reward
from wm_testutil import usage_error

import lagnet_envs  # noqa: F401  (registers the ids)
import world_model as wm
from lagnet_envs import physics
from lagnet_envs.envs import LagEnv
from lagnet_envs.tasks import angle_normalize, task_for
from world_model.cli import commands as cli
from world_model.control import controllers as control
from world_model.control import dp, dp_reference
from world_model.control.plan import play_episode
from world_model.model import checkpoint

# --------------------------------------------------------------------------- value iteration, exactly

LATTICE = dp.Grid(velocity_bound=2.0, angles=8, velocities=5)  # velocities -2 .. 2, one per unit
LATTICE_TORQUES = np.array([-1.0, 0.0, 1.0])


def lattice_step(s: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A toy system whose every step lands on a point of :data:`LATTICE`: interpolation is exact,
    so value iteration must find the optimum over action sequences exactly."""
    v = np.clip(s[:, 1] + u, -2.0, 2.0)
    dq = 2 * math.pi / LATTICE.angles
    q = angle_normalize(np.round((s[:, 0] + v * dq) / dq) * dq)
    return np.stack([q, v], axis=-1)


def lattice_reward(s: np.ndarray, u: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    return -(angle_normalize(s[:, 0]) ** 2 + 0.1 * s[:, 1] ** 2 + 0.01 * u**2)


def brute_force(step, reward, start: np.ndarray, torques: np.ndarray, horizon: int) -> float:
    """The best return over every sequence of ``horizon`` torques from one state."""
    seqs = np.array(list(itertools.product(torques, repeat=horizon)))  # (A^H, H)
    s = np.repeat(start[None], len(seqs), axis=0)
    total = np.zeros(len(seqs))
    for t in range(horizon):
        nxt = step(s, seqs[:, t])
        total += reward(s, seqs[:, t], nxt)
        s = nxt
    return float(total.max())


def test_value_iteration_is_the_brute_force_optimum_on_a_lattice() -> None:
    horizon = 5
    tables = dp.value_iteration(lattice_step, lattice_reward, LATTICE, LATTICE_TORQUES, horizon)
    assert tables.values.shape == (horizon + 1, 8, 5) and not tables.values[0].any()
    states = LATTICE.states()
    for k in (1, 3, horizon):
        best = np.array([brute_force(lattice_step, lattice_reward, s, LATTICE_TORQUES, k) for s in states])
        np.testing.assert_allclose(tables.values[k].reshape(-1), best, rtol=1e-6, atol=1e-5)


def test_the_greedy_policy_achieves_the_optimum_on_a_lattice() -> None:
    """On a deterministic lattice the one-step lookahead on V earns exactly V_H from every start."""
    horizon = 5
    tables = dp.value_iteration(lattice_step, lattice_reward, LATTICE, LATTICE_TORQUES, horizon)
    s = LATTICE.states()
    total = np.zeros(len(s))
    for t in range(horizon):
        u = tables.lookahead(lattice_step, lattice_reward, s, horizon - t)
        nxt = lattice_step(s, u)
        total += lattice_reward(s, u, nxt)
        s = nxt
    np.testing.assert_allclose(total, tables.values[horizon].reshape(-1), rtol=1e-6, atol=1e-5)


def test_interpolation_wraps_the_angle_and_clamps_the_velocity() -> None:
    grid = dp.Grid(velocity_bound=1.0, angles=4, velocities=3)  # q: -pi, -pi/2, 0, pi/2; v: -1, 0, 1
    table = np.arange(12, dtype=np.float32).reshape(1, 4, 3)
    tables = dp.ValueTables(grid, np.zeros(1), table)
    # halfway between q = pi/2 (row 3) and q = pi = -pi (row 0), at v = 0 (column 1): (10 + 1) / 2
    assert tables.value(np.array([[3 * math.pi / 4, 0.0]]), 0)[0] == pytest.approx(5.5)
    # a velocity beyond the bound takes the bound's value
    assert tables.value(np.array([[0.0, 7.0]]), 0)[0] == pytest.approx(table[0, 2, 2])
    assert np.isnan(tables.value(np.array([[np.nan, 0.0]]), 0)[0])


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="velocity_bound"):
        dp.Grid(velocity_bound=0.0)
    with pytest.raises(ValueError, match="angles"):
        dp.Grid(velocity_bound=1.0, angles=2)
    with pytest.raises(ValueError, match="horizon"):
        dp.value_iteration(lattice_step, lattice_reward, LATTICE, LATTICE_TORQUES, 0)
    with pytest.raises(ValueError, match="torques"):
        dp.value_iteration(lattice_step, lattice_reward, LATTICE, [], 3)
    tables = dp.value_iteration(lattice_step, lattice_reward, LATTICE, LATTICE_TORQUES, 2)
    with pytest.raises(ValueError, match="remaining steps"):
        tables.lookahead(lattice_step, lattice_reward, LATTICE.states()[:1], 3)


# --------------------------------------------------------------------------- the true-physics reference


def test_reference_matches_brute_force_on_the_true_pendulum() -> None:
    """Three steps of the true pendulum, 5 torques: the DP value at grid states equals the best of
    the 125 torque sequences, up to the interpolation error of the 256 x 241 grid (stated 5e-3)."""
    tables = dp_reference.reference_tables(torques=5, horizon=3)
    task = task_for("pendulum")
    step, reward = dp_reference.true_model(task)
    grid_states = tables.grid.states()
    rng = np.random.default_rng(0)
    near = grid_states[(np.abs(grid_states[:, 0]) < 2.0) & (np.abs(grid_states[:, 1]) < 4.0)]
    for s in near[rng.choice(len(near), 6, replace=False)]:
        best = brute_force(step, reward, s, tables.torques, 3)
        assert tables.value(s[None], 3)[0] == pytest.approx(best, abs=5e-3)


@pytest.fixture(scope="module")
def coarse_reference() -> dp.ValueTables:
    """The reference on a coarse grid (128 x 121, 21 torques, the full 200 steps): about a second."""
    return dp_reference.reference_tables(angles=128, velocities=121, torques=21)


def test_reference_policy_swings_up_from_hanging_down(coarse_reference) -> None:
    start = np.array([math.pi - 0.3, 0.0])  # not the ridge (pi, 0), where left and right tie
    env = LagEnv("pendulum", pixels=False)
    _, info = env.reset(seed=0, options={"state": start})
    policy = dp_reference.ReferencePolicy(coarse_reference)
    state, total = info["state"], 0.0
    for _ in range(200):
        _, r, _, _, info = env.step(np.array([policy(state)], dtype=np.float32))
        state, total = info["state"], total + r
    assert abs(angle_normalize(state[0])) < 0.05 and abs(state[1]) < 0.1
    predicted = coarse_reference.value(start[None], 200)[0]
    assert total == pytest.approx(predicted, rel=0.05)  # the policy earns what its table promised


def test_reference_bound_and_expected_optimum(coarse_reference) -> None:
    params = physics.params_for("pendulum")
    k = params.coefficients
    fall = math.sqrt(2 * (2 * k.gravity) / k.inertia)  # top to bottom: 1/2 I w^2 = 2 m g l / 2
    assert coarse_reference.grid.velocity_bound == pytest.approx(dp.VELOCITY_MARGIN * fall, rel=0.01)
    assert coarse_reference.horizon == 200 and len(coarse_reference.torques) == 21
    optimum = dp_reference.expected_optimum(coarse_reference, samples=2000)
    assert -200 < optimum < -100  # the optimum of Pendulum-v1's starts (about -140 on the default grid)


# --------------------------------------------------------------------------- the controller on the analytic model


def test_dp_controller_on_the_analytic_model_matches_the_reference(coarse_reference) -> None:
    """The same value iteration through a LagNetViP whose D, V and B are the true ones, with the true
    reward: the tables agree with the reference's to float32 rounding, and so do the episodes."""
    model = true_pendulum_model()
    space = gym.make("LagPendulum-v0").action_space
    step = dp.DPController(model, grid=dp.Grid(1.0, 128, 121), reward_fn=true_pendulum_reward, encoder=state_encoder,
                           action_space=space, cache=None, progress=False)._step
    bound = dp.VELOCITY_MARGIN * dp.free_motion_speed(step, angles=128, steps=200)
    assert bound == pytest.approx(coarse_reference.grid.velocity_bound, rel=1e-4)
    ctrl = dp.DPController(model, grid=coarse_reference.grid, torques=21, reward_fn=true_pendulum_reward,
                           encoder=state_encoder, action_space=space, cache=None, progress=False)
    assert ctrl.cache_path is None  # given functions and a given reward have no digest
    np.testing.assert_allclose(ctrl.tables.values, coarse_reference.values, rtol=1e-3, atol=1e-2)
    env = gym.make("LagPendulum-v0")
    seeds = [10_000, 10_004, 10_007]
    learned = [play_episode(env, ctrl, s)[0] for s in seeds]
    true = dp_reference.reference_returns(coarse_reference, seeds)
    np.testing.assert_allclose(learned, true, rtol=0.01)


# --------------------------------------------------------------------------- the cache


def tiny_angle_model(seed: int) -> wm.LagNetViP:
    torch.manual_seed(seed)
    return wm.LagNetViP(wm.preset("tiny-pendulum-angles").model).eval()


SMALL = {"grid": dp.Grid(8.0, 16, 11), "torques": 5, "horizon": 10, "progress": False}


def test_the_cache_round_trips(tmp_path) -> None:
    path = tmp_path / "v.safetensors"
    first = dp.DPController(tiny_angle_model(0), cache=path, **SMALL)
    first.prepare()
    assert first.cache_status == "computed" and path.is_file()
    again = dp.DPController(tiny_angle_model(0), cache=path, **SMALL)
    again.prepare()
    assert again.cache_status == "loaded"
    np.testing.assert_array_equal(again.tables.values, first.tables.values)
    assert again.tables.grid == first.tables.grid
    np.testing.assert_array_equal(again.tables.torques, first.tables.torques)


def test_the_cache_goes_beside_the_checkpoint_or_to_the_cache_dir(tmp_path, monkeypatch) -> None:
    model = tiny_angle_model(0)
    ckpt = checkpoint.save(tmp_path / "run" / "model.safetensors", model, model.run_config)
    beside = control.make_controller("dp", model, checkpoint=str(ckpt))
    assert beside.cache_path == tmp_path / "run" / "model.dp.safetensors"
    monkeypatch.setenv("LAGNET_CACHE_DIR", str(tmp_path / "cache"))
    elsewhere = dp.DPController(model, **SMALL)
    assert elsewhere.cache_path.parent == tmp_path / "cache" / "dp"
    assert elsewhere.cache_key()[:24] in elsewhere.cache_path.name
    other = dp.DPController(tiny_angle_model(1), **SMALL)
    assert other.cache_key() != elsewhere.cache_key()  # keyed by the weights
    coarser = dp.DPController(model, **{**SMALL, "torques": 7})
    assert coarser.cache_key() != elsewhere.cache_key()  # and by the settings


def test_another_models_cache_is_recomputed(tmp_path) -> None:
    path = tmp_path / "v.safetensors"
    dp.DPController(tiny_angle_model(0), cache=path, **SMALL).prepare()
    other = dp.DPController(tiny_angle_model(1), cache=path, **SMALL)
    with pytest.warns(UserWarning, match="another model"):
        other.prepare()
    assert other.cache_status.startswith("computed")
    assert dp.DPController(tiny_angle_model(1), cache=path, **SMALL).prepare() is not None
    fresh = dp.DPController(tiny_angle_model(1), cache=path, **SMALL)
    fresh.prepare()
    assert fresh.cache_status == "loaded"  # the file now holds the second model's tables


def test_damaged_cached_values_are_recomputed(tmp_path) -> None:
    path = tmp_path / "v.safetensors"
    ctrl = dp.DPController(tiny_angle_model(0), cache=path, **SMALL)
    good = ctrl.prepare()
    bad = good.values.copy()
    bad[3, 2, 1] = np.nan
    dp.save_tables(path, dp.ValueTables(good.grid, good.torques, bad), ctrl.cache_key())
    again = dp.DPController(tiny_angle_model(0), cache=path, **SMALL)
    with pytest.warns(UserWarning, match="damaged"):
        tables = again.prepare()
    np.testing.assert_array_equal(tables.values, good.values)


def test_a_file_that_is_not_a_cache_is_refused_and_kept(tmp_path) -> None:
    model = tiny_angle_model(0)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(dp.DPCacheError, match="not a readable dp value-table cache.*delete it"):
        dp.DPController(model, cache=junk, **SMALL).prepare()
    assert junk.read_bytes() == b"\x00" * 100
    ckpt = checkpoint.save(tmp_path / "model.safetensors", model, model.run_config)
    before = ckpt.read_bytes()
    with pytest.raises(dp.DPCacheError, match="not a dp value-table cache.*not overwriting"):
        dp.DPController(model, cache=ckpt, **SMALL).prepare()
    assert ckpt.read_bytes() == before


# --------------------------------------------------------------------------- what it refuses, and acting


def test_more_degrees_of_freedom_are_refused() -> None:
    acrobot = wm.LagNetViP(wm.preset("tiny-acrobot-angles").model)
    with pytest.raises(ValueError, match="one degree of freedom.*has 2"):
        control.make_controller("dp", acrobot)
    euclidean = wm.LagNetViP(wm.preset("tiny-pendulum").model)  # the paper's latent: q in R^2
    with pytest.raises(ValueError, match="one degree of freedom"):
        dp.DPController(euclidean)


def test_plan_refuses_dp_for_the_acrobot(capsys) -> None:
    assert "one degree of freedom" in usage_error(["plan", "acrobot", "--controller", "dp"], capsys)


def test_dp_is_the_pendulums_default() -> None:
    assert control.DEFAULT_CONTROLLER["pendulum"] == "dp"


def test_actions_count_down_the_horizon(tmp_path) -> None:
    """Each env's step counter restarts with its episode, and the controller acts in a VecEnv batch."""
    ctrl = dp.DPController(tiny_angle_model(0), cache=None, **SMALL)
    venv = gym.make_vec("LagPendulumPixel-v0", num_envs=2, vectorization_mode="vector_entry_point")
    obs, _ = venv.reset(seed=0)
    actions, _ = ctrl.predict(obs, episode_start=np.array([True, True]))
    assert actions.shape == (2, 1) and venv.action_space.contains(actions.astype(np.float32))
    for _ in range(3):
        actions, _ = ctrl.predict(obs)
    assert ctrl.episode_steps.tolist() == [4, 4]
    ctrl.predict(obs, episode_start=np.array([False, True]))
    assert ctrl.episode_steps.tolist() == [5, 1]


def test_plan_with_dp_on_a_tiny_checkpoint(tmp_path, monkeypatch) -> None:
    """``lagnet plan pendulum`` (dp, the default) on a tiny angle model: plan.json, and the value
    tables cached beside the checkpoint (a small grid, so that the test is fast)."""
    monkeypatch.setitem(control.CONTROLLERS, "dp", lambda model, **kw: dp.DPController(model, **SMALL, **kw))
    model = tiny_angle_model(0)
    ckpt = checkpoint.save(tmp_path / "tiny.safetensors", model, model.run_config)
    out = tmp_path / "plan"
    cli.main(["plan", "pendulum", "--checkpoint", str(ckpt), "--episodes", "1", "--no-gif", "--out", str(out)])
    result = json.loads((out / "plan.json").read_text())
    assert result["controller"] == "dp" and len(result["returns"]) == 1 and math.isfinite(result["returns"][0])
    assert (tmp_path / "tiny.dp.safetensors").is_file()


def test_an_actions_lookahead_on_numpy_agrees_with_torch() -> None:
    """An action's few transitions step on the model's numpy path, the grid's on torch: the same
    model to float32 rounding (stated 1e-5)."""
    ctrl = dp.DPController(tiny_angle_model(0), cache=None, **SMALL)
    rng = np.random.default_rng(0)
    states = np.stack([rng.uniform(-np.pi, np.pi, 41), rng.uniform(-8, 8, 41)], axis=-1)
    torques = rng.uniform(-2, 2, 41)
    assert ctrl._on_numpy(41) and not ctrl._on_numpy(dp.NUMPY_ROWS + 1)
    wide = np.concatenate([states] * 30)  # more rows than NUMPY_ROWS: the torch path
    wide_u = np.concatenate([torques] * 30)
    np.testing.assert_allclose(ctrl._step(states, torques), ctrl._step(wide, wide_u)[:41], atol=1e-5)
    np.testing.assert_allclose(ctrl._reward(states, torques, states), ctrl._reward(wide, wide_u, wide)[:41],
                               atol=1e-5)
