"""The ``lagnet`` command line: the parser and the dispatch. Each command is a module of
:mod:`world_model.cli` (``generate``, ``train``, ``evaluate``, ``ablate``, ``show`` for dream, demo
and bench, ``mbrl``, ``plan``, ``inspect``) with its arguments, its check and its work; what they
share is :mod:`world_model.cli.common`.

Every argument is checked before any work starts (no data generated, no epoch trained):
a bad value is a usage error, exit status 2, with a message naming the argument, as
argparse reports its own errors. The commands are bound here by name (``cmd_NAME``,
``check_NAME``), the one table of them.
"""

from __future__ import annotations

import argparse
import sys

from world_model.cli import ablate, evaluate, generate, inspect, mbrl, plan, show, train
from world_model.cli.common import Parser, UsageError, apply_overrides, dataset_bytes, memory_limit

__all__ = ["main", "build_parser", "UsageError", "dataset_bytes"]

#: What ``lagnet --help`` tells a user (the module docstring is for developers).
DESCRIPTION = (
    "LagNetViP world models of the declared pixel environments (lagnet_envs.systems): generate "
    "datasets, train and evaluate models, compare ablations, watch and benchmark the learned dream, run "
    "model-based RL, control the real envs with the learned physics (plan), and compare it with the true "
    "physics (inspect). 'lagnet COMMAND --help' lists a command's options. A bad option exits with status 2 "
    "before any work starts."
)

# The table of commands: what each does (cmd_NAME) and what it checks first (check_NAME).
cmd_generate, check_generate = generate.run, generate.check
cmd_train, check_train = train.run, train.check
cmd_evaluate, check_evaluate = evaluate.run, evaluate.check
cmd_ablate, check_ablate = ablate.run, ablate.check
cmd_dream, check_dream = show.run_dream, show.check_dream
cmd_demo, check_demo = show.run_demo, show.check_demo
cmd_bench, check_bench = show.run_bench, show.check_bench
cmd_mbrl, check_mbrl = mbrl.run, mbrl.check
cmd_plan, check_plan = plan.run, plan.check
cmd_inspect, check_inspect = inspect.run, inspect.check
#: Each command's help and argument builder, in the order ``lagnet --help`` lists them.
COMMANDS = {
    "generate": (generate.HELP, generate.add_arguments),
    "train": (train.HELP, train.add_arguments),
    "evaluate": (evaluate.HELP, evaluate.add_arguments),
    "ablate": (ablate.HELP, ablate.add_arguments),
    "dream": (show.DREAM_HELP, show.add_dream_arguments),
    "demo": (show.DEMO_HELP, show.add_demo_arguments),
    "bench": (show.BENCH_HELP, show.add_bench_arguments),
    "mbrl": (mbrl.HELP, mbrl.add_arguments),
    "plan": (plan.HELP, plan.add_arguments),
    "inspect": (inspect.HELP, inspect.add_arguments),
}
#: The bound on what a dataset or report may take in memory, read by the checks (``args.memory_limit``).
_memory_limit = memory_limit
_apply_overrides = apply_overrides  # the name the tests and older callers know


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="lagnet", description=DESCRIPTION)
    sub = p.add_subparsers(dest="command", required=True)
    for name, (text, add_arguments) in COMMANDS.items():
        command = sub.add_parser(name, help=text, description=text)  # `lagnet NAME --help` says what NAME does
        command.set_defaults(parser=command)
        add_arguments(command)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    this = sys.modules[__name__]
    args.memory_limit = this._memory_limit
    getattr(this, f"check_{args.command}")(args)  # every usage error before any work
    _threads(args.parser)
    getattr(this, f"cmd_{args.command}")(args)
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
