"""The one trainer of LagNetViP (and its ablations and baseline), for every caller.

:class:`Trainer` owns a model's optimisation: the optimizer, the phases of its config with their
loss terms and learning rates (:mod:`world_model.training.schedule`), the handling of non-finite
steps, the losses it reports and its checkpoints. Its callers: :func:`~world_model.training.run.train`
runs it over epochs of a dataset into a run directory (``lagnet train --preset pendulum --out
runs/pendulum``, the ablations and the benchmark scripts; importable from here too), :meth:`Trainer.fit_plan`
over a budget of steps (the model-based loop's fits), and :func:`~world_model.training.refit.refit_decoder`
over a decoder alone (the rest of the model frozen).
"""

from __future__ import annotations

import contextlib
import math
import os
import typing
from pathlib import Path
from typing import Any

import torch
from torch import nn

from world_model.model import checkpoint
from world_model.model.config import Config
from world_model.model.lagnetvip import Batch, LagNetViP, Losses
from world_model.training.data import TensorData, batch_to, make_data
from world_model.training.schedule import learning_rate, phase_terms, step_epoch, tracks

# train, train_after_autoencoder and TrainResult are importable from here too (see __getattr__ below).
__all__ = ["Trainer", "TrainingDiverged", "make_optimizer", "evaluate_losses", "flush_denormal", "make_data",
           "TensorData"]

LOSS_NAMES = Losses._fields


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; a checkpoint this run already wrote is kept."""


class LossModule(nn.Module):
    """What DistributedDataParallel wraps: a forward pass that returns the losses."""

    def __init__(self, model: LagNetViP, config: Config) -> None:
        super().__init__()
        self.model = model
        self.train_config = config.train

    def forward(self, batch: Batch, terms: tuple[str, ...], freeze_encoder: bool = False,
                tracking: bool = False) -> Losses:
        t = self.train_config
        return self.model.losses(batch, terms=terms, gamma=t.gamma, reward_weight=t.reward_weight,
                                 freeze_encoder=freeze_encoder, rollout_starts=t.rollout_starts,
                                 track=t.track if tracking else 0.0, lat_huber=t.lat_huber,
                                 lat_max_speed=t.lat_max_speed)


_LossModule = LossModule  # the name this module's callers knew


def make_optimizer(model: LagNetViP) -> torch.optim.Optimizer:
    """The optimizer of every fit of ``model``: Adam at its config's ``lr`` and ``weight_decay``
    (the schedule sets each phase's rate)."""
    tc = model.run_config.train
    return torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)


def fit_reward_scale(model: LagNetViP, data: TensorData) -> None:
    """Set the reward head's normalisation from a fresh model's first training data (per task)."""
    if model.reward_mean.ndim == 0:
        model.reward_mean.fill_(float(data.rewards.mean()))
        model.reward_std.fill_(float(data.rewards.std().clamp_min(1e-6)))
        return
    per_task = data.rewards.reshape(-1, len(model.tasks))
    for i in range(len(model.tasks)):  # a task the data did not observe (NaN rewards) keeps (0, 1)
        seen = per_task[:, i][torch.isfinite(per_task[:, i])]
        if len(seen) > 1:
            model.reward_mean[i] = seen.mean()
            model.reward_std[i] = seen.std().clamp_min(1e-6)


