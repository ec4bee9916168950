"""Single gymnasium environments of every registered system, from pixels or from state.

Every id a system's declaration registers (:mod:`lagnet_envs.systems`) has an env class here,
a thin :class:`LagEnv` named after the id (``LagPendulumPixel-v0`` -> ``LagPendulumPixelEnv``),
made from the declaration when first asked for, with the task's gymnasium-style documentation.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lagnet_envs import physics, systems
from lagnet_envs.render import (
    ARM_WIDTH,
    RENDER_MODES,
    RENDER_SIZE,
    SIZE,
    PygameWindow,
    check_render_args,
    draw,
    to_rgb,
)
from lagnet_envs.tasks import STEP_STATE_MAX, Task, check_step, task_for

__all__ = ["LagShell", "LagEnv", "FRAMES", "history_states", "env_class", "check_reset_options"]

#: Frames per observation: the frames at t-2, t-1 and t, stacked on the channel axis.
FRAMES = 3


def history_states(state: np.ndarray, params: physics.Params) -> np.ndarray:
    """The states ``(t-2, t-1, t)`` of the free (zero-torque) motion that ends in ``state``.

    Integrating backwards gives a first observation that is physically consistent with
    the state, as if the system had been swinging freely before the episode began.

    Args:
        state: ``(..., state_dim)``.

    Returns:
        ``(..., 3, state_dim)``, oldest first.

    Raises:
        ValueError: that motion diverges (a state beyond :data:`lagnet_envs.tasks.STEP_STATE_MAX`).
    """
    out = [state]
    for _ in range(FRAMES - 1):
        out.append(physics.rk4_step(out[-1], 0.0, params, dt=-params.dt))
    history = np.stack(out[::-1], axis=-2)
    if not np.all(np.abs(history) <= STEP_STATE_MAX):  # also catches nan
        raise ValueError(
            "the free motion that leads to the start state diverges when integrated back "
            f"{FRAMES - 1} steps; start closer to rest, or use a smaller dt or more substeps"
        )
    return history


#: The options ``LagEnv.reset`` understands.
RESET_OPTIONS = ("state",)


def check_reset_options(options: object, known: tuple[str, ...]) -> None:
    """Refuse reset options that are not a dict of ``known`` keys (a typo would be ignored otherwise).

    Raises:
        TypeError: ``options`` is not a dict (or None).
        ValueError: an unknown key.
    """
    if options is None:
        return
    if not isinstance(options, dict):
        raise TypeError(f"reset options must be a dict or None, got {type(options).__name__}")
    unknown = sorted(map(str, set(options) - set(known)))
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; known: {list(known)}")


class LagShell:
    """What a single Lag environment and a batch of them share: the validated arguments, the
    task, the spaces of one environment, the frame rate and drawing. The rules live in a :class:`Task`.
    """

    metadata: dict[str, Any]

    def _setup(
        self,
        system: str,
        *,
        pixels: bool,
        render_mode: str | None,
        size: int,
        arm_width: float,
        render_size: int,
        continuous: bool | None,
        params: dict[str, float],
        render_modes: tuple[str, ...],
        task: str | None = None,
    ) -> tuple[spaces.Space, spaces.Space]:
        """Validate and store the arguments; returns one environment's ``(action_space, observation_space)``."""
        if not isinstance(pixels, (bool, np.bool_)):
            raise TypeError(f"pixels must be a bool, got {pixels!r}")
        check_render_args(size=size, arm_width=arm_width, render_size=render_size, render_mode=render_mode,
                          render_modes=render_modes)  # fmt: skip
        self.task: Task = task_for(system, task=task, continuous=continuous, **params)
        self.params = self.task.params
        self.pixels = bool(pixels)
        self.size, self.arm_width, self.render_size = int(size), float(arm_width), int(render_size)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": max(1, round(1.0 / self.params.dt))}
        if self.pixels:
            return self.task.action_space(), spaces.Box(0, 255, (FRAMES, self.size, self.size), np.uint8)
        return self.task.action_space(), self.task.observation_space()

    def _draw(self, states: np.ndarray, size: int) -> np.ndarray:
        return draw(states, self.params, size=size, arm_width=self.arm_width)


