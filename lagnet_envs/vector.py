"""Native batched environments: physics and rendering over the whole batch at once.

Every id a system's declaration registers has a vector entry point here (``gym.make_vec(id,
num_envs=N, vectorization_mode="vector_entry_point")``), a function named after the system and
task (``pendulum_pixel``, ``cartpole_swingup_state``) made from the declaration when first asked for.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from lagnet_envs import physics, systems
from lagnet_envs.envs import FRAMES, LagShell, check_reset_options, history_states
from lagnet_envs.limits import check_memory
from lagnet_envs.render import ARM_WIDTH, RENDER_SIZE, SIZE, to_rgb
from lagnet_envs.tasks import check_step

__all__ = ["LagVectorEnv", "LagSubEnv", "SubEnv", "make_vector", "final_obs_array", "MAX_NUM_ENVS"]

#: The most sub-environments of one batch: each owns a generator (about 1 KiB, and a fraction of a
#: millisecond to seed from the OS), so more would take minutes to make.
MAX_NUM_ENVS = 2**17
#: The options ``LagVectorEnv.reset`` understands.
RESET_OPTIONS = ("state", "reset_mask")


def seeds_for(seed: int | list[int | None] | None, num_envs: int) -> list[int | None]:
    """Per-environment seeds, as gymnasium's ``SyncVectorEnv``: ``seed + i`` for an int."""
    if seed is None or isinstance(seed, (int, np.integer)):
        return [None if seed is None else int(seed) + i for i in range(num_envs)]
    seeds = list(seed)
    if len(seeds) != num_envs:
        raise ValueError(f"got {len(seeds)} seeds for {num_envs} environments")
    return seeds


def final_obs_array(obs: np.ndarray, done: np.ndarray) -> np.ndarray:
    """SAME_STEP's ``info["final_obs"]``: an ``(N,)`` object array, ``obs[i]`` where ``done[i]``, else None.

    Filled element by element: ``np.array(list, dtype=object)`` of equal-shape arrays would
    build an ``(N, *obs_shape)`` object array when every sub-env is done, not N observations.
    """
    out = np.full(len(done), None, dtype=object)
    for i in np.flatnonzero(done):
        out[i] = obs[i]
    return out


def masked_info(info: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """``info`` for the sub-envs in ``mask`` only, as gymnasium's vector envs batch infos.

    Each batched array keeps its rows where ``mask`` is true and is zero elsewhere, and its
    ``"_key"`` entry becomes ``mask`` (SAME_STEP's ``final_info``, a masked reset's info).
    """
    out: dict[str, np.ndarray] = {}
    for key, value in info.items():
        if key.startswith("_"):
            continue
        out[key] = np.where(mask.reshape(mask.shape + (1,) * (value.ndim - 1)), value, np.zeros_like(value))
        out["_" + key] = mask.copy()
    return out


def autoreset_mode_of(value: object) -> AutoresetMode:
    """``value`` (an ``AutoresetMode`` or its string value) as an ``AutoresetMode``, else ``ValueError``."""
    try:
        return AutoresetMode(value)
    except ValueError:
        known = ", ".join(repr(m.value) for m in AutoresetMode)
        raise ValueError(f"autoreset_mode must be one of {known} (or an AutoresetMode), got {value!r}") from None


class SubEnv:
    """Sub-environment ``index`` of a batched ``VectorEnv``, as SB3's ``get_attr`` / ``env_method`` see it.

    A native batch has no per-env objects, so this view answers for one: its
    ``observation_space`` / ``action_space`` are the batch's single spaces, and any other
    public attribute is the batch's own, shared by every sub-environment (the physical
    parameters, ``render_mode``, ...). Subclasses add the per-environment attributes, as
    properties; only those can be set on a view (a shared one is set on the batch).
    """

    def __init__(self, venv: VectorEnv, index: int) -> None:
        if not 0 <= index < venv.num_envs:
            raise IndexError(f"sub-environment index {index} out of range for {venv.num_envs} environments")
        object.__setattr__(self, "_venv", venv)
        object.__setattr__(self, "_index", int(index))

    @classmethod
    def is_per_env(cls, name: str) -> bool:
        """Whether ``name`` is a per-environment attribute that a view can set (a property with a setter)."""
        attr = getattr(cls, name, None)
        return isinstance(attr, property) and attr.fset is not None

    @property
    def observation_space(self) -> spaces.Space:
        return self._venv.single_observation_space

    @property
    def action_space(self) -> spaces.Space:
        return self._venv.single_action_space

    @property
    def unwrapped(self) -> SubEnv:
        return self

    def get_wrapper_attr(self, name: str) -> Any:
        """``getattr(self, name)``, as ``gymnasium.Env.get_wrapper_attr`` (what SB3's ``DummyVecEnv`` calls)."""
        return getattr(self, name)

    def __getattr__(self, name: str) -> Any:  # only for names the view does not define
        if name.startswith("_"):
            raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")
        try:
            return getattr(self._venv, name)
        except AttributeError:
            raise AttributeError(f"{type(self._venv).__name__} has no attribute {name!r}") from None

    def __setattr__(self, name: str, value: Any) -> None:
        if hasattr(type(self), name) and not self.is_per_env(name):
            raise AttributeError(f"{name!r} of a {type(self).__name__} is read-only")
        if not self.is_per_env(name):
            raise AttributeError(
                f"{name!r} is not a per-environment attribute of a {type(self._venv).__name__}; "
                "it is shared by the batch, so set it on the vector env for all sub-environments"
            )
        object.__setattr__(self, name, value)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self._index} of {type(self._venv).__name__}(num_envs={self._venv.num_envs})>"


