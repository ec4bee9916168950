"""Ablations: LagNetViP, its three loss ablations and the latent-MLP baseline, same data and seeds.

The paper shows Figures 2 and 3 qualitatively; this makes them a table of per-step pixel
errors, with a figure, all models trained on the same data with the same seed and budget.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from world_model.checkpoint import load, read_metadata
from world_model.config import TERMS, Config
from world_model.evaluate import HORIZONS, EvalConfig, _plot, eval_data, rollout_errors
from world_model.train import make_data, train

__all__ = ["VARIANTS", "variant_config", "ablate"]

#: Variant name -> (kept loss terms, transition).
VARIANTS: dict[str, tuple[tuple[str, ...], str]] = {
    "lagnetvip": (TERMS, "lagrangian"),
    "-dyn": (("ae", "lat"), "lagrangian"),
    "-lat": (("ae", "dyn"), "lagrangian"),
    "-ae": (("dyn", "lat"), "lagrangian"),
    "latent-mlp": (TERMS, "mlp"),
}


def variant_config(base: Config, variant: str) -> Config:
    terms, transition = VARIANTS[variant]
    return base.replace(name=f"{base.name}/{variant}", model={"transition": transition}, train={"terms": terms})


def ablate(
    base: Config,
    out_dir: str | os.PathLike,
    *,
    variants: tuple[str, ...] = tuple(VARIANTS),
    eval_config: EvalConfig | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train every variant of ``base`` and evaluate all on the same held-out trajectories.

    Writes ``<out>/<variant>/checkpoint.safetensors``, ``ablation.json``, ``ablation.md`` and
    ``ablation.png``; a variant whose checkpoint is complete is not retrained.
    """
    eval_config = eval_config or EvalConfig()
    out = Path(out_dir)
    data = make_data(base)
    models = {}
    for v in variants:
        cfg = variant_config(base, v)
        run = out / {"-dyn": "no_dyn", "-lat": "no_lat", "-ae": "no_ae"}.get(v, v)
        ckpt = run / "checkpoint.safetensors"
        resume = ckpt.exists()
        if resume:
            _, meta = read_metadata(ckpt)
            if meta.get("epoch") == cfg.train.epochs:
                models[v] = load(ckpt)
                continue
        models[v] = train(cfg, run, resume=resume, data=data, progress=progress).model
    first = models[variants[0]]
    horizon = eval_config.horizon or HORIZONS[base.model.system]
    test = eval_data(first, num_trajectories=eval_config.num_trajectories, horizon=horizon)
    curves = {v: rollout_errors(m, test, batch_size=eval_config.batch_size) for v, m in models.items()}
    curves["copy-last"] = rollout_errors(None, test, batch_size=eval_config.batch_size)
    train_horizon = base.data.horizon - 1
    rows = {}
    for v, c in curves.items():
        rows[v] = {"in_range": float(c[:train_horizon].mean()), "all": float(c.mean()),
                   "per_step": [float(x) for x in c]}
        if horizon > train_horizon:
            rows[v]["extrapolated"] = float(c[train_horizon:].mean())
    result = {"base": base.to_dict(), "horizon": horizon, "train_horizon": train_horizon, "results": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation.json").write_text(json.dumps(result, indent=2))
    (out / "ablation.md").write_text(markdown_table(result))
    _plot(out / "ablation.png", curves, train_horizon=train_horizon, system=base.model.system)
    return result


def markdown_table(result: dict[str, Any]) -> str:
    h, th = result["horizon"], result["train_horizon"]
    cols = [f"steps 1-{th}"] + ([f"steps {th + 1}-{h}"] if h > th else []) + [f"steps 1-{h}"]
    lines = ["| model | " + " | ".join(f"pixel MSE, {c}" for c in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for name, r in result["results"].items():
        vals = [r["in_range"]] + ([r["extrapolated"]] if h > th else []) + [r["all"]]
        lines.append(f"| {name} | " + " | ".join(f"{x:.2e}" for x in vals) + " |")
    return "\n".join(lines) + "\n"
