"""``lagnet plan``: a controller of :mod:`world_model.control.controllers` on real pixel episodes.

:func:`run` plays ``episodes`` real episodes of the system's ``task`` (the cartpole's ``balance``
or ``swingup``; default the first) with seeds ``seed, seed + 1, ...`` (the
controller reseeded with the same seed at each start, so every episode is reproducible on its
own) and writes ``plan.json``: ``returns`` (one per episode), ``mean``, ``std``, a 95 %
bootstrap confidence interval of the mean, ``ms_per_action`` (the median wall time of one
``predict``, encoding included) and the options; and ``plan.gif``: the first episode's real
frames beside the frames the plan imagined (for a planner: the newest frame of the next
observation it predicted; for the energy controller: the encoded state, decoded).

The outputs are one run's, never a mix of two: :func:`check_outputs` refuses a directory that
holds a plan run's ``plan.json`` or ``plan.gif`` unless ``overwrite`` (as ``lagnet train``
refuses a used ``--out``), and refuses an output name that is taken by a directory, before any
episode runs. The previous run's files stay as they were until the new run is complete; then
the new ``plan.gif`` (or, with ``gif=False``, the removal of the old one) and ``plan.json`` are
written together, each through a temporary file and a rename, with SIGINT held off meanwhile. An
interrupted run (``KeyboardInterrupt``) writes nothing.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from lagnet_envs import systems
from world_model.control.controllers import ModelController, MPCPlanner, default_controller, make_controller
from world_model.model.checkpoint import atomic_paths, resolve_model
from world_model.model.heads import task_name
from world_model.model.lagnetvip import LagNetViP

__all__ = ["PlanOptions", "PlanOutputError", "check_outputs", "run", "play_episode", "episode_returns",
           "bootstrap_ci", "REAL_PIXEL_IDS", "real_env_id", "OUTPUTS", "MAX_SEED"]

#: The real pixel env of each system's first (default) task, from the declarations.
REAL_PIXEL_IDS = systems.view(lambda s: s.tasks[0].env_ids[0])


def real_env_id(system: str, task: str | None = None, *, pixels: bool = True) -> str:
    """The registered id of ``system``'s real env for ``task`` (None: its first), pixel or state."""
    return systems.get(system).task(task_name(system, task)).env_ids[0 if pixels else 1]


#: The files a plan run writes in its output directory.
OUTPUTS = ("plan.json", "plan.gif")
#: The largest episode seed: seeds are int64 (numpy's and torch's generators are seeded with them).
MAX_SEED = 2**63 - 1


class PlanOutputError(ValueError):
    """An output directory that a plan run may not write: another run's outputs, or a name taken."""


@dataclass(frozen=True)
class PlanOptions:
    """What ``lagnet plan`` runs (stored in ``plan.json``).

    Raises:
        ValueError: ``episodes`` < 1, ``seed`` < 0, or a last episode seed ``seed + episodes - 1``
            beyond :data:`MAX_SEED`, or a ``device`` :func:`world_model.device.resolve_device` refuses;
            TypeError: they are not integers.
    """

    system: str = ""  # "" = the first declared system
    task: str = ""  # "" = the system's first task
    checkpoint: str = ""  # "" = the shipped model of the system
    controller: str = ""  # "" = default_controller(system, task)
    episodes: int = 20
    seed: int = 10_000
    gif: bool = True
    device: str = "cpu"  # cpu, cuda, cuda:N or auto (world_model.device)

    def __post_init__(self) -> None:
        if not self.system:
            from lagnet_envs import systems

            object.__setattr__(self, "system", systems.names()[0])
        for name in ("episodes", "seed"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)):
                raise TypeError(f"{name} must be an integer, got {value!r}")
            object.__setattr__(self, name, int(value))  # plain ints, for plan.json
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        from world_model.device import resolve_device

        resolve_device(self.device)  # ValueError: a malformed name, or CUDA that is not here
        if self.seed + self.episodes - 1 > MAX_SEED:
            raise ValueError(f"episode seeds run from seed {self.seed} to seed + episodes - 1 = "
                             f"{self.seed + self.episodes - 1}, beyond the largest seed 2**63 - 1; "
                             "lower the seed or the episodes")


