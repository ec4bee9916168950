"""The cartpole: CartPole-v1's equations and rules, its Lagrangian, dm_control's swing-up reward,
and a swing-up that a 10 N motor achieves within the episode."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import solve_continuous_are

import lagnet_envs  # noqa: F401 - registers the ids
from lagnet_envs import physics, tasks
from lagnet_envs.systems import cartpole
from lagnet_envs.systems.cartpole import CartPoleParams

P = CartPoleParams()
SETTINGS = settings(max_examples=60, deadline=None)
finite = {"allow_nan": False, "allow_infinity": False}
positions_ = st.floats(-3.0, 3.0, **finite)
angles = st.floats(-np.pi, np.pi, **finite)
velocities = st.floats(-8.0, 8.0, **finite)
forces = st.floats(-10.0, 10.0, **finite)


def gym_order(s: np.ndarray) -> np.ndarray:
    """Our ``(x, theta, x_dot, theta_dot)`` as CartPole-v1's ``(x, x_dot, theta, theta_dot)`` (its own inverse)."""
    return s[..., [0, 2, 1, 3]]


# --------------------------------------------------------------------------- CartPole-v1


def test_defaults_are_cartpole_v1s() -> None:
    ref = CartPoleEnv()
    assert (P.g, P.m_cart, P.m_pole, P.l, P.max_force, P.dt, P.rail) == (
        ref.gravity,
        ref.masscart,
        ref.masspole,
        ref.length,
        ref.force_mag,
        ref.tau,
        ref.x_threshold,
    )
    assert cartpole.THETA_THRESHOLD == ref.theta_threshold_radians
    assert gym.spec("LagCartPolePixel-v0").max_episode_steps == gym.spec("CartPole-v1").max_episode_steps == 500
    assert P.joints == (physics.PRISMATIC, physics.REVOLUTE) and (P.q_dim, P.state_dim) == (2, 4)


@SETTINGS
@given(state=st.tuples(positions_, angles, velocities, velocities), action=st.sampled_from([0, 1]))
def test_derivative_is_cartpole_v1s_euler_step(state, action) -> None:
    """CartPole-v1's Euler step is ``s + tau * f(s)``: its finite difference is our derivative.

    rtol 1e-9: differencing a step of tau = 0.02 loses about 2 digits of the 16.
    """
    s = np.array(state)
    ref = CartPoleEnv()
    ref.reset(seed=0)
    ref.state = gym_order(s)
    ref.step(action)
    theirs = (gym_order(np.asarray(ref.state)) - s) / ref.tau
    ours = physics.derivative(s, np.float64(10.0 if action else -10.0), P)
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("action", [0, 1])
def test_rk4_and_cartpole_v1_agree_at_first_order(action: int) -> None:
    """From the same states, one RK4 step and one CartPole-v1 Euler step of the same small dt differ
    by O(dt^2): halving dt divides the largest difference by about 4 (observed 3.99-4.0)."""
    rng = np.random.default_rng(0)
    states = np.concatenate([rng.uniform(-1, 1, (50, 1)), rng.uniform(-np.pi, np.pi, (50, 1)),
                             rng.uniform(-2, 2, (50, 2))], 1)  # fmt: skip
    force = 10.0 if action else -10.0
    diffs = []
    for dt in (1e-3, 5e-4, 2.5e-4):
        ref = CartPoleEnv()
        ref.reset(seed=0)
        ref.tau = dt
        theirs = []
        for s in states:
            ref.state, ref.steps_beyond_terminated = gym_order(s), None  # any state, terminal or not
            ref.step(action)
            theirs.append(gym_order(np.asarray(ref.state)))
        ours = physics.rk4_step(states, np.full(len(states), force), P, dt=dt)
        diffs.append(np.abs(ours - np.array(theirs)).max())
    assert diffs[0] < 1e-4  # first order: both move by dt f(s) = O(1e-2)
    for a, b in zip(diffs, diffs[1:], strict=False):
        assert 3.5 < a / b < 4.5, diffs


