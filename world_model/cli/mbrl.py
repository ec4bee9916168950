"""``lagnet mbrl SYSTEM``: model-based RL from no data (real episodes, model fits, agent or planner)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from world_model.cli.common import (
    add_device,
    check_device,
    check_writable,
    int_at_least,
    interrupted,
    load_model,
    registered_systems,
)

HELP = "model-based RL: real episodes, world-model fine-tuning, agent training in the dream, repeated"
#: Flags of ``lagnet mbrl`` that override :class:`world_model.mbrl.MBRLConfig` fields (all but ``system``).
_TYPES = {"int": int_at_least(0), "float": float, "str": str}


def _fields() -> list:
    from world_model.mbrl import MBRLConfig

    return [f for f in dataclasses.fields(MBRLConfig) if f.name != "system"]


def _flag(field: str) -> str:
    return {"size": "--preset", "system": "system"}.get(field, "--" + field.replace("_", "-"))


def add_arguments(r) -> None:
    from world_model.mbrl import OPTION_HELP, SIZES

    r.add_argument("system", choices=registered_systems())
    r.add_argument("--preset", choices=SIZES, default="default",
                   help="option sizes: default (2,000 real steps on the pendulum) or tiny (tests); "
                        "flags below override them")
    for f in _fields():
        flag = _flag(f.name)
        text = f"{OPTION_HELP[f.name]} (default: the --preset's)"
        if f.type == "bool":
            r.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            r.add_argument(flag, type=_TYPES[f.type], default=None, help=text)
    r.add_argument("--out", help="run directory (default runs/mbrl-SYSTEM)")
    again = r.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help="continue the run in --out exactly (--iterations may grow)")
    again.add_argument("--overwrite", action="store_true", help="replace the run in --out with a new one")
    add_device(r)


def check(args) -> None:
    from world_model.mbrl import (
        MBRLConfigError,
        RunDirectoryError,
        check_not_in_use,
        check_planner,
        check_resumable,
        check_start,
        default_config,
        sync_outputs,
    )

    p = args.parser
    check_device(args)
    overrides = {f.name: getattr(args, f.name) for f in _fields() if getattr(args, f.name) is not None}
    try:
        config = default_config(args.system, args.preset, **overrides)
    except MBRLConfigError as e:
        p.error(f"{_flag(e.field)}: {str(e).partition(': ')[2]}")
    if config.checkpoint:
        model = load_model(p, "--checkpoint", config.checkpoint)
        if model.config.system != args.system:
            p.error(f"--checkpoint {config.checkpoint} is a model of the {model.config.system}, not of the "
                    f"{args.system}")
    try:
        check_planner(config)  # as lagnet plan: a controller that does not fit is refused before any work
    except MBRLConfigError as e:
        p.error(f"{_flag(e.field)}: {str(e).partition(': ')[2]}")
    out = Path(args.out or f"runs/mbrl-{args.system}")
    if out.is_dir():
        try:
            check_not_in_use(out)
        except RunDirectoryError as e:
            p.error(f"--out: {e}")
    if args.resume:
        try:
            if (out / "state.json").is_file():
                sync_outputs(out)  # the committed iteration's outputs, whatever an interruption left
            check_resumable(out, config)
        except (OSError, ValueError, KeyError, TypeError) as e:
            p.error(f"--resume: {e}")
    elif (out / "state.json").exists() and not args.overwrite:
        p.error(f"--out {out} already holds an mbrl run; pass --resume to continue it, --overwrite to replace it, "
                "or another --out")
    check_writable(p, "--out", out, is_dir=True)
    if not args.resume:
        try:  # a directory of other files, or links where the run writes
            check_start(out, config, resume=False, overwrite=args.overwrite)
        except RunDirectoryError as e:
            p.error(f"--out: {e}")
    args.config, args.out_dir = config, out


def run(args) -> None:
    from world_model.mbrl import RunDirectoryError
    from world_model.mbrl import run as run_loop
    from world_model.training.trainer import TrainingDiverged

    t0 = time.perf_counter()
    try:
        result = run_loop(args.config, args.out_dir, resume=args.resume, overwrite=args.overwrite,
                          device=args.torch_device)
    except TrainingDiverged as e:
        raise SystemExit(f"lagnet mbrl: {e}") from None
    except RunDirectoryError as e:  # a file of the run that cannot be used, or another process in --out
        args.parser.error(f"--out {args.out_dir}: {e}")
    except KeyboardInterrupt:  # one line, no traceback; what was committed is kept
        interrupted("mbrl", f"{args.out_dir} keeps its last committed iteration (--resume continues it)")
    last = result.history[-1]
    agent = None if result.agent_path is None else str(result.agent_path)
    print(json.dumps({"out": str(result.out), "model": str(result.model_path), "agent": agent,
                      "minutes": round((time.perf_counter() - t0) / 60, 2),
                      **{k: None if last[k] != last[k] else last[k]  # NaN (no held-out episodes): null
                         for k in ("iteration", "real_steps", "collect_return", "eval_return")}},
                     indent=2))
    outputs = ["mbrl.csv", "mbrl.png", "timings.csv", "state.json", "model.safetensors"]
    print(f"wrote {result.out}/{', '.join(outputs + ([] if agent is None else ['agent.safetensors']))}")
