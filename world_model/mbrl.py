"""The model-based loop: act in the real env, fit the world model to everything seen, train the agent in the dream.

``lagnet mbrl pendulum --out runs/mbrl-pendulum`` runs :func:`run`. With ``--actor planner``
a controller of :mod:`world_model.control.controllers` on the current model acts on the pixels instead of
an agent, and there is no dream stage (as PETS). Iteration ``k``:

1. **collect**: ``episodes`` real episodes (``initial_episodes`` in iteration 0; or
   ``real_steps`` steps, the last episode cut short) in the real pixel env, through
   :class:`~world_model.dream.wrappers.EncodeObservation` with the current model; the actions
   come from the current agent (stochastic), or are uniform random while there is no agent
   yet. Each episode is stored whole, as a one-trajectory
   :class:`lagnet_envs.datasets.Dataset` (``data/real-KKK-EE.npz``).
2. **model**: all real episodes so far are cut into sequences of ``sequence_length``
   observations (every ``stride``-th start) and the world model is optimised on them for
   ``model_steps`` Adam steps of ``model.losses`` with the config's terms (and the angle
   model's arguments). A fresh model first trains from scratch for ``initial_model_steps``,
   split over the config's phases (auto-encoder warm-up, dynamics on frozen encodings,
   joint) in proportion to their epochs (see :func:`phase_plan`).
3. **dream**: the agent (created in iteration 0) continues learning for ``dream_steps``
   steps in ``LagDream-v0`` (``obs_type="latent"``, the model object as ``checkpoint``).
4. **evaluate** (optional): ``eval_episodes`` held-out real episodes, the same seeds in every
   iteration, deterministic actions. Their steps are not counted as used: nothing learns
   from them.

Outputs in ``out``: ``mbrl.csv`` (one row per iteration: real steps used so far, the mean
return of the collected and of the held-out episodes, the model losses), ``mbrl.png`` (the
curve), ``timings.csv`` (wall-clock seconds per stage, kept apart so that ``mbrl.csv`` is
reproducible), ``model.safetensors`` and ``agent.safetensors`` (the latest: load them with
:func:`world_model.load` and :func:`world_model.agent_checkpoint.load_agent`), and
``state.json``. The checkpoints of the last committed iteration are in ``ckpt/``: the model
(safetensors, with its optimizer), the agent (safetensors: its policy's and optimizers'
state dicts, with its constructor's arguments and training counters as JSON in the header)
and, for off-policy agents, the replay buffer (``.npz`` arrays). No SB3 zip is written.

**Nothing in a run directory executes code when loaded.** Every file is tensors, arrays or
JSON, read without pickle (``allow_pickle=False``; SB3's ``load`` and
``load_replay_buffer`` are never called): a file planted in a run directory can make a
resume fail, never run code (``docs/security.md``). A run directory of an older lagnet (an
SB3 ``agent-*.zip`` and a pickled ``replay-*.pkl``) is refused with a message saying so.

Exact resumption: every random draw of iteration ``k`` comes from seeds derived from
``(seed, k, stage)`` (:func:`stage_seed`), and each iteration starts from what is on disk
(model and optimizer, agent and replay buffer, the real episodes), in a fresh run as in a
resumed one, so there is no RNG state to carry: ``state.json``, written atomically, commits
an iteration and names its files. The other outputs (``mbrl.csv``, ``timings.csv``,
``mbrl.png``, the top-level model and agent) are derived from the committed state after it,
and again whenever a run starts on the directory, so after any interruption they are the
last committed iteration's. One process at a time: a run holds ``out/.lock`` (``flock``)
while it works, and another ``lagnet mbrl`` on the same directory is refused.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import os
import shutil
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from lagnet_envs import datasets
from world_model import agent_checkpoint
from world_model.agent_checkpoint import ALGOS
from world_model.dream.wrappers import EncodeObservation
from world_model.model import checkpoint
from world_model.model.checkpoint import CheckpointError
from world_model.model.config import Config, preset
from world_model.model.lagnetvip import LagNetViP, build
from world_model.training.trainer import LOSS_NAMES, TensorData, TrainingDiverged, flush_denormal

__all__ = [
    "MBRLConfig", "MBRLConfigError", "MBRLResult", "run", "default_config", "read_state", "load_run", "evaluate_agent",
    "EpisodeRecorder", "to_sequences", "ALGOS", "RunDirectoryError", "RunInUseError", "sync_outputs",
]

#: The real pixel env of each system.
REAL_ENV_IDS = {"pendulum": "LagPendulumPixel-v0", "acrobot": "LagAcrobotPixel-v0"}
# ALGOS: the SB3 algorithms the loop can train; SAC, TD3, DDPG need a Box action space, DQN a Discrete one.
_CONTINUOUS_ONLY = ("SAC", "TD3", "DDPG")
_DISCRETE_ONLY = ("DQN",)
#: Who acts in the real env (:class:`MBRLConfig` ``actor``).
ACTORS = ("agent", "planner")
#: Named sizes of :func:`default_config`.
SIZES = ("default", "tiny")
#: The random streams of one iteration (see :func:`stage_seed`).
STAGES = ("collect", "model", "agent", "dream", "init")
#: Held-out evaluation episodes are seeded ``EVAL_SEED + seed + i``, apart from the collection seeds.
EVAL_SEED = 10_000
STATE_FORMAT = "lagnet-mbrl"
#: 2: agent and replay buffer as safetensors and .npz; 1 (refused): an SB3 zip and a pickle.
STATE_VERSION = 2
#: The latest model and agent, copied from ``ckpt/`` after each commit.
MODEL_OUT, AGENT_OUT = "model.safetensors", "agent.safetensors"
#: Held (``flock``) by the process running in a directory.
LOCK_NAME = ".lock"
#: Files of an iteration, by kind: where they live and how they end.
_FILE_KINDS = {"model": ("ckpt", ".safetensors"), "agent": ("ckpt", ".safetensors"),
               "replay_buffer": ("ckpt", ".npz"), "data": ("data", ".npz")}


#: One line per :class:`MBRLConfig` field, for ``lagnet mbrl --help``.
OPTION_HELP = {
    "model_preset": "world-model preset of SYSTEM (architecture, optimiser, phases)",
    "checkpoint": "start from this model (a path, or a shipped name) instead of a fresh one",
    "actor": "who acts in the real env: agent (an SB3 agent trained in the dream) or planner (a controller "
             "on the current model, no policy: PETS-style)",
    "controller": "the planner of --actor planner (default: the system's default controller of lagnet plan)",
    "algo": f"SB3 agent, one of {', '.join(ALGOS)}",
    "iterations": "loop iterations (may grow on --resume)",
    "initial_episodes": "random-policy real episodes of the first iteration",
    "episodes": "real episodes per later iteration, acted by the agent",
    "real_steps": "if > 0: real steps per iteration instead of whole episodes (the last one cut short)",
    "sequence_length": "observations per world-model training sequence",
    "stride": "steps from one training sequence's start to the next within an episode",
    "initial_model_steps": "Adam steps that train a fresh model in the first iteration, over the preset's phases",
    "model_steps": "Adam steps of world-model fine-tuning per iteration",
    "batch_size": "sequences per Adam step (0: the model preset's)",
    "dream_steps": "agent steps in LagDream-v0 per iteration",
    "latent_noise": "LagDream-v0's latent_noise (rad/s per step)",
    "clip_reward": "clip dream rewards to the real task's range",
    "learning_starts": "off-policy agents: random steps before learning (first iteration)",
    "buffer_size": "off-policy agents: replay buffer size",
    "eval_episodes": "held-out real episodes after each iteration (not counted as used; 0: none)",
    "seed": "the only source of randomness of the run",
}


class MBRLConfigError(ValueError):
    """A bad :class:`MBRLConfig` value; ``field`` names it (the CLI turns it into the flag)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class RunDirectoryError(ValueError):
    """A run directory that cannot be used as asked: a missing, truncated, tampered or old-format
    file (``path`` names it), or a run that cannot be resumed with these options."""

    def __init__(self, message: str, *, path: os.PathLike | str | None = None) -> None:
        super().__init__(message)
        self.path = None if path is None else Path(path)


