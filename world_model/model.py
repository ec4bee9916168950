"""LagNetViP: auto-encoder + Euler-Lagrange latent dynamics (+ reward and termination heads)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from world_model.autoencoder import Decoder, Encoder, as_float_images
from world_model.config import Config, ModelConfig
from world_model.lagrangian import LagrangianDynamics, integrate

__all__ = ["LagNetViP", "LatentMLP", "Batch", "Losses", "to_tensor"]


class Batch(NamedTuple):
    """A training batch: ``obs (B, T, 3, 32, 32)`` uint8, ``actions (B, T-1, m)``,
    ``rewards (B, T-1)``, ``terminated (B, T-1)``."""

    obs: Tensor
    actions: Tensor
    rewards: Tensor
    terminated: Tensor


class Losses(NamedTuple):
    total: Tensor
    ae: Tensor
    dyn: Tensor
    lat: Tensor
    reward: Tensor
    done: Tensor


def to_tensor(x: np.ndarray | Tensor, dtype: torch.dtype | None = None) -> Tensor:
    t = x if isinstance(x, Tensor) else torch.from_numpy(np.ascontiguousarray(x))
    return t if dtype is None else t.to(dtype)


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.Tanh()]
    return nn.Sequential(*layers[:-1])


class LatentMLP(nn.Module):
    """The baseline "opaque" transition: ``z' = z + dt * f(z, u)`` with ``f`` an MLP."""

    def __init__(self, latent_dim: int, action_dim: int, *, hidden: int = 200) -> None:
        super().__init__()
        self.net = _mlp([latent_dim + action_dim, hidden, hidden, latent_dim])

    def forward(self, z: Tensor, u: Tensor | None = None) -> Tensor:
        return self.net(z if u is None else torch.cat([z, u], dim=-1))


