"""A vectorized, anti-aliased numpy rasterizer of wide arms (capsules).

One pure function, :func:`rasterize`, draws a batch of jointed arms at any image size; the
environments use it for their 32x32 observations and for larger ``rgb_array`` frames, so
what an agent sees and what a user watches are the same picture.

A capsule lights only pixels within its radius of the segment, so each arm is evaluated in
a square window around its bounding box (about 13 x 13 of the 32 x 32 pixels for an acrobot
link) and pasted into the image; pixels outside every window are exactly black. The window
computes every pixel with the same float32 operations, in the same order, as a dense pass
over the whole image would, and the final quantization is monotonic, so taking the maximum
of the arms after quantizing gives the same bytes as quantizing their maximum.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from lagnet_envs.physics import positions

__all__ = ["rasterize", "to_rgb"]

# Window pixels evaluated per vectorized pass: temporaries of 128 KiB stay in the CPU cache and
# below malloc's mmap threshold (larger ones are page-faulted in afresh on every call).
_BLOCK = 32768
# Single images up to this side take the overhead-lean path (its cached windows stay small).
_ONE_MAX_SIZE = 64
# Above this many elements one np.clip pass beats np.maximum + np.minimum (np.clip's Python
# wrapper costs about 2 us, two bare ufunc calls about 0.6 us).
_CLIP_UFUNC_MIN = 4096


@lru_cache(maxsize=16)
def _axis(size: int) -> np.ndarray:
    """Pixel-centre coordinates along one axis in pixels, origin at the centre, float32.

    Column ``j`` is at ``x = c[j]``, row ``i`` at ``y = -c[i]`` (y up).
    """
    c = np.arange(size, dtype=np.float32) - (size - 1) / 2.0
    c.setflags(write=False)
    return c


@lru_cache(maxsize=16)
def _pixel_grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates of the flattened image, x right and y up (the dense pass)."""
    c = _axis(size)
    gx = np.broadcast_to(c[None, :], (size, size)).reshape(-1)
    gy = np.broadcast_to(-c[:, None], (size, size)).reshape(-1)
    gx.setflags(write=False)
    gy.setflags(write=False)
    return gx, gy


def _clip01(x: np.ndarray) -> np.ndarray:
    if x.size >= _CLIP_UFUNC_MIN:
        return np.clip(x, 0.0, 1.0, out=x)
    np.maximum(x, 0.0, out=x)
    return np.minimum(x, 1.0, out=x)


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
    if size < 1 or not math.isfinite(width) or width <= 0 or not math.isfinite(extent) or extent <= 0:
        raise ValueError(f"need size >= 1 and finite width, extent > 0; got {size}, {width}, {extent}")
    batch = points.shape[:-2]
    scale = size / (2.0 * extent)  # pixels per world unit
    pts = (points.reshape(-1, points.shape[-2], 2) * scale).astype(np.float32)  # (B, P, 2)
    radius = np.float32(0.5 * width * scale + 0.5)  # half the width plus the half-pixel ramp
    if pts.shape[0] == 1 and size <= _ONE_MAX_SIZE:
        coords = pts[0].tolist()
        if math.isfinite(math.fsum(x + y for x, y in coords)):
            return _rasterize_one(pts[0], coords, size, radius).reshape(batch + (size, size))
    elif pts.shape[0] >= 1 and np.isfinite(pts.sum()):
        return _rasterize_windows(pts, size, radius).reshape(batch + (size, size))
    # Empty batches and non-finite points (whose window cannot be placed) take the dense pass.
    return _rasterize_dense(pts, size, radius).reshape(batch + (size, size))


def _window_side(max_extent: float, radius: float, size: int) -> int:
    """Side of a square window that holds every pixel centre within ``radius`` of a segment.

    A segment whose bounding box is at most ``max_extent`` pixels on a side lights pixel
    centres in an interval of length ``max_extent + 2 radius`` per axis, which meets at most
    ``ceil(length) + 1`` pixel centres; 1e-3 pixel of slack absorbs the rounding of the bounds.
    """
    return min(size, math.ceil(max_extent + 2.0 * radius + 1e-3) + 1)


