"""Control with the learned physics: planners over batched latent rollouts, LQR, and energy shaping.

A trained LagNetViP is a differentiable simulator of its system in its own coordinates: a
Lagrangian whose mass matrix, potential and input matrix equal the true ones up to the gauge
(``lagnet inspect``). This module turns it into controllers that need no policy training:

- :class:`MPCPlanner`: model-predictive control. At every step an optimizer searches action
  sequences over ``horizon`` latent steps for the best return under a task's score (the model's
  learned reward and termination heads by default, :func:`model_score`), optionally minus an
  energy term ``|E(z_H) - E_goal|`` from the learned Lagrangian; the first action is applied and
  the rest warm-starts the next search (as mbrl-lib's ``TrajectoryOptimizer``). Optimizers:
  :class:`MPPI` for Box actions, :class:`CEM` over the discrete inputs (one iteration is random
  shooting) for Discrete ones.
- :class:`LQRController`: LQR on the learned one-period dynamics linearised at the goal
  (:func:`lqr_gain`); balancing.
- :class:`EnergyController`: swing-up by energy shaping with the learned ``D``, ``V`` and ``B``
  (the energy of the revolute joints pumped toward the goal's; prismatic joints, such as a cart,
  regulated to the goal position), then LQR near the goal.

Nothing here names a system: the controllers read the joint types (revolute, on the circle;
prismatic, on the line) of the model's system and the task's action rules (:mod:`lagnet_envs.tasks`).
All act on real observations through the model's encoder (pixels by default; any ``encoder``,
such as :func:`world_model.control.analytic.state_encoder` on a state environment). The encoded velocity
uses the torques that were actually applied between the history frames (the controller applied
them; zero before the episode's first action, as the environments' reset frames are free
motion). They have SB3's ``predict(obs, state=None, episode_start=None, deterministic=True)``,
so that ``stable_baselines3.common.evaluation.evaluate_policy`` scores them like an agent.

Goals (:class:`Goal`) come from the learned potential's maximum over the revolute joints
(:func:`potential_maximum`: the upright pendulum, acrobot or pole, found without labels; a
prismatic joint's goal is its chart's origin) or from an encoded goal image
(:func:`goal_from_observation`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from lagnet_envs import physics
from lagnet_envs.tasks import Task, task_for
from world_model.model.heads import task_heads
from world_model.model.lagnetvip import LagNetViP, to_tensor
from world_model.model.lagrangian import LagrangianDynamics, wrap_angle

__all__ = [
    "Goal",
    "TaskScore",
    "model_score",
    "input_matrix",
    "revolute_joints",
    "pumped_energy",
    "potential_maximum",
    "goal_from_observation",
    "lqr",
    "lqr_gain",
    "linearise",
    "deviation",
    "MPPI",
    "CEM",
    "ModelController",
    "MPCPlanner",
    "LQRController",
    "EnergyController",
    "CONTROLLERS",
    "DEFAULT_CONTROLLER",
    "ENERGY_CONTROLLERS",
    "TASK_SETTINGS",
    "default_controller",
    "resolve_task",
    "make_controller",
]

RewardFn = Callable[[Tensor, Tensor], Tensor]
#: ``encoder(obs (N, ...) numpy, torques (N, 2, m) Tensor) -> z (N, L)``: observations to latents.
EncoderFn = Callable[[np.ndarray, Tensor], Tensor]


class TaskScore(NamedTuple):
    """What a planner maximises, on latents.

    Attributes:
        reward: ``reward(z (B, L), u (B, m), z_next (B, L)) -> (B,)``, the reward of applying ``u``
            in ``z`` (a head of ``(z, u)`` ignores ``z_next``; dm_control's tasks reward the state reached).
        alive: ``alive(z_next (B, L)) -> (B,)`` in ``[0, 1]``, the probability that the episode has not
            terminated on arriving in ``z_next``; None: episodes do not terminate.
    """

    reward: Callable[[Tensor, Tensor, Tensor], Tensor]
    alive: Callable[[Tensor], Tensor] | None = None


def model_score(model: LagNetViP, task: str | None = None) -> TaskScore:
    """The model's learned reward head of ``task`` (None: its system's first) and, if it has one, its
    termination head (``alive = sigmoid(-logit)``); see :func:`world_model.model.heads.task_heads`."""
    heads = task_heads(model, task)
    logit = heads.termination_logit
    alive = (lambda z: torch.sigmoid(-logit(z))) if logit is not None else None
    return TaskScore(lambda z, u, z_next: heads.reward(z, u), alive)


# ---------------------------------------------------------------------------- joints and goals


def revolute_joints(model: LagNetViP) -> tuple[bool, ...]:
    """Per configuration coordinate of ``model``: True for a revolute joint (an angle, wrapped on the
    circle), False for a prismatic one (a position on the line); read off its system's joint types."""
    return tuple(j == physics.REVOLUTE for j in physics.params_for(model.config.system).joints)


