"""The controllers' presets: per system and task, the default controller and the settings measured
best on the shipped models (docs/control.md has the figures).

These are choices about using a model, not physics, so they live here beside the controllers
rather than in the system's declaration (``lagnet_envs`` knows nothing of the world model's
controllers). A system without an entry gets the generic defaults of
:func:`world_model.control.controllers.default_controller` (a planner of its task's actions) and
each controller's own settings; this is the only module of :mod:`world_model.control` that names
a system.
"""

from __future__ import annotations

from typing import Any

from world_model.control.planners import CEM, MPPI

__all__ = ["DEFAULT_CONTROLLER", "TASK_SETTINGS"]

#: The default controller of each system's first task (the best measured on its shipped model);
#: a system without one gets a planner of its actions.
DEFAULT_CONTROLLER = {"pendulum": "dp", "acrobot": "cem-energy", "cartpole": "lqr"}
#: Per (system, task): the default controller and the controllers' settings there, where they differ
#: from the factories' (physical units: a cartpole's force is 10 N, its period 0.02 s).
_CARTPOLE_LQR = {"q_weights": (1.0, 10.0, 1.0, 1.0), "r_weight": 0.1}
#: The encoder's error of a configuration (m, rad) and the model's unmodelled acceleration: at the
#: cartpole's 0.02 s period, velocities differenced from frames are too noisy to balance on.
_CARTPOLE_OBSERVER = {"observer": {"position_noise": 0.01, "acceleration_noise": 5.0}}
_CARTPOLE_ENERGY = {**_CARTPOLE_LQR, **_CARTPOLE_OBSERVER, "gain": 50.0, "switch_angle": 0.35, "switch_energy": 0.25}
#: The swing-up's: a catch that weighs the cart's place and speed ten times balance's (a pole caught
#: over a moving cart is brought back to the centre, not left to run), a softer pump.
_CARTPOLE_SWINGUP_ENERGY = {**_CARTPOLE_ENERGY, "q_weights": (10.0, 10.0, 10.0, 1.0), "gain": 45.0}
TASK_SETTINGS: dict[tuple[str, str], dict[str, Any]] = {
    ("cartpole", "balance"): {
        "default": "lqr",
        "lqr": {**_CARTPOLE_LQR, **_CARTPOLE_OBSERVER},
        "energy": _CARTPOLE_ENERGY,
        "cem": {"optimizer": CEM(samples=64, elites=8, iterations=2), "horizon": 25, "value_weight": 0.1,
                **_CARTPOLE_LQR, **_CARTPOLE_OBSERVER},
        "shooting": {"optimizer": CEM(samples=128, iterations=1), "horizon": 25, "value_weight": 0.1,
                     **_CARTPOLE_LQR, **_CARTPOLE_OBSERVER},
    },
    ("cartpole", "swingup"): {
        "default": "energy",
        "lqr": {**_CARTPOLE_LQR, **_CARTPOLE_OBSERVER},
        "energy": _CARTPOLE_SWINGUP_ENERGY,
        "mppi": {"optimizer": MPPI(samples=512, noise=5.0, temperature=0.1), "horizon": 60, **_CARTPOLE_OBSERVER},
        "mppi-prior": {"optimizer": MPPI(samples=64, noise=3.0, temperature=0.1), "horizon": 30,
                       "value_weight": 0.03, **_CARTPOLE_LQR, **_CARTPOLE_OBSERVER},
    },
}


