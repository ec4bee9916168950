"""A vectorized, anti-aliased numpy rasterizer of wide arms (capsules).

One pure function, :func:`rasterize`, draws a batch of jointed arms at any image size; the
environments use it for their 32x32 observations and for larger ``rgb_array`` frames, so
what an agent sees and what a user watches are the same picture.

A capsule lights only pixels within its radius of its segment, so arms are evaluated in
square windows and pasted into a black image: for a batch, one window per segment around
its bounding box (about 12 x 12 of the 32 x 32 pixels for an acrobot link), laid out with
the window index innermost so that numpy runs long contiguous loops; for a single image
(an environment step, where numpy's per-call overhead dominates) one window around the
whole chain, with as few calls as possible. Every pixel in a window goes through the same
float32 operations, in the same order, as in a dense pass over the whole image (kept as
the fallback for non-finite points), pixels outside all windows are exactly black in
both, and the final quantization is monotonic, so taking the maximum of the arms after
quantizing gives the same bytes: the images are identical to the dense pass's.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numpy.lib.stride_tricks import as_strided, sliding_window_view

from lagnet_envs.physics import SCALAR_ERRORS, SCALAR_EXACT, ScalarMath, positions

__all__ = [
    "rasterize",
    "draw",
    "to_rgb",
    "pivot_view_extent",
    "check_render_args",
    "PygameWindow",
    "MIN_SIZE",
    "MAX_SIZE",
]

#: The render modes of the single environments (the vector envs render ``"rgb_array"`` only).
RENDER_MODES = ("rgb_array", "human")
#: Smallest and largest image side (pixels) an environment or a dataset draws (a 4096 x 4096
#: frame is 16 MiB; a larger one is a typo, refused before anything is allocated).
MIN_SIZE, MAX_SIZE = 8, 4096
#: Defaults of the environments and datasets: observed frame side (pixels), arm width (a
#: fraction of the reach), and side of ``render()`` frames (pixels).
SIZE, ARM_WIDTH, RENDER_SIZE = 32, 0.25, 256

# Window pixels evaluated per vectorized pass of a batch: 128 KiB temporaries stay in the
# CPU cache (tuned with benchmarks/bench_envs.py; the README has its figures).
_BLOCK = 32768
# Up to this image side, a single chain takes its windows' pixel coordinates from cached
# contiguous tables (at most a few hundred KiB each); larger images slice them from the grid.
_TABLE_MAX_SIZE = 64
# Above this many elements one np.clip pass beats np.maximum + np.minimum; below, np.clip's
# Python wrapper costs more than two bare ufunc calls.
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


def _per_arm(value: object, n: int, name: str) -> float | tuple[float, ...]:
    """A scalar (or the value of a single arm) as a float, else a tuple of ``n`` floats, one per arm."""
    if type(value) is float:  # the common cases first: a frame is drawn in tens of microseconds
        return value
    if type(value) is tuple and len(value) == n > 1 and all(type(v) is float for v in value):
        return value
    if np.ndim(value) == 0:
        return float(value)
    values = tuple(np.asarray(value, dtype=np.float64).tolist())
    if np.shape(value) != (n,):
        raise ValueError(f"{name} must be a number or one per arm, shape ({n},), got shape {np.shape(value)}")
    return values[0] if n == 1 else values


class _Arms(NamedTuple):
    """Float32 drawing constants of a chain's arms: a scalar for all, or one per arm."""

    radius: np.ndarray  # pixels: half the width plus the half-pixel ramp; () or (S,)
    levels: np.ndarray  # the brightness of full coverage, exactly 255 at level 1; () or (S,)
    radius_col: np.ndarray  # () or (S, 1, 1), to broadcast over stacked (S, w, w) windows
    levels_col: np.ndarray
    r_max: float  # the largest radius, as a Python float (window placement)