def _wrap_joints(dq: Tensor, revolute: Tensor) -> Tensor:
    """Configuration differences ``(..., n)`` with the revolute columns wrapped to ``[-pi, pi)``."""
    return torch.where(revolute, wrap_angle(dq), dq)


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


def _device(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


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
    revolute = torch.tensor(revolute_joints(model), device=_device(model))
    n, r = model.config.q_dim, int(revolute.sum())
    if r == 0:
        raise ValueError("the model has no revolute joint: there is no potential maximum to swing up to")
    points = points or (720 if r == 1 else 180)

    def embed(angles: Tensor) -> Tensor:  # (K, r) revolute angles -> (K, n) configurations
        q = angles.new_zeros(len(angles), n)
        q[:, revolute] = angles
        return q

    angles = _grid(r, points).to(_device(model))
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
    z = model.encode(x[None].to(_device(model)))
    n = model.config.q_dim
    q = z[0, :n].clone()
    rest = torch.cat([q, q.new_zeros(n)])[None]
    return Goal(q, float(pumped_energy(model, rest)[0]), potential_maximum(model).energy_scale)


# ---------------------------------------------------------------------------- optimizers
def _check_positive(name: str, value: object, kind: type = float) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    if kind is int:
        ok = ok and float(value).is_integer()
    if not ok:
        raise ValueError(f"{name} must be a {'positive integer' if kind is int else 'finite number > 0'}, "
                         f"got {value!r}")


class MPPI:
    """Model-predictive path integral control (Williams et al., 2017) over Box action sequences.

    Each iteration perturbs the mean sequence with Gaussian noise (``noise``, in action
    units), clips to the bounds, and averages the samples weighted by
    ``softmax(return / temperature)``. The unperturbed mean is always one of the samples.

    Args:
        samples: sequences per iteration.
        noise: standard deviation of the perturbations (action units).
        temperature: of the softmax over returns (return units).
        iterations: refinements per call.
    """

    discrete = False

    def __init__(self, *, samples: int = 512, noise: float = 1.0, temperature: float = 1.0,
                 iterations: int = 1) -> None:
        for name, value, kind in (("samples", samples, int), ("noise", noise, float),
                                  ("temperature", temperature, float), ("iterations", iterations, int)):
            _check_positive(name, value, kind)
        self.samples, self.noise = int(samples), float(noise)
        self.temperature, self.iterations = float(temperature), int(iterations)

    def initial(self, batch: int, horizon: int, low: Tensor, high: Tensor) -> Tensor:
        """The first plan: zero actions (clipped into the bounds), ``(N, H, m)``."""
        return torch.zeros(batch, horizon, low.shape[0], device=low.device).clamp(low, high)

    def optimize(self, objective: Callable[[Tensor], Tensor], plan: Tensor, low: Tensor, high: Tensor,
                 generator: torch.Generator, proposals: Tensor | None = None) -> Tensor:
        """``plan (N, H, m)`` -> the improved plan ``(N, H, m)``; ``objective(actions (N, S, H, m)) ->
        returns (N, S)``. ``proposals (N, P, H, m)``: sequences always among the samples."""
        n, h, m = plan.shape
        for _ in range(self.iterations):
            eps = torch.randn(n, self.samples, h, m, generator=generator, device=plan.device) * self.noise
            eps[:, 0] = 0.0
            actions = (plan[:, None] + eps).clamp(low, high)
            if proposals is not None:
                actions[:, 1 : 1 + proposals.shape[1]] = proposals.clamp(low, high)
            returns = objective(actions)
            weights = torch.softmax((returns - returns.amax(1, keepdim=True)) / self.temperature, dim=1)
            plan = (weights[..., None, None] * actions).sum(1)
        return plan


class CEM:
    """The cross-entropy method over sequences of discrete actions (one distribution per step).

    Each iteration samples ``samples`` index sequences from per-step categorical
    distributions, keeps the ``elites`` best, and moves the distributions toward their
    frequencies (``1 - smoothing`` of the way). The previous plan, shifted, is always one of
    the samples (plan reuse). ``iterations=1`` with the uniform start is random shooting.

    Args:
        samples: sequences per iteration.
        elites: how many of the best refit the distributions.
        iterations: refinements per call.
        smoothing: weight kept on the old distribution.
    """

    discrete = True

    def __init__(self, *, samples: int = 512, elites: int = 32, iterations: int = 1,
                 smoothing: float = 0.1) -> None:
        for name, value in (("samples", samples), ("elites", elites), ("iterations", iterations)):
            _check_positive(name, value, int)
        if elites > samples:
            raise ValueError(f"elites ({elites}) must be <= samples ({samples})")
        if not 0 <= smoothing < 1:
            raise ValueError(f"smoothing must be in [0, 1), got {smoothing!r}")
        self.samples, self.elites, self.iterations = int(samples), int(elites), int(iterations)
        self.smoothing = float(smoothing)

    def initial(self, batch: int, horizon: int, choices: int, device: torch.device | None = None) -> Tensor:
        """The first plan: index sequences ``(N, H)`` of the middle choice (zero torque for Discrete(3))."""
        return torch.full((batch, horizon), choices // 2, dtype=torch.long, device=device)

    def optimize(self, objective: Callable[[Tensor], Tensor], plan: Tensor, choices: int,
                 generator: torch.Generator, proposals: Tensor | None = None) -> Tensor:
        """``plan (N, H)`` indices -> the best sequence found ``(N, H)``; ``objective(indices (N, S, H))
        -> returns (N, S)``. ``proposals (N, P, H)``: index sequences always among the samples."""
        n, h = plan.shape
        probs = torch.full((n, h, choices), 1.0 / choices, device=plan.device)
        best, best_return = plan, torch.full((n,), -torch.inf, device=plan.device)
        rows = torch.arange(n, device=plan.device)
        for _ in range(self.iterations):
            idx = torch.multinomial(probs.reshape(n * h, choices), self.samples, replacement=True,
                                    generator=generator).view(n, h, self.samples).permute(0, 2, 1)
            idx[:, 0] = best
            if proposals is not None:
                idx[:, 1 : 1 + proposals.shape[1]] = proposals
            returns = objective(idx)
            top = returns.argmax(1)
            better = returns[rows, top] > best_return
            best = torch.where(better[:, None], idx[rows, top], best)
            best_return = torch.maximum(best_return, returns[rows, top])
            elite = idx.gather(1, returns.topk(self.elites, dim=1).indices[..., None].expand(-1, -1, h))
            freq = torch.nn.functional.one_hot(elite, choices).float().mean(1)  # (N, H, k)
            probs = self.smoothing * probs + (1 - self.smoothing) * freq
        return best


# ---------------------------------------------------------------------------- the controllers


def resolve_task(system: str, task: Task | str | None = None, action_space: gym.Space | None = None) -> Task:
    """The task a controller acts in: a :class:`lagnet_envs.tasks.Task` of ``system`` as given, or by
    name (None: the system's first), with Box or Discrete actions as ``action_space`` has them.

    Raises:
        ValueError: a task of another system, or an unknown task name (the message lists the system's tasks).
    """
    if isinstance(task, Task):
        if task.system != system:
            raise ValueError(f"the task is one of the {task.system}, the model one of the {system}")
        return task
    if task is not None and not isinstance(task, str):
        raise TypeError(f"task must be a task name or a lagnet_envs.tasks.Task, got {task!r}")
    continuous = None if action_space is None else not isinstance(action_space, gym.spaces.Discrete)
    if system == "pendulum" and continuous:  # its only action space
        continuous = None
    return task_for(system, task=task, continuous=continuous)


class _Inputs(NamedTuple):
    """The inputs (torques or forces) an action space applies, and back to actions."""

    choices: Tensor | None  # (k,): the discrete actions' inputs; None for a Box
    low: Tensor  # (1,)
    high: Tensor  # (1,)
    scale: float  # a Box action times this is its input (dm_control's normalized actions: max_input)


def _action_inputs(space: gym.Space, task: Task, device: torch.device) -> _Inputs:
    if isinstance(space, gym.spaces.Discrete):
        values = torch.tensor([float(task.torque(i)) for i in range(int(space.n))], device=device)
        return _Inputs(values, values.min().view(1), values.max().view(1), 1.0)
    if isinstance(space, gym.spaces.Box) and space.shape == (1,):
        high = float(space.high[0])
        scale = float(task.torque(np.array([high], np.float32))) / high
        low_t, high_t = (torch.as_tensor(b * scale, dtype=torch.float32, device=device)
                         for b in (space.low, space.high))
        return _Inputs(None, low_t, high_t, scale)
    raise ValueError(f"the controllers act in Box((1,)) or Discrete action spaces, got {space}")


class ModelController:
    """What every controller shares: observations to latents, the applied inputs, SB3's ``predict``.

    Args:
        model: a trained LagNetViP (or :class:`world_model.control.analytic.AnalyticModel`).
        task: the task acted in (:func:`resolve_task`; default: the system's first).
        action_space: the real env's (default: the task's).
        encoder: observations -> latents (default: the model's encoder on ``(3, 32, 32)`` frames,
            with the applied torques for the velocity).
        seed: seeds the ``torch.Generator`` of the sampling planners.
    """

    def __init__(self, model: LagNetViP, *, task: Task | str | None = None, action_space: gym.Space | None = None,
                 encoder: EncoderFn | None = None, seed: int = 0) -> None:
        self.model = model.eval()
        self.task = resolve_task(model.config.system, task, action_space)
        self.action_space = action_space if action_space is not None else self.task.action_space()
        self.device = _device(model)
        self.choices, self.low, self.high, self._scale = _action_inputs(self.action_space, self.task, self.device)
        self.encoder = encoder or self._encode_pixels
        self.generator = torch.Generator(device=self.device).manual_seed(int(seed))
        self._torques: Tensor | None = None  # (N, 2, m): held from frame t-2 to t-1, and t-1 to t
        self.last_z: Tensor | None = None  # the latent the last action was chosen for, (N, L)

    def reset(self, seed: int | None = None) -> None:
        """Forget the episode (applied torques, warm start); reseed the generator if ``seed`` is given."""
        if seed is not None:
            self.generator.manual_seed(int(seed))
        self._torques = None
        self._forget(None)

    def _forget(self, rows: np.ndarray | None) -> None:
        """Drop per-episode state of the rows ``rows`` (all if None): the subclass's warm start."""

    @torch.no_grad()
    def _encode_pixels(self, obs: np.ndarray, torques: Tensor) -> Tensor:
        m = self.model
        if not m.angles:
            return m.encode(torch.from_numpy(np.ascontiguousarray(obs)).to(self.device))
        x = torch.from_numpy(np.ascontiguousarray(obs)).to(self.device)
        x = x.float().div_(255.0) if x.dtype == torch.uint8 else x.float()
        q, extra = m.encode_frames(x)
        return m.window_latents(q, extra, torques)[:, 0]

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        """SB3's policy interface: ``observation`` (one, or ``(N, ...)`` from a ``VecEnv``) -> actions.

        ``episode_start (N,)`` marks envs whose episode begins with this observation (their
        applied-torque history restarts at zero). Planning is deterministic given the
        controller's seed, so ``deterministic`` changes nothing; ``state`` is returned as None
        (the controller keeps its own per-env state).
        """
        obs = np.asarray(observation)
        single = obs.ndim in (1, 3)  # one pixel (3, 32, 32) or state (d,) observation; else a batch
        batch = obs[None] if single else obs
        n = batch.shape[0]
        if self._torques is None or self._torques.shape[0] != n:
            self._torques = torch.zeros(n, 2, self.model.config.action_dim, device=self.device)
            self._forget(None)
        elif episode_start is not None and np.any(episode_start):
            rows = np.flatnonzero(np.asarray(episode_start, dtype=bool).reshape(n))
            self._torques[rows] = 0.0
            self._forget(rows)
        with torch.no_grad():
            z = self.encoder(batch, self._torques)
            self.last_z = z
            torque = self.act(z)  # (N, m)
        self._torques = torch.cat([self._torques[:, 1:], torque[:, None]], dim=1)
        action = self._to_actions(torque)
        return (action[0] if single else action), None

    def _to_actions(self, torque: Tensor) -> np.ndarray:
        if self.choices is None:
            action = torque.clamp(self.low, self.high)
            action = action if self._scale == 1.0 else action / self._scale
            return action.cpu().numpy().astype(np.float32)
        return (torque - self.choices).abs().argmin(-1).cpu().numpy().astype(np.int64)

    def act(self, z: Tensor) -> Tensor:
        """Latents ``(N, L)`` -> torques ``(N, m)`` (for a discrete space, one of its choices)."""
        raise NotImplementedError




@dataclass(frozen=True)
class EnergyTerm:
    """``weight * |E(z_H) - goal.energy| / goal.energy_scale``, subtracted from a planned return
    (``E``: :func:`pumped_energy`)."""

    goal: Goal
    weight: float


class MPCPlanner(ModelController):
    """Model-predictive control on batched latent rollouts of a LagNetViP.

    The return of an action sequence is ``sum_t alive_t r(z_t, u_t, z_{t+1})`` with the task score's
    reward (default :func:`model_score`: the learned reward head), where ``alive`` is the probability
    that the episode has not terminated yet (the termination head; 1 without one), minus
    ``alive_H * energy_weight * |E(z_H) - E_goal| / E_scale`` when ``energy_weight > 0``: a short
    horizon then still knows which states lead toward the goal (the sparse acrobot's reward says
    nothing until it arrives). A diverging rollout scores ``-inf``.

    Args:
        model, task, action_space, encoder, seed: see :class:`ModelController`.
        optimizer: :class:`MPPI` (Box actions) or :class:`CEM` (Discrete); default by the space.
        horizon: latent steps planned ahead.
        energy_weight: weight of the energy term (0: none).
        value_weight: weight of the terminal LQR cost ``(z_H - z_goal)^T P (z_H - z_goal)`` subtracted
            from the return (0: none; ``P`` of :func:`lqr` with ``q_weights``, ``r_weight``): where the
            reward is flat (CartPole-v1's +1 per step), it tells a short horizon which of the surviving
            sequences ends nearer balance with the cart centred. Unlike the energy term it is not
            weighted by ``alive_H``: a sequence that ends the episode on its last step must not escape
            it (the model runs on past a termination, and a fall ends far from the goal).
        q_weights, r_weight: the LQR costs of the terminal term.
        goal: the energy and terminal terms' goal; default :func:`potential_maximum`.
        score: the reward and termination to plan for (e.g. :func:`world_model.control.analytic.true_score`).
        reward_fn: ``r(z (B, L), u (B, m)) -> (B,)`` instead of the score's reward.
        prior: a controller whose closed-loop rollout in the model is proposed to the optimizer
            at every step (e.g. :class:`EnergyController`): sampling then refines a good plan
            instead of having to find it (a swing-up needs a longer view than a short horizon).
    """

    def __init__(self, model: LagNetViP, *, optimizer: MPPI | CEM | None = None, horizon: int = 30,
                 energy_weight: float = 0.0, value_weight: float = 0.0, q_weights: Sequence[float] = (1.0, 0.1),
                 r_weight: float = 0.001, goal: Goal | None = None, score: TaskScore | None = None,
                 reward_fn: RewardFn | None = None, prior: ModelController | None = None,
                 task: Task | str | None = None, action_space: gym.Space | None = None,
                 encoder: EncoderFn | None = None, seed: int = 0) -> None:
        super().__init__(model, task=task, action_space=action_space, encoder=encoder, seed=seed)
        _check_positive("horizon", horizon, int)
        for name, value in (("energy_weight", energy_weight), ("value_weight", value_weight)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        discrete = self.choices is not None
        self.optimizer = optimizer or (CEM() if discrete else MPPI())
        if self.optimizer.discrete != discrete:
            kind = "Discrete" if discrete else "Box"
            fits = "Discrete" if self.optimizer.discrete else "Box"
            raise ValueError(f"{type(self.optimizer).__name__} does not fit the {kind} action space "
                             f"{self.action_space} of the {model.config.system} (it plans {fits} actions)")
        self.horizon = int(horizon)
        self.energy = None
        if (energy_weight > 0 or value_weight > 0) and goal is None:
            goal = potential_maximum(model)
        if energy_weight > 0:
            self.energy = EnergyTerm(goal, float(energy_weight))
        self.value: tuple[float, Tensor, Tensor, Tensor] | None = None  # weight, P, z_goal, revolute
        if value_weight > 0:
            _check_positive("r_weight", r_weight)
            p = torch.from_numpy(lqr(model, goal, q_weights=q_weights, r_weight=r_weight)[1]).float()
            z_goal = torch.cat([goal.q, goal.q.new_zeros(model.config.q_dim)])
            self.value = (float(value_weight), p.to(self.device), z_goal, torch.tensor(revolute_joints(model),
                                                                                      device=self.device))
        score = score or model_score(model, self.task.name)
        if reward_fn is not None:
            score = score._replace(reward=lambda z, u, z_next: reward_fn(z, u))
        self.score = score
        self.prior = prior
        self._plan: Tensor | None = None
        self.last_torques: Tensor | None = None  # the chosen sequence's torques, (N, H, m)

    def _forget(self, rows: np.ndarray | None) -> None:
        if rows is None or self._plan is None:
            self._plan = None
        else:
            fresh = self._initial(len(rows))
            self._plan[torch.from_numpy(rows).to(self.device)] = fresh

    def _initial(self, n: int) -> Tensor:
        if self.choices is not None:
            return self.optimizer.initial(n, self.horizon, len(self.choices), self.device)
        return self.optimizer.initial(n, self.horizon, self.low, self.high)

    def _torques_of(self, actions: Tensor) -> Tensor:
        """Sampled actions ``(N, S, H)`` indices or ``(N, S, H, m)`` torques -> torques ``(N, S, H, m)``."""
        return self.choices[actions][..., None] if self.choices is not None else actions

    def returns(self, z: Tensor, torques: Tensor) -> Tensor:
        """The objective: ``z (N, L)``, ``torques (N, S, H, m)`` -> planned returns ``(N, S)``."""
        n, s, h, m = torques.shape
        model = self.model
        zt = z.repeat_interleave(s, dim=0)  # (N * S, L)
        u = torques.reshape(n * s, h, m)
        total = zt.new_zeros(n * s)
        alive = zt.new_ones(n * s)
        reward, survive = self.score
        for t in range(h):
            nz = model.step(zt, u[:, t])
            total = total + alive * reward(zt, u[:, t], nz)
            zt = nz
            if survive is not None:
                alive = alive * survive(zt)
        if self.energy is not None:
            g = self.energy.goal
            gap = (pumped_energy(model, zt) - g.energy).abs() / g.energy_scale
            total = total - alive * self.energy.weight * gap
        if self.value is not None:
            weight, p, z_goal, revolute = self.value
            dz = deviation(zt, z_goal, revolute)
            total = total - weight * ((dz @ p) * dz).sum(-1)  # also if terminated: falling ends far off
        total = torch.where(torch.isfinite(total) & torch.isfinite(zt).all(-1), total, -torch.inf)
        return total.view(n, s)

    def _proposals(self, z: Tensor) -> Tensor | None:
        """The prior's closed-loop rollout in the model as one proposed sequence: ``(N, 1, H[, m])``."""
        if self.prior is None:
            return None
        torques = []
        for _ in range(self.horizon):
            u = self.prior.act(z)
            torques.append(u)
            z = self.model.step(z, u)
        u = torch.stack(torques, dim=1)  # (N, H, m)
        if self.choices is not None:
            return (u - self.choices).abs().argmin(-1)[:, None]
        return u[:, None]

    def act(self, z: Tensor) -> Tensor:
        n = z.shape[0]
        if self._plan is None or self._plan.shape[0] != n:
            self._plan = self._initial(n)

        def objective(actions: Tensor) -> Tensor:
            return self.returns(z, self._torques_of(actions))

        proposals = self._proposals(z)
        if self.choices is not None:
            chosen = self.optimizer.optimize(objective, self._plan, len(self.choices), self.generator, proposals)
        else:
            chosen = self.optimizer.optimize(objective, self._plan, self.low, self.high, self.generator, proposals)
        self._plan = torch.cat([chosen[:, 1:], chosen[:, -1:]], dim=1)  # warm start: the rest of the plan
        torques = self._torques_of(chosen[:, None])[:, 0]  # (N, H, m)
        self.last_torques = torques
        return torques[:, 0]

    @property
    def last_plan(self) -> Tensor | None:
        """The latents the last chosen sequence leads to, ``(N, H + 1, L)``: rolled out on demand
        (for pictures), not on every step."""
        if self.last_torques is None or self.last_z is None:
            return None
        with torch.no_grad():
            return self.model.rollout(self.last_z, self.last_torques)


# ---------------------------------------------------------------------------- LQR


def _dare(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, *, iterations: int = 20_000) -> np.ndarray:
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
    p = _dare(a, b, cost, np.eye(m) * r_weight)
    return np.linalg.solve(np.eye(m) * r_weight + b.T @ p @ b, b.T @ p @ a), p


def lqr_gain(model: LagNetViP, goal: Goal, *, q_weights: Sequence[float] = (1.0, 0.1),
             r_weight: float = 0.001) -> np.ndarray:
    """The LQR gain ``K (m, L)`` of :func:`lqr`."""
    return lqr(model, goal, q_weights=q_weights, r_weight=r_weight)[0]


def deviation(z: Tensor, z_goal: Tensor, revolute: Tensor) -> Tensor:
    """``z - z_goal`` ``(N, L)``, the differences of the revolute coordinates (``revolute (n,)``) wrapped."""
    n = revolute.shape[0]
    dz = z - z_goal
    return torch.cat([_wrap_joints(dz[..., :n], revolute), dz[..., n:]], dim=-1)


class LQRController(ModelController):
    """``u = -K (z - z_goal)`` with the LQR gain of the learned dynamics linearised at the goal
    (:func:`lqr_gain`), revolute differences wrapped: balancing at the goal (for a Discrete action
    space the nearest input, i.e. bang-bang with two actions).

    Args:
        model, task, action_space, encoder, seed: see :class:`ModelController`.
        goal: default :func:`potential_maximum`.
        q_weights, r_weight: the LQR costs (:func:`lqr_gain`).
    """

    def __init__(self, model: LagNetViP, *, goal: Goal | None = None, q_weights: Sequence[float] = (1.0, 0.1),
                 r_weight: float = 0.001, task: Task | str | None = None, action_space: gym.Space | None = None,
                 encoder: EncoderFn | None = None, seed: int = 0) -> None:
        super().__init__(model, task=task, action_space=action_space, encoder=encoder, seed=seed)
        _require_lagrangian(model)
        if model.dynamics.forces is None:
            raise ValueError("the model has no forces network (action_dim=0): nothing to control")
        _check_positive("r_weight", r_weight)
        self.goal = goal if goal is not None else potential_maximum(model)
        self.k = torch.from_numpy(lqr_gain(model, self.goal, q_weights=q_weights, r_weight=r_weight)).float()
        self.k = self.k.to(self.device)  # (m, L)
        n = model.config.q_dim
        self.z_goal = torch.cat([self.goal.q, self.goal.q.new_zeros(n)])
        self.revolute = torch.tensor(revolute_joints(model), device=self.device)

    def deviation(self, z: Tensor) -> Tensor:
        """``z - z_goal`` ``(N, L)``, the revolute coordinates' differences wrapped."""
        return deviation(z, self.z_goal, self.revolute)

    def act(self, z: Tensor) -> Tensor:
        return (-(self.deviation(z) @ self.k.T)).clamp(self.low, self.high)


# ---------------------------------------------------------------------------- energy control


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

    Args:
        model, task, action_space, encoder, seed, goal, q_weights, r_weight: see :class:`LQRController`.
        gain: ``k`` (input units).
        switch_angle, switch_energy: where LQR takes over.
        position_gain, velocity_gain: the prismatic joints' spring-damper (1/s^2, 1/s).
    """

    def __init__(self, model: LagNetViP, *, goal: Goal | None = None, gain: float = 10.0,
                 switch_angle: float = 0.6, switch_energy: float = 0.3, position_gain: float = 10.0,
                 velocity_gain: float = 10.0, q_weights: Sequence[float] = (1.0, 0.1), r_weight: float = 0.001,
                 task: Task | str | None = None, action_space: gym.Space | None = None,
                 encoder: EncoderFn | None = None, seed: int = 0) -> None:
        for name, value in (("gain", gain), ("switch_angle", switch_angle), ("switch_energy", switch_energy),
                            ("position_gain", position_gain), ("velocity_gain", velocity_gain)):
            _check_positive(name, value)
        super().__init__(model, goal=goal, q_weights=q_weights, r_weight=r_weight, task=task,
                         action_space=action_space, encoder=encoder, seed=seed)
        self.gain, self.switch_angle, self.switch_energy = float(gain), float(switch_angle), float(switch_energy)
        self.position_gain, self.velocity_gain = float(position_gain), float(velocity_gain)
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
        gap = (g.energy - pumped_energy(self.model, z)) / g.energy_scale  # (N,)
        w, prismatic = self._response(z[:, :n])
        power = (w.transpose(1, 2) @ qd[..., None])[..., 0]  # (N, m): dE/dt per unit input
        swing = self.gain * gap[:, None] * power / self._w_goal
        dz = self.deviation(z)
        if prismatic is not None:  # the spring-damper of the prismatic joints, as inputs
            p = ~self.revolute
            accel = -(self.position_gain * dz[:, :n][:, p] + self.velocity_gain * qd[:, p])  # (N, n_p)
            swing = swing + (torch.linalg.pinv(prismatic) @ accel[..., None])[..., 0]
        near = (dz[:, :n][:, self.revolute].abs() < self.switch_angle).all(-1) & (gap.abs() < self.switch_energy)
        return torch.where(near[:, None], super().act(z), swing.clamp(self.low, self.high))


# ---------------------------------------------------------------------------- by name

#: Controllers by name, each a factory ``(model, **kwargs) -> controller`` (the keyword arguments of
#: the controller's class), with the settings measured best for the shipped models (docs/control.md).
CONTROLLERS: dict[str, Callable[..., ModelController]] = {
    "mppi": lambda model, **kw: MPCPlanner(model, **{"optimizer": MPPI(samples=128, noise=1.0, temperature=1.0),
                                                     "horizon": 15, **kw}),
    "mppi-energy": lambda model, **kw: MPCPlanner(model, **{"optimizer": MPPI(samples=128, noise=1.0,
                                                                              temperature=1.0),
                                                            "horizon": 15, "energy_weight": 10.0, **kw}),
    "mppi-prior": lambda model, **kw: MPCPlanner(model, **{"optimizer": MPPI(samples=128, noise=1.0,
                                                                             temperature=1.0),
                                                           "horizon": 15, **_with_prior(model, kw)}),
    "shooting": lambda model, **kw: MPCPlanner(model, **{"optimizer": CEM(samples=512, iterations=1),
                                                         "horizon": 10, **kw}),
    "shooting-energy": lambda model, **kw: MPCPlanner(model, **{"optimizer": CEM(samples=512, iterations=1),
                                                                "horizon": 10, "energy_weight": 10.0, **kw}),
    "cem": lambda model, **kw: MPCPlanner(model, **{"optimizer": CEM(samples=256, elites=16, iterations=2),
                                                    "horizon": 10, **kw}),
    "cem-energy": lambda model, **kw: MPCPlanner(model, **{"optimizer": CEM(samples=256, elites=16, iterations=2),
                                                           "horizon": 10, "energy_weight": 10.0, **kw}),
    "lqr": lambda model, **kw: LQRController(model, **kw),
    "energy": lambda model, **kw: EnergyController(model, **kw),
}
#: Controllers that read the learned energy, hence need a Lagrangian angle model.
ENERGY_CONTROLLERS = ("mppi-energy", "mppi-prior", "shooting-energy", "cem-energy", "lqr", "energy")
#: The default controller of each system's first task (the best measured on its shipped model).
DEFAULT_CONTROLLER = {"pendulum": "energy", "acrobot": "cem-energy", "cartpole": "lqr"}
#: Per (system, task): the default controller and the controllers' settings there, where they differ
#: from the factories' (physical units: a cartpole's force is 10 N, its period 0.02 s).
TASK_SETTINGS: dict[tuple[str, str], dict[str, Any]] = {
    ("cartpole", "balance"): {
        "default": "lqr",
        "lqr": {"q_weights": (1.0, 10.0, 1.0, 1.0), "r_weight": 0.1},
        "energy": {"q_weights": (1.0, 10.0, 1.0, 1.0), "r_weight": 0.1, "gain": 50.0, "switch_angle": 0.35,
                   "switch_energy": 0.25},
        "cem": {"optimizer": CEM(samples=64, elites=8, iterations=2), "horizon": 25, "value_weight": 0.1,
                "q_weights": (1.0, 10.0, 1.0, 1.0), "r_weight": 0.1},
        "shooting": {"optimizer": CEM(samples=128, iterations=1), "horizon": 25, "value_weight": 0.1,
                     "q_weights": (1.0, 10.0, 1.0, 1.0), "r_weight": 0.1},
    },
    ("cartpole", "swingup"): {
        "default": "energy",
        "lqr": {"q_weights": (1.0, 10.0, 1.0, 1.0), "r_weight": 0.1},
        "energy": {"q_weights": (1.0, 10.0, 1.0, 1.0), "r_weight": 0.1, "gain": 50.0, "switch_angle": 0.35,
                   "switch_energy": 0.25},
        "mppi": {"optimizer": MPPI(samples=512, noise=5.0, temperature=0.1), "horizon": 60},
        "mppi-prior": {"optimizer": MPPI(samples=64, noise=3.0, temperature=0.1), "horizon": 30,
                       "value_weight": 0.03, "q_weights": (1.0, 10.0, 1.0, 1.0), "r_weight": 0.1},
    },
}


def _with_prior(model: LagNetViP, kw: dict[str, Any]) -> dict[str, Any]:
    """``kw`` with ``prior``: the task's energy controller (same task, action space and encoder)."""
    if "prior" in kw:
        return kw
    shared = {k: kw[k] for k in ("task", "action_space", "encoder", "seed") if k in kw}
    return {**kw, "prior": make_controller("energy", model, **shared)}


def _task_name(system: str, task: Task | str | None) -> str:
    return resolve_task(system, task).name if not isinstance(task, Task) else task.name


def default_controller(system: str, task: Task | str | None = None) -> str:
    """The default controller of ``system``'s ``task`` (None: its first)."""
    settings = TASK_SETTINGS.get((system, _task_name(system, task)), {})
    return settings.get("default", DEFAULT_CONTROLLER[system])


def make_controller(name: str, model: LagNetViP, *, task: Task | str | None = None, seed: int = 0,
                    action_space: gym.Space | None = None, encoder: EncoderFn | None = None,
                    **options: Any) -> ModelController:
    """The controller ``name`` (a key of :data:`CONTROLLERS`) on ``model`` for ``task`` (default: the
    system's first), with the task's settings (:data:`TASK_SETTINGS`) and then ``options`` over the
    factory's; ``options`` are the controller class's keyword arguments (e.g. ``score=``)."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; expected one of {sorted(CONTROLLERS)}")
    system = model.config.system
    resolved = resolve_task(system, task, action_space)
    settings = TASK_SETTINGS.get((system, resolved.name), {}).get(name, {})
    return CONTROLLERS[name](model, **{**settings, **options, "task": resolved, "seed": seed,
                                       "action_space": action_space, "encoder": encoder})
