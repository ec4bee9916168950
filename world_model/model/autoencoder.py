"""The paper's convolutional auto-encoder between stacked frames and the latent ``z``."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from world_model.model.config import OVERLAPS
from world_model.model.weights import derived

__all__ = ["Encoder", "Decoder", "FrameEncoder", "CoordinateDecoder", "GenericFrameDecoder", "as_float_images"]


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
    sigmoid trained with MSE saturates at 0 and its gradient vanishes (the README's
    "Deviations" gives the measurement). Callers clamp to ``[0, 1]`` for images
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


# ---------------------------------------------------------------------------- angle coordinates
# An "angles" model encodes and decodes single frames: one configuration per frame, each joint
# an angle on the circle. An observation (3 stacked frames) is three configurations.


class FrameEncoder(nn.Module):
    """One frame ``(B, 1, 32, 32)`` -> one unit vector ``(cos q_i, sin q_i)`` per joint, and features.

    The normalisation puts the bottleneck on the circle, the configuration space of a
    revolute joint, so the encoder cannot spend latent capacity off the physical manifold.

    Args:
        joints: number of angles ``n``.
        extra: size of an additional unconstrained output (features for a direct velocity
            head; 0 for none).
    """

    def __init__(self, joints: int, *, size: int = 32, extra: int = 0) -> None:
        super().__init__()
        self.joints, self.extra = joints, extra
        self.convs = nn.Sequential(
            nn.Conv2d(1, 16, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(16, 32, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 32, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, 1, size, size)).shape[1]
        self.head = nn.Sequential(nn.Linear(flat, 128), nn.ReLU(), nn.Linear(128, 2 * joints + extra))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(B, 1, H, W)`` -> ``angle (B, n)`` in ``(-pi, pi]``, ``extra (B, extra)``."""
        out = self.head(self.convs(x))
        cs = out[:, : 2 * self.joints].view(-1, self.joints, 2)
        cs = cs / cs.norm(dim=-1, keepdim=True).clamp_min(1e-6)  # on the circle
        return torch.atan2(cs[..., 1], cs[..., 0]), out[:, 2 * self.joints :]


def _rotation_grid(angle: Tensor, centre: Tensor, size: int) -> Tensor:
    """Sampling grid that draws a template rotated by ``angle (B,)`` about ``centre (B, 2)``.

    Coordinates are ``affine_grid``'s normalised ones (x right, y down, in [-1, 1]); the
    template's own origin is the image centre. Output pixel ``p`` samples the template at
    ``R(-angle) (p - centre)``. Each coordinate is a sum of a function of the column and one
    of the row, so the grid is built by two broadcast sums (``affine_grid``'s batched
    product with a 3-wide inner dimension costs several times more; the two agree to 3e-7).
    """
    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]  # (B, 1)
    pixels = (torch.arange(size, dtype=angle.dtype, device=angle.device) * 2 + 1) / size - 1
    px, py = pixels - centre[:, :1], pixels - centre[:, 1:]  # (B, W) x - cx, (B, H) y - cy
    gx = (c * px)[:, None, :] + (s * py)[:, :, None]  # R(-angle) = [[c, s], [-s, c]]
    gy = (-s * px)[:, None, :] + (c * py)[:, :, None]
    return torch.stack([gx, gy], dim=-1)  # (B, H, W, 2)


