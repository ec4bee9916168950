"""SB3 agents and replay buffers as tensors and JSON, so that loading one cannot run code.

SB3's own ``save`` writes a zip whose ``data`` holds cloudpickled objects (the policy class,
the schedules), and ``save_replay_buffer`` writes a pickle: loading a planted file of either
kind runs its code. Here an agent is one safetensors file: the state dicts of its policy and
optimizers (``BaseAlgorithm.get_parameters``) and its torch variables (SAC's
``log_ent_coef``) as tensors, and in the header a JSON of what rebuilds it: the algorithm's
name, the policy's name, the constructor's keyword arguments (JSON values only), the
observation and action spaces, and the training counters (``num_timesteps``,
``_n_updates``, ...). Loading builds a new agent with the same constructor, then copies the
tensors in. A replay buffer is an ``.npz`` of its arrays, read with ``allow_pickle=False``.

Only names from fixed lists are looked up (``ALGOS``, the algorithm's ``policy_aliases``,
``CONSTRUCTOR_KEYS``, ``COUNTERS``), and every tensor is checked against the rebuilt
agent's names and shapes and for non-finite values, so a tampered file is refused with a
:class:`~world_model.model.checkpoint.CheckpointError` naming the file and what is wrong.
"""

from __future__ import annotations

import io
import json
import numbers
import os
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from lagnet_envs.datasets import load_problem
from world_model.model.checkpoint import (
    CheckpointError,
    atomic_paths,
    check_finite,
    flatten_optimizer_state,
    unflatten_optimizer_state,
)

__all__ = ["save_agent", "load_agent", "save_replay_buffer", "load_replay_buffer", "ALGOS"]

#: SB3 algorithms an agent file may name.
ALGOS = ("SAC", "TD3", "DDPG", "PPO", "A2C", "DQN")
AGENT_FORMAT = "lagnet-sb3-agent"
AGENT_FORMAT_VERSION = 1
REPLAY_FORMAT = "lagnet-sb3-replay"
#: The largest replay buffer an agent file may ask for (transitions).
MAX_BUFFER_SIZE = 10_000_000


def _int_in(low: int, high: int, *also: int) -> tuple[Any, str]:
    """A check that a value is an integer in ``[low, high]`` or one of ``also``, and what it says."""
    extra = "".join(f" or {a}" for a in also)
    return (lambda v: _is_int(v, low, high) or (_is_int(v, -(2**63), 2**63) and v in also),
            f"an integer in [{low}, {high}]{extra}")


def _is_number(v: Any, low: float, high: float, *, above: bool = False) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v)) and (
        low < v if above else low <= v) and v <= high


def _float_in(low: float, high: float, *, above: bool = False, auto: str = "") -> tuple[Any, str]:
    """A check that a value is a number in ``[low, high]`` (``(low, high]`` if ``above``), or the word
    ``"auto"`` if ``auto`` says so (``"auto_X"`` too, with X such a number, if it is ``"auto_X"``)."""

    def check(v: Any) -> bool:
        if isinstance(v, str) and auto:
            if v == "auto":
                return True
            word, _, number = v.partition("_")
            return auto == "auto_X" and word == "auto" and _is_number(_number(number), low, high, above=above)
        return _is_number(v, low, high, above=above)

    bounds = f"{'(' if above else '['}{low}, {high}]"
    return check, f"a number in {bounds}" + (f" or {auto!r}" if auto else "")


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


#: The largest hidden layer, and the most hidden layers, of an agent file's ``policy_kwargs``.
MAX_WIDTH, MAX_LAYERS = 4096, 8


def _net_arch(v: Any) -> bool:
    """``v`` is ``{"net_arch": [w, ...]}``: 1 to ``MAX_LAYERS`` hidden widths in [1, ``MAX_WIDTH``] (nothing else:
    the policy's other keyword arguments, classes among them, are never read from a file)."""
    arch = v.get("net_arch") if isinstance(v, dict) and set(v) == {"net_arch"} else None
    return isinstance(arch, list) and 1 <= len(arch) <= MAX_LAYERS and all(_is_int(w, 1, MAX_WIDTH) for w in arch)


