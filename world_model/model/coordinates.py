"""A configuration ``q`` of revolute and prismatic joints as the networks read it, and wrapped.

A revolute joint's coordinate is an angle: the networks read ``(cos q, sin q)`` of it (so what they
compute is periodic in it) and differences of it are wrapped to ``[-pi, pi)``. A prismatic joint's
is a position, read as it is and never wrapped. Every function here runs on torch tensors and on
numpy arrays alike.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from world_model.model.arrays import Array, array_module, eye

__all__ = ["Periodic", "feature_dim", "configuration_features", "features_and_derivatives", "held_fixed",
           "wrap_angle", "wrap_joints"]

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


def _kept(xp, n: int, cyclic: tuple[int, ...], like: Array) -> Array:
    """``(n,)``: 0 for the joints ``cyclic``, 1 for the others, in ``like``'s namespace and dtype."""
    return 1 - eye(xp, n, like)[list(cyclic)].sum(0)


def held_fixed(q: Array, cyclic: tuple[int, ...]) -> Array:
    """``q (..., n)`` with the joints ``cyclic`` held at 0: what networks that must not depend on
    them read (see :func:`features_and_derivatives`); ``q`` itself when ``cyclic`` is empty."""
    if not cyclic:
        return q
    return q * _kept(array_module(q), q.shape[-1], cyclic, q)


def configuration_features(q: Array, periodic: Periodic, cyclic: tuple[int, ...] = ()) -> Array:
    """What the networks read of a configuration ``q (..., n)``: the prismatic coordinates as they
    are, then ``cos`` and ``sin`` of the revolute ones (``(cos q, sin q)`` when every joint is
    revolute, ``q`` when none is); ``(..., feature_dim)``. The joints ``cyclic`` are read as if at 0
    (:func:`held_fixed`): what is computed of the features does not depend on them."""
    q = held_fixed(q, cyclic)
    xp = array_module(q)
    kinds = _joint_kinds(periodic, q.shape[-1])
    if kinds is True:
        return xp.concatenate([xp.cos(q), xp.sin(q)], axis=-1)
    if kinds is False:
        return q
    prismatic, revolute = kinds
    ang = q[..., list(revolute)]
    return xp.concatenate([q[..., list(prismatic)], xp.cos(ang), xp.sin(ang)], axis=-1)


def features_and_derivatives(xp, q: Array, periodic: Periodic,
                             cyclic: tuple[int, ...] = ()) -> tuple[Array, Array]:
    """The networks' input ``x (B, in)`` of ``q (B, n)`` and its derivatives ``dx/dq_k (n B, in)``
    (rows as :func:`~world_model.model.jacobian_mlp.forward_mode`'s): ``(cos q, sin q)`` with
    ``(-sin q_k e_k, cos q_k e_k)`` if every joint is ``periodic``, ``q`` with ``e_k`` if none is,
    else the prismatic coordinates then ``cos`` and ``sin`` of the revolute ones (see
    :func:`configuration_features`). The joints ``cyclic`` are read as if at 0, and their rows of
    the derivatives are 0: a network of ``x`` is constant along them."""
    if cyclic:
        b, n = q.shape
        keep = _kept(xp, n, cyclic, q)
        x, dx = features_and_derivatives(xp, q * keep, periodic)
        return x, (dx.reshape(n, b, -1) * keep[:, None, None]).reshape(n * b, -1)
    b, n = q.shape
    kinds = _joint_kinds(periodic, n)
    if kinds is False:
        return q, xp.broadcast_to(eye(xp, n, q)[:, None, :], (n, b, n)).reshape(n * b, n)
    if kinds is not True:
        return _mixed_features(xp, q, *kinds)
    c, s = xp.cos(q), xp.sin(q)
    if n == 1:  # e_1 = 1 (one call less on the single dream's path)
        return xp.concatenate([c, s], axis=-1), xp.concatenate([-s, c], axis=-1)
    e = eye(xp, n, q)[:, None, :]
    return xp.concatenate([c, s], axis=-1), xp.concatenate([-s * e, c * e], axis=-1).reshape(n * b, 2 * n)


def _mixed_features(xp, q: Array, prismatic: tuple[int, ...], revolute: tuple[int, ...]) -> tuple[Array, Array]:
    """:func:`features_and_derivatives` of a chain with both kinds of joint."""
    b, n = q.shape
    ident = eye(xp, n, q)
    pos, ang = q[:, list(prismatic)], q[:, list(revolute)]
    c, s = xp.cos(ang), xp.sin(ang)
    e_p, e_r = ident[:, list(prismatic)][:, None, :], ident[:, list(revolute)][:, None, :]  # (n, 1, n_p), (n, 1, n_r)
    dpos = xp.broadcast_to(e_p, (n, b, len(prismatic)))
    dx = xp.concatenate([dpos, -s[None] * e_r, c[None] * e_r], axis=-1).reshape(n * b, -1)
    return xp.concatenate([pos, c, s], axis=-1), dx


def wrap_angle(x: Array) -> Array:
    """Angles (rad) mapped to ``[-pi, pi)``; differentiable (slope 1) away from the cut.

    Python's ``%`` is ``torch.remainder`` on tensors and ``numpy.remainder`` on arrays.
    """
    return (x + math.pi) % (2 * math.pi) - math.pi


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
