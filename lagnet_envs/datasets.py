"""Image-sequence datasets of the pixel environments, generated in batch.

A dataset holds N trajectories of T observations. Frames are stored once,
``frames (N, T + 2, H, W)``, and ``obs`` is a zero-copy sliding window over them: T + 2
frames per trajectory instead of 3 T (the README gives the size of the paper's sets).
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from lagnet_envs import physics, systems
from lagnet_envs.envs import FRAMES, history_states
from lagnet_envs.limits import check_memory
from lagnet_envs.render import ARM_WIDTH, SIZE, check_render_args, draw
from lagnet_envs.tasks import NORMALIZED_ACTION_GRID, STEP_STATE_MAX, Task, task_for

__all__ = ["Dataset", "generate", "load", "load_problem", "POLICIES", "INITS", "DEFAULT_SIZES", "dataset_bytes"]


def _policy_names() -> tuple[str, ...]:
    extra = [p.name for name in systems.names() for p in systems.get(name).policies]
    return ("zero", "random", *dict.fromkeys(extra))


#: The data-collection policies: ``"zero"`` (no input, the paper's), ``"random"`` (uniform inputs
#: of the task's action convention) and those the systems declare (``Policy``), e.g. the
#: cartpole's ``"centred"``. Each system names the one to collect training data with
#: (``System.collection_policy``).
POLICIES = systems.LiveTuple(_policy_names)
INITS = ("wide", "env")
#: The default ``(num_trajectories, horizon)`` of each system (a live view of the declarations).
DEFAULT_SIZES = systems.view(lambda s: s.default_size)
_ARRAYS = ("frames", "actions", "rewards", "terminated", "states")
_DTYPES = {
    "frames": np.uint8,
    "actions": np.float32,
    "rewards": np.float32,
    "terminated": np.bool_,
    "states": np.float64,
}


@dataclass
class Dataset:
    """Trajectories of one system.

    Attributes:
        frames: ``(N, T + 2, H, W)`` uint8; frame ``k`` is the state at step ``k - 2``.
        actions: ``(N, T - 1, 1)`` float32, the input ``u`` (a torque, N m, or the cartpole's
            force, N) held between obs ``t`` and ``t + 1``; ``physics.input_matrix`` maps it to
            generalized forces.
        rewards: ``(N, T - 1)`` float32, the task reward of each transition.
        terminated: ``(N, T - 1)`` bool, the task's termination after each transition.
        states: ``(N, T, state_dim)`` float64, the true state at obs ``t``.
        meta: how it was made (system, task, policy, seed, params, size, arm width, ...).
    """

    frames: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    states: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._check_arrays()
        self._check_meta()
        for name in ("actions", "rewards", "states"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"dataset array {name!r} must be finite, it holds nan or inf")

    def _check_arrays(self) -> None:
        """dtypes, then shapes consistent with each other (and with the system, if ``meta`` names a known one)."""
        for name, dtype in _DTYPES.items():
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.dtype != dtype:
                got = arr.dtype if isinstance(arr, np.ndarray) else type(arr).__name__
                raise ValueError(f"dataset array {name!r} must be {np.dtype(dtype).name}, got {got}")
        system = self.meta.get("system") if isinstance(self.meta, dict) else None
        dim = systems.get(system).state_dim if isinstance(system, str) and system in systems.names() else None
        if self.states.ndim != 3 or (dim is not None and self.states.shape[-1] != dim):
            which = f"{dim}) for the {system}" if dim is not None else "state_dim)"
            raise ValueError(f"dataset array 'states' must have shape (N, T, {which}, got {self.states.shape}")
        if self.frames.ndim != 4:
            raise ValueError(f"dataset array 'frames' must have shape (N, T + 2, H, W), got {self.frames.shape}")
        n, t = self.states.shape[:2]
        expected = {
            "frames": (n, t + FRAMES - 1) + self.frames.shape[2:],
            "actions": (n, t - 1, 1),
            "rewards": (n, t - 1),
            "terminated": (n, t - 1),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"dataset array {name!r} has shape {getattr(self, name).shape}, expected {shape}")

    def _check_meta(self) -> None:
        if not isinstance(self.meta, dict):
            raise ValueError(f"dataset meta must be a dict, got {type(self.meta).__name__}")
        known = sorted(systems.names())
        if "system" not in self.meta:
            raise ValueError(f"dataset meta has no 'system' (expected one of {known})")
        if not isinstance(self.meta["system"], str) or self.meta["system"] not in known:
            raise ValueError(f"dataset meta['system'] must be one of {known}, got {self.meta['system']!r}")

    @property
    def system(self) -> str:
        return self.meta["system"]

    @property
    def obs(self) -> np.ndarray:
        """``(N, T, 3, H, W)`` uint8: obs ``t`` holds the frames ``t-2, t-1, t`` (a read-only view)."""
        window = np.lib.stride_tricks.sliding_window_view(self.frames, FRAMES, axis=1)  # (N, T, H, W, 3)
        return np.moveaxis(window, -1, 2)

    def __len__(self) -> int:
        return self.states.shape[0]

    @property
    def horizon(self) -> int:
        return self.states.shape[1]

    def subset(self, index: slice | np.ndarray) -> Dataset:
        """The trajectories at ``index`` (a slice gives views, no copy)."""
        return Dataset(*(getattr(self, k)[index] for k in _ARRAYS), meta=dict(self.meta))

    def split(self, test_fraction: float = 0.2) -> tuple[Dataset, Dataset]:
        """Train and test sets: the first ``1 - test_fraction`` of the trajectories, then the rest.

        Trajectories are drawn i.i.d., so this contiguous split is as random as the seed and
        reproducible without any further RNG (the paper's 8,000 / 2,000 for N = 10,000).
        """
        if not 0 < test_fraction < 1:
            raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
        cut = int(round(len(self) * (1 - test_fraction)))
        return self.subset(slice(0, cut)), self.subset(slice(cut, len(self)))

    def save(self, path: str | os.PathLike) -> Path:
        """Write an ``.npz`` atomically (a temporary file renamed into place)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, meta=np.array(json.dumps(self.meta)), **{k: getattr(self, k) for k in _ARRAYS})
            os.chmod(tmp, 0o644)  # mkstemp makes it private; a dataset is an ordinary file
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
        return path


