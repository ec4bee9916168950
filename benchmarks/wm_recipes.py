"""Short world-model experiments: train a named recipe on a few thousand trajectories, score it
on a fixed held-out set. The numbers go to ``docs/experiments.md``.

    python benchmarks/wm_recipes.py --recipe angles-2stage --system pendulum

Each recipe is a set of overrides of a base config (the data size and seed are fixed by the
arguments, so recipes are compared on the same training and held-out data). Prints one JSON
line per run and appends it to ``--log``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from world_model.model.config import PRESETS, Config
from world_model.training import evaluate as ev
from world_model.training.run import train

#: Overrides per recipe: {"model": {...}, "train": {...}, "data": {...}}.
RECIPES: dict[str, dict] = {
    # The paper's latent (euclidean), joint loss from the start.
    "paper": {"model": {"coordinates": "euclidean"}, "train": {"epochs": 10}},
    # Angle coordinates, joint loss from the start.
    "angles-joint": {"train": {"epochs": 10, "warmup_epochs": 0}},
    # Angle coordinates: auto-encoder, then dynamics on frozen encodings (the prototype).
    "angles-2stage": {"train": {"warmup_epochs": 2, "dynamics_warmup_epochs": 6, "epochs": 8}},
    # ... then a joint fine-tune (the preset as it stands).
    "angles-3stage": {},
}


@dataclass
class Args:
    recipe: str
    system: str = "pendulum"
    n: int = 4000
    horizon: int = 10
    seed: int = 0
    eval_n: int = 200
    threads: int = 1
    out: str = "/tmp/lagnet-recipes"
    log: str = "docs/experiments.jsonl"
    set: tuple[str, ...] = ()
    resume: bool = False


def base_config(system: str) -> Config:
    return PRESETS[f"{system}-angles"]


def run(args: Args) -> dict:
    torch.set_num_threads(args.threads)
    spec = RECIPES[args.recipe]
    config = base_config(args.system)
    sections = {k: dict(v) for k, v in spec.items()}
    sections.setdefault("data", {}).update(num_trajectories=args.n, horizon=args.horizon, seed=args.seed)
    if sections.get("model", {}).get("coordinates") == "euclidean":
        paper = PRESETS[args.system]  # the shipped euclidean architecture
        sections["model"] = {**{f: getattr(paper.model, f) for f in ("latent_dim", "hidden")}, **sections["model"]}
    for item in args.set:
        key, value = item.split("=", 1)
        section, field = key.split(".")
        sections.setdefault(section, {})[field] = json.loads(value)
    config = config.replace(name=f"recipe-{args.recipe}", **sections)
    out = Path(args.out) / f"{args.system}-{args.recipe}"
    t0 = time.perf_counter()
    result = train(config, out, progress=False, resume=args.resume)
    seconds = time.perf_counter() - t0
    model = result.model
    row: dict = {"recipe": args.recipe, "system": args.system, "n": args.n, "horizon": args.horizon,
                 "set": list(args.set), "train_seconds": round(seconds, 1), "threads": args.threads}
    k = ev.HORIZONS[args.system]
    for init in ("wide", "env"):
        data = ev.eval_data(model, num_trajectories=args.eval_n, horizon=k, init=init)
        curve = ev.rollout_errors(model, data)
        copy = ev.rollout_errors(None, data)
        with torch.no_grad():  # observation 0 through the auto-encoder
            rec = model.predict(data.obs[:, 0], data.actions[:, :0])[:, 0].numpy()
        recon = float(((rec - data.obs[:, 0] / 255.0) ** 2).mean())
        r = {"recon": recon, "valid_horizon": ev.valid_horizon(curve)}
        for lo, hi in ev.WINDOWS[args.system]:
            r[f"steps_{lo}_{hi}"] = float(curve[lo - 1 : hi].mean())
            r[f"copy_{lo}_{hi}"] = float(copy[lo - 1 : hi].mean())
        if model.angles:
            r.update(ev.angle_recovery(model, data.subset(slice(0, 100))))
        else:
            r["angle_r2"] = ev.angle_r2(model, data)
        row[init] = r
    print(json.dumps(row))
    with open(args.log, "a") as f:
        f.write(json.dumps(row) + "\n")
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recipe", required=True, choices=sorted(RECIPES))
    p.add_argument("--system", default="pendulum", choices=["pendulum", "acrobot"])
    p.add_argument("--n", type=int, default=4000)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-n", type=int, default=200)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="/tmp/lagnet-recipes")
    p.add_argument("--log", default="docs/experiments.jsonl")
    p.add_argument("--set", action="append", default=[], help="section.field=JSON value")
    p.add_argument("--resume", action="store_true", help="continue the run in --out (only train.epochs may change)")
    a = p.parse_args()
    run(Args(a.recipe, a.system, a.n, a.horizon, a.seed, a.eval_n, a.threads, a.out, a.log, tuple(a.set), a.resume))


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
