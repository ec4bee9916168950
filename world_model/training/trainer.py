"""The one trainer of LagNetViP (and its ablations and baseline): seeded, resumable, DDP-ready.

:class:`Trainer` owns a model's optimisation for every caller: the optimizer, the phases of its
config with their loss terms and learning rates (:mod:`world_model.training.schedule`), the
handling of non-finite steps, the losses it reports and its checkpoints. :func:`train` runs it over
epochs of a dataset (``lagnet train --preset pendulum --out runs/pendulum``, the ablations and the
benchmark scripts); :meth:`Trainer.fit_plan` over a budget of steps (the model-based loop's fits).
Under ``torchrun --nproc_per_node=N`` ``train`` trains with DistributedDataParallel (gloo on CPU,
NCCL on GPU), each process taking a shard of every batch.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import time
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from tqdm.auto import tqdm

from lagnet_envs import datasets
from world_model.dream import divergence
from world_model.model import checkpoint
from world_model.model.config import Config, TrainConfig
from world_model.model.lagnetvip import Batch, LagNetViP, Losses
from world_model.training.data import TensorData, batch_to, make_data
from world_model.training.schedule import learning_rate, phase, phase_terms, step_epoch, tracks

__all__ = ["train", "train_after_autoencoder", "TrainingDiverged", "TrainResult", "make_data", "TensorData",
           "evaluate_losses", "Trainer", "make_optimizer"]

LOSS_NAMES = Losses._fields


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; a checkpoint this run already wrote is kept."""


@dataclass
class TrainResult:
    model: LagNetViP
    checkpoint: Path
    history: list[dict[str, float]]


