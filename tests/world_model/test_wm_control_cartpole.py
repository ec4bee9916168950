"""Control of the cartpole (a prismatic and a revolute joint) from a Lagrangian: the true one of
``world_model.control.analytic`` on the state envs, and a tiny model through the pixel envs,
the dream's ``task=``, and ``lagnet plan`` / ``lagnet inspect`` of the cartpole."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from wm_testutil import CHECKER_WARNINGS, usage_error

import lagnet_envs  # noqa: F401  (registers the ids)
import world_model as wm
from lagnet_envs import physics
from lagnet_envs.tasks import angle_normalize
from world_model.cli import commands as cli
from world_model.control import controllers as control
from world_model.control import inspection
from world_model.control.analytic import AnalyticModel, state_encoder, true_score
from world_model.control.plan import play_episode, real_env_id
from world_model.model import checkpoint
from world_model.model.heads import task_heads

P = physics.params_for("cartpole")


@pytest.fixture(scope="module")
def analytic() -> AnalyticModel:
    return AnalyticModel("cartpole")


def analytic_controller(name: str, model: AnalyticModel, task: str, seed: int = 0, **options):
    t = control.resolve_task("cartpole", task)
    env = gym.make(real_env_id("cartpole", task, pixels=False))
    options.setdefault("observer", None)  # the true state: nothing to filter
    if name not in ("lqr", "energy"):
        options.setdefault("score", true_score(t))
    ctrl = control.make_controller(name, model, task=t, seed=seed, action_space=env.action_space,
                                   encoder=state_encoder(t), **options)
    return ctrl, env


def run_states(env: gym.Env, ctrl: control.ModelController, seed: int, steps: int = 500):
    obs, info = env.reset(seed=seed)
    ctrl.reset(seed=seed)
    states, total, ended = [], 0.0, False
    for t in range(steps):
        action, _ = ctrl.predict(obs, episode_start=np.array([t == 0]))
        obs, reward, terminated, truncated, info = env.step(action)
        states.append(info["state"])
        total += float(reward)
        if terminated or truncated:
            ended = terminated
            break
    return np.array(states), total, ended


# --------------------------------------------------------------------------- the analytic model


def test_the_analytic_model_is_the_environment(analytic) -> None:
    """Its step is the env's (to float32 rounding); the true score is the env's reward and termination;
    the state encoder inverts the state observation."""
    for task in ("balance", "swingup"):
        t = control.resolve_task("cartpole", task)
        env = gym.make(real_env_id("cartpole", task, pixels=False))
        obs, info = env.reset(seed=3)
        enc = state_encoder(t)
        z = enc(obs[None], torch.zeros(1, 2, 1))
        np.testing.assert_allclose(z[0].numpy(), info["state"], atol=1e-6)
        env.action_space.seed(0)
        action = env.action_space.sample()
        torque = torch.tensor([[float(t.torque(action))]])
        obs2, reward, terminated, _, info2 = env.step(action)
        z2 = analytic.step(z, torque)
        np.testing.assert_allclose(z2[0].numpy(), info2["state"], rtol=1e-5, atol=1e-6)
        score = true_score(t)
        assert float(score.reward(z, torque, z2)[0]) == pytest.approx(reward, rel=1e-5, abs=1e-6)  # float32 z
        assert float(score.alive(z2)[0]) == float(not terminated)
    far = torch.tensor([[3.5, 3.5, 0.0, 0.0]])  # the cart beyond pi is not wrapped, the pole's angle is
    nz = analytic.step(far, torch.zeros(1, 1))
    assert nz[0, 0] > 3.4 and -math.pi <= nz[0, 1] < math.pi


def test_pumped_energy_is_the_poles_own(analytic) -> None:
    """With a prismatic joint, the pumped energy leaves the cart's motion out: ``1/2 J thd^2 + m g l cos``."""
    z = torch.tensor([[0.7, 0.4, 2.0, -3.0], [-1.0, 3.0, -1.5, 0.5]])
    k = P.coefficients
    expected = 0.5 * k.pole_inertia * z[:, 3] ** 2 + k.polemass_length * k.g * torch.cos(z[:, 1])
    torch.testing.assert_close(control.pumped_energy(analytic, z), expected, rtol=1e-5, atol=1e-6)
    total = analytic.energy(z)
    assert (total - expected).abs().min() > 0.1  # the cart's kinetic energy and the coupling are left out


