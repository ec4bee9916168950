"""LagNet (state space): true-state rollouts, trained with the mean absolute error."""

from __future__ import annotations

import pytest
import torch

from lagnet_envs import datasets
from world_model.model.lagnet_state import StateSpaceConfig, state_mae, train_state_space


@pytest.mark.parametrize("system", ["pendulum", "acrobot"])
def test_training_reduces_state_error(system: str) -> None:
    """160 steps on 640 trajectories cut the untrained network's rollout MAE by at least 1.6x."""
    data = datasets.generate(system, 800, 4, policy="random", init="env" if system == "acrobot" else "wide", seed=0)
    train, test = data.split(0.2)
    cfg = StateSpaceConfig(hidden=32, epochs=16, lr=3e-3)
    untrained, _ = train_state_space(train, StateSpaceConfig(hidden=32, epochs=0))
    before = state_mae(untrained, test, method="euler")
    dyn, history = train_state_space(train, cfg, test=test)
    assert len(history) == 16
    assert history[-1]["test_mae"] < before / 1.6
    assert history[-1]["test_mae"] == pytest.approx(state_mae(dyn, test, method="euler"))


def test_state_space_training_is_seeded() -> None:
    data = datasets.generate("pendulum", 128, 3, policy="random", seed=1)
    cfg = StateSpaceConfig(hidden=16, epochs=2)
    a, _ = train_state_space(data, cfg)
    b, _ = train_state_space(data, cfg)
    for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        assert torch.equal(x, y)
