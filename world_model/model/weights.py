"""Copies derived from a model's weights for fast inference (numpy copies, pre-rendered images),
and the key that says when such a copy is stale.

A copy is rebuilt whenever a weight it was made from changes: in place (an optimizer step,
``load_state_dict``: torch's version counter) or by a new storage (``.to(dtype)``). Weights
created under ``torch.inference_mode`` have no version counter; for them only a new storage
is noticed (do not modify such weights in place and expect the copies to follow).
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn

__all__ = ["version_key", "derived"]

_VERSION = operator.attrgetter("_version")
_DATA_PTR = operator.methodcaller("data_ptr")


def version_key(tensors: Sequence[torch.Tensor]) -> tuple[int, int]:
    """Changes whenever one of ``tensors`` is modified in place or given a new storage.

    Version counters only grow, so their sum changes with any one of them; two ints (not a
    tuple per tensor) keep the check cheap and allocation-free.
    """
    if not tensors:
        return (0, 0)
    try:
        return tensors[0].data_ptr(), sum(map(_VERSION, tensors))
    except RuntimeError:  # inference tensors track no version
        return tensors[0].data_ptr(), sum(map(_DATA_PTR, tensors))


def _tensors(source: Any) -> tuple[torch.Tensor, ...]:
    if isinstance(source, nn.Module):
        return tuple(source.parameters()) + tuple(source.buffers())
    return tuple(source)


def _same(a: Any, b: Any) -> bool:
    if a is b:
        return True
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True))
    return a is b


def derived(owner: Any, name: str, source: Any, build: Callable[[], Any]) -> Any:
    """``build()``, remembered on ``owner`` under ``name`` until ``source`` is another object or one of
    its tensors changes (:func:`version_key`).

    Args:
        owner: where the copy is kept (in its ``__dict__``: no state_dict entry, no module hook).
        source: an ``nn.Module`` (its parameters and buffers) or a tuple of tensors.
        build: makes the copy (run without gradient, outside inference mode, so that a torch
            copy can be used in any mode).
    """
    cache = owner.__dict__.setdefault("_derived", {})
    entry = cache.get(name)
    if entry is None or not _same(entry[0], source):
        entry = cache[name] = [source, _tensors(source), None, None]
    key = version_key(entry[1])
    if entry[2] != key:
        with torch.inference_mode(False), torch.no_grad():
            entry[3] = build()
        entry[2] = key
    return entry[3]