class LagNetViP(nn.Module):
    """The world model.

    Args:
        config: the architecture (stored in checkpoints; ``model.config`` gives it back).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.encoder = Encoder(c.latent_dim, frames=c.frames, size=c.image_size)
        self.decoder = Decoder(c.latent_dim, frames=c.frames, size=c.image_size)
        if c.transition == "lagrangian":
            self.dynamics: nn.Module = LagrangianDynamics(c.q_dim, c.action_dim, hidden=c.hidden)
        else:
            self.dynamics = LatentMLP(c.latent_dim, c.action_dim, hidden=c.hidden)
        self.reward_head = _mlp([c.latent_dim + c.action_dim, c.head_hidden, c.head_hidden, 1])
        self.done_head = _mlp([c.latent_dim, c.head_hidden, c.head_hidden, 1]) if c.termination_head else None
        # Reward normalisation, fitted on the training data (restored from checkpoints).
        self.register_buffer("reward_mean", torch.zeros(()))
        self.register_buffer("reward_std", torch.ones(()))

    # ------------------------------------------------------------------ public API
    def encode(self, obs: Tensor | np.ndarray) -> Tensor:
        """``(B, 3, 32, 32)`` uint8 or float in ``[0, 1]`` -> ``z (B, 2 * q_dim)``."""
        x = as_float_images(to_tensor(obs), frames=self.config.frames, size=self.config.image_size)
        return self.encoder(x)

    def decode(self, z: Tensor) -> Tensor:
        """``(B, 2 * q_dim)`` -> ``(B, 3, 32, 32)`` float in ``[0, 1]``."""
        self._check_latent(z)
        return self.decoder(z).clamp(0.0, 1.0)

    def step(self, z: Tensor, u: Tensor | None) -> Tensor:
        """One control period: ``z (B, L)``, ``u (B, m)`` -> ``(B, L)``."""
        if self.config.transition == "mlp":
            return z + self.config.dt * self.dynamics(z, u)
        return integrate(self.dynamics, z, u, self.config.dt, method=self.config.integrator)

    def rollout(self, z: Tensor, actions: Tensor | np.ndarray) -> Tensor:
        """``z (B, L)``, ``actions (B, K, m)`` -> ``(B, K + 1, L)``, ``z`` first."""
        self._check_latent(z)
        actions = self._check_actions(to_tensor(actions), z.shape[0])
        zs = [z]
        for k in range(actions.shape[1]):
            zs.append(self.step(zs[-1], actions[:, k]))
        return torch.stack(zs, dim=1)

    def predict(self, obs: Tensor | np.ndarray, actions: Tensor | np.ndarray) -> Tensor:
        """Decoded rollout from observations: ``(B, 3, 32, 32)``, ``(B, K, m)`` -> ``(B, K + 1, 3, 32, 32)``."""
        zs = self.rollout(self.encode(obs), actions)
        b, k1, latent = zs.shape
        return self.decoder(zs.reshape(b * k1, latent)).clamp(0.0, 1.0).view(b, k1, *self.decoder_shape)

    def reward(self, z: Tensor, u: Tensor) -> Tensor:
        """Predicted reward of taking ``u (B, m)`` in ``z (B, L)``: ``(B,)``."""
        r = self.reward_head(torch.cat([z, u], dim=-1))[:, 0]
        return r * self.reward_std + self.reward_mean

    def termination_logit(self, z: Tensor) -> Tensor:
        """Logit of ``P(terminated)`` on arriving in ``z (B, L)``: ``(B,)`` (zeros' logit -inf if no head)."""
        if self.done_head is None:
            return torch.full(z.shape[:1], -torch.inf, device=z.device)
        return self.done_head(z)[:, 0]

    def energy(self, z: Tensor) -> Tensor:
        """Energy of the learned Lagrangian at ``z (B, L)``: ``(B,)``."""
        if not isinstance(self.dynamics, LagrangianDynamics):
            raise TypeError("the latent-MLP baseline has no Lagrangian, hence no energy")
        return self.dynamics.energy(z)

    @property
    def decoder_shape(self) -> tuple[int, int, int]:
        c = self.config
        return (c.frames, c.image_size, c.image_size)

    # ------------------------------------------------------------------ training
    def losses(
        self,
        batch: Batch,
        *,
        terms: tuple[str, ...],
        gamma: float,
        reward_weight: float,
        freeze_encoder: bool = False,
    ) -> Losses:
        """The LagNetViP loss ``L_ae + L_dyn + gamma L_lat`` over the kept ``terms``, plus the heads.

        ``L_ae`` reconstructs every observation; ``L_dyn`` decodes the latent rollout from the
        first encoded observation against observations 1..T-1; ``L_lat`` compares that
        rollout with the encodings. All are means of squared errors.
        """
        obs, actions = batch.obs, batch.actions
        b, t = obs.shape[:2]
        x = as_float_images(obs.reshape(b * t, *obs.shape[2:]))  # (B*T, 3, 32, 32)
        z = self.encoder(x).view(b, t, -1)  # (B, T, L)
        if freeze_encoder:
            z = z.detach()
        zs = [z[:, 0]]
        for k in range(t - 1):
            zs.append(self.step(zs[-1], actions[:, k]))
        roll = torch.stack(zs[1:], dim=1) if t > 1 else z[:, :0]  # (B, T-1, L)
        zero = x.new_zeros(())
        latents, targets = [], []
        if "ae" in terms:
            latents.append(z.reshape(b * t, -1))
            targets.append(x)
        if "dyn" in terms and t > 1:
            latents.append(roll.reshape(b * (t - 1), -1))
            targets.append(x.view(b, t, *x.shape[1:])[:, 1:].reshape(b * (t - 1), *x.shape[1:]))
        ae = dyn = zero
        if latents:
            # One decoder call, and per-image errors, so that backward never slices a big tensor.
            err = (self.decoder(torch.cat(latents)) - torch.cat(targets)).square().flatten(1).mean(1)
            if "ae" in terms:
                ae = err[: b * t].mean()
            if "dyn" in terms and t > 1:
                dyn = err[-b * (t - 1) :].mean()
        lat = F.mse_loss(roll, z[:, 1:]) if "lat" in terms and t > 1 else zero
        reward = done = zero
        if t > 1:  # (a batch of single observations, T = 1, trains the auto-encoder only)
            r_pred = self.reward_head(torch.cat([z[:, :-1], actions], dim=-1))[..., 0]
            reward = F.mse_loss(r_pred, (batch.rewards - self.reward_mean) / self.reward_std)
        if self.done_head is not None and t > 1:
            logits = self.done_head(z[:, 1:])[..., 0]
            done = F.binary_cross_entropy_with_logits(logits, batch.terminated.float())
        total = ae + dyn + gamma * lat + reward_weight * (reward + done)
        return Losses(total, ae, dyn, lat, reward, done)

    # ------------------------------------------------------------------ checks
    def _check_latent(self, z: Tensor) -> None:
        if not isinstance(z, Tensor) or z.ndim != 2 or z.shape[1] != self.config.latent_dim:
            shape = tuple(z.shape) if isinstance(z, Tensor) else type(z).__name__
            raise ValueError(f"latent must be a tensor of shape (B, {self.config.latent_dim}), got {shape}")

    def _check_actions(self, actions: Tensor, batch: int) -> Tensor:
        m = self.config.action_dim
        if actions.ndim != 3 or actions.shape[0] != batch or actions.shape[2] != m:
            raise ValueError(f"actions must have shape ({batch}, K, {m}), got {tuple(actions.shape)}")
        actions = actions.float()
        if not torch.isfinite(actions).all():
            raise ValueError("actions contain NaN or inf")
        return actions


def build(config: Config | ModelConfig) -> LagNetViP:
    """A freshly initialised model for ``config``."""
    return LagNetViP(config.model if isinstance(config, Config) else config)