def test_balance_rules_are_cartpole_v1s() -> None:
    """Reset (same seed, same start), reward and termination of LagCartPole-v0 against CartPole-v1's."""
    ours, theirs = gym.make("LagCartPole-v0").unwrapped, CartPoleEnv()
    for seed in range(20):
        _, info = ours.reset(seed=seed)
        obs, _ = theirs.reset(seed=seed)
        np.testing.assert_array_equal(gym_order(info["state"]), theirs.state)
    rng = np.random.default_rng(0)
    for _ in range(300):  # states around both thresholds
        s = np.array([rng.uniform(-2.6, 2.6), rng.uniform(-0.25, 0.25), rng.uniform(-1, 1), rng.uniform(-1, 1)])
        ours.reset(options={"state": s})
        theirs.reset(seed=0)
        theirs.state = gym_order(s)
        action = int(rng.integers(0, 2))
        _, r, term, trunc, info = ours.step(action)
        _, r_ref, term_ref, _, _ = theirs.step(action)
        # the termination of the state reached: ours after RK4, theirs after Euler, so compare on
        # our state with CartPole-v1's own thresholds, and against theirs where both steps agree
        x, th = info["state"][:2]
        assert term == (abs(x) > theirs.x_threshold or abs(th) > theirs.theta_threshold_radians)
        x_ref, th_ref = theirs.state[0], theirs.state[2]
        margin = min(abs(abs(x_ref) - 2.4), abs(abs(th_ref) - theirs.theta_threshold_radians))
        if margin > 1e-3:  # RK4 and Euler states differ by ~1e-4 in one step
            assert term == term_ref
        assert r == r_ref == 1.0 and not trunc


# --------------------------------------------------------------------------- the Lagrangian


@SETTINGS
@given(state=st.tuples(positions_, angles, velocities, velocities), u=forces)
def test_euler_lagrange_of_the_analytic_lagrangian(state, u) -> None:
    """D q_ddot + D_dot q_dot - dT/dq + dV/dq = B u holds for the physics' accelerations, with the
    public D, V, B and their derivatives written out: dD12/dtheta = -m l sin, dV/dtheta = -m g l sin.

    The pole, a uniform rod of length 2 l, has 4/3 m l^2 = m l^2 + m (2 l)^2 / 12 about its hinge.
    """
    s = np.array(state)
    x, th, xd, thd = s
    m, l, g, total = P.m_pole, P.l, P.g, P.m_cart + P.m_pole
    q = s[:2]
    d = physics.mass_matrix(q, P)
    np.testing.assert_allclose(d, [[total, m * l * np.cos(th)], [m * l * np.cos(th), m * l**2 + m * (2 * l) ** 2 / 12]],
                               rtol=1e-15, atol=1e-15)  # fmt: skip
    assert physics.potential(q, P) == pytest.approx(m * g * l * np.cos(th), rel=1e-15, abs=1e-15)
    np.testing.assert_array_equal(physics.input_matrix(q, P), [[1.0], [0.0]])
    dd_dth = np.array([[0.0, -m * l * np.sin(th)], [-m * l * np.sin(th), 0.0]])  # dD/dx = 0
    dv = np.array([0.0, -m * g * l * np.sin(th)])
    qd = s[2:]
    qdd = physics.derivative(s, u, P)[2:]
    residual = d @ qdd + thd * dd_dth @ qd - np.array([0.0, 0.5 * qd @ dd_dth @ qd]) + dv - np.array([u, 0.0])
    np.testing.assert_allclose(residual, 0.0, atol=1e-12 * (1 + np.abs(qdd).max() + qd @ qd))
    # and the energy is the kinetic energy of cart and rod plus the rod's potential
    kinetic = 0.5 * total * xd**2 + m * l * np.cos(th) * xd * thd + 0.5 * (4 / 3) * m * l**2 * thd**2
    assert physics.energy(s, P) == pytest.approx(kinetic + m * g * l * np.cos(th), rel=1e-12, abs=1e-12)


def test_energy_conserved_without_force_and_changed_by_its_work() -> None:
    """Free, the energy is conserved over a long swing; under a constant force u it changes by the
    work u (x - x0) (drift / mismatch observed 8e-8 J / 1e-6 J over 2 s at dt = 0.02 s)."""
    s0 = np.array([0.3, 2.5, -0.4, 3.0])
    e = physics.energy(physics.rollout(s0[None], np.zeros((1, 100)), P)[0], P)
    assert np.abs(e - e[0]).max() < 1e-6
    traj = physics.rollout(s0[None], np.full((1, 100), 4.0), P)[0]
    gained = physics.energy(traj, P) - physics.energy(s0, P)
    np.testing.assert_allclose(gained, 4.0 * (traj[:, 0] - s0[0]), atol=5e-6)


# --------------------------------------------------------------------------- observations


