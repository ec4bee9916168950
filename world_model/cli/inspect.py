"""``lagnet inspect SYSTEM``: the learned mass matrix, potential and input matrix against the true ones."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from world_model.cli.common import (
    add_device,
    check_device,
    check_memory,
    check_writable,
    int_at_least,
    registered_systems,
    system_model,
)

HELP = "the learned mass matrix, potential and input matrix against the true ones"


def add_arguments(i) -> None:
    i.add_argument("system", choices=registered_systems())
    i.add_argument("--checkpoint", help="a model path (default: the shipped model of SYSTEM)")
    i.add_argument("--configurations", type=int_at_least(1), default=2000,
                   help="true configurations the learned physics is compared at (at least 100)")
    i.add_argument("--seed", type=int_at_least(0), default=0)
    add_device(i)
    i.add_argument("--out", required=True, help="output directory")


def check(args) -> None:
    from world_model.control.inspection import MIN_CONFIGURATIONS, memory_bytes

    p = args.parser
    n = args.configurations
    if n < MIN_CONFIGURATIONS:
        p.error(f"--configurations: must be >= {MIN_CONFIGURATIONS} (the gauge and the error percentiles are "
                f"fitted over them), got {n}")
    check_memory(args, f"--configurations {n:,}", memory_bytes(args.system, n), "the report")
    check_device(args)
    model = system_model(p, args.system, args.checkpoint)
    if model.config.coordinates != "angles" or model.config.transition != "lagrangian":
        p.error(f"--checkpoint {args.checkpoint}: inspect needs a Lagrangian angle model "
                f"(coordinates={model.config.coordinates!r}, transition={model.config.transition!r})")
    args.out_dir = Path(args.out)
    check_writable(p, "--out", args.out_dir, is_dir=True)
    args.model = model


def run(args) -> None:
    from world_model.control.inspection import inspect

    report = inspect(args.model.to(args.torch_device), args.out_dir, configurations=args.configurations,
                     seed=args.seed)
    err = report["median_relative_error"]
    print(json.dumps({"scale": report["scale"], "median_relative_error": err,
                      "own_scale_over_common": report["own_scale_over_common"], "gauge": report["gauge"]}, indent=2))
    for warning in report["warnings"]:
        print(f"lagnet inspect: warning: {warning}", file=sys.stderr)
    print(f"wrote {args.out_dir}/inspect.json, inspect.png")