def test_potential_maximum_is_the_upright_pole_over_the_origin(analytic) -> None:
    goal = control.potential_maximum(analytic)
    k = P.coefficients
    assert float(goal.q[0]) == 0.0 and abs(float(goal.q[1])) < 1e-3
    assert goal.energy == pytest.approx(k.polemass_length * k.g, rel=1e-5)
    assert goal.energy_scale == pytest.approx(2 * k.polemass_length * k.g, rel=1e-4)


def test_lqr_gain_of_the_analytic_linearisation_stabilises(analytic) -> None:
    """The closed loop ``A - B K`` of the one-period linearisation at the top is stable; the open loop is not."""
    goal = control.potential_maximum(analytic)
    a, b = control.linearise(analytic, goal)
    k = control.lqr_gain(analytic, goal, q_weights=(1.0, 10.0, 1.0, 1.0), r_weight=0.1)
    assert np.abs(np.linalg.eigvals(a)).max() > 1.0
    assert np.abs(np.linalg.eigvals(a - b @ k)).max() < 1.0
    # to first order in dt, the one-period map of the linearised Lagrangian D0 q_ddot = G q + B u
    c = P.coefficients
    d0 = np.array([[c.total_mass, c.polemass_length], [c.polemass_length, c.pole_inertia]])
    g = np.diag([0.0, c.polemass_length * c.g])  # -d^2 V / dq^2 at the top
    np.testing.assert_allclose(b[2:, 0] / P.dt, np.linalg.solve(d0, [1.0, 0.0]), rtol=0.05)
    np.testing.assert_allclose(a[2:, :2] / P.dt, np.linalg.solve(d0, g), rtol=0.05, atol=1e-6)
    with pytest.raises(ValueError, match="q_weights"):
        control.lqr_gain(analytic, goal, q_weights=(1.0, 2.0, 3.0))


def test_lqr_balances_the_analytic_cartpole_with_two_actions(analytic) -> None:
    """Bang-bang (Discrete(2)) LQR of the analytic linearisation: CartPole-v1's 500 steps, the cart near the centre."""
    ctrl, env = analytic_controller("lqr", analytic, "balance")
    for seed in (0, 1):
        states, total, ended = run_states(env, ctrl, seed)
        assert total == 500.0 and not ended
        assert np.abs(states[:, 0]).max() < 0.5 and np.abs(states[:, 1]).max() < 0.1


def test_energy_controller_swings_up_and_holds_the_analytic_cartpole(analytic) -> None:
    """From hanging down: up within 200 steps (4 s) and held within 0.1 rad to the end, the cart within
    2 m; return > 400 of 500 (observed: 426-429 over the seeds tried)."""
    ctrl, env = analytic_controller("energy", analytic, "swingup")
    for seed in (0, 1):
        states, total, _ = run_states(env, ctrl, seed)
        up = np.abs(angle_normalize(states[:, 1]))
        assert up[200:].max() < 0.1, seed
        assert np.abs(states[:, 0]).max() < 2.0
        assert total > 400, (seed, total)


