"""The model stage of the loop: the world model fitted to the real episodes so far, by the one
trainer (:class:`~world_model.training.trainer.Trainer`) that ``lagnet train`` runs too.

A fresh model first trains from scratch for ``initial_model_steps`` steps over its config's phases
(auto-encoder warm-up, dynamics on frozen encodings, joint) in proportion to their epochs, each step
at the learning rate the schedule gives its place in its phase; every iteration then fine-tunes for
``model_steps`` steps, a joint phase of its own. Batches are drawn with replacement from seeds of
the iteration's ``model`` stage, so a fit is a function of the run's seed and what is on disk.

A fresh model's first dynamics steps see an encoder trained on a few hundred frames: its chart can
still jump, and a sequence whose encoded velocity is far beyond the real ones makes the untrained
dynamics overflow. The loop's trainer therefore skips a step whose loss is not finite, up to
``SKIP_NONFINITE`` of a phase's steps.
"""

from __future__ import annotations

import torch

from world_model.mbrl.config import MBRLConfig, MBRLConfigError, stage_seed
from world_model.model import checkpoint
from world_model.model.config import Config, preset
from world_model.model.lagnetvip import LagNetViP, build
from world_model.training.schedule import phase_plan
from world_model.training.trainer import TensorData, Trainer, fit_reward_scale, make_optimizer

__all__ = ["train_model", "fresh_model", "new_trainer", "run_model_config", "SKIP_NONFINITE"]

#: The fraction of a phase's steps whose loss may be non-finite before the fit fails.
SKIP_NONFINITE = 0.5


def new_trainer(model: LagNetViP, optimizer: torch.optim.Optimizer | None = None) -> Trainer:
    """The loop's trainer of ``model`` (a fresh optimizer unless one is restored)."""
    return Trainer(model, optimizer if optimizer is not None else make_optimizer(model),
                   skip_nonfinite=SKIP_NONFINITE, kept=lambda: "the last committed iteration is kept")


def fresh_model(config: MBRLConfig) -> LagNetViP:
    """The model iteration 0 starts from: the starting checkpoint, or a new model of the preset
    (initialised from the run's seed)."""
    if config.checkpoint:
        model = checkpoint.resolve_model(config.checkpoint)
        if model.config.system != config.system:
            raise MBRLConfigError("checkpoint", f"{config.checkpoint} is a model of the {model.config.system}, "
                                  f"not of the {config.system}")
        model.training_meta = {"epoch": 0, "history": [], "mbrl_start": config.checkpoint}
        return model
    torch.manual_seed(stage_seed(config.seed, 0, "init"))
    return build(run_model_config(config))


def run_model_config(config: MBRLConfig) -> Config:
    """The config of every model of a run of ``config``: its preset's (named ``mbrl-PRESET``), or its
    starting checkpoint's (whose header is read, not its weights)."""
    if config.checkpoint:
        if config.checkpoint in checkpoint.PRETRAINED:
            return checkpoint.load_pretrained(config.checkpoint).run_config
        return checkpoint.read_metadata(config.checkpoint)[0]
    run_config = preset(config.model_preset)
    return run_config.replace(name=f"mbrl-{run_config.name}")


def train_model(trainer: Trainer, data: TensorData, config: MBRLConfig, iteration: int, *,
                fresh: bool) -> dict[str, float]:
    """The model stage of ``iteration``: the phases from scratch (a fresh model), then ``model_steps``
    of fine-tuning; the last phase's mean losses and the steps skipped in all.

    Raises:
        TrainingDiverged: more than ``SKIP_NONFINITE`` of a phase's losses, or a weight, became NaN/inf.
    """
    model = trainer.model
    plan = phase_plan(model.run_config.train, config.initial_model_steps) if fresh else []
    if fresh:  # the reward head predicts normalised rewards, fitted on the first data (as training does)
        fit_reward_scale(model, data)
    plan.append(("joint", config.model_steps))
    batch = config.batch_size or model.run_config.train.batch_size
    return trainer.fit_plan(data, plan, batch_size=batch, seed=stage_seed(config.seed, iteration, "model"))
