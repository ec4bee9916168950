"""Pure, batched physics of the pendulum, the acrobot and the cartpole.

Every function here is a pure function of ``(state, action, params)`` on numpy arrays
with any number of leading batch dimensions: no ``self``, no RNG, no clipping of the
velocities inside the integration (a learned Lagrangian could not represent it).

Conventions (as gymnasium):

* pendulum: ``state = (theta, theta_dot)``, ``theta = 0`` upright, a uniform rod of mass
  ``m`` and length ``l`` about its end: ``theta_ddot = 3 g / (2 l) sin(theta) + 3 u / (m l^2)``.
* acrobot: ``state = (theta1, theta2, theta1_dot, theta2_dot)``, ``theta1 = 0`` hanging
  down, ``theta2`` relative to the first link, the torque acts on the second joint;
  gymnasium's "book" dynamics.
* cartpole: ``state = (x, theta, x_dot, theta_dot)``, ``q = (x, theta)``: the cart's position
  on the rail (m, positive to the right) and the pole's angle from upright (rad, positive
  clockwise, i.e. the pole tilting towards ``+x``), as gymnasium's CartPole-v1 (whose own
  state vector is ordered ``(x, x_dot, theta, theta_dot)``); the input is a horizontal force
  on the cart (N). CartPole-v1's equations, which are the Euler-Lagrange equations of a
  uniform rod of length ``2 l`` hinged at its end on the cart (see :func:`cartpole_rates`).

Each system is written as a Lagrangian ``L = 1/2 q_dot^T D(q) q_dot - V(q)`` with public
:func:`mass_matrix`, :func:`potential` and :func:`energy` functions, so that a learned
Lagrangian can be checked against the true one.

:func:`rk4_step` of :func:`derivative` (what the environments call) runs component by
component: one contiguous array per state variable for a batch, cheaper than strided
columns, and Python floats with :mod:`math` for one unbatched state, where numpy's per-call
overhead on tiny arrays would cost more than the arithmetic. Each formula (the Lagrangian's
constants, the mass matrix, the rates, the RK4 update, the joint positions) is written once
and called by every path, so their results are bit-identical (and a vector env reproduces
single envs exactly); the scalar path also needs ``math.sin``/``math.cos`` to round as
numpy's do, which is checked once at import (:data:`SCALAR_EXACT`), else it is not used.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = [
    "PendulumParams",
    "AcrobotParams",
    "CartPoleParams",
    "Params",
    "PendulumCoefficients",
    "AcrobotCoefficients",
    "CartPoleCoefficients",
    "REVOLUTE",
    "PRISMATIC",
    "SYSTEMS",
    "params_for",
    "check_state",
    "PARAM_RANGE",
    "MAX_STATE",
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
    "cartpole_derivative",
]


#: Every physical parameter (SI units) must lie in this range: far wider than any real
#: pendulum or acrobot, and narrow enough to keep the float64 arithmetic of a step far from
#: overflow (an integration that still diverges is caught by the envs' step check).
PARAM_RANGE = (1e-6, 1e6)
#: The largest magnitude of a state variable (rad, rad/s, m, m/s) an episode may start from.
MAX_STATE = 1e6
#: Joint types of ``Params.joints``: a revolute coordinate is an angle (on the circle, wrapped
#: and observed as cos/sin), a prismatic one a length (on the line, never wrapped).
REVOLUTE, PRISMATIC = "revolute", "prismatic"


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _check_params(params: object) -> None:
    """Every field a real number in :data:`PARAM_RANGE`, but ``substeps``, an int >= 1.

    Numpy scalars are stored as Python ``float`` / ``int``, so parameters serialize to JSON.
    """
    cls = type(params).__name__
    substeps = params.substeps
    if not isinstance(substeps, (int, np.integer)) or isinstance(substeps, (bool, np.bool_)):
        raise TypeError(f"{cls}.substeps must be an int >= 1, got {substeps!r}")
    if substeps < 1:
        raise ValueError(f"{cls}.substeps must be an int >= 1, got {substeps!r}")
    object.__setattr__(params, "substeps", int(substeps))
    lo, hi = PARAM_RANGE
    for name in (f.name for f in dataclasses.fields(params) if f.name != "substeps"):
        value = getattr(params, name)
        if not _is_real(value):
            raise TypeError(f"{cls}.{name} must be a real number, got {value!r}")
        if not lo <= value <= hi:  # also rejects nan
            raise ValueError(f"{cls}.{name} must be a finite positive number in [{lo:g}, {hi:g}], got {value!r}")
        object.__setattr__(params, name, float(value))


def check_state(state: object, params: Params, *, name: str = "state") -> np.ndarray:
    """``state`` as a new float64 array of shape ``(state_dim,)``, finite and within :data:`MAX_STATE`.

    Raises:
        ValueError: another shape, or a non-numeric, non-finite or too large value.
    """
    bad = ValueError(
        f"{name} must be finite with shape ({params.state_dim},) and within +-{MAX_STATE:g}, got {state!r}"
    )
    try:
        out = np.array(state, dtype=np.float64)  # a copy: the caller's array stays theirs
    except (TypeError, ValueError) as e:
        raise bad from e
    if out.shape != (params.state_dim,) or not np.all(np.abs(out) <= MAX_STATE):  # also rejects nan
        raise bad
    return out


class PendulumCoefficients(NamedTuple):
    """The pendulum's Lagrangian in two numbers: ``D = inertia``, ``V = gravity cos(theta)``."""

    inertia: float  # m l^2 / 3, the rod's moment of inertia about the hinge (kg m^2)
    gravity: float  # m g l / 2 (J)


