"""Control results that hold across seeds: every method, >= 5 seeds, >= 20 held-out real episodes each.

    python benchmarks/control_seeds.py run pendulum --methods energy,mppi --seeds 0-4
    python benchmarks/control_seeds.py run pendulum --methods mbrl-sac-mlp --jobs 2      # 2 cells at once
    python benchmarks/control_seeds.py run pendulum --methods sac-pixel --ray-address auto  # on a Ray cluster
    python benchmarks/control_seeds.py summarize --readme README.md   # table, CSV, curves, profiles; README's table

Each (system, method, seed) cell writes one result file, ``results/control/SYSTEM/METHOD/seed-S.json``,
atomically and as soon as it is done, so an interrupted run continues where it stopped (existing
files are skipped) and a benchmark longer than a session is finished by the next one. ``--jobs N``
runs N cells at once, each in its own process (the ``cell`` command, one torch thread), which writes
its own file: the same numbers as a serial run, timings aside. ``--ray-address`` runs every cell as a
task of that Ray cluster, this repository shipped as its working directory, and writes each file here
as its result returns (Ray is the optional extra ``pip install -e '.[ray]'``).

A result holds ``returns`` (the final held-out real episodes: seeds ``10,000 + 100 S + i``, the
same for every method of seed ``S``, none of them seen in training) and ``curve``: held-out mean
returns against the real environment steps used so far (a learning method's sample efficiency;
one point for methods that use no real steps, such as the planners on the shipped model and
agents trained only in its dream, whose model was trained on ``model_steps`` real transitions).

``summarize`` pools the seeds with rliable (the optional extra ``pip install -e '.[bench]'``): a
method's returns are its (episodes x seeds) matrix, and rliable's stratified bootstrap resamples
seeds, then episodes within them (``task_bootstrap``). It reports the mean of the seed means and
the interquartile mean (IQM) of all episodes, each with its 95 % interval, the probability of
improvement over the system's reference (else over its method of the highest IQM), per-seed means,
and the regret to the reference; ``summary.csv``, ``summary.md``, ``curves-SYSTEM.png`` (one line per
method, its interval band across seeds) and ``profiles-SYSTEM.png`` (rliable's performance profiles).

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
``mbrl-sac`` and ``mbrl-planner`` (``lagnet mbrl`` from no data; its planner the ``energy`` controller),
``mbrl-sac-mlp`` and ``mbrl-planner-mlp`` (the same loops and budgets on the latent-MLP baseline: the
shipped angle recipe with an MLP transition; its planner MPPI, as energy shaping needs a learned
``D`` and ``V``), ``mbrl-planner-mppi`` (the Lagrangian loop with that MPPI planner: the like-for-like
pair), ``dp`` (value iteration in the shipped model's coordinates, the pendulum's default controller),
and the reference ``dp-true``: finite-horizon dynamic programming on the true physics and reward,
acting on the true state (the physical limit; not a controller of pixels). Every pendulum method
reports its regret to ``dp-true`` on the same episodes: ``100 (R_ref - R) / |R_ref|`` of the mean
returns over the episodes both played. Acrobot: ``cem-energy``, ``shooting-energy``, ``dqn-state``,
``dqn-pixel`` (DQN with ``SmallCNN`` on the pixel env), ``dqn-dream``, ``mbrl-dqn``, ``mbrl-dqn-mlp``.
The cartpole's tasks are benchmarks of their own, ``cartpole-balance`` (``lqr``, ``cem``) and
``cartpole-swingup`` (``energy``, ``mppi-prior``): on the shipped model through its encoder on the pixel
env, and as ``METHOD-analytic`` on the true physics (``world_model.control.analytic``) and the true
reward on the state env, the reference (``mppi-analytic`` is MPPI with 512 samples x 60 steps); and
``ppo-pixel`` (PPO with ``SmallCNN`` on each task's pixel env, 100,000 real steps); for the balance also
``dqn-dream`` (DQN, rl-baselines3-zoo's CartPole-v1 settings, 50,000 steps) and ``ppo-dream`` (PPO, its
settings: 8 batched dreams x 32 steps per update, 100,000 steps), both only in the shipped model's dream
on its latent, evaluated on the pixel env through its encoder.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import random
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: This checkout: the benchmark runs its own code (installed or not, and in every cell's process).
REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import lagnet_envs  # noqa: E402, F401 - registers the ids
import world_model as wm  # noqa: E402
from world_model.control import controllers as control  # noqa: E402
from world_model.control.plan import REAL_PIXEL_IDS, episode_returns, play_episode, real_env_id  # noqa: E402
from world_model.model.checkpoint import atomic_paths  # noqa: E402
from world_model.training.trainer import TrainingDiverged  # noqa: E402

ROOT = REPO / "results" / "control"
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
    if algo == "PPO":
        defaults = {}
    elif algo == "SAC":
        defaults = {"learning_starts": 1000}
    elif algo == "DQN":  # rl-baselines3-zoo's Acrobot-v1 hyperparameters
        defaults = {"learning_rate": 6.3e-4, "batch_size": 128, "buffer_size": 50_000, "learning_starts": 0,
                    "gamma": 0.99, "target_update_interval": 250, "train_freq": 4, "gradient_steps": -1,
                    "exploration_fraction": 0.12, "exploration_final_eps": 0.1,
                    "policy_kwargs": {"net_arch": [256, 256]}}
    return getattr(sb3, algo)(kwargs.pop("policy", "MlpPolicy"), env, seed=seed, verbose=0, device="cpu",
                              **{**defaults, **kwargs})


def _real_agent(system: str, seed: int, episodes: int, env_id: str, *, algo: str | None = None,
                steps: int | None = None, **kwargs: Any) -> dict[str, Any]:
    """An SB3 agent (default: SAC for a Box action, DQN otherwise) trained and evaluated on the real env ``env_id``."""
    if algo is None:
        algo = "SAC" if system == "pendulum" else "DQN"
    agent = _agent(algo, gym.make(env_id), seed, **kwargs)
    held_out = gym.make(env_id)
    policy = lambda obs: agent.predict(obs, deterministic=True)[0]  # noqa: E731
    steps = steps or AGENT_STEPS[system]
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


#: PPO on CartPole-v1 (rl-baselines3-zoo's hyperparameters, its 100k-step budget; constant rates).
PPO_CARTPOLE = {"n_steps": 32 * 8, "batch_size": 256, "gae_lambda": 0.8, "gamma": 0.98, "n_epochs": 20,
                "ent_coef": 0.0, "learning_rate": 1e-3, "clip_range": 0.2}


def pixel_ppo_method(system: str, *, task: str, steps: int) -> Callable[..., dict[str, Any]]:
    """PPO with :class:`~world_model.dream.policies.SmallCNN` on the pixel env of ``system``'s ``task``,
    for ``steps`` real steps, evaluated on the same env's held-out episodes."""

    def run(benchmark: str, seed: int, episodes: int) -> dict[str, Any]:
        from world_model.dream.policies import SmallCNN

        return {**_real_agent(system, seed, episodes, real_env_id(system, task), algo="PPO", steps=steps,
                              policy="CnnPolicy", policy_kwargs={"features_extractor_class": SmallCNN},
                              **PPO_CARTPOLE), "task": task}

    return run


