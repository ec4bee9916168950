"""world_model.dream.termination: a dream of a task that declares its goal ends episodes by the task's
own rule on the states its latents stand for (the cartpole's learned head never saw a cart off the
rail); the states are the true ones within the chart's accuracy; the options are checked."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import lagnet_envs  # noqa: F401  (registers the ids)
import world_model as wm
from lagnet_envs.tasks import task_for
from world_model.dream.termination import DeclaredTermination, resolve_termination


@pytest.fixture(scope="module")
def cartpole() -> wm.LagNetViP:
    return wm.load_pretrained("cartpole")


@pytest.fixture(scope="module")
def declared(cartpole) -> DeclaredTermination:
    return DeclaredTermination(cartpole, task_for("cartpole", task="balance"))


STATES = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 0.1, 0.5, -0.3], [-1.5, -0.15, 0.0, 0.0], [1.9, 0.05, -0.2, 0.1]])


def encoded(model: wm.LagNetViP, states: np.ndarray) -> np.ndarray:
    """The shipped encoder's latents of real frames of ``states`` at rest."""
    env = gym.make("LagCartPolePixel-v0")
    out = []
    for s in states:
        obs, _ = env.reset(seed=0, options={"state": np.r_[s[:2], 0.0, 0.0]})
        with torch.no_grad():
            out.append(model.encode_window(torch.from_numpy(obs[None]))[0][0].numpy())
    return np.stack(out)


def test_the_latents_stand_for_the_true_states_and_end_where_the_task_does(cartpole, declared) -> None:
    states = declared.states(encoded(cartpole, STATES))
    np.testing.assert_allclose(states[:, 0], STATES[:, 0], atol=0.03)  # m: 1 cm median when measured
    np.testing.assert_allclose(states[:, 1], STATES[:, 1], atol=np.radians(2.5))
    z = encoded(cartpole, STATES[:1]).repeat(5, axis=0)
    z[:, 0] += np.array([0.0, 2.3, 2.5, -2.5, 0.0])  # the cart moved along the chart's x (metric)
    z[4, 1] += 0.3  # the pole 0.3 rad from upright: beyond 12 degrees
    assert declared(z).tolist() == [False, False, True, True, True]


@pytest.mark.parametrize("task", ["balance", "swingup"])
def test_the_cartpole_dream_ends_when_its_cart_leaves_the_rail(task) -> None:
    dream = gym.make("LagDream-v0", checkpoint="cartpole", task=task, obs_type="latent")
    learned = gym.make("LagDream-v0", checkpoint="cartpole", task=task, obs_type="latent", termination="learned")
    assert dream.unwrapped.core.declared is not None and dream.unwrapped.core.use_head  # "auto": either
    assert learned.unwrapped.core.declared is None and learned.unwrapped.core.use_head
    push = 1 if task == "balance" else np.array([1.0], np.float32)  # to the right, full force
    ends = {}
    for name, env in (("declared", dream), ("learned", learned)):
        env.reset(seed=3)
        core = env.unwrapped.core
        steps = 0
        while steps < 200:
            _, _, terminated, truncated, info = env.step(push)
            steps += 1
            if terminated or truncated:
                break
        ends[name] = steps
        if name == "declared":
            assert terminated and not info.get("diverged", False)
            state = core.declared.states(env.unwrapped.z)
            if task == "swingup":  # the swing-up ends only off the rail
                assert abs(state[0, 0]) > 2.4
    if task == "swingup":  # the learned head lets the cart run on past the rail's end
        assert ends["learned"] > ends["declared"]


def test_the_termination_option_is_checked(cartpole) -> None:
    pendulum = wm.load_pretrained("pendulum")
    assert resolve_termination("auto", pendulum, task_for("pendulum")) == (None, True)  # no goal state: the head
    assert resolve_termination("learned", cartpole, task_for("cartpole")) == (None, True)
    rule, head = resolve_termination("declared", cartpole, task_for("cartpole"))
    assert isinstance(rule, DeclaredTermination) and not head
    with pytest.raises(ValueError, match="needs a task that declares its goal_state"):
        resolve_termination("declared", pendulum, task_for("pendulum"))
    with pytest.raises(ValueError, match=r"termination must be one of \('auto', 'learned', 'declared', 'either'\)"):
        gym.make("LagDream-v0", checkpoint="cartpole", termination="head")


def test_auto_ends_when_either_the_head_or_the_rule_says_so(cartpole, declared) -> None:
    z = encoded(cartpole, STATES[:1]).repeat(3, axis=0).astype(np.float32)
    z[1, 1] += 0.19  # the pole 11 degrees from upright: the head ends it (at about 9), the rule does not (12)
    z[2, 0] += 2.6  # the cart off the rail, the pole upright: the rule ends it, the head does not
    ends = {}
    for termination in ("auto", "learned", "declared"):
        core = gym.make("LagDream-v0", checkpoint=cartpole, task="balance", obs_type="latent",
                        termination=termination).unwrapped.core
        ends[termination] = core.step(z, np.zeros((3, 2, 2), np.float32), np.zeros(3, np.float32))[3].tolist()
    assert ends["learned"] == [False, True, False]
    assert ends["declared"] == [False, False, True]
    assert ends["auto"] == [False, True, True]
