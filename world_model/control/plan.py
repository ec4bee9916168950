"""``lagnet plan``: a controller of :mod:`world_model.control.controllers` on real pixel episodes.

:func:`run` plays ``episodes`` real episodes with seeds ``seed, seed + 1, ...`` (the
controller reseeded with the same seed at each start, so every episode is reproducible on its
own) and writes ``plan.json``: ``returns`` (one per episode), ``mean``, ``std``, a 95 %
bootstrap confidence interval of the mean, ``ms_per_action`` (the median wall time of one
``predict``, encoding included) and the options; and ``plan.gif``: the first episode's real
frames beside the frames the plan imagined (for a planner: the newest frame of the next
observation it predicted; for the energy controller: the encoded state, decoded).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from world_model.control.controllers import DEFAULT_CONTROLLER, ModelController, MPCPlanner, make_controller
from world_model.model.checkpoint import atomic_paths, resolve_model
from world_model.model.lagnetvip import LagNetViP

__all__ = ["PlanOptions", "run", "play_episode", "episode_returns", "bootstrap_ci", "REAL_PIXEL_IDS"]

#: The real pixel env of each system.
REAL_PIXEL_IDS = {"pendulum": "LagPendulumPixel-v0", "acrobot": "LagAcrobotPixel-v0"}


@dataclass(frozen=True)
class PlanOptions:
    """What ``lagnet plan`` runs (stored in ``plan.json``)."""

    system: str = "pendulum"
    checkpoint: str = ""  # "" = the shipped model of the system
    controller: str = ""  # "" = DEFAULT_CONTROLLER[system]
    episodes: int = 20
    seed: int = 10_000
    gif: bool = True
    device: str = "cpu"  # cpu, cuda or auto (world_model.device)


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


def _write_json(path: Path, value: Any) -> None:
    with atomic_paths(path) as (tmp,):
        tmp.write_text(json.dumps(value, indent=2) + "\n")


def run(options: PlanOptions, out: str | os.PathLike, *, model: LagNetViP | None = None,
        progress: bool = True) -> dict[str, Any]:
    """Play the episodes, write ``out/plan.json`` (and ``out/plan.gif``); the JSON's content."""
    from world_model.training.evaluate import write_gif

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from world_model.device import resolve_device

    model = model if model is not None else resolve_model(options.checkpoint or options.system)
    model = model.to(resolve_device(options.device))
    if model.config.system != options.system:
        raise ValueError(f"the checkpoint is a {model.config.system} model, not a {options.system} one")
    name = options.controller or DEFAULT_CONTROLLER[options.system]
    env = gym.make(REAL_PIXEL_IDS[options.system])
    checkpoint = options.checkpoint if options.checkpoint and Path(options.checkpoint).is_file() else None
    controller = make_controller(name, model, seed=options.seed, action_space=env.action_space, checkpoint=checkpoint)
    controller.prepare()
    returns, times = [], []
    bar = tqdm(range(options.episodes), desc=f"plan {options.system} ({name})", disable=not progress)
    for i in bar:
        record = options.gif and i == 0
        ret, ms, frames = play_episode(env, controller, options.seed + i, record=record)
        returns.append(ret)
        times += ms
        bar.set_postfix(mean=f"{np.mean(returns):.1f}", ms=f"{np.median(times):.0f}")
        if record:
            with atomic_paths(out / "plan.gif") as (tmp,):
                write_gif(tmp, [np.stack(frames["real"]), np.stack(frames["imagined"])], fps=10)
    env.close()
    lo, hi = bootstrap_ci(returns)
    result = {
        "returns": returns,
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
        "ci95": [lo, hi],
        "ms_per_action": float(np.median(times)),
        "controller": name,
        "threads": torch.get_num_threads(),
        "options": asdict(options),
    }
    _write_json(out / "plan.json", result)
    return result
