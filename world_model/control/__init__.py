"""Control with the learned physics: planners on latent rollouts, LQR and energy control, dynamic
programming (the learned optimum, and the true physics' reference), `lagnet plan`, `lagnet inspect`."""

from world_model.control.controllers import (
    CACHING_CONTROLLERS,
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
from world_model.control.dp import DPController, Grid, ValueTables, value_iteration
from world_model.control.dp_reference import expected_optimum, reference_returns, reference_tables

__all__ = [
    "Goal", "input_matrix", "potential_maximum", "goal_from_observation", "MPPI", "CEM", "MPCPlanner",
    "LQRController", "EnergyController", "TaskScore", "model_score", "CONTROLLERS", "DEFAULT_CONTROLLER",
    "ENERGY_CONTROLLERS", "CACHING_CONTROLLERS", "TASK_SETTINGS", "default_controller", "make_controller",
    "DPController", "Grid", "ValueTables", "value_iteration", "reference_tables", "reference_returns",
    "expected_optimum",
]
