"""lagnet_envs.systems: the registry, the declarations' consistency, and the old names derived from it."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from envs_testutil import SYSTEMS

import lagnet_envs
from lagnet_envs import datasets, envs, physics, render, systems, tasks, vector
from lagnet_envs.systems import Anchor, Body, Joint, System, UniformStarts
from lagnet_envs.systems.pendulum import PendulumParams, PendulumTask

# --------------------------------------------------------------------------- the registry


def test_lookups() -> None:
    assert set(SYSTEMS) >= {"pendulum", "acrobot", "cartpole"}
    assert systems.names()[:3] == ("pendulum", "acrobot", "cartpole")
    for name in SYSTEMS:
        system = systems.get(name)
        assert system.name == name and systems.of(system.params()) is system
        assert system.q_dim == len(system.joints) and system.state_dim == 2 * system.q_dim
    with pytest.raises(ValueError, match=r"unknown system 'segway'; expected one of \['acrobot', 'cartpole', "):
        systems.get("segway")
    with pytest.raises(TypeError, match=r"int is not the parameter class of a registered system"):
        systems.of(3)
    with pytest.raises(ValueError, match=r"unknown cartpole task 'juggle'; expected one of \['balance', 'swingup'\]"):
        systems.get("cartpole").task("juggle")
    assert systems.get("cartpole").task() is systems.get("cartpole").tasks[0]
    with pytest.raises(ValueError, match=r"unknown environment id 'LagSegway-v0'"):
        systems.env_spec("LagSegway-v0")


def test_every_task_id_is_registered_from_the_declaration(system: str) -> None:
    for task in systems.get(system).tasks:
        for pixels, env_id in zip((True, False), task.env_ids, strict=True):
            spec, gym_spec = systems.env_spec(env_id), gym.spec(env_id)
            assert (spec.system, spec.task, spec.pixels) == (system, task.name, pixels)
            assert gym_spec.max_episode_steps == task.episode_steps
            assert gym_spec.entry_point == f"lagnet_envs.envs:{spec.class_name}"
            assert gym_spec.vector_entry_point == f"lagnet_envs.vector:{spec.vector_name}"
            cls = getattr(envs, spec.class_name)
            assert cls is getattr(lagnet_envs, spec.class_name) is envs.env_class(env_id)  # made once
            assert issubclass(cls, envs.LagEnv) and cls.__module__ == "lagnet_envs.envs"
            assert "## Action Space" in cls.__doc__ and "## Arguments" in cls.__doc__
            assert callable(getattr(vector, spec.vector_name))


def test_the_public_env_classes_keep_their_names() -> None:
    names = ("LagPendulumPixelEnv", "LagPendulumEnv", "LagAcrobotPixelEnv", "LagAcrobotEnv", "LagCartPolePixelEnv",
             "LagCartPoleEnv", "LagCartPoleSwingupPixelEnv", "LagCartPoleSwingupEnv")  # fmt: skip
    for name in names:
        assert name in lagnet_envs.__all__ and isinstance(getattr(lagnet_envs, name)(), envs.LagEnv)
    assert isinstance(lagnet_envs.LagCartPoleSwingupEnv().task, systems.get("cartpole").task("swingup"))
    with pytest.raises(AttributeError, match="has no attribute 'LagSegwayEnv'"):
        envs.LagSegwayEnv  # noqa: B018


def test_register_refuses_clashes() -> None:
    pendulum = systems.get("pendulum")
    assert systems.register(pendulum) is pendulum  # the same declaration again: nothing happens
    with pytest.raises(ValueError, match=r"a system called 'pendulum' is registered already"):
        systems.register(dataclasses.replace(pendulum))
    with pytest.raises(ValueError, match=r"PendulumParams is the parameter class of 'pendulum'"):
        systems.register(dataclasses.replace(pendulum, name="pendulum2"))

    @dataclasses.dataclass(frozen=True)
    class OtherParams(PendulumParams):
        pass

    with pytest.raises(ValueError, match=r"the env id 'LagPendulumPixel-v0' of 'pendulum3' is registered already"):
        systems.register(dataclasses.replace(pendulum, name="pendulum3", params=OtherParams))
    with pytest.raises(TypeError, match=r"register\(\) takes a lagnet_envs.systems.System, got dict"):
        systems.register({})
    assert "pendulum3" not in systems.names()


@pytest.mark.parametrize(
    ("edit", "error", "match"),
    [
        ({"name": "two words"}, ValueError, r"System.name must be an identifier string"),
        ({"params": dict}, TypeError, r"System.params must be a frozen dataclass subclassing"),
        ({"joints": ()}, TypeError, r"System.joints must be a non-empty tuple of Joint"),
        ({"rates": None}, TypeError, r"System.rates must be callable"),
        ({"tasks": (int,)}, TypeError, r"System.tasks must be a non-empty tuple of Task subclasses"),
        ({"tasks": (PendulumTask, PendulumTask)}, ValueError, r"must have distinct names"),
        ({"wide": UniformStarts((1.0,))}, TypeError, r"System.wide must be UniformStarts with 2 half-ranges"),
        ({"default_size": (10, 1)}, ValueError, r"System.default_size must be \(num_trajectories >= 1, horizon >= 2\)"),
        ({"collection_policy": "greedy"}, ValueError, r"collection_policy must be one of \('zero', 'random'\)"),
    ],
)
def test_declarations_are_checked(edit: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        dataclasses.replace(systems.get("pendulum"), **edit)


def test_joints_are_revolute_or_prismatic() -> None:
    assert Joint("x", "prismatic").unit == "m" and Joint("theta", "revolute").unit == "rad"
    with pytest.raises(ValueError, match=r"Joint.kind must be 'revolute' or 'prismatic', got 'ball'"):
        Joint("q", "ball")


# --------------------------------------------------------------------------- each declaration


def test_bodies_follow_the_kinematics(system: str) -> None:
    """Each moving body's segment (for a decoder) is where the renderer draws it: a frame drawn from
    the bodies' segments alone, one capsule each, matches the environment's frame to one gray level."""
    decl = systems.get(system)
    params = decl.params()
    states = decl.wide.sample(np.random.default_rng(0), 50)
    segments = systems.body_segments(decl, states, params, arm_width=0.25)  # (50, n_bodies, 2, 2)
    bodies = decl.bodies(params, 0.25)
    assert segments.shape == (50, len(bodies), 2, 2)
    extent = decl.extent(params, 0.25)
    frames = render.draw(states, params, size=32, arm_width=0.25)
    alone = [render.rasterize(segments[:, b], size=32, width=body.width, extent=extent, level=body.level)
             for b, body in enumerate(bodies)]  # fmt: skip
    assert np.abs(np.max(alone, axis=0).astype(int) - frames).max() <= 1
    lengths = np.linalg.norm(segments[:, :, 1] - segments[:, :, 0], axis=-1)  # (50, n_bodies): rigid bodies
    np.testing.assert_allclose(lengths, np.broadcast_to(decl.body_lengths(params, 0.25), lengths.shape), atol=1e-12)
    for b, body in enumerate(bodies):
        assert body.static == (body.joint is None)  # a moving body names the joint that moves it
        if body.parent is not None:
            assert 0 <= body.parent < len(bodies) and not bodies[body.parent].static
        if body.joint is not None:
            assert 0 <= body.joint < decl.q_dim
            moved = states.copy()
            moved[:, body.joint] += 0.1
            after = systems.body_segments(decl, moved, params, arm_width=0.25)[:, b]
            assert not np.allclose(after, segments[:, b])  # its joint moves it


def test_reward_ranges_and_terminations_hold(system: str) -> None:
    """Over random transitions of the wide starts under random inputs, every reward lies in the task's
    declared range and above its floor at the sample's largest speed (attained by the pendulum's), and a
    task that does not terminate never does."""
    decl = systems.get(system)
    rng = np.random.default_rng(0)
    for cls in decl.tasks:
        for continuous in (True, False) if cls.discrete_ok else (True,):
            task = tasks.task_for(system, task=cls.name, continuous=continuous)
            lo, hi = task.reward_range
            assert lo <= hi
            s = decl.wide.sample(rng, 2000)
            s[:len(s) // 2, decl.q_dim:] *= 3.0  # faster than any start: the physics reaches it
            speed = float(np.abs(s[:, decl.q_dim:]).max())
            floor = task.reward_floor(speed)
            assert lo <= floor <= hi
            action = np.stack([task.action_space().sample() for _ in range(len(s))])
            u = task.torque(action, batch=(len(s),))
            nxt = physics.rk4_step(s, u, task.params)
            r = task.reward(s, u, nxt)
            assert np.all((r >= floor) & (r <= hi)), (cls.name, r.min(), r.max(), floor, hi)
            if system == "pendulum":  # the floor is the real reward at the worst state of that speed
                worst = np.array([[-np.pi, speed]])
                assert task.reward(worst, np.array([task.params.max_input]), worst)[0] == floor
            if not task.terminates:
                assert not task.terminated(nxt).any()


def test_reward_ranges_are_the_references() -> None:
    assert PendulumTask().reward_range == (-np.inf, 0.0)  # no velocity clipping: unbounded below
    assert PendulumTask().reward_floor(8.0) == pytest.approx(-16.2736044)  # Pendulum-v1's range, at its speed
    assert tasks.task_for("acrobot").reward_floor(1e6) == -1.0  # a bounded reward: its range's lower end
    for bad in (-1.0, np.inf, np.nan, "8", True):
        with pytest.raises(ValueError, match="max_speed"):
            PendulumTask().reward_floor(bad)
    assert tasks.task_for("acrobot").reward_range == (-1.0, 0.0)
    assert tasks.task_for("cartpole").reward_range == (1.0, 1.0)
    assert tasks.task_for("cartpole", task="swingup").reward_range == (0.0, 1.0)


def test_collection_policies_are_declared(system: str) -> None:
    decl = systems.get(system)
    assert decl.collection_policy in datasets.POLICIES
    d = datasets.generate(system, 4, 3, policy=decl.collection_policy, seed=0)
    assert d.meta["policy"] == decl.collection_policy and np.all(np.isfinite(d.states))


# --------------------------------------------------------------------------- the old names


def test_old_tables_are_views_of_the_registry() -> None:
    for name in SYSTEMS:
        decl = systems.get(name)
        assert physics.SYSTEMS[name] is decl.params
        assert lagnet_envs.EPISODE_STEPS[name] == tasks.EPISODE_STEPS[name] == decl.tasks[0].episode_steps
        assert datasets.DEFAULT_SIZES[name] == decl.default_size
        assert list(tasks.TASKS[name].values()) == list(decl.tasks)
    assert set(physics.SYSTEMS) == set(systems.names())
    assert tuple(lagnet_envs.ENV_IDS) == systems.env_ids() and lagnet_envs.ENV_IDS == systems.env_ids()
    assert "centred" in datasets.POLICIES and datasets.POLICIES[:2] == ("zero", "random")


def test_names_that_moved_into_the_declarations() -> None:
    """What world_model (and users) imported from physics, tasks and render still resolves."""
    from lagnet_envs.systems import acrobot, cartpole, pendulum

    assert physics.PendulumParams is pendulum.PendulumParams and physics.CartPoleParams is cartpole.CartPoleParams
    assert physics.AcrobotParams is acrobot.AcrobotParams and physics.cartpole_rates is cartpole.cartpole_rates
    assert tasks.pendulum_reward is pendulum.pendulum_reward and tasks.THETA_THRESHOLD == cartpole.THETA_THRESHOLD
    assert tasks.CartPoleSwingupTask is cartpole.CartPoleSwingupTask
    assert render.CARTPOLE_SCENE is cartpole.CARTPOLE_SCENE and render.cartpole_extent is cartpole.cartpole_extent
    from lagnet_envs.physics import PendulumParams as P  # noqa: N817

    assert P is pendulum.PendulumParams
    for module in (physics, tasks, render):
        with pytest.raises(AttributeError, match=r"has no attribute 'nothing_here'"):
            module.nothing_here  # noqa: B018
    # the generic names world_model uses
    for name in ("params_for", "SYSTEMS", "mass_matrix", "potential", "input_matrix", "energy", "positions",
                 "derivative", "rk4_step", "Params"):  # fmt: skip
        assert hasattr(physics, name)
    assert callable(tasks.task_for) and callable(render.to_rgb) and callable(vector.final_obs_array)
    assert callable(datasets.generate) and envs.LagEnv and vector.LagVectorEnv


def test_params_know_their_declaration(system: str) -> None:
    params = systems.get(system).params()
    assert params.declaration is systems.get(system) and params.name == system
    assert params.joints == tuple(j.kind for j in systems.get(system).joints)
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.dt = 1.0  # type: ignore[misc]


def test_bodies_are_checked() -> None:
    with pytest.raises(ValueError, match=r"body 'rod' has one end on the world and one on the kinematics"):
        Body("rod", Anchor(None), Anchor(1), width=0.1)
    with pytest.raises(ValueError, match=r"body 'rod': width must be a finite number > 0 \(m\), got 0"):
        Body("rod", Anchor(0), Anchor(1), width=0)
    with pytest.raises(ValueError, match=r"body 'rod': level must be in \(0, 1\], got 2"):
        Body("rod", Anchor(0), Anchor(1), width=0.1, level=2)

    @dataclasses.dataclass(frozen=True)
    class OtherParams(PendulumParams):
        pass

    pendulum = systems.get("pendulum")
    for bodies, match in (
        ((Body("rod", Anchor(0), Anchor(5), width=0.1),), r"body 'rod' of the other is anchored to point 5"),
        ((Body("rod", Anchor(0), Anchor(1), width=0.1, joint=3),), r"body 'rod' of the other names joint 3"),
        ((Body("rail", Anchor(None), Anchor(None, (1.0, 0.0)), width=0.1),), r"the other declares no moving body"),
    ):
        decl = dataclasses.replace(pendulum, name="other", params=OtherParams, bodies=lambda p, w, b=bodies: b)
        with pytest.raises(ValueError, match=match):
            systems.register(decl)
    assert "other" not in systems.names() and System
