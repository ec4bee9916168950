"""Continue an angle model's dynamics phase with a longer schedule, keeping its auto-encoder.

Writes a run whose config is ``--from``'s with ``train.dynamics_warmup_epochs`` (and
``epochs``) set to the new length, whose history keeps the auto-encoder epochs, and whose
dynamics start from ``--from``'s trained ones (not afresh); then trains the dynamics phase
from its start with the new cosine schedule. Used for the shipped acrobot, whose first
16-epoch dynamics phase was still underfitting (see docs/experiments.md).

    python benchmarks/wm_continue_dynamics.py --from runs/acrobot-angles/checkpoint.safetensors \\
        --dynamics-epochs 60 --out runs/acrobot-angles-long
"""

from __future__ import annotations

import argparse

import world_model as wm
from world_model.model.lagnetvip import LagNetViP
from world_model.training.run import train_after_autoencoder


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--from", dest="source", required=True)
    p.add_argument("--dynamics-epochs", type=int, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args()
    source = wm.load(a.source)
    tc = source.run_config.train
    config = source.run_config.replace(train={
        "dynamics_warmup_epochs": a.dynamics_epochs, "epochs": tc.warmup_epochs + a.dynamics_epochs,
        "threads": a.threads or tc.threads})
    model = LagNetViP(config.model, run_config=config)
    model.load_state_dict(source.state_dict())
    result = train_after_autoencoder(model, source, a.out)
    print(f"continued: {result.checkpoint}")


if __name__ == "__main__":
    main()
