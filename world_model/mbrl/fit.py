"""The model stage of the loop: fitting the world model to the real episodes so far."""

from __future__ import annotations

import torch

from world_model.mbrl.config import MBRLConfig, MBRLConfigError, stage_seed
from world_model.model import checkpoint
from world_model.model.config import Config, preset
from world_model.model.lagnetvip import LagNetViP, build
from world_model.training.trainer import LOSS_NAMES, TensorData, TrainingDiverged, flush_denormal

__all__ = ["phase_plan", "fit_model", "train_model", "fresh_model", "new_optimizer", "run_model_config"]


def phase_plan(config: Config, steps: int) -> list[tuple[str, int]]:
    """How a fresh model spends ``steps`` Adam steps: the config's phases (``ae`` warm-up,
    ``dynamics`` with the encoder frozen, ``joint``) in proportion to their epochs.

    Without ``ae`` in the terms, or without warm-up epochs, all steps are joint.
    """
    tc = config.train
    ae = dyn = 0
    if "ae" in tc.terms:
        ae = round(steps * min(tc.warmup_epochs, tc.epochs) / tc.epochs)
        dyn = round(steps * max(0, min(tc.dynamics_warmup_epochs, tc.epochs - tc.warmup_epochs)) / tc.epochs)
    plan = [("ae", ae), ("dynamics", dyn), ("joint", steps - ae - dyn)]
    return [(phase, n) for phase, n in plan if n > 0]


def _phase_terms(config: Config, phase: str, *, angles: bool) -> tuple[str, ...]:
    """As training does: the warm-up reconstructs only; an angle model's dynamics phase fits ``L_lat``."""
    if phase == "ae":
        return ("ae",)
    if phase == "dynamics" and angles and "lat" in config.train.terms:
        return ("lat",)
    return config.train.terms


def fit_model(
    model: LagNetViP, optimizer: torch.optim.Optimizer, data: TensorData, *, phase: str, steps: int,
    batch_size: int, seed: int,
) -> dict[str, float]:
    """``steps`` Adam steps of ``phase`` on batches drawn with replacement; the mean losses, and
    ``skipped``: the steps whose loss was not finite, which change nothing.

    A fresh model's first dynamics steps see an encoder trained on a few hundred frames: its
    chart can still jump, and a sequence whose encoded velocity is far beyond the real ones
    makes the untrained dynamics overflow. Such a batch is skipped (as a mixed-precision loss
    scaler skips an overflowing step); the phase fails only if most of its batches do.

    Raises:
        TrainingDiverged: more than half of the phase's losses, or a weight, became NaN/inf.
    """
    config = model.run_config
    tc = config.train
    terms = _phase_terms(config, phase, angles=model.angles)
    for group in optimizer.param_groups:
        group["lr"] = tc.joint_lr if phase == "joint" and tc.joint_lr else tc.lr
    if phase == "dynamics" and model.angles:
        data.cache_encodings(model)
    gen = torch.Generator().manual_seed(seed)
    sums = dict.fromkeys(LOSS_NAMES, 0.0)
    skipped = 0
    model.train()
    for _ in range(steps):
        if phase == "ae":
            batch = data.observations(torch.randint(len(data) * data.horizon, (batch_size,), generator=gen))
        else:
            batch = data.batch(torch.randint(len(data), (batch_size,), generator=gen))
        losses = model.losses(batch, terms=terms, gamma=tc.gamma, reward_weight=tc.reward_weight,
                              freeze_encoder=phase == "dynamics", rollout_starts=tc.rollout_starts)
        if not torch.isfinite(losses.total):
            skipped += 1
            if skipped > steps // 2:
                raise TrainingDiverged(f"the world model's {phase} loss was not finite in {skipped} of its steps; "
                                       "the last committed iteration is kept. Lower the preset's lr or grad_clip")
            continue
        optimizer.zero_grad(set_to_none=True)
        losses.total.backward()
        if tc.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        optimizer.step()
        for k, v in zip(LOSS_NAMES, losses, strict=True):
            sums[k] += float(v.detach())
    data.encoded = None
    model.eval()
    if not all(bool(torch.isfinite(p).all()) for p in model.parameters()):
        raise TrainingDiverged(f"the world model's weights became NaN/inf in its {phase} phase (a non-finite "
                               "gradient); the last committed iteration is kept. Lower the preset's lr or grad_clip")
    return {**{k: v / max(1, steps - skipped) for k, v in sums.items()}, "skipped": skipped}


def fresh_model(config: MBRLConfig) -> LagNetViP:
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


def new_optimizer(model: LagNetViP) -> torch.optim.Optimizer:
    tc = model.run_config.train
    return torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)


def train_model(
    model: LagNetViP, optimizer: torch.optim.Optimizer, data: TensorData, config: MBRLConfig, iteration: int,
    *, fresh: bool,
) -> dict[str, float]:
    """The model stage: the phases from scratch (a fresh model), then ``model_steps`` of fine-tuning;
    the last phase's mean losses and the steps skipped in all (see :func:`fit_model`)."""
    seed = stage_seed(config.seed, iteration, "model")
    batch = config.batch_size or model.run_config.train.batch_size
    plan = phase_plan(model.run_config, config.initial_model_steps) if fresh else []
    if fresh:  # the reward head predicts normalised rewards, fitted on the first data (as training does)
        model.reward_mean.fill_(float(data.rewards.mean()))
        model.reward_std.fill_(float(data.rewards.std().clamp_min(1e-6)))
    plan.append(("joint", config.model_steps))
    losses: dict[str, float] = {}
    skipped = 0
    with flush_denormal():
        for i, (phase, steps) in enumerate(plan):
            if steps:
                losses = fit_model(model, optimizer, data, phase=phase, steps=steps, batch_size=batch, seed=seed + i)
                skipped += int(losses["skipped"])
    return {**losses, "skipped": skipped}  # the last phase's losses, every phase's skipped steps