class RunInUseError(RunDirectoryError):
    """Another process is running in the directory (it holds ``out/.lock``)."""


#: The smallest value of each integer option.
_INT_MINIMUM = {
    "iterations": 1, "initial_episodes": 1, "episodes": 1, "real_steps": 0, "sequence_length": 2, "stride": 1,
    "initial_model_steps": 0, "model_steps": 0, "batch_size": 0, "dream_steps": 1, "learning_starts": 0,
    "buffer_size": 1, "eval_episodes": 0, "seed": 0,
}
#: The largest value of integer options that size an allocation.
_INT_MAXIMUM = {"buffer_size": agent_checkpoint.MAX_BUFFER_SIZE}


@dataclass(frozen=True)
class MBRLConfig:
    """The options of :func:`run`; the defaults (``default_config("pendulum")``) aim at the
    pendulum target of issue 8: at most 5,000 real steps (12 iterations x 2 episodes x 200
    steps = 4,800) in at most 15 minutes on one core. The step budgets follow from the CPU
    time per step of each stage (``timings.csv`` of a run reports the seconds per stage).

    Attributes:
        system: ``"pendulum"`` or ``"acrobot"``.
        model_preset: world-model preset of ``system`` (architecture and optimiser); ignored
            with ``checkpoint``.
        checkpoint: start from this model (a path or a shipped name) instead of a fresh one.
        actor: ``"agent"``: an SB3 agent, trained in the dream, acts (and ``algo``, ``dream_steps``
            and the replay options apply); ``"planner"``: a controller of :mod:`world_model.control.controllers`
            on the current model acts, with no policy and no dream stage (as PETS).
        controller: the planner of ``actor="planner"`` (a key of ``control.CONTROLLERS``; default
            the system's ``control.DEFAULT_CONTROLLER``).
        algo: the SB3 agent (``ALGOS``), with SB3's default hyperparameters.
        iterations: loop iterations (may grow on resume).
        initial_episodes: random-policy real episodes of iteration 0.
        episodes: real episodes per later iteration, acted by the agent.
        real_steps: if > 0, collect this many real steps in every iteration instead (the last
            episode cut short; the mean return is over the episodes that ended, NaN if none did).
        sequence_length: observations per training sequence (``T``, >= 2).
        stride: start of one sequence to the next within an episode (1: every window).
        initial_model_steps: Adam steps that train a fresh model in iteration 0, over the phases.
        model_steps: Adam steps of fine-tuning per iteration (after the initial training).
        batch_size: sequences per Adam step (0: the model preset's).
        dream_steps: agent steps in the dream per iteration.
        latent_noise, clip_reward: the dream's options (see ``LagDream-v0``).
        learning_starts, buffer_size: off-policy agents' (SAC, TD3, DDPG, DQN) replay settings.
        eval_episodes: held-out real episodes after each iteration (0: none).
        seed: the only source of randomness of the run.
    """

    system: str = "pendulum"
    model_preset: str = "pendulum-angles"
    checkpoint: str = ""
    actor: str = "agent"
    controller: str = ""
    algo: str = "SAC"
    iterations: int = 12
    initial_episodes: int = 2
    episodes: int = 2
    real_steps: int = 0
    sequence_length: int = 10
    stride: int = 1
    initial_model_steps: int = 600
    model_steps: int = 30
    batch_size: int = 64
    dream_steps: int = 1500
    latent_noise: float = 0.0
    clip_reward: bool = True
    learning_starts: int = 1000
    buffer_size: int = 100_000
    eval_episodes: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.system not in REAL_ENV_IDS:
            raise MBRLConfigError("system", f"unknown {self.system!r}; expected one of {sorted(REAL_ENV_IDS)}")
        if self.algo not in ALGOS:
            raise MBRLConfigError("algo", f"unknown {self.algo!r}; expected one of {ALGOS}")
        if self.actor not in ACTORS:
            raise MBRLConfigError("actor", f"unknown {self.actor!r}; expected one of {ACTORS}")
        from world_model.control.controllers import CONTROLLERS

        if not isinstance(self.controller, str) or (self.controller and self.controller not in CONTROLLERS):
            raise MBRLConfigError("controller", f"unknown {self.controller!r}; expected one of {sorted(CONTROLLERS)}")
        for name, low in _INT_MINIMUM.items():
            value, high = getattr(self, name), _INT_MAXIMUM.get(name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) or value < low or (
                high is not None and value > high
            ):
                bounds = f">= {low}" if high is None else f"in [{low}, {high}]"
                raise MBRLConfigError(name, f"must be an integer {bounds}, got {value!r}")
        if isinstance(self.latent_noise, bool) or not isinstance(self.latent_noise, (int, float)) or not (
            np.isfinite(self.latent_noise) and self.latent_noise >= 0
        ):
            raise MBRLConfigError("latent_noise", f"must be a finite number >= 0 (rad/s per step), got "
                                                  f"{self.latent_noise!r}")
        if not isinstance(self.clip_reward, bool):
            raise MBRLConfigError("clip_reward", f"must be True or False, got {self.clip_reward!r}")
        self._check_model_source()
        if self.algo in _CONTINUOUS_ONLY and self.system == "acrobot":
            raise MBRLConfigError("algo", f"{self.algo} needs continuous actions; the acrobot's are Discrete(3): "
                                          "use DQN, PPO or A2C")
        if self.algo in _DISCRETE_ONLY and self.system == "pendulum":
            raise MBRLConfigError("algo", f"{self.algo} needs discrete actions; the pendulum's are a Box: "
                                          "use SAC, TD3, DDPG, PPO or A2C")

    def _check_model_source(self) -> None:
        from lagnet_envs import EPISODE_STEPS

        if 0 < self.real_steps < self.sequence_length - 1:
            raise MBRLConfigError("real_steps", f"{self.real_steps} steps give no sequence of sequence_length "
                                  f"{self.sequence_length} observations; collect at least {self.sequence_length - 1}")
        if self.sequence_length > EPISODE_STEPS[self.system] + 1:
            raise MBRLConfigError("sequence_length", f"a {self.system} episode has at most "
                                  f"{EPISODE_STEPS[self.system] + 1} observations, got {self.sequence_length}")
        if not isinstance(self.checkpoint, str):
            raise MBRLConfigError("checkpoint", f"must be a path or a shipped name (a str), got {self.checkpoint!r}")
        if self.checkpoint:
            return
        try:
            model = preset(self.model_preset).model
        except ValueError as e:
            raise MBRLConfigError("model_preset", str(e)) from None
        system = model.system
        self._check_controller(model)
        if system != self.system:
            raise MBRLConfigError("model_preset", f"{self.model_preset!r} is a preset of the {system}, not of the "
                                  f"{self.system}")

    def _check_controller(self, model) -> None:
        from world_model.control.controllers import DEFAULT_CONTROLLER, ENERGY_CONTROLLERS

        name = self.controller or DEFAULT_CONTROLLER.get(self.system, "")
        if self.actor == "planner" and name in ENERGY_CONTROLLERS and model.coordinates != "angles":
            raise MBRLConfigError("model_preset", f"the {name!r} controller reads the learned energy of an angle "
                                  f"model; {self.model_preset!r} has {model.coordinates} coordinates")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def default_config(system: str = "pendulum", size: str = "default", **overrides: Any) -> MBRLConfig:
    """The loop's options for ``system``: ``size="default"`` (the issue's target) or ``"tiny"``
    (tests: the tiny model preset, one 200-step episode per iteration, tiny budgets)."""
    if size not in SIZES:
        raise MBRLConfigError("size", f"unknown {size!r}; expected one of {SIZES}")
    base: dict[str, Any] = {"system": system}
    if system == "acrobot":  # episodes last up to 500 steps; discrete torques
        base.update(model_preset="acrobot-angles", algo="DQN", initial_episodes=1, episodes=1, sequence_length=6)
    if size == "tiny":
        angles = "-angles" if overrides.get("actor") == "planner" else ""  # planners need an angle model
        base.update(model_preset=f"tiny-{system}{angles}", iterations=2, initial_episodes=1, episodes=1,
                    sequence_length=4, stride=4, initial_model_steps=8, model_steps=4, batch_size=8, dream_steps=128,
                    learning_starts=32, buffer_size=1_000, eval_episodes=1)
    return MBRLConfig(**{**base, **overrides})


