"""The paper's convolutional auto-encoder between stacked frames and the latent ``z``."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from world_model.model.config import OVERLAPS
from world_model.model.coordinates import configuration_features, feature_dim
from world_model.model.weights import derived

__all__ = [
    "flat_size", "Encoder", "Decoder", "FrameEncoder", "CoordinateDecoder", "GenericFrameDecoder", "as_float_images",
]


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


def flat_size(convs: nn.Sequential, size: int) -> int:
    """Features out of ``convs`` (2-D convolutions, pointwise activations, a final flatten) for a
    ``size x size`` input, by the convolution arithmetic.

    Not by a dummy forward pass: on the meta device (where checkpoint loading builds a model to
    check its layout) that pass imports torch's compiler stack, seconds per process.
    """
    channels = None
    for layer in convs:
        if isinstance(layer, nn.Conv2d):
            (k, _), (st, _), (p, _), (d, _) = layer.kernel_size, layer.stride, layer.padding, layer.dilation
            size = (size + 2 * p - d * (k - 1) - 1) // st + 1
            channels = layer.out_channels
    if channels is None or size < 1:
        raise ValueError(f"images of {size} px are too small for these convolutions")
    return channels * size * size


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
        flat = flat_size(self.convs, size)  # 192 for 32x32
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


def _joint_kinds(joints: int | tuple[bool, ...]) -> tuple[bool, ...]:
    """``joints``: a number of revolute joints, or per joint whether it is revolute (True) or prismatic."""
    return (True,) * joints if isinstance(joints, int) else tuple(bool(r) for r in joints)


class FrameEncoder(nn.Module):
    """One frame ``(B, 1, 32, 32)`` -> one coordinate per joint, and features.

    A revolute joint's coordinate comes out as a unit vector ``(cos q, sin q)``, its angle: the
    normalisation puts the bottleneck on the circle, the configuration space of a revolute joint,
    so the encoder cannot spend latent capacity off the physical manifold. A prismatic joint's
    is one unconstrained number, its position.

    Args:
        joints: the number of (revolute) joints, or per joint whether it is revolute (True) or
            prismatic (False).
        extra: size of an additional unconstrained output (features for a direct velocity
            head; 0 for none).
    """

    def __init__(self, joints: int | tuple[bool, ...], *, size: int = 32, extra: int = 0) -> None:
        super().__init__()
        self.revolute = _joint_kinds(joints)
        self.joints, self.extra = len(self.revolute), extra
        self.convs = nn.Sequential(
            nn.Conv2d(1, 16, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(16, 32, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 32, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        flat = flat_size(self.convs, size)
        self.width = sum(2 if r else 1 for r in self.revolute)  # outputs of the coordinates
        self.head = nn.Sequential(nn.Linear(flat, 128), nn.ReLU(), nn.Linear(128, self.width + extra))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(B, 1, H, W)`` -> ``q (B, n)`` (angles in ``(-pi, pi]``, positions), ``extra (B, extra)``."""
        out = self.head(self.convs(x))
        if all(self.revolute):
            cs = out[:, : 2 * self.joints].view(-1, self.joints, 2)
            cs = cs / cs.norm(dim=-1, keepdim=True).clamp_min(1e-6)  # on the circle
            return torch.atan2(cs[..., 1], cs[..., 0]), out[:, 2 * self.joints :]
        q, i = [], 0
        for revolute in self.revolute:
            if revolute:
                cs = out[:, i : i + 2]
                cs = cs / cs.norm(dim=-1, keepdim=True).clamp_min(1e-6)
                q.append(torch.atan2(cs[:, 1], cs[:, 0]))
            else:
                q.append(out[:, i])
            i += 2 if revolute else 1
        return torch.stack(q, dim=-1), out[:, self.width :]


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
    # Stacked as two planes and viewed as (B, H, W, 2): grid_sample reads the strided view as fast
    # as a contiguous grid, and interleaving the planes would cost 10x the two sums.
    return torch.stack([gx, gy]).permute(1, 2, 3, 0)  # (B, H, W, 2)


