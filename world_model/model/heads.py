"""A model's reward and termination heads for one task of its system.

A model of a system with several tasks (the cartpole's balance and swing-up) has one reward and
termination output per task (``model.tasks``; ``model.reward(z, u, task=...)``); a model with a
single set of heads (``model.tasks`` absent) serves every task of its system with them.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

from lagnet_envs.tasks import TASKS

__all__ = ["TaskHeads", "task_name", "task_heads"]


class TaskHeads(NamedTuple):
    """``reward(z (B, L), u (B, m)) -> (B,)`` and ``termination_logit(z (B, L)) -> (B,)`` of one task
    (None: the model has no termination head); numpy in, numpy out, as the model's."""

    reward: Callable
    termination_logit: Callable | None


def task_name(system: str, task: object = None) -> str:
    """``task`` checked to be a task of ``system`` (None: its first, the default).

    Raises:
        TypeError: ``task`` is not a string or None.
        ValueError: ``system`` has no such task (the message lists its tasks).
    """
    tasks = list(TASKS[system])
    if task is None:
        return tasks[0]
    if not isinstance(task, str):
        raise TypeError(f"task must be a task name of the {system} (one of {tasks}) or None, got {task!r}")
    if task not in tasks:
        raise ValueError(f"unknown {system} task {task!r}; expected one of {tasks}")
    return task


def task_heads(model, task: str | None = None) -> TaskHeads:
    """The heads of ``model`` for ``task`` (checked by :func:`task_name`; None: the default task)."""
    name = task_name(model.config.system, task)
    per_task = getattr(model, "tasks", None) is not None
    reward = partial(model.reward, task=name) if per_task else model.reward
    if model.done_head is None:
        return TaskHeads(reward, None)
    return TaskHeads(reward, partial(model.termination_logit, task=name) if per_task else model.termination_logit)
