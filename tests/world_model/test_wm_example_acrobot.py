"""The CleanRL-style acrobot example runs end to end on a tiny budget (real code paths, tiny model)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "train_acrobot_in_dream.py"
#: A real acrobot episode: -1 per step until the tip is up, at most 500 steps.
RETURN_RANGE = (-500.0, 0.0)


def _load_example():
    spec = importlib.util.spec_from_file_location("train_acrobot_in_dream", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("algo", ["DQN", "PPO"])
def test_train_acrobot_in_dream_smoke(algo: str, acrobot_ckpt: Path, tmp_path: Path) -> None:
    example = _load_example()
    out = tmp_path / "results.json"
    args = example.Args(checkpoint=str(acrobot_ckpt), algo=algo, total_timesteps=128, eval_episodes=1,
                        json_out=str(out))
    results = example.main(args)
    saved = json.loads(out.read_text())
    for key in ("dream_agent_real_returns", "random_real_returns", "real_agent_real_returns"):
        assert len(results[key]) == 1 and np.isfinite(results[key][0])
        assert RETURN_RANGE[0] <= results[key][0] <= RETURN_RANGE[1]
        assert saved[key] == results[key]
        assert saved[key.replace("_returns", "_mean")] == results[key][0]


def test_train_acrobot_in_dream_is_seeded(acrobot_ckpt: Path) -> None:
    example = _load_example()
    args = example.Args(checkpoint=str(acrobot_ckpt), total_timesteps=64, eval_episodes=1, train_real=False)
    a, b = example.main(args), example.main(args)
    assert a["dream_agent_real_returns"] == b["dream_agent_real_returns"]
    assert a["random_real_returns"] == b["random_real_returns"]


def test_train_acrobot_in_dream_refuses_other_systems(pendulum_ckpt: Path) -> None:
    example = _load_example()
    with pytest.raises(ValueError, match="needs an acrobot model"):
        example.main(example.Args(checkpoint=str(pendulum_ckpt), total_timesteps=64, eval_episodes=1))
    with pytest.raises(ValueError, match="discrete actions"):
        example.make_agent("SAC", None, 0)