@lru_cache(maxsize=2 * _ONE_MAX_SIZE)
def _offset_tables(size: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Contiguous ``(size - w + 1, w, w)`` pixel-centre x and y of every ``w x w`` window.

    ``x[j]`` is the x of the window in columns ``j : j + w`` (any rows: x is constant down a
    column), ``y[i]`` the y of the window in rows ``i : i + w``.
    """
    c = _axis(size)
    n = size - w + 1
    x = np.ascontiguousarray(np.broadcast_to(sliding_window_view(c, w)[:, None, :], (n, w, w)))
    y = np.ascontiguousarray(np.broadcast_to(sliding_window_view(-c, w)[:, :, None], (n, w, w)))
    x.setflags(write=False)
    y.setflags(write=False)
    return x, y


def _rasterize_one(pts: np.ndarray, coords: list[list[float]], size: int, radius: np.float32) -> np.ndarray:
    """One chain, ``pts (P, 2)`` float32 in pixels (``coords``: the same as Python floats).

    At this size numpy's per-call cost is what counts, and contiguous operations are the
    cheapest: all segments are evaluated on one ``(w, w)`` window around the whole chain,
    from cached contiguous pixel coordinates; one segment with float32 scalars, several
    stacked as ``(S, w, w)``.
    """
    r = float(radius)
    half = (size - 1) / 2.0
    xs = [p[0] for p in coords]
    ys = [p[1] for p in coords]
    w = _window_side(max(max(xs) - min(xs), max(ys) - min(ys)), r, size)
    top = size - w
    x0 = min(max(math.floor(min(xs) - r + half), 0), top)
    r0 = min(max(math.floor(half - max(ys) - r), 0), top)
    x_table, y_table = _offset_tables(size, w)
    gx, gy = x_table[x0], y_table[r0]  # (w, w)
    s_n = len(coords) - 1
    a = pts[:-1]  # (S, 2)
    v = pts[1:] - a
    if s_n == 1:
        ax, ay, vx, vy = a[0, 0], a[0, 1], v[0, 0], v[0, 1]
        inv = np.float32(1.0) / max(vx * vx + vy * vy, np.float32(1e-12))  # float32 scalar arithmetic
        # offsets from the segment's start, as the dense pass (subtracting a zero changes no bit)
        dx = gx - ax if ax else gx
        dy = gy - ay if ay else gy
    else:
        vv = v * v
        inv = (1.0 / np.maximum(vv[:, 0] + vv[:, 1], np.float32(1e-12))).reshape(s_n, 1, 1)
        a = a.reshape(s_n, 2, 1, 1)
        v = v.reshape(s_n, 2, 1, 1)
        vx, vy = v[:, 0], v[:, 1]
        dx = gx - a[:, 0]  # (S, w, w)
        dy = gy - a[:, 1]
    t = dx * vx
    t += dy * vy
    t *= inv
    np.maximum(t, 0.0, out=t)
    np.minimum(t, 1.0, out=t)
    ex = t * vx
    np.subtract(dx, ex, out=ex)
    t *= vy
    np.subtract(dy, t, out=t)
    ex *= ex
    t *= t
    ex += t
    np.sqrt(ex, out=ex)
    np.subtract(radius, ex, out=ex)  # coverage before clipping
    cov = ex if s_n == 1 else ex[0]
    for s in range(1, s_n):
        np.maximum(cov, ex[s], out=cov)  # overlapping arms take the maximum
    np.maximum(cov, 0.0, out=cov)
    np.minimum(cov, 1.0, out=cov)
    cov *= 255.0
    cov += 0.5
    out = np.zeros((size, size), np.uint8)
    np.copyto(out[r0 : r0 + w, x0 : x0 + w], cov, casting="unsafe")  # the cast of astype(uint8)
    return out


def _quantize(ex: np.ndarray, ey: np.ndarray, radius: np.float32) -> np.ndarray:
    """Coverage from the offsets to the nearest point of the segment, as uint8 (consumes both)."""
    ex *= ex
    ey *= ey
    ex += ey
    np.sqrt(ex, out=ex)
    np.subtract(radius, ex, out=ex)  # coverage before clipping
    _clip01(ex)
    ex *= 255.0
    ex += 0.5
    return ex.astype(np.uint8)


def _rasterize_windows(pts: np.ndarray, size: int, radius: np.float32) -> np.ndarray:
    """A batch of chains, ``pts (B, P, 2)`` float32 in pixels, all finite."""
    n, s_n = pts.shape[0], pts.shape[1] - 1
    c = _axis(size)
    a = pts[:, :-1]  # (B, S, 2)
    v = pts[:, 1:] - a
    inv = 1.0 / np.maximum((v * v).sum(-1), np.float32(1e-12))  # (B, S)
    r = float(radius)
    half = (size - 1) / 2.0
    w = _window_side(float(np.abs(v).max()), r, size)
    p64 = pts.astype(np.float64)
    lo_x = np.minimum(p64[:, :-1, 0], p64[:, 1:, 0])
    hi_y = np.maximum(p64[:, :-1, 1], p64[:, 1:, 1])
    x0 = np.clip(np.floor(lo_x - r + half), 0, size - w).astype(np.intp)  # (B, S)
    r0 = np.clip(np.floor(half - hi_y - r), 0, size - w).astype(np.intp)
    # Windows are laid out (w, w, window) with the window index innermost, so that every
    # elementwise pass runs over long contiguous rows; window k is segment k % S of image k // S.
    k = np.arange(w)[:, None]
    num = n * s_n
    ax, ay = a[..., 0].reshape(num), a[..., 1].reshape(num)
    vx, vy = v[..., 0].reshape(num).copy(), v[..., 1].reshape(num).copy()
    inv = inv.reshape(num)
    dx = c[k + x0.reshape(num)] - ax  # (w, K): column offsets from each segment's start
    dy = -c[k + r0.reshape(num)] - ay  # (w, K): row offsets
    tx, ty = dx * vx, dy * vy
    out = np.zeros((n, size, size), np.uint8)
    view = sliding_window_view(out, (w, w), axis=(1, 2), writeable=True)  # (B, ., ., w, w)
    per_block = max(1, _BLOCK // (w * w * s_n))  # images per pass
    t_buf = np.empty((w, w, per_block * s_n), np.float32)
    e_buf = np.empty_like(t_buf)
    for lo in range(0, n, per_block):
        hi = min(n, lo + per_block)
        ks = slice(lo * s_n, hi * s_n)
        t = t_buf[:, :, : ks.stop - ks.start]
        ex = e_buf[:, :, : ks.stop - ks.start]
        np.add(tx[None, :, ks], ty[:, None, ks], out=t)
        t *= inv[ks]
        _clip01(t)
        np.multiply(t, vx[ks], out=ex)
        np.subtract(dx[None, :, ks], ex, out=ex)
        t *= vy[ks]
        np.subtract(dy[:, None, ks], t, out=t)
        val = _quantize(ex, t, radius).reshape(w, w, hi - lo, s_n)
        rows = np.arange(lo, hi)
        for s in range(s_n):
            seg = val[:, :, :, s].transpose(2, 0, 1)  # (images, w, w)
            at = (rows, r0[lo:hi, s], x0[lo:hi, s])
            if s == 0:  # the image is still black there: max(0, val) = val
                view[at] = seg
            else:
                cur = view[at]
                np.maximum(cur, seg, out=cur)
                view[at] = cur
    return out


def _rasterize_dense(pts: np.ndarray, size: int, radius: np.float32) -> np.ndarray:
    """Every capsule over every pixel: ``pts (B, P, 2)`` float32 in pixels, any values."""
    gx, gy = _pixel_grid(size)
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
    return out.astype(np.uint8).reshape(-1, size, size)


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
    states = np.asarray(states)
    if states.ndim < 1 or states.shape[-1] != params.state_dim:
        raise ValueError(f"states must have shape (..., {params.state_dim}) for the {params.name}, got {states.shape}")
    width = arm_width * params.reach
    extent = params.reach + 0.5 * width + 0.05 * params.reach
    return rasterize(positions(states, params), size=size, width=width, extent=extent)
