"""Helpers for the environment tests (not a test module): every table here is read from the registry."""

from __future__ import annotations

import dataclasses

import numpy as np

from lagnet_envs import physics, systems

#: The systems registered when the tests are collected (the built-in ones; a test module that
#: declares its own system checks it itself).
SYSTEMS = systems.names()
ENV_IDS = systems.env_ids()
PIXEL_IDS = tuple(i for i in ENV_IDS if systems.env_spec(i).pixels)


def system_of(env_id: str) -> str:
    return systems.env_spec(env_id).system


def task_of(env_id: str) -> type:
    spec = systems.env_spec(env_id)
    return systems.get(spec.system).task(spec.task)


def default_pixel_id(system: str) -> str:
    """The pixel id of the system's default task."""
    return systems.get(system).tasks[0].env_ids[0]


def random_states(
    params: physics.Params, n: int, rng: np.random.Generator, *, q_max: float, qd_max: float
) -> np.ndarray:
    """``(n, state_dim)`` states with coordinates in ``+-q_max`` (rad, or m for a prismatic joint) and
    velocities in ``+-qd_max`` (rad/s, m/s)."""
    q = rng.uniform(-q_max, q_max, size=(n, params.q_dim))
    qd = rng.uniform(-qd_max, qd_max, size=(n, params.q_dim))
    return np.concatenate([q, qd], axis=1)


def torque_to_action(torque: float, env) -> np.ndarray | int:
    """The env action that applies the input ``torque`` (an index for a discrete task, a fraction of
    ``max_input`` for a normalized Box)."""
    task = env.unwrapped.task
    t = task.params.max_input
    if task.continuous:
        return np.array([torque / t if task.normalized else torque], dtype=np.float32)
    return int(round((torque / t + 1.0) * (task.num_discrete - 1) / 2.0))


def zero_input_kwargs(env_id: str) -> dict:
    """``gym.make`` kwargs under which some action applies no input: a Box instead of a Discrete
    space with an even number of actions (none of which is zero)."""
    task = task_of(env_id)
    return {"continuous": True} if not task.continuous and task.num_discrete % 2 == 0 else {}


def zero_action(env) -> np.ndarray | int:
    """The action of no input in ``env``'s action space."""
    task = env.unwrapped.task
    if task.continuous:
        return np.zeros(1, np.float32)
    assert task.num_discrete % 2 == 1, "no zero action; make the env with zero_input_kwargs"
    return task.num_discrete // 2


def rest_state(params: physics.Params) -> np.ndarray | None:
    """The all-zero state if it is an equilibrium without input (then a zero input keeps it at rest
    forever, exactly), else None."""
    zero = np.zeros(params.state_dim)
    return zero if np.all(physics.derivative(zero, 0.0, params) == 0.0) else None


def sample_state(system: str, seed: int = 0) -> np.ndarray:
    """One state from the system's wide start distribution (deterministic)."""
    return systems.get(system).wide.sample(np.random.default_rng(seed), 1)[0]


def euler_lagrange_acceleration(state: np.ndarray, u: float, params: physics.Params, h: float = 1e-5) -> np.ndarray:
    """q_ddot from D q_ddot + (dD/dt) q_dot - 1/2 d/dq (q_dot^T D q_dot) + dV/dq = B u.

    Only :func:`physics.mass_matrix`, :func:`physics.potential` and :func:`physics.input_matrix`
    are used, their q-derivatives by central differences of step ``h`` (error ~ h^2).
    """
    n = params.q_dim
    q, qd = state[:n], state[n:]
    dD = np.empty((n, n, n))  # dD[k] = dD/dq_k
    dV = np.empty(n)
    for k in range(n):
        e = np.zeros(n)
        e[k] = h
        dD[k] = (physics.mass_matrix(q + e, params) - physics.mass_matrix(q - e, params)) / (2 * h)
        dV[k] = (physics.potential(q + e, params) - physics.potential(q - e, params)) / (2 * h)
    d_dot = np.einsum("k,kij->ij", qd, dD)
    grad_kinetic = 0.5 * np.einsum("i,kij,j->k", qd, dD, qd)
    tau = physics.input_matrix(q, params)[:, 0] * u
    rhs = tau - d_dot @ qd + grad_kinetic - dV
    return np.linalg.solve(physics.mass_matrix(q, params), rhs)


def strong_input_kwargs(system: str, factor: float = 10.0) -> dict:
    """``gym.make`` kwargs that multiply the bound of the input (``max_input``) by ``factor``: the
    parameter field it is read from is found by trying each (a strong motor ends episodes sooner)."""
    params = systems.get(system).params()
    for f in dataclasses.fields(params):
        if f.name == "substeps":
            continue
        value = getattr(params, f.name) * factor
        if dataclasses.replace(params, **{f.name: value}).max_input == params.max_input * factor:
            return {f.name: value}
    raise AssertionError(f"no parameter of the {system} sets max_input")


def mixed_ending_kwargs(env_id: str, episode: int, episodes: int = 12) -> dict:
    """``gym.make`` kwargs of a motor strength (1, 3 or 10 times ``max_input``) under which seeded random
    actions end some of ``episodes`` episodes by termination within ``episode`` steps and not others
    (so a short run sees autoresets of both kinds); ten times if none does (a task that does not end)."""
    import gymnasium as gym

    state_id = task_of(env_id).env_ids[1]
    for factor in (1.0, 3.0, 10.0):
        kwargs = strong_input_kwargs(system_of(env_id), factor)
        env = gym.make(state_id, max_episode_steps=episode, **kwargs)
        env.action_space.seed(0)
        ended = 0
        for seed in range(episodes):
            env.reset(seed=seed)
            for _ in range(episode):
                _, _, term, trunc, _ = env.step(env.action_space.sample())
                if term or trunc:
                    ended += term
                    break
        if 0 < ended < episodes:
            return kwargs
    return strong_input_kwargs(system_of(env_id), 10.0)
