"""The learned terms of the Lagrangian: the inertia ``D(q)``, the potential ``V(q)`` and the
control-affine forces ``B(q) u``, each a tanh MLP (:class:`JacobianMLP`) of
:func:`configuration_features` of ``q``.

As torch modules they answer on their own (used where the terms are wanted one by one: inspection,
the given-functions path); :class:`~world_model.model.lagrangian.LagrangianDynamics` runs the three
networks fused instead (:mod:`world_model.model.learned_field`).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from world_model.model.coordinates import Periodic, configuration_features, feature_dim, features_and_derivatives
from world_model.model.euler_lagrange import mass_matrix_and_derivatives
from world_model.model.jacobian_mlp import JacobianMLP, forward_mode

__all__ = ["LearnedInertia", "LearnedPotential", "ControlAffineForces"]


def _net_of_q(net: JacobianMLP, q: Tensor, periodic: Periodic, cyclic: tuple[int, ...]) -> tuple[Tensor, Tensor]:
    """``net`` of :func:`configuration_features` of ``q``, and its Jacobian w.r.t. ``q``: ``(B, out)``,
    ``(B, out, n)``."""
    b, n = q.shape
    y, dy = forward_mode(torch, net.layer_weights(), *features_and_derivatives(torch, q, periodic, cyclic))
    return y, dy.view(n, b, -1).permute(1, 2, 0)


class LearnedInertia(nn.Module):
    """``D(q) = J(q)^T J(q) + lambda I`` with ``J`` a tanh MLP; ``lambda = q_dim`` (the paper's).

    Symmetric positive definite by construction, with eigenvalues ``>= lambda``. The network
    reads :func:`configuration_features` of ``q``: with ``periodic`` True for a joint (revolute)
    ``(cos q_k, sin q_k)``, so ``D`` is periodic in that angle; False (prismatic) ``q_k`` itself.
    ``periodic`` is one bool for every joint or a tuple of one per joint. The joints ``cyclic`` are
    not read: ``D`` does not depend on them.
    """

    def __init__(self, q_dim: int, *, hidden: int = 200, eps: float | None = None, periodic: Periodic = False,
                 cyclic: tuple[int, ...] = ()) -> None:
        super().__init__()
        self.q_dim, self.periodic, self.cyclic = q_dim, periodic, tuple(cyclic)
        self.eps = float(q_dim if eps is None else eps)
        self.net = JacobianMLP(feature_dim(q_dim, periodic), q_dim * q_dim, hidden=hidden)

    def forward(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``q (B, n)`` -> ``D (B, n, n)``, ``dD/dq (B, n, n, n)`` indexed ``[b, i, j, k] = dD_ij/dq_k``."""
        n, b = self.q_dim, q.shape[0]
        flat, dflat = _net_of_q(self.net, q, self.periodic, self.cyclic)  # (B, n n), (B, n n, n)
        d, dd = mass_matrix_and_derivatives(torch, flat.view(b, n, n), dflat.permute(2, 0, 1).reshape(n, b, n, n),
                                            self.eps)
        return d, dd.permute(1, 2, 3, 0)


class LearnedPotential(nn.Module):
    """``V(q)``, a scalar tanh MLP of :func:`configuration_features` of ``q`` (see :class:`LearnedInertia`)."""

    def __init__(self, q_dim: int, *, hidden: int = 200, periodic: Periodic = False,
                 cyclic: tuple[int, ...] = ()) -> None:
        super().__init__()
        self.periodic, self.cyclic = periodic, tuple(cyclic)
        self.net = JacobianMLP(feature_dim(q_dim, periodic), 1, hidden=hidden)

    def forward(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``q (B, n)`` -> ``V (B,)``, ``dV/dq (B, n)``."""
        v, dv = _net_of_q(self.net, q, self.periodic, self.cyclic)
        return v[:, 0], dv[:, 0, :]


class ControlAffineForces(nn.Module):
    """Generalized forces ``tau = B(q) u``, exact for fully or under-actuated rigid bodies.

    ``mask`` (``(n, m)``, optional): a constant factor on each entry of the network's ``B``. Zero holds
    an entry at zero (an input that drives only some joints, as the cartpole's force pushes only the
    cart). Without it every entry is the network's output. The joints ``cyclic`` are not read.
    """

    def __init__(self, q_dim: int, action_dim: int, *, hidden: int = 200, periodic: Periodic = False,
                 mask: np.ndarray | None = None, cyclic: tuple[int, ...] = ()) -> None:
        super().__init__()
        self.q_dim, self.action_dim, self.periodic, self.cyclic = q_dim, action_dim, periodic, tuple(cyclic)
        self.net = JacobianMLP(feature_dim(q_dim, periodic), q_dim * action_dim, hidden=hidden)
        if mask is not None and np.shape(mask) != (q_dim, action_dim):
            raise ValueError(f"the forces mask must have shape (q_dim, action_dim) = {(q_dim, action_dim)}, "
                             f"got {np.shape(mask)}")
        flat = None if mask is None else torch.as_tensor(np.asarray(mask, dtype=np.float32).reshape(-1))
        self.register_buffer("mask", flat, persistent=False)  # not in the state dict: the config rebuilds it

    def forward(self, q: Tensor, u: Tensor) -> Tensor:
        """``q (B, n)``, ``u (B, m)`` -> ``tau (B, n)``."""
        b = self.net(configuration_features(q, self.periodic, self.cyclic))
        if self.mask is not None:
            b = b * self.mask
        return torch.matmul(b.view(-1, self.q_dim, self.action_dim), u.unsqueeze(-1)).squeeze(-1)