#: Constructor keyword arguments an agent file may carry, each with its check and what it must be:
#: the types SB3 expects and ranges that keep an agent finite and a resume bounded in time and memory.
CONSTRUCTOR_ARGS: dict[str, tuple[Any, str]] = {
    "seed": _int_in(0, 2**32 - 1),
    "learning_rate": _float_in(0.0, 1.0, above=True),
    "buffer_size": _int_in(1, MAX_BUFFER_SIZE),
    "learning_starts": _int_in(0, 10**8),
    "batch_size": _int_in(1, 2**16),
    "tau": _float_in(0.0, 1.0),
    "gamma": _float_in(0.0, 1.0),
    "train_freq": _int_in(1, 10**6),
    "gradient_steps": _int_in(1, 1000, -1),
    "ent_coef": _float_in(0.0, 100.0, auto="auto_X"),
    "target_update_interval": _int_in(1, 10**8),
    "target_entropy": _float_in(-1000.0, 1000.0, auto="auto"),
    "policy_delay": _int_in(1, 1000),
    "target_policy_noise": _float_in(0.0, 10.0),
    "target_noise_clip": _float_in(0.0, 10.0),
    "n_steps": _int_in(1, 2**16),
    "n_epochs": _int_in(1, 1000),
    "gae_lambda": _float_in(0.0, 1.0),
    "clip_range": _float_in(0.0, 10.0, above=True),
    "vf_coef": _float_in(0.0, 100.0),
    "max_grad_norm": _float_in(0.0, 1e6, above=True),
    "exploration_fraction": _float_in(0.0, 1.0),
    "exploration_initial_eps": _float_in(0.0, 1.0),
    "exploration_final_eps": _float_in(0.0, 1.0),
    "policy_kwargs": (_net_arch, f"{{'net_arch': [1 to {MAX_LAYERS} integers in [1, {MAX_WIDTH}]]}}"),
}
CONSTRUCTOR_KEYS = tuple(CONSTRUCTOR_ARGS)
#: The action spaces each algorithm acts in (as SB3 declares them for these two kinds).
ACTION_SPACES = {"SAC": (spaces.Box,), "TD3": (spaces.Box,), "DDPG": (spaces.Box,), "DQN": (spaces.Discrete,),
                 "PPO": (spaces.Box, spaces.Discrete), "A2C": (spaces.Box, spaces.Discrete)}
#: Training counters of SB3 algorithms that a continued ``learn`` reads (those an algorithm has):
#: step and update counts (integers below 2**53, where a float still counts one by one), and fractions.
COUNTERS = (
    "num_timesteps", "_total_timesteps", "_num_timesteps_at_start", "_episode_num", "_n_updates", "_n_calls",
    "exploration_rate", "_current_progress_remaining",
)
_FRACTIONS = ("exploration_rate", "_current_progress_remaining")
MAX_COUNT = 2**53
#: The replay buffer's arrays, as SB3's ``ReplayBuffer`` names them.
REPLAY_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
#: Room for an ``.npy`` member's header (magic, version, the dict of dtype and shape) beside its data.
_NPY_HEADER_BYTES = 4096
_PICKLE_HEADS = (b"\x80", b"PK")  # a pickle's protocol opcode; a zip (SB3's agent.zip, torch.save)