def test_a_planner_with_the_terminal_lqr_cost_balances_and_without_it_drifts(analytic) -> None:
    """CEM on the true reward (+1 per step) and termination: every surviving sequence scores alike,
    and the cart drifts off the rail; the learned linearisation's cost-to-go at the horizon keeps it in."""
    steps = 250
    ctrl, env = analytic_controller("cem", analytic, "balance")
    states, total, ended = run_states(env, ctrl, 0, steps)
    assert total == steps and not ended and np.abs(states[:, 0]).max() < 1.0
    bare, env = analytic_controller("cem", analytic, "balance", value_weight=0.0)
    states, total, ended = run_states(env, bare, 0, steps)
    assert ended and abs(states[-1, 0]) > 2.3  # ran off the rail (observed: at step 173)


def noisy_encoder(task, position_noise: tuple[float, float], seed: int = 0):
    """The true configuration plus Gaussian noise (as an encoder's error), and the velocity differenced
    over three such frames as the pixel encoder's is (``(3 q_t - 4 q_t-1 + q_t-2) / (2 dt)``)."""
    exact, rng, history = state_encoder(task), np.random.default_rng(seed), []
    scale = torch.tensor([position_noise])

    def encode(obs, torques):
        z = exact(obs, torques)
        q = z[:, :2] + scale * torch.from_numpy(rng.standard_normal((1, 2))).float()
        history.append(q)
        if len(history) < 3:
            return torch.cat([q, z[:, 2:]], -1)
        return torch.cat([q, (1.5 * (history[-1] - history[-2]) - 0.5 * (history[-2] - history[-3])) / P.dt], -1)

    return encode


def test_the_observer_balances_on_noisy_configurations(analytic) -> None:
    """1 cm and 1 degree of encoder noise, differenced at 0.02 s, topple the bare LQR (observed: after 113
    steps); filtered by the observer on the model's prediction, it balances the 500 steps."""
    t = control.resolve_task("cartpole", "balance")
    env = gym.make("LagCartPole-v0")
    for observer, balanced in ((None, False), ({"position_noise": 0.01, "acceleration_noise": 5.0}, True)):
        ctrl = control.make_controller("lqr", analytic, task=t, action_space=env.action_space,
                                       encoder=noisy_encoder(t, (0.01, math.radians(1.0))), observer=observer)
        _, total, ended = run_states(env, ctrl, 0)
        assert (total == 500.0 and not ended) == balanced, (observer, total)


def test_planners_are_deterministic_under_a_seed(analytic) -> None:
    def first_actions(seed: int) -> list[np.ndarray]:
        ctrl, env = analytic_controller("mppi", analytic, "swingup", seed=seed,
                                        optimizer=control.MPPI(samples=32, noise=5.0), horizon=10)
        obs, _ = env.reset(seed=4)
        ctrl.reset(seed=seed)
        out = []
        for t in range(3):
            a, _ = ctrl.predict(obs, episode_start=np.array([t == 0]))
            out.append(a.copy())
            obs, *_ = env.step(a)
        return out

    a, b, c = first_actions(1), first_actions(1), first_actions(2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])


def test_box_actions_are_normalised_forces(analytic) -> None:
    """The swing-up's Box(-1, 1) action is the force over 10 N: the controllers' forces map back to it."""
    ctrl, env = analytic_controller("energy", analytic, "swingup")
    assert float(ctrl.high) == pytest.approx(P.max_force) and ctrl.action_space == env.action_space
    action, applied = ctrl._to_actions(torch.tensor([[25.0], [-5.0]]))
    np.testing.assert_allclose(action, [[1.0], [-0.5]])
    np.testing.assert_allclose(applied.numpy(), [[10.0], [-5.0]])