class CoordinateDecoder(nn.Module):
    """A configuration ``q (B, n)`` -> one frame ``(B, 1, 32, 32)``: a learned image per link,
    placed by the joint angles.

    Link 1's image is rotated by ``q_1`` about the image centre (the pivot); link ``k``'s by
    ``q_1 + ... + q_k`` (relative joint angles, as the acrobot's state) about the end of
    link ``k - 1``, whose offset from the previous pivot is a learned vector rotated with
    that link. Drawing happens at ``supersample`` times the resolution and is box-filtered
    down (a rotated 32 x 32 image would blur by half a pixel). The chart is continuous by
    construction: a small change of ``q`` moves the drawn arms a little, so the angle the
    encoder learns is the joint angle up to an offset and a sign.

    ``fast=True`` (inference only; see :meth:`render_fast`) draws the first link from images
    pre-rendered at :attr:`TABLE_ANGLES` angles instead of resampling its template.
    """

    #: Angles per turn at which the fast path pre-renders the first link (0.125 degree apart).
    TABLE_ANGLES = 2880
    #: Frames drawn at a time without gradient (per-sample results do not depend on it).
    CHUNK = 128

    def __init__(self, joints: int, *, size: int = 32, supersample: int = 2, overlap: str = "sum") -> None:
        super().__init__()
        if overlap not in OVERLAPS:
            raise ValueError(f"unknown overlap {overlap!r}; expected one of {OVERLAPS}")
        self.joints, self.size, self.supersample, self.overlap = joints, size, supersample, overlap
        fine = size * supersample  # templates and drawing at this resolution, then box-filtered down
        # Initial templates: a soft bar from the centre upwards, so that the angle gets a
        # gradient from the first step (a blank template would give none).
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, fine), torch.linspace(-1, 1, fine), indexing="ij")
        reach = 0.9 / joints
        bar = torch.exp(-(xs / 0.12) ** 2) * torch.sigmoid((-ys) / 0.05) * torch.sigmoid((ys + reach) / 0.05)
        self.templates = nn.Parameter(bar.expand(joints, fine, fine).clone() * 0.5)
        self.bias = nn.Parameter(torch.zeros(1, 1, size, size))
        # Offset of each further pivot from the previous one, in the previous link's frame.
        self.links = nn.Parameter(torch.tensor([[0.0, -reach]] * max(joints - 1, 0)).view(-1, 2))

    def forward(self, q: Tensor, *, fast: bool = False) -> Tensor:
        """``q (B, n)`` (rad) -> ``(B, 1, H, W)`` unclamped intensities.

        ``fast=True`` uses :meth:`render_fast` when no gradient is being recorded for the
        templates (in training the exact path runs whatever ``fast`` says).
        """
        if fast and not (torch.is_grad_enabled() and self.templates.requires_grad):
            return self.render_fast(q)[:, None]
        if not torch.is_grad_enabled() and q.shape[0] > self.CHUNK:  # in cache: 2x faster on 8,192 frames
            return torch.cat([self._exact(part) for part in q.split(self.CHUNK)])
        return self._exact(q)

    def _exact(self, q: Tensor) -> Tensor:
        b = q.shape[0]
        centre = q.new_zeros(b, 2)
        absolute = torch.cumsum(q, dim=-1)
        out = None
        for k in range(self.joints):
            if k > 0:  # the pivot moves to the end of the previous link
                centre = centre + self._pivot_step(absolute[:, k - 1], k - 1)
            drawn = self._draw(self.templates[k], absolute[:, k], centre)
            out = drawn if out is None else self._combine(out, drawn)
        if self.supersample > 1:  # anti-aliasing, as the renderer's coverage-based edges
            out = F.avg_pool2d(out, self.supersample)
        return out + self.bias

    def _combine(self, a: Tensor, b: Tensor) -> Tensor:
        """Two links' images where they overlap: the renderer takes the brighter (``max``); a sum
        double-counts the elbow's disc and its anti-aliased rim, which templates cannot undo for
        every relative angle."""
        return torch.maximum(a, b) if self.overlap == "max" else a + b

    def _pivot_step(self, angle: Tensor, k: int) -> Tensor:
        """The offset ``(B, 2)`` of the next pivot: link ``k``'s learned vector rotated by ``angle (B,)``."""
        lx, ly = self.links[k]
        c, s = torch.cos(angle), torch.sin(angle)
        return torch.stack([c * lx - s * ly, s * lx + c * ly], dim=-1)

    def _draw(self, template: Tensor, angle: Tensor, centre: Tensor) -> Tensor:
        """One link's template rotated by ``angle (B,)`` about ``centre (B, 2)``, at the fine resolution."""
        grid = _rotation_grid(angle, centre, self.size * self.supersample)
        expanded = template.expand(angle.shape[0], 1, -1, -1)
        return F.grid_sample(expanded, grid, mode="bilinear", padding_mode="zeros", align_corners=False)

    # ------------------------------------------------------------------ fast path
    def render_fast(self, q):
        """``q (B, n)`` (rad; a tensor or a numpy array) -> frames ``(B, H, W)`` of the same kind,
        without gradient.

        Link 1, which turns about the fixed image centre, is drawn from images of it rendered
        by the exact path at :attr:`TABLE_ANGLES` angles (built lazily from the current
        templates and rebuilt whenever they change), box-filtered, and linearly interpolated
        between the two nearest angles. Further links, whose pivot moves, are drawn exactly.
        Against the exact path (``tests/world_model/test_wm_speed_decoder.py``): at most
        ``4e-3`` absolute per pixel (one uint8 level), ``1e-5`` on average.
        """
        if self.overlap == "max" and self.joints > 1:
            # the brighter of two links must be taken before the box filter (after it, the elbow's
            # rim is off by up to 0.36): a pre-filtered first link cannot serve, so draw exactly
            if isinstance(q, np.ndarray):
                return self.render_fast(torch.from_numpy(q)).numpy()
            with torch.no_grad():
                return self(q.float())[:, 0]  # the exact path, in chunks without gradient
        link, bias = self._link_table()
        if isinstance(q, np.ndarray):
            if self.joints > 1:  # the further links are drawn by torch's grid_sample
                return self.render_fast(torch.from_numpy(q)).numpy()
            return _lerp_table(np, link.numpy(), q[:, 0].astype(np.float32), self.TABLE_ANGLES) + bias.numpy()
        with torch.no_grad():
            return self._render_fast(q.float(), link, bias)

    def _render_fast(self, q: Tensor, link: Tensor, bias: Tensor) -> Tensor:
        absolute = torch.cumsum(q, dim=-1)
        out = _lerp_table(torch, link, absolute[:, 0], self.TABLE_ANGLES) + bias
        if self.joints > 1:
            centre = q.new_zeros(q.shape[0], 2)
            fine = None
            for k in range(1, self.joints):
                centre = centre + self._pivot_step(absolute[:, k - 1], k - 1)
                drawn = self._draw(self.templates[k], absolute[:, k], centre)
                fine = drawn if fine is None else fine + drawn
            out = out + (F.avg_pool2d(fine, self.supersample) if self.supersample > 1 else fine)[:, 0]
        return out

    def _link_table(self) -> tuple[Tensor, Tensor]:
        """Link 1 drawn by the exact path at ``TABLE_ANGLES`` angles ``-pi + 2 pi i / TABLE_ANGLES``,
        box-filtered, ``(TABLE_ANGLES, H, W)``, and the bias ``(1, H, W)`` (remembered until either
        changes, :func:`world_model.model.weights.derived`)."""
        return derived(self, "link_table", (self.templates, self.bias), self._build_table)

    def _build_table(self) -> tuple[Tensor, Tensor]:
        n = self.TABLE_ANGLES
        angles = (-math.pi + 2 * math.pi * torch.arange(n, dtype=torch.float64) / n).to(self.templates.dtype)
        template = self.templates[0].detach()
        drawn = torch.cat([self._draw(template, a, a.new_zeros(len(a), 2)) for a in angles.split(256)])
        if self.supersample > 1:
            drawn = F.avg_pool2d(drawn, self.supersample)
        return drawn[:, 0].contiguous(), self.bias.detach()[0].clone()


