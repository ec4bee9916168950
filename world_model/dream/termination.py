"""How a dream decides that an episode has ended: the model's learned termination head, or the task's
own declared rule on the state the latent stands for.

A termination head learns only the reasons for ending that its data show. The cartpole's data keep
the cart within 2 m of the rail's centre (so that it stays in view), and the encoder folds beyond
them, so its head never learns that the balance also ends with the cart off the 2.4 m rail; an
agent trained in that dream drives the real cart off it (docs/experiments.md). A joint model's
coordinates are the declared system's own (a prismatic joint metric by the decoder's construction,
a revolute one in radians), up to an offset per joint that the task's declared goal fixes: the goal
state, rendered and encoded (:func:`world_model.control.energy.task_goal`), gives its coordinates
in the chart. :class:`DeclaredTermination` applies the task's ``terminated`` to
``goal_state + (z - z_goal)``. By default (``"auto"``) a dream of such a task ends when either the
head or the rule says so: the head keeps the endings it did learn (the cartpole's pole past 12
degrees, which the shipped head calls at about 9 degrees at rest: a margin that an agent trained
in the dream keeps on the real cart), the rule adds those it could not (the rail). The rule
assumes the chart turns each revolute joint the declaration's way round (a bound symmetric in
the angle, as CartPole-v1's, does not depend on it).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from world_model.model.lagnetvip import LagNetViP

__all__ = ["TERMINATIONS", "DeclaredTermination", "resolve_termination"]

#: ``termination=`` of the dreams: ``"learned"`` (the model's head), ``"declared"`` (the task's rule),
#: ``"either"`` (an episode ends when the head or the rule says so), ``"auto"`` (``"either"`` where the
#: task declares a goal and the model has joint coordinates, else ``"learned"``).
TERMINATIONS = ("auto", "learned", "declared", "either")


class DeclaredTermination:
    """The task's own termination rule on latents ``z (B, L)`` of a joint model (see the module docstring).

    Raises:
        ValueError: a model without joint coordinates, or a task that declares no goal state.
    """

    def __init__(self, model: LagNetViP, task: Any) -> None:
        from world_model.control.base import revolute_joints
        from world_model.control.energy import task_goal

        if not model.angles:
            raise ValueError("the task's declared termination ('declared', 'either') needs a model with joint "
                             "coordinates (coordinates='angles'): a euclidean latent is not the system's state")
        if getattr(task, "goal_state", None) is None:
            raise ValueError(f"the task's declared termination ('declared', 'either') needs a task that declares its "
                             f"goal_state (the {task.system}'s {task.name} does not): use termination='learned'")
        n = model.config.q_dim
        goal = task_goal(model, task)
        self.task = task
        self.revolute = np.array(revolute_joints(model))
        chart_goal = goal.q.detach().cpu().numpy().astype(np.float64)
        #: ``state's q = z's q + offset`` (revolute ones then wrapped to ``[-pi, pi)``).
        self.offset = np.asarray(task.goal_state[:n], dtype=np.float64) - chart_goal

    def states(self, z: np.ndarray | torch.Tensor) -> np.ndarray:
        """The system's states ``(B, 2n)`` float64 that latents ``z (B, L)`` stand for."""
        z = z.detach().cpu().numpy() if isinstance(z, torch.Tensor) else np.asarray(z)
        n = len(self.offset)
        q = z[:, :n].astype(np.float64) + self.offset
        q = np.where(self.revolute, (q + np.pi) % (2 * np.pi) - np.pi, q)
        return np.concatenate([q, z[:, n:].astype(np.float64)], axis=1)

    def __call__(self, z: np.ndarray | torch.Tensor) -> np.ndarray:
        """``(B,)`` bool: the task's ``terminated`` on the states of ``z``."""
        return np.asarray(self.task.terminated(self.states(z)), dtype=bool).reshape(-1)


def resolve_termination(termination: object, model: LagNetViP, task: Any) -> tuple[DeclaredTermination | None, bool]:
    """``termination`` (one of :data:`TERMINATIONS`) -> the task's rule (None: not used) and whether the
    learned head is used too."""
    if not isinstance(termination, str) or termination not in TERMINATIONS:
        raise ValueError(f"termination must be one of {TERMINATIONS}, got {termination!r}")
    if termination == "learned":
        return None, True
    if termination == "auto":
        if not model.angles or getattr(task, "goal_state", None) is None:
            return None, True
        termination = "either"
    return DeclaredTermination(model, task), termination == "either"
