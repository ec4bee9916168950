"""Control with the learned physics: planners over batched latent rollouts, and an energy controller.

A trained LagNetViP is a differentiable simulator of its system in its own coordinates: a
Lagrangian whose mass matrix, potential and input matrix equal the true ones up to one scale
(``lagnet inspect``). This module turns it into controllers that need no policy training:

- :class:`MPCPlanner`: model-predictive control. At every step an optimizer searches action
  sequences over ``horizon`` latent steps for the best return under the learned reward (and
  termination) heads, optionally minus an energy term ``|E(z_H) - E_goal|`` from the learned
  Lagrangian; the first action is applied and the rest warm-starts the next search (as
  mbrl-lib's ``TrajectoryOptimizer``). Optimizers: :class:`MPPI` for Box actions,
  :class:`CEM` over the discrete torques (one iteration is random shooting) for Discrete ones.
- :class:`EnergyController`: swing-up by energy shaping with the learned ``D``, ``V`` and ``B``,
  then LQR on the learned dynamics linearised at the goal.
- ``"dp"`` (:class:`world_model.control.dp.DPController`, the pendulum's default): the optimal
  finite-horizon policy of a learned model of one degree of freedom, by value iteration on a
  grid of its latent ``(q, q_dot)``.

Both act on real pixel observations through the model's encoder. The encoded velocity uses the
torques that were actually applied between the history frames (the controller applied them;
zero before the episode's first action, as the environments' reset frames are free motion).
They have SB3's ``predict(obs, state=None, episode_start=None, deterministic=True)``, so that
``stable_baselines3.common.evaluation.evaluate_policy`` scores them like an agent.

Goals (:class:`Goal`) come from the learned potential's maximum (:func:`potential_maximum`:
the upright configuration of the pendulum and the acrobot, found without labels) or from an
encoded goal image (:func:`goal_from_observation`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from world_model.model.lagnetvip import LagNetViP, to_tensor
from world_model.model.lagrangian import LagrangianDynamics, wrap_angle

__all__ = [
    "Goal",
    "input_matrix",
    "potential_maximum",
    "goal_from_observation",
    "MPPI",
    "CEM",
    "MPCPlanner",
    "EnergyController",
    "CONTROLLERS",
    "DEFAULT_CONTROLLER",
    "ENERGY_CONTROLLERS",
    "CACHING_CONTROLLERS",
    "make_controller",
]

RewardFn = Callable[[Tensor, Tensor], Tensor]
#: ``encoder(obs (N, ...) numpy, torques (N, 2, m) Tensor) -> z (N, L)``: observations to latents.
EncoderFn = Callable[[np.ndarray, Tensor], Tensor]


# ---------------------------------------------------------------------------- goals


def input_matrix(model: LagNetViP, q: Tensor) -> Tensor:
    """The learned ``B(q) (B, n, m)`` at configurations ``q (B, n)``, read off the forces network as its
    response to unit torques (exact for the control-affine ``tau = B(q) u``)."""
    m = model.config.action_dim
    eye = torch.eye(m, device=q.device)
    return torch.stack([model.dynamics.forces(q, eye[j].expand(len(q), m)) for j in range(m)], dim=-1)


class Goal(NamedTuple):
    """A target of the controllers, in the model's coordinates.

    Attributes:
        q: the goal configuration ``(n,)`` (rad).
        energy: the goal energy of the learned Lagrangian (model units).
        energy_scale: the learned potential's range ``max V - min V`` (model units): energy
            errors are divided by it, so that weights do not depend on the Lagrangian's scale.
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
    """The configuration where the learned potential is highest (the upright pendulum or acrobot).

    A grid over the torus (``points`` per joint: 720 for one joint, 180 for two), refined by a
    finer grid around its best point (to ~0.02 degrees for one joint, ~0.1 for two).
    """
    dynamics = _require_lagrangian(model)
    n = model.config.q_dim
    points = points or (720 if n == 1 else 180)
    q = _grid(n, points).to(_device(model))
    v = _potential(dynamics, q)
    best, low, high = q[v.argmax()], float(v.min()), float(v.max())
    step = 2 * math.pi / points
    for _ in range(2):  # each pass: a 41-point grid over +-1 grid step around the best
        fine = _grid(n, 40, best, half_width=step)
        vf = _potential(dynamics, fine)
        best, high = fine[vf.argmax()], max(high, float(vf.max()))
        step /= 20
    return Goal(best.clone(), high, high - low)


