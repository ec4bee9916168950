"""Issue 13 D1: world_model.mbrl.agent_checkpoint stores SB3 agents and replay buffers as tensors,
arrays and JSON, rebuilds them exactly, and refuses a tampered file (naming it) without
running anything."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from world_model.mbrl.agent_checkpoint import ALGOS, load_agent, load_replay_buffer, save_agent, save_replay_buffer
from world_model.model.checkpoint import CheckpointError

#: Small budgets: a few gradient steps of each algorithm, so that optimizers have state.
KWARGS = {
    "SAC": {"learning_starts": 16, "buffer_size": 200, "batch_size": 8},
    "TD3": {"learning_starts": 16, "buffer_size": 200, "batch_size": 8},
    "DDPG": {"learning_starts": 16, "buffer_size": 200, "batch_size": 8},
    "DQN": {"learning_starts": 16, "buffer_size": 200, "batch_size": 8, "target_update_interval": 10},
    "PPO": {"n_steps": 16, "batch_size": 8, "n_epochs": 1},
    "A2C": {"n_steps": 8},
}


def make_env(algo: str) -> gym.Env:
    return gym.make("CartPole-v1" if algo == "DQN" else "Pendulum-v1")


def trained(algo: str):
    import stable_baselines3 as sb3

    kwargs = {"seed": 3, **KWARGS[algo]}
    agent = getattr(sb3, algo)("MlpPolicy", make_env(algo), verbose=0, device="cpu", **kwargs)
    agent.learn(48)
    return agent, kwargs


def state(agent) -> dict[str, torch.Tensor]:
    out = {}
    for name, sd in agent.get_parameters().items():
        if "param_groups" in sd:
            for idx, entry in sd["state"].items():
                out.update({f"{name}/{idx}.{k}": v for k, v in entry.items() if isinstance(v, torch.Tensor)})
        else:
            out.update({f"{name}/{k}": v for k, v in sd.items()})
    return out


@pytest.fixture(scope="module")
def sac_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    agent, kwargs = trained("SAC")
    return save_agent(tmp_path_factory.mktemp("agent") / "agent.safetensors", agent, policy="MlpPolicy",
                      kwargs=kwargs)


@pytest.mark.parametrize("algo", ALGOS)
def test_round_trip_is_exact(algo: str, tmp_path: Path) -> None:
    agent, kwargs = trained(algo)
    path = save_agent(tmp_path / "agent.safetensors", agent, policy="MlpPolicy", kwargs=kwargs)
    back = load_agent(path, algo=algo)
    a, b = state(agent), state(back)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert a, "no optimizer or policy state stored"
    for name in agent._get_torch_save_params()[1]:  # SAC's log_ent_coef
        assert torch.equal(getattr(agent, name), getattr(back, name))
    for key in ("num_timesteps", "_n_updates", "_episode_num", "exploration_rate", "_n_calls"):
        assert getattr(back, key, None) == getattr(agent, key, None), key
    obs = np.stack([make_env(algo).observation_space.sample() for _ in range(4)])
    np.testing.assert_array_equal(agent.predict(obs, deterministic=True)[0], back.predict(obs, deterministic=True)[0])
    if getattr(agent, "replay_buffer", None) is not None:
        buf = save_replay_buffer(tmp_path / "replay.npz", agent.replay_buffer)
        load_replay_buffer(buf, back.replay_buffer)
        for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
            np.testing.assert_array_equal(getattr(back.replay_buffer, name), getattr(agent.replay_buffer, name))
        assert (back.replay_buffer.pos, back.replay_buffer.full) == (agent.replay_buffer.pos, agent.replay_buffer.full)
    # it continues learning on a real env
    back.set_env(make_env(algo))
    back.learn(16, reset_num_timesteps=False)


def rewrite(src: Path, dst: Path, *, tensors=None, **header_changes) -> Path:
    with safe_open(str(src), framework="pt") as f:
        meta = f.metadata()
    header = json.loads(meta["agent"])
    header.update(header_changes)
    save_file(load_file(str(src)) if tensors is None else tensors, str(dst), metadata={**meta,
                                                                                       "agent": json.dumps(header)})
    return dst


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"algo": "os.system"}, "unknown algorithm"),
        ({"algo": "PPO"}, "holds a PPO agent, not a SAC one"),
        ({"policy": "stable_baselines3.common.policies.ActorCriticPolicy"}, "unknown policy"),
        ({"kwargs": {"replay_buffer_class": "x"}}, "not among those an agent file may carry"),
        ({"kwargs": {"seed": {"a": 1}}}, "seed must be an integer in"),
        ({"kwargs": {"buffer_size": 10**12}}, "buffer_size must be an integer"),
        ({"counters": {"__class__": 1}}, "unknown counter"),
        ({"counters": {"num_timesteps": "x"}}, "num_timesteps must be an integer in"),
        ({"observation_space": {"type": "Box", "shape": [10**9], "dtype": "float32"}}, "not a space"),
        ({"observation_space": {"type": "Box", "shape": [5], "dtype": "float32", "low": [-1] * 5,
                                "high": [1] * 5}}, "does not fit"),
        ({"optimizers": None}, "'optimizers' and 'counters'"),
        # every constructor argument by type and range (these used to hang, go NaN or raise raw tracebacks)
        ({"kwargs": {"gradient_steps": 1e9}}, "gradient_steps must be an integer in \\[1, 1000\\] or -1"),
        ({"kwargs": {"gradient_steps": 10**9}}, "gradient_steps must be an integer in"),
        ({"kwargs": {"learning_rate": "os.system"}}, "learning_rate must be a number in \\(0.0, 1.0\\]"),
        ({"kwargs": {"gamma": "x"}}, "gamma must be a number in"),
        ({"kwargs": {"batch_size": "big"}}, "batch_size must be an integer in"),
        ({"kwargs": {"tau": -5}}, "tau must be a number in \\[0.0, 1.0\\]"),
        ({"kwargs": {"ent_coef": "auto_nan"}}, "ent_coef must be a number"),
        ({"kwargs": {"n_epochs": 3}}, "SAC takes no constructor argument 'n_epochs'"),
        ({"action_space": {"type": "Discrete", "n": 3, "start": 0}}, "SAC agent acts in a Box action space"),
        ({"counters": {"num_timesteps": 1e300}}, "num_timesteps must be an integer in"),
        ({"counters": {"exploration_rate": 2.0}}, "exploration_rate must be a number in"),
    ],
)
def test_tampered_header_is_refused(sac_file: Path, tmp_path: Path, change: dict, match: str) -> None:
    path = rewrite(sac_file, tmp_path / "bad.safetensors", **change)
    with pytest.raises(CheckpointError, match=match) as e:
        load_agent(path, algo="SAC")
    assert str(path) in str(e.value)


def test_tampered_tensors_are_refused(sac_file: Path, tmp_path: Path) -> None:
    tensors = load_file(str(sac_file))
    name = next(k for k in tensors if k.startswith("policy/actor."))
    for bad, match in (
        ({**tensors, name: torch.full_like(tensors[name], float("nan"))}, "non-finite"),
        ({**tensors, name: torch.zeros(3)}, "does not fit"),
        ({k: v for k, v in tensors.items() if k != name}, "does not fit"),
        ({**tensors, "replay_buffer/x": torch.zeros(1)}, "unexpected tensor groups"),
    ):
        path = rewrite(sac_file, tmp_path / "bad.safetensors", tensors=bad)
        with pytest.raises(CheckpointError, match=match):
            load_agent(path)


def test_not_an_agent_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        load_agent(tmp_path / "none.safetensors")
    path = tmp_path / "plain.safetensors"
    save_file({"x": torch.zeros(1)}, str(path))
    with pytest.raises(CheckpointError, match="not a lagnet agent file"):
        load_agent(path)
    path.write_bytes(b"\x00" * 10)
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_agent(path)


def test_replay_buffer_of_another_shape_is_refused(tmp_path: Path) -> None:
    agent, _ = trained("SAC")
    path = save_replay_buffer(tmp_path / "replay.npz", agent.replay_buffer)
    import stable_baselines3 as sb3

    other = sb3.SAC("MlpPolicy", make_env("SAC"), buffer_size=100, device="cpu")
    with pytest.raises(CheckpointError, match="array 'observations'"):
        load_replay_buffer(path, other.replay_buffer)
    np.save(tmp_path / "plain.npy", np.zeros(3))
    with pytest.raises(CheckpointError, match="not a readable replay buffer"):
        load_replay_buffer(tmp_path / "plain.npy", agent.replay_buffer)
