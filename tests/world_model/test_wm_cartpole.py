"""The cartpole world model: a chain of a prismatic joint (the cart) and a revolute one (the pole).

The joint codec (positions never wrapped, angles wrapped, features per joint kind), the decoder's
metric slide, the Euler-Lagrange module with the analytic cartpole Lagrangian against
lagnet_envs' rates, the heads per task, a tiny training and a checkpoint round trip.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from wm_testutil import analytic_dynamics, state_dicts_equal, torch_mass_matrix, torch_potential

import world_model as wm
from lagnet_envs import datasets, envs, physics
from lagnet_envs.tasks import THETA_THRESHOLD, task_for
from world_model.model.autoencoder import CoordinateDecoder
from world_model.model.config import DECODERS, VELOCITIES, ConfigError, preset
from world_model.model.joints import joint_layout
from world_model.model.lagnetvip import Batch, LagNetViP
from world_model.model.lagrangian import _features, configuration_features, wrap_joints
from world_model.training.data import TensorData, task_targets
from world_model.training.trainer import evaluate_losses, train

PARAMS = physics.params_for("cartpole")
TINY = preset("tiny-cartpole")


def cartpole_states(n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 4)``: x in +-2 m, theta on the circle, x_dot in +-3 m/s, theta_dot in +-8 rad/s."""
    return rng.uniform(-1, 1, (n, 4)) * np.array([2.0, np.pi, 3.0, 8.0])


def analytic_model() -> LagNetViP:
    """A tiny cartpole joint model (float64) whose dynamics are the true ``D``, ``V``, ``B``."""
    model = LagNetViP(TINY.model).double()
    model.dynamics = analytic_dynamics("cartpole")[0]
    return model


# --------------------------------------------------------------------------- the true Lagrangian


def test_torch_cartpole_lagrangian_is_the_physics_one() -> None:
    """The torch transcriptions are lagnet_envs.physics' D(q) and V(q) (to 1e-12)."""
    q = cartpole_states(64, np.random.default_rng(0))[:, :2]
    tq = torch.from_numpy(q)
    np.testing.assert_allclose(torch_mass_matrix(tq, PARAMS).numpy(), physics.mass_matrix(q, PARAMS), atol=1e-12)
    np.testing.assert_allclose(torch_potential(tq, PARAMS).numpy(), physics.potential(q, PARAMS), atol=1e-12)


def test_euler_lagrange_with_the_analytic_cartpole_gives_its_rates() -> None:
    """The Euler-Lagrange module with the analytic D, V and B = (1, 0) reproduces CartPole-v1's
    rates (lagnet_envs.physics.derivative) within 1e-10 (accelerations up to ~200 m/s^2, rad/s^2)."""
    dyn, _ = analytic_dynamics("cartpole")
    rng = np.random.default_rng(1)
    state = cartpole_states(256, rng)
    u = rng.uniform(-10, 10, 256)
    got = dyn(torch.from_numpy(state), torch.from_numpy(u)[:, None]).numpy()
    np.testing.assert_allclose(got, physics.derivative(state, u, PARAMS), rtol=0, atol=1e-10)


def test_joint_model_steps_wrap_the_angle_and_never_the_position() -> None:
    """From the pole next to +-pi, spinning fast, and the cart beyond x = pi m: each RK4 step of
    the joint model equals the environment's (1e-9), theta modulo 2 pi and in [-pi, pi), x as it is."""
    model = analytic_model()
    state = np.array([[3.5, np.pi - 1e-3, 1.0, 6.0], [-3.5, -np.pi + 1e-3, -1.0, -6.0],
                      [0.0, 3.0, 0.0, 8.0], [1.0, -3.0, 2.0, -8.0]])
    z = torch.from_numpy(state.copy())
    rng = np.random.default_rng(2)
    for _ in range(40):
        u = rng.uniform(-10, 10, 4)
        z = model.step(z, torch.from_numpy(u)[:, None])
        state = physics.rk4_step(state, u, PARAMS)
        assert (z[:, 1] >= -np.pi).all() and (z[:, 1] < np.pi).all()
        np.testing.assert_allclose(np.angle(np.exp(1j * (z[:, 1].numpy() - state[:, 1]))), 0, atol=1e-9)
        np.testing.assert_allclose(z[:, [0, 2, 3]].numpy(), state[:, [0, 2, 3]], atol=1e-9)
    assert np.abs(state[:, 0]).max() > np.pi  # a position beyond pi m stayed unwrapped


