"""``lagnet generate SYSTEM``: a dataset (.npz) and a picture of it."""

from __future__ import annotations

import time
from pathlib import Path

from world_model.cli.common import check_dataset_size, check_writable, int_at_least, registered_systems

HELP = "generate a dataset (.npz) and a picture of it"


def add_arguments(g) -> None:
    g.add_argument("system", choices=registered_systems())
    g.add_argument("--num-trajectories", "-n", type=int_at_least(1), default=None,
                   help="default: the system's declared size (the paper's 10,000)")
    g.add_argument("--horizon", "-t", type=int_at_least(2), default=None,
                   help="default: the system's declared horizon (the paper's 10 / 2)")
    g.add_argument("--policy", choices=["zero", "random"], default="zero")
    g.add_argument("--init", choices=["wide", "env"], default="wide")
    g.add_argument("--seed", type=int_at_least(0), default=0)
    g.add_argument("--out", help="output .npz (default data/SYSTEM-POLICY-SEED.npz)")


def check(args) -> None:
    from lagnet_envs import systems

    n, t = (given or default for given, default in zip((args.num_trajectories, args.horizon),
                                                         systems.get(args.system).default_size, strict=True))
    check_dataset_size(args, args.system, n, t, flags=f"--num-trajectories {n} --horizon {t}")
    out = Path(args.out or f"data/{args.system}-{args.policy}-{args.seed}.npz")
    if out.is_dir():
        args.parser.error(f"--out {out}: is a directory; give a file name such as {out / 'data.npz'}")
    args.out_path = out if out.suffix == ".npz" else out.with_suffix(".npz")
    check_writable(args.parser, "--out", args.out_path, is_dir=False)


def run(args) -> None:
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
