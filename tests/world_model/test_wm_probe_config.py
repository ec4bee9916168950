"""Issue 13, D2 and D8: config values are validated by the config types before anything is
built or generated; a checkpoint header with a bad value, or a non-finite weight, is a
CheckpointError naming the file and the field or tensor; oversized data are usage errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from wm_testutil import usage_error

import world_model as wm
from world_model.cli import commands as cli
from world_model.model import checkpoint
from world_model.model.checkpoint import CheckpointError
from world_model.model.config import MAX_HIDDEN, ConfigError, DataConfig, ModelConfig, TrainConfig


def rewrite_config(src: Path, dst: Path, section: str, field: str, value) -> Path:
    """``src`` saved again with ``config[section][field] = value`` in its header."""
    with safe_open(str(src), framework="pt") as f:
        meta = f.metadata()
    config = json.loads(meta["config"])
    config[section][field] = value
    save_file(load_file(str(src)), str(dst), metadata={**meta, "config": json.dumps(config)})
    return dst


@pytest.fixture
def no_build(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail if a model is built (on any device) before the header's values are checked."""

    def forbidden(self, *args, **kwargs):
        raise AssertionError("a model was built from an unchecked config")

    monkeypatch.setattr(checkpoint.LagNetViP, "__init__", forbidden)


# --------------------------------------------------------------------------- D2: checkpoint headers


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("hidden", 10**12),  # used to try an 8 TB allocation
        ("hidden", -1),  # used to give a raw torch error
        ("hidden", 0),
        ("hidden", MAX_HIDDEN + 1),
        ("hidden", 16.0),
        ("hidden", True),
        ("head_hidden", 10**9),
        ("dt", 0),  # used to load; dreams then returned NaN
        ("dt", -0.05),  # used to flip q_dot's sign silently
        ("dt", math.inf),
        ("dt", "0.05"),
        ("frames", 1),  # used to load and fail later
        ("frames", 0),
        ("integrator", "leapfrog"),
        ("integrator", ["rk4"]),
        ("latent_dim", 10**9),
        ("action_dim", -1),
        ("termination_head", "yes"),
        ("system", "cartpole"),
    ],
)
def test_bad_header_values_are_refused_before_building(pendulum_ckpt: Path, tmp_path: Path, no_build,
                                                       field: str, value) -> None:
    path = rewrite_config(pendulum_ckpt, tmp_path / "bad.safetensors", "model", field, value)
    for load in (wm.load, checkpoint.read_metadata, checkpoint.resolve_model):
        with pytest.raises(CheckpointError) as e:
            load(path)
        assert str(path) in str(e.value) and field in str(e.value)


@pytest.mark.parametrize(
    ("section", "field", "value"),
    [("train", "lr", -1.0), ("train", "batch_size", 0), ("train", "joint_lr", math.nan), ("data", "horizon", 1),
     ("data", "policy", "bogus"), ("data", "test_fraction", 1.5)],
)
def test_bad_train_and_data_values_are_refused(pendulum_ckpt: Path, tmp_path: Path, section: str, field: str,
                                               value) -> None:
    path = rewrite_config(pendulum_ckpt, tmp_path / "bad.safetensors", section, field, value)
    with pytest.raises(CheckpointError, match=f"{section}.{field}") as e:
        wm.load(path)
    assert str(path) in str(e.value)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_weight_is_refused_naming_it(pendulum_ckpt: Path, tmp_path: Path, bad: float) -> None:
    tensors = load_file(str(pendulum_ckpt))
    with safe_open(str(pendulum_ckpt), framework="pt") as f:
        meta = f.metadata()
    name = "model.dynamics.potential.net.linears.2.weight"
    assert name in tensors
    tensors[name][0, 0] = bad
    path = tmp_path / "nan.safetensors"
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(CheckpointError, match="non-finite") as e:
        wm.load(path)
    assert str(path) in str(e.value) and name in str(e.value)
    # optimizer state too
    tensors = load_file(str(pendulum_ckpt))
    opt = next(k for k in tensors if k.startswith("optim.") and k.endswith("exp_avg"))
    tensors[opt].view(-1)[0] = bad
    save_file(tensors, str(path), metadata=meta)
    model = wm.load(pendulum_ckpt)
    with pytest.raises(CheckpointError, match=opt):
        checkpoint.load(path, optimizer=torch.optim.Adam(model.parameters()), model=model)


