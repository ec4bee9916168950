"""lagnet_envs.physics: RK4 against a tight reference solver, the dynamics against gymnasium's,
and the dynamics against the Euler-Lagrange equations of the public mass matrix and potential."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from envs_testutil import SYSTEMS, euler_lagrange_acceleration, random_states
from gymnasium.envs.classic_control.acrobot import AcrobotEnv
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.integrate import solve_ivp

from lagnet_envs import physics, systems
from lagnet_envs.systems.acrobot import AcrobotParams
from lagnet_envs.systems.pendulum import PendulumParams

PARAMS = {name: systems.get(name).params() for name in SYSTEMS}
HORIZON_S = 5.0  # seconds integrated in the reference comparisons


def stable_rest(params: physics.Params) -> np.ndarray:
    """The configuration of least potential on a grid (revolute coordinates over the circle, prismatic
    ones over +-1 m), found from the declared ``V`` alone."""
    axes = [np.linspace(-np.pi, np.pi, 73) if k == physics.REVOLUTE else np.linspace(-1.0, 1.0, 41)
            for k in params.joints]  # fmt: skip
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, params.q_dim)
    return grid[np.argmin(physics.potential(grid, params))]


def moderate_starts(params: physics.Params) -> list[np.ndarray]:
    """Swings of moderate energy about the stable rest (no passage close to an unstable equilibrium),
    where the global RK4 error is in its asymptotic O(h^4) regime; chaotic or near-separatrix starts are not."""
    q0, n = stable_rest(params), params.q_dim
    return [np.concatenate([q0 + 0.5 * np.resize(signs, n), 0.3 * np.resize(signs[::-1], n)])
            for signs in (np.array([1.0, -1.0]), np.array([-1.0, 0.5]))]  # fmt: skip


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
    """RK4's error against DOP853 is what its order predicts: the Richardson estimate from a run of
    half the step, ``16/15 |y_h - y_h/2|``, within a factor 1.5 either way (no tolerance per system)."""
    params = PARAMS[system]
    for s0 in moderate_starts(params):
        err = rk4_error(params, s0, u, substeps=substeps)
        k = int(round(HORIZON_S / params.dt))
        runs = [physics.rollout(s0[None], np.full((1, k), u), dataclasses.replace(params, substeps=n))[0]
                for n in (substeps, 2 * substeps)]  # fmt: skip
        estimate = 16.0 / 15.0 * float(np.abs(runs[0] - runs[1]).max())
        assert estimate / 1.5 < err < 1.5 * estimate, (s0, err, estimate)


@pytest.mark.parametrize("u", [0.0, 0.8], ids=["zero-torque", "const-torque"])
def test_rk4_is_fourth_order(system: str, u: float) -> None:
    """Halving the step (2 substeps instead of 1, then 4 instead of 2) divides the error by ~2^4 = 16."""
    params = PARAMS[system]
    for s0 in moderate_starts(params):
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
    """``dt < 0`` integrates back in time (used for the reset history); the round trip's error is of
    fifth order: a step of half the length (two substeps) leaves at least 16 times less."""
    params = PARAMS[system]
    s = random_states(params, 50, np.random.default_rng(1), q_max=np.pi, qd_max=1.0)
    errors = []
    for n in (1, 2):
        p = dataclasses.replace(params, substeps=n)
        back = physics.rk4_step(physics.rk4_step(s, 0.0, p), 0.0, p, dt=-p.dt)
        errors.append(np.abs(back - s).max())
    assert errors[1] < errors[0] / 16 and errors[0] < 1e-2, errors


# --------------------------------------------------------------------------- energy


def test_energy_conserved_without_torque(system: str) -> None:
    """Free motion from any configuration with |q_dot| <= 2 for 10 s: RK4 is not symplectic, so the
    energy drifts, but as h^4 (4 -> 8 substeps: at least 8 times less; observed 16-30) and, at an
    eighth of the control period, by less than 1e-3 of the energy (observed <= 5.5e-5)."""
    drifts = []
    for n in (4, 8):
        params = dataclasses.replace(PARAMS[system], substeps=n)
        s = random_states(params, 500, np.random.default_rng(2), q_max=np.pi, qd_max=2.0)
        k = int(round(10.0 / params.dt))
        e = physics.energy(physics.rollout(s, np.zeros((len(s), k)), params), params)  # (500, k + 1)
        drifts.append(np.abs(e - e[:, :1]).max(1) / (np.abs(e).max(1) + 1.0))
    assert drifts[1].max() < 1e-3 and drifts[1].max() < drifts[0].max() / 8, (drifts[0].max(), drifts[1].max())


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
    ours = physics.derivative(state, np.float64(torque), PARAMS["acrobot"])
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
    thd, thdd = physics.derivative(np.array([theta, theta_dot]), np.float64(u), p)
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
def test_positions_are_a_chain_of_joints(data) -> None:
    """The base at the origin, then point ``k + 1`` placed by joint ``k`` from point ``k``: at the fixed
    length of a rigid link (a revolute joint), or at the distance ``|q_k|`` (a prismatic joint)."""
    system = data.draw(st.sampled_from(sorted(PARAMS)))
    params = PARAMS[system]
    s = np.array(data.draw(st.tuples(*[st.floats(-10, 10)] * params.state_dim)))
    pts = physics.positions(s, params)
    rest = physics.positions(np.zeros(params.state_dim), params)
    np.testing.assert_array_equal(pts[0], [0.0, 0.0])
    for k, kind in enumerate(params.joints):
        length = np.linalg.norm(pts[k + 1] - pts[k])
        expected = abs(s[k]) if kind == physics.PRISMATIC else np.linalg.norm(rest[k + 1] - rest[k])
        assert length == pytest.approx(expected, rel=1e-12, abs=1e-12), (k, kind)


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
        PendulumParams(g=-1.0)
    with pytest.raises(ValueError, match=r"AcrobotParams\.dt must be a finite positive"):
        AcrobotParams(dt=0.0)
    with pytest.raises(ValueError, match=r"AcrobotParams\.l2 must be a finite positive"):
        AcrobotParams(l2=float("nan"))
    with pytest.raises(ValueError, match=r"substeps must be an int in \[1, 1000\], got 0"):
        PendulumParams(substeps=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        PendulumParams().g = 9.81  # type: ignore[misc]
    assert physics.params_for("acrobot", g=1.6).g == 1.6
    assert physics.params_for("cartpole", rail=1.8).rail == 1.8
