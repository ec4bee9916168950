"""The true physics of a system as a LagNetViP: the controllers tested and measured apart from learning.

:class:`AnalyticModel` is a LagNetViP whose latent is the true state ``(q, q_dot)`` (``q`` as
:mod:`lagnet_envs.physics` has it: revolute joints in rad, prismatic ones in m) and whose
``D``, ``V`` and ``B`` are :func:`lagnet_envs.physics.mass_matrix`, :func:`~lagnet_envs.physics.potential`
and :func:`~lagnet_envs.physics.input_matrix` of the system's parameters, and whose one-period step
is the real environment's own (:func:`lagnet_envs.physics.rk4_step`, the closed-form Euler-Lagrange
equations of those ``D``, ``V``, ``B``). A controller of :mod:`world_model.control` reads exactly
what it reads on a learned model (``D``, ``V``, ``B``, the one-period step) and nothing a learned
model could not give it.

With :func:`true_score` (the task's own reward and termination) and :func:`state_encoder` (a
state environment's observation to the true latent), a controller runs on ``LagCartPole-v0``
and the other state environments: the reference that a learned model is measured against.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from lagnet_envs import physics
from lagnet_envs.physics import PRISMATIC, REVOLUTE
from lagnet_envs.tasks import Task
from world_model.control.base import EncoderFn, TaskScore
from world_model.model.codec import latent_from_joint_observation
from world_model.model.config import ModelConfig
from world_model.model.coordinates import wrap_angle
from world_model.model.lagnetvip import LagNetViP
from world_model.model.lagrangian import LagrangianDynamics

__all__ = ["AnalyticModel", "true_score", "state_encoder"]

#: The central-difference step (in the joints' units) of ``dD/dq`` and ``dV/dq``: float64 values of
#: :mod:`lagnet_envs.physics` give derivatives to ~1e-10, far below the float32 latents' rounding.
DIFF_STEP = 1e-5


def _numpy(x: Tensor) -> np.ndarray:
    return x.detach().double().cpu().numpy()


def _with_derivative(fn, q: Tensor) -> tuple[Tensor, Tensor]:
    """``fn(q)`` of numpy ``(B, n) -> (B, ...)`` and its central-difference derivative ``(B, ..., n)``,
    as tensors of ``q``'s dtype and device: one call of ``fn`` on all ``2 n + 1`` points."""
    b, n = q.shape
    x = _numpy(q)
    steps = DIFF_STEP * np.eye(n)
    values = fn(np.concatenate([x[None], x[None] + steps[:, None], x[None] - steps[:, None]]).reshape(-1, n))
    values = values.reshape(2 * n + 1, b, *values.shape[1:])
    deriv = np.moveaxis((values[1 : n + 1] - values[n + 1 :]) / (2 * DIFF_STEP), 0, -1)
    return (torch.from_numpy(values[0]).to(q.dtype).to(q.device),
            torch.from_numpy(np.ascontiguousarray(deriv)).to(q.dtype).to(q.device))