# --------------------------------------------------------------------------- a tiny learned model


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[wm.LagNetViP, str]:
    """An untrained cartpole angle model (tiny networks) and its checkpoint: the pipeline, not its skill."""
    torch.manual_seed(0)
    config = wm.ModelConfig(system="cartpole", latent_dim=4, dt=P.dt, coordinates="angles", integrator="rk4",
                            hidden=8, head_hidden=8, termination_head=True)
    model = wm.LagNetViP(config)
    path = checkpoint.save(tmp_path_factory.mktemp("tiny-cartpole") / "model.safetensors", model, model.run_config,
                           training=model.training_meta)
    return wm.load(path), str(path)


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
@pytest.mark.parametrize("task, space", [("balance", gym.spaces.Discrete), ("swingup", gym.spaces.Box)])
def test_the_dream_takes_a_task_and_passes_both_checkers(tiny, task, space) -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    model, _ = tiny
    env = gym.make("LagDream-v0", checkpoint=model, task=task)
    assert isinstance(env.action_space, space) and env.unwrapped.task.name == task
    # the task's termination head when its declaration says episodes end (both: the swing-up's cart can leave the rail)
    assert env.unwrapped.core.heads.termination_logit is not None
    assert env.observation_space == gym.make(real_env_id("cartpole", task)).observation_space
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(gym.make("LagDream-v0", checkpoint=model, task=task, obs_type="latent"))
    env.reset(seed=0)
    lo, hi = {"balance": (1.0, 1.0), "swingup": (0.0, 1.0)}[task]
    for _ in range(5):
        _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert lo <= reward <= hi
        if terminated or truncated:
            break
    vec = gym.make_vec("LagDream-v0", num_envs=3, vectorization_mode="vector_entry_point", checkpoint=model, task=task)
    assert vec.unwrapped.task.name == task


def test_the_dream_refuses_an_unknown_task_naming_the_tasks(tiny) -> None:
    model, _ = tiny
    with pytest.raises(ValueError, match=r"unknown cartpole task 'nope'; expected one of \['balance', 'swingup'\]"):
        gym.make("LagDream-v0", checkpoint=model, task="nope")
    with pytest.raises(TypeError, match="task must be a task name"):
        gym.make("LagDream-v0", checkpoint=model, task=1)
    with pytest.raises(ValueError, match="unknown pendulum task 'balance'"):
        gym.make("LagDream-v0", task="balance")


def test_heads_of_a_model_with_one_output_per_task_are_picked_by_name() -> None:
    class PerTask:
        tasks = ("balance", "swingup")
        done_head = object()
        config = wm.ModelConfig(system="cartpole", latent_dim=4, dt=P.dt)

        def reward(self, z, u, *, task=None):
            return task

        def termination_logit(self, z, *, task=None):
            return task

    heads = task_heads(PerTask(), "swingup")
    assert heads.reward(None, None) == "swingup" and heads.termination_logit(None) == "swingup"
    assert task_heads(PerTask()).reward(None, None) == "balance"


def test_the_controllers_act_on_the_pixel_envs_through_a_model(tiny) -> None:
    """Both tasks' controllers build on a learned model and act on real frames (an untrained model:
    the actions are in the space, nothing more)."""
    model, _ = tiny
    for task, names in (("balance", ("lqr", "cem")), ("swingup", ("energy", "mppi-prior"))):
        env = gym.make(real_env_id("cartpole", task))
        for name in names:
            options = {"optimizer": control.CEM(samples=8, elites=2)} if name == "cem" else {}
            if name == "mppi-prior":
                options = {"optimizer": control.MPPI(samples=8, noise=3.0), "horizon": 4}
            ctrl = control.make_controller(name, model, task=task, action_space=env.action_space, **options)
            obs, _ = env.reset(seed=0)
            for t in range(3):
                action, _ = ctrl.predict(obs, episode_start=np.array([t == 0]))
                assert env.action_space.contains(action), (task, name, action)
                obs, *_ = env.step(action)


# --------------------------------------------------------------------------- lagnet plan / inspect


def test_plan_accepts_the_cartpole_and_its_task(tiny, tmp_path) -> None:
    _, path = tiny
    out = tmp_path / "plan"
    cli.main(["plan", "cartpole", "--task", "balance", "--checkpoint", path, "--controller", "lqr", "--episodes", "2",
              "--seed", "5", "--no-gif", "--out", str(out)])
    result = json.loads((out / "plan.json").read_text())
    assert result["task"] == "balance" and result["controller"] == "lqr" and len(result["returns"]) == 2
    assert result["options"]["task"] == "balance"
    env = gym.make("LagCartPolePixel-v0")
    again, _, _ = play_episode(env, control.make_controller("lqr", wm.load(path), task="balance"), 6)
    assert again == pytest.approx(result["returns"][1])  # episode i is seeded SEED + i


