"""Single gymnasium environments: the pendulum, the acrobot and the cartpole, from pixels or from state."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lagnet_envs import physics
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
from lagnet_envs.tasks import EPISODE_STEPS, STEP_STATE_MAX, Task, check_step, task_for

__all__ = [
    "LagShell",
    "LagEnv",
    "LagPendulumEnv",
    "LagAcrobotEnv",
    "LagPendulumPixelEnv",
    "LagAcrobotPixelEnv",
    "LagCartPoleEnv",
    "LagCartPolePixelEnv",
    "LagCartPoleSwingupEnv",
    "LagCartPoleSwingupPixelEnv",
    "FRAMES",
    "history_states",
]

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
        system: ``"pendulum"``, ``"acrobot"`` or ``"cartpole"``.
        pixels: observe stacked frames instead of the state.
        task: the system's task (:data:`lagnet_envs.tasks.TASKS`); None for its first
            (the cartpole's ``"balance"``; ``"swingup"`` is the other).
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
        size: side of the observed frames (pixels).
        arm_width: arm width as a fraction of the reach.
        render_size: side of the ``rgb_array`` / ``human`` frames (pixels).
        continuous: Box actions instead of the task's discrete ones, or (``False``) the reverse;
            None for the task's default (the pendulum has Box actions only).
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
        """Draw the start state; ``options={"state": s}`` starts from ``s`` instead."""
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


_DOC_PENDULUM = """
    ## Description
    Gymnasium's Pendulum-v1 (a uniform rod of mass ``m`` and length ``l`` hinged at one
    end, ``theta = 0`` upright), integrated with RK4 over ``dt`` with the torque held
    constant, and without Pendulum-v1's velocity clipping.

    ## Action Space
    ``Box(-2, 2, (1,), float32)``: the torque at the hinge (N m); values outside are clipped.

    ## Observation Space
    {{obs}}

    ## Rewards
    ``-(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)`` with ``theta`` wrapped to ``[-pi, pi)``,
    computed on the state before the step; between about -16.3 and 0.

    ## Starting State
    ``theta ~ U(-pi, pi)``, ``theta_dot ~ U(-1, 1)``.

    ## Episode End
    Never terminates; truncated after {steps} steps by ``TimeLimit``.

    ## Arguments
    ``gym.make("{{id}}", render_mode=None, size=32, arm_width=0.25, render_size=256,
    g=10.0, m=1.0, l=1.0, dt=0.05, max_torque=2.0, substeps=1)``.
    ``info["state"]`` is the true ``(theta, theta_dot)``.

    ## Version History
    * v0: initial version.
""".format(steps=EPISODE_STEPS["pendulum"])

_DOC_ACROBOT = """
    ## Description
    Gymnasium's Acrobot-v1 with its "book" dynamics: two links, the first hinged at the
    pivot (``theta1 = 0`` hanging down), the torque on the second joint; RK4 over
    ``dt = 0.2`` with the torque held constant and no velocity clipping.

    ## Action Space
    ``Discrete(3)``: torque ``-1, 0, +1`` N m; with ``continuous=True``,
    ``Box(-1, 1, (1,), float32)`` (clipped).

    ## Observation Space
    {{obs}}

    ## Rewards
    -1 per step until the tip is one link length above the pivot, 0 on that step.

    ## Starting State
    All four state variables ``~ U(-0.1, 0.1)``.

    ## Episode End
    Terminated when ``-cos(theta1) - cos(theta1 + theta2) > 1``; truncated after {steps} steps.

    ## Arguments
    ``gym.make("{{id}}", render_mode=None, size=32, arm_width=0.25, render_size=256,
    continuous=False, m1=1, m2=1, l1=1, l2=1, lc1=0.5, lc2=0.5, i1=1, i2=1, g=9.8, dt=0.2,
    max_torque=1, substeps=1)``. ``info["state"]`` is the true
    ``(theta1, theta2, theta1_dot, theta2_dot)``.

    ## Version History
    * v0: initial version.
