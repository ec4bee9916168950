"""A state observer on the learned dynamics: the encoder's configurations filtered by the model's prediction.

From frames, a configuration is encoded to within an error of a fraction of a pixel, but its
velocity is a difference of three such encodings over two periods: at the cartpole's 0.02 s an
error of 1 cm in the cart's position makes one of about 1 m/s in its velocity, which a balancing
LQR cannot live with. :class:`Observer` is a steady-state Kalman filter in the model's coordinates:
it predicts the latent with the learned one-period step from the previous estimate and the input
that was applied, then corrects the prediction toward the encoded configuration (only the
configuration: the encoded velocity is the noisy part) with the gain of the learned dynamics
linearised at the goal. Nothing is learned or tuned per system beyond the two noise levels.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from world_model.control.base import check_positive, deviation, model_device, revolute_joints
from world_model.model.lagnetvip import LagNetViP

if TYPE_CHECKING:
    from world_model.control.energy import Goal

__all__ = ["Observer", "kalman_gain"]


def kalman_gain(a: np.ndarray, n: int, dt: float, *, position_noise: float, acceleration_noise: float) -> np.ndarray:
    """The steady-state Kalman gain ``K (2n, n)`` of ``z' = A z + w``, ``y = q + v`` (the configuration).

    ``v`` has standard deviation ``position_noise`` per coordinate (the encoder's error), ``w`` is an
    unmodelled acceleration of standard deviation ``acceleration_noise`` held over a period
    (``w = (dt^2 / 2, dt) * a``, per coordinate).
    """
    from world_model.control.energy import dare

    c = np.hstack([np.eye(n), np.zeros((n, n))])
    g = np.vstack([0.5 * dt * dt * np.eye(n), dt * np.eye(n)])
    w = acceleration_noise**2 * g @ g.T
    r = position_noise**2 * np.eye(n)
    p = dare(a.T, c.T, w, r)  # the prior covariance: the filter's Riccati equation is the dual of LQR's
    return p @ c.T @ np.linalg.inv(c @ p @ c.T + r)


class Observer:
    """Filters encoded latents ``(N, L)`` with the model's prediction (see the module docstring).

    Args:
        model: the model whose step predicts.
        goal: where the dynamics are linearised for the gain (default: the learned potential's maximum).
        position_noise: the encoder's configuration error, standard deviation (model units: rad, m).
        acceleration_noise: the model's unmodelled acceleration, standard deviation (per s^2).
    """

    def __init__(self, model: LagNetViP, *, goal: Goal | None = None, position_noise: float = 0.01,
                 acceleration_noise: float = 5.0) -> None:
        from world_model.control.energy import linearise, potential_maximum

        check_positive("position_noise", position_noise)
        check_positive("acceleration_noise", acceleration_noise)
        self.model = model
        goal = goal if goal is not None else potential_maximum(model)
        n = model.config.q_dim
        a, _ = linearise(model, goal)
        gain = kalman_gain(a, n, model.config.dt, position_noise=position_noise,
                           acceleration_noise=acceleration_noise)
        device = model_device(model)
        self.gain = torch.from_numpy(gain).float().to(device)  # (L, n)
        self.revolute = torch.tensor(revolute_joints(model), device=device)
        self.estimate: Tensor | None = None  # (N, L)

    def reset(self, rows: np.ndarray | None = None) -> None:
        """Forget the estimates of ``rows`` (all if None): their next encoding is taken as it is."""
        if rows is None or self.estimate is None:
            self.estimate = None
        else:
            self.estimate[torch.from_numpy(rows).to(self.estimate.device)] = torch.nan

    @torch.no_grad()
    def filter(self, z: Tensor, torque: Tensor) -> Tensor:
        """The encoded latents ``z (N, L)`` and the input held since the previous ones ``(N, m)`` -> the estimates."""
        n = self.model.config.q_dim
        if self.estimate is None or self.estimate.shape[0] != z.shape[0]:
            self.estimate = z.clone()
            return z
        fresh = torch.isnan(self.estimate).any(-1)
        prior = self.model.step(torch.where(fresh[:, None], z, self.estimate), torque)
        innovation = deviation(z, prior, self.revolute)[:, :n]  # configurations only
        est = prior + innovation @ self.gain.T
        est = torch.cat([torch.where(self.revolute, (est[:, :n] + torch.pi) % (2 * torch.pi) - torch.pi,
                                     est[:, :n]), est[:, n:]], dim=-1)
        est = torch.where(fresh[:, None], z, est)
        self.estimate = est
        return est
