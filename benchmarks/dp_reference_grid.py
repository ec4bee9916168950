"""How the true-physics DP reference depends on its grid: one line per setting.

    python benchmarks/dp_reference_grid.py                       # the default and the sweep below
    python benchmarks/dp_reference_grid.py --settings 256x241@8.0,512x481

Each setting ``ANGLESxVELOCITIES[@BOUND]`` (no bound: the default rule, ``VELOCITY_MARGIN`` times
the free fall's speed) computes the reference tables (41 torques, 200 steps) and prints the
expected optimum over the reset distribution (100,000 starts) and the greedy policy's mean
return on the benchmark's 100 episodes (seeds 10,000 + 100 S + i, S = 0..4, i = 0..19). A
policy's return on a deterministic episode is at most the optimum, so the higher the mean, the
closer to the physical limit.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass

import numpy as np
import torch

from world_model.control import dp, dp_reference

SWEEP = "256x241,256x241@8.0,256x241@8.52,256x241@10.0,256x241@14.0,256x361@11.62,512x481"


@dataclass
class Args:
    settings: str = SWEEP
    system: str = "pendulum"


def benchmark_seeds() -> list[int]:
    return [10_000 + 100 * s + i for s in range(5) for i in range(20)]


def run(setting: str, system: str) -> dict:
    size, _, bound = setting.partition("@")
    angles, velocities = (int(x) for x in size.split("x"))
    t0 = time.perf_counter()
    tables = dp_reference.reference_tables(system, angles=angles, velocities=velocities,
                                           velocity_bound=float(bound) if bound else None)
    seconds = time.perf_counter() - t0
    returns = np.asarray(dp_reference.reference_returns(tables, benchmark_seeds(), system))
    return {"grid": [angles, velocities], "velocity_bound": round(tables.grid.velocity_bound, 3),
            "bound_rule": not bound, "expected_optimum": round(dp_reference.expected_optimum(tables, system), 2),
            "benchmark_mean": round(float(returns.mean()), 2),
            "seed_means": [round(float(returns[20 * s : 20 * s + 20].mean()), 1) for s in range(5)],
            "table_seconds": round(seconds, 1), "margin": dp.VELOCITY_MARGIN}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--settings", default=Args.settings, help="comma-separated ANGLESxVELOCITIES[@BOUND]")
    p.add_argument("--system", default=Args.system)
    args = Args(**vars(p.parse_args()))
    torch.set_num_threads(1)
    for setting in args.settings.split(","):
        print(json.dumps(run(setting, args.system)), flush=True)


if __name__ == "__main__":
    main()