class AcrobotCoefficients(NamedTuple):
    """The acrobot's Lagrangian: ``D11 = d11 + 2 coupling cos(theta2)``, ``D12 = d22 + coupling
    cos(theta2)``, ``D22 = d22``; ``V = -(gravity1 cos(theta1) + gravity2 cos(theta1 + theta2))``."""

    d11: float  # m1 lc1^2 + m2 (l1^2 + lc2^2) + i1 + i2 (kg m^2)
    d22: float  # m2 lc2^2 + i2 (kg m^2)
    coupling: float  # m2 l1 lc2 (kg m^2)
    gravity1: float  # (m1 lc1 + m2 l1) g (J)
    gravity2: float  # m2 lc2 g (J)


class CartPoleCoefficients(NamedTuple):
    """The cartpole's Lagrangian: ``D = [[total_mass, polemass_length cos(theta)], [polemass_length
    cos(theta), pole_inertia]]``, ``V = polemass_length g cos(theta)``; the other fields are the
    constants of CartPole-v1's closed-form accelerations."""

    total_mass: float  # m_cart + m_pole (kg)
    polemass_length: float  # m_pole l (kg m)
    pole_inertia: float  # 4/3 m_pole l^2 = m_pole l^2 + m_pole (2 l)^2 / 12, the rod about its hinge (kg m^2)
    m_pole: float  # (kg)
    l: float  # half the pole's length (m)
    g: float  # (m/s^2)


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
        _check_params(self)

    state_dim = 2
    q_dim = 1
    name = "pendulum"
    joints = (REVOLUTE,)

    @property
    def reach(self) -> float:
        """Distance from the pivot to the farthest point of the arm (m)."""
        return self.l

    @property
    def max_input(self) -> float:
        """The bound of the input ``u`` (N m), whatever the action space."""
        return self.max_torque

    @functools.cached_property
    def coefficients(self) -> PendulumCoefficients:
        """The constants of the Lagrangian (computed once; the dynamics read them every step)."""
        return PendulumCoefficients(inertia=self.m * self.l**2 / 3.0, gravity=self.m * self.g * self.l / 2.0)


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
        _check_params(self)

    state_dim = 4
    q_dim = 2
    name = "acrobot"
    joints = (REVOLUTE, REVOLUTE)

    @property
    def reach(self) -> float:
        return self.l1 + self.l2

    @property
    def max_input(self) -> float:
        """The bound of the input ``u`` (N m), whatever the action space."""
        return self.max_torque

    @functools.cached_property
    def coefficients(self) -> AcrobotCoefficients:
        """The constants of the Lagrangian (computed once; the dynamics read them every step)."""
        return AcrobotCoefficients(
            d11=self.m1 * self.lc1**2 + self.m2 * (self.l1**2 + self.lc2**2) + self.i1 + self.i2,
            d22=self.m2 * self.lc2**2 + self.i2,
            coupling=self.m2 * self.l1 * self.lc2,
            gravity1=(self.m1 * self.lc1 + self.m2 * self.l1) * self.g,
            gravity2=self.m2 * self.lc2 * self.g,
        )


