"""``lagnet demo``: the README's main job, on the shipped pendulum model, in about a minute."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from world_model.checkpoint import load_pretrained
from world_model.dream_gif import dream_gif
from world_model.evaluate import EvalConfig, evaluate

__all__ = ["demo"]


def demo(out: str | os.PathLike = "demo", *, num_trajectories: int = 300) -> dict:
    """Evaluate the shipped pendulum model and write its pictures.

    Writes ``metrics.json``, ``error_vs_step.png`` (pixel MSE per rollout step against
    copying the last observation), ``rollout.gif`` (true above predicted) and
    ``dream.gif`` (the real env beside the dream under the same random actions).
    """
    t0 = time.perf_counter()
    out = Path(out)
    model = load_pretrained("pendulum")
    meta = model.training_meta
    print(f"shipped pendulum model: preset {model.run_config.name!r}, {meta.get('epoch')} epochs")
    metrics = evaluate(model, out, config=EvalConfig(num_trajectories=num_trajectories))
    dream_gif(model, out / "dream.gif", steps=60, seed=0)
    m = metrics["mse"]
    lines = [
        f"held-out trajectories: {num_trajectories}, {metrics['horizon']} steps "
        f"(trained on {metrics['train_horizon']})",
        f"pixel MSE, steps 1-{metrics['train_horizon']}: LagNetViP {m['lagnetvip']['mean_in_range']:.2e}  "
        f"copy-last {m['copy_last']['mean_in_range']:.2e}",
        f"pixel MSE, steps {metrics['train_horizon'] + 1}-{metrics['horizon']} (extrapolated): "
        f"LagNetViP {m['lagnetvip']['mean_extrapolated']:.2e}  copy-last {m['copy_last']['mean_extrapolated']:.2e}",
        f"angle R^2 of a linear map of q: {metrics['angle_r2']:.3f}",
        "energy drift of free rollouts (" + str(metrics["energy_steps"]) + " steps): "
        + ", ".join(f"{k} {v:.3f}" for k, v in metrics["energy_drift"].items()),
    ]
    print("\n".join(lines))
    print(f"wrote {out}/metrics.json, error_vs_step.png, rollout.gif, dream.gif in {time.perf_counter() - t0:.0f} s")
    (out / "summary.json").write_text(json.dumps({"lines": lines}, indent=2))
    return metrics