""".format(steps=EPISODE_STEPS["acrobot"])

_OBS_PIXELS = """``Box(0, 255, (3, 32, 32), uint8)``: the frames at ``t-2, t-1, t`` on the
    channel axis, white arms on black. At reset the two history frames show the free
    (zero-torque) motion that leads to the start state."""


class LagPendulumEnv(LagEnv):
    __doc__ = "The pendulum, observed as ``(cos theta, sin theta, theta_dot)``.\n" + _DOC_PENDULUM.format(
        obs="``Box([-1, -1, -inf], [1, 1, inf], float32)``: ``(cos theta, sin theta, theta_dot)``.",
        id="LagPendulum-v0",
    )

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("pendulum", pixels=False, **kwargs)


class LagPendulumPixelEnv(LagEnv):
    __doc__ = "The pendulum, observed as 3 stacked grayscale frames.\n" + _DOC_PENDULUM.format(
        obs=_OBS_PIXELS, id="LagPendulumPixel-v0"
    )

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("pendulum", pixels=True, **kwargs)


class LagAcrobotEnv(LagEnv):
    __doc__ = "The acrobot, observed as cos/sin of the angles and the velocities.\n" + _DOC_ACROBOT.format(
        obs="``Box(6,)`` float32: ``(cos t1, sin t1, cos t2, sin t2, t1_dot, t2_dot)``.",
        id="LagAcrobot-v0",
    )

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("acrobot", pixels=False, **kwargs)


class LagAcrobotPixelEnv(LagEnv):
    __doc__ = "The acrobot, observed as 3 stacked grayscale frames.\n" + _DOC_ACROBOT.format(
        obs=_OBS_PIXELS, id="LagAcrobotPixel-v0"
    )

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("acrobot", pixels=True, **kwargs)


_DOC_CARTPOLE_COMMON = """
    ## Description
    Gymnasium's CartPole-v1: a cart on a frictionless rail and a pole (a uniform rod of
    length ``2 l``) hinged on it, pushed by a horizontal force; CartPole-v1's equations
    and constants (cart 1 kg, pole 0.1 kg, ``l = 0.5`` m, ``g = 9.8``, 10 N, ``dt = 0.02`` s),
    integrated with RK4 over ``dt`` with the force held constant instead of Euler.
    ``theta = 0`` is upright, positive clockwise (the pole tilting towards ``+x``), as
    CartPole-v1. The rail has no walls (the physics stays a Lagrangian system); the camera
    shows ``x`` in ``+-3`` m, the drawn rail ``+-2.4`` m.
"""

_DOC_CARTPOLE = _DOC_CARTPOLE_COMMON + """
    ## Action Space
    ``Discrete(2)``: push the cart left (0, -10 N) or right (1, +10 N), as CartPole-v1; with
    ``continuous=True``, ``Box(-1, 1, (1,), float32)`` times 10 N (clipped).

    ## Observation Space
    {{obs}}

    ## Rewards
    +1 for every step, the last one included.

    ## Starting State
    All four state variables ``~ U(-0.05, 0.05)``, drawn as CartPole-v1 draws them (the same
    seed gives the same start).

    ## Episode End
    Terminated when ``|theta| > 12`` degrees or ``|x| > 2.4`` m; truncated after {steps} steps.

    ## Arguments
    ``gym.make("{{id}}", render_mode=None, size=32, arm_width=0.25, render_size=256,
    continuous=False, g=9.8, m_cart=1.0, m_pole=0.1, l=0.5, dt=0.02, max_force=10.0,
    rail=2.4, substeps=1)``; ``rail`` is also the bound on ``|x|``. ``info["state"]`` is the
    true ``(x, theta, x_dot, theta_dot)``.

    ## Version History
    * v0: initial version.
