"""Control with the learned physics: planners on latent rollouts, energy control, `lagnet plan`, `lagnet inspect`."""

from world_model.control.controllers import (
    CEM,
    CONTROLLERS,
    DEFAULT_CONTROLLER,
    ENERGY_CONTROLLERS,
    MPPI,
    EnergyController,
    Goal,
    MPCPlanner,
    goal_from_observation,
    input_matrix,
    make_controller,
    potential_maximum,
)

__all__ = [
    "Goal", "input_matrix", "potential_maximum", "goal_from_observation", "MPPI", "CEM", "MPCPlanner",
    "EnergyController", "CONTROLLERS", "DEFAULT_CONTROLLER", "ENERGY_CONTROLLERS", "make_controller",
]