@dataclass
class MBRLResult:
    """What :func:`run` leaves: the rows of ``mbrl.csv`` and the latest model and agent (safetensors files)."""

    history: list[dict[str, Any]]
    model_path: Path
    agent_path: Path
    out: Path


# --------------------------------------------------------------------------- seeds and files


def stage_seed(seed: int, iteration: int, stage: str) -> int:
    """The seed of ``stage`` (``STAGES``) of ``iteration``: independent streams, a function of the run's seed."""
    state = np.random.SeedSequence([seed, iteration, STAGES.index(stage)]).generate_state(1)[0]
    return int(state >> 1)  # < 2**31, as SB3 and gymnasium accept


def _write_json(path: Path, value: Any) -> None:
    with checkpoint.atomic_paths(path) as (tmp,):
        tmp.write_text(json.dumps(value, indent=1))


def _csv_text(rows: list[dict[str, Any]]) -> str:
    f = io.StringIO(newline="")
    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    return f.getvalue()


def _write_text(path: Path, text: str) -> bool:
    """Write ``text`` atomically unless ``path`` already holds it; whether it was written."""
    if path.is_file() and path.read_bytes() == text.encode():
        return False
    with checkpoint.atomic_paths(path) as (tmp,):
        with open(tmp, "w", newline="") as f:
            f.write(text)
    return True


def _copy(src: Path, dst: Path) -> None:
    """Copy atomically unless ``dst`` already holds the same bytes."""
    if dst.is_file() and dst.stat().st_size == src.stat().st_size and dst.read_bytes() == src.read_bytes():
        return
    with checkpoint.atomic_paths(dst) as (tmp,):
        shutil.copyfile(src, tmp)


def plot_curve(path: Path, history: list[dict[str, Any]], *, title: str) -> None:
    """A PNG of real return against real environment steps used (collected and held-out episodes)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - matplotlib is an install requirement
        raise ImportError("plotting the curve needs matplotlib: pip install matplotlib") from e
    steps = [row["real_steps"] for row in history]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(steps, [row["collect_return"] for row in history], marker="o", ms=3, label="collected episodes")
    if any(np.isfinite(row["eval_return"]) for row in history):
        ax.errorbar(steps, [row["eval_return"] for row in history], yerr=[row["eval_return_std"] for row in history],
                    marker="s", ms=3, capsize=2, label="held-out episodes (after the iteration)")
    ax.set_xlabel("real environment steps used")
    ax.set_ylabel("mean real return")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    with checkpoint.atomic_paths(path) as (tmp,):
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


# --------------------------------------------------------------------------- real episodes


class EpisodeRecorder(gym.Wrapper):
    """Records the current episode of a real pixel env: its frames, torques, rewards,
    terminations and true states, in the layout of a one-trajectory :class:`Dataset`.

    Wrap it in :class:`EncodeObservation` so that the agent sees latents while the raw
    frames are kept.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.frames: list[np.ndarray] = []
        self.torques: list[float] = []
        self.rewards: list[float] = []
        self.terminated: list[bool] = []
        self.states: list[np.ndarray] = []

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self.frames, self.states = list(obs), [info["state"]]  # the 3 frames of the first observation
        self.torques, self.rewards, self.terminated = [], [], []
        return obs, info

    def step(self, action):
        torque = float(np.asarray(self.env.unwrapped.task.torque(action)).reshape(()))
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.frames.append(obs[-1])
        self.torques.append(torque)
        self.rewards.append(float(reward))
        self.terminated.append(bool(terminated))
        self.states.append(info["state"])
        return obs, reward, terminated, truncated, info

    def episode(self, meta: dict[str, Any]) -> datasets.Dataset:
        """The episode so far as a Dataset of one trajectory (``T`` = its observations)."""
        return datasets.Dataset(
            np.stack(self.frames)[None],
            np.asarray(self.torques, np.float32).reshape(1, -1, 1),
            np.asarray(self.rewards, np.float32)[None],
            np.asarray(self.terminated, np.bool_)[None],
            np.stack(self.states).astype(np.float64)[None],
            meta={"system": self.env.unwrapped.task.system, **meta},
        )


