"""Planners and the energy controller (world_model.control.controllers), lagnet plan and lagnet inspect."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import Tensor
from wm_testutil import torch_mass_matrix, torch_potential, usage_error

import lagnet_envs  # noqa: F401  (registers the ids)
import world_model as wm
from lagnet_envs import physics
from lagnet_envs.tasks import angle_normalize
from world_model.cli import commands as cli
from world_model.control import controllers as control
from world_model.control.plan import bootstrap_ci, play_episode

# --------------------------------------------------------------------------- the true pendulum as a latent model


def true_pendulum_model() -> wm.LagNetViP:
    """An angle model of the pendulum whose D, V and B are the true ones: a planner on it is
    tested apart from learning. Its latent is the true (theta, theta_dot).

    ``inertia=`` / ``potential=`` (the analytic functions of ``wm_testutil``) build the dynamics;
    their derivatives are then given in closed form instead of by autograd, which is ten times
    faster for the many small batches a planner steps (the Lagrangian tests check the autograd path).
    """
    params = physics.params_for("pendulum")
    config = wm.ModelConfig(system="pendulum", latent_dim=2, coordinates="angles", integrator="rk4",
                            hidden=8, head_hidden=8)
    model = wm.LagNetViP(config)
    k = params.coefficients

    def forces(q: Tensor, u: Tensor) -> Tensor:
        return u  # B = 1

    dyn = wm.LagrangianDynamics(
        1, 1, inertia=lambda q: torch_mass_matrix(q, params), potential=lambda q: torch_potential(q, params),
        forces=forces,
    )
    dyn.inertia = lambda q: (torch.full((len(q), 1, 1), k.inertia), q.new_zeros(len(q), 1, 1, 1))
    dyn.potential = lambda q: (k.gravity * torch.cos(q[:, 0]), -k.gravity * torch.sin(q))
    model.dynamics = dyn
    return model.eval()


def true_pendulum_reward(z: Tensor, u: Tensor) -> Tensor:
    """Pendulum-v1's reward in torch."""
    th = torch.remainder(z[:, 0] + math.pi, 2 * math.pi) - math.pi
    return -(th * th + 0.1 * z[:, 1] ** 2 + 0.001 * u[:, 0] ** 2)


def state_encoder(obs: np.ndarray, torques: Tensor) -> Tensor:
    """``LagPendulum-v0``'s ``(cos, sin, theta_dot)`` -> the true latent ``(theta, theta_dot)``."""
    o = torch.as_tensor(obs, dtype=torch.float32)
    return torch.stack([torch.atan2(o[:, 1], o[:, 0]), o[:, 2]], dim=-1)


def run_state_pendulum(controller: control.ModelController, start: tuple[float, float], steps: int):
    env = gym.make("LagPendulum-v0")
    obs, info = env.reset(seed=0, options={"state": np.array(start)})
    controller.reset(seed=0)
    states, total = [info["state"]], 0.0
    for t in range(steps):
        action, _ = controller.predict(obs, episode_start=np.array([t == 0]))
        obs, reward, _, _, info = env.step(action)
        states.append(info["state"])
        total += reward
    return np.array(states), total


def test_mppi_swings_up_and_holds_the_true_pendulum() -> None:
    """MPPI (64 samples, 25 steps) on the analytic Lagrangian and the true reward, from hanging down."""
    model = true_pendulum_model()
    planner = control.MPCPlanner(model, optimizer=control.MPPI(samples=64, noise=1.0), horizon=25,
                                 reward_fn=true_pendulum_reward, encoder=state_encoder,
                                 action_space=gym.make("LagPendulum-v0").action_space)
    states, _ = run_state_pendulum(planner, (math.pi, 0.0), 150)
    upright = np.abs(angle_normalize(states[:, 0])) < 0.1  # within ~6 degrees
    assert upright[-30:].all(), f"not held upright: final angles {states[-5:, 0]}"


