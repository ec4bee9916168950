"""``lagnet plan SYSTEM``: control the real pixel env with the model's physics (no training)."""

from __future__ import annotations

import json
from pathlib import Path

from world_model.cli.common import (
    add_device,
    check_device,
    check_writable,
    int_at_least,
    interrupted,
    registered_systems,
    system_model,
    thread_count,
)

HELP = "control the real pixel env with the model's physics (planners, energy control); no training"


def add_arguments(r) -> None:
    r.add_argument("system", choices=registered_systems())
    r.add_argument("--task", help="the task of SYSTEM (default: its first; the cartpole's are balance and swingup)")
    r.add_argument("--checkpoint", help="a model path (default: the shipped model of SYSTEM)")
    r.add_argument("--controller", help="dp, mppi, mppi-energy, mppi-prior, shooting, shooting-energy, cem, "
                                        "cem-energy, lqr or energy (default: the best measured for SYSTEM's task; "
                                        "dp computes its value table once per model and caches it beside the "
                                        "checkpoint)")
    r.add_argument("--episodes", type=int_at_least(1), default=20)
    r.add_argument("--seed", type=int_at_least(0), default=10_000, help="episode i is seeded SEED + i")
    r.add_argument("--threads", type=thread_count, default=1,
                   help="torch intra-op threads, at most the cores this process may use (default 1)")
    r.add_argument("--no-gif", action="store_true", help="skip the GIF of the first episode (an earlier run's "
                                                         "plan.gif is removed with --overwrite)")
    add_device(r)
    r.add_argument("--out", help="output directory (default plan/SYSTEM-TASK-CONTROLLER)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace the plan.json and plan.gif of an earlier run in --out (once this run is complete)")


def check(args) -> None:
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
    check_writable(p, "--out", args.out_dir, is_dir=True)
    check_device(args)
    model = system_model(p, args.system, args.checkpoint)
    try:
        from world_model.control.controllers import make_controller

        make_controller(name, model, task=args.task)  # it refuses a model it cannot use (e.g. no Lagrangian)
    except (TypeError, ValueError) as e:
        p.error(f"--controller {name}: {e}")
    args.model, args.controller_name = model, name


def run(args) -> None:
    import torch

    from world_model.control.plan import PlanOptions
    from world_model.control.plan import run as run_plan

    torch.set_num_threads(args.threads)
    options = PlanOptions(system=args.system, task=args.task, checkpoint=args.checkpoint or "",
                          controller=args.controller_name,
                          episodes=args.episodes, seed=args.seed, gif=not args.no_gif, device=args.device)
    try:
        result = run_plan(options, args.out_dir, model=args.model, overwrite=args.overwrite)
    except KeyboardInterrupt:
        interrupted("plan", f"{args.out_dir} holds no output of this run (an earlier run's are as they were)")
    print(json.dumps({k: result[k] for k in ("controller", "mean", "std", "ci95", "ms_per_action")}, indent=2))
    print(f"wrote {args.out_dir}/plan.json" + ("" if args.no_gif else ", plan.gif"))