#: rl-baselines3-zoo's DQN hyperparameters for CartPole-v1 (50,000 steps).
DQN_CARTPOLE = {"learning_rate": 2.3e-3, "batch_size": 64, "buffer_size": 100_000, "learning_starts": 1000,
                "gamma": 0.99, "target_update_interval": 10, "train_freq": 256, "gradient_steps": 128,
                "exploration_fraction": 0.16, "exploration_final_eps": 0.04, "policy_kwargs": {"net_arch": [256, 256]}}


def dream_agent_method(algo: str, steps: int, *, system: str | None = None, task: str | None = None,
                       num_envs: int = 1, **kwargs: Any) -> Callable[..., dict[str, Any]]:
    """An SB3 ``algo`` trained for ``steps`` only in the dream of the shipped model of ``system`` (default:
    the benchmark's) on its latent, then evaluated on the real pixel env of ``task`` through the model's
    encoder (:class:`~world_model.dream.wrappers.EncodeObservation`); ``kwargs`` over ``algo``'s defaults.
    ``num_envs > 1``: that many dreams batched in one :class:`~world_model.dream.sb3.DreamVecEnv` (for an
    on-policy ``algo``, whose ``n_steps`` is then per dream, as rl-baselines3-zoo's ``n_envs``)."""

    def run(benchmark: str, seed: int, episodes: int) -> dict[str, Any]:
        from world_model.dream.sb3 import DreamVecEnv
        from world_model.dream.wrappers import EncodeObservation

        model = wm.load_pretrained(system or benchmark)
        extra = {} if task is None else {"task": task}
        if num_envs > 1:
            dream = DreamVecEnv(num_envs, model, obs_type="latent", **extra)
        else:
            dream = gym.make("LagDream-v0", checkpoint=model, obs_type="latent", **extra)
        agent = _agent(algo, dream, seed, **kwargs)
        cpu = time.process_time()
        agent.learn(total_timesteps=steps)
        cpu = time.process_time() - cpu
        real = EncodeObservation(gym.make(real_env_id(model.config.system, task)), model)
        policy = lambda obs: agent.predict(obs, deterministic=True)[0]  # noqa: E731
        returns = episode_returns(real, policy, episode_seeds(seed, episodes))
        return {"returns": returns, "curve": [[0, float(np.mean(returns))]], "algo": algo, "dream_steps": steps,
                "dream_envs": num_envs, "train_cpu_seconds": cpu, "model_steps": model_steps(model),
                "task": task or ""}

    return run