def test_energy_controller_drives_the_true_energy_to_the_goal() -> None:
    """On the analytic model the energy controller's goal is the true top (V's maximum, theta = 0);
    from hanging down the true energy climbs to the top's and the pendulum is caught there."""
    model = true_pendulum_model()
    ctrl = control.EnergyController(model, encoder=state_encoder,
                                    action_space=gym.make("LagPendulum-v0").action_space)
    assert abs(float(ctrl.goal.q[0])) < 1e-3
    params = physics.params_for("pendulum")
    states, _ = run_state_pendulum(ctrl, (math.pi - 0.1, 0.0), 200)
    e = physics.energy(states, params)
    e_top = float(physics.potential(np.zeros(1), params))
    spread = 2 * e_top  # V from -e_top to e_top
    gap = np.abs(e - e_top) / spread
    assert gap[0] > 0.9 and gap[-1] < 0.01
    assert np.abs(angle_normalize(states[-20:, 0])).max() < 0.05


def test_potential_maximum_of_the_true_pendulum() -> None:
    goal = control.potential_maximum(true_pendulum_model())
    params = physics.params_for("pendulum")
    assert abs(float(goal.q[0])) < 1e-3  # 0.02 degrees: the refinement's resolution
    assert goal.energy == pytest.approx(float(physics.potential(np.zeros(1), params)), rel=1e-5)
    assert goal.energy_scale == pytest.approx(2 * goal.energy, rel=1e-4)


def test_lqr_gain_stabilises_the_linearisation() -> None:
    model = true_pendulum_model()
    goal = control.potential_maximum(model)
    k = control.lqr_gain(model, goal)
    z0 = torch.cat([goal.q, torch.zeros(1)])[None]
    jz, ju = torch.func.jacrev(lambda z, u: model.step(z, u)[0], argnums=(0, 1))(z0, torch.zeros(1, 1))
    closed = jz[:, 0].detach().double().numpy() - ju[:, 0].detach().double().numpy() @ k
    assert np.abs(np.linalg.eigvals(closed)).max() < 1.0


# --------------------------------------------------------------------------- the shipped models


@pytest.fixture(scope="module")
def shipped() -> dict[str, wm.LagNetViP]:
    return {s: wm.load_pretrained(s) for s in ("pendulum", "acrobot")}


def _actions(controller: control.ModelController, env_id: str, steps: int = 4) -> list:
    env = gym.make(env_id)
    obs, _ = env.reset(seed=3)
    controller.reset(seed=5)
    out = []
    for t in range(steps):
        a, _ = controller.predict(obs, episode_start=np.array([t == 0]))
        out.append(np.asarray(a).copy())
        obs, *_ = env.step(a)
    return out


@pytest.mark.parametrize("system", ["pendulum", "acrobot"])
def test_planners_are_deterministic_under_a_seed(shipped, system: str) -> None:
    model = shipped[system]
    env_id = {"pendulum": "LagPendulumPixel-v0", "acrobot": "LagAcrobotPixel-v0"}[system]
    opt = (lambda: control.MPPI(samples=32)) if system == "pendulum" else (lambda: control.CEM(samples=32, elites=4))
    a = _actions(control.MPCPlanner(model, optimizer=opt(), horizon=5, energy_weight=1.0), env_id)
    b = _actions(control.MPCPlanner(model, optimizer=opt(), horizon=5, energy_weight=1.0), env_id)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    if system == "pendulum":  # Box actions: another seed samples other perturbations
        c = control.MPCPlanner(model, optimizer=opt(), horizon=5, energy_weight=1.0)
        c.reset(seed=6)
        env = gym.make(env_id)
        obs, _ = env.reset(seed=3)
        first, _ = c.predict(obs, episode_start=np.array([True]))
        assert not np.array_equal(first, a[0])


