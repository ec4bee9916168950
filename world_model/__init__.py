"""LagNetViP: a Lagrangian world model for video prediction, and dreams to train agents in."""

from world_model.model.checkpoint import CheckpointError, load, load_pretrained, save
from world_model.model.config import PRESETS, Config, DataConfig, ModelConfig, TrainConfig, preset
from world_model.model.lagnetvip import LagNetViP
from world_model.model.lagrangian import LagrangianDynamics

__all__ = [
    "LagNetViP",
    "LagrangianDynamics",
    "Config",
    "ModelConfig",
    "DataConfig",
    "TrainConfig",
    "PRESETS",
    "preset",
    "load",
    "load_pretrained",
    "save",
    "CheckpointError",
]
