"""world_model.model.lagrangian: the Euler-Lagrange module against the true equations of motion, its
forward-mode Jacobians against autograd, and the integrators against exact solutions.

All comparisons are in float64 unless said otherwise; every tolerance is stated where it is used.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from torch import Tensor, nn
from wm_testutil import SYSTEMS, analytic_dynamics, random_states, torch_mass_matrix, torch_potential

from lagnet_envs import physics
from world_model.cli.bench import AutogradCoriolis
from world_model.model.lagrangian import (
    INTEGRATORS,
    JacobianMLP,
    LagrangianDynamics,
    LearnedInertia,
    LearnedPotential,
    integrate,
)

DYN = {s: analytic_dynamics(s) for s in SYSTEMS}
B = 8  # states per hypothesis example
finite = {"allow_nan": False, "allow_infinity": False}
SETTINGS = settings(max_examples=30, deadline=None, database=None)  # no example database on disk


def batch_states(n: int):
    """Hypothesis: ``(B, 2n)`` states, angles in +-pi, velocities in +-8 rad/s."""
    q = arrays(np.float64, (B, n), elements=st.floats(-math.pi, math.pi, **finite))
    qd = arrays(np.float64, (B, n), elements=st.floats(-8.0, 8.0, **finite))
    return st.tuples(q, qd).map(lambda t: np.concatenate(t, axis=1))


torques = arrays(np.float64, (B,), elements=st.floats(-3.0, 3.0, **finite))


# --------------------------------------------------------------------------- the true Lagrangians


@pytest.mark.parametrize("system", SYSTEMS)
def test_torch_lagrangian_is_the_physics_one(system: str) -> None:
    """The torch transcriptions plugged in below are lagnet_envs.physics' D(q) and V(q) (to 1e-12)."""
    params = physics.params_for(system)
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, (64, params.q_dim))
    tq = torch.from_numpy(q)
    np.testing.assert_allclose(torch_mass_matrix(tq, params).numpy(), physics.mass_matrix(q, params), atol=1e-12)
    np.testing.assert_allclose(torch_potential(tq, params).numpy(), physics.potential(q, params), atol=1e-12)


@SETTINGS
@given(state=batch_states(1), u=torques)
def test_pendulum_accelerations_equal_physics(state: np.ndarray, u: np.ndarray) -> None:
    """Accelerations within 1e-10 absolute (they are up to ~30 rad/s^2) of physics.derivative."""
    dyn, params = DYN["pendulum"]
    got = dyn(torch.from_numpy(state), torch.from_numpy(u)[:, None]).numpy()
    np.testing.assert_allclose(got, physics.derivative(state, u, params), rtol=0, atol=1e-10)


@SETTINGS
@given(state=batch_states(2), u=torques)
def test_acrobot_accelerations_equal_physics(state: np.ndarray, u: np.ndarray) -> None:
    """Accelerations within 1e-10 absolute (they are up to ~100 rad/s^2) of physics.derivative."""
    dyn, params = DYN["acrobot"]
    got = dyn(torch.from_numpy(state), torch.from_numpy(u)[:, None]).numpy()
    np.testing.assert_allclose(got, physics.derivative(state, u, params), rtol=0, atol=1e-10)


@pytest.mark.parametrize("system", SYSTEMS)
def test_no_control_is_zero_torque(system: str) -> None:
    dyn, params = DYN[system]
    s = random_states(params, 16, np.random.default_rng(1), qd_max=4.0)
    free = dyn(torch.from_numpy(s), None).numpy()
    np.testing.assert_allclose(free, physics.derivative(s, np.zeros(16), params), rtol=0, atol=1e-10)


# Steps compared: the acrobot is chaotic, so roundoff differences (1e-16) grow by ~10x per few
# steps; 12 steps (2.4 s) stay well inside 1e-10, 50 steps would not.
ROLLOUT_STEPS = {"pendulum": 60, "acrobot": 12}


