"""Training: the trainer, its data, held-out evaluation and ablations."""

from world_model.training.run import TrainResult, train
from world_model.training.trainer import TrainingDiverged

__all__ = ["train", "TrainResult", "TrainingDiverged"]
