"""The ``lagnet`` command line: generate, train, evaluate, ablate, dream, demo, bench."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

__all__ = ["main"]


def _parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _apply_overrides(config, overrides: list[str]):
    """``section.field=value`` overrides, e.g. ``train.epochs=5`` or ``model.integrator=rk4``."""
    for item in overrides:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot or section not in ("model", "data", "train"):
            raise SystemExit(f"--set expects section.field=value with section model/data/train, got {item!r}")
        try:
            config = config.replace(**{section: {name: _parse_value(value)}})
        except TypeError as e:
            raise SystemExit(f"--set {item}: {e}") from None
    return config


def cmd_generate(args) -> None:
    from lagnet_envs import datasets
    from world_model.evaluate import save_frames_png

    t0 = time.perf_counter()
    data = datasets.generate(args.system, args.num_trajectories, args.horizon, policy=args.policy,
                             init=args.init, seed=args.seed, progress=True)
    path = data.save(args.out or f"data/{args.system}-{args.policy}-{args.seed}.npz")
    print(f"wrote {path}: obs {data.obs.shape} in {time.perf_counter() - t0:.1f} s")
    png = path.with_suffix(".png")
    save_frames_png(png, data.frames[: min(6, len(data)), : min(10, data.frames.shape[1])])
    print(f"wrote {png}")


def cmd_train(args) -> None:
    import world_model as wm
    from world_model.train import train

    config = _apply_overrides(wm.preset(args.preset), args.set or [])
    if args.epochs:
        config = config.replace(train={"epochs": args.epochs})
    out = Path(args.out or f"runs/{args.preset}")
    t0 = time.perf_counter()
    result = train(config, out, resume=args.resume)
    last = result.history[-1] if result.history else {}
    print(json.dumps({"checkpoint": str(result.checkpoint), "minutes": round((time.perf_counter() - t0) / 60, 2),
                      **{k: last[k] for k in last if k.startswith("test_")}}, indent=2))


def _load(name_or_path: str):
    from world_model.dream import resolve_model

    return resolve_model(name_or_path)


def cmd_evaluate(args) -> None:
    from world_model.evaluate import EvalConfig, evaluate

    model = _load(args.checkpoint)
    baselines = {"latent_mlp": _load(args.baseline)} if args.baseline else {}
    out = Path(args.out or f"eval/{model.config.system}")
    metrics = evaluate(model, out, config=EvalConfig(num_trajectories=args.num_trajectories), baselines=baselines)
    print(json.dumps({k: v for k, v in metrics.items() if k != "mse"}, indent=2))
    for name, s in metrics["mse"].items():
        extra = f", extrapolated {s['mean_extrapolated']:.2e}" if "mean_extrapolated" in s else ""
        print(f"{name:>12}: pixel MSE in range {s['mean_in_range']:.2e}{extra}")
    print(f"wrote {out}/metrics.json, error_vs_step.png, rollout.gif")


def cmd_ablate(args) -> None:
    import world_model as wm
    from world_model.ablate import ablate
    from world_model.evaluate import EvalConfig

    base = wm.preset(args.preset or args.system)
    base = base.replace(name=f"ablate-{args.system}", data={"num_trajectories": args.num_trajectories},
                        train={"epochs": args.epochs})
    base = _apply_overrides(base, args.set or [])
    out = Path(args.out or f"runs/ablate-{args.system}")
    ablate(base, out, eval_config=EvalConfig(num_trajectories=args.eval_trajectories))
    print((out / "ablation.md").read_text())
    print(f"wrote {out}/ablation.json, ablation.md, ablation.png")


def cmd_dream(args) -> None:
    from world_model.dream_gif import dream_gif

    path = dream_gif(args.checkpoint, args.out, steps=args.steps, seed=args.seed)
    print(f"wrote {path}")


def cmd_demo(args) -> None:
    from world_model.demo import demo

    demo(args.out, num_trajectories=args.num_trajectories)


def cmd_bench(args) -> None:
    from world_model.bench import run

    what = args.what or ["train", "eval", "dream"]
    unknown = set(what) - {"train", "eval", "dream"}
    if unknown:
        raise SystemExit(f"lagnet bench: unknown measurement(s) {sorted(unknown)}; choose from train, eval, dream")
    run(what, seconds=args.seconds)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lagnet", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="generate a dataset (.npz) and a picture of its frames")
    g.add_argument("system", choices=["pendulum", "acrobot"])
    g.add_argument("--num-trajectories", "-n", type=int, default=None, help="default: the paper's 10,000")
    g.add_argument("--horizon", "-t", type=int, default=None, help="default: the paper's (10 / 2)")
    g.add_argument("--policy", choices=["zero", "random"], default="zero")
    g.add_argument("--init", choices=["wide", "env"], default="wide")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", help="output .npz (default data/SYSTEM-POLICY-SEED.npz)")
    g.set_defaults(fn=cmd_generate)

    t = sub.add_parser("train", help="train a preset (checkpoint every epoch)")
    t.add_argument("--preset", default="pendulum", help="paper-pendulum, paper-acrobot, pendulum, acrobot, tiny-*")
    t.add_argument("--out", help="run directory (default runs/PRESET)")
    t.add_argument("--epochs", type=int)
    t.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    t.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE", help="override a config field")
    t.set_defaults(fn=cmd_train)

    e = sub.add_parser("evaluate", help="per-step pixel MSE, energy drift, angle R^2 on held-out data")
    e.add_argument("checkpoint", nargs="?", default="pendulum", help="a path, or pendulum / acrobot (shipped)")
    e.add_argument("--baseline", help="a latent-MLP checkpoint to compare with")
    e.add_argument("--num-trajectories", type=int, default=1000)
    e.add_argument("--out")
    e.set_defaults(fn=cmd_evaluate)

    a = sub.add_parser("ablate", help="LagNetViP, -dyn, -lat, -ae and latent MLP on the same data and budget")
    a.add_argument("system", choices=["pendulum", "acrobot"])
    a.add_argument("--preset", help="base preset (default: the shipped recipe of SYSTEM)")
    a.add_argument("--num-trajectories", type=int, default=2500)
    a.add_argument("--epochs", type=int, default=20)
    a.add_argument("--eval-trajectories", type=int, default=500)
    a.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE")
    a.add_argument("--out")
    a.set_defaults(fn=cmd_ablate)

    d = sub.add_parser("dream", help="GIF of the real env and the dream side by side under the same actions")
    d.add_argument("--checkpoint", default="pendulum")
    d.add_argument("--steps", type=int, default=60)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", default="dream.gif")
    d.set_defaults(fn=cmd_dream)

    m = sub.add_parser("demo", help="the shipped pendulum model: prediction metrics, a dream GIF and a plot")
    m.add_argument("--out", default="demo")
    m.add_argument("--num-trajectories", type=int, default=300)
    m.set_defaults(fn=cmd_demo)

    b = sub.add_parser("bench", help="training, evaluation and dream throughput")
    b.add_argument("what", nargs="*", metavar="{train,eval,dream}", help="what to measure (default: all three)")
    b.add_argument("--seconds", type=float, default=5.0)
    b.set_defaults(fn=cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.fn(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
