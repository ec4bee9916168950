"""Control results that hold across seeds: every method, >= 5 seeds, >= 20 held-out real episodes each.

    python benchmarks/control_seeds.py run pendulum --methods energy,mppi --seeds 0-4
    python benchmarks/control_seeds.py summarize --readme README.md   # table, CSV, curves; README's table

Each (system, method, seed) writes one result file, ``results/control/SYSTEM/METHOD/seed-S.json``,
as soon as it is done, so an interrupted run continues where it stopped (existing files are
skipped) and a benchmark longer than a session is finished by the next one.

A result holds ``returns`` (the final held-out real episodes: seeds ``10,000 + 100 S + i``, the
same for every method of seed ``S``, none of them seen in training) and ``curve``: held-out mean
returns against the real environment steps used so far (a learning method's sample efficiency;
one point for methods that use no real steps, such as the planners on the shipped model and
agents trained only in its dream, whose model was trained on ``model_steps`` real transitions).

``summarize`` pools the seeds: mean of the per-seed means with a 95 % hierarchical bootstrap
interval (seeds resampled, then episodes within each), the interquartile mean (IQM) of all
episodes, and per-seed means; ``summary.csv``, ``summary.md`` and ``curves-SYSTEM.png``
(one line per method, its interval band across seeds).

``summarize`` counts a file only if it sits at ``SYSTEM/METHOD/seed-S.json`` of its own
``system``, ``method`` and ``seed``, its ``episode_seeds`` are seed ``S``'s, and it holds finite
returns, a curve and timings (or says in ``failed`` why the seed failed). Every other file gets
one line on stderr naming it and the problem, counts nowhere, and makes the exit status 1.
``--readme`` rewrites only what lies between the two marker lines, each found exactly once
(otherwise nothing is written: exit status 2), and every file is written atomically.

Pendulum methods: ``energy``, ``mppi`` (the planners on the shipped model, through its
encoder on the pixel env), ``sac-state`` (SB3 SAC on ``LagPendulum-v0``, evaluated there),
``sac-pixel`` (SAC with ``SmallCNN`` on ``LagPendulumPixel-v0``), ``sac-dream`` (SAC only in
the shipped model's dream, evaluated on the pixel env through ``EncodeObservation``),
``mbrl-sac`` and ``mbrl-planner`` (``lagnet mbrl`` from no data), ``dp`` (value iteration in the
shipped model's coordinates, the pendulum's default controller), and the reference ``dp-true``: finite-horizon
dynamic programming on the true physics and reward, acting on the true state (the physical limit; not
a controller of pixels). Every pendulum method reports its regret to ``dp-true`` on the same episodes:
``100 (R_ref - R) / |R_ref|`` of the mean returns over the episodes both played. Acrobot: ``cem-energy``,
``shooting-energy``, ``dqn-state``, ``dqn-dream``, ``mbrl-dqn``, ``mbrl-planner``. The cartpole's
tasks are benchmarks of their own, ``cartpole-balance`` (``lqr``, ``cem``) and ``cartpole-swingup``
(``energy``, ``mppi-prior``): on the shipped model through its encoder on the pixel env, and as
``METHOD-analytic`` on the true physics (``world_model.control.analytic``) and the true reward on
the state env, the reference (``mppi-analytic`` is MPPI with 512 samples x 60 steps).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import lagnet_envs  # noqa: F401 - registers the ids
import world_model as wm
from world_model.control import controllers as control
from world_model.control.plan import REAL_PIXEL_IDS, bootstrap_ci, episode_returns, play_episode, real_env_id
from world_model.model.checkpoint import atomic_paths
from world_model.training.trainer import TrainingDiverged

ROOT = Path(__file__).resolve().parents[1] / "results" / "control"
STATE_IDS = {"pendulum": "LagPendulum-v0", "acrobot": "LagAcrobot-v0"}
#: Held-out episodes of seed ``S``: ``EVAL_SEED + 100 S + i``.
EVAL_SEED = 10_000
#: Training steps of the model-free agents (rl-baselines3-zoo's budgets: SAC Pendulum 20k, DQN Acrobot 100k).
AGENT_STEPS = {"pendulum": 20_000, "acrobot": 100_000}
CURVE_POINTS = 5


def episode_seeds(seed: int, episodes: int) -> list[int]:
    return [EVAL_SEED + 100 * seed + i for i in range(episodes)]


def model_steps(model: wm.LagNetViP) -> int:
    """Real transitions the shipped model was trained on (its data: N trajectories of T observations)."""
    d = model.run_config.data
    return int(d.num_trajectories * (d.horizon - 1))


# --------------------------------------------------------------------------- methods


def _play(env: gym.Env, ctrl: control.ModelController, seed: int, episodes: int) -> dict[str, Any]:
    returns, times = [], []
    for s in episode_seeds(seed, episodes):
        ret, ms, _ = play_episode(env, ctrl, s)
        returns.append(ret)
        times += ms
    return {"returns": returns, "ms_per_action": float(np.median(times)), "curve": [[0, float(np.mean(returns))]]}


def controller_method(name: str, *, system: str | None = None,
                      task: str | None = None) -> Callable[..., dict[str, Any]]:
    """The controller ``name`` on the shipped model of ``system`` (default: the benchmark's) for
    ``task``, through its encoder on the real pixel env."""

    def run(benchmark: str, seed: int, episodes: int, *, checkpoint: str | None = None) -> dict[str, Any]:
        model = wm.load(checkpoint) if checkpoint else wm.load_pretrained(system or benchmark)
        env = gym.make(real_env_id(model.config.system, task))
        ctrl = control.make_controller(name, model, task=task, seed=seed, action_space=env.action_space,
                                       checkpoint=checkpoint)
        ctrl.prepare()  # per-model work (dp's value tables, cached) is not an action's time
        return {**_play(env, ctrl, seed, episodes), "model_steps": model_steps(model), "task": task or "",
                "checkpoint": checkpoint or "shipped"}

    run.takes_checkpoint = True  # type: ignore[attr-defined]
    return run


def analytic_method(name: str, *, system: str, task: str | None = None) -> Callable[..., dict[str, Any]]:
    """The controller ``name`` on the true physics (:class:`world_model.control.analytic.AnalyticModel`,
    scored by the task's true reward and termination) on the real state env: the reference a
    learned model's controller is measured against."""
    from world_model.control.analytic import AnalyticModel, state_encoder, true_score

    def run(benchmark: str, seed: int, episodes: int) -> dict[str, Any]:
        model = AnalyticModel(system)
        env = gym.make(real_env_id(system, task, pixels=False))
        t = control.resolve_task(system, task, env.action_space)
        options = {"observer": None}  # the true state: nothing to filter
        if name not in ("lqr", "energy"):
            options["score"] = true_score(t)
        ctrl = control.make_controller(name, model, task=t, seed=seed, action_space=env.action_space,
                                       encoder=state_encoder(t), **options)
        return {**_play(env, ctrl, seed, episodes), "model": "analytic", "task": t.name}

    return run


class _Curve:
    """An SB3 callback that evaluates the agent on held-out episodes every ``every`` steps."""

    def __init__(self, evaluate: Callable[[], list[float]], every: int) -> None:
        from stable_baselines3.common.callbacks import BaseCallback

        outer = self

        class Callback(BaseCallback):
            def _on_step(self) -> bool:
                if self.num_timesteps % every == 0:
                    outer.points.append([self.num_timesteps, float(np.mean(evaluate()))])
                return True

        self.points: list[list[float]] = []
        self.callback = Callback()


def _agent(algo: str, env, seed: int, **kwargs: Any):
    import stable_baselines3 as sb3

    defaults: dict[str, Any] = {}
    if algo == "SAC":
        defaults = {"learning_starts": 1000}
    elif algo == "DQN":  # rl-baselines3-zoo's Acrobot-v1 hyperparameters
        defaults = {"learning_rate": 6.3e-4, "batch_size": 128, "buffer_size": 50_000, "learning_starts": 0,
                    "gamma": 0.99, "target_update_interval": 250, "train_freq": 4, "gradient_steps": -1,
                    "exploration_fraction": 0.12, "exploration_final_eps": 0.1,
                    "policy_kwargs": {"net_arch": [256, 256]}}
    return getattr(sb3, algo)(kwargs.pop("policy", "MlpPolicy"), env, seed=seed, verbose=0, device="cpu",
                              **{**defaults, **kwargs})


def _real_agent(system: str, seed: int, episodes: int, env_id: str, **kwargs: Any) -> dict[str, Any]:
    """SAC (pendulum) or DQN (acrobot) trained and evaluated on the real env ``env_id``."""
    algo = "SAC" if system == "pendulum" else "DQN"
    agent = _agent(algo, gym.make(env_id), seed, **kwargs)
    held_out = gym.make(env_id)
    policy = lambda obs: agent.predict(obs, deterministic=True)[0]  # noqa: E731
    steps = AGENT_STEPS[system]
    curve = _Curve(lambda: episode_returns(held_out, policy, episode_seeds(seed, episodes)), steps // CURVE_POINTS)
    agent.learn(total_timesteps=steps, callback=curve.callback)
    returns = episode_returns(held_out, policy, episode_seeds(seed, episodes))
    return {"returns": returns, "curve": curve.points, "algo": algo, "env": env_id}


def state_agent_method(system: str, seed: int, episodes: int) -> dict[str, Any]:
    return _real_agent(system, seed, episodes, STATE_IDS[system])


def pixel_agent_method(system: str, seed: int, episodes: int) -> dict[str, Any]:
    from world_model.dream.policies import SmallCNN

    kwargs: dict[str, Any] = {"policy": "CnnPolicy", "policy_kwargs": {"features_extractor_class": SmallCNN}}
    if system == "pendulum":
        kwargs["buffer_size"] = 50_000
    return _real_agent(system, seed, episodes, REAL_PIXEL_IDS[system], **kwargs)


def dream_agent_method(system: str, seed: int, episodes: int) -> dict[str, Any]:
    from world_model.dream.wrappers import EncodeObservation

    algo = "SAC" if system == "pendulum" else "DQN"
    model = wm.load_pretrained(system)
    dream = gym.make("LagDream-v0", checkpoint=model, obs_type="latent")
    agent = _agent(algo, dream, seed)
    steps = AGENT_STEPS[system] if system == "pendulum" else 50_000
    agent.learn(total_timesteps=steps)
    real = EncodeObservation(gym.make(REAL_PIXEL_IDS[system]), model)
    policy = lambda obs: agent.predict(obs, deterministic=True)[0]  # noqa: E731
    returns = episode_returns(real, policy, episode_seeds(seed, episodes))
    return {"returns": returns, "curve": [[0, float(np.mean(returns))]], "algo": algo, "dream_steps": steps,
            "model_steps": model_steps(model)}


def dp_reference_method(system: str, seed: int, episodes: int) -> dict[str, Any]:
    """Finite-horizon dynamic programming on the true physics and reward; the greedy policy on the true state."""
    from world_model.control import dp_reference

    tables = dp_reference.reference_tables(system)
    returns = dp_reference.reference_returns(tables, episode_seeds(seed, episodes), system)
    return {"returns": returns, "curve": [[0, float(np.mean(returns))]],
            "expected_optimum": dp_reference.expected_optimum(tables, system),
            "grid": [tables.grid.angles, tables.grid.velocities], "velocity_bound": tables.grid.velocity_bound,
            "torques": len(tables.torques), "horizon": tables.horizon}


def mbrl_method(actor: str, *, iterations: int, controller: str = "") -> Callable[..., dict[str, Any]]:
    """``lagnet mbrl`` from no data with ``actor``; its run directory is kept beside the result
    (``mbrl-runs/``, resumable); the curve is its own held-out evaluation after each iteration
    (``eval_episodes`` 20, seeds ``10,000 + S + i``), the final returns the benchmark's episodes."""

    def run(system: str, seed: int, episodes: int) -> dict[str, Any]:
        from world_model import mbrl

        overrides: dict[str, Any] = {"actor": actor, "iterations": iterations, "eval_episodes": episodes, "seed": seed}
        if actor == "planner":
            overrides.update(controller=controller, initial_episodes=2, episodes=1)
        config = mbrl.default_config(system, **overrides)
        out = ROOT.parent / "mbrl-runs" / system / f"{actor}-{controller or 'agent'}-seed-{seed}"
        resume = (out / "state.json").exists()
        if not resume or mbrl.read_state(out)["iteration"] < iterations:
            mbrl.run(config, out, resume=resume, progress=False)
        model, agent, config = mbrl.load_run(out)
        state = mbrl.read_state(out)
        returns = mbrl.evaluate_agent(model, agent, config, episode_seeds(seed, episodes))
        curve = [[row["real_steps"], row["eval_return"]] for row in state["history"]]
        return {"returns": returns, "curve": curve, "actor": actor, "controller": controller,
                "config": config.to_dict(), "mbrl_minutes": sum(t["total_s"] for t in state["timings"]) / 60}

    return run


METHODS: dict[str, dict[str, Callable[..., dict[str, Any]]]] = {
    "pendulum": {
        "dp": controller_method("dp"),
        "dp-true": dp_reference_method,
        "energy": controller_method("energy"),
        "mppi": controller_method("mppi"),
        "sac-state": state_agent_method,
        "sac-dream": dream_agent_method,
        "sac-pixel": pixel_agent_method,
        "mbrl-planner": mbrl_method("planner", iterations=4, controller="energy"),
        "mbrl-sac": mbrl_method("agent", iterations=5),
    },
    # The cartpole's tasks: controllers on the true physics (state env), and on the shipped model (pixels).
    "cartpole-balance": {
        "lqr-analytic": analytic_method("lqr", system="cartpole", task="balance"),
        "cem-analytic": analytic_method("cem", system="cartpole", task="balance"),
        "lqr": controller_method("lqr", system="cartpole", task="balance"),
        "cem": controller_method("cem", system="cartpole", task="balance"),
    },
    "cartpole-swingup": {
        "energy-analytic": analytic_method("energy", system="cartpole", task="swingup"),
        "mppi-analytic": analytic_method("mppi", system="cartpole", task="swingup"),
        "mppi-prior-analytic": analytic_method("mppi-prior", system="cartpole", task="swingup"),
        "energy": controller_method("energy", system="cartpole", task="swingup"),
        "mppi-prior": controller_method("mppi-prior", system="cartpole", task="swingup"),
    },
    "acrobot": {
        "cem-energy": controller_method("cem-energy"),
        "shooting-energy": controller_method("shooting-energy"),
        "dqn-state": state_agent_method,
        "dqn-dream": dream_agent_method,
        "mbrl-dqn": mbrl_method("agent", iterations=20),
    },
}


#: The reference method of each system: every method of the system reports its regret to it.
REFERENCE = {"pendulum": "dp-true"}

# --------------------------------------------------------------------------- running


def result_path(root: Path, system: str, method: str, seed: int) -> Path:
    return root / system / method / f"seed-{seed}.json"


def run(system: str, methods: list[str], seeds: list[int], *, episodes: int, root: Path,
        checkpoint: str | None = None) -> None:
    torch.set_num_threads(1)
    options = {"checkpoint": checkpoint} if checkpoint else {}
    for method in methods:
        for seed in seeds:
            path = result_path(root, system, method, seed)
            if path.exists():
                print(f"{system} {method} seed {seed}: done already ({path})", flush=True)
                continue
            torch.manual_seed(seed)
            t0 = time.perf_counter()
            try:
                result = METHODS[system][method](system, seed, episodes, **options)
            except TrainingDiverged as e:  # a failed seed is a result too: summarize counts it
                result = {"returns": [], "curve": [], "failed": str(e)}
            result.update({"system": system, "method": method, "seed": seed, "episodes": episodes,
                           "episode_seeds": episode_seeds(seed, episodes),
                           "wall_seconds": time.perf_counter() - t0, "threads": torch.get_num_threads()})
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(result, indent=1) + "\n")
            os.replace(tmp, path)  # a result file is complete or absent
            if result.get("failed"):
                print(f"{system} {method} seed {seed}: failed ({result['failed']})", flush=True)
                continue
            r = np.asarray(result["returns"])
            print(f"{system} {method} seed {seed}: {r.mean():.1f} +- {r.std():.1f} "
                  f"({result['wall_seconds']:.0f} s)", flush=True)


# --------------------------------------------------------------------------- summarizing


def iqm(x: np.ndarray) -> float:
    """The interquartile mean: the mean of the middle 50 % (rliable's aggregate)."""
    x = np.sort(np.asarray(x, dtype=np.float64))
    lo, hi = int(np.floor(0.25 * len(x))), int(np.ceil(0.75 * len(x)))
    return float(x[lo:hi].mean())


def hierarchical_ci(per_seed: list[np.ndarray], *, resamples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95 % bootstrap interval of the mean of seed means: seeds resampled, then episodes within each."""
    rng = np.random.default_rng(seed)
    k = len(per_seed)
    if k == 1:
        return bootstrap_ci(per_seed[0])
    means = np.empty(resamples)
    for b in range(resamples):
        picks = rng.integers(0, k, size=k)
        means[b] = np.mean([per_seed[i][rng.integers(0, len(per_seed[i]), len(per_seed[i]))].mean() for i in picks])
    lo, hi = np.quantile(means, [0.025, 0.975])
    return float(lo), float(hi)


class BadResult(ValueError):
    """A result file that ``summarize`` does not count; the message names the problem."""


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _check_returns(r: dict[str, Any], seed: int) -> None:
    returns = r.get("returns")
    if not isinstance(returns, list) or not returns:
        raise BadResult(f"'returns' is {_describe(returns)}, not a non-empty list of numbers "
                        "(a seed that failed says so in 'failed')")
    bad = [x for x in returns if not (_is_number(x) and np.isfinite(x))]
    if bad:
        raise BadResult(f"'returns' holds {bad[0]!r}; every return must be a finite number")
    if "episodes" in r and r["episodes"] != len(returns):
        raise BadResult(f"'episodes' is {r['episodes']!r} but 'returns' holds {len(returns)}")
    if "episode_seeds" in r and r["episode_seeds"] != episode_seeds(seed, len(returns)):
        raise BadResult(f"'episode_seeds' are not seed {seed}'s held-out episodes "
                        f"({EVAL_SEED} + 100 x {seed} + i): the file belongs to another seed")


def _check_curve(r: dict[str, Any]) -> None:
    curve = r.get("curve")
    if not isinstance(curve, list) or not curve:
        raise BadResult(f"'curve' is {_describe(curve)}, not a non-empty list of [real steps, mean return] points")
    for point in curve:
        ok = (isinstance(point, list) and len(point) == 2 and isinstance(point[0], int)
              and not isinstance(point[0], bool) and point[0] >= 0 and _is_number(point[1]) and np.isfinite(point[1]))
        if not ok:
            raise BadResult(f"'curve' holds {point!r}; each point must be [real steps (an integer >= 0), "
                            "a finite mean return]")


def _check_extras(r: dict[str, Any]) -> None:
    ms = r.get("ms_per_action", 0.0)
    if not (_is_number(ms) and np.isfinite(ms) and ms >= 0):
        raise BadResult(f"'ms_per_action' is {ms!r}, not a finite number >= 0")
    steps = r.get("model_steps", 0)
    if not (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 0):
        raise BadResult(f"'model_steps' is {steps!r}, not an integer >= 0")


def _describe(x: Any) -> str:
    return "missing" if x is None else f"{x!r}" if len(repr(x)) <= 40 else f"a {type(x).__name__}"


def read_result(path: Path) -> dict[str, Any]:
    """One result file, checked: it must sit at ``SYSTEM/METHOD/seed-S.json`` of its own ``system``,
    ``method`` and ``seed``, and hold finite returns (or say in ``failed`` why the seed failed).

    Raises:
        BadResult: the first problem found, in words.
    """
    system, method, name = path.parent.parent.name, path.parent.name, path.name
    try:
        r = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise BadResult(f"cannot be read ({e.strerror or e})") from None
    except ValueError as e:  # a truncated file too
        raise BadResult(f"is not JSON (truncated?): {e}") from None
    if not isinstance(r, dict):
        raise BadResult(f"holds a JSON {type(r).__name__}, not an object")
    for key, folder in (("system", system), ("method", method)):
        if r.get(key) != folder:
            raise BadResult(f"its {key} is {_describe(r.get(key))}, but it sits in the folder of {key} {folder!r}")
    seed = r.get("seed")
    if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
        raise BadResult(f"its seed is {_describe(seed)}, not an integer >= 0")
    if name != f"seed-{seed}.json":
        raise BadResult(f"its seed is {seed}, but the file is named {name} (expected seed-{seed}.json)")
    failed = r.setdefault("failed", "")
    if not isinstance(failed, str):
        raise BadResult(f"'failed' is {_describe(failed)}, not the reason a seed failed (a string)")
    if failed:
        return r
    _check_returns(r, seed)
    _check_curve(r)
    _check_extras(r)
    return r


def load_results(root: Path) -> tuple[dict[tuple[str, str], list[dict[str, Any]]], list[tuple[Path, str]]]:
    """The checked results under ``root`` by ``(system, method)``, and the rejected files with their problem."""
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    rejected: list[tuple[Path, str]] = []
    for path in sorted(root.glob("*/*/seed-*.json")):
        try:
            r = read_result(path)
        except BadResult as e:
            rejected.append((path, str(e)))
            continue
        out.setdefault((r["system"], r["method"]), []).append(r)
    for rs in out.values():  # one file per seed by construction (seed-S.json of seed S); kept as a guard
        seeds = [r["seed"] for r in rs]
        assert len(set(seeds)) == len(seeds), seeds
    return out, rejected


def regret_pct(results: list[dict[str, Any]], reference: list[dict[str, Any]]) -> float | None:
    """``100 (R_ref - R) / |R_ref|``: the mean returns of ``results`` and of the ``reference`` over the
    episodes (by episode seed) both played; None if they share none."""
    best = {s: r for res in reference if not res.get("failed") for s, r in zip(res["episode_seeds"], res["returns"],
                                                                                 strict=True)}
    pairs = [(r, best[s]) for res in results if not res.get("failed")
             for s, r in zip(res["episode_seeds"], res["returns"], strict=True) if s in best]
    if not pairs:
        return None
    mean, ref = np.mean(np.asarray(pairs, dtype=np.float64), axis=0)
    return float(100 * (ref - mean) / abs(ref))


def add_regret(rows: list[dict[str, Any]], results: dict[tuple[str, str], list[dict[str, Any]]]) -> None:
    """Each row's ``regret_pct`` to its system's :data:`REFERENCE` (None without one)."""
    for row in rows:
        ref = results.get((row["system"], REFERENCE.get(row["system"], "")))
        mine = results.get((row["system"], row["method"]), [])
        row["regret_pct"] = regret_pct(mine, ref) if ref else None


#: The README's table of results sits between these lines (``summarize --readme README.md``).
README_START, README_END = "<!-- control-summary -->", "<!-- /control-summary -->"
#: Anything that looks like one of the markers (a misspelled one must not pass unnoticed).
_MARKER_LIKE = re.compile(r"<!--\s*/?\s*control[-_ ]?summary\s*-->", re.IGNORECASE)


def readme_parts(text: str) -> tuple[str, str]:
    """The README's text before its table (through the start marker) and after it (from the end marker).

    Raises:
        ValueError: the markers are not each found exactly once, in order, or a line looks like
            a misspelled marker (so that rewriting the table could never drop the rest of the file).
    """
    counts = {m: text.count(m) for m in (README_START, README_END)}
    wrong = [f"{m} {n} times" for m, n in counts.items() if n != 1]
    if wrong:
        raise ValueError(f"the markers must each appear exactly once; found {', '.join(wrong)}")
    lookalikes = [m for m in _MARKER_LIKE.findall(text) if m not in (README_START, README_END)]
    if lookalikes:
        raise ValueError(f"{lookalikes[0]!r} looks like a misspelled marker; write {README_START} or {README_END}")
    head, _, rest = text.partition(README_START)
    if README_END not in rest:
        raise ValueError(f"{README_END} comes before {README_START}")
    _, _, tail = rest.partition(README_END)
    return head + README_START, README_END + tail


def _write_text(path: Path, text: str) -> None:
    with atomic_paths(path) as (tmp,):
        tmp.write_text(text)


def summarize(root: Path, readme: Path | None = None) -> tuple[list[dict[str, Any]], list[tuple[Path, str]]]:
    """Write ``summary.csv``, ``summary.md``, ``curves-SYSTEM.png`` (and the README's table) from the
    checked results; the rows and the rejected files ``(path, problem)``, which count nowhere.

    Writes nothing when no file can be used (no rows then).

    Raises:
        ValueError: ``readme``'s markers are not each found once (nothing is written then).
    """
    results, rejected = load_results(root)
    parts = readme_parts(readme.read_text()) if readme is not None else None
    if not results:
        return [], rejected
    rows = [_row(system, method, everything) for (system, method), everything in sorted(results.items())]
    add_regret(rows, results)
    table = io.StringIO(newline="")
    writer = csv.DictWriter(table, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    _write_text(root / "summary.csv", table.getvalue())
    lines = ["| system | method | seeds x episodes | mean [95 % CI] | IQM | regret to the DP optimum "
             "| real steps used | ms/action | seed means |",
             "|---|---|---|---|---:|---:|---:|---:|---|"]
    lines += [_table_line(r) for r in rows]
    _write_text(root / "summary.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    if parts is not None:
        head, tail = parts
        _write_text(readme, f"{head}\n" + "\n".join(lines) + f"\n{tail}")
    plot_curves(root, results)
    return rows, rejected


def _row(system: str, method: str, everything: list[dict[str, Any]]) -> dict[str, Any]:
    """One line of the summary: the seeds that did not fail, pooled (numbers None if every seed failed)."""
    results = [r for r in everything if not r["failed"]]
    row: dict[str, Any] = {"system": system, "method": method, "seeds": len(results),
                           "failed_seeds": len(everything) - len(results)}
    if not results:
        return {**row, **dict.fromkeys(("episodes_per_seed", "mean", "ci95_low", "ci95_high", "iqm", "seed_means",
                                        "real_steps", "model_data_steps", "ms_per_action"))}
    per_seed = [np.asarray(r["returns"], dtype=np.float64) for r in results]
    lo, hi = hierarchical_ci(per_seed, resamples=2000)
    timed = [r["ms_per_action"] for r in results if "ms_per_action" in r]
    return {
        **row,
        "episodes_per_seed": int(np.median([len(x) for x in per_seed])),
        "mean": float(np.mean([x.mean() for x in per_seed])), "ci95_low": lo, "ci95_high": hi,
        "iqm": iqm(np.concatenate(per_seed)),
        "seed_means": " ".join(f"{x.mean():.1f}" for x in per_seed),
        "real_steps": int(np.median([r["curve"][-1][0] for r in results])),
        "model_data_steps": int(results[0].get("model_steps", 0)),
        "ms_per_action": float(np.median(timed)) if timed else None,
    }


def _table_line(r: dict[str, Any]) -> str:
    failed = f" ({r['failed_seeds']} failed)" if r["failed_seeds"] else ""
    if not r["seeds"]:
        return f"| {r['system']} | {r['method']} | 0{failed} | every seed failed |  |  |  |  |  |"
    ms = f"{r['ms_per_action']:.0f}" if r["ms_per_action"] is not None else ""
    seeds = f"{r['seeds']} x {r['episodes_per_seed']}{failed}"
    return (f"| {r['system']} | {r['method']} | {seeds} | "
            f"{r['mean']:.1f} [{r['ci95_low']:.1f}, {r['ci95_high']:.1f}] | {r['iqm']:.1f} | "
            f"{_regret(r)} | {_steps(r)} | {ms} | {r['seed_means']} |")


def _regret(row: dict[str, Any]) -> str:
    if row["regret_pct"] is None:
        return ""
    return "reference" if row["method"] == REFERENCE.get(row["system"]) else f"{row['regret_pct']:.1f} %"


def _steps(row: dict[str, Any]) -> str:
    """Real steps used; for the shipped model's methods, the transitions its training data held."""
    if row["model_data_steps"]:
        return f"0 (+ {row['model_data_steps']:,} in the shipped model's data)"
    return f"{row['real_steps']:,}"


def plot_curves(root: Path, results: dict[tuple[str, str], list[dict[str, Any]]]) -> None:
    """``curves-SYSTEM.png`` from checked results (:func:`load_results`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for system in sorted({s for s, _ in results}):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for (s, method), rs in sorted(results.items()):
            rs = [r for r in rs if not r["failed"]]
            if s != system or not rs:
                continue
            xs = sorted({p[0] for r in rs for p in r.get("curve", [])})
            mean, lo, hi = [], [], []
            for x in xs:
                vals = np.array([p[1] for r in rs for p in r["curve"] if p[0] == x])
                mean.append(vals.mean())
                ci = bootstrap_ci(vals)
                lo.append(ci[0])
                hi.append(ci[1])
            style = "o-" if len(xs) > 1 else "s"
            (line,) = ax.plot(xs, mean, style, label=f"{method} ({len(rs)} seeds)")
            ax.fill_between(xs, lo, hi, alpha=0.2, color=line.get_color())
        if not ax.lines:  # every seed of every method of the system failed
            plt.close(fig)
            continue
        ax.set_xscale("symlog", linthresh=100)  # the planners' 0 and the loops' hundreds beside SAC's 20k
        ax.set_xlabel("real environment steps used (symlog)")
        ax.set_ylabel("held-out real return (mean of 20 episodes)")
        ax.set_title(f"{system}: return vs real steps, 95 % bootstrap band over seeds")
        ax.legend(fontsize=8)
        fig.tight_layout()
        with atomic_paths(root / f"curves-{system}.png") as (tmp,):
            fig.savefig(tmp, dpi=110)
        plt.close(fig)


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


def _summarize_command(p: argparse.ArgumentParser, root: Path, readme: Path | None) -> int:
    """``summarize``: usage errors (exit 2) before any work; exit 1 if a result file was rejected."""
    if not root.is_dir():
        p.error(f"--root {root}: no such directory (the results are ROOT/SYSTEM/METHOD/seed-S.json)")
    if readme is not None:
        try:
            readme_parts(readme.read_text())
        except (OSError, UnicodeDecodeError) as e:
            p.error(f"--readme {readme}: cannot be read ({getattr(e, 'strerror', None) or e})")
        except ValueError as e:
            p.error(f"--readme {readme}: {e}; the README was left unchanged")
    rows, rejected = summarize(root, readme)
    for path, problem in rejected:
        print(f"rejected {path}: {problem}", file=sys.stderr)
    if not rows:
        print(f"summarize: no usable result files under {root} (SYSTEM/METHOD/seed-S.json); nothing written",
              file=sys.stderr)
        return 1
    if rejected:
        print(f"summarize: {len(rejected)} result file(s) rejected and not counted", file=sys.stderr)
    return 1 if rejected else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("system", choices=sorted(METHODS))
    r.add_argument("--methods", required=True, help="comma-separated")
    r.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,2")
    r.add_argument("--episodes", type=int, default=20)
    r.add_argument("--root", type=Path, default=ROOT)
    r.add_argument("--checkpoint", help="a model file for the controllers instead of the shipped model")
    s = sub.add_parser("summarize")
    s.add_argument("--root", type=Path, default=ROOT)
    s.add_argument("--readme", type=Path, help="also write the table into this README, between its markers")
    args = p.parse_args(argv)
    if args.command == "summarize":
        return _summarize_command(p, args.root, args.readme)
    methods = args.methods.split(",")
    unknown = sorted(set(methods) - set(METHODS[args.system]))
    if unknown:
        p.error(f"unknown methods {unknown} for {args.system}; choose from {sorted(METHODS[args.system])}")
    if args.checkpoint:
        fixed = sorted(m for m in methods if not getattr(METHODS[args.system][m], "takes_checkpoint", False))
        if fixed:
            p.error(f"--checkpoint: methods {fixed} do not run a given model; only the controllers on a model do")
    run(args.system, methods, _seeds(args.seeds), episodes=args.episodes, root=args.root, checkpoint=args.checkpoint)
    return 0


if __name__ == "__main__":
    sys.exit(main())
