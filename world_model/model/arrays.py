"""One expression on torch tensors and numpy arrays alike: the namespace of an array, and the few
operations whose fast form differs between the two.

The Lagrangian dynamics run the same expressions on torch tensors (any batch, differentiable)
and on numpy arrays (inference on small batches, where numpy's per-call cost is a fraction of
torch's and per-call cost, not arithmetic, is what a step pays for).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch

__all__ = ["Array", "array_module", "eye", "matmul"]

Array = Any  # a torch Tensor or a numpy ndarray: the functions here run the same expressions on both


def array_module(x: Array):
    """``numpy`` for a numpy array, else ``torch``: the namespace whose functions apply to ``x``."""
    return np if isinstance(x, np.ndarray) else torch


@functools.lru_cache(maxsize=16)
def _numpy_eye(n: int, dtype: np.dtype) -> np.ndarray:
    eye = np.eye(n, dtype=dtype)
    eye.flags.writeable = False
    return eye


def eye(xp, n: int, like: Array) -> Array:
    """The ``n x n`` identity in ``like``'s namespace, dtype and device (numpy's read-only and shared)."""
    return _numpy_eye(n, like.dtype) if xp is np else torch.eye(n, dtype=like.dtype, device=like.device)


def matmul(a: Array, b: Array) -> Array:
    """``a @ b`` (batched); over a contracted dimension of 1 (one joint, one action) the broadcast
    product, the same value, costs a fraction of a batched matrix product of 1 x 1 matrices."""
    return a * b if a.shape[-1] == 1 else a @ b
