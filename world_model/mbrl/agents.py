"""The loop's SB3 agent: its constructor, its training in the dream, and its files in a run directory
(through :mod:`world_model.mbrl.agent_checkpoint`: tensors and JSON, never a pickle)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym

from world_model.checkpoint import CheckpointError
from world_model.mbrl import agent_checkpoint
from world_model.mbrl.config import MBRLConfig, stage_seed
from world_model.mbrl.rundir import reading, state_error
from world_model.model import LagNetViP

__all__ = ["POLICY", "train_agent", "load_run_agent", "save_run_agent"]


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


def load_run_agent(out: Path, files: dict[str, Any], config: MBRLConfig):
    """The agent (and its replay buffer), rebuilt with the loop's constructor; never SB3's ``load``."""
    path = out / files["agent"]
    with reading(path):
        agent = agent_checkpoint.load_agent(path, algo=config.algo)
        wrong = {k: getattr(agent, k, None) for k, v in _agent_kwargs(config).items() if getattr(agent, k, None) != v}
        if wrong:
            raise CheckpointError(f"{path} holds an agent built with other arguments than this run's: {wrong}")
    if _has_buffer(agent) != bool(files.get("replay_buffer")):
        raise state_error(out / "state.json", f"names {'no' if _has_buffer(agent) else 'a'} replay buffer for "
                                               f"its {config.algo} agent")
    if _has_buffer(agent):
        path = out / files["replay_buffer"]
        with reading(path):
            agent_checkpoint.load_replay_buffer(path, agent.replay_buffer)
    return agent


def save_run_agent(agent, out: Path, config: MBRLConfig, k: int) -> dict[str, str]:
    files = {"agent": f"ckpt/agent-{k:03d}.safetensors"}
    agent_checkpoint.save_agent(out / files["agent"], agent, policy=POLICY, kwargs=_agent_kwargs(config))
    if _has_buffer(agent):
        files["replay_buffer"] = f"ckpt/replay-{k:03d}.npz"
        agent_checkpoint.save_replay_buffer(out / files["replay_buffer"], agent.replay_buffer)
    return files

