"""Finite-horizon dynamic programming for a system of one degree of freedom.

A system with one joint has a 2-D state ``s = (q, q_dot)``, so its optimal finite-horizon policy
can be computed instead of searched for: value iteration on a grid over the angle's circle and
a velocity interval,

    V_0 = 0,    V_k(s) = max_u  r(s, u) + V_{k-1}(f(s, u)),    k = 1 .. horizon,

over a finite set of torques ``u``, with ``V`` between grid points interpolated bilinearly
(periodic in the angle, clamped at the velocity bounds). ``V_k(s)`` is the best return of ``k``
steps from ``s``. The policy is the greedy one-step lookahead from the *exact* state, not its grid
cell: at episode step ``t`` of ``horizon``, ``u = argmax_u r(s, u) + V_{horizon - t - 1}(f(s, u))``.

Everything here is generic over a step function ``f`` and a reward function ``r`` on batched
numpy arrays:

- :func:`value_iteration` computes the :class:`ValueTables`; :meth:`ValueTables.lookahead` is the
  policy. :mod:`world_model.control.dp_reference` runs them on the true physics and reward: the
  physical limit of a task, the benchmark's reference.
- :class:`DPController` runs them in a learned model's own coordinates: its ``step`` and reward
  head on a grid of its latent ``(q, q_dot)``, acting on the real pixel env through the model's
  encoder (``lagnet plan --controller dp``). It uses no true state and no true reward. Its value
  tables are computed once per model and cached in a safetensors file keyed by the model's
  digest (:func:`model_digest`): beside the checkpoint when the controller is told the checkpoint's
  path, else in the user's cache directory (:func:`cache_dir`).

The grid's velocity bound (:func:`free_motion_speed`): ``VELOCITY_MARGIN`` times the largest speed
of free motion (zero torque) from rest at the grid's angles over the horizon. For a pendulum that
is the speed at the bottom of a fall from the top, the fastest a swing-up needs to be; for a
learned model it is measured in the model's own chart (its velocity units), so the bound needs no
true state and no data. Velocities beyond the bound take the value at the bound.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from world_model.control.controllers import ModelController, RewardFn
from world_model.control.dp_cache import DPCacheError, cache_dir, load_tables, model_digest, save_tables
from world_model.model.lagnetvip import LagNetViP
from world_model.model.lagrangian import LagrangianDynamics

__all__ = [
    "Grid",
    "ValueTables",
    "value_iteration",
    "free_motion_speed",
    "DPController",
    "DPCacheError",
    "model_digest",
    "cache_dir",
    "save_tables",
    "load_tables",
    "ANGLE_POINTS",
    "VELOCITY_POINTS",
    "TORQUE_POINTS",
    "VELOCITY_MARGIN",
]

#: ``step(states (N, 2), torques (N,)) -> next states (N, 2)``, float64 numpy.
StepFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
#: ``reward(states (N, 2), torques (N,), next_states (N, 2)) -> (N,)``, float64 numpy.
TransitionReward = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]

#: The default grid: points on the angle's circle, on the velocity interval (odd: 0 is a point), torques.
ANGLE_POINTS, VELOCITY_POINTS, TORQUE_POINTS = 256, 241, 41
#: The velocity bound over the fastest free motion (:func:`free_motion_speed`).
VELOCITY_MARGIN = 1.5
#: The reward of a transition whose next state is not finite (a diverging model): finite, so
#: that interpolation weights of zero never meet an infinity, and below any real return.
DIVERGED_REWARD = -1e9
#: Transitions stepped at a time while the tables are computed.
BATCH = 16_384
#: Up to this many transitions (an action's lookahead) a model steps on its numpy path.
NUMPY_ROWS = 1024


# --------------------------------------------------------------------------- the grid


@dataclass(frozen=True)
class Grid:
    """A regular grid over ``(q, q_dot)``: ``angles`` points on the circle ``[-pi, pi)`` (periodic)
    times ``velocities`` points on ``[-velocity_bound, velocity_bound]``. States are numbered
    angle-major: state ``i * velocities + j`` is ``(q_i, q_dot_j)``."""

    velocity_bound: float
    angles: int = ANGLE_POINTS
    velocities: int = VELOCITY_POINTS

    def __post_init__(self) -> None:
        b = self.velocity_bound
        if isinstance(b, bool) or not isinstance(b, (int, float)) or not math.isfinite(b) or b <= 0:
            raise ValueError(f"velocity_bound must be a finite number > 0, got {b!r}")
        for name, value, low in (("angles", self.angles, 4), ("velocities", self.velocities, 3)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")

    @property
    def size(self) -> int:
        return self.angles * self.velocities

    @property
    def shape(self) -> tuple[int, int]:
        return (self.angles, self.velocities)

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """The grid's angles ``(angles,)`` and velocities ``(velocities,)``, float64."""
        q = -math.pi + 2 * math.pi * np.arange(self.angles) / self.angles
        return q, np.linspace(-self.velocity_bound, self.velocity_bound, self.velocities)

    def states(self) -> np.ndarray:
        """Every grid state, ``(size, 2)`` float64, in the grid's numbering."""
        q, v = self.axes()
        return np.stack(np.meshgrid(q, v, indexing="ij"), axis=-1).reshape(-1, 2)

    def neighbours(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The bilinear interpolation of finite ``states (N, 2)``: the 4 grid states around each
        ``(N, 4)`` int64 and their weights ``(N, 4)`` float64 (summing to 1)."""
        s = np.asarray(states, dtype=np.float64)
        fq = (s[:, 0] + math.pi) * (self.angles / (2 * math.pi))
        i0 = np.floor(fq)
        a = fq - i0
        i0 = i0.astype(np.int64) % self.angles
        i1 = (i0 + 1) % self.angles
        dv = 2 * self.velocity_bound / (self.velocities - 1)
        fv = (np.clip(s[:, 1], -self.velocity_bound, self.velocity_bound) + self.velocity_bound) / dv
        j0 = np.minimum(np.floor(fv).astype(np.int64), self.velocities - 2)
        b = np.clip(fv - j0, 0.0, 1.0)
        nv = self.velocities
        index = np.stack([i0 * nv + j0, i1 * nv + j0, i0 * nv + j0 + 1, i1 * nv + j0 + 1], axis=-1)
        weight = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b], axis=-1)
        return index, weight


# --------------------------------------------------------------------------- value iteration


@dataclass(frozen=True)
class ValueTables:
    """The optimal values of every remaining horizon on a grid, and the greedy policy they define.

    Attributes:
        grid: the grid.
        torques: the torques the maximum runs over, ``(A,)`` float64.
        values: ``(horizon + 1, angles, velocities)`` float32; ``values[k]`` is ``V_k``, the best
            return of ``k`` steps from each grid state (``values[0] = 0``).
    """

    grid: Grid
    torques: np.ndarray
    values: np.ndarray

    @property
    def horizon(self) -> int:
        return self.values.shape[0] - 1

    def value(self, states: np.ndarray, remaining: np.ndarray | int) -> np.ndarray:
        """``V_remaining`` interpolated at ``states (N, 2)``: ``(N,)`` float64; NaN where a state is not
        finite. ``remaining``: ``(N,)`` or one int in ``[0, horizon]``."""
        s = np.asarray(states, dtype=np.float64)
        ok = np.isfinite(s).all(-1)
        index, weight = self.grid.neighbours(np.where(ok[:, None], s, 0.0))
        k = np.broadcast_to(np.asarray(remaining, dtype=np.int64), ok.shape)
        flat = self.values.reshape(self.values.shape[0], -1)
        v = (flat[k[:, None], index] * weight).sum(-1)
        return np.where(ok, v, np.nan)

    def lookahead(self, step: StepFn, reward: TransitionReward, states: np.ndarray,
                  remaining: np.ndarray | int) -> np.ndarray:
        """The greedy torques ``(N,)`` at ``states (N, 2)`` with ``remaining`` steps to go (in
        ``[1, horizon]``): ``argmax_u r(s, u) + V_{remaining - 1}(step(s, u))`` over :attr:`torques`,
        from the exact states (a diverging step never wins)."""
        s = np.asarray(states, dtype=np.float64)
        n, a = len(s), len(self.torques)
        k = np.broadcast_to(np.asarray(remaining, dtype=np.int64), (n,))
        if np.any((k < 1) | (k > self.horizon)):
            raise ValueError(f"remaining steps must be in [1, {self.horizon}], got {np.unique(k).tolist()}")
        x, u = np.repeat(s, a, axis=0), np.tile(self.torques, n)
        nxt = np.asarray(step(x, u), dtype=np.float64)
        q = np.asarray(reward(x, u, nxt), dtype=np.float64) + self.value(nxt, np.repeat(k - 1, a))
        q = np.where(np.isfinite(q), q, -np.inf).reshape(n, a)
        return self.torques[q.argmax(1)]


def _check_torques(torques: np.ndarray | list[float]) -> np.ndarray:
    t = np.asarray(torques, dtype=np.float64).reshape(-1)
    if t.size == 0 or not np.isfinite(t).all():
        raise ValueError(f"torques must be a non-empty list of finite numbers, got {torques!r}")
    return t


def _check_horizon(horizon: object) -> int:
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
    return int(horizon)


def transitions(step: StepFn, reward: TransitionReward, grid: Grid, torques: np.ndarray, *,
                batch: int = BATCH, progress: bool = False, desc: str = "dp: grid dynamics"):
    """Every grid state under every torque, as the sparse interpolation matrix ``P (A * S, S)``
    (row ``a * S + i``: the 4 grid states around ``step(s_i, u_a)`` and their weights) and the rewards
    ``(A * S,)`` (:data:`DIVERGED_REWARD` where the step is not finite)."""
    import scipy.sparse

    states = grid.states()
    size, count = grid.size, len(torques)
    total = size * count
    rewards = np.empty(total)
    columns = np.empty((total, 4), dtype=np.int32)
    weights = np.empty((total, 4))
    for start in tqdm(range(0, total, batch), desc=desc, disable=not progress, unit="batch"):
        rows = np.arange(start, min(start + batch, total))
        x, u = states[rows % size], torques[rows // size]
        nxt = np.asarray(step(x, u), dtype=np.float64)
        r = np.asarray(reward(x, u, nxt), dtype=np.float64)
        ok = np.isfinite(nxt).all(-1) & np.isfinite(r)
        index, weight = grid.neighbours(np.where(ok[:, None], nxt, 0.0))
        rewards[rows] = np.where(ok, r, DIVERGED_REWARD)
        columns[rows] = index
        weights[rows] = weight
    matrix = scipy.sparse.csr_matrix((weights.reshape(-1), columns.reshape(-1), np.arange(0, 4 * total + 1, 4)),
                                     shape=(total, size))
    return matrix, rewards


def value_iteration(step: StepFn, reward: TransitionReward, grid: Grid, torques: np.ndarray | list[float],
                    horizon: int, *, batch: int = BATCH, progress: bool = False) -> ValueTables:
    """Finite-horizon value iteration of ``step`` and ``reward`` on ``grid`` (see the module docstring).

    Args:
        step: the dynamics, batched (``(N, 2)`` states and ``(N,)`` torques, float64).
        reward: the reward of a transition, batched.
        grid: the grid of states.
        torques: the torques to choose from, ``(A,)``.
        horizon: the episode's length in steps.
        batch: transitions stepped at a time (memory against per-call cost).
        progress: show progress bars (the grid's dynamics, then the iterations).

    Returns:
        ``V_0 .. V_horizon`` on the grid, computed in float64 and stored in float32.
    """
    torques = _check_torques(torques)
    horizon = _check_horizon(horizon)
    matrix, rewards = transitions(step, reward, grid, torques, batch=batch, progress=progress)
    values = np.zeros((horizon + 1, grid.size), dtype=np.float32)
    v = np.zeros(grid.size)
    for k in tqdm(range(1, horizon + 1), desc="dp: value iteration", disable=not progress, unit="step"):
        v = (rewards + matrix @ v).reshape(len(torques), grid.size).max(0)
        values[k] = v
    return ValueTables(grid, torques, values.reshape(horizon + 1, *grid.shape))


def free_motion_speed(step: StepFn, *, angles: int = ANGLE_POINTS, steps: int) -> float:
    """The largest ``|q_dot|`` of free motion (zero torque) from rest at ``angles`` evenly spaced
    angles, over ``steps`` steps (non-finite steps ignored)."""
    q = -math.pi + 2 * math.pi * np.arange(angles) / angles
    s = np.stack([q, np.zeros_like(q)], axis=-1)
    zero = np.zeros(angles)
    fastest = 0.0
    for _ in range(steps):
        s = np.asarray(step(s, zero), dtype=np.float64)
        ok = np.isfinite(s).all(-1)
        if not ok.any():
            break
        fastest = max(fastest, float(np.abs(s[ok, 1]).max()))
        s = s[ok]
        zero = zero[: len(s)]
    if not fastest > 0:
        raise ValueError("free motion from rest stays at rest (or diverges), so it gives no velocity bound: "
                         "pass grid=Grid(velocity_bound=...) with the bound in the coordinates' units")
    return fastest


# --------------------------------------------------------------------------- the controller


def check_one_dof(model: LagNetViP) -> None:
    """Raise ``ValueError`` unless ``model``'s latent is ``(q, q_dot)`` of one revolute joint."""
    from lagnet_envs import physics

    c = model.config
    if c.q_dim != 1 or c.latent_dim != 2:
        raise ValueError(
            f"the dp controller needs a model of one degree of freedom (latent (q, q_dot), 2 numbers); this "
            f"{c.system} model has {c.q_dim} (latent_dim={c.latent_dim}): a grid over its {c.latent_dim}-D latent "
            "would grow as points^latent_dim. Use a sampling planner (mppi, cem-energy) or energy instead")
    if not model.angles:
        raise ValueError("the dp controller needs an angle model (coordinates='angles'): its grid covers the "
                         f"joint angle's circle, and this model has {c.coordinates} coordinates")
    joints = getattr(physics.params_for(c.system), "joints", (physics.REVOLUTE,))
    if joints[0] != physics.REVOLUTE:
        raise ValueError(f"the dp controller's grid covers a revolute joint's circle; the {c.system}'s joint is "
                         f"{joints[0]}")


class DPController(ModelController):
    """Value iteration in the learned coordinates: the optimal policy of the learned model.

    The tables are :func:`value_iteration` of the model's own ``step`` and reward head on a grid
    of its latent ``(q, q_dot)`` (``angles`` x ``velocities``, the velocity bound by
    :func:`free_motion_speed` of the model, unless ``grid`` is given), over ``torques`` evenly
    spaced torques of the action space (a Discrete space: its choices), for ``horizon`` steps (the
    task's episode length). They are computed once per model, on the first action (or
    :meth:`prepare`), with progress bars, and cached (see ``cache``). An action is the greedy
    one-step lookahead from the encoded latent, with ``horizon - t`` steps to go at episode step
    ``t`` (after the horizon, the longest table).

    Args:
        model: a trained LagNetViP of one degree of freedom, angle coordinates.
        grid: the grid (default: ``ANGLE_POINTS`` x ``VELOCITY_POINTS``, bound from the model).
        torques: how many torques of a Box action space (default ``TORQUE_POINTS``).
        horizon: steps of the episode (default: the task's episode length).
        reward_fn: ``r(z (B, L), u (B, m)) -> (B,)`` instead of the model's reward head.
        cache: the cache file; ``"auto"`` (default): beside ``checkpoint`` when given
            (``NAME.dp.safetensors``), else in :func:`cache_dir` under the key; ``None``: none (the
            tables live in memory).
        checkpoint: the file the model was loaded from, if any (where ``"auto"`` caches).
        progress: progress bars while the tables are computed.
        **common: :class:`ModelController`'s other arguments (``task``, ``action_space``, ``encoder``,
            ``observer``, ``seed``).

    Raises:
        ValueError: a model of more than one degree of freedom, or not of angle coordinates.
    """

    def __init__(self, model: LagNetViP, *, grid: Grid | None = None, torques: int | None = None,
                 horizon: int | None = None, reward_fn: RewardFn | None = None,
                 cache: str | os.PathLike | None = "auto", checkpoint: str | os.PathLike | None = None,
                 progress: bool = True, **common: Any) -> None:
        check_one_dof(model)
        super().__init__(model, **common)
        if grid is not None and not isinstance(grid, Grid):
            raise TypeError(f"grid must be a Grid, got {type(grid).__name__}")
        if self.choices is not None:
            self.torques = self.choices.double().cpu().numpy()
        else:
            count = TORQUE_POINTS if torques is None else torques
            if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 2:
                raise ValueError(f"torques must be an integer >= 2, got {count!r}")
            self.torques = np.linspace(float(self.low[0]), float(self.high[0]), int(count))
        if horizon is None:
            horizon = self.task.max_episode_steps
        self.horizon = _check_horizon(horizon)
        self.grid = grid
        self.reward_fn = reward_fn or model.reward
        self.progress = bool(progress)
        self.cache_path = self._cache_path(cache, checkpoint)
        self._tables: ValueTables | None = None
        self._t: np.ndarray | None = None  # (N,) episode steps taken
        self.cache_status = ""  # after prepare(): "loaded", "computed" or "computed (why)"

    # ----------------------------------------------------------------- the tables
    def _settings(self) -> dict[str, Any]:
        grid = self.grid or Grid(1.0)
        return {"angles": grid.angles, "velocities": grid.velocities, "torques": self.torques.tolist(),
                "horizon": self.horizon, "velocity_bound": None if self.grid is None else self.grid.velocity_bound,
                "margin": VELOCITY_MARGIN, "reward": "head" if self.reward_fn == self.model.reward else "given"}

    def cache_key(self) -> str:
        """The SHA-256 of the model's digest and the tables' settings."""
        text = json.dumps({"model": model_digest(self.model), **self._settings()}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()

    def _cache_path(self, cache: str | os.PathLike | None, checkpoint: str | os.PathLike | None) -> Path | None:
        if cache is None:
            return None
        if cache != "auto":
            return Path(cache)
        if self.reward_fn != self.model.reward:
            return None  # a given reward function has no digest
        try:
            key = self.cache_key()
        except ValueError:
            return None  # given dynamics functions: nothing to key a file by
        if checkpoint is not None and Path(checkpoint).is_file():
            p = Path(checkpoint)
            return p.with_name(p.stem + ".dp.safetensors")
        return cache_dir() / f"{key[:24]}.safetensors"

    def _on_numpy(self, rows: int) -> bool:
        """Whether ``rows`` transitions go through the model's numpy path: one action's few, on the
        CPU, when the dynamics are networks (a third of torch's time for 41 rows; torch is faster
        for the grid's large batches)."""
        dyn = self.model.dynamics
        return (rows <= NUMPY_ROWS and self.device.type == "cpu" and self.reward_fn == self.model.reward
                and not (isinstance(dyn, LagrangianDynamics) and not dyn.supports_numpy))

    def _step(self, states: np.ndarray, torques: np.ndarray) -> np.ndarray:
        if self._on_numpy(len(states)):
            z, u = states.astype(np.float32), torques.astype(np.float32)[:, None]
            return self.model.step(z, u).astype(np.float64)
        z = torch.as_tensor(states, dtype=torch.float32, device=self.device)
        u = torch.as_tensor(torques, dtype=torch.float32, device=self.device)[:, None]
        with torch.no_grad():
            return self.model.step(z, u).double().cpu().numpy()

    def _reward(self, states: np.ndarray, torques: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        if self._on_numpy(len(states)):
            return self.model.reward(states.astype(np.float32), torques.astype(np.float32)[:, None]).astype(np.float64)
        z = torch.as_tensor(states, dtype=torch.float32, device=self.device)
        u = torch.as_tensor(torques, dtype=torch.float32, device=self.device)[:, None]
        with torch.no_grad():
            return self.reward_fn(z, u).double().cpu().numpy()

    def _compute(self) -> ValueTables:
        grid = self.grid
        if grid is None:
            grid = Grid(VELOCITY_MARGIN * free_motion_speed(self._step, steps=self.horizon))
        return value_iteration(self._step, self._reward, grid, self.torques, self.horizon, progress=self.progress)

    def prepare(self) -> ValueTables:
        """The value tables: from the cache if it holds this model's, else computed (and cached);
        the first call does the work, later ones return the same tables."""
        if self._tables is not None:
            return self._tables
        why = ""
        path = self.cache_path
        if path is not None:
            key = self.cache_key()
            grid = self.grid or Grid(1.0)
            tables, why = load_tables(path, key, horizon=self.horizon, torques=self.torques,
                                      angles=grid.angles, velocities=grid.velocities)
            if tables is not None:
                self._tables, self.cache_status = tables, "loaded"
                return tables
        tables = self._compute()
        self.cache_status = "computed" + (f" ({why})" if why and why != "no cache yet" else "")
        if path is not None:
            if why not in ("", "no cache yet"):
                warnings.warn(f"{path}: {why}; recomputed the dp value tables and overwriting it", stacklevel=2)
            try:
                save_tables(path, tables, key)
            except OSError as e:
                warnings.warn(f"could not write the dp value tables to {path} ({e}); they are kept in memory only",
                              stacklevel=2)
        self._tables = tables
        return tables

    @property
    def tables(self) -> ValueTables:
        return self.prepare()

    # ----------------------------------------------------------------- acting
    @property
    def episode_steps(self) -> np.ndarray | None:
        """The steps each env's episode has taken so far ``(N,)`` (None before the first action)."""
        return None if self._t is None else self._t.copy()

    def _forget(self, rows: np.ndarray | None) -> None:
        if rows is None or self._t is None:
            self._t = None
        else:
            self._t[rows] = 0

    def act(self, z: Tensor) -> Tensor:
        tables = self.prepare()
        n = z.shape[0]
        if self._t is None or len(self._t) != n:
            self._t = np.zeros(n, dtype=np.int64)
        remaining = np.clip(self.horizon - self._t, 1, self.horizon)
        torque = tables.lookahead(self._step, self._reward, z.double().cpu().numpy(), remaining)
        self._t += 1
        return torch.as_tensor(torque, dtype=torch.float32, device=self.device)[:, None]
