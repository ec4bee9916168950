"""Angle coordinates: joint angles on the circle, kinematic velocity, per-frame decoders."""

from __future__ import annotations

import json
import struct

import gymnasium as gym
import numpy as np
import pytest
import torch
from wm_testutil import analytic_dynamics

import lagnet_envs  # noqa: F401  (registers the ids)
import world_model as wm
from lagnet_envs import datasets, physics, render
from world_model.dream.wrappers import EncodeObservation
from world_model.model import checkpoint
from world_model.model.config import DECODERS, JOINTS, VELOCITIES, ModelConfig
from world_model.model.lagnetvip import LagNetViP
from world_model.model.lagrangian import wrap_angle
from world_model.training.trainer import TensorData, train


def angle_config(system: str, **kw) -> ModelConfig:
    dt = physics.params_for(system).dt
    base = dict(system=system, latent_dim=2 * JOINTS[system], coordinates="angles", integrator="rk4", dt=dt,
                hidden=16, head_hidden=8, termination_head=system == "acrobot")
    return ModelConfig(**{**base, **kw})


def analytic_angle_model(system: str) -> tuple[LagNetViP, physics.Params]:
    """An angle model whose dynamics are the true ``D``, ``V``, ``B`` (float64)."""
    model = LagNetViP(angle_config(system)).double()
    dyn, params = analytic_dynamics(system)
    model.dynamics = dyn
    return model, params


@pytest.mark.parametrize("system", ["pendulum", "acrobot"])
def test_angle_model_accelerations_equal_true_equations(system: str) -> None:
    """With the analytic D, V and B plugged in, dz/dt equals physics.derivative within 1e-10."""
    model, params = analytic_angle_model(system)
    rng = np.random.default_rng(0)
    n = params.q_dim
    state = np.concatenate([rng.uniform(-np.pi, np.pi, (64, n)), rng.uniform(-6, 6, (64, n))], 1)
    u = rng.uniform(-2, 2, 64)
    got = model.dynamics(torch.from_numpy(state), torch.from_numpy(u)[:, None]).numpy()
    np.testing.assert_allclose(got, physics.derivative(state, u, params), rtol=0, atol=1e-10)


@pytest.mark.parametrize("system", ["pendulum", "acrobot"])
def test_angle_rollout_wraps_and_matches_physics(system: str) -> None:
    """From states next to +-pi, spinning fast: each step stays in [-pi, pi), is finite, and
    equals the environment's RK4 step modulo 2 pi (1e-9 rad)."""
    model, params = analytic_angle_model(system)
    n = params.q_dim
    q0 = np.full((8, n), np.pi - 1e-3) * np.array([1, -1, 1, -1, 1, -1, 1, -1])[:, None]
    qd0 = np.full((8, n), 5.0) * np.sign(q0)
    state = np.concatenate([q0, qd0], 1)
    z = torch.from_numpy(state)
    for _ in range(30):
        u = np.zeros(8)
        z = model.step(z, torch.zeros(8, 1, dtype=torch.float64))
        state = physics.rk4_step(state, u, params)
        assert torch.isfinite(z).all()
        assert (z[:, :n] >= -np.pi).all() and (z[:, :n] < np.pi).all()
        dq = np.angle(np.exp(1j * (z[:, :n].numpy() - state[:, :n])))
        np.testing.assert_allclose(dq, 0, atol=1e-9)
        np.testing.assert_allclose(z[:, n:].numpy(), state[:, n:], atol=1e-9)


def centroid_angle(frames: np.ndarray) -> np.ndarray:
    """The pendulum's angle seen in its frames ``(..., H, W)``: the pivot -> centroid direction."""
    c = np.arange(frames.shape[-1]) - (frames.shape[-1] - 1) / 2.0
    w = frames.astype(np.float64)
    total = w.sum((-1, -2))
    x = (w * c[None, :]).sum((-1, -2)) / total
    y = (w * -c[:, None]).sum((-1, -2)) / total
    return np.arctan2(-x, y)  # theta = 0 up, counter-clockwise


