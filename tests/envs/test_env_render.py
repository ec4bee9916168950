"""lagnet_envs.render: the arms in the image are where physics.positions puts them, and the
cartpole's position and angle can be read back from one frame."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from lagnet_envs import physics, render
from lagnet_envs.systems import cartpole
from lagnet_envs.systems.acrobot import AcrobotParams
from lagnet_envs.systems.cartpole import CartPoleParams
from lagnet_envs.systems.pendulum import PendulumParams

PEND, ACRO, CART = PendulumParams(), AcrobotParams(), CartPoleParams()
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
    params = data.draw(st.sampled_from([PEND, ACRO, CART]))
    batch = data.draw(st.lists(st.integers(1, 3), max_size=2).map(tuple))
    size = data.draw(st.sampled_from([8, 16, 32, 64]))
    states = data.draw(arrays(np.float64, batch + (params.state_dim,), elements=st.floats(-10, 10)))
    img = render.draw(states, params, size=size, arm_width=ARM)
    assert img.shape == batch + (size, size) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, render.draw(states, params, size=size, arm_width=ARM))
    flat_states, flat_img = states.reshape(-1, params.state_dim), img.reshape(-1, size, size)
    for s, im in zip(flat_states, flat_img, strict=True):  # each image as if drawn alone
        np.testing.assert_array_equal(im, render.draw(s, params, size=size, arm_width=ARM))
    assert np.all(flat_img.reshape(len(flat_img), -1).max(-1) > 0)  # the arm (the rail) is always in the frame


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
        (np.zeros((2, 2)), {"level": 0.0}, r"level must be in \(0, 1\], got 0\.0"),
        (np.zeros((2, 2)), {"level": 1.5}, r"level must be in \(0, 1\]"),
        (np.zeros((2, 2)), {"level": np.nan}, r"level must be in \(0, 1\]"),
        (np.zeros((3, 2)), {"level": [1.0, 0.0]}, r"level must be in \(0, 1\]"),
        (np.zeros((3, 2)), {"width": [0.1, 0.1, 0.1]}, r"width must be a number or one per arm, shape \(2,\)"),
        (np.zeros((3, 2)), {"width": [0.1, -0.1]}, r"finite width"),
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


# --------------------------------------------------------------------------- per-arm widths and levels


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_per_arm_widths_and_levels(data) -> None:
    """A width / level per arm: the same bits as one value when they are equal, the maximum of the
    arms drawn alone (to one level of rounding) when not; single, batched and dense paths agree."""
    batch = data.draw(st.integers(1, 4))
    pts = data.draw(arrays(np.float64, (batch, 4, 2), elements=st.floats(-1.2, 1.2)))
    size = data.draw(st.sampled_from([16, 32, 64]))
    plain = render.rasterize(pts, size=size, width=0.2, extent=1.0)
    np.testing.assert_array_equal(render.rasterize(pts, size=size, width=[0.2] * 3, extent=1.0, level=[1.0] * 3), plain)
    widths, levels = np.array([0.1, 0.3, 0.2]), np.array([1.0, 0.5, 0.25])
    img = render.rasterize(pts, size=size, width=widths, extent=1.0, level=levels)
    for b in range(batch):
        np.testing.assert_array_equal(render.rasterize(pts[b], size=size, width=widths, extent=1.0, level=levels),
                                      img[b])  # fmt: skip
    alone = [render.rasterize(pts[:, k : k + 2], size=size, width=widths[k], extent=1.0, level=levels[k])
             for k in range(3)]  # fmt: skip
    assert np.abs(np.max(alone, axis=0).astype(int) - img).max() <= 1
    arms = render._arm_constants(tuple(widths.tolist()), tuple(levels.tolist()), size / 2.0)
    dense = render._rasterize_dense((pts * size / 2.0).astype(np.float32), size, arms)  # the fallback pass
    np.testing.assert_array_equal(dense, img)


def test_level_scales_the_brightness() -> None:
    """A fully covered pixel is round(255 level); the ramp scales with it."""
    pts = np.array([[-0.5, 0.0], [0.5, 0.0]])
    full = render.rasterize(pts, size=16, width=0.25, extent=1.0)
    for level in (0.25, 0.5, 0.8):
        img = render.rasterize(pts, size=16, width=0.25, extent=1.0, level=level)
        assert img.max() == round(255 * level)
        assert np.abs(img.astype(float) - level * full).max() <= 1.0


# --------------------------------------------------------------------------- the cartpole's camera


def cartpole_pixels_per_metre(size: int = SIZE) -> float:
    return size / (2 * cartpole.cartpole_extent(CART))


def test_cartpole_camera_shows_the_rail_and_the_bodies_by_brightness() -> None:
    """32 px span 6 m: 5.33 px/m, so the pole (1 m) is 5.3 px long and 1.3 px wide, the cart 5.3 x
    2.1 px; 1 cm of x moves the image 0.053 px, 1 degree of theta the pole's tip 0.093 px."""
    assert cartpole.cartpole_extent(CART) == pytest.approx(3.0)
    assert cartpole_pixels_per_metre() == pytest.approx(32 / 6)
    scene = cartpole.CARTPOLE_SCENE
    pole, cart, rail = round(255 * scene.pole_level), round(255 * scene.cart_level), round(255 * scene.rail_level)
    assert pole > cart > rail > 0
    img = render.draw(np.array([0.0, np.pi / 2, 0.0, 0.0]), CART, size=256, arm_width=ARM)
    assert img.max() == pole  # the pole in front of the cart
    assert cart in img and rail in img
    far = render.draw(np.array([40.0, 0.0, 0.0, 0.0]), CART, size=SIZE, arm_width=ARM)  # the cart out of view
    assert far.max() <= rail and far[SIZE // 2].max() > 0  # the rail alone, across the middle rows


@pytest.mark.parametrize("size", [SIZE, 64])
@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_bodies_in_view_at_the_rail_ends(size: int, sign: float) -> None:
    """The cart at CartPole-v1's bound |x| = 2.4 m (its edge 0.1 m inside the view's 3 m), and the
    pole lying flat outwards from |x| = 1.8 m (dm_control's rail end): the frame's border column is
    reached by the anti-aliasing ramp at most (observed 46 of the cart's 128, 105 of the pole's 255
    at 32 px), never by a fully covered pixel; 20 cm further out, the cart is cut."""
    edge = 0 if sign < 0 else size - 1
    scene = cartpole.CARTPOLE_SCENE
    cart_level, pole_level = round(255 * scene.cart_level), round(255 * scene.pole_level)
    at_bound = render.draw(np.array([sign * 2.4, 0.0, 0.0, 0.0]), CART, size=size, arm_width=ARM)
    assert at_bound[:, edge].max() < cart_level
    flat = render.draw(np.array([sign * 1.8, sign * np.pi / 2, 0.0, 0.0]), CART, size=size, arm_width=ARM)
    assert flat[:, edge].max() < pole_level
    beyond = render.draw(np.array([sign * 2.6, 0.0, 0.0, 0.0]), CART, size=size, arm_width=ARM)
    assert beyond[:, edge].max() == cart_level


def recover_centroid(img: np.ndarray, params: CartPoleParams = CART) -> tuple[float, float]:
    """``(x, theta)`` from one frame by moments: the pole alone is what is brighter than the cart;
    its centroid is the pole's middle, its principal axis the pole's direction up to a half-turn,
    which the cart (the mass of the cart band) and the sign of the centroid's height settle."""
    size = img.shape[-1]
    scale = size / (2 * cartpole.cartpole_extent(params))
    c = (np.arange(size) - (size - 1) / 2.0) / scale  # pixel centres (m)
    gx, gy = np.meshgrid(c, -c)
    scene = cartpole.CARTPOLE_SCENE
    cart_level = round(255 * scene.cart_level)
    img = img.astype(np.float64)
    w = np.maximum(img - cart_level, 0.0)  # the pole's core: brighter than the cart and the rail
    cx, cy = (w * gx).sum() / w.sum(), (w * gy).sum() / w.sum()
    sxx, syy = (w * (gx - cx) ** 2).sum(), (w * (gy - cy) ** 2).sum()
    sxy = (w * (gx - cx) * (gy - cy)).sum()
    direction = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # of the axis from +x, counter-clockwise, mod pi
    rail = render.draw(np.array([1e3, 0.0, 0.0, 0.0]), params, size=size, arm_width=ARM).astype(np.float64)
    band = np.maximum(np.minimum(img, cart_level) - rail, 0.0) * (np.abs(gy) <= 0.5 * scene.cart_height * params.reach)
    cart_x = (band * gx).sum() / band.sum()
    candidates = []
    for theta in (np.pi / 2 - direction, 3 * np.pi / 2 - direction):  # clockwise from up
        x = cx - params.l * np.sin(theta)
        candidates.append(((cy - params.l * np.cos(theta)) ** 2 + (cart_x - x) ** 2, x, theta))
    _, x, theta = min(candidates)
    return float(x), float(np.angle(np.exp(1j * theta)))


def recover_fit(imgs: np.ndarray, x: np.ndarray, theta: np.ndarray, *, iters: int = 8) -> tuple[np.ndarray, ...]:
    """Refine ``(x, theta)`` of ``imgs (B, H, W)`` by Gauss-Newton on the renderer's pixels (central
    differences of 3 cm / 0.03 rad, a step at most 5 cm / 0.05 rad)."""
    size = imgs.shape[-1]
    target = imgs.reshape(len(imgs), -1).astype(np.float64)
    z = np.stack([x, theta], -1)

    def frames(z: np.ndarray) -> np.ndarray:
        states = np.concatenate([z, np.zeros_like(z)], -1)
        return render.draw(states, CART, size=size, arm_width=ARM).reshape(len(z), -1).astype(np.float64)

    for _ in range(iters):
        jac = np.stack([(frames(z + e) - frames(z - e)) / 0.06 for e in np.diag([0.03, 0.03])], -1)  # (B, HW, 2)
        jtj = np.einsum("bpi,bpj->bij", jac, jac) + 1e-6 * np.eye(2)
        step = np.linalg.solve(jtj, np.einsum("bpi,bp->bi", jac, target - frames(z))[..., None])[..., 0]
        z = z + np.clip(step, -0.05, 0.05)
    return z[:, 0], z[:, 1]


@pytest.mark.parametrize(
    ("starts", "x_max", "theta_max", "centroid_tol", "fit_tol"),
    [
        # any angle, the pole's tip in view: centroid observed median 1.7 cm / 0.9 deg, p95 5.6 cm / 4.7 deg,
        # max 11 cm / 7.8 deg; the fit of the renderer max 0.08 cm / 0.06 deg
        ("swing-up", 1.8, np.pi, (3.0, 2.0, 15.0, 10.0), (0.2, 0.15)),
        # the balance task's states: centroid median 3.1 cm / 2.8 deg, max 7.4 cm / 8.1 deg; fit max 0.07 cm / 0.07 deg
        ("balance", 2.4, 12 * np.pi / 180, (5.0, 4.0, 12.0, 12.0), (0.2, 0.15)),
    ],
)
def test_cartpole_state_from_one_frame(starts, x_max, theta_max, centroid_tol, fit_tol) -> None:
    """The cart's position and the pole's angle can be read back from one 32 x 32 frame: roughly by
    moments of the pixels, and to a millimetre and a tenth of a degree by fitting the renderer.

    Tolerances (cm, degrees) are the observed errors over 400 random states, with headroom:
    centroid ``(median x, median theta, max x, max theta)``, fit ``(max x, max theta)``.
    """
    rng = np.random.default_rng(0)
    n = 400
    x, theta = rng.uniform(-x_max, x_max, n), rng.uniform(-theta_max, theta_max, n)
    imgs = render.draw(np.stack([x, theta, 0 * x, 0 * x], -1), CART, size=SIZE, arm_width=ARM)
    est = np.array([recover_centroid(img) for img in imgs])
    err_x, err_th = 100 * np.abs(est[:, 0] - x), np.degrees(np.abs(np.angle(np.exp(1j * (est[:, 1] - theta)))))
    med_x, med_th, max_x, max_th = centroid_tol
    assert np.median(err_x) < med_x and np.median(err_th) < med_th, (np.median(err_x), np.median(err_th))
    assert err_x.max() < max_x and err_th.max() < max_th, (err_x.max(), err_th.max())
    fx, fth = recover_fit(imgs, est[:, 0], est[:, 1])
    err_x, err_th = 100 * np.abs(fx - x), np.degrees(np.abs(np.angle(np.exp(1j * (fth - theta)))))
    assert err_x.max() < fit_tol[0] and err_th.max() < fit_tol[1], (err_x.max(), err_th.max())
