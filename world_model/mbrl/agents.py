"""The loop's SB3 agent: its constructor, its training in the dream, and its files in a run directory
(through :mod:`world_model.mbrl.agent_checkpoint`: tensors and JSON, never a pickle)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from lagnet_envs import datasets
from world_model.mbrl import agent_checkpoint
from world_model.mbrl.config import ON_POLICY, MBRLConfig, stage_seed
from world_model.mbrl.rundir import checkpoint_names, reading, state_error
from world_model.model.checkpoint import CheckpointError
from world_model.model.lagnetvip import LagNetViP

__all__ = ["POLICY", "train_agent", "load_run_agent", "save_run_agent", "dream_bound", "LeavingTheData", "InputGain",
           "GAMMA"]


@torch.no_grad()
def dream_bound(model: LagNetViP, episodes: list[datasets.Dataset], config: MBRLConfig) -> float:
    """The divergence bound of the agent's dream (``config.dream_margin``): ``dream_margin`` times the
    largest latent magnitude of ``episodes``' frames encoded by ``model`` (``encode_window``, as the agent
    sees them), never beyond the dream's own bound
    (:func:`world_model.dream.divergence.divergence_bound`), which a margin of 0 gives."""
    from world_model.dream.divergence import divergence_bound

    own = divergence_bound(model)
    if not config.dream_margin or not episodes:
        return own
    model.eval()
    device = next(model.parameters()).device
    largest = 0.0
    for ep in episodes:
        for i in range(len(ep)):
            z = model.encode_window(torch.from_numpy(np.ascontiguousarray(ep.obs[i])).to(device))[0]
            largest = max(largest, float(z.abs().max()))
    if not np.isfinite(largest) or largest <= 0:
        return own
    return min(own, config.dream_margin * largest)


#: The discount of every agent the loop builds (SB3's default for each of ``ALGOS``).
GAMMA = 0.99


class LeavingTheData(gym.Wrapper):
    """A dream that the agent leaves the data's bound in ends there for good: the diverged step is
    terminal and pays the dream's floor reward (the real reward at the worst state inside the bound)
    for ever, ``floor / (1 - gamma)``, instead of once before the value is bootstrapped from the last
    state. Once out of the data, the real env pays at least that much per step (the pendulum's reward
    falls with the speed without end), while a truncated dream would let an agent learn to push to the
    edge of the data and beyond at the price of one step."""

    def __init__(self, env: gym.Env, gamma: float = GAMMA) -> None:
        super().__init__(env)
        self.gamma = float(gamma)
        self.floor = float(env.unwrapped.core.diverged_reward)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if info.get("diverged"):
            return obs, self.floor / (1.0 - self.gamma), True, False, info
        return obs, reward, terminated, truncated, info


class InputGain(gym.ActionWrapper):
    """The dream's input scaled by a gain drawn uniformly in ``[low, 1]`` at each reset, for a Box action
    space (the scaled action stays in the box). A model fitted on a few hundred frames learns the input
    matrix ``B`` to within about ten percent (docs/experiments.md: 13 % too strong on one seed), and where
    the task needs the full input (a swing-up at the actuator's limit) a policy that just succeeds in the
    dream falls short in the real env and must swing again; an agent trained against inputs up to ``low``
    times weaker pushes at the full input there. The gain of each episode comes from a generator seeded by
    the first seeded reset (the loop seeds the dream every iteration), so a run resumes exactly.

    Raises:
        ValueError: ``low`` is not in (0, 1], or the action space is not a Box.
    """

    def __init__(self, env: gym.Env, low: float) -> None:
        super().__init__(env)
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"an input gain scales a Box action, not {env.action_space}")
        if not (0 < low <= 1):
            raise ValueError(f"the lowest input gain must be in (0, 1], got {low!r}")
        self.low, self.gain = float(low), 1.0
        self._rng: np.random.Generator | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None or self._rng is None:
            start = int(seed) if seed is not None else int(self.env.unwrapped.np_random.integers(2**31))
            self._rng = np.random.default_rng([start, 0x6A1])
        self.gain = float(self._rng.uniform(self.low, 1.0))
        return self.env.reset(seed=seed, options=options)

    def action(self, action):
        a = np.asarray(action)
        return (a * self.gain).astype(a.dtype, copy=False)


def _dream_env(model: LagNetViP, config: MBRLConfig, bound: float | None = None) -> gym.Env:
    env = gym.make("LagDream-v0", checkpoint=model, obs_type="latent", latent_noise=config.latent_noise,
                   clip_reward=config.clip_reward, divergence_threshold=bound, task=config.task)
    if bound is not None and config.dream_margin:
        env = LeavingTheData(env)
    if config.dream_gain < 1 and isinstance(env.action_space, gym.spaces.Box):
        env = InputGain(env, config.dream_gain)
    return env


def _dream_vec_env(model: LagNetViP, config: MBRLConfig, bound: float | None = None):
    from stable_baselines3.common.vec_env import DummyVecEnv

    return DummyVecEnv([lambda: _dream_env(model, config, bound)])


#: The SB3 policy of every agent of the loop.
POLICY = "MlpPolicy"


def _agent_kwargs(config: MBRLConfig) -> dict[str, Any]:
    """The constructor's keyword arguments of the loop's agent (stored in its file, checked on load)."""
    kwargs: dict[str, Any] = {"seed": stage_seed(config.seed, 0, "agent")}
    if config.agent_lr:
        kwargs["learning_rate"] = float(config.agent_lr)
    if config.agent_width:
        kwargs["policy_kwargs"] = {"net_arch": [int(config.agent_width)] * 2}
    if config.algo not in ON_POLICY:
        kwargs.update(learning_starts=config.learning_starts, buffer_size=config.buffer_size)
    return kwargs


def _new_agent(config: MBRLConfig, venv):
    import stable_baselines3 as sb3

    return getattr(sb3, config.algo)(POLICY, venv, verbose=0, device="cpu", **_agent_kwargs(config))


def _has_buffer(agent) -> bool:
    return getattr(agent, "replay_buffer", None) is not None


def train_agent(agent, model: LagNetViP, config: MBRLConfig, iteration: int, bound: float | None = None):
    """The dream stage: ``dream_steps`` more steps of ``agent`` (created if ``None``) in ``LagDream-v0``,
    whose divergence bound is ``bound`` (None: the dream's own; the loop passes :func:`dream_bound`)."""
    venv = _dream_vec_env(model, config, bound)
    seed = stage_seed(config.seed, iteration, "dream")
    if agent is None:
        agent = _new_agent(config, venv)
    else:
        agent.set_env(venv)  # force_reset: the episode starts from a fresh, seeded dream
    if getattr(agent, "gamma", GAMMA) != GAMMA:
        raise ValueError(f"the loop's {config.algo} discounts by {agent.gamma}, not the {GAMMA} its dream assumes")
    agent.set_random_seed(seed)  # global generators, the action space and the dream's resets
    agent.learn(total_timesteps=config.dream_steps, reset_num_timesteps=False)
    return agent


def load_run_agent(out: Path, files: dict[str, Any], config: MBRLConfig, model: LagNetViP, iterations: int):
    """The agent (and its replay buffer) of a run at ``iterations`` committed iterations, rebuilt with the
    loop's constructor (never SB3's ``load``) for the dream of ``model``.

    The file must hold what this run wrote: the loop's policy and constructor arguments exactly, the
    dream's spaces, ``iterations * dream_steps`` steps of training, and a replay buffer at the position
    those steps leave it (a tampered counter would otherwise silently skip or repeat training).
    """
    path = out / files["agent"]
    steps = iterations * config.dream_steps
    with reading(path):
        header = agent_checkpoint.agent_header(path)
        kwargs = _agent_kwargs(config)
        if header.get("policy") != POLICY or header.get("kwargs") != kwargs:
            raise CheckpointError(f"{path} holds an agent built with other arguments than this run's: "
                                  f"{header.get('policy')!r} {header.get('kwargs')!r}, not {POLICY!r} {kwargs!r}")
        counters = header.get("counters")
        done = counters.get("num_timesteps") if isinstance(counters, dict) else None
        if done != steps or isinstance(done, bool):
            raise CheckpointError(f"{path} counts {done!r} steps of training in the dream; the run's {iterations} "
                                  f"iterations of {config.dream_steps} made {steps}")
        env = _dream_env(model, config)
        agent = agent_checkpoint.load_agent(path, agent_checkpoint.SpacesOnly(env.observation_space,
                                                                              env.action_space), algo=config.algo)
        env.close()
    if _has_buffer(agent) != bool(files.get("replay_buffer")):
        raise state_error(out / "state.json", f"names {'no' if _has_buffer(agent) else 'a'} replay buffer for "
                                               f"its {config.algo} agent")
    if _has_buffer(agent):
        path = out / files["replay_buffer"]
        buffer = agent.replay_buffer
        with reading(path):
            agent_checkpoint.load_replay_buffer(path, buffer)
            if (buffer.pos, buffer.full) != (steps % buffer.buffer_size, steps >= buffer.buffer_size):
                raise CheckpointError(f"{path} is at position {buffer.pos} (full: {buffer.full}); {steps} steps "
                                      f"leave a buffer of {buffer.buffer_size} at {steps % buffer.buffer_size}")
    return agent


def save_run_agent(agent, out: Path, config: MBRLConfig, k: int) -> dict[str, str]:
    """Write the agent of iteration ``k`` (and its replay buffer) into the run; the files, by kind."""
    names = checkpoint_names(k)
    files = {"agent": names["agent"]}
    agent_checkpoint.save_agent(out / files["agent"], agent, policy=POLICY, kwargs=_agent_kwargs(config))
    if _has_buffer(agent):
        files["replay_buffer"] = names["replay_buffer"]
        agent_checkpoint.save_replay_buffer(out / files["replay_buffer"], agent.replay_buffer)
    return files
