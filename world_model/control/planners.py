"""Model-predictive control on batched latent rollouts: MPPI (Box actions) and CEM (Discrete ones).

At every step an optimizer searches action sequences over ``horizon`` latent steps for the best
return under a task's score (the model's learned reward and termination heads by default,
:func:`world_model.control.base.model_score`), optionally minus an energy term and a terminal LQR
cost from the learned Lagrangian; the first action is applied and the rest warm-starts the next
search (as mbrl-lib's ``TrajectoryOptimizer``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from world_model.control.base import (
    ModelController,
    RewardFn,
    TaskScore,
    check_positive,
    deviation,
    model_score,
    revolute_joints,
)
from world_model.control.energy import Goal, lqr, pumped_energy, task_goal
from world_model.model.lagnetvip import LagNetViP

__all__ = ["MPPI", "CEM", "MPCPlanner"]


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
            check_positive(name, value, kind)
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
            check_positive(name, value, int)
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
        model: see :class:`ModelController`; ``**common``: its other arguments (``task``,
            ``action_space``, ``encoder``, ``observer``, ``seed``).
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
                 reward_fn: RewardFn | None = None, prior: ModelController | None = None, **common: Any) -> None:
        super().__init__(model, **common)
        check_positive("horizon", horizon, int)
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
            goal = task_goal(model, self.task, pixels=common.get("encoder") is None)
        if energy_weight > 0:
            self.energy = EnergyTerm(goal, float(energy_weight))
        self.value: tuple[float, Tensor, Tensor, Tensor] | None = None  # weight, P, z_goal, revolute
        if value_weight > 0:
            check_positive("r_weight", r_weight)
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