def dp_reference_method(system: str, seed: int, episodes: int) -> dict[str, Any]:
    """Finite-horizon dynamic programming on the true physics and reward; the greedy policy on the true state."""
    from world_model.control import dp_reference

    tables = dp_reference.reference_tables(system)
    returns = dp_reference.reference_returns(tables, episode_seeds(seed, episodes), system)
    return {"returns": returns, "curve": [[0, float(np.mean(returns))]],
            "expected_optimum": dp_reference.expected_optimum(tables, system),
            "grid": [tables.grid.angles, tables.grid.velocities], "velocity_bound": tables.grid.velocity_bound,
            "torques": len(tables.torques), "horizon": tables.horizon}


#: The latent-MLP baseline of each shipped angle recipe: the same auto-encoder, phases and budgets, with the
#: Lagrangian transition replaced by an MLP ``z' = z + dt f(z, u)`` of the same width (``transition="mlp"``).
BASELINE_PRESETS = {"pendulum": "pendulum-angles", "acrobot": "acrobot-angles"}


def baseline_preset(system: str) -> str:
    """The name of ``system``'s latent-MLP preset, registered (once) beside the model presets."""
    from world_model.model.config import PRESETS, preset

    base = preset(BASELINE_PRESETS[system])
    name = f"{base.name}-mlp"
    PRESETS.setdefault(name, base.replace(name=name, model={"transition": "mlp"}))
    return name


def mbrl_method(actor: str, *, iterations: int, controller: str = "",
                baseline: bool = False) -> Callable[..., dict[str, Any]]:
    """``lagnet mbrl`` from no data with ``actor``; its run directory is kept beside the result
    (``mbrl-runs/``, resumable); the curve is its own held-out evaluation after each iteration
    (``eval_episodes`` 20, seeds ``10,000 + S + i``), the final returns the benchmark's episodes.
    ``baseline``: the same loop and budget on the latent-MLP model (:func:`baseline_preset`)."""

    def run(system: str, seed: int, episodes: int) -> dict[str, Any]:
        from world_model import mbrl

        overrides: dict[str, Any] = {"actor": actor, "iterations": iterations, "eval_episodes": episodes, "seed": seed}
        if actor == "planner":
            overrides.update(controller=controller, initial_episodes=2, episodes=1)
        if baseline:
            overrides["model_preset"] = baseline_preset(system)
        config = mbrl.default_config(system, **overrides)
        name = f"{actor}-{controller or 'agent'}{'-mlp' if baseline else ''}-seed-{seed}"
        out = ROOT.parent / "mbrl-runs" / system / name
        resume = (out / "state.json").exists()
        if not resume or mbrl.read_state(out)["iteration"] < iterations:
            mbrl.run(config, out, resume=resume, progress=False)
        model, agent, config = mbrl.load_run(out)
        state = mbrl.read_state(out)
        returns = mbrl.evaluate_agent(model, agent, config, episode_seeds(seed, episodes))
        curve = [[row["real_steps"], row["eval_return"]] for row in state["history"]]
        return {"returns": returns, "curve": curve, "actor": actor, "controller": controller,
                "model_preset": config.model_preset, "transition": model.config.transition,
                "config": config.to_dict(), "mbrl_minutes": sum(t["total_s"] for t in state["timings"]) / 60}

    return run


