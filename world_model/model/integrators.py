"""Latent integrators: one step of ``dz/dt = f(z, u)``, ``z = (q, q_dot)``, looked up by name.

Plain arithmetic: ``z`` may be a torch tensor or (with a numpy ``f``) a numpy array.
"""

from __future__ import annotations

from collections.abc import Callable

from world_model.model.arrays import Array, array_module

__all__ = ["INTEGRATORS", "integrate"]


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

    An ``f`` whose class has a ``vector_field(xp)`` method (a
    :class:`~world_model.model.lagrangian.LagrangianDynamics`) is asked for it once per step, so
    that it gathers its weights once, not once per stage.
    """
    try:
        stepper = INTEGRATORS[method]
    except KeyError:
        raise ValueError(f"unknown integrator {method!r}; expected one of {sorted(INTEGRATORS)}") from None
    if getattr(type(f), "vector_field", None) is not None:
        f = f.vector_field(array_module(z))
    return stepper(f, z, u, dt)