def test_backward_difference_velocity_from_rendered_frames() -> None:
    """Angles seen in rendered frames of free swings, through the model's kinematic velocity,
    give the true angular velocity: median error below 0.05 rad/s, worst below 0.4 rad/s (the
    second-order difference's truncation error dt^2 / 3 |d^3 theta / dt^3|, plus the centroid's
    up to 0.25 degree angle error, amplified by (1.5 + 0.5) * 2 / dt = 80 /s)."""
    params = physics.params_for("pendulum")
    rng = np.random.default_rng(1)
    state = np.stack([rng.uniform(-np.pi, np.pi, 200), rng.uniform(-6, 6, 200)], 1)
    frames = []
    for _ in range(3):
        frames.append(render.draw(state, params, size=32, arm_width=0.25))
        state = physics.rk4_step(state, np.zeros(200), params)
    state = physics.rk4_step(state, np.zeros(200), params, dt=-params.dt)  # the state at the newest frame
    seen = torch.from_numpy(centroid_angle(np.stack(frames, 1)))[..., None]  # (200, 3, 1)
    model = LagNetViP(angle_config("pendulum")).double()
    z = model.window_latents(seen, seen[..., :0])[:, 0]
    np.testing.assert_allclose(np.angle(np.exp(1j * (z[:, 0].numpy() - state[:, 0]))), 0, atol=0.02)
    err = np.abs(z[:, 1].numpy() - state[:, 1])
    assert np.median(err) < 0.05 and err.max() < 0.4
    # and the difference is taken on the circle: a swing through +-pi gives no spurious 2 pi / dt
    assert z[:, 1].abs().max() < 8


def test_wrap_angle() -> None:
    x = torch.tensor([-3 * np.pi, -np.pi, -0.1, 0.0, np.pi, 2.5 * np.pi], dtype=torch.float64)
    np.testing.assert_allclose(wrap_angle(x).numpy(), [-np.pi, -np.pi, -0.1, 0.0, -np.pi, 0.5 * np.pi], atol=1e-12)


@pytest.mark.parametrize("system", ["pendulum", "acrobot"])
@pytest.mark.parametrize("velocity", VELOCITIES)
@pytest.mark.parametrize("decoder", DECODERS)
@pytest.mark.parametrize("transition", ["lagrangian", "mlp"])
def test_shapes_every_configuration(system: str, velocity: str, decoder: str, transition: str) -> None:
    model = LagNetViP(angle_config(system, velocity=velocity, decoder=decoder, transition=transition))
    n = JOINTS[system]
    data = datasets.generate(system, 4, 3, policy="random", seed=0)
    obs = torch.from_numpy(np.ascontiguousarray(data.obs[:, 0]))
    z = model.encode(obs)
    assert z.shape == (4, 2 * n) and (z[:, :n].abs() <= np.pi).all()
    assert model.decode(z).shape == (4, 3, 32, 32)
    assert model.latent_observation(z).shape == (4, 3 * n)
    pred = model.predict(obs, torch.from_numpy(data.actions))
    assert pred.shape == (4, 3, 3, 32, 32) and pred.min() >= 0 and pred.max() <= 1
    assert model.reward(z, torch.zeros(4, 1)).shape == (4,)
    losses = model.losses(TensorData(data).batch(torch.arange(4)), terms=("ae", "dyn", "lat"), gamma=1.0,
                          reward_weight=0.1, rollout_starts=2)
    assert all(torch.isfinite(v) for v in losses)


def test_predict_keeps_the_encoded_history_frames() -> None:
    """Predicted observation 1 holds the reconstructions of the real frames t-1 and t, then the rollout's."""
    model = LagNetViP(angle_config("pendulum"))
    data = datasets.generate("pendulum", 3, 3, policy="random", seed=0)
    obs = torch.from_numpy(np.ascontiguousarray(data.obs[:, 0]))
    pred = model.predict(obs, torch.from_numpy(data.actions))
    q, _ = model.encode_frames(obs.float() / 255)
    recon = model.decode_configurations(q).clamp(0, 1)
    torch.testing.assert_close(pred[:, 0], recon)
    torch.testing.assert_close(pred[:, 1, :2], recon[:, 1:])


@pytest.mark.parametrize("term", ["ae", "dyn", "lat"])
def test_each_ablation_switch_removes_its_term(term: str) -> None:
    model = LagNetViP(angle_config("pendulum"))
    batch = TensorData(datasets.generate("pendulum", 4, 4, policy="random", seed=0)).batch(torch.arange(4))
    kept = tuple(t for t in ("ae", "dyn", "lat") if t != term)
    losses = model.losses(batch, terms=kept, gamma=1.0, reward_weight=0.0)
    assert float(getattr(losses, term)) == 0.0
    assert all(float(getattr(losses, t)) > 0 for t in kept)


def test_rollout_starts_cover_more_horizons() -> None:
    """L_lat from several starts averages over all valid (start, step) pairs: with a model that
    predicts perfectly from start 0 only, more starts change the loss."""
    model = LagNetViP(angle_config("pendulum"))
    batch = TensorData(datasets.generate("pendulum", 4, 5, policy="random", seed=0)).batch(torch.arange(4))
    one = model.losses(batch, terms=("lat",), gamma=1.0, reward_weight=0.0, rollout_starts=1).lat
    four = model.losses(batch, terms=("lat",), gamma=1.0, reward_weight=0.0, rollout_starts=4).lat
    huge = model.losses(batch, terms=("lat",), gamma=1.0, reward_weight=0.0, rollout_starts=99).lat
    assert float(one) != float(four)
    assert float(four) == pytest.approx(float(huge))  # clipped to the 4 starts a 5-observation sequence has


