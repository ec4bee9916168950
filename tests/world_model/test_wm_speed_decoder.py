"""The coordinate-aware decoder's fast path (a pre-rendered first link) against the exact
``grid_sample`` path, the exact path's broadcast grid against ``affine_grid``, its chunks, and its
box filter and strided grid against ``avg_pool2d`` and a contiguous grid, bit for bit.

Stated tolerances of the fast path (CoordinateDecoder.render_fast), measured on the shipped models
over the whole circle: at most 4e-3 absolute per pixel (images in [0, 1]; one uint8 level), mean
below 1e-5; uint8 frames differ by at most one level.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import world_model as wm
from lagnet_envs import datasets
from world_model.model.autoencoder import CoordinateDecoder, _box_filter, _rotation_grid

MAX_ABS = 4e-3
MEAN_ABS = 1e-5


def configurations(n: int, count: int = 4096, seed: int = 0) -> torch.Tensor:
    """Angles over one and a half turns either way (the decoder wraps them)."""
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(count, n, generator=g) * 2 - 1) * 1.5 * np.pi


def to_uint8(x: torch.Tensor) -> np.ndarray:
    return x.mul(255).add(0.5).clamp(0, 255).to(torch.uint8).numpy().astype(np.int16)


@pytest.fixture(scope="module", params=["pendulum", "acrobot"])
def shipped(request):
    return wm.load_pretrained(request.param)


@torch.inference_mode()
def test_fast_path_within_its_tolerance(shipped) -> None:
    dec = shipped.decoder
    q = configurations(shipped.config.q_dim)
    exact, fast = dec(q), dec(q, fast=True)
    assert fast.shape == exact.shape == (len(q), 1, 32, 32)
    err = (fast - exact).abs()
    assert float(err.max()) <= MAX_ABS and float(err.mean()) <= MEAN_ABS
    assert np.abs(to_uint8(fast) - to_uint8(exact)).max() <= 1
    # numpy in, numpy out, the same numbers
    np.testing.assert_allclose(dec.render_fast(q[:16].numpy()), fast[:16, 0].numpy(), rtol=0, atol=1e-6)


@torch.inference_mode()
def test_fast_path_at_the_table_angles_is_the_exact_path() -> None:
    dec = wm.load_pretrained("pendulum").decoder
    q = (-np.pi + 2 * np.pi * torch.arange(0, dec.TABLE_ANGLES, 37, dtype=torch.float64) / dec.TABLE_ANGLES)
    q = q.float()[:, None]
    # (float32 rounding of the position between two table angles: within 1e-5)
    np.testing.assert_allclose(dec(q, fast=True).numpy(), dec(q).numpy(), rtol=0, atol=1e-5)


def test_the_table_follows_the_templates() -> None:
    """Changing the templates (an optimizer step) or the bias rebuilds the pre-rendered link."""
    dec = CoordinateDecoder(1)
    q = configurations(1, 64)
    with torch.no_grad():
        before = dec(q, fast=True)
        dec.templates.mul_(2.0)
        dec.bias.add_(0.1)
        after, exact = dec(q, fast=True), dec(q)
    assert not torch.allclose(before, after)
    assert float((after - exact).abs().max()) <= 2 * MAX_ABS  # templates twice as bright


def test_fast_is_ignored_while_training() -> None:
    """With gradients recorded for the templates the exact path runs, so they get their gradient."""
    dec = CoordinateDecoder(2)
    q = configurations(2, 8)
    out = dec(q, fast=True)
    torch.testing.assert_close(out, dec(q), rtol=0, atol=0)
    out.sum().backward()
    assert dec.templates.grad is not None and float(dec.templates.grad.abs().sum()) > 0


def test_broadcast_grid_equals_affine_grid() -> None:
    """The exact path's grid (two broadcast sums) is affine_grid's rotation about a centre, to 3e-7."""
    g = torch.Generator().manual_seed(1)
    angle = torch.rand(256, generator=g) * 12 - 6
    centre = torch.rand(256, 2, generator=g) - 0.5
    c, s = torch.cos(angle), torch.sin(angle)
    rot = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)
    theta = torch.cat([rot, -(rot @ centre[..., None])], -1)
    ref = F.affine_grid(theta, [256, 1, 64, 64], align_corners=False)
    torch.testing.assert_close(_rotation_grid(angle, centre, 64), ref, rtol=0, atol=3e-7)


@pytest.mark.parametrize("k", [2, 3])
def test_box_filter_is_avg_pool_bit_for_bit(k: int) -> None:
    """The decoder's box filter gives avg_pool2d's bits, and its gradient."""
    g = torch.Generator().manual_seed(k)
    x = torch.rand(7, 2, 12 * k, 10 * k, generator=g, requires_grad=True)
    ours, ref = _box_filter(x, k), F.avg_pool2d(x, k)
    assert ours.shape == ref.shape and torch.equal(ours, ref)
    w = torch.rand(ref.shape, generator=g)
    (g_ours,), (g_ref,) = torch.autograd.grad((ours * w).sum(), x), torch.autograd.grad((ref * w).sum(), x)
    torch.testing.assert_close(g_ours, g_ref, rtol=0, atol=1e-7)


def test_strided_grid_samples_as_a_contiguous_one() -> None:
    """The grid is a view of two planes; grid_sample reads it as the same grid made contiguous."""
    g = torch.Generator().manual_seed(2)
    angle = torch.rand(64, generator=g) * 12 - 6
    centre = torch.rand(64, 2, generator=g) - 0.5
    grid = _rotation_grid(angle, centre, 64)
    assert not grid.is_contiguous()
    template = torch.rand(1, 1, 64, 64, generator=g).expand(64, 1, -1, -1)
    assert torch.equal(F.grid_sample(template, grid, align_corners=False),
                       F.grid_sample(template, grid.contiguous(), align_corners=False))


@torch.inference_mode()
def test_chunked_decoding_equals_one_batch(shipped) -> None:
    """Without gradient the exact path draws CHUNK frames at a time; per frame the same numbers."""
    dec = shipped.decoder
    q = configurations(shipped.config.q_dim, 3 * dec.CHUNK + 5)
    whole = torch.cat([dec(part) for part in q.split(len(q))])
    small = torch.cat([dec(part) for part in q.split(7)])
    torch.testing.assert_close(whole, small, rtol=0, atol=0)


@torch.inference_mode()
def test_held_out_reconstruction_is_unchanged_by_the_fast_path(shipped) -> None:
    """Pixel MSE of held-out frames through the auto-encoder: the fast path's within 1 % of the exact
    path's (the evaluation stays on the exact path; the dream uses the fast one)."""
    d = shipped.run_config.data
    data = datasets.generate(shipped.config.system, 200, 2, policy=d.policy, init=d.init, seed=10_000)
    obs = torch.from_numpy(np.ascontiguousarray(data.obs[:, 0]))
    z, history = shipped.encode_window(obs)
    truth = obs.float() / 255
    exact = (shipped.decode_window(z, history).clamp(0, 1) - truth).square().mean()
    fast = (shipped.decode_window(z, history, fast=True).clamp(0, 1) - truth).square().mean()
    assert abs(float(fast) - float(exact)) <= 0.01 * float(exact)
