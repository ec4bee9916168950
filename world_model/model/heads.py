"""A model's reward and termination heads for one task of its system.

A model of a system with several tasks (the cartpole's balance and swing-up) has one reward and
termination output per task (``model.tasks``; ``model.reward(z, u, task=...)``); a model with a
single set of heads (``model.tasks`` absent) serves every task of its system with them.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

from lagnet_envs import systems

__all__ = ["TaskHeads", "task_name", "task_heads"]


class TaskHeads(NamedTuple):
    """``reward(z (B, L), u (B, m)) -> (B,)`` and ``termination_logit(z (B, L)) -> (B,)`` of one task
    (None: the model has no termination head); numpy in, numpy out, as the model's."""

    reward: Callable
    termination_logit: Callable | None


def task_name(system: str, task: object = None) -> str:
    """``task`` checked to be a task of ``system``'s declaration (None: its first, the default).

    Raises:
        TypeError: ``task`` is not a string or None.
        ValueError: ``system`` has no such task (the message lists its tasks).
    """
    declaration = systems.get(system)
    if task is not None and not isinstance(task, str):
        raise TypeError(f"task must be a task name of the {system} (one of {sorted(declaration.task_names)}) "
                        f"or None, got {task!r}")
    return declaration.task(task).name


def task_heads(model, task: str | None = None) -> TaskHeads:
    """The heads of ``model`` for ``task`` (checked by :func:`task_name`; None: the default task).

    A task that never ends its episodes (its declaration's ``terminates`` is false: the pendulum's)
    has no termination, whatever heads the model has."""
    system = model.config.system
    name = task_name(system, task)
    per_task = getattr(model, "tasks", None) is not None
    reward = partial(model.reward, task=name) if per_task else model.reward
    if model.done_head is None or not systems.get(system).task(name).terminates:
        return TaskHeads(reward, None)
    return TaskHeads(reward, partial(model.termination_logit, task=name) if per_task else model.termination_logit)
