"""Train an SB3 agent only in the dream, then act in the real pixel pendulum.

The agent (SAC by default) learns in ``LagDream-v0`` on the latent observation
``z = (q, q_dot)`` of the shipped pendulum model; in the real ``LagPendulumPixel-v0`` the
same encoder turns frames into latents (``EncodeObservation``). It is compared over the
same evaluation episodes with a random policy and with the same agent trained on the real
environment for the same number of steps.

    python examples/train_in_dream.py                      # ~20k steps each, a few minutes
    python examples/train_in_dream.py --total-timesteps 300 --eval-episodes 2 --algo PPO  # smoke
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

import lagnet_envs  # noqa: F401 - registers the ids
from world_model.control.plan import episode_returns
from world_model.dream.env import resolve_model
from world_model.dream.wrappers import EncodeObservation


@dataclass
class Args:
    checkpoint: str = "pendulum"
    algo: str = "SAC"
    total_timesteps: int = 20_000
    eval_episodes: int = 20
    seed: int = 0
    train_real: bool = True  # also train the same agent on the real env, for comparison
    json_out: str = ""


def parse_args() -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default)
        else:
            p.add_argument(flag, type=type(f.default), default=f.default)
    return Args(**vars(p.parse_args()))


def make_agent(algo: str, env: gym.Env, seed: int):
    import stable_baselines3 as sb3

    cls = getattr(sb3, algo)
    kwargs = {"learning_starts": 1000} if algo in ("SAC", "TD3") else {}
    return cls("MlpPolicy", env, seed=seed, verbose=0, device="cpu", **kwargs)


def evaluate(policy, env: gym.Env, episodes: int, seed: int) -> list[float]:
    """Undiscounted returns of ``policy(obs) -> action`` over ``episodes`` episodes seeded from ``seed``."""
    return episode_returns(env, policy, [seed + ep for ep in range(episodes)])


def main(args: Args) -> dict:
    torch.manual_seed(args.seed)
    model = resolve_model(args.checkpoint)
    real = EncodeObservation(gym.make("LagPendulumPixel-v0"), model)
    eval_seed = 10_000 + args.seed  # evaluation episodes differ from any training episode
    results: dict = {"args": dataclasses.asdict(args)}

    t0 = time.perf_counter()
    dream = gym.make("LagDream-v0", checkpoint=model, obs_type="latent")
    agent = make_agent(args.algo, dream, args.seed)
    agent.learn(total_timesteps=args.total_timesteps)
    results["dream_train_seconds"] = time.perf_counter() - t0

    def act(a):
        return lambda obs: a.predict(obs, deterministic=True)[0]

    results["dream_agent_real_returns"] = evaluate(act(agent), real, args.eval_episodes, eval_seed)
    real.action_space.seed(args.seed)
    results["random_real_returns"] = evaluate(lambda obs: real.action_space.sample(), real, args.eval_episodes,
                                              eval_seed)
    if args.train_real:
        t0 = time.perf_counter()
        train_env = EncodeObservation(gym.make("LagPendulumPixel-v0"), model)
        real_agent = make_agent(args.algo, train_env, args.seed)
        real_agent.learn(total_timesteps=args.total_timesteps)
        results["real_train_seconds"] = time.perf_counter() - t0
        results["real_agent_real_returns"] = evaluate(act(real_agent), real, args.eval_episodes, eval_seed)

    print(f"{args.algo}, {args.total_timesteps} training steps, {args.eval_episodes} real evaluation episodes")
    for key, label, wall_key in (("dream_agent_real_returns", "trained in the dream", "dream_train_seconds"),
                                 ("real_agent_real_returns", "trained on the real env", "real_train_seconds"),
                                 ("random_real_returns", "random policy", None)):
        if key in results:
            r = np.array(results[key])
            wall = results.get(wall_key)
            extra = f"  (trained in {wall:.0f} s)" if wall else ""
            print(f"  {label:>24}: mean return {r.mean():8.1f} +- {r.std():6.1f}{extra}")
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(results, f, indent=2)
    return results


if __name__ == "__main__":
    main(parse_args())
