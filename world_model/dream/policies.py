"""SB3 pieces for 32x32 frames: SB3's default NatureCNN needs at least 36x36 inputs."""

from __future__ import annotations

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

__all__ = ["SmallCNN"]


class SmallCNN(BaseFeaturesExtractor):
    """Conv 4x4/2 (32) -> Conv 4x4/2 (64) -> Conv 3x3/1 (64) -> Linear ``features_dim``.

    Use with ``policy_kwargs={"features_extractor_class": SmallCNN}`` on ``(3, 32, 32)``
    uint8 observations (SB3 scales them to [0, 1]).
    """

    def __init__(self, observation_space: spaces.Box, features_dim: int = 128) -> None:
        super().__init__(observation_space, features_dim)
        channels = observation_space.shape[0]
        self.cnn = nn.Sequential(
            nn.Conv2d(channels, 32, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():  # flatten size from one dummy forward pass
            n_flat = self.cnn(torch.as_tensor(observation_space.sample()[None]).float()).shape[1]
        self.linear = nn.Sequential(nn.Linear(n_flat, features_dim), nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(observations))