class SpacesOnly(gym.Env):
    """The spaces an SB3 agent is built with, and nothing else: SB3 needs an env to build an
    agent; the caller then gives it a real one with ``agent.set_env``."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        raise RuntimeError("this agent was loaded without an environment; give it one with agent.set_env(env)")

    def step(self, action):
        raise RuntimeError("this agent was loaded without an environment; give it one with agent.set_env(env)")


# --------------------------------------------------------------------------- spaces as JSON


def _space_to_json(space: spaces.Space) -> dict[str, Any]:
    if isinstance(space, spaces.Box):
        return {"type": "Box", "shape": list(space.shape), "dtype": str(space.dtype),
                "low": space.low.tolist(), "high": space.high.tolist()}
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    raise TypeError(f"an agent file stores Box or Discrete spaces, got {space}")


def _is_int(value: Any, low: int, high: int) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) and low <= value <= high


def _space_from_json(value: Any) -> spaces.Space:
    """The space of :func:`_space_to_json`; ``ValueError`` for anything else."""
    if not isinstance(value, dict):
        raise ValueError(f"a space must be a JSON object, got {value!r}")
    if value.get("type") == "Discrete" and _is_int(value.get("n"), 1, 10**6) and _is_int(value.get("start"),
                                                                                           -(10**6), 10**6):
        return spaces.Discrete(value["n"], start=value["start"])
    shape = value.get("shape")
    if value.get("type") != "Box" or not isinstance(shape, list) or not all(_is_int(d, 1, 10**4) for d in shape) \
            or int(np.prod(shape)) > 10**6 or value.get("dtype") not in ("float32", "float64"):
        raise ValueError(f"not a space an agent file stores (a Box of floats or a Discrete): {value!r}")
    low, high = (np.asarray(value.get(k), dtype=value["dtype"]) for k in ("low", "high"))
    if low.shape != tuple(shape) or high.shape != tuple(shape):
        raise ValueError(f"Box bounds of shape {low.shape} / {high.shape}, not {tuple(shape)}")
    return spaces.Box(low, high, tuple(shape), value["dtype"])


# --------------------------------------------------------------------------- agents


def _agent_class(algo: Any):
    if not isinstance(algo, str) or algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {ALGOS}")
    import stable_baselines3 as sb3

    return getattr(sb3, algo)


def _check_constructor(cls, policy: Any, kwargs: Any) -> None:
    """``policy`` and ``kwargs`` are a policy name and keyword arguments of ``cls``'s constructor, each of its
    type and range (``CONSTRUCTOR_ARGS``)."""
    import inspect

    if not isinstance(policy, str) or policy not in cls.policy_aliases:
        raise ValueError(f"unknown policy {policy!r} of {cls.__name__}; expected one of {sorted(cls.policy_aliases)}")
    if not isinstance(kwargs, dict):
        raise ValueError(f"constructor arguments must be a JSON object, got {kwargs!r}")
    unknown = sorted(set(kwargs) - set(CONSTRUCTOR_ARGS))
    if unknown:
        raise ValueError(f"constructor arguments {unknown} are not among those an agent file may carry")
    accepted = inspect.signature(cls.__init__).parameters
    for key, value in kwargs.items():
        if key not in accepted:
            raise ValueError(f"{cls.__name__} takes no constructor argument {key!r}")
        check, expected = CONSTRUCTOR_ARGS[key]
        if not check(value):
            raise ValueError(f"constructor argument {key} must be {expected}, got {value!r}")


def _check_counters(counters: dict[str, Any]) -> None:
    for key, value in counters.items():
        if key not in COUNTERS:
            raise ValueError(f"unknown counter {key!r}")
        fine = _is_number(value, 0.0, 1.0) if key in _FRACTIONS else _is_int(value, 0, MAX_COUNT)
        if not fine:
            kind = "a number in [0, 1]" if key in _FRACTIONS else f"an integer in [0, {MAX_COUNT}]"
            raise ValueError(f"counter {key} must be {kind}, got {value!r}")


def _torch_names(agent) -> tuple[list[str], list[str]]:
    """The names of ``agent``'s state dicts (policy, optimizers) and of its other torch variables."""
    return agent._get_torch_save_params()


def _check_optimizer_shapes(agent, name: str, state: dict[str, Any]) -> None:
    import functools

    optimizer = functools.reduce(getattr, name.split("."), agent)  # "actor.optimizer": agent.actor.optimizer
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for idx, entry in state["state"].items():
        if not 0 <= idx < len(params):
            raise ValueError(f"{name} has state for parameter {idx} of {len(params)}")
        for key, value in entry.items():
            if isinstance(value, torch.Tensor) and value.dim() and value.shape != params[idx].shape:
                raise ValueError(f"{name} state {idx}.{key} has shape {tuple(value.shape)}, its parameter "
                                 f"{tuple(params[idx].shape)}")


