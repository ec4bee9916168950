"""world_model.training.evaluate (metrics, plot, GIF; the error measures on known answers) and the
``lagnet`` command line (world_model.cli.commands)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from wm_testutil import REPO, subprocess_env

import world_model as wm
from lagnet_envs import datasets
from world_model.cli import commands as cli
from world_model.training.evaluate import (
    HORIZONS,
    EvalConfig,
    angle_r2,
    energy_drift,
    eval_data,
    evaluate,
    rollout_errors,
)

SMALL = EvalConfig(num_trajectories=8, energy_steps=5, batch_size=3, gif_trajectories=2)
PNG, GIF = b"\x89PNG\r\n\x1a\n", (b"GIF87a", b"GIF89a")


def test_evaluate_writes_metrics_plot_and_gif(tiny_ckpt: Path, system: str, tmp_path: Path) -> None:
    model = wm.load(tiny_ckpt)
    baseline = wm.LagNetViP(wm.preset(f"tiny-{system}").replace(model={"transition": "mlp"}).model)
    metrics = evaluate(model, tmp_path, config=SMALL, baselines={"latent_mlp": baseline})
    assert json.loads((tmp_path / "metrics.json").read_text()) == metrics
    assert (tmp_path / "error_vs_step.png").read_bytes()[:8] == PNG
    assert (tmp_path / "rollout.gif").read_bytes()[:6] in GIF
    horizon, train_horizon = HORIZONS[system], model.run_config.data.horizon - 1
    assert (metrics["system"], metrics["horizon"], metrics["train_horizon"]) == (system, horizon, train_horizon)
    assert set(metrics["mse"]) == {"lagnetvip", "latent_mlp", "copy_last"}
    for s in metrics["mse"].values():
        assert len(s["per_step"]) == horizon and all(x >= 0 for x in s["per_step"])
        np.testing.assert_allclose(s["mean"], np.mean(s["per_step"]), rtol=1e-12)
        np.testing.assert_allclose(s["mean_in_range"], np.mean(s["per_step"][:train_horizon]), rtol=1e-12)
        assert "mean_extrapolated" in s  # both horizons reach beyond the tiny presets' training horizon
    assert metrics["angle_r2"] <= 1.0
    assert set(metrics["energy_drift"]) == {"euler", "semi_implicit", "rk4"}
    assert all(np.isfinite(v) and v >= 0 for v in metrics["energy_drift"].values())


def test_evaluate_without_output_dir(pendulum_ckpt: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    metrics = evaluate(wm.load(pendulum_ckpt), None, config=EvalConfig(num_trajectories=4, energy_steps=2, horizon=5))
    assert len(metrics["mse"]["lagnetvip"]["per_step"]) == 5
    assert list(tmp_path.iterdir()) == []


def test_eval_data_is_held_out(pendulum_ckpt: Path) -> None:
    model = wm.load(pendulum_ckpt)
    data = eval_data(model, num_trajectories=5, horizon=7)
    assert data.obs.shape == (5, 8, 3, 32, 32) and data.actions.shape == (5, 7, 1)
    d = model.run_config.data
    train = datasets.generate("pendulum", 5, 8, policy=d.policy, init=d.init, seed=d.seed)
    assert data.meta["seed"] != d.seed and not np.array_equal(data.states[:, 0], train.states[:, 0])


# --------------------------------------------------------------------------- error measures on known answers


@pytest.fixture(scope="module")
def moving() -> datasets.Dataset:
    return datasets.generate("pendulum", 7, 6, policy="random", seed=1)


def static_copy(data: datasets.Dataset) -> datasets.Dataset:
    """The same trajectories with every frame replaced by the first: nothing moves."""
    frames = np.repeat(data.frames[:, :1], data.frames.shape[1], axis=1)
    return datasets.Dataset(frames, data.actions, data.rewards, data.terminated, data.states, dict(data.meta))


class Oracle:
    """A "model" whose prediction is the truth: rollout_errors must then be exactly 0."""

    def __init__(self, data: datasets.Dataset) -> None:
        self.data, self.lo = data, 0

    def predict(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        n = obs.shape[0]
        truth = torch.from_numpy(np.ascontiguousarray(self.data.obs[self.lo : self.lo + n])).float() / 255.0
        assert torch.equal(truth[:, 0], obs)  # it is given the first observation of its batch
        assert torch.equal(actions, torch.from_numpy(self.data.actions[self.lo : self.lo + n]))
        self.lo += n
        return truth


def test_rollout_errors(moving: datasets.Dataset, pendulum_ckpt: Path) -> None:
    copy_last = rollout_errors(None, moving, batch_size=3)
    assert copy_last.shape == (5,) and np.all(copy_last > 0)  # wide-velocity starts all move
    assert np.all(rollout_errors(None, static_copy(moving), batch_size=3) == 0.0)
    assert np.all(rollout_errors(Oracle(moving), moving, batch_size=3) == 0.0)
    model = rollout_errors(wm.load(pendulum_ckpt), moving, batch_size=3)
    assert model.shape == (5,) and np.all((model >= 0) & (model <= 1))
    # batching does not change the result (float32 sums: 1e-6 relative)
    np.testing.assert_allclose(rollout_errors(wm.load(pendulum_ckpt), moving, batch_size=7), model, rtol=1e-6)


class AngleEncoder:
    """A "model" whose q is (cos theta, sin theta) of the true angle, in the order angle_r2 asks."""

    config = SimpleNamespace(q_dim=2)
    angles = False  # a euclidean q: angle_r2 maps q itself

    def __init__(self, data: datasets.Dataset, noise: float = 0.0) -> None:
        theta = data.states[..., 0].reshape(-1)
        rng = np.random.default_rng(0)
        q = np.stack([np.cos(theta), np.sin(theta)], 1) + noise * rng.standard_normal((len(theta), 2))
        self.z = torch.from_numpy(np.concatenate([q, np.zeros_like(q)], 1))

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        assert obs.shape[0] == len(self.z)
        return self.z


def test_angle_r2(moving: datasets.Dataset, pendulum_ckpt: Path) -> None:
    assert angle_r2(AngleEncoder(moving), moving) == pytest.approx(1.0, abs=1e-9)
    noisy = angle_r2(AngleEncoder(moving, noise=0.3), moving)
    assert 0.0 < noisy < 0.99
    blind = AngleEncoder(moving)
    blind.z = torch.zeros_like(blind.z)  # a q that says nothing about the angle
    assert angle_r2(blind, moving) < 0.1
    assert angle_r2(wm.load(pendulum_ckpt), moving) <= 1.0


def test_energy_drift(pendulum_ckpt: Path, moving: datasets.Dataset) -> None:
    model = wm.load(pendulum_ckpt)
    assert energy_drift(model, moving, steps=0) == 0.0
    for method in ("euler", "semi_implicit", "rk4"):
        drift = energy_drift(model, moving, steps=10, method=method)
        assert np.isfinite(drift) and drift >= 0.0


# --------------------------------------------------------------------------- command line


def test_cli_generate(tmp_path: Path) -> None:
    out = tmp_path / "d.npz"
    cmd = [sys.executable, "-m", "world_model.cli", "generate", "pendulum", "-n", "8", "-t", "3", "--out", str(out)]
    res = subprocess.run(cmd, cwd=REPO, env=subprocess_env(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"wrote {out}" in res.stdout
    data = datasets.load(out)
    assert data.obs.shape == (8, 3, 3, 32, 32) and data.system == "pendulum"
    assert out.with_suffix(".png").read_bytes()[:8] == PNG


def test_cli_train_evaluate_dream(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    assert cli.main(["train", "--preset", "tiny-pendulum", "--out", str(run), "--set", "train.epochs=1"]) == 0
    ckpt = run / "checkpoint.safetensors"
    out = capsys.readouterr().out  # per-epoch lines, then a JSON summary
    summary = json.loads(out[out.index('{\n  "checkpoint"') :])
    assert summary["checkpoint"] == str(ckpt) and summary["test_dyn"] >= 0
    config, meta = wm.model.checkpoint.read_metadata(ckpt)
    assert config.name == "tiny-pendulum" and config.train.epochs == 1 and meta["epoch"] == 1
    assert cli.main(["train", "--preset", "tiny-pendulum", "--out", str(run), "--epochs", "2", "--resume"]) == 0
    assert wm.model.checkpoint.read_metadata(ckpt)[1]["epoch"] == 2

    ev = tmp_path / "eval"
    assert cli.main(["evaluate", str(ckpt), "--num-trajectories", "6", "--out", str(ev)]) == 0
    assert {p.name for p in ev.iterdir()} >= {"metrics.json", "error_vs_step.png", "rollout.gif"}
    assert "the env's reset distribution:" in capsys.readouterr().out

    gif = tmp_path / "dream.gif"
    assert cli.main(["dream", "--checkpoint", str(ckpt), "--steps", "4", "--out", str(gif)]) == 0
    assert gif.read_bytes()[:6] in GIF


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["train", "--preset", "tiny-pendulum", "--set", "epochs=3"], "--set expects section.field=value"),
        (["train", "--preset", "tiny-pendulum", "--set", "train.epoch=3"], "--set train.epoch=3"),
    ],
)
def test_cli_bad_overrides(argv: list[str], match: str, tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match=match):
        cli.main([*argv, "--out", str(tmp_path)])


def test_cli_usage_errors(capsys) -> None:
    with pytest.raises(SystemExit) as e:
        cli.main(["generate", "bogus"])
    assert e.value.code == 2 and "invalid choice: 'bogus'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.main([])
    assert e.value.code == 2


@pytest.mark.parametrize("coordinates", ["angles", "euclidean"])
def test_encode_observations_is_encode_of_every_observation(system: str, coordinates: str) -> None:
    """Each frame encoded once gives what encoding each observation whole gives, bit for bit."""
    from world_model.training.evaluate import encode_observations

    torch.manual_seed(0)
    config = wm.preset(f"tiny-{system}" + ("-angles" if coordinates == "angles" else "")).model
    assert config.coordinates == coordinates
    model = wm.LagNetViP(config).eval()
    data = datasets.generate(system, 5, 7, seed=3)
    flat = torch.from_numpy(np.ascontiguousarray(data.obs.reshape(-1, *data.obs.shape[2:])))
    with torch.no_grad():
        whole = model.encode(flat).view(5, 7, -1)
    assert torch.equal(encode_observations(model, data), whole)
    if coordinates == "angles":  # q alone does not depend on the velocity's refinement
        q = model.config.q_dim
        assert torch.equal(encode_observations(model, data, fit=False)[..., :q], whole[..., :q])


def test_encode_observations_of_a_refining_prismatic_model() -> None:
    """The cartpole's codec (a prismatic joint, each frame refined on the decoder) too."""
    from world_model.training.evaluate import encode_observations

    torch.manual_seed(0)
    model = wm.LagNetViP(wm.preset("tiny-cartpole").model).eval()
    assert model.config.refine >= 1
    data = datasets.generate("cartpole", 5, 7, seed=3, policy="centred", task="swingup")
    flat = torch.from_numpy(np.ascontiguousarray(data.obs.reshape(-1, *data.obs.shape[2:])))
    with torch.no_grad():
        whole = model.encode(flat).view(5, 7, -1)
    assert torch.equal(encode_observations(model, data), whole)


