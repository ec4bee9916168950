"""Training: the trainer, its data, held-out evaluation and ablations."""

from world_model.training.trainer import TrainingDiverged, TrainResult, train

__all__ = ["train", "TrainResult", "TrainingDiverged"]