def save_agent(path: str | os.PathLike, agent, *, policy: str, kwargs: dict[str, Any]) -> Path:
    """Write ``agent`` (an SB3 algorithm of ``ALGOS``) atomically as one safetensors file.

    Args:
        path: target ``.safetensors`` file.
        policy: the policy's name the agent was built with (``"MlpPolicy"``).
        kwargs: the other keyword arguments of its constructor (``CONSTRUCTOR_KEYS``, JSON
            values); ``env``, ``device`` and ``verbose`` are given at load time.
    """
    cls = _agent_class(type(agent).__name__)
    _check_constructor(cls, policy, kwargs)
    state_dicts, variables = _torch_names(agent)
    tensors: dict[str, torch.Tensor] = {}
    optimizers: dict[str, Any] = {}
    for name, state in agent.get_parameters().items():
        if name not in state_dicts:
            raise ValueError(f"unexpected parameter group {name!r} of {cls.__name__}")
        if "param_groups" in state:  # an optimizer's state dict
            opt_tensors, optimizers[name] = flatten_optimizer_state(state, prefix=f"{name}/")
            tensors.update(opt_tensors)
        else:
            tensors.update({f"{name}/{k}": v.detach().cpu().contiguous().clone() for k, v in state.items()})
    for name in variables:
        tensors[f"var/{name}"] = getattr(agent, name).detach().cpu().contiguous().clone()
    counters = {k: getattr(agent, k) for k in COUNTERS if hasattr(agent, k)}
    header = {
        "algo": cls.__name__, "policy": policy, "kwargs": kwargs, "optimizers": optimizers,
        "counters": {k: v.item() if isinstance(v, np.generic) else v for k, v in counters.items()},
        "observation_space": _space_to_json(agent.observation_space),
        "action_space": _space_to_json(agent.action_space),
    }
    meta = {"format": AGENT_FORMAT, "format_version": str(AGENT_FORMAT_VERSION), "agent": json.dumps(header)}
    path = Path(path)
    with atomic_paths(path) as (tmp,):
        save_file(tensors, str(tmp), metadata=meta)
    return path


def _refuse_pickles(path: Path, what: str) -> None:
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {path}")
    with open(path, "rb") as f:
        head = f.read(2)
    # A replay buffer's .npz is a zip itself; np.load(allow_pickle=False) refuses pickled content there.
    if head[:1] == _PICKLE_HEADS[0] or (head == _PICKLE_HEADS[1] and what == "agent"):
        raise CheckpointError(f"{path} looks like a pickle or an SB3 zip; lagnet never loads those for an {what} "
                              "(loading one can run any code it holds): see docs/security.md")


def _read_agent_file(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    _refuse_pickles(path, "agent")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {name: f.get_tensor(name) for name in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path} is not a readable safetensors file (corrupt or truncated?): {e}") from e
    if meta.get("format") != AGENT_FORMAT:
        raise CheckpointError(f"{path} is not a lagnet agent file (no '{AGENT_FORMAT}' header)")
    if meta.get("format_version") != str(AGENT_FORMAT_VERSION):
        raise CheckpointError(f"{path} has agent format version {meta.get('format_version')!r}; this lagnet reads "
                              f"{AGENT_FORMAT_VERSION}")
    try:
        header = json.loads(meta.get("agent", ""))
    except ValueError as e:
        raise CheckpointError(f"{path} has an unreadable agent header (not JSON): {e}") from e
    except RecursionError:
        raise CheckpointError(f"{path} has an unreadable agent header: its JSON is nested too deeply") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path} has an unreadable agent header: not a JSON object")
    check_finite(path, tensors)
    return header, tensors


