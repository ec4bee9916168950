"""The ``lagnet`` command line: generate, train, evaluate, ablate, dream, demo, bench, mbrl, plan, inspect.

Every argument is checked before any work starts (no data generated, no epoch trained):
a bad value is a usage error, exit status 2, with a message naming the argument, as
argparse reports its own errors.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
import types
import typing
from pathlib import Path
from typing import Any

__all__ = ["main", "build_parser", "UsageError"]

SYSTEMS = ("pendulum", "acrobot")
#: What ``lagnet --help`` tells a user (the module docstring is for developers).
DESCRIPTION = (
    "LagNetViP world models of pixel pendulum and acrobot environments: generate datasets, train and "
    "evaluate models, compare ablations, watch and benchmark the learned dream, run model-based RL, control "
    "the real envs with the learned physics (plan), and compare it with the true physics (inspect). "
    "'lagnet COMMAND --help' lists a command's options. A bad option exits with status 2 before any work starts."
)


class UsageError(SystemExit):
    """A bad command line: exits with status 2; ``str()`` is the message (also printed to stderr)."""

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


class _Parser(argparse.ArgumentParser):
    """argparse's usage errors (and ours, through :meth:`error`) as :class:`UsageError`."""

    def error(self, message: str) -> typing.NoReturn:
        self.print_usage(sys.stderr)
        text = f"{self.prog}: error: {message}"
        print(text, file=sys.stderr)
        raise UsageError(text)


# --------------------------------------------------------------------------- argument types


def _int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    return parse