@lru_cache(maxsize=64)
def _arm_constants(width: float | tuple[float, ...], level: float | tuple[float, ...], scale: float) -> _Arms:
    """Validated :class:`_Arms` of ``width`` and ``level`` (world units, fractions of 255) at ``scale``
    pixels per unit; cached, as a scene draws every frame with the same few."""
    widths, levels = np.atleast_1d(width), np.atleast_1d(level)
    if not np.all(np.isfinite(widths) & (widths > 0)):
        raise ValueError(f"need size >= 1 and finite width, extent > 0; got width {width}")
    if not np.all((levels > 0) & (levels <= 1)):  # also rejects nan
        raise ValueError(f"level must be in (0, 1], got {level!r}")
    radius = np.asarray(0.5 * np.asarray(width) * scale + 0.5, dtype=np.float32)
    full = np.asarray(255.0 * np.asarray(level), dtype=np.float32)
    cols = [a.reshape(-1, 1, 1) if a.ndim else a for a in (radius, full)]
    for a in (radius, full, *cols):
        a.setflags(write=False)
    # 0-d arrays become float32 scalars
    return _Arms(radius[()], full[()], cols[0][()], cols[1][()], float(radius.max()))


def rasterize(
    points: np.ndarray, *, size: int, width: float | np.ndarray, extent: float, level: float | np.ndarray = 1.0
) -> np.ndarray:
    """Draw chains of capsules, white (or gray) on black.

    Args:
        points: joint positions, ``(..., P, 2)`` in world units, x right and y up, the
            image centre at the origin; consecutive points are joined by an arm.
        size: the image is ``size x size`` pixels.
        width: arm width in world units (the capsule's diameter), or one per arm ``(P - 1,)``.
        extent: half the side of the viewed square in world units.
        level: the brightness of a fully covered pixel, a fraction of 255 in ``(0, 1]``, or one per arm.

    Returns:
        ``(..., size, size)`` uint8 images. Coverage is anti-aliased with a one-pixel
        linear ramp at the edge of each capsule; overlapping arms take the maximum.
    """
    points = np.asarray(points)
    if points.ndim < 2 or points.shape[-1] != 2 or points.shape[-2] < 2:
        raise ValueError(f"points must have shape (..., P >= 2, 2), got {points.shape}")
    n_arms = points.shape[-2] - 1
    width, level = _per_arm(width, n_arms, "width"), _per_arm(level, n_arms, "level")
    if size < 1 or not math.isfinite(extent) or extent <= 0:
        raise ValueError(f"need size >= 1 and finite width, extent > 0; got {size}, {width}, {extent}")
    batch = points.shape[:-2]
    scale = size / (2.0 * extent)  # pixels per world unit
    arms = _arm_constants(width, level, scale)
    if points.ndim == 2:  # one chain: the environments' step
        pts = (points * scale).astype(np.float32)  # (P, 2)
        coords = pts.tolist()
        xs, ys = [p[0] for p in coords], [p[1] for p in coords]
        if math.isfinite(sum(xs) + sum(ys)):
            return _rasterize_one(pts, xs, ys, size, arms)
        pts = pts[None]
    else:
        pts = (points.reshape(-1, points.shape[-2], 2) * scale).astype(np.float32)  # (B, P, 2)
    if pts.shape[0] and np.isfinite(pts.sum()):
        return _rasterize_windows(pts, size, arms).reshape(batch + (size, size))
    # Empty batches and non-finite points (whose window cannot be placed) take the dense pass.
    return _rasterize_dense(pts, size, arms).reshape(batch + (size, size))


def _arm(value: np.ndarray, s: int) -> np.float32:
    """Arm ``s``'s radius or level, from a scalar or a per-arm array."""
    return value if value.ndim == 0 else value[s]


# float32 constants: numpy converts a Python float operand on every call
_ZERO, _HALF, _ONE = np.float32(0.0), np.float32(0.5), np.float32(1.0)
# Slack (pixels) on window bounds, far above their float64 rounding and far below a pixel.
_SLACK = 1e-3


def _window_side(max_extent: float, radius: float, size: int) -> int:
    """Side of a square window that holds every pixel centre within ``radius`` of a segment.

    A segment whose bounding box is at most ``max_extent`` pixels on a side lights pixel
    centres in an interval of length ``max_extent + 2 radius`` per axis, which holds at most
    ``floor(length) + 1`` of them counted from the first one inside (:func:`_window_start`).
    """
    return min(size, math.floor(max_extent + 2.0 * radius + 2.0 * _SLACK) + 1)