@pytest.fixture(scope="module")
def angle_ckpt(tmp_path_factory: pytest.TempPathFactory):
    config = wm.preset("tiny-pendulum").replace(model=dict(coordinates="angles", latent_dim=2, integrator="rk4"))
    out = tmp_path_factory.mktemp("tiny-angles")
    return train(config.replace(train=dict(warmup_epochs=1, dynamics_warmup_epochs=1, epochs=3)), out,
                    progress=False).checkpoint


def test_checkpoint_states_its_coordinates_and_dream_reads_them(angle_ckpt) -> None:
    meta, _ = checkpoint.read_metadata(angle_ckpt)
    assert meta.model.coordinates == "angles"
    model = wm.load(angle_ckpt)
    assert model.angles and model.config.latent_dim == 2
    dream = gym.make("LagDream-v0", checkpoint=str(angle_ckpt), obs_type="latent")
    obs, _ = dream.reset(seed=0)
    assert obs.shape == (3,) and np.isclose(obs[0] ** 2 + obs[1] ** 2, 1.0, atol=1e-5)
    obs, *_ = dream.step(dream.action_space.sample())
    assert obs.shape == (3,)
    pix = gym.make("LagDream-v0", checkpoint=str(angle_ckpt))
    frames, _ = pix.reset(seed=0)
    assert frames.shape == (3, 32, 32) and frames.dtype == np.uint8
    wrapped = EncodeObservation(gym.make("LagPendulumPixel-v0"), str(angle_ckpt))
    obs, _ = wrapped.reset(seed=0)
    assert obs.shape == (3,) and wrapped.observation_space.shape == (3,)


def test_euclidean_checkpoint_without_the_new_fields_still_loads(pendulum_ckpt, tmp_path) -> None:
    """A checkpoint written before angle coordinates existed (no coordinates/velocity/decoder in
    its header) loads as the paper's euclidean model."""
    raw = pendulum_ckpt.read_bytes()
    (size,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + size])
    config = json.loads(header["__metadata__"]["config"])
    for key in ("coordinates", "velocity", "decoder"):
        config["model"].pop(key)
    header["__metadata__"]["config"] = json.dumps(config)
    blob = json.dumps(header).encode()
    blob += b" " * (-len(blob) % 8)
    old = tmp_path / "old.safetensors"
    old.write_bytes(struct.pack("<Q", len(blob)) + blob + raw[8 + size :])
    model = wm.load(old)
    assert model.config.coordinates == "euclidean" and not model.angles
    assert model.encode(np.zeros((1, 3, 32, 32), np.uint8)).shape == (1, 4)


def test_fitted_velocity_with_true_dynamics_removes_the_truncation_error() -> None:
    """Exact angles of fast free swings: the backward difference is off by its truncation error
    (up to ~0.1 rad/s), the velocity fitted through the true dynamics is within 1e-4 rad/s."""
    model, params = analytic_angle_model("pendulum")
    model.config = ModelConfig(**{**model.config.__dict__, "velocity": "fitted"})
    rng = np.random.default_rng(2)
    state = np.stack([rng.uniform(-np.pi, np.pi, 100), rng.uniform(-8, 8, 100)], 1)
    history = [state]
    for _ in range(2):
        history.append(physics.rk4_step(history[-1], np.zeros(100), params, dt=-params.dt))
    q = torch.from_numpy(np.stack([h[:, 0] for h in history[::-1]], 1))[..., None]  # (100, 3, 1), oldest first
    fitted = model.window_latents(q, q[..., :0])[:, 0, 1].numpy()
    model.config = ModelConfig(**{**model.config.__dict__, "velocity": "kinematic"})
    kinematic = model.window_latents(q, q[..., :0])[:, 0, 1].numpy()
    assert np.abs(kinematic - state[:, 1]).max() > 0.02
    np.testing.assert_allclose(fitted, state[:, 1], atol=1e-4)