@dataclass(frozen=True)
class CartPoleParams:
    """Physical constants of the cartpole (gymnasium's CartPole-v1 defaults).

    A cart on a frictionless horizontal rail, and a pole, a uniform rod of length ``2 l``,
    hinged at its end on the cart; a horizontal force ``u`` pushes the cart. The rail itself
    is unbounded (no walls: a learned Lagrangian cannot represent an impact); ``rail`` is the
    half-length the camera draws and the balance task's bound on ``|x|``.

    Attributes:
        g: gravity (m/s^2).
        m_cart: mass of the cart (kg); gymnasium's ``masscart``.
        m_pole: mass of the pole (kg); gymnasium's ``masspole``.
        l: half the pole's length (m); gymnasium's ``length``.
        dt: control period (s); gymnasium's ``tau``.
        max_force: the force of a discrete action, and of a Box action of +-1 (N);
            gymnasium's ``force_mag`` (and dm_control's cartpole actuator gear).
        rail: half the length of the drawn rail (m); gymnasium's ``x_threshold``.
        substeps: RK4 substeps per control period (zero-order-hold action).
    """

    g: float = 9.8
    m_cart: float = 1.0
    m_pole: float = 0.1
    l: float = 0.5  # noqa: E741 - gymnasium's name
    dt: float = 0.02
    max_force: float = 10.0
    rail: float = 2.4
    substeps: int = 1

    def __post_init__(self) -> None:
        _check_params(self)

    state_dim = 4
    q_dim = 2
    name = "cartpole"
    joints = (PRISMATIC, REVOLUTE)

    @property
    def reach(self) -> float:
        """The pole's length ``2 l`` (m)."""
        return 2.0 * self.l

    @property
    def max_input(self) -> float:
        """The bound of the input ``u``, a force (N), whatever the action space."""
        return self.max_force

    @functools.cached_property
    def coefficients(self) -> CartPoleCoefficients:
        """The constants of the Lagrangian (computed once; the dynamics read them every step)."""
        return CartPoleCoefficients(
            total_mass=self.m_pole + self.m_cart,  # gymnasium's order of the sum
            polemass_length=self.m_pole * self.l,
            pole_inertia=4.0 / 3.0 * self.m_pole * self.l**2,
            m_pole=self.m_pole,
            l=self.l,
            g=self.g,
        )


Params = PendulumParams | AcrobotParams | CartPoleParams
#: The parameter class of each system, by name.
SYSTEMS: dict[str, type[PendulumParams] | type[AcrobotParams] | type[CartPoleParams]] = {
    "pendulum": PendulumParams,
    "acrobot": AcrobotParams,
    "cartpole": CartPoleParams,
}


def params_for(system: str, **overrides: float) -> Params:
    """The parameters of ``system`` (a name in :data:`SYSTEMS`) with keyword overrides.

    Raises:
        ValueError: unknown system.
        TypeError: unknown parameter name.
    """
    if system not in SYSTEMS:
        raise ValueError(f"unknown system {system!r}; expected one of {sorted(SYSTEMS)}")
    cls = SYSTEMS[system]
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(overrides) - known
    if unknown:
        raise TypeError(f"unknown {system} parameter(s) {sorted(unknown)}; known: {sorted(known)}")
    return cls(**overrides)


# --------------------------------------------------------------------------- formulas
#
# Each formula is written once, on the components of the state: Python floats (one unbatched
# state, with ``xp=ScalarMath``) or arrays over a batch (``xp=numpy``). Plain arithmetic treats
# both alike, so both paths perform the same float64 operations in the same order, and a
# vector env reproduces single envs bit for bit (the scalar path is used only if math's sin and
# cos round as numpy's, see SCALAR_EXACT).

_Component = float | np.ndarray


class ScalarMath:
    """The few functions the formulas call, on Python floats (numpy's per-call cost would
    dominate the arithmetic of one unbatched state); ``numpy`` is the batched counterpart."""

    sin = staticmethod(math.sin)
    cos = staticmethod(math.cos)
    minimum = staticmethod(min)
    maximum = staticmethod(max)

    @staticmethod
    def exp(x: float) -> float:
        """numpy's exp of one float: ``math.exp`` can differ from it by an ulp, numpy's scalar
        call gives the bits of its array loop (checked by the tests of the tasks)."""
        return float(np.exp(x))


