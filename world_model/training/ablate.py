"""Ablations: LagNetViP, its three loss ablations and the latent-MLP baseline, same data and seeds.

The paper shows Figures 2 and 3 qualitatively; this makes them a table of per-step pixel
errors, with a figure, all models trained on the same data with the same seed and budget.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from world_model.model.checkpoint import CheckpointError, atomic_paths, load, read_metadata
from world_model.model.config import DECODERS, TERMS, VELOCITIES, Config
from world_model.model.presets import system_model
from world_model.training.data import make_data
from world_model.training.evaluate import HORIZONS, EvalConfig, eval_data, plot_error_curves, rollout_errors
from world_model.training.run import train

__all__ = ["VARIANTS", "variants_for", "variant_config", "ablation_plan", "ablate"]

#: What :func:`ablate` does with a variant: reuse its checkpoint, resume it, or train it afresh.
REUSE, RESUME, TRAIN = "reuse", "resume", "train"

#: Variant name -> (kept loss terms, transition).
VARIANTS: dict[str, tuple[tuple[str, ...], str]] = {
    "lagnetvip": (TERMS, "lagrangian"),
    "-dyn": (("ae", "lat"), "lagrangian"),
    "-lat": (("ae", "dyn"), "lagrangian"),
    "-ae": (("dyn", "lat"), "lagrangian"),
    "latent-mlp": (TERMS, "mlp"),
}


def _angle_variants(base: Config) -> dict[str, dict[str, Any]]:
    """Variants of an angle model that switch one prior: the velocity, the decoder, or the
    coordinates themselves (the paper's euclidean latent, same data and budget)."""
    m = base.model
    out: dict[str, dict[str, Any]] = {}
    for v in VELOCITIES:
        if v != m.velocity:
            out[f"{v}-velocity"] = {"velocity": v}
    for d in DECODERS:
        if d != m.decoder:
            out[f"{d}-decoder"] = {"decoder": d}
    out["euclidean"] = {"coordinates": "euclidean", "latent_dim": system_model(m.system).latent_dim}
    return out


def variants_for(base: Config) -> tuple[str, ...]:
    """The variants :func:`ablate` trains for ``base``: the loss ablations and the latent MLP, and
    for an angle model also one per switched prior (velocity, decoder, coordinates)."""
    extra = tuple(_angle_variants(base)) if base.model.coordinates == "angles" else ()
    return tuple(VARIANTS) + extra


def variant_config(base: Config, variant: str) -> Config:
    if variant in VARIANTS:
        terms, transition = VARIANTS[variant]
        return base.replace(name=f"{base.name}/{variant}", model={"transition": transition}, train={"terms": terms})
    switches = _angle_variants(base) if base.model.coordinates == "angles" else {}
    if variant not in switches:
        raise ValueError(f"unknown variant {variant!r} of {base.name}; expected one of {variants_for(base)}")
    return base.replace(name=f"{base.name}/{variant}", model=switches[variant])


def _run_dir(out: Path, variant: str) -> Path:
    return out / {"-dyn": "no_dyn", "-lat": "no_lat", "-ae": "no_ae"}.get(variant, variant)


def ablation_plan(
    base: Config, out_dir: str | os.PathLike, *, variants: tuple[str, ...] | None = None, overwrite: bool = False
) -> dict[str, str]:
    """What :func:`ablate` will do with each variant, from the checkpoints already in ``out_dir``.

    A checkpoint is reused only if its stored config equals the variant's config and it has
    all the epochs; one with the same config but fewer epochs (interrupted, or trained for
    a smaller budget) is resumed.

    Returns:
        ``{variant: "reuse" | "resume" | "train"}``.

    Raises:
        ValueError: a variant's checkpoint was trained with another config (or cannot be
            read), and ``overwrite`` is false.
    """
    plan = {}
    for v in variants or variants_for(base):
        cfg = variant_config(base, v)
        ckpt = _run_dir(Path(out_dir), v) / "checkpoint.safetensors"
        if not ckpt.exists():
            plan[v] = TRAIN
            continue
        try:
            saved, meta = read_metadata(ckpt)
        except (CheckpointError, OSError) as e:
            saved, meta, why = None, {}, f"unreadable ({e})"
        else:
            why = f"trained with another config or budget ({saved.name}, {meta.get('epoch')} epochs)"
        done = meta.get("epoch")
        if saved == cfg and done == cfg.train.epochs:
            plan[v] = REUSE
        elif saved is not None and saved.replace(train={"epochs": cfg.train.epochs}) == cfg and (
            isinstance(done, int) and done < cfg.train.epochs
        ):
            plan[v] = RESUME  # interrupted, or asked for more epochs: train resumes exactly
        elif overwrite:
            plan[v] = TRAIN
        else:
            raise ValueError(f"{ckpt} is {why}, not the requested {cfg.name}; "
                             "use another output directory, or overwrite=True (--overwrite) to retrain it")
    return plan


def ablate(
    base: Config,
    out_dir: str | os.PathLike,
    *,
    variants: tuple[str, ...] | None = None,
    eval_config: EvalConfig | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Train every variant of ``base`` and evaluate all on the same held-out trajectories.

    Writes ``<out>/<variant>/checkpoint.safetensors``, ``ablation.json``, ``ablation.md`` and
    ``ablation.png``. A variant whose checkpoint has its config and all its epochs is not
    retrained; see :func:`ablation_plan`, which runs first (so a mismatch is refused before
    any data is generated) and whose ``overwrite`` this passes on.
    """
    eval_config = eval_config or EvalConfig()
    variants = variants or variants_for(base)
    out = Path(out_dir)
    plan = ablation_plan(base, out, variants=variants, overwrite=overwrite)
    data = make_data(base) if any(step != REUSE for step in plan.values()) else None
    models = {}
    for v in variants:
        run = _run_dir(out, v)
        if plan[v] == REUSE:
            models[v] = load(run / "checkpoint.safetensors")
        else:
            cfg = variant_config(base, v)
            models[v] = train(cfg, run, resume=plan[v] == RESUME, data=data, progress=progress).model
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
    with atomic_paths(out / "ablation.json", out / "ablation.md", out / "ablation.png") as (js, md, png):
        js.write_text(json.dumps(result, indent=2))
        md.write_text(markdown_table(result))
        plot_error_curves(png, curves, train_horizon=train_horizon, system=base.model.system)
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
