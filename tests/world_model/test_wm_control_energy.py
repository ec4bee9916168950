"""The energy swing-up's robustness to a learned Lagrangian's errors, and the frame stream that feeds
the controllers from pixels: the true cartpole with a potential that depends on the cart's place
(as a fit may leave it), and a tiny learned model on the pixel envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import lagnet_envs  # noqa: F401  (registers the ids)
import world_model as wm
from lagnet_envs import physics
from lagnet_envs.tasks import angle_normalize
from world_model.control import controllers as control
from world_model.control.analytic import AnalyticModel, state_encoder
from world_model.control.plan import real_env_id
from world_model.control.streaming import FrameStream

P = physics.params_for("cartpole")
OBSERVER = {"position_noise": 0.01, "acceleration_noise": 5.0}


def tilted_cartpole(c: float) -> AnalyticModel:
    """The true cartpole with ``- c x^4`` added to its potential (J, x in m): a potential that falls
    toward the rail's ends, flat at the centre (so the goal and the linearisation there are the
    true ones), as a learned one may be where the data did not pin it. The step stays the true one."""
    model = AnalyticModel("cartpole")
    true_potential = model.dynamics.potential

    def potential(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        v, dv = true_potential(q)
        x = q[:, 0]
        return v - c * x**4, dv - torch.stack([4 * c * x**3, torch.zeros_like(x)], dim=-1)

    model.dynamics.potential = potential
    return model


def swing_up(model: AnalyticModel, seed: int, **options) -> tuple[float, np.ndarray]:
    t = control.resolve_task("cartpole", "swingup")
    env = gym.make("LagCartPoleSwingup-v0")
    ctrl = control.make_controller("energy", model, task=t, action_space=env.action_space,
                                   encoder=state_encoder(t), observer=None, **options)
    obs, _ = env.reset(seed=seed)
    ctrl.reset(seed=seed)
    total, states = 0.0, []
    for k in range(500):
        action, _ = ctrl.predict(obs, episode_start=np.array([k == 0]))
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        states.append(info["state"])
        if terminated or truncated:
            break
    return total, np.array(states)


# --------------------------------------------------------------------------- the pumped energy's reading


def test_the_pumped_energy_is_read_at_the_goals_cart_place() -> None:
    """Far from the goal, the controller's input on the tilted model equals the true model's at every
    cart place (the tilt never read); read where the cart is, it differs (a low pumping gain: no input
    saturates)."""
    true, tilted = AnalyticModel("cartpole"), tilted_cartpole(0.05)
    z = torch.tensor([[-1.5, 2.0, -0.2, 3.0], [1.2, -2.5, 0.3, -2.0], [0.0, 3.0, 0.1, 1.0]], dtype=torch.float32)
    kw = {"task": "swingup", "encoder": state_encoder(control.resolve_task("cartpole", "swingup")),
          "observer": None, "gain": 3.0, "position_gain": 1.0, "velocity_gain": 1.0}
    reference = control.make_controller("energy", true, **kw).act(z)
    pinned = control.make_controller("energy", tilted, **kw).act(z)
    where = control.make_controller("energy", tilted, prismatic_at_goal=False, **kw).act(z)
    assert reference.abs().max() < P.max_force
    torch.testing.assert_close(pinned, reference, rtol=1e-5, atol=1e-5)
    assert (where[:2] - reference[:2]).abs().min() > 0.1  # the carts off centre are read otherwise
    torch.testing.assert_close(where[2], reference[2], rtol=1e-5, atol=1e-5)  # at the centre the tilt is 0


def test_a_potential_falling_toward_the_rails_ends_does_not_spoil_the_swing_up() -> None:
    """With the tilt read where the cart is, the pole's energy is misread on the swing's far side: the
    pump overshoots and the cart leaves the rail (observed: at step ~110, returns 26-27); read at the
    goal's cart place, the swing-up is the true model's (observed: 424-429, within 0.003 rad)."""
    tilted = tilted_cartpole(0.1)
    for seed in (0, 1):
        total, states = swing_up(tilted, seed)
        assert len(states) == 500 and total > 415, (seed, total)
        assert np.abs(angle_normalize(states[200:, 1])).max() < 0.05 and np.abs(states[:, 0]).max() < 2.0
    total, states = swing_up(tilted, 0, prismatic_at_goal=False)
    assert len(states) < 500 and abs(states[-1, 0]) > P.rail and total < 100, total


def test_prismatic_at_goal_changes_nothing_without_prismatic_joints() -> None:
    model = AnalyticModel("pendulum")
    z = torch.tensor([[2.0, 1.0], [-1.0, -3.0]])
    a, b = (control.make_controller("energy", model, encoder=state_encoder(control.resolve_task("pendulum")),
                                    prismatic_at_goal=pin).act(z) for pin in (True, False))
    torch.testing.assert_close(a, b)


# --------------------------------------------------------------------------- the frame stream


@pytest.fixture(scope="module")
def tiny() -> wm.LagNetViP:
    """An untrained cartpole joint model with one refinement step: the encoding's code paths, not its skill."""
    torch.manual_seed(0)
    config = wm.ModelConfig(system="cartpole", latent_dim=4, dt=P.dt, coordinates="angles", integrator="rk4",
                            hidden=8, head_hidden=8, velocity="fitted", refine=1)
    return wm.LagNetViP(config).eval()