def _math_matches_numpy() -> bool:
    """Whether ``math.sin``/``math.cos`` give numpy's float64 results bit for bit.

    Both usually call the C library, but numpy may use its own SIMD implementations, which
    can differ by an ulp; the scalar fast paths are exact only if the two agree.
    """
    x = np.concatenate([np.linspace(-50.0, 50.0, 1001), np.geomspace(1e-9, 1e4, 200)])
    x = np.concatenate([x, -x, x * np.pi])
    xs = x.tolist()
    return np.sin(x).tolist() == [math.sin(v) for v in xs] and np.cos(x).tolist() == [math.cos(v) for v in xs]


#: Whether the Python-float paths (:class:`ScalarMath`) are bit-identical to numpy's and so used.
SCALAR_EXACT = _math_matches_numpy()
#: What Python floats raise where numpy returns inf or nan (``math.sin(inf)``, ``x / 0.0``, ...):
#: a scalar path that meets one falls back to numpy.
SCALAR_ERRORS = (ValueError, ZeroDivisionError, OverflowError)


def acrobot_inertia(c2: _Component, k: AcrobotCoefficients) -> tuple[_Component, _Component, float]:
    """The entries ``(D11, D12, D22)`` of the acrobot's mass matrix, from ``c2 = cos(theta2)``."""
    d11, d22, h = k[:3]  # unpacked: a NamedTuple's attribute access costs more, once per RK4 stage
    return d11 + 2.0 * h * c2, d22 + h * c2, d22


def pendulum_rates(s: list[_Component], u: _Component, k: PendulumCoefficients, xp=np) -> list[_Component]:
    """``d/dt (theta, theta_dot)``: gravity's torque about the hinge plus ``u``, over the inertia."""
    th, thd = s
    inertia, gravity = k
    return [thd, (gravity * xp.sin(th) + u) / inertia]


def acrobot_rates(s: list[_Component], u: _Component, k: AcrobotCoefficients, xp=np) -> list[_Component]:
    """``d/dt (theta1, theta2, theta1_dot, theta2_dot)`` of the book dynamics, torque ``u`` at the elbow."""
    t1, t2, w1, w2 = s
    h, gravity1, gravity2 = k[2:]
    s2 = xp.sin(t2)
    d11, d12, d22 = acrobot_inertia(xp.cos(t2), k)
    g2 = gravity2 * xp.sin(t1 + t2)  # dV/dtheta2; dV/dtheta1 adds the first link's
    # Coriolis/centrifugal plus gravity, per joint (the book's phi1, and phi2 + centrifugal).
    f1 = -h * s2 * (w2 * w2 + 2.0 * w1 * w2) + gravity1 * xp.sin(t1) + g2
    f2 = h * s2 * w1 * w1 + g2
    # Solve [[d11, d12], [d12, d22]] q_ddot = (-f1, u - f2) in closed form.
    det = d11 * d22 - d12 * d12
    r1, r2 = -f1, u - f2
    return [w1, w2, (d22 * r1 - d12 * r2) / det, (d11 * r2 - d12 * r1) / det]


def cartpole_rates(s: list[_Component], u: _Component, k: CartPoleCoefficients, xp=np) -> list[_Component]:
    """``d/dt (x, theta, x_dot, theta_dot)`` of CartPole-v1, force ``u`` (N) on the cart.

    Gymnasium's closed form, in its order of operations::

        temp = (u + m l theta_dot^2 sin) / (M + m)
        theta_ddot = (g sin - cos temp) / (l (4/3 - m cos^2 / (M + m)))
        x_ddot = temp - m l theta_ddot cos / (M + m)

    These are exactly the Euler-Lagrange equations of ``L = 1/2 q_dot^T D q_dot - V`` with
    ``D = [[M + m, m l cos], [m l cos, 4/3 m l^2]]``, ``V = m g l cos(theta)`` and ``B = (1, 0)``
    (:func:`mass_matrix`, :func:`potential`, :func:`input_matrix`): the pole is a uniform rod of
    length ``2 l`` with its centre of mass at ``l`` from the hinge, so its inertia about the hinge
    is ``m l^2 + m (2 l)^2 / 12 = 4/3 m l^2``. Solving the second equation,
    ``m l cos x_ddot + 4/3 m l^2 theta_ddot = m g l sin``, with the first,
    ``(M + m) x_ddot + m l cos theta_ddot - m l sin theta_dot^2 = u``, gives the form above.
    """
    _, th, xd, thd = s
    total, pml, _, m_pole, half, g = k
    sin, cos = xp.sin(th), xp.cos(th)
    temp = (u + pml * (thd * thd) * sin) / total
    thacc = (g * sin - cos * temp) / (half * (4.0 / 3.0 - m_pole * (cos * cos) / total))
    xacc = temp - pml * thacc * cos / total
    return [xd, thd, xacc, thacc]