""".format(steps=EPISODE_STEPS["cartpole"])

_DOC_CARTPOLE_SWINGUP = _DOC_CARTPOLE_COMMON + """
    ## Action Space
    ``Box(-1, 1, (1,), float32)``: the force over 10 N (clipped), as dm_control's cartpole
    (control in ``[-1, 1]``, actuator gear 10); with ``continuous=False``, ``Discrete(2)``.

    ## Observation Space
    {{obs}}

    ## Rewards
    dm_control's smooth swing-up reward of the state reached and the action, in ``[0, 1]``:
    ``upright * centered * small_control * small_velocity``, with ``upright = (cos theta + 1) / 2``,
    ``centered = (1 + tolerance(x, margin=2)) / 2``, ``small_control = (4 + tolerance(u,
    margin=1, value_at_margin=0, sigmoid="quadratic")) / 5`` and ``small_velocity = (1 +
    tolerance(theta_dot, margin=5)) / 2`` (:func:`lagnet_envs.tasks.cartpole_swingup_reward`).

    ## Starting State
    Hanging down, as dm_control's: ``x, theta - pi, x_dot, theta_dot ~ N(0, 0.01^2)``.

    ## Episode End
    Never terminates (nor does dm_control's); truncated after {steps} steps: dm_control's
    10 s (1,000 steps of 0.01 s there, 500 of CartPole-v1's 0.02 s here).

    ## Arguments
    ``gym.make("{{id}}", render_mode=None, size=32, arm_width=0.25, render_size=256,
    continuous=True, g=9.8, m_cart=1.0, m_pole=0.1, l=0.5, dt=0.02, max_force=10.0,
    rail=2.4, substeps=1)``. ``info["state"]`` is the true ``(x, theta, x_dot, theta_dot)``.

    ## Version History
    * v0: initial version.
""".format(steps=EPISODE_STEPS["cartpole"])

_OBS_CARTPOLE_STATE = """``Box([-inf, -1, -1, -inf, -inf], [inf, 1, 1, inf, inf], float32)``:
    ``(x, cos theta, sin theta, x_dot, theta_dot)``: the prismatic coordinate as it is, the
    revolute one on the circle (the layout of ``LagPendulum-v0``'s ``(cos, sin, theta_dot)``)."""

_OBS_CARTPOLE_PIXELS = """``Box(0, 255, (3, 32, 32), uint8)``: the frames at ``t-2, t-1, t`` on the
    channel axis: the pole white, the cart gray and the rail dim, on black
    (:class:`lagnet_envs.render.CartPoleScene`). At reset the two history frames show the
    free (zero-force) motion that leads to the start state."""


class LagCartPoleEnv(LagEnv):
    __doc__ = "The cartpole balance task, observed as ``(x, cos theta, sin theta, x_dot, theta_dot)``.\n" + (
        _DOC_CARTPOLE.format(obs=_OBS_CARTPOLE_STATE, id="LagCartPole-v0")
    )

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("cartpole", pixels=False, task="balance", **kwargs)


class LagCartPolePixelEnv(LagEnv):
    __doc__ = "The cartpole balance task, observed as 3 stacked grayscale frames.\n" + _DOC_CARTPOLE.format(
        obs=_OBS_CARTPOLE_PIXELS, id="LagCartPolePixel-v0"
    )

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("cartpole", pixels=True, task="balance", **kwargs)


class LagCartPoleSwingupEnv(LagEnv):
    __doc__ = "The cartpole swing-up task, observed as ``(x, cos theta, sin theta, x_dot, theta_dot)``.\n" + (
        _DOC_CARTPOLE_SWINGUP.format(obs=_OBS_CARTPOLE_STATE, id="LagCartPoleSwingup-v0")
    )

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("cartpole", pixels=False, task="swingup", **kwargs)


class LagCartPoleSwingupPixelEnv(LagEnv):
    __doc__ = "The cartpole swing-up task, observed as 3 stacked grayscale frames.\n" + (
        _DOC_CARTPOLE_SWINGUP.format(obs=_OBS_CARTPOLE_PIXELS, id="LagCartPoleSwingupPixel-v0")
    )

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("cartpole", pixels=True, task="swingup", **kwargs)
