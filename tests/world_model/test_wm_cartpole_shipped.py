"""The shipped cartpole model (``wm.load_pretrained("cartpole")``): a checkpoint of both tasks'
joint model that round-trips, dreams both tasks through gymnasium's and SB3's checkers, and is
read by ``evaluate`` and ``inspect``. Its accuracy is measured in docs/experiments.md, not here
(a test of it would cost minutes); these check the pipeline on the real weights."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from wm_testutil import CHECKER_WARNINGS, state_dicts_equal

import lagnet_envs  # noqa: F401  (registers the ids)
import world_model as wm
from lagnet_envs import datasets
from world_model.control import inspection
from world_model.model import checkpoint
from world_model.training.evaluate import EvalConfig, evaluate


@pytest.fixture(scope="module")
def shipped() -> wm.LagNetViP:
    return wm.load_pretrained("cartpole")


def test_the_shipped_cartpole_model_is_both_tasks_refined_joint_model(shipped) -> None:
    c = shipped.config
    assert c.system == "cartpole" and shipped.angles and shipped.tasks == ("balance", "swingup")
    assert c.overlap == "max-coverage" and c.velocity == "fitted" and c.refine >= 1
    assert shipped.run_config.data.policy == "centred"
    assert checkpoint.read_metadata(checkpoint.PRETRAINED_DIR / "cartpole.safetensors")[1]["divergence_bound"]


def test_the_shipped_cartpole_model_round_trips_through_a_checkpoint(shipped, tmp_path: Path) -> None:
    path = checkpoint.save(tmp_path / "cartpole.safetensors", shipped, shipped.run_config,
                           training=shipped.training_meta)
    loaded = wm.load(path, system="cartpole")
    assert loaded.config == shipped.config and state_dicts_equal(loaded.state_dict(), shipped.state_dict())
    data = datasets.generate("cartpole", 3, 6, policy="centred", task="swingup", seed=11)
    obs, actions = torch.from_numpy(np.ascontiguousarray(data.obs[:, 0])), torch.from_numpy(data.actions)
    with torch.no_grad():
        torch.testing.assert_close(loaded.predict(obs, actions), shipped.predict(obs, actions), rtol=0, atol=0)


@pytest.mark.filterwarnings(*CHECKER_WARNINGS)
@pytest.mark.parametrize("task", [None, "swingup"])
def test_the_shipped_cartpole_dream_passes_both_checkers(task) -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    kwargs = {} if task is None else {"task": task}
    env = gym.make("LagDream-v0", checkpoint="cartpole", **kwargs)
    assert env.unwrapped.task.name == (task or "balance")  # the default task is the balance
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(gym.make("LagDream-v0", checkpoint="cartpole", obs_type="latent", **kwargs))


def test_evaluate_and_inspect_run_on_the_shipped_cartpole(shipped, tmp_path: Path) -> None:
    metrics = evaluate(shipped, tmp_path, config=EvalConfig(num_trajectories=6, horizon=12, energy_steps=5,
                                                            batch_size=6, gif_trajectories=1))
    assert (tmp_path / "metrics.json").is_file() and metrics["horizon"] == 12
    assert "median_position_error_cm" in metrics["angle_recovery"]
    per_step = metrics["mse"]["lagnetvip"]["per_step"]
    assert len(per_step) == 12 and np.isfinite(per_step).all()
    report = inspection.physics_report(shipped, configurations=inspection.MIN_CONFIGURATIONS)
    assert report["gauge"]["joints"] == ["prismatic", "revolute"]
    assert all(np.isfinite(v) for v in report["median_relative_error"].values())
