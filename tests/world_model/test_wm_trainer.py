"""The one trainer (world_model.training.trainer.Trainer) and its schedule: ``lagnet train`` and the
model-based loop's fits run the same phases, optimizer, learning rates and non-finite handling; a
step-budget fit resumes exactly from its checkpoint between phases."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from wm_testutil import state_dicts_equal

import world_model as wm
from world_model.model import checkpoint
from world_model.model.lagnetvip import LagNetViP, build
from world_model.training import schedule
from world_model.training import trainer as trainer_module
from world_model.training.trainer import TensorData, Trainer, flush_denormal, make_data, train

#: An angle model with every phase and a decaying learning rate.
CONFIG = wm.preset("tiny-pendulum-angles").replace(
    train={"epochs": 3, "warmup_epochs": 1, "dynamics_warmup_epochs": 1, "joint_lr": 5e-4, "lr_decay": 0.3})
PLAN = [("ae", 4), ("dynamics", 4), ("joint", 4)]


@pytest.fixture(scope="module")
def data() -> TensorData:
    return TensorData(make_data(CONFIG)[0])


def fresh() -> LagNetViP:
    torch.manual_seed(0)
    return build(CONFIG)


def test_a_step_budget_fit_resumes_exactly_between_phases(data: TensorData, tmp_path: Path) -> None:
    """Saved after each phase and loaded into a new model and optimizer, the fit continues to the
    uninterrupted fit's weights and optimizer state, bit for bit (as the loop resumes its iterations)."""
    straight = Trainer(fresh())
    straight.fit_plan(data, PLAN, batch_size=4, seed=7)

    model = fresh()
    trainer = Trainer(model)
    path = tmp_path / "fit.safetensors"
    with flush_denormal():
        for i, (name, steps) in enumerate(PLAN):
            trainer.fit_steps(data, name, steps=steps, batch_size=4, seed=7 + i)
            trainer.save(path, {"epoch": 0, "history": []})
            run_config, meta = checkpoint.read_metadata(path)
            model = LagNetViP(run_config.model, run_config=run_config, training_meta=meta)
            trainer = Trainer(model)
            checkpoint.load(path, optimizer=trainer.optimizer, model=model)
    assert state_dicts_equal(model.state_dict(), straight.model.state_dict())
    a, b = straight.optimizer.state_dict()["state"], trainer.optimizer.state_dict()["state"]
    assert a.keys() == b.keys() and all(torch.equal(a[k][n], b[k][n]) for k in a for n in ("exp_avg", "exp_avg_sq"))


def test_steps_follow_the_schedule_of_their_phase(data: TensorData, monkeypatch) -> None:
    """Step i of n of a phase gets the rate of its place among the phase's epochs: the base rate first,
    cosine-decayed toward lr_decay times it; lagnet train's epochs get the same function's rates."""
    rates: list[float] = []
    monkeypatch.setattr(Trainer, "set_learning_rate", lambda self, lr: rates.append(lr))
    Trainer(fresh()).fit_steps(data, "dynamics", steps=8, batch_size=4, seed=0)
    tc = CONFIG.train
    assert rates[0] == rates[1] == tc.lr  # the phase's start (set at its beginning, then for step 1)
    assert all(b < a for a, b in zip(rates[1:], rates[2:], strict=False))
    assert rates[-1] > tc.lr * tc.lr_decay
    assert math.isclose(rates[-1], schedule.learning_rate(tc, 1 + 7 / 8, "dynamics"))
    # a joint phase after the schedule's epochs (the loop's fine-tuning) starts at joint_lr
    assert schedule.learning_rate(tc, schedule.step_epoch(tc, "joint", 0, 30), "joint") == tc.joint_lr


def test_train_and_the_loop_fit_with_the_same_trainer(tmp_path: Path, monkeypatch) -> None:
    from world_model import mbrl
    from world_model.mbrl import fit

    steps = {"n": 0}
    real_step = Trainer.step

    def counted(self, *args, **kwargs):
        steps["n"] += 1
        return real_step(self, *args, **kwargs)

    monkeypatch.setattr(Trainer, "step", counted)
    tiny = wm.preset("tiny-pendulum")
    train(tiny, tmp_path / "train", progress=False, stop_after_epochs=1)
    assert steps["n"] == (len(make_data(tiny)[0]) // tiny.train.batch_size)
    config = mbrl.default_config("pendulum", "tiny")
    model = fit.fresh_model(config)
    episodes = mbrl.collect(model, None, config, 0).episodes
    before = steps["n"]
    fit.train_model(fit.new_trainer(model), TensorData(mbrl.to_sequences(episodes, 4, 4)), config, 0, fresh=True)
    assert steps["n"] - before == config.initial_model_steps + config.model_steps


def test_skip_fraction_is_checked() -> None:
    with pytest.raises(ValueError, match="skip_nonfinite must be a fraction in"):
        Trainer(fresh(), skip_nonfinite=1.5)
    assert trainer_module.make_optimizer(fresh()).param_groups[0]["weight_decay"] == CONFIG.train.weight_decay
