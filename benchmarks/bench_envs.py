"""Environment benchmark: lagnet's pixel envs against gymnasium's own pixel pipeline.

One run measures, on this machine and in this order:

1. the reference: gymnasium's ``Pendulum-v1`` / ``Acrobot-v1`` / ``CartPole-v1`` rendered with
   ``render_mode="rgb_array"`` and wrapped by ``AddRenderObservation(render_only=True)``,
   ``GrayscaleObservation``, ``ResizeObservation((32, 32))`` and ``FrameStackObservation(3)``
   into the same ``(3, 32, 32)`` uint8 observation as lagnet's (needs ``opencv-python-headless``);
2. one lagnet pixel env, ``gym.make("LagPendulumPixel-v0")`` / ``gym.make("LagAcrobotPixel-v0")`` /
   ``gym.make("LagCartPolePixel-v0")`` and ``gym.make("LagCartPoleSwingupPixel-v0")`` (both
   against CartPole-v1) with gym.make's default wrappers, against the reference, and against the
   state envs ``LagPendulum-v0`` / ``LagAcrobot-v0`` / ``LagCartPole-v0`` / ``LagCartPoleSwingup-v0``
   (how much pixels cost over state);
3. the native vector env, ``gym.make_vec(id, num_envs=256, vectorization_mode="vector_entry_point")``,
   counting ``num_envs`` env steps per call;
4. the paper's pendulum dataset, ``datasets.generate("pendulum", 10_000, 10, policy="zero", seed=0)``:
   wall time and peak memory, each in a fresh subprocess.

Every env is stepped with random actions from its seeded action space; single envs are reset
when an episode ends, the vector env autoresets. Each figure is the median of ``--repeats``
timing windows that together last ``--seconds``, after ``--warmup`` seconds of untimed steps;
the windows of a system's reference and of the lagnet envs compared with it take turns, so a
busy machine slows them alike and the ratios stay meaningful.

Usage::

    python benchmarks/bench_envs.py                      # ~60 s, prints a table
    python benchmarks/bench_envs.py --seconds 5 --json-out bench.json --check
    python benchmarks/bench_envs.py --systems cartpole --no-dataset   # the cartpole's rows only
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame renders the reference off-screen
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # benchmark the working tree, installed or not
    sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium.wrappers import (  # noqa: E402
    AddRenderObservation,
    FrameStackObservation,
    GrayscaleObservation,
    ResizeObservation,
)

import lagnet_envs  # noqa: E402, F401  (registers the ids)

OBS_SHAPE = (3, 32, 32)
SYSTEMS = {  # system -> (gymnasium reference id, [(lagnet pixel id, lagnet state id), ...])
    "pendulum": ("Pendulum-v1", [("LagPendulumPixel-v0", "LagPendulum-v0")]),
    "acrobot": ("Acrobot-v1", [("LagAcrobotPixel-v0", "LagAcrobot-v0")]),
    "cartpole": (
        "CartPole-v1",
        [("LagCartPolePixel-v0", "LagCartPole-v0"), ("LagCartPoleSwingupPixel-v0", "LagCartPoleSwingup-v0")],
    ),
}
GOAL_SINGLE = 100.0  # one pixel env vs the reference, x
GOAL_VECTOR = 1000.0  # the vector env (all its sub-env steps) vs the reference, x
GOAL_DATASET_SECONDS = 10.0
GOAL_DATASET_MIB = 1024.0


@dataclass
class Args:
    """Command-line arguments (``--name value``; booleans as ``--name`` / ``--no-name``)."""

    seconds: float = field(default=3.0, metadata={"help": "timed seconds per measurement"})
    warmup: float = field(default=0.5, metadata={"help": "untimed seconds of steps before each measurement"})
    repeats: int = field(default=5, metadata={"help": "interleaved timing windows per measurement; the median counts"})
    num_envs: int = field(default=256, metadata={"help": "sub-environments of the vector env"})
    systems: str = field(default=",".join(SYSTEMS), metadata={"help": "comma-separated systems to measure"})
    seed: int = field(default=0, metadata={"help": "seed of env resets and action spaces"})
    dataset: bool = field(default=True, metadata={"help": "run the dataset measurement"})
    dataset_trajectories: int = field(default=10_000, metadata={"help": "N of the dataset (goals apply at 10,000)"})
    dataset_horizon: int = field(default=10, metadata={"help": "T of the dataset (goals apply at 10)"})
    json_out: str | None = field(default=None, metadata={"help": "also write the results as JSON here"})
    check: bool = field(default=False, metadata={"help": "exit 1 when a goal fails"})


def parse_args(argv: list[str] | None = None) -> Args:
    """An argparse parser built from the fields of :class:`Args`."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    hints = typing.get_type_hints(Args)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        kind = hints[f.name]
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=f.metadata["help"])
        else:
            base = next((t for t in typing.get_args(kind) if t is not type(None)), kind)
            parser.add_argument(flag, type=base, default=f.default, help=f"{f.metadata['help']} (default {f.default})")
    args = Args(**vars(parser.parse_args(argv)))
    if args.seconds <= 0 or args.warmup < 0 or args.repeats < 1 or args.num_envs < 1:
        parser.error("need --seconds > 0, --warmup >= 0, --repeats >= 1, --num-envs >= 1")
    unknown = set(args.systems.split(",")) - set(SYSTEMS)
    if unknown:
        parser.error(f"unknown --systems {sorted(unknown)}; known: {', '.join(SYSTEMS)}")
    return args