def observations(seed: int, steps: int, task: str = "swingup") -> tuple[list[np.ndarray], list[np.ndarray]]:
    env = gym.make(real_env_id("cartpole", task))
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out, actions = [obs], []
    for _ in range(steps):
        a = rng.uniform(-1, 1, size=(1,)).astype(np.float32)
        obs, *_ = env.step(a)
        out.append(obs)
        actions.append(a)
    return out, actions


def whole(model: wm.LagNetViP, obs: np.ndarray, torques: torch.Tensor, *, fit: bool) -> torch.Tensor:
    """The latents of encoding every frame of ``obs`` (the class's method: past any patch on the instance)."""
    x = torch.from_numpy(obs).float() / 255.0
    with torch.no_grad():
        q, extra = type(model).encode_frames(model, x)
        return model.window_latents(q, extra, torques, fit=fit)[:, 0]


def test_a_frame_stream_encodes_each_frame_once_as_the_model_does(tiny, monkeypatch) -> None:
    """The configurations are those of encoding all three frames; the first observation gets the model's
    fitted velocity, a continuing one the backward difference; only the newest frame is encoded.
    (A frame encoded alone rounds apart from one in a batch by ~1e-7; velocities divide that by dt.)"""
    stream = FrameStream(tiny)
    frames_seen = []
    encode = tiny.encode_frames
    monkeypatch.setattr(tiny, "encode_frames", lambda x, **kw: (frames_seen.append(x.shape[1]), encode(x, **kw))[1])
    obs, _ = observations(0, 4)
    torques = torch.zeros(1, 2, 1)
    for t, o in enumerate(obs):
        z = stream(o[None], torques)
        expected = whole(tiny, o[None], torques, fit=t == 0)
        torch.testing.assert_close(z[:, :2], expected[:, :2], rtol=0, atol=1e-5)
        torch.testing.assert_close(z[:, 2:], expected[:, 2:], rtol=0, atol=1e-4)
    assert frames_seen == [3, 1, 1, 1, 1]
    fitted, plain = (whole(tiny, obs[1][None], torques, fit=fit) for fit in (True, False))
    assert (fitted[:, 2:] - plain[:, 2:]).abs().max() > 2e-3  # the two velocities differ: the test can tell


