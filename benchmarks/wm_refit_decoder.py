"""Refit an angle model's coordinate decoder with another overlap rule, keeping everything else.

The encoder (so the chart), the dynamics and the heads stay bit for bit; only the decoder's
link images, pivot offsets and background are trained, on single frames of the model's own
training data and of the real environment's reset distribution (a seed the evaluation never
uses), against the frozen encoder's angles. Used for the shipped acrobot, whose decoder
summed its two links where the renderer takes the brighter (``overlap="max"``; see
docs/experiments.md).

    python benchmarks/wm_refit_decoder.py --from world_model/pretrained/acrobot.safetensors \\
        --overlap max --steps 8000 --out runs/acrobot-max.safetensors
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np
import torch

import world_model as wm
from lagnet_envs import datasets
from world_model.dream import divergence
from world_model.model.lagnetvip import LagNetViP
from world_model.training.data import TensorData
from world_model.training.refit import DecoderRefit, refit_decoder

RESET_SEED_OFFSET = 30_000  # env-reset frames: neither the training (+0) nor the evaluation (+10,000) seed


@dataclass
class Args:
    source: str
    out: str
    overlap: str = "max"
    steps: int = 8000
    batch_size: int = 256
    lr: float = 3e-4
    trajectories: int = 3000
    seed: int = 0
    dyn_weight: float = 0.0  # > 0: add the paper's L_dyn (decoded rollouts of the training sequences)
    dyn_batch: int = 32


def last_frames(data: datasets.Dataset) -> np.ndarray:
    """Every observation's newest frame, ``(N * T, H, W)`` uint8."""
    return np.ascontiguousarray(data.obs[:, :, -1]).reshape(-1, *data.obs.shape[-2:])


def refit(a: Args) -> LagNetViP:
    torch.manual_seed(a.seed)
    source = wm.load(a.source)
    if not source.angles:
        raise ValueError(f"{a.source} is not an angle model: its decoder has no links to refit")
    config = source.run_config.replace(model={"overlap": a.overlap})
    model = LagNetViP(config.model, run_config=config, training_meta=source.training_meta)
    model.load_state_dict(source.state_dict())
    d, system = config.data, config.model.system
    wide = datasets.generate(system, a.trajectories, d.horizon, policy=d.policy, init=d.init, seed=d.seed)
    frames = np.concatenate([
        last_frames(wide),
        last_frames(datasets.generate(system, a.trajectories, d.horizon, policy=d.policy, init="env",
                                      seed=d.seed + RESET_SEED_OFFSET)),
    ])
    options = DecoderRefit(steps=a.steps, batch_size=a.batch_size, lr=a.lr, seed=a.seed, dyn_weight=a.dyn_weight,
                           dyn_batch=a.dyn_batch)
    t0 = time.time()
    losses = refit_decoder(model, frames, options, sequences=TensorData(wide) if a.dyn_weight > 0 else None,
                           progress=True)
    meta = dict(model.training_meta or {})
    meta["decoder_refit"] = {"overlap": a.overlap, "steps": a.steps, "lr": a.lr, "frames": len(frames),
                             "dyn_weight": a.dyn_weight, "final_loss": losses["last"],
                             "mean_losses": {k: losses[k] for k in ("total", "recon", "dyn")},
                             "skipped": losses["skipped"], "seconds": round(time.time() - t0, 1)}
    meta[divergence.META_KEY] = divergence.bound_record(model)  # keyed by the weights, the decoder's too
    wm.save(a.out, model, config, training=meta)
    return model


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--from", dest="source", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--overlap", default=Args.overlap, choices=("sum", "max"))
    p.add_argument("--steps", type=int, default=Args.steps)
    p.add_argument("--lr", type=float, default=Args.lr)
    p.add_argument("--trajectories", type=int, default=Args.trajectories)
    p.add_argument("--dyn-weight", type=float, default=Args.dyn_weight)
    torch.set_num_threads(1)
    refit(Args(**vars(p.parse_args())))


if __name__ == "__main__":
    main()
