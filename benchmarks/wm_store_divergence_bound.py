"""Add the dream's divergence bound to checkpoints trained before training stored it.

Loads each checkpoint, computes :func:`world_model.dream.divergence.bound_record` and saves it again
with that record added to its training metadata. Everything else is kept and checked: the same
tensors (bit for bit), the same config, the same other metadata; a checkpoint with optimizer
state is refused (saving a loaded model would drop it). Used once for the shipped models:

    python benchmarks/wm_store_divergence_bound.py world_model/pretrained/*.safetensors
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from safetensors import safe_open

import world_model as wm
from world_model.dream import divergence
from world_model.model import checkpoint


def _header(path: Path) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {}), {k: f.get_tensor(k) for k in f.keys()}


def store(path: Path) -> float:
    meta, tensors = _header(path)
    if any(k.startswith("optim.") for k in tensors):
        raise SystemExit(f"{path} holds optimizer state, which re-saving a loaded model would drop; not changed")
    model = wm.load(path)
    training = dict(model.training_meta)
    training[divergence.META_KEY] = divergence.bound_record(model)
    checkpoint.save(path, model, model.run_config, training=training)
    new_meta, new_tensors = _header(path)
    assert new_tensors.keys() == tensors.keys() and all(torch.equal(new_tensors[k], tensors[k]) for k in tensors)
    assert {k: v for k, v in new_meta.items() if k != "training"} == {k: v for k, v in meta.items() if k != "training"}
    old, new = json.loads(meta["training"]), json.loads(new_meta["training"])
    others = {k: v for k, v in old.items() if k != divergence.META_KEY}  # a stale record is replaced
    assert {k: v for k, v in new.items() if k != divergence.META_KEY} == others
    again = wm.load(path)
    assert divergence.divergence_bound(again) == training[divergence.META_KEY]["value"]
    return training[divergence.META_KEY]["value"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+", type=Path)
    for path in p.parse_args().checkpoints:
        print(f"{path}: divergence bound {store(path):.6g} stored")


if __name__ == "__main__":
    main()
