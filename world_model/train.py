"""Training of LagNetViP (and its ablations and baseline): seeded, resumable, DDP-ready.

Run ``lagnet train --preset pendulum --out runs/pendulum``; under
``torchrun --nproc_per_node=N`` the same command trains with DistributedDataParallel
(gloo on CPU, NCCL on GPU), each process taking a shard of every batch.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from tqdm.auto import tqdm

from lagnet_envs import datasets
from world_model import checkpoint, divergence
from world_model.config import Config, TrainConfig
from world_model.model import Batch, LagNetViP, Losses

__all__ = ["train", "train_after_autoencoder", "TrainingDiverged", "TrainResult", "make_data", "TensorData",
           "evaluate_losses"]

LOSS_NAMES = Losses._fields


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; a checkpoint this run already wrote is kept."""


@dataclass
class TrainResult:
    model: LagNetViP
    checkpoint: Path
    history: list[dict[str, float]]


def task_targets(data: datasets.Dataset, tasks: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The rewards and terminations of every task of ``tasks`` on ``data``'s transitions, one column
    per task, ``(N, T - 1, len(tasks))`` each: the tasks' own reward and termination functions of
    the stored states and inputs (the data's own task's columns equal its stored ones)."""
    from lagnet_envs.tasks import task_for

    params = data.meta.get("params", {})
    rewards, terminated = [], []
    for name in tasks:
        task = task_for(data.system, task=name, **params)
        torques = data.actions[..., 0].astype(np.float64)
        rewards.append(task.reward(data.states[:, :-1], torques, data.states[:, 1:]))
        terminated.append(task.terminated(data.states[:, 1:]))
    return np.stack(rewards, -1).astype(np.float32), np.stack(terminated, -1)


class TensorData:
    """A dataset as torch tensors, batches cut from the shared frames without copying them all.

    Args:
        data: a :class:`lagnet_envs.datasets.Dataset`.
        tasks: the model's tasks; several give per-task rewards and terminations
            (:func:`task_targets`), ``(N, T - 1, tasks)``.
    """

    def __init__(self, data: datasets.Dataset, *, tasks: tuple[str, ...] = ()) -> None:
        self.frames = torch.from_numpy(np.ascontiguousarray(data.frames))  # (N, T+2, H, W) uint8
        self.actions = torch.from_numpy(np.ascontiguousarray(data.actions)).float()
        rewards, terminated = task_targets(data, tasks) if len(tasks) > 1 else (data.rewards, data.terminated)
        self.rewards = torch.from_numpy(np.ascontiguousarray(rewards)).float()
        self.terminated = torch.from_numpy(np.ascontiguousarray(terminated))
        self.states = torch.from_numpy(np.ascontiguousarray(data.states))
        self.encoded: tuple[Tensor, Tensor] | None = None  # see cache_encodings

    @torch.no_grad()
    def cache_encodings(self, model: LagNetViP, *, chunk: int = 256) -> None:
        """Encode every frame once with an angle model's (frozen) encoder; batches then carry them."""
        parts = [model.encode_frames(self.frames[i : i + chunk].float() / 255.0) for i in range(0, len(self), chunk)]
        self.encoded = (torch.cat([q for q, _ in parts]), torch.cat([e for _, e in parts]))

    def __len__(self) -> int:
        return self.frames.shape[0]

    @property
    def horizon(self) -> int:
        return self.actions.shape[1] + 1

    def observations(self, flat_idx: Tensor) -> Batch:
        """Single observations ``t`` of trajectories ``n`` for ``flat_idx = n * T + t``: a batch with T = 1."""
        traj, t = flat_idx // self.horizon, flat_idx % self.horizon
        obs = self.frames[traj.unsqueeze(1), t.unsqueeze(1) + torch.arange(3)]  # (B, 3, H, W)
        b = len(flat_idx)
        return Batch(obs.unsqueeze(1), self.actions.new_zeros(b, 0, self.actions.shape[2]),
                     self.rewards.new_zeros(b, 0, *self.rewards.shape[2:]),
                     self.terminated.new_zeros(b, 0, *self.terminated.shape[2:]))

    def batch(self, idx: Tensor) -> Batch:
        obs = self.frames[idx].unfold(1, 3, 1).permute(0, 1, 4, 2, 3)  # (B, T, 3, H, W)
        encoded = None if self.encoded is None else (self.encoded[0][idx], self.encoded[1][idx])
        return Batch(obs.contiguous(), self.actions[idx], self.rewards[idx], self.terminated[idx], encoded)


def make_data(config: Config) -> tuple[datasets.Dataset, datasets.Dataset]:
    """The run's train and test splits, generated from the config's data seed."""
    d = config.data
    data = datasets.generate(
        config.model.system, d.num_trajectories, d.horizon, policy=d.policy, init=d.init, task=d.task, seed=d.seed
    )
    return data.split(d.test_fraction)


class _LossModule(nn.Module):
    """What DistributedDataParallel wraps: a forward pass that returns the losses."""

    def __init__(self, model: LagNetViP, config: Config) -> None:
        super().__init__()
        self.model = model
        self.train_config = config.train

    def forward(self, batch: Batch, terms: tuple[str, ...], freeze_encoder: bool = False) -> Losses:
        t = self.train_config
        return self.model.losses(batch, terms=terms, gamma=t.gamma, reward_weight=t.reward_weight,
                                 freeze_encoder=freeze_encoder, rollout_starts=t.rollout_starts, track=t.track,
                                 lat_huber=t.lat_huber, lat_max_speed=t.lat_max_speed)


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
    """Mean losses over (up to ``max_items`` of) ``data``, all terms computed."""
    model.eval()
    sums = dict.fromkeys(LOSS_NAMES, 0.0)
    n = min(len(data), max_items)
    bs = 250
    for lo in range(0, n, bs):
        idx = torch.arange(lo, min(n, lo + bs))
        losses = model.losses(data.batch(idx), terms=("ae", "dyn", "lat"), gamma=config.train.gamma,
                              reward_weight=config.train.reward_weight)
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
    data: tuple[datasets.Dataset, datasets.Dataset] | None = None,
    progress: bool = True,
    stop_after_epochs: int | None = None,
) -> TrainResult:
    """Train ``config`` into ``out_dir/checkpoint.safetensors``, one checkpoint per epoch.

    Args:
        config: what to train (see :mod:`world_model.config`).
        out_dir: run directory: ``checkpoint.safetensors``, ``metrics.csv`` (and ``tb/``).
        resume: continue from the checkpoint in ``out_dir``; the result is the same as an
            uninterrupted run (per-epoch shuffles are derived from the seed, and the
            optimizer state is restored).
        data: train and test splits (default: generated from ``config.data``).
        stop_after_epochs: return after this many epochs of this call (for tests).

    Raises:
        TrainingDiverged: the loss became NaN/inf (a checkpoint this run already wrote is kept).
    """
    with flush_denormal():
        return _train(config, out_dir, resume=resume, data=data, progress=progress, stop_after_epochs=stop_after_epochs)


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
    optimizer: torch.optim.Optimizer
    module: nn.Module  # what computes the losses (DistributedDataParallel-wrapped under torchrun)
    train_data: TensorData
    test_data: TensorData
    history: list[dict[str, Any]]
    start_epoch: int
    rank: int
    world: int
    saved: bool  # a checkpoint of this run is on disk (resumed, or an epoch finished)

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
    optimizer = torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    history = [row for row in source.training_meta["history"] if row["phase"] == "ae"]
    out = Path(out_dir)
    checkpoint.save(out / "checkpoint.safetensors", model, config, optimizer=optimizer,
                    training={"epoch": tc.warmup_epochs, "history": history, "world_size": 1})
    return train(config, out, resume=True, progress=progress)


