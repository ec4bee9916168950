"""world_model.training.trainer: exact resumption, seeded reproducibility, divergence handling, run files,
and DistributedDataParallel under torchrun (2 processes, gloo on CPU)."""

from __future__ import annotations

import csv
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from wm_testutil import REPO, max_abs_diff, state_dicts_equal, subprocess_env

import world_model as wm
from lagnet_envs import datasets
from world_model.model import checkpoint
from world_model.training import trainer as train_module
from world_model.training.trainer import TrainingDiverged, make_data, train

CONFIG = wm.preset("tiny-pendulum")  # 2 epochs of 4 steps (32 training trajectories, batch 8)


@pytest.fixture(scope="module")
def data() -> tuple[datasets.Dataset, datasets.Dataset]:
    return make_data(CONFIG)


def weights(path: Path) -> dict[str, torch.Tensor]:
    return wm.load(path).state_dict()


def test_two_epochs_equal_one_resume_one(tmp_path: Path, data) -> None:
    """Bit for bit: the optimizer state, the reward normalisation and the shuffles are restored."""
    straight = train(CONFIG, tmp_path / "straight", data=data, progress=False)
    first = train(CONFIG, tmp_path / "resumed", data=data, progress=False, stop_after_epochs=1)
    assert len(first.history) == 1 and checkpoint.read_metadata(first.checkpoint)[1]["epoch"] == 1
    resumed = train(CONFIG, tmp_path / "resumed", data=data, progress=False, resume=True)
    assert state_dicts_equal(resumed.model.state_dict(), straight.model.state_dict())
    assert state_dicts_equal(weights(resumed.checkpoint), weights(straight.checkpoint))
    # the optimizer state that a further resume would start from is the same too
    opts = []
    for run in (straight, resumed):
        model = wm.LagNetViP(CONFIG.model)
        opt = torch.optim.Adam(model.parameters(), lr=CONFIG.train.lr)
        checkpoint.load(run.checkpoint, optimizer=opt, model=model)
        opts.append(opt.state_dict()["state"])
    assert opts[0].keys() == opts[1].keys()
    for k in opts[0]:
        for name in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(opts[0][k][name], opts[1][k][name])
    losses = [{k: v for k, v in row.items() if k.startswith(("train_", "test_"))} for row in resumed.history]
    assert losses == [{k: v for k, v in row.items() if k.startswith(("train_", "test_"))} for row in straight.history]


def test_resume_is_exact_across_training_phases(tmp_path: Path, data) -> None:
    """Auto-encoder warm-up, encoder-frozen dynamics warm-up, joint phase at its own lr: stopping and
    resuming at each phase boundary gives the uninterrupted run's weights bit for bit."""
    config = CONFIG.replace(train={"epochs": 3, "warmup_epochs": 1, "dynamics_warmup_epochs": 1, "joint_lr": 5e-4})
    straight = train(config, tmp_path / "straight", data=data, progress=False)
    assert [row["phase"] for row in straight.history] == ["ae", "dynamics", "joint"]
    for _ in range(3):
        resumed = train(
            config,
            tmp_path / "resumed",
            data=data,
            progress=False,
            stop_after_epochs=1,
            resume=(tmp_path / "resumed" / "checkpoint.safetensors").exists(),
        )
    assert len(resumed.history) == 3
    assert state_dicts_equal(resumed.model.state_dict(), straight.model.state_dict())


def test_seeded_training_is_reproducible(tmp_path: Path, data) -> None:
    a = train(CONFIG, tmp_path / "a", data=data, progress=False).model.state_dict()
    b = train(CONFIG, tmp_path / "b", data=data, progress=False).model.state_dict()
    assert state_dicts_equal(a, b)
    other = CONFIG.replace(train={"seed": 1})
    c = train(other, tmp_path / "c", data=data, progress=False).model.state_dict()
    assert max_abs_diff(a, c) > 1e-3  # another seed, another initialisation and shuffle


def test_nan_loss_raises_and_keeps_the_last_checkpoint(tmp_path: Path, data, monkeypatch) -> None:
    """A NaN loss in epoch 2 raises TrainingDiverged; epoch 1's checkpoint stays loadable and intact."""
    reference = train(CONFIG, tmp_path / "ref", data=data, progress=False, stop_after_epochs=1)
    steps_per_epoch = len(data[0]) // CONFIG.train.batch_size
    forward = train_module._LossModule.forward
    calls = {"n": 0}

    def nan_in_epoch_two(self, *args, **kwargs):
        losses = forward(self, *args, **kwargs)
        calls["n"] += 1
        if calls["n"] > steps_per_epoch:
            return losses._replace(total=losses.total * float("nan"))
        return losses

    monkeypatch.setattr(train_module._LossModule, "forward", nan_in_epoch_two)
    out = tmp_path / "run"
    with pytest.raises(TrainingDiverged, match=r"loss is nan at epoch 2, step 1 .*last good checkpoint is kept at"):
        train(CONFIG, out, data=data, progress=False)
    assert issubclass(TrainingDiverged, RuntimeError)
    config, meta = checkpoint.read_metadata(out / "checkpoint.safetensors")
    assert config == CONFIG and meta["epoch"] == 1
    assert state_dicts_equal(weights(out / "checkpoint.safetensors"), weights(reference.checkpoint))
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*.tmp"))
    monkeypatch.undo()  # and the run can be resumed from there, to the same result as the reference
    resumed = train(CONFIG, out, data=data, progress=False, resume=True)
    straight = train(CONFIG, tmp_path / "straight", data=data, progress=False)
    assert state_dicts_equal(resumed.model.state_dict(), straight.model.state_dict())