def _lerp_table(xp, table, angle, count: int):
    """Images at ``angle (B,)`` (rad), linearly interpolated in ``table (count, H, W)`` drawn at
    ``-pi + 2 pi i / count`` (``xp``: numpy or torch, as the arguments)."""
    pos = ((angle + math.pi) % (2 * math.pi)) * (count / (2 * math.pi))  # in [0, count]
    low = xp.floor(pos)
    w = (pos - low)[:, None, None]
    i0 = low.astype(np.int64) % count if xp is np else low.long() % count
    a, b = table[i0], table[(i0 + 1) % count]
    return a + (b - a) * w


class GenericFrameDecoder(nn.Module):
    """A configuration ``q (B, n)`` -> one frame ``(B, 1, 32, 32)`` through a generic network of
    ``(cos q, sin q)``: linear layers to ``4 x 4 x 32``, then transposed convolutions.

    Nothing makes its chart continuous; the comparison with :class:`CoordinateDecoder` is
    what the prior buys.
    """

    def __init__(self, joints: int, *, size: int = 32) -> None:
        super().__init__()
        self.side = size // 8
        self.linear = nn.Sequential(nn.Linear(2 * joints, 256), nn.ReLU(), nn.Linear(256, 32 * self.side**2))
        self.deconvs = nn.Sequential(
            nn.ReLU(),
            nn.ConvTranspose2d(32, 32, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.ConvTranspose2d(32, 16, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.ConvTranspose2d(16, 1, 4, stride=2, padding=1),
        )

    def forward(self, q: Tensor) -> Tensor:
        h = self.linear(torch.cat([torch.cos(q), torch.sin(q)], dim=-1)).view(-1, 32, self.side, self.side)
        return self.deconvs(h)