def check_outputs(out: str | os.PathLike, *, overwrite: bool = False) -> None:
    """Refuse an ``out`` that a plan run may not write, before any work.

    Raises:
        PlanOutputError: ``out`` is not a directory, an output name in it is a directory, or it
            holds a plan run's outputs and ``overwrite`` is False.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise PlanOutputError(f"{out} exists and is not a directory")
    found = []
    for name in OUTPUTS:
        path = out / name
        if path.is_dir() and not path.is_symlink():
            raise PlanOutputError(f"{path} is a directory, where the run writes its {name}; remove it or "
                                  "choose another output directory")
        if path.is_symlink() or path.exists():
            found.append(name)
    if found and not overwrite:
        raise PlanOutputError(f"{out} already holds a plan run ({', '.join(found)}); pass --overwrite to "
                              "replace it, or another output directory")


@contextmanager
def _sigint_held() -> Iterator[None]:
    """SIGINT is held off during the block (POSIX, main thread), so one cannot split a set of renames."""
    mask = getattr(signal, "pthread_sigmask", None)
    if mask is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    before = mask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        mask(signal.SIG_SETMASK, before)  # a SIGINT that came meanwhile is delivered now


def bootstrap_ci(values: np.ndarray | list[float], *, level: float = 0.95, resamples: int = 10_000,
                 seed: int = 0) -> tuple[float, float]:
    """The percentile bootstrap confidence interval of the mean of ``values``."""
    x = np.asarray(values, dtype=np.float64)
    if len(x) < 2:
        return (float(x.mean()), float(x.mean())) if len(x) else (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(resamples, len(x)))].mean(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def episode_returns(env: gym.Env, policy: Callable[[Any], Any], seeds: list[int]) -> list[float]:
    """Undiscounted returns of ``policy(obs) -> action`` on one episode per seed (the examples'
    and the benchmarks' held-out evaluation)."""
    returns = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


def _imagined_frame(controller: ModelController) -> np.ndarray:
    """The frame the controller imagined for the next step: ``(32, 32)`` float in [0, 1]."""
    m = controller.model
    with torch.no_grad():
        if isinstance(controller, MPCPlanner) and controller.last_plan is not None:
            z = controller.last_plan[:1, 1]
        else:
            z = controller.last_z[:1]
        return m.decode(z)[0, -1].cpu().numpy()


def play_episode(env: gym.Env, controller: ModelController, seed: int, *,
                 record: bool = False) -> tuple[float, list[float], dict[str, list[np.ndarray]]]:
    """One episode: its return, the wall time of each action (ms), and (``record``) the real and
    imagined frames."""
    controller.reset(seed=seed)
    obs, _ = env.reset(seed=seed)
    total, times = 0.0, []
    frames: dict[str, list[np.ndarray]] = {"real": [], "imagined": []}
    done = False
    while not done:
        t0 = time.perf_counter()
        action, _ = controller.predict(obs, episode_start=np.array([not times]))
        times.append((time.perf_counter() - t0) * 1e3)
        if record:
            frames["imagined"].append(_imagined_frame(controller))
        obs, reward, terminated, truncated, _ = env.step(action)
        if record:
            frames["real"].append(obs[-1] / 255.0)
        total += float(reward)
        done = terminated or truncated
    return total, times, frames


def _write_outputs(out: Path, result: dict[str, Any], frames: dict[str, list[np.ndarray]] | None) -> None:
    """``plan.json`` and ``plan.gif`` (or no GIF: the old one removed) as one step."""
    from world_model.training.evaluate import write_gif

    gif, js = out / "plan.gif", out / "plan.json"
    targets = [gif, js] if frames is not None else [js]
    with _sigint_held(), atomic_paths(*targets) as tmps:
        if frames is not None:
            write_gif(tmps[0], [np.stack(frames["real"]), np.stack(frames["imagined"])], fps=10)
        else:
            gif.unlink(missing_ok=True)  # another run's picture: never left beside this run's JSON
        tmps[-1].write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")


def run(options: PlanOptions, out: str | os.PathLike, *, model: LagNetViP | None = None,
        progress: bool = True, overwrite: bool = False) -> dict[str, Any]:
    """Play the episodes, write ``out/plan.json`` (and ``out/plan.gif``); the JSON's content.

    Raises:
        PlanOutputError: ``out`` holds another plan run (and not ``overwrite``), or an output name
            is taken (:func:`check_outputs`); checked before any episode.
    """
    from world_model.device import resolve_device

    out = Path(out)
    check_outputs(out, overwrite=overwrite)
    model = model if model is not None else resolve_model(options.checkpoint or options.system)
    model = model.to(resolve_device(options.device))
    if model.config.system != options.system:
        raise ValueError(f"the checkpoint is a {model.config.system} model, not a {options.system} one")
    task = task_name(options.system, options.task or None)
    name = options.controller or default_controller(options.system, task)
    env = gym.make(real_env_id(options.system, task))
    checkpoint = options.checkpoint if options.checkpoint and Path(options.checkpoint).is_file() else None
    controller = make_controller(name, model, task=task, seed=options.seed, action_space=env.action_space,
                                 checkpoint=checkpoint)
    out.mkdir(parents=True, exist_ok=True)
    controller.prepare()
    returns, times = [], []
    first: dict[str, list[np.ndarray]] | None = None
    bar = tqdm(range(options.episodes), desc=f"plan {options.system} {task} ({name})", disable=not progress)
    for i in bar:
        record = options.gif and i == 0
        ret, ms, frames = play_episode(env, controller, options.seed + i, record=record)
        returns.append(ret)
        times += ms
        bar.set_postfix(mean=f"{np.mean(returns):.1f}", ms=f"{np.median(times):.0f}")
        if record:
            first = frames
    env.close()
    lo, hi = bootstrap_ci(returns)
    result = {
        "returns": returns,
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
        "ci95": [lo, hi],
        "ms_per_action": float(np.median(times)),
        "controller": name,
        "task": task,
        "threads": torch.get_num_threads(),
        "options": asdict(options),
    }
    _write_outputs(out, result, first)
    return result