def test_a_window_too_fast_to_fit_keeps_a_finite_gradient() -> None:
    """``max_speed``: a window whose backward difference is implausibly fast (a frame encoded in the
    wrong place) keeps that estimate instead of being fitted through learned dynamics that overflow
    from it, so the gradient of a loss that leaves it out is finite; without the bound it is NaN."""
    from world_model.model.config import preset
    from world_model.model.lagnetvip import LagNetViP

    codec = LagNetViP(preset("tiny-cartpole").model).codec
    n, dt = 2, codec.config.dt

    def overflowing(z: torch.Tensor, u: torch.Tensor, h: float) -> torch.Tensor:
        """A stand-in learned step that overflows when run back from a state faster than 50."""
        q, v = z[:, :n], z[:, n:]
        blow = torch.where(v.abs().amax(-1, keepdim=True) > 50, float("inf"), 1.0)
        return torch.cat([q + h * v, v * blow], dim=-1)

    q = torch.tensor([[[0.0, 0.0], [0.01, 0.02], [0.02, 0.04]],  # a slow window
                      [[0.0, 0.0], [0.0, 0.0], [2.0, 0.0]]])  # the cart jumps 2 m in one period
    for max_speed, finite in ((25.0, True), (0.0, False)):
        leaf = q.clone().requires_grad_(True)
        z = codec.window_latents(leaf, leaf[..., :0], step=overflowing, max_speed=max_speed)[:, 0]
        plausible = z[:, n:].abs().amax(-1, keepdim=True) <= 25.0
        torch.where(plausible, z, torch.zeros_like(z)).square().sum().backward()
        assert bool(torch.isfinite(leaf.grad).all()) is finite
        if finite:
            assert torch.allclose(z[1, n:].detach(), torch.tensor([1.5 * 2.0 / dt, 0.0]))  # the estimate, kept
            assert torch.isfinite(z).all()


def test_ablate_covers_the_angle_switches(tmp_path) -> None:
    """An angle base adds one variant per switched prior, each differing from the base in that
    field only; all train and are evaluated on the same held-out data."""
    from world_model.training.ablate import ablate, variant_config, variants_for
    from world_model.training.evaluate import EvalConfig

    base = wm.preset("tiny-pendulum").replace(
        model=dict(coordinates="angles", latent_dim=2, integrator="rk4", velocity="fitted"),
        train=dict(warmup_epochs=1, dynamics_warmup_epochs=1, epochs=2),
    )
    names = variants_for(base)
    assert {"kinematic-velocity", "encoder-velocity", "generic-decoder", "euclidean"} <= set(names)
    assert variant_config(base, "generic-decoder").model == base.model.__class__(
        **{**base.model.__dict__, "decoder": "generic"})
    assert variant_config(base, "euclidean").model.latent_dim == 4
    with pytest.raises(ValueError, match="unknown variant"):
        variant_config(base, "bogus")
    result = ablate(base, tmp_path, eval_config=EvalConfig(num_trajectories=3, horizon=5), progress=False)
    assert set(result["results"]) == {*names, "copy-last"}


@pytest.mark.parametrize("system", ["pendulum", "acrobot"])
def test_latent_observation_layout_equals_the_state_env(system: str) -> None:
    """A perfect encoder stand-in (z = the true (q, q_dot)): the dream's latent observation is the
    state env's observation of the same state, so policies move between them unchanged."""
    env = gym.make(f"Lag{system.capitalize()}-v0")
    model = LagNetViP(angle_config(system))
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        z = torch.from_numpy(info["state"][None]).float()
        np.testing.assert_allclose(model.latent_observation(z)[0].numpy(), obs, atol=1e-6)
        assert env.observation_space.contains(model.latent_observation(z)[0].numpy())


@pytest.mark.parametrize("bad", [{"rollout_starts": 0}, {"lr_decay": 0.0}, {"lr_decay": 1.5}])
def test_new_train_options_are_checked(bad: dict) -> None:
    with pytest.raises(ValueError, match="rollout_starts >= 1 and 0 < lr_decay <= 1"):
        wm.preset("pendulum-angles").replace(train=bad)


def test_train_after_autoencoder_keeps_the_source_auto_encoder(angle_ckpt, tmp_path) -> None:
    """The latent-MLP baseline on the same auto-encoder: only the phases after it train (the
    dynamics phase freezes the encoder, so its weights stay the source's exactly)."""
    from world_model.training.trainer import train_after_autoencoder

    source = wm.load(angle_ckpt)
    config = source.run_config.replace(model={"transition": "mlp"}, train={"epochs": 2})  # AE + dynamics
    model = LagNetViP(config.model, run_config=config)
    model.load_state_dict({k: v for k, v in source.state_dict().items() if not k.startswith("dynamics.")},
                          strict=False)
    result = train_after_autoencoder(model, source, tmp_path, progress=False)
    assert [row["phase"] for row in result.history] == ["ae", "dynamics"]
    for k, v in source.encoder.state_dict().items():
        torch.testing.assert_close(result.model.encoder.state_dict()[k], v, rtol=0, atol=0)
    with pytest.raises(ValueError, match="no auto-encoder phase"):
        train_after_autoencoder(LagNetViP(angle_config("pendulum")), source, tmp_path / "x")
