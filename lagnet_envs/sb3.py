"""An SB3 ``VecEnv`` over a native gymnasium ``VectorEnv`` (no per-env Python loop)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from lagnet_envs.vector import SubEnv

__all__ = ["SB3VecEnv"]


class SB3VecEnv(VecEnv):
    """Give stable-baselines3 a batched gymnasium ``VectorEnv``.

    SB3 expects same-step autoreset with the last observation in
    ``info["terminal_observation"]`` and ``info["TimeLimit.truncated"]``; the wrapped
    environment must therefore run in ``AutoresetMode.SAME_STEP`` (pass
    ``autoreset_mode="SameStep"`` when making it). As in SB3's ``DummyVecEnv``, the info of
    a step that ends an episode is that step's, and the new episode's reset info goes to
    ``reset_infos``.

    ``get_attr``, ``set_attr``, ``env_method`` and ``env_is_wrapped`` answer per
    sub-environment, for the ``indices`` asked (SB3's ``VecEnv`` contract). The
    sub-environments are:

    * the ``envs`` of a gymnasium ``SyncVectorEnv``, as they are;
    * for a native batch (no per-env objects), the views its ``sub_env(i)`` returns
      (:class:`lagnet_envs.vector.LagSubEnv` for a ``LagVectorEnv``), or else a
      :class:`lagnet_envs.vector.SubEnv`. A view's own attributes (a ``LagVectorEnv``'s
      ``state``, ``np_random``, ...) are per environment; any other attribute is the
      batch's, shared by all: ``get_attr`` repeats it, and ``set_attr`` sets it only for all
      indices at once (a subset raises ``ValueError`` rather than changing the others too).
      ``env_method`` calls a view's own methods (``reset``, ``render``); a method of the
      whole batch raises ``AttributeError``. No sub-environment of a native batch is a
      wrapped ``gymnasium.Env``, so ``env_is_wrapped`` is False for each.

    Args:
        venv: a ``VectorEnv`` whose infos are dicts of batched arrays.
    """

    def __init__(self, venv: VectorEnv) -> None:
        mode = venv.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"SB3VecEnv needs a vector env with autoreset_mode=SAME_STEP, got {mode!r}; "
                'make it with gym.make_vec(..., autoreset_mode="SameStep")'
            )
        self.venv = venv
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: np.ndarray | None = None

    # ------------------------------------------------------------------ stepping
    def _split_info(self, info: dict[str, Any]) -> list[dict[str, Any]]:
        """Batched gymnasium infos (``key`` with mask ``_key``) -> one dict per sub-env."""
        out: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for key, value in info.items():
            if key.startswith("_") or key in ("final_obs", "final_info"):
                continue
            mask = info.get("_" + key, np.ones(self.num_envs, dtype=bool))
            for i in np.flatnonzero(mask):
                out[i][key] = value[i]
        return out

    def reset(self) -> VecEnvObs:
        seeds = self._seeds if any(s is not None for s in self._seeds) else None
        obs, info = self.venv.reset(seed=seeds)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = self._split_info(info)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        infos = self._split_info(info)
        done = terminated | truncated
        if done.any():
            final = self._split_info(info["final_info"])
            for i in np.flatnonzero(done):
                self.reset_infos[i] = infos[i]  # the new episode's first info
                infos[i] = final[i]  # the info of the step that ended the episode
                infos[i]["terminal_observation"] = info["final_obs"][i]
        for i, info_i in enumerate(infos):
            info_i["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, reward.astype(np.float32), done, infos

    def close(self) -> None:
        self.venv.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        return list(self.venv.render() or [None] * self.num_envs)

    # ------------------------------------------------------------------ per-env access
    def _indices(self, indices: VecEnvIndices) -> list[int]:
        out = [int(i) for i in self._get_indices(indices)]
        bad = [i for i in out if not 0 <= i < self.num_envs]
        if bad:
            raise IndexError(f"sub-environment indices {bad} out of range for {self.num_envs} environments")
        return out

    def _sub_env(self, i: int) -> gym.Env | SubEnv:
        if hasattr(self.venv, "envs"):  # gymnasium's SyncVectorEnv: real envs
            return self.venv.envs[i]
        make_view = getattr(self.venv, "sub_env", None)
        return make_view(i) if make_view is not None else SubEnv(self.venv, i)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [self._sub_env(i).get_wrapper_attr(attr_name) for i in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        targets = self._indices(indices)
        views = [self._sub_env(i) for i in targets]
        if not views or not isinstance(views[0], SubEnv) or hasattr(type(views[0]), attr_name):
            # real envs, or the view's own attributes (set per env, or refused if read-only)
            for env in views:
                setattr(env, attr_name, value)
            return
        if sorted(set(targets)) != list(range(self.num_envs)):
            raise ValueError(
                f"{attr_name!r} is shared by all {self.num_envs} sub-environments of the batched "
                f"{type(self.venv).__name__}, so it can be set for all of them only (indices=None), "
                f"not for indices {targets}"
            )
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        out = []
        for i in self._indices(indices):
            env = self._sub_env(i)
            if isinstance(env, SubEnv) and not callable(getattr(type(env), method_name, None)):
                raise AttributeError(
                    f"{method_name!r} is not a per-environment method of a {type(self.venv).__name__} "
                    f"sub-environment (a {type(env).__name__}); call it on the vector env itself"
                )
            out.append(env.get_wrapper_attr(method_name)(*method_args, **method_kwargs))
        return out

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        if not isinstance(wrapper_class, type):
            raise TypeError(f"wrapper_class must be a class, got {wrapper_class!r}")
        return [
            isinstance(env, gym.Env) and is_wrapped(env, wrapper_class)
            for env in map(self._sub_env, self._indices(indices))
        ]
