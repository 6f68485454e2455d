"""The offline buffer in a latent action space, keeping the dataset's own actions alongside."""

from __future__ import annotations

import copy
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import VecNormalize

from sb3_latent.data.buffer import OfflineReplayBuffer
from sb3_latent.plas.decoding import LatentActionDecoder


class LatentReplayBufferSamples(NamedTuple):
    """SB3's ``ReplayBufferSamples`` plus ``env_actions``: the dataset's actions scaled to [-1, 1]."""

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None = None
    env_actions: th.Tensor | None = None


class LatentReplayBuffer(OfflineReplayBuffer):
    """An :class:`OfflineReplayBuffer` whose ``actions`` are latents, with the real actions kept too.

    ``actions`` (what a stock TD3 reads) are the encoded dataset actions, scaled from the latent
    box to [-1, 1]; ``env_actions`` are the dataset's own actions scaled from the env's Box to
    [-1, 1], which :class:`PLAS`'s critic is trained on. Samples carry both.

    ``decoded_actions`` (optional) are ``D(s, z)`` of the buffer's own latents, in [-1, 1]: the
    decoder is frozen and the latents fixed, so they are constants of the buffer, computed once.
    A sample's ``actions`` tensor carries them as its ``decoded`` attribute, which
    :class:`~sb3_latent.plas.policies.DecodingCritic` uses instead of decoding again: a stock TD3's
    critic loss then costs no decoder pass (latents from the actor are decoded as usual).
    """

    env_actions: np.ndarray | None = None
    decoded_actions: np.ndarray | None = None

    @classmethod
    def from_latents(
        cls, data: Any, latents: np.ndarray, latent_space: spaces.Box, device: th.device | str = "auto"
    ) -> LatentReplayBuffer:
        """Buffer of ``data`` (an ``OfflineData``) with ``latents`` (N, k) in units of ``latent_space``."""
        buffer = cls.from_data(data, device=device, actions=latents, action_space=latent_space)
        buffer.env_actions = np.asarray(data.scaled_actions(), dtype=np.float32).reshape(len(data), 1, -1)
        buffer.refresh_tensors()
        return buffer

    @classmethod
    def encode(
        cls, data: Any, decoder: LatentActionDecoder, device: th.device | str = "auto", chunk_size: int = 65_536
    ) -> LatentReplayBuffer:
        """The offline buffer of ``data`` (an ``sb3_latent.data.OfflineData``) in ``decoder``'s latent space.

        Its ``actions`` are the dataset actions' encoder means mu(s, a), clipped to the latent box
        (residual components 0 when ``phi > 0``): what a stock TD3 on the latent env trains on. It
        also keeps the dataset's own actions (``env_actions``), which :class:`~sb3_latent.plas.PLAS`'s
        critic uses, and their decoded latents ``D(s, mu(s, a))`` (``decoded_actions``), computed
        here once, in chunks on ``device``, for the stock critic.
        """
        device = get_device(device)
        if device != decoder.device:
            decoder = LatentActionDecoder(copy.deepcopy(decoder.cvae).to(device), decoder.max_latent_action, decoder.phi)
        encoder, box = decoder.cvae, decoder.max_latent_action
        obs = th.as_tensor(np.asarray(data.observations, dtype=np.float32), device=device)
        if obs.shape[1:] != (encoder.obs_dim,):
            raise ValueError(
                f"data observations have shape {tuple(obs.shape)}, the CVAE takes {encoder.obs_dim}-d"
            )
        actions = th.as_tensor(np.asarray(data.scaled_actions(), dtype=np.float32), device=device)
        chunks = range(0, obs.shape[0], chunk_size)
        with th.inference_mode():
            latents = th.cat([encoder.encode_mean(obs[i : i + chunk_size], actions[i : i + chunk_size]) for i in chunks])
            latents = latents.clamp(-box, box)
            if decoder.phi > 0:
                latents = th.cat([latents, th.zeros_like(actions)], dim=1)
            decoded = th.cat([decoder(obs[i : i + chunk_size], latents[i : i + chunk_size]) for i in chunks])
        buffer = cls.from_latents(data, latents.cpu().numpy(), decoder.latent_space, device=device)
        buffer.decoded_actions = decoded.cpu().numpy().reshape(len(data), 1, -1)
        buffer.refresh_tensors()
        return buffer

    @property
    def env_action_dim(self) -> int:
        """Components of the env's actions: the width of PLAS+P's residual (read by ``plas.diagnostics``)."""
        assert self.env_actions is not None
        return int(self.env_actions.shape[-1])

    def refresh_tensors(self) -> None:
        super().refresh_tensors()
        for name in ("env_actions", "decoded_actions"):
            array = getattr(self, name)
            if array is not None:
                self._tensors[name] = th.as_tensor(array.reshape(self.buffer_size, -1), device=self.device)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> LatentReplayBufferSamples:  # type: ignore[override]
        """Uniformly sample ``batch_size`` transitions, ``env_actions`` too; tensors of shape (B, dim) on the device."""
        tensors = self._sample_tensors(batch_size, env)
        decoded = tensors.pop("decoded_actions", None)
        if decoded is not None:
            tensors["actions"].decoded = decoded  # read by DecodingCritic; any op on actions drops it
        return LatentReplayBufferSamples(**tensors)