class Trainer:
    """The one trainer: optimizer steps of a model on its config's losses, for every caller.

    It owns the phases (their loss terms, the dynamics phase's frozen encoder and its cached
    encodings), the optimizer (:func:`make_optimizer`), the learning rate of every step (the
    schedule of :mod:`world_model.training.schedule`), the handling of non-finite steps, the mean
    losses it reports, and its checkpoints (:meth:`save`, with the optimizer, so that a fit resumes
    exactly). Its random draws come only from the seeds its callers pass.

    Args:
        model: the model; its ``run_config`` is the schedule.
        optimizer: default a fresh :func:`make_optimizer`; pass a restored one to resume.
        module: what computes the losses (default the model's; DistributedDataParallel wraps it under torchrun).
        skip_nonfinite: the fraction of a phase's steps whose loss may be non-finite: such a step changes
            nothing (as a mixed-precision loss scaler skips an overflowing step), and the phase fails only
            beyond it. 0: the first non-finite loss fails the fit.
        kept: what a failed fit leaves behind, for its error message.
    """

    def __init__(self, model: LagNetViP, optimizer: torch.optim.Optimizer | None = None, *,
                 module: nn.Module | None = None, skip_nonfinite: float = 0.0,
                 kept: typing.Callable[[], str] = lambda: "nothing was saved") -> None:
        if not (isinstance(skip_nonfinite, (int, float)) and 0.0 <= skip_nonfinite < 1.0):
            raise ValueError(f"skip_nonfinite must be a fraction in [0, 1), got {skip_nonfinite!r}")
        self.model, self.config = model, model.run_config
        self.optimizer = optimizer if optimizer is not None else make_optimizer(model)
        self.module = module if module is not None else LossModule(model, self.config)
        self.skip_nonfinite, self.kept = float(skip_nonfinite), kept
        self.phase, self.terms = "joint", self.config.train.terms
        self.tracking = False
        self.skipped = self._limit = self._steps = 0
        #: What the optimizer steps (and the gradient clip bounds): all of the model, or a part of it.
        self.parameters = [p for group in self.optimizer.param_groups for p in group["params"]]

    def begin_phase(self, name: str, data: TensorData, *, steps: int, lr: float,
                    tracking: bool = False) -> tuple[str, ...]:
        """Start ``steps`` steps of phase ``name`` on ``data`` at learning rate ``lr`` (``tracking``:
        the auto-encoder's tracking term on, :func:`~world_model.training.schedule.tracks`); its loss terms."""
        self.phase, self.terms = name, phase_terms(self.config.train, name, angles=self.model.angles)
        self.tracking = tracking
        self.set_learning_rate(lr)
        # An angle model's dynamics phase reads the frozen encoder's angles, computed once.
        if name == "dynamics" and self.model.angles and data.encoded is None:
            data.cache_encodings(self.model, trust=self.config.train.lat_max_recon)
        elif name != "dynamics":
            data.encoded = None
        self.begin(steps)
        return self.terms

    def begin(self, steps: int) -> None:
        """Start counting the non-finite steps of a phase of ``steps`` steps (:meth:`begin_phase` does)."""
        self.skipped, self._steps = 0, steps
        self._limit = int(self.skip_nonfinite * steps)

    def set_learning_rate(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def step(self, batch: Batch, *, where: str) -> list[float] | None:
        """The losses of ``batch`` in the current phase, then :meth:`update` on them."""
        batch = batch_to(batch, next(self.model.parameters()).device)
        return self.update(self.module(batch, self.terms, self.phase == "dynamics", self.tracking), where=where)

    def update(self, losses: typing.Sequence[torch.Tensor], *, where: str,
               names: tuple[str, ...] = LOSS_NAMES) -> list[float] | None:
        """One optimizer step on ``losses[0]``, the total (the rest, its terms named ``names``, are
        reported): backward, the gradient clipped to the config's ``grad_clip``, step. The loss values;
        or, for a non-finite total, ``None`` and no change (``skip_nonfinite`` of the phase's steps at
        most: one more raises :class:`TrainingDiverged`, ``where`` and the terms in its message)."""
        values = [float(v.detach()) for v in losses]
        if not math.isfinite(values[0]):
            self.skipped += 1
            if self.skipped > self._limit:
                detail = ", ".join(f"{k}={v:.3g}" for k, v in zip(names, values, strict=True))
                count = f"; it was not finite in {self.skipped} of {self._steps} steps" if self._limit else ""
                raise TrainingDiverged(f"loss is {values[0]} at {where} ({detail}){count}; {self.kept()}. "
                                       "Lower train.lr or grad_clip.")
            return None
        self.optimizer.zero_grad(set_to_none=True)
        losses[0].backward()
        if self.config.train.grad_clip:
            nn.utils.clip_grad_norm_(self.parameters, self.config.train.grad_clip)
        self.optimizer.step()
        return values

    def check_weights(self, where: str) -> None:
        """A finite loss with a non-finite gradient would otherwise be saved over the last good checkpoint."""
        if not all(bool(torch.isfinite(p).all()) for p in self.model.parameters()):
            raise TrainingDiverged(f"the weights became NaN/inf in {where} (a non-finite gradient); {self.kept()}. "
                                   "Lower train.lr or grad_clip.")

    def fit_steps(self, data: TensorData, name: str, *, steps: int, batch_size: int, seed: int,
                  lr_scale: float = 1.0) -> dict[str, float]:
        """``steps`` steps of phase ``name``, each at its place in the phase's schedule (its rate times
        ``lr_scale``), on batches of ``batch_size`` drawn with replacement from a generator seeded
        ``seed`` (single observations in the ``ae`` phase); the mean losses of the steps taken, and ``skipped``."""
        tc = self.config.train
        gen = torch.Generator().manual_seed(seed)
        self.begin_phase(name, data, steps=steps,
                         lr=lr_scale * learning_rate(tc, step_epoch(tc, name, 0, steps), name))
        sums = dict.fromkeys(LOSS_NAMES, 0.0)
        self.model.train()
        for i in range(steps):
            at = step_epoch(tc, name, i, steps)
            self.set_learning_rate(lr_scale * learning_rate(tc, at, name))
            self.tracking = tracks(tc, at, angles=self.model.angles)
            if self.tracking:  # whole sequences, about as many frames as single observations
                batch = data.batch(torch.randint(len(data), (max(1, batch_size // data.horizon),), generator=gen))
            elif name == "ae":
                batch = data.observations(torch.randint(len(data) * data.horizon, (batch_size,), generator=gen))
            else:
                batch = data.batch(torch.randint(len(data), (batch_size,), generator=gen))
            values = self.step(batch, where=f"step {i + 1} of {steps} of the {name} phase")
            if values is not None:
                for k, v in zip(LOSS_NAMES, values, strict=True):
                    sums[k] += v
        data.encoded = None
        self.model.eval()
        self.check_weights(f"the {name} phase")
        return {**{k: v / max(1, steps - self.skipped) for k, v in sums.items()}, "skipped": self.skipped}

    def fit_plan(self, data: TensorData, plan: list[tuple[str, int]], *, batch_size: int,
                 seed: int) -> dict[str, float]:
        """The phases of ``plan`` (``(phase, steps)``, as :func:`~world_model.training.schedule.phase_plan`
        gives), phase ``i`` seeded ``seed + i``; the last phase's mean losses and the steps skipped in all."""
        losses: dict[str, float] = {}
        skipped = 0
        with flush_denormal():
            for i, (name, steps) in enumerate(plan):
                if steps:
                    losses = self.fit_steps(data, name, steps=steps, batch_size=batch_size, seed=seed + i)
                    skipped += int(losses["skipped"])
        return {**losses, "skipped": skipped}

    def save(self, path: str | os.PathLike, training: dict[str, Any]) -> Path:
        """The model and its optimizer, atomically, with ``training`` as its metadata."""
        return checkpoint.save(path, self.model, self.config, optimizer=self.optimizer, training=training)


@torch.no_grad()
def evaluate_losses(model: LagNetViP, data: TensorData, config: Config, *, max_items: int = 1000) -> dict[str, float]:
    """Mean losses over (up to ``max_items`` of) ``data``, all terms computed (``L_lat`` as trained:
    with the config's ``lat_huber`` and ``lat_max_speed``)."""
    model.eval()
    sums = dict.fromkeys(LOSS_NAMES, 0.0)
    n = min(len(data), max_items)
    bs = 250
    for lo in range(0, n, bs):
        idx = torch.arange(lo, min(n, lo + bs))
        batch = batch_to(data.batch(idx), next(model.parameters()).device)
        losses = model.losses(batch, terms=("ae", "dyn", "lat"), gamma=config.train.gamma,
                              reward_weight=config.train.reward_weight, lat_huber=config.train.lat_huber,
                              lat_max_speed=config.train.lat_max_speed)
        for k, v in zip(LOSS_NAMES, losses, strict=True):
            sums[k] += float(v.detach()) * len(idx)
    model.train()
    return {k: v / n for k, v in sums.items()}


@contextlib.contextmanager
def flush_denormal():
    """Flush subnormal floats to zero inside the block, restoring the previous mode after.

    Late in training many gradients are subnormal, which x86 CPUs handle far slower;
    flushing them speeds training up late in a run. The mode is
    global to the process, hence restored (libraries such as hypothesis check it).
    """
    tiny = torch.tensor([1e-30], dtype=torch.float32)
    was_on = bool((tiny * 1e-10).item() == 0.0)  # 1e-40 is subnormal: zero only when flushed
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(was_on)


#: What :mod:`world_model.training.run` defines and this module's callers have always imported from here.
_RUN_NAMES = ("train", "train_after_autoencoder", "TrainResult")


def __getattr__(name: str) -> Any:
    # Read lazily: the run module builds on this one's Trainer, so it cannot be imported at the top.
    if name in _RUN_NAMES:
        from world_model.training import run

        return getattr(run, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
