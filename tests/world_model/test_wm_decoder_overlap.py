"""The coordinate decoder's overlap rule: ``max`` draws overlapping links as the renderer does."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lagnet_envs import physics, render
from world_model.model.autoencoder import CoordinateDecoder
from world_model.model.config import ConfigError, ModelConfig


def test_an_unknown_overlap_is_refused() -> None:
    with pytest.raises(ConfigError, match="overlap"):
        ModelConfig(system="acrobot", coordinates="angles", latent_dim=4, overlap="min")
    with pytest.raises(ValueError, match="overlap"):
        CoordinateDecoder(2, overlap="min")


def test_max_takes_the_brighter_link_where_they_overlap() -> None:
    """Two full-brightness templates folded onto each other: the sum doubles the drawn link, max does not."""
    q = torch.tensor([[0.0, 0.0], [0.0, np.pi]])  # straight, and link 2 folded back over link 1
    for overlap, expect_peak in (("sum", 2.0), ("max", 1.0)):
        dec = CoordinateDecoder(2, overlap=overlap, supersample=1)
        with torch.no_grad():
            dec.templates.fill_(0.0)
            dec.templates[:, 8:24, 15:17] = 1.0  # the same bar for both links, symmetric about the centre
            dec.links.zero_()  # link 2 turns about the same pivot: full overlap
            peak = float(dec(q[1:]).max())
        assert peak == pytest.approx(expect_peak, abs=1e-5)


@torch.inference_mode()
def test_the_fast_path_of_a_max_decoder_is_its_exact_path() -> None:
    torch.manual_seed(0)
    dec = CoordinateDecoder(2, overlap="max")
    with torch.no_grad():
        dec.templates.add_(0.3 * torch.rand_like(dec.templates))
    q = (torch.rand(300, 2) * 2 - 1) * np.pi
    np.testing.assert_array_equal(dec(q, fast=True).numpy(), dec(q).numpy())
    np.testing.assert_allclose(dec.render_fast(q.numpy()), dec(q)[:, 0].numpy(), rtol=0, atol=0)


def test_the_renderer_takes_the_brighter_arm() -> None:
    """What ``max`` mirrors: a folded acrobot's frame is no brighter than one arm's."""
    p = physics.AcrobotParams()
    folded = physics.positions(np.array([0.3, np.pi, 0.0, 0.0]), p)
    img = render.rasterize(folded, size=32, width=0.2, extent=p.reach * 1.1)
    assert img.max() <= 255 and img.max() > 200