def _check_tensors(agent, tensors: dict[str, torch.Tensor], optimizers: dict[str, Any]) -> dict[str, Any]:
    """The parameters of ``agent`` rebuilt from ``tensors``, checked against its own names and shapes."""
    state_dicts, variables = _torch_names(agent)
    own = agent.get_parameters()
    groups = {name.partition("/")[0] for name in tensors}
    bad = sorted(groups - {*state_dicts, "var"})
    if bad:
        raise ValueError(f"unexpected tensor groups {bad}; expected {state_dicts}")
    params: dict[str, Any] = {}
    for name in state_dicts:
        mine = {k[len(name) + 1 :]: v for k, v in tensors.items() if k.startswith(f"{name}/")}
        if "param_groups" in own[name]:
            if name not in optimizers:
                raise ValueError(f"no optimizer state for {name}")
            params[name] = unflatten_optimizer_state(mine, optimizers[name], prefix="")
            _check_optimizer_shapes(agent, name, params[name])
            continue
        expected = {k: tuple(v.shape) for k, v in own[name].items()}
        found = {k: tuple(v.shape) for k, v in mine.items()}
        if found != expected:
            diff = sorted(set(found) ^ set(expected)) or [k for k in found if found[k] != expected[k]]
            raise ValueError(f"{name} does not fit a {type(agent).__name__} of these spaces and arguments: {diff}")
        params[name] = mine
    for name in variables:
        value = tensors.get(f"var/{name}")
        if value is None or value.shape != getattr(agent, name).shape:
            raise ValueError(f"missing or misshapen variable {name}")
    return params


def _restore(agent, header: dict[str, Any], tensors: dict[str, torch.Tensor]) -> None:
    optimizers, counters = header.get("optimizers"), header.get("counters")
    if not isinstance(optimizers, dict) or not isinstance(counters, dict):
        raise ValueError("the header needs 'optimizers' and 'counters' objects")
    params = _check_tensors(agent, tensors, optimizers)
    agent.set_parameters(params, exact_match=True, device="cpu")
    with torch.no_grad():
        for name in _torch_names(agent)[1]:
            getattr(agent, name).data.copy_(tensors[f"var/{name}"])
    _check_counters(counters)
    for key, value in counters.items():
        if not hasattr(agent, key):
            raise ValueError(f"unknown counter {key!r} of a {type(agent).__name__}")
        setattr(agent, key, value)


def load_agent(path: str | os.PathLike, env: gym.Env | None = None, *, algo: str | None = None):
    """An SB3 agent written by :func:`save_agent`, on the CPU, ready to ``predict`` or to ``learn`` on.

    Args:
        path: the ``.safetensors`` agent file.
        env: the environment to continue learning on (default: none; give one later with
            ``agent.set_env``). Its spaces must be the stored ones.
        algo: if given, the file must hold an agent of this algorithm.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: a pickle or SB3 zip (never loaded), corrupt, not an agent file, or
            tensors or header values that do not fit (named in the message).
    """
    path = Path(path)
    header, tensors = _read_agent_file(path)
    try:
        cls = _agent_class(header.get("algo"))
        if algo is not None and cls.__name__ != algo:
            raise ValueError(f"holds a {cls.__name__} agent, not a {algo} one")
        _check_constructor(cls, header.get("policy"), header.get("kwargs"))
        obs_space = _space_from_json(header.get("observation_space"))
        action_space = _space_from_json(header.get("action_space"))
        if not isinstance(action_space, ACTION_SPACES[cls.__name__]):
            kinds = " or ".join(s.__name__ for s in ACTION_SPACES[cls.__name__])
            raise ValueError(f"a {cls.__name__} agent acts in a {kinds} action space, not {action_space}")
        if isinstance(action_space, spaces.Box) and not (np.isfinite(action_space.low).all()
                                                         and np.isfinite(action_space.high).all()):
            raise ValueError(f"the action space {action_space} is not bounded")
        if env is not None and (env.observation_space != obs_space or env.action_space != action_space):
            raise ValueError(f"was saved for the spaces {obs_space}, {action_space}; the env has "
                             f"{env.observation_space}, {env.action_space}")
        agent = cls(header["policy"], env if env is not None else SpacesOnly(obs_space, action_space), verbose=0,
                    device="cpu", **header["kwargs"])
        _restore(agent, header, tensors)
    except (ValueError, TypeError, KeyError, RuntimeError, IndexError, AssertionError) as e:
        raise CheckpointError(f"{path}: {e}") from e
    return agent