def load_problem(error: BaseException) -> str:
    """What ``np.load(..., allow_pickle=False)``'s ``error`` means, in words that never suggest loading
    the file unsafely (numpy's own message for pickled content does)."""
    text = str(error)
    if "pickle" in text.lower():
        return "it holds pickled (object) data, which lagnet never loads (unpickling can run code)"
    return text


def load(path: str | os.PathLike) -> Dataset:
    """Read a dataset written by :meth:`Dataset.save`.

    Raises:
        ValueError: the file is not a lagnet dataset, or a field is wrong (named in the message):
            an array of another dtype or shape, non-finite actions, rewards or states, or a
            meta without a known ``system``.
    """
    # A truncated or corrupt archive raises zipfile.BadZipFile (not an OSError); a file that
    # is not an archive at all makes np.load raise ValueError (pickled data) or return an array.
    unreadable = (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile)
    try:
        f = np.load(path, allow_pickle=False)
    except unreadable as e:
        raise ValueError(f"cannot read dataset {path}: {load_problem(e)}") from e
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise ValueError(f"{path} is not a lagnet dataset: expected an .npz archive, got a single array")
    with f:
        missing = [k for k in (*_ARRAYS, "meta") if k not in f.files]
        if missing:
            raise ValueError(f"{path} is not a lagnet dataset: missing arrays {missing}")
        try:
            arrays = {k: f[k] for k in _ARRAYS}
            meta = json.loads(str(f["meta"]))
        except unreadable as e:  # json.JSONDecodeError is a ValueError
            raise ValueError(f"cannot read dataset {path}: {load_problem(e)}") from e
    if not isinstance(meta, dict):
        raise ValueError(f"{path} is not a lagnet dataset: its meta is not a JSON object")
    return Dataset(**arrays, meta=meta)