def _window_start(lo: float, w: int, size: int) -> int:
    """First pixel index of a ``w``-wide window covering the pixel centres from ``lo`` on, kept in the image."""
    return min(max(math.ceil(lo - _SLACK), 0), size - w)


@lru_cache(maxsize=2 * _TABLE_MAX_SIZE)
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


def _rasterize_one(
    pts: np.ndarray, xs: list[float], ys: list[float], size: int, arms: _Arms
) -> np.ndarray:
    """One chain, ``pts (P, 2)`` float32 in pixels, all finite (``xs``, ``ys``: its columns as Python floats).

    At this size numpy's per-call cost is what counts, and contiguous operations are the
    cheapest: all segments are evaluated on one ``(w, w)`` window around the whole chain,
    from cached contiguous pixel coordinates; one segment with float32 scalars, several
    stacked as ``(S, w, w)``.
    """
    r = arms.r_max
    half = (size - 1) / 2.0
    w = _window_side(max(max(xs) - min(xs), max(ys) - min(ys)), r, size)
    x0 = _window_start(min(xs) - r + half, w, size)  # pixel centre x of column j: j - half
    r0 = _window_start(half - max(ys) - r, w, size)  # pixel centre y of row i: half - i
    if size <= _TABLE_MAX_SIZE:
        x_table, y_table = _offset_tables(size, w)
        gx, gy = x_table[x0], y_table[r0]  # (w, w)
    else:
        gx, gy = (g.reshape(size, size)[r0 : r0 + w, x0 : x0 + w] for g in _pixel_grid(size))
    s_n = len(xs) - 1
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
    ex = np.multiply(dy, vy)
    t += ex
    t *= inv
    np.maximum(t, _ZERO, out=t)
    np.minimum(t, _ONE, out=t)
    np.multiply(t, vx, out=ex)
    np.subtract(dx, ex, out=ex)
    t *= vy
    np.subtract(dy, t, out=t)
    ex *= ex
    t *= t
    ex += t
    np.sqrt(ex, out=ex)
    np.subtract(arms.radius_col, ex, out=ex)  # coverage before clipping
    levels = arms.levels_col
    if levels.ndim:  # brightness per arm: clip and scale each arm, then take the maximum
        np.maximum(ex, _ZERO, out=ex)
        np.minimum(ex, _ONE, out=ex)
        ex *= levels
    cov = ex if s_n == 1 else ex[0]
    for s in range(1, s_n):
        np.maximum(cov, ex[s], out=cov)  # overlapping arms take the maximum
    if not levels.ndim:  # one brightness: the same bits as scaling each arm (all monotonic), fewer calls
        np.maximum(cov, _ZERO, out=cov)
        np.minimum(cov, _ONE, out=cov)
        cov *= levels
    cov += _HALF
    out = np.zeros((size, size), np.uint8)
    np.copyto(out[r0 : r0 + w, x0 : x0 + w], cov, casting="unsafe")  # the cast of astype(uint8)
    return out


def _quantize(ex: np.ndarray, ey: np.ndarray, radius: np.float32, levels: np.float32) -> np.ndarray:
    """Coverage from the offsets to the nearest point of the segment, as uint8 (consumes both)."""
    ex *= ex
    ey *= ey
    ex += ey
    np.sqrt(ex, out=ex)
    np.subtract(radius, ex, out=ex)  # coverage before clipping
    _clip01(ex)
    ex *= levels
    ex += 0.5
    return ex.astype(np.uint8)


