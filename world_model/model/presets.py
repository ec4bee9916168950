"""The model presets: per system, the configs of its recipes (the paper's, the shipped ones, tiny
ones for tests), the shipped checkpoints' files and how a model of it is evaluated.

These are training choices, so they live here rather than in the system's declaration; what is
physics (the control period, the number of inputs, whether an episode can end) is read from the
declaration (:func:`system_model`). A system without presets (a new declaration) trains from a
config of its own (``Config(name, ModelConfig(system=...), DataConfig(...), TrainConfig(...))``)
and is evaluated with :func:`evaluation`'s defaults. Outside ``lagnet_envs.systems`` and the
presets modules (this one and :mod:`world_model.control.presets`), no code names a system.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from lagnet_envs import systems
from world_model.model.config import Config, DataConfig, ModelConfig, TrainConfig

__all__ = ["PRESETS", "SHIPPED", "EUCLIDEAN_LATENT", "Evaluation", "EVALUATIONS", "evaluation", "system_model",
           "shipped_preset", "tiny_preset"]

#: The paper's euclidean latent size per system (``z = (q, q_dot)`` of this size; an angle model's
#: is ``2 * joints``, which is also the default of a system not listed).
EUCLIDEAN_LATENT = {"pendulum": 4, "acrobot": 6, "cartpole": 4}


def system_model(system: str, **kw: Any) -> ModelConfig:
    """A :class:`ModelConfig` of ``system`` with what its declaration fixes: the control period
    ``dt``, the number of inputs ``action_dim`` (the columns of its input matrix ``B``) and a
    termination head if any task's episodes can end; the latent size of :data:`EUCLIDEAN_LATENT`
    (default ``2 * joints``); ``kw`` over all of these."""
    decl = systems.get(system)
    params = decl.params()
    inputs = np.asarray(decl.input_matrix(np.zeros((1, decl.q_dim)), params)).shape[-1]
    base = {"latent_dim": EUCLIDEAN_LATENT.get(system, 2 * decl.q_dim), "dt": float(params.dt),
            "action_dim": int(inputs), "termination_head": any(task.terminates for task in decl.tasks)}
    return ModelConfig(system=system, **{**base, **kw})


PRESETS: dict[str, Config] = {
    # The paper's recipe: zero-torque data, N = 10,000 (8,000 train), Adam.
    "paper-pendulum": Config(
        "paper-pendulum",
        system_model("pendulum"),
        DataConfig(10_000, 10, "zero"),
        TrainConfig(lr=1e-3),
    ),
    "paper-acrobot": Config(
        "paper-acrobot",
        system_model("acrobot"),
        DataConfig(10_000, 2, "zero"),
        TrainConfig(lr=1e-4),
    ),
    # The shipped models: random torques so the forces network and the reward head are learned.
    "pendulum": Config(
        "pendulum",
        system_model("pendulum", integrator="semi_implicit"),
        DataConfig(10_000, 10, "random"),
        TrainConfig(epochs=80, lr=1e-3),
    ),
    "acrobot": Config(
        "acrobot",
        system_model("acrobot", integrator="rk4"),
        DataConfig(10_000, 4, "random"),
        TrainConfig(epochs=40, lr=1e-3),
    ),
    # Angle coordinates (the configuration space of revolute joints), kinematic velocity,
    # coordinate-aware per-frame decoder; auto-encoder, then dynamics on frozen encodings,
    # then everything jointly (see docs/experiments.md for how this recipe was chosen).
    "pendulum-angles": Config(
        "pendulum-angles",
        system_model("pendulum", coordinates="angles", latent_dim=2, integrator="rk4", hidden=64,
                      velocity="fitted"),
        DataConfig(10_000, 10, "random"),
        TrainConfig(epochs=23, batch_size=256, lr=3e-3, warmup_epochs=3, dynamics_warmup_epochs=20,
                    joint_lr=3e-4, rollout_starts=1, gamma=1.0, lr_decay=0.05),
    ),
    "acrobot-angles": Config(
        "acrobot-angles",
        system_model("acrobot", coordinates="angles", latent_dim=4, integrator="rk4", hidden=64,
                      velocity="fitted", overlap="max"),
        DataConfig(10_000, 6, "random"),
        TrainConfig(epochs=72, batch_size=256, lr=3e-3, warmup_epochs=12, dynamics_warmup_epochs=60,
                    joint_lr=3e-4, rollout_starts=1, gamma=1.0, lr_decay=0.05),
    ),
    # The cartpole: a prismatic joint (the cart, x in metres by the camera's scale) and a revolute
    # one (the pole); bodies combined by their maximum, as the renderer draws them; data under
    # the swing-up's continuous random forces with a weak pull to the rail's centre (which keeps
    # the cart in view), one reward and termination head per task (balance, swing-up); the force
    # drives the cart only (`actuation="declared"`, so the pole moves through the coupling in D);
    # D, V and B do not read the cart's place on its level rail (`cyclic="declared"`). The shipped
    # model's recipe; `lat_max_recon=1.5` with 25 dynamics epochs fits V and B better but overflows on
    # folded starts (docs/experiments.md), so it waits for a guard before it is shipped.
    "cartpole": Config(
        "cartpole",
        system_model("cartpole", coordinates="angles", integrator="rk4", hidden=64, velocity="fitted",
                     overlap="max-coverage", inertia_floor=0.01, actuation="declared", cyclic="declared",
                     refine=3),
        DataConfig(8_000, 10, "centred", task="swingup"),
        TrainConfig(epochs=20, batch_size=256, lr=3e-3, warmup_epochs=5, dynamics_warmup_epochs=15,
                    dynamics_lr=1e-3, grad_clip=1.0, rollout_starts=1, gamma=1.0, lr_decay=0.05, threads=1,
                    track=1e-2, track_epochs=2, lat_huber=0.05, lat_max_speed=25.0),
    ),
    # Tiny runs for tests and smoke checks.
    "tiny-pendulum": Config(
        "tiny-pendulum",
        system_model("pendulum", hidden=16, head_hidden=8),
        DataConfig(40, 4, "random"),
        TrainConfig(epochs=2, batch_size=8),
    ),
    "tiny-acrobot": Config(
        "tiny-acrobot",
        system_model("acrobot", hidden=16, head_hidden=8),
        DataConfig(40, 3, "random"),
        TrainConfig(epochs=2, batch_size=8, lr=1e-4),
    ),
    # Tiny angle models (the shipped recipes' architecture and phases, test-sized).
    "tiny-pendulum-angles": Config(
        "tiny-pendulum-angles",
        system_model("pendulum", coordinates="angles", latent_dim=2, integrator="rk4", hidden=16, head_hidden=8),
        DataConfig(40, 4, "random"),
        TrainConfig(epochs=2, batch_size=8, warmup_epochs=1, dynamics_warmup_epochs=1),
    ),
    "tiny-cartpole": Config(
        "tiny-cartpole",
        system_model("cartpole", coordinates="angles", integrator="rk4", hidden=16, head_hidden=8,
                     velocity="fitted", overlap="max-coverage", refine=1),
        DataConfig(40, 4, "centred", task="swingup"),
        TrainConfig(epochs=3, batch_size=8, warmup_epochs=2, dynamics_warmup_epochs=1, track=1e-2),
    ),
    "tiny-acrobot-angles": Config(
        "tiny-acrobot-angles",
        system_model("acrobot", coordinates="angles", latent_dim=4, integrator="rk4", hidden=16, head_hidden=8,
                      overlap="max"),
        DataConfig(40, 3, "random"),
        TrainConfig(epochs=2, batch_size=8, warmup_epochs=1, dynamics_warmup_epochs=1),
    ),
}


#: The shipped checkpoints (package data in ``world_model/pretrained``), by the name
#: ``load_pretrained`` and ``LagDream-v0`` take: the system's.
SHIPPED = {"pendulum": "pendulum.safetensors", "acrobot": "acrobot.safetensors", "cartpole": "cartpole.safetensors"}


class Evaluation(NamedTuple):
    """How ``lagnet evaluate`` reports a model of a system: rollout steps, and the windows of steps
    (``(first, last)`` inclusive) whose mean errors it prints."""

    horizon: int
    windows: tuple[tuple[int, int], ...]


#: Per system: rollouts to 100 pendulum steps (its training sequences cover 9), 20 acrobot steps
#: (3 covered), 60 cartpole steps (9 covered).
EVALUATIONS = {
    "pendulum": Evaluation(100, ((1, 9), (10, 20), (21, 100))),
    "acrobot": Evaluation(20, ((1, 3), (4, 6), (7, 20))),
    "cartpole": Evaluation(60, ((1, 9), (10, 20), (21, 60))),
}


def evaluation(system: str) -> Evaluation:
    """:data:`EVALUATIONS` of ``system``; for a system without one, 60 steps (at most its default
    task's episode) in the windows 1-9, 10-20, 21-end."""
    if system in EVALUATIONS:
        return EVALUATIONS[system]
    horizon = min(60, systems.get(system).task().episode_steps)
    return Evaluation(horizon, ((1, 9), (10, 20), (21, horizon)))


def shipped_preset(system: str) -> str:
    """The name of the preset ``system``'s shipped model was trained with: the angle model's
    (``SYSTEM-angles``, or the system's own name where that is already its angle recipe)."""
    name = f"{system}-angles"
    if name in PRESETS:
        return name
    if system in PRESETS and PRESETS[system].model.coordinates == "angles":
        return system
    raise ValueError(f"no shipped preset of the {system}; presets: {sorted(PRESETS)}")


def tiny_preset(system: str, *, angles: bool = False) -> str:
    """The tiny (test-sized) preset of ``system``: ``tiny-SYSTEM`` (``angles``: an angle model's,
    ``tiny-SYSTEM-angles``, or ``tiny-SYSTEM`` where that is already one)."""
    for name in ((f"tiny-{system}-angles", f"tiny-{system}") if angles else (f"tiny-{system}",)):
        if name in PRESETS and (not angles or PRESETS[name].model.coordinates == "angles"):
            return name
    raise ValueError(f"no tiny{' angle' if angles else ''} preset of the {system}; presets: {sorted(PRESETS)}")
