"""The latent-MLP baseline with *the same auto-encoder* as a trained angle model.

Copies the encoder, decoder and heads of ``--from`` into a model whose transition is the
unstructured ``z' = z + dt f(z, u)`` (``transition="mlp"``), marks the auto-encoder phase as
done, and resumes training: the baseline gets exactly the dynamics phase (same data, epochs,
batches and learning rates) that the Lagrangian model had on top of the same encodings.

    python benchmarks/wm_baseline_mlp.py --from runs/pendulum-angles/checkpoint.safetensors \
        --out runs/pendulum-angles-mlp
    lagnet evaluate runs/pendulum-angles/checkpoint.safetensors \
        --baseline runs/pendulum-angles-mlp/checkpoint.safetensors
"""

from __future__ import annotations

import argparse

import torch

import world_model as wm
from world_model.model.lagnetvip import LagNetViP
from world_model.training.run import train_after_autoencoder


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--from", dest="source", required=True, help="a trained angle-model checkpoint")
    p.add_argument("--out", required=True)
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args()
    source = wm.load(a.source)
    run = source.run_config
    tc = run.train
    if tc.warmup_epochs < 1:
        raise SystemExit("--from must come from a run with an auto-encoder phase (train.warmup_epochs >= 1)")
    config = run.replace(name=f"{run.name}-latent-mlp", model={"transition": "mlp"},
                         train={"threads": a.threads or tc.threads})
    torch.manual_seed(config.train.seed)
    model = LagNetViP(config.model, run_config=config)
    shared = {k: v for k, v in source.state_dict().items() if not k.startswith("dynamics.")}
    missing, _ = model.load_state_dict(shared, strict=False)
    assert all(k.startswith("dynamics.") for k in missing), missing
    result = train_after_autoencoder(model, source, a.out)
    print(f"latent-MLP baseline: {result.checkpoint}")


if __name__ == "__main__":
    main()