# ---------------------------------------------------------------------- timing
def window_rate(step: Callable[[], None], steps_per_call: int, seconds: float) -> float:
    """Steps per second of ``step()`` called for ``seconds`` (at least once)."""
    calls = 0
    start = time.perf_counter()
    end = start + seconds
    while True:
        step()
        calls += 1
        now = time.perf_counter()
        if now >= end:
            return calls * steps_per_call / (now - start)


def measure(cases: dict[str, tuple[Callable[[], None], int]], args: Args) -> dict[str, float]:
    """Median steps/s of each ``(step, steps_per_call)`` case.

    Each case is warmed up, then the cases take turns over ``args.repeats`` windows that add up
    to ``args.seconds`` per case, so a reference and the envs compared with it see the same
    machine load; the median window is reported.
    """
    for step, _ in cases.values():
        end = time.perf_counter() + args.warmup
        while time.perf_counter() < end:
            step()
    rates: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(args.repeats):
        for name, (step, steps_per_call) in cases.items():
            rates[name].append(window_rate(step, steps_per_call, args.seconds / args.repeats))
    return {name: statistics.median(r) for name, r in rates.items()}


def single_env_stepper(env: gym.Env, seed: int) -> Callable[[], None]:
    """Random actions from the seeded action space; reset when an episode ends."""
    obs, _ = env.reset(seed=seed)
    if env.observation_space.dtype == np.uint8:
        assert obs.shape == OBS_SHAPE and obs.dtype == np.uint8, (obs.shape, obs.dtype)
    env.action_space.seed(seed)
    sample, step, reset = env.action_space.sample, env.step, env.reset

    def run() -> None:
        _, _, terminated, truncated, _ = step(sample())
        if terminated or truncated:
            reset()

    return run


def vector_env_stepper(venv: gym.vector.VectorEnv, seed: int) -> Callable[[], None]:
    obs, _ = venv.reset(seed=seed)
    assert obs.shape == (venv.num_envs, *OBS_SHAPE) and obs.dtype == np.uint8, (obs.shape, obs.dtype)
    venv.action_space.seed(seed)
    sample, step = venv.action_space.sample, venv.step

    def run() -> None:
        step(sample())

    return run


