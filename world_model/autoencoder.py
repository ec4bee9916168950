"""The paper's convolutional auto-encoder between stacked frames and the latent ``z``."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["Encoder", "Decoder", "as_float_images"]


def as_float_images(obs: Tensor, *, frames: int = 3, size: int = 32) -> Tensor:
    """Validate a batch of observations and scale it to float32 in ``[0, 1]``.

    Args:
        obs: ``(B, frames, size, size)``, uint8 in ``[0, 255]`` or floating in ``[0, 1]``.

    Raises:
        ValueError: wrong shape or non-finite values.
    """
    if obs.ndim != 4 or tuple(obs.shape[1:]) != (frames, size, size):
        raise ValueError(f"observations must have shape (B, {frames}, {size}, {size}), got {tuple(obs.shape)}")
    if obs.dtype == torch.uint8:
        return obs.float().div_(255.0)
    if not obs.is_floating_point():
        raise ValueError(f"observations must be uint8 or floating point, got {obs.dtype}")
    if not torch.isfinite(obs).all():
        raise ValueError("observations contain NaN or inf")
    return obs.float()


class Encoder(nn.Module):
    """Conv 4x4 (3->12->24->12), stride 2, padding 1, ReLU; then Linear 192 -> latent."""

    def __init__(self, latent_dim: int, *, frames: int = 3, size: int = 32) -> None:
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(frames, 12, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(12, 24, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(24, 12, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():  # the flatten size, from one dummy pass (192 for 32x32)
            flat = self.convs(torch.zeros(1, frames, size, size)).shape[1]
        self.linear = nn.Linear(flat, latent_dim)

    def forward(self, x: Tensor) -> Tensor:
        """``(B, 3, 32, 32)`` float in ``[0, 1]`` -> ``(B, latent_dim)``."""
        return self.linear(self.convs(x))


class Decoder(nn.Module):
    """The encoder mirrored: Linear latent -> 192, then transposed convs 12->24->12->3.

    The output is linear, not the paper's sigmoid: on frames that are mostly black, a
    sigmoid trained with MSE saturates at 0 and its gradient vanishes (measured here: the
    auto-encoder stays at an all-black image, MSE 0.048, for 500 steps at batch 256, while the
    linear output reaches 0.014). Callers clamp to ``[0, 1]`` for images
    (:meth:`LagNetViP.decode`); the losses use the raw output.
    """

    def __init__(self, latent_dim: int, *, frames: int = 3, size: int = 32) -> None:
        super().__init__()
        self.side = size // 8
        self.linear = nn.Linear(latent_dim, 12 * self.side * self.side)
        self.deconvs = nn.Sequential(
            nn.ReLU(),
            nn.ConvTranspose2d(12, 24, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.ConvTranspose2d(24, 12, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.ConvTranspose2d(12, frames, 4, stride=2, padding=1),
        )

    def forward(self, z: Tensor) -> Tensor:
        """``(B, latent_dim)`` -> ``(B, 3, 32, 32)``, unclamped intensities (1 = white)."""
        h = self.linear(z).view(-1, 12, self.side, self.side)
        return self.deconvs(h)