# --------------------------------------------------------------------------- features and wrapping


def test_features_per_joint_kind_and_their_derivatives() -> None:
    """(x, cos theta, sin theta) for (prismatic, revolute), and dx/dq from _features equals autograd's."""
    q = torch.tensor([[0.7, 0.3], [-2.0, 3.0]], dtype=torch.float64, requires_grad=True)
    kinds = (False, True)
    x, dx = _features(torch, q, kinds)
    expected = torch.stack([q[:, 0], torch.cos(q[:, 1]), torch.sin(q[:, 1])], -1)
    torch.testing.assert_close(x, expected, rtol=0, atol=0)
    torch.testing.assert_close(configuration_features(q, kinds), expected, rtol=0, atol=0)
    jac = torch.autograd.functional.jacobian(lambda v: configuration_features(v, kinds), q)  # (B, 3, B, 2)
    for k in range(2):  # rows k B + i: dx_i / dq_k
        torch.testing.assert_close(dx.view(2, 2, 3)[k], torch.stack([jac[i, :, i, k] for i in range(2)]))
    d = torch.tensor([[5.0, 5.0], [-4.0, -4.0]])
    np.testing.assert_allclose(wrap_joints(d, kinds).numpy(), [[5.0, 5.0 - 2 * math.pi], [-4.0, 2 * math.pi - 4.0]],
                               rtol=1e-6)
    np.testing.assert_allclose(wrap_joints(d.numpy(), kinds), [[5.0, 5.0 - 2 * math.pi], [-4.0, 2 * math.pi - 4.0]],
                               rtol=1e-6)


@pytest.mark.parametrize("velocity", VELOCITIES)
@pytest.mark.parametrize("decoder", DECODERS)
@pytest.mark.parametrize("transition", ["lagrangian", "mlp"])
def test_shapes_of_every_configuration(velocity: str, decoder: str, transition: str) -> None:
    model = LagNetViP(dataclasses.replace(TINY.model, velocity=velocity, decoder=decoder, transition=transition))
    data = datasets.generate("cartpole", 4, 3, policy="centred", task="swingup", seed=0)
    obs = torch.from_numpy(np.ascontiguousarray(data.obs[:, 0]))
    z = model.encode(obs)
    assert z.shape == (4, 4) and model.observation_dim == 5
    assert model.latent_observation(z).shape == (4, 5)
    assert model.decode(z).shape == (4, 3, 32, 32)
    pred = model.predict(obs, torch.from_numpy(data.actions))
    assert pred.shape == (4, 3, 3, 32, 32) and torch.isfinite(pred).all()
    assert model.reward(z, torch.zeros(4, 1), task="swingup").shape == (4,)
    assert model.termination_logit(z, task="balance").shape == (4,)


