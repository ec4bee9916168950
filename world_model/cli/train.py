"""``lagnet train``: train a preset through the one trainer (a checkpoint every epoch, resumable)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from world_model.cli.common import (
    add_device,
    apply_overrides,
    check_config,
    check_device,
    check_writable,
    int_at_least,
    preset_config,
)

HELP = "train a preset (checkpoint every epoch)"


def _preset_help() -> str:
    from world_model.model.config import PRESETS

    return f"one of {', '.join(PRESETS)} (default: the first declared system's)"


def add_arguments(t) -> None:
    t.add_argument("--preset", help=_preset_help())
    t.add_argument("--out", help="run directory (default runs/PRESET)")
    t.add_argument("--epochs", type=int_at_least(1))
    again = t.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    again.add_argument("--overwrite", action="store_true", help="replace the run in --out with a new one")
    t.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE", help="override a config field")
    add_device(t)


def _check_resume(parser: argparse.ArgumentParser, ckpt: Path, config) -> None:
    from world_model.model.checkpoint import CheckpointError, read_metadata

    if not ckpt.is_file():
        parser.error(f"--resume: no checkpoint at {ckpt} to resume; drop --resume to start a new run")
    try:
        saved, meta = read_metadata(ckpt)
    except (CheckpointError, OSError) as e:
        parser.error(f"--resume: {e}")
    if saved.replace(train={"epochs": config.train.epochs}) != config:
        diff = _config_diff(saved, config)
        parser.error(f"--resume: {ckpt} was trained with a different config ({diff}); "
                     "only --epochs may change on resume")
    done = int(meta.get("epoch", 0))
    if done > config.train.epochs:
        parser.error(f"--epochs {config.train.epochs}: the run in {ckpt.parent} already has {done} epochs")


def _config_diff(saved, wanted) -> str:
    a, b = saved.to_dict(), wanted.to_dict()
    out = [f"name {a['name']!r} vs {b['name']!r}"] if a["name"] != b["name"] else []
    for section in ("model", "data", "train"):
        for k, v in a[section].items():
            if section == "train" and k == "epochs":
                continue
            if b[section].get(k) != v:
                out.append(f"{section}.{k} {v!r} vs {b[section].get(k)!r}")
    return "; ".join(out) or "equal"


def check(args) -> None:
    from lagnet_envs import systems
    from world_model.model.config import PRESETS

    p = args.parser
    check_device(args)
    args.preset = args.preset or systems.names()[0]
    base = preset_config(p, args.preset)
    config = apply_overrides(p, base, args.set or [])
    if config.model.system != base.model.system:  # the preset's dt, latent size and data are its system's
        others = ", ".join(n for n, c in PRESETS.items() if c.model.system == config.model.system)
        p.error(f"--set model.system={config.model.system}: --preset {args.preset} is a preset of the "
                f"{base.model.system} (its dt, latent size and data are the {base.model.system}'s); "
                f"pass a preset of the {config.model.system} instead: {others}")
    if args.epochs is not None:
        config = config.replace(train={"epochs": args.epochs})
    check_config(args, config)
    out = Path(args.out or f"runs/{args.preset}")
    ckpt = out / "checkpoint.safetensors"
    if args.resume:
        _check_resume(p, ckpt, config)
    elif ckpt.exists() and not args.overwrite:
        p.error(f"--out {out} already holds a run ({ckpt}); pass --resume to continue it, "
                "--overwrite to replace it, or another --out")
    check_writable(p, "--out", out, is_dir=True)
    args.config, args.out_dir = config, out


def run(args) -> None:
    from world_model.training.run import train
    from world_model.training.trainer import TrainingDiverged

    t0 = time.perf_counter()
    try:
        result = train(args.config, args.out_dir, resume=args.resume, device=args.torch_device)
    except TrainingDiverged as e:  # its message says which checkpoint, if any, is kept
        raise SystemExit(f"lagnet train: {e}") from None
    last = result.history[-1] if result.history else {}
    print(json.dumps({"checkpoint": str(result.checkpoint), "minutes": round((time.perf_counter() - t0) / 60, 2),
                      **{k: last[k] for k in last if k.startswith("test_")}}, indent=2))