class LagEnv(LagShell, gym.Env):
    """One environment: RNG and the current state around a :class:`LagShell`.

    Args:
        system: a registered system's name (:func:`lagnet_envs.systems.names`).
        pixels: observe stacked frames instead of the state.
        task: the system's task (its declaration's ``tasks``); None for its first.
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
        size: side of the observed frames (pixels).
        arm_width: arm width as a fraction of the reach.
        render_size: side of the ``rgb_array`` / ``human`` frames (pixels).
        continuous: Box actions instead of the task's discrete ones, or (``False``) the reverse;
            None for the task's default (some tasks have Box actions only).
        **params: overrides of the physical parameters (``g``, ``dt``, ``m``, ...).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array", "human"], "render_fps": 20}

    def __init__(
        self,
        system: str,
        *,
        pixels: bool,
        task: str | None = None,
        render_mode: str | None = None,
        size: int = SIZE,
        arm_width: float = ARM_WIDTH,
        render_size: int = RENDER_SIZE,
        continuous: bool | None = None,
        **params: float,
    ) -> None:
        self.action_space, self.observation_space = self._setup(
            system, pixels=pixels, render_mode=render_mode, size=size, arm_width=arm_width, render_size=render_size,
            continuous=continuous, params=params, render_modes=RENDER_MODES, task=task,
        )  # fmt: skip
        self.state = np.zeros(self.params.state_dim)
        self._frames = np.zeros((FRAMES, self.size, self.size), np.uint8)
        self._window: PygameWindow | None = None  # opened by the first render() in "human" mode
        self._has_reset = False  # step() needs a state that reset() set

    def _observation(self) -> np.ndarray:
        if self.pixels:
            return self._frames.copy()
        return self.task.observe(self.state)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Draw the start state; ``options={"state": s}`` starts from ``s`` instead.

        Raises:
            ValueError: an option other than ``"state"``, or a state of the wrong shape or out of range.
        """
        check_reset_options(options, RESET_OPTIONS)
        super().reset(seed=seed)
        if options and "state" in options:
            state = physics.check_state(options["state"], self.params, name="options['state']")
        else:
            state = self.task.initial_state(self.np_random)
        self.state = state
        self._has_reset = True
        if self.pixels:
            # three single frames: cheaper than a batch of three, and the same bytes (render's contract)
            self._frames = np.stack([self._draw(s, self.size) for s in history_states(state, self.params)])
        if self.render_mode == "human":
            self.render()
        return self._observation(), {"state": self.state.copy()}

    def step(self, action: np.ndarray | int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._has_reset:
            raise gym.error.ResetNeeded("call reset() before step()")
        torque = self.task.torque(action)
        prev = self.state
        state = physics.rk4_step(prev, torque, self.params)
        reward = float(self.task.reward(prev, torque, state))
        check_step(prev, state, reward)
        self.state = state
        terminated = bool(self.task.terminated(self.state))
        if self.pixels:
            self._frames[:-1] = self._frames[1:]
            self._frames[-1] = self._draw(self.state, self.size)
        if self.render_mode == "human":
            self.render()
        return self._observation(), reward, terminated, False, {"state": self.state.copy()}

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' to gym.make")
            return None
        frame = to_rgb(self._draw(self.state, self.render_size))
        if self.render_mode == "rgb_array":
            return frame
        self.show(frame)
        return None

    def show(self, frame: np.ndarray) -> None:
        """Show an RGB ``frame (render_size, render_size, 3)`` in this env's pygame window (opened on first use)."""
        if self._window is None:
            self._window = PygameWindow(self.render_size, self.metadata["render_fps"])
        self._window.show(frame)

    _show = show  # the name world_model.dream used before show was public

    def close(self) -> None:
        if self._window is not None:
            self._window.close()
            self._window = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_window": None}  # a pygame window does not pickle



# --------------------------------------------------------------------------- one class per id

_OBS_PIXELS = """``Box(0, 255, (3, 32, 32), uint8)`` (``size=32``): the frames at ``t-2, t-1, t`` on the
    channel axis. At reset the two history frames show the free (zero-input) motion that leads to
    the start state."""


def _doc_sections(doc: str) -> tuple[str, dict[str, str]]:
    """A docstring's first paragraph and its ``## Heading`` sections."""
    head, *parts = doc.split("\n    ## ")
    sections = {}
    for part in parts:
        title, _, body = part.partition("\n")
        sections[title.strip()] = body.rstrip()
    return head.strip(), sections


def _state_layout(system: systems.System) -> str:
    names = []
    for j in system.joints:
        names += [j.name] if j.kind == physics.PRISMATIC else [f"cos {j.name}", f"sin {j.name}"]
    return "(" + ", ".join(names + [f"{j.name}_dot" for j in system.joints]) + ")"


def _env_doc(spec: systems.EnvSpec) -> str:
    """Gymnasium's sections: the task's own, with the observation space and the arguments from the declaration."""
    system = systems.get(spec.system)
    task = system.task(spec.task)
    head, sections = _doc_sections(task.__doc__ or "")
    layout = _state_layout(system)
    if spec.pixels:
        title, obs = f"{head.rstrip('.')}; observed as 3 stacked grayscale frames.", _OBS_PIXELS
    else:
        title = f"{head.rstrip('.')}; observed as ``{layout}``."
        obs = (f"``Box({2 * system.q_dim + sum(k != physics.PRISMATIC for k in system.joint_kinds)},)`` float32: "
               f"``{layout}``: a prismatic coordinate as it is, a revolute one on the circle, then the velocities.")
    fields = ", ".join(f"{f.name}={f.default!r}" for f in dataclasses.fields(system.params))
    args = (f"``gym.make(\"{spec.id}\", render_mode=None, size=32, arm_width=0.25, render_size=256, "
            f"continuous={task.continuous!r}, {fields})``. ``info[\"state\"]`` is the true ``"
            f"({', '.join(j.name for j in system.joints)}, "
            f"{', '.join(j.name + '_dot' for j in system.joints)})``.")  # fmt: skip
    order = ["Description", "Action Space", "Observation Space", "Rewards", "Starting State", "Episode End",
             "Arguments", "Version History"]  # fmt: skip
    sections = {**sections, "Observation Space": "    " + obs, "Arguments": "    " + args}
    body = "".join(f"\n    ## {k}\n{sections[k]}\n" for k in order if k in sections)
    return f"{title}\n{body}"


_CLASSES: dict[str, type[LagEnv]] = {}


def env_class(env_id: str) -> type[LagEnv]:
    """The env class of a registered id (its ``gym.make`` entry point), made once from the declaration."""
    spec = systems.env_spec(env_id)
    cls = _CLASSES.get(spec.class_name)
    if cls is None:
        system, task, pixels = spec.system, spec.task, spec.pixels

        def __init__(self, **kwargs: Any) -> None:
            LagEnv.__init__(self, system, pixels=pixels, task=task, **kwargs)

        cls = type(spec.class_name, (LagEnv,), {"__init__": __init__, "__doc__": _env_doc(spec),
                                                "__module__": __name__})  # fmt: skip
        _CLASSES[spec.class_name] = cls
    return cls


def __getattr__(name: str) -> Any:
    """``LagPendulumPixelEnv`` and the other env classes, one per registered id."""
    for spec in map(systems.env_spec, systems.env_ids()):
        if spec.class_name == name:
            return env_class(spec.id)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
