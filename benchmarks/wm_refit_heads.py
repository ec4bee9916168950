"""Refit an angle model's termination (and reward) heads on data that show the task's bounds.

The encoder (so the chart), the decoder and the dynamics stay bit for bit; only the heads train, on
the frozen encoder's latents of two datasets: the model's own training data (its recipe's starts,
policy and seed) and as many trajectories from wider starts (``--starts``, the state's half-ranges),
so that every reason an episode ends appears in the data. Used for the shipped cartpole, whose data
keep the cart within 2 m of the rail's centre: its termination head never saw a cart off the rail
(2.4 m), and a DQN trained in its dream drove the real cart off it (docs/experiments.md).

    python benchmarks/wm_refit_heads.py --from world_model/pretrained/cartpole.safetensors \\
        --starts 2.7 3.1416 1 8 --out runs/cartpole-heads.safetensors

Prints the termination head's errors before and after on held-out data of both kinds (seeds the
refit does not use): the fraction of terminated transitions it calls alive (misses) and of alive
ones it calls terminated (false alarms), at the dream's threshold (logit > 0).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass

import numpy as np
import torch

import world_model as wm
from lagnet_envs import datasets
from lagnet_envs.systems import UniformStarts
from world_model.dream import divergence
from world_model.model.lagnetvip import LagNetViP
from world_model.training.data import TensorData
from world_model.training.refit import HeadRefit, head_features, refit_heads

HELD_OUT_SEED_OFFSET = 40_000  # neither the training (+0), the evaluation (+10,000) nor the decoder refit's (+30,000)
WIDE_SEED_OFFSET = 1  # the wide starts' training data: the recipe's seed + 1


@dataclass
class Args:
    source: str
    out: str
    starts: tuple[float, ...]
    heads: tuple[str, ...] = ("termination",)
    steps: int = 3000
    batch_size: int = 128
    lr: float = 1e-3
    trajectories: int = 0  # per dataset; 0: the recipe's number
    held_out: int = 1000
    seed: int = 0
    horizon: int = 0  # observations of every sequence (both kinds); 0: the recipe's
    rollout: bool = False  # the heads read the latent rollout (HeadRefit.rollout)


@torch.no_grad()
def termination_errors(model: LagNetViP, data: TensorData, rollout: bool = False) -> dict[str, list[float]]:
    """Per task: the fraction of terminated transitions the head calls alive, and of alive ones it calls
    terminated (logit > 0 is terminated, as the dream decides), and how many of each there are."""
    if data.encoded is None:
        data.cache_encodings(model)
    logits = []
    for lo in range(0, len(data), 256):
        batch = data.batch(torch.arange(lo, min(len(data), lo + 256)))
        features = head_features(model, batch, rollout=rollout)
        logits.append(model.done_head(features[:, 1:]))
    said = torch.cat(logits).reshape(-1, len(model.tasks)) > 0
    truth = data.terminated.reshape(-1, len(model.tasks)).bool()
    out: dict[str, list[float]] = {}
    for i, task in enumerate(model.tasks):
        t, s = truth[:, i], said[:, i]
        out[task] = [float((~s & t).sum() / t.sum().clamp_min(1)), float((s & ~t).sum() / (~t).sum().clamp_min(1)),
                     int(t.sum()), int((~t).sum())]
    return out


def _data(model: LagNetViP, n: int, init, seed: int, horizon: int = 0) -> datasets.Dataset:
    d = model.run_config.data
    return datasets.generate(model.config.system, n, horizon or d.horizon, policy=d.policy, init=init, task=d.task,
                             seed=seed)


def _concat(a: datasets.Dataset, b: datasets.Dataset) -> datasets.Dataset:
    fields = ("frames", "actions", "rewards", "terminated", "states")
    return datasets.Dataset(*(np.concatenate([getattr(a, f), getattr(b, f)]) for f in fields), meta=a.meta)


def refit(a: Args) -> LagNetViP:
    torch.manual_seed(a.seed)
    model = wm.load(a.source)
    if model.run_config is None:
        raise ValueError(f"{a.source} has no run config: its training data cannot be regenerated")
    d = model.run_config.data
    n = a.trajectories or d.num_trajectories
    wide = UniformStarts(tuple(a.starts))
    train = _data(model, n, d.init, d.seed, a.horizon)
    train_wide = _data(model, n, wide, d.seed + WIDE_SEED_OFFSET, a.horizon)
    held = {"recipe": TensorData(_data(model, a.held_out, d.init, d.seed + HELD_OUT_SEED_OFFSET), tasks=model.tasks),
            "wide": TensorData(_data(model, a.held_out, wide, d.seed + HELD_OUT_SEED_OFFSET + 1, a.horizon),
                               tasks=model.tasks)}
    before = {k: termination_errors(model, v, a.rollout) for k, v in held.items()}
    both = TensorData(_concat(train, train_wide), tasks=model.tasks)
    t0 = time.time()
    options = HeadRefit(heads=a.heads, steps=a.steps, batch_size=a.batch_size, lr=a.lr, seed=a.seed,
                        rollout=a.rollout)
    losses = refit_heads(model, both, options, progress=True)
    after = {k: termination_errors(model, v, a.rollout) for k, v in held.items()}
    report = {"before": before, "after": after, "losses": losses, "seconds": round(time.time() - t0, 1)}
    print(json.dumps(report, indent=1))
    meta = dict(model.training_meta or {})
    meta["head_refit"] = {"heads": list(a.heads), "starts": list(a.starts), "steps": a.steps, "lr": a.lr,
                          "rollout": a.rollout, "horizon": a.horizon or d.horizon,
                          "sequences": len(both), "held_out_errors": after, "mean_losses": losses,
                          "seconds": report["seconds"]}
    meta[divergence.META_KEY] = divergence.bound_record(model)  # keyed by the weights, the heads' too
    wm.save(a.out, model, model.run_config, training=meta)
    return model


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--from", dest="source", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--starts", type=float, nargs="+", required=True,
                   help="the wide data's half-ranges of (q..., q_dot...) (m, rad, m/s, rad/s)")
    p.add_argument("--heads", nargs="+", default=list(Args.heads), choices=("reward", "termination"))
    p.add_argument("--steps", type=int, default=Args.steps)
    p.add_argument("--lr", type=float, default=Args.lr)
    p.add_argument("--trajectories", type=int, default=Args.trajectories)
    p.add_argument("--held-out", type=int, default=Args.held_out)
    p.add_argument("--horizon", type=int, default=Args.horizon)
    p.add_argument("--rollout", action="store_true", help="the heads read the latent rollout, as in the dream")
    args = vars(p.parse_args())
    args["starts"], args["heads"] = tuple(args["starts"]), tuple(args["heads"])
    torch.set_num_threads(1)
    refit(Args(**args))


if __name__ == "__main__":
    main()
