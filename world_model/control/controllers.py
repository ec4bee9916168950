"""Control with the learned physics: planners over batched latent rollouts, LQR, and energy shaping.

A trained LagNetViP is a differentiable simulator of its system in its own coordinates: a
Lagrangian whose mass matrix, potential and input matrix equal the true ones up to the gauge
(``lagnet inspect``). It gives controllers that need no policy training; this module holds them
by name (:data:`CONTROLLERS`, :func:`make_controller`, with the settings measured per task in
:data:`TASK_SETTINGS`) and re-exports them from :mod:`~world_model.control.base` (what they share),
:mod:`~world_model.control.planners` and :mod:`~world_model.control.energy`:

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
- ``"dp"`` (:class:`world_model.control.dp.DPController`, the pendulum's default): the optimal
  finite-horizon policy of a learned model of one degree of freedom, by value iteration on a
  grid of its latent ``(q, q_dot)``.

The controllers name no system: they read the joint types (revolute, on the circle; prismatic,
on the line) of the model's system and the task's action rules (:mod:`lagnet_envs.tasks`); only the
tables of measured defaults (:mod:`world_model.control.presets`) are per system and task.
All act on real observations through the model's encoder (pixels by default; any ``encoder``,
such as :func:`world_model.control.analytic.state_encoder` on a state environment). The encoded velocity
uses the torques that were actually applied between the history frames (the controller applied
them; zero before the episode's first action, as the environments' reset frames are free
motion). They have SB3's ``predict(obs, state=None, episode_start=None, deterministic=True)``,
so that ``stable_baselines3.common.evaluation.evaluate_policy`` scores them like an agent.

Goals (:class:`Goal`) come from the learned potential's maximum over the revolute joints
(:func:`potential_maximum`: the upright pendulum, acrobot or pole, found without labels; a
prismatic joint's goal is its chart's origin) or from an encoded goal image
(:func:`goal_from_observation`); a task that declares its ``goal_state`` (the cartpole's: the pole
upright over the rail's centre) is shown it as an image (:func:`task_goal`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym

from lagnet_envs.tasks import Task
from world_model.control.base import (
    EncoderFn,
    ModelController,
    RewardFn,
    TaskScore,
    deviation,
    model_score,
    resolve_task,
    revolute_joints,
)
from world_model.control.energy import (
    EnergyController,
    Goal,
    LQRController,
    goal_from_observation,
    input_matrix,
    linearise,
    lqr,
    lqr_gain,
    potential_maximum,
    pumped_energy,
    task_goal,
)
from world_model.control.planners import CEM, MPPI, MPCPlanner
from world_model.control.presets import DEFAULT_CONTROLLER, TASK_SETTINGS
from world_model.model.lagnetvip import LagNetViP

__all__ = [
    "Goal",
    "TaskScore",
    "model_score",
    "input_matrix",
    "revolute_joints",
    "pumped_energy",
    "potential_maximum",
    "goal_from_observation",
    "task_goal",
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
    "CACHING_CONTROLLERS",
    "TASK_SETTINGS",
    "default_controller",
    "resolve_task",
    "make_controller",
    "EncoderFn",
    "RewardFn",
]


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
    "dp": lambda model, **kw: _dp_controller(model, **kw),
}
#: Controllers that read the learned energy, hence need a Lagrangian angle model.
ENERGY_CONTROLLERS = ("mppi-energy", "mppi-prior", "shooting-energy", "cem-energy", "lqr", "energy")
#: Controllers that precompute per model and cache it beside the model's checkpoint file.
CACHING_CONTROLLERS = ("dp",)
def _with_prior(model: LagNetViP, kw: dict[str, Any]) -> dict[str, Any]:
    """``kw`` with ``prior``: the task's energy controller (same task, action space and encoder)."""
    if "prior" in kw:
        return kw
    shared = {k: kw[k] for k in ("task", "action_space", "encoder", "seed") if k in kw}
    return {**kw, "prior": make_controller("energy", model, observer=None, **shared)}  # acts on model latents


def default_controller(system: str, task: Task | str | None = None) -> str:
    """The default controller of ``system``'s ``task`` (None: its first): the one measured best there
    (:data:`~world_model.control.presets.TASK_SETTINGS`, :data:`~world_model.control.presets.DEFAULT_CONTROLLER`),
    else, for a system without measured defaults, the planner of the task's actions (``"mppi"`` for
    Box actions, ``"cem"`` for Discrete ones)."""
    resolved = resolve_task(system, task) if not isinstance(task, Task) else task
    settings = TASK_SETTINGS.get((system, resolved.name), {})
    if "default" in settings:
        return settings["default"]
    return DEFAULT_CONTROLLER.get(system) or ("mppi" if resolved.continuous else "cem")


def _dp_controller(model: LagNetViP, **kw: Any) -> ModelController:
    from world_model.control.dp import DPController  # it builds on ModelController: imported on use

    return DPController(model, **kw)


def make_controller(name: str, model: LagNetViP, *, task: Task | str | None = None, seed: int = 0,
                    action_space: gym.Space | None = None, encoder: EncoderFn | None = None,
                    checkpoint: str | None = None, **options: Any) -> ModelController:
    """The controller ``name`` (a key of :data:`CONTROLLERS`) on ``model`` for ``task`` (default: the
    system's first), with the task's settings (:data:`TASK_SETTINGS`) and then ``options`` over the
    factory's; ``options`` are the controller class's keyword arguments (e.g. ``score=``).
    ``checkpoint``: the file the model was loaded from, if any (:data:`CACHING_CONTROLLERS` keep their
    per-model work beside it)."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; expected one of {sorted(CONTROLLERS)}")
    system = model.config.system
    resolved = resolve_task(system, task, action_space)
    settings = TASK_SETTINGS.get((system, resolved.name), {}).get(name, {})
    kw: dict[str, Any] = {**settings, **options, "task": resolved, "seed": seed, "action_space": action_space,
                          "encoder": encoder}
    if name in CACHING_CONTROLLERS and checkpoint:
        kw["checkpoint"] = checkpoint
    return CONTROLLERS[name](model, **kw)
