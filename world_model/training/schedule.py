"""The training schedule of a :class:`~world_model.model.config.TrainConfig`, for every caller of the
trainer: its phases, each phase's loss terms, and the learning rate at any point of a phase.

The schedule is defined over epochs (``lagnet train`` runs whole epochs). A caller that trains for a
budget of optimizer steps instead (the model-based loop's fits) spends them on the same phases in
proportion to their epochs (:func:`phase_plan`), and step ``i`` of ``n`` of a phase sits at the same
fraction of that phase's epochs (:func:`step_epoch`), so it gets the learning rate an epoch there
would.
"""

from __future__ import annotations

import math

from world_model.model.config import TrainConfig

__all__ = ["PHASES", "phase", "phase_terms", "phase_epochs", "learning_rate", "cosine_decay", "phase_plan",
           "step_epoch", "tracks"]

#: The phases in their order: ``ae`` (auto-encoder warm-up), ``dynamics`` (encoder frozen), ``joint``.
PHASES = ("ae", "dynamics", "joint")


def phase(tc: TrainConfig, epoch: float) -> str:
    """The phase of ``epoch``; all epochs are ``joint`` without ``ae`` in the terms."""
    if "ae" not in tc.terms:
        return "joint"
    if epoch < tc.warmup_epochs:
        return "ae"
    if epoch < tc.warmup_epochs + tc.dynamics_warmup_epochs:
        return "dynamics"
    return "joint"


def phase_terms(tc: TrainConfig, name: str, *, angles: bool) -> tuple[str, ...]:
    """Loss terms of a phase: the warm-up reconstructs only; an angle model's dynamics phase
    fits the rollout to the frozen encodings (``lat``) without decoding."""
    if name == "ae":
        return ("ae",)
    if name == "dynamics" and angles and "lat" in tc.terms:
        return ("lat",)
    return tc.terms


def tracks(tc: TrainConfig, epoch: float, *, angles: bool) -> bool:
    """Whether the auto-encoder warm-up at ``epoch`` tracks (``train.track``, joint models only): from
    its second epoch (the first makes a chart to track) for ``track_epochs`` epochs (None: to the
    warm-up's end). A tracking step reads whole sequences (``batch_size // horizon`` of them, about
    as many frames as a plain step's single observations)."""
    if tc.track <= 0 or not angles or phase(tc, epoch) != "ae":
        return False
    last = tc.warmup_epochs if tc.track_epochs is None else 1 + tc.track_epochs
    return 1 <= epoch < last


def phase_epochs(tc: TrainConfig, name: str) -> tuple[float, float]:
    """The epochs ``[start, end)`` the phase ``name`` spans (at least one: a phase of no epochs that a
    caller still runs, such as the loop's fine-tuning after the schedule, spans the epoch after it)."""
    starts = {"ae": 0, "dynamics": tc.warmup_epochs, "joint": tc.warmup_epochs + tc.dynamics_warmup_epochs}
    ends = {"ae": tc.warmup_epochs, "dynamics": starts["joint"], "joint": tc.epochs}
    if "ae" not in tc.terms:
        starts["joint"] = 0
    start = starts[name]
    return float(start), float(max(ends[name], start + 1))


def learning_rate(tc: TrainConfig, epoch: float, name: str) -> float:
    """The phase's base rate (``joint_lr`` once joint, ``dynamics_lr`` in the dynamics phase, when
    set), cosine-decayed over the phase's epochs
    to ``lr_decay`` times it."""
    base = tc.joint_lr if name == "joint" and tc.joint_lr else tc.lr
    if name == "dynamics" and tc.dynamics_lr:
        base = tc.dynamics_lr
    if tc.lr_decay == 1.0:
        return base
    start, end = phase_epochs(tc, name)
    return cosine_decay(base, (epoch - start) / (end - start), floor=tc.lr_decay)


def cosine_decay(base: float, progress: float, *, floor: float = 0.0) -> float:
    """``base`` at ``progress`` 0, cosine-decayed to ``floor`` times it at 1 (``progress`` clamped to [0, 1])."""
    progress = min(1.0, max(0.0, progress))
    return base * (floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress)))


def phase_plan(tc: TrainConfig, steps: int) -> list[tuple[str, int]]:
    """How ``steps`` optimizer steps from scratch are spent: the phases in proportion to their epochs.

    Without ``ae`` in the terms, or without warm-up epochs, all steps are joint.
    """
    ae = dyn = 0
    if "ae" in tc.terms:
        ae = round(steps * min(tc.warmup_epochs, tc.epochs) / tc.epochs)
        dyn = round(steps * max(0, min(tc.dynamics_warmup_epochs, tc.epochs - tc.warmup_epochs)) / tc.epochs)
    plan = [("ae", ae), ("dynamics", dyn), ("joint", steps - ae - dyn)]
    return [(name, n) for name, n in plan if n > 0]


def step_epoch(tc: TrainConfig, name: str, step: int, steps: int) -> float:
    """Where step ``step`` of a phase ``name`` of ``steps`` steps sits among the phase's epochs."""
    start, end = phase_epochs(tc, name)
    return start + (end - start) * step / max(1, steps)