def test_predict_works_with_sb3_evaluate_policy(shipped) -> None:
    from stable_baselines3.common.evaluation import evaluate_policy

    env = gym.make("LagPendulumPixel-v0", max_episode_steps=8)
    planner = control.MPCPlanner(shipped["pendulum"], optimizer=control.MPPI(samples=16), horizon=4)
    returns, lengths = evaluate_policy(planner, env, n_eval_episodes=2, deterministic=True,
                                       return_episode_rewards=True, warn=False)
    assert lengths == [8, 8] and all(np.isfinite(returns))


def test_controllers_track_the_applied_torques(shipped) -> None:
    """The encoded velocity uses the torques the controller applied; an episode start zeroes them."""
    ctrl = control.make_controller("energy", shipped["pendulum"])
    env = gym.make("LagPendulumPixel-v0")
    obs, _ = env.reset(seed=1)
    a0, _ = ctrl.predict(obs, episode_start=np.array([True]))
    obs, *_ = env.step(a0)
    a1, _ = ctrl.predict(obs, episode_start=np.array([False]))
    assert torch.allclose(ctrl._torques[0, :, 0], torch.tensor([float(a0[0]), float(a1[0])]))
    ctrl.predict(obs, episode_start=np.array([True]))
    assert float(ctrl._torques[0, 0, 0]) == 0.0


def test_energy_controller_swings_up_the_real_pixel_pendulum(shipped) -> None:
    """Learned quantities only, through the encoder: from hanging down, up and held within 200 steps."""
    ctrl = control.make_controller("energy", shipped["pendulum"])
    env = gym.make("LagPendulumPixel-v0")
    obs, info = env.reset(seed=0, options={"state": np.array([math.pi - 0.05, 0.0])})
    for t in range(200):
        a, _ = ctrl.predict(obs, episode_start=np.array([t == 0]))
        obs, _, _, _, info = env.step(a)
    assert abs(angle_normalize(info["state"][0])) < 0.1


def test_goal_from_an_image_is_the_potential_maximum(shipped) -> None:
    model = shipped["pendulum"]
    env = gym.make("LagPendulumPixel-v0")  # upright at rest is an equilibrium: three identical frames
    obs, _ = env.reset(seed=0, options={"state": np.zeros(2)})
    goal = control.goal_from_observation(model, obs)
    top = control.potential_maximum(model)
    assert abs(float(torch.remainder(goal.q - top.q + math.pi, 2 * math.pi) - math.pi)) < math.radians(2)
    assert goal.energy == pytest.approx(top.energy, rel=0.02)


def test_bad_options_are_refused(shipped) -> None:
    model = shipped["pendulum"]
    with pytest.raises(ValueError, match="samples"):
        control.MPPI(samples=0)
    with pytest.raises(ValueError, match="elites"):
        control.CEM(samples=4, elites=8)
    with pytest.raises(ValueError, match="CEM does not fit the Box"):
        control.MPCPlanner(model, optimizer=control.CEM())
    with pytest.raises(ValueError, match="horizon"):
        control.MPCPlanner(model, horizon=0)
    with pytest.raises(ValueError, match="energy_weight"):
        control.MPCPlanner(model, energy_weight=float("nan"))
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        control.make_controller("nope", model)


def test_energy_control_refuses_a_model_without_a_lagrangian(pendulum_ckpt) -> None:
    euclidean = wm.load(pendulum_ckpt)  # the tiny preset: euclidean coordinates
    with pytest.raises(ValueError, match="angle model"):
        control.EnergyController(euclidean)


def test_bootstrap_interval_contains_the_mean() -> None:
    x = np.random.default_rng(0).normal(-100, 20, size=40)
    lo, hi = bootstrap_ci(x)
    assert lo < x.mean() < hi and hi - lo < 20


# --------------------------------------------------------------------------- lagnet plan / inspect


