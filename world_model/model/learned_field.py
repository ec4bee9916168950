"""The vector field of learned ``J``, ``V`` and ``B`` networks, the three run together.

On numpy (inference on small batches) the three networks run as one stack, one call per layer for
all three; on torch they run one by one (see :class:`LearnedNets`). One joint takes a shorter path
(:func:`~world_model.model.euler_lagrange.one_joint_acceleration`), in Python floats for a numpy
batch of one: a single dream's step pays per call, not per flop.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

from world_model.model.arrays import Array, matmul
from world_model.model.coordinates import Periodic, features_and_derivatives
from world_model.model.euler_lagrange import (
    accelerations,
    mass_matrix,
    mass_matrix_and_derivatives,
    one_joint_acceleration,
)
from world_model.model.jacobian_mlp import JacobianMLP, forward_mode, forward_values, numpy_stack
from world_model.model.learned_terms import ControlAffineForces, LearnedInertia, LearnedPotential

__all__ = ["LearnedNets", "fusable_networks", "learned_nets", "learned_field", "learned_mass_and_potential"]


class LearnedNets(NamedTuple):
    """The learned networks of a :class:`~world_model.model.lagrangian.LagrangianDynamics` in one
    namespace's layout.

    ``stacked``: the ``J``, ``V`` and ``B`` networks as one stack (numpy, a small batch: one call
    per layer for all three, outputs zero-padded to one width); else ``inertia``, ``potential``
    and ``forces`` one by one (torch: plain matrix products, which on a big batch MKL runs 1.6x
    faster than its batched product).
    """

    n: int
    m: int  # 0: no forces network
    eps: float
    periodic: Periodic
    stacked: tuple | None = None
    inertia: tuple = ()
    potential: tuple = ()
    forces: tuple = ()
    force_mask: Any = None  # (n m,) in the namespace's arrays: factors on B's entries (None: all 1)
    cyclic: tuple[int, ...] = ()  # the joints the networks do not read


def fusable_networks(inertia, potential, forces, given_forces) -> list[JacobianMLP] | None:
    """``[J, V(, B)]`` networks if the modules are the learned classes, periodic and cyclic alike, of
    one shape; else None (``given_forces``: a forces function that is not a module)."""
    if type(inertia) is not LearnedInertia or type(potential) is not LearnedPotential or given_forces is not None:
        return None
    nets = [inertia.net, potential.net]
    reads = {(inertia.periodic, inertia.cyclic), (potential.periodic, potential.cyclic)}
    if forces is not None:
        if type(forces) is not ControlAffineForces:
            return None
        nets.append(forces.net)
        reads.add((forces.periodic, forces.cyclic))
    if len(reads) > 1 or len({tuple(lin.in_features for lin in net.linears) for net in nets}) > 1:
        return None
    return nets


def learned_nets(xp, inertia: LearnedInertia, forces: ControlAffineForces | None,
                 networks: Sequence[JacobianMLP]) -> LearnedNets:
    """The :func:`fusable_networks` ``networks`` in ``xp``'s layout: on torch the live parameters one
    by one, on numpy one stack of copies (the caller keeps it until the weights change)."""
    m = forces.action_dim if forces is not None else 0
    mask = forces.mask if m else None
    if mask is not None and xp is np:
        mask = mask.cpu().numpy()
    shape = LearnedNets(inertia.q_dim, m, inertia.eps, inertia.periodic, force_mask=mask, cyclic=inertia.cyclic)
    if xp is torch:
        return shape._replace(inertia=networks[0].layer_weights(), potential=networks[1].layer_weights(),
                              forces=networks[2].layer_weights() if len(networks) > 2 else ())
    return shape._replace(stacked=numpy_stack(networks))


def learned_field(nets: LearnedNets, xp, z: Array, u: Array | None) -> Array:
    """``dz/dt`` of the learned networks: ``z (B, 2n)``, ``u (B, m)`` -> ``(B, 2n)``."""
    n, m, b = nets.n, nets.m, z.shape[0]
    q, qd = z[:, :n], z[:, n:]
    x, dx = features_and_derivatives(xp, q, nets.periodic, nets.cyclic)
    if nets.stacked is not None:
        y, dy = forward_mode(xp, nets.stacked, x, dx)  # (3, B, out), (3, n B, out): J, V, B
        j, dj, dv = y[0, :, : n * n], dy[0, :, : n * n], dy[1, :, 0]
        bq = y[2, :, : n * m] if m else None  # no forces network: a stack of two
    else:
        j, dj = forward_mode(xp, nets.inertia, x, dx)
        dv = forward_mode(xp, nets.potential, x, dx)[1][:, 0]
        bq = forward_values(xp, nets.forces, x) if m else None
    if nets.force_mask is not None:
        bq = bq * nets.force_mask
    if n == 1:
        return _one_joint_field(xp, nets, z, u, j, dj, dv, bq)
    d, dd = mass_matrix_and_derivatives(xp, j.reshape(b, n, n), dj.reshape(n, b, n, n), nets.eps)
    tau = matmul(bq.reshape(b, n, m), u[:, :, None])[..., 0] if u is not None and m else None
    qdd = accelerations(xp, d, dd, dv.reshape(n, b).T, tau, qd)
    return xp.concatenate([qd, qdd], axis=-1)


def _one_joint_field(xp, nets: LearnedNets, z: Array, u: Array | None, j, dj, dv, bq) -> Array:
    """:func:`learned_field`'s last part for one joint: Python floats for a numpy batch of one, else
    the columns ``(B,)``."""
    m = nets.m
    if isinstance(z, np.ndarray) and z.shape[0] == 1:
        (j,), (dj,), (dv,), qd = j[0].tolist(), dj[0].tolist(), dv.tolist(), float(z[0, 1])
        b, uu = bq[0].tolist() if m and u is not None else None, u[0].tolist() if m and u is not None else None
        tau = sum(b[i] * uu[i] for i in range(m)) if b is not None else None
        return np.array([[qd, one_joint_acceleration(j, dj, dv, tau, qd, nets.eps)]], dtype=z.dtype)
    qd = z[:, 1]
    tau = (bq * u).sum(-1) if m and u is not None else None
    qdd = one_joint_acceleration(j[:, 0], dj[:, 0], dv, tau, qd, nets.eps)
    return xp.stack([qd, qdd], axis=-1)


def learned_mass_and_potential(nets: LearnedNets, xp, q: Array) -> tuple[Array, Array]:
    """``D (B, n, n)`` and ``V (B,)`` of the learned networks at ``q (B, n)`` (values only)."""
    n, b = nets.n, q.shape[0]
    x = features_and_derivatives(xp, q, nets.periodic, nets.cyclic)[0]
    if nets.stacked is not None:
        y = forward_values(xp, nets.stacked, x)
        j, v = y[0, :, : n * n], y[1, :, 0]
    else:
        j, v = forward_values(xp, nets.inertia, x), forward_values(xp, nets.potential, x)[:, 0]
    return mass_matrix(xp, j.reshape(b, n, n), nets.eps), v
