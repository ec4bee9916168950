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

from lagnet_envs import physics
from lagnet_envs.envs import FRAMES, history_states
from lagnet_envs.render import ARM_WIDTH, SIZE, check_render_args, draw
from lagnet_envs.tasks import STEP_STATE_MAX, task_for

__all__ = ["Dataset", "generate", "load", "POLICIES", "INITS", "DEFAULT_SIZES"]

POLICIES = ("zero", "random", "centred")
INITS = ("wide", "env")
#: The paper's dataset sizes: (num_trajectories, horizon); the cartpole's as the pendulum's.
DEFAULT_SIZES = {"pendulum": (10_000, 10), "acrobot": (10_000, 2), "cartpole": (10_000, 10)}
#: Velocity range (rad/s) of ``init="wide"`` start states, angles being uniform on the circle.
WIDE_VELOCITY = {"pendulum": 8.0, "acrobot": 4.0}
#: The cartpole's ``init="wide"`` start states, per state variable ``(x, theta, x_dot, theta_dot)``:
#: uniform in ``+-`` these (m, rad, m/s, rad/s). The pole anywhere on the circle and fast enough
#: to go over the top (8 rad/s at the bottom, beyond the 7.7 rad/s of the separatrix); the cart
#: within 1 m of the rail's centre at up to 1 m/s, so over the default 10 observations (0.2 s) of
#: random forces it stays well inside the view (``|x| <= 2.5`` m shows the whole cart).
WIDE_CARTPOLE = (1.0, np.pi, 1.0, 8.0)
#: Random Box actions in ``[-1, 1]`` (the cartpole's) are drawn on this grid: the force, the
#: action times ``max_force``, is then exact in float32 for a ``max_force`` of few significant
#: bits (10 N), so the stored float32 force replays as an exact env action.
NORMALIZED_ACTION_GRID = 2.0**-20
#: ``policy="centred"`` (the cartpole, whose cart random forces drive out of view): the random
#: policy's forces plus a weak PD pull of the cart towards the rail's centre, ``-(kp x + kd x_dot)``
#: with these gains (N/m, N s/m), so that long trajectories keep the cart in the camera's view.
CENTRING_GAINS = (1.0, 1.0)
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
        dim = physics.SYSTEMS[system].state_dim if system in physics.SYSTEMS else None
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
        if "system" not in self.meta:
            raise ValueError(f"dataset meta has no 'system' (expected one of {sorted(physics.SYSTEMS)})")
        if self.meta["system"] not in physics.SYSTEMS:
            raise ValueError(
                f"dataset meta['system'] must be one of {sorted(physics.SYSTEMS)}, got {self.meta['system']!r}"
            )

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
        raise ValueError(f"cannot read dataset {path}: {e}") from e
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
            raise ValueError(f"cannot read dataset {path}: {e}") from e
    if not isinstance(meta, dict):
        raise ValueError(f"{path} is not a lagnet dataset: its meta is not a JSON object")
    return Dataset(**arrays, meta=meta)


def _initial_states(task, init: str, n: int, rng: np.random.Generator) -> np.ndarray:
    if init == "env":
        return np.stack([task.initial_state(rng) for _ in range(n)])
    if task.system == "cartpole":
        high = np.array(WIDE_CARTPOLE)
        return rng.uniform(-high, high, size=(n, 4))
    q_dim = task.params.q_dim
    v = WIDE_VELOCITY[task.system]
    q = rng.uniform(-np.pi, np.pi, size=(n, q_dim))
    qd = rng.uniform(-v, v, size=(n, q_dim))
    return np.concatenate([q, qd], axis=1)