def _real_env(model: LagNetViP, system: str) -> tuple[gym.Env, EpisodeRecorder]:
    recorder = EpisodeRecorder(gym.make(REAL_ENV_IDS[system]))
    return EncodeObservation(recorder, model), recorder


def _play(env: gym.Env, policy, seed: int, max_steps: int | None = None) -> tuple[float, bool]:
    """The return of one episode, and whether it ended (``False``: cut after ``max_steps``)."""
    obs, _ = env.reset(seed=seed)
    done, total, steps = False, 0.0, 0
    while not done and (max_steps is None or steps < max_steps):
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        total += float(reward)
        done = terminated or truncated
        steps += 1
    return total, done


class Collected(NamedTuple):
    episodes: list[datasets.Dataset]  # the last one cut short when collecting a number of steps
    returns: list[float]  # of the episodes that ended


def planner(model: LagNetViP, config: MBRLConfig, seed: int):
    """The controller of ``actor="planner"`` on ``model`` (it acts on pixel observations)."""
    from world_model.control.controllers import DEFAULT_CONTROLLER, make_controller

    return make_controller(config.controller or DEFAULT_CONTROLLER[config.system], model, seed=seed)


def _actor(model: LagNetViP, agent, config: MBRLConfig, seed: int, *, trained: bool, deterministic: bool):
    """The real env and ``policy(obs)`` of the actor, with its ``start(seed)`` to call at each episode
    and its name: the planner on pixels (once the model is ``trained``), the agent (stochastic unless
    ``deterministic``) on encoded latents, or uniform random actions before there is either."""
    if config.actor == "planner" and trained:
        env = EpisodeRecorder(gym.make(REAL_ENV_IDS[config.system]))
        ctrl = planner(model, config, seed)
        return env, env, (lambda obs: ctrl.predict(obs)[0]), ctrl.reset, "planner"
    env, recorder = _real_env(model, config.system)
    env.action_space.seed(seed)
    if agent is None:
        return env, recorder, (lambda obs: env.action_space.sample()), (lambda s: None), "random"
    return env, recorder, (lambda obs: agent.predict(obs, deterministic=deterministic)[0]), (lambda s: None), \
        config.algo


def collect(model: LagNetViP, agent, config: MBRLConfig, iteration: int) -> Collected:
    """Real episodes with the actor (the agent's stochastic actions, or the planner; uniform random
    before there is either): ``initial_episodes`` in iteration 0, ``episodes`` later, or
    ``real_steps`` steps in every iteration if that is set."""
    from stable_baselines3.common.utils import set_random_seed

    seed = stage_seed(config.seed, iteration, "collect")
    set_random_seed(seed)  # SB3 samples its stochastic actions from torch's global generator
    trained = iteration > 0 or bool(config.checkpoint)
    env, recorder, policy, start, source = _actor(model, agent, config, seed, trained=trained, deterministic=False)
    episodes = config.initial_episodes if iteration == 0 else config.episodes
    rng = np.random.default_rng(seed)
    out: list[datasets.Dataset] = []
    returns: list[float] = []
    used = 0
    while (used < config.real_steps) if config.real_steps else (len(out) < episodes):
        s = int(rng.integers(2**31))
        start(s)
        total, ended = _play(env, policy, s, (config.real_steps - used) if config.real_steps else None)
        out.append(recorder.episode({"policy": source, "iteration": iteration, "episode": len(out), "seed": s,
                                     "ended": ended}))
        used += out[-1].horizon - 1
        if ended:
            returns.append(total)
    env.close()
    return Collected(out, returns)


def evaluate_agent(model: LagNetViP, agent, config: MBRLConfig, seeds: list[int] | None = None) -> list[float]:
    """Returns of held-out real episodes of the actor (the agent's deterministic actions, or the
    planner): ``seeds``, by default ``eval_episodes`` seeds ``EVAL_SEED + seed + i``."""
    seeds = [EVAL_SEED + config.seed + i for i in range(config.eval_episodes)] if seeds is None else seeds
    env, _, policy, start, _ = _actor(model, agent, config, stage_seed(config.seed, 0, "agent"), trained=True,
                                      deterministic=True)
    returns = []
    for s in seeds:
        start(s)
        returns.append(_play(env, policy, s)[0])
    env.close()
    return returns


def to_sequences(episodes: list[datasets.Dataset], length: int, stride: int = 1) -> datasets.Dataset:
    """Cut trajectories into sequences of ``length`` observations starting every ``stride`` steps.

    A trajectory of ``T`` observations gives the windows starting at ``0, stride, ...,
    T - length``; one shorter than ``length`` (an acrobot episode that ended early) gives none.

    Raises:
        ValueError: no trajectory is long enough.
    """
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("frames", "actions", "rewards", "terminated", "states")}
    for ep in episodes:
        starts = np.arange(0, ep.horizon - length + 1, stride)
        if not len(starts):
            continue
        for n in range(len(ep)):
            obs = starts[:, None] + np.arange(length)  # (S, T)
            parts["frames"].append(ep.frames[n][starts[:, None] + np.arange(length + 2)])
            parts["actions"].append(ep.actions[n][obs[:, :-1]])
            parts["rewards"].append(ep.rewards[n][obs[:, :-1]])
            parts["terminated"].append(ep.terminated[n][obs[:, :-1]])
            parts["states"].append(ep.states[n][obs])
    if not parts["frames"]:
        longest = max((ep.horizon for ep in episodes), default=0)
        raise ValueError(f"no trajectory has {length} observations (the longest has {longest}); "
                         "lower sequence_length")
    meta = {"system": episodes[0].system, "source": "mbrl", "sequence_length": length, "stride": stride}
    return datasets.Dataset(*(np.concatenate(v) for v in parts.values()), meta=meta)


# --------------------------------------------------------------------------- the world model


def phase_plan(config: Config, steps: int) -> list[tuple[str, int]]:
    """How a fresh model spends ``steps`` Adam steps: the config's phases (``ae`` warm-up,
    ``dynamics`` with the encoder frozen, ``joint``) in proportion to their epochs.

    Without ``ae`` in the terms, or without warm-up epochs, all steps are joint.
    """
    tc = config.train
    ae = dyn = 0
    if "ae" in tc.terms:
        ae = round(steps * min(tc.warmup_epochs, tc.epochs) / tc.epochs)
        dyn = round(steps * max(0, min(tc.dynamics_warmup_epochs, tc.epochs - tc.warmup_epochs)) / tc.epochs)
    plan = [("ae", ae), ("dynamics", dyn), ("joint", steps - ae - dyn)]
    return [(phase, n) for phase, n in plan if n > 0]


