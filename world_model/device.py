"""``--device``: where a model's tensors live (``cpu``, ``cuda``, or ``auto``: CUDA when present)."""

from __future__ import annotations

import torch

__all__ = ["DEVICES", "resolve_device"]

DEVICES = ("cpu", "cuda", "auto")


def resolve_device(name: str) -> torch.device:
    """The torch device of ``name`` (one of :data:`DEVICES`).

    Raises:
        ValueError: an unknown name, or ``cuda`` on a machine without a CUDA device.
    """
    if name not in DEVICES:
        raise ValueError(f"unknown device {name!r}; expected one of {DEVICES}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' asked for, but torch sees no CUDA device here; use --device cpu or auto")
    return torch.device(name)