def _thread_count(text: str) -> int:
    from world_model.threads import available_cores

    value = _int_at_least(1)(text)
    cores = available_cores()
    if value > cores:
        raise argparse.ArgumentTypeError(f"{value} threads on the {cores} cores this process may use would "
                                         f"only wait for each other; give at most {cores}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


# --------------------------------------------------------------------------- --set overrides


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


#: Whether a parsed JSON value fits a scalar field type (bools are not ints here).
_FITS = {
    bool: lambda v: isinstance(v, bool),
    int: lambda v: isinstance(v, int) and not isinstance(v, bool),
    str: lambda v: isinstance(v, str),
    type(None): lambda v: v is None,
}


def _type_name(hint: Any) -> str:
    return "null" if hint is type(None) else getattr(hint, "__name__", str(hint))


def _typed_float(value: Any) -> float:
    if isinstance(value, str):
        try:
            value = float(value)  # so that nan / inf are named as such below
        except ValueError:
            pass
    if not (isinstance(value, (int, float)) and not isinstance(value, bool)):
        raise TypeError(f"expected float, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"must be a finite number, got {value}")
    return float(value)


def _typed(hint: Any, value: Any) -> Any:
    """``value`` as the dataclass field type ``hint`` says, or ``TypeError`` / ``ValueError``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        for option in args:
            try:
                return _typed(option, value)
            except TypeError:
                continue
        raise TypeError(f"expected {' or '.join(map(_type_name, args))}, got {value!r}")
    if origin is tuple and isinstance(value, list):
        return tuple(_typed(args[0], v) for v in value)
    if hint is float:
        return _typed_float(value)
    fits = _FITS.get(hint)
    if fits is None and origin is not tuple:  # a field type this parser does not know: the config checks it
        return value
    if fits is not None and fits(value):
        return value
    raise TypeError(f"expected {_type_name(hint)}, got {value!r}")


def _apply_overrides(parser: argparse.ArgumentParser, config, overrides: list[str]):
    """``section.field=value`` overrides, e.g. ``train.epochs=5`` or ``model.integrator=rk4``.

    Values are JSON (a bare word is a string) and must have the field's declared type; the
    config types check the ranges (:class:`world_model.model.config.ConfigError` names the field).
    """
    from world_model.model.config import ConfigError

    for item in overrides:
        key, sep, text = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot or section not in ("model", "data", "train"):
            parser.error(f"--set expects section.field=value with section model/data/train, got {item!r}")
        kind = type(getattr(config, section))
        hints = typing.get_type_hints(kind)
        if name not in hints:
            parser.error(f"--set {item}: unknown {kind.__name__} field {name!r}; fields: {', '.join(hints)}")
        try:
            value = _typed(hints[name], _parse_value(text))
            config = config.replace(**{section: {name: value}})
        except ConfigError as e:
            parser.error(f"--set {item}: {e}")
        except (TypeError, ValueError) as e:
            parser.error(f"--set {item}: {kind.__name__}.{name}: {e}")
    return config


def _memory_limit() -> int:
    """The most a dataset or report may take in memory (lagnet_envs.limits; imported when needed,
    so that ``lagnet --help`` stays fast)."""
    from lagnet_envs.limits import memory_limit

    return memory_limit()


def _gib(nbytes: float) -> str:
    from lagnet_envs.limits import gib

    return gib(nbytes)


def dataset_bytes(system: str, num_trajectories: int, horizon: int, *, size: int = 32) -> int:
    """What generating the dataset holds at once: :func:`lagnet_envs.datasets.dataset_bytes`."""
    from lagnet_envs.datasets import dataset_bytes as nbytes

    return nbytes(system, num_trajectories, horizon, size=size)


def _check_dataset_size(parser: argparse.ArgumentParser, system: str, n: int, t: int, *, flags: str) -> None:
    """Refuse a dataset that cannot fit in memory before generating any of it (``flags`` name the sizes)."""
    need, limit = dataset_bytes(system, n, t), _memory_limit()
    if need > limit:
        parser.error(f"{flags}: {n:,} {system} trajectories of {t:,} observations need about {_gib(need)} in "
                     f"memory, more than the {_gib(limit)} (half of this machine's RAM) a dataset may take; "
                     "lower them")


def _check_config(parser: argparse.ArgumentParser, config) -> None:
    """What the trainer would refuse only after starting: a split without one batch or one test
    trajectory (the config types check each value), or data that do not fit in memory."""
    from world_model.model.config import ConfigError

    try:
        config.check_trainable()
    except ConfigError as e:
        parser.error(f"--set {e.field}: {e}")
    d = config.data
    _check_dataset_size(parser, config.model.system, d.num_trajectories, d.horizon,
                        flags=f"data.num_trajectories={d.num_trajectories}, data.horizon={d.horizon}")


def _preset(parser: argparse.ArgumentParser, name: str):
    from world_model.model.config import preset

    try:
        return preset(name)
    except ValueError as e:
        parser.error(f"--preset: {e}")


# --------------------------------------------------------------------------- paths and models


def _check_writable(parser: argparse.ArgumentParser, flag: str, path: Path, *, is_dir: bool) -> None:
    """``path`` can be written: a directory (``is_dir``) or a file, in a directory we can write to.

    Checked with a probe file in the nearest existing ancestor, so nothing is created here.
    """
    if path.exists() and path.is_dir() != is_dir:
        kind = "is a directory; give a file name" if path.is_dir() else "exists and is not a directory"
        parser.error(f"{flag} {path}: {kind}")
    base = path if is_dir else path.parent
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        parser.error(f"{flag} {path}: {base} is not a directory")
    try:
        with tempfile.TemporaryFile(dir=base):
            pass
    except OSError as e:
        parser.error(f"{flag} {path}: cannot write in {base} ({e.strerror or e})")


def _model(parser: argparse.ArgumentParser, flag: str, name_or_path: str):
    from world_model.model.checkpoint import CheckpointError, resolve_model

    try:
        return resolve_model(name_or_path)
    except (FileNotFoundError, CheckpointError) as e:
        parser.error(f"{flag}: {e}")


# --------------------------------------------------------------------------- generate


def check_generate(args) -> None:
    from lagnet_envs.datasets import DEFAULT_SIZES

    n, t = (given or default for given, default in zip((args.num_trajectories, args.horizon),
                                                         DEFAULT_SIZES[args.system], strict=True))
    _check_dataset_size(args.parser, args.system, n, t, flags=f"--num-trajectories {n} --horizon {t}")
    out = Path(args.out or f"data/{args.system}-{args.policy}-{args.seed}.npz")
    if out.is_dir():
        args.parser.error(f"--out {out}: is a directory; give a file name such as {out / 'data.npz'}")
    args.out_path = out if out.suffix == ".npz" else out.with_suffix(".npz")
    _check_writable(args.parser, "--out", args.out_path, is_dir=False)


def cmd_generate(args) -> None:
    from lagnet_envs import datasets
    from world_model.training.evaluate import save_frames_png

    t0 = time.perf_counter()
    data = datasets.generate(args.system, args.num_trajectories, args.horizon, policy=args.policy,
                             init=args.init, seed=args.seed, progress=True)
    path = data.save(args.out_path)
    print(f"wrote {path}: obs {data.obs.shape} in {time.perf_counter() - t0:.1f} s")
    png = path.with_suffix(".png")
    save_frames_png(png, data.frames[: min(6, len(data)), : min(10, data.frames.shape[1])])
    print(f"wrote {png}")


# --------------------------------------------------------------------------- train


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


def check_train(args) -> None:
    from world_model.model.config import PRESETS

    p = args.parser
    base = _preset(p, args.preset)
    config = _apply_overrides(p, base, args.set or [])
    if config.model.system != base.model.system:  # the preset's dt, latent size and data are its system's
        others = ", ".join(n for n, c in PRESETS.items() if c.model.system == config.model.system)
        p.error(f"--set model.system={config.model.system}: --preset {args.preset} is a preset of the "
                f"{base.model.system} (its dt, latent size and data are the {base.model.system}'s); "
                f"pass a preset of the {config.model.system} instead: {others}")
    if args.epochs is not None:
        config = config.replace(train={"epochs": args.epochs})
    _check_config(p, config)
    out = Path(args.out or f"runs/{args.preset}")
    ckpt = out / "checkpoint.safetensors"
    if args.resume:
        _check_resume(p, ckpt, config)
    elif ckpt.exists() and not args.overwrite:
        p.error(f"--out {out} already holds a run ({ckpt}); pass --resume to continue it, "
                "--overwrite to replace it, or another --out")
    _check_writable(p, "--out", out, is_dir=True)
    args.config, args.out_dir = config, out


def cmd_train(args) -> None:
    from world_model.training.trainer import TrainingDiverged, train

    t0 = time.perf_counter()
    try:
        result = train(args.config, args.out_dir, resume=args.resume)
    except TrainingDiverged as e:  # its message says which checkpoint, if any, is kept
        raise SystemExit(f"lagnet train: {e}") from None
    last = result.history[-1] if result.history else {}
    print(json.dumps({"checkpoint": str(result.checkpoint), "minutes": round((time.perf_counter() - t0) / 60, 2),
                      **{k: last[k] for k in last if k.startswith("test_")}}, indent=2))


# --------------------------------------------------------------------------- evaluate


def check_evaluate(args) -> None:
    p = args.parser
    model = _model(p, "checkpoint", args.checkpoint)
    system = model.config.system
    args.baselines = {}
    if args.baseline:
        base = _model(p, "--baseline", args.baseline)
        if base.config.system != system:
            p.error(f"--baseline {args.baseline} is a model of the {base.config.system}, but checkpoint "
                    f"{args.checkpoint} is of the {system}; pass a {system} baseline")
        if base.config.transition != "mlp":
            p.error(f"--baseline {args.baseline} has a {base.config.transition!r} transition, not a latent MLP "
                    "(its results would be labelled latent_mlp); train one with --set model.transition=mlp")
        args.baselines = {"latent_mlp": base}
    args.model = model
    args.out_dir = Path(args.out or f"eval/{system}")
    _check_writable(p, "--out", args.out_dir, is_dir=True)


def cmd_evaluate(args) -> None:
    from world_model.training.evaluate import EvalConfig, evaluate, summary_lines

    out = args.out_dir
    metrics = evaluate(args.model, out, config=EvalConfig(num_trajectories=args.num_trajectories),
                       baselines=args.baselines)
    print("\n".join(summary_lines(metrics)))
    print(f"wrote {out}/metrics.json, error_vs_step.png, rollout.gif")


# --------------------------------------------------------------------------- ablate


def check_ablate(args) -> None:
    from world_model.training.ablate import ablation_plan

    p = args.parser
    base = _preset(p, args.preset or f"{args.system}-angles")
    if base.model.system != args.system:
        p.error(f"--preset {args.preset} is a preset of the {base.model.system}, but the ablation is of the "
                f"{args.system}; pass a {args.system} preset")
    base = base.replace(name=f"ablate-{args.system}", data={"num_trajectories": args.num_trajectories},
                        train={"epochs": args.epochs})
    base = _apply_overrides(p, base, args.set or [])
    if base.model.system != args.system:
        p.error(f"--set model.system={base.model.system}: the ablation is of the {args.system}")
    _check_config(p, base)
    out = Path(args.out or f"runs/ablate-{args.system}")
    try:
        ablation_plan(base, out, overwrite=args.overwrite)
    except ValueError as e:
        p.error(f"--out {out}: {e}")
    _check_writable(p, "--out", out, is_dir=True)
    args.base, args.out_dir = base, out


def cmd_ablate(args) -> None:
    from world_model.training.ablate import ablate
    from world_model.training.evaluate import EvalConfig

    out = args.out_dir
    ablate(args.base, out, eval_config=EvalConfig(num_trajectories=args.eval_trajectories),
           overwrite=args.overwrite)
    print((out / "ablation.md").read_text())
    print(f"wrote {out}/ablation.json, ablation.md, ablation.png")


# --------------------------------------------------------------------------- dream, demo, bench


def check_dream(args) -> None:
    args.model = _model(args.parser, "--checkpoint", args.checkpoint)
    out = Path(args.out)
    if out.suffix.lower() != ".gif":
        args.parser.error(f"--out {out}: the dream is written as a GIF; give a name ending in .gif")
    _check_writable(args.parser, "--out", out, is_dir=False)


def cmd_dream(args) -> None:
    from world_model.cli.dream_gif import dream_gif

    path = dream_gif(args.model, args.out, steps=args.steps, seed=args.seed)
    print(f"wrote {path}")


def check_demo(args) -> None:
    _check_writable(args.parser, "--out", Path(args.out), is_dir=True)


def cmd_demo(args) -> None:
    from world_model.cli.demo import demo

    demo(args.out, num_trajectories=args.num_trajectories)


BENCHES = ("train", "eval", "dream")


def check_bench(args) -> None:
    unknown = sorted(set(args.what) - set(BENCHES))
    if unknown:
        args.parser.error(f"what: unknown measurement(s) {unknown}; choose from {', '.join(BENCHES)}")


def cmd_bench(args) -> None:
    from world_model.cli.bench import run

    run(args.what or list(BENCHES), seconds=args.seconds)


# --------------------------------------------------------------------------- mbrl

#: Flags of ``lagnet mbrl`` that override :class:`world_model.mbrl.MBRLConfig` fields (all but ``system``).
_MBRL_TYPES = {"int": _int_at_least(0), "float": float, "str": str}


def _mbrl_fields() -> list:
    import dataclasses

    from world_model.mbrl import MBRLConfig

    return [f for f in dataclasses.fields(MBRLConfig) if f.name != "system"]


def _mbrl_flag(field: str) -> str:
    return {"size": "--preset", "system": "system"}.get(field, "--" + field.replace("_", "-"))


def check_mbrl(args) -> None:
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
    overrides = {f.name: getattr(args, f.name) for f in _mbrl_fields() if getattr(args, f.name) is not None}
    try:
        config = default_config(args.system, args.preset, **overrides)
    except MBRLConfigError as e:
        p.error(f"{_mbrl_flag(e.field)}: {str(e).partition(': ')[2]}")
    if config.checkpoint:
        model = _model(p, "--checkpoint", config.checkpoint)
        if model.config.system != args.system:
            p.error(f"--checkpoint {config.checkpoint} is a model of the {model.config.system}, not of the "
                    f"{args.system}")
    try:
        check_planner(config)  # as lagnet plan: a controller that does not fit is refused before any work
    except MBRLConfigError as e:
        p.error(f"{_mbrl_flag(e.field)}: {str(e).partition(': ')[2]}")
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
    _check_writable(p, "--out", out, is_dir=True)
    if not args.resume:
        try:  # a directory of other files, or links where the run writes
            check_start(out, config, resume=False, overwrite=args.overwrite)
        except RunDirectoryError as e:
            p.error(f"--out: {e}")
    args.config, args.out_dir = config, out


def cmd_mbrl(args) -> None:
    from world_model.mbrl import RunDirectoryError, run
    from world_model.training.trainer import TrainingDiverged

    t0 = time.perf_counter()
    try:
        result = run(args.config, args.out_dir, resume=args.resume, overwrite=args.overwrite)
    except TrainingDiverged as e:
        raise SystemExit(f"lagnet mbrl: {e}") from None
    except RunDirectoryError as e:  # a file of the run that cannot be used, or another process in --out
        args.parser.error(f"--out {args.out_dir}: {e}")
    except KeyboardInterrupt:  # one line, no traceback; what was committed is kept
        _interrupted("mbrl", f"{args.out_dir} keeps its last committed iteration (--resume continues it)")
    last = result.history[-1]
    agent = None if result.agent_path is None else str(result.agent_path)
    print(json.dumps({"out": str(result.out), "model": str(result.model_path), "agent": agent,
                      "minutes": round((time.perf_counter() - t0) / 60, 2),
                      **{k: None if last[k] != last[k] else last[k]  # NaN (no held-out episodes): null
                         for k in ("iteration", "real_steps", "collect_return", "eval_return")}},
                     indent=2))
    outputs = ["mbrl.csv", "mbrl.png", "timings.csv", "state.json", "model.safetensors"]
    print(f"wrote {result.out}/{', '.join(outputs + ([] if agent is None else ['agent.safetensors']))}")


def _add_mbrl(sub) -> None:
    from world_model.mbrl import OPTION_HELP, SIZES

    r = _command(sub, "mbrl", cmd_mbrl, check_mbrl,
                 help="model-based RL: real episodes, world-model fine-tuning, agent training in the dream, repeated")
    r.add_argument("system", choices=SYSTEMS)
    r.add_argument("--preset", choices=SIZES, default="default",
                   help="option sizes: default (at most 5,000 real steps on the pendulum) or tiny (tests); "
                        "flags below override them")
    for f in _mbrl_fields():
        flag = _mbrl_flag(f.name)
        text = f"{OPTION_HELP[f.name]} (default: the --preset's)"
        if f.type == "bool":
            r.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            r.add_argument(flag, type=_MBRL_TYPES[f.type], default=None, help=text)
    r.add_argument("--out", help="run directory (default runs/mbrl-SYSTEM)")
    again = r.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help="continue the run in --out exactly (--iterations may grow)")
    again.add_argument("--overwrite", action="store_true", help="replace the run in --out with a new one")


# --------------------------------------------------------------------------- plan, inspect


def _system_model(parser: argparse.ArgumentParser, system: str, checkpoint: str | None):
    """The checkpoint (default: the shipped model of ``system``), checked to be of ``system``."""
    model = _model(parser, "--checkpoint", checkpoint or system)
    if model.config.system != system:
        parser.error(f"--checkpoint {checkpoint} is a model of the {model.config.system}, not of the {system}")
    return model


def _check_device(parser: argparse.ArgumentParser, name: str) -> None:
    from world_model.device import resolve_device

    try:
        resolve_device(name)
    except ValueError as e:
        parser.error(f"--device: {e}")


def check_plan(args) -> None:
    from world_model.control.controllers import CONTROLLERS, default_controller
    from world_model.control.plan import MAX_SEED, PlanOutputError, check_outputs
    from world_model.model.heads import task_name

    p = args.parser
    try:
        args.task = task_name(args.system, args.task)
    except ValueError as e:
        p.error(f"--task: {e}")
    name = args.controller or default_controller(args.system, args.task)
    if name not in CONTROLLERS:
        p.error(f"--controller: unknown {name!r}; choose from {', '.join(sorted(CONTROLLERS))}")
    if args.seed + args.episodes - 1 > MAX_SEED:
        p.error(f"--seed {args.seed} --episodes {args.episodes}: episode i is seeded SEED + i, and the last seed "
                f"{args.seed + args.episodes - 1} is beyond the largest, 2**63 - 1; lower them")
    args.out_dir = Path(args.out or f"plan/{args.system}-{args.task}-{name}")
    try:
        check_outputs(args.out_dir, overwrite=args.overwrite)
    except PlanOutputError as e:
        p.error(f"--out: {e}")
    _check_writable(p, "--out", args.out_dir, is_dir=True)
    _check_device(p, args.device)
    model = _system_model(p, args.system, args.checkpoint)
    try:
        from world_model.control.controllers import make_controller

        make_controller(name, model, task=args.task)  # it refuses a model it cannot use (e.g. no Lagrangian)
    except (TypeError, ValueError) as e:
        p.error(f"--controller {name}: {e}")
    args.model, args.controller_name = model, name


def cmd_plan(args) -> None:
    import torch

    from world_model.control.plan import PlanOptions, run

    torch.set_num_threads(args.threads)
    options = PlanOptions(system=args.system, task=args.task, checkpoint=args.checkpoint or "",
                          controller=args.controller_name,
                          episodes=args.episodes, seed=args.seed, gif=not args.no_gif, device=args.device)
    try:
        result = run(options, args.out_dir, model=args.model, overwrite=args.overwrite)
    except KeyboardInterrupt:
        _interrupted("plan", f"{args.out_dir} holds no output of this run (an earlier run's are as they were)")
    print(json.dumps({k: result[k] for k in ("controller", "mean", "std", "ci95", "ms_per_action")}, indent=2))
    print(f"wrote {args.out_dir}/plan.json" + ("" if args.no_gif else ", plan.gif"))


def _interrupted(command: str, what: str) -> typing.NoReturn:
    """A SIGINT (Ctrl-C): one line on stderr, exit status 130 (128 + SIGINT), as a shell reports it."""
    print(f"lagnet {command}: interrupted; {what}", file=sys.stderr)
    raise SystemExit(130)


def check_inspect(args) -> None:
    from world_model.control.inspection import MIN_CONFIGURATIONS, memory_bytes

    p = args.parser
    n = args.configurations
    if n < MIN_CONFIGURATIONS:
        p.error(f"--configurations: must be >= {MIN_CONFIGURATIONS} (the gauge and the error percentiles are "
                f"fitted over them), got {n}")
    need, limit = memory_bytes(args.system, n), _memory_limit()
    if need > limit:
        p.error(f"--configurations {n:,}: the report needs about {_gib(need)} in memory, more than the "
                f"{_gib(limit)} (half of this machine's RAM) it may take; lower it")
    model = _system_model(p, args.system, args.checkpoint)
    if model.config.coordinates != "angles" or model.config.transition != "lagrangian":
        p.error(f"--checkpoint {args.checkpoint}: inspect needs a Lagrangian angle model "
                f"(coordinates={model.config.coordinates!r}, transition={model.config.transition!r})")
    args.out_dir = Path(args.out)
    _check_writable(p, "--out", args.out_dir, is_dir=True)
    args.model = model


def cmd_inspect(args) -> None:
    from world_model.control.inspection import inspect

    report = inspect(args.model, args.out_dir, configurations=args.configurations, seed=args.seed)
    err = report["median_relative_error"]
    print(json.dumps({"scale": report["scale"], "median_relative_error": err,
                      "own_scale_over_common": report["own_scale_over_common"], "gauge": report["gauge"]}, indent=2))
    for warning in report["warnings"]:
        print(f"lagnet inspect: warning: {warning}", file=sys.stderr)
    print(f"wrote {args.out_dir}/inspect.json, inspect.png")


def _registered_systems():
    """The systems ``plan`` and ``inspect`` take: every declared system (the registry, read when parsing)."""
    from lagnet_envs import systems

    return systems.LiveTuple(systems.names)


def _add_control(sub) -> None:
    count, seed = _int_at_least(1), _int_at_least(0)
    r = _command(sub, "plan", cmd_plan, check_plan,
                 help="control the real pixel env with the model's physics (planners, energy control); no training")
    r.add_argument("system", choices=_registered_systems())
    r.add_argument("--task", help="the task of SYSTEM (the cartpole: balance or swingup; default: its first)")
    r.add_argument("--checkpoint", help="a model path (default: the shipped model of SYSTEM)")
    r.add_argument("--controller", help="dp, mppi, mppi-energy, mppi-prior, shooting, shooting-energy, cem, "
                                        "cem-energy, lqr or energy (default: the best measured for SYSTEM's task; "
                                        "dp computes its value table once per model and caches it beside the "
                                        "checkpoint)")
    r.add_argument("--episodes", type=count, default=20)
    r.add_argument("--seed", type=seed, default=10_000, help="episode i is seeded SEED + i")
    r.add_argument("--threads", type=_thread_count, default=1,
                   help="torch intra-op threads, at most the cores this process may use (default 1)")
    r.add_argument("--no-gif", action="store_true", help="skip the GIF of the first episode (an earlier run's "
                                                         "plan.gif is removed with --overwrite)")
    r.add_argument("--device", choices=["cpu", "cuda", "auto"], default="cpu",
                   help="where the model runs (auto: CUDA when present)")
    r.add_argument("--out", help="output directory (default plan/SYSTEM-TASK-CONTROLLER)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace the plan.json and plan.gif of an earlier run in --out (once this run is complete)")

    i = _command(sub, "inspect", cmd_inspect, check_inspect,
                 help="the learned mass matrix, potential and input matrix against the true ones")
    i.add_argument("system", choices=_registered_systems())
    i.add_argument("--checkpoint", help="a model path (default: the shipped model of SYSTEM)")
    i.add_argument("--configurations", type=count, default=2000,
                   help="true configurations the learned physics is compared at (at least 100)")
    i.add_argument("--seed", type=seed, default=0)
    i.add_argument("--out", required=True, help="output directory")


# --------------------------------------------------------------------------- parser


def _command(sub, name: str, fn, check, **kwargs) -> argparse.ArgumentParser:
    kwargs.setdefault("description", kwargs.get("help"))  # `lagnet NAME --help` says what NAME does
    p = sub.add_parser(name, **kwargs)
    p.set_defaults(fn=fn, check=check, parser=p)
    return p


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="lagnet", description=DESCRIPTION)
    sub = p.add_subparsers(dest="command", required=True)
    count, seed = _int_at_least(1), _int_at_least(0)

    g = _command(sub, "generate", cmd_generate, check_generate, help="generate a dataset (.npz) and a picture of it")
    g.add_argument("system", choices=SYSTEMS)
    g.add_argument("--num-trajectories", "-n", type=count, default=None, help="default: the paper's 10,000")
    g.add_argument("--horizon", "-t", type=_int_at_least(2), default=None, help="default: the paper's (10 / 2)")
    g.add_argument("--policy", choices=["zero", "random"], default="zero")
    g.add_argument("--init", choices=["wide", "env"], default="wide")
    g.add_argument("--seed", type=seed, default=0)
    g.add_argument("--out", help="output .npz (default data/SYSTEM-POLICY-SEED.npz)")

    t = _command(sub, "train", cmd_train, check_train, help="train a preset (checkpoint every epoch)")
    t.add_argument("--preset", default="pendulum", help="paper-pendulum, paper-acrobot, pendulum, acrobot, tiny-*")
    t.add_argument("--out", help="run directory (default runs/PRESET)")
    t.add_argument("--epochs", type=count)
    again = t.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    again.add_argument("--overwrite", action="store_true", help="replace the run in --out with a new one")
    t.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE", help="override a config field")

    e = _command(sub, "evaluate", cmd_evaluate, check_evaluate,
                 help="per-step pixel MSE, energy drift, angle R^2 on held-out data")
    e.add_argument("checkpoint", nargs="?", default="pendulum", help="a path, or pendulum / acrobot (shipped)")
    e.add_argument("--baseline", help="a latent-MLP checkpoint of the same system to compare with")
    e.add_argument("--num-trajectories", type=count, default=1000)
    e.add_argument("--out")

    a = _command(sub, "ablate", cmd_ablate, check_ablate,
                 help="LagNetViP, -dyn, -lat, -ae and latent MLP on the same data and budget")
    a.add_argument("system", choices=SYSTEMS)
    a.add_argument("--preset", help="base preset of SYSTEM (default: the shipped recipe of SYSTEM)")
    a.add_argument("--num-trajectories", type=count, default=2500)
    a.add_argument("--epochs", type=count, default=20)
    a.add_argument("--eval-trajectories", type=count, default=500)
    a.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE")
    a.add_argument("--overwrite", action="store_true", help="retrain variants whose checkpoints have another config")
    a.add_argument("--out")

    d = _command(sub, "dream", cmd_dream, check_dream,
                 help="GIF of the real env and the dream side by side under the same actions")
    d.add_argument("--checkpoint", default="pendulum")
    d.add_argument("--steps", type=count, default=60)
    d.add_argument("--seed", type=seed, default=0)
    d.add_argument("--out", default="dream.gif")

    m = _command(sub, "demo", cmd_demo, check_demo,
                 help="the shipped pendulum model: prediction metrics, a dream GIF and a plot")
    m.add_argument("--out", default="demo")
    m.add_argument("--num-trajectories", type=count, default=300)

    b = _command(sub, "bench", cmd_bench, check_bench, help="training, evaluation and dream throughput")
    b.add_argument("what", nargs="*", metavar="{train,eval,dream}", help="what to measure (default: all three)")
    b.add_argument("--seconds", type=_positive_float, default=5.0)

    _add_mbrl(sub)
    _add_control(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.check(args)  # every usage error before any work
    _threads(args.parser)
    args.fn(args)
    return 0


def _threads(parser: argparse.ArgumentParser) -> None:
    """torch's intra-op threads: LAGNET_THREADS, else 1 (see world_model.threads)."""
    from world_model import threads

    try:
        threads.apply()
    except ValueError as e:
        parser.error(str(e))


if __name__ == "__main__":
    sys.exit(main())
