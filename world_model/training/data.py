"""Training data as torch tensors: batches of sequences and single observations cut from the shared
frames of a :class:`lagnet_envs.datasets.Dataset`, and a config's generated train and test splits."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from lagnet_envs import datasets
from world_model.model.config import Config
from world_model.model.lagnetvip import Batch, LagNetViP

__all__ = ["TensorData", "make_data", "task_targets", "observed_targets", "batch_to"]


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


def observed_targets(data: datasets.Dataset, tasks: tuple[str, ...], observed: str) -> tuple[np.ndarray, np.ndarray]:
    """The targets of a model of several ``tasks`` on data whose rewards and terminations are those of the
    task ``observed`` alone (real episodes of one task): that task's column as stored, NaN in the others
    (the losses skip NaN targets); float32 ``(N, T - 1, len(tasks))`` each. No true state is read.

    Raises:
        ValueError: ``observed`` is not one of ``tasks``.
    """
    if observed not in tasks:
        raise ValueError(f"the observed task {observed!r} is not one of the model's tasks {list(tasks)}")
    shape = (*data.rewards.shape, len(tasks))
    rewards, terminated = np.full(shape, np.nan, np.float32), np.full(shape, np.nan, np.float32)
    i = tasks.index(observed)
    rewards[..., i], terminated[..., i] = data.rewards, data.terminated
    return rewards, terminated


def batch_to(batch: Batch, device: torch.device) -> Batch:
    """``batch`` with its tensors on ``device`` (the same batch if they are there already)."""
    if batch.obs.device == device:
        return batch
    encoded = None if batch.encoded is None else tuple(t.to(device) for t in batch.encoded)
    trusted = None if batch.trusted is None else batch.trusted.to(device)
    return Batch(*(t.to(device) for t in batch[:4]), encoded, trusted)


class TensorData:
    """A dataset as torch tensors, batches cut from the shared frames without copying them all.

    Args:
        data: a :class:`lagnet_envs.datasets.Dataset`.
        tasks: the model's tasks; several give per-task rewards and terminations
            (:func:`task_targets`), ``(N, T - 1, tasks)``.
        observed: with several ``tasks``: the one task whose rewards and terminations ``data`` holds
            (:func:`observed_targets`: the others are unknown, NaN) instead of every task's from the states.
    """

    def __init__(self, data: datasets.Dataset, *, tasks: tuple[str, ...] = (), observed: str | None = None) -> None:
        self.frames = torch.from_numpy(np.ascontiguousarray(data.frames))  # (N, T+2, H, W) uint8
        self.actions = torch.from_numpy(np.ascontiguousarray(data.actions)).float()
        if len(tasks) > 1 and observed is not None:
            rewards, terminated = observed_targets(data, tasks, observed)
        elif len(tasks) > 1:
            rewards, terminated = task_targets(data, tasks)
        else:
            rewards, terminated = data.rewards, data.terminated
        self.rewards = torch.from_numpy(np.ascontiguousarray(rewards)).float()
        self.terminated = torch.from_numpy(np.ascontiguousarray(terminated))
        self.states = torch.from_numpy(np.ascontiguousarray(data.states))
        self.encoded: tuple[Tensor, Tensor] | None = None  # see cache_encodings
        self._trusted: Tensor | None = None

    @torch.no_grad()
    def cache_encodings(self, model: LagNetViP, *, chunk: int = 256, trust: float = 0.0) -> None:
        """Encode every frame once with an angle model's (frozen) encoder; batches then carry them.

        ``trust > 0``: batches also carry which frames are trusted (``Batch.trusted``): those the
        decoder draws from their cached configuration with a squared error at most ``trust`` times
        the median frame's of this data (``TrainConfig.lat_max_recon``)."""
        device = next(model.parameters()).device
        parts, errors = [], []
        for i in range(0, len(self), chunk):
            frames = self.frames[i : i + chunk].to(device).float() / 255.0
            q, extra = model.encode_frames(frames)
            parts.append((q, extra))
            if trust > 0:
                errors.append((model.codec.decode_configurations(q) - frames).square().flatten(2).mean(-1).cpu())
        self.encoded = (torch.cat([q for q, _ in parts]), torch.cat([e for _, e in parts]))
        self._trusted = None
        if trust > 0:
            err = torch.cat(errors)  # (N, T + 2)
            self._trusted = err <= trust * err.median()

    @property
    def trusted(self) -> Tensor | None:
        """``(N, T + 2)`` bool: the frames :meth:`cache_encodings` trusted (None: no trust was asked, or
        no encodings are cached)."""
        return None if self.encoded is None else self._trusted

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
        trusted = None if self.trusted is None else self.trusted[idx]
        return Batch(obs.contiguous(), self.actions[idx], self.rewards[idx], self.terminated[idx], encoded, trusted)


def make_data(config: Config) -> tuple[datasets.Dataset, datasets.Dataset]:
    """The run's train and test splits, generated from the config's data seed."""
    d = config.data
    data = datasets.generate(
        config.model.system, d.num_trajectories, d.horizon, policy=d.policy, init=d.init, task=d.task, seed=d.seed
    )
    return data.split(d.test_fraction)