def make_reference(env_id: str) -> gym.Env:
    """Gymnasium's own pixel pipeline to a ``(3, 32, 32)`` uint8 observation."""
    env = gym.make(env_id, render_mode="rgb_array")
    env = AddRenderObservation(env, render_only=True)
    env = GrayscaleObservation(env)
    env = ResizeObservation(env, (32, 32))
    env = FrameStackObservation(env, 3)
    assert env.observation_space.shape == OBS_SHAPE and env.observation_space.dtype == np.uint8, env.observation_space
    return env


# ---------------------------------------------------------------------- dataset
_DATASET_CODE = """
import json, resource, sys, time


def peak_rss_kib():
    # VmHWM: the high-water RSS of this process's own address space. ru_maxrss is not used for the
    # figure because on Linux a child inherits its parent's peak RSS through fork/exec.
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux


import lagnet_envs

mode, n, t = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
out = {"import_peak_rss_kib": peak_rss_kib()}
if mode == "tracemalloc":
    import tracemalloc

    tracemalloc.start()
if mode != "baseline":
    start = time.perf_counter()
    data = lagnet_envs.datasets.generate("pendulum", n, t, policy="zero", seed=0)
    out["seconds"] = time.perf_counter() - start
    assert data.obs.shape == (n, t, 3, 32, 32), data.obs.shape
    out["nbytes"] = sum(getattr(data, k).nbytes for k in ("frames", "actions", "rewards", "terminated", "states"))
if mode == "tracemalloc":
    out["tracemalloc_peak"] = tracemalloc.get_traced_memory()[1]
out["peak_rss_kib"] = peak_rss_kib()
out["ru_maxrss_kib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps(out))
"""


