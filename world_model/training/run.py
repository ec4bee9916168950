"""A training run: :class:`~world_model.training.trainer.Trainer` over epochs of a dataset into a run
directory, seeded, resumable exactly, DDP-ready.

:func:`train` writes ``checkpoint.safetensors`` (with the optimizer, so that a run resumes exactly)
and ``metrics.csv`` (and TensorBoard's ``tb/`` when it is installed) once per epoch
(``lagnet train --preset pendulum --out runs/pendulum``, the ablations and the benchmark scripts).
Under ``torchrun --nproc_per_node=N`` it trains with DistributedDataParallel (gloo on CPU, NCCL on
GPU), each process taking a shard of every batch.
"""

from __future__ import annotations

import csv
import math
import os
import time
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
from world_model.model.lagnetvip import LagNetViP
from world_model.training.data import TensorData, make_data
from world_model.training.schedule import learning_rate, phase, tracks
from world_model.training.trainer import (
    LOSS_NAMES,
    LossModule,
    Trainer,
    evaluate_losses,
    fit_reward_scale,
    flush_denormal,
    make_optimizer,
)

__all__ = ["train", "train_after_autoencoder", "TrainResult"]


@dataclass
class TrainResult:
    """What :func:`train` returns: the trained model (in eval mode), its checkpoint and the rows of ``metrics.csv``."""

    model: LagNetViP
    checkpoint: Path
    history: list[dict[str, float]]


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
    module: nn.Module = LossModule(model, config)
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
            run.test_data.cache_encodings(run.model, trust=run.config.train.lat_max_recon)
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
