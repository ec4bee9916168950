"""Real episodes: recording them whole, collecting them with the loop's actor, evaluating it,
and cutting episodes into the world model's training sequences."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch

from lagnet_envs import datasets
from world_model.control.energy import EnergyController, NotStabilisable
from world_model.dream.wrappers import EncodeObservation
from world_model.mbrl.config import EVAL_SEED, MBRLConfig, MBRLConfigError, stage_seed
from world_model.model.codec import latent_from_joint_observation
from world_model.model.lagnetvip import LagNetViP

__all__ = ["EpisodeRecorder", "Collected", "RandomActions", "collect", "evaluate_agent", "to_sequences", "planner",
           "explorer", "Explorer", "check_planner", "EXPLORE_SPEEDUP", "PLANNER_CHECKS"]

#: An exploring episode pumps only below this multiple of the fastest encoded speed of the data so far.
EXPLORE_SPEEDUP = 2.0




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
            meta={"system": self.env.unwrapped.task.system, "task": self.env.unwrapped.task.name, **meta},
        )


class RandomActions:
    """The random actions that explore before anything is learnt, in ``space``: i.i.d. uniform
    (``correlation`` 0: ``space.sample()``, the space seeded once with ``seed``), or temporally
    correlated: per action dimension a stationary Ornstein-Uhlenbeck process of unit variance and time
    constant ``correlation`` (s), sampled every ``dt`` s (exactly: ``x' = a x + sqrt(1 - a^2) e`` with
    ``a = exp(-dt / correlation)``, ``x_0 ~ N(0, 1)``), clipped to [-1, 1] and mapped linearly onto a
    Box's ``[low, high]`` or evenly onto a Discrete space's ordered actions. Each episode's process is
    drawn from the episode's seed (``start(s)``, before its first action). A correlated input keeps its
    sign for about ``correlation`` s, long enough to pump energy into a swing where i.i.d. inputs average
    out (docs/experiments.md).

    Raises:
        ValueError: a correlated Box with an infinite bound, or a space that is neither a Box nor Discrete.
    """

    def __init__(self, space: gym.Space, *, dt: float, correlation: float = 0.0, seed: int = 0) -> None:
        self.space, self.correlation = space, float(correlation)
        space.seed(seed)
        if self.correlation <= 0:
            return
        if isinstance(space, gym.spaces.Box):
            if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
                raise ValueError(f"correlated random actions need a bounded Box, got {space}")
            self._shape = space.shape
        elif isinstance(space, gym.spaces.Discrete):
            self._shape = ()
        else:
            raise ValueError(f"correlated random actions need a Box or Discrete action space, got {space}")
        self._a = math.exp(-float(dt) / self.correlation)
        self._rng: np.random.Generator | None = None
        self._x: np.ndarray | None = None

    def start(self, seed: int) -> None:
        """A new episode: its process is drawn from ``seed`` (a no-op for i.i.d. actions)."""
        if self.correlation > 0:
            self._rng, self._x = np.random.default_rng([int(seed), 0x5EED]), None

    def __call__(self, obs: Any = None) -> np.ndarray | int:
        if self.correlation <= 0:
            return self.space.sample()
        if self._rng is None:
            raise RuntimeError("RandomActions.start(seed) must begin each episode of correlated actions")
        e = self._rng.standard_normal(self._shape)
        a = self._a
        self._x = e if self._x is None else a * self._x + math.sqrt(1.0 - a * a) * e
        u = np.clip(self._x, -1.0, 1.0)
        if isinstance(self.space, gym.spaces.Discrete):
            n = int(self.space.n)
            return int(self.space.start) + min(n - 1, int((u + 1.0) / 2.0 * n))
        low, high = self.space.low, self.space.high
        return (low + (u + 1.0) / 2.0 * (high - low)).astype(self.space.dtype)


def _random_actions(env: gym.Env, config: MBRLConfig, seed: int) -> RandomActions:
    """The run's :class:`RandomActions` in ``env``'s action space."""
    return RandomActions(env.action_space, dt=float(config.task_class.params.dt),
                         correlation=config.random_correlation, seed=seed)


def _real_env(model: LagNetViP, config: MBRLConfig) -> tuple[gym.Env, EpisodeRecorder]:
    recorder = EpisodeRecorder(gym.make(config.env_id))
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
    policy: str  # who acted: "random", "planner" or the agent's algorithm
    explore: bool = False  # the planner explored (:func:`explorer`)


def planner(model: LagNetViP, config: MBRLConfig, seed: int):
    """The controller of ``actor="planner"`` on ``model`` (it acts on pixel observations)."""
    from world_model.control import make_controller
    from world_model.control.controllers import CACHING_CONTROLLERS

    name = config.planner_controller
    # a value table is the run's own: never cached outside --out (each fit's model is new anyway)
    options = {"cache": None} if name in CACHING_CONTROLLERS else {}
    return make_controller(name, model, task=config.task, seed=seed, **options)


class Explorer(EnergyController):
    """The planner of an exploring episode, for a model whose goal lies outside the data
    (:func:`world_model.mbrl.checks.goal_outside_data`). Where the data ends the learned potential
    is an extrapolation, and its maximum, the goal energy, may fall far short of the true top's: the
    energy controller then swings only to where the extrapolated potential flattens. The explorer
    instead pumps at the full input in the direction that adds energy (the sign of the learned
    ``w(q)^T q_dot`` of :class:`~world_model.control.energy.EnergyController`), whatever the learned
    energy says, until the encoded configuration has come within ``reach`` (rad, every revolute
    joint) of the goal in this episode; from then on it is the energy controller (which brakes to the
    goal's energy and catches with its LQR). Its episodes carry the motion through the goal's region,
    so the next fit sees frames there. A chart that never encodes the goal's region must not spin the
    motion up without end: the pump also stops while an encoded revolute speed exceeds ``max_speed``
    (the loop's: twice the fastest encoded speed of its data, :data:`EXPLORE_SPEEDUP`).
    """

    def __init__(self, model: LagNetViP, *, reach: float, max_speed: float = math.inf, seed: int = 0,
                 **options: Any) -> None:
        super().__init__(model, seed=seed, **options)
        self.reach, self.max_speed = float(reach), float(max_speed)
        self._reached: torch.Tensor | None = None  # (N,) per env: has the episode come within reach yet

    def _forget(self, rows: np.ndarray | None) -> None:
        super()._forget(rows)
        if rows is None or self._reached is None:
            self._reached = None
        else:
            self._reached[torch.as_tensor(rows, device=self._reached.device)] = False

    def act(self, z: torch.Tensor) -> torch.Tensor:
        n = self.model.config.q_dim
        far = self.deviation(z)[:, :n][:, self.revolute].abs().amax(-1)  # the farthest revolute joint's angle
        reached = far < self.reach
        if self._reached is not None and len(self._reached) == len(z):
            reached = reached | self._reached
        self._reached = reached
        w, _ = self._response(z[:, :n])
        power = (w.transpose(1, 2) @ z[:, n:, None])[..., 0]  # (N, m): dE/dt per unit input
        pump = torch.where(power >= 0, self.high, self.low)
        fast = z[:, n:][:, self.revolute].abs().amax(-1) > self.max_speed
        return torch.where((reached | fast)[:, None], super().act(z), pump)


def explorer(model: LagNetViP, seed: int, *, reach: float | None = None, max_speed: float = math.inf,
             task: str | None = None) -> Explorer:
    """The :class:`Explorer` of ``model`` for ``task`` (None: the system's first; its goal is the
    task's, :func:`world_model.control.energy.task_goal`); ``reach`` defaults to the check's ``max_goal_gap``."""
    from world_model.mbrl.checks import DEFAULT_THRESHOLDS

    return Explorer(model, reach=DEFAULT_THRESHOLDS.max_goal_gap if reach is None else reach, max_speed=max_speed,
                    seed=seed, task=task)


def check_planner(config: MBRLConfig) -> None:
    """The controller of a planner run fits the real env's action space and the run's model, as
    ``lagnet plan`` checks (a no-op for an agent run); it builds the model the run starts from, and
    leaves torch's global generator as it was.

    Raises:
        MBRLConfigError: ``controller``: it does not fit (the message says why).
    """
    if config.actor != "planner":
        return
    from world_model.control import make_controller
    from world_model.mbrl.fit import fresh_model

    name = config.planner_controller
    env = gym.make(config.env_id)
    try:
        with torch.random.fork_rng():
            make_controller(name, fresh_model(config), task=config.task, action_space=env.action_space)
    except (TypeError, ValueError) as e:
        raise MBRLConfigError("controller", f"{name!r} cannot control the {config.system}: {e}") from None
    finally:
        env.close()


#: The checks whose failure means the planner's model cannot be trusted near its goal: every second
#: episode of a planner run takes random actions instead (``collect_policy`` ``"planner+random"``).
PLANNER_CHECKS = ("multi_step",)


def _actor(model: LagNetViP, agent, config: MBRLConfig, seed: int, *, trained: bool, deterministic: bool,
           explore: float | None = None, bound: float | None = None, unchecked: bool = False):
    """The real env and ``policy(obs)`` of the actor, with its ``start(seed)`` to call at each episode
    and its name: the planner on pixels (once the model is ``trained``; the :func:`explorer` up to
    the speed ``explore`` if that is given), the agent (stochastic unless ``deterministic``) on encoded
    latents, braking beyond the dream's ``bound`` (:class:`BoundedAgent`), or random actions
    (:class:`RandomActions`, correlated over the config's ``random_correlation``) before there is either,
    or while the model admits no planner (its linearisation at the goal is not stabilisable, so no LQR
    gain exists: ``"unplannable"``, random actions, which bring the data that the next fit needs).
    While the model failed one of :data:`PLANNER_CHECKS` (``unchecked``: its dynamics
    near the goal predict no better than no dynamics at all), every second episode of the planner takes
    random actions instead (``"planner+random"``): the planner's episodes of such a model still last
    longer than random ones and move more (a cartpole balance: 77-100 steps against ~16), but its
    forces follow the state, and the random episodes show the motion under forces that do not."""
    if config.actor == "planner" and trained:
        env = EpisodeRecorder(gym.make(config.env_id))
        try:
            ctrl = (explorer(model, seed, max_speed=explore, task=config.task) if explore is not None
                    else planner(model, config, seed))
        except NotStabilisable:
            env.close()
        else:
            if not unchecked:
                return env, env, (lambda obs: ctrl.predict(obs)[0]), ctrl.reset, "planner"
            random = _random_actions(env, config, seed)
            episode = [0]

            def start(s: int) -> None:
                episode[0] += 1
                ctrl.reset(s)
                random.start(s)

            def act(obs):  # the planner's episodes, and every second one random actions
                return ctrl.predict(obs)[0] if episode[0] % 2 else random(obs)

            return env, env, act, start, "planner+random"
    env, recorder = _real_env(model, config)
    if config.actor == "planner" and trained:
        random = _random_actions(env, config, seed)
        return env, recorder, random, random.start, "unplannable"
    if agent is None:
        random = _random_actions(env, config, seed)
        return env, recorder, random, random.start, "random"
    env.action_space.seed(seed)
    act = BoundedAgent(agent, model, env.action_space, bound, deterministic=deterministic)
    return env, recorder, act, (lambda s: None), config.algo


def latent_from_observation(model: LagNetViP, obs: np.ndarray) -> np.ndarray:
    """The latent ``z = (q, q_dot)`` of a joint model's latent observation ``obs`` (per joint ``q``, or
    ``(cos q, sin q)`` for a revolute one, then ``q_dot``: :meth:`LagNetViP.latent_observation`'s
    layout); a euclidean model's observation is its latent."""
    obs = np.asarray(obs, np.float64)
    return latent_from_joint_observation(obs, model.codec.revolute) if model.angles else obs


class BoundedAgent:
    """The agent's action where its dream was, and outside it the input that takes the learned energy
    out fastest. The agent never trained beyond the dream's bound (:func:`~world_model.mbrl.agents.dream_bound`:
    the dream ends there), so its policy there is whatever its network extrapolates, often the full input
    that carried it out, and the real env (the pendulum's reward falls with the speed without end) pays
    for that on every step. While a latent of the encoded observation exceeds ``bound``, a Lagrangian
    angle model with a Box action space brakes instead: per input ``u_j = -sign(q_dot^T B(q)_j) u_max``,
    the learned input's power at its most negative (no true state: ``B`` is the learned input matrix).
    Other models and action spaces, and ``bound`` None, act as the agent does.

    ``braked``: the steps it braked on (of every episode since it was made)."""

    def __init__(self, agent, model: LagNetViP, action_space: gym.Space, bound: float | None, *,
                 deterministic: bool) -> None:
        from world_model.model.lagrangian import LagrangianDynamics

        self.agent, self.model, self.deterministic = agent, model, deterministic
        can_brake = (model.angles and isinstance(model.dynamics, LagrangianDynamics)
                     and isinstance(action_space, gym.spaces.Box))
        self.bound = float(bound) if bound is not None and can_brake and math.isfinite(bound) else None
        self.high = np.asarray(action_space.high, np.float32) if can_brake else None
        self.braked = 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.bound is not None:
            z = latent_from_observation(self.model, obs)
            if float(np.abs(z).max()) > self.bound:
                self.braked += 1
                return self._brake(z)
        return self.agent.predict(obs, deterministic=self.deterministic)[0]

    @torch.no_grad()
    def _brake(self, z: np.ndarray) -> np.ndarray:
        from world_model.control.energy import input_matrix

        n = self.model.config.q_dim
        device = next(self.model.parameters()).device
        zt = torch.as_tensor(z, dtype=torch.float32, device=device).reshape(1, -1)
        b = input_matrix(self.model, zt[:, :n])[0]  # (n, m)
        power = (zt[0, n:] @ b).cpu().numpy()  # (m,): the learned input's power per unit input
        return (-np.sign(power) * self.high).astype(np.float32).reshape(self.high.shape)


def collect(model: LagNetViP, agent, config: MBRLConfig, iteration: int, *,
            explore: float | None = None, bound: float | None = None, failed: tuple[str, ...] = ()) -> Collected:
    """Real episodes with the actor (the agent's stochastic actions, or the planner; random actions,
    :class:`RandomActions`, before there is either): ``initial_episodes`` in iteration 0, ``episodes`` later, or
    ``real_steps`` steps in every iteration if that is set. ``explore`` (a speed, rad/s): a planner run's
    episodes are the :func:`explorer`'s, pumping below that speed (ignored for an agent, or before there
    is a model). ``bound``: the divergence bound of the dream the agent trained in (it brakes beyond it).
    ``failed``: the checks the model failed; a planner whose model failed one of :data:`PLANNER_CHECKS`
    acts in every second episode only (random actions in the others, ``"planner+random"``)."""
    from stable_baselines3.common.utils import set_random_seed

    seed = stage_seed(config.seed, iteration, "collect")
    set_random_seed(seed)  # SB3 samples its stochastic actions from torch's global generator
    trained = iteration > 0 or bool(config.checkpoint)
    explore = explore if config.actor == "planner" and trained else None
    unchecked = bool(set(failed) & set(PLANNER_CHECKS)) and explore is None  # exploring mends what no fit can
    env, recorder, policy, start, source = _actor(model, agent, config, seed, trained=trained, deterministic=False,
                                                  explore=explore, bound=bound, unchecked=unchecked)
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
                                     "ended": ended, "explore": explore is not None}))
        used += out[-1].horizon - 1
        if ended:
            returns.append(total)
    env.close()
    return Collected(out, returns, source, explore is not None)


def evaluate_agent(model: LagNetViP, agent, config: MBRLConfig, seeds: list[int] | None = None, *,
                   bound: float | None = None) -> list[float]:
    """Returns of held-out real episodes of the actor (the agent's deterministic actions, braking beyond
    the dream's ``bound``, or the planner): ``seeds``, by default ``eval_episodes`` seeds
    ``EVAL_SEED + seed + i``."""
    seeds = [EVAL_SEED + config.seed + i for i in range(config.eval_episodes)] if seeds is None else seeds
    env, _, policy, start, _ = _actor(model, agent, config, stage_seed(config.seed, 0, "agent"), trained=True,
                                      deterministic=True, bound=bound)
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