def dataset_subprocess(mode: str, args: Args) -> dict:
    """Run ``_DATASET_CODE`` in a fresh interpreter (``mode``: baseline, time or tracemalloc)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    cmd = [sys.executable, "-c", _DATASET_CODE, mode, str(args.dataset_trajectories), str(args.dataset_horizon)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"dataset subprocess ({mode}) failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------- report
def row(
    rows: list[dict],
    name: str,
    value: float,
    unit: str,
    ratio: float | None = None,
    ratio_of: str = "",
    goal: str = "",
    passed: bool | None = None,
) -> None:
    rows.append(dict(name=name, value=value, unit=unit, ratio=ratio, ratio_of=ratio_of, goal=goal, passed=passed))
    status = "" if passed is None else ("PASS" if passed else "FAIL")
    ratio_s = "" if ratio is None else f"{ratio:,.2f}x {ratio_of}"
    print(f"{name:<46} {value:>14,.1f} {unit:<8} {ratio_s:<22} {goal:<14} {status}", flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    gym.logger.min_level = gym.logger.ERROR
    versions = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gymnasium": gym.__version__,
        "lagnet_envs": lagnet_envs.__version__,
    }
    try:
        import cv2

        versions["opencv"] = cv2.__version__
    except ImportError:
        print("ResizeObservation needs opencv: pip install opencv-python-headless", file=sys.stderr)
        return 2
    print(
        f"# lagnet env benchmark  {platform.platform()}  cpus={os.cpu_count()}  "
        + "  ".join(f"{k}={v}" for k, v in versions.items())
    )
    print(f"# {args}")
    print(f"{'measurement':<46} {'value':>14} {'unit':<8} {'ratio':<22} {'goal':<14} status")
    print("-" * 114)
    rows: list[dict] = []

    for system in args.systems.split(","):
        ref_id, pairs = SYSTEMS[system]
        envs = {"ref": make_reference(ref_id)}
        for pixel_id, state_id in pairs:
            envs[pixel_id], envs[state_id] = gym.make(pixel_id), gym.make(state_id)
            envs[pixel_id + " vec"] = gym.make_vec(pixel_id, num_envs=args.num_envs,
                                                   vectorization_mode="vector_entry_point")  # fmt: skip
        cases = {}
        for name, env in envs.items():
            vec = name.endswith(" vec")
            cases[name] = (vector_env_stepper(env, args.seed), args.num_envs) if vec else (
                single_env_stepper(env, args.seed), 1)  # fmt: skip
        rate = measure(cases, args)
        for env in envs.values():
            env.close()
        ref = rate["ref"]
        row(rows, f"{ref_id} reference pixels (3,32,32)", ref, "steps/s")
        for pixel_id, state_id in pairs:
            pixel, state, vec = rate[pixel_id], rate[state_id], rate[pixel_id + " vec"]
            row(rows, f"{pixel_id} single env", pixel, "steps/s", pixel / ref, "reference",
                f">= {GOAL_SINGLE:,.0f}x", pixel / ref >= GOAL_SINGLE)  # fmt: skip
            row(rows, f"{state_id} single env (state)", state, "steps/s", pixel / state, "pixel/state")
            ok = vec / ref >= GOAL_VECTOR if args.num_envs == 256 else None  # the goal is for 256 envs
            row(rows, f"{pixel_id} vector x{args.num_envs}", vec, "steps/s", vec / ref, "reference",
                f">= {GOAL_VECTOR:,.0f}x", ok)  # fmt: skip

    if args.dataset:
        n, t = args.dataset_trajectories, args.dataset_horizon
        label = f"dataset pendulum {n:,}x{t}"
        base = dataset_subprocess("baseline", args)
        timed = dataset_subprocess("time", args)
        traced = dataset_subprocess("tracemalloc", args)
        paper = (n, t) == (10_000, 10)
        row(
            rows,
            f"{label}: wall time",
            timed["seconds"],
            "s",
            goal=f"< {GOAL_DATASET_SECONDS:g} s",
            passed=timed["seconds"] < GOAL_DATASET_SECONDS if paper else None,
        )
        extra_mib = (timed["peak_rss_kib"] - base["peak_rss_kib"]) / 1024
        row(
            rows,
            f"{label}: peak RSS - import RSS",
            extra_mib,
            "MiB",
            goal=f"< {GOAL_DATASET_MIB:g} MiB",
            passed=extra_mib < GOAL_DATASET_MIB if paper else None,
        )
        row(rows, "  peak RSS of the generating process", timed["peak_rss_kib"] / 1024, "MiB")
        row(rows, "  peak RSS of an import-only process", base["peak_rss_kib"] / 1024, "MiB")
        row(rows, "  tracemalloc peak inside generate()", traced["tracemalloc_peak"] / 2**20, "MiB")
        row(rows, "  arrays in the returned Dataset", timed["nbytes"] / 2**20, "MiB")
        print("# peak RSS: VmHWM (/proc/self/status) of a fresh `python -c` that imports lagnet_envs and generates")
        print("#   the set; the goal figure subtracts that of a fresh one that only imports lagnet_envs.")
        print("#   (ru_maxrss is not used: on Linux a child inherits its parent's peak RSS across fork/exec.)")
        print("# tracemalloc peak: Python + numpy allocations traced during generate() in a third fresh process;")
        print("#   it counts allocated bytes (also untouched calloc pages), not resident pages, and has no baseline.")
        print("# wall time: generate() alone in the generating process (imports excluded).")

    failed = [r["name"] for r in rows if r["passed"] is False]
    print("-" * 114)
    print("# ratios are against gymnasium's reference pipeline for the same system; pixel/state is the")
    print("#   pixel env's steps/s over the state env's. Each env is stepped with action_space.sample().")
    print("all goals PASS" if not failed else "FAIL: " + "; ".join(failed))
    if args.json_out:
        path = Path(args.json_out)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "args": dataclasses.asdict(args),
            "versions": versions,
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "results": rows,
            "all_passed": not failed,
        }
        path.write_text(json.dumps(payload, indent=2) + "\n")
        print(f"# wrote {path}")
    return 1 if failed and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