@torch.no_grad()
def goal_from_observation(model: LagNetViP, obs: np.ndarray | Tensor) -> Goal:
    """The goal shown by an observation ``(3, 32, 32)`` (e.g. three identical frames of the upright
    pendulum): its encoded configuration, and the learned energy there."""
    dynamics = _require_lagrangian(model)
    x = to_tensor(obs)
    if x.ndim != 3:
        raise ValueError(f"a goal observation has shape (3, 32, 32), got {tuple(x.shape)}")
    z = model.encode(x[None].to(_device(model)))
    n = model.config.q_dim
    return Goal(z[0, :n].clone(), float(dynamics.energy(z)[0]), potential_maximum(model).energy_scale)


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


def _action_torques(space: gym.Space, system: str, device: torch.device) -> tuple[Tensor | None, Tensor, Tensor]:
    """The torques an action space can apply: the discrete choices' ``(k,)`` (None for a Box) and bounds."""
    from lagnet_envs.tasks import task_for

    if isinstance(space, gym.spaces.Discrete):
        task = task_for(system, continuous=False)
        values = torch.tensor([float(task.torque(i)) for i in range(int(space.n))], device=device)
        return values, values.min().view(1), values.max().view(1)
    if isinstance(space, gym.spaces.Box) and space.shape == (1,):
        low, high = (torch.as_tensor(b, dtype=torch.float32, device=device) for b in (space.low, space.high))
        return None, low, high
    raise ValueError(f"the controllers act in Box((1,)) or Discrete action spaces, got {space}")


class ModelController:
    """What every controller shares: observations to latents, the applied torques, SB3's ``predict``.

    Args:
        model: a trained LagNetViP.
        action_space: the real env's (default: the model's system's pixel env's).
        encoder: observations -> latents (default: the model's encoder on ``(3, 32, 32)`` frames,
            with the applied torques for the velocity).
        seed: seeds the ``torch.Generator`` of the sampling planners.
    """

    def __init__(self, model: LagNetViP, *, action_space: gym.Space | None = None,
                 encoder: EncoderFn | None = None, seed: int = 0) -> None:
        self.model = model.eval()
        c = model.config
        if action_space is None:
            from lagnet_envs.envs import LagEnv

            action_space = LagEnv(c.system, pixels=True).action_space
        self.action_space = action_space
        self.device = _device(model)
        self.choices, self.low, self.high = _action_torques(action_space, c.system, self.device)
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

    def prepare(self) -> None:
        """Do the per-model work the controller needs before its first action (none by default;
        the dp controller's value tables): called before the episodes, so that it is not timed as one."""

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
            return torque.clamp(self.low, self.high).cpu().numpy().astype(np.float32)
        return (torque - self.choices).abs().argmin(-1).cpu().numpy().astype(np.int64)

    def act(self, z: Tensor) -> Tensor:
        """Latents ``(N, L)`` -> torques ``(N, m)`` (for a discrete space, one of its choices)."""
        raise NotImplementedError


@dataclass(frozen=True)
class EnergyTerm:
    """``weight * |E(z_H) - goal.energy| / goal.energy_scale``, subtracted from a planned return."""

    goal: Goal
    weight: float