@pytest.mark.parametrize("system", SYSTEMS)
def test_rk4_rollout_equals_environment(system: str) -> None:
    """integrate(method="rk4", dt=params.dt) reproduces physics.rk4_step step for step (1e-10 absolute)."""
    dyn, params = DYN[system]
    rng = np.random.default_rng(2)
    state = random_states(params, 32, rng, qd_max=3.0)
    z = torch.from_numpy(state)
    for _ in range(ROLLOUT_STEPS[system]):
        u = rng.uniform(-params.max_torque, params.max_torque, 32)
        z = integrate(dyn, z, torch.from_numpy(u)[:, None], params.dt, method="rk4")
        state = physics.rk4_step(state, u, params)
        np.testing.assert_allclose(z.numpy(), state, rtol=0, atol=1e-10)
    assert dyn.step(z, None, params.dt, method="rk4").shape == z.shape


@pytest.mark.parametrize("system", SYSTEMS)
def test_energy_is_the_physics_energy(system: str) -> None:
    dyn, params = DYN[system]
    s = random_states(params, 16, np.random.default_rng(3), qd_max=4.0)
    np.testing.assert_allclose(dyn.energy(torch.from_numpy(s)).numpy(), physics.energy(s, params), atol=1e-12)


# --------------------------------------------------------------------------- forward-mode Jacobians


def autograd_jacobian(fn, x: Tensor) -> Tensor:
    """``d fn(x)_b / d x_b`` per batch element with torch.func: ``(B, *out, in)``."""
    return torch.func.vmap(torch.func.jacrev(lambda xi: fn(xi[None])[0]))(x)