class NanGradient(torch.autograd.Function):
    """The identity, with a NaN gradient: a finite loss whose backward poisons the weights."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        return x.clone()

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return grad * float("nan")


def test_nan_gradient_on_the_last_step_is_not_saved(tmp_path: Path, data, monkeypatch) -> None:
    """A finite loss with a NaN gradient on epoch 2's last step: TrainingDiverged, and the checkpoint
    on disk is still epoch 1's finite one (not the NaN weights)."""
    reference = train(CONFIG, tmp_path / "ref", data=data, progress=False, stop_after_epochs=1)
    steps_per_epoch = len(data[0]) // CONFIG.train.batch_size
    forward = train_module._LossModule.forward
    calls = {"n": 0}

    def nan_gradient_at_the_end(self, *args, **kwargs):
        losses = forward(self, *args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 2 * steps_per_epoch:
            return losses._replace(total=NanGradient.apply(losses.total))
        return losses

    monkeypatch.setattr(train_module._LossModule, "forward", nan_gradient_at_the_end)
    out = tmp_path / "run"
    with pytest.raises(TrainingDiverged, match="weights became NaN/inf in epoch 2.*last good checkpoint is kept"):
        train(CONFIG, out, data=data, progress=False)
    model = wm.load(out / "checkpoint.safetensors")
    assert model.training_meta["epoch"] == 1
    assert state_dicts_equal(model.state_dict(), weights(reference.checkpoint))


def test_resume_rejects_another_config(tmp_path: Path, data) -> None:
    train(CONFIG, tmp_path, data=data, progress=False, stop_after_epochs=1)
    for changed in (
        CONFIG.replace(train={"lr": 5e-4}),
        CONFIG.replace(model={"integrator": "rk4"}),
        CONFIG.replace(data={"seed": 1}),
    ):
        with pytest.raises(ValueError, match=r"cannot resume .*different config.*only train.epochs may change"):
            train(changed, tmp_path, data=data, progress=False, resume=True)
    longer = train(CONFIG.replace(train={"epochs": 3}), tmp_path, data=data, progress=False, resume=True)
    assert [row["epoch"] for row in longer.history] == [1, 2, 3]


def test_resume_without_checkpoint(tmp_path: Path, data) -> None:
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        train(CONFIG, tmp_path / "empty", data=data, progress=False, resume=True)


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_metrics_csv_has_one_row_per_epoch(tmp_path: Path, data) -> None:
    config = CONFIG.replace(train={"epochs": 3})
    train(config, tmp_path, data=data, progress=False, stop_after_epochs=2)
    assert [r["epoch"] for r in read_csv(tmp_path / "metrics.csv")] == ["1", "2"]
    result = train(config, tmp_path, data=data, progress=False, resume=True)
    rows = read_csv(tmp_path / "metrics.csv")
    assert [r["epoch"] for r in rows] == ["1", "2", "3"]  # resuming appends, never duplicates
    for name in ("total", "ae", "dyn", "lat", "reward"):
        assert {f"train_{name}", f"test_{name}"} <= set(rows[0])
        assert all(float(r[f"train_{name}"]) >= 0 for r in rows)
    _, meta = checkpoint.read_metadata(result.checkpoint)
    assert meta["epoch"] == 3 and len(meta["history"]) == 3 and meta["world_size"] == 1


def test_batch_larger_than_data(tmp_path: Path, data) -> None:
    with pytest.raises(ValueError, match="fewer than one batch of 64"):
        train(CONFIG.replace(train={"batch_size": 64}), tmp_path, data=data, progress=False)


# --------------------------------------------------------------------------- DistributedDataParallel

DDP_SCRIPT = """\
import sys

import world_model as wm
from world_model.training.trainer import train

train(wm.preset("tiny-pendulum").replace(train={"epochs": 2, "warmup_epochs": 1}), sys.argv[1], progress=False)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_two_processes_keep_replicas_identical(tmp_path: Path) -> None:
    """``torchrun --nproc_per_node=2``, an auto-encoder warm-up epoch (the dynamics get no gradient)
    then a joint one: the replicas end identical (max |difference| == 0.0) and the result is the
    one-process result up to float32 roundoff in the gradient all-reduce (observed 4e-7 after one
    joint epoch; bound 1e-4, as Adam scales near-zero gradients up to lr-sized steps)."""
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT)
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes=1",
        "--nproc_per_node=2",
        f"--master_port={free_port()}",
        str(script),
        str(out),
    ]
    res = subprocess.run(cmd, cwd=REPO, env=subprocess_env(), capture_output=True, text=True, timeout=90)
    assert res.returncode == 0, res.stderr[-3000:]
    _, meta = checkpoint.read_metadata(out / "checkpoint.safetensors")
    assert meta["world_size"] == 2
    assert meta["replica_max_abs_diff"] == 0.0
    assert [r["epoch"] for r in read_csv(out / "metrics.csv")] == ["1", "2"]  # written by rank 0 only
    config = wm.preset("tiny-pendulum").replace(train={"epochs": 2, "warmup_epochs": 1})
    single = train(config, tmp_path / "single", progress=False)
    assert max_abs_diff(weights(out / "checkpoint.safetensors"), single.model.state_dict()) < 1e-4