class MPCPlanner(ModelController):
    """Model-predictive control on batched latent rollouts of a LagNetViP.

    The return of an action sequence is ``sum_t alive_t r(z_t, u_t)`` with the learned reward
    head (or ``reward_fn``), where ``alive`` is the learned probability that the episode has not
    terminated yet (the termination head; 1 without one), minus ``alive_H * energy_weight *
    |E(z_H) - E_goal| / E_scale`` when ``energy_weight > 0``: a short horizon then still knows
    which states lead toward the goal (the sparse acrobot's reward says nothing until it arrives).
    A diverging rollout scores ``-inf``.

    Args:
        model, action_space, encoder, seed: see :class:`ModelController`.
        optimizer: :class:`MPPI` (Box actions) or :class:`CEM` (Discrete); default by the space.
        horizon: latent steps planned ahead.
        energy_weight: weight of the energy term (0: none).
        goal: the energy term's goal; default :func:`potential_maximum`.
        reward_fn: ``r(z (B, L), u (B, m)) -> (B,)`` instead of the model's reward head.
        prior: a controller whose closed-loop rollout in the model is proposed to the optimizer
            at every step (e.g. :class:`EnergyController`): sampling then refines a good plan
            instead of having to find it (a swing-up needs a longer view than a short horizon).
    """

    def __init__(self, model: LagNetViP, *, optimizer: MPPI | CEM | None = None, horizon: int = 30,
                 energy_weight: float = 0.0, goal: Goal | None = None, reward_fn: RewardFn | None = None,
                 prior: ModelController | None = None, action_space: gym.Space | None = None,
                 encoder: EncoderFn | None = None, seed: int = 0) -> None:
        super().__init__(model, action_space=action_space, encoder=encoder, seed=seed)
        _check_positive("horizon", horizon, int)
        if not (isinstance(energy_weight, (int, float)) and math.isfinite(energy_weight) and energy_weight >= 0):
            raise ValueError(f"energy_weight must be a finite number >= 0, got {energy_weight!r}")
        discrete = self.choices is not None
        self.optimizer = optimizer or (CEM() if discrete else MPPI())
        if self.optimizer.discrete != discrete:
            kind = "Discrete" if discrete else "Box"
            fits = "Discrete" if self.optimizer.discrete else "Box"
            raise ValueError(f"{type(self.optimizer).__name__} does not fit the {kind} action space "
                             f"{self.action_space} of the {model.config.system} (it plans {fits} actions)")
        self.horizon = int(horizon)
        self.energy = None
        if energy_weight > 0:
            self.energy = EnergyTerm(goal if goal is not None else potential_maximum(model), float(energy_weight))
        self.reward_fn = reward_fn or model.reward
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
        has_done = model.done_head is not None
        for t in range(h):
            total = total + alive * self.reward_fn(zt, u[:, t])
            zt = model.step(zt, u[:, t])
            if has_done:
                alive = alive * torch.sigmoid(-model.termination_logit(zt))
        if self.energy is not None:
            g = self.energy.goal
            gap = (model.energy(zt) - g.energy).abs() / g.energy_scale
            total = total - alive * self.energy.weight * gap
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


# ---------------------------------------------------------------------------- energy control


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


def lqr_gain(model: LagNetViP, goal: Goal, *, q_weights: tuple[float, float] = (1.0, 0.1),
             r_weight: float = 0.001) -> np.ndarray:
    """The LQR gain ``K (m, L)`` of the learned one-period dynamics linearised at ``(goal.q, 0)``, ``u = 0``.

    The state cost is ``q_weights[0]`` per joint angle and ``q_weights[1]`` per joint velocity,
    the control cost ``r_weight`` (Pendulum-v1's reward weights). The linearised dynamics are
    gauge-free: a Lagrangian scaled by ``a`` has forces scaled by ``a`` and the same motion.
    """
    n, m = model.config.q_dim, model.config.action_dim
    z0 = torch.cat([goal.q, goal.q.new_zeros(n)])[None]
    u0 = goal.q.new_zeros(1, m)
    jz, ju = torch.func.jacrev(lambda z, u: model.step(z, u)[0], argnums=(0, 1))(z0, u0)
    a, b = jz[:, 0].detach().double().cpu().numpy(), ju[:, 0].detach().double().cpu().numpy()
    cost = np.diag([q_weights[0]] * n + [q_weights[1]] * n)
    p = _dare(a, b, cost, np.eye(m) * r_weight)
    return np.linalg.solve(np.eye(m) * r_weight + b.T @ p @ b, b.T @ p @ a)


