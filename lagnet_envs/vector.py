"""Native batched environments: physics and rendering over the whole batch at once."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from lagnet_envs import physics
from lagnet_envs.envs import FRAMES, check_render_args, history_states
from lagnet_envs.render import draw, to_rgb
from lagnet_envs.tasks import Task, task_for

__all__ = ["LagVectorEnv", "seeds_for", "final_obs_array"]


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


class LagVectorEnv(VectorEnv):
    """``num_envs`` copies of a Lag environment stepped as one numpy batch.

    Sub-environment ``i`` owns its own generator, seeded ``seed + i`` on ``reset(seed=...)``,
    so the batch reproduces single environments with the same seeds exactly. Episodes end
    by the task's termination or after ``max_episode_steps``; the default autoreset mode is
    gymnasium's ``NEXT_STEP`` (``SAME_STEP`` puts ``final_obs`` / ``final_info`` in the info,
    as SB3 needs).

    Args:
        system: ``"pendulum"`` or ``"acrobot"``.
        num_envs: batch size.
        pixels: stacked-frame observations ``(num_envs, 3, size, size)`` uint8.
        max_episode_steps: truncation horizon (the registered one through ``make_vec``).
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` or ``AutoresetMode.SAME_STEP``.
        render_mode: ``None`` or ``"rgb_array"`` (a tuple of frames, one per sub-env).
        size, arm_width, render_size, continuous, **params: as the single environments.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        system: str,
        *,
        num_envs: int = 1,
        pixels: bool = True,
        max_episode_steps: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        size: int = 32,
        arm_width: float = 0.25,
        render_size: int = 256,
        continuous: bool | None = None,
        **params: float,
    ) -> None:
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if render_mode == "human":
            raise ValueError("the vector environment renders 'rgb_array' only")
        check_render_args(render_mode, size, render_size, arm_width)
        self.task: Task = task_for(system, continuous=continuous, **params)
        self.params = self.task.params
        self.num_envs = int(num_envs)
        self.pixels = pixels
        self.size, self.arm_width, self.render_size = int(size), float(arm_width), int(render_size)
        self.render_mode = render_mode
        self.max_episode_steps = max_episode_steps or self.task.max_episode_steps
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {
            **self.metadata,
            "autoreset_mode": self.autoreset_mode,
            "render_fps": max(1, round(1.0 / self.params.dt)),
        }
        self.single_action_space = self.task.action_space()
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        if pixels:
            self.single_observation_space = spaces.Box(0, 255, (FRAMES, self.size, self.size), np.uint8)
        else:
            self.single_observation_space = self.task.observation_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        n = self.num_envs
        self.state = np.zeros((n, self.params.state_dim))
        # A ring of frames per sub-env: slot self._head holds the newest, so a step writes one
        # frame instead of shifting the stack; _observation() reads the slots oldest first.
        self._frames = np.zeros((n, FRAMES, self.size, self.size), np.uint8)
        self._head = FRAMES - 1
        self._elapsed = np.zeros(n, dtype=np.int64)
        self._needs_reset = np.zeros(n, dtype=bool)
        self._rngs = [seeding.np_random(None)[0] for _ in range(n)]
        self._batch = (n,)

    # ------------------------------------------------------------------ internals
    def _draw(self, states: np.ndarray, size: int) -> np.ndarray:
        return draw(states, self.params, size=size, arm_width=self.arm_width)

    def _slots(self) -> np.ndarray:
        """Ring slots of the frames at ``t-2, t-1, t``."""
        return np.arange(self._head + 1, self._head + 1 + FRAMES) % FRAMES

    def _restart(self, mask: np.ndarray) -> None:
        """Draw new start states for the sub-environments in ``mask``, from their own RNGs."""
        idx = np.flatnonzero(mask)
        if idx.size == 0:
            return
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

    def _info(self) -> dict[str, np.ndarray]:
        return {"state": self.state.copy(), "_state": np.ones(self.num_envs, dtype=bool)}

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        """Reset all sub-environments, or those in ``options["reset_mask"]``."""
        mask = np.ones(self.num_envs, dtype=bool)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"options['reset_mask'] must have shape ({self.num_envs},), got {mask.shape}")
        for i, s in enumerate(seeds_for(seed, self.num_envs)):
            if mask[i] and s is not None:
                self._rngs[i] = seeding.np_random(s)[0]
        self._restart(mask)
        return self._observation(), self._info()

    def step(self, actions):
        torque = self.task.torque(actions, batch=self._batch)
        live = ~self._needs_reset
        prev = self.state
        new = physics.rk4_step(prev, torque, self.params)
        self.state = np.where(live[:, None], new, prev)
        reward = np.where(live, self.task.reward(prev, torque, self.state), 0.0)
        terminated = live & self.task.terminated(self.state)
        self._elapsed += live
        truncated = live & ~terminated & (self._elapsed >= self.max_episode_steps)
        if self.pixels:
            # the oldest slot becomes the newest; sub-envs not live are restarted below, all slots
            self._head = (self._head + 1) % FRAMES
            if live.all():
                self._frames[:, self._head] = self._draw(self.state, self.size)
            else:
                self._frames[live, self._head] = self._draw(self.state[live], self.size)
        # NEXT_STEP: sub-envs that ended on the previous step start anew now, ignoring the action.
        self._restart(~live)
        done = terminated | truncated
        if self.autoreset_mode == AutoresetMode.SAME_STEP and done.any():
            final_obs, final_info = self._observation(), self._info()
            self._restart(done)
            obs, info = self._observation(), self._info()
            info["final_obs"] = final_obs_array(final_obs, done)
            info["final_info"] = final_info
            info["_final_obs"] = info["_final_info"] = done
            return obs, reward, terminated, truncated, info
        self._needs_reset = done
        return self._observation(), reward, terminated, truncated, self._info()

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return tuple(to_rgb(self._draw(self.state, self.render_size)))


def make_vector(system: str, pixels: bool):
    """A ``vector_entry_point`` for ``gym.make_vec(..., vectorization_mode="vector_entry_point")``."""

    def entry_point(**kwargs: Any) -> LagVectorEnv:
        return LagVectorEnv(system, pixels=pixels, **kwargs)

    return entry_point


pendulum_pixel = make_vector("pendulum", pixels=True)
acrobot_pixel = make_vector("acrobot", pixels=True)
pendulum_state = make_vector("pendulum", pixels=False)
acrobot_state = make_vector("acrobot", pixels=False)