def agent_header(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON header of an agent file (algorithm, policy, constructor arguments, spaces, counters)."""
    return _read_agent_file(Path(path))[0]


# --------------------------------------------------------------------------- replay buffers


def save_replay_buffer(path: str | os.PathLike, buffer) -> Path:
    """Write an SB3 ``ReplayBuffer``'s arrays and position atomically as an ``.npz`` (no pickle)."""
    arrays = {k: getattr(buffer, k) for k in REPLAY_ARRAYS if getattr(buffer, k, None) is not None}
    path = Path(path)
    with atomic_paths(path) as (tmp,), open(tmp, "wb") as f:
        np.savez(f, format=np.array(REPLAY_FORMAT), pos=np.int64(buffer.pos), full=np.bool_(buffer.full), **arrays)
    return path


def _read_members(path: Path, expected: dict[str, tuple[np.dtype, tuple[int, ...]]]) -> dict[str, np.ndarray]:
    """The arrays ``expected`` (name -> dtype, shape) of the ``.npz`` at ``path``, nothing else: a member
    that is not expected refuses the file, and each is read only once the archive's directory says that
    it holds no more than its array's bytes (and never more than those are decompressed)."""
    with zipfile.ZipFile(path) as archive:
        infos = archive.infolist()
        names = [i.filename for i in infos]
        wanted = {f"{k}.npy": k for k in expected}
        unknown = sorted(set(names) - set(wanted))
        if unknown or len(set(names)) != len(names):
            raise ValueError(f"holds members {unknown or 'twice'} that a replay buffer file does not have")
        missing = sorted(set(wanted) - set(names))
        if missing:
            raise ValueError(f"has no member {missing[0]}")
        arrays = {}
        for info in infos:
            name = wanted[info.filename]
            dtype, shape = expected[name]
            nbytes = dtype.itemsize * int(np.prod(shape))
            limit = nbytes + _NPY_HEADER_BYTES
            if info.file_size > limit:
                raise ValueError(f"member {info.filename} holds {info.file_size} bytes; a {dtype} array of shape "
                                 f"{shape} takes {nbytes}")
            with archive.open(info) as f:
                raw = f.read(limit + 1)
            if len(raw) > limit:
                raise ValueError(f"member {info.filename} holds more than the {limit} bytes its directory says")
            arrays[name] = np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)
            if arrays[name].dtype != dtype or arrays[name].shape != shape:
                raise ValueError(f"array {name!r} is {arrays[name].dtype} {arrays[name].shape}; the agent's buffer "
                                 f"is {dtype} {shape}")
    return arrays


def load_replay_buffer(path: str | os.PathLike, buffer) -> None:
    """Fill ``buffer`` (a freshly built SB3 ``ReplayBuffer`` of the same size and spaces) from
    :func:`save_replay_buffer`'s file, read with ``allow_pickle=False``.

    Only the members the buffer has are read, each checked against its array's size before it is
    decompressed (a planted member cannot exhaust memory).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: a pickle (never loaded), corrupt or truncated, or arrays that do not fit.
    """
    path = Path(path)
    _refuse_pickles(path, "replay buffer")
    mine = {k: getattr(buffer, k) for k in REPLAY_ARRAYS if getattr(buffer, k, None) is not None}
    expected = {k: (v.dtype, v.shape) for k, v in mine.items()}
    expected.update(format=(np.array(REPLAY_FORMAT).dtype, ()), pos=(np.dtype(np.int64), ()),
                    full=(np.dtype(np.bool_), ()))
    try:
        arrays = _read_members(path, expected)
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, NotImplementedError) as e:
        raise CheckpointError(f"{path} is not a readable replay buffer (corrupt, truncated, tampered or pickled?): "
                              f"{load_problem(e)}") from e
    if str(arrays["format"]) != REPLAY_FORMAT:
        raise CheckpointError(f"{path} is not a lagnet replay buffer (no '{REPLAY_FORMAT}' format entry)")
    for name in mine:
        if not np.all(np.isfinite(arrays[name])):
            raise CheckpointError(f"{path}: array {name!r} holds non-finite values")
    pos, full = int(arrays["pos"]), bool(arrays["full"])
    if not 0 <= pos < buffer.buffer_size:
        raise CheckpointError(f"{path}: pos {pos} / full {full} are not a position in a buffer of "
                              f"{buffer.buffer_size}")
    for name, array in mine.items():
        np.copyto(array, arrays[name])
    buffer.pos, buffer.full = pos, full
