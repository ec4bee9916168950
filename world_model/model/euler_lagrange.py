"""The Euler-Lagrange equations of ``L = 1/2 q_dot^T D(q) q_dot - V(q)`` solved for the accelerations:

    q_ddot = -D(q)^-1 (C(q, q_dot) + g(q) - tau),
    C_k = sum_ij c_ijk q_dot_i q_dot_j,  c_ijk = dD_kj/dq_i - 1/2 dD_ij/dq_k,  g = dV/dq,

from ``D``, ``dD/dq``, ``dV/dq`` and ``tau`` however they were found (learned networks, given
functions), and the learned ``D = J^T J + eps I`` from the network ``J``. Plain arithmetic on torch
tensors and numpy arrays alike (``xp`` names the namespace).
"""

from __future__ import annotations

from world_model.model.arrays import Array, eye, matmul

__all__ = ["mass_matrix", "mass_matrix_and_derivatives", "accelerations", "one_joint_acceleration", "solve_spd"]


def mass_matrix(xp, j: Array, eps: float) -> Array:
    """``D = J^T J + eps I``: ``J (B, n, n)`` -> ``(B, n, n)``."""
    return matmul(j.swapaxes(-1, -2), j) + eps * eye(xp, j.shape[-1], j)


def mass_matrix_and_derivatives(xp, j: Array, dj: Array, eps: float) -> tuple[Array, Array]:
    """``D (B, n, n)`` and ``dD/dq (n, B, n, n)`` ``[k, b, i, j] = dD_ij/dq_k`` from ``J (B, n, n)`` and
    ``dJ/dq (n, B, n, n)``."""
    jtdj = matmul(j.swapaxes(-1, -2), dj)
    return mass_matrix(xp, j, eps), jtdj + jtdj.swapaxes(-1, -2)


def accelerations(xp, d: Array, dd: Array, dv: Array, tau: Array | None, qd: Array) -> Array:
    """``q_ddot = -D^-1 (C + dV/dq - tau)``: ``D (B, n, n)``, ``dD/dq (n, B, n, n)`` ``[k, b, i, j] =
    dD_ij/dq_k``, ``dV/dq (B, n)``, ``tau (B, n)`` or None, ``q_dot (B, n)`` -> ``(B, n)``.

    ``C_k = sum_ij dD_kj/dq_i qd_i qd_j - 1/2 sum_ij dD_ij/dq_k qd_i qd_j``: with ``G_k = dD/dq_k qd``
    the first sum is ``sum_i qd_i G_i`` and the second ``qd . G_k``.
    """
    g = matmul(dd, qd[:, :, None]).swapaxes(0, 1)[..., 0]  # (B, n, n): [b, k, i] = sum_j dD_ij/dq_k qd_j
    first = matmul(qd[:, None, :], g)[:, 0]  # (B, n): sum_k qd_k G_k
    second = 0.5 * matmul(g, qd[:, :, None])[..., 0]  # (B, n): qd . G_k
    rhs = dv + first - second
    if tau is not None:
        rhs = rhs - tau
    return -solve_spd(xp, d, rhs)


def one_joint_acceleration(j, dj, dv, tau, qd, eps: float):
    """:func:`accelerations` for one joint, in plain arithmetic on floats or ``(B,)`` arrays alike
    (as :func:`solve_spd`'s closed forms): ``D = j^2 + eps``, ``dD/dq = 2 j j'``, and the one
    Christoffel term ``c_111 = dD/dq - 1/2 dD/dq``, so ``q_ddot = -(1/2 dD/dq qd^2 + V' - tau) / D``.
    On a single dream's Python floats it costs a third of the matrix form's numpy calls."""
    rhs = j * dj * (qd * qd) + dv  # 1/2 (2 j j') qd^2 + V'
    if tau is not None:
        rhs = rhs - tau
    return -rhs / (j * j + eps)


def solve_spd(xp, d: Array, rhs: Array) -> Array:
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
