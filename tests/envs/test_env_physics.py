"""lagnet_envs.physics: RK4 against a tight reference solver, the dynamics against gymnasium's,
and the dynamics against the Euler-Lagrange equations of the public mass matrix and potential."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from envs_testutil import random_states
from gymnasium.envs.classic_control.acrobot import AcrobotEnv
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.integrate import solve_ivp

from lagnet_envs import physics

PARAMS = {
    "pendulum": physics.PendulumParams(),
    "acrobot": physics.AcrobotParams(),
    "cartpole": physics.CartPoleParams(),
}

# Swings of moderate energy (no passage close to an unstable equilibrium), where the global
# RK4 error is in its asymptotic O(h^4) regime; chaotic or near-separatrix starts are not.
MODERATE_STARTS = {
    "pendulum": [(np.pi - 1.0, 0.0), (np.pi + 0.5, 1.0), (2.0, -0.5)],
    "acrobot": [(0.3, -0.2, 0.1, 0.0), (-0.5, 1.0, 0.5, -0.5)],
    "cartpole": [(0.0, np.pi - 1.0, 0.0, 0.0), (0.5, np.pi + 0.5, 0.2, 1.0)],  # (x, theta, x_dot, theta_dot)
}
HORIZON_S = 5.0  # seconds integrated in the reference comparisons
# Max-over-trajectory error against DOP853 at the default dt (observed: pendulum 4e-4, acrobot 1.5e-2
# at its coarse dt = 0.2 s, cartpole 1.1e-5 at dt = 0.02 s) and with 4 substeps (all about
# 16^2 = 256 times smaller).
RK4_TOL = {("pendulum", 1): 1e-3, ("pendulum", 4): 1e-5, ("acrobot", 1): 3e-2, ("acrobot", 4): 3e-4,
           ("cartpole", 1): 3e-5, ("cartpole", 4): 2e-7}  # fmt: skip

finite = {"allow_nan": False, "allow_infinity": False}
angles = st.floats(-np.pi, np.pi, **finite)
velocities = st.floats(-8.0, 8.0, **finite)
torques = st.floats(-3.0, 3.0, **finite)
SETTINGS = settings(max_examples=40, deadline=None)


def reference(params: physics.Params, s0: np.ndarray, u: float, times: np.ndarray) -> np.ndarray:
    """The exact-enough trajectory ``(len(times), state_dim)`` from scipy's DOP853 at rtol = atol = 1e-10."""
    sol = solve_ivp(
        lambda t, s: physics.derivative(s, u, params),
        (0.0, times[-1]),
        s0,
        method="DOP853",
        rtol=1e-10,
        atol=1e-10,
        t_eval=times,
    )
    assert sol.success, sol.message
    return sol.y.T


def rk4_error(params: physics.Params, s0: np.ndarray, u: float, *, substeps: int) -> float:
    """Max abs state error of :func:`physics.rollout` over ``HORIZON_S`` seconds of held torque ``u``."""
    k = int(round(HORIZON_S / params.dt))
    p = dataclasses.replace(params, substeps=substeps)
    traj = physics.rollout(s0[None], np.full((1, k), u), p)[0]
    return float(np.abs(traj - reference(params, s0, u, np.arange(k + 1) * params.dt)).max())


@pytest.mark.parametrize("u", [0.0, 0.8], ids=["zero-torque", "const-torque"])
@pytest.mark.parametrize("substeps", [1, 4])
def test_rk4_matches_dop853(system: str, u: float, substeps: int) -> None:
    params = PARAMS[system]
    for s0 in MODERATE_STARTS[system]:
        err = rk4_error(params, np.array(s0, dtype=np.float64), u, substeps=substeps)
        assert err < RK4_TOL[system, substeps], (s0, err)


