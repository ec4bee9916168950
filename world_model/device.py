"""Where a model's tensors live: the one reader of a device name, for ``--device`` of every
command and the ``device=`` keyword of the Python API (``LagDream-v0``, :class:`PlanOptions`).

A name is ``"cpu"``, ``"cuda"``, ``"cuda:N"`` (the N-th CUDA device) or ``"auto"`` (CUDA when
present, else the CPU); a :class:`torch.device` of those types is taken as it is.
"""

from __future__ import annotations

import re

import torch

__all__ = ["DEVICES", "resolve_device"]

#: The device names without an index.
DEVICES = ("cpu", "cuda", "auto")
_NAME = re.compile(r"(cpu|cuda|auto)(?::(\d+))?")


def resolve_device(name: str | torch.device) -> torch.device:
    """The torch device of ``name`` (see the module docstring), checked to exist on this machine.

    Raises:
        TypeError: ``name`` is neither a string nor a :class:`torch.device`.
        ValueError: a malformed or unknown name (``"tpu"``, ``"cuda:x"``, ``"cpu:1"``), ``cuda`` on a
            machine where torch sees no CUDA device, or a CUDA index beyond the devices present.
    """
    if isinstance(name, torch.device):
        name = str(name)
    if not isinstance(name, str):
        raise TypeError(f"device must be a string such as 'cpu', 'cuda', 'cuda:0' or 'auto', got {name!r}")
    match = _NAME.fullmatch(name.strip().lower())
    if match is None:
        raise ValueError(f"unknown device {name!r}; expected one of {DEVICES} or 'cuda:N' (N a CUDA device index)")
    kind, index = match.group(1), match.group(2)
    if kind != "cuda" and index is not None:
        raise ValueError(f"unknown device {name!r}: only cuda takes an index ('cuda:0'); give {kind!r}")
    if kind == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if kind == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for, but torch sees no CUDA device here; use 'cpu' or 'auto'")
    count = torch.cuda.device_count()
    if index is not None and int(index) >= count:
        raise ValueError(f"device {name!r}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    return torch.device("cuda" if index is None else f"cuda:{int(index)}")