class _LossModule(nn.Module):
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
    model.reward_mean.copy_(per_task.mean(0))
    model.reward_std.copy_(per_task.std(0).clamp_min(1e-6))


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
        self.module = module if module is not None else _LossModule(model, self.config)
        self.skip_nonfinite, self.kept = float(skip_nonfinite), kept
        self.phase, self.terms = "joint", self.config.train.terms
        self.tracking = False
        self.skipped = self._limit = self._steps = 0

    def begin_phase(self, name: str, data: TensorData, *, steps: int, lr: float,
                    tracking: bool = False) -> tuple[str, ...]:
        """Start ``steps`` steps of phase ``name`` on ``data`` at learning rate ``lr`` (``tracking``:
        the auto-encoder's tracking term on, :func:`~world_model.training.schedule.tracks`); its loss terms."""
        self.phase, self.terms = name, phase_terms(self.config.train, name, angles=self.model.angles)
        self.tracking = tracking
        self.set_learning_rate(lr)
        # An angle model's dynamics phase reads the frozen encoder's angles, computed once.
        if name == "dynamics" and self.model.angles and data.encoded is None:
            data.cache_encodings(self.model)
        elif name != "dynamics":
            data.encoded = None
        self.skipped, self._steps = 0, steps
        self._limit = int(self.skip_nonfinite * steps)
        return self.terms

    def set_learning_rate(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def step(self, batch: Batch, *, where: str) -> list[float] | None:
        """Losses, backward, clip, optimizer step; the loss values, or ``None`` for a skipped
        non-finite step (``where`` names it in the error if it is one too many)."""
        batch = batch_to(batch, next(self.model.parameters()).device)
        losses = self.module(batch, self.terms, self.phase == "dynamics", self.tracking)
        values = [float(v.detach()) for v in losses]
        if not math.isfinite(values[0]):
            self.skipped += 1
            if self.skipped > self._limit:
                detail = ", ".join(f"{k}={v:.3g}" for k, v in zip(LOSS_NAMES, values, strict=True))
                count = f"; it was not finite in {self.skipped} of {self._steps} steps" if self._limit else ""
                raise TrainingDiverged(f"loss is {values[0]} at {where} ({detail}){count}; {self.kept()}. "
                                       "Lower train.lr or grad_clip.")
            return None
        self.optimizer.zero_grad(set_to_none=True)
        losses.total.backward()
        if self.config.train.grad_clip:
            nn.utils.clip_grad_norm_(self.model.parameters(), self.config.train.grad_clip)
        self.optimizer.step()
        return values

    def check_weights(self, where: str) -> None:
        """A finite loss with a non-finite gradient would otherwise be saved over the last good checkpoint."""
        if not all(bool(torch.isfinite(p).all()) for p in self.model.parameters()):
            raise TrainingDiverged(f"the weights became NaN/inf in {where} (a non-finite gradient); {self.kept()}. "
                                   "Lower train.lr or grad_clip.")

    def fit_steps(self, data: TensorData, name: str, *, steps: int, batch_size: int, seed: int) -> dict[str, float]:
        """``steps`` steps of phase ``name``, each at its place in the phase's schedule, on batches of
        ``batch_size`` drawn with replacement from a generator seeded ``seed`` (single observations in
        the ``ae`` phase); the mean losses of the steps taken, and ``skipped``."""
        tc = self.config.train
        gen = torch.Generator().manual_seed(seed)
        self.begin_phase(name, data, steps=steps, lr=learning_rate(tc, step_epoch(tc, name, 0, steps), name))
        sums = dict.fromkeys(LOSS_NAMES, 0.0)
        self.model.train()
        for i in range(steps):
            at = step_epoch(tc, name, i, steps)
            self.set_learning_rate(learning_rate(tc, at, name))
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


def _dist_info() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _maybe_init_distributed() -> bool:
    """Start the process group when launched by torchrun; returns whether we did."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        return True
    return False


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


def _write_csv(path: Path, history: list[dict[str, Any]]) -> None:
    if not history:
        return
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(history[0]))
        writer.writeheader()
        writer.writerows(history)
    os.replace(tmp, path)


def _tensorboard(out_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # TensorBoard is optional: pip install lagnet[tensorboard]
        return None
    return SummaryWriter(str(out_dir / "tb"))


def train(
    config: Config,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    device: str | torch.device | None = None,
    data: tuple[datasets.Dataset, datasets.Dataset] | None = None,
    progress: bool = True,
    stop_after_epochs: int | None = None,
) -> TrainResult:
    """Train ``config`` into ``out_dir/checkpoint.safetensors``, one checkpoint per epoch.

    Args:
        config: what to train (see :mod:`world_model.model.config`).
        out_dir: run directory: ``checkpoint.safetensors``, ``metrics.csv`` (and ``tb/``).
        resume: continue from the checkpoint in ``out_dir``; the result is the same as an
            uninterrupted run (per-epoch shuffles are derived from the seed, and the
            optimizer state is restored).
        data: train and test splits (default: generated from ``config.data``).
        device: where the model trains (:func:`world_model.device.resolve_device`; None: the CPU);
            batches move there, checkpoints hold CPU tensors.
        stop_after_epochs: return after this many epochs of this call (for tests).

    Raises:
        TrainingDiverged: the loss became NaN/inf (a checkpoint this run already wrote is kept).
    """
    with flush_denormal():
        return _train(config, out_dir, resume=resume, device=device, data=data, progress=progress,
                      stop_after_epochs=stop_after_epochs)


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


@dataclass
class _Run:
    """The state of one training run, shared by its steps."""

    config: Config
    out: Path
    model: LagNetViP
    trainer: Trainer
    train_data: TensorData
    test_data: TensorData
    history: list[dict[str, Any]]
    start_epoch: int
    rank: int
    world: int
    saved: bool  # a checkpoint of this run is on disk (resumed, or an epoch finished)

    @property
    def optimizer(self) -> torch.optim.Optimizer:
        return self.trainer.optimizer

    @property
    def ckpt_path(self) -> Path:
        return self.out / "checkpoint.safetensors"

    def kept(self) -> str:
        """What a divergence leaves behind, for the error message."""
        if self.saved:
            return f"the last good checkpoint is kept at {self.ckpt_path}"
        if self.ckpt_path.exists():
            return f"this run wrote no checkpoint; {self.ckpt_path} still holds an earlier run"
        return f"no checkpoint was written ({self.ckpt_path} does not exist)"


def train_after_autoencoder(
    model: LagNetViP, source: LagNetViP, out_dir: str | os.PathLike, *, progress: bool = True
) -> TrainResult:
    """Train ``model`` (its ``run_config``) from the end of ``source``'s auto-encoder phase.

    Writes a checkpoint at epoch ``warmup_epochs`` holding ``model``'s weights, a fresh Adam
    and ``source``'s auto-encoder epochs as history, then resumes it: the phases after the
    auto-encoder run exactly as in a full run of ``model.run_config``. Used to give a variant
    (the latent MLP, a longer dynamics phase) the same auto-encoder as a trained model.
    """
    config = model.run_config
    tc = config.train
    if tc.warmup_epochs < 1:
        raise ValueError("the run has no auto-encoder phase (train.warmup_epochs >= 1)")
    optimizer = make_optimizer(model)
    history = [row for row in source.training_meta["history"] if row["phase"] == "ae"]
    out = Path(out_dir)
    checkpoint.save(out / "checkpoint.safetensors", model, config, optimizer=optimizer,
                    training={"epoch": tc.warmup_epochs, "history": history, "world_size": 1})
    return train(config, out, resume=True, progress=progress)


def _set_threads(tc: TrainConfig, world: int) -> None:
    threads = tc.threads or (max(1, (os.cpu_count() or 1) // world) if world > 1 else 0)
    if threads:
        torch.set_num_threads(threads)


def _build(config: Config, ckpt_path: Path, *, resume: bool,
           device: str | torch.device | None = None) -> tuple[LagNetViP, torch.optim.Optimizer, list, int]:
    """A fresh model and optimizer, or both restored from ``ckpt_path``; and the history so far."""
    tc = config.train
    torch.manual_seed(tc.seed)
    model = LagNetViP(config.model, run_config=config)
    if device is not None:  # built on the CPU first: the same initial weights on every device
        from world_model.device import resolve_device

        model = model.to(resolve_device(device))
    optimizer = make_optimizer(model)
    if not resume:
        return model, optimizer, [], 0
    saved, meta = checkpoint.read_metadata(ckpt_path)
    if saved.replace(train={"epochs": tc.epochs}) != config:
        raise ValueError(
            f"cannot resume {ckpt_path}: it was trained with a different config ({saved.name}); "
            "only train.epochs may change on resume"
        )
    checkpoint.load(ckpt_path, optimizer=optimizer, model=model)
    return model, optimizer, meta["history"], meta["epoch"]


def _setup(
    config: Config, out: Path, *, resume: bool, device: str | torch.device | None = None,
    data: tuple[datasets.Dataset, datasets.Dataset] | None,
    rank: int, world: int,
) -> _Run:
    tc = config.train
    _set_threads(tc, world)
    model, optimizer, history, start_epoch = _build(config, out / "checkpoint.safetensors", resume=resume,
                                                    device=device)
    train_np, test_np = data if data is not None else make_data(config)
    train_data, test_data = TensorData(train_np, tasks=model.tasks), TensorData(test_np, tasks=model.tasks)
    if not resume:
        fit_reward_scale(model, train_data)
    module: nn.Module = _LossModule(model, config)
    if world > 1:
        # The potential's output bias never gets a gradient (only dV/dq enters the equations of
        # motion), and DDP refuses parameters without one unless told to look for them.
        module = nn.parallel.DistributedDataParallel(module, find_unused_parameters=True)
    if tc.batch_size // world < 1:
        raise ValueError(f"batch_size {tc.batch_size} is smaller than the number of processes {world}")
    if len(train_data) < tc.batch_size:
        raise ValueError(f"{len(train_data)} training trajectories is fewer than one batch of {tc.batch_size}")
    trainer = Trainer(model, optimizer, module=module)
    run = _Run(config, out, model, trainer, train_data, test_data, history, start_epoch, rank, world, saved=resume)
    trainer.kept = run.kept
    return run


def _train(
    config: Config, out_dir: str | os.PathLike, *, resume: bool,
    device: str | torch.device | None = None,
    data: tuple[datasets.Dataset, datasets.Dataset] | None, progress: bool, stop_after_epochs: int | None,
) -> TrainResult:
    started_dist = _maybe_init_distributed()
    rank, world = _dist_info()
    run = _setup(config, Path(out_dir), resume=resume, device=device, data=data, rank=rank, world=world)
    tc = config.train
    writer = _tensorboard(run.out) if rank == 0 else None
    end_epoch = tc.epochs if stop_after_epochs is None else min(tc.epochs, run.start_epoch + stop_after_epochs)
    run.model.train()
    for epoch in range(run.start_epoch, end_epoch):
        row = _train_epoch(run, epoch, progress=progress)
        run.history.append(row)
        if rank == 0:  # only rank 0 evaluates and writes
            _record(run, row, writer, progress=progress)
        run.saved = True
    if world > 1:
        _check_replicas(run.model, run.ckpt_path, config, run.optimizer, run.history, rank)
    if writer is not None:
        writer.close()
    if started_dist:
        dist.destroy_process_group()
    run.model.training_meta = {"epoch": run.history[-1]["epoch"] if run.history else 0, "history": run.history,
                               divergence.META_KEY: divergence.bound_record(run.model)}
    return TrainResult(run.model.eval(), run.ckpt_path, run.history)


def _train_epoch(run: _Run, epoch: int, *, progress: bool) -> dict[str, Any]:
    """One pass over the shuffled training data; the epoch's row of ``metrics.csv`` (train columns)."""
    tc = run.config.train
    name = phase(tc, epoch)
    gen = torch.Generator().manual_seed(tc.seed * 1_000_003 + epoch)
    # The auto-encoder warm-up draws single observations: ten times the steps per epoch. Tracking,
    # from its second epoch on (the first makes a chart to track): whole sequences, batch_size /
    # horizon of them a step (about as many frames).
    data = run.train_data
    tracking = tracks(tc, epoch, angles=run.model.angles)
    sequences = name != "ae" or tracking
    get = data.batch if sequences else data.observations
    n_items = len(data) * (1 if sequences else data.horizon)
    batch_size = max(1, tc.batch_size // data.horizon) if tracking else tc.batch_size
    perm = torch.randperm(n_items, generator=gen)
    steps = n_items // batch_size
    run.trainer.begin_phase(name, data, steps=steps, lr=learning_rate(tc, epoch, name), tracking=tracking)
    per_rank = batch_size // run.world
    sums = dict.fromkeys(LOSS_NAMES, 0.0)
    t0 = time.perf_counter()
    bar = tqdm(range(steps), desc=f"epoch {epoch + 1}/{tc.epochs}", disable=not progress or run.rank != 0,
               leave=False)
    for step in bar:
        idx = perm[step * batch_size : (step + 1) * batch_size][run.rank * per_rank : (run.rank + 1) * per_rank]
        losses = run.trainer.step(get(idx), where=f"epoch {epoch + 1}, step {step + 1}")
        assert losses is not None  # train skips no step: the first non-finite loss fails
        for k, v in zip(LOSS_NAMES, losses, strict=True):
            sums[k] += v
        if step % 10 == 0:
            bar.set_postfix(total=f"{losses[0]:.4f}", dyn=f"{losses[2]:.4f}")
    run.trainer.check_weights(f"epoch {epoch + 1}")
    seconds = time.perf_counter() - t0
    row: dict[str, Any] = {"epoch": epoch + 1, "phase": name, "seconds": round(seconds, 3),
                           "samples_per_s": round(steps * batch_size / seconds, 1)}
    row.update({f"train_{k}": v / steps for k, v in sums.items()})
    return row


def _record(run: _Run, row: dict[str, Any], writer, *, progress: bool) -> None:
    """Rank 0 after an epoch: test losses into ``row``, checkpoint, ``metrics.csv``, TensorBoard.

    In an angle model's dynamics phase (the encoder frozen) the test frames are encoded once, as
    the training frames are (refined on the decoder if the model refines)."""
    if row["phase"] == "dynamics" and run.model.angles:
        if run.test_data.encoded is None:
            run.test_data.cache_encodings(run.model)
    else:
        run.test_data.encoded = None
    row.update({f"test_{k}": v for k, v in evaluate_losses(run.model, run.test_data, run.config).items()})
    # The dream's default divergence bound, so that LagDream-v0 need not generate data to find it.
    training = {"epoch": row["epoch"], "history": run.history, "world_size": run.world,
                divergence.META_KEY: divergence.bound_record(run.model)}
    run.trainer.save(run.ckpt_path, training)
    _write_csv(run.out / "metrics.csv", run.history)
    if writer is not None:
        for k, v in row.items():
            if k != "phase":  # the one non-numeric column
                writer.add_scalar(k, v, row["epoch"])
    if progress:
        tqdm.write(
            f"epoch {row['epoch']}: train {row['train_total']:.5f} test dyn {row['test_dyn']:.5f} "
            f"ae {row['test_ae']:.5f} ({row['samples_per_s']:.0f} samples/s)"
        )


def _check_replicas(model: LagNetViP, path: Path, config: Config, optimizer, history, rank: int) -> None:
    """Record the largest parameter difference between replicas (DDP must keep it 0)."""
    flat = torch.cat([p.detach().flatten() for p in model.parameters()])
    ref = flat.clone()
    dist.broadcast(ref, src=0)
    diff = torch.tensor([float((flat - ref).abs().max())])
    dist.all_reduce(diff, op=dist.ReduceOp.MAX)
    if rank == 0:
        training = {"epoch": history[-1]["epoch"], "history": history, "world_size": dist.get_world_size(),
                    "replica_max_abs_diff": float(diff), divergence.META_KEY: divergence.bound_record(model)}
        checkpoint.save(path, model, config, optimizer=optimizer, training=training)
    if not math.isclose(float(diff), 0.0, abs_tol=0.0):
        raise RuntimeError(f"DDP replicas diverged: max parameter difference {float(diff)}")
