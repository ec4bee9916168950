"""Euler-Lagrange dynamics of a learned (or given) Lagrangian ``L = 1/2 q_dot^T D(q) q_dot - V(q)``.

The accelerations are the paper's

    q_ddot = -D(q)^-1 (C(q, q_dot) + g(q) - tau),
    C_k = sum_ij c_ijk q_dot_i q_dot_j,  c_ijk = dD_kj/dq_i - 1/2 dD_ij/dq_k,  g = dV/dq.

:class:`LagrangianDynamics` composes the parts, each in a module of its own:

- :mod:`~world_model.model.coordinates`: what the networks read of ``q`` (``(cos q, sin q)`` of
  the revolute joints, the prismatic coordinates as they are) and the wrapping of angles;
- :mod:`~world_model.model.jacobian_mlp`: tanh MLPs that carry their input Jacobian forward
  alongside their value, so that ``dD/dq`` and ``dV/dq`` cost a few matmuls in the training graph
  instead of a double backward;
- :mod:`~world_model.model.learned_terms`: the learned ``D``, ``V`` and ``B`` modules;
- :mod:`~world_model.model.euler_lagrange`: the equations above solved for ``q_ddot``;
- :mod:`~world_model.model.learned_field`: the learned networks' vector field, the three networks
  run together on torch tensors (any batch, differentiable) or numpy arrays (inference on small
  batches, where per-call cost, not arithmetic, is what a step pays for);
- :mod:`~world_model.model.integrators`: Euler, semi-implicit Euler, RK4.

The names those modules define that callers use are importable from here as well.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from world_model.model.arrays import Array, array_module
from world_model.model.coordinates import (
    Periodic,
    configuration_features,
    feature_dim,
    features_and_derivatives,
    wrap_angle,
    wrap_joints,
)
from world_model.model.euler_lagrange import accelerations
from world_model.model.integrators import INTEGRATORS, integrate
from world_model.model.jacobian_mlp import JacobianMLP
from world_model.model.learned_field import (
    LearnedNets,
    fusable_networks,
    learned_field,
    learned_mass_and_potential,
    learned_nets,
)
from world_model.model.learned_terms import ControlAffineForces, LearnedInertia, LearnedPotential
from world_model.model.weights import derived

__all__ = [
    "JacobianMLP",
    "LearnedInertia",
    "LearnedPotential",
    "ControlAffineForces",
    "LagrangianDynamics",
    "wrap_angle",
    "wrap_joints",
    "configuration_features",
    "feature_dim",
    "INTEGRATORS",
    "integrate",
]

_features = features_and_derivatives  # the name this module gave it before the split, kept for its callers

InertiaFn = Callable[[Tensor], tuple[Tensor, Tensor]]
PotentialFn = Callable[[Tensor], tuple[Tensor, Tensor]]
ForcesFn = Callable[[Tensor, Tensor], Tensor]
VectorField = Callable[[Array, Array | None], Array]


def _autograd_inertia(fn: Callable[[Tensor], Tensor]) -> InertiaFn:
    """Wrap a plain ``D(q)`` function so that it also returns ``dD/dq`` (via autograd)."""

    def wrapped(q: Tensor) -> tuple[Tensor, Tensor]:
        jac = torch.func.vmap(torch.func.jacrev(fn))(q.unsqueeze(1))  # (B, 1, n, n, 1, n)
        return fn(q), jac[:, 0, :, :, 0, :]

    return wrapped


def _autograd_potential(fn: Callable[[Tensor], Tensor]) -> PotentialFn:
    def wrapped(q: Tensor) -> tuple[Tensor, Tensor]:
        grad = torch.func.vmap(torch.func.grad(lambda x: fn(x.unsqueeze(0)).sum()))(q)
        return fn(q), grad

    return wrapped


class LagrangianDynamics(nn.Module):
    """Accelerations and energy of ``L = 1/2 q_dot^T D(q) q_dot - V(q)`` with forces ``tau``.

    Args:
        q_dim: number of generalized coordinates ``n``.
        action_dim: size of the control ``u`` (0: no control, ``tau = 0``).
        hidden: width of the J, V and B networks.
        inertia, potential: given functions instead of learned ones: ``D(q) (B, n) -> (B, n, n)``
            and ``V(q) (B, n) -> (B,)`` (their derivatives are taken with autograd), used
            to check the module against known equations of motion.
        forces: a given ``tau(q, u)``; by default control-affine ``B(q) u``.
        periodic: the learned networks read ``(cos q, sin q)`` (``q`` are joint angles); a tuple
            of one bool per joint for a chain of revolute (True) and prismatic (False) joints
            (see :func:`configuration_features`).
        inertia_floor: ``lambda`` of the learned ``D = J^T J + lambda I`` (None: ``q_dim``).
        force_mask: ``(n, m)`` factors on the learned ``B``'s entries, 0 holding one at zero (None: all 1;
            see :class:`ControlAffineForces`).
        cyclic: the joints the learned ``D``, ``V`` and ``B`` do not read (cyclic coordinates).
    """

    def __init__(
        self,
        q_dim: int,
        action_dim: int = 0,
        *,
        hidden: int = 200,
        inertia: Callable[[Tensor], Tensor] | None = None,
        potential: Callable[[Tensor], Tensor] | None = None,
        forces: ForcesFn | None = None,
        periodic: Periodic = False,
        inertia_floor: float | None = None,
        force_mask: np.ndarray | None = None,
        cyclic: tuple[int, ...] = (),
    ) -> None:
        super().__init__()
        self.q_dim, self.action_dim = q_dim, action_dim
        self.inertia: InertiaFn = (
            LearnedInertia(q_dim, hidden=hidden, periodic=periodic, eps=inertia_floor, cyclic=cyclic) if inertia is None
            else _autograd_inertia(inertia)
        )
        self.potential: PotentialFn = (
            LearnedPotential(q_dim, hidden=hidden, periodic=periodic, cyclic=cyclic)
            if potential is None
            else _autograd_potential(potential)
        )
        if forces is not None:
            self.forces: ForcesFn | None = forces
        elif action_dim > 0:
            self.forces = ControlAffineForces(q_dim, action_dim, hidden=hidden, periodic=periodic, mask=force_mask,
                                              cyclic=cyclic)
        else:
            self.forces = None
        self._found: tuple[tuple, Any] = ((None,) * 4, None)  # (modules, _learned's answer)

    def forward(self, z: Tensor, u: Tensor | None = None) -> Tensor:
        """``dz/dt`` for ``z = (q, q_dot)``: ``z (B, 2n)``, ``u (B, m)`` -> ``(B, 2n)``."""
        return self.vector_field(array_module(z))(z, u)

    def vector_field(self, xp=torch) -> VectorField:
        """``dz/dt`` as a function ``f(z, u)`` of ``xp`` arrays, the weights gathered once (an integrator
        calls it several times per step).

        Learned ``D``, ``V`` and ``B`` run as described in
        :class:`~world_model.model.learned_field.LearnedNets`; ``xp=numpy`` (inference
        on small batches) uses numpy copies of the weights, rebuilt whenever the weights change.
        """
        nets = self._nets(xp)
        if nets is not None:
            return partial(learned_field, nets, xp)
        if xp is np:
            raise TypeError("a LagrangianDynamics with given D, V or forces functions runs on torch tensors only")
        return self._given_field

    def _given_field(self, z: Tensor, u: Tensor | None) -> Tensor:
        n = self.q_dim
        q, qd = z[:, :n], z[:, n:]
        d, dd = self.inertia(q)  # (B, n, n), (B, n, n, n) [b, i, j, k] = dD_ij/dq_k
        _, dv = self.potential(q)
        tau = self.forces(q, u) if u is not None and self.forces is not None else None
        qdd = accelerations(torch, d, dd.permute(3, 0, 1, 2), dv, tau, qd)
        return torch.cat([qd, qdd], dim=-1)

    def _learned(self) -> tuple[list[JacobianMLP], tuple[Tensor, ...]] | None:
        """The J, V (and B) networks and their parameters, if all are learned ones of one shape and
        input; else None. Remembered until a module is replaced."""
        mods = self._modules
        key = (mods.get("inertia"), mods.get("potential"), mods.get("forces"), self.__dict__.get("forces"))
        if not all(a is b for a, b in zip(self._found[0], key, strict=True)):
            found = fusable_networks(*key)
            self._found = (key, found and (found, tuple(p for net in found for p in net.parameters())))
        return self._found[1]

    @property
    def supports_numpy(self) -> bool:
        """Whether the numpy path can run: ``D``, ``V`` and ``B`` are all learned networks (given
        functions, such as the analytic ones of the tests, are torch-only)."""
        return self._learned() is not None

    def _nets(self, xp) -> LearnedNets | None:
        learned = self._learned()
        if learned is None:
            return None
        nets, params = learned
        if xp is torch:
            return learned_nets(torch, self.inertia, self.forces, nets)
        return derived(self, "numpy", params, lambda: learned_nets(np, self.inertia, self.forces, nets))

    def energy(self, z: Array) -> Array:
        """Total energy ``1/2 q_dot^T D q_dot + V``: ``(B, 2n)`` -> ``(B,)``."""
        n = self.q_dim
        q, qd = z[:, :n], z[:, n:]
        xp = array_module(z)
        nets = self._nets(xp)
        if nets is None:
            d, _ = self.inertia(q)
            v, _ = self.potential(q)
        else:
            d, v = learned_mass_and_potential(nets, xp, q)
        return 0.5 * (qd[:, None, :] @ d @ qd[:, :, None])[:, 0, 0] + v

    def step(self, z: Tensor, u: Tensor | None, dt: float, *, method: str = "euler") -> Tensor:
        """Advance ``z`` by ``dt`` with ``u`` held; see :func:`integrate`."""
        return integrate(self, z, u, dt, method=method)
