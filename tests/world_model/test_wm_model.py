"""world_model.model.lagnetvip / autoencoder / config: the paper's architecture, the public API's shapes
(DESIGN.md, "Public API at a glance") and its input validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import world_model as wm
from world_model.model.autoencoder import Decoder, Encoder
from world_model.model.config import TERMS
from world_model.model.lagnetvip import LagNetViP, LatentMLP

LATENT = {"pendulum": 4, "acrobot": 6}
B, K = 5, 7


@pytest.fixture
def model(system: str) -> LagNetViP:
    torch.manual_seed(0)
    return LagNetViP(wm.preset(f"tiny-{system}").model).eval()


def random_obs(b: int = B, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(b, 3, 32, 32), dtype=np.uint8)


# --------------------------------------------------------------------------- architecture


@pytest.mark.parametrize("system", ["pendulum", "acrobot"])
def test_paper_architecture(system: str) -> None:
    """Conv 4x4/2 3->12->24->12, Linear 192 -> latent; J and V: 3 tanh layers of 200; lambda = q_dim."""
    c = wm.preset(f"paper-{system}").model
    m = LagNetViP(c)
    latent, n = LATENT[system], LATENT[system] // 2
    assert c.latent_dim == latent and c.q_dim == n
    convs = [x for x in m.encoder.convs if isinstance(x, torch.nn.Conv2d)]
    assert [(x.in_channels, x.out_channels, x.kernel_size, x.stride, x.padding) for x in convs] == [
        (3, 12, (4, 4), (2, 2), (1, 1)),
        (12, 24, (4, 4), (2, 2), (1, 1)),
        (24, 12, (4, 4), (2, 2), (1, 1)),
    ]
    assert (m.encoder.linear.in_features, m.encoder.linear.out_features) == (192, latent)
    assert (m.decoder.linear.in_features, m.decoder.linear.out_features) == (latent, 192)
    j = [(x.in_features, x.out_features) for x in m.dynamics.inertia.net.linears]
    v = [(x.in_features, x.out_features) for x in m.dynamics.potential.net.linears]
    assert j == [(n, 200), (200, 200), (200, n * n)]
    assert v == [(n, 200), (200, 200), (200, 1)]
    assert m.dynamics.inertia.eps == n


def test_encoder_decoder_modules() -> None:
    enc, dec = Encoder(6), Decoder(6)
    x = torch.rand(2, 3, 32, 32)
    assert enc(x).shape == (2, 6)
    assert dec(torch.randn(2, 6)).shape == (2, 3, 32, 32)


# --------------------------------------------------------------------------- encode / decode


def test_encode_decode_shapes(model: LagNetViP, system: str) -> None:
    latent = LATENT[system]
    with torch.no_grad():
        z = model.encode(torch.from_numpy(random_obs()))
        x = model.decode(z)
    assert z.shape == (B, latent) and z.dtype == torch.float32
    assert x.shape == (B, 3, 32, 32) and x.dtype == torch.float32
    assert float(x.min()) >= 0.0 and float(x.max()) <= 1.0


def test_encode_accepts_uint8_float_and_numpy(model: LagNetViP) -> None:
    """uint8 in [0, 255] and float in [0, 1] encode alike (to 1e-6); numpy works as torch."""
    obs = random_obs()
    z_u8 = model.encode(torch.from_numpy(obs))
    torch.testing.assert_close(model.encode(torch.from_numpy(obs).float() / 255.0), z_u8, rtol=0, atol=1e-6)
    torch.testing.assert_close(model.encode(torch.from_numpy(obs).double() / 255.0), z_u8, rtol=0, atol=1e-6)
    torch.testing.assert_close(model.encode(obs), z_u8, rtol=0, atol=0)
    # a non-contiguous view (the datasets' sliding windows are) is fine too
    strided = np.repeat(obs, 2, axis=0)[::2]
    torch.testing.assert_close(model.encode(strided), z_u8, rtol=0, atol=0)


@pytest.mark.parametrize(
    ("shape", "dtype"),
    [((B, 32, 32, 3), np.uint8), ((3, 32, 32), np.uint8), ((B, 3, 64, 64), np.uint8), ((B, 2, 32, 32), np.float32)],
)
def test_encode_rejects_wrong_shape(model: LagNetViP, shape: tuple[int, ...], dtype) -> None:
    with pytest.raises(ValueError, match=r"shape \(B, 3, 32, 32\), got \(" + ", ".join(map(str, shape))):
        model.encode(np.zeros(shape, dtype))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_encode_rejects_non_finite(model: LagNetViP, bad: float) -> None:
    obs = np.full((B, 3, 32, 32), 0.5, np.float32)
    obs[1, 2, 3, 4] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        model.encode(obs)


def test_encode_rejects_integer_dtype(model: LagNetViP) -> None:
    with pytest.raises(ValueError, match=r"uint8 or floating point, got torch.int64"):
        model.encode(np.zeros((B, 3, 32, 32), np.int64))


def test_decode_rejects_wrong_latent(model: LagNetViP, system: str) -> None:
    latent = LATENT[system]
    with pytest.raises(ValueError, match=rf"latent must be a tensor of shape \(B, {latent}\), got \(2, {latent + 1}\)"):
        model.decode(torch.zeros(2, latent + 1))
    with pytest.raises(ValueError, match="got ndarray"):
        model.decode(np.zeros((2, latent), np.float32))


# --------------------------------------------------------------------------- rollout / predict


def test_rollout_and_predict_shapes(model: LagNetViP, system: str) -> None:
    latent = LATENT[system]
    obs = torch.from_numpy(random_obs())
    actions = torch.rand(B, K, 1) * 2 - 1
    with torch.no_grad():
        z = model.encode(obs)
        zs = model.rollout(z, actions)
        assert zs.shape == (B, K + 1, latent)
        torch.testing.assert_close(zs[:, 0], z, rtol=0, atol=0)  # z first
        torch.testing.assert_close(zs[:, 1], model.step(z, actions[:, 0]), rtol=0, atol=0)
        assert model.rollout(z, torch.zeros(B, 0, 1)).shape == (B, 1, latent)
        pred = model.predict(obs, actions)
        assert pred.shape == (B, K + 1, 3, 32, 32) and pred.dtype == torch.float32
        assert float(pred.min()) >= 0.0 and float(pred.max()) <= 1.0
        # the first predicted frame is the reconstruction, the rest decode the rollout (to 1e-6)
        torch.testing.assert_close(pred[:, 0], model.decode(z), rtol=0, atol=1e-6)
        torch.testing.assert_close(pred[:, -1], model.decode(zs[:, -1]), rtol=0, atol=1e-6)
        # numpy in, same answer; each trajectory independent of the rest of the batch (1e-5)
        torch.testing.assert_close(model.predict(obs.numpy(), actions.numpy()), pred, rtol=0, atol=0)
        one = model.rollout(z[2:3], actions[2:3])
        torch.testing.assert_close(one[0], zs[2], rtol=0, atol=1e-5)


@pytest.mark.parametrize(
    ("actions", "match"),
    [
        (np.zeros((B, K), np.float32), r"actions must have shape \(5, K, 1\), got \(5, 7\)"),
        (np.zeros((B + 1, K, 1), np.float32), r"actions must have shape \(5, K, 1\), got \(6, 7, 1\)"),
        (np.zeros((B, K, 2), np.float32), r"actions must have shape \(5, K, 1\), got \(5, 7, 2\)"),
        (np.full((B, K, 1), np.nan, np.float32), "actions contain NaN or inf"),
        (np.full((B, K, 1), np.inf, np.float32), "actions contain NaN or inf"),
    ],
    ids=["2d", "batch", "action-dim", "nan", "inf"],
)
def test_bad_actions_raise(model: LagNetViP, actions: np.ndarray, match: str) -> None:
    obs = random_obs()
    with pytest.raises(ValueError, match=match):
        model.rollout(model.encode(obs), actions)
    with pytest.raises(ValueError, match=match):
        model.predict(obs, actions)


def test_heads(model: LagNetViP, system: str) -> None:
    z = torch.randn(B, LATENT[system])
    u = torch.randn(B, 1)
    with torch.no_grad():
        assert model.reward(z, u).shape == (B,)
        logit = model.termination_logit(z)
        assert logit.shape == (B,)
        if system == "pendulum":  # no termination head: never terminates
            assert torch.all(logit == -torch.inf)
        else:
            assert torch.isfinite(logit).all()
        assert model.energy(z).shape == (B,)


def test_latent_mlp_baseline() -> None:
    c = dataclasses.replace(wm.preset("tiny-pendulum").model, transition="mlp")
    m = LagNetViP(c).eval()
    assert isinstance(m.dynamics, LatentMLP)
    z = torch.randn(B, 4)
    with torch.no_grad():
        assert m.rollout(z, torch.zeros(B, K, 1)).shape == (B, K + 1, 4)
    with pytest.raises(TypeError, match="no Lagrangian"):
        m.energy(z)


# --------------------------------------------------------------------------- config


def test_config_round_trip() -> None:
    for name, cfg in wm.PRESETS.items():
        assert wm.Config.from_dict(cfg.to_dict()) == cfg, name
        assert wm.preset(name) is cfg
    cfg = wm.preset("tiny-pendulum").replace(name="x", model={"integrator": "rk4"}, train={"terms": ("ae", "dyn")})
    assert (cfg.name, cfg.model.integrator, cfg.train.terms) == ("x", "rk4", ("ae", "dyn"))
    assert wm.Config.from_dict(cfg.to_dict()) == cfg  # terms come back as a tuple, not a list
    assert TERMS == ("ae", "dyn", "lat")


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: wm.preset("nope"), r"unknown preset 'nope'; expected one of \["),
        (lambda: wm.ModelConfig(system="unicycle"), "unknown system 'unicycle'"),
        (lambda: wm.ModelConfig(latent_dim=3), "latent_dim must be even"),
        (lambda: wm.ModelConfig(integrator="leapfrog"), "unknown integrator 'leapfrog'"),
        (lambda: wm.ModelConfig(transition="gru"), "unknown transition 'gru'"),
        (lambda: wm.ModelConfig(image_size=64), "32x32"),
        (lambda: wm.TrainConfig(terms=("ae", "kl")), "terms must be a non-empty subset"),
        (lambda: wm.TrainConfig(terms=()), "terms must be a non-empty subset"),
        (lambda: wm.TrainConfig(lr=0.0), "lr > 0"),
        (lambda: wm.Config.from_dict({"model": {"hiden": 3}}), r"unknown ModelConfig field\(s\) \['hiden'\]"),
    ],
)
def test_config_validation(make, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make()