@pytest.mark.parametrize("size", [8, 17, 28, 32, 64])
def test_flat_size_is_the_convolutions_output(size: int) -> None:
    from world_model.model.autoencoder import Encoder, FrameEncoder, flat_size

    for enc in (Encoder(4, size=size), FrameEncoder(1, size=size)):
        out = enc.convs(torch.zeros(1, enc.convs[0].in_channels, size, size))
        assert flat_size(enc.convs, size) == out.shape[1]


def test_a_joint_models_rollout_errors_are_its_observations_errors(system: str) -> None:
    """Frame by frame (each frame's error once) is the mean over each whole predicted observation."""
    torch.manual_seed(1)
    model = wm.LagNetViP(wm.preset(f"tiny-{system}-angles").model).eval()
    data = datasets.generate(system, 5, 6, seed=4)
    o = torch.from_numpy(np.ascontiguousarray(data.obs)).float() / 255.0
    with torch.no_grad():
        pred = model.predict(o[:, 0], torch.from_numpy(data.actions))[:, 1:]
    whole = ((pred - o[:, 1:]) ** 2).mean(dim=(2, 3, 4)).mean(0).numpy()
    np.testing.assert_allclose(rollout_errors(model, data, batch_size=2), whole, rtol=1e-5)


def test_copying_the_first_observation_frame_by_frame_is_the_whole_observations_error(system: str) -> None:
    data = datasets.generate(system, 4, 7, seed=5)
    o = torch.from_numpy(np.ascontiguousarray(data.obs)).float() / 255.0
    whole = ((o[:, :1] - o[:, 1:]) ** 2).mean(dim=(2, 3, 4)).mean(0).numpy()
    np.testing.assert_allclose(rollout_errors(None, data, batch_size=3), whole, rtol=1e-5)


def test_per_frame_errors_do_not_depend_on_how_many_trajectories_run_at_once(system: str, monkeypatch) -> None:
    """The per-frame errors are computed ERROR_TRAJECTORIES trajectories at a time: any chunk size,
    one that leaves a remainder included, gives the same bits as the whole batch at once."""
    from world_model.training import evaluate as ev

    torch.manual_seed(2)
    model = wm.LagNetViP(wm.preset(f"tiny-{system}-angles").model).eval()
    data = datasets.generate(system, 7, 5, seed=6)
    results = {}
    for chunk in (1, 3, 100):
        monkeypatch.setattr(ev, "ERROR_TRAJECTORIES", chunk)
        results[chunk] = [rollout_errors(m, data, batch_size=5) for m in (None, model)]
    for chunk in (1, 3):
        for ours, whole in zip(results[chunk], results[100], strict=True):
            assert np.array_equal(ours, whole)
    assert results[100][1].min() > 0  # a model's errors, not the baseline's zeros