def test_plan_writes_returns_and_a_gif(tmp_path, shipped) -> None:
    out = tmp_path / "plan"
    cli.main(["plan", "pendulum", "--controller", "energy", "--episodes", "2", "--seed", "3", "--out", str(out)])
    result = json.loads((out / "plan.json").read_text())
    assert len(result["returns"]) == 2 and result["controller"] == "energy"
    assert result["mean"] == pytest.approx(np.mean(result["returns"]))
    assert result["ms_per_action"] > 0 and result["options"]["seed"] == 3
    assert (out / "plan.gif").stat().st_size > 0
    # episode i is seeded SEED + i, and the controller reseeded: the second episode alone repeats
    env = gym.make("LagPendulumPixel-v0")
    again, _, _ = play_episode(env, control.make_controller("energy", shipped["pendulum"]), 4)
    assert again == pytest.approx(result["returns"][1])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["plan", "pendulum", "--controller", "nope"], "unknown 'nope'"),
        (["plan", "pendulum", "--episodes", "0"], "must be >= 1"),
        (["plan", "acrobot", "--checkpoint", "pendulum"], "model of the pendulum, not of the acrobot"),
        (["plan", "pendulum", "--checkpoint", "missing.safetensors"], "neither a shipped model"),
        (["plan", "pendulum", "--seed", "-1"], "must be >= 0"),
        (["inspect", "pendulum"], "--out"),
        (["inspect", "pendulum", "--configurations", "0", "--out", "x"], "must be >= 1"),
        (["inspect", "acrobot", "--checkpoint", "pendulum", "--out", "x"], "not of the acrobot"),
    ],
)
def test_plan_and_inspect_reject_bad_arguments(argv, message, capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert message in usage_error(argv, capsys)
    assert not any(tmp_path.iterdir())  # nothing written


def test_plan_refuses_an_unwritable_out(tmp_path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert "exists and is not a directory" in usage_error(["plan", "pendulum", "--out", str(blocker)], capsys)


def test_plan_energy_refuses_a_euclidean_checkpoint(pendulum_ckpt, capsys) -> None:
    err = usage_error(["plan", "pendulum", "--controller", "energy", "--checkpoint", str(pendulum_ckpt)], capsys)
    assert "angle model" in err


def test_inspect_refuses_a_euclidean_checkpoint(pendulum_ckpt, capsys, tmp_path) -> None:
    err = usage_error(["inspect", "pendulum", "--checkpoint", str(pendulum_ckpt), "--out", str(tmp_path / "i")],
                      capsys)
    assert "needs a Lagrangian angle model" in err


#: The issue's targets for the shipped models: median relative errors of D, V, B after the gauge.
INSPECT_TARGETS = {"pendulum": (0.01, 0.01, 0.02), "acrobot": (0.05, 0.05, 0.10)}


@pytest.mark.parametrize("system", ["pendulum", "acrobot"])
def test_inspect_shipped_models_recover_the_true_physics(system, tmp_path) -> None:
    out = tmp_path / system
    cli.main(["inspect", system, "--configurations", "400", "--out", str(out)])
    report = json.loads((out / "inspect.json").read_text())
    err = report["median_relative_error"]
    for name, target in zip("DVB", INSPECT_TARGETS[system], strict=True):
        assert err[name] <= target, f"{system} {name}: {err[name]:.4f} > {target}"
    assert abs(report["own_scale_over_common"]["V"] - 1) < 0.02
    assert report["potential_maximum"]["true_potential_there_over_true_maximum"] > 0.999
    assert (out / "inspect.png").stat().st_size > 0


def test_device_names_are_checked() -> None:
    from world_model.device import resolve_device

    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_planners_run_on_cuda(shipped) -> None:
    model = wm.load_pretrained("pendulum").to("cuda")
    for ctrl in (control.make_controller("energy", model), control.make_controller("mppi", model)):
        env = gym.make("LagPendulumPixel-v0")
        obs, _ = env.reset(seed=0)
        action, _ = ctrl.predict(obs, episode_start=np.array([True]))
        assert action.shape == (1,) and np.isfinite(action).all()
