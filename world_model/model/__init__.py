"""The model: the codecs (auto-encoders), the Lagrangian dynamics, LagNetViP, its config and checkpoints."""

from world_model.model.checkpoint import CheckpointError, load, load_pretrained, save  # noqa: I001 - after LagNetViP
from world_model.model.config import PRESETS, Config, DataConfig, ModelConfig, TrainConfig, preset
from world_model.model.lagnetvip import LagNetViP, build
from world_model.model.lagrangian import LagrangianDynamics

__all__ = [
    "LagNetViP", "LagrangianDynamics", "build", "Config", "ModelConfig", "DataConfig", "TrainConfig", "PRESETS",
    "preset", "load", "load_pretrained", "save", "CheckpointError",
]
