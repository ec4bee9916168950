"""Control with the learned physics: planners, LQR and energy control, `lagnet plan`, `lagnet inspect`."""

from world_model.control.controllers import (
    CEM,
    CONTROLLERS,
    DEFAULT_CONTROLLER,
    ENERGY_CONTROLLERS,
    MPPI,
    TASK_SETTINGS,
    EnergyController,
    Goal,
    LQRController,
    MPCPlanner,
    TaskScore,
    default_controller,
    goal_from_observation,
    input_matrix,
    make_controller,
    model_score,
    potential_maximum,
)

__all__ = [
    "Goal", "input_matrix", "potential_maximum", "goal_from_observation", "MPPI", "CEM", "MPCPlanner",
    "LQRController", "EnergyController", "TaskScore", "model_score", "CONTROLLERS", "DEFAULT_CONTROLLER",
    "ENERGY_CONTROLLERS", "TASK_SETTINGS", "default_controller", "make_controller",
]