class AnalyticModel(LagNetViP):
    """A LagNetViP with the true Lagrangian of ``system`` and the true state as its latent.

    ``inertia(q)`` gives ``D (B, n, n)`` and ``dD/dq (B, n, n, n)`` indexed ``[b, i, j, k] =
    dD_ij/dq_k``, ``potential(q)`` ``V (B,)`` and ``dV/dq (B, n)`` (as the learned modules do);
    ``forces(q, u) = B(q) u``. A step wraps the revolute coordinates to ``[-pi, pi)`` and leaves the
    prismatic ones as they are. The encoder, decoder and heads are LagNetViP's untrained ones:
    observe through :func:`state_encoder` and score with :func:`true_score`.

    Args:
        system: a name of :data:`lagnet_envs.physics.SYSTEMS`.
        **params: overrides of its physical parameters (as ``gym.make``'s).
    """

    def __init__(self, system: str, **params: float) -> None:
        p = physics.params_for(system, **params)
        config = ModelConfig(system=system, latent_dim=2 * p.q_dim, action_dim=1, dt=p.dt, integrator="rk4",
                             coordinates="angles", hidden=8, head_hidden=8)
        super().__init__(config)
        self.params = p
        self.register_buffer("revolute_mask", torch.tensor([j == REVOLUTE for j in p.joints]), persistent=False)
        dyn = LagrangianDynamics(p.q_dim, 1, inertia=lambda q: q, potential=lambda q: q, forces=self._forces)
        # The given functions return their derivatives too (central differences of the float64 physics).
        dyn.inertia = lambda q: _with_derivative(lambda x: physics.mass_matrix(x, p), q)
        dyn.potential = lambda q: _with_derivative(lambda x: physics.potential(x, p), q)
        self.dynamics = dyn
        self.eval()

    def _forces(self, q: Tensor, u: Tensor) -> Tensor:
        b = torch.from_numpy(physics.input_matrix(_numpy(q), self.params)).to(q.dtype).to(q.device)  # (B, n, m)
        return (b @ u[..., None])[..., 0]

    def _step_by(self, z: Tensor, u: Tensor | None, dt: float) -> Tensor:
        """The environment's own step, :func:`lagnet_envs.physics.rk4_step` (the Euler-Lagrange equations
        of ``D``, ``V``, ``B``, in closed form), in float64; revolute coordinates wrapped."""
        torque = np.zeros(len(z)) if u is None else _numpy(u)[:, 0]
        nz = torch.from_numpy(physics.rk4_step(_numpy(z), torque, self.params, dt=dt)).to(z.dtype).to(z.device)
        n = self.config.q_dim
        return torch.cat([torch.where(self.revolute_mask, wrap_angle(nz[:, :n]), nz[:, :n]), nz[:, n:]], dim=-1)

    @torch.no_grad()
    def step_jacobian(self, z: Tensor, u: Tensor) -> tuple[np.ndarray, np.ndarray]:
        """``d step / dz (L, L)`` and ``d step / du (L, m)`` at ``z (L,)``, ``u (m,)``, by central
        differences in float64 (the physics is numpy, which autograd cannot follow)."""
        x = torch.cat([z, u]).double()
        k, n_z = len(x), len(z)
        h = DIFF_STEP * torch.eye(k, dtype=torch.float64)
        points = torch.cat([x + h, x - h])  # (2k, L + m)
        out = self._step_by(points[:, :n_z], points[:, n_z:], self.config.dt)
        diff = out[:k] - out[k:]
        q_dim = self.config.q_dim
        mask = self.revolute_mask
        diff[:, :q_dim] = torch.where(mask, wrap_angle(diff[:, :q_dim]), diff[:, :q_dim])  # across the cut
        jac = (diff / (2 * DIFF_STEP)).T.numpy()  # (L, L + m)
        return jac[:, :n_z], jac[:, n_z:]


def true_score(task: Task) -> TaskScore:
    """The task's own reward and termination on an :class:`AnalyticModel`'s latents (true states).

    ``reward(z, u, z_next)`` is ``task.reward(z, u, z_next)`` (the input ``u`` a torque or force, as
    the model's), ``alive(z_next)`` is 1 where ``task.terminated(z_next)`` is false, else 0.
    """

    def reward(z: Tensor, u: Tensor, z_next: Tensor) -> Tensor:
        r = task.reward(_numpy(z), _numpy(u)[..., 0], _numpy(z_next))
        return torch.as_tensor(np.asarray(r), dtype=z.dtype, device=z.device)

    def alive(z_next: Tensor) -> Tensor:
        done = task.terminated(_numpy(z_next))
        return torch.as_tensor(~np.asarray(done), dtype=z_next.dtype, device=z_next.device)

    return TaskScore(reward, alive)


def state_encoder(task: Task) -> EncoderFn:
    """The state observation of ``task``'s environment (``Task.observe``: per joint ``q`` if prismatic,
    ``(cos q, sin q)`` if revolute, then the velocities) -> the true latent ``(q, q_dot)``."""
    revolute = tuple(joint != PRISMATIC for joint in task.params.joints)

    def encode(obs: np.ndarray, torques: Tensor) -> Tensor:
        o = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        return latent_from_joint_observation(o, revolute).to(torques.device)

    return encode
