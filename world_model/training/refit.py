"""Refits of one part of a trained angle model, by the one trainer, with every other weight frozen bit
for bit: the decoder (:func:`refit_decoder`) or the reward and termination heads (:func:`refit_heads`).

A model whose drawing is wrong (another overlap rule, more or other frames) need not train again from
scratch: :func:`refit_decoder` trains only its decoder, on single frames against the frozen encoder's
coordinates of them, and (``dyn_weight`` > 0) on the paper's ``L_dyn``, the decoded rollouts of
training sequences with the dynamics frozen. The steps are the :class:`~world_model.training.trainer.Trainer`'s
(its non-finite handling, gradient clip and weight check) with an optimizer over the decoder alone;
the learning rate decays as the schedule's cosine (:func:`~world_model.training.schedule.cosine_decay`).
``benchmarks/wm_refit_decoder.py`` runs it on a checkpoint.

A head learns only what its data show: a termination head trained where the task never ends for
one of its reasons (the cartpole's data keep the cart on the rail, so no episode ends off it) says
that reason never ends an episode, and an agent trained in the dream learns to ignore it.
:func:`refit_heads` fits the heads again on data that show it (for example starts beyond the
task's bounds, ``lagnet_envs.datasets.generate(init=UniformStarts(...))``), on the frozen
encoder's latents; ``benchmarks/wm_refit_heads.py`` runs it on a checkpoint.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import tqdm

from world_model.model.lagnetvip import Batch, LagNetViP
from world_model.training.data import TensorData
from world_model.training.schedule import cosine_decay
from world_model.training.trainer import Trainer, flush_denormal

__all__ = ["DecoderRefit", "refit_decoder", "REFIT_LOSSES", "HeadRefit", "refit_heads", "head_features", "HEAD_LOSSES"]

#: The losses a refit reports: the total, the frames' reconstruction, the decoded rollouts' error.
REFIT_LOSSES = ("total", "recon", "dyn")


@dataclass(frozen=True)
class DecoderRefit:
    """The options of :func:`refit_decoder`.

    Args:
        steps: optimizer steps.
        batch_size: frames a step.
        lr: Adam's learning rate at the first step, cosine-decayed to 0 at the last.
        seed: the batches' generator (drawn with replacement).
        dyn_weight: the weight of ``L_dyn`` on the sequences (0: frames only).
        dyn_batch: sequences a step when ``dyn_weight`` > 0.
        skip_nonfinite: as :class:`~world_model.training.trainer.Trainer`'s.
    """

    steps: int = 8000
    batch_size: int = 256
    lr: float = 3e-4
    seed: int = 0
    dyn_weight: float = 0.0
    dyn_batch: int = 32
    skip_nonfinite: float = 0.0

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "dyn_batch", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"DecoderRefit.{name} must be an int, got {value!r}")
            if value < (0 if name == "seed" else 1):
                raise ValueError(f"DecoderRefit.{name} must be >= {0 if name == 'seed' else 1}, got {value}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"DecoderRefit.lr must be a finite number > 0, got {self.lr!r}")
        if not (math.isfinite(self.dyn_weight) and self.dyn_weight >= 0):
            raise ValueError(f"DecoderRefit.dyn_weight must be a finite number >= 0, got {self.dyn_weight!r}")


def _check_inputs(model: LagNetViP, frames: torch.Tensor, sequences: TensorData | None, options: DecoderRefit) -> None:
    if not isinstance(model, LagNetViP):
        raise TypeError(f"refit_decoder needs a LagNetViP, got {type(model).__name__}")
    if not model.angles:
        raise ValueError("refit_decoder needs an angle model (coordinates='angles'): a euclidean model's decoder "
                         "draws stacked frames of its latent, not frames of configurations")
    size = model.config.image_size
    if frames.dtype != torch.uint8 or frames.ndim != 3 or frames.shape[1:] != (size, size) or len(frames) == 0:
        raise ValueError(f"frames must be uint8 of shape (N >= 1, {size}, {size}) (single frames, as a dataset's "
                         f"frames), got {frames.dtype} {tuple(frames.shape)}")
    if options.dyn_weight > 0 and sequences is None:
        raise ValueError("dyn_weight > 0 needs sequences (a TensorData of training sequences) for L_dyn")


def refit_decoder(model: LagNetViP, frames: np.ndarray | torch.Tensor, options: DecoderRefit = DecoderRefit(), *,
                  sequences: TensorData | None = None, progress: bool = False) -> dict[str, float]:
    """Refit ``model``'s decoder in place on ``frames`` (and ``sequences``); every other weight is kept.

    Each step draws ``batch_size`` frames (and ``dyn_batch`` sequences) with replacement from a
    generator seeded ``options.seed``: the loss is the mean squared error of the decoded frames
    against them, plus ``dyn_weight`` times that of the decoded rollouts from each sequence's first
    observation against its later ones. The frames' coordinates are the frozen encoder's, computed
    once (refined on the decoder as it was before the refit, when the model refines). The model is in
    eval mode throughout; its mode and its parameters' ``requires_grad`` are restored after.
    The same model, inputs and options give the same weights.

    Args:
        model: a trained angle model.
        frames: single frames ``(N, H, W)`` uint8 (for example a dataset's newest frames).
        options: steps, batch sizes, learning rate, seed, ``L_dyn``'s weight (:class:`DecoderRefit`).
        sequences: training sequences for ``L_dyn`` (needed when ``dyn_weight`` > 0).
        progress: a progress bar.

    Returns:
        The mean losses of the steps taken (:data:`REFIT_LOSSES`), ``last`` (the last step's total),
        ``skipped`` (non-finite steps) and ``frames`` (their number).

    Raises:
        TypeError, ValueError: not an angle model, frames of another shape or type, ``L_dyn`` without
            sequences.
        TrainingDiverged: a non-finite loss (beyond ``skip_nonfinite``) or non-finite weights.
    """
    frames = torch.as_tensor(frames)
    _check_inputs(model, frames, sequences, options)
    with _training_only(model, [model.decoder]):
        return _refit(model, frames, options, sequences, progress)


@contextmanager
def _training_only(model: LagNetViP, modules: list[torch.nn.Module]):
    """``model`` in eval mode with every parameter frozen but ``modules``' (and denormals flushed); its
    mode and its parameters' ``requires_grad`` restored after."""
    was_training = model.training
    grads = [p.requires_grad for p in model.parameters()]
    model.eval().requires_grad_(False)
    for m in modules:
        m.requires_grad_(True)
    try:
        with flush_denormal():
            yield
    finally:
        for p, g in zip(model.parameters(), grads, strict=True):
            p.requires_grad_(g)
        model.train(was_training)


@torch.no_grad()
def _encode(model: LagNetViP, frames: torch.Tensor, chunk: int = 256) -> torch.Tensor:
    """The frozen encoder's coordinates of single frames ``(N, H, W)`` uint8: ``(N, 1, n)``."""
    return torch.cat([model.encode_frames(frames[i : i + chunk, None].float() / 255.0)[0]
                      for i in range(0, len(frames), chunk)])


def _refit(model: LagNetViP, frames: torch.Tensor, o: DecoderRefit, sequences: TensorData | None,
           progress: bool) -> dict[str, float]:
    q = _encode(model, frames)  # (N, 1, n)
    trainer = Trainer(model, torch.optim.Adam(model.decoder.parameters(), lr=o.lr), skip_nonfinite=o.skip_nonfinite,
                      kept=lambda: "the decoder holds the last finite step's weights; nothing was saved")
    trainer.begin(o.steps)
    gen = torch.Generator().manual_seed(o.seed)
    sums, last = dict.fromkeys(REFIT_LOSSES, 0.0), math.nan
    for i in tqdm(range(o.steps), desc="decoder", unit="step", disable=not progress):
        trainer.set_learning_rate(cosine_decay(o.lr, i / o.steps))
        idx = torch.randint(len(frames), (o.batch_size,), generator=gen)
        recon = ((model.decode_configurations(q[idx])[:, 0] - frames[idx].float() / 255.0) ** 2).mean()
        dyn = recon.new_zeros(())
        if o.dyn_weight > 0:  # the decoder also draws the rollout, as L_dyn trained it; the dynamics frozen
            batch = sequences.batch(torch.randint(len(sequences), (o.dyn_batch,), generator=gen))
            true = batch.obs.float() / 255.0  # (B, T, 3, H, W)
            dyn = ((model.predict(true[:, 0], batch.actions)[:, 1:] - true[:, 1:]) ** 2).mean()
        values = trainer.update((recon + o.dyn_weight * dyn, recon, dyn), where=f"step {i + 1} of {o.steps} of the "
                                "decoder refit", names=REFIT_LOSSES)
        if values is not None:
            for k, v in zip(REFIT_LOSSES, values, strict=True):
                sums[k] += v
            last = values[0]
    trainer.check_weights("the decoder refit")
    taken = max(1, o.steps - trainer.skipped)
    return {**{k: v / taken for k, v in sums.items()}, "last": last, "skipped": trainer.skipped,
            "frames": len(frames)}


#: The losses a head refit reports: the total, the reward head's MSE, the termination head's cross-entropy.
HEAD_LOSSES = ("total", "reward", "termination")
HEADS = ("reward", "termination")


@dataclass(frozen=True)
class HeadRefit:
    """The options of :func:`refit_heads`.

    Args:
        heads: which heads train, of ``("reward", "termination")``; the others keep their weights.
        steps: optimizer steps.
        batch_size: sequences a step.
        lr: Adam's learning rate at the first step, cosine-decayed to 0 at the last.
        seed: the batches' generator (drawn with replacement).
        rollout: the heads read the latent rollout from each sequence's first encoded observation
            (with its actions), as the dream and the planners use them, instead of each observation's
            encoding; so they learn where the dynamics carry the latent beyond the chart's data (a
            cart rolled past the rail's end, which the encoder, trained on carts within 2 m, folds).
    """

    heads: tuple[str, ...] = ("termination",)
    steps: int = 3000
    batch_size: int = 128
    lr: float = 1e-3
    seed: int = 0
    rollout: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.heads, tuple) or not self.heads or not set(self.heads) <= set(HEADS):
            raise ValueError(f"HeadRefit.heads must be a non-empty tuple of {HEADS}, got {self.heads!r}")
        for name in ("steps", "batch_size", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"HeadRefit.{name} must be an int, got {value!r}")
            if value < (0 if name == "seed" else 1):
                raise ValueError(f"HeadRefit.{name} must be >= {0 if name == 'seed' else 1}, got {value}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"HeadRefit.lr must be a finite number > 0, got {self.lr!r}")


def _head_modules(model: LagNetViP, heads: tuple[str, ...]) -> list[torch.nn.Module]:
    if not isinstance(model, LagNetViP):
        raise TypeError(f"refit_heads needs a LagNetViP, got {type(model).__name__}")
    if not model.angles:
        raise ValueError("refit_heads needs an angle model (coordinates='angles'): its heads read the frozen "
                         "encoder's latents of each frame")
    if "termination" in heads and model.done_head is None:
        raise ValueError("the model has no termination head (ModelConfig.termination_head=False) to refit")
    return [model.reward_head if h == "reward" else model.done_head for h in heads]


def refit_heads(model: LagNetViP, data: TensorData, options: HeadRefit = HeadRefit(), *,
                progress: bool = False) -> dict[str, float]:
    """Refit ``model``'s reward and/or termination heads (``options.heads``) in place on ``data``.

    The heads' losses are the training's own (the reward head's MSE on the model's normalised
    rewards, the termination head's cross-entropy, per task), on the latents the frozen encoder gives
    each observation (computed once). Each step draws ``batch_size`` sequences with replacement from
    a generator seeded ``options.seed``; the learning rate decays as the schedule's cosine. The
    model is in eval mode throughout; its mode and its parameters' ``requires_grad`` are restored
    after. The same model, data and options give the same weights.

    Args:
        model: a trained angle model.
        data: sequences with the rewards and terminations of the model's tasks
            (``TensorData(dataset, tasks=model.tasks)``), at least two observations each.
        options: the heads, steps, batch size, learning rate, seed (:class:`HeadRefit`).
        progress: a progress bar.

    Returns:
        The mean losses of the steps taken (:data:`HEAD_LOSSES`), ``skipped`` (non-finite steps) and
        ``sequences`` (their number).

    Raises:
        TypeError, ValueError: not an angle model, no termination head to refit, sequences of one
            observation.
        TrainingDiverged: a non-finite loss or non-finite weights.
    """
    modules = _head_modules(model, options.heads)
    if data.horizon < 2:
        raise ValueError(f"refit_heads needs sequences of at least 2 observations, got {data.horizon}")
    with _training_only(model, modules):
        if data.encoded is None:
            data.cache_encodings(model)
        return _refit_heads(model, data, modules, options, progress)


@torch.no_grad()
def head_features(model: LagNetViP, batch, *, rollout: bool = False) -> torch.Tensor:
    """What the heads read on ``batch``'s observations, ``(B, T, F)``: the latent observation of each
    one's encoding (as the training), or (``rollout``) of the latent rollout from the first one's."""
    if not rollout:
        return model.codec.loss_terms(batch, step=model._rollout_step, dt=model.config.dt, terms=(),
                                      freeze_encoder=True, rollout_starts=1)[-1]
    q, extra = batch.encoded
    actions = batch.actions
    z = model.codec.window_latents(q[:, :3], extra[:, :3], actions.new_zeros(len(q), 2, actions.shape[2]),
                                   step=model._rollout_step)[:, 0]
    zs = [z]
    for k in range(actions.shape[1]):
        zs.append(model.step(zs[-1], actions[:, k]))
    return model.latent_observation(torch.stack(zs, dim=1))


def _refit_heads(model: LagNetViP, data: TensorData, modules: list[torch.nn.Module], o: HeadRefit,
                 progress: bool) -> dict[str, float]:
    # The model is frozen: what the heads read is computed once, then only the heads run a step.
    features = torch.cat([head_features(model, data.batch(torch.arange(lo, min(len(data), lo + 256))),
                                        rollout=o.rollout) for lo in range(0, len(data), 256)])
    params = [p for m in modules for p in m.parameters()]
    trainer = Trainer(model, torch.optim.Adam(params, lr=o.lr),
                      kept=lambda: "the heads hold the last finite step's weights; nothing was saved")
    trainer.begin(o.steps)
    gen = torch.Generator().manual_seed(o.seed)
    weights = {"reward": float("reward" in o.heads), "termination": float("termination" in o.heads)}
    sums = dict.fromkeys(HEAD_LOSSES, 0.0)
    for i in tqdm(range(o.steps), desc="heads", unit="step", disable=not progress):
        trainer.set_learning_rate(cosine_decay(o.lr, i / o.steps))
        idx = torch.randint(len(data), (o.batch_size,), generator=gen)
        f = features[idx]
        # The heads' losses read the batch's actions and targets; its frames only for their number (T).
        batch = Batch(f.new_empty(len(idx), f.shape[1], 0), data.actions[idx], data.rewards[idx],
                      data.terminated[idx])
        reward, done = model._head_losses(batch, f)
        total = weights["reward"] * reward + weights["termination"] * done
        values = trainer.update((total, reward, done), where=f"step {i + 1} of {o.steps} of the head refit",
                                names=HEAD_LOSSES)
        if values is not None:
            for k, v in zip(HEAD_LOSSES, values, strict=True):
                sums[k] += v
    trainer.check_weights("the head refit")
    taken = max(1, o.steps - trainer.skipped)
    return {**{k: v / taken for k, v in sums.items()}, "skipped": trainer.skipped, "sequences": len(data)}
