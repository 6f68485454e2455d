"""Conditional VAE over (observation, action) pairs, the generative model behind PLAS.

Paper: Zhou, Bajracharya, Held, "PLAS: Latent Action Space for Offline Reinforcement Learning",
CoRL 2020, https://arxiv.org/abs/2011.07213. The architecture and loss follow the authors'
reference code (itself BCQ's VAE).

The model works in SB3's *scaled* action units: actions in [-1, 1] (``policy.scale_action``), so
``max_action`` is 1 by default and the decoder ends in ``tanh``. It takes *raw* observations and
normalises them itself with its :class:`~sb3_latent.models.normalization.ObsNormalizer` (identity
by default), so the statistics travel with the weights.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import torch as th
from gymnasium import spaces
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn
from torch.nn import functional as F

from sb3_latent.models.normalization import ObsNormalizer

_FORMAT = "sb3_latent.ConditionalVAE"
#: 1: statistics under ``obs_mean`` / ``obs_std``; 2: under ``obs_normalizer.mean`` / ``.std``.
_FORMAT_VERSION = 2
#: state-dict keys of format 1 -> their format-2 names
_V1_KEYS = {"obs_mean": "obs_normalizer.mean", "obs_std": "obs_normalizer.std"}


class ActionData(Protocol):
    """What ``sb3_latent.plas.train_cvae`` reads from a dataset (``sb3_latent.data.OfflineData`` satisfies it)."""

    observations: np.ndarray
    actions: np.ndarray
    action_space: spaces.Box

    def scaled_actions(self) -> np.ndarray: ...


def _mlp(in_dim: int, hidden_sizes: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for size in hidden_sizes:
        layers += [nn.Linear(in_dim, size), nn.ReLU()]
        in_dim = size
    return nn.Sequential(*layers)


class ConditionalVAE(nn.Module):
    """Conditional VAE: encoder q(z | s, a), decoder a = D(s, z).

    Encoder: Linear(s+a -> h1) ReLU, Linear(h1 -> h2) ReLU, then a mean head and a log-std head
    (log-std clamped to [-4, 15]). Decoder: Linear(s+L -> h1) ReLU, Linear(h1 -> h2) ReLU,
    Linear(h2 -> a), then ``max_action * tanh``.

    :param obs_dim: Size of the (flattened) observation.
    :param action_dim: Size of the action.
    :param latent_dim: Size L of the latent; ``2 * action_dim`` by default (reference code).
    :param hidden_sizes: Hidden layer sizes of both encoder and decoder; (750, 750) in the reference.
    :param max_action: Bound of the decoded action; 1 for SB3's scaled actions.
    :param obs_mean: Observation mean used to normalise the inputs (zeros by default).
    :param obs_std: Observation std used to normalise the inputs (ones by default).
    """

    LOG_STD_MIN = -4.0
    LOG_STD_MAX = 15.0

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        latent_dim: int | None = None,
        hidden_sizes: Sequence[int] = (750, 750),
        max_action: float = 1.0,
        obs_mean: np.ndarray | th.Tensor | None = None,
        obs_std: np.ndarray | th.Tensor | None = None,
    ):
        super().__init__()
        self.obs_dim = int(obs_dim)
        self.action_dim = int(action_dim)
        self.latent_dim = int(latent_dim) if latent_dim is not None else 2 * self.action_dim
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.max_action = float(max_action)
        # Where this model was last saved to or loaded from (LatentActionWrapper records it).
        self.path: str | None = None

        self.encoder = _mlp(self.obs_dim + self.action_dim, self.hidden_sizes)
        self.mean_head = nn.Linear(self.hidden_sizes[-1], self.latent_dim)
        self.log_std_head = nn.Linear(self.hidden_sizes[-1], self.latent_dim)
        self.decoder = nn.Sequential(
            *_mlp(self.obs_dim + self.latent_dim, self.hidden_sizes),
            nn.Linear(self.hidden_sizes[-1], self.action_dim),
        )

        self.obs_normalizer = ObsNormalizer.identity(self.obs_dim)
        if obs_mean is not None or obs_std is not None:
            self.set_observation_stats(
                obs_mean if obs_mean is not None else np.zeros(self.obs_dim),
                obs_std if obs_std is not None else np.ones(self.obs_dim),
            )

    @property
    def config(self) -> dict[str, Any]:
        """The constructor sizes (stored as JSON next to the weights)."""
        return {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "latent_dim": self.latent_dim,
            "hidden_sizes": list(self.hidden_sizes),
            "max_action": self.max_action,
        }

    @property
    def obs_mean(self) -> th.Tensor:
        """Observation mean (obs_dim,) the inputs are normalised with."""
        return self.obs_normalizer.mean

    @property
    def obs_std(self) -> th.Tensor:
        """Observation std (obs_dim,) the inputs are normalised with."""
        return self.obs_normalizer.std

    def set_observation_stats(self, mean: np.ndarray | th.Tensor, std: np.ndarray | th.Tensor) -> None:
        """Set the normalisation statistics (obs_dim,) applied to raw observations."""
        self.obs_normalizer.set_stats(mean, std)

    def normalize(self, obs: th.Tensor) -> th.Tensor:
        """Raw observations (B, obs_dim) -> z-scored (B, obs_dim)."""
        return self.obs_normalizer(obs)

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        # Format-1 files (and state dicts) keep the statistics under their old names.
        for old, new in _V1_KEYS.items():
            if prefix + old in state_dict:
                state_dict[prefix + new] = state_dict.pop(prefix + old)
        super()._load_from_state_dict(state_dict, prefix, *args)

    def encode(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Posterior parameters: (mean, std), each (B, latent_dim), for obs (B, obs_dim), actions (B, act_dim)."""
        h = self.encoder(th.cat([self.normalize(obs), actions], dim=1))
        log_std = self.log_std_head(h).clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)
        return self.mean_head(h), log_std.exp()

    def encode_mean(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Posterior mean (B, latent_dim) of obs (B, obs_dim) and scaled actions (B, act_dim)."""
        h = self.encoder(th.cat([self.normalize(obs), actions], dim=1))
        return self.mean_head(h)

    def decode(self, obs: th.Tensor, z: th.Tensor) -> th.Tensor:
        """Decode: obs (B, obs_dim) raw, z (B, latent_dim) -> actions (B, act_dim) in [-max_action, max_action].

        z is not clipped here: callers that bound the latent (PLAS's ``max_latent_action``) do it.
        """
        return self.max_action * th.tanh(self.decoder(th.cat([self.normalize(obs), z], dim=1)))

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Reconstruct through a reparameterised sample: returns (reconstruction, mean, std)."""
        mean, std = self.encode(obs, actions)
        z = mean + std * th.randn_like(std)
        return self.decode(obs, z), mean, std

    def loss(
        self, obs: th.Tensor, actions: th.Tensor, kl_weight: float = 0.5
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """(total, reconstruction, KL) losses on a batch; total = recon + kl_weight * KL.

        recon = MSE(D(s, z), a) averaged over elements; KL = -0.5 * mean(1 + log s^2 - mu^2 - s^2)
        averaged over batch and latent dimensions, as in the reference code.
        """
        recon, mean, std = self(obs, actions)
        recon_loss = F.mse_loss(recon, actions)
        kl_loss = -0.5 * (1 + th.log(std.pow(2)) - mean.pow(2) - std.pow(2)).mean()
        return recon_loss + kl_weight * kl_loss, recon_loss, kl_loss

    def freeze(self) -> ConditionalVAE:
        """Eval mode and no gradients for the parameters (no autograd bookkeeping for them); returns self."""
        self.eval()
        self.requires_grad_(False)
        return self

    def save(self, path: str | os.PathLike) -> None:
        """Save weights and normalisation stats to one safetensors file, the sizes as JSON in its metadata."""
        path = os.fspath(path)
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        metadata = {
            "format": _FORMAT,
            "format_version": str(_FORMAT_VERSION),
            "config": json.dumps(self.config),
        }
        save_file(tensors, path, metadata=metadata)
        self.path = os.path.abspath(path)

    @classmethod
    def load(cls, path: str | os.PathLike, device: th.device | str = "cpu") -> ConditionalVAE:
        """Load a model written by :meth:`save`, of this format or an older one (frozen, on ``device``)."""
        path = os.fspath(path)
        device = th.device(device)
        with safe_open(path, framework="pt", device="cpu") as f:
            metadata = f.metadata() or {}
            if metadata.get("format") != _FORMAT:
                raise ValueError(
                    f"{path} is not a ConditionalVAE file (metadata format={metadata.get('format')!r})"
                )
            version = int(metadata.get("format_version", 1))
            if version > _FORMAT_VERSION:
                raise ValueError(
                    f"{path} has ConditionalVAE format {version}, this sb3-latent reads up to "
                    f"{_FORMAT_VERSION}: upgrade sb3-latent."
                )
            state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is no dict)
        model = cls(**json.loads(metadata["config"]))
        model.load_state_dict(state)
        model.path = os.path.abspath(path)
        return model.to(device).freeze()
