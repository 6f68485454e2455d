"""The one mapping shared by the wrapper, the policies and the deployed agent: latent action -> action.

Its width (:func:`latent_action_dim`), its box (:meth:`LatentActionDecoder.latent_space`) and its
batch form on NumPy arrays (:meth:`LatentActionDecoder.decode_batch`, :meth:`~LatentActionDecoder.env_actions`)
live here too, so acting, evaluation, fine-tuning and deployment decode alike.
"""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_latent.data.spaces import unscale_action
from sb3_latent.models.cvae import ConditionalVAE

#: default bound of the latent box: half the reference code's 2.0 (Wenxuan-Zhou/PLAS, ``max_latent_action``).
#: TD3 acts at the box's corners; at 1.0 they lie at the prior's typical norm (benchmarks/README.md, PLAS)
MAX_LATENT_ACTION = 1.0
#: the reference code's bound
REFERENCE_MAX_LATENT_ACTION = 2.0


def latent_action_dim(latent_dim: int, action_dim: int, phi: float) -> int:
    """Components of a latent action: ``latent_dim``, then ``action_dim`` residuals when ``phi > 0`` (PLAS+P)."""
    return int(latent_dim) + (int(action_dim) if phi > 0 else 0)


class LatentActionDecoder(nn.Module):
    """Frozen map from a latent action to a scaled env action (in [-1, 1]) through a CVAE decoder.

    A latent action has ``latent_dim`` components z (in the box ``[-max_latent_action,
    max_latent_action]``), followed, when ``phi > 0`` (PLAS+P), by ``action_dim`` residual
    components r in [-1, 1]: ``a = clip(D(s, z) + phi * r, -1, 1)``.

    :param cvae: The trained CVAE (frozen here: eval mode, ``requires_grad=False``).
    :param max_latent_action: Bound of the latent box.
    :param phi: Bound of the perturbation residual; 0 disables it.
    """

    def __init__(self, cvae: ConditionalVAE, max_latent_action: float = MAX_LATENT_ACTION, phi: float = 0.0):
        super().__init__()
        if max_latent_action <= 0:
            raise ValueError(f"max_latent_action must be > 0, got {max_latent_action}")
        if phi < 0:
            raise ValueError(f"phi must be >= 0, got {phi}")
        self.cvae = cvae.freeze()
        self.max_latent_action = float(max_latent_action)
        self.phi = float(phi)
        self.latent_dim = cvae.latent_dim
        self.action_dim = cvae.action_dim
        self.input_dim = latent_action_dim(self.latent_dim, self.action_dim, self.phi)

    @property
    def latent_space(self) -> spaces.Box:
        """The latent actions decoded: ``latent_dim`` components in [-max_latent_action, max_latent_action],
        then, when ``phi > 0``, ``action_dim`` residual components in [-1, 1]."""
        high = np.full(self.latent_dim, self.max_latent_action, dtype=np.float32)
        if self.phi > 0:
            high = np.concatenate([high, np.ones(self.action_dim, dtype=np.float32)])
        return spaces.Box(-high, high, dtype=np.float32)

    @property
    def device(self) -> th.device:
        return next(self.cvae.parameters()).device

    def train(self, mode: bool = True) -> LatentActionDecoder:
        # The CVAE is frozen: keep it in eval mode whatever the owner's mode.
        return super().train(False)

    def forward(self, obs: th.Tensor, latent_action: th.Tensor) -> th.Tensor:
        """obs (B, obs_dim) raw, latent_action (B, input_dim) in latent units -> (B, action_dim) in [-1, 1]."""
        actions = self.cvae.decode(obs, latent_action[:, : self.latent_dim])
        if self.phi > 0:
            actions = (actions + self.phi * latent_action[:, self.latent_dim :]).clamp(-1.0, 1.0)
        return actions

    def from_scaled(self, obs: th.Tensor, scaled_action: th.Tensor) -> th.Tensor:
        """Like :meth:`forward` for an action scaled to [-1, 1] (what SB3 keeps in buffers and actors output)."""
        actions = self.cvae.decode(obs, scaled_action[:, : self.latent_dim] * self.max_latent_action)
        if self.phi > 0:
            actions = (actions + self.phi * scaled_action[:, self.latent_dim :]).clamp(-1.0, 1.0)
        return actions

    def decode_batch(
        self, obs: np.ndarray, latent_actions: np.ndarray, scaled: bool = False, batch_size: int | None = None
    ) -> np.ndarray:
        """NumPy in, NumPy out: observations (B, obs_dim) and latent actions (B, input_dim) -> (B, action_dim)
        float32 actions in [-1, 1], decoded on the decoder's device ``batch_size`` rows at a time (None: all).

        ``scaled``: the latent actions are in [-1, 1] (SB3's buffer units, :meth:`from_scaled`), else in
        the latent box's own units (:meth:`forward`).
        """
        obs = np.asarray(obs, dtype=np.float32).reshape(len(latent_actions), -1)
        latents = np.asarray(latent_actions, dtype=np.float32)
        step = len(obs) if batch_size is None else int(batch_size)
        decode = self.from_scaled if scaled else self.forward
        out = []
        with th.inference_mode():
            for i in range(0, len(obs), max(step, 1)):
                s = th.as_tensor(obs[i : i + step], device=self.device)
                z = th.as_tensor(latents[i : i + step], device=self.device)
                out.append(decode(s, z).cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, self.action_dim), np.float32)

    def env_actions(
        self, obs: np.ndarray, latent_actions: np.ndarray, action_space: spaces.Box, batch_size: int | None = None
    ) -> np.ndarray:
        """:meth:`decode_batch` mapped to ``action_space``'s units (clipped to its bounds, in its dtype)."""
        return unscale_action(action_space, self.decode_batch(obs, latent_actions, batch_size=batch_size))
