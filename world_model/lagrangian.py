"""Euler-Lagrange dynamics of a learned (or given) Lagrangian ``L = 1/2 q_dot^T D(q) q_dot - V(q)``.

The accelerations are the paper's

    q_ddot = -D(q)^-1 (C(q, q_dot) + g(q) - tau),
    C_k = sum_ij c_ijk q_dot_i q_dot_j,  c_ijk = dD_kj/dq_i - 1/2 dD_ij/dq_k,  g = dV/dq.

The derivatives ``dD/dq`` and ``dV/dq`` are needed inside the training graph. Instead of
nested autograd (a double backward per step), the MLPs here carry their input Jacobian
forward alongside their value (:class:`JacobianMLP`): for a tanh network that is a few
extra matmuls, and the training backward pass is a single ordinary one.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

__all__ = [
    "JacobianMLP",
    "LearnedInertia",
    "LearnedPotential",
    "ControlAffineForces",
    "LagrangianDynamics",
    "wrap_angle",
    "INTEGRATORS",
    "integrate",
]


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
        """``x (B, in)`` -> ``y (B, out)``, ``dy/dx (B, out, in)``.

        The Jacobian is carried transposed, ``(B, in, width)``, so that each layer is one
        ``(B * in, width) @ (width, width')`` matmul (forward-mode differentiation by hand).
        """
        h = x
        jac_t: Tensor | None = None  # (B, in, width) = (dh/dx)^T
        for lin in self._layers[:-1]:
            h = torch.tanh(lin(h))
            w_t = lin.weight.t() if jac_t is None else torch.matmul(jac_t, lin.weight.t())
            jac_t = w_t * (1 - h * h).unsqueeze(-2)
        last = self._layers[-1]
        y = last(h)
        if jac_t is None:
            return y, last.weight.expand(x.shape[0], -1, -1)
        return y, torch.matmul(jac_t, last.weight.t()).transpose(1, 2)


def wrap_angle(x: Tensor) -> Tensor:
    """Angles (rad) mapped to ``[-pi, pi)``; differentiable (slope 1) away from the cut."""
    return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


def _net_of_q(net: JacobianMLP, q: Tensor, periodic: bool) -> tuple[Tensor, Tensor]:
    """``net(q)`` (or ``net(cos q, sin q)``) and its Jacobian w.r.t. ``q``: ``(B, out)``, ``(B, out, n)``."""
    if not periodic:
        return net.with_jacobian(q)
    c, s = torch.cos(q), torch.sin(q)
    y, jac = net.with_jacobian(torch.cat([c, s], dim=-1))  # jac (B, out, 2n)
    n = q.shape[-1]
    # chain rule: d/dq_i = -sin q_i d/dcos_i + cos q_i d/dsin_i
    return y, jac[..., :n] * (-s).unsqueeze(1) + jac[..., n:] * c.unsqueeze(1)


class LearnedInertia(nn.Module):
    """``D(q) = J(q)^T J(q) + lambda I`` with ``J`` a tanh MLP; ``lambda = q_dim`` (the paper's).

    Symmetric positive definite by construction, with eigenvalues ``>= lambda``. With
    ``periodic=True`` the network reads ``(cos q, sin q)``, so ``D`` is periodic in each angle.
    """

    def __init__(self, q_dim: int, *, hidden: int = 200, eps: float | None = None, periodic: bool = False) -> None:
        super().__init__()
        self.q_dim, self.periodic = q_dim, periodic
        self.eps = float(q_dim if eps is None else eps)
        self.net = JacobianMLP(q_dim * (2 if periodic else 1), q_dim * q_dim, hidden=hidden)

    def forward(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``q (B, n)`` -> ``D (B, n, n)``, ``dD/dq (B, n, n, n)`` indexed ``[b, i, j, k] = dD_ij/dq_k``."""
        n = self.q_dim
        flat, dflat = _net_of_q(self.net, q, self.periodic)
        j = flat.view(-1, n, n)
        dj = dflat.view(-1, n, n, n)  # [b, a, j, k] = dJ_aj / dq_k
        d = torch.matmul(j.transpose(1, 2), j) + self.eps * torch.eye(n, dtype=q.dtype, device=q.device)
        jtdj = torch.einsum("bai,bajk->bijk", j, dj)
        return d, jtdj + jtdj.transpose(1, 2)


class LearnedPotential(nn.Module):
    """``V(q)``, a scalar tanh MLP (of ``(cos q, sin q)`` with ``periodic=True``)."""

    def __init__(self, q_dim: int, *, hidden: int = 200, periodic: bool = False) -> None:
        super().__init__()
        self.periodic = periodic
        self.net = JacobianMLP(q_dim * (2 if periodic else 1), 1, hidden=hidden)

    def forward(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``q (B, n)`` -> ``V (B,)``, ``dV/dq (B, n)``."""
        v, dv = _net_of_q(self.net, q, self.periodic)
        return v[:, 0], dv[:, 0, :]


class ControlAffineForces(nn.Module):
    """Generalized forces ``tau = B(q) u``, exact for fully or under-actuated rigid bodies."""

    def __init__(self, q_dim: int, action_dim: int, *, hidden: int = 200, periodic: bool = False) -> None:
        super().__init__()
        self.q_dim, self.action_dim, self.periodic = q_dim, action_dim, periodic
        self.net = JacobianMLP(q_dim * (2 if periodic else 1), q_dim * action_dim, hidden=hidden)

    def forward(self, q: Tensor, u: Tensor) -> Tensor:
        """``q (B, n)``, ``u (B, m)`` -> ``tau (B, n)``."""
        x = torch.cat([torch.cos(q), torch.sin(q)], dim=-1) if self.periodic else q
        b = self.net(x).view(-1, self.q_dim, self.action_dim)
        return torch.matmul(b, u.unsqueeze(-1)).squeeze(-1)


InertiaFn = Callable[[Tensor], tuple[Tensor, Tensor]]
PotentialFn = Callable[[Tensor], tuple[Tensor, Tensor]]
ForcesFn = Callable[[Tensor, Tensor], Tensor]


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
        periodic: the learned networks read ``(cos q, sin q)`` (``q`` are joint angles).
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
        periodic: bool = False,
    ) -> None:
        super().__init__()
        self.q_dim, self.action_dim = q_dim, action_dim
        self.inertia: InertiaFn = (
            LearnedInertia(q_dim, hidden=hidden, periodic=periodic) if inertia is None else _autograd_inertia(inertia)
        )
        self.potential: PotentialFn = (
            LearnedPotential(q_dim, hidden=hidden, periodic=periodic)
            if potential is None
            else _autograd_potential(potential)
        )
        if forces is not None:
            self.forces: ForcesFn | None = forces
        elif action_dim > 0:
            self.forces = ControlAffineForces(q_dim, action_dim, hidden=hidden, periodic=periodic)
        else:
            self.forces = None

    def forward(self, z: Tensor, u: Tensor | None = None) -> Tensor:
        """``dz/dt`` for ``z = (q, q_dot)``: ``z (B, 2n)``, ``u (B, m)`` -> ``(B, 2n)``."""
        n = self.q_dim
        q, qd = z[:, :n], z[:, n:]
        d, dd = self.inertia(q)  # (B, n, n), (B, n, n, n) [b, i, j, k] = dD_ij/dq_k
        _, dv = self.potential(q)
        # C_k = sum_ij dD_kj/dq_i qd_i qd_j - 1/2 sum_ij dD_ij/dq_k qd_i qd_j
        d_dot = torch.einsum("bkji,bi->bkj", dd, qd)  # dD/dt
        first = torch.matmul(d_dot, qd.unsqueeze(-1)).squeeze(-1)
        second = 0.5 * torch.einsum("bijk,bi,bj->bk", dd, qd, qd)
        rhs = dv + first - second
        if u is not None and self.forces is not None:
            rhs = rhs - self.forces(q, u)
        qdd = -_solve(d, rhs)
        return torch.cat([qd, qdd], dim=-1)

    def energy(self, z: Tensor) -> Tensor:
        """Total energy ``1/2 q_dot^T D q_dot + V``: ``(B, 2n)`` -> ``(B,)``."""
        n = self.q_dim
        q, qd = z[:, :n], z[:, n:]
        d, _ = self.inertia(q)
        v, _ = self.potential(q)
        return 0.5 * torch.einsum("bi,bij,bj->b", qd, d, qd) + v

    def step(self, z: Tensor, u: Tensor | None, dt: float, *, method: str = "euler") -> Tensor:
        """Advance ``z`` by ``dt`` with ``u`` held; see :func:`integrate`."""
        return integrate(self, z, u, dt, method=method)


def _solve(d: Tensor, rhs: Tensor) -> Tensor:
    """``D^-1 rhs`` for a batch of SPD ``D (B, n, n)``: closed form for n <= 2 (one and two joints),
    where a batched LAPACK call costs far more than the arithmetic."""
    n = d.shape[-1]
    if n == 1:
        return rhs / d[:, 0]
    if n == 2:
        a, b, c = d[:, 0, 0], d[:, 0, 1], d[:, 1, 1]
        det = a * c - b * d[:, 1, 0]
        x0 = (c * rhs[:, 0] - b * rhs[:, 1]) / det
        x1 = (a * rhs[:, 1] - d[:, 1, 0] * rhs[:, 0]) / det
        return torch.stack([x0, x1], dim=-1)
    return torch.linalg.solve(d, rhs)


def _euler(f, z, u, dt):
    return z + dt * f(z, u)


def _semi_implicit(f, z, u, dt):
    n = z.shape[-1] // 2
    qdd = f(z, u)[:, n:]
    qd = z[:, n:] + dt * qdd
    return torch.cat([z[:, :n] + dt * qd, qd], dim=-1)


def _rk4(f, z, u, dt):
    k1 = f(z, u)
    k2 = f(z + 0.5 * dt * k1, u)
    k3 = f(z + 0.5 * dt * k2, u)
    k4 = f(z + dt * k3, u)
    return z + (dt / 6.0) * (k1 + 2 * (k2 + k3) + k4)


#: Latent integrators by name: the paper's explicit Euler, semi-implicit Euler, RK4. (Semi-implicit
#: Euler is symplectic only for separable Hamiltonians; with a q-dependent D(q) it is not.)
INTEGRATORS = {"euler": _euler, "semi_implicit": _semi_implicit, "rk4": _rk4}


def integrate(
    f: Callable[[Tensor, Tensor | None], Tensor], z: Tensor, u: Tensor | None, dt: float, *, method: str
) -> Tensor:
    """One step of ``dz/dt = f(z, u)`` with the integrator ``method`` (a key of ``INTEGRATORS``)."""
    try:
        stepper = INTEGRATORS[method]
    except KeyError:
        raise ValueError(f"unknown integrator {method!r}; expected one of {sorted(INTEGRATORS)}") from None
    return stepper(f, z, u, dt)
