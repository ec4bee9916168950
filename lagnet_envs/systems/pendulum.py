"""The pendulum: gymnasium's Pendulum-v1, a uniform rod hinged at one end, declared once.

``state = (theta, theta_dot)``, ``theta = 0`` upright, positive counter-clockwise (as
gymnasium draws it); a torque ``u`` at the hinge:
``theta_ddot = 3 g / (2 l) sin(theta) + 3 u / (m l^2)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from lagnet_envs.physics import REVOLUTE, Params
from lagnet_envs.render import pivot_view_extent
from lagnet_envs.systems import Anchor, Body, Joint, System, UniformStarts, register
from lagnet_envs.tasks import Task, angle_normalize, checked_speed, is_one_state

__all__ = [
    "PendulumParams",
    "PendulumCoefficients",
    "PendulumTask",
    "pendulum_rates",
    "pendulum_reward",
    "PENDULUM_V1_MAX_SPEED",
    "SYSTEM",
]

#: Gymnasium's Pendulum-v1 clips the angular velocity to this (rad/s); lagnet's pendulum
#: integrates without clipping (its reward is unbounded below): Pendulum-v1's reward range is
#: ``PendulumTask().reward_floor(PENDULUM_V1_MAX_SPEED)`` to 0.
PENDULUM_V1_MAX_SPEED = 8.0


class PendulumCoefficients(NamedTuple):
    """The pendulum's Lagrangian in two numbers: ``D = inertia``, ``V = gravity cos(theta)``."""

    inertia: float  # m l^2 / 3, the rod's moment of inertia about the hinge (kg m^2)
    gravity: float  # m g l / 2 (J)


@dataclass(frozen=True)
class PendulumParams(Params):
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


def pendulum_rates(s: list, u, k: PendulumCoefficients, xp=np) -> list:
    """``d/dt (theta, theta_dot)``: gravity's torque about the hinge plus ``u``, over the inertia."""
    th, thd = s
    inertia, gravity = k
    return [thd, (gravity * xp.sin(th) + u) / inertia]


def mass_matrix(q: np.ndarray, params: PendulumParams) -> np.ndarray:
    return np.full(q.shape[:-1] + (1, 1), params.coefficients.inertia)


def potential(q: np.ndarray, params: PendulumParams) -> np.ndarray:
    """Zero with the rod horizontal."""
    return params.coefficients.gravity * np.cos(q[..., 0])


def input_matrix(q: np.ndarray, params: PendulumParams) -> np.ndarray:
    return np.ones(q.shape[:-1] + (1, 1))


def kinematics(s: list, p: PendulumParams, xp=np) -> list:
    """The pivot and the rod's end: ``theta = 0`` up, positive counter-clockwise."""
    th = s[0]
    return [(0.0, 0.0), (-p.l * xp.sin(th), p.l * xp.cos(th))]


def bodies(p: PendulumParams, arm_width: float) -> tuple[Body, ...]:
    return (Body("rod", Anchor(0), Anchor(1), width=arm_width * p.reach, joint=0),)


def extent(p: PendulumParams, arm_width: float) -> float:
    return pivot_view_extent(p.reach, arm_width)


def pendulum_reward(th: float | np.ndarray, thd: float | np.ndarray, u: float | np.ndarray) -> float | np.ndarray:
    """Pendulum-v1's reward ``-(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)``, ``theta`` wrapped.

    ``x * x``, not ``x**2``: numpy's scalar power can differ from the array square by one ulp.
    """
    th = angle_normalize(th)
    return -(th * th + 0.1 * (thd * thd) + 0.001 * (u * u))


@dataclass(frozen=True)
class PendulumTask(Task):
    """Gymnasium's Pendulum-v1: swing up and balance.

    ## Description
    Gymnasium's Pendulum-v1 (a uniform rod of mass ``m`` and length ``l`` hinged at one
    end, ``theta = 0`` upright), integrated with RK4 over ``dt`` with the torque held
    constant, and without Pendulum-v1's velocity clipping.

    ## Action Space
    ``Box(-2, 2, (1,), float32)``: the torque at the hinge (N m); values outside are clipped.

    ## Rewards
    ``-(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)`` with ``theta`` wrapped to ``[-pi, pi)``,
    computed on the state before the step; at most 0, and unbounded below: the velocity is not
    clipped, so a pendulum spinning at ``w`` rad/s pays at least ``0.1 w^2`` per step
    (Pendulum-v1's range ``[-16.27, 0]`` holds only within its clipped speed of 8 rad/s).

    ## Starting State
    ``theta ~ U(-pi, pi)``, ``theta_dot ~ U(-1, 1)``.

    ## Episode End
    Never terminates; truncated after 200 steps by ``TimeLimit``.

    ## Version History
    * v0: initial version.
    """

    params: PendulumParams = PendulumParams()
    name = "swingup"
    env_ids = ("LagPendulumPixel-v0", "LagPendulum-v0")
    episode_steps = 200
    discrete_ok = False
    # About a quarter of the small swing's period (1.6 s): the torque keeps its sign while the swing keeps
    # its direction, so random episodes pump the pendulum round the circle, which i.i.d. torques of at most
    # 0.4 of gravity's rarely do (docs/experiments.md)
    random_correlation = 0.33

    @property
    def reward_range(self) -> tuple[float, float]:
        """``(-inf, 0)``: the velocity is not clipped, so the reward is unbounded below."""
        return -math.inf, 0.0

    def reward_floor(self, max_speed: float) -> float:
        """The reward at ``theta = -pi`` spinning at ``max_speed`` under the full torque: the lowest of any
        step from a state within that speed (``reward_floor(8.0)`` is Pendulum-v1's lower bound, -16.27)."""
        return float(pendulum_reward(-np.pi, checked_speed(max_speed), self.params.max_torque))

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(low=[-np.pi, -1.0], high=[np.pi, 1.0])

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        if is_one_state(state, 2) and isinstance(torque, float):  # np.float64 is a float
            th, thd = state.tolist()
            return np.float64(pendulum_reward(th, thd, float(torque)))
        return pendulum_reward(state[..., 0], state[..., 1], torque)


SYSTEM = register(
    System(
        name="pendulum",
        params=PendulumParams,
        joints=(Joint("theta", REVOLUTE),),
        rates=pendulum_rates,
        mass_matrix=mass_matrix,
        potential=potential,
        input_matrix=input_matrix,
        kinematics=kinematics,
        bodies=bodies,
        extent=extent,
        tasks=(PendulumTask,),
        # the angle anywhere on the circle, the velocity in +-8 rad/s (Pendulum-v1's clip)
        wide=UniformStarts((np.pi, 8.0), blocks=True),
        default_size=(10_000, 10),  # the paper's
        reference="gymnasium Pendulum-v1",
    )
)
