"""The acrobot: gymnasium's Acrobot-v1 with its "book" dynamics, declared once.

``state = (theta1, theta2, theta1_dot, theta2_dot)``, ``theta1 = 0`` hanging down, ``theta2``
relative to the first link, both positive counter-clockwise; the torque acts on the second
joint (the elbow).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from lagnet_envs.physics import REVOLUTE, SCALAR_ERRORS, SCALAR_EXACT, Params, ScalarMath
from lagnet_envs.render import pivot_view_extent
from lagnet_envs.systems import Anchor, Body, Joint, System, UniformStarts, register
from lagnet_envs.tasks import Task, is_one_state

__all__ = [
    "AcrobotParams",
    "AcrobotCoefficients",
    "AcrobotTask",
    "acrobot_inertia",
    "acrobot_rates",
    "acrobot_tip_up",
    "acrobot_reward",
    "SYSTEM",
]


class AcrobotCoefficients(NamedTuple):
    """The acrobot's Lagrangian: ``D11 = d11 + 2 coupling cos(theta2)``, ``D12 = d22 + coupling
    cos(theta2)``, ``D22 = d22``; ``V = -(gravity1 cos(theta1) + gravity2 cos(theta1 + theta2))``."""

    d11: float  # m1 lc1^2 + m2 (l1^2 + lc2^2) + i1 + i2 (kg m^2)
    d22: float  # m2 lc2^2 + i2 (kg m^2)
    coupling: float  # m2 l1 lc2 (kg m^2)
    gravity1: float  # (m1 lc1 + m2 l1) g (J)
    gravity2: float  # m2 lc2 g (J)


@dataclass(frozen=True)
class AcrobotParams(Params):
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

    @property
    def reach(self) -> float:
        return self.l1 + self.l2

    @property
    def max_input(self) -> float:
        """The bound of the input ``u`` (N m), whatever the action space."""
        return self.max_torque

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


def acrobot_inertia(c2, k: AcrobotCoefficients) -> tuple:
    """The entries ``(D11, D12, D22)`` of the acrobot's mass matrix, from ``c2 = cos(theta2)``."""
    d11, d22, h = k[:3]  # unpacked: a NamedTuple's attribute access costs more, once per RK4 stage
    return d11 + 2.0 * h * c2, d22 + h * c2, d22


def acrobot_rates(s: list, u, k: AcrobotCoefficients, xp=np) -> list:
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


def mass_matrix(q: np.ndarray, params: AcrobotParams) -> np.ndarray:
    d11, d12, d22 = acrobot_inertia(np.cos(q[..., 1]), params.coefficients)
    d22 = np.full_like(d11, d22)
    return np.stack([np.stack([d11, d12], -1), np.stack([d12, d22], -1)], -2)


def potential(q: np.ndarray, params: AcrobotParams) -> np.ndarray:
    """Zero with both links horizontal."""
    k = params.coefficients
    t1, t2 = q[..., 0], q[..., 1]
    return -(k.gravity1 * np.cos(t1) + k.gravity2 * np.cos(t1 + t2))


def input_matrix(q: np.ndarray, params: AcrobotParams) -> np.ndarray:
    b = np.zeros(q.shape[:-1] + (2, 1))
    b[..., 1, 0] = 1.0  # actuated at the elbow only
    return b


def kinematics(s: list, p: AcrobotParams, xp=np) -> list:
    """The pivot, the elbow and the tip: ``theta1 = 0`` hangs down, as gymnasium draws it."""
    t1, t2 = s[0], s[1]
    x1, y1 = p.l1 * xp.sin(t1), -p.l1 * xp.cos(t1)
    return [(0.0, 0.0), (x1, y1), (x1 + p.l2 * xp.sin(t1 + t2), y1 + -p.l2 * xp.cos(t1 + t2))]


def bodies(p: AcrobotParams, arm_width: float) -> tuple[Body, ...]:
    width = arm_width * p.reach
    return (
        Body("link1", Anchor(0), Anchor(1), width=width, joint=0),
        Body("link2", Anchor(1), Anchor(2), width=width, parent=0, joint=1),
    )


def extent(p: AcrobotParams, arm_width: float) -> float:
    return pivot_view_extent(p.reach, arm_width)


def acrobot_tip_up(t1, t2, xp=np):
    """Acrobot-v1's goal: the tip more than one link length above the pivot."""
    return -xp.cos(t1) - xp.cos(t1 + t2) > 1.0


def acrobot_reward(done):
    """Acrobot-v1's reward: -1 per step, 0 on the step that reaches the goal."""
    return done - 1.0


@dataclass(frozen=True)
class AcrobotTask(Task):
    """Gymnasium's Acrobot-v1: raise the tip above one link length; -1 per step until then.

    ## Description
    Gymnasium's Acrobot-v1 with its "book" dynamics: two links, the first hinged at the
    pivot (``theta1 = 0`` hanging down), the torque on the second joint; RK4 over
    ``dt = 0.2`` with the torque held constant and no velocity clipping.

    ## Action Space
    ``Discrete(3)``: torque ``-1, 0, +1`` N m; with ``continuous=True``,
    ``Box(-1, 1, (1,), float32)`` (clipped).

    ## Rewards
    -1 per step until the tip is one link length above the pivot, 0 on that step.

    ## Starting State
    All four state variables ``~ U(-0.1, 0.1)``.

    ## Episode End
    Terminated when ``-cos(theta1) - cos(theta1 + theta2) > 1``; truncated after 500 steps.

    ## Version History
    * v0: initial version.
    """

    params: AcrobotParams = AcrobotParams()
    continuous: bool = False
    name = "swingup"
    env_ids = ("LagAcrobotPixel-v0", "LagAcrobot-v0")
    episode_steps = 500
    terminates = True

    @property
    def reward_range(self) -> tuple[float, float]:
        return -1.0, 0.0

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(low=-0.1, high=0.1, size=(4,))

    def terminated(self, state: np.ndarray) -> np.ndarray:
        if SCALAR_EXACT and is_one_state(state, 4):
            t1, t2 = state.tolist()[:2]
            try:
                return np.bool_(acrobot_tip_up(t1, t2, ScalarMath))
            except SCALAR_ERRORS:  # math.cos(inf); numpy returns nan, hence False
                pass
        return acrobot_tip_up(state[..., 0], state[..., 1])

    def reward(self, state: np.ndarray, torque: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        done = self.terminated(next_state)
        if done.ndim == 0:  # one state: a Python bool, as numpy's scalar arithmetic costs more
            return np.float64(acrobot_reward(bool(done)))
        return acrobot_reward(done)


SYSTEM = register(
    System(
        name="acrobot",
        params=AcrobotParams,
        joints=(Joint("theta1", REVOLUTE), Joint("theta2", REVOLUTE)),
        rates=acrobot_rates,
        mass_matrix=mass_matrix,
        potential=potential,
        input_matrix=input_matrix,
        kinematics=kinematics,
        bodies=bodies,
        extent=extent,
        tasks=(AcrobotTask,),
        # both angles anywhere on the circle, the velocities in +-4 rad/s
        wide=UniformStarts((np.pi, np.pi, 4.0, 4.0), blocks=True),
        default_size=(10_000, 2),  # the paper's
        reference="gymnasium Acrobot-v1 (book dynamics)",
    )
)