def joint_positions(s: list[_Component], p: Params, xp=np) -> list[tuple[_Component, _Component]]:
    """``(x, y)`` of the pivot and of each link's end (m), y up.

    Pendulum: ``theta = 0`` points up and positive angles turn counter-clockwise (as
    gymnasium draws it). Acrobot: ``theta1 = 0`` hangs down, as gymnasium draws it.
    Cartpole: the rail's centre, the cart's hinge ``(x, 0)`` and the pole's tip, ``theta = 0``
    up and positive angles clockwise (the tip towards ``+x``), as gymnasium draws it.
    """
    if isinstance(p, PendulumParams):
        th = s[0]
        return [(0.0, 0.0), (-p.l * xp.sin(th), p.l * xp.cos(th))]
    if isinstance(p, CartPoleParams):
        x, th = s[0], s[1]
        reach = 2.0 * p.l
        return [(0.0, 0.0), (x, 0.0), (x + reach * xp.sin(th), reach * xp.cos(th))]
    t1, t2 = s[0], s[1]
    x1, y1 = p.l1 * xp.sin(t1), -p.l1 * xp.cos(t1)
    return [(0.0, 0.0), (x1, y1), (x1 + p.l2 * xp.sin(t1 + t2), y1 + -p.l2 * xp.cos(t1 + t2))]


def _columns(x: np.ndarray) -> list[np.ndarray]:
    """The components of ``x (..., k)``, each ``(...)``."""
    return [x[..., i] for i in range(x.shape[-1])]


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
        return np.full(q.shape[:-1] + (1, 1), params.coefficients.inertia)
    if isinstance(params, CartPoleParams):
        k = params.coefficients
        d12 = k.polemass_length * np.cos(q[..., 1])
        d11, d22 = np.full_like(d12, k.total_mass), np.full_like(d12, k.pole_inertia)
        return np.stack([np.stack([d11, d12], -1), np.stack([d12, d22], -1)], -2)
    d11, d12, d22 = acrobot_inertia(np.cos(q[..., 1]), params.coefficients)
    d22 = np.full_like(d11, d22)
    return np.stack([np.stack([d11, d12], -1), np.stack([d12, d22], -1)], -2)


def potential(q: np.ndarray, params: Params) -> np.ndarray:
    """The potential energy ``V(q)`` (J), shape ``(...)``; zero with the arms (the pole) horizontal."""
    q = np.asarray(q, dtype=np.float64)
    k = params.coefficients
    if isinstance(params, PendulumParams):
        return k.gravity * np.cos(q[..., 0])
    if isinstance(params, CartPoleParams):
        return k.polemass_length * k.g * np.cos(q[..., 1])
    t1, t2 = q[..., 0], q[..., 1]
    return -(k.gravity1 * np.cos(t1) + k.gravity2 * np.cos(t1 + t2))


def input_matrix(q: np.ndarray, params: Params) -> np.ndarray:
    """``B(q)`` mapping the input ``u`` to generalized forces, ``tau = B u``: ``(..., q_dim, 1)``."""
    q = np.asarray(q, dtype=np.float64)
    if isinstance(params, PendulumParams):
        return np.ones(q.shape[:-1] + (1, 1))
    b = np.zeros(q.shape[:-1] + (2, 1))
    if isinstance(params, CartPoleParams):
        b[..., 0, 0] = 1.0  # the force pushes the cart; the hinge is free
    else:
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
    return np.stack(pendulum_rates(_columns(state), torque, params.coefficients), axis=-1)


def acrobot_derivative(state: np.ndarray, torque: np.ndarray, params: AcrobotParams) -> np.ndarray:
    """``d state / dt`` of the acrobot (book dynamics); ``state (..., 4)``, ``torque (...)``."""
    return np.stack(acrobot_rates(_columns(state), torque, params.coefficients), axis=-1)


def cartpole_derivative(state: np.ndarray, force: np.ndarray, params: CartPoleParams) -> np.ndarray:
    """``d state / dt`` of the cartpole (CartPole-v1's equations); ``state (..., 4)``, ``force (...)`` in N."""
    return np.stack(cartpole_rates(_columns(state), force, params.coefficients), axis=-1)