def _initial_states(task: Task, init: str | systems.UniformStarts, n: int, rng: np.random.Generator) -> np.ndarray:
    if isinstance(init, systems.UniformStarts):
        return init.sample(rng, n)
    if init == "env":
        return np.stack([task.initial_state(rng) for _ in range(n)])
    return task.declaration.wide.sample(rng, n)


def _check_init(init: object, task: Task) -> None:
    if isinstance(init, systems.UniformStarts):
        dim = 2 * len(task.declaration.joints)
        if len(init.high) != dim or not all(np.isfinite(h) and h >= 0 for h in init.high):
            raise ValueError(f"init=UniformStarts needs {dim} finite half-ranges >= 0 (the {task.system}'s state "
                             f"(q..., q_dot...)), got {init.high!r}")
    elif not isinstance(init, str) or init not in INITS:
        raise ValueError(f"unknown init {init!r}; expected one of {INITS} or a lagnet_envs.systems.UniformStarts")


def _random_inputs(task: Task, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Uniform inputs of the task's action convention: a Box in the input's units, a normalized Box
    on :data:`NORMALIZED_ACTION_GRID`, or uniform discrete actions."""
    t = task.params.max_input
    if task.continuous and task.normalized:
        k = round(1.0 / NORMALIZED_ACTION_GRID)
        return rng.integers(-k, k, size=shape, endpoint=True) * NORMALIZED_ACTION_GRID * t
    if task.continuous:
        return rng.uniform(-t, t, size=shape)
    n = task.num_discrete  # indices spread evenly over [-t, t], as the envs map them
    return (2.0 * rng.integers(0, n, size=shape) / (n - 1) - 1.0) * t


def _policy(task: Task, name: str) -> systems.Policy:
    if name == "zero":
        return systems.Policy("zero", noise=lambda task, shape, rng: np.zeros(shape))
    if name == "random":
        return systems.Policy("random", noise=_random_inputs)
    policy = task.declaration.policy(name)
    if policy is None:
        own = ["zero", "random", *(p.name for p in task.declaration.policies)]
        raise ValueError(f"policy {name!r} is not one of the {task.system}'s: expected one of {own}")
    return policy


def dataset_bytes(system: str, num_trajectories: int, horizon: int, *, size: int = SIZE) -> int:
    """Bytes that generating ``num_trajectories`` x ``horizon`` observations of ``system`` holds at once:
    the uint8 frames (``T + 2`` per trajectory), the float64 states, and the inputs, rewards and
    terminations with their float64 intermediates."""
    state_dim = systems.get(system).state_dim
    per_trajectory = (horizon + 2) * size * size + 8 * state_dim * horizon + 29 * (horizon - 1)
    return num_trajectories * per_trajectory


def _integrate(task: Task, policy: systems.Policy, state: np.ndarray, t: int, rng: np.random.Generator):
    """States ``(n, t, state_dim)`` from ``state (n, state_dim)`` and the float32-rounded inputs ``(n, t - 1)``.

    The inputs are stored as float32 and the float32-rounded ones integrated, so that replaying
    the stored actions in the environment reproduces the stored states exactly.
    """
    n, p = len(state), task.params
    noise = policy.noise(task, (n, t - 1), rng)
    if policy.inputs is None:  # open loop: the noise is the input
        torques = noise.astype(np.float32).astype(np.float64)
    else:
        torques = np.empty((n, t - 1))
    states = np.empty((n, t, p.state_dim))
    states[:, 0] = state
    for k in range(t - 1):
        if policy.inputs is not None:  # closed loop: the input depends on the state reached
            torques[:, k] = policy.inputs(task, states[:, k], noise[:, k]).astype(np.float32)
        states[:, k + 1] = physics.rk4_step(states[:, k], torques[:, k], p)
    return states, torques


def generate(
    system: str,
    num_trajectories: int | None = None,
    horizon: int | None = None,
    *,
    policy: str = "zero",
    init: str | systems.UniformStarts = "wide",
    task: str | None = None,
    seed: int = 0,
    size: int = SIZE,
    arm_width: float = ARM_WIDTH,
    continuous: bool | None = None,
    chunk: int = 256,
    progress: bool = False,
    **params: float,
) -> Dataset:
    """Generate ``num_trajectories`` trajectories of ``horizon`` observations.

    Args:
        system: a registered system's name (:func:`lagnet_envs.systems.names`).
        num_trajectories, horizon: default to the system's ``default_size`` (``DEFAULT_SIZES``).
        policy: ``"zero"`` (no input, the paper's), ``"random"`` (uniform torques or forces, or
            uniform discrete actions, so a forces network and a reward head can be learned), or a
            policy the system declares (:data:`POLICIES`; its ``collection_policy`` is the one
            that keeps it in view, e.g. the cartpole's ``"centred"``).
        init: ``"wide"``: the declaration's wide start states (``System.wide``: angles uniform on
            the circle, velocities and positions uniform in ranges); ``"env"``: the task's own
            start distribution; a :class:`lagnet_envs.systems.UniformStarts`: states uniform in
            its half-ranges (for example wider than ``System.wide``, to show a task's bounds).
        task: the system's task (its declaration's ``tasks``), which sets the rewards, the
            terminations, the ``"env"`` starts and the actions; None for the system's first.
        seed: the only source of randomness; the same seed gives the same dataset.
        size, arm_width, continuous, **params: as the environments.
        chunk: trajectories rendered at once (bounds the memory of rendering).
        progress: show a progress bar.
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; expected one of {tuple(POLICIES)}")
    check_render_args(size=size, arm_width=arm_width)  # the environments' own check
    task = task_for(system, task=task, continuous=continuous, **params)
    _check_init(init, task)
    chosen = _policy(task, policy)
    default_n, default_t = task.declaration.default_size
    n = default_n if num_trajectories is None else num_trajectories
    t = default_t if horizon is None else horizon
    for name, value, low in (("num_trajectories", n, 1), ("horizon", t, 2), ("seed", seed, 0), ("chunk", chunk, 1)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)):
            raise TypeError(f"{name} must be an int >= {low}, got {value!r}")
    if n < 1 or t < 2:
        raise ValueError(f"need num_trajectories >= 1 and horizon >= 2, got {n}, {t}")
    if seed < 0 or chunk < 1:
        name, value, low = ("seed", seed, 0) if seed < 0 else ("chunk", chunk, 1)
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    n, t = int(n), int(t)
    check_memory(dataset_bytes(system, n, t, size=size), f"{n:,} {system} trajectories of {t:,} observations",
                 "lower num_trajectories, horizon or size")  # fmt: skip
    rng = np.random.default_rng(seed)
    p = task.params
    states, torques = _integrate(task, chosen, _initial_states(task, init, n, rng), t, rng)
    if not np.all(np.abs(states) <= STEP_STATE_MAX):
        raise ValueError(f"the {system} integration diverged: use a smaller dt or more substeps, or a shorter horizon")
    rewards = task.reward(states[:, :-1], torques, states[:, 1:]).astype(np.float32)
    terminated = task.terminated(states[:, 1:])
    history = history_states(states[:, 0], p)[:, : FRAMES - 1]  # (N, 2, state_dim)
    frames = np.empty((n, t + FRAMES - 1, size, size), np.uint8)
    for lo in tqdm(range(0, n, chunk), desc=f"render {system}", disable=not progress, unit_scale=chunk):
        hi = min(n, lo + chunk)
        seq = np.concatenate([history[lo:hi], states[lo:hi]], axis=1)
        frames[lo:hi] = draw(seq, p, size=size, arm_width=arm_width)
    meta = {
        "system": system,
        "task": task.name,
        "policy": policy,
        "init": init if isinstance(init, str) else "uniform",
        **({} if isinstance(init, str) else {"starts": [float(h) for h in init.high]}),
        "seed": int(seed),
        "size": int(size),
        "arm_width": float(arm_width),
        "continuous": task.continuous,
        "params": {k: getattr(p, k) for k in p.__dataclass_fields__},
    }
    return Dataset(frames, torques[..., None].astype(np.float32), rewards, terminated, states, meta)