def test_a_frame_stream_restarts_rows_that_do_not_continue(tiny) -> None:
    """Per row: a reset (``reset(rows)``) or frames that do not follow the previous ones are encoded
    whole; another batch size restarts every row."""
    a, _ = observations(0, 3)
    b, _ = observations(1, 3)
    stream = FrameStream(tiny)
    torques = torch.zeros(2, 2, 1)
    stream(np.stack([a[0], b[0]]), torques)
    assert stream.continuing(np.stack([a[1], b[1]])).tolist() == [True, True]
    assert stream.continuing(np.stack([a[1], b[2]])).tolist() == [True, False]  # a skipped frame
    assert stream.continuing(a[1][None]).tolist() == [False]  # another batch size
    stream.reset(np.array([0]))
    assert stream.continuing(np.stack([a[1], b[1]])).tolist() == [False, True]
    z = stream(np.stack([a[1], b[1]]), torques)
    torch.testing.assert_close(z[0], whole(tiny, a[1][None], torques[:1], fit=True)[0], rtol=0, atol=1e-4)
    torch.testing.assert_close(z[1], whole(tiny, b[1][None], torques[:1], fit=False)[0], rtol=0, atol=1e-4)
    stream.reset()
    assert stream.continuing(np.stack([a[2], b[2]])).tolist() == [False, False]


def test_the_controllers_behind_an_observer_read_the_stream(tiny) -> None:
    """LQR and energy controllers on pixels with an observer encode through a frame stream and act as
    with the model's whole encoding (the observer reads the configurations only); without an observer
    they keep the model's encoder."""
    obs, _ = observations(2, 12)
    for name in ("lqr", "energy"):
        ctrl = control.make_controller(name, tiny, task="swingup", observer=OBSERVER)
        plain = control.make_controller(name, tiny, task="swingup", observer=OBSERVER)
        plain.encoder, plain.stream = plain._encode_pixels, None
        assert isinstance(ctrl.stream, FrameStream) and ctrl.encoder is ctrl.stream
        for t, o in enumerate(obs):
            start = np.array([t == 0])
            a, _ = ctrl.predict(o, episode_start=start)
            b, _ = plain.predict(o, episode_start=start)
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
        assert control.make_controller(name, tiny, task="swingup", observer=None).stream is None


def test_a_frame_stream_fits_continuations_and_refines_as_told(tiny) -> None:
    """``fit_continuations``: every step gets the model's fitted velocity; ``refine=0``: the encoder's own
    configurations, unrefined (the tiny model refines once by default)."""
    obs, _ = observations(3, 2)
    torques = torch.zeros(1, 2, 1)
    fitting = FrameStream(tiny, fit_continuations=True)
    for o in obs:
        z = fitting(o[None], torques)
    torch.testing.assert_close(z, whole(tiny, obs[-1][None], torques, fit=True), rtol=0, atol=1e-4)
    raw = FrameStream(tiny, refine=0)(obs[0][None], torques)
    with torch.no_grad():
        q, _ = tiny.encode_frames(torch.from_numpy(obs[0][None]).float() / 255.0, refine=False)
        refined, _ = tiny.encode_frames(torch.from_numpy(obs[0][None]).float() / 255.0)
    torch.testing.assert_close(raw[:, :2], q[:, -1], rtol=0, atol=1e-6)
    assert (refined[:, -1] - q[:, -1]).abs().max() > 1e-4  # refinement moves it: the test can tell
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="refine"):
            FrameStream(tiny, refine=bad)


def test_a_frame_stream_needs_per_frame_coordinates() -> None:
    config = wm.ModelConfig(system="cartpole", latent_dim=4, dt=P.dt, hidden=8, head_hidden=8)
    with pytest.raises(TypeError, match="per-frame joint coordinates"):
        FrameStream(wm.LagNetViP(config))
    with pytest.raises(ValueError, match="batch of observations"):
        FrameStream(AnalyticModel("cartpole"))(np.zeros((3, 32, 32), np.uint8), torch.zeros(1, 2, 1))