# --------------------------------------------------------------------------- D2: the config types


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: ModelConfig(hidden=-1), "model.hidden"),
        (lambda: ModelConfig(hidden=10**12), "model.hidden"),
        (lambda: ModelConfig(head_hidden=0), "model.head_hidden"),
        (lambda: ModelConfig(dt=0.0), "model.dt"),
        (lambda: ModelConfig(dt=-0.05), "model.dt"),
        (lambda: ModelConfig(dt=math.nan), "model.dt"),
        (lambda: ModelConfig(frames=1), "model.frames"),
        (lambda: ModelConfig(integrator=3), "model.integrator"),
        (lambda: ModelConfig(system=["pendulum"]), "model.system"),
        (lambda: DataConfig(num_trajectories=0), "data.num_trajectories"),
        (lambda: DataConfig(horizon=1), "data.horizon"),
        (lambda: DataConfig(policy="bogus"), "data.policy"),
        (lambda: DataConfig(init="far"), "data.init"),
        (lambda: DataConfig(seed=-1), "data.seed"),
        (lambda: DataConfig(test_fraction=0.0), "data.test_fraction"),
        (lambda: DataConfig(test_fraction=1.0), "data.test_fraction"),
        (lambda: TrainConfig(epochs=0), "train.epochs"),
        (lambda: TrainConfig(lr=math.inf), "train.lr"),
        (lambda: TrainConfig(weight_decay=-1e-5), "train.weight_decay"),
        (lambda: TrainConfig(grad_clip=math.nan), "train.grad_clip"),
        (lambda: TrainConfig(joint_lr=0.0), "train.joint_lr"),
        (lambda: TrainConfig(terms="ae"), "train.terms"),
        (lambda: TrainConfig(threads=-1), "train.threads"),
        (lambda: wm.preset("tiny-pendulum").replace(data={"num_trajectories": 5}).check_trainable(),
         "data.num_trajectories"),
    ],
)
def test_config_types_validate_each_field(make, field: str) -> None:
    with pytest.raises(ConfigError) as e:
        make()
    assert e.value.field == field and field in str(e.value)
    assert isinstance(e.value, ValueError)


def test_every_preset_is_valid_and_trainable() -> None:
    for config in wm.PRESETS.values():
        assert wm.Config.from_dict(config.to_dict()) == config
        config.check_trainable()
    for name in checkpoint.PRETRAINED:
        if (checkpoint.PRETRAINED_DIR / checkpoint.PRETRAINED[name]).is_file():
            wm.load_pretrained(name)  # the shipped checkpoints pass the checks


# --------------------------------------------------------------------------- D8: sizes, usage errors


def test_generate_too_large_for_memory_is_a_usage_error(tmp_path: Path, capsys, no_work) -> None:
    """``-n 100000000 -t 1000`` used to die in numpy with an _ArrayMemoryError for 744 GiB."""
    err = usage_error(["generate", "pendulum", "-n", "100000000", "-t", "1000", "--out", str(tmp_path / "d.npz")],
                      capsys)
    assert "--num-trajectories 100000000 --horizon 1000" in err and "TiB in memory" in err
    assert "half of this machine's RAM" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_dataset_bound_follows_the_machine(tmp_path: Path, capsys, no_work, monkeypatch) -> None:
    need = cli.dataset_bytes("pendulum", 1000, 10)
    assert need == 1000 * (12 * 32 * 32 + 8 * 2 * 10 + 29 * 9)
    monkeypatch.setattr(cli, "_memory_limit", lambda: need - 1)
    err = usage_error(["generate", "pendulum", "-n", "1000", "-t", "10", "--out", str(tmp_path / "d.npz")], capsys)
    assert "--num-trajectories 1000 --horizon 10" in err
    err = usage_error(["train", "--preset", "tiny-pendulum", "--set", "data.num_trajectories=1000",
                       "--set", "data.horizon=10", "--out", str(tmp_path / "run")], capsys)
    assert "data.num_trajectories=1000, data.horizon=10" in err and "in memory" in err


@pytest.mark.parametrize(
    ("setting", "expected"),
    [
        ("model.hidden=-1", "--set model.hidden=-1: model.hidden must be an integer in [1, 4096], got -1"),
        ("model.hidden=1000000000000", "model.hidden must be an integer in [1, 4096]"),
        ("model.frames=0", "--set model.frames=0: model.frames must be 3"),
        ("model.frames=1", "model.frames must be 3"),
        ("model.head_hidden=0", "--set model.head_hidden=0: model.head_hidden"),
        ("data.test_fraction=1", "--set data.test_fraction=1: data.test_fraction"),
        ("train.weight_decay=-1", "--set train.weight_decay=-1: need a finite train.weight_decay >= 0"),
    ],
)
def test_train_bad_sizes_are_usage_errors(setting: str, expected: str, tmp_path: Path, capsys, no_work) -> None:
    """``--set model.hidden=-1`` and ``--set model.frames=0`` used to give torch tracebacks."""
    err = usage_error(["train", "--preset", "tiny-pendulum", "--set", setting, "--out", str(tmp_path / "r")], capsys)
    assert expected in err


# --------------------------------------------------------------------------- minor items


def test_train_refuses_a_preset_of_another_system(tmp_path: Path, capsys, no_work) -> None:
    """``--preset tiny-pendulum --set model.system=acrobot`` used to train an acrobot model with the pendulum's dt."""
    err = usage_error(["train", "--preset", "tiny-pendulum", "--set", "model.system=acrobot",
                       "--out", str(tmp_path / "r")], capsys)
    assert "--set model.system=acrobot" in err and "tiny-pendulum is a preset of the pendulum" in err
    assert "tiny-acrobot" in err  # the fix


def test_help_speaks_to_users() -> None:
    parser = cli.build_parser()
    text = parser.format_help()
    assert "``" not in text and ":func:" not in text and ":class:" not in text
    assert "Every argument is checked" not in text  # the developers' docstring is not the user's help
    commands = parser._subparsers._group_actions[0].choices
    for name, sub in commands.items():
        help_text = sub.format_help()
        assert "``" not in help_text, name
        assert sub.description, f"lagnet {name} --help has no description"
