"""Pure, batched physics of the pendulum and the acrobot.

Every function here is a pure function of ``(state, action, params)`` on numpy arrays
with any number of leading batch dimensions: no ``self``, no RNG, no clipping of the
velocities inside the integration (a learned Lagrangian could not represent it).

Conventions (as gymnasium):

* pendulum: ``state = (theta, theta_dot)``, ``theta = 0`` upright, a uniform rod of mass
  ``m`` and length ``l`` about its end: ``theta_ddot = 3 g / (2 l) sin(theta) + 3 u / (m l^2)``.
* acrobot: ``state = (theta1, theta2, theta1_dot, theta2_dot)``, ``theta1 = 0`` hanging
  down, ``theta2`` relative to the first link, the torque acts on the second joint;
  gymnasium's "book" dynamics.

Each system is written as a Lagrangian ``L = 1/2 q_dot^T D(q) q_dot - V(q)`` with public
:func:`mass_matrix`, :func:`potential` and :func:`energy` functions, so that a learned
Lagrangian can be checked against the true one.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PendulumParams",
    "AcrobotParams",
    "Params",
    "params_for",
    "derivative",
    "rk4_step",
    "rollout",
    "mass_matrix",
    "potential",
    "energy",
    "input_matrix",
    "positions",
    "pendulum_derivative",
    "acrobot_derivative",
]


def _check_positive(params: object, *names: str) -> None:
    for name in names:
        value = getattr(params, name)
        if not np.isfinite(value) or value <= 0:
            raise ValueError(
                f"{type(params).__name__}.{name} must be a finite positive number, got {value!r}"
            )


@dataclass(frozen=True)
class PendulumParams:
    """Physical constants of the pendulum (gymnasium's Pendulum-v1 defaults).

    Attributes:
        g: gravity (m/s^2).
        m: mass of the rod (kg).
        l: length of the rod (m).
        dt: control period (s); one env step integrates over ``dt`` with RK4.
        max_torque: bound of the action space (N m).
        substeps: RK4 substeps per control period (zero-order-hold action).
    """

    g: float = 10.0
    m: float = 1.0
    l: float = 1.0  # noqa: E741 - gymnasium's name
    dt: float = 0.05
    max_torque: float = 2.0
    substeps: int = 1

    def __post_init__(self) -> None:
        _check_positive(self, "g", "m", "l", "dt", "max_torque")
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"PendulumParams.substeps must be an int >= 1, got {self.substeps!r}")

    state_dim = 2
    q_dim = 1
    name = "pendulum"

    @property
    def reach(self) -> float:
        """Distance from the pivot to the farthest point of the arm (m)."""
        return self.l


@dataclass(frozen=True)
class AcrobotParams:
    """Physical constants of the acrobot (gymnasium's Acrobot-v1 "book" defaults).

    Attributes:
        m1, m2: link masses (kg).
        l1, l2: link lengths (m).
        lc1, lc2: distance from each joint to its link's centre of mass (m).
        i1, i2: moments of inertia of the links about their centre of mass (kg m^2).
        g: gravity (m/s^2).
        dt: control period (s).
        max_torque: torque of the discrete actions / bound of the continuous one (N m).
        substeps: RK4 substeps per control period (zero-order-hold action).
    """

    m1: float = 1.0
    m2: float = 1.0
    l1: float = 1.0
    l2: float = 1.0
    lc1: float = 0.5
    lc2: float = 0.5
    i1: float = 1.0
    i2: float = 1.0
    g: float = 9.8
    dt: float = 0.2
    max_torque: float = 1.0
    substeps: int = 1

    def __post_init__(self) -> None:
        _check_positive(self, "m1", "m2", "l1", "l2", "lc1", "lc2", "i1", "i2", "g", "dt", "max_torque")
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"AcrobotParams.substeps must be an int >= 1, got {self.substeps!r}")

    state_dim = 4
    q_dim = 2
    name = "acrobot"

    @property
    def reach(self) -> float:
        return self.l1 + self.l2


Params = PendulumParams | AcrobotParams


def params_for(system: str, **overrides: float) -> Params:
    """The parameters of ``system`` ("pendulum" or "acrobot") with keyword overrides.

    Raises:
        ValueError: unknown system.
        TypeError: unknown parameter name.
    """
    classes = {"pendulum": PendulumParams, "acrobot": AcrobotParams}
    if system not in classes:
        raise ValueError(f"unknown system {system!r}; expected one of {sorted(classes)}")
    cls = classes[system]
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(overrides) - known
    if unknown:
        raise TypeError(f"unknown {system} parameter(s) {sorted(unknown)}; known: {sorted(known)}")
    return cls(**overrides)


# --------------------------------------------------------------------------- Lagrangians


def mass_matrix(q: np.ndarray, params: Params) -> np.ndarray:
    """The mass (inertia) matrix ``D(q)``.

    Args:
        q: generalized coordinates, shape ``(..., q_dim)``.
        params: the system.

    Returns:
        ``(..., q_dim, q_dim)``, symmetric positive definite.
    """
    q = np.asarray(q, dtype=np.float64)
    if isinstance(params, PendulumParams):
        inertia = params.m * params.l**2 / 3.0
        return np.full(q.shape[:-1] + (1, 1), inertia)
    p = params
    c2 = np.cos(q[..., 1])
    d11 = p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2 + 2 * p.l1 * p.lc2 * c2) + p.i1 + p.i2
    d12 = p.m2 * (p.lc2**2 + p.l1 * p.lc2 * c2) + p.i2
    d22 = np.full_like(c2, p.m2 * p.lc2**2 + p.i2)
    return np.stack([np.stack([d11, d12], -1), np.stack([d12, d22], -1)], -2)


def potential(q: np.ndarray, params: Params) -> np.ndarray:
    """The potential energy ``V(q)`` (J), shape ``(...)``; zero with the arms horizontal."""
    q = np.asarray(q, dtype=np.float64)
    if isinstance(params, PendulumParams):
        return params.m * params.g * params.l / 2.0 * np.cos(q[..., 0])
    p = params
    t1, t2 = q[..., 0], q[..., 1]
    return -p.g * ((p.m1 * p.lc1 + p.m2 * p.l1) * np.cos(t1) + p.m2 * p.lc2 * np.cos(t1 + t2))


def input_matrix(q: np.ndarray, params: Params) -> np.ndarray:
    """``B(q)`` mapping the action to generalized forces, ``tau = B u``: ``(..., q_dim, 1)``."""
    q = np.asarray(q, dtype=np.float64)
    if isinstance(params, PendulumParams):
        return np.ones(q.shape[:-1] + (1, 1))
    b = np.zeros(q.shape[:-1] + (2, 1))
    b[..., 1, 0] = 1.0  # the acrobot is actuated at the elbow only
    return b


def energy(state: np.ndarray, params: Params) -> np.ndarray:
    """Total mechanical energy ``1/2 q_dot^T D q_dot + V`` (J), shape ``(...)``."""
    state = np.asarray(state, dtype=np.float64)
    n = params.q_dim
    q, qd = state[..., :n], state[..., n:]
    kinetic = 0.5 * np.einsum("...i,...ij,...j->...", qd, mass_matrix(q, params), qd)
    return kinetic + potential(q, params)


# --------------------------------------------------------------------------- dynamics


def pendulum_derivative(state: np.ndarray, torque: np.ndarray, params: PendulumParams) -> np.ndarray:
    """``d state / dt`` of the pendulum; ``state (..., 2)``, ``torque (...)`` -> ``(..., 2)``."""
    th, thd = state[..., 0], state[..., 1]
    thdd = 1.5 * params.g / params.l * np.sin(th) + 3.0 / (params.m * params.l**2) * torque
    return np.stack([thd, thdd], axis=-1)


def acrobot_derivative(state: np.ndarray, torque: np.ndarray, params: AcrobotParams) -> np.ndarray:
    """``d state / dt`` of the acrobot (book dynamics); ``state (..., 4)``, ``torque (...)``."""
    p = params
    t1, t2, d1_, d2_ = state[..., 0], state[..., 1], state[..., 2], state[..., 3]
    s2, c2 = np.sin(t2), np.cos(t2)
    h = p.m2 * p.l1 * p.lc2
    d11 = p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2 + 2 * p.l1 * p.lc2 * c2) + p.i1 + p.i2
    d12 = p.m2 * p.lc2**2 + h * c2 + p.i2
    d22 = p.m2 * p.lc2**2 + p.i2
    g1s = (p.m1 * p.lc1 + p.m2 * p.l1) * p.g * np.sin(t1)
    g2 = p.m2 * p.lc2 * p.g * np.sin(t1 + t2)
    # Coriolis/centrifugal plus gravity, per joint (the book's phi1, and phi2 + centrifugal).
    f1 = -h * s2 * (d2_ * d2_ + 2.0 * d1_ * d2_) + g1s + g2
    f2 = h * s2 * d1_ * d1_ + g2
    # Solve [[d11, d12], [d12, d22]] q_ddot = (-f1, torque - f2) in closed form.
    det = d11 * d22 - d12 * d12
    r1, r2 = -f1, torque - f2
    dd1 = (d22 * r1 - d12 * r2) / det
    dd2 = (d11 * r2 - d12 * r1) / det
    return np.stack([d1_, d2_, dd1, dd2], axis=-1)


def derivative(state: np.ndarray, torque: np.ndarray, params: Params) -> np.ndarray:
    """``d state / dt`` of either system; ``torque`` is the scalar input ``u``, shape ``(...)``."""
    if isinstance(params, PendulumParams):
        return pendulum_derivative(state, torque, params)
    return acrobot_derivative(state, torque, params)


def rk4_step(
    state: np.ndarray,
    torque: np.ndarray | float,
    params: Params,
    *,
    dt: float | None = None,
    fn: Callable[[np.ndarray, np.ndarray, Params], np.ndarray] = derivative,
) -> np.ndarray:
    """Advance ``state`` by one control period with the torque held constant (zero-order hold).

    Args:
        state: ``(..., state_dim)`` float64.
        torque: ``(...)`` or scalar, the input ``u`` held over the period.
        params: the system; ``params.substeps`` classic RK4 steps of ``dt / substeps`` are taken.
        dt: override of ``params.dt`` (negative integrates backwards in time).
        fn: the time derivative, :func:`derivative` by default.

    Returns:
        The state after ``dt``, same shape as ``state``.
    """
    dt = params.dt if dt is None else dt
    h = dt / params.substeps
    torque = np.asarray(torque, dtype=np.float64)
    for _ in range(params.substeps):
        k1 = fn(state, torque, params)
        k2 = fn(state + (0.5 * h) * k1, torque, params)
        k3 = fn(state + (0.5 * h) * k2, torque, params)
        k4 = fn(state + h * k3, torque, params)
        state = state + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    return state


def rollout(state: np.ndarray, torques: np.ndarray, params: Params) -> np.ndarray:
    """Integrate a sequence of held torques.

    Args:
        state: ``(B, state_dim)`` initial states.
        torques: ``(B, K)`` inputs, one per control period.

    Returns:
        ``(B, K + 1, state_dim)``, the initial state first.
    """
    out = [np.asarray(state, dtype=np.float64)]
    for k in range(torques.shape[1]):
        out.append(rk4_step(out[-1], torques[:, k], params))
    return np.stack(out, axis=1)


def positions(state: np.ndarray, params: Params) -> np.ndarray:
    """Joint positions in metres, pivot at the origin, y up: ``(..., n_links + 1, 2)``.

    Pendulum: ``theta = 0`` points up and positive angles turn counter-clockwise (as
    gymnasium draws it). Acrobot: ``theta1 = 0`` hangs down, as gymnasium draws it.
    """
    state = np.asarray(state, dtype=np.float64)
    zero = np.zeros(state.shape[:-1] + (2,))
    if isinstance(params, PendulumParams):
        th = state[..., 0]
        tip = np.stack([-params.l * np.sin(th), params.l * np.cos(th)], -1)
        return np.stack([zero, tip], -2)
    t1, t2 = state[..., 0], state[..., 1]
    p1 = np.stack([params.l1 * np.sin(t1), -params.l1 * np.cos(t1)], -1)
    p2 = p1 + np.stack([params.l2 * np.sin(t1 + t2), -params.l2 * np.cos(t1 + t2)], -1)
    return np.stack([zero, p1, p2], -2)