@pytest.mark.parametrize("u", [0.0, 0.8], ids=["zero-torque", "const-torque"])
def test_rk4_is_fourth_order(system: str, u: float) -> None:
    """Halving the step (2 substeps instead of 1, then 4 instead of 2) divides the error by ~2^4 = 16."""
    params = PARAMS[system]
    for s0 in MODERATE_STARTS[system]:
        s0 = np.array(s0, dtype=np.float64)
        e1, e2, e4 = (rk4_error(params, s0, u, substeps=n) for n in (1, 2, 4))
        for ratio in (e1 / e2, e2 / e4):
            assert 10.0 < ratio < 22.0, (s0, e1, e2, e4)


def test_rk4_step_and_rollout_agree(system: str) -> None:
    params = PARAMS[system]
    rng = np.random.default_rng(0)
    s = random_states(params, 5, rng, q_max=np.pi, qd_max=2.0)
    u = rng.uniform(-1, 1, size=(5, 7))
    traj = physics.rollout(s, u, params)
    assert traj.shape == (5, 8, params.state_dim)
    np.testing.assert_array_equal(traj[:, 0], s)
    for k in range(7):
        s = physics.rk4_step(s, u[:, k], params)
        np.testing.assert_array_equal(traj[:, k + 1], s)  # the same arithmetic: exactly equal


def test_rk4_backwards_undoes_forwards(system: str) -> None:
    """``dt < 0`` integrates back in time (used for the reset history); the round trip is O(dt^5)."""
    params = PARAMS[system]
    s = random_states(params, 50, np.random.default_rng(1), q_max=np.pi, qd_max=1.0)
    back = physics.rk4_step(physics.rk4_step(s, 0.0, params), 0.0, params, dt=-params.dt)
    np.testing.assert_allclose(back, s, rtol=0, atol={"pendulum": 1e-5, "acrobot": 1e-3, "cartpole": 1e-7}[system])


# --------------------------------------------------------------------------- energy


@pytest.mark.parametrize(
    ("system", "dt", "q_max", "qd_max", "seconds", "bound"),
    [
        # default dt = 0.05 s, any angle, |theta_dot| <= 3 rad/s: drift observed <= 9e-4 J
        ("pendulum", 0.05, np.pi, 3.0, 10.0, 2e-3),
        # the env's start distribution at its default dt = 0.2 s, 500 steps (100 s): RK4 is not
        # symplectic and drifts slowly, observed 0.012 J of |E| = 24.5 J
        ("acrobot", 0.2, 0.1, 0.1, 100.0, 0.03),
        # any configuration, |q_dot| <= 2 rad/s, at dt = 0.05 s: drift observed <= 0.017 J
        ("acrobot", 0.05, np.pi, 2.0, 10.0, 0.05),
        # CartPole-v1's dt = 0.02 s, |x| <= pi m, any angle, velocities up to 3 (8): drift observed
        # 4.5e-6 J (7.3e-5 J, of |E| up to 37 J) over 500 steps
        ("cartpole", 0.02, np.pi, 3.0, 10.0, 2e-5),
        ("cartpole", 0.02, np.pi, 8.0, 10.0, 3e-4),
    ],
)
def test_energy_conserved_without_torque(system, dt, q_max, qd_max, seconds, bound) -> None:
    params = dataclasses.replace(PARAMS[system], dt=dt)
    s = random_states(params, 500, np.random.default_rng(2), q_max=q_max, qd_max=qd_max)
    k = int(round(seconds / dt))
    e = physics.energy(physics.rollout(s, np.zeros((len(s), k)), params), params)  # (500, k + 1)
    drift = np.abs(e - e[:, :1]).max()
    assert drift < bound, drift