def _phase_terms(config: Config, phase: str, *, angles: bool) -> tuple[str, ...]:
    """As training does: the warm-up reconstructs only; an angle model's dynamics phase fits ``L_lat``."""
    if phase == "ae":
        return ("ae",)
    if phase == "dynamics" and angles and "lat" in config.train.terms:
        return ("lat",)
    return config.train.terms


def fit_model(
    model: LagNetViP, optimizer: torch.optim.Optimizer, data: TensorData, *, phase: str, steps: int,
    batch_size: int, seed: int,
) -> dict[str, float]:
    """``steps`` Adam steps of ``phase`` on batches drawn with replacement; the mean losses, and
    ``skipped``: the steps whose loss was not finite, which change nothing.

    A fresh model's first dynamics steps see an encoder trained on a few hundred frames: its
    chart can still jump, and a sequence whose encoded velocity is far beyond the real ones
    makes the untrained dynamics overflow. Such a batch is skipped (as a mixed-precision loss
    scaler skips an overflowing step); the phase fails only if most of its batches do.

    Raises:
        TrainingDiverged: more than half of the phase's losses, or a weight, became NaN/inf.
    """
    config = model.run_config
    tc = config.train
    terms = _phase_terms(config, phase, angles=model.angles)
    for group in optimizer.param_groups:
        group["lr"] = tc.joint_lr if phase == "joint" and tc.joint_lr else tc.lr
    if phase == "dynamics" and model.angles:
        data.cache_encodings(model)
    gen = torch.Generator().manual_seed(seed)
    sums = dict.fromkeys(LOSS_NAMES, 0.0)
    skipped = 0
    model.train()
    for _ in range(steps):
        if phase == "ae":
            batch = data.observations(torch.randint(len(data) * data.horizon, (batch_size,), generator=gen))
        else:
            batch = data.batch(torch.randint(len(data), (batch_size,), generator=gen))
        losses = model.losses(batch, terms=terms, gamma=tc.gamma, reward_weight=tc.reward_weight,
                              freeze_encoder=phase == "dynamics", rollout_starts=tc.rollout_starts)
        if not torch.isfinite(losses.total):
            skipped += 1
            if skipped > steps // 2:
                raise TrainingDiverged(f"the world model's {phase} loss was not finite in {skipped} of its steps; "
                                       "the last committed iteration is kept. Lower the preset's lr or grad_clip")
            continue
        optimizer.zero_grad(set_to_none=True)
        losses.total.backward()
        if tc.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        optimizer.step()
        for k, v in zip(LOSS_NAMES, losses, strict=True):
            sums[k] += float(v.detach())
    data.encoded = None
    model.eval()
    if not all(bool(torch.isfinite(p).all()) for p in model.parameters()):
        raise TrainingDiverged(f"the world model's weights became NaN/inf in its {phase} phase (a non-finite "
                               "gradient); the last committed iteration is kept. Lower the preset's lr or grad_clip")
    return {**{k: v / max(1, steps - skipped) for k, v in sums.items()}, "skipped": skipped}


def _fresh_model(config: MBRLConfig) -> LagNetViP:
    if config.checkpoint:
        model = checkpoint.resolve_model(config.checkpoint)
        if model.config.system != config.system:
            raise MBRLConfigError("checkpoint", f"{config.checkpoint} is a model of the {model.config.system}, "
                                  f"not of the {config.system}")
        model.training_meta = {"epoch": 0, "history": [], "mbrl_start": config.checkpoint}
        return model
    run_config = preset(config.model_preset)
    torch.manual_seed(stage_seed(config.seed, 0, "init"))
    return build(run_config.replace(name=f"mbrl-{run_config.name}"))


def _optimizer(model: LagNetViP) -> torch.optim.Optimizer:
    tc = model.run_config.train
    return torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)


def train_model(
    model: LagNetViP, optimizer: torch.optim.Optimizer, data: TensorData, config: MBRLConfig, iteration: int,
    *, fresh: bool,
) -> dict[str, float]:
    """The model stage: the phases from scratch (a fresh model), then ``model_steps`` of fine-tuning;
    the last phase's mean losses and the steps skipped in all (see :func:`fit_model`)."""
    seed = stage_seed(config.seed, iteration, "model")
    batch = config.batch_size or model.run_config.train.batch_size
    plan = phase_plan(model.run_config, config.initial_model_steps) if fresh else []
    if fresh:  # the reward head predicts normalised rewards, fitted on the first data (as training does)
        model.reward_mean.fill_(float(data.rewards.mean()))
        model.reward_std.fill_(float(data.rewards.std().clamp_min(1e-6)))
    plan.append(("joint", config.model_steps))
    losses: dict[str, float] = {}
    skipped = 0
    with flush_denormal():
        for i, (phase, steps) in enumerate(plan):
            if steps:
                losses = fit_model(model, optimizer, data, phase=phase, steps=steps, batch_size=batch, seed=seed + i)
                skipped += int(losses["skipped"])
    return {**losses, "skipped": skipped}  # the last phase's losses, every phase's skipped steps


# --------------------------------------------------------------------------- the agent


def _dream_vec_env(model: LagNetViP, config: MBRLConfig):
    from stable_baselines3.common.vec_env import DummyVecEnv

    kwargs = {"checkpoint": model, "obs_type": "latent", "latent_noise": config.latent_noise,
              "clip_reward": config.clip_reward}
    return DummyVecEnv([lambda: gym.make("LagDream-v0", **kwargs)])


#: The SB3 policy of every agent of the loop.
POLICY = "MlpPolicy"


def _agent_kwargs(config: MBRLConfig) -> dict[str, Any]:
    """The constructor's keyword arguments of the loop's agent (stored in its file, checked on load)."""
    kwargs: dict[str, Any] = {"seed": stage_seed(config.seed, 0, "agent")}
    if config.algo not in ("PPO", "A2C"):
        kwargs.update(learning_starts=config.learning_starts, buffer_size=config.buffer_size)
    return kwargs


def _new_agent(config: MBRLConfig, venv):
    import stable_baselines3 as sb3

    return getattr(sb3, config.algo)(POLICY, venv, verbose=0, device="cpu", **_agent_kwargs(config))


def _has_buffer(agent) -> bool:
    return getattr(agent, "replay_buffer", None) is not None