def _set_threads(tc: TrainConfig, world: int) -> None:
    threads = tc.threads or (max(1, (os.cpu_count() or 1) // world) if world > 1 else 0)
    if threads:
        torch.set_num_threads(threads)


def _build(config: Config, ckpt_path: Path, *, resume: bool) -> tuple[LagNetViP, torch.optim.Optimizer, list, int]:
    """A fresh model and optimizer, or both restored from ``ckpt_path``; and the history so far."""
    tc = config.train
    torch.manual_seed(tc.seed)
    model = LagNetViP(config.model, run_config=config)
    optimizer = torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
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
    config: Config, out: Path, *, resume: bool, data: tuple[datasets.Dataset, datasets.Dataset] | None,
    rank: int, world: int,
) -> _Run:
    tc = config.train
    _set_threads(tc, world)
    model, optimizer, history, start_epoch = _build(config, out / "checkpoint.safetensors", resume=resume)
    train_np, test_np = data if data is not None else make_data(config)
    train_data, test_data = TensorData(train_np, tasks=model.tasks), TensorData(test_np, tasks=model.tasks)
    if not resume:
        per_task = train_data.rewards.reshape(-1, len(model.tasks))
        model.reward_mean.copy_(per_task.mean(0).reshape(model.reward_mean.shape))
        model.reward_std.copy_(per_task.std(0).clamp_min(1e-6).reshape(model.reward_std.shape))
    module: nn.Module = _LossModule(model, config)
    if world > 1:
        # The potential's output bias never gets a gradient (only dV/dq enters the equations of
        # motion), and DDP refuses parameters without one unless told to look for them.
        module = nn.parallel.DistributedDataParallel(module, find_unused_parameters=True)
    if tc.batch_size // world < 1:
        raise ValueError(f"batch_size {tc.batch_size} is smaller than the number of processes {world}")
    if len(train_data) < tc.batch_size:
        raise ValueError(f"{len(train_data)} training trajectories is fewer than one batch of {tc.batch_size}")
    return _Run(config, out, model, optimizer, module, train_data, test_data, history, start_epoch,
                rank, world, saved=resume)


def _train(
    config: Config, out_dir: str | os.PathLike, *, resume: bool,
    data: tuple[datasets.Dataset, datasets.Dataset] | None, progress: bool, stop_after_epochs: int | None,
) -> TrainResult:
    started_dist = _maybe_init_distributed()
    rank, world = _dist_info()
    run = _setup(config, Path(out_dir), resume=resume, data=data, rank=rank, world=world)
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


def _start_phase(run: _Run, epoch: int) -> tuple[str, tuple[str, ...]]:
    """Set the learning rate and data of ``epoch``'s phase; its name and loss terms."""
    tc = run.config.train
    phase = _phase(tc, epoch)
    for group in run.optimizer.param_groups:
        group["lr"] = _learning_rate(tc, epoch, phase)
    # An angle model's dynamics phase reads the frozen encoder's angles, computed once.
    if phase == "dynamics" and run.model.angles and run.train_data.encoded is None:
        run.train_data.cache_encodings(run.model)
    elif phase != "dynamics":
        run.train_data.encoded = None
    return phase, _phase_terms(tc, phase, angles=run.model.angles)


def _train_epoch(run: _Run, epoch: int, *, progress: bool) -> dict[str, Any]:
    """One pass over the shuffled training data; the epoch's row of ``metrics.csv`` (train columns)."""
    tc = run.config.train
    phase, terms = _start_phase(run, epoch)
    gen = torch.Generator().manual_seed(tc.seed * 1_000_003 + epoch)
    # The auto-encoder warm-up draws single observations: ten times the steps per epoch. Tracking,
    # from its second epoch on (the first makes a chart to track): whole sequences, batch_size /
    # horizon of them a step (about as many frames).
    data = run.train_data
    last = tc.warmup_epochs if tc.track_epochs is None else 1 + tc.track_epochs
    tracking = phase == "ae" and tc.track > 0 and run.model.angles and 0 < epoch < last
    get = data.observations if phase == "ae" and not tracking else data.batch
    n_items = len(data) * (data.horizon if phase == "ae" and not tracking else 1)
    batch_size = max(1, tc.batch_size // data.horizon) if tracking else tc.batch_size
    perm = torch.randperm(n_items, generator=gen)
    steps = n_items // batch_size
    per_rank = batch_size // run.world
    sums = dict.fromkeys(LOSS_NAMES, 0.0)
    t0 = time.perf_counter()
    bar = tqdm(range(steps), desc=f"epoch {epoch + 1}/{tc.epochs}", disable=not progress or run.rank != 0,
               leave=False)
    for step in bar:
        idx = perm[step * batch_size : (step + 1) * batch_size][run.rank * per_rank : (run.rank + 1) * per_rank]
        losses = _optimizer_step(run, get(idx), terms, freeze_encoder=phase == "dynamics", where=(epoch, step))
        for k, v in zip(LOSS_NAMES, losses, strict=True):
            sums[k] += v
        if step % 10 == 0:
            bar.set_postfix(total=f"{losses[0]:.4f}", dyn=f"{losses[2]:.4f}")
    if not all(bool(torch.isfinite(p).all()) for p in run.model.parameters()):
        # A finite loss with a non-finite gradient (e.g. on an epoch's last step) would
        # otherwise be saved over the last good checkpoint.
        raise TrainingDiverged(
            f"the weights became NaN/inf in epoch {epoch + 1} (a non-finite gradient); "
            f"{run.kept()}. Lower train.lr or grad_clip."
        )
    seconds = time.perf_counter() - t0
    row: dict[str, Any] = {"epoch": epoch + 1, "phase": phase, "seconds": round(seconds, 3),
                           "samples_per_s": round(steps * batch_size / seconds, 1)}
    row.update({f"train_{k}": v / steps for k, v in sums.items()})
    return row


def _optimizer_step(
    run: _Run, batch: Batch, terms: tuple[str, ...], *, freeze_encoder: bool, where: tuple[int, int]
) -> list[float]:
    """Losses, backward, clip, Adam step; the loss values (``TrainingDiverged`` if not finite)."""
    losses = run.module(batch, terms, freeze_encoder)
    values = [float(v.detach()) for v in losses]
    if not math.isfinite(values[0]):
        epoch, step = where
        raise TrainingDiverged(
            f"loss is {values[0]} at epoch {epoch + 1}, step {step + 1} "
            f"({', '.join(f'{k}={v:.3g}' for k, v in zip(LOSS_NAMES, values, strict=True))}); "
            f"{run.kept()}. Lower train.lr or grad_clip."
        )
    run.optimizer.zero_grad(set_to_none=True)
    losses.total.backward()
    if run.config.train.grad_clip:
        nn.utils.clip_grad_norm_(run.model.parameters(), run.config.train.grad_clip)
    run.optimizer.step()
    return values


def _record(run: _Run, row: dict[str, Any], writer, *, progress: bool) -> None:
    """Rank 0 after an epoch: test losses into ``row``, checkpoint, ``metrics.csv``, TensorBoard."""
    row.update({f"test_{k}": v for k, v in evaluate_losses(run.model, run.test_data, run.config).items()})
    # The dream's default divergence bound, so that LagDream-v0 need not generate data to find it.
    training = {"epoch": row["epoch"], "history": run.history, "world_size": run.world,
                divergence.META_KEY: divergence.bound_record(run.model)}
    checkpoint.save(run.ckpt_path, run.model, run.config, optimizer=run.optimizer, training=training)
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


def _phase(tc: TrainConfig, epoch: int) -> str:
    """``ae`` (auto-encoder warm-up), ``dynamics`` (encoder frozen) or ``joint``; only with ``ae`` kept."""
    if "ae" not in tc.terms:
        return "joint"
    if epoch < tc.warmup_epochs:
        return "ae"
    if epoch < tc.warmup_epochs + tc.dynamics_warmup_epochs:
        return "dynamics"
    return "joint"


def _phase_terms(tc: TrainConfig, phase: str, *, angles: bool) -> tuple[str, ...]:
    """Loss terms of a phase: the warm-up reconstructs only; an angle model's dynamics phase
    fits the rollout to the frozen encodings (``lat``) without decoding."""
    if phase == "ae":
        return ("ae",)
    if phase == "dynamics" and angles and "lat" in tc.terms:
        return ("lat",)
    return tc.terms


def _learning_rate(tc: TrainConfig, epoch: int, phase: str) -> float:
    """The phase's base rate (``joint_lr`` once joint), cosine-decayed over the phase's epochs
    to ``lr_decay`` times it."""
    base = tc.joint_lr if phase == "joint" and tc.joint_lr else tc.lr
    if tc.lr_decay == 1.0:
        return base
    starts = {"ae": 0, "dynamics": tc.warmup_epochs, "joint": tc.warmup_epochs + tc.dynamics_warmup_epochs}
    ends = {"ae": tc.warmup_epochs, "dynamics": starts["joint"], "joint": tc.epochs}
    if "ae" not in tc.terms:
        starts["joint"] = 0
    span = max(1, ends[phase] - starts[phase])
    progress = min(1.0, (epoch - starts[phase]) / span)
    return base * (tc.lr_decay + (1.0 - tc.lr_decay) * 0.5 * (1.0 + math.cos(math.pi * progress)))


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
