"""The options of the model-based loop (:class:`MBRLConfig`), their checks, and the seeds of its stages."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from lagnet_envs import systems
from lagnet_envs.tasks import task_for
from world_model.mbrl.agent_checkpoint import ALGOS, MAX_BUFFER_SIZE, MAX_WIDTH
from world_model.model.config import preset
from world_model.model.presets import shipped_preset, tiny_preset

__all__ = ["MBRLConfig", "MBRLConfigError", "default_config", "stage_seed", "OPTION_HELP", "SIZES", "STAGES"]

#: The real pixel env of each system.
#: The real pixel env the loop collects in, per registered system: its default task's.
REAL_ENV_IDS = systems.view(lambda system: system.task().env_ids[0])
# ALGOS: the SB3 algorithms the loop can train; SAC, TD3, DDPG need a Box action space, DQN a Discrete one.
_CONTINUOUS_ONLY = ("SAC", "TD3", "DDPG")
_DISCRETE_ONLY = ("DQN",)
#: On-policy agents: no replay buffer.
ON_POLICY = ("PPO", "A2C")
#: Who acts in the real env (:class:`MBRLConfig` ``actor``).
ACTORS = ("agent", "planner")
#: Named sizes of :func:`default_config`.
SIZES = ("default", "tiny")
#: The random streams of one iteration (see :func:`stage_seed`).
STAGES = ("collect", "model", "agent", "dream", "init")
#: Held-out evaluation episodes are seeded ``EVAL_SEED + seed + i``, apart from the collection seeds.
EVAL_SEED = 10_000
#: The longest ``random_correlation`` (s): longer, the random actions of an episode hardly change.
MAX_CORRELATION = 1e3
#: One line per :class:`MBRLConfig` field, for ``lagnet mbrl --help``.
OPTION_HELP = {
    "task": "the system's task the loop acts in (default: its first)",
    "model_preset": "world-model preset of SYSTEM (architecture, optimiser, phases)",
    "checkpoint": "start from this model (a path, or a shipped name) instead of a fresh one",
    "actor": "who acts in the real env: agent (an SB3 agent trained in the dream) or planner (a controller "
             "on the current model, no policy: PETS-style)",
    "controller": "the planner of --actor planner (default: the system's default controller of lagnet plan)",
    "algo": f"SB3 agent, one of {', '.join(ALGOS)}",
    "agent_lr": "the agent's learning rate (0: SB3's default of --algo)",
    "agent_width": "units of each of the agent's two hidden layers, its actor's and critics' (0: SB3's default)",
    "iterations": "loop iterations (may grow on --resume)",
    "initial_episodes": "random-policy real episodes of the first iteration",
    "episodes": "real episodes per later iteration, acted by the agent",
    "real_steps": "if > 0: real steps per iteration instead of whole episodes (the last one cut short)",
    "random_correlation": "correlation time (s) of the random actions before there is an agent or a model: "
                          "a clipped Ornstein-Uhlenbeck input (0: i.i.d. uniform; default: the task's)",
    "sequence_length": "observations per world-model training sequence",
    "stride": "steps from one training sequence's start to the next within an episode",
    "initial_model_steps": "Adam steps that train a fresh model in the first iteration, over the preset's phases",
    "ae_lr": "learning rate of a fresh model's auto-encoder phase (0: the preset's)",
    "model_steps": "Adam steps of world-model fine-tuning per iteration",
    "batch_size": "sequences per Adam step (0: the model preset's)",
    "dream_steps": "agent steps in LagDream-v0 per iteration",
    "latent_noise": "LagDream-v0's latent_noise (rad/s per step)",
    "clip_reward": "clip dream rewards to the real task's range",
    "dream_margin": "the agent's dream ends where a latent leaves this many times the largest one of the real "
                    "data so far (0: the dream's own bound)",
    "dream_gain": "the agent's dream scales a continuous input by a gain drawn uniformly in [dream_gain, 1] per "
                  "episode, so that the agent is robust to a learned input matrix that overestimates the real one "
                  "(1: the input as learned)",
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

#: The smallest value of each integer option.
_INT_MINIMUM = {
    "iterations": 1, "initial_episodes": 1, "episodes": 1, "real_steps": 0, "sequence_length": 2, "stride": 1,
    "initial_model_steps": 0, "model_steps": 0, "batch_size": 0, "dream_steps": 1, "learning_starts": 0,
    "buffer_size": 1, "eval_episodes": 0, "seed": 0, "agent_width": 0,
}
#: The largest value of integer options that size an allocation.
_INT_MAXIMUM = {"buffer_size": MAX_BUFFER_SIZE, "agent_width": MAX_WIDTH}


def _check_rate(name: str, value: Any, zero: str) -> None:
    """``value`` of option ``name`` is a learning rate in [0, 1] (0 meaning ``zero``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (np.isfinite(value) and 0 <= value <= 1):
        raise MBRLConfigError(name, f"must be a learning rate in [0, 1] (0: {zero}), got {value!r}")


@dataclass(frozen=True)
class MBRLConfig:
    """The options of :func:`run`; the defaults (:func:`default_config` of the first declared system,
    the pendulum) aim at the pendulum target: at most 2,000 real steps (5 iterations x 2 episodes x 200
    steps) in at most 10 minutes on one core, the agent (SAC at ``agent_lr``) trained in the dream for
    ``dream_steps`` steps per iteration. The step budgets follow from the CPU time per step of each
    stage (``timings.csv`` of a run reports the seconds per stage; docs/experiments.md the figures).

    Attributes:
        system: a declared system (``lagnet_envs.systems.names()``).
        task: the system's task the loop acts in, by name ("": its first; resolved to the name): the real
            env is the task's (:attr:`env_id`), and so are the planner's goal, reward and default.
        model_preset: world-model preset of ``system`` (architecture and optimiser; "": the system's
            shipped recipe, :func:`world_model.model.presets.shipped_preset`); ignored with ``checkpoint``.
        checkpoint: start from this model (a path or a shipped name) instead of a fresh one.
        actor: ``"agent"``: an SB3 agent, trained in the dream, acts (and ``algo``, ``dream_steps``
            and the replay options apply); ``"planner"``: a controller of :mod:`world_model.control`
            on the current model acts, with no policy and no dream stage (as PETS).
        controller: the planner of ``actor="planner"`` (a key of ``control.CONTROLLERS``; default
            the system's ``control.DEFAULT_CONTROLLER``).
        algo: the SB3 agent (``ALGOS``), with SB3's default hyperparameters but ``agent_lr``.
        agent_lr: the agent's learning rate (0: SB3's default of ``algo``; :func:`default_config` gives a
            continuous task's SAC rl-baselines3-zoo's Pendulum-v1 rate, 1e-3, which learns in the dream in a
            fraction of the steps SB3's 3e-4 needs: docs/experiments.md).
        agent_width: units of each of the two hidden layers of the agent's networks (0: SB3's default, 256 for
            SAC); :func:`default_config` gives SAC 64, which learns the pendulum in the dream as well per step at
            less than half the CPU time per step (docs/experiments.md).
        iterations: loop iterations (may grow on resume).
        initial_episodes: random-policy real episodes of iteration 0.
        episodes: real episodes per later iteration, acted by the agent.
        real_steps: if > 0, collect this many real steps in every iteration instead (the last
            episode cut short; the mean return is over the episodes that ended, NaN if none did).
        random_correlation: the correlation time (s) of the random actions (iteration 0's episodes, and
            the planner's random ones): 0, i.i.d. uniform actions; > 0, each action dimension a stationary
            Ornstein-Uhlenbeck process of unit variance and that time constant, clipped to [-1, 1] and
            mapped onto the action space (:class:`~world_model.mbrl.collection.RandomActions`).
            :func:`default_config` gives the task's declared ``random_correlation`` (the pendulum's
            0.33 s: its first random episodes then cover the circle, docs/experiments.md).
        sequence_length: observations per training sequence (``T``, >= 2).
        stride: start of one sequence to the next within an episode (1: every window).
        initial_model_steps: Adam steps that train a fresh model in iteration 0, over the phases.
        ae_lr: the learning rate of a fresh model's auto-encoder phase (the schedule's base rate there;
            0: the preset's ``train.lr``). The presets' 3e-3 is tuned for 10,000 trajectories; on
            the loop's first few hundred frames it folds the pendulum's chart on some draws of the
            initialisation and batches, 1e-3 far less often (docs/experiments.md).
        model_steps: Adam steps of fine-tuning per iteration (after the initial training).
        batch_size: sequences per Adam step (0: the model preset's).
        dream_steps: agent steps in the dream per iteration.
        latent_noise, clip_reward: the dream's options (see ``LagDream-v0``).
        dream_margin: the agent's dream represents the latent states of the real data so far: it ends
            where a latent leaves ``dream_margin`` times the largest magnitude of the run's encoded real
            frames (never beyond the dream's own bound), and that end is terminal and pays the real
            reward's floor at the bound for ever (:class:`~world_model.mbrl.agents.LeavingTheData`).
            The reward head is fitted only on the data. 0: the dream's own bound and its diverged steps.
        dream_gain: a Box action in the agent's dream is scaled by a gain drawn uniformly in
            ``[dream_gain, 1]`` at each dream episode (:class:`~world_model.mbrl.agents.InputGain`; 1: the
            input as learned; a Discrete one is never scaled). :func:`default_config` gives a continuous task
            :data:`DREAM_GAIN`: the input matrix fitted on the loop's few hundred frames is off by about ten
            percent, and a pendulum agent whose model overestimated it pushed at 60-85 % of the torque where
            the real swing-up needs all of it, then swung a second time (docs/experiments.md).
        learning_starts, buffer_size: off-policy agents' (SAC, TD3, DDPG, DQN) replay settings.
        eval_episodes: held-out real episodes after each iteration (0: none).
        seed: the only source of randomness of the run.
    """

    system: str = "pendulum"
    task: str = ""
    model_preset: str = ""
    checkpoint: str = ""
    actor: str = "agent"
    controller: str = ""
    algo: str = "SAC"
    agent_lr: float = 0.0
    agent_width: int = 0
    iterations: int = 5
    initial_episodes: int = 2
    episodes: int = 2
    real_steps: int = 0
    random_correlation: float = 0.0
    sequence_length: int = 10
    stride: int = 1
    initial_model_steps: int = 600
    ae_lr: float = 1e-3
    model_steps: int = 30
    batch_size: int = 64
    dream_steps: int = 4000
    latent_noise: float = 0.0
    clip_reward: bool = True
    dream_margin: float = 1.5
    dream_gain: float = 1.0
    learning_starts: int = 1000
    buffer_size: int = 100_000
    eval_episodes: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.system not in REAL_ENV_IDS:
            raise MBRLConfigError("system", f"unknown {self.system!r}; expected one of {sorted(REAL_ENV_IDS)}")
        decl = systems.get(self.system)
        if not isinstance(self.task, str) or (self.task and self.task not in decl.task_names):
            raise MBRLConfigError("task", f"unknown {self.system} task {self.task!r}; expected one of "
                                          f"{list(decl.task_names)}")
        object.__setattr__(self, "task", self.task or decl.task().name)
        if not self.model_preset and isinstance(self.model_preset, str):
            object.__setattr__(self, "model_preset", _shipped_preset(self.system))
        if self.algo not in ALGOS:
            raise MBRLConfigError("algo", f"unknown {self.algo!r}; expected one of {ALGOS}")
        if self.actor not in ACTORS:
            raise MBRLConfigError("actor", f"unknown {self.actor!r}; expected one of {ACTORS}")
        from world_model.control import CONTROLLERS

        if not isinstance(self.controller, str) or (self.controller and self.controller not in CONTROLLERS):
            raise MBRLConfigError("controller", f"unknown {self.controller!r}; expected one of {sorted(CONTROLLERS)}")
        for name, low in _INT_MINIMUM.items():
            value, high = getattr(self, name), _INT_MAXIMUM.get(name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) or value < low or (
                high is not None and value > high
            ):
                bounds = f">= {low}" if high is None else f"in [{low}, {high}]"
                raise MBRLConfigError(name, f"must be an integer {bounds}, got {value!r}")
        self._check_numbers()
        self._check_model_source()
        task = self.task_class
        if self.algo in _CONTINUOUS_ONLY and not task.continuous:
            raise MBRLConfigError("algo", f"{self.algo} needs continuous actions; the {self.system}'s are "
                                          f"Discrete({task.num_discrete}): use DQN, PPO or A2C")
        if self.algo in _DISCRETE_ONLY and task.continuous:
            raise MBRLConfigError("algo", f"{self.algo} needs discrete actions; the {self.system}'s are a Box: "
                                          "use SAC, TD3, DDPG, PPO or A2C")

    def _check_numbers(self) -> None:
        """The float options: each in its range."""
        if isinstance(self.latent_noise, bool) or not isinstance(self.latent_noise, (int, float)) or not (
            np.isfinite(self.latent_noise) and self.latent_noise >= 0
        ):
            raise MBRLConfigError("latent_noise", f"must be a finite number >= 0 (rad/s per step), got "
                                                  f"{self.latent_noise!r}")
        if isinstance(self.random_correlation, bool) or not isinstance(self.random_correlation, (int, float)) or not (
            np.isfinite(self.random_correlation) and 0 <= self.random_correlation <= MAX_CORRELATION
        ):
            raise MBRLConfigError("random_correlation", f"must be a time in [0, {MAX_CORRELATION:g}] s (0: i.i.d. "
                                                        f"uniform actions), got {self.random_correlation!r}")
        _check_rate("ae_lr", self.ae_lr, "the preset's")
        _check_rate("agent_lr", self.agent_lr, "SB3's default")
        if isinstance(self.dream_margin, bool) or not isinstance(self.dream_margin, (int, float)) or not (
            np.isfinite(self.dream_margin) and (self.dream_margin == 0 or self.dream_margin >= 1)
        ):
            raise MBRLConfigError("dream_margin", f"must be 0 (the dream's own bound) or a number >= 1, got "
                                                  f"{self.dream_margin!r}")
        if isinstance(self.dream_gain, bool) or not isinstance(self.dream_gain, (int, float)) or not (
            np.isfinite(self.dream_gain) and 0 < self.dream_gain <= 1
        ):
            raise MBRLConfigError("dream_gain", f"must be a gain in (0, 1] (1: the input as learned), got "
                                                f"{self.dream_gain!r}")
        if not isinstance(self.clip_reward, bool):
            raise MBRLConfigError("clip_reward", f"must be True or False, got {self.clip_reward!r}")

    @property
    def task_class(self):
        """The declaration's class of :attr:`task`."""
        return systems.get(self.system).task(self.task)

    @property
    def env_id(self) -> str:
        """The real pixel env the loop acts in: :attr:`task`'s."""
        return self.task_class.env_ids[0]

    @property
    def episode_steps(self) -> int:
        """The real env's episode limit (steps)."""
        return self.task_class.episode_steps

    def _check_model_source(self) -> None:
        if 0 < self.real_steps < self.sequence_length - 1:
            raise MBRLConfigError("real_steps", f"{self.real_steps} steps give no sequence of sequence_length "
                                  f"{self.sequence_length} observations; collect at least {self.sequence_length - 1}")
        if self.sequence_length > self.episode_steps + 1:
            raise MBRLConfigError("sequence_length", f"a {self.system} {self.task} episode has at most "
                                  f"{self.episode_steps + 1} observations, got {self.sequence_length}")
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

    @property
    def planner_controller(self) -> str:
        """The controller a planner run acts with: ``controller``, or the default of the system's task."""
        from world_model.control.controllers import default_controller

        return self.controller or default_controller(self.system, self.task)

    def _check_controller(self, model) -> None:
        from world_model.control import ENERGY_CONTROLLERS

        name = self.planner_controller
        if self.actor == "planner" and name in ENERGY_CONTROLLERS and model.coordinates != "angles":
            raise MBRLConfigError("model_preset", f"the {name!r} controller reads the learned energy of an angle "
                                  f"model; {self.model_preset!r} has {model.coordinates} coordinates")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: Real steps per iteration the default sizes aim at: whole episodes of the system's task, at least one;
#: a task whose episodes can end early collects this many steps instead (``real_steps``).
ITERATION_STEPS = 400
#: The learning rate of :func:`default_config`'s SAC agents: rl-baselines3-zoo's for Pendulum-v1.
SAC_LR = 1e-3
#: The hidden width of :func:`default_config`'s SAC agents.
SAC_WIDTH = 64
#: The lowest input gain of :func:`default_config`'s dreams of a continuous task (:attr:`MBRLConfig.dream_gain`).
DREAM_GAIN = 0.8
#: The tiny size's real steps per iteration of a task whose episodes can end early.
TINY_STEPS = 40


def _shipped_preset(system: str) -> str:
    try:
        return shipped_preset(system)
    except ValueError:  # no shipped recipe: MBRLConfig says so when it looks the name up
        return f"{system}-angles"


def default_config(system: str | None = None, size: str = "default", **overrides: Any) -> MBRLConfig:
    """The loop's options for ``system`` (None: :class:`MBRLConfig`'s), read from its declaration and
    presets: the shipped recipe's model preset and its training sequences' length, an agent for the
    task's actions (``overrides["task"]``, default the first; SAC for a Box, DQN for Discrete), and
    whole episodes of about :data:`ITERATION_STEPS` real steps per iteration (two 200-step episodes);
    a task whose episodes can end early collects ``real_steps`` = :data:`ITERATION_STEPS` instead, the
    last episode cut short. ``size="default"`` (the pendulum target) or ``"tiny"`` (tests: the tiny
    model preset, one episode or :data:`TINY_STEPS` steps per iteration, tiny budgets). A planner run
    (``actor="planner"``) acts well after one fit: 4 iterations, the first of those episodes, the later
    ones of half as many (2, 1, 1 and 1 pendulum episodes: 1,000 real steps). The random actions are
    correlated over the task's declared ``random_correlation``; a continuous task's dream scales the input
    by a gain down to :data:`DREAM_GAIN`. A task that declares a
    ``goal_state`` fits its fresh charts at the model preset's learning rate (``ae_lr`` 0)."""
    if size not in SIZES:
        raise MBRLConfigError("size", f"unknown {size!r}; expected one of {SIZES}")
    system = system if system is not None else MBRLConfig.system
    base: dict[str, Any] = {"system": system}
    if system in systems.names():
        name = overrides.get("task") or None
        task = task_for(system, task=name if name in systems.get(system).task_names else None)
        episodes = max(1, ITERATION_STEPS // task.episode_steps)
        base.update(algo="SAC" if task.continuous else "DQN", initial_episodes=episodes, episodes=episodes,
                    random_correlation=float(task.random_correlation))
        if task.continuous:
            base.update(dream_gain=DREAM_GAIN)
        if overrides.get("actor") == "planner":
            base.update(iterations=4, episodes=max(1, episodes // 2))
        if task.terminates:  # episodes of unknown length (a random cartpole balance lasts ~20 steps)
            base.update(real_steps=ITERATION_STEPS)
        if getattr(task, "goal_state", None) is not None:
            # A goal held still (a balanced pole) gives frames that differ by about a pixel: at 1e-3 a
            # fresh chart learns that motion about half as fast as at the preset's rate (docs/experiments.md)
            base.update(ae_lr=0.0)
        try:
            base["sequence_length"] = preset(_shipped_preset(system)).data.horizon
        except ValueError:  # no shipped recipe: MBRLConfig says so (model_preset)
            pass
    if size == "tiny":
        try:  # planners need an angle model
            tiny = tiny_preset(system, angles=overrides.get("actor") == "planner")
        except ValueError:  # no tiny preset: MBRLConfig names the field
            tiny = f"tiny-{system}"
        base.update(model_preset=tiny, iterations=2, initial_episodes=1, episodes=1,
                    real_steps=TINY_STEPS if base.get("real_steps") else 0,
                    sequence_length=4, stride=4, initial_model_steps=8, model_steps=4, batch_size=8, dream_steps=128,
                    learning_starts=32, buffer_size=1_000, eval_episodes=1)
    options = {**base, **overrides}
    if options.get("algo", MBRLConfig.algo) == "SAC":
        options = {"agent_lr": SAC_LR, "agent_width": SAC_WIDTH, **options}
    return MBRLConfig(**options)


def stage_seed(seed: int, iteration: int, stage: str, attempt: int = 0) -> int:
    """The seed of ``stage`` (``STAGES``) of ``iteration``: independent streams, a function of the run's seed.
    ``attempt`` > 0: the stream of a model fit's ``attempt``-th retry (a restart's initialisation, a
    continued training's batches), independent of the others."""
    key = [seed, iteration, STAGES.index(stage)] + ([attempt] if attempt else [])
    state = np.random.SeedSequence(key).generate_state(1)[0]
    return int(state >> 1)  # < 2**31, as SB3 and gymnasium accept