def train_agent(agent, model: LagNetViP, config: MBRLConfig, iteration: int):
    """The dream stage: ``dream_steps`` more steps of ``agent`` (created if ``None``) in ``LagDream-v0``."""
    venv = _dream_vec_env(model, config)
    seed = stage_seed(config.seed, iteration, "dream")
    if agent is None:
        agent = _new_agent(config, venv)
    else:
        agent.set_env(venv)  # force_reset: the episode starts from a fresh, seeded dream
    agent.set_random_seed(seed)  # global generators, the action space and the dream's resets
    agent.learn(total_timesteps=config.dream_steps, reset_num_timesteps=False)
    return agent


# --------------------------------------------------------------------------- the run directory


@contextlib.contextmanager
def lock_run(out: str | os.PathLike) -> Iterator[None]:
    """Hold ``out/.lock`` (``flock``, created with ``out`` if need be) for the block: one process per run.

    Raises:
        RunInUseError: another process holds it (the lock is not waited for).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # no flock on this platform (Windows): runs are not locked there
        yield
        return
    fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _in_use(out, fd) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield
    finally:
        os.close(fd)  # releases the lock


def _in_use(out: Path, fd: int) -> RunInUseError:
    holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
    who = f"process {holder}" if holder.isdigit() else "another process"
    return RunInUseError(f"{out} is in use: {who} is running lagnet mbrl there (it holds {out / LOCK_NAME}); "
                         "wait for it to finish, or pass another --out", path=out / LOCK_NAME)


def check_not_in_use(out: str | os.PathLike) -> None:
    """Raise :class:`RunInUseError` if a process is running in ``out`` (nothing is created)."""
    if (Path(out) / LOCK_NAME).is_file():
        with lock_run(out):
            pass


def _state_error(path: Path, message: str) -> RunDirectoryError:
    return RunDirectoryError(f"{path} {message}; restore it, or start the run again with --overwrite (or another "
                             "--out)", path=path)


_OLD_FORMAT = (
    "is the state of a run of an older lagnet (state version 1), which kept the agent as an SB3 zip and the replay "
    "buffer as a pickle. lagnet no longer loads either from a run directory: a planted file of that kind runs "
    "code when it is loaded (docs/security.md). Start the run again with --overwrite (or another --out)"
)


def _check_files(path: Path, files: Any, *, actor: str) -> None:
    """``files`` names the iteration's files, each a relative path of its kind inside the run directory
    (an agent's only if the ``actor`` is one)."""
    if not isinstance(files, dict) or not isinstance(files.get("data"), list):
        raise _state_error(path, f"has no valid 'files' entry: {files!r}")
    names = [(k, v) for k, v in files.items() if k != "data"] + [("data", v) for v in files["data"]]
    for kind in ("model", "agent") if actor == "agent" else ("model",):
        if kind not in files:
            raise _state_error(path, f"names no {kind} file")
    for kind, name in names:
        if kind not in _FILE_KINDS or not isinstance(name, str):
            raise _state_error(path, f"has an unknown file entry {kind}: {name!r}")
        if name.endswith((".zip", ".pkl")):
            raise RunDirectoryError(f"{path} names {name}, an SB3 zip or a pickle; lagnet never loads those from a "
                                    "run directory, because a planted one runs code when it is loaded "
                                    "(docs/security.md). Start the run again with --overwrite (or another --out)",
                                    path=path)
        folder, suffix = _FILE_KINDS[kind]
        parts = PurePosixPath(name).parts
        if len(parts) != 2 or parts[0] != folder or not name.endswith(suffix) or ".." in parts:
            raise _state_error(path, f"names {kind} file {name!r}, not a {folder}/*{suffix} file of the run")


def _check_state(path: Path, state: Any) -> None:
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise RunDirectoryError(f"{path} is not the state of a lagnet mbrl run", path=path)
    version = state.get("version")
    if version == 1:
        raise RunDirectoryError(f"{path} {_OLD_FORMAT}", path=path)
    if isinstance(version, int) and not isinstance(version, bool) and version > STATE_VERSION:
        raise RunDirectoryError(f"{path} has state version {version}; this lagnet reads version {STATE_VERSION}: "
                                "upgrade lagnet to continue this run", path=path)
    if version != STATE_VERSION:
        raise _state_error(path, f"has an unknown state version {version!r} (this lagnet writes {STATE_VERSION})")
    iteration = state.get("iteration")
    if not isinstance(iteration, int) or isinstance(iteration, bool) or iteration < 1:
        raise _state_error(path, f"has no valid iteration count: {iteration!r}")
    for key in ("history", "timings"):
        rows = state.get(key)
        if not isinstance(rows, list) or len(rows) != iteration or not all(isinstance(r, dict) and r for r in rows):
            raise _state_error(path, f"has no valid {key!r}: {iteration} rows expected")
    if not isinstance(state.get("config"), dict):
        raise _state_error(path, "has no valid 'config' object")
    _check_files(path, state.get("files"), actor=state["config"].get("actor", "agent"))


def read_state(out: str | os.PathLike) -> dict[str, Any]:
    """The committed ``state.json`` of a run directory (its config, iteration, history and files), validated.

    Raises:
        FileNotFoundError: no ``state.json`` in ``out``.
        RunDirectoryError: unreadable, truncated, of another format or version, or naming files
            that are not the run's (an old run's SB3 zip or pickle, a path outside ``out``).
    """
    path = Path(out) / "state.json"
    if not path.is_file():
        raise FileNotFoundError(f"no mbrl run in {out} (no state.json)")
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as e:  # a truncated file is a JSONDecodeError, a ValueError
        raise _state_error(path, f"cannot be read (truncated or corrupt?): {e}") from e
    _check_state(path, state)
    return state


def check_resumable(out: str | os.PathLike, config: MBRLConfig) -> dict[str, Any]:
    """The run in ``out`` can continue with ``config`` (only ``iterations`` may change); its state.

    Raises:
        FileNotFoundError: no committed iteration in ``out``.
        RunDirectoryError: an unusable state, another config, or already ``config.iterations`` iterations done.
    """
    path = Path(out) / "state.json"
    if not path.is_file():
        raise FileNotFoundError(f"no mbrl run to resume in {out} (no state.json); drop --resume to start one")
    state = read_state(out)
    try:
        saved = MBRLConfig(**state["config"])
    except (TypeError, ValueError) as e:
        raise _state_error(path, f"has an invalid config: {e}") from e
    if dataclasses.replace(saved, iterations=config.iterations) != config:
        diff = [f"{k} {v!r} vs {getattr(config, k)!r}" for k, v in state["config"].items()
                if k != "iterations" and getattr(config, k) != v]
        raise RunDirectoryError(f"the run in {out} was started with other options ({'; '.join(diff)}); "
                                "only iterations may change on resume", path=path)
    if state["iteration"] >= config.iterations:
        raise RunDirectoryError(f"the run in {out} already has {state['iteration']} iterations; "
                                f"pass more than {state['iteration']} iterations to continue it", path=path)
    return state


@contextlib.contextmanager
def _reading(path: Path) -> Iterator[None]:
    """Any failure to read the run file ``path`` as a :class:`RunDirectoryError` naming it."""
    try:
        yield
    except RunDirectoryError:
        raise
    except (CheckpointError, OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as e:
        text = str(e) if str(path) in str(e) else f"{path}: {e}"
        raise RunDirectoryError(f"cannot continue the run: {text}; restore the file, or start the run again with "
                                "--overwrite (or another --out)", path=path) from e


def _derived_outputs(out: Path, config: MBRLConfig, state: dict[str, Any]) -> None:
    """Write what follows from the committed ``state``: the CSVs, the curve, the top-level model and agent;
    and drop the checkpoints and episodes that no committed iteration names (an interrupted one's)."""
    files = state["files"]
    for src, dst in ((files["model"], MODEL_OUT), (files.get("agent"), AGENT_OUT)):
        if src is None:  # a planner run has no agent
            continue
        with _reading(out / src):
            _copy(out / src, out / dst)
    changed = _write_text(out / "mbrl.csv", _csv_text(state["history"]))
    _write_text(out / "timings.csv", _csv_text(state["timings"]))
    if changed or not (out / "mbrl.png").is_file():
        plot_curve(out / "mbrl.png", state["history"],
                   title=f"lagnet mbrl {config.system} ({config.algo}, seed {config.seed})")
    named = {*files["data"], *(v for k, v in files.items() if k != "data")}
    for pattern in ("ckpt/model-*.safetensors", "ckpt/agent-*.safetensors", "ckpt/replay-*.npz", "data/real-*.npz"):
        for path in out.glob(pattern):
            if path.relative_to(out).as_posix() not in named:
                path.unlink(missing_ok=True)


def sync_outputs(out: str | os.PathLike) -> None:
    """Make the outputs of the run in ``out`` those of its last committed iteration (a process
    killed after committing an iteration, before copying its outputs, left older ones).

    Raises:
        FileNotFoundError: no ``state.json``.
        RunInUseError: a process is running in ``out``.
        RunDirectoryError: an unusable state, or a committed file that is missing or unreadable.
    """
    out = Path(out)
    read_state(out)  # before the lock creates anything
    with lock_run(out):
        state = read_state(out)
        config = _saved_config(out, state)
        _check_committed_files(out, state["files"])
        _derived_outputs(out, config, state)


def _saved_config(out: Path, state: dict[str, Any]) -> MBRLConfig:
    with _reading(out / "state.json"):
        return MBRLConfig(**state["config"])


def _check_committed_files(out: Path, files: dict[str, Any]) -> None:
    """The committed model and agent exist and their headers read (before they are copied to the top level)."""
    with _reading(out / files["model"]):
        checkpoint.read_metadata(out / files["model"])
    if "agent" in files:
        with _reading(out / files["agent"]):
            agent_checkpoint.agent_header(out / files["agent"])


# --------------------------------------------------------------------------- state on disk


@dataclass
class _State:
    """What an iteration starts from (everything read from ``out``)."""

    iteration: int
    model: LagNetViP
    optimizer: torch.optim.Optimizer
    agent: Any  # an SB3 algorithm, or None before the first dream stage
    episodes: list[datasets.Dataset]
    history: list[dict[str, Any]]
    timings: list[dict[str, Any]]
    files: dict[str, Any]
    fresh: bool  # the model has not been trained yet


def _load_model(path: Path, config: MBRLConfig) -> tuple[LagNetViP, torch.optim.Optimizer]:
    with _reading(path):
        run_config, training = checkpoint.read_metadata(path)
        if run_config.model.system != config.system:
            raise CheckpointError(f"{path} is a model of the {run_config.model.system}, not of the {config.system}")
        model = LagNetViP(run_config.model, run_config=run_config, training_meta=training)
        optimizer = _optimizer(model)
        checkpoint.load(path, optimizer=optimizer, model=model)
    return model, optimizer


def _load_agent(out: Path, files: dict[str, Any], config: MBRLConfig):
    """The agent (and its replay buffer), rebuilt with the loop's constructor; never SB3's ``load``."""
    path = out / files["agent"]
    with _reading(path):
        agent = agent_checkpoint.load_agent(path, algo=config.algo)
        wrong = {k: getattr(agent, k, None) for k, v in _agent_kwargs(config).items() if getattr(agent, k, None) != v}
        if wrong:
            raise CheckpointError(f"{path} holds an agent built with other arguments than this run's: {wrong}")
    if _has_buffer(agent) != bool(files.get("replay_buffer")):
        raise _state_error(out / "state.json", f"names {'no' if _has_buffer(agent) else 'a'} replay buffer for "
                                               f"its {config.algo} agent")
    if _has_buffer(agent):
        path = out / files["replay_buffer"]
        with _reading(path):
            agent_checkpoint.load_replay_buffer(path, agent.replay_buffer)
    return agent


def _load_episode(path: Path, config: MBRLConfig) -> datasets.Dataset:
    with _reading(path):
        episode = datasets.load(path)
        if episode.system != config.system:
            raise ValueError(f"{path} holds {episode.system} episodes, not {config.system} ones")
    return episode


def _load_state(out: Path, config: MBRLConfig) -> _State:
    if not (out / "state.json").exists():
        model = _fresh_model(config)
        return _State(0, model, _optimizer(model), None, [], [], [], {"data": []}, fresh=not config.checkpoint)
    saved = read_state(out)
    files = saved["files"]
    model, optimizer = _load_model(out / files["model"], config)
    agent = _load_agent(out, files, config) if config.actor == "agent" else None
    episodes = [_load_episode(out / name, config) for name in files["data"]]
    return _State(saved["iteration"], model, optimizer, agent, episodes, saved["history"], saved["timings"], files,
                  fresh=False)


def load_run(out: str | os.PathLike) -> tuple[LagNetViP, Any, MBRLConfig]:
    """The last committed iteration's model and agent (``None`` for a planner run) and the run's options.

    Raises:
        FileNotFoundError, RunDirectoryError: as :func:`read_state`, or a committed file unusable.
    """
    out = Path(out)
    state = read_state(out)
    config = _saved_config(out, state)
    st = _load_state(out, config)
    return st.model, st.agent, config


def _save_agent(agent, out: Path, config: MBRLConfig, k: int) -> dict[str, str]:
    files = {"agent": f"ckpt/agent-{k:03d}.safetensors"}
    agent_checkpoint.save_agent(out / files["agent"], agent, policy=POLICY, kwargs=_agent_kwargs(config))
    if _has_buffer(agent):
        files["replay_buffer"] = f"ckpt/replay-{k:03d}.npz"
        agent_checkpoint.save_replay_buffer(out / files["replay_buffer"], agent.replay_buffer)
    return files


def _commit(out: Path, config: MBRLConfig, st: _State, k: int, new_files: dict[str, Any]) -> None:
    """Commit iteration ``k``: write ``state.json``, then the outputs that follow from it."""
    state = {"format": STATE_FORMAT, "version": STATE_VERSION, "config": config.to_dict(), "iteration": k + 1,
             "real_steps": st.history[-1]["real_steps"], "seeds": {s: stage_seed(config.seed, k, s) for s in STAGES},
             "files": new_files, "history": st.history, "timings": st.timings}
    _write_json(out / "state.json", state)
    st.files = new_files
    _derived_outputs(out, config, state)


# --------------------------------------------------------------------------- the loop


def _iteration(out: Path, config: MBRLConfig, st: _State, note) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run iteration ``st.iteration`` from ``st`` (``note(stage)`` as each stage starts): its
    ``mbrl.csv`` row and its timings, committed."""
    k = st.iteration
    clock = [time.perf_counter()]

    def lap() -> float:
        clock.append(time.perf_counter())
        return round(clock[-1] - clock[-2], 3)

    note("collecting real episodes")
    got = collect(st.model, st.agent, config, k)
    data_files = list(st.files["data"])
    for e, ep in enumerate(got.episodes):
        name = f"data/real-{k:03d}-{e:02d}.npz"
        ep.save(out / name)
        data_files.append(name)
    st.episodes += got.episodes
    t_collect = lap()
    note("training the world model")
    data = TensorData(to_sequences(st.episodes, config.sequence_length, config.stride))
    losses = train_model(st.model, st.optimizer, data, config, k, fresh=st.fresh)
    st.fresh = False
    model_file = f"ckpt/model-{k:03d}.safetensors"
    training = {"epoch": 0, "history": [], "mbrl_iteration": k + 1, "sequences": len(data)}
    checkpoint.save(out / model_file, st.model, st.model.run_config, optimizer=st.optimizer, training=training)
    t_model = lap()
    files = {"data": data_files, "model": model_file}
    if config.actor == "agent":
        note("training the agent in the dream")
        st.agent = train_agent(st.agent, st.model, config, k)
        files.update(_save_agent(st.agent, out, config, k))
    t_dream = lap()
    note("evaluating")
    evals = evaluate_agent(st.model, st.agent, config) if config.eval_episodes else []
    t_eval = lap()
    real_steps = sum(ep.horizon - 1 for ep in st.episodes)
    row: dict[str, Any] = {
        "iteration": k + 1, "real_steps": real_steps, "episodes": len(st.episodes),
        "collect_policy": "random" if k == 0 else (config.algo if config.actor == "agent" else "planner"),
        "collect_return": float(np.mean(got.returns)) if got.returns else float("nan"),
        "collect_return_std": float(np.std(got.returns)) if got.returns else float("nan"),
        "eval_return": float(np.mean(evals)) if evals else float("nan"),
        "eval_return_std": float(np.std(evals)) if evals else float("nan"),
        "dream_steps": (k + 1) * config.dream_steps, "sequences": len(data),
        **{f"model_{name}": value for name, value in losses.items()},
    }
    timing = {"iteration": k + 1, "collect_s": t_collect, "model_s": t_model, "dream_s": t_dream, "eval_s": t_eval,
              "total_s": round(clock[-1] - clock[0], 3)}
    st.history.append(row)
    st.timings.append(timing)
    _commit(out, config, st, k, files)
    return row, timing


#: What ``overwrite`` deletes: the outputs of a run (an older lagnet's ``agent.zip`` too).
_RUN_OUTPUTS = ("state.json", "data", "ckpt", "mbrl.csv", "timings.csv", "mbrl.png", MODEL_OUT, AGENT_OUT,
                "agent.zip")


def _check_start(out: Path, config: MBRLConfig, *, resume: bool, overwrite: bool) -> None:
    if resume:
        check_resumable(out, config)
    elif (out / "state.json").exists() and not overwrite:
        raise RunDirectoryError(f"{out} already holds an mbrl run; pass resume=True to continue it or "
                                "overwrite=True", path=out / "state.json")


def run(
    config: MBRLConfig, out_dir: str | os.PathLike, *, resume: bool = False, overwrite: bool = False,
    progress: bool = True, stop_after: int | None = None,
) -> MBRLResult:
    """Run the model-based loop of ``config`` in ``out_dir`` (see the module docstring).

    Nothing that ``out_dir`` holds executes code when it is loaded: the model, the agent and
    the replay buffer are read as tensors, arrays and JSON, never unpickled.

    Args:
        config: the options.
        out_dir: run directory.
        resume: continue the committed run in ``out_dir``; the result is that of an
            uninterrupted run (only ``config.iterations`` may differ from the first call's).
        overwrite: replace a run already in ``out_dir`` (its files are deleted first).
        progress: a tqdm bar over the iterations.
        stop_after: return after this many iterations of this call (for tests).

    Raises:
        FileNotFoundError: ``resume`` without a run in ``out_dir``.
        RunInUseError: another process is running in ``out_dir`` (nothing is touched).
        RunDirectoryError: a run exists and neither ``resume`` nor ``overwrite``; it cannot be
            resumed with ``config``; or one of its files is missing, truncated, tampered with or
            of an older lagnet (named in the message).
        TrainingDiverged: the world model's loss became NaN/inf (the last committed iteration is kept).
    """
    out = Path(out_dir)
    _check_start(out, config, resume=resume, overwrite=overwrite)  # before anything is created
    with lock_run(out):
        _check_start(out, config, resume=resume, overwrite=overwrite)  # no other process can change it now
        if resume:
            state = read_state(out)
            _check_committed_files(out, state["files"])
            _derived_outputs(out, config, state)  # as committed, whatever an interruption left
        elif overwrite:
            for name in _RUN_OUTPUTS:
                path = out / name
                shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
        st = _load_state(out, config)
        end = config.iterations if stop_after is None else min(config.iterations, st.iteration + stop_after)
        bar = tqdm(range(st.iteration, end), desc=f"mbrl {config.system}", disable=not progress, unit="iter")
        for _ in bar:
            row, timing = _iteration(out, config, st, lambda stage: bar.set_postfix_str(stage))
            st.iteration += 1
            bar.set_postfix(real_steps=row["real_steps"], ret=f"{row['collect_return']:.0f}",
                            eval=f"{row['eval_return']:.0f}", s=f"{timing['total_s']:.0f}")
            if st.iteration < end:  # the next iteration starts from what is on disk, as a resumed one does
                st = _load_state(out, config)
    return MBRLResult(st.history, out / MODEL_OUT, out / AGENT_OUT, out)