class LagSubEnv(SubEnv):
    """Sub-environment ``index`` of a :class:`LagVectorEnv`: what a single ``LagEnv`` would answer.

    Per environment: ``state`` (a copy; setting it moves this sub-env only, as setting a
    single env's ``state`` does, without redrawing its frames), ``np_random`` (its own
    generator), ``elapsed_steps`` (read-only), ``render()`` and ``reset(seed=...)``. The
    rest (``params``, ``task``, ``render_mode``, ``size``, ``arm_width``, ...) is shared by
    the batch. ``step`` is refused: a sub-environment steps with its batch.
    """

    _venv: LagVectorEnv

    @property
    def state(self) -> np.ndarray:
        return self._venv.state[self._index].copy()

    @state.setter
    def state(self, value: object) -> None:
        self._venv.state[self._index] = physics.check_state(value, self._venv.params, name="state")

    @property
    def np_random(self) -> np.random.Generator:
        return self._venv._rngs[self._index]

    @np_random.setter
    def np_random(self, value: np.random.Generator) -> None:
        if not isinstance(value, np.random.Generator):
            raise TypeError(f"np_random must be a numpy.random.Generator, got {type(value).__name__}")
        self._venv._rngs[self._index] = value

    @property
    def elapsed_steps(self) -> int:
        """Steps taken in the current episode."""
        return int(self._venv._elapsed[self._index])

    def render(self) -> np.ndarray | None:
        """This sub-env's ``rgb_array`` frame ``(render_size, render_size, 3)`` uint8."""
        venv = self._venv
        if venv.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return to_rgb(venv._draw(venv.state[self._index], venv.render_size))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset this sub-env only (``reset_mask``), from ``seed`` if given, or from ``options={"state": s}``
        as a single env; returns ``(obs, info)``."""
        check_reset_options(options, ("state",))
        venv = self._venv
        mask = np.arange(venv.num_envs) == self._index
        seeds = [seed if i == self._index else None for i in range(venv.num_envs)]
        obs, info = venv.reset(seed=seeds, options={**(options or {}), "reset_mask": mask})
        return obs[self._index], {"state": info["state"][self._index]}

    def step(self, action: Any) -> None:
        raise TypeError(
            "a sub-environment of a LagVectorEnv steps with its batch: call the vector env's step "
            "(or SB3VecEnv.step) with one action per sub-environment"
        )


class LagVectorEnv(LagShell, VectorEnv):
    """``num_envs`` copies of a Lag environment stepped as one numpy batch.

    Sub-environment ``i`` owns its own generator, seeded ``seed + i`` on ``reset(seed=...)``,
    so the batch reproduces single environments with the same seeds exactly. Episodes end
    by the task's termination or after ``max_episode_steps``. The autoreset modes are
    gymnasium's: ``NEXT_STEP`` (the default) restarts a sub-env that ended on the step after,
    ignoring its action; ``SAME_STEP`` restarts it at once and puts its last observation and
    info in ``info["final_obs"]`` / ``info["final_info"]`` (masked to the sub-envs that ended),
    as SB3 needs; ``DISABLED`` never restarts: reset the sub-envs that ended with
    ``reset(options={"reset_mask": mask})`` before the next step, which otherwise raises
    ``gymnasium.error.ResetNeeded``. ``step`` before any ``reset`` raises it too.

    Args:
        system: a registered system's name (:func:`lagnet_envs.systems.names`).
        num_envs: batch size, in ``[1, MAX_NUM_ENVS]`` and within the memory limit
            (:func:`lagnet_envs.limits.memory_limit`), checked before anything is allocated.
        pixels: stacked-frame observations ``(num_envs, 3, size, size)`` uint8.
        max_episode_steps: truncation horizon (the registered one through ``make_vec``).
        autoreset_mode: an ``AutoresetMode`` or its value (``"NextStep"``, ``"SameStep"``, ``"Disabled"``).
        render_mode: ``None`` or ``"rgb_array"`` (a tuple of frames, one per sub-env).
        task, size, arm_width, render_size, continuous, **params: as the single environments.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        system: str,
        *,
        num_envs: int = 1,
        pixels: bool = True,
        task: str | None = None,
        max_episode_steps: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        size: int = SIZE,
        arm_width: float = ARM_WIDTH,
        render_size: int = RENDER_SIZE,
        continuous: bool | None = None,
        **params: float,
    ) -> None:
        if not isinstance(num_envs, (int, np.integer)) or isinstance(num_envs, (bool, np.bool_)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if num_envs > MAX_NUM_ENVS:
            raise ValueError(f"num_envs must be at most {MAX_NUM_ENVS:,} (each sub-environment owns a generator), "
                             f"got {num_envs:,}")  # fmt: skip
        if render_mode == "human":
            raise ValueError("the vector environment renders 'rgb_array' only: render_mode must be None or "
                             f"'rgb_array', got {render_mode!r}")  # fmt: skip
        if max_episode_steps is not None and (
            not isinstance(max_episode_steps, (int, np.integer)) or isinstance(max_episode_steps, bool)
        ):
            raise TypeError(f"max_episode_steps must be a positive int or None, got {max_episode_steps!r}")
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive int or None, got {max_episode_steps!r}")
        self.autoreset_mode = autoreset_mode_of(autoreset_mode)
        self.single_action_space, self.single_observation_space = self._setup(
            system, pixels=pixels, render_mode=render_mode, size=size, arm_width=arm_width, render_size=render_size,
            continuous=continuous, params=params, render_modes=("rgb_array",), task=task,
        )  # fmt: skip
        self.metadata["autoreset_mode"] = self.autoreset_mode
        self._check_memory(int(num_envs))
        self.num_envs = int(num_envs)
        self.max_episode_steps = int(max_episode_steps or self.task.max_episode_steps)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        n = self.num_envs
        self.state = np.zeros((n, self.params.state_dim))
        # A ring of frames per sub-env: slot self._head holds the newest, so a step writes one
        # frame instead of shifting the stack; _observation() reads the slots oldest first.
        self._frames = np.zeros((n, FRAMES, self.size, self.size), np.uint8)
        self._head = FRAMES - 1
        self._elapsed = np.zeros(n, dtype=np.int64)
        self._needs_reset = np.zeros(n, dtype=bool)  # ended: restarted on the next step (NEXT_STEP)
        self._started = np.zeros(n, dtype=bool)  # step() needs states that reset() set
        self._rngs = [seeding.np_random(None)[0] for _ in range(n)]
        self._batch = (n,)

    # ------------------------------------------------------------------ internals
    def _check_memory(self, n: int) -> None:
        """Refuse a batch whose frames, states and generators would not fit (before allocating them)."""
        frame = self.size * self.size
        per_env = 1024 + 64 * self.params.state_dim + (4 * FRAMES * frame if self.pixels else 0)
        kind = f"pixel sub-environments of {self.size} x {self.size}" if self.pixels else "sub-environments"
        check_memory(n * per_env, f"{n:,} {kind}", "lower num_envs" + (" or size" if self.pixels else ""))

    def _slots(self) -> np.ndarray:
        """Ring slots of the frames at ``t-2, t-1, t``."""
        return np.arange(self._head + 1, self._head + 1 + FRAMES) % FRAMES

    def _restart(self, mask: np.ndarray, states: np.ndarray | None = None) -> None:
        """Restart the sub-environments in ``mask``: from ``states (num_envs, state_dim)`` (their
        rows) if given, else from start states drawn by their own RNGs."""
        idx = np.flatnonzero(mask)
        if idx.size == 0:
            return
        if states is not None:
            states = states[idx]
        else:
            states = np.stack([self.task.initial_state(self._rngs[i]) for i in idx])
        self.state[idx] = states
        self._elapsed[idx] = 0
        self._needs_reset[idx] = False
        if self.pixels:
            self._frames[idx[:, None], self._slots()] = self._draw(history_states(states, self.params), self.size)

    def _observation(self) -> np.ndarray:
        if self.pixels:
            return self._frames.take(self._slots(), axis=1)  # a copy, oldest frame first
        return self.task.observe(self.state)

    def _info(self, mask: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The batched info, of every sub-env or (masked as gymnasium does) of those in ``mask``."""
        info = {"state": self.state.copy(), "_state": np.ones(self.num_envs, dtype=bool)}
        return info if mask is None else masked_info(info, mask)

    # ------------------------------------------------------------------ API
    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset all sub-environments, or those in ``options["reset_mask"]``.

        ``options["state"]`` starts them from given states, as a single env's: one state
        ``(state_dim,)`` for every sub-env reset (what gymnasium's ``SyncVectorEnv`` does with the
        same options), or one per sub-env ``(num_envs, state_dim)`` (the rows of those reset).
        ``info["state"]`` holds the current state of every sub-env either way (a superset of
        gymnasium's masked reset info).

        Raises:
            ValueError: an unknown option, a mask or states of the wrong shape, or a state that is
                not finite or out of range.
        """
        check_reset_options(options, RESET_OPTIONS)
        mask = np.ones(self.num_envs, dtype=bool)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"options['reset_mask'] must have shape ({self.num_envs},), got {mask.shape}")
        states = self._option_states(options["state"]) if options and "state" in options else None
        for i, s in enumerate(seeds_for(seed, self.num_envs)):
            if mask[i] and s is not None:
                self._rngs[i] = seeding.np_random(s)[0]
        self._restart(mask, states)
        self._started |= mask
        return self._observation(), self._info()

    def _option_states(self, value: object) -> np.ndarray:
        """``options["state"]`` as validated ``(num_envs, state_dim)`` float64 states (a copy)."""
        n, dim = self.num_envs, self.params.state_dim
        shape = np.shape(value) if isinstance(value, (np.ndarray, list, tuple)) else None
        if shape == (dim,):
            row = physics.check_state(value, self.params, name="options['state']")
            return np.broadcast_to(row, (n, dim)).copy()
        if shape != (n, dim):
            raise ValueError(f"options['state'] must be one state ({dim},) for every sub-environment, or one "
                             f"per sub-environment ({n}, {dim}), got {value!r}")  # fmt: skip
        return np.stack([physics.check_state(row, self.params, name=f"options['state'][{i}]")
                         for i, row in enumerate(np.asarray(value))])  # fmt: skip

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        self._check_can_step()
        torque = self.task.torque(actions, batch=self._batch)
        live = ~self._needs_reset
        prev = self.state
        new = np.where(live[:, None], physics.rk4_step(prev, torque, self.params), prev)
        reward = np.where(live, self.task.reward(prev, torque, new), 0.0)
        check_step(prev, new, reward)
        self.state = new
        terminated = live & self.task.terminated(new)
        self._elapsed += live
        # as gymnasium's TimeLimit: the last step of the limit is truncated, terminated or not
        truncated = live & (self._elapsed >= self.max_episode_steps)
        if self.pixels:
            # the oldest slot becomes the newest; sub-envs not live are restarted below, all slots
            self._head = (self._head + 1) % FRAMES
            if live.all():
                self._frames[:, self._head] = self._draw(new, self.size)
            else:
                self._frames[live, self._head] = self._draw(new[live], self.size)
        # NEXT_STEP: sub-envs that ended on the previous step start anew now, ignoring the action.
        self._restart(~live)
        done = terminated | truncated
        if self.autoreset_mode == AutoresetMode.SAME_STEP and done.any():
            final_obs, final_info = self._observation(), self._info(done)
            self._restart(done)
            obs, info = self._observation(), self._info()
            info["final_obs"] = final_obs_array(final_obs, done)
            info["final_info"] = final_info
            info["_final_obs"] = info["_final_info"] = done
            return obs, reward, terminated, truncated, info
        self._needs_reset = done
        return self._observation(), reward, terminated, truncated, self._info()

    def _check_can_step(self) -> None:
        if not self._started.all():
            raise gym.error.ResetNeeded("call reset() before step()")
        if self.autoreset_mode == AutoresetMode.DISABLED and self._needs_reset.any():
            ended = np.flatnonzero(self._needs_reset).tolist()
            raise gym.error.ResetNeeded(
                f"sub-environments {ended} ended and autoreset_mode is DISABLED: reset them with "
                "reset(options={'reset_mask': mask}) before the next step"
            )

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return tuple(to_rgb(self._draw(self.state, self.render_size)))

    def sub_env(self, index: int) -> LagSubEnv:
        """A view of sub-environment ``index`` (see :class:`LagSubEnv`), for SB3's per-env calls."""
        return LagSubEnv(self, index)


def make_vector(system: str, pixels: bool, task: str | None = None):
    """A ``vector_entry_point`` for ``gym.make_vec(..., vectorization_mode="vector_entry_point")``."""

    def entry_point(**kwargs: Any) -> LagVectorEnv:
        return LagVectorEnv(system, pixels=pixels, task=task, **kwargs)

    return entry_point


_ENTRY_POINTS: dict[str, Any] = {}


def __getattr__(name: str) -> Any:
    """``pendulum_pixel`` and the other vector entry points, one per registered id."""
    if name not in _ENTRY_POINTS:
        spec = next((s for s in map(systems.env_spec, systems.env_ids()) if s.vector_name == name), None)
        if spec is None:
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
        entry = make_vector(spec.system, pixels=spec.pixels, task=spec.task)
        entry.__name__ = entry.__qualname__ = name
        _ENTRY_POINTS[name] = entry
    return _ENTRY_POINTS[name]
