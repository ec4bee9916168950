"""Euler-Lagrange dynamics of a learned (or given) Lagrangian ``L = 1/2 q_dot^T D(q) q_dot - V(q)``.

The accelerations are the paper's

    q_ddot = -D(q)^-1 (C(q, q_dot) + g(q) - tau),
    C_k = sum_ij c_ijk q_dot_i q_dot_j,  c_ijk = dD_kj/dq_i - 1/2 dD_ij/dq_k,  g = dV/dq.

The derivatives ``dD/dq`` and ``dV/dq`` are needed inside the training graph. Instead of
nested autograd (a double backward per step), the MLPs here carry their input Jacobian
forward alongside their value (:func:`forward_mode`): for a tanh network that is a few
extra matmuls, and the training backward pass is a single ordinary one.

The same expressions run on torch tensors (any batch, differentiable) and on numpy arrays
(inference on small batches, where numpy's per-call cost is a fraction of torch's and
per-call cost, not arithmetic, is what a step pays for). On numpy the learned ``J``, ``V``
and ``B`` networks run as one stack, one call per layer for all three; on torch they run
one by one (see :class:`_Nets`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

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

Array = Any  # a torch Tensor or a numpy ndarray: the functions below run the same expressions on both


def array_module(x: Array):
    """``numpy`` for a numpy array, else ``torch``: the namespace whose functions apply to ``x``."""
    return np if isinstance(x, np.ndarray) else torch


def _affine(xp, x: Array, w: Array, b: Array | None = None) -> Array:
    """``x W^T + b`` with ``w`` in the namespace's layout: torch ``(out, in)`` (``F.linear``), numpy
    ``(in, out)`` (``x @ w``, pre-transposed)."""
    if xp is torch:
        return F.linear(x, w, b)
    return x @ w if b is None else x @ w + b


def _times_sech2(xp, d: Array, t: Array) -> Array:
    """``d (1 - t^2)``: a derivative carried through tanh, at ``t = tanh(a)`` (torch: its one fused,
    differentiable kernel for this, tanh's backward)."""
    return torch.ops.aten.tanh_backward(d, t) if xp is torch else d * (1 - t * t)


def forward_mode(xp, layers: Sequence[tuple[Array, Array]], x: Array, dx: Array) -> tuple[Array, Array]:
    """A tanh MLP and its derivatives along ``n`` input directions, carried forward together.

    Args:
        xp: ``numpy`` or ``torch``.
        layers: ``(weight, bias)`` per linear layer, in :func:`_affine`'s layout for ``xp``; numpy
            weights may be a stack ``(K, in, out)`` of ``K`` networks reading the same input.
        x: the input ``(B, in)``.
        dx: its derivatives ``(n B, in)``: row ``k B + i`` is ``dx_i / ds_k`` for parameters ``s``.

    Returns:
        ``y ([K,] B, out)`` and ``dy ([K,] n B, out)``, laid out as ``dx``.
    """
    b = x.shape[0]
    n = dx.shape[0] // max(b, 1)
    w, bias = layers[0]
    v, d = _affine(xp, x, w, bias), _affine(xp, dx, w)
    for w, bias in layers[1:]:
        t = xp.tanh(v)
        if n == 1:  # one direction: the rows line up already
            d = _times_sech2(xp, d, t)
        else:
            rows = d.shape
            d = _times_sech2(xp, d.reshape(*rows[:-2], n, b, rows[-1]), t[..., None, :, :]).reshape(rows)
        v, d = _affine(xp, t, w, bias), _affine(xp, d, w)
    return v, d


def forward_values(xp, layers: Sequence[tuple[Array, Array]], x: Array) -> Array:
    """The value of :func:`forward_mode` alone: ``x (B, in)`` -> ``(B, out)``."""
    v = _affine(xp, x, *layers[0])
    for w, bias in layers[1:]:
        v = _affine(xp, xp.tanh(v), w, bias)
    return v


@functools.lru_cache(maxsize=16)
def _numpy_eye(n: int, dtype: np.dtype) -> np.ndarray:
    eye = np.eye(n, dtype=dtype)
    eye.flags.writeable = False
    return eye


def _eye(xp, n: int, like: Array) -> Array:
    """The ``n x n`` identity in ``like``'s namespace, dtype and device."""
    return _numpy_eye(n, like.dtype) if xp is np else torch.eye(n, dtype=like.dtype, device=like.device)


Periodic = bool | tuple[bool, ...]  # per joint: True revolute (an angle), False prismatic (a position)


def _joint_kinds(periodic: Periodic, n: int) -> bool | tuple[tuple[int, ...], tuple[int, ...]]:
    """``periodic`` as ``True`` / ``False`` when every joint is alike, else the indices of the
    prismatic and of the revolute joints."""
    if isinstance(periodic, bool):
        return periodic
    if len(periodic) != n:
        raise ValueError(f"periodic has {len(periodic)} entries for {n} joints")
    if all(periodic) or not any(periodic):
        return bool(periodic[0]) if periodic else False
    return (tuple(k for k in range(n) if not periodic[k]), tuple(k for k in range(n) if periodic[k]))


def feature_dim(n: int, periodic: Periodic) -> int:
    """Size of :func:`configuration_features` of ``n`` joints: 2 per revolute joint, 1 per prismatic one."""
    kinds = _joint_kinds(periodic, n)
    if isinstance(kinds, bool):
        return 2 * n if kinds else n
    return len(kinds[0]) + 2 * len(kinds[1])


def configuration_features(q: Array, periodic: Periodic) -> Array:
    """What the networks read of a configuration ``q (..., n)``: the prismatic coordinates as they
    are, then ``cos`` and ``sin`` of the revolute ones (``(cos q, sin q)`` when every joint is
    revolute, ``q`` when none is); ``(..., feature_dim)``."""
    xp = array_module(q)
    kinds = _joint_kinds(periodic, q.shape[-1])
    if kinds is True:
        return xp.concatenate([xp.cos(q), xp.sin(q)], axis=-1)
    if kinds is False:
        return q
    prismatic, revolute = kinds
    ang = q[..., list(revolute)]
    return xp.concatenate([q[..., list(prismatic)], xp.cos(ang), xp.sin(ang)], axis=-1)


def _features(xp, q: Array, periodic: Periodic) -> tuple[Array, Array]:
    """The networks' input ``x (B, in)`` of ``q (B, n)`` and its derivatives ``dx/dq_k (n B, in)``
    (rows as :func:`forward_mode`'s): ``(cos q, sin q)`` with ``(-sin q_k e_k, cos q_k e_k)`` if
    every joint is ``periodic``, ``q`` with ``e_k`` if none is, else the prismatic coordinates
    then ``cos`` and ``sin`` of the revolute ones (see :func:`configuration_features`)."""
    b, n = q.shape
    kinds = _joint_kinds(periodic, n)
    if kinds is False:
        return q, xp.broadcast_to(_eye(xp, n, q)[:, None, :], (n, b, n)).reshape(n * b, n)
    if kinds is not True:
        return _mixed_features(xp, q, *kinds)
    c, s = xp.cos(q), xp.sin(q)
    if n == 1:  # e_1 = 1 (one call less on the single dream's path)
        return xp.concatenate([c, s], axis=-1), xp.concatenate([-s, c], axis=-1)
    e = _eye(xp, n, q)[:, None, :]
    return xp.concatenate([c, s], axis=-1), xp.concatenate([-s * e, c * e], axis=-1).reshape(n * b, 2 * n)


def _mixed_features(xp, q: Array, prismatic: tuple[int, ...], revolute: tuple[int, ...]) -> tuple[Array, Array]:
    """:func:`_features` of a chain with both kinds of joint."""
    b, n = q.shape
    eye = _eye(xp, n, q)
    pos, ang = q[:, list(prismatic)], q[:, list(revolute)]
    c, s = xp.cos(ang), xp.sin(ang)
    e_p, e_r = eye[:, list(prismatic)][:, None, :], eye[:, list(revolute)][:, None, :]  # (n, 1, n_p), (n, 1, n_r)
    dpos = xp.broadcast_to(e_p, (n, b, len(prismatic)))
    dx = xp.concatenate([dpos, -s[None] * e_r, c[None] * e_r], axis=-1).reshape(n * b, -1)
    return xp.concatenate([pos, c, s], axis=-1), dx


def wrap_joints(q: Array, periodic: Periodic) -> Array:
    """Configurations (or their differences) ``(..., n)`` with the revolute coordinates wrapped to
    ``[-pi, pi)`` by :func:`wrap_angle` and the prismatic ones unchanged."""
    kinds = _joint_kinds(periodic, q.shape[-1])
    if kinds is True:
        return wrap_angle(q)
    if kinds is False:
        return q
    xp = array_module(q)
    mask = np.array(periodic) if xp is np else torch.tensor(periodic, device=q.device)
    return xp.where(mask, wrap_angle(q), q)


def _mm(a: Array, b: Array) -> Array:
    """``a @ b`` (batched); over a contracted dimension of 1 (one joint, one action) the broadcast
    product, the same value, costs a fraction of a batched matrix product of 1 x 1 matrices."""
    return a * b if a.shape[-1] == 1 else a @ b


def _mass_matrix(xp, j: Array, eps: float) -> Array:
    """``D = J^T J + eps I``: ``J (B, n, n)`` -> ``(B, n, n)``."""
    return _mm(j.swapaxes(-1, -2), j) + eps * _eye(xp, j.shape[-1], j)


def _inertia(xp, j: Array, dj: Array, eps: float) -> tuple[Array, Array]:
    """``D (B, n, n)`` and ``dD/dq (n, B, n, n)`` ``[k, b, i, j] = dD_ij/dq_k`` from ``J (B, n, n)`` and
    ``dJ/dq (n, B, n, n)``."""
    jtdj = _mm(j.swapaxes(-1, -2), dj)
    return _mass_matrix(xp, j, eps), jtdj + jtdj.swapaxes(-1, -2)


def _accelerations(xp, d: Array, dd: Array, dv: Array, tau: Array | None, qd: Array) -> Array:
    """``q_ddot = -D^-1 (C + dV/dq - tau)``: ``D (B, n, n)``, ``dD/dq (n, B, n, n)`` ``[k, b, i, j] =
    dD_ij/dq_k``, ``dV/dq (B, n)``, ``tau (B, n)`` or None, ``q_dot (B, n)`` -> ``(B, n)``.

    ``C_k = sum_ij dD_kj/dq_i qd_i qd_j - 1/2 sum_ij dD_ij/dq_k qd_i qd_j``: with ``G_k = dD/dq_k qd``
    the first sum is ``sum_i qd_i G_i`` and the second ``qd . G_k``.
    """
    g = _mm(dd, qd[:, :, None]).swapaxes(0, 1)[..., 0]  # (B, n, n): [b, k, i] = sum_j dD_ij/dq_k qd_j
    first = _mm(qd[:, None, :], g)[:, 0]  # (B, n): sum_k qd_k G_k
    second = 0.5 * _mm(g, qd[:, :, None])[..., 0]  # (B, n): qd . G_k
    rhs = dv + first - second
    if tau is not None:
        rhs = rhs - tau
    return -_solve(xp, d, rhs)


def _one_joint(j, dj, dv, tau, qd, eps: float):
    """:func:`_accelerations` for one joint, in plain arithmetic on floats or ``(B,)`` arrays alike
    (as :func:`_solve`'s closed forms): ``D = j^2 + eps``, ``dD/dq = 2 j j'``, and the one
    Christoffel term ``c_111 = dD/dq - 1/2 dD/dq``, so ``q_ddot = -(1/2 dD/dq qd^2 + V' - tau) / D``.
    On a single dream's Python floats it costs a third of the matrix form's numpy calls."""
    rhs = j * dj * (qd * qd) + dv  # 1/2 (2 j j') qd^2 + V'
    if tau is not None:
        rhs = rhs - tau
    return -rhs / (j * j + eps)


class _Nets(NamedTuple):
    """The learned networks of a :class:`LagrangianDynamics` in one namespace's layout.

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


def _learned_field(nets: _Nets, xp, z: Array, u: Array | None) -> Array:
    """``dz/dt`` of the learned networks: ``z (B, 2n)``, ``u (B, m)`` -> ``(B, 2n)``."""
    n, m, b = nets.n, nets.m, z.shape[0]
    q, qd = z[:, :n], z[:, n:]
    x, dx = _features(xp, q, nets.periodic)
    if nets.stacked is not None:
        y, dy = forward_mode(xp, nets.stacked, x, dx)  # (3, B, out), (3, n B, out): J, V, B
        j, dj, dv, bq = y[0, :, : n * n], dy[0, :, : n * n], dy[1, :, 0], y[2, :, : n * m]
    else:
        j, dj = forward_mode(xp, nets.inertia, x, dx)
        dv = forward_mode(xp, nets.potential, x, dx)[1][:, 0]
        bq = forward_values(xp, nets.forces, x) if m else None
    if nets.force_mask is not None:
        bq = bq * nets.force_mask
    if n == 1:
        return _one_joint_field(xp, nets, z, u, j, dj, dv, bq)
    d, dd = _inertia(xp, j.reshape(b, n, n), dj.reshape(n, b, n, n), nets.eps)
    tau = _mm(bq.reshape(b, n, m), u[:, :, None])[..., 0] if u is not None and m else None
    qdd = _accelerations(xp, d, dd, dv.reshape(n, b).T, tau, qd)
    return xp.concatenate([qd, qdd], axis=-1)


def _one_joint_field(xp, nets: _Nets, z: Array, u: Array | None, j, dj, dv, bq) -> Array:
    """:func:`_learned_field`'s last part for one joint: Python floats for a numpy batch of one, else
    the columns ``(B,)``."""
    m = nets.m
    if isinstance(z, np.ndarray) and z.shape[0] == 1:
        (j,), (dj,), (dv,), qd = j[0].tolist(), dj[0].tolist(), dv.tolist(), float(z[0, 1])
        b, uu = bq[0].tolist() if m and u is not None else None, u[0].tolist() if m and u is not None else None
        tau = sum(b[i] * uu[i] for i in range(m)) if b is not None else None
        return np.array([[qd, _one_joint(j, dj, dv, tau, qd, nets.eps)]], dtype=z.dtype)
    qd = z[:, 1]
    tau = (bq * u).sum(-1) if m and u is not None else None
    qdd = _one_joint(j[:, 0], dj[:, 0], dv, tau, qd, nets.eps)
    return xp.stack([qd, qdd], axis=-1)


def _torch_layers(net: JacobianMLP) -> tuple[tuple[Tensor, Tensor], ...]:
    return tuple((lin.weight, lin.bias) for lin in net._layers)


def _stack_numpy(nets: list[JacobianMLP]) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Networks of one shape as one numpy stack: per layer ``(K, in, out)`` weights and ``(K, 1, out)``
    biases, the last layers' outputs zero-padded to the widest."""
    last = len(nets[0]._layers) - 1
    width = max(net._layers[-1].out_features for net in nets)
    layers = []
    for i in range(last + 1):
        ws = [net._layers[i].weight.detach().numpy().T for net in nets]
        bs = [net._layers[i].bias.detach().numpy() for net in nets]
        if i == last:
            ws = [np.pad(w, ((0, 0), (0, width - w.shape[1]))) for w in ws]
            bs = [np.pad(b, (0, width - b.shape[0])) for b in bs]
        layers.append((np.stack(ws), np.stack(bs)[:, None, :]))
    return tuple(layers)


class JacobianMLP(nn.Module):
    """A tanh MLP that returns its output and the output's Jacobian w.r.t. the input.

    Args:
        in_dim, out_dim: input and output sizes.
        hidden: width of the hidden layers.
        layers: number of linear layers (the paper's "3 layers": 2 hidden + output).
    """

    def __init__(self, in_dim: int, out_dim: int, *, hidden: int = 200, layers: int = 3) -> None:
        super().__init__()
        dims = [in_dim] + [hidden] * (layers - 1) + [out_dim]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))
        # The same modules as a plain tuple: slicing a ModuleList builds a new one per call, which
        # costs more than the arithmetic for the batch of one a single dream steps.
        self._layers = tuple(self.linears)  # a tuple is not registered: no new state_dict keys

    def forward(self, x: Tensor) -> Tensor:
        for lin in self._layers[:-1]:
            x = torch.tanh(lin(x))
        return self._layers[-1](x)

    def with_jacobian(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``x (B, in)`` -> ``y (B, out)``, ``dy/dx (B, out, in)`` (forward mode, :func:`forward_mode`)."""
        b, n = x.shape
        dx = torch.eye(n, dtype=x.dtype, device=x.device)[:, None, :].expand(n, b, n).reshape(n * b, n)
        y, dy = forward_mode(torch, _torch_layers(self), x, dx)
        return y, dy.view(n, b, -1).permute(1, 2, 0)


def wrap_angle(x: Array) -> Array:
    """Angles (rad) mapped to ``[-pi, pi)``; differentiable (slope 1) away from the cut.

    Python's ``%`` is ``torch.remainder`` on tensors and ``numpy.remainder`` on arrays.
    """
    return (x + math.pi) % (2 * math.pi) - math.pi


def _net_of_q(net: JacobianMLP, q: Tensor, periodic: Periodic) -> tuple[Tensor, Tensor]:
    """``net`` of :func:`configuration_features` of ``q``, and its Jacobian w.r.t. ``q``: ``(B, out)``,
    ``(B, out, n)``."""
    b, n = q.shape
    y, dy = forward_mode(torch, _torch_layers(net), *_features(torch, q, periodic))
    return y, dy.view(n, b, -1).permute(1, 2, 0)


class LearnedInertia(nn.Module):
    """``D(q) = J(q)^T J(q) + lambda I`` with ``J`` a tanh MLP; ``lambda = q_dim`` (the paper's).

    Symmetric positive definite by construction, with eigenvalues ``>= lambda``. The network
    reads :func:`configuration_features` of ``q``: with ``periodic`` True for a joint (revolute)
    ``(cos q_k, sin q_k)``, so ``D`` is periodic in that angle; False (prismatic) ``q_k`` itself.
    ``periodic`` is one bool for every joint or a tuple of one per joint.
    """

    def __init__(self, q_dim: int, *, hidden: int = 200, eps: float | None = None, periodic: Periodic = False) -> None:
        super().__init__()
        self.q_dim, self.periodic = q_dim, periodic
        self.eps = float(q_dim if eps is None else eps)
        self.net = JacobianMLP(feature_dim(q_dim, periodic), q_dim * q_dim, hidden=hidden)

    def forward(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``q (B, n)`` -> ``D (B, n, n)``, ``dD/dq (B, n, n, n)`` indexed ``[b, i, j, k] = dD_ij/dq_k``."""
        n, b = self.q_dim, q.shape[0]
        flat, dflat = _net_of_q(self.net, q, self.periodic)  # (B, n n), (B, n n, n)
        d, dd = _inertia(torch, flat.view(b, n, n), dflat.permute(2, 0, 1).reshape(n, b, n, n), self.eps)
        return d, dd.permute(1, 2, 3, 0)


class LearnedPotential(nn.Module):
    """``V(q)``, a scalar tanh MLP of :func:`configuration_features` of ``q`` (see :class:`LearnedInertia`)."""

    def __init__(self, q_dim: int, *, hidden: int = 200, periodic: Periodic = False) -> None:
        super().__init__()
        self.periodic = periodic
        self.net = JacobianMLP(feature_dim(q_dim, periodic), 1, hidden=hidden)

    def forward(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``q (B, n)`` -> ``V (B,)``, ``dV/dq (B, n)``."""
        v, dv = _net_of_q(self.net, q, self.periodic)
        return v[:, 0], dv[:, 0, :]


class ControlAffineForces(nn.Module):
    """Generalized forces ``tau = B(q) u``, exact for fully or under-actuated rigid bodies.

    ``mask`` (``(n, m)``, optional): a constant factor on each entry of the network's ``B``. Zero holds
    an entry at zero (an input that drives only some joints, as the cartpole's force pushes only the
    cart); a factor above 1 sets the learned Lagrangian's scale (see ``ModelConfig.force_scale``).
    Without it every entry is the network's output.
    """

    def __init__(self, q_dim: int, action_dim: int, *, hidden: int = 200, periodic: Periodic = False,
                 mask: np.ndarray | None = None) -> None:
        super().__init__()
        self.q_dim, self.action_dim, self.periodic = q_dim, action_dim, periodic
        self.net = JacobianMLP(feature_dim(q_dim, periodic), q_dim * action_dim, hidden=hidden)
        if mask is not None and np.shape(mask) != (q_dim, action_dim):
            raise ValueError(f"the forces mask must have shape (q_dim, action_dim) = {(q_dim, action_dim)}, "
                             f"got {np.shape(mask)}")
        flat = None if mask is None else torch.as_tensor(np.asarray(mask, dtype=np.float32).reshape(-1))
        self.register_buffer("mask", flat, persistent=False)  # not in the state dict: the config rebuilds it

    def forward(self, q: Tensor, u: Tensor) -> Tensor:
        """``q (B, n)``, ``u (B, m)`` -> ``tau (B, n)``."""
        b = self.net(configuration_features(q, self.periodic))
        if self.mask is not None:
            b = b * self.mask
        return torch.matmul(b.view(-1, self.q_dim, self.action_dim), u.unsqueeze(-1)).squeeze(-1)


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


def _find_learned(inertia, potential, forces, given_forces) -> list[JacobianMLP] | None:
    """``[J, V(, B)]`` networks if the modules are the learned classes, periodic alike, of one shape."""
    if type(inertia) is not LearnedInertia or type(potential) is not LearnedPotential or given_forces is not None:
        return None
    nets, periodic = [inertia.net, potential.net], {inertia.periodic, potential.periodic}
    if forces is not None:
        if type(forces) is not ControlAffineForces:
            return None
        nets.append(forces.net)
        periodic.add(forces.periodic)
    if len(periodic) > 1 or len({tuple(lin.in_features for lin in net._layers) for net in nets}) > 1:
        return None
    return nets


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
    ) -> None:
        super().__init__()
        self.q_dim, self.action_dim = q_dim, action_dim
        self.inertia: InertiaFn = (
            LearnedInertia(q_dim, hidden=hidden, periodic=periodic, eps=inertia_floor) if inertia is None
            else _autograd_inertia(inertia)
        )
        self.potential: PotentialFn = (
            LearnedPotential(q_dim, hidden=hidden, periodic=periodic)
            if potential is None
            else _autograd_potential(potential)
        )
        if forces is not None:
            self.forces: ForcesFn | None = forces
        elif action_dim > 0:
            self.forces = ControlAffineForces(q_dim, action_dim, hidden=hidden, periodic=periodic, mask=force_mask)
        else:
            self.forces = None
        self._found: tuple[tuple, Any] = ((None,) * 4, None)  # (modules, _learned's answer)

    def forward(self, z: Tensor, u: Tensor | None = None) -> Tensor:
        """``dz/dt`` for ``z = (q, q_dot)``: ``z (B, 2n)``, ``u (B, m)`` -> ``(B, 2n)``."""
        return self.vector_field(array_module(z))(z, u)

    def vector_field(self, xp=torch) -> VectorField:
        """``dz/dt`` as a function ``f(z, u)`` of ``xp`` arrays, the weights gathered once (an integrator
        calls it several times per step).

        Learned ``D``, ``V`` and ``B`` run as described in :class:`_Nets`; ``xp=numpy`` (inference
        on small batches) uses numpy copies of the weights, rebuilt whenever the weights change.
        """
        nets = self._nets(xp)
        if nets is not None:
            return partial(_learned_field, nets, xp)
        if xp is np:
            raise TypeError("a LagrangianDynamics with given D, V or forces functions runs on torch tensors only")
        return self._given_field

    def _given_field(self, z: Tensor, u: Tensor | None) -> Tensor:
        n = self.q_dim
        q, qd = z[:, :n], z[:, n:]
        d, dd = self.inertia(q)  # (B, n, n), (B, n, n, n) [b, i, j, k] = dD_ij/dq_k
        _, dv = self.potential(q)
        tau = self.forces(q, u) if u is not None and self.forces is not None else None
        qdd = _accelerations(torch, d, dd.permute(3, 0, 1, 2), dv, tau, qd)
        return torch.cat([qd, qdd], dim=-1)

    def _learned(self) -> tuple[list[JacobianMLP], tuple[Tensor, ...]] | None:
        """The J, V (and B) networks and their parameters, if all are learned ones of one shape and
        input; else None. Remembered until a module is replaced."""
        mods = self._modules
        key = (mods.get("inertia"), mods.get("potential"), mods.get("forces"), self.__dict__.get("forces"))
        if not all(a is b for a, b in zip(self._found[0], key, strict=True)):
            found = _find_learned(*key)
            self._found = (key, found and (found, tuple(p for net in found for p in net.parameters())))
        return self._found[1]

    @property
    def supports_numpy(self) -> bool:
        """Whether the numpy path can run: ``D``, ``V`` and ``B`` are all learned networks (given
        functions, such as the analytic ones of the tests, are torch-only)."""
        return self._learned() is not None

    def _nets(self, xp) -> _Nets | None:
        learned = self._learned()
        if learned is None:
            return None
        nets, params = learned
        if xp is torch:
            return self._shape(xp)._replace(inertia=_torch_layers(nets[0]), potential=_torch_layers(nets[1]),
                                            forces=_torch_layers(nets[2]) if len(nets) > 2 else ())
        return derived(self, "numpy", params, lambda: self._shape(xp)._replace(stacked=_stack_numpy(nets)))

    def _shape(self, xp) -> _Nets:
        m = self.forces.action_dim if self.forces is not None else 0
        mask = self.forces.mask if m else None
        if mask is not None and xp is np:
            mask = mask.cpu().numpy()
        return _Nets(self.q_dim, m, self.inertia.eps, self.inertia.periodic, force_mask=mask)

    def energy(self, z: Array) -> Array:
        """Total energy ``1/2 q_dot^T D q_dot + V``: ``(B, 2n)`` -> ``(B,)``."""
        n, b = self.q_dim, z.shape[0]
        q, qd = z[:, :n], z[:, n:]
        xp = array_module(z)
        nets = self._nets(xp)
        if nets is None:
            d, _ = self.inertia(q)
            v, _ = self.potential(q)
        else:
            x = _features(xp, q, nets.periodic)[0]
            if nets.stacked is not None:
                y = forward_values(xp, nets.stacked, x)
                j, v = y[0, :, : n * n], y[1, :, 0]
            else:
                j, v = forward_values(xp, nets.inertia, x), forward_values(xp, nets.potential, x)[:, 0]
            d = _mass_matrix(xp, j.reshape(b, n, n), nets.eps)
        return 0.5 * (qd[:, None, :] @ d @ qd[:, :, None])[:, 0, 0] + v

    def step(self, z: Tensor, u: Tensor | None, dt: float, *, method: str = "euler") -> Tensor:
        """Advance ``z`` by ``dt`` with ``u`` held; see :func:`integrate`."""
        return integrate(self, z, u, dt, method=method)


def _solve(xp, d: Array, rhs: Array) -> Array:
    """``D^-1 rhs`` for a batch of SPD ``D (B, n, n)``: closed form for n <= 2 (one and two joints),
    where a batched LAPACK call costs far more than the arithmetic."""
    n = d.shape[-1]
    if n == 1:
        return rhs / d[:, 0]
    if n == 2:
        a, b, b2, c = d[:, 0, 0], d[:, 0, 1], d[:, 1, 0], d[:, 1, 1]
        det = a * c - b * b2
        x0 = (c * rhs[:, 0] - b * rhs[:, 1]) / det
        x1 = (a * rhs[:, 1] - b2 * rhs[:, 0]) / det
        return xp.stack([x0, x1], axis=-1)
    return xp.linalg.solve(d, rhs[..., None])[..., 0]


def _euler(f, z, u, dt):
    return z + dt * f(z, u)


def _semi_implicit(f, z, u, dt):
    n = z.shape[-1] // 2
    qdd = f(z, u)[:, n:]
    qd = z[:, n:] + dt * qdd
    return array_module(z).concatenate([z[:, :n] + dt * qd, qd], axis=-1)


def _rk4(f, z, u, dt):
    k1 = f(z, u)
    k2 = f(z + 0.5 * dt * k1, u)
    k3 = f(z + 0.5 * dt * k2, u)
    k4 = f(z + dt * k3, u)
    return z + (dt / 6.0) * (k1 + 2 * (k2 + k3) + k4)


#: Latent integrators by name: the paper's explicit Euler, semi-implicit Euler, RK4. (Semi-implicit
#: Euler is symplectic only for separable Hamiltonians; with a q-dependent D(q) it is not.)
INTEGRATORS = {"euler": _euler, "semi_implicit": _semi_implicit, "rk4": _rk4}


def integrate(f: Callable[[Array, Array | None], Array], z: Array, u: Array | None, dt: float, *, method: str) -> Array:
    """One step of ``dz/dt = f(z, u)`` with the integrator ``method`` (a key of ``INTEGRATORS``).

    The integrators are plain arithmetic: ``z`` may be a tensor or (with a numpy ``f``) an array.
    A :class:`LagrangianDynamics` ``f`` gathers its weights once per step.
    """
    try:
        stepper = INTEGRATORS[method]
    except KeyError:
        raise ValueError(f"unknown integrator {method!r}; expected one of {sorted(INTEGRATORS)}") from None
    if isinstance(f, LagrangianDynamics):
        f = f.vector_field(array_module(z))
    return stepper(f, z, u, dt)
