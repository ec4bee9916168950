"""Tanh MLPs that carry their input Jacobian forward alongside their value.

The Lagrangian dynamics need ``dD/dq`` and ``dV/dq`` inside the training graph. Instead of nested
autograd (a double backward per step), the networks here carry their derivatives forward
(:func:`forward_mode`): for a tanh network that is a few extra matmuls, and the training
backward pass is a single ordinary one. The same functions run on torch tensors and on numpy
copies of the weights, where several networks that read one input may run as one stack
(:func:`numpy_stack`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from world_model.model.arrays import Array

__all__ = ["JacobianMLP", "forward_mode", "forward_values", "numpy_stack"]

Layers = Sequence[tuple[Array, Array]]  # (weight, bias) per linear layer, in _affine's layout


def _affine(xp, x: Array, w: Array, b: Array | None = None) -> Array:
    """``x W^T + b`` with ``w`` in the namespace's layout: torch ``(out, in)`` (``F.linear``), numpy
    ``(in, out)`` (``x @ w``, pre-transposed)."""
    if xp is torch:
        return F.linear(x, w, b)
    return x @ w if b is None else x @ w + b


def _times_sech2(xp, d: Array, t: Array) -> Array:
    """``d (1 - t^2)``: a derivative carried through tanh, at ``t = tanh(a)`` (torch: its one fused,
    differentiable kernel for this, tanh's backward)."""
    return torch.ops.aten.tanh_backward(d, t) if xp is torch else d * (1 - t * t)


def forward_mode(xp, layers: Layers, x: Array, dx: Array) -> tuple[Array, Array]:
    """A tanh MLP and its derivatives along ``n`` input directions, carried forward together.

    Args:
        xp: ``numpy`` or ``torch``.
        layers: ``(weight, bias)`` per linear layer: torch ``(out, in)`` weights
            (:meth:`JacobianMLP.layer_weights`), numpy ``(in, out)`` ones, which may be a stack
            ``(K, in, out)`` of ``K`` networks reading the same input (:func:`numpy_stack`).
        x: the input ``(B, in)``.
        dx: its derivatives ``(n B, in)``: row ``k B + i`` is ``dx_i / ds_k`` for parameters ``s``.

    Returns:
        ``y ([K,] B, out)`` and ``dy ([K,] n B, out)``, laid out as ``dx``.
    """
    b = x.shape[0]
    n = dx.shape[0] // max(b, 1)
    w, bias = layers[0]
    v, d = _affine(xp, x, w, bias), _affine(xp, dx, w)
    for w, bias in layers[1:]:
        t = xp.tanh(v)
        if n == 1:  # one direction: the rows line up already
            d = _times_sech2(xp, d, t)
        else:
            rows = d.shape
            d = _times_sech2(xp, d.reshape(*rows[:-2], n, b, rows[-1]), t[..., None, :, :]).reshape(rows)
        v, d = _affine(xp, t, w, bias), _affine(xp, d, w)
    return v, d


def forward_values(xp, layers: Layers, x: Array) -> Array:
    """The value of :func:`forward_mode` alone: ``x (B, in)`` -> ``(B, out)``."""
    v = _affine(xp, x, *layers[0])
    for w, bias in layers[1:]:
        v = _affine(xp, xp.tanh(v), w, bias)
    return v


class JacobianMLP(nn.Module):
    """A tanh MLP that returns its output and the output's Jacobian w.r.t. the input.

    Args:
        in_dim, out_dim: input and output sizes.
        hidden: width of the hidden layers.
        layers: number of linear layers (the paper's "3 layers": 2 hidden + output).
    """

    def __init__(self, in_dim: int, out_dim: int, *, hidden: int = 200, layers: int = 3) -> None:
        super().__init__()
        dims = [in_dim] + [hidden] * (layers - 1) + [out_dim]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))
        # The same modules as a plain tuple: slicing a ModuleList builds a new one per call, which
        # costs more than the arithmetic for the batch of one a single dream steps.
        self._layers = tuple(self.linears)  # a tuple is not registered: no new state_dict keys

    def forward(self, x: Tensor) -> Tensor:
        for lin in self._layers[:-1]:
            x = torch.tanh(lin(x))
        return self._layers[-1](x)

    def layer_weights(self) -> tuple[tuple[Tensor, Tensor], ...]:
        """``(weight, bias)`` per linear layer, the live parameters, as :func:`forward_mode` reads them."""
        return tuple((lin.weight, lin.bias) for lin in self._layers)

    def with_jacobian(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``x (B, in)`` -> ``y (B, out)``, ``dy/dx (B, out, in)`` (forward mode, :func:`forward_mode`)."""
        b, n = x.shape
        dx = torch.eye(n, dtype=x.dtype, device=x.device)[:, None, :].expand(n, b, n).reshape(n * b, n)
        y, dy = forward_mode(torch, self.layer_weights(), x, dx)
        return y, dy.view(n, b, -1).permute(1, 2, 0)


def numpy_stack(nets: Sequence[JacobianMLP]) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Networks of one shape as one numpy stack: per layer ``(K, in, out)`` weights and ``(K, 1, out)``
    biases, the last layers' outputs zero-padded to the widest (copies: rebuild when the weights change)."""
    last = len(nets[0]._layers) - 1
    width = max(net._layers[-1].out_features for net in nets)
    layers = []
    for i in range(last + 1):
        ws = [net._layers[i].weight.detach().numpy().T for net in nets]
        bs = [net._layers[i].bias.detach().numpy() for net in nets]
        if i == last:
            ws = [np.pad(w, ((0, 0), (0, width - w.shape[1]))) for w in ws]
            bs = [np.pad(b, (0, width - b.shape[0])) for b in bs]
        layers.append((np.stack(ws), np.stack(bs)[:, None, :]))
    return tuple(layers)
