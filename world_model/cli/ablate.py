"""``lagnet ablate SYSTEM``: LagNetViP, its three ablations and the latent MLP on the same data and budget."""

from __future__ import annotations

from pathlib import Path

from world_model.cli.common import (
    apply_overrides,
    check_config,
    check_writable,
    int_at_least,
    preset_config,
    registered_systems,
)

HELP = "LagNetViP, -dyn, -lat, -ae and latent MLP on the same data and budget"


def add_arguments(a) -> None:
    count = int_at_least(1)
    a.add_argument("system", choices=registered_systems())
    a.add_argument("--preset", help="base preset of SYSTEM (default: the shipped recipe of SYSTEM)")
    a.add_argument("--num-trajectories", type=count, default=2500)
    a.add_argument("--epochs", type=count, default=20)
    a.add_argument("--eval-trajectories", type=count, default=500)
    a.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE")
    a.add_argument("--overwrite", action="store_true", help="retrain variants whose checkpoints have another config")
    a.add_argument("--out")


def _shipped(parser, system: str) -> str:
    from world_model.model.presets import shipped_preset

    try:
        return shipped_preset(system)
    except ValueError as e:
        parser.error(f"--preset: {e}; pass one")


def check(args) -> None:
    from world_model.training.ablate import ablation_plan

    p = args.parser
    base = preset_config(p, args.preset or _shipped(p, args.system))
    if base.model.system != args.system:
        p.error(f"--preset {args.preset} is a preset of the {base.model.system}, but the ablation is of the "
                f"{args.system}; pass a {args.system} preset")
    base = base.replace(name=f"ablate-{args.system}", data={"num_trajectories": args.num_trajectories},
                        train={"epochs": args.epochs})
    base = apply_overrides(p, base, args.set or [])
    if base.model.system != args.system:
        p.error(f"--set model.system={base.model.system}: the ablation is of the {args.system}")
    check_config(args, base)
    out = Path(args.out or f"runs/ablate-{args.system}")
    try:
        ablation_plan(base, out, overwrite=args.overwrite)
    except ValueError as e:
        p.error(f"--out {out}: {e}")
    check_writable(p, "--out", out, is_dir=True)
    args.base, args.out_dir = base, out


def run(args) -> None:
    from world_model.training.ablate import ablate
    from world_model.training.evaluate import EvalConfig

    out = args.out_dir
    ablate(args.base, out, eval_config=EvalConfig(num_trajectories=args.eval_trajectories),
           overwrite=args.overwrite)
    print((out / "ablation.md").read_text())
    print(f"wrote {out}/ablation.json, ablation.md, ablation.png")