def _box_filter(x: Tensor, k: int) -> Tensor:
    """``F.avg_pool2d(x, k)`` of ``x (B, C, k h, k w)``: the ``k x k`` blocks' means, summed in
    the pooling kernel's order (row by row) and divided by ``k^2`` as it does, so the bits agree;
    strided slices added whole run several times faster than the pooling kernel on one thread."""
    b, c, h, w = x.shape
    blocks = x.reshape(b, c, h // k, k, w // k, k)
    total = None
    for i in range(k):
        for j in range(k):
            part = blocks[:, :, :, i, :, j]
            total = part if total is None else total + part
    return total / (k * k)


class CoordinateDecoder(nn.Module):
    """A configuration ``q (B, n)`` -> one frame ``(B, 1, 32, 32)``: a learned image per body,
    placed by the joint coordinates along the chain, over a learned static background.

    Joint ``k`` carries body ``k``. A revolute joint turns its body by ``q_k`` about its pivot,
    the angles adding up along the chain (relative joint angles, as the acrobot's state); a
    prismatic joint translates its body along its axis (the image's x axis turned by the
    angles before it) by ``q_k`` times its ``scale`` (normalised image units per unit of ``q``:
    the camera's, so that ``q`` is metric). The first pivot is the image centre; each further
    one is offset from the previous by a learned vector turned with the chain. Bodies are
    combined by ``overlap`` (:data:`world_model.model.config.OVERLAPS`): ``sum`` adds them up,
    ``max`` takes the brighter at the drawing's resolution, and both add the background
    (:attr:`bias`); ``max-coverage`` box-filters each body first and takes the brightest of
    them and the background (the renderer's rule: a static body under a moving one, the
    cartpole's rail under its cart, is not added to it). Drawing happens at ``supersample`` times the
    resolution and is box-filtered down (a rotated 32 x 32 image would blur by half a pixel).
    The chart is continuous by construction: a small change of ``q`` moves the drawn bodies a
    little, so the coordinate the encoder learns is the joint's up to an offset (and, for an
    angle, a sign).

    ``fast=True`` (inference only; see :meth:`render_fast`) draws the first link of a chain of
    revolute joints from images pre-rendered at :attr:`TABLE_ANGLES` angles instead of
    resampling its template.

    Args:
        joints: the number of (revolute) joints, or per joint whether it is revolute (True) or
            prismatic (False).
        scales: per joint, a prismatic joint's normalised image units per unit of ``q``.
        span: the half-side of every body's template in normalised image units (default 1, the
            whole frame); its pixels are the drawing's (``size * supersample`` per frame side),
            so a smaller span is a smaller template, not a finer one.
        overlap: ``"sum"``, ``"max"`` or ``"max-coverage"``.
        sizes: per body, ``(length, half-width)`` in normalised image units of the shape its
            template starts from: a bar from the pivot up (a revolute joint's link), a box about
            the pivot (a prismatic joint's body, ``length`` its half-length). None: bars of
            ``0.9 / joints`` by 0.12 of the frame's half-side, boxes of 0.6 by 0.25 (a chart
            starts learning faster from shapes of the bodies' size).
    """

    #: Angles per turn at which the fast path pre-renders the first link (0.125 degree apart).
    TABLE_ANGLES = 2880
    #: Frames drawn at a time without gradient (per-sample results do not depend on it).
    CHUNK = 128

    def __init__(self, joints: int | tuple[bool, ...], *, size: int = 32, supersample: int = 2,
                 scales: tuple[float, ...] | None = None, span: float = 1.0, overlap: str = "sum",
                 sizes: tuple[tuple[float, float], ...] | None = None) -> None:
        super().__init__()
        self.revolute = _joint_kinds(joints)
        joints = len(self.revolute)
        self.joints, self.size, self.supersample = joints, size, supersample
        self.scales = tuple(float(x) for x in scales) if scales is not None else (0.0,) * joints
        if overlap not in OVERLAPS:
            raise ValueError(f"unknown overlap {overlap!r}; expected one of {OVERLAPS}")
        if len(self.scales) != joints or not 0 < span <= 1:
            raise ValueError(f"need one scale per joint ({joints}) and a span in (0, 1]; "
                             f"got scales {self.scales}, span {span}")
        self.overlap = overlap
        fine = size * supersample  # drawing at this resolution, then box-filtered down
        if span < 1:  # the template's pixels are the drawing's: an even number of them, centred
            fine = max(4, 2 * round(fine * span / 2))
            span = fine / (size * supersample)
        self.span = float(span)
        # Initial templates: a soft bar from the pivot upwards (a link), a soft box about it (a
        # sliding body), so that the coordinate gets a gradient from the first step (a blank
        # template would give none).
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, fine), torch.linspace(-1, 1, fine), indexing="ij")
        reach = 0.9 / joints
        if sizes is None and all(self.revolute):
            bar = torch.exp(-(xs / 0.12) ** 2) * torch.sigmoid((-ys) / 0.05) * torch.sigmoid((ys + reach) / 0.05)
            templates = bar.expand(joints, fine, fine).clone()
        else:
            shapes = [(reach, 0.12) if r else (0.6, 0.25) for r in self.revolute] if sizes is None else \
                [(length / self.span, width / self.span) for length, width in sizes]
            templates = torch.stack([
                torch.exp(-(xs / w) ** 2) * torch.sigmoid(-ys / 0.05) * torch.sigmoid((ys + length) / 0.05) if r
                else torch.sigmoid((length - xs.abs()) / 0.05) * torch.sigmoid((w - ys.abs()) / 0.05)
                for r, (length, w) in zip(self.revolute, shapes, strict=True)])
        self.templates = nn.Parameter(templates * 0.5)
        self.bias = nn.Parameter(torch.zeros(1, 1, size, size))
        # Offset of each further pivot from the previous one, in the previous link's frame (a
        # sliding body's pivot starts at its centre).
        self.links = nn.Parameter(torch.tensor(
            [[0.0, -reach] if r else [0.0, 0.0] for r in self.revolute[:-1]]).view(-1, 2))

    @property
    def tabled(self) -> bool:
        """Whether :meth:`render_fast` draws the first body from a table (a chain of revolute joints
        over full-frame templates, summed or alone, the first turning about the fixed centre)."""
        return all(self.revolute) and self.span == 1.0 and (self.overlap == "sum" or
                                                            (self.overlap == "max" and self.joints == 1))

    def forward(self, q: Tensor, *, fast: bool = False) -> Tensor:
        """``q (B, n)`` (rad, or units of ``q``) -> ``(B, 1, H, W)`` unclamped intensities.

        ``fast=True`` uses :meth:`render_fast` when no gradient is being recorded for the
        templates (in training the exact path runs whatever ``fast`` says).
        """
        if fast and not (torch.is_grad_enabled() and self.templates.requires_grad):
            return self.render_fast(q)[:, None]
        if not torch.is_grad_enabled() and q.shape[0] > self.CHUNK:  # in cache: 2x faster on 8,192 frames
            return torch.cat([self._exact(part) for part in q.split(self.CHUNK)])
        return self._exact(q)

    def _exact(self, q: Tensor) -> Tensor:
        bodies = self._bodies(q, range(self.joints))
        if self.overlap == "max-coverage":  # each body filtered on its own, as the renderer's coverage per arm
            out = self.bias.expand(q.shape[0], -1, -1, -1)
            for drawn in bodies:
                out = torch.maximum(out, _box_filter(drawn, self.supersample) if self.supersample > 1 else drawn)
            return out
        out = bodies[0]
        for drawn in bodies[1:]:
            out = self._combine(out, drawn)
        if self.supersample > 1:  # anti-aliasing, as the renderer's coverage-based edges
            out = _box_filter(out, self.supersample)
        return out + self.bias

    def _bodies(self, q: Tensor, which) -> list[Tensor]:
        """The bodies ``which`` (joint indices, increasing) drawn at the fine resolution, ``(B, 1, h, w)`` each."""
        b = q.shape[0]
        centre = q.new_zeros(b, 2)
        angle = None  # the chain's absolute angle; None: not turned yet
        out = []
        for k in range(self.joints):
            if k > 0:  # the pivot moves to the end of the previous link
                centre = centre + self._pivot_step(angle if angle is not None else q.new_zeros(b), k - 1)
            if self.revolute[k]:
                angle = q[:, k] if angle is None else angle + q[:, k]
            else:  # a slide along the joint's axis, the image's x axis turned with the chain
                step = q[:, k] * self.scales[k]
                slide = (torch.stack([step, torch.zeros_like(step)], dim=-1) if angle is None else
                         torch.stack([torch.cos(angle) * step, torch.sin(angle) * step], dim=-1))
                centre = centre + slide
            if k in which:
                turned = angle if angle is not None else q.new_zeros(b)
                out.append(self._draw(self.templates[k], turned, centre, self.span))
        return out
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

    def _draw(self, template: Tensor, angle: Tensor, centre: Tensor, span: float = 1.0) -> Tensor:
        """One body's template (of half-side ``span``) rotated by ``angle (B,)`` about ``centre (B, 2)``,
        at the fine resolution."""
        grid = _rotation_grid(angle, centre, self.size * self.supersample)
        if span != 1.0:
            grid = grid / span
        expanded = template.expand(angle.shape[0], 1, -1, -1)
        return F.grid_sample(expanded, grid, mode="bilinear", padding_mode="zeros", align_corners=False)

    # ------------------------------------------------------------------ fast path
    def render_fast(self, q):
        """``q (B, n)`` (rad; a tensor or a numpy array) -> frames ``(B, H, W)`` of the same kind,
        without gradient.

        For a chain of revolute joints (:attr:`tabled`), link 1, which turns about the fixed image
        centre, is drawn from images of it rendered
        by the exact path at :attr:`TABLE_ANGLES` angles (built lazily from the current
        templates and rebuilt whenever they change), box-filtered, and linearly interpolated
        between the two nearest angles. Further links, whose pivot moves, are drawn exactly.
        Against the exact path (``tests/world_model/test_wm_speed_decoder.py``): at most
        ``4e-3`` absolute per pixel (one uint8 level), ``1e-5`` on average. Other chains are
        drawn by the exact path.
        """
        if not self.tabled:
            # a sliding or small first body, or the brighter of two links taken before the box
            # filter (after it, the elbow's rim is off by up to 0.36: a pre-filtered first link
            # cannot serve): the exact path, in chunks without gradient
            if isinstance(q, np.ndarray):
                return self.render_fast(torch.from_numpy(q)).numpy()
            with torch.no_grad():
                return self(q.float())[:, 0]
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
            out = out + (_box_filter(fine, self.supersample) if self.supersample > 1 else fine)[:, 0]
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
            drawn = _box_filter(drawn, self.supersample)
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
    its features (:func:`world_model.model.coordinates.configuration_features`: ``(cos q, sin q)`` of the
    angles, the positions as they are): linear layers to ``4 x 4 x 32``, then transposed convolutions.

    Nothing makes its chart continuous; the comparison with :class:`CoordinateDecoder` is
    what the prior buys.
    """

    def __init__(self, joints: int | tuple[bool, ...], *, size: int = 32) -> None:
        super().__init__()
        self.revolute = _joint_kinds(joints)
        self.side = size // 8
        width = feature_dim(len(self.revolute), self.revolute)
        self.linear = nn.Sequential(nn.Linear(width, 256), nn.ReLU(), nn.Linear(256, 32 * self.side**2))
        self.deconvs = nn.Sequential(
            nn.ReLU(),
            nn.ConvTranspose2d(32, 32, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.ConvTranspose2d(32, 16, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.ConvTranspose2d(16, 1, 4, stride=2, padding=1),
        )

    def forward(self, q: Tensor) -> Tensor:
        x = torch.cat([torch.cos(q), torch.sin(q)], dim=-1) if all(self.revolute) else \
            configuration_features(q, self.revolute)
        h = self.linear(x).view(-1, 32, self.side, self.side)
        return self.deconvs(h)
