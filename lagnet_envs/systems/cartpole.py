"""The cartpole: gymnasium's CartPole-v1 physics with its balance task and dm_control's swing-up.

``state = (x, theta, x_dot, theta_dot)``, ``q = (x, theta)``: the cart's position on the rail
(m, positive to the right) and the pole's angle from upright (rad, positive clockwise, i.e. the
pole tilting towards ``+x``), as gymnasium's CartPole-v1 (whose own state vector is ordered
``(x, x_dot, theta, theta_dot)``); the input is a horizontal force on the cart (N). CartPole-v1's
equations are the Euler-Lagrange equations of a uniform rod of length ``2 l`` hinged at its end
on the cart (see :func:`cartpole_rates`).

The rail has no walls (an impact is not a Lagrangian system); the edge of the view is the
drawn rail's end, ``|x| = rail``, where both tasks end the episode (CartPole-v1's balance
bound; the swing-up too, so that a cart never leaves the camera's view).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from lagnet_envs.physics import PRISMATIC, REVOLUTE, SCALAR_ERRORS, SCALAR_EXACT, Params, ScalarMath
from lagnet_envs.systems import Anchor, Body, Joint, Policy, System, UniformStarts, register
from lagnet_envs.tasks import NORMALIZED_ACTION_GRID, Task, is_one_state, tolerance

__all__ = [
    "CartPoleParams",
    "CartPoleCoefficients",
    "CartPoleScene",
    "CARTPOLE_SCENE",
    "CartPoleTask",
    "CartPoleBalanceTask",
    "CartPoleSwingupTask",
    "THETA_THRESHOLD",
    "CENTRING_GAINS",
    "cartpole_rates",
    "cartpole_extent",
    "cartpole_fell",
    "cartpole_swingup_reward",
    "SYSTEM",
]

#: CartPole-v1's bound on ``|theta|`` (rad), 12 degrees, in gymnasium's expression.
THETA_THRESHOLD = 12 * 2 * math.pi / 360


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
class CartPoleParams(Params):
    """Physical constants of the cartpole (gymnasium's CartPole-v1 defaults).

    A cart on a frictionless horizontal rail, and a pole, a uniform rod of length ``2 l``,
    hinged at its end on the cart; a horizontal force ``u`` pushes the cart. The rail itself
    is unbounded (no walls: a learned Lagrangian cannot represent an impact); ``rail`` is the
    half-length the camera draws and both tasks' bound on ``|x|``.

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


def cartpole_rates(s: list, u, k: CartPoleCoefficients, xp=np) -> list:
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


def mass_matrix(q: np.ndarray, params: CartPoleParams) -> np.ndarray:
    k = params.coefficients
    d12 = k.polemass_length * np.cos(q[..., 1])
    d11, d22 = np.full_like(d12, k.total_mass), np.full_like(d12, k.pole_inertia)
    return np.stack([np.stack([d11, d12], -1), np.stack([d12, d22], -1)], -2)


def potential(q: np.ndarray, params: CartPoleParams) -> np.ndarray:
    """Zero with the pole horizontal."""
    k = params.coefficients
    return k.polemass_length * k.g * np.cos(q[..., 1])


def input_matrix(q: np.ndarray, params: CartPoleParams) -> np.ndarray:
    b = np.zeros(q.shape[:-1] + (2, 1))
    b[..., 0, 0] = 1.0  # the force pushes the cart; the hinge is free
    return b


def kinematics(s: list, p: CartPoleParams, xp=np) -> list:
    """The rail's centre, the cart's hinge ``(x, 0)`` and the pole's tip, ``theta = 0`` up and
    positive angles clockwise (the tip towards ``+x``), as gymnasium draws it."""
    x, th = s[0], s[1]
    reach = 2.0 * p.l
    return [(0.0, 0.0), (x, 0.0), (x + reach * xp.sin(th), reach * xp.cos(th))]


# --------------------------------------------------------------------------- the camera


@dataclass(frozen=True)
class CartPoleScene:
    """What the cartpole's fixed camera shows, lengths in units of the pole's length ``2 l``.

    The view is centred on the rail's middle and spans ``+-(rail + margin)`` on both axes:
    with the default ``rail = 2.4`` m (CartPole-v1's bound) and ``2 l = 1`` m, ``+-3`` m, so the
    cart is whole in view up to ``|x| = 2.5`` m (at the bound, its end is 0.1 m inside) and the
    pole, even lying flat outwards, up to ``|x| = 1.875`` m (dm_control's rail ends at 1.8 m).
    The bodies are told apart by their brightness as well as their shape: the pole white, the
    cart gray, the rail dim.

    Attributes:
        cart_length, cart_height: the cart, a capsule (a rounded box) centred on the hinge.
        rail_width: the rail, a static line through the hinge's height from ``-rail`` to ``rail``.
        margin: the view's half-side beyond the rail's ends.
        pole_level, cart_level, rail_level: the brightness of each body, a fraction of 255.
    """

    cart_length: float = 1.0
    cart_height: float = 0.4
    rail_width: float = 0.2
    margin: float = 0.6
    pole_level: float = 1.0
    cart_level: float = 0.5
    rail_level: float = 0.25


#: The scene every cartpole frame is drawn with.
CARTPOLE_SCENE = CartPoleScene()


def cartpole_extent(params: CartPoleParams, scene: CartPoleScene = CARTPOLE_SCENE) -> float:
    """Half the side of the cartpole's view (m): the rail's half-length plus the scene's margin."""
    return params.rail + scene.margin * params.reach


def bodies(p: CartPoleParams, arm_width: float, scene: CartPoleScene = CARTPOLE_SCENE) -> tuple[Body, ...]:
    """The pole (``arm_width * 2 l`` wide, drawn from its tip to the hinge), the cart (a capsule whose
    segment, caps excluded, is centred on the hinge; the arm that joins the pole's hinge to the cart's
    left end lies within the cart) and the static rail."""
    reach = p.reach
    half_cart = 0.5 * (scene.cart_length - scene.cart_height) * reach
    return (
        Body("pole", Anchor(2), Anchor(1), width=arm_width * reach, level=scene.pole_level, parent=1, joint=1),
        Body("cart", Anchor(1, (-half_cart, 0.0)), Anchor(1, (half_cart, 0.0)), width=scene.cart_height * reach,
             level=scene.cart_level, joint=0),  # fmt: skip
        Body("rail", Anchor(None, (-p.rail, 0.0)), Anchor(None, (p.rail, 0.0)), width=scene.rail_width * reach,
             level=scene.rail_level),  # fmt: skip
    )


def extent(p: CartPoleParams, arm_width: float) -> float:
    return cartpole_extent(p)


# --------------------------------------------------------------------------- tasks


def cartpole_fell(x, th, rail: float):
    """CartPole-v1's termination: the cart beyond ``+-rail`` or the pole beyond 12 degrees (nan: False)."""
    return (x < -rail) | (x > rail) | (th < -THETA_THRESHOLD) | (th > THETA_THRESHOLD)


def cartpole_off_rail(x, rail: float):
    """The swing-up's termination: the cart beyond ``+-rail``, the end of the drawn rail (nan: False)."""
    return (x < -rail) | (x > rail)


def cartpole_swingup_reward(x, th, thd, u, xp=np):
    """dm_control's smooth cartpole reward, in ``[0, 1]``: ``upright * centered * small_control * small_velocity``.

    ``upright = (cos theta + 1) / 2``; ``centered = (1 + tolerance(x, margin=2)) / 2``;
    ``small_control = (4 + tolerance(u, margin=1, value_at_margin=0, sigmoid="quadratic")) / 5``
    with ``u`` the action in ``[-1, 1]`` (the force over ``max_force``); ``small_velocity = (1 +
    tolerance(theta_dot, margin=5)) / 2``. Multiplied in dm_control's order.
    """
    upright = (xp.cos(th) + 1.0) / 2.0
    centered = (1.0 + tolerance(x, margin=2.0, xp=xp)) / 2.0
    small_control = (4.0 + tolerance(u, margin=1.0, value_at_margin=0.0, sigmoid="quadratic", xp=xp)) / 5.0
    small_velocity = (1.0 + tolerance(thd, margin=5.0, xp=xp)) / 2.0
    return upright * small_control * small_velocity * centered


_DESCRIPTION = """
    ## Description
    Gymnasium's CartPole-v1: a cart on a frictionless rail and a pole (a uniform rod of
    length ``2 l``) hinged on it, pushed by a horizontal force; CartPole-v1's equations
    and constants (cart 1 kg, pole 0.1 kg, ``l = 0.5`` m, ``g = 9.8``, 10 N, ``dt = 0.02`` s),
    integrated with RK4 over ``dt`` with the force held constant instead of Euler.
    ``theta = 0`` is upright, positive clockwise (the pole tilting towards ``+x``), as
    CartPole-v1. The rail has no walls (the physics stays a Lagrangian system): the edge of
    the view is the end of the drawn rail, ``|x| = rail`` (2.4 m), where every episode ends;
    the camera shows ``x`` in ``+-3`` m, so the whole cart is in view until then. Frames show
    the pole white, the cart gray and the rail dim, on black
    (:class:`lagnet_envs.systems.cartpole.CartPoleScene`).
"""


@dataclass(frozen=True)
class CartPoleTask(Task):
    """What the cartpole's two tasks share: two discrete actions (push left, push right, at
    ``max_force``) or a Box action in ``[-1, 1]`` times ``max_force`` (dm_control's gear)."""

    params: CartPoleParams = CartPoleParams()
    num_discrete = 2
    normalized = True
    terminates = True
    episode_steps = 500
    goal_state = (0.0, 0.0, 0.0, 0.0)  # the pole upright over the cart at the rail's centre


@dataclass(frozen=True)
class CartPoleBalanceTask(CartPoleTask):
    __doc__ = """Gymnasium's CartPole-v1: keep the pole within 12 degrees and the cart within the rail; +1 per step.
""" + _DESCRIPTION + """
    ## Action Space
    ``Discrete(2)``: push the cart left (0, -10 N) or right (1, +10 N), as CartPole-v1; with
    ``continuous=True``, ``Box(-1, 1, (1,), float32)`` times 10 N (clipped).

    ## Rewards
    +1 for every step, the last one included.

    ## Starting State
    All four state variables ``~ U(-0.05, 0.05)``, drawn as CartPole-v1 draws them (the same
    seed gives the same start).

    ## Episode End
    Terminated when ``|theta| > 12`` degrees or ``|x| > rail`` (2.4 m); truncated after 500 steps.

    ## Version History
    * v0: initial version.
"""

    continuous: bool = False
    name = "balance"
    env_ids = ("LagCartPolePixel-v0", "LagCartPole-v0")

    @property
    def reward_range(self) -> tuple[float, float]:
        return 1.0, 1.0

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        # CartPole-v1 draws (x, x_dot, theta, theta_dot) ~ U(-0.05, 0.05) in that order: the same
        # draws, reordered to (x, theta, x_dot, theta_dot), so a seed starts where CartPole-v1's does.
        x, xd, th, thd = rng.uniform(low=-0.05, high=0.05, size=(4,))
        return np.array([x, th, xd, thd])

    def terminated(self, state: np.ndarray) -> np.ndarray:
        if is_one_state(state, 4):
            x, th = state.tolist()[:2]
            return np.bool_(cartpole_fell(x, th, self.params.rail))
        return cartpole_fell(state[..., 0], state[..., 1], self.params.rail)

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        """1 for every step, the one that ends the episode included (CartPole-v1's default reward)."""
        if next_state.ndim == 1:
            return np.float64(1.0)
        return np.ones(next_state.shape[:-1])


@dataclass(frozen=True)
class CartPoleSwingupTask(CartPoleTask):
    __doc__ = """dm_control's cartpole swing-up: start hanging down, reward :func:`cartpole_swingup_reward`.
""" + _DESCRIPTION + """
    ## Action Space
    ``Box(-1, 1, (1,), float32)``: the force over 10 N (clipped), as dm_control's cartpole
    (control in ``[-1, 1]``, actuator gear 10); with ``continuous=False``, ``Discrete(2)``.

    ## Rewards
    dm_control's smooth swing-up reward of the state reached and the action, in ``[0, 1]``:
    ``upright * centered * small_control * small_velocity``, with ``upright = (cos theta + 1) / 2``,
    ``centered = (1 + tolerance(x, margin=2)) / 2``, ``small_control = (4 + tolerance(u,
    margin=1, value_at_margin=0, sigmoid="quadratic")) / 5`` and ``small_velocity = (1 +
    tolerance(theta_dot, margin=5)) / 2``.

    ## Starting State
    Hanging down, as dm_control's: ``x, theta - pi, x_dot, theta_dot ~ N(0, 0.01^2)``.

    ## Episode End
    Terminated when the cart leaves the rail, ``|x| > rail`` (2.4 m): the edge of the view,
    beyond which a frame could no longer show the pole (dm_control's slider stops at 1.8 m
    against a joint limit; an impact is not a Lagrangian system, so here the episode ends, as
    CartPole-v1's does at the same bound). Truncated after 500 steps: dm_control's 10 s (1,000
    steps of 0.01 s there, 500 of CartPole-v1's 0.02 s here).

    ## Version History
    * v0: initial version (v0 before the rail bound never terminated).
"""

    continuous: bool = True
    name = "swingup"
    env_ids = ("LagCartPoleSwingupPixel-v0", "LagCartPoleSwingup-v0")

    @property
    def reward_range(self) -> tuple[float, float]:
        return 0.0, 1.0

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """dm_control's swing-up start: ``x, theta - pi, x_dot, theta_dot ~ N(0, 0.01^2)`` each."""
        noise = 0.01 * rng.standard_normal(4)
        return np.array([noise[0], np.pi + noise[1], noise[2], noise[3]])

    def terminated(self, state: np.ndarray) -> np.ndarray:
        if is_one_state(state, 4):
            return np.bool_(cartpole_off_rail(state.tolist()[0], self.params.rail))
        return cartpole_off_rail(state[..., 0], self.params.rail)

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        """The reward of the state reached (dm_control rewards the state after the step) and of the action."""
        t = self.params.max_input
        if is_one_state(next_state, 4) and isinstance(torque, float) and SCALAR_EXACT:
            x, th, _, thd = next_state.tolist()
            try:
                return np.float64(cartpole_swingup_reward(x, th, thd, float(torque) / t, ScalarMath))
            except SCALAR_ERRORS:  # math.cos(inf); numpy returns nan
                pass
        s = next_state
        return cartpole_swingup_reward(s[..., 0], s[..., 1], s[..., 3], torque / t)


# --------------------------------------------------------------------------- data collection

#: ``policy="centred"``: the random policy's forces plus a weak PD pull of the cart towards the
#: rail's centre, ``-(kp x + kd x_dot)`` with these gains (N/m, N s/m), so that long trajectories
#: keep the cart in the camera's view.
CENTRING_GAINS = (1.0, 1.0)


def _centring_noise(task: Task, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """The random part: uniform in ``[-1, 1]`` (a Box action), or in ``[0, 1)`` (the draw that
    picks a discrete action)."""
    return rng.uniform(-1.0, 1.0, size=shape) if task.continuous else rng.uniform(0.0, 1.0, size=shape)


def _centring_force(task: Task, state: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """The force (N) in ``state (N, 4)``: the random force plus the pull ``-(kp x + kd x_dot)``
    (:data:`CENTRING_GAINS`), saturated at ``max_force``; a Box action on the tasks'
    ``NORMALIZED_ACTION_GRID`` (so it replays exactly); with discrete actions, pushing right with
    probability ``1/2 + pull / (2 max_force)`` (clipped to [0, 1]), so the mean force is the pull."""
    t = task.params.max_input
    kp, kd = CENTRING_GAINS
    pull = -(kp * state[:, 0] + kd * state[:, 2]) / t
    if not task.continuous:
        return np.where(noise < 0.5 + 0.5 * pull, t, -t)
    u = np.clip(noise + pull, -1.0, 1.0)
    if task.normalized:
        u = np.round(u / NORMALIZED_ACTION_GRID) * NORMALIZED_ACTION_GRID
    return u * t


CENTRED = Policy(
    "centred",
    noise=_centring_noise,
    inputs=_centring_force,
    description="random forces plus a weak PD pull of the cart towards the rail's centre (keeps it in view)",
)

SYSTEM = register(
    System(
        name="cartpole",
        params=CartPoleParams,
        joints=(Joint("x", PRISMATIC), Joint("theta", REVOLUTE)),
        rates=cartpole_rates,
        mass_matrix=mass_matrix,
        potential=potential,
        input_matrix=input_matrix,
        kinematics=kinematics,
        bodies=bodies,
        extent=extent,
        tasks=(CartPoleBalanceTask, CartPoleSwingupTask),
        # (x, theta, x_dot, theta_dot) uniform in +- these (m, rad, m/s, rad/s), in one draw: the pole
        # anywhere on the circle and fast enough to go over the top (8 rad/s at the bottom, beyond the
        # 7.7 rad/s of the separatrix); the cart within 2 m of the rail's centre (a swing-up takes it
        # 1.5-1.7 m out, and a chart is only as wide as its data) at up to 1 m/s
        wide=UniformStarts((2.0, np.pi, 1.0, 8.0)),
        default_size=(10_000, 10),  # as the pendulum's
        policies=(CENTRED,),
        collection_policy="centred",
        reference="gymnasium CartPole-v1 (balance), dm_control cartpole swingup",
    )
)
