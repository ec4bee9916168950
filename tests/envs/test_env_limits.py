"""Arguments that would hang or exhaust the machine are refused at once, with a message that says what to lower."""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import pytest

from lagnet_envs import LagVectorEnv, datasets, limits, physics


@pytest.mark.parametrize("env_id", ["LagCartPolePixel-v0", "LagCartPoleSwingup-v0", "LagPendulumPixel-v0"])
def test_substeps_are_bounded(env_id: str) -> None:
    """A billion RK4 substeps per step used to hang make/reset: refused before any integration."""
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"substeps must be an int in \[1, 1000\], got 1000000000 .*smaller dt"):
        gym.make(env_id, substeps=10**9)
    with pytest.raises(ValueError, match=r"substeps must be an int in \[1, 1000\]"):
        gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", substeps=1001)
    assert time.perf_counter() - start < 5.0
    gym.make(env_id, substeps=physics.MAX_SUBSTEPS).reset(seed=0)  # the bound itself is allowed


@pytest.mark.parametrize("kwargs", [{"size": 100_000}, {"render_size": 100_000, "render_mode": "rgb_array"}])
def test_image_sizes_are_bounded(kwargs: dict) -> None:
    """A 100,000-pixel side used to attempt a 28 GiB allocation: refused by the argument check."""
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=rf"{name} must be an int in \[8, 4096\] \(pixels\), got 100000"):
        gym.make("LagPendulumPixel-v0", **kwargs)
    with pytest.raises(ValueError, match=rf"{name} must be an int in \[8, 4096\]"):
        gym.make_vec("LagPendulumPixel-v0", num_envs=2, vectorization_mode="vector_entry_point", **kwargs)
    if name == "size":
        with pytest.raises(ValueError, match=r"size must be an int in \[8, 4096\]"):
            datasets.generate("pendulum", 2, 2, size=100_000)


def test_num_envs_is_bounded() -> None:
    """``num_envs=10**7`` used to attempt a 28 GiB allocation (and ten million generators)."""
    with pytest.raises(ValueError, match=r"num_envs must be at most 131,072 .*got 10,000,000"):
        gym.make_vec("LagPendulumPixel-v0", num_envs=10**7, vectorization_mode="vector_entry_point")
    with pytest.raises(ValueError, match=r"num_envs must be a positive int, got True"):
        LagVectorEnv("pendulum", num_envs=True)


def test_memory_is_checked_before_allocating(monkeypatch) -> None:
    """A batch or a dataset that would not fit in memory is refused before anything is allocated."""
    monkeypatch.setattr(limits, "memory_limit", lambda: 2**20)  # a 1 MiB machine
    with pytest.raises(ValueError, match=r"1,000 pixel sub-environments of 32 x 32 need about .* GiB in memory, "
                                         r"more than the 0.0 GiB .*; lower num_envs or size"):  # fmt: skip
        LagVectorEnv("pendulum", num_envs=1000, pixels=True)
    LagVectorEnv("pendulum", num_envs=100, pixels=False)  # 100 state envs fit
    with pytest.raises(ValueError, match=r"10,000 pendulum trajectories of 10 observations need about .*; lower "
                                         r"num_trajectories, horizon or size"):  # fmt: skip
        datasets.generate("pendulum", 10_000, 10)
    assert datasets.generate("pendulum", 10, 3).states.shape == (10, 3, 2)


def test_the_memory_limit_is_half_the_ram() -> None:
    assert 2**28 <= limits.memory_limit() <= 2**50
    assert datasets.dataset_bytes("pendulum", 10, 10) == 10 * (12 * 32 * 32 + 8 * 2 * 10 + 29 * 9)
    assert np.isfinite(limits.memory_limit())
