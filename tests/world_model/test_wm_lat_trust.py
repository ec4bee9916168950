"""``TrainConfig.lat_max_recon``: ``L_lat`` fits only the frames the decoder can draw from their encodings."""

from __future__ import annotations

import pytest
import torch

from lagnet_envs import datasets
from world_model.model.config import ConfigError, TrainConfig, preset
from world_model.model.lagnetvip import Batch, LagNetViP
from world_model.training.data import TensorData, batch_to


@pytest.fixture(scope="module")
def cached() -> tuple[LagNetViP, TensorData]:
    """A tiny joint model (untrained) and 6 sequences of 5 observations with their encodings cached."""
    torch.manual_seed(0)
    model = LagNetViP(preset("tiny-cartpole").model).eval()
    data = TensorData(datasets.generate("cartpole", 6, 5, policy="centred", task="swingup", seed=3),
                      tasks=model.tasks)
    data.cache_encodings(model)
    return model, data


def lat(model: LagNetViP, batch: Batch) -> torch.Tensor:
    with torch.no_grad():
        return model.codec.loss_terms(batch, step=model._rollout_step, dt=model.config.dt, terms=("lat",),
                                      freeze_encoder=True, rollout_starts=2, lat_huber=0.05)[2]


def poisoned(batch: Batch, seq: int, frame: int) -> Batch:
    """``batch`` with the cached encoding of one frame moved 0.5 m and 1 rad."""
    q, extra = batch.encoded
    q = q.clone()
    q[seq, frame] += torch.tensor([0.5, 1.0])
    return batch._replace(encoded=(q, extra))


def test_all_trusted_is_the_plain_loss(cached) -> None:
    model, data = cached
    batch = data.batch(torch.arange(len(data)))
    every = batch._replace(trusted=torch.ones(len(data), data.horizon + 2, dtype=torch.bool))
    torch.testing.assert_close(lat(model, every), lat(model, batch))


def test_an_untrusted_target_frame_counts_for_nothing(cached) -> None:
    """Moving an untrusted frame's encoding leaves ``L_lat`` unchanged; moving it when trusted does not."""
    model, data = cached
    batch = data.batch(torch.arange(len(data)))
    trusted = torch.ones(len(data), data.horizon + 2, dtype=torch.bool)
    trusted[1, 5] = False  # a target of both rollouts (from observations 0 and 1)
    masked = batch._replace(trusted=trusted)
    torch.testing.assert_close(lat(model, poisoned(masked, 1, 5)), lat(model, masked))
    assert abs(float(lat(model, poisoned(batch, 1, 5))) - float(lat(model, batch))) > 1e-3


def test_an_untrusted_start_frame_drops_its_rollouts(cached) -> None:
    """Frame 0 starts only the rollout from observation 0: with it untrusted, that sequence's loss is
    its rollout from observation 1 alone, whatever frame 0 holds."""
    model, data = cached
    batch = data.batch(torch.arange(len(data)))
    trusted = torch.ones(len(data), data.horizon + 2, dtype=torch.bool)
    trusted[0, 0] = False
    masked = batch._replace(trusted=trusted)
    torch.testing.assert_close(lat(model, poisoned(masked, 0, 0)), lat(model, masked))
    steps = model.codec._trusted_steps(trusted, 2, data.horizon - 1)  # (B, starts, K)
    assert not steps[0, 0].any() and steps[1:, 0].all()
    assert steps[:, 1, :-1].all() and not steps[:, 1, -1].any()  # the sequence ends one step earlier


def test_cache_encodings_trusts_the_frames_the_decoder_draws(cached) -> None:
    """A frame replaced by noise is drawn far worse than the median frame: untrusted; ``trust=0`` asks
    nothing; the batches (and a move to a device) carry the mask; dropping the encodings drops it."""
    model, _ = cached
    data = TensorData(datasets.generate("cartpole", 6, 5, policy="centred", task="swingup", seed=3), tasks=model.tasks)
    data.frames[2, 4] = torch.randint(0, 256, data.frames[2, 4].shape, generator=torch.Generator().manual_seed(0))
    data.cache_encodings(model)
    assert data.trusted is None and data.batch(torch.arange(2)).trusted is None
    data.cache_encodings(model, trust=3.0)
    assert data.trusted.shape == (6, 7) and not data.trusted[2, 4] and data.trusted.float().mean() > 0.5
    batch = batch_to(data.batch(torch.tensor([2, 0])), torch.device("meta"))
    assert batch.trusted.device.type == "meta" and batch.trusted.shape == (2, 7)
    data.encoded = None
    assert data.trusted is None


def test_lat_max_recon_is_checked() -> None:
    with pytest.raises(ConfigError, match="lat_max_recon"):
        TrainConfig(lat_max_recon=-1.0)
    assert TrainConfig().lat_max_recon == 0.0


def test_a_run_with_lat_max_recon_trains_its_dynamics_on_the_trusted_frames(tmp_path, monkeypatch) -> None:
    """``lagnet train`` of a tiny joint model with the option: its dynamics phase caches the mask
    (with the train split's encodings), every batch carries it, and the run's losses are finite."""
    import math

    from world_model.training import data as data_module
    from world_model.training.run import train

    seen = []
    real_batch = data_module.TensorData.batch

    def batch(self, idx):
        out = real_batch(self, idx)
        if self.encoded is not None:
            seen.append(out.trusted is not None)
        return out

    monkeypatch.setattr(data_module.TensorData, "batch", batch)
    config = preset("tiny-cartpole").replace(train={"lat_max_recon": 2.0})
    result = train(config, tmp_path / "run", progress=False)
    assert seen and all(seen)
    last = result.history[-1]
    assert last["phase"] == "dynamics" and math.isfinite(last["train_lat"]) and math.isfinite(last["test_lat"])
