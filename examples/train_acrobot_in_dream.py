"""Train an SB3 agent (DQN or PPO) only in the acrobot dream, then act in the real pixel acrobot.

The agent learns in ``LagDream-v0`` on the latent observation of the shipped acrobot model
(for an angle model ``(cos q1, sin q1, cos q2, sin q2, q1_dot, q2_dot)``, the layout of
``LagAcrobot-v0``); the dream's torques are the real ``Discrete(3)`` ones and its episodes
end when the model's termination head says the tip is up (or after 500 steps). In the real
``LagAcrobotPixel-v0`` the same encoder turns frames into latents (``EncodeObservation``).
The agent is compared over the same held-out real episodes with a random policy and with
the same agent trained on the real environment (through the same encoder) for the same
number of steps. Hyperparameters: rl-baselines3-zoo's Acrobot-v1 settings (``HYPERPARAMS``).

    python examples/train_acrobot_in_dream.py                         # DQN, 100k steps each
    python examples/train_acrobot_in_dream.py --algo PPO
    python examples/train_acrobot_in_dream.py --total-timesteps 256 --eval-episodes 2   # smoke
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

#: rl-baselines3-zoo's Acrobot-v1 hyperparameters (single environment; the zoo's PPO runs 16 and normalises).
HYPERPARAMS = {
    "DQN": {"learning_rate": 6.3e-4, "batch_size": 128, "buffer_size": 50_000, "learning_starts": 0, "gamma": 0.99,
            "target_update_interval": 250, "train_freq": 4, "gradient_steps": -1, "exploration_fraction": 0.12,
            "exploration_final_eps": 0.1, "policy_kwargs": {"net_arch": [256, 256]}},
    "PPO": {"n_steps": 256, "gae_lambda": 0.94, "gamma": 0.99, "n_epochs": 4, "ent_coef": 0.0},
}
REAL_ID = "LagAcrobotPixel-v0"


@dataclass
class Args:
    checkpoint: str = "acrobot"
    algo: str = "DQN"  # DQN or PPO
    total_timesteps: int = 100_000
    eval_episodes: int = 20
    latent_noise: float = 0.0  # LagDream-v0's latent_noise (rad/s per step)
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
    args = Args(**vars(p.parse_args()))
    if args.algo not in HYPERPARAMS:
        p.error(f"--algo: expected one of {sorted(HYPERPARAMS)} (the acrobot's actions are Discrete(3)), "
                f"got {args.algo!r}")
    return args


def make_agent(algo: str, env: gym.Env, seed: int):
    import stable_baselines3 as sb3

    if algo not in HYPERPARAMS:
        raise ValueError(f"algo must be one of {sorted(HYPERPARAMS)} (discrete actions), got {algo!r}")
    return getattr(sb3, algo)("MlpPolicy", env, seed=seed, verbose=0, device="cpu", **HYPERPARAMS[algo])


def evaluate(policy, env: gym.Env, episodes: int, seed: int) -> list[float]:
    """Undiscounted returns of ``policy(obs) -> action`` over ``episodes`` episodes seeded from ``seed``."""
    return episode_returns(env, policy, [seed + ep for ep in range(episodes)])


def main(args: Args) -> dict:
    torch.manual_seed(args.seed)
    model = resolve_model(args.checkpoint)
    if model.config.system != "acrobot":
        raise ValueError(f"--checkpoint {args.checkpoint} is a model of the {model.config.system}; "
                         "this example needs an acrobot model")
    real = EncodeObservation(gym.make(REAL_ID), model)
    eval_seed = 10_000 + args.seed  # evaluation episodes differ from any training episode
    results: dict = {"args": dataclasses.asdict(args)}

    t0 = time.perf_counter()
    dream = gym.make("LagDream-v0", checkpoint=model, obs_type="latent", latent_noise=args.latent_noise)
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
        train_env = EncodeObservation(gym.make(REAL_ID), model)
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
            results[key.replace("_returns", "_mean")] = float(r.mean())
            results[key.replace("_returns", "_std")] = float(r.std())
            wall = results.get(wall_key)
            extra = f"  (trained in {wall:.0f} s)" if wall else ""
            print(f"  {label:>24}: mean return {r.mean():8.1f} +- {r.std():6.1f}{extra}")
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(results, f, indent=2)
    return results


if __name__ == "__main__":
    main(parse_args())
