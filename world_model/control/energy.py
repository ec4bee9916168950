"""Control from the learned Lagrangian itself: its potential's maximum as the goal, LQR on its
linearisation there, and energy shaping to swing up.

- :func:`potential_maximum`: the configuration where the learned potential is highest over the
  revolute joints (the upright pendulum, acrobot or pole, found without labels; a prismatic
  joint's goal is its chart's origin), or :func:`goal_from_observation` (an encoded goal image).
- :class:`LQRController`: LQR on the learned one-period dynamics linearised at the goal
  (:func:`lqr`); balancing.
- :class:`EnergyController`: swing-up by energy shaping with the learned ``D``, ``V`` and ``B``
  (the energy of the revolute joints pumped toward the goal's; prismatic joints, such as a cart,
  regulated to the goal position), then the LQR near the goal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from world_model.control.base import (
    ModelController,
    check_positive,
    deviation,
    model_device,
    revolute_joints,
)
from world_model.control.streaming import FrameStream
from world_model.model.coordinates import wrap_angle
from world_model.model.lagnetvip import LagNetViP, to_tensor
from world_model.model.lagrangian import LagrangianDynamics

__all__ = ["Goal", "dare", "input_matrix", "pumped_energy", "potential_maximum", "goal_from_observation", "task_goal",
           "linearise", "lqr", "lqr_gain", "LQRController", "EnergyController"]


def input_matrix(model: LagNetViP, q: Tensor) -> Tensor:
    """The learned ``B(q) (B, n, m)`` at configurations ``q (B, n)``, read off the forces network as its
    response to unit torques (exact for the control-affine ``tau = B(q) u``)."""
    m = model.config.action_dim
    eye = torch.eye(m, device=q.device)
    return torch.stack([model.dynamics.forces(q, eye[j].expand(len(q), m)) for j in range(m)], dim=-1)


def pumped_energy(model: LagNetViP, z: Tensor) -> Tensor:
    """The energy of the revolute joints ``1/2 q_dot_r^T D_rr q_dot_r + V(q)`` of the learned Lagrangian:
    ``(B, L) -> (B,)``. Every joint revolute (the pendulum, the acrobot): the total energy; with
    prismatic joints (a cart), their motion is left out, so that a pole's energy is pumped, not a cart's."""
    revolute = revolute_joints(model)
    if all(revolute):
        return model.energy(z)
    n = model.config.q_dim
    keep = torch.tensor([True] * n + list(revolute), device=z.device)
    return model.energy(torch.where(keep, z, torch.zeros_like(z)))


class Goal(NamedTuple):
    """A target of the controllers, in the model's coordinates.

    Attributes:
        q: the goal configuration ``(n,)`` (revolute joints in rad; prismatic in the model's units).
        energy: the goal energy of the learned Lagrangian (:func:`pumped_energy` at rest there; model units).
        energy_scale: the learned potential's range ``max V - min V`` over the revolute joints (model
            units): energy errors are divided by it, so that weights do not depend on the Lagrangian's scale.
    """

    q: Tensor
    energy: float
    energy_scale: float


def _require_lagrangian(model: LagNetViP) -> LagrangianDynamics:
    if not isinstance(model.dynamics, LagrangianDynamics):
        raise TypeError("energy-based control needs a Lagrangian model; the latent-MLP baseline has no energy")
    if not model.angles:
        raise ValueError("energy-based control needs an angle model (coordinates='angles'): its q are joint angles")
    return model.dynamics


def _potential(dynamics: LagrangianDynamics, q: Tensor, chunk: int = 16_384) -> Tensor:
    return torch.cat([dynamics.potential(q[i : i + chunk])[0] for i in range(0, len(q), chunk)])


def _grid(n: int, points: int, centre: Tensor | None = None, half_width: float = math.pi) -> Tensor:
    """A regular grid over ``n`` angles: ``(points ** n, n)``, around ``centre`` (default: the whole circle)."""
    axis = torch.linspace(-half_width, half_width, points + (centre is not None),
                          device=None if centre is None else centre.device)
    axis = axis if centre is not None else axis[:-1] + 0.0  # the circle: -pi included, pi not
    mesh = torch.stack(torch.meshgrid(*([axis] * n), indexing="ij"), dim=-1).reshape(-1, n)
    return mesh if centre is None else wrap_angle(mesh + centre)


@torch.no_grad()
def potential_maximum(model: LagNetViP, *, points: int | None = None) -> Goal:
    """The configuration where the learned potential is highest (the upright pendulum, acrobot or pole).

    A grid over the revolute joints' torus (``points`` per joint: 720 for one joint, 180 for two),
    refined by a finer grid around its best point (to ~0.02 degrees for one joint, ~0.1 for two).
    Prismatic joints stay at their chart's origin (a potential of gravity does not depend on them).
    """
    dynamics = _require_lagrangian(model)
    revolute = torch.tensor(revolute_joints(model), device=model_device(model))
    n, r = model.config.q_dim, int(revolute.sum())
    if r == 0:
        raise ValueError("the model has no revolute joint: there is no potential maximum to swing up to")
    points = points or (720 if r == 1 else 180)

    def embed(angles: Tensor) -> Tensor:  # (K, r) revolute angles -> (K, n) configurations
        q = angles.new_zeros(len(angles), n)
        q[:, revolute] = angles
        return q

    angles = _grid(r, points).to(model_device(model))
    v = _potential(dynamics, embed(angles))
    best, low, high = angles[v.argmax()], float(v.min()), float(v.max())
    step = 2 * math.pi / points
    for _ in range(2):  # each pass: a 41-point grid over +-1 grid step around the best
        fine = _grid(r, 40, best, half_width=step)
        vf = _potential(dynamics, embed(fine))
        best, high = fine[vf.argmax()], max(high, float(vf.max()))
        step /= 20
    return Goal(embed(best[None])[0].clone(), high, high - low)


@torch.no_grad()
def goal_from_observation(model: LagNetViP, obs: np.ndarray | Tensor) -> Goal:
    """The goal shown by an observation ``(3, 32, 32)`` (e.g. three identical frames of the upright
    pendulum, or of the pole upright over the cart at the rail's centre): its encoded configuration,
    and the learned energy at rest there."""
    _require_lagrangian(model)
    x = to_tensor(obs)
    if x.ndim != 3:
        raise ValueError(f"a goal observation has shape (3, 32, 32), got {tuple(x.shape)}")
    z = model.encode(x[None].to(model_device(model)))
    n = model.config.q_dim
    q = z[0, :n].clone()
    rest = torch.cat([q, q.new_zeros(n)])[None]
    return Goal(q, float(pumped_energy(model, rest)[0]), potential_maximum(model).energy_scale)


def task_goal(model: LagNetViP, task: Any, *, pixels: bool = True) -> Goal:
    """The goal of a controller of ``model`` for ``task`` (a :class:`lagnet_envs.tasks.Task`): the
    task's declared ``goal_state`` shown as its pixel observation at rest and encoded
    (:func:`goal_from_observation`: the chart's own coordinates of the goal, a cart's place on the
    rail included), else the learned potential's maximum (:func:`potential_maximum`). ``pixels``
    False (a controller whose encoder is not the model's, such as the true state's): the potential's
    maximum, whose prismatic coordinates are then the true ones' origin."""
    goal_state = getattr(task, "goal_state", None)
    if goal_state is None or not pixels:
        return potential_maximum(model)
    env = gym.make(task.env_ids[0])
    try:
        obs, _ = env.reset(seed=0, options={"state": np.asarray(goal_state, dtype=np.float64)})
    finally:
        env.close()
    return goal_from_observation(model, obs)


def dare(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, *, iterations: int = 20_000) -> np.ndarray:
    """The discrete algebraic Riccati equation's solution ``P`` by fixed-point iteration."""
    p = q.copy()
    for _ in range(iterations):
        gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        nxt = q + a.T @ p @ (a - b @ gain)
        if np.allclose(nxt, p, rtol=1e-10, atol=1e-12):
            return nxt
        p = nxt
    raise RuntimeError("the Riccati iteration did not converge: the linearised model is not stabilisable")


def _state_weights(q_weights: Sequence[float], n: int) -> np.ndarray:
    w = np.asarray(q_weights, dtype=np.float64).reshape(-1)
    if len(w) == 2:
        w = np.repeat(w, n)
    if len(w) != 2 * n or not (np.isfinite(w).all() and (w >= 0).all()):
        raise ValueError(f"q_weights must be (configuration, velocity) weights or {2 * n} per-coordinate weights, "
                         f"finite and >= 0; got {tuple(q_weights)}")
    return w


def linearise(model: LagNetViP, goal: Goal) -> tuple[np.ndarray, np.ndarray]:
    """The learned one-period dynamics linearised at ``(goal.q, 0)``, ``u = 0``: ``A (L, L)``, ``B (L, m)``.

    By autograd through ``model.step``; a model whose step autograd cannot follow (the analytic one
    of :mod:`world_model.control.analytic` evaluates numpy physics) gives its own ``step_jacobian(z, u)``.
    """
    n, m = model.config.q_dim, model.config.action_dim
    z0 = torch.cat([goal.q, goal.q.new_zeros(n)])[None]
    u0 = goal.q.new_zeros(1, m)
    if hasattr(model, "step_jacobian"):
        return model.step_jacobian(z0[0], u0[0])
    jz, ju = torch.func.jacrev(lambda z, u: model.step(z, u)[0], argnums=(0, 1))(z0, u0)
    return jz[:, 0].detach().double().cpu().numpy(), ju[:, 0].detach().double().cpu().numpy()


def lqr(model: LagNetViP, goal: Goal, *, q_weights: Sequence[float] = (1.0, 0.1),
        r_weight: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """The LQR of the learned one-period dynamics linearised at ``(goal.q, 0)``, ``u = 0``: the gain
    ``K (m, L)`` and the cost-to-go ``P (L, L)`` (``dz^T P dz`` from a deviation ``dz``).

    The state cost per period is ``q_weights``: ``(configuration, velocity)`` weights for every
    joint (Pendulum-v1's reward weights by default) or one weight per latent coordinate ``(2 n,)``;
    the control cost ``r_weight``. The linearised dynamics are gauge-free: a Lagrangian scaled by
    ``a`` has forces scaled by ``a`` and the same motion.
    """
    n, m = model.config.q_dim, model.config.action_dim
    a, b = linearise(model, goal)
    cost = np.diag(_state_weights(q_weights, n))
    p = dare(a, b, cost, np.eye(m) * r_weight)
    return np.linalg.solve(np.eye(m) * r_weight + b.T @ p @ b, b.T @ p @ a), p


def lqr_gain(model: LagNetViP, goal: Goal, *, q_weights: Sequence[float] = (1.0, 0.1),
             r_weight: float = 0.001) -> np.ndarray:
    """The LQR gain ``K (m, L)`` of :func:`lqr`."""
    return lqr(model, goal, q_weights=q_weights, r_weight=r_weight)[0]


class LQRController(ModelController):
    """``u = -K (z - z_goal)`` with the LQR gain of the learned dynamics linearised at the goal
    (:func:`lqr_gain`), revolute differences wrapped: balancing at the goal (for a Discrete action
    space the nearest input, i.e. bang-bang with two actions).

    With an observer and the model's own pixel encoder, observations are encoded through a
    :class:`~world_model.control.streaming.FrameStream` (each frame once; the observer reads the
    encoded configurations only), kept in :attr:`stream`.

    Args:
        model: see :class:`ModelController`; ``**common``: its other arguments (``task``,
            ``action_space``, ``encoder``, ``observer``, ``seed``).
        goal: default :func:`potential_maximum`.
        q_weights, r_weight: the LQR costs (:func:`lqr_gain`).
    """

    def __init__(self, model: LagNetViP, *, goal: Goal | None = None, q_weights: Sequence[float] = (1.0, 0.1),
                 r_weight: float = 0.001, **common: Any) -> None:
        super().__init__(model, **common)
        _require_lagrangian(model)
        if model.dynamics.forces is None:
            raise ValueError("the model has no forces network (action_dim=0): nothing to control")
        check_positive("r_weight", r_weight)
        self.goal = goal if goal is not None else task_goal(model, self.task, pixels=common.get("encoder") is None)
        self.k = torch.from_numpy(lqr_gain(model, self.goal, q_weights=q_weights, r_weight=r_weight)).float()
        self.k = self.k.to(self.device)  # (m, L)
        n = model.config.q_dim
        self.z_goal = torch.cat([self.goal.q, self.goal.q.new_zeros(n)])
        self.revolute = torch.tensor(revolute_joints(model), device=self.device)
        self.stream: FrameStream | None = None
        if common.get("encoder") is None and self.observer is not None and model.angles:
            # the observer reads the encoded configurations only: encode each frame once, no fitted velocity
            self.stream = FrameStream(model)
            self.encoder = self.stream

    def _forget(self, rows: np.ndarray | None) -> None:
        super()._forget(rows)
        if self.stream is not None:
            self.stream.reset(rows)

    def deviation(self, z: Tensor) -> Tensor:
        """``z - z_goal`` ``(N, L)``, the revolute coordinates' differences wrapped."""
        return deviation(z, self.z_goal, self.revolute)

    def act(self, z: Tensor) -> Tensor:
        return (-(self.deviation(z) @ self.k.T)).clamp(self.low, self.high)


class EnergyController(LQRController):
    """Swing-up by energy shaping on the learned Lagrangian, then LQR at the goal.

    Far from the goal, ``u = k (E_goal - E) / E_scale * w(q)^T q_dot / |w(q_goal)| + u_p``, clipped to
    the action bounds, with ``E`` the energy of the revolute joints (:func:`pumped_energy`) and
    ``w = P D P D^-1 B`` (``P`` keeps the revolute rows): the input's effect on ``dE/dt`` (the power
    ``q_dot^T B u`` when every joint is revolute, ``w = B``; for a pole on a cart, the cart's
    acceleration against ``theta_dot cos(theta)``, Astrom and Furuta's law), so the learned energy
    moves toward the goal's. ``u_p`` regulates the prismatic joints (a cart) toward the goal's
    position as a spring-damper in acceleration, ``a = -position_gain (q_p - q_goal) -
    velocity_gain q_dot_p``, turned into an input through the learned ``[D^-1 B]_p``. Every factor
    is gauge-free (energies, ``D`` and ``B`` scale alike). Within ``switch_angle`` (rad, every
    revolute joint) of the goal configuration and ``switch_energy`` (fraction of ``E_scale``) of
    its energy, the LQR of :class:`LQRController` holds the goal.

    With ``prismatic_at_goal`` (the default), ``E``, ``w`` and ``[D^-1 B]_p`` are read with the
    prismatic coordinates at the goal's, the revolute ones and all velocities as they are: the
    energy pumped is the revolute joints' own, whatever the cart's place. Gravity does not depend
    on a cart's place on a level rail, but a learned ``V`` and ``D`` may (a fit leaves them free
    where the data did not pin them), and a potential that falls toward the rail's ends misreads
    the pole's energy there, which overshoots the catch (docs/experiments.md).
    Without prismatic joints the option changes nothing.

    Args:
        model, goal, q_weights, r_weight, **common: see :class:`LQRController`.
        gain: ``k`` (input units).
        switch_angle, switch_energy: where LQR takes over.
        position_gain, velocity_gain: the prismatic joints' spring-damper (1/s^2, 1/s).
        prismatic_at_goal: read the energy and the input's response at the goal's prismatic coordinates.
    """

    def __init__(self, model: LagNetViP, *, goal: Goal | None = None, gain: float = 10.0,
                 switch_angle: float = 0.6, switch_energy: float = 0.3, position_gain: float = 10.0,
                 velocity_gain: float = 10.0, prismatic_at_goal: bool = True, q_weights: Sequence[float] = (1.0, 0.1),
                 r_weight: float = 0.001, **common: Any) -> None:
        for name, value in (("gain", gain), ("switch_angle", switch_angle), ("switch_energy", switch_energy),
                            ("position_gain", position_gain), ("velocity_gain", velocity_gain)):
            check_positive(name, value)
        super().__init__(model, goal=goal, q_weights=q_weights, r_weight=r_weight, **common)
        self.gain, self.switch_angle, self.switch_energy = float(gain), float(switch_angle), float(switch_energy)
        self.position_gain, self.velocity_gain = float(position_gain), float(velocity_gain)
        self.prismatic_at_goal = bool(prismatic_at_goal)
        self._all_revolute = bool(self.revolute.all())
        with torch.no_grad():
            w_goal, _ = self._response(self.goal.q[None])
            self._w_goal = float(w_goal.norm())

    def _response(self, q: Tensor) -> tuple[Tensor, Tensor | None]:
        """``w(q) (N, n, m)`` (see the class docstring) and the prismatic accelerations per unit input
        ``[D^-1 B]_p (N, n_p, m)`` (None without prismatic joints)."""
        b = input_matrix(self.model, q)
        if self._all_revolute:
            return b, None
        d, _ = self.model.dynamics.inertia(q)
        y = torch.linalg.solve(d, b)  # (N, n, m): accelerations per unit input
        keep = self.revolute.to(y.dtype)[:, None]
        return keep * (d @ (keep * y)), y[:, ~self.revolute]

    def act(self, z: Tensor) -> Tensor:
        n = self.model.config.q_dim
        qd = z[:, n:]
        g = self.goal
        q_read = z[:, :n]
        if self.prismatic_at_goal:  # the revolute joints' energy and response read at the goal's prismatic place
            q_read = torch.where(self.revolute, q_read, g.q)
        gap = (g.energy - pumped_energy(self.model, torch.cat([q_read, qd], dim=-1))) / g.energy_scale  # (N,)
        w, prismatic = self._response(q_read)
        power = (w.transpose(1, 2) @ qd[..., None])[..., 0]  # (N, m): dE/dt per unit input
        swing = self.gain * gap[:, None] * power / self._w_goal
        dz = self.deviation(z)
        if prismatic is not None:  # the spring-damper of the prismatic joints, as inputs
            p = ~self.revolute
            accel = -(self.position_gain * dz[:, :n][:, p] + self.velocity_gain * qd[:, p])  # (N, n_p)
            swing = swing + (torch.linalg.pinv(prismatic) @ accel[..., None])[..., 0]
        near = (dz[:, :n][:, self.revolute].abs() < self.switch_angle).all(-1) & (gap.abs() < self.switch_energy)
        return torch.where(near[:, None], super().act(z), swing.clamp(self.low, self.high))
