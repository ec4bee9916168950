"""The CleanRL-style example runs end to end on a tiny budget (real code paths, tiny model)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "train_in_dream.py"


def _load_example():
    spec = importlib.util.spec_from_file_location("train_in_dream", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_train_in_dream_smoke(pendulum_ckpt: Path, tmp_path: Path) -> None:
    example = _load_example()
    out = tmp_path / "results.json"
    args = example.Args(checkpoint=str(pendulum_ckpt), algo="PPO", total_timesteps=128, eval_episodes=1,
                        json_out=str(out))
    results = example.main(args)
    saved = json.loads(out.read_text())
    for key in ("dream_agent_real_returns", "random_real_returns", "real_agent_real_returns"):
        assert len(results[key]) == 1 and np.isfinite(results[key][0])
        assert saved[key] == results[key]
    # A real pendulum episode lasts 200 steps with rewards in [-16.3, 0].
    assert -16.3 * 200 <= results["random_real_returns"][0] <= 0


def test_train_in_dream_is_seeded(pendulum_ckpt: Path) -> None:
    example = _load_example()
    args = example.Args(checkpoint=str(pendulum_ckpt), algo="PPO", total_timesteps=64, eval_episodes=1,
                        train_real=False)
    a, b = example.main(args), example.main(args)
    assert a["dream_agent_real_returns"] == b["dream_agent_real_returns"]
    assert a["random_real_returns"] == b["random_real_returns"]
