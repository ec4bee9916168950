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
    "Params",
    "PendulumCoefficients",
    "AcrobotCoefficients",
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
]


#: Every physical parameter (SI units) must lie in this range: far wider than any real
#: pendulum or acrobot, and narrow enough to keep the float64 arithmetic of a step far from
#: overflow (an integration that still diverges is caught by the envs' step check).
PARAM_RANGE = (1e-6, 1e6)
#: The largest magnitude of a state variable (rad, rad/s) an episode may start from.
MAX_STATE = 1e6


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

    @property
    def reach(self) -> float:
        """Distance from the pivot to the farthest point of the arm (m)."""
        return self.l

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

    @property
    def reach(self) -> float:
        return self.l1 + self.l2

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


Params = PendulumParams | AcrobotParams
#: The parameter class of each system, by name.
SYSTEMS: dict[str, type[PendulumParams] | type[AcrobotParams]] = {"pendulum": PendulumParams, "acrobot": AcrobotParams}


def params_for(system: str, **overrides: float) -> Params:
    """The parameters of ``system`` ("pendulum" or "acrobot") with keyword overrides.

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


def joint_positions(s: list[_Component], p: Params, xp=np) -> list[tuple[_Component, _Component]]:
    """``(x, y)`` of the pivot and of each link's end (m), y up.

    Pendulum: ``theta = 0`` points up and positive angles turn counter-clockwise (as
    gymnasium draws it). Acrobot: ``theta1 = 0`` hangs down, as gymnasium draws it.
    """
    if isinstance(p, PendulumParams):
        th = s[0]
        return [(0.0, 0.0), (-p.l * xp.sin(th), p.l * xp.cos(th))]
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
    d11, d12, d22 = acrobot_inertia(np.cos(q[..., 1]), params.coefficients)
    d22 = np.full_like(d11, d22)
    return np.stack([np.stack([d11, d12], -1), np.stack([d12, d22], -1)], -2)


def potential(q: np.ndarray, params: Params) -> np.ndarray:
    """The potential energy ``V(q)`` (J), shape ``(...)``; zero with the arms horizontal."""
    q = np.asarray(q, dtype=np.float64)
    k = params.coefficients
    if isinstance(params, PendulumParams):
        return k.gravity * np.cos(q[..., 0])
    t1, t2 = q[..., 0], q[..., 1]
    return -(k.gravity1 * np.cos(t1) + k.gravity2 * np.cos(t1 + t2))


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
    return np.stack(pendulum_rates(_columns(state), torque, params.coefficients), axis=-1)


def acrobot_derivative(state: np.ndarray, torque: np.ndarray, params: AcrobotParams) -> np.ndarray:
    """``d state / dt`` of the acrobot (book dynamics); ``state (..., 4)``, ``torque (...)``."""
    return np.stack(acrobot_rates(_columns(state), torque, params.coefficients), axis=-1)


def derivative(state: np.ndarray, torque: np.ndarray, params: Params) -> np.ndarray:
    """``d state / dt`` of either system; ``torque`` is the scalar input ``u``, shape ``(...)``."""
    if isinstance(params, PendulumParams):
        return pendulum_derivative(state, torque, params)
    return acrobot_derivative(state, torque, params)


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
        rates = pendulum_rates if isinstance(params, PendulumParams) else acrobot_rates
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
    """Joint positions (m) of :func:`joint_positions`, pivot at the origin: ``(..., n_links + 1, 2)``."""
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
