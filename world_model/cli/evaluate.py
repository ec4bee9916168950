"""``lagnet evaluate``: per-step pixel MSE, energy drift and angle R^2 of a model on held-out data."""

from __future__ import annotations

from pathlib import Path

from world_model.cli.common import add_device, check_device, check_writable, int_at_least, load_model

HELP = "per-step pixel MSE, energy drift, angle R^2 on held-out data"


def add_arguments(e) -> None:
    e.add_argument("checkpoint", nargs="?", help="a path, or a shipped model's name (default: the first declared "
                                                 "system's)")
    e.add_argument("--baseline", help="a latent-MLP checkpoint of the same system to compare with")
    e.add_argument("--num-trajectories", type=int_at_least(1), default=1000)
    e.add_argument("--out")
    add_device(e)


def check(args) -> None:
    from lagnet_envs import systems

    p = args.parser
    check_device(args)
    args.checkpoint = args.checkpoint or systems.names()[0]
    model = load_model(p, "checkpoint", args.checkpoint)
    system = model.config.system
    args.baselines = {}
    if args.baseline:
        base = load_model(p, "--baseline", args.baseline)
        if base.config.system != system:
            p.error(f"--baseline {args.baseline} is a model of the {base.config.system}, but checkpoint "
                    f"{args.checkpoint} is of the {system}; pass a {system} baseline")
        if base.config.transition != "mlp":
            p.error(f"--baseline {args.baseline} has a {base.config.transition!r} transition, not a latent MLP "
                    "(its results would be labelled latent_mlp); train one with --set model.transition=mlp")
        args.baselines = {"latent_mlp": base}
    args.model = model
    args.out_dir = Path(args.out or f"eval/{system}")
    check_writable(p, "--out", args.out_dir, is_dir=True)


def run(args) -> None:
    from world_model.training.evaluate import EvalConfig, evaluate, summary_lines

    out = args.out_dir
    where = args.torch_device
    metrics = evaluate(args.model.to(where), out, config=EvalConfig(num_trajectories=args.num_trajectories),
                       baselines={name: m.to(where) for name, m in args.baselines.items()})
    print("\n".join(summary_lines(metrics)))
    print(f"wrote {out}/metrics.json, error_vs_step.png, rollout.gif")