def _rasterize_windows(pts: np.ndarray, size: int, arms: _Arms) -> np.ndarray:
    """A batch of chains, ``pts (B, P, 2)`` float32 in pixels, all finite; windows are placed for
    the largest radius."""
    n, s_n = pts.shape[0], pts.shape[1] - 1
    num = n * s_n
    # Window k is segment k // B of image k % B; its scalars are contiguous (K,) arrays.
    pt = pts.transpose(1, 2, 0)  # (P, 2, B)
    ax, ay = pt[:-1, 0].reshape(num), pt[:-1, 1].reshape(num)
    vx, vy = (pt[1:, 0] - pt[:-1, 0]).reshape(num), (pt[1:, 1] - pt[:-1, 1]).reshape(num)
    inv = 1.0 / np.maximum(vx * vx + vy * vy, np.float32(1e-12))
    r = arms.r_max
    half = (size - 1) / 2.0
    w = _window_side(max(float(np.abs(vx).max()), float(np.abs(vy).max())), r, size)
    p64 = pt.astype(np.float64)
    lo_x = np.minimum(p64[:-1, 0], p64[1:, 0]).reshape(num)
    hi_y = np.maximum(p64[:-1, 1], p64[1:, 1]).reshape(num)
    # (K,) first column and row, as _window_start
    x0 = np.clip(np.ceil(lo_x - (r - half + _SLACK)), 0, size - w).astype(np.intp)
    r0 = np.clip(np.ceil((half - r - _SLACK) - hi_y), 0, size - w).astype(np.intp)
    # Windows are laid out (w, w, K) with the window innermost, so that every elementwise
    # pass runs over long contiguous rows. Pixel centre x of column x0 + j is exactly
    # (x0 - half) + j in float32, y of row r0 + i is exactly -(r0 - half) - i.
    c = _axis(size)
    k = np.arange(w, dtype=np.float32)[:, None]
    dx = (c[x0] + k) - ax  # (w, K): column offsets from each segment's start, as the dense pass
    dy = (-c[r0] - k) - ay  # (w, K): row offsets
    tx, ty = dx * vx, dy * vy
    out = np.zeros((n, size, size), np.uint8)
    # view[b, i, j] is the w x w window of image b whose top-left pixel is (i, j)
    view = as_strided(out, (n, size - w + 1, size - w + 1, w, w), (size * size, size, 1, size, 1))
    per_block = min(n, max(1, _BLOCK // (w * w)))  # windows per pass
    t_buf = np.empty((w, w, per_block), np.float32)
    e_buf = np.empty_like(t_buf)
    for s in range(s_n):
        for lo in range(0, n, per_block):
            hi = min(n, lo + per_block)
            ks = slice(s * n + lo, s * n + hi)
            t, ex = t_buf[:, :, : hi - lo], e_buf[:, :, : hi - lo]
            np.add(tx[None, :, ks], ty[:, None, ks], out=t)
            t *= inv[ks]
            _clip01(t)
            np.multiply(t, vx[ks], out=ex)
            np.subtract(dx[None, :, ks], ex, out=ex)
            t *= vy[ks]
            np.subtract(dy[:, None, ks], t, out=t)
            val = _quantize(ex, t, _arm(arms.radius, s), _arm(arms.levels, s)).transpose(2, 0, 1)  # (images, w, w)
            at = (np.arange(lo, hi), r0[ks], x0[ks])
            if s == 0:  # the image is still black there: max(0, val) = val
                view[at] = val
            else:
                cur = view[at]
                np.maximum(cur, val, out=cur)
                view[at] = cur
    return out


def _rasterize_dense(pts: np.ndarray, size: int, arms: _Arms) -> np.ndarray:
    """Every capsule over every pixel: ``pts (B, P, 2)`` float32 in pixels, any values.

    Each arm's coverage is clipped and scaled by its level before the maximum over the arms
    (with one level, the same bits as scaling the maximum: every step is monotonic)."""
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
        np.subtract(_arm(arms.radius, s), dx, out=dx)  # coverage before clipping
        np.clip(dx, 0.0, 1.0, out=dx)
        dx *= _arm(arms.levels, s)
        np.maximum(out, dx, out=out)
    out += 0.5
    return out.astype(np.uint8).reshape(-1, size, size)


def check_render_args(
    *,
    size: object,
    arm_width: object,
    render_size: object = None,
    render_mode: object = None,
    render_modes: tuple[str, ...] = RENDER_MODES,
) -> None:
    """Validate drawing arguments, for the environments and the datasets alike.

    Args:
        size: the side of observed frames, an int in ``[MIN_SIZE, MAX_SIZE]``.
        arm_width: the arm width as a fraction of the reach, in ``(0, 1]``.
        render_size: the side of ``render()`` frames, as ``size``, or None when not rendering.
        render_mode: None or one of ``render_modes``.

    Raises:
        TypeError: a value of the wrong type (named in the message).
        ValueError: a value out of range (named in the message).
    """
    if render_mode is not None and render_mode not in render_modes:
        choices = ["None", *map(repr, render_modes)]
        listed = ", ".join(choices[:-1]) + " or " + choices[-1]
        raise ValueError(f"render_mode must be {listed}, got {render_mode!r}")
    for name, value in (("size", size), ("render_size", render_size)):
        if name == "render_size" and value is None:
            continue
        message = f"{name} must be an int >= {MIN_SIZE} (pixels), got {value!r}"
        if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)):
            raise TypeError(message)
        if value < MIN_SIZE:
            raise ValueError(message)
        if value > MAX_SIZE:
            raise ValueError(f"{name} must be an int in [{MIN_SIZE}, {MAX_SIZE}] (pixels), got {value!r}")
    message = f"arm_width must be a real number in (0, 1] (a fraction of the arm reach), got {arm_width!r}"
    if not isinstance(arm_width, (int, float, np.integer, np.floating)) or isinstance(arm_width, (bool, np.bool_)):
        raise TypeError(message)
    if not 0 < arm_width <= 1:  # also rejects nan
        raise ValueError(message)