@pytest.mark.parametrize("layers", [1, 2, 3, 4])
@pytest.mark.parametrize(("in_dim", "out_dim"), [(1, 1), (2, 4), (3, 1)])
def test_jacobian_mlp_equals_autograd(layers: int, in_dim: int, out_dim: int) -> None:
    """with_jacobian's value equals forward and its Jacobian torch.func.jacrev's, to 1e-12."""
    torch.manual_seed(layers * 10 + in_dim)
    net = JacobianMLP(in_dim, out_dim, hidden=7, layers=layers).double()
    x = torch.randn(5, in_dim, dtype=torch.float64) * 2
    y, jac = net.with_jacobian(x)
    assert y.shape == (5, out_dim) and jac.shape == (5, out_dim, in_dim)
    torch.testing.assert_close(y, net(x), rtol=0, atol=1e-12)
    torch.testing.assert_close(jac, autograd_jacobian(net, x), rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_inertia_derivative_equals_autograd(n: int) -> None:
    """dD/dq, indexed [b, i, j, k] = dD_ij/dq_k, equals autograd of D to 1e-12."""
    torch.manual_seed(n)
    inertia = LearnedInertia(n, hidden=12).double()
    q = torch.randn(6, n, dtype=torch.float64) * 2
    d, dd = inertia(q)
    assert d.shape == (6, n, n) and dd.shape == (6, n, n, n)
    torch.testing.assert_close(dd, autograd_jacobian(lambda x: inertia(x)[0], q), rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", [1, 2])
def test_potential_gradient_equals_autograd(n: int) -> None:
    torch.manual_seed(n)
    pot = LearnedPotential(n, hidden=12).double()
    q = torch.randn(6, n, dtype=torch.float64) * 2
    v, dv = pot(q)
    assert v.shape == (6,) and dv.shape == (6, n)
    torch.testing.assert_close(dv, autograd_jacobian(lambda x: pot(x)[0][:, None], q)[:, 0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("weight_scale", [1.0, 10.0])
@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_inertia_is_symmetric_positive_definite(n: int, weight_scale: float) -> None:
    """D(q) = J^T J + lambda I: symmetric (1e-12) with every eigenvalue >= lambda = q_dim (less 1e-9)."""
    for seed in range(5):
        torch.manual_seed(seed)
        inertia = LearnedInertia(n, hidden=16).double()
        assert inertia.eps == n
        with torch.no_grad():
            for p in inertia.parameters():
                p.mul_(weight_scale)
        q = torch.randn(64, n, dtype=torch.float64) * 5
        with torch.no_grad():
            d, _ = inertia(q)
        torch.testing.assert_close(d, d.transpose(1, 2), rtol=0, atol=1e-12)
        assert float(torch.linalg.eigvalsh(d).min()) >= n - 1e-9


@pytest.mark.parametrize("action_dim", [0, 1, 2])
@pytest.mark.parametrize("n", [1, 2, 3])
def test_forward_mode_equals_nested_autograd(n: int, action_dim: int) -> None:
    """The forward-mode dynamics equal bench.AutogradCoriolis (double backward) on the same nets, to 1e-10."""
    torch.manual_seed(n + 7 * action_dim)
    dyn = LagrangianDynamics(n, action_dim, hidden=16).double()
    reference = AutogradCoriolis(dyn)
    z = torch.randn(10, 2 * n, dtype=torch.float64) * 2
    u = torch.randn(10, action_dim, dtype=torch.float64) if action_dim else None
    torch.testing.assert_close(dyn(z, u), reference(z, u), rtol=0, atol=1e-10)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_power_balance(n: int) -> None:
    """dE/dt along the flow equals q_dot . tau (the work of the forces), to 1e-9.

    This checks the Coriolis term independently of AutogradCoriolis (which shares its formula):
    a wrong c_ijk would make the free motion gain or lose energy.
    """
    torch.manual_seed(100 + n)
    dyn = LagrangianDynamics(n, 1, hidden=16).double()
    z = torch.randn(10, 2 * n, dtype=torch.float64)
    u = torch.randn(10, 1, dtype=torch.float64)
    z_dot = dyn(z, u)
    grad_e = torch.func.vmap(torch.func.grad(lambda zi: dyn.energy(zi[None])[0]))(z)  # (B, 2n)
    power = (grad_e * z_dot).sum(-1)
    work = (z[:, n:] * dyn.forces(z[:, :n], u)).sum(-1)
    torch.testing.assert_close(power, work, rtol=0, atol=1e-9)


# --------------------------------------------------------------------------- integrators


class Confined(nn.Module):
    """A learned potential plus ``k/2 |q|^2``: random tanh potentials are bounded, so without the
    well most starts fly off to where V is flat and any integrator looks conservative."""

    def __init__(self, inner: LearnedPotential, k: float) -> None:
        super().__init__()
        self.inner, self.k = inner, k

    def forward(self, q: Tensor) -> tuple[Tensor, Tensor]:
        v, dv = self.inner(q)
        return v + 0.5 * self.k * (q * q).sum(-1), dv + self.k * q


def random_confined_lagrangian(n: int) -> LagrangianDynamics:
    torch.manual_seed(0)
    dyn = LagrangianDynamics(n, 0, hidden=16).double()
    dyn.potential = Confined(dyn.potential, 4.0 * n)
    return dyn


def relative_energy_drift(dyn: LagrangianDynamics, method: str, *, dt: float, steps: int) -> np.ndarray:
    """``max_b |E_b(t) - E_b(0)| / |E_b(0)|`` after each of ``steps`` free steps: ``(steps,)``."""
    n = dyn.q_dim
    z = torch.randn(16, 2 * n, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    e0 = dyn.energy(z)
    out = []
    with torch.no_grad():
        for _ in range(steps):
            z = integrate(dyn, z, None, dt, method=method)
            out.append(float(((dyn.energy(z) - e0).abs() / e0.abs()).max()))
    return np.array(out)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_rk4_conserves_the_energy_of_a_random_learned_lagrangian(n: int) -> None:
    """The freshly initialised J, V networks as they are (no confinement), free rk4, dt = 0.01,
    300 steps: max |E(t) - E(0)| < 1e-7 x the spread of E(0) over the starts (observed <= 1.5e-9)."""
    torch.manual_seed(n)
    dyn = LagrangianDynamics(n, 0, hidden=16).double()
    z = torch.randn(16, 2 * n, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    with torch.no_grad():
        e0 = dyn.energy(z)
        worst = 0.0
        for _ in range(300):
            z = integrate(dyn, z, None, 0.01, method="rk4")
            worst = max(worst, float((dyn.energy(z) - e0).abs().max()))
    assert worst < 1e-7 * float(e0.std())


@pytest.mark.parametrize("n", [1, 2])
def test_rk4_conserves_energy(n: int) -> None:
    """Confined learned Lagrangian, free rk4, dt = 0.01, 500 steps (several oscillations): relative
    energy drift < 1e-7 (observed 2e-9)."""
    drift = relative_energy_drift(random_confined_lagrangian(n), "rk4", dt=0.01, steps=500)
    assert drift.max() < 1e-7


@pytest.mark.parametrize("n", [1, 2])
def test_semi_implicit_drift_is_bounded(n: int) -> None:
    """Semi-implicit Euler, dt = 0.01, 1000 steps: drift < 5% and no growth (second half <= 1.5x the first;
    observed 2%, ratio ~1), while explicit Euler's drift keeps growing (second half > 1.5x; observed 2.2x)."""
    dyn = random_confined_lagrangian(n)
    semi = relative_energy_drift(dyn, "semi_implicit", dt=0.01, steps=1000)
    assert semi.max() < 0.05
    assert semi[500:].max() <= 1.5 * semi[:500].max()
    euler = relative_energy_drift(dyn, "euler", dt=0.01, steps=1000)
    assert euler[500:].max() > 1.5 * euler[:500].max()


def harmonic_oscillator() -> LagrangianDynamics:
    """``D = 1``, ``V = q^2 / 2``: from ``(1, 0)`` the exact solution is ``q = cos t``, ``q_dot = -sin t``."""
    return LagrangianDynamics(
        1, 0, inertia=lambda q: torch.ones_like(q)[..., None], potential=lambda q: 0.5 * (q * q).sum(-1)
    )


def oscillator_error(method: str, dt: float, t_end: float = 2.0) -> float:
    dyn = harmonic_oscillator()
    z = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    steps = int(round(t_end / dt))
    for _ in range(steps):
        z = integrate(dyn, z, None, dt, method=method)
    exact = torch.tensor([[math.cos(t_end), -math.sin(t_end)]], dtype=torch.float64)
    return float((z - exact).abs().max())


@pytest.mark.parametrize(("method", "order", "tol"), [("euler", 1, 0.1), ("semi_implicit", 1, 0.05), ("rk4", 4, 1e-6)])
def test_integrator_order(method: str, order: int, tol: float) -> None:
    """Harmonic oscillator to t = 2: error at dt = 0.02 below ``tol``; halving dt divides it by ~2^order
    (ratio within [0.7, 1.3] x 2^order)."""
    e1, e2 = oscillator_error(method, 0.02), oscillator_error(method, 0.01)
    assert e1 < tol
    assert 0.7 * 2**order < e1 / e2 < 1.3 * 2**order, (e1, e2)


def test_integrators_by_name() -> None:
    assert set(INTEGRATORS) == {"euler", "semi_implicit", "rk4"}
    dyn = harmonic_oscillator()
    z = torch.tensor([[1.0, 0.5]], dtype=torch.float64)
    f = dyn(z, None)
    torch.testing.assert_close(integrate(dyn, z, None, 0.1, method="euler"), z + 0.1 * f)
    semi = integrate(dyn, z, None, 0.1, method="semi_implicit")
    qd = z[:, 1:] + 0.1 * f[:, 1:]  # the velocity first, then the position with the new velocity
    torch.testing.assert_close(semi, torch.cat([z[:, :1] + 0.1 * qd, qd], -1))


def test_unknown_integrator_raises() -> None:
    dyn = harmonic_oscillator()
    z = torch.zeros(1, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"unknown integrator 'leapfrog'.*euler.*rk4.*semi_implicit"):
        integrate(dyn, z, None, 0.1, method="leapfrog")
    with pytest.raises(ValueError, match="unknown integrator"):
        dyn.step(z, None, 0.1, method="RK4")



def test_declared_actuation_drives_only_the_declared_joints() -> None:
    """``actuation="declared"``: the cartpole's force moves the pole only through the mass matrix's
    coupling, on the torch and the numpy path alike; ``"any"`` learns every entry of ``B``; a model
    whose coordinates are not the declaration's joints is refused."""
    import dataclasses

    from world_model.control.energy import input_matrix
    from world_model.model.config import ConfigError, preset
    from world_model.model.lagnetvip import LagNetViP

    torch.manual_seed(0)
    joints = preset("tiny-cartpole").model
    declared = LagNetViP(dataclasses.replace(joints, actuation="declared"))
    free = LagNetViP(dataclasses.replace(joints, actuation="any"))
    q = torch.randn(16, 2)
    with torch.no_grad():
        b, b_free = input_matrix(declared, q), input_matrix(free, q)
    assert torch.all(b[:, 1] == 0) and torch.all(b[:, 0] != 0)  # the cart driven, the pole not
    assert torch.all(b_free[:, 1] != 0)
    z, u = torch.randn(16, 4), torch.randn(16, 1)
    for model in (declared, free):
        with torch.no_grad():
            ft = model.dynamics(z, u).numpy()
        np.testing.assert_allclose(model.dynamics.vector_field(np)(z.numpy(), u.numpy()), ft, rtol=1e-4, atol=1e-5)
    with pytest.raises(ConfigError, match="actuation"):
        dataclasses.replace(joints, actuation="some")
    euclidean = dataclasses.replace(joints, coordinates="euclidean", velocity="kinematic", refine=0, latent_dim=6)
    with pytest.raises(ValueError, match="declared joints"):
        LagNetViP(dataclasses.replace(euclidean, actuation="declared"))


def test_cyclic_joints_are_the_ones_no_declared_term_depends_on() -> None:
    """The cartpole's place on its level rail is cyclic (D, V and B do not depend on it); no joint
    of the pendulum or the acrobot is; nor a joint with a term that depends on it only weakly."""
    import dataclasses

    from lagnet_envs import systems
    from world_model.model.lagnetvip import cyclic_joints

    assert cyclic_joints("cartpole") == (0,)
    assert cyclic_joints("pendulum") == () and cyclic_joints("acrobot") == ()
    decl = systems.get("cartpole")
    sloped = dataclasses.replace(decl, potential=lambda q, p: decl.potential(q, p) + 1e-6 * q[..., 0])
    original = systems.get
    try:
        systems.get = lambda name: sloped if name == "cartpole" else original(name)
        assert cyclic_joints("cartpole") == ()
    finally:
        systems.get = original


def test_declared_cyclic_coordinates_are_not_read() -> None:
    """``cyclic="declared"``: the cartpole's learned field, D and V do not change when the cart
    moves, on the torch and the numpy path alike (derivatives along the cart zero, along the pole
    as autograd's); ``"none"`` reads every coordinate; a euclidean model is refused."""
    import dataclasses

    from world_model.model.config import ConfigError, preset
    from world_model.model.lagnetvip import LagNetViP

    torch.manual_seed(0)
    joints = preset("tiny-cartpole").model
    cyclic, free = LagNetViP(dataclasses.replace(joints, cyclic="declared")), LagNetViP(joints)
    z, u = torch.randn(16, 4), torch.randn(16, 1)
    moved = z.clone()
    moved[:, 0] += torch.linspace(-3.0, 3.0, 16)
    with torch.no_grad():
        assert torch.equal(cyclic.dynamics(z, u)[:, 2:], cyclic.dynamics(moved, u)[:, 2:])
        assert not torch.allclose(free.dynamics(z, u)[:, 2:], free.dynamics(moved, u)[:, 2:])
        for model in (cyclic, free):
            np.testing.assert_allclose(model.dynamics.vector_field(np)(moved.numpy(), u.numpy()),
                                       model.dynamics(moved, u).numpy(), rtol=1e-4, atol=1e-5)
    q = moved[:, :2].clone().requires_grad_(True)
    v, dv = cyclic.dynamics.potential(q)
    (grad,) = torch.autograd.grad(v.sum(), q)
    assert torch.all(dv[:, 0] == 0) and torch.all(grad[:, 0] == 0)
    torch.testing.assert_close(dv[:, 1], grad[:, 1])
    d, dd = cyclic.dynamics.inertia(q)
    assert torch.all(dd[..., 0] == 0) and torch.any(dd[..., 1] != 0)
    assert torch.allclose(d, cyclic.dynamics.inertia(z[:, :2])[0])
    with pytest.raises(ConfigError, match="model.cyclic"):
        dataclasses.replace(joints, cyclic="x")
    with pytest.raises(ConfigError, match="model.cyclic.*coordinates='angles'"):
        dataclasses.replace(joints, coordinates="euclidean", velocity="kinematic", refine=0, latent_dim=6,
                            cyclic="declared")


@pytest.mark.parametrize("q_dim", [1, 2])
def test_no_forces_network_runs_on_numpy_as_on_torch(q_dim: int) -> None:
    """A Lagrangian without inputs (``action_dim=0``: no forces network) steps on the numpy path as on torch."""
    torch.manual_seed(0)
    dyn = LagrangianDynamics(q_dim, 0, hidden=8, periodic=True)
    z = torch.randn(5, 2 * q_dim)
    with torch.no_grad():
        ft = dyn(z).numpy()
    np.testing.assert_allclose(dyn.vector_field(np)(z.numpy(), None), ft, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(dyn.vector_field(np)(z[:1].numpy(), None), ft[:1], rtol=1e-4, atol=1e-5)
