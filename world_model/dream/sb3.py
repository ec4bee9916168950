"""The batched dream as an SB3 ``VecEnv``: the rows of one :class:`~world_model.dream.vector.DreamVectorEnv`
batch, answering SB3's per-environment calls as ``DummyVecEnv`` over lone dreams would."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices

from lagnet_envs.sb3 import SB3VecEnv
from world_model.dream.vector import DreamVectorEnv
from world_model.model.lagnetvip import LagNetViP

__all__ = ["DreamVecEnv"]


class DreamVecEnv(SB3VecEnv):
    """An SB3 ``VecEnv`` of ``num_envs`` batched dreams (same-step autoreset, as SB3 expects).

    Args:
        num_envs, checkpoint, **kwargs: as :class:`~world_model.dream.vector.DreamVectorEnv`.

    The sub-environments are the rows of one :class:`~world_model.dream.vector.DreamVectorEnv`
    batch. SB3's per-environment calls (``base_vec_env.VecEnv``) answer for each index in
    ``indices`` as ``DummyVecEnv`` over lone :class:`~world_model.dream.env.LagDreamEnv` would:

    - ``get_attr(name)``: a value given to that env by ``set_attr``; else the row's own
      (``observation_space`` / ``action_space``: the single spaces, ``z`` / ``history``: its
      ``(1, L)`` latent state and ``(1, 2, q_dim)`` configuration history); else the
      batch's, which all rows share (``model``, ``max_episode_steps``, ``render_mode``, ...);
      else ``AttributeError``.
    - ``set_attr(name, value)``: an attribute of the batch is shared by every row, so it can
      be set only for all of them (``indices=None``), and then takes effect; ``z`` sets the
      rows' latent states; any other name is stored per env.
    - ``env_method(name, ...)``: ``reset(seed=, options=)`` restarts only that row and returns
      its ``(obs, info)``; ``render()`` its frame; ``get_wrapper_attr``, ``set_wrapper_attr``
      and ``has_wrapper_attr`` act on that env's attributes as above. Other methods (``step``,
      ``close``) act on the whole batch and are refused.
    - ``env_is_wrapped(cls)``: ``False`` for each env: rows carry no gymnasium wrappers (the
      time limit is built in).
    """

    #: What each row answers itself, as a lone LagDreamEnv would.
    ROW_ATTRS = ("observation_space", "action_space", "z", "history")
    #: Per-environment methods of a row.
    ROW_METHODS = ("reset", "render", "get_wrapper_attr", "set_wrapper_attr", "has_wrapper_attr")

    def __init__(self, num_envs: int = 1024, checkpoint: str | os.PathLike | LagNetViP = "pendulum",
                 **kwargs: Any) -> None:
        venv = DreamVectorEnv(num_envs, checkpoint, autoreset_mode=AutoresetMode.SAME_STEP, **kwargs)
        self._env_attrs: list[dict[str, Any]] = [{} for _ in range(venv.num_envs)]
        super().__init__(venv)

    def _indices(self, indices) -> list[int]:
        rows = range(self.num_envs)
        return [rows[i] for i in self._get_indices(indices)]  # IndexError out of range, as DummyVecEnv's

    def _row_attr(self, name: str, i: int) -> Any:
        if name in self._env_attrs[i]:
            return self._env_attrs[i][name]
        if name == "observation_space":
            return self.venv.single_observation_space
        if name == "action_space":
            return self.venv.single_action_space
        if name in ("z", "history"):
            return getattr(self.venv, name)[i : i + 1].clone()
        try:
            return getattr(self.venv, name)
        except AttributeError:
            raise AttributeError(f"dream env {i} has no attribute {name!r}") from None

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [self._row_attr(attr_name, i) for i in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        rows = self._indices(indices)
        if attr_name == "z":
            self.venv.set_latent(rows, value)
        elif attr_name in self.ROW_ATTRS:
            raise ValueError(f"{attr_name} is fixed by the model or follows from z; it cannot be set per env")
        elif hasattr(self.venv, attr_name):
            if rows and sorted(set(rows)) != list(range(self.num_envs)):
                raise ValueError(
                    f"{attr_name!r} is shared by all {self.num_envs} batched dreams; set it for all (indices=None)"
                )
            if rows:
                setattr(self.venv, attr_name, value)
        else:
            for i in rows:
                self._env_attrs[i][attr_name] = value

    def _reset_row(self, i: int, seed: int | None = None, options: dict[str, Any] | None = None):
        seeds: list[int | None] = [None] * self.num_envs
        seeds[i] = seed
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[i] = True
        obs, _ = self.venv.reset(seed=seeds, options={**(options or {}), "reset_mask": mask})
        return obs[i], {"real_state": self.venv.real.state[i].copy(), "diverged": False}

    def _row_method(self, name: str, i: int, args: tuple, kwargs: dict[str, Any]) -> Any:
        if name == "reset":
            return self._reset_row(i, *args, **kwargs)
        if name == "render":
            frames = self.venv.render()
            return None if frames is None else frames[i]
        if name == "get_wrapper_attr":
            return self._row_attr(*args, i, **kwargs)
        if name == "has_wrapper_attr":
            try:
                self._row_attr(*args, i, **kwargs)
            except AttributeError:
                return False
            return True
        if name == "set_wrapper_attr":
            attr, value = args[:2]
            self.set_attr(attr, value, indices=[i])
            return True
        raise AttributeError(
            f"{name!r} is not a per-environment method of the batched dream; per env: {', '.join(self.ROW_METHODS)} "
            "(step, close and the rest act on the whole DreamVecEnv)"
        )

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        return [self._row_method(method_name, i, method_args, method_kwargs) for i in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]