def test_latent_observation_is_the_state_envs_layout() -> None:
    """For true states, latent_observation(z) is what LagCartPole-v0 observes: (x, cos, sin, x_dot, theta_dot)."""
    model = LagNetViP(TINY.model)
    state = cartpole_states(16, np.random.default_rng(3))
    observed = task_for("cartpole").observe(state)
    np.testing.assert_allclose(model.latent_observation(state.astype(np.float32)), observed, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(model.latent_observation(torch.from_numpy(state)), torch.from_numpy(observed).double())


def test_decoder_slides_the_cart_by_the_cameras_scale() -> None:
    """x = 0.75 m is 4 pixels at the camera's 32 / 6 px/m: the drawn frame is the x = 0 frame moved
    4 columns right (exactly, up to float32 rounding: an integer shift of the sampling grid)."""
    layout = joint_layout("cartpole")
    dec = CoordinateDecoder(layout.revolute, scales=layout.scales, span=layout.span, overlap="max-coverage",
                            sizes=layout.sizes)
    with torch.no_grad():
        dec.bias.zero_()
        frames = dec(torch.tensor([[0.0, 0.4], [0.75, 0.4]]))[:, 0]
    assert frames[0].abs().sum() > 1.0
    torch.testing.assert_close(frames[1][:, 4:], frames[0][:, :-4], rtol=0, atol=1e-5)


def test_reconstructions_are_periodic_in_the_angle_only() -> None:
    """Turning the pole by 2 pi draws the same frame; moving the cart by 2 pi m does not."""
    model = LagNetViP(TINY.model)
    q = torch.tensor([[[0.3, 1.0]], [[0.3, 1.0 + 2 * math.pi]], [[0.3 + 2 * math.pi, 1.0]]])
    with torch.no_grad():
        frames = model.decode_configurations(q)
    torch.testing.assert_close(frames[1], frames[0], rtol=0, atol=1e-5)
    assert (frames[2] - frames[0]).abs().max() > 0.1


# --------------------------------------------------------------------------- heads per task


def test_one_head_output_per_task() -> None:
    model = LagNetViP(TINY.model)
    assert model.tasks == ("balance", "swingup")
    assert model.reward_head[-1].out_features == 2 and model.done_head[-1].out_features == 2
    assert tuple(model.reward_mean.shape) == (2,)
    z, u = torch.zeros(3, 4), torch.zeros(3, 1)
    assert torch.equal(model.reward(z, u), model.reward(z, u, task="balance"))
    with pytest.raises(ValueError, match=r"unknown cartpole task 'spin'; expected one of \['balance', 'swingup'\]"):
        model.reward(z, u, task="spin")
    np.testing.assert_allclose(model.reward(z.numpy(), u.numpy(), task="swingup"),
                               model.reward(z, u, task="swingup").detach().numpy(), rtol=1e-5, atol=1e-6)
    data = datasets.generate("cartpole", 2, 3, policy="centred", task="swingup", seed=0)
    obs = torch.from_numpy(np.ascontiguousarray(data.obs))
    one_task = Batch(obs, torch.from_numpy(data.actions), torch.from_numpy(data.rewards),
                     torch.from_numpy(data.terminated))
    with pytest.raises(ValueError, match=r"needs rewards and terminations per task, shape \(B, T - 1, 2\)"):
        model.losses(one_task, terms=("ae", "dyn", "lat"), gamma=1.0, reward_weight=0.1)


def test_task_targets_are_each_tasks_reward_and_termination() -> None:
    data = datasets.generate("cartpole", 50, 6, policy="centred", task="swingup", seed=4)
    rewards, terminated = task_targets(data, ("balance", "swingup"))
    assert rewards.shape == terminated.shape == (50, 5, 2)
    np.testing.assert_array_equal(rewards[..., 1], data.rewards)  # the data's own task
    np.testing.assert_array_equal(rewards[..., 0], 1.0)  # CartPole-v1's +1
    x, th = data.states[:, 1:, 0], data.states[:, 1:, 1]
    np.testing.assert_array_equal(terminated[..., 0], (np.abs(x) > PARAMS.rail) | (np.abs(th) > THETA_THRESHOLD))
    assert terminated[..., 0].any() and not terminated[..., 1].any()


# --------------------------------------------------------------------------- training and checkpoints


def test_a_tiny_training_lowers_the_loss(tmp_path) -> None:
    """Three auto-encoder epochs on 64 trajectories lower a fresh model's test reconstruction and
    rollout decoding (by more than 20 %)."""
    config = TINY.replace(data={"num_trajectories": 64}, train={"epochs": 3, "warmup_epochs": 3, "lr": 3e-3})
    splits = datasets.generate("cartpole", 64, 4, policy="centred", task="swingup", seed=0).split(0.2)
    torch.manual_seed(config.train.seed)
    fresh = LagNetViP(config.model, run_config=config)
    before = evaluate_losses(fresh, TensorData(splits[1], tasks=fresh.tasks), config)
    after = train(config, tmp_path, data=splits, progress=False).history[-1]
    assert after["test_ae"] < 0.8 * before["ae"] and after["test_dyn"] < 0.8 * before["dyn"]


def test_fitting_the_dynamics_to_true_coordinates_lowers_the_latent_loss() -> None:
    """L_lat with the true (x, theta) of every frame as the encodings: 80 Adam steps on the
    dynamics lower it at least threefold (positions compared plainly, angles on the circle)."""
    torch.manual_seed(0)
    model = LagNetViP(TINY.model)
    data = datasets.generate("cartpole", 64, 6, policy="centred", task="swingup", seed=5)
    history = envs.history_states(data.states[:, 0], PARAMS)[:, :2]  # the two frames before observation 0
    q = torch.from_numpy(np.concatenate([history, data.states], axis=1)[..., :2]).float()  # (N, T + 2, 2)
    q[..., 1] = torch.from_numpy(np.angle(np.exp(1j * q[..., 1].double().numpy()))).float()  # as encoded
    rewards, terminated = (torch.from_numpy(a) for a in task_targets(data, model.tasks))
    batch = Batch(torch.from_numpy(np.ascontiguousarray(data.obs)), torch.from_numpy(data.actions), rewards,
                  terminated, encoded=(q, q[..., :0]))
    opt = torch.optim.Adam(model.dynamics.parameters(), lr=3e-3)

    def lat() -> torch.Tensor:
        return model.losses(batch, terms=("lat",), gamma=1.0, reward_weight=0.0, freeze_encoder=True).lat

    first = float(lat())
    for _ in range(80):
        loss = lat()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(lat()) < first / 3


def test_cartpole_model_round_trips_through_a_checkpoint(tmp_path) -> None:
    result = train(TINY, tmp_path, progress=False)
    loaded = wm.load(result.checkpoint, system="cartpole")
    assert loaded.config == TINY.model and loaded.config.overlap == "max-coverage"
    assert state_dicts_equal(loaded.state_dict(), result.model.state_dict())
    data = datasets.generate("cartpole", 3, 5, policy="centred", task="swingup", seed=7)
    obs, actions = torch.from_numpy(np.ascontiguousarray(data.obs[:, 0])), torch.from_numpy(data.actions)
    with torch.no_grad():
        torch.testing.assert_close(loaded.predict(obs, actions), result.model.predict(obs, actions), rtol=0, atol=0)
        z = loaded.encode(obs)
        for task in loaded.tasks:
            torch.testing.assert_close(loaded.reward(z, actions[:, 0], task=task),
                                       result.model.reward(z, actions[:, 0], task=task), rtol=0, atol=0)
    assert float(loaded.reward_std[1]) != float(loaded.reward_std[0])  # fitted per task (balance's is constant)
    with pytest.raises(wm.CheckpointError, match="is a checkpoint of the cartpole, but the pendulum was asked for"):
        wm.load(result.checkpoint, system="pendulum")


def test_numpy_step_equals_the_torch_step() -> None:
    """A learned cartpole model steps small numpy batches on numpy copies of its weights (mixed
    features included): the same state as the torch path to float32 rounding (1e-5)."""
    torch.manual_seed(1)
    model = LagNetViP(TINY.model)
    z = torch.from_numpy(cartpole_states(6, np.random.default_rng(6)).astype(np.float32))
    u = torch.linspace(-10, 10, 6)[:, None]
    with torch.no_grad():
        big = model.step(torch.cat([z] * 2), torch.cat([u] * 2))[:6]  # 12 rows: the torch path
        small = model.step(z.numpy(), u.numpy())
        assert isinstance(small, np.ndarray)
        np.testing.assert_allclose(small, big.numpy(), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(model.energy(z.numpy()), model.energy(torch.cat([z] * 2))[:6].numpy(), rtol=1e-5)


def test_tracking_pulls_a_folded_frame_and_nothing_else() -> None:
    """Frames drawn by the decoder itself along a uniform motion; the encodings are the true
    coordinates except one frame folded onto another configuration (the pole turned by pi, the
    cart 0.5 m off). The tracked proposal (extrapolated from the neighbours) draws that frame
    exactly, so the term is its squared distance over the frames; with no fold it is zero."""
    torch.manual_seed(2)
    codec = LagNetViP(TINY.model).codec
    t = torch.arange(12, dtype=torch.float32)[:, None]
    q = (torch.tensor([-0.4, 0.3]) + t * torch.tensor([0.05, 0.2]))[None]  # (1, 12, 2)
    with torch.no_grad():
        frames = codec.decode_configurations(q)
    assert float(codec.tracking_pull(q, frames)) == 0.0
    folded = q.clone()
    folded[0, 6] += torch.tensor([0.5, math.pi])
    pull = float(codec.tracking_pull(folded, frames))
    np.testing.assert_allclose(pull, (0.25 + math.pi**2) / 12, rtol=1e-5)


def test_the_gauge_of_a_prismatic_joint_is_an_offset() -> None:
    """inspect's gauge: a position is the true one plus an offset (no sign, no wrapping); an angle
    the true one times a sign plus an offset on the circle."""
    from world_model.control.inspection import joint_gauge

    rng = np.random.default_rng(8)
    x, theta = rng.uniform(-2, 2, 500), rng.uniform(-np.pi, np.pi, 500)
    sign, offset, err = joint_gauge(x + 0.3 + rng.normal(0, 0.01, 500), x, revolute=False)
    assert sign == 1.0 and abs(offset - 0.3) < 2e-3 and 0.004 < err < 0.01
    sign, offset, err = joint_gauge(np.angle(np.exp(1j * (-theta + 2.0))), theta)
    assert sign == -1.0 and abs(offset - 2.0) < 1e-9 and err < 1e-9


# --------------------------------------------------------------------------- refinement on the decoder


def _drawn_frames(codec, q: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return codec.decode_configurations(q).clamp(0.0, 1.0)


def test_refinement_recovers_the_drawn_configuration() -> None:
    """Frames drawn by the decoder at known configurations; started 2 cm and 2 degrees off (the
    encoder's errors are of that size), two Gauss-Newton steps land within 1 mm and 0.1 degree."""
    torch.manual_seed(3)
    codec = LagNetViP(TINY.model).codec
    rng = np.random.default_rng(3)
    q = torch.from_numpy(np.stack([rng.uniform(-1, 1, 40), rng.uniform(-np.pi, np.pi, 40)], -1)).float()[:, None]
    frames = _drawn_frames(codec, q)
    start = q + torch.tensor([0.02, math.radians(2.0)])
    refined = codec.refine_configurations(start, frames, 2)
    err = wrap_joints(refined - q, codec.revolute).abs()
    assert float(err[..., 0].max()) < 1e-3 and float(err[..., 1].max()) < math.radians(0.1)
    assert float(codec.refine_configurations(start, frames, 0).sub(start).abs().max()) == 0.0


def test_refinement_keeps_the_best_iterate() -> None:
    """A frame the decoder cannot explain (blank) never ends drawn worse than at its start."""
    torch.manual_seed(4)
    codec = LagNetViP(TINY.model).codec
    start = torch.tensor([[[0.3, 1.0]], [[-0.5, -2.0]]])
    blank = torch.zeros(2, 1, 32, 32)
    refined = codec.refine_configurations(start, blank, 3)
    before = (_drawn_frames(codec, start) - blank).square().sum((-1, -2))
    after = (_drawn_frames(codec, refined) - blank).square().sum((-1, -2))
    assert bool((after <= before).all())


def test_encodings_are_refined_only_without_gradient() -> None:
    """``encode_frames`` refines ``model.refine`` times where no gradient is recorded (inference, the
    dynamics phase's cache) unless told not to; the losses and any gradient read the encoder's own."""
    torch.manual_seed(5)
    model = LagNetViP(dataclasses.replace(TINY.model, refine=2))
    frames = torch.from_numpy(datasets.generate("cartpole", 2, 3, policy="centred", seed=1).frames).float() / 255.0
    raw, _ = model.codec.encoder(frames.reshape(-1, 1, 32, 32))
    raw = raw.view(2, -1, 2)
    with torch.no_grad():
        refined, _ = model.encode_frames(frames)
        unrefined, _ = model.encode_frames(frames, refine=False)
        torch.testing.assert_close(refined, model.codec.refine_configurations(raw, frames, 2), rtol=0, atol=0)
    torch.testing.assert_close(unrefined, raw.detach(), rtol=0, atol=0)
    assert float((refined - raw).abs().max()) > 0
    with_grad, _ = model.encode_frames(frames)
    torch.testing.assert_close(with_grad.detach(), raw.detach(), rtol=0, atol=0)


def test_refine_needs_joint_coordinates() -> None:
    with pytest.raises(ConfigError, match="model.refine refines per-frame joint coordinates"):
        wm.ModelConfig(system="cartpole", latent_dim=4, refine=1)
    with pytest.raises(ConfigError, match="model.refine"):
        dataclasses.replace(TINY.model, refine=-1)


def test_cartpole_resume_is_exact_across_its_phases(tmp_path) -> None:
    """The tiny cartpole recipe (a plain and a tracking auto-encoder epoch, then the dynamics on
    refined cached encodings): stopped and resumed after each epoch, the weights equal the
    uninterrupted run's bit for bit."""
    data = datasets.generate("cartpole", 40, 4, policy="centred", task="swingup", seed=0).split(0.2)
    straight = train(TINY, tmp_path / "straight", data=data, progress=False)
    assert [row["phase"] for row in straight.history] == ["ae", "ae", "dynamics"]
    for _ in range(3):
        path = tmp_path / "resumed"
        resumed = train(TINY, path, data=data, progress=False, stop_after_epochs=1,
                        resume=(path / "checkpoint.safetensors").exists())
    assert state_dicts_equal(resumed.model.state_dict(), straight.model.state_dict())


def test_the_dynamics_phase_has_its_own_learning_rate() -> None:
    """``train.dynamics_lr`` is the dynamics phase's base rate (cosine-decayed as the others); the
    auto-encoder and joint phases keep theirs."""
    from world_model.training import schedule

    tc = dataclasses.replace(TINY.train, epochs=6, warmup_epochs=2, dynamics_warmup_epochs=2, lr=3e-3,
                             dynamics_lr=1e-3, joint_lr=2e-4, lr_decay=0.1)
    plain = dataclasses.replace(tc, dynamics_lr=None)
    assert schedule.learning_rate(tc, 2.0, "dynamics") == pytest.approx(1e-3)
    halfway = schedule.learning_rate(plain, 3.0, "dynamics")
    assert schedule.learning_rate(tc, 3.0, "dynamics") == pytest.approx(halfway / 3)
    for at, name in ((0.5, "ae"), (4.5, "joint")):
        assert schedule.learning_rate(tc, at, name) == schedule.learning_rate(plain, at, name)
    with pytest.raises(ConfigError, match="train.dynamics_lr"):
        dataclasses.replace(tc, dynamics_lr=-1.0)