@SETTINGS
@given(data=st.data())
def test_power_balance(data) -> None:
    """dE/dt along the flow equals the power of the input, q_dot^T B u (central differences, h = 1e-6)."""
    system = data.draw(st.sampled_from(sorted(PARAMS)))
    params = PARAMS[system]
    n = params.q_dim
    s = np.array(data.draw(st.tuples(*[angles] * n, *[velocities] * n)))
    u = data.draw(torques)
    f = physics.derivative(s, u, params)
    h = 1e-6
    de_dt = (physics.energy(s + h * f, params) - physics.energy(s - h * f, params)) / (2 * h)
    power = s[n:] @ physics.input_matrix(s[:n], params)[:, 0] * u
    # central-difference error, observed <= 1e-8 (1 + |f|)
    assert de_dt == pytest.approx(power, abs=1e-7 * (1 + np.abs(f).max()))


# --------------------------------------------------------------------------- gymnasium


@SETTINGS
@given(
    state=st.tuples(angles, angles, st.floats(-4 * np.pi, 4 * np.pi), st.floats(-9 * np.pi, 9 * np.pi)),
    torque=st.floats(-1.0, 1.0),
)
def test_acrobot_derivative_is_gymnasium_book(state, torque) -> None:
    state = np.array(state)
    ours = physics.acrobot_derivative(state, np.float64(torque), PARAMS["acrobot"])
    theirs = np.array(AcrobotEnv()._dsdt(np.append(state, torque)))[:4]
    np.testing.assert_allclose(ours, theirs, rtol=1e-10, atol=1e-10)


@SETTINGS
@given(theta=angles, theta_dot=st.floats(-5.0, 5.0), u=st.floats(-2.0, 2.0))
def test_pendulum_derivative_is_gymnasium_pendulum(theta, theta_dot, u) -> None:
    """theta_ddot = 3g/(2l) sin(theta) + 3u/(m l^2), read from Pendulum-v1's velocity update.

    |theta_dot| <= 5 and |u| <= 2 keep Pendulum-v1's clipping (8 rad/s, 2 N m) inactive.
    """
    p = PARAMS["pendulum"]
    env = PendulumEnv(g=p.g)
    env.reset(seed=0)
    env.state = np.array([theta, theta_dot])
    env.step(np.array([u]))
    gym_thdd = (env.state[1] - theta_dot) / env.dt  # Pendulum-v1 is semi-implicit Euler
    formula = 3 * p.g / (2 * p.l) * np.sin(theta) + 3 * u / (p.m * p.l**2)
    thd, thdd = physics.pendulum_derivative(np.array([theta, theta_dot]), np.float64(u), p)
    assert thd == theta_dot
    assert thdd == pytest.approx(formula, rel=1e-12, abs=1e-12)
    assert thdd == pytest.approx(gym_thdd, rel=1e-9, abs=1e-9)  # differencing loses a few digits


def test_defaults_are_gymnasiums() -> None:
    pend, acro = PendulumEnv(), AcrobotEnv()
    p, a = PARAMS["pendulum"], PARAMS["acrobot"]
    assert (p.g, p.m, p.l, p.dt, p.max_torque) == (pend.g, pend.m, pend.l, pend.dt, pend.max_torque)
    assert (a.m1, a.m2, a.l1, a.l2) == (acro.LINK_MASS_1, acro.LINK_MASS_2, acro.LINK_LENGTH_1, acro.LINK_LENGTH_2)
    assert (a.lc1, a.lc2, a.i1, a.i2, a.dt) == (
        acro.LINK_COM_POS_1,
        acro.LINK_COM_POS_2,
        acro.LINK_MOI,
        acro.LINK_MOI,
        acro.dt,
    )
    assert acro.book_or_nips == "book"


# --------------------------------------------------------------------------- Lagrangian