def _policy_torques(task, policy: str, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    if policy == "zero":
        return np.zeros(shape)
    t = task.params.max_input
    if task.continuous and task.normalized:
        k = round(1.0 / NORMALIZED_ACTION_GRID)
        return rng.integers(-k, k, size=shape, endpoint=True) * NORMALIZED_ACTION_GRID * t
    if task.continuous:
        return rng.uniform(-t, t, size=shape)
    n = task.num_discrete  # indices spread evenly over [-t, t], as the envs map them
    return (2.0 * rng.integers(0, n, size=shape) / (n - 1) - 1.0) * t


def _centring_noise(task, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """The random part of ``policy="centred"``: uniform in ``[-1, 1]`` (a Box action), or in
    ``[0, 1)`` (the draw that picks a discrete action)."""
    if task.system != "cartpole":
        raise ValueError(f"policy 'centred' pulls a cart to the rail's centre; the {task.system} has no cart: "
                         "use 'random'")
    return rng.uniform(-1.0, 1.0, size=shape) if task.continuous else rng.uniform(0.0, 1.0, size=shape)


def _centring_force(task, state: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """``policy="centred"``'s force (N) in ``state (N, 4)``: the random force plus the PD pull
    ``-(kp x + kd x_dot)`` (:data:`CENTRING_GAINS`), saturated at ``max_force``; a Box action on
    :data:`NORMALIZED_ACTION_GRID` (so it replays exactly); with discrete actions, pushing right
    with probability ``1/2 + pull / (2 max_force)`` (clipped to [0, 1]), so the mean force is the pull."""
    t = task.params.max_input
    kp, kd = CENTRING_GAINS
    pull = -(kp * state[:, 0] + kd * state[:, 2]) / t
    if not task.continuous:
        return np.where(noise < 0.5 + 0.5 * pull, t, -t)
    u = np.clip(noise + pull, -1.0, 1.0)
    if task.normalized:
        u = np.round(u / NORMALIZED_ACTION_GRID) * NORMALIZED_ACTION_GRID
    return u * t


def generate(
    system: str,
    num_trajectories: int | None = None,
    horizon: int | None = None,
    *,
    policy: str = "zero",
    init: str = "wide",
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
        system: ``"pendulum"``, ``"acrobot"`` or ``"cartpole"``.
        num_trajectories, horizon: default to the paper's sizes (``DEFAULT_SIZES``).
        policy: ``"zero"`` (no torque, the paper's), ``"random"`` (uniform torques or forces, or
            uniform discrete actions, so a forces network and a reward head can be learned) or,
            for the cartpole, ``"centred"`` (the random forces plus a weak pull of the cart
            towards the rail's centre, :data:`CENTRING_GAINS`, which keeps it in view).
        init: ``"wide"``: angles uniform on the circle and velocities uniform in
            ``+-WIDE_VELOCITY`` (the cartpole: uniform in ``+-WIDE_CARTPOLE``); ``"env"``: the
            environment's own start distribution.
        task: the system's task (:data:`lagnet_envs.tasks.TASKS`), which sets the rewards, the
            terminations, the ``"env"`` starts and the actions; None for the system's first
            (the cartpole's ``"balance"``; ``"swingup"`` is the other).
        seed: the only source of randomness; the same seed gives the same dataset.
        size, arm_width, continuous, **params: as the environments.
        chunk: trajectories rendered at once (bounds the memory of rendering).
        progress: show a progress bar.
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; expected one of {POLICIES}")
    if init not in INITS:
        raise ValueError(f"unknown init {init!r}; expected one of {INITS}")
    check_render_args(size=size, arm_width=arm_width)  # the environments' own check
    task = task_for(system, task=task, continuous=continuous, **params)
    default_n, default_t = DEFAULT_SIZES[system]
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
    rng = np.random.default_rng(seed)
    p = task.params
    state = _initial_states(task, init, n, rng)
    # Stored as float32: integrate the float32-rounded torques, so that replaying the stored
    # actions in the environment reproduces the stored states exactly.
    if policy == "centred":
        noise = _centring_noise(task, (n, t - 1), rng)
        torques = np.empty((n, t - 1))
    else:
        torques = _policy_torques(task, policy, (n, t - 1), rng).astype(np.float32).astype(np.float64)
    states = np.empty((n, t, p.state_dim))
    states[:, 0] = state
    for k in range(t - 1):
        if policy == "centred":  # closed loop: the force depends on the state reached
            torques[:, k] = _centring_force(task, states[:, k], noise[:, k]).astype(np.float32)
        states[:, k + 1] = physics.rk4_step(states[:, k], torques[:, k], p)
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
        "init": init,
        "seed": int(seed),
        "size": int(size),
        "arm_width": float(arm_width),
        "continuous": task.continuous,
        "params": {k: getattr(p, k) for k in p.__dataclass_fields__},
    }
    return Dataset(frames, torques[..., None].astype(np.float32), rewards, terminated, states, meta)
