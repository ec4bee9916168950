"""A vectorized, anti-aliased numpy rasterizer of wide arms (capsules).

One pure function, :func:`rasterize`, draws a batch of jointed arms at any image size; the
environments use it for their 32x32 observations and for larger ``rgb_array`` frames, so
what an agent sees and what a user watches are the same picture.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["rasterize", "to_rgb"]


@lru_cache(maxsize=16)
def _pixel_grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates in units of pixels, x right and y up, origin at the centre."""
    c = np.arange(size, dtype=np.float32) - (size - 1) / 2.0
    gx = np.broadcast_to(c[None, :], (size, size)).reshape(-1)
    gy = np.broadcast_to(-c[:, None], (size, size)).reshape(-1)
    gx.setflags(write=False)
    gy.setflags(write=False)
    return gx, gy


def rasterize(points: np.ndarray, *, size: int, width: float, extent: float) -> np.ndarray:
    """Draw chains of capsules, white on black.

    Args:
        points: joint positions, ``(..., P, 2)`` in world units, x right and y up, the
            image centre at the origin; consecutive points are joined by an arm.
        size: the image is ``size x size`` pixels.
        width: arm width in world units (the capsule's diameter).
        extent: half the side of the viewed square in world units.

    Returns:
        ``(..., size, size)`` uint8 images. Coverage is anti-aliased with a one-pixel
        linear ramp at the edge of each capsule; overlapping arms take the maximum.
    """
    points = np.asarray(points)
    if points.ndim < 2 or points.shape[-1] != 2 or points.shape[-2] < 2:
        raise ValueError(f"points must have shape (..., P >= 2, 2), got {points.shape}")
    if size < 1 or not np.isfinite(width) or width <= 0 or not np.isfinite(extent) or extent <= 0:
        raise ValueError(f"need size >= 1 and finite width, extent > 0; got {size}, {width}, {extent}")
    batch = points.shape[:-2]
    scale = size / (2.0 * extent)  # pixels per world unit
    pts = (points.reshape(-1, points.shape[-2], 2) * scale).astype(np.float32)  # (B, P, 2)
    gx, gy = _pixel_grid(size)
    radius = np.float32(0.5 * width * scale + 0.5)  # half the width plus the half-pixel ramp
    out = np.zeros((pts.shape[0], size * size), dtype=np.float32)
    for s in range(pts.shape[1] - 1):
        a = pts[:, s, :]
        v = pts[:, s + 1, :] - a
        inv = 1.0 / np.maximum((v * v).sum(-1), np.float32(1e-12))
        dx = gx - a[:, 0:1]  # (B, HW)
        dy = gy - a[:, 1:2]
        t = dx * v[:, 0:1]
        t += dy * v[:, 1:2]
        t *= inv[:, None]
        np.clip(t, 0.0, 1.0, out=t)
        dx -= t * v[:, 0:1]
        dy -= t * v[:, 1:2]
        dx *= dx
        dy *= dy
        dx += dy
        np.sqrt(dx, out=dx)
        np.subtract(radius, dx, out=dx)  # coverage before clipping
        np.maximum(out, dx, out=out)
    np.clip(out, 0.0, 1.0, out=out)
    out *= 255.0
    out += 0.5
    return out.astype(np.uint8).reshape(batch + (size, size))


def to_rgb(gray: np.ndarray) -> np.ndarray:
    """``(..., H, W)`` grayscale -> ``(..., H, W, 3)`` RGB, as ``render()`` returns it."""
    return np.repeat(gray[..., None], 3, axis=-1)


def draw(states: np.ndarray, params, *, size: int, arm_width: float) -> np.ndarray:
    """Draw states of a system from :mod:`lagnet_envs.physics` with the pivot at the centre.

    Args:
        states: ``(..., state_dim)``.
        params: the system's parameters (their ``reach`` sets the scale, so every
            configuration of the arms fits in the frame).
        size: image side in pixels.
        arm_width: arm width as a fraction of the reach.

    Returns:
        ``(..., size, size)`` uint8.
    """
    from lagnet_envs.physics import positions

    states = np.asarray(states)
    if states.ndim < 1 or states.shape[-1] != params.state_dim:
        raise ValueError(f"states must have shape (..., {params.state_dim}) for the {params.name}, got {states.shape}")
    width = arm_width * params.reach
    extent = params.reach + 0.5 * width + 0.05 * params.reach
    return rasterize(positions(states, params), size=size, width=width, extent=extent)