class PygameWindow:
    """A window that shows RGB frames at a given rate (``render_mode="human"``).

    pygame is imported when the first frame is shown, with an install hint if it is missing.
    """

    def __init__(self, size: int, fps: float) -> None:
        self.size, self.fps = int(size), fps
        self._window = None
        self._clock = None

    def show(self, frame: np.ndarray) -> None:
        """Show ``frame (size, size, 3)`` uint8 and wait for the frame period."""
        try:
            import pygame
        except ImportError as e:  # pragma: no cover - pygame is a dependency
            import gymnasium as gym

            raise gym.error.DependencyNotInstalled('render_mode="human" needs pygame: pip install pygame') from e
        if self._window is None:
            pygame.init()
            pygame.display.init()
            self._window = pygame.display.set_mode((self.size, self.size))
            self._clock = pygame.time.Clock()
        surface = pygame.surfarray.make_surface(frame.transpose(1, 0, 2))
        self._window.blit(surface, (0, 0))
        pygame.event.pump()
        pygame.display.flip()
        self._clock.tick(self.fps)

    @property
    def is_open(self) -> bool:
        return self._window is not None

    def close(self) -> None:
        if self._window is not None:
            import pygame

            pygame.display.quit()
            pygame.quit()
            self._window = self._clock = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_window": None, "_clock": None}  # a pygame window does not pickle


def to_rgb(gray: np.ndarray) -> np.ndarray:
    """``(..., H, W)`` grayscale -> ``(..., H, W, 3)`` RGB, as ``render()`` returns it."""
    return np.repeat(gray[..., None], 3, axis=-1)


def pivot_view_extent(reach: float, arm_width: float) -> float:
    """The view of a chain of arms about a pivot at the centre (m): every configuration of arms
    that reach ``reach`` from the pivot, ``arm_width * reach`` wide, in frame with a 5 % margin."""
    width = arm_width * reach
    return reach + 0.5 * width + 0.05 * reach


class _Plan(NamedTuple):
    """How a system's bodies are drawn, for one set of parameters and arm width (see :func:`draw`)."""

    points: tuple[int, ...]  # the kinematic point of each chain point
    offsets: tuple[tuple[float, float], ...]  # added to it (world frame, m)
    width: float | tuple[float, ...]  # per arm (one value when all are equal)
    level: float | tuple[float, ...]
    static: tuple[tuple[tuple[tuple[float, float], tuple[float, float]], float, float], ...]  # (segment, width, level)
    extent: float


