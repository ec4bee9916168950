"""world_model.training.refit: the decoder refit by the one trainer changes the decoder alone, lowers the
reconstruction, is a function of its seed, and fails as the trainer's other phases do; the benchmark
script runs it. The head refit changes the chosen heads alone, learns a termination its model's data
never showed, and is a function of its seed."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from wm_testutil import REPO

import world_model as wm
from lagnet_envs import datasets
from lagnet_envs.systems import UniformStarts
from world_model.model.lagnetvip import LagNetViP
from world_model.training.data import TensorData
from world_model.training.refit import DecoderRefit, HeadRefit, head_features, refit_decoder, refit_heads
from world_model.training.run import train
from world_model.training.trainer import TrainingDiverged

FEW = DecoderRefit(steps=30, batch_size=32, lr=1e-2, seed=4)


@pytest.fixture(scope="module")
def acrobot_angles(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A trained ``tiny-acrobot-angles`` checkpoint, drawn with the ``sum`` overlap rule."""
    config = wm.preset("tiny-acrobot-angles").replace(model={"overlap": "sum"})
    return train(config, tmp_path_factory.mktemp("refit"), progress=False).checkpoint


@pytest.fixture(scope="module")
def data() -> datasets.Dataset:
    return datasets.generate("acrobot", 24, 3, policy="random", seed=7)


def frames_of(data: datasets.Dataset) -> np.ndarray:
    return data.frames.reshape(-1, *data.frames.shape[-2:])  # (N * (T + 2), H, W) uint8


def max_model(path: Path) -> LagNetViP:
    """The checkpoint's model with the renderer's overlap rule, ``max``: its decoder to refit."""
    source = wm.load(path)
    config = source.run_config.replace(model={"overlap": "max"})
    model = LagNetViP(config.model, run_config=config)
    model.load_state_dict(source.state_dict())
    return model


@torch.no_grad()
def reconstruction(model: LagNetViP, frames: np.ndarray) -> float:
    x = torch.from_numpy(frames)[:, None].float() / 255.0  # (N, 1, H, W)
    q, _ = model.encode_frames(x)
    return float(((model.decode_configurations(q) - x) ** 2).mean())


def decoder_keys(model: LagNetViP) -> set[str]:
    """The state-dict keys of the decoder's parameters (the tensors that share their memory)."""
    ptrs = {p.data_ptr() for p in model.decoder.parameters()}
    return {k for k, v in model.state_dict().items() if v.data_ptr() in ptrs}


def test_refit_changes_only_the_decoder_and_lowers_the_reconstruction(acrobot_angles: Path, data) -> None:
    model, frames = max_model(acrobot_angles), frames_of(data)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    error = reconstruction(model, frames)
    model.train()
    losses = refit_decoder(model, frames, FEW)
    after = model.state_dict()
    decoder = decoder_keys(model)
    assert decoder and set(after) == set(before)
    for k in before:
        if k not in decoder:
            assert torch.equal(after[k], before[k]), f"{k} changed but is not the decoder's"
    assert any(not torch.equal(after[k], before[k]) for k in decoder)
    assert reconstruction(model, frames) < 0.85 * error  # 0.76 of it when written
    assert losses["skipped"] == 0 and losses["dyn"] == 0.0 and losses["frames"] == len(frames)
    assert losses["total"] == pytest.approx(losses["recon"], rel=1e-6) and np.isfinite(losses["last"])
    # The model's mode and its parameters' requires_grad are as they were.
    assert model.training and all(p.requires_grad for p in model.parameters())


def test_refit_is_a_function_of_its_seed(acrobot_angles: Path, data) -> None:
    frames = frames_of(data)
    runs = []
    for seed in (4, 4, 5):
        model = max_model(acrobot_angles)
        refit_decoder(model, frames, DecoderRefit(steps=8, batch_size=16, lr=3e-3, seed=seed))
        runs.append(model.state_dict())
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
    assert any(not torch.equal(runs[0][k], runs[2][k]) for k in runs[0])


def test_refit_with_l_dyn_keeps_the_dynamics(acrobot_angles: Path, data) -> None:
    model, frames = max_model(acrobot_angles), frames_of(data)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    options = DecoderRefit(steps=4, batch_size=16, lr=1e-3, dyn_weight=1.0, dyn_batch=4)
    losses = refit_decoder(model, frames, options, sequences=TensorData(data))
    assert losses["dyn"] > 0 and losses["total"] == pytest.approx(losses["recon"] + losses["dyn"], rel=1e-5)
    decoder = decoder_keys(model)
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items() if k not in decoder)
    with pytest.raises(ValueError, match="needs sequences"):
        refit_decoder(model, frames, options)


def test_a_non_finite_loss_fails_as_in_the_trainer(acrobot_angles: Path, data) -> None:
    """A rate that blows the decoder's weights up: the next loss is not finite, and the trainer's
    TrainingDiverged names the step."""
    model = max_model(acrobot_angles)
    with pytest.raises(TrainingDiverged, match=r"loss is (inf|nan) at step \d+ of 5 of the decoder refit"):
        refit_decoder(model, frames_of(data), DecoderRefit(steps=5, batch_size=16, lr=1e30))