def test_prismatic_coordinate_not_wrapped_revolute_one_on_the_circle() -> None:
    env = gym.make("LagCartPoleSwingup-v0")
    s = np.array([5.5, 2 * np.pi + 0.3, -1.0, 2.0])  # the cart off the drawn rail, the pole once around
    obs, info = env.reset(options={"state": s})
    np.testing.assert_array_equal(info["state"], s)  # the true state: nothing wrapped
    np.testing.assert_allclose(obs, [5.5, np.cos(0.3), np.sin(0.3), -1.0, 2.0], rtol=1e-6)
    assert obs in env.observation_space


# --------------------------------------------------------------------------- dm_control's reward


def dm_tolerance(x, margin, sigmoid="gaussian", value_at_margin=0.1):
    """dm_control's ``rewards.tolerance`` with ``bounds=(0, 0)``, as written there."""
    d = np.abs(x) / margin
    if sigmoid == "gaussian":
        scale = np.sqrt(-2 * np.log(value_at_margin))
        value = np.exp(-0.5 * (d * scale) ** 2)
    else:
        scale = np.sqrt(1 - value_at_margin)
        value = np.where(abs(d * scale) < 1, 1 - (d * scale) ** 2, 0.0)
    return np.where(x == 0, 1.0, value)


@SETTINGS
@given(x=st.floats(-50, 50, **finite), margin=st.floats(0.1, 10), v=st.floats(0.01, 0.99))
def test_tolerance_is_dm_controls(x, margin, v) -> None:
    for sigmoid in ("gaussian", "quadratic"):
        ours = tasks.tolerance(np.float64(x), margin=margin, sigmoid=sigmoid, value_at_margin=v)
        assert ours == pytest.approx(dm_tolerance(x, margin, sigmoid, v), rel=1e-12, abs=1e-15)
    # the value at the margin, and 1 inside the bounds
    assert tasks.tolerance(np.float64(margin), margin=margin, value_at_margin=v) == pytest.approx(v, rel=1e-12)
    assert tasks.tolerance(np.float64(x), bounds=(x - 1.0, x + 1.0), margin=margin) == 1.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"margin": 0.0}, r"margin must be > 0, got 0\.0"),
        ({"margin": 1.0, "sigmoid": "cosine"}, r"unknown sigmoid 'cosine'; expected one of \('gaussian', 'quad"),
        ({"margin": 1.0, "bounds": (1.0, -1.0)}, r"lower <= upper, got \(1\.0, -1\.0\)"),
        ({"margin": 1.0, "value_at_margin": 0.0}, r"value_at_margin of the gaussian sigmoid must be in \(0, 1\)"),
        ({"margin": 1.0, "value_at_margin": 1.0, "sigmoid": "quadratic"}, r"must be in \[0, 1\), got 1\.0"),
    ],
)
def test_tolerance_rejects_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        tasks.tolerance(0.5, **kwargs)


def test_swingup_reward_is_dm_controls() -> None:
    """``upright * small_control * small_velocity * centered`` of the state reached and the action."""
    env = gym.make("LagCartPoleSwingup-v0").unwrapped
    rng = np.random.default_rng(0)
    for _ in range(300):
        s = np.array([rng.uniform(-4, 4), rng.uniform(-np.pi, np.pi), rng.uniform(-3, 3), rng.uniform(-9, 9)])
        a = rng.uniform(-1.5, 1.5)
        env.reset(options={"state": s})
        _, r, term, trunc, info = env.step(np.array([a], np.float32))
        x, th, _, thd = info["state"]
        u = np.clip(np.float32(a), -1, 1)  # the control dm_control sees: the clipped action
        expected = ((np.cos(th) + 1) / 2 * (4 + dm_tolerance(u, 1.0, "quadratic", 0.0)) / 5
                    * (1 + dm_tolerance(thd, 5.0)) / 2 * (1 + dm_tolerance(x, 2.0)) / 2)  # fmt: skip
        assert r == pytest.approx(float(expected), rel=1e-12)
        assert 0.0 <= r <= 1.0 and not trunc
        assert term == (abs(x) > P.rail)  # the cart off the rail: the edge of the view
    task = env.task
    up, down = np.zeros(4), np.array([0.0, np.pi, 0.0, 0.0])
    assert task.reward(up, np.float64(0.0), up) == 1.0  # balanced, centred, at rest, no force
    assert task.reward(up, np.float64(10.0), up) == pytest.approx(0.8)  # full force costs a fifth
    assert task.reward(up, np.float64(0.0), down) == 0.0  # hanging down: upright = 0


