"""The LagNetViP loss and its ablations: each switch (-dyn, -lat, -ae) really removes its term,
and world_model.training.ablate trains and compares every variant."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import world_model as wm
from lagnet_envs import datasets
from world_model.model.config import TERMS
from world_model.model.lagnetvip import Batch, LagNetViP, Losses
from world_model.training import ablate as ablate_module
from world_model.training.ablate import VARIANTS, ablate, variant_config
from world_model.training.evaluate import HORIZONS, EvalConfig
from world_model.training.trainer import TensorData

GAMMA, REWARD_WEIGHT = 0.1, 0.1
WEIGHT = {"ae": 1.0, "dyn": 1.0, "lat": GAMMA}  # L = L_ae + L_dyn + gamma L_lat (+ heads)
# float32 model: values agree to 1e-5 relative (the decoder runs on batches of other sizes),
# gradients to 1e-4 relative + 1e-7 absolute.
VALUE_TOL = {"rtol": 1e-5, "atol": 1e-7}
GRAD_TOL = {"rtol": 1e-4, "atol": 1e-7}


@pytest.fixture
def setup(system: str) -> tuple[LagNetViP, Batch]:
    torch.manual_seed(0)
    model = LagNetViP(wm.preset(f"tiny-{system}").model)
    data = TensorData(datasets.generate(system, 6, 4, policy="random", seed=3))
    return model, data.batch(torch.arange(6))


def losses(model: LagNetViP, batch: Batch, terms: tuple[str, ...]) -> Losses:
    return model.losses(batch, terms=terms, gamma=GAMMA, reward_weight=REWARD_WEIGHT)


def grads(loss: torch.Tensor, params: list[torch.nn.Parameter]) -> list[torch.Tensor]:
    gs = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, gs, strict=True)]


@pytest.mark.parametrize("dropped", TERMS)
def test_dropped_term_is_zero_and_total_is_the_rest(setup, dropped: str) -> None:
    model, batch = setup
    kept = tuple(t for t in TERMS if t != dropped)
    with torch.no_grad():
        full, abl = losses(model, batch, TERMS), losses(model, batch, kept)
    assert float(getattr(abl, dropped)) == 0.0
    for t in kept:  # the kept terms are unchanged
        torch.testing.assert_close(getattr(abl, t), getattr(full, t), **VALUE_TOL)
    heads = REWARD_WEIGHT * (abl.reward + abl.done)
    torch.testing.assert_close(abl.total, sum(WEIGHT[t] * getattr(abl, t) for t in kept) + heads, **VALUE_TOL)
    torch.testing.assert_close(abl.total, full.total - WEIGHT[dropped] * getattr(full, dropped), **VALUE_TOL)
    assert float(getattr(full, dropped)) > 0.0  # so there was something to remove


@pytest.mark.parametrize("dropped", TERMS)
def test_dropped_term_contributes_no_gradient(setup, dropped: str) -> None:
    """For every parameter: grad L_ablated = grad L_full - w * grad L_dropped."""
    model, batch = setup
    params = list(model.parameters())
    full = losses(model, batch, TERMS)
    abl = losses(model, batch, tuple(t for t in TERMS if t != dropped))
    expected = grads(full.total - WEIGHT[dropped] * getattr(full, dropped), params)
    for g, e in zip(grads(abl.total, params), expected, strict=True):
        torch.testing.assert_close(g, e, **GRAD_TOL)


def test_without_dyn_the_decoder_never_sees_the_rollout(setup) -> None:
    """-dyn: the decoder's gradient is the auto-encoder's alone."""
    model, batch = setup
    dec = list(model.decoder.parameters())
    full, abl = losses(model, batch, TERMS), losses(model, batch, ("ae", "lat"))
    for g, e in zip(grads(abl.total, dec), grads(full.ae, dec), strict=True):
        torch.testing.assert_close(g, e, **GRAD_TOL)


def test_without_ae_the_decoder_learns_from_the_rollout_only(setup) -> None:
    """-ae: the decoder's gradient is the decoded rollout's alone."""
    model, batch = setup
    dec = list(model.decoder.parameters())
    full, abl = losses(model, batch, TERMS), losses(model, batch, ("dyn", "lat"))
    for g, e in zip(grads(abl.total, dec), grads(full.dyn, dec), strict=True):
        torch.testing.assert_close(g, e, **GRAD_TOL)


def test_without_lat_the_dynamics_learn_from_pixels_only(setup) -> None:
    """-lat: the dynamics' gradient is the decoded rollout's alone; with only ae, none at all."""
    model, batch = setup
    dyn = list(model.dynamics.parameters())
    full, abl = losses(model, batch, TERMS), losses(model, batch, ("ae", "dyn"))
    for g, e in zip(grads(abl.total, dyn), grads(full.dyn, dyn), strict=True):
        torch.testing.assert_close(g, e, **GRAD_TOL)
    for g in grads(losses(model, batch, ("ae",)).total, dyn):
        assert not g.any()


def test_without_lat_an_invisible_latent_change_leaves_the_loss_unchanged(setup, monkeypatch) -> None:
    """A latent coordinate the decoder ignores: moving the rollout along it changes L_lat only.

    With the decoder's input weights of coordinate j zeroed, images do not depend on z_j; a
    rollout shifted along j changes the full loss (through L_lat) and leaves the -lat loss
    exactly (bit for bit) the same. One step (T = 2), so that the shift does not feed back
    into later steps of the rollout.
    """
    model, batch = setup
    batch = Batch(batch.obs[:, :2], batch.actions[:, :1], batch.rewards[:, :1], batch.terminated[:, :1])
    j = model.config.latent_dim - 1
    torch.set_grad_enabled(False)  # restored below
    try:
        model.decoder.linear.weight[:, j] = 0.0
        before_full, before_abl = losses(model, batch, TERMS), losses(model, batch, ("ae", "dyn"))
        step = model.step
        shift = torch.zeros(model.config.latent_dim)
        shift[j] = 0.5
        monkeypatch.setattr(model, "step", lambda z, u: step(z, u) + shift)
        after_full, after_abl = losses(model, batch, TERMS), losses(model, batch, ("ae", "dyn"))
    finally:
        torch.set_grad_enabled(True)
    assert float(after_full.lat) > float(before_full.lat) + 1e-3
    assert float(after_full.total) != float(before_full.total)
    assert torch.equal(after_abl.total, before_abl.total)
    assert torch.equal(after_full.dyn, before_full.dyn)


# --------------------------------------------------------------------------- world_model.training.ablate


def test_variants() -> None:
    base = wm.preset("tiny-pendulum")
    assert set(VARIANTS) == {"lagnetvip", "-dyn", "-lat", "-ae", "latent-mlp"}
    for name, (terms, transition) in VARIANTS.items():
        cfg = variant_config(base, name)
        assert cfg.train.terms == terms and cfg.model.transition == transition
        assert cfg.name == f"tiny-pendulum/{name}"
        assert cfg.data == base.data and cfg.train.seed == base.train.seed  # same data, same seed
    for dropped in TERMS:
        assert dropped not in variant_config(base, f"-{dropped}").train.terms


def test_ablate_smoke(tmp_path: Path, monkeypatch) -> None:
    """All five variants on the tiny preset (1 epoch), evaluated on 6 trajectories; a rerun reuses them."""
    base = wm.preset("tiny-pendulum").replace(train={"epochs": 1})
    result = ablate(base, tmp_path, eval_config=EvalConfig(num_trajectories=6), progress=False)
    assert set(result["results"]) == {*VARIANTS, "copy-last"}
    for row in result["results"].values():
        assert len(row["per_step"]) == result["horizon"] == HORIZONS["pendulum"]
        assert all(x >= 0 for x in row["per_step"])
        assert {"in_range", "extrapolated", "all"} <= set(row)
    assert json.loads((tmp_path / "ablation.json").read_text()) == json.loads(json.dumps(result))
    table = (tmp_path / "ablation.md").read_text()
    assert all(f"| {name} |" in table for name in result["results"])
    assert (tmp_path / "ablation.png").stat().st_size > 0
    for run in ("lagnetvip", "no_dyn", "no_lat", "no_ae", "latent-mlp"):
        assert (tmp_path / run / "checkpoint.safetensors").is_file()

    def no_training(*args, **kwargs):
        raise AssertionError("a complete variant was retrained")

    monkeypatch.setattr(ablate_module, "train", no_training)
    again = ablate(base, tmp_path, eval_config=EvalConfig(num_trajectories=6), progress=False)
    assert again["results"] == result["results"]
