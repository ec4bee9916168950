"""A new system is one declaration: a mass on a spring along a rail, declared in this file only.

Nothing else in the package is touched: registering the declaration gives gym ids (pixels and
state) that gymnasium's and SB3's checkers accept, a native vector env, frames that show the
block, and datasets; its physics is checked against the Euler-Lagrange equations of its own
D, V, B as every system's is.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest
from envs_testutil import euler_lagrange_acceleration
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from lagnet_envs import datasets, physics, render, systems
from lagnet_envs.physics import PRISMATIC, Params
from lagnet_envs.systems import Anchor, Body, Joint, System, UniformStarts
from lagnet_envs.tasks import Task, tolerance

# --------------------------------------------------------------------------- the declaration


@dataclass(frozen=True)
class SpringParams(Params):
    """A block of mass ``m`` on a frictionless rail, held at ``x = 0`` by a spring of stiffness ``k``."""

    m: float = 1.0
    k: float = 4.0
    dt: float = 0.05
    max_force: float = 2.0
    rail: float = 2.0  # the drawn rail's half-length, and the episode's bound on |x| (m)
    substeps: int = 1

    @property
    def reach(self) -> float:
        return self.rail

    @property
    def max_input(self) -> float:
        return self.max_force

    @functools.cached_property
    def coefficients(self) -> tuple[float, float]:
        return self.m, self.k


def rates(s, u, c, xp=np):
    x, xd = s
    m, k = c
    return [xd, (u - k * x) / m]


def kinematics(s, p, xp=np):
    return [(0.0, 0.0), (s[0], 0.0)]


def bodies(p: SpringParams, arm_width: float) -> tuple[Body, ...]:
    half = 0.15 * p.rail
    return (
        Body("block", Anchor(1, (-half, 0.0)), Anchor(1, (half, 0.0)), width=0.25 * p.rail, joint=0),
        Body("rail", Anchor(None, (-p.rail, 0.0)), Anchor(None, (p.rail, 0.0)), width=0.05 * p.rail, level=0.3),
    )


@dataclass(frozen=True)
class HoldTask(Task):
    """Keep the block near the spring's rest with a force; the episode ends if it leaves the rail.

    ## Description
    A block on a spring along a rail (the test's toy system).

    ## Action Space
    ``Box(-2, 2, (1,), float32)``: the force on the block (N).

    ## Rewards
    ``tolerance(x, margin=rail)``, in ``(0, 1]``.

    ## Starting State
    ``x, x_dot ~ U(-0.5, 0.5)``.

    ## Episode End
    Terminated when ``|x| > rail``; truncated after 100 steps.

    ## Version History
    * v0: initial version.
    """

    params: SpringParams = SpringParams()
    name = "hold"
    env_ids = ("LagSpringPixel-v0", "LagSpring-v0")
    episode_steps = 100
    terminates = True

    @property
    def reward_range(self) -> tuple[float, float]:
        return 0.0, 1.0

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-0.5, 0.5, size=(2,))

    def reward(self, state, torque, next_state):
        return tolerance(next_state[..., 0], margin=self.params.rail)

    def terminated(self, state):
        return np.abs(state[..., 0]) > self.params.rail


SPRING = systems.register(
    System(
        name="spring",
        params=SpringParams,
        joints=(Joint("x", PRISMATIC),),
        rates=rates,
        mass_matrix=lambda q, p: np.full(q.shape[:-1] + (1, 1), p.m),
        potential=lambda q, p: 0.5 * p.k * q[..., 0] ** 2,
        input_matrix=lambda q, p: np.ones(q.shape[:-1] + (1, 1)),
        kinematics=kinematics,
        bodies=bodies,
        extent=lambda p, arm_width: 1.25 * p.rail,
        tasks=(HoldTask,),
        wide=UniformStarts((1.5, 2.0)),
        default_size=(16, 5),
    )
)

CHECKER_WARNINGS = [
    "ignore:.*symmetric and normalized.*:UserWarning",
    "ignore:.*Box observation space (minimum|maximum) value is.*infinity.*:UserWarning",
    "ignore:.*minimal resolution for an image is 36x36.*:UserWarning",
]

# --------------------------------------------------------------------------- what it gets


def test_registered() -> None:
    assert systems.get("spring") is SPRING and "spring" in systems.names()
    assert physics.params_for("spring", k=9.0).k == 9.0
    assert {"LagSpringPixel-v0", "LagSpring-v0"} <= set(gym.registry)
    assert gym.spec("LagSpring-v0").max_episode_steps == 100
    systems.register(SPRING)  # again: nothing happens


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
@pytest.mark.parametrize("env_id", ["LagSpringPixel-v0", "LagSpring-v0"])
def test_make_and_both_checkers(env_id: str) -> None:
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(gym.make(env_id), warn=True)
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space and info["state"].shape == (2,)
    if env_id == "LagSpringPixel-v0":
        assert obs.shape == (3, 32, 32) and obs.dtype == np.uint8
    else:
        np.testing.assert_array_equal(obs, info["state"].astype(np.float32))  # a prismatic joint: x as it is
    assert type(env.unwrapped).__name__ == env_id.split("-v")[0] + "Env"
    assert "## Observation Space" in type(env.unwrapped).__doc__


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
def test_rgb_array_and_the_block_in_view() -> None:
    env = gym.make("LagSpringPixel-v0", render_mode="rgb_array", render_size=64)
    check_env(env.unwrapped, skip_render_check=False)
    env.reset(seed=0, options={"state": np.array([1.0, 0.0])})
    frame = env.render()
    assert frame.shape == (64, 64, 3)
    # the block (full brightness) lies right of the centre, the rail (dim) spans the frame's middle
    gray = frame[..., 0]
    cols = np.flatnonzero(gray.max(0) == 255)
    assert cols.min() > 32 and gray[32].max() == 255 and 0 < gray[32, 10] < 255 and gray[32, 2] == 0


def test_vector_env_reproduces_single_envs() -> None:
    venv = gym.make_vec("LagSpringPixel-v0", num_envs=3, vectorization_mode="vector_entry_point", max_episode_steps=7)
    envs = [gym.make("LagSpringPixel-v0", max_episode_steps=7) for _ in range(3)]
    obs, _ = venv.reset(seed=4)
    for i, env in enumerate(envs):
        np.testing.assert_array_equal(obs[i], env.reset(seed=4 + i)[0])
    actions = np.linspace(-1.0, 1.0, 3, dtype=np.float32)[:, None]
    for _ in range(5):
        obs, reward, *_ = venv.step(actions)
        for i, env in enumerate(envs):
            o, r, *_ = env.step(actions[i])
            np.testing.assert_array_equal(obs[i], o)
            assert reward[i] == r


def test_dataset() -> None:
    d = datasets.generate("spring", policy="random", seed=0)  # the declared default size
    assert (len(d), d.horizon) == (16, 5) and d.obs.shape == (16, 5, 3, 32, 32) and d.states.shape == (16, 5, 2)
    assert np.abs(d.states[:, 0]).max(0).tolist() <= [1.5, 2.0]  # the declared wide starts
    assert np.abs(d.actions).max() <= 2.0 and len(np.unique(d.actions)) > 10
    env = gym.make("LagSpringPixel-v0").unwrapped
    obs, _ = env.reset(options={"state": d.states[0, 0]})
    np.testing.assert_array_equal(obs, d.obs[0, 0])
    for t in range(d.horizon - 1):
        obs, reward, *_ = env.step(d.actions[0, t])
        np.testing.assert_array_equal(obs, d.obs[0, t + 1])
        assert np.float32(reward) == d.rewards[0, t]


def test_physics_is_its_lagrangian() -> None:
    """The rates are the Euler-Lagrange equations of the declared D, V, B; the energy of the free
    motion is conserved; the frames follow the kinematics."""
    p = SpringParams()
    rng = np.random.default_rng(0)
    for s in rng.uniform(-2, 2, (20, 2)):
        u = rng.uniform(-2, 2)
        f = physics.derivative(s, u, p)
        np.testing.assert_allclose(f[1:], euler_lagrange_acceleration(s, u, p), rtol=2e-8, atol=2e-8)
    traj = physics.rollout(np.array([[1.0, 0.0]]), np.zeros((1, 200)), p)[0]
    e = physics.energy(traj, p)
    assert np.abs(e - e[0]).max() < 1e-4 * e[0]
    seg = systems.body_segments(SPRING, np.array([0.7, 0.0]), p, arm_width=0.25)
    np.testing.assert_allclose(seg[0], [[0.4, 0.0], [1.0, 0.0]])  # the block about x = 0.7
    img = render.draw(np.array([0.7, 0.0]), p, size=32, arm_width=0.25)
    assert img.max() == 255


# --------------------------------------------------------------------------- the world model's half
# The same declaration, nothing else: a tiny model trained through the one trainer with a config of
# no preset, its dream through both checkers, and `lagnet plan` and `lagnet inspect` on it.


def tiny_spring_config():
    from world_model.model.config import Config, DataConfig, ModelConfig, TrainConfig

    model = ModelConfig(system="spring", coordinates="angles", latent_dim=2, dt=SpringParams().dt, integrator="rk4",
                        hidden=16, head_hidden=8, termination_head=True)
    return Config("tiny-spring", model, DataConfig(40, 4, "random"),
                  TrainConfig(epochs=2, batch_size=8, warmup_epochs=1, dynamics_warmup_epochs=1))


@pytest.fixture(scope="module")
def spring_checkpoint(tmp_path_factory: pytest.TempPathFactory):
    import torch

    from world_model.training import train

    torch.set_num_threads(1)
    result = train(tiny_spring_config(), tmp_path_factory.mktemp("spring"), progress=False)
    return result.checkpoint


def test_a_tiny_model_trains_and_round_trips(spring_checkpoint) -> None:
    import torch

    import world_model as wm

    model = wm.load(spring_checkpoint)
    c = model.config
    assert (c.system, c.q_dim, c.latent_dim) == ("spring", 1, 2)
    assert model.observation_dim == 2  # a prismatic joint: (x, x_dot), no (cos, sin)
    obs = torch.from_numpy(np.array(datasets.generate("spring", 4, 2, policy="random", seed=1).obs[:, 0]))
    z = model.encode(obs)
    assert z.shape == (4, 2) and torch.isfinite(z).all()
    assert model.predict(obs, torch.zeros(4, 3, 1)).shape == (4, 4, 3, 32, 32)


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
@pytest.mark.parametrize("obs_type", ["pixels", "latent"])
def test_its_dream_passes_both_checkers(spring_checkpoint, obs_type: str) -> None:
    dream = gym.make("LagDream-v0", checkpoint=str(spring_checkpoint), obs_type=obs_type)
    check_env(dream.unwrapped, skip_render_check=True)
    sb3_check_env(gym.make("LagDream-v0", checkpoint=str(spring_checkpoint), obs_type=obs_type), warn=True)
    assert dream.action_space == gym.make("LagSpringPixel-v0").action_space
    assert dream.unwrapped.max_episode_steps == 100  # the task's
    obs, info = dream.reset(seed=0)
    assert info["real_state"].shape == (2,)
    _, reward, *_ = dream.step(dream.action_space.sample())
    assert 0.0 <= reward <= 1.0  # the task's reward range


def test_plan_and_inspect_on_it(spring_checkpoint, tmp_path) -> None:
    import json

    from world_model.cli import commands as cli

    out = tmp_path / "plan"
    assert cli.main(["plan", "spring", "--checkpoint", str(spring_checkpoint), "--episodes", "1", "--no-gif",
                     "--out", str(out)]) == 0
    plan = json.loads((out / "plan.json").read_text())
    assert plan["task"] == "hold" and plan["controller"] == "mppi"  # no measured default: the Box planner
    assert len(plan["returns"]) == 1 and 0.0 <= plan["returns"][0] <= 100.0
    out = tmp_path / "inspect"
    assert cli.main(["inspect", "spring", "--checkpoint", str(spring_checkpoint), "--configurations", "100",
                     "--out", str(out)]) == 0
    report = json.loads((out / "inspect.json").read_text())
    assert set(report["median_relative_error"]) == {"D", "V", "B"}
    assert report["gauge"]["error_units"] == ["m"]