def euler_lagrange_acceleration(state: np.ndarray, u: float, params: physics.Params, h: float = 1e-5) -> np.ndarray:
    """q_ddot from D q_ddot + (dD/dt) q_dot - 1/2 d/dq (q_dot^T D q_dot) + dV/dq = B u.

    Only :func:`physics.mass_matrix`, :func:`physics.potential` and :func:`physics.input_matrix`
    are used, their q-derivatives by central differences of step ``h`` (error ~ h^2).
    """
    n = params.q_dim
    q, qd = state[:n], state[n:]
    dD = np.empty((n, n, n))  # dD[k] = dD/dq_k
    dV = np.empty(n)
    for k in range(n):
        e = np.zeros(n)
        e[k] = h
        dD[k] = (physics.mass_matrix(q + e, params) - physics.mass_matrix(q - e, params)) / (2 * h)
        dV[k] = (physics.potential(q + e, params) - physics.potential(q - e, params)) / (2 * h)
    d_dot = np.einsum("k,kij->ij", qd, dD)
    grad_kinetic = 0.5 * np.einsum("i,kij,j->k", qd, dD, qd)
    tau = physics.input_matrix(q, params)[:, 0] * u
    rhs = tau - d_dot @ qd + grad_kinetic - dV
    return np.linalg.solve(physics.mass_matrix(q, params), rhs)


@SETTINGS
@given(data=st.data())
def test_derivative_is_euler_lagrange(data) -> None:
    system = data.draw(st.sampled_from(sorted(PARAMS)))
    params = PARAMS[system]
    n = params.q_dim
    s = np.array(data.draw(st.tuples(*[angles] * n, *[velocities] * n)))
    u = data.draw(torques)
    f = physics.derivative(s, u, params)
    np.testing.assert_array_equal(f[:n], s[n:])
    # finite-difference error ~ h^2 |d3D| |q_dot|^2 + eps |D| / h: observed <= 2e-9 at |q_dot| = 8
    np.testing.assert_allclose(f[n:], euler_lagrange_acceleration(s, u, params), rtol=2e-8, atol=2e-8)


@SETTINGS
@given(data=st.data())
def test_mass_matrix_symmetric_positive_definite(data) -> None:
    system = data.draw(st.sampled_from(sorted(PARAMS)))
    params = PARAMS[system]
    batch = data.draw(st.lists(st.integers(1, 3), max_size=2).map(tuple))
    q = data.draw(arrays(np.float64, batch + (params.q_dim,), elements=st.floats(-10, 10)))
    d = physics.mass_matrix(q, params)
    assert d.shape == batch + (params.q_dim, params.q_dim)
    np.testing.assert_array_equal(d, np.swapaxes(d, -1, -2))
    assert np.all(np.linalg.eigvalsh(d) > 0)


def test_energy_is_kinetic_plus_potential() -> None:
    p = PARAMS["pendulum"]
    th, thd = 0.7, -1.3
    expected = 0.5 * (p.m * p.l**2 / 3) * thd**2 + p.m * p.g * p.l / 2 * np.cos(th)
    assert physics.energy(np.array([th, thd]), p) == pytest.approx(expected, rel=1e-14)
    # zero potential with the arms horizontal
    assert physics.potential(np.array([np.pi / 2]), p) == pytest.approx(0.0, abs=1e-14)
    assert physics.potential(np.array([np.pi / 2, 0.0]), PARAMS["acrobot"]) == pytest.approx(0.0, abs=1e-14)


# --------------------------------------------------------------------------- shapes, kinematics


