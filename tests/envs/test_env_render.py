"""lagnet_envs.render: the arms in the image are where physics.positions puts them."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from lagnet_envs import physics, render

PEND, ACRO = physics.PendulumParams(), physics.AcrobotParams()
SIZE, ARM = 32, 0.25  # the observation's image side (pixels) and arm width (fraction of the reach)


def centroid(img: np.ndarray) -> np.ndarray:
    """Intensity-weighted centroid ``(..., 2)`` in pixels about the image centre, x right and y up."""
    c = np.arange(img.shape[-1]) - (img.shape[-1] - 1) / 2.0
    w = img.astype(np.float64)
    total = w.sum((-1, -2))
    x = (w * c[None, :]).sum((-1, -2)) / total
    y = (w * -c[:, None]).sum((-1, -2)) / total
    return np.stack([x, y], -1)


def pixels_per_metre(params: physics.Params, size: int = SIZE, arm: float = ARM) -> float:
    extent = params.reach * (1 + 0.5 * arm + 0.05)  # as render.draw frames it
    return size / (2 * extent)


def test_pendulum_angle_from_centroid() -> None:
    """Over 720 angles, the direction pivot -> centroid gives theta within 1 degree (observed 0.25)."""
    theta = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    states = np.stack([theta, np.zeros_like(theta)], -1)
    x, y = centroid(render.draw(states, PEND, size=SIZE, arm_width=ARM)).T
    seen = np.arctan2(-x, y)  # theta = 0 up, counter-clockwise (physics.positions' convention)
    err = np.angle(np.exp(1j * (seen - theta)))
    assert np.degrees(np.abs(err)).max() < 1.0
    # and the centroid sits at half the arm's length from the pivot, to within a pixel
    half_arm = 0.5 * PEND.l * pixels_per_metre(PEND)
    np.testing.assert_allclose(np.hypot(x, y), half_arm, atol=1.0)


def test_acrobot_joints_lit_and_far_pixels_dark() -> None:
    """Pixels containing the elbow and the tip are fully lit; pixels well off both links are black."""
    rng = np.random.default_rng(0)
    states = np.concatenate([rng.uniform(-np.pi, np.pi, (200, 2)), np.zeros((200, 2))], 1)
    imgs = render.draw(states, ACRO, size=SIZE, arm_width=ARM)
    scale = pixels_per_metre(ACRO)
    pts = physics.positions(states, ACRO) * scale  # (200, 3, 2) in pixels
    half = (SIZE - 1) / 2.0
    c = np.arange(SIZE) - half
    gx, gy = np.meshgrid(c, -c)  # pixel centres, x right, y up
    radius = 0.5 * ARM * ACRO.reach * scale + 0.5  # capsule half-width plus the half-pixel ramp
    for img, p in zip(imgs, pts, strict=True):
        for joint in p:
            col, row = int(round(joint[0] + half)), int(round(half - joint[1]))
            assert img[row, col] == 255
        dist = np.full(gx.shape, np.inf)
        for a, b in ((p[0], p[1]), (p[1], p[2])):
            v = b - a
            t = np.clip(((gx - a[0]) * v[0] + (gy - a[1]) * v[1]) / (v @ v), 0, 1)
            dist = np.minimum(dist, np.hypot(gx - a[0] - t * v[0], gy - a[1] - t * v[1]))
        assert np.all(img[dist > radius + 0.01] == 0)  # the ramp is one pixel wide, then nothing
        assert np.all(img[dist < radius - 1.01] == 255)


def test_wider_arm_covers_more_pixels() -> None:
    states = np.array([[0.4, 0.0], [2.0, 1.0], [-1.2, 0.0]])
    widths = (0.1, 0.2, 0.3, 0.5)
    lit = [(render.draw(states, PEND, size=SIZE, arm_width=w) > 0).sum((-1, -2)) for w in widths]
    ink = [render.draw(states, PEND, size=SIZE, arm_width=w).astype(int).sum((-1, -2)) for w in widths]
    assert np.all(np.diff(lit, axis=0) > 0)
    assert np.all(np.diff(ink, axis=0) > 0)


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_draw_shapes_deterministic_and_batch_independent(data) -> None:
    params = data.draw(st.sampled_from([PEND, ACRO]))
    batch = data.draw(st.lists(st.integers(1, 3), max_size=2).map(tuple))
    size = data.draw(st.sampled_from([8, 16, 32, 64]))
    states = data.draw(arrays(np.float64, batch + (params.state_dim,), elements=st.floats(-10, 10)))
    img = render.draw(states, params, size=size, arm_width=ARM)
    assert img.shape == batch + (size, size) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, render.draw(states, params, size=size, arm_width=ARM))
    flat_states, flat_img = states.reshape(-1, params.state_dim), img.reshape(-1, size, size)
    for s, im in zip(flat_states, flat_img, strict=True):  # each image as if drawn alone
        np.testing.assert_array_equal(im, render.draw(s, params, size=size, arm_width=ARM))
    assert np.all(flat_img.reshape(len(flat_img), -1).max(-1) > 0)  # the arm is always in the frame


def test_rasterize_shapes_and_rgb() -> None:
    pts = np.zeros((4, 5, 3, 2))  # (B1, B2, P, 2)
    pts[..., 1, 0] = 0.5
    pts[..., 2, 1] = -0.5
    img = render.rasterize(pts, size=20, width=0.1, extent=1.0)
    assert img.shape == (4, 5, 20, 20) and img.dtype == np.uint8
    rgb = render.to_rgb(img)
    assert rgb.shape == (4, 5, 20, 20, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[..., 0], img)
    np.testing.assert_array_equal(rgb[..., 2], img)


def test_rasterize_a_horizontal_bar() -> None:
    """A segment through the centre along x, 2 pixels wide, lights exactly the two middle rows."""
    img = render.rasterize(np.array([[-0.5, 0.0], [0.5, 0.0]]), size=16, width=0.25, extent=1.0)
    # 8 px per unit: half-width 1 px plus the 0.5 px ramp; pixel centres 0.5 px off the axis are
    # covered 1.5 - 0.5 = 1 (255), those 1.5 px off 1.5 - 1.5 = 0
    assert np.all(img[7:9, 4:12] == 255)
    assert np.all(img[:7] == 0) and np.all(img[9:] == 0)
    np.testing.assert_array_equal(img, img[::-1])  # symmetric about the axis


@pytest.mark.parametrize(
    ("points", "kwargs", "match"),
    [
        (np.zeros((3, 2, 3)), {}, r"points must have shape \(\.\.\., P >= 2, 2\)"),
        (np.zeros((1, 2)), {}, r"points must have shape"),
        (np.zeros(2), {}, r"points must have shape"),
        (np.zeros((2, 2)), {"size": 0}, r"need size >= 1"),
        (np.zeros((2, 2)), {"width": 0.0}, r"finite width"),
        (np.zeros((2, 2)), {"width": np.nan}, r"finite width"),
        (np.zeros((2, 2)), {"extent": -1.0}, r"extent > 0"),
    ],
)
def test_rasterize_rejects_bad_input(points, kwargs, match) -> None:
    args = {"size": 8, "width": 0.1, "extent": 1.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        render.rasterize(points, **args)


def test_draw_rejects_wrong_state_dim() -> None:
    with pytest.raises(ValueError, match=r"states must have shape \(\.\.\., 4\) for the acrobot"):
        render.draw(np.zeros((5, 2)), ACRO, size=SIZE, arm_width=ARM)
    with pytest.raises(ValueError, match=r"states must have shape \(\.\.\., 2\) for the pendulum"):
        render.draw(np.zeros(4), PEND, size=SIZE, arm_width=ARM)
    with pytest.raises(ValueError, match="finite width"):
        render.draw(np.zeros(2), PEND, size=SIZE, arm_width=np.nan)