class EnergyController(ModelController):
    """Swing-up by energy shaping on the learned Lagrangian, then LQR at the goal.

    Far from the goal, ``u = k (E_goal - E) / E_scale * B(q)^T q_dot / |B(goal)|``, clipped to the
    action bounds: the learned power ``q_dot^T B u`` then has the sign that moves the learned energy
    toward the goal's, and every factor is gauge-free (energies and ``B`` scale alike). Within
    ``switch_angle`` (rad, every joint) of the goal configuration and ``switch_energy`` (fraction of
    ``E_scale``) of its energy, ``u = -K (z - z_goal)`` with the LQR gain of the learned dynamics
    linearised there (:func:`lqr_gain`).

    Args:
        model, action_space, encoder, seed: see :class:`ModelController`.
        goal: default :func:`potential_maximum`.
        gain: ``k``.
        switch_angle, switch_energy: where LQR takes over.
    """

    def __init__(self, model: LagNetViP, *, goal: Goal | None = None, gain: float = 10.0,
                 switch_angle: float = 0.6, switch_energy: float = 0.3, action_space: gym.Space | None = None,
                 encoder: EncoderFn | None = None, seed: int = 0) -> None:
        super().__init__(model, action_space=action_space, encoder=encoder, seed=seed)
        dyn = _require_lagrangian(model)
        for name, value in (("gain", gain), ("switch_angle", switch_angle), ("switch_energy", switch_energy)):
            _check_positive(name, value)
        if dyn.forces is None:
            raise ValueError("the model has no forces network (action_dim=0): nothing to control")
        self.goal = goal if goal is not None else potential_maximum(model)
        self.gain, self.switch_angle, self.switch_energy = float(gain), float(switch_angle), float(switch_energy)
        self.k = torch.from_numpy(lqr_gain(model, self.goal)).float().to(self.device)  # (m, L)
        n = model.config.q_dim
        with torch.no_grad():
            self._b_goal = float(input_matrix(self.model, self.goal.q[None]).norm())
        self.z_goal = torch.cat([self.goal.q, self.goal.q.new_zeros(n)])

    def act(self, z: Tensor) -> Tensor:
        n = self.model.config.q_dim
        q, qd = z[:, :n], z[:, n:]
        g = self.goal
        gap = (g.energy - self.model.energy(z)) / g.energy_scale  # (N,)
        power = torch.matmul(input_matrix(self.model, q).transpose(1, 2), qd[..., None])[..., 0]  # B^T q_dot (N, m)
        swing = self.gain * gap[:, None] * power / self._b_goal
        dz = z - self.z_goal
        dz = torch.cat([wrap_angle(dz[:, :n]), dz[:, n:]], dim=-1)
        hold = -(dz @ self.k.T)
        near = (dz[:, :n].abs() < self.switch_angle).all(-1) & (gap.abs() < self.switch_energy)
        return torch.where(near[:, None], hold, swing).clamp(self.low, self.high)


# ---------------------------------------------------------------------------- by name

#: Controllers by name, each a factory ``(model, seed, action_space) -> controller``, with the
#: settings measured best for the shipped models (README, "Control").
CONTROLLERS: dict[str, Callable[..., ModelController]] = {
    "mppi": lambda model, **kw: MPCPlanner(model, optimizer=MPPI(samples=128, noise=1.0, temperature=1.0),
                                           horizon=15, **kw),
    "mppi-energy": lambda model, **kw: MPCPlanner(model, optimizer=MPPI(samples=128, noise=1.0, temperature=1.0),
                                                  horizon=15, energy_weight=10.0, **kw),
    "shooting": lambda model, **kw: MPCPlanner(model, optimizer=CEM(samples=512, iterations=1), horizon=10, **kw),
    "shooting-energy": lambda model, **kw: MPCPlanner(model, optimizer=CEM(samples=512, iterations=1), horizon=10,
                                                      energy_weight=10.0, **kw),
    "cem-energy": lambda model, **kw: MPCPlanner(model, optimizer=CEM(samples=256, elites=16, iterations=2),
                                                 horizon=10, energy_weight=10.0, **kw),
    "energy": lambda model, **kw: EnergyController(model, **kw),
    "dp": lambda model, **kw: _dp_controller(model, **kw),
}
#: Controllers that read the learned energy, hence need a Lagrangian angle model.
ENERGY_CONTROLLERS = ("mppi-energy", "shooting-energy", "cem-energy", "energy")
#: Controllers that precompute per model and cache it beside the model's checkpoint file.
CACHING_CONTROLLERS = ("dp",)
#: The default controller of each system (the best measured on its shipped model).
DEFAULT_CONTROLLER = {"pendulum": "dp", "acrobot": "cem-energy"}


def _dp_controller(model: LagNetViP, **kw: Any) -> ModelController:
    from world_model.control.dp import DPController  # it builds on ModelController: imported on use

    return DPController(model, **kw)


def make_controller(name: str, model: LagNetViP, *, seed: int = 0, action_space: gym.Space | None = None,
                    encoder: EncoderFn | None = None, checkpoint: str | None = None) -> ModelController:
    """The controller ``name`` (a key of :data:`CONTROLLERS`) on ``model``; ``checkpoint``: the file the
    model was loaded from, if any (:data:`CACHING_CONTROLLERS` keep their per-model work beside it)."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; expected one of {sorted(CONTROLLERS)}")
    kw: dict[str, Any] = {"seed": seed, "action_space": action_space, "encoder": encoder}
    if name in CACHING_CONTROLLERS and checkpoint:
        kw["checkpoint"] = checkpoint
    return CONTROLLERS[name](model, **kw)
