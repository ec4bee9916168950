"""``lagnet demo``: the README's main job, on the first declared system's shipped model, in about a minute."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from lagnet_envs import systems
from world_model.cli.dream_gif import paired_rollout
from world_model.model.checkpoint import atomic_paths, load_pretrained
from world_model.training.evaluate import EvalConfig, evaluate, summary_lines, write_gif

__all__ = ["demo"]


def demo(out: str | os.PathLike = "demo", *, num_trajectories: int = 300) -> dict:
    """Evaluate the shipped model of the first declared system (the pendulum) and write its pictures.

    Writes ``metrics.json``, ``error_vs_step.png`` (pixel MSE per rollout step against
    copying the last observation), ``rollout.gif`` (true above predicted) and
    ``dream.gif`` (the real env beside the dream under the same random actions) and
    ``summary.json``; each atomically, and only once everything before it has succeeded.
    """
    if num_trajectories < 1:
        raise ValueError(f"num_trajectories must be >= 1, got {num_trajectories}")
    t0 = time.perf_counter()
    out = Path(out)
    system = systems.names()[0]
    model = load_pretrained(system)
    meta = model.training_meta
    print(f"shipped {system} model: preset {model.run_config.name!r}, {meta.get('epoch')} epochs")
    real, dream, _ = paired_rollout(model, steps=60, seed=0)  # before anything is written
    metrics = evaluate(model, out, config=EvalConfig(num_trajectories=num_trajectories))
    lines = summary_lines(metrics)
    with atomic_paths(out / "dream.gif", out / "summary.json") as (gif, summary):
        write_gif(gif, [real, dream], scale=6, fps=10)
        summary.write_text(json.dumps({"lines": lines}, indent=2))
    print("\n".join(lines))
    print(f"wrote {out}/metrics.json, error_vs_step.png, rollout.gif, dream.gif in {time.perf_counter() - t0:.0f} s")
    return metrics
