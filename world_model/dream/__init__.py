"""The dream: a trained model as a gymnasium env (``LagDream-v0``) and vector env, its divergence bound,
the wrappers that connect real envs to a model, and SB3 pieces for 32x32 frames."""

from world_model.dream.core import OBS_TYPES
from world_model.dream.env import LagDreamEnv
from world_model.dream.sb3 import DreamVecEnv
from world_model.dream.vector import DreamVectorEnv, make_dream_vec
from world_model.dream.wrappers import EncodeObservation

__all__ = ["LagDreamEnv", "DreamVectorEnv", "DreamVecEnv", "make_dream_vec", "EncodeObservation", "OBS_TYPES"]