@SETTINGS
@given(data=st.data())
def test_batched_functions_match_single(data) -> None:
    """Any leading batch shape; each element as computed alone, bit-exact for what an env step uses
    (the vector env must reproduce single envs exactly)."""
    system = data.draw(st.sampled_from(sorted(PARAMS)))
    params = PARAMS[system]
    batch = data.draw(st.lists(st.integers(1, 3), min_size=1, max_size=2).map(tuple))
    d = params.state_dim
    s = data.draw(arrays(np.float64, batch + (d,), elements=st.floats(-6, 6)))
    u = data.draw(arrays(np.float64, batch, elements=st.floats(-2, 2)))
    out = {
        "derivative": physics.derivative(s, u, params),
        "rk4_step": physics.rk4_step(s, u, params),
        "energy": physics.energy(s, params),
        "positions": physics.positions(s, params),
    }
    assert out["derivative"].shape == out["rk4_step"].shape == batch + (d,)
    assert out["energy"].shape == batch
    assert out["positions"].shape == batch + (params.q_dim + 1, 2)
    idx = tuple(data.draw(st.integers(0, b - 1)) for b in batch)
    np.testing.assert_array_equal(out["derivative"][idx], physics.derivative(s[idx], u[idx], params))
    np.testing.assert_array_equal(out["rk4_step"][idx], physics.rk4_step(s[idx], u[idx], params))
    # energy is an einsum, whose summation order may depend on the batch: equal to rounding only
    np.testing.assert_allclose(out["energy"][idx], physics.energy(s[idx], params), rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(out["positions"][idx], physics.positions(s[idx], params))


@SETTINGS
@given(data=st.data())
def test_positions_link_lengths(data) -> None:
    system = data.draw(st.sampled_from(sorted(PARAMS)))
    params = PARAMS[system]
    s = np.array(data.draw(st.tuples(*[st.floats(-10, 10)] * params.state_dim)))
    pts = physics.positions(s, params)
    np.testing.assert_array_equal(pts[0], [0.0, 0.0])  # the pivot (the cartpole's rail centre)
    if system == "cartpole":  # a prismatic joint: the hinge slides along the rail
        np.testing.assert_array_equal(pts[1], [s[0], 0.0])
        pts = pts[1:]
    lengths = (params.l1, params.l2) if system == "acrobot" else (params.reach,)  # the cartpole's: 2 l
    np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=0), axis=-1), lengths, rtol=1e-12)


def test_positions_conventions() -> None:
    """Pendulum: theta = 0 up, positive counter-clockwise; acrobot: zeros hang straight down;
    cartpole: theta = 0 up, positive clockwise (CartPole-v1's: the tip towards +x)."""
    p, a, c = PARAMS["pendulum"], PARAMS["acrobot"], PARAMS["cartpole"]
    np.testing.assert_allclose(physics.positions(np.array([0.0, 0.0]), p)[1], [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(physics.positions(np.array([np.pi / 2, 0.0]), p)[1], [-1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(physics.positions(np.zeros(4), a), [[0, 0], [0, -1], [0, -2]], atol=1e-15)
    np.testing.assert_allclose(physics.positions(np.array([0.5, 0.0, 0, 0]), c), [[0, 0], [0.5, 0], [0.5, 1]])
    np.testing.assert_allclose(physics.positions(np.array([0.5, np.pi / 2, 0, 0]), c)[2], [1.5, 0.0], atol=1e-15)
    np.testing.assert_allclose(physics.positions(np.array([0.0, np.pi, 0, 0]), c)[2], [0.0, -1.0], atol=1e-15)


# --------------------------------------------------------------------------- parameters


def test_params_validation() -> None:
    with pytest.raises(ValueError, match=r"unknown system 'segway'; expected one of \['acrobot', 'cartpole', 'pen"):
        physics.params_for("segway")
    with pytest.raises(TypeError, match=r"unknown cartpole parameter.*'max_torque'"):
        physics.params_for("cartpole", max_torque=2.0)
    with pytest.raises(TypeError, match="unknown pendulum parameter.*'mass'"):
        physics.params_for("pendulum", mass=2.0)
    with pytest.raises(ValueError, match=r"PendulumParams\.g must be a finite positive"):
        physics.PendulumParams(g=-1.0)
    with pytest.raises(ValueError, match=r"AcrobotParams\.dt must be a finite positive"):
        physics.AcrobotParams(dt=0.0)
    with pytest.raises(ValueError, match=r"AcrobotParams\.l2 must be a finite positive"):
        physics.AcrobotParams(l2=float("nan"))
    with pytest.raises(ValueError, match=r"substeps must be an int >= 1"):
        physics.PendulumParams(substeps=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        physics.PendulumParams().g = 9.81  # type: ignore[misc]
    assert physics.params_for("acrobot", g=1.6).g == 1.6
    assert physics.params_for("cartpole", rail=1.8).rail == 1.8
