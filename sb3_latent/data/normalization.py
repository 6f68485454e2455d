"""Observation normalisation from dataset statistics, carried inside the model.

The replay buffer always holds raw observations. Normalisation is a torch module with the
dataset's mean and std as buffers, placed at the input of every network: it is saved in the
policy's state dict, applied by ``predict()`` at evaluation exactly as in training, and needs no
wrapper around the env at deployment.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_latent.models.normalization import ObsNormalizer

if TYPE_CHECKING:  # pragma: no cover
    from sb3_latent.data.dataset import OfflineData

__all__ = ["NormalizedFlattenExtractor", "ObsNormalizer", "normalization_policy_kwargs"]


class NormalizedFlattenExtractor(BaseFeaturesExtractor):
    """SB3 features extractor: flatten, then z-score with the dataset's statistics.

    Use through ``policy_kwargs=normalization_policy_kwargs(data)`` with any SB3 policy; the
    statistics travel in ``policy_kwargs`` and in the state dict, so ``Model.load`` restores them.
    """

    def __init__(self, observation_space: spaces.Box, mean: list[float], std: list[float]):
        super().__init__(observation_space, spaces.flatdim(observation_space))
        self.flatten = nn.Flatten()
        self.normalize = ObsNormalizer(mean, std)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.normalize(self.flatten(observations))


def normalization_policy_kwargs(data: OfflineData, **policy_kwargs: Any) -> dict[str, Any]:
    """``policy_kwargs`` for an SB3 policy that normalises observations with ``data``'s mean/std."""
    return {
        **policy_kwargs,
        "features_extractor_class": NormalizedFlattenExtractor,
        "features_extractor_kwargs": {"mean": data.obs_mean.tolist(), "std": data.obs_std.tolist()},
    }
