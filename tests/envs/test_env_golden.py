"""Bit-identical to the physics, rendering, tasks and datasets before the systems were declared.

The shipped world models were trained on these environments, so their bits are part of the
contract: seeded rollouts of every id (single and vector), datasets of every system and task,
and the true D, V, B, energy, positions and rates, hashed (SHA-256 of dtype, shape and bytes)
and compared with the values main 6896c34 printed with the same functions (x86-64 Linux,
numpy's float64 sin/cos; :data:`lagnet_envs.physics.SCALAR_EXACT` true). One change since, on
purpose: the cartpole's wide starts reach 2 m from the rail's centre instead of 1 (its model's
chart must cover a swing-up's excursion), which changes its two wide datasets.
"""

from __future__ import annotations

import hashlib

import gymnasium as gym
import numpy as np
import pytest

from lagnet_envs import datasets, physics

#: env id: (single-env digest, vector-env digest, final state of the single env)
ENVS = {
    "LagPendulumPixel-v0": (
        "9cb0db1cad46c424",
        "a8c34e3de00586ad",
        [1.7744276745924983, -6.533932440159617],
    ),
    "LagAcrobotPixel-v0": (
        "95fb3eb0de1cbfc5",
        "342f03436eacb2e3",
        [-0.33596572551566223, 0.9730647193276808, -0.025492262229055596, -0.2498539631338743],
    ),
    "LagPendulum-v0": (
        "bc8d856f15658ede",
        "798a11906ad739e6",
        [1.7744276745924983, -6.533932440159617],
    ),
    "LagAcrobot-v0": (
        "58d3f03fdb812f40",
        "7100398d88359b2e",
        [-0.33596572551566223, 0.9730647193276808, -0.025492262229055596, -0.2498539631338743],
    ),
    "LagCartPolePixel-v0": (
        "29b256b594a61d78",
        "7003eebc37ce0c30",
        [-0.11109623838348123, 0.14790907806371809, 0.793138830661408, -0.6017229095312607],
    ),
    "LagCartPole-v0": (
        "5628eab474c949b7",
        "5437ce7722308534",
        [-0.11109623838348123, 0.14790907806371809, 0.793138830661408, -0.6017229095312607],
    ),
    "LagCartPoleSwingupPixel-v0": (
        "d4d13a09fbcb94d4",
        "1422b75533e9c831",
        [0.08900271900423841, 3.0502610630227287, -0.4821707678067033, -1.245246637071983],
    ),
    "LagCartPoleSwingup-v0": (
        "5879216917d44269",
        "071cab9778e2134a",
        [0.08900271900423841, 3.0502610630227287, -0.4821707678067033, -1.245246637071983],
    ),
}
DATASETS = {
    "data/pendulum/None/wide": "7610fd6f9a46d093",
    "data/pendulum/None/env": "351bd2f5cf96c288",
    "data/acrobot/None/wide": "7a7506f1df6e64d5",
    "data/acrobot/None/env": "eb9a6a7fbd2e6946",
    "data/cartpole/balance/wide": "feaf58218aed30db",  # wide starts to +-2 m since (was d34f3fec5c0bc6a7)
    "data/cartpole/balance/env": "e65b580110313459",
    "data/cartpole/swingup/wide": "0972a2e7a5ccc16a",  # (was cb35a03dce25b2ae)
    "data/cartpole/swingup/env": "d88b14ae780e6d84",
}
LAGRANGIANS = {
    "pendulum": "6cfe2f44a6ea9f6b",
    "acrobot": "2f3eeecb8dd85062",
    "cartpole": "5e3019ec3b74fc8b",
}


def digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def single_record(env_id: str, steps: int = 40, seed: int = 7) -> tuple[str, list[float]]:
    env = gym.make(env_id)
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    parts = [obs, info["state"]]
    for _ in range(steps):
        obs, r, te, tr, info = env.step(env.action_space.sample())
        parts += [obs, info["state"], np.float64(r), np.bool_(te), np.bool_(tr)]
        if te or tr:
            obs, info = env.reset()
            parts += [obs, info["state"]]
    return digest(*parts), info["state"].tolist()


def vector_record(env_id: str, steps: int = 30, seed: int = 3) -> str:
    venv = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point", autoreset_mode="SameStep")
    obs, info = venv.reset(seed=seed)
    venv.action_space.seed(seed)
    parts = [obs, info["state"]]
    for _ in range(steps):
        obs, r, te, tr, info = venv.step(venv.action_space.sample())
        parts += [obs, info["state"], r, te, tr]
    return digest(*parts)


@pytest.mark.parametrize("env_id", sorted(ENVS))
def test_rollouts_are_mains(env_id: str) -> None:
    single, vector, final = ENVS[env_id]
    got, state = single_record(env_id)
    assert state == final  # exactly
    assert got == single
    assert vector_record(env_id) == vector


@pytest.mark.parametrize("key", sorted(DATASETS))
def test_datasets_are_mains(key: str) -> None:
    _, system, task, init = key.split("/")
    d = datasets.generate(system, 8, 6, policy="random", init=init, task=None if task == "None" else task, seed=1)
    assert digest(d.frames, d.states, d.actions, d.rewards, d.terminated) == DATASETS[key]


@pytest.mark.parametrize("system", sorted(LAGRANGIANS))
def test_lagrangians_are_mains(system: str) -> None:
    p = physics.params_for(system)
    s = np.random.default_rng(0).uniform(-3, 3, (16, p.state_dim))
    q = s[:, : p.q_dim]
    got = digest(physics.mass_matrix(q, p), physics.potential(q, p), physics.input_matrix(q, p),
                 physics.energy(s, p), physics.positions(s, p), physics.derivative(s, s[:, 0], p))  # fmt: skip
    assert got == LAGRANGIANS[system]
