"""LagNet, the state-space variant: the same Euler-Lagrange dynamics trained on true states.

Where LagNetViP learns from pixels, LagNet sees the true ``(q, q_dot)`` sequences of a
dataset and fits the rollout to them with the mean absolute error (as the paper does), so
it isolates how well the Lagrangian structure learns the dynamics themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from lagnet_envs.datasets import Dataset
from world_model.model.integrators import integrate
from world_model.model.lagrangian import LagrangianDynamics

__all__ = ["StateSpaceConfig", "train_state_space", "state_rollout", "state_mae"]


@dataclass(frozen=True)
class StateSpaceConfig:
    hidden: int = 200
    integrator: str = "euler"
    epochs: int = 20
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-5
    seed: int = 0


def state_rollout(dyn: LagrangianDynamics, state: Tensor, actions: Tensor, *, dt: float, method: str) -> Tensor:
    """``state (B, 2n)``, ``actions (B, K, m)`` -> ``(B, K + 1, 2n)``."""
    zs = [state]
    for k in range(actions.shape[1]):
        zs.append(integrate(dyn, zs[-1], actions[:, k], dt, method=method))
    return torch.stack(zs, dim=1)


def state_mae(dyn: LagrangianDynamics, data: Dataset, *, method: str, dt: float | None = None) -> float:
    """Mean absolute error of rollouts from each trajectory's first true state."""
    dt = data.meta["params"]["dt"] if dt is None else dt
    states = torch.from_numpy(data.states).to(torch.get_default_dtype())
    actions = torch.from_numpy(data.actions).to(states.dtype)
    with torch.no_grad():
        pred = state_rollout(dyn, states[:, 0], actions, dt=dt, method=method)
    return float((pred - states).abs().mean())


def train_state_space(
    train: Dataset, config: StateSpaceConfig = StateSpaceConfig(), *, test: Dataset | None = None
) -> tuple[LagrangianDynamics, list[dict[str, float]]]:
    """Fit a :class:`LagrangianDynamics` to true state sequences (MAE of the rollout).

    Returns:
        The dynamics and a per-epoch history of train (and test) MAE.
    """
    torch.manual_seed(config.seed)
    n = train.states.shape[-1] // 2
    dyn = LagrangianDynamics(n, train.actions.shape[-1], hidden=config.hidden)
    dt = train.meta["params"]["dt"]
    states = torch.from_numpy(train.states).float()
    actions = torch.from_numpy(train.actions).float()
    opt = torch.optim.Adam(dyn.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history = []
    for epoch in range(config.epochs):
        perm = torch.randperm(len(states), generator=torch.Generator().manual_seed(config.seed * 1_000_003 + epoch))
        total, steps = 0.0, 0
        for lo in range(0, len(states) - config.batch_size + 1, config.batch_size):
            idx = perm[lo : lo + config.batch_size]
            pred = state_rollout(dyn, states[idx, 0], actions[idx], dt=dt, method=config.integrator)
            loss = F.l1_loss(pred[:, 1:], states[idx, 1:])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total, steps = total + float(loss.detach()), steps + 1
        row = {"epoch": epoch + 1, "train_mae": total / max(steps, 1)}
        if test is not None:
            row["test_mae"] = state_mae(dyn, test, method=config.integrator)
        history.append(row)
    return dyn.eval(), history