@pytest.mark.parametrize(
    "argv, message",
    [
        (["plan", "cartpole", "--task", "nope"], "--task: unknown cartpole task 'nope'; expected one of"),
        (["plan", "pendulum", "--task", "balance"], "unknown pendulum task 'balance'"),
        (["inspect", "cartpole", "--checkpoint", "pendulum", "--out", "x"], "not of the cartpole"),
    ],
)
def test_plan_and_inspect_of_the_cartpole_reject_bad_arguments(argv, message, capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert message in usage_error(argv, capsys)
    assert not any(tmp_path.iterdir())


def test_inspect_accepts_the_cartpole(tiny, tmp_path) -> None:
    _, path = tiny
    out = tmp_path / "inspect"
    cli.main(["inspect", "cartpole", "--checkpoint", path, "--configurations", "100", "--out", str(out)])
    report = json.loads((out / "inspect.json").read_text())
    assert report["gauge"]["joints"] == ["prismatic", "revolute"]
    assert report["gauge"]["error_units"] == ["m", "deg"]
    assert set(report["median_relative_error"]) == {"D", "V", "B"}
    assert (out / "inspect.png").stat().st_size > 0


def test_the_gauge_of_a_prismatic_joint_is_on_the_line() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, 500)
    sign, offset, err = inspection.joint_gauge(-x + 0.3 + rng.normal(0, 1e-3, 500), x, revolute=False)
    assert sign == -1.0 and offset == pytest.approx(0.3, abs=1e-3) and err < 2e-3
    theta = np.stack([x * 2, rng.uniform(-np.pi, np.pi, 500)], -1)
    revolute = np.array([False, True])
    s, c = np.array([-1.0, 1.0]), np.array([0.3, 2.0])
    q = inspection._to_model(theta, s, c, revolute)
    np.testing.assert_allclose(q[:, 0], 0.3 - theta[:, 0])  # on the line: never wrapped
    assert np.abs(q[:, 1]).max() <= np.pi
    np.testing.assert_allclose(inspection._to_true(q, s, c, revolute), theta, atol=1e-12)


def test_a_declared_goal_is_shown_to_the_controller_as_an_observation() -> None:
    """The cartpole's goal (the pole upright over the rail's centre) is where the chart puts that image:
    a cart's place on its rail is not the chart's origin, and the potential's maximum cannot say it.
    A task that declares no goal state keeps the potential's maximum."""
    from world_model.control.base import resolve_task

    model = wm.load_pretrained("cartpole")
    task = resolve_task("cartpole", "swingup", None)
    goal = control.task_goal(model, task)
    env = gym.make("LagCartPoleSwingupPixel-v0")
    obs, _ = env.reset(seed=0, options={"state": np.zeros(4)})
    with torch.no_grad():
        q = model.encode(torch.from_numpy(obs[None]))[0, :2]
    assert torch.allclose(goal.q, q, atol=1e-6)
    top = control.potential_maximum(model)
    assert abs(float(goal.q[1] - top.q[1])) < math.radians(3)  # the pole's upright agrees with V's maximum
    assert abs(float(goal.q[0] - top.q[0])) > 0.01  # while the rail's centre is not the chart's origin
    assert torch.equal(control.task_goal(model, task, pixels=False).q, top.q)  # the true state's encoder
    pendulum = wm.load_pretrained("pendulum")
    free = control.task_goal(pendulum, resolve_task("pendulum", None, None))
    assert torch.equal(free.q, control.potential_maximum(pendulum).q)