METHODS: dict[str, dict[str, Callable[..., dict[str, Any]]]] = {
    "pendulum": {
        "dp": controller_method("dp"),
        "dp-true": dp_reference_method,
        "energy": controller_method("energy"),
        "mppi": controller_method("mppi"),
        "sac-state": state_agent_method,
        "sac-dream": dream_agent_method("SAC", AGENT_STEPS["pendulum"]),
        "sac-pixel": pixel_agent_method,
        "mbrl-planner": mbrl_method("planner", iterations=4, controller="energy"),
        "mbrl-sac": mbrl_method("agent", iterations=5),
        # The latent-MLP baseline in the same loops: energy shaping needs a learned D and V, so its planner
        # is MPPI, beside the Lagrangian model's MPPI loop (the like-for-like pair).
        "mbrl-sac-mlp": mbrl_method("agent", iterations=5, baseline=True),
        "mbrl-planner-mlp": mbrl_method("planner", iterations=4, controller="mppi", baseline=True),
        "mbrl-planner-mppi": mbrl_method("planner", iterations=4, controller="mppi"),
    },
    # The cartpole's tasks: controllers on the true physics (state env), and on the shipped model (pixels).
    "cartpole-balance": {
        "lqr-analytic": analytic_method("lqr", system="cartpole", task="balance"),
        "cem-analytic": analytic_method("cem", system="cartpole", task="balance"),
        "lqr": controller_method("lqr", system="cartpole", task="balance"),
        "cem": controller_method("cem", system="cartpole", task="balance"),
        "ppo-pixel": pixel_ppo_method("cartpole", task="balance", steps=100_000),
        "dqn-dream": dream_agent_method("DQN", 50_000, system="cartpole", task="balance", **DQN_CARTPOLE),
        # rl-baselines3-zoo's CartPole-v1 PPO: 8 envs x 32 steps per update, its 100,000-step budget.
        "ppo-dream": dream_agent_method("PPO", 100_000, system="cartpole", task="balance", num_envs=8,
                                        **{**PPO_CARTPOLE, "n_steps": 32}),
    },
    "cartpole-swingup": {
        "energy-analytic": analytic_method("energy", system="cartpole", task="swingup"),
        "mppi-analytic": analytic_method("mppi", system="cartpole", task="swingup"),
        "mppi-prior-analytic": analytic_method("mppi-prior", system="cartpole", task="swingup"),
        "energy": controller_method("energy", system="cartpole", task="swingup"),
        "mppi-prior": controller_method("mppi-prior", system="cartpole", task="swingup"),
        "ppo-pixel": pixel_ppo_method("cartpole", task="swingup", steps=100_000),
    },
    "acrobot": {
        "cem-energy": controller_method("cem-energy"),
        "shooting-energy": controller_method("shooting-energy"),
        "dqn-state": state_agent_method,
        "dqn-dream": dream_agent_method("DQN", 50_000),
        "dqn-pixel": pixel_agent_method,
        "mbrl-dqn": mbrl_method("agent", iterations=20),
        "mbrl-dqn-mlp": mbrl_method("agent", iterations=20, baseline=True),
    },
}


#: The reference method of each system: every method of the system reports its regret to it.
REFERENCE = {"pendulum": "dp-true"}

# --------------------------------------------------------------------------- running


def result_path(root: Path, system: str, method: str, seed: int) -> Path:
    return root / system / method / f"seed-{seed}.json"


def run_cell(system: str, method: str, seed: int, *, episodes: int, checkpoint: str | None = None) -> dict[str, Any]:
    """One (method, seed) cell: its result as the file holds it (a seed whose fit diverged is a result too)."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - the legacy global stream, for any library that draws from it
    random.seed(seed)
    options = {"checkpoint": checkpoint} if checkpoint else {}
    t0 = time.perf_counter()
    try:
        result = METHODS[system][method](system, seed, episodes, **options)
    except TrainingDiverged as e:  # a failed seed is a result too: summarize counts it
        result = {"returns": [], "curve": [], "failed": str(e)}
    result.update({"system": system, "method": method, "seed": seed, "episodes": episodes,
                   "episode_seeds": episode_seeds(seed, episodes),
                   "wall_seconds": time.perf_counter() - t0, "threads": torch.get_num_threads()})
    return result


#: What a result file may differ in between two runs of the same cell (timings, nothing else).
TIMING_KEYS = ("wall_seconds", "ms_per_action", "mbrl_minutes", "train_cpu_seconds")


def result_text(result: dict[str, Any]) -> str:
    return json.dumps(result, indent=1) + "\n"


def write_result(path: Path, result: dict[str, Any]) -> None:
    """Write ``result`` to ``path`` atomically (a temporary file, then a rename): complete or absent."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_paths(path) as (tmp,):
        tmp.write_text(result_text(result))


def _report(system: str, method: str, seed: int, result: dict[str, Any]) -> None:
    if result.get("failed"):
        print(f"{system} {method} seed {seed}: failed ({result['failed']})", flush=True)
        return
    r = np.asarray(result["returns"])
    print(f"{system} {method} seed {seed}: {r.mean():.1f} +- {r.std():.1f} ({result['wall_seconds']:.0f} s)",
          flush=True)


def _cell_command(system: str, method: str, seed: int, episodes: int, checkpoint: str | None,
                  out: Path | None) -> list[str]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "cell", system, method, str(seed),
           "--episodes", str(episodes)]
    if checkpoint:
        cmd += ["--checkpoint", checkpoint]
    if out is not None:
        cmd += ["--out", str(out)]
    return cmd