#: The rates of each system's parameter class (component lists in, component lists out).
_RATES: dict[type, Callable[..., list]] = {
    PendulumParams: pendulum_rates,
    AcrobotParams: acrobot_rates,
    CartPoleParams: cartpole_rates,
}


def derivative(state: np.ndarray, torque: np.ndarray, params: Params) -> np.ndarray:
    """``d state / dt`` of any system; ``torque`` is the scalar input ``u`` (a torque or a force), shape ``(...)``."""
    return np.stack(_RATES[type(params)](_columns(state), torque, params.coefficients), axis=-1)


def _rk4(f: Callable[..., list], s: list, args: tuple, h: float, substeps: int) -> list:
    """Classic RK4 of ``ds/dt = f(s, *args)`` for ``substeps`` steps of ``h``; ``s`` a list of components."""
    h2, h6 = 0.5 * h, h / 6.0
    for _ in range(substeps):
        k1 = f(s, *args)
        k2 = f([x + h2 * k for x, k in zip(s, k1)], *args)  # noqa: B905 - equal lengths by construction
        k3 = f([x + h2 * k for x, k in zip(s, k2)], *args)  # noqa: B905
        k4 = f([x + h * k for x, k in zip(s, k3)], *args)  # noqa: B905
        s = [x + h6 * (a + 2.0 * (b + c) + d) for x, a, b, c, d in zip(s, k1, k2, k3, k4)]  # noqa: B905
    return s


def _as_float(x: object) -> float | None:
    """``x`` as a Python float if it is a real scalar (or 0-d array), else None."""
    if isinstance(x, (float, int, np.floating, np.integer)):
        return float(x)
    if isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype.kind in "fiub":
        return float(x)
    return None


def rk4_step(
    state: np.ndarray,
    torque: np.ndarray | float,
    params: Params,
    *,
    dt: float | None = None,
    fn: Callable[[np.ndarray, np.ndarray, Params], np.ndarray] = derivative,
) -> np.ndarray:
    """Advance ``state`` by one control period with the torque held constant (zero-order hold).

    With the default ``fn``, the formulas run component by component: on Python floats for
    one unbatched float64 state with a scalar torque, else on one contiguous array per state
    variable (cheaper than the strided columns of ``(..., state_dim)``); both give the bits
    of the stacked computation.

    Args:
        state: ``(..., state_dim)`` float64.
        torque: ``(...)`` or scalar, the input ``u`` held over the period.
        params: the system; ``params.substeps`` classic RK4 steps of ``dt / substeps`` are taken.
        dt: override of ``params.dt`` (negative integrates backwards in time).
        fn: the time derivative, :func:`derivative` by default.

    Returns:
        The state after ``dt``, same shape as ``state``.
    """
    h = (params.dt if dt is None else dt) / params.substeps
    fast = fn is derivative and type(state) is np.ndarray and state.dtype == np.float64 and state.ndim > 0
    if fast and state.shape[-1] == params.state_dim:
        rates = _RATES[type(params)]
        k = params.coefficients
        if state.ndim == 1 and SCALAR_EXACT and (u := _as_float(torque)) is not None:
            try:
                return np.array(_rk4(rates, state.tolist(), (u, k, ScalarMath), h, params.substeps))
            except SCALAR_ERRORS:  # math.sin(inf), x / 0.0: let numpy produce its inf / nan
                pass
        u = np.asarray(torque, dtype=np.float64)
        rows = list(np.ascontiguousarray(np.moveaxis(state, -1, 0)))
        return np.stack(_rk4(rates, rows, (u, k, np), h, params.substeps), axis=-1)
    torque = np.asarray(torque, dtype=np.float64)
    return _rk4(lambda s: [fn(s[0], torque, params)], [state], (), h, params.substeps)[0]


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
    """Joint positions (m) of :func:`joint_positions`, base at the origin: ``(..., q_dim + 1, 2)``."""
    state = np.asarray(state, dtype=np.float64)
    if state.ndim == 1 and SCALAR_EXACT:
        try:
            return np.array(joint_positions(state.tolist(), params, ScalarMath))
        except SCALAR_ERRORS:
            pass
    out = np.zeros(state.shape[:-1] + (params.q_dim + 1, 2))
    for k, (x, y) in enumerate(joint_positions(_columns(state), params)):
        out[..., k, 0], out[..., k, 1] = x, y
    return out
