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
overhead on tiny arrays would cost more than the arithmetic. Both repeat the float64
operations of :func:`pendulum_derivative` / :func:`acrobot_derivative` and of the RK4 update
in the same order, so their results are bit-identical to the stacked path (and a vector env
reproduces single envs exactly); the scalar path also needs ``math.sin``/``math.cos`` to
round as numpy's do, which is checked once at import, else it is not used.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PendulumParams",
    "AcrobotParams",
    "Params",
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
#: pendulum or acrobot, and narrow enough that one RK4 step of float64 arithmetic cannot overflow.
PARAM_RANGE = (1e-6, 1e6)
#: The largest magnitude of a state variable (rad, rad/s) an episode may start from.
MAX_STATE = 1e6


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _check_params(params: object, *names: str) -> None:
    """Every field in ``names`` a real number in :data:`PARAM_RANGE`, and ``substeps`` an int >= 1.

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
    for name in names:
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
        _check_params(self, "g", "m", "l", "dt", "max_torque")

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
        _check_params(self, "m1", "m2", "l1", "l2", "lc1", "lc2", "i1", "i2", "g", "dt", "max_torque")

    state_dim = 4
    q_dim = 2
    name = "acrobot"

    @property
    def reach(self) -> float:
        return self.l1 + self.l2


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


def _math_matches_numpy() -> bool:
    """Whether ``math.sin``/``math.cos`` give numpy's float64 results bit for bit.

    Both usually call the C library, but numpy may use its own SIMD implementations, which
    can differ by an ulp; the scalar fast paths are exact only if the two agree.
    """
    x = np.concatenate([np.linspace(-50.0, 50.0, 1001), np.geomspace(1e-9, 1e4, 200)])
    x = np.concatenate([x, -x, x * np.pi])
    xs = x.tolist()
    return np.sin(x).tolist() == [math.sin(v) for v in xs] and np.cos(x).tolist() == [math.cos(v) for v in xs]


_SCALAR_EXACT = _math_matches_numpy()
_SCALAR_ERRORS = (ValueError, ZeroDivisionError, OverflowError)  # math.sin(inf), x / 0.0, ...


def _as_float(x: object) -> float | None:
    """``x`` as a Python float if it is a real scalar (or 0-d array), else None."""
    if isinstance(x, (float, int, np.floating, np.integer)):
        return float(x)
    if isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype.kind in "fiub":
        return float(x)
    return None


# The integrators below take the state as a list of its components, each a Python float
# (with math.sin/cos) or an array over the batch (with np.sin/cos), and repeat the
# operations of pendulum_derivative / acrobot_derivative and of the RK4 update in
# rk4_step one for one, constants grouped as there, so every element gets the same bits.
_Component = float | np.ndarray


def _pendulum_rk4(s: list[_Component], u: _Component, p: PendulumParams, h: float, sin: Callable) -> list[_Component]:
    a, b = 1.5 * p.g / p.l, 3.0 / (p.m * p.l**2)
    h2, h6 = 0.5 * h, h / 6.0
    th, thd = s
    for _ in range(p.substeps):
        k1t, k1d = thd, a * sin(th) + b * u
        t, d = th + h2 * k1t, thd + h2 * k1d
        k2t, k2d = d, a * sin(t) + b * u
        t, d = th + h2 * k2t, thd + h2 * k2d
        k3t, k3d = d, a * sin(t) + b * u
        t, d = th + h * k3t, thd + h * k3d
        k4t, k4d = d, a * sin(t) + b * u
        th, thd = th + h6 * (k1t + 2.0 * (k2t + k3t) + k4t), thd + h6 * (k1d + 2.0 * (k2d + k3d) + k4d)
    return [th, thd]


def _acrobot_rk4(
    s: list[_Component], u: _Component, p: AcrobotParams, h: float, sin: Callable, cos: Callable
) -> list[_Component]:
    # acrobot_derivative's constant subexpressions, evaluated as Python evaluates them there
    a11, b11, c11 = p.m1 * p.lc1**2, p.l1**2 + p.lc2**2, 2 * p.l1 * p.lc2
    m2, i1, i2 = p.m2, p.i1, p.i2
    hh = p.m2 * p.l1 * p.lc2
    d12c = p.m2 * p.lc2**2
    d22 = p.m2 * p.lc2**2 + p.i2
    g1c, g2c = (p.m1 * p.lc1 + p.m2 * p.l1) * p.g, p.m2 * p.lc2 * p.g

    def f(t1: _Component, t2: _Component, d1_: _Component, d2_: _Component) -> tuple[_Component, ...]:
        s2, c2 = sin(t2), cos(t2)
        d11 = a11 + m2 * (b11 + c11 * c2) + i1 + i2
        d12 = d12c + hh * c2 + i2
        g2 = g2c * sin(t1 + t2)
        f1 = -hh * s2 * (d2_ * d2_ + 2.0 * d1_ * d2_) + g1c * sin(t1) + g2
        f2 = hh * s2 * d1_ * d1_ + g2
        det = d11 * d22 - d12 * d12
        r1, r2 = -f1, u - f2
        return d1_, d2_, (d22 * r1 - d12 * r2) / det, (d11 * r2 - d12 * r1) / det

    h2, h6 = 0.5 * h, h / 6.0
    t1, t2, w1, w2 = s
    for _ in range(p.substeps):
        a1, a2, a3, a4 = f(t1, t2, w1, w2)
        b1, b2, b3, b4 = f(t1 + h2 * a1, t2 + h2 * a2, w1 + h2 * a3, w2 + h2 * a4)
        c1, c2, c3, c4 = f(t1 + h2 * b1, t2 + h2 * b2, w1 + h2 * b3, w2 + h2 * b4)
        d1, d2, d3, d4 = f(t1 + h * c1, t2 + h * c2, w1 + h * c3, w2 + h * c4)
        t1 = t1 + h6 * (a1 + 2.0 * (b1 + c1) + d1)
        t2 = t2 + h6 * (a2 + 2.0 * (b2 + c2) + d2)
        w1 = w1 + h6 * (a3 + 2.0 * (b3 + c3) + d3)
        w2 = w2 + h6 * (a4 + 2.0 * (b4 + c4) + d4)
    return [t1, t2, w1, w2]


def _rk4_components(state: np.ndarray, torque: np.ndarray | float, params: Params, h: float) -> np.ndarray | None:
    """:func:`rk4_step` of :func:`derivative` component by component, or None if not applicable.

    One state with a scalar torque runs on Python floats (if math matches numpy, see
    ``_SCALAR_EXACT``); a batch runs on one contiguous array per component, cheaper than
    the strided columns of ``(..., state_dim)``. Only float64 states: others promote
    differently in the stacked arithmetic.
    """
    if type(state) is not np.ndarray or state.dtype != np.float64 or state.ndim == 0:
        return None
    if state.shape[-1] != params.state_dim:
        return None
    pendulum = isinstance(params, PendulumParams)
    if state.ndim == 1 and _SCALAR_EXACT and (u := _as_float(torque)) is not None:
        try:
            if pendulum:
                return np.array(_pendulum_rk4(state.tolist(), u, params, h, math.sin))
            return np.array(_acrobot_rk4(state.tolist(), u, params, h, math.sin, math.cos))
        except _SCALAR_ERRORS:  # math.sin(inf), x / 0.0: let numpy produce its inf / nan
            pass
    u = np.asarray(torque, dtype=np.float64)
    rows = list(np.ascontiguousarray(np.moveaxis(state, -1, 0)))
    if pendulum:
        return np.stack(_pendulum_rk4(rows, u, params, h, np.sin), axis=-1)
    return np.stack(_acrobot_rk4(rows, u, params, h, np.sin, np.cos), axis=-1)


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
    if fn is derivative and (out := _rk4_components(state, torque, params, h)) is not None:
        return out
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
    if state.ndim == 1 and _SCALAR_EXACT:
        try:
            return np.array(_positions_scalar(state.tolist(), params))
        except _SCALAR_ERRORS:
            pass
    out = np.zeros(state.shape[:-1] + (params.q_dim + 1, 2))  # the pivot stays at (0, 0)
    if isinstance(params, PendulumParams):
        th = state[..., 0]
        out[..., 1, 0] = -params.l * np.sin(th)
        out[..., 1, 1] = params.l * np.cos(th)
        return out
    t1, t2 = state[..., 0], state[..., 1]
    x1, y1 = params.l1 * np.sin(t1), -params.l1 * np.cos(t1)
    out[..., 1, 0], out[..., 1, 1] = x1, y1
    out[..., 2, 0] = x1 + params.l2 * np.sin(t1 + t2)
    out[..., 2, 1] = y1 + -params.l2 * np.cos(t1 + t2)
    return out


def _positions_scalar(s: list[float], params: Params) -> list[list[float]]:
    # positions on Python floats, operation for operation (math.sin/cos round as numpy's)
    if isinstance(params, PendulumParams):
        th = s[0]
        return [[0.0, 0.0], [-params.l * math.sin(th), params.l * math.cos(th)]]
    t1, t2 = s[0], s[1]
    x1, y1 = params.l1 * math.sin(t1), -params.l1 * math.cos(t1)
    return [[0.0, 0.0], [x1, y1], [x1 + params.l2 * math.sin(t1 + t2), y1 + -params.l2 * math.cos(t1 + t2)]]
