"""Threads for lagnet's torch work, set by one option: the environment variable ``LAGNET_THREADS``.

torch runs each operation on ``torch.get_num_threads()`` threads, one per core by default.
Small-batch work (one dream step, one encoded observation, a planner's step, the demo's
evaluation batches) gains little from more, and when another process keeps a core busy,
every parallel operation waits for the thread that lost its core: on the 2-core machine
``lagnet demo`` took 104 s beside one busy core with torch's 2 threads and 43 s with one.

- ``LAGNET_THREADS=N`` (an integer from 1 to the cores this process may use,
  :func:`available_cores`) is the number of intra-op threads for the ``lagnet`` command and
  for lagnet's small-batch paths; unset, 1. More threads than cores only wait for each other
  (a 5 s run took 69 s on 2000 threads), so a larger value is refused.
- The ``lagnet`` command sets torch's threads to it when it starts (:func:`apply`).
- As a library, lagnet never changes torch's setting at import. Its small-batch paths
  (:class:`~world_model.dream.env.LagDreamEnv`, :class:`~world_model.dream.wrappers.EncodeObservation`,
  the dream's resets) run inside :func:`limited`, which sets the count for the call and
  restores the caller's; everything else (training, big batches, your own code) uses
  whatever ``torch.set_num_threads`` says.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

import torch

__all__ = ["ENV_VAR", "available_cores", "count", "apply", "limited", "small_batch"]

#: The one option.
ENV_VAR = "LAGNET_THREADS"

F = TypeVar("F", bound=Callable)


def available_cores() -> int:
    """The cores this process may run on: its CPU affinity where the platform tells it, else ``os.cpu_count()``."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no sched_getaffinity on this platform
        return os.cpu_count() or 1


def count() -> int:
    """The intra-op thread count for lagnet's command and small-batch work: ``LAGNET_THREADS``, or 1.

    Raises:
        ValueError: ``LAGNET_THREADS`` is set to something other than an integer >= 1, or to more
            than :func:`available_cores`.
    """
    text = os.environ.get(ENV_VAR, "").strip()
    if not text:
        return 1
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{ENV_VAR} must be an integer >= 1 (torch intra-op threads), got {text!r}")
    if n > 1 and n > (cores := available_cores()):
        raise ValueError(f"{ENV_VAR}={n} is more threads than the {cores} cores this process may use "
                         f"(they would only wait for each other); set it to at most {cores}")
    return n


def apply() -> int:
    """Set torch's intra-op threads to :func:`count` (the ``lagnet`` command does, at start); the count."""
    n = count()
    torch.set_num_threads(n)
    return n


@contextmanager
def limited(n: int | None = None) -> Iterator[int]:
    """Run the body on ``n`` intra-op threads (default :func:`count`), then restore the caller's count.

    ``torch.set_num_threads`` is process-wide: torch work in other Python threads during the
    body runs on ``n`` too.
    """
    n = count() if n is None else int(n)
    if n < 1:
        raise ValueError(f"the thread count must be >= 1, got {n}")
    before = torch.get_num_threads()
    if n != before:
        torch.set_num_threads(n)
    try:
        yield n
    finally:
        if n != before:
            torch.set_num_threads(before)


def small_batch(fn: F) -> F:
    """Decorate a small-batch method or function: it runs as inside :func:`limited` (without the
    context manager's cost, which a single dream step would notice)."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        n, before = count(), torch.get_num_threads()
        if n == before:
            return fn(*args, **kwargs)
        torch.set_num_threads(n)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(before)

    return wrapped  # type: ignore[return-value]
