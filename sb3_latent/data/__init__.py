"""Data in: Minari datasets -> flat transitions -> SB3 replay buffers."""

from sb3_latent.data.arrays import from_arrays
from sb3_latent.data.buffer import OfflineReplayBuffer
from sb3_latent.data.dataset import OfflineData
from sb3_latent.data.errors import DatasetError
from sb3_latent.data.minari_io import (
    BUNDLED_DATASETS,
    DEFAULT_DATASET,
    dataset_env,
    dataset_score_fn,
    dataset_spaces_env,
    load,
    open_minari,
)
from sb3_latent.data.no_env import NoEnvError, SpacesOnlyEnv
from sb3_latent.data.normalization import NormalizedFlattenExtractor, ObsNormalizer, normalization_policy_kwargs
from sb3_latent.data.scores import make_score_fn, normalized_score
from sb3_latent.data.spaces import flat_observation_space, flatten_batch

__all__ = [
    "BUNDLED_DATASETS",
    "DEFAULT_DATASET",
    "DatasetError",
    "NoEnvError",
    "NormalizedFlattenExtractor",
    "ObsNormalizer",
    "OfflineData",
    "OfflineReplayBuffer",
    "SpacesOnlyEnv",
    "dataset_env",
    "dataset_score_fn",
    "dataset_spaces_env",
    "flat_observation_space",
    "flatten_batch",
    "from_arrays",
    "load",
    "make_score_fn",
    "normalization_policy_kwargs",
    "normalized_score",
    "open_minari",
]
