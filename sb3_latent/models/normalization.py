"""Observation z-scoring with fixed statistics, the one normaliser of every network (plain torch)."""

from __future__ import annotations

import numpy as np
import torch as th
from torch import nn


def _float32(x: np.ndarray | th.Tensor | list) -> th.Tensor:
    return x.detach().float() if isinstance(x, th.Tensor) else th.as_tensor(np.asarray(x, dtype=np.float32))


class ObsNormalizer(nn.Module):
    """``obs -> (obs - mean) / std`` with fixed statistics, shapes (..., obs_dim) -> (..., obs_dim).

    ``mean`` and ``std`` (obs_dim,) float32 are buffers: saved in the state dict, moved with the module.
    """

    mean: th.Tensor
    std: th.Tensor

    def __init__(self, mean: np.ndarray | th.Tensor | list, std: np.ndarray | th.Tensor | list):
        super().__init__()
        self.register_buffer("mean", _float32(mean))
        self.register_buffer("std", _float32(std))

    @classmethod
    def identity(cls, obs_dim: int) -> ObsNormalizer:
        """Mean 0, std 1: observations pass unchanged until :meth:`set_stats`."""
        return cls(np.zeros(obs_dim), np.ones(obs_dim))

    def set_stats(self, mean: np.ndarray | th.Tensor | list, std: np.ndarray | th.Tensor | list) -> None:
        """Overwrite the statistics in place (shape (obs_dim,), cast to float32, kept on this module's device)."""
        self.mean.copy_(_float32(mean).reshape(self.mean.shape))
        self.std.copy_(_float32(std).reshape(self.std.shape))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return (obs - self.mean) / self.std