@lru_cache(maxsize=64)
def _plan(params, arm_width: float) -> _Plan:
    """The chain of the moving bodies, in their declared order: each body's start and end, a body
    that does not start where the previous one ended joined to it by an arm of its own width and
    level; and the static bodies, drawn apart."""
    system = params.declaration
    bodies = system.bodies(params, arm_width)
    moving = [b for b in bodies if not b.static]  # at least one (checked when the system registers)
    anchors, widths, levels = [moving[0].start], [], []
    for b in moving:
        if anchors[-1] != b.start:  # a joining arm to the body's start
            anchors.append(b.start)
            widths.append(b.width)
            levels.append(b.level)
        anchors.append(b.end)
        widths.append(b.width)
        levels.append(b.level)
    static = tuple(((b.start.offset, b.end.offset), b.width, b.level) for b in bodies if b.static)
    one = len(set(widths)) == 1 and len(set(levels)) == 1
    return _Plan(
        points=tuple(a.point for a in anchors),
        offsets=tuple(a.offset for a in anchors),
        width=widths[0] if one else tuple(widths),
        level=levels[0] if one else tuple(levels),
        static=static,
        extent=float(system.extent(params, arm_width)),
    )


@lru_cache(maxsize=16)
def _static_image(size: int, segment: tuple, width: float, extent: float, level: float) -> np.ndarray:
    """A static body, ``(size, size)`` uint8 (read-only, drawn once per geometry)."""
    img = rasterize(np.array(segment, dtype=np.float64), size=size, width=width, extent=extent, level=level)
    img.setflags(write=False)
    return img


def _chain(states: np.ndarray, params, plan: _Plan) -> np.ndarray:
    """The chain points ``(..., P, 2)`` (m) of the moving bodies."""
    kinematics = params.declaration.kinematics
    if states.ndim == 1 and SCALAR_EXACT:  # one frame: Python floats, as positions() does
        try:
            pts = kinematics(states.tolist(), params, ScalarMath)
            chain = []
            for k, (dx, dy) in zip(plan.points, plan.offsets, strict=True):
                x, y = pts[k]
                chain.append((x + dx if dx else x, y + dy if dy else y))
            return np.array(chain)
        except SCALAR_ERRORS:
            pass
    pts = positions(states, params)  # (..., n + 1, 2)
    chain = pts[..., list(plan.points), :]
    for k, (dx, dy) in enumerate(plan.offsets):
        if dx:
            chain[..., k, 0] += dx
        if dy:
            chain[..., k, 1] += dy
    return chain


def draw(states: np.ndarray, params, *, size: int, arm_width: float) -> np.ndarray:
    """Draw states of a registered system with its fixed camera, as its declaration's bodies say.

    The moving bodies are one chain of capsules in one :func:`rasterize` call (a width and a
    brightness per arm), the static ones are drawn once per image size; overlaps take the
    maximum, so the brighter body shows in front.

    Args:
        states: ``(..., state_dim)``.
        params: the system's parameters (the declaration's ``extent`` sets the view, so every
            configuration it promises is in the frame).
        size: image side in pixels.
        arm_width: arm width as a fraction of the reach (the declaration's ``bodies`` read it).

    Returns:
        ``(..., size, size)`` uint8.
    """
    states = np.asarray(states)
    if states.ndim < 1 or states.shape[-1] != params.state_dim:
        raise ValueError(f"states must have shape (..., {params.state_dim}) for the {params.name}, got {states.shape}")
    if not (isinstance(arm_width, (int, float, np.integer, np.floating)) and 0 < arm_width <= 1):
        raise ValueError(f"need size >= 1 and finite width, extent > 0; got width {arm_width} (arm_width in (0, 1])")
    plan = _plan(params, float(arm_width))
    img = rasterize(_chain(states, params, plan), size=size, width=plan.width, extent=plan.extent, level=plan.level)
    for segment, width, level in plan.static:
        np.maximum(img, _static_image(size, segment, width, plan.extent, level), out=img)
    return img


def __getattr__(name: str):
    """Names that moved into a system's declaration module (``CartPoleScene``, ``cartpole_extent``, ...)."""
    from lagnet_envs import systems

    return systems.moved(name, __name__)