def _ray_cell(cmd_tail: list[str]) -> str:
    """On a Ray worker: run one cell of this script (shipped in the job's working directory) and return its
    result file's text."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        subprocess.run([sys.executable, "benchmarks/control_seeds.py", *cmd_tail, "--out", str(out)], check=True)
        return out.read_text()


def import_ray():
    """Ray, or an ImportError that names the optional extra to install."""
    try:
        import ray
    except ImportError:
        raise ImportError("--ray-address needs Ray, an optional extra: pip install -e '.[ray]' "
                          "(or pip install 'ray[default]')") from None
    return ray


def run(system: str, methods: list[str], seeds: list[int], *, episodes: int, root: Path,
        checkpoint: str | None = None, jobs: int = 1, ray_address: str | None = None) -> int:
    """Run every (method, seed) cell of ``system`` that has no result file under ``root`` yet.

    ``jobs == 1``: one after the other in this process. ``jobs > 1``: that many cells at once, each in
    its own process (this script's ``cell`` command), which writes its own file. ``ray_address``: every
    cell as a task of that Ray cluster (this repository is its working directory), written here as its
    result comes back. Each result file is written atomically, as soon as its cell is done, so an
    interrupted run resumes per cell. The exit status: 0, or 1 if a cell's process failed.
    """
    torch.set_num_threads(1)
    todo = []
    for method in methods:
        for seed in seeds:
            path = result_path(root, system, method, seed)
            if path.exists():
                print(f"{system} {method} seed {seed}: done already ({path})", flush=True)
            else:
                todo.append((method, seed, path))
    if ray_address is not None:
        return _run_on_ray(system, todo, episodes=episodes, checkpoint=checkpoint, address=ray_address)
    if jobs == 1:
        for method, seed, path in todo:
            result = run_cell(system, method, seed, episodes=episodes, checkpoint=checkpoint)
            write_result(path, result)
            _report(system, method, seed, result)
        return 0
    import subprocess
    from concurrent.futures import ThreadPoolExecutor

    def one(cell: tuple[str, int, Path]) -> tuple[str, int, subprocess.CompletedProcess]:
        method, seed, path = cell
        cmd = _cell_command(system, method, seed, episodes, checkpoint, path)
        return method, seed, subprocess.run(cmd, capture_output=True, text=True)

    failed = 0
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        for method, seed, proc in pool.map(one, todo):
            sys.stdout.write(proc.stdout)
            if proc.returncode != 0:
                failed += 1
                print(f"{system} {method} seed {seed}: its process exited with {proc.returncode}; no result "
                      f"written:\n{proc.stderr[-2000:]}", file=sys.stderr, flush=True)
    return 1 if failed else 0


def _run_on_ray(system: str, todo: list[tuple[str, int, Path]], *, episodes: int, checkpoint: str | None,
                address: str) -> int:
    ray = import_ray()
    ray.init(address=address, runtime_env={"working_dir": str(REPO),
                                           "excludes": [".git", "results", "**/__pycache__", "*.egg-info"]})
    module = sys.modules[_ray_cell.__module__]
    if module.__name__ != "__main__":  # imported (as the tests do): a worker cannot import it by name
        ray.cloudpickle.register_pickle_by_value(module)
    remote = ray.remote(num_cpus=1)(_ray_cell)
    pending = {remote.remote(_cell_command(system, m, s, episodes, checkpoint, None)[2:]): (m, s, p)
               for m, s, p in todo}
    failed = 0
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        method, seed, path = pending.pop(done[0])
        try:
            result = json.loads(ray.get(done[0]))
        except Exception as e:  # noqa: BLE001 - a remote failure is reported per cell, the others go on
            failed += 1
            print(f"{system} {method} seed {seed}: failed on the cluster ({e}); no result written",
                  file=sys.stderr, flush=True)
            continue
        write_result(path, result)
        _report(system, method, seed, result)
    return 1 if failed else 0


# --------------------------------------------------------------------------- summarizing


#: Bootstrap replications of the mean and IQM intervals, and of the probability of improvement, the
#: performance profiles (rliable's default for profiles) and the curves' bands; every bootstrap is seeded.
REPS, PROFILE_REPS, CURVE_REPS = 5_000, 2_000, 1_000
#: What to install for ``summarize``'s statistics.
STATS_EXTRA = "pip install -e '.[bench]' (rliable, with arch<8 and pandas<3)"


def import_rliable():
    """rliable's ``library`` and ``metrics``, or an ImportError that names the optional extra to install."""
    try:
        from rliable import library, metrics
    except ImportError as e:
        raise ImportError(f"summarize computes its statistics with rliable, an optional extra: {STATS_EXTRA} "
                          f"({e})") from None
    return library, metrics


def score_matrix(per_seed: list[np.ndarray]) -> np.ndarray:
    """One method's returns as rliable's ``(runs, tasks)`` matrix: the held-out episodes of each seed as the
    runs, the seeds as the tasks (its shortest seed's episode count), so that rliable's stratified
    bootstrap with ``task_bootstrap`` resamples seeds, then episodes within each: the hierarchical
    bootstrap of a seeded benchmark."""
    n = min(len(x) for x in per_seed)
    return np.stack([np.asarray(x[:n], dtype=np.float64) for x in per_seed], axis=1)


def _seeded(fn: Callable[[], Any]) -> Any:
    """``fn()`` with numpy's global stream seeded (rliable's stratified bootstrap draws from it), then restored."""
    state = np.random.get_state()  # noqa: NPY002
    np.random.seed(0)  # noqa: NPY002
    try:
        return fn()
    finally:
        np.random.set_state(state)  # noqa: NPY002


def aggregates(per_seed: list[np.ndarray], *, reps: int | None = None) -> dict[str, float]:
    """rliable's mean (of the seed means) and interquartile mean (of all episodes), each with its stratified
    bootstrap 95 % interval (seeds, then episodes within them)."""
    library, metrics = import_rliable()
    matrix = score_matrix(per_seed)

    def both(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_mean(x), metrics.aggregate_iqm(x)])

    point, interval = _seeded(lambda: library.get_interval_estimates(
        {"m": matrix}, both, task_bootstrap=True, reps=reps or REPS, random_state=None))
    (mean, iqm_), ((lo, iqm_lo), (hi, iqm_hi)) = point["m"], interval["m"]
    return {"mean": float(mean), "ci95_low": float(lo), "ci95_high": float(hi),
            "iqm": float(iqm_), "iqm_ci95_low": float(iqm_lo), "iqm_ci95_high": float(iqm_hi)}


