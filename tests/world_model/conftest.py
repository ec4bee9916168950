"""Fixtures of the world-model tests: tiny trained checkpoints, made once per session.

The ``tiny-pendulum`` / ``tiny-acrobot`` presets (hidden 16, 40 trajectories, 2 epochs)
train in about a second; every test that needs a trained model shares these files and
loads a fresh copy of the model, so no test sees another test's changes.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from wm_testutil import break_checkpoint, overflow_checkpoint

import world_model as wm
from lagnet_envs import datasets
from world_model import mbrl
from world_model.control import inspection, plan
from world_model.training import ablate, run
from world_model.training.trainer import train

# The suite is timed on one thread (and runs next to other jobs): tiny models gain nothing
# from more threads, and one thread makes the timings steady.
torch.set_num_threads(1)

HERE = Path(__file__).parent
# train() logs float(loss) of tensors that require grad; torch warns about it once per process.
TRAIN_LOG_WARNING = "ignore:Converting a tensor with requires_grad=True to a scalar:UserWarning"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if HERE in Path(item.fspath).parents:
            item.add_marker(pytest.mark.filterwarnings(TRAIN_LOG_WARNING))


def _train_tiny(tmp_path_factory: pytest.TempPathFactory, system: str) -> Path:
    out = tmp_path_factory.mktemp(f"tiny-{system}")
    return train(wm.preset(f"tiny-{system}"), out, progress=False).checkpoint


@pytest.fixture(scope="session")
def pendulum_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A trained ``tiny-pendulum`` checkpoint (with optimizer state and training metadata)."""
    return _train_tiny(tmp_path_factory, "pendulum")


@pytest.fixture(scope="session")
def acrobot_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A trained ``tiny-acrobot`` checkpoint."""
    return _train_tiny(tmp_path_factory, "acrobot")


@pytest.fixture(scope="session")
def checkpoints(pendulum_ckpt: Path, acrobot_ckpt: Path) -> dict[str, Path]:
    return {"pendulum": pendulum_ckpt, "acrobot": acrobot_ckpt}


@pytest.fixture(params=["pendulum", "acrobot"])
def system(request) -> str:
    return request.param


@pytest.fixture
def tiny_ckpt(checkpoints: dict[str, Path], system: str) -> Path:
    """The tiny checkpoint of the parametrised ``system``."""
    return checkpoints[system]


@pytest.fixture(scope="session")
def broken_ckpt(pendulum_ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny pendulum with its potential and forces outputs scaled by 1e6: the latent explodes."""
    return break_checkpoint(pendulum_ckpt, tmp_path_factory.mktemp("broken") / "exploding.safetensors", 1e6)


@pytest.fixture(scope="session")
def nan_ckpt(pendulum_ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny pendulum with finite weights whose inertia overflows: the first step is non-finite."""
    return overflow_checkpoint(pendulum_ckpt, tmp_path_factory.mktemp("nan") / "nan.safetensors")


@pytest.fixture
def no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if any command's work starts: data generated, a model trained or ablated, episodes
    planned, a model inspected or a model-based run begun (usage errors come before all of them)."""

    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the arguments were checked")

    monkeypatch.setattr(datasets, "generate", forbidden)
    monkeypatch.setattr(run, "train", forbidden)
    monkeypatch.setattr(ablate, "train", forbidden)
    monkeypatch.setattr(ablate, "make_data", forbidden)
    monkeypatch.setattr(plan, "run", forbidden)
    monkeypatch.setattr(inspection, "inspect", forbidden)
    monkeypatch.setattr(mbrl, "run", forbidden)