def test_swingup_start_is_dm_controls() -> None:
    """Hanging down with N(0, 0.01^2) noise on x, theta - pi and both velocities."""
    env = gym.make("LagCartPoleSwingup-v0")
    starts = np.array([env.reset(seed=seed)[1]["state"] for seed in range(2000)])
    noise = starts - [0.0, np.pi, 0.0, 0.0]
    np.testing.assert_allclose(noise.std(0), 0.01, rtol=0.06)  # 2000 draws: the std within ~3 %
    np.testing.assert_allclose(noise.mean(0), 0.0, atol=1e-3)


# --------------------------------------------------------------------------- a swing-up is possible


def lqr_gain(params: CartPoleParams) -> np.ndarray:
    """The LQR gain about the upright rest, from the linearized Lagrangian (D0 q_ddot = -K q + B u)."""
    k = params.coefficients
    d0 = np.array([[k.total_mass, k.polemass_length], [k.polemass_length, k.pole_inertia]])
    stiffness = np.array([[0.0, 0.0], [0.0, -k.polemass_length * k.g]])  # d^2V/dq^2 at the top
    a = np.block([[np.zeros((2, 2)), np.eye(2)], [-np.linalg.solve(d0, stiffness), np.zeros((2, 2))]])
    b = np.concatenate([np.zeros((2, 1)), np.linalg.solve(d0, [[1.0], [0.0]])])
    q, r = np.diag([1.0, 10.0, 1.0, 1.0]), np.array([[0.1]])
    return (np.linalg.solve(r, b.T @ solve_continuous_are(a, b, q, r)))[0]


def swingup_action(s: np.ndarray, gain: np.ndarray, params: CartPoleParams) -> np.ndarray:
    """Energy pumping (Astrom-Furuta) with a spring-damper keeping the cart centred, then LQR near the top."""
    k = params.coefficients
    x, th, xd, thd = s
    th_up = (th + np.pi) % (2 * np.pi) - np.pi
    energy = 0.5 * k.pole_inertia * thd**2 + k.polemass_length * k.g * (np.cos(th) - 1.0)  # 0 balanced at rest
    if abs(th_up) < 0.35 and abs(energy) < 0.25:
        force = -gain @ np.array([x, th_up, xd, thd])
    else:  # the pole gains energy when the cart accelerates against theta_dot cos(theta)
        force = 50.0 * energy * thd * np.cos(th) - 10.0 * x - 10.0 * xd
    return np.array([np.clip(force / params.max_force, -1.0, 1.0)], np.float32)


def test_a_10_newton_motor_swings_the_pole_up_within_the_episode() -> None:
    """With the Box action's +-10 N (dm_control's gear), a simple controller on the true state swings
    the pole up from the hanging start and balances it with the cart centred, well within the 500 steps.

    Observed over these seeds: upright (|theta| < 0.1 rad for good) from step 132-138 (2.7 s), the
    cart within 1.81 m of the centre, return 422-428 of at most 500.
    """
    env = gym.make("LagCartPoleSwingup-v0")
    gain = lqr_gain(P)
    for seed in range(3):
        _, info = env.reset(seed=seed)
        ret, states = 0.0, []
        for _ in range(500):
            _, r, term, trunc, info = env.step(swingup_action(info["state"], gain, P))
            ret += r
            states.append(info["state"])
        assert trunc and not term
        states = np.array(states)
        th_up = np.abs((states[:, 1] + np.pi) % (2 * np.pi) - np.pi)
        assert np.all(th_up[200:] < 0.1), seed  # up by 4 s and stays up
        assert np.abs(states[:, 0]).max() < 2.0  # on the drawn rail all along
        assert ret > 400, (seed, ret)


# --------------------------------------------------------------------------- the edge of the view


def test_the_swingup_cart_never_leaves_the_view() -> None:
    """Pushing one way for the whole episode used to carry the swing-up's cart to x = 454 m, where every
    frame is the rail alone. The episode ends when the cart passes the rail's end (|x| > 2.4 m, as
    CartPole-v1's), and every frame until then shows the whole cart."""
    env = gym.make("LagCartPoleSwingupPixel-v0")
    env.reset(seed=0)
    cart = round(255 * cartpole.CARTPOLE_SCENE.cart_level)
    for t in range(500):
        obs, _, term, trunc, info = env.step(np.array([1.0], np.float32))
        frame = obs[-1]
        if term:
            break
        assert abs(info["state"][0]) <= P.rail
        cols = np.flatnonzero((frame == cart).any(0))  # fully covered cart pixels
        assert cols.size and cols.max() < frame.shape[-1] - 1, t  # the cart's end inside the frame
    assert term and not trunc and P.rail < info["state"][0] < P.rail + 0.5, (t, info["state"])
