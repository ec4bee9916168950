"""Pure, batched physics of any registered system, read from its declaration.

Every function here is a pure function of ``(state, action, params)`` on numpy arrays
with any number of leading batch dimensions: no ``self``, no RNG, no clipping of the
velocities inside the integration (a learned Lagrangian could not represent it). What
differs between systems (the rates, the Lagrangian ``L = 1/2 q_dot^T D(q) q_dot - V(q)``, the
input matrix ``B``, the kinematics) is declared once in the system's module under
:mod:`lagnet_envs.systems`; the functions here find it from the parameters' class
(:func:`lagnet_envs.systems.of`). The state is ``(q, q_dot)``, one coordinate per joint of
the declaration (revolute: an angle in rad, prismatic: a length in m).

Each system's :func:`mass_matrix`, :func:`potential` and :func:`input_matrix` are public, and
:func:`energy` is generic, so that a learned Lagrangian can be checked against the true one.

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
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from lagnet_envs import systems

if TYPE_CHECKING:
    from lagnet_envs.systems import System

__all__ = [
    "Params",
    "REVOLUTE",
    "PRISMATIC",
    "SYSTEMS",
    "params_for",
    "check_params",
    "check_state",
    "PARAM_RANGE",
    "MAX_STATE",
    "MAX_SUBSTEPS",
    "ScalarMath",
    "SCALAR_EXACT",
    "SCALAR_ERRORS",
    "derivative",
    "rk4_step",
    "rollout",
    "mass_matrix",
    "potential",
    "energy",
    "input_matrix",
    "joint_positions",
    "positions",
]


#: Every physical parameter (SI units) must lie in this range: far wider than any real
#: pendulum or acrobot, and narrow enough to keep the float64 arithmetic of a step far from
#: overflow (an integration that still diverges is caught by the envs' step check).
PARAM_RANGE = (1e-6, 1e6)
#: The largest magnitude of a state variable (rad, rad/s, m, m/s) an episode may start from.
MAX_STATE = 1e6
#: The most RK4 substeps per control period: each costs a few microseconds per state, so more
#: would make a step take seconds (use a smaller ``dt`` instead).
MAX_SUBSTEPS = 1000
#: Joint types of a declaration's joints: a revolute coordinate is an angle (on the circle,
#: wrapped and observed as cos/sin), a prismatic one a length (on the line, never wrapped).
REVOLUTE, PRISMATIC = "revolute", "prismatic"


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def check_params(params: object) -> None:
    """Every field a real number in :data:`PARAM_RANGE`, but ``substeps``, an int in ``[1, MAX_SUBSTEPS]``.

    Numpy scalars are stored as Python ``float`` / ``int``, so parameters serialize to JSON.

    Raises:
        TypeError: a value of the wrong type (named in the message).
        ValueError: a value out of range (named in the message).
    """
    cls = type(params).__name__
    substeps = params.substeps
    message = f"{cls}.substeps must be an int in [1, {MAX_SUBSTEPS}], got {substeps!r}"
    if not isinstance(substeps, (int, np.integer)) or isinstance(substeps, (bool, np.bool_)):
        raise TypeError(message)
    if not 1 <= substeps <= MAX_SUBSTEPS:
        raise ValueError(message + " (for a finer integration use a smaller dt)" if substeps > 1 else message)
    object.__setattr__(params, "substeps", int(substeps))
    lo, hi = PARAM_RANGE
    for name in (f.name for f in dataclasses.fields(params) if f.name != "substeps"):
        value = getattr(params, name)
        if not _is_real(value):
            raise TypeError(f"{cls}.{name} must be a real number, got {value!r}")
        if not lo <= value <= hi:  # also rejects nan
            raise ValueError(f"{cls}.{name} must be a finite positive number in [{lo:g}, {hi:g}], got {value!r}")
        object.__setattr__(params, name, float(value))


@dataclass(frozen=True)
class Params:
    """The base of every system's frozen parameter dataclass (SI units).

    A subclass declares its constants as float fields with gymnasium's (or the reference's)
    defaults, among them ``dt`` (the control period, s) and ``substeps`` (RK4 substeps per
    period, an int), and the properties ``max_input`` (the bound of the input ``u``, a torque
    or a force) and ``reach`` (a length scale of the drawing, m); a cached ``coefficients``
    (the Lagrangian's constants, what the rates read every step) is optional. Every value is
    validated by :func:`check_params` on construction. What the system is (joints, tasks,
    formulas) is the declaration's, reached through :attr:`declaration`.
    """

    def __post_init__(self) -> None:
        check_params(self)

    @property
    def declaration(self) -> System:
        """The registered declaration of this parameter class's system."""
        return systems.of(self)

    @property
    def name(self) -> str:
        return systems.of(self).name

    @property
    def joints(self) -> tuple[str, ...]:
        """The kind of each coordinate, :data:`REVOLUTE` or :data:`PRISMATIC`."""
        return systems.of(self).joint_kinds

    @property
    def q_dim(self) -> int:
        return systems.of(self).q_dim

    @property
    def state_dim(self) -> int:
        return systems.of(self).state_dim

    @property
    def coefficients(self) -> Any:
        """The constants the rates read (by default the parameters themselves)."""
        return self


def check_state(state: object, params: Params, *, name: str = "state") -> np.ndarray:
    """``state`` as a new float64 array of shape ``(state_dim,)``, finite and within :data:`MAX_STATE`.

    Raises:
        ValueError: another shape, or a non-numeric, non-finite or too large value.
    """
    dim = params.state_dim
    bad = ValueError(f"{name} must be finite with shape ({dim},) and within +-{MAX_STATE:g}, got {state!r}")
    try:
        out = np.array(state, dtype=np.float64)  # a copy: the caller's array stays theirs
    except (TypeError, ValueError) as e:
        raise bad from e
    if out.shape != (dim,) or not np.all(np.abs(out) <= MAX_STATE):  # also rejects nan
        raise bad
    return out


#: The parameter class of each registered system, by name (a live view of the registry).
SYSTEMS = systems.view(lambda s: s.params)


def params_for(system: str, **overrides: float) -> Params:
    """The parameters of ``system`` (a registered name) with keyword overrides.

    Raises:
        ValueError: unknown system, or a value out of range.
        TypeError: unknown parameter name, or a value of the wrong type.
    """
    cls = systems.get(system).params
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


def joint_positions(s: list[_Component], p: Params, xp=np) -> list[tuple[_Component, _Component]]:
    """``(x, y)`` of the base and of each joint's point (m), y up: the declaration's kinematics
    of the state's components ``s`` (floats with ``xp=ScalarMath``, or arrays)."""
    return systems.of(p).kinematics(s, p, xp)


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
    return systems.of(params).mass_matrix(np.asarray(q, dtype=np.float64), params)


def potential(q: np.ndarray, params: Params) -> np.ndarray:
    """The potential energy ``V(q)`` (J), shape ``(...)``."""
    return systems.of(params).potential(np.asarray(q, dtype=np.float64), params)


def input_matrix(q: np.ndarray, params: Params) -> np.ndarray:
    """``B(q)`` mapping the input ``u`` to generalized forces, ``tau = B u``: ``(..., q_dim, 1)``."""
    return systems.of(params).input_matrix(np.asarray(q, dtype=np.float64), params)


def energy(state: np.ndarray, params: Params) -> np.ndarray:
    """Total mechanical energy ``1/2 q_dot^T D q_dot + V`` (J), shape ``(...)``."""
    state = np.asarray(state, dtype=np.float64)
    n = params.q_dim
    q, qd = state[..., :n], state[..., n:]
    kinetic = 0.5 * np.einsum("...i,...ij,...j->...", qd, mass_matrix(q, params), qd)
    return kinetic + potential(q, params)


# --------------------------------------------------------------------------- dynamics


def derivative(state: np.ndarray, torque: np.ndarray, params: Params) -> np.ndarray:
    """``d state / dt`` of any system; ``torque`` is the scalar input ``u`` (a torque or a force), shape ``(...)``."""
    return np.stack(systems.of(params).rates(_columns(state), torque, params.coefficients), axis=-1)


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
    if fast:
        system = systems.of(params)
        if state.shape[-1] == system.state_dim:
            rates, k = system.rates, params.coefficients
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
    """Joint positions (m) of :func:`joint_positions`, base first: ``(..., q_dim + 1, 2)``."""
    state = np.asarray(state, dtype=np.float64)
    kinematics = systems.of(params).kinematics
    if state.ndim == 1 and SCALAR_EXACT:
        try:
            return np.array(kinematics(state.tolist(), params, ScalarMath))
        except SCALAR_ERRORS:
            pass
    points = kinematics(_columns(state), params, np)
    out = np.zeros(state.shape[:-1] + (len(points), 2))
    for k, (x, y) in enumerate(points):
        out[..., k, 0], out[..., k, 1] = x, y
    return out


def __getattr__(name: str) -> Any:
    """Names that moved into a system's declaration module (``PendulumParams``, ``cartpole_rates``, ...)."""
    return systems.moved(name, __name__)