def test_bad_inputs_are_refused(pendulum_ckpt: Path, acrobot_angles: Path, data) -> None:
    frames = frames_of(data)
    with pytest.raises(ValueError, match="angle model"):
        refit_decoder(wm.load(pendulum_ckpt), frames, FEW)  # a euclidean model
    model = max_model(acrobot_angles)
    with pytest.raises(ValueError, match=r"frames must be uint8 of shape \(N >= 1, 32, 32\)"):
        refit_decoder(model, frames.astype(np.float32) / 255, FEW)
    with pytest.raises(ValueError, match="frames must be"):
        refit_decoder(model, frames[:0], FEW)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        DecoderRefit(steps=0)
    with pytest.raises(TypeError, match="batch_size must be an int"):
        DecoderRefit(batch_size=2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lr must be a finite number > 0"):
        DecoderRefit(lr=float("nan"))


def test_the_benchmark_script_refits_through_the_library(acrobot_angles: Path, tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("wm_refit_decoder", REPO / "benchmarks" / "wm_refit_decoder.py")
    script = importlib.util.module_from_spec(spec)
    sys.modules["wm_refit_decoder"] = script
    spec.loader.exec_module(script)
    out = tmp_path / "max.safetensors"
    script.refit(script.Args(source=str(acrobot_angles), out=str(out), steps=3, batch_size=8, trajectories=4))
    refitted, source = wm.load(out), wm.load(acrobot_angles)
    assert refitted.config.overlap == "max"
    record = refitted.training_meta["decoder_refit"]
    assert record["steps"] == 3 and record["frames"] == 2 * 4 * 3 and record["skipped"] == 0
    decoder = decoder_keys(refitted)
    assert all(torch.equal(v, source.state_dict()[k]) for k, v in refitted.state_dict().items() if k not in decoder)


# ----------------------------------------------------------------------------------- the head refit


@pytest.fixture(scope="module")
def cartpole_angles(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A trained ``tiny-cartpole`` checkpoint: its data keep the cart within the wide starts' 2 m."""
    return train(wm.preset("tiny-cartpole"), tmp_path_factory.mktemp("heads"), progress=False).checkpoint


def off_rail(model: LagNetViP, seed: int) -> TensorData:
    """Sequences whose carts start anywhere within 2.7 m: some leave the 2.4 m rail."""
    return TensorData(datasets.generate("cartpole", 160, 3, policy="centred", init=UniformStarts((2.7, 0.3, 1.0, 1.0)),
                                        seed=seed), tasks=model.tasks)


@torch.no_grad()
def termination_loss(model: LagNetViP, data: TensorData) -> float:
    """The termination head's cross-entropy on ``data`` (both tasks; the swing-up's ends only off the rail)."""
    data.cache_encodings(model)
    batch = data.batch(torch.arange(len(data)))
    *_, features = model.codec.loss_terms(batch, step=model._rollout_step, dt=model.config.dt, terms=(),
                                          freeze_encoder=True, rollout_starts=1)
    assert batch.terminated[..., model.tasks.index("swingup")].sum() >= 10  # the data show the bound
    return float(model._head_losses(batch, features)[1])


def test_head_refit_learns_a_bound_its_data_never_showed_and_changes_only_that_head(cartpole_angles) -> None:
    model = wm.load(cartpole_angles)
    held_out = off_rail(model, seed=11)
    error = termination_loss(model, held_out)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    ptrs = {p.data_ptr() for p in model.done_head.parameters()}
    head = {k for k, v in model.state_dict().items() if v.data_ptr() in ptrs}
    losses = refit_heads(model, off_rail(model, seed=5), HeadRefit(steps=300, batch_size=64, lr=3e-3, seed=2))
    after = model.state_dict()
    for k in before:
        if k not in head:
            assert torch.equal(after[k], before[k]), f"{k} changed but is not the termination head's"
    assert any(not torch.equal(after[k], before[k]) for k in head)
    assert termination_loss(model, held_out) < 0.9 * error  # 0.78 of it when written (a tiny, rough chart)
    assert losses["skipped"] == 0 and losses["reward"] > 0 and losses["total"] == losses["termination"]


def test_head_refit_is_a_function_of_its_seed_and_checks_its_options(cartpole_angles) -> None:
    options = HeadRefit(steps=20, batch_size=16, seed=9)
    models = [wm.load(cartpole_angles) for _ in range(3)]
    refit_heads(models[0], off_rail(models[0], 5), options)
    refit_heads(models[1], off_rail(models[1], 5), options)
    refit_heads(models[2], off_rail(models[2], 5), HeadRefit(steps=20, batch_size=16, seed=10))
    for k, v in models[0].state_dict().items():
        assert torch.equal(v, models[1].state_dict()[k])
    assert any(not torch.equal(v, models[2].state_dict()[k]) for k, v in models[0].state_dict().items())
    with pytest.raises(ValueError, match=r"HeadRefit.heads must be a non-empty tuple"):
        HeadRefit(heads=("decoder",))
    with pytest.raises(TypeError, match=r"HeadRefit.steps must be an int"):
        HeadRefit(steps=2.5)


def test_head_features_of_the_rollout_start_at_the_encoding_and_follow_the_step(cartpole_angles) -> None:
    model = wm.load(cartpole_angles)
    data = off_rail(model, seed=5)
    data.cache_encodings(model)
    batch = data.batch(torch.arange(8))
    encoded = head_features(model, batch)
    rolled = head_features(model, batch, rollout=True)
    assert rolled.shape == encoded.shape == (8, 3, model.observation_dim)
    configuration = slice(0, 3)  # (x, cos theta, sin theta); the rollout starts from the fitted velocity
    torch.testing.assert_close(rolled[:, 0, configuration], encoded[:, 0, configuration])
    q, extra = batch.encoded
    z0 = model.codec.window_latents(q[:, :3], extra[:, :3], torch.zeros(8, 2, 1), step=model._rollout_step)[:, 0]
    z2 = model.step(model.step(z0, batch.actions[:, 0]), batch.actions[:, 1])
    torch.testing.assert_close(rolled[:, 2], model.latent_observation(z2))
    assert not torch.allclose(rolled[:, 2], encoded[:, 2])  # the encoding of observation 2 is not the rollout's
