"""The dream: a trained model as a gymnasium env (``LagDream-v0``) and vector env, its divergence bound,
the wrappers that connect real envs to a model, and SB3 pieces for 32x32 frames."""

from world_model.dream.env import OBS_TYPES, DreamVecEnv, DreamVectorEnv, LagDreamEnv, make_dream_vec
from world_model.dream.wrappers import EncodeObservation

__all__ = ["LagDreamEnv", "DreamVectorEnv", "DreamVecEnv", "make_dream_vec", "EncodeObservation", "OBS_TYPES"]