def probability_of_improvement(x: list[dict[str, Any]], y: list[dict[str, Any]], *,
                               reps: int | None = None) -> tuple[float, float, float] | None:
    """rliable's probability that an episode of ``x`` returns more than one of ``y`` (Mann-Whitney per seed,
    averaged over the seeds both ran), with its 95 % interval; None if they share no seed."""
    library, _ = import_rliable()
    xs = {r["seed"]: np.asarray(r["returns"], dtype=np.float64) for r in x if not r["failed"]}
    ys = {r["seed"]: np.asarray(r["returns"], dtype=np.float64) for r in y if not r["failed"]}
    common = sorted(set(xs) & set(ys))
    if not common:
        return None
    mx, my = score_matrix([xs[s] for s in common]), score_matrix([ys[s] for s in common])

    def poi(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.array([improvement_probability(a, b)])

    point, interval = _seeded(lambda: library.get_interval_estimates({"p": [mx, my]}, poi, reps=reps or PROFILE_REPS))
    return float(point["p"][0]), float(interval["p"][0][0]), float(interval["p"][1][0])


def improvement_probability(x: np.ndarray, y: np.ndarray) -> float:
    """rliable's ``metrics.probability_of_improvement`` of ``(runs, tasks)`` matrices, vectorised: per task
    the Mann-Whitney ``U / (n_x n_y)``, ``P(x > y) + P(x = y) / 2`` over all pairs of runs, averaged over
    the tasks (the same numbers, shown by a test, without scipy's per-call cost in each bootstrap replication)."""
    greater = (x[:, None, :] > y[None, :, :]).mean(axis=(0, 1))
    ties = (x[:, None, :] == y[None, :, :]).mean(axis=(0, 1))
    return float(np.mean(greater + 0.5 * ties))


def score_distribution(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """rliable's score distribution (its default performance profile), vectorised over the thresholds: the
    fraction of all ``scores`` above each ``tau``."""
    return (np.asarray(scores).reshape(-1)[:, None] > np.asarray(taus)[None, :]).mean(axis=0)


def mean_interval(values: list[float], *, reps: int | None = None) -> tuple[float, float]:
    """rliable's bootstrap 95 % interval of the mean of ``values`` (one per seed)."""
    library, metrics = import_rliable()
    x = np.asarray(values, dtype=np.float64)[:, None]
    if len(x) < 2:
        return float(x.mean()), float(x.mean())
    _, interval = _seeded(lambda: library.get_interval_estimates(
        {"m": x}, lambda s: np.array([metrics.aggregate_mean(s)]), reps=reps or CURVE_REPS, random_state=None))
    return float(interval["m"][0][0]), float(interval["m"][1][0])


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
    add_improvement(rows, results)
    table = io.StringIO(newline="")
    writer = csv.DictWriter(table, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    _write_text(root / "summary.csv", table.getvalue())
    lines = TABLE_HEADER + [_table_line(r) for r in rows]
    _write_text(root / "summary.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    if parts is not None:
        head, tail = parts
        _write_text(readme, f"{head}\n" + "\n".join(lines) + f"\n{tail}")
    plot_curves(root, results)
    plot_profiles(root, results)
    return rows, rejected


#: The summary's columns of numbers, None when every seed of a method failed.
NUMBERS = ("episodes_per_seed", "mean", "ci95_low", "ci95_high", "iqm", "iqm_ci95_low", "iqm_ci95_high",
           "seed_means", "real_steps", "model_data_steps", "ms_per_action")


def _row(system: str, method: str, everything: list[dict[str, Any]]) -> dict[str, Any]:
    """One line of the summary: the seeds that did not fail, pooled (numbers None if every seed failed)."""
    results = [r for r in everything if not r["failed"]]
    row: dict[str, Any] = {"system": system, "method": method, "seeds": len(results),
                           "failed_seeds": len(everything) - len(results)}
    if not results:
        return {**row, **dict.fromkeys(NUMBERS)}
    per_seed = [np.asarray(r["returns"], dtype=np.float64) for r in results]
    timed = [r["ms_per_action"] for r in results if "ms_per_action" in r]
    return {
        **row,
        "episodes_per_seed": int(np.median([len(x) for x in per_seed])),
        **aggregates(per_seed),
        "seed_means": " ".join(f"{x.mean():.1f}" for x in per_seed),
        "real_steps": int(np.median([r["curve"][-1][0] for r in results])),
        "model_data_steps": int(results[0].get("model_steps", 0)),
        "ms_per_action": float(np.median(timed)) if timed else None,
    }


def add_improvement(rows: list[dict[str, Any]], results: dict[tuple[str, str], list[dict[str, Any]]]) -> None:
    """Each row's probability of improvement (``poi``, ``poi_low``, ``poi_high``) over ``poi_vs``: its system's
    :data:`REFERENCE`, else the system's method of the highest IQM (None for that method itself)."""
    for row in rows:
        row.update(poi_vs=None, poi=None, poi_low=None, poi_high=None)
    for system in sorted({r["system"] for r in rows}):
        mine = [r for r in rows if r["system"] == system and r["seeds"]]
        if len(mine) < 2:
            continue
        vs = REFERENCE.get(system)
        if vs not in {r["method"] for r in mine}:
            vs = max(mine, key=lambda r: r["iqm"])["method"]
        for row in mine:
            if row["method"] == vs:
                continue
            p = probability_of_improvement(results[(system, row["method"])], results[(system, vs)])
            if p is not None:
                row.update(poi_vs=vs, poi=p[0], poi_low=p[1], poi_high=p[2])


#: The summary table's header.
TABLE_HEADER = ["| system | method | seeds x episodes | mean [95 % CI] | IQM [95 % CI] | P(improvement) [95 % CI] "
                "| regret to the DP optimum | real steps used | ms/action | seed means |",
                "|---|---|---|---|---|---|---:|---:|---:|---|"]


def _table_line(r: dict[str, Any]) -> str:
    failed = f" ({r['failed_seeds']} failed)" if r["failed_seeds"] else ""
    if not r["seeds"]:
        return f"| {r['system']} | {r['method']} | 0{failed} | every seed failed |  |  |  |  |  |  |"
    ms = f"{r['ms_per_action']:.0f}" if r["ms_per_action"] is not None else ""
    seeds = f"{r['seeds']} x {r['episodes_per_seed']}{failed}"
    poi = f"{r['poi']:.2f} [{r['poi_low']:.2f}, {r['poi_high']:.2f}] over {r['poi_vs']}" if r.get("poi") is not None \
        else ""
    return (f"| {r['system']} | {r['method']} | {seeds} | "
            f"{r['mean']:.1f} [{r['ci95_low']:.1f}, {r['ci95_high']:.1f}] | "
            f"{r['iqm']:.1f} [{r['iqm_ci95_low']:.1f}, {r['iqm_ci95_high']:.1f}] | {poi} | "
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
                ci = mean_interval(list(vals))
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


def plot_profiles(root: Path, results: dict[tuple[str, str], list[dict[str, Any]]]) -> None:
    """``profiles-SYSTEM.png``: rliable's performance profiles, the fraction of held-out episodes of each
    method (over its seeds) that return more than tau, with stratified bootstrap 95 % bands; tau runs from
    the 5th percentile of all the system's episodes to the best."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    library, _ = import_rliable()
    from rliable import plot_utils

    for system in sorted({s for s, _ in results}):
        scores = {method: score_matrix([np.asarray(r["returns"]) for r in rs if not r["failed"]])
                  for (s, method), rs in sorted(results.items()) if s == system and any(not r["failed"] for r in rs)}
        if not scores:
            continue
        every = np.concatenate([m.ravel() for m in scores.values()])
        lo, hi = np.quantile(every, [0.05, 1.0])  # a few runaway episodes would squeeze every other method
        taus = np.linspace(lo, hi, 101)
        profiles, bands = _seeded(lambda sc=scores, t=taus: library.create_performance_profile(
            sc, t, custom_profile_func=score_distribution, reps=PROFILE_REPS, task_bootstrap=True))
        colors = dict(zip(scores, plt.get_cmap("tab20").colors, strict=False))
        fig, ax = plt.subplots(figsize=(7, 4.5))
        plot_utils.plot_performance_profiles(profiles, taus, performance_profile_cis=bands, colors=colors,
                                             xlabel=r"held-out real return $\tau$", ax=ax)
        ax.set_ylabel(r"fraction of episodes with return > $\tau$")
        ax.set_title(f"{system}: performance profiles (rliable), 95 % bands")
        ax.legend([plt.Line2D([], [], color=colors[m]) for m in scores], list(scores), fontsize=7)
        fig.tight_layout()
        with atomic_paths(root / f"profiles-{system}.png") as (tmp,):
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
    try:
        import_rliable()
    except ImportError as e:
        p.error(str(e))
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


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return n


def _check_methods(p: argparse.ArgumentParser, system: str, methods: list[str], checkpoint: str | None) -> None:
    unknown = sorted(set(methods) - set(METHODS[system]))
    if unknown:
        p.error(f"unknown methods {unknown} for {system}; choose from {sorted(METHODS[system])}")
    if checkpoint:
        fixed = sorted(m for m in methods if not getattr(METHODS[system][m], "takes_checkpoint", False))
        if fixed:
            p.error(f"--checkpoint: methods {fixed} do not run a given model; only the controllers on a model do")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the (method, seed) cells that have no result file yet")
    r.add_argument("system", choices=sorted(METHODS))
    r.add_argument("--methods", required=True, help="comma-separated")
    r.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,2")
    r.add_argument("--episodes", type=_positive_int, default=20)
    r.add_argument("--root", type=Path, default=ROOT)
    r.add_argument("--checkpoint", help="a model file for the controllers instead of the shipped model")
    r.add_argument("--jobs", type=_positive_int, default=1,
                   help="cells run at once, each in its own process, one torch thread each (default 1: in this one)")
    r.add_argument("--ray-address", metavar="ADDRESS",
                   help="run every cell as a task on this Ray cluster (e.g. auto, or ray://HOST:10001; "
                        "needs the optional extra: pip install -e '.[ray]')")
    c = sub.add_parser("cell", help="one (method, seed) cell, as --jobs runs it in each process")
    c.add_argument("system", choices=sorted(METHODS))
    c.add_argument("method")
    c.add_argument("seed", type=int)
    c.add_argument("--episodes", type=_positive_int, default=20)
    c.add_argument("--checkpoint")
    c.add_argument("--out", type=Path, required=True, help="the result file to write (atomically)")
    s = sub.add_parser("summarize", help="the tables, intervals, profiles and curves of the result files")
    s.add_argument("--root", type=Path, default=ROOT)
    s.add_argument("--readme", type=Path, help="also write the table into this README, between its markers")
    args = p.parse_args(argv)
    if args.command == "summarize":
        return _summarize_command(p, args.root, args.readme)
    if args.command == "cell":
        _check_methods(p, args.system, [args.method], args.checkpoint)
        result = run_cell(args.system, args.method, args.seed, episodes=args.episodes, checkpoint=args.checkpoint)
        write_result(args.out, result)
        _report(args.system, args.method, args.seed, result)
        return 0
    methods = args.methods.split(",")
    _check_methods(p, args.system, methods, args.checkpoint)
    if args.ray_address is not None:
        if args.jobs != 1:
            p.error("--jobs and --ray-address: choose one (the cluster runs as many cells at once as it has CPUs)")
        try:
            import_ray()
        except ImportError as e:
            p.error(str(e))
    try:
        seeds = _seeds(args.seeds)
    except ValueError:
        seeds = []
    if not seeds:
        p.error(f"--seeds {args.seeds!r}: expected a range A-B (A <= B) or a comma-separated list of seeds >= 0")
    return run(args.system, methods, seeds, episodes=args.episodes, root=args.root,
               checkpoint=args.checkpoint, jobs=args.jobs, ray_address=args.ray_address)


if __name__ == "__main__":
    sys.exit(main())
