"""``lagnet dream``, ``lagnet demo`` and ``lagnet bench``: the commands that show a model off. Their
work lives in :mod:`world_model.cli.dream_gif`, :mod:`world_model.cli.demo` and
:mod:`world_model.cli.bench` (imported when a command runs, so that parsing stays fast)."""

from __future__ import annotations

from pathlib import Path

from world_model.cli.common import check_writable, int_at_least, load_model, positive_float

DREAM_HELP = "GIF of the real env and the dream side by side under the same actions"
DEMO_HELP = "the shipped model of the first declared system: prediction metrics, a dream GIF and a plot"
BENCH_HELP = "training, evaluation and dream throughput"
#: What ``lagnet bench`` measures.
BENCHES = ("train", "eval", "dream")


def add_dream_arguments(d) -> None:
    d.add_argument("--checkpoint", help="a path, or a shipped model's name (default: the first declared system's)")
    d.add_argument("--steps", type=int_at_least(1), default=60)
    d.add_argument("--seed", type=int_at_least(0), default=0)
    d.add_argument("--out", default="dream.gif")


def check_dream(args) -> None:
    from lagnet_envs import systems

    args.checkpoint = args.checkpoint or systems.names()[0]
    args.model = load_model(args.parser, "--checkpoint", args.checkpoint)
    out = Path(args.out)
    if out.suffix.lower() != ".gif":
        args.parser.error(f"--out {out}: the dream is written as a GIF; give a name ending in .gif")
    check_writable(args.parser, "--out", out, is_dir=False)


def run_dream(args) -> None:
    from world_model.cli.dream_gif import dream_gif

    path = dream_gif(args.model, args.out, steps=args.steps, seed=args.seed)
    print(f"wrote {path}")


def add_demo_arguments(m) -> None:
    m.add_argument("--out", default="demo")
    m.add_argument("--num-trajectories", type=int_at_least(1), default=300)


def check_demo(args) -> None:
    check_writable(args.parser, "--out", Path(args.out), is_dir=True)


def run_demo(args) -> None:
    from world_model.cli.demo import demo

    demo(args.out, num_trajectories=args.num_trajectories)


def add_bench_arguments(b) -> None:
    b.add_argument("what", nargs="*", metavar="{train,eval,dream}", help="what to measure (default: all three)")
    b.add_argument("--seconds", type=positive_float, default=5.0)


def check_bench(args) -> None:
    unknown = sorted(set(args.what) - set(BENCHES))
    if unknown:
        args.parser.error(f"what: unknown measurement(s) {unknown}; choose from {', '.join(BENCHES)}")


def run_bench(args) -> None:
    from world_model.cli.bench import run

    run(args.what or list(BENCHES), seconds=args.seconds)
