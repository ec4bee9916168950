"""What the ``lagnet`` commands share: the usage error, argument types, ``--set`` overrides and
the checks of sizes, paths, models and devices that run before any work.

Each check ends a bad command line with ``parser.error``: a :class:`UsageError`, exit status 2,
with a message naming the argument, as argparse reports its own errors. Heavy modules (torch,
the datasets) are imported inside the checks, so that ``lagnet --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import types
import typing
from pathlib import Path
from typing import Any

__all__ = ["UsageError", "Parser", "int_at_least", "thread_count", "positive_float", "apply_overrides",
           "memory_limit", "gib", "dataset_bytes", "check_dataset_size", "check_config", "preset_config",
           "check_memory", "check_writable", "load_model", "system_model", "add_device", "check_device",
           "interrupted", "registered_systems"]


class UsageError(SystemExit):
    """A bad command line: exits with status 2; ``str()`` is the message (also printed to stderr)."""

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


class Parser(argparse.ArgumentParser):
    """argparse's usage errors (and ours, through :meth:`error`) as :class:`UsageError`."""

    def error(self, message: str) -> typing.NoReturn:
        self.print_usage(sys.stderr)
        text = f"{self.prog}: error: {message}"
        print(text, file=sys.stderr)
        raise UsageError(text)


# --------------------------------------------------------------------------- argument types


def int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    return parse


def thread_count(text: str) -> int:
    from world_model.threads import available_cores

    value = int_at_least(1)(text)
    cores = available_cores()
    if value > cores:
        raise argparse.ArgumentTypeError(f"{value} threads on the {cores} cores this process may use would "
                                         f"only wait for each other; give at most {cores}")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def registered_systems():
    """The choices of a SYSTEM argument: every declared system (the registry, read when parsing)."""
    from lagnet_envs import systems

    return systems.LiveTuple(systems.names)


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


def apply_overrides(parser: argparse.ArgumentParser, config, overrides: list[str]):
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


# --------------------------------------------------------------------------- sizes


def memory_limit() -> int:
    """The most a dataset or report may take in memory (:func:`lagnet_envs.limits.memory_limit`).

    The checks read the bound through ``args.memory_limit``, which :func:`world_model.cli.commands.main`
    sets to ``commands._memory_limit`` (this function, unless replaced there)."""
    from lagnet_envs.limits import memory_limit as limit

    return limit()


def gib(nbytes: float) -> str:
    from lagnet_envs.limits import gib as text

    return text(nbytes)


def dataset_bytes(system: str, num_trajectories: int, horizon: int, *, size: int = 32) -> int:
    """What generating the dataset holds at once: :func:`lagnet_envs.datasets.dataset_bytes`."""
    from lagnet_envs.datasets import dataset_bytes as nbytes

    return nbytes(system, num_trajectories, horizon, size=size)


def _limit(args) -> int:
    return getattr(args, "memory_limit", memory_limit)()


def check_dataset_size(args, system: str, n: int, t: int, *, flags: str) -> None:
    """Refuse a dataset that cannot fit in memory before generating any of it (``flags`` name the sizes)."""
    need, limit = dataset_bytes(system, n, t), _limit(args)
    if need > limit:
        args.parser.error(f"{flags}: {n:,} {system} trajectories of {t:,} observations need about {gib(need)} in "
                          f"memory, more than the {gib(limit)} (half of this machine's RAM) a dataset may take; "
                          "lower them")


def check_memory(args, flag: str, need: int, what: str) -> None:
    """Refuse a report of ``need`` bytes beyond the memory bound (``flag`` names the size)."""
    limit = _limit(args)
    if need > limit:
        args.parser.error(f"{flag}: {what} needs about {gib(need)} in memory, more than the {gib(limit)} "
                          "(half of this machine's RAM) it may take; lower it")


def check_config(args, config) -> None:
    """What the trainer would refuse only after starting: a split without one batch or one test
    trajectory (the config types check each value), or data that do not fit in memory."""
    from world_model.model.config import ConfigError

    try:
        config.check_trainable()
    except ConfigError as e:
        args.parser.error(f"--set {e.field}: {e}")
    d = config.data
    check_dataset_size(args, config.model.system, d.num_trajectories, d.horizon,
                       flags=f"data.num_trajectories={d.num_trajectories}, data.horizon={d.horizon}")


def preset_config(parser: argparse.ArgumentParser, name: str):
    from world_model.model.config import preset

    try:
        return preset(name)
    except ValueError as e:
        parser.error(f"--preset: {e}")


# --------------------------------------------------------------------------- paths, models, devices


def check_writable(parser: argparse.ArgumentParser, flag: str, path: Path, *, is_dir: bool) -> None:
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


def load_model(parser: argparse.ArgumentParser, flag: str, name_or_path: str):
    from world_model.model.checkpoint import CheckpointError, resolve_model

    try:
        return resolve_model(name_or_path)
    except (FileNotFoundError, CheckpointError) as e:
        parser.error(f"{flag}: {e}")


def system_model(parser: argparse.ArgumentParser, system: str, checkpoint: str | None):
    """The checkpoint (default: the shipped model of ``system``), checked to be of ``system``."""
    model = load_model(parser, "--checkpoint", checkpoint or system)
    if model.config.system != system:
        parser.error(f"--checkpoint {checkpoint} is a model of the {model.config.system}, not of the {system}")
    return model


def add_device(parser: argparse.ArgumentParser) -> None:
    """The ``--device`` option (checked by :func:`check_device`, before any work)."""
    parser.add_argument("--device", default="cpu",
                        help="the torch device the model runs on: cpu (default), cuda, cuda:N, or auto "
                             "(CUDA when present)")


def check_device(args) -> None:
    """``args.device`` as :func:`world_model.device.resolve_device` reads it, or a usage error."""
    from world_model.device import resolve_device

    try:
        args.torch_device = resolve_device(args.device)
    except ValueError as e:
        args.parser.error(f"--device: {e}")


def interrupted(command: str, what: str) -> typing.NoReturn:
    """A SIGINT (Ctrl-C): one line on stderr, exit status 130 (128 + SIGINT), as a shell reports it."""
    print(f"lagnet {command}: interrupted; {what}", file=sys.stderr)
    raise SystemExit(130)

