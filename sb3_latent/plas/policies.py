"""TD3 policies for the latent action space of :class:`LatentActionWrapper`."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.td3.policies import TD3Policy

from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.plas.decoding import LatentActionDecoder, latent_action_dim

CriticInput = Literal["decoded", "latent"]


class DecodingCritic(ContinuousCritic):
    """Twin Q nets judging decoded actions: ``Q(s, D(s, z))`` for latent actions z scaled to [-1, 1].

    The Q nets take the env action (``action_dim`` inputs). The frozen decoder is owned by the
    policy and only referenced here, so it is in neither ``critic.parameters()`` (the critic
    optimizer, the Polyak update) nor the critic's state dict.
    """

    decoder: LatentActionDecoder

    def __init__(self, *args: Any, decoder: LatentActionDecoder, **kwargs: Any):
        super().__init__(*args, **kwargs)
        # Not registered as a submodule (see the class docstring); the policy registers it.
        object.__setattr__(self, "decoder", decoder)

    def decode(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """``D(s, z)`` of scaled latents: precomputed for a latent buffer's own samples, else decoded now."""
        decoded = getattr(actions, "decoded", None)
        return self.decoder.from_scaled(obs, actions) if decoded is None else decoded

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        return super().forward(obs, self.decode(obs, actions))

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return super().q1_forward(obs, self.decode(obs, actions))

    def forward_env_actions(self, obs: th.Tensor, env_actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """All Q values of env actions already scaled to [-1, 1] (e.g. the dataset's own actions)."""
        return super().forward(obs, env_actions)

    def q1_forward_env_actions(self, obs: th.Tensor, env_actions: th.Tensor) -> th.Tensor:
        """Q1 of env actions already scaled to [-1, 1]."""
        return super().q1_forward(obs, env_actions)


class _LRScaleMixin:
    """Optimizer whose step uses ``lr_scale`` times each param group's lr.

    SB3's ``train()`` resets every group's lr to the one ``learning_rate`` schedule before each
    call (``_update_learning_rate``), so a different actor lr has to survive that.
    """

    param_groups: list[dict[str, Any]]

    def __init__(self, params: Any, *args: Any, lr_scale: float = 1.0, **kwargs: Any):
        super().__init__(params, *args, **kwargs)  # type: ignore[call-arg]
        self.lr_scale = lr_scale

    def step(self, closure: Any = None) -> Any:
        lrs = [group["lr"] for group in self.param_groups]
        for group in self.param_groups:
            group["lr"] = group["lr"] * self.lr_scale
        try:
            return super().step(closure)  # type: ignore[misc]
        finally:
            for group, lr in zip(self.param_groups, lrs, strict=False):
                group["lr"] = lr


_SCALED_OPTIMIZERS: dict[type[th.optim.Optimizer], type[th.optim.Optimizer]] = {}


def lr_scaled(optimizer_class: type[th.optim.Optimizer]) -> type[th.optim.Optimizer]:
    """``optimizer_class`` taking an extra ``lr_scale`` argument (see ``_LRScaleMixin``)."""
    if optimizer_class not in _SCALED_OPTIMIZERS:
        _SCALED_OPTIMIZERS[optimizer_class] = type(
            f"LRScaled{optimizer_class.__name__}", (_LRScaleMixin, optimizer_class), {}
        )
    return _SCALED_OPTIMIZERS[optimizer_class]


class LatentTD3Policy(TD3Policy):
    """TD3 policy acting in a CVAE latent box (PLAS, https://arxiv.org/abs/2011.07213).

    The actor is TD3's: ``tanh`` output scaled by SB3 to the latent box (so
    ``max_latent_action * tanh``). With ``critic_input="decoded"`` (default, as in PLAS) the
    critic judges ``Q(s, D(s, z))``: it unscales the latent, decodes it with the frozen decoder and
    feeds the decoded action to ordinary twin Q nets. With ``critic_input="latent"`` the critic is
    TD3's own ``Q(s, z)`` and no CVAE is needed.

    The CVAE is a frozen submodule of the policy (saved in its state dict, so ``TD3.load`` keeps
    it) and in no optimizer. SB3 has one ``learning_rate``: it drives the critic, and the actor
    learns at ``actor_lr_scale * learning_rate`` (reference: critic 1e-3, actor 1e-4).

    :param observation_space: Observation space (a 1-D Box: the wrapper flattens Dict observations).
    :param action_space: The wrapper's latent action space.
    :param lr_schedule: Learning rate schedule (the critic's).
    :param cvae: Path of the CVAE file (``ConditionalVAE.save``); needed with ``critic_input="decoded"``.
    :param phi: PLAS+P residual bound, as given to the wrapper (its action space then has
        ``latent_dim + action_dim`` components).
    :param critic_input: "decoded" for Q(s, D(s, z)), "latent" for Q(s, z).
    :param actor_lr_scale: Actor learning rate over critic learning rate.
    :param net_arch: Actor and critic hidden sizes; [400, 300] for both by default (reference code).
    :param kwargs: The other arguments of ``TD3Policy``.
    """

    critic: ContinuousCritic
    critic_target: ContinuousCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        cvae: str | os.PathLike | None = None,
        phi: float = 0.0,
        critic_input: CriticInput = "decoded",
        actor_lr_scale: float = 0.1,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        **kwargs: Any,
    ):
        if critic_input not in ("decoded", "latent"):
            raise ValueError(f"critic_input must be 'decoded' or 'latent', got {critic_input!r}")
        if critic_input == "decoded" and cvae is None:
            raise ValueError("critic_input='decoded' needs the CVAE file: policy_kwargs={'cvae': path}")
        self.cvae_path = os.path.abspath(os.fspath(cvae)) if cvae is not None else None
        self.phi = float(phi)
        self.critic_input = critic_input
        self.actor_lr_scale = float(actor_lr_scale)
        #: called when training starts a ``train()`` call (``plas.diagnostics.attach_latent_diagnostics``)
        self.train_start_hook: Callable[[], None] | None = None
        super().__init__(observation_space, action_space, lr_schedule, net_arch=net_arch, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        self.latent_decoder: LatentActionDecoder | None = None
        if self.critic_input == "decoded":
            assert self.cvae_path is not None
            self.latent_decoder = self._make_decoder(ConditionalVAE.load(self.cvae_path, device=self.device))
            self.critic_kwargs["action_space"] = spaces.Box(
                -1.0, 1.0, (self.latent_decoder.action_dim,), np.float32
            )
        super()._build(lr_schedule)
        if self.actor_lr_scale != 1.0:
            self.actor.optimizer = lr_scaled(self.optimizer_class)(
                self.actor.parameters(),
                lr=lr_schedule(1),  # type: ignore[call-arg]
                lr_scale=self.actor_lr_scale,
                **self.optimizer_kwargs,
            )

    def _make_decoder(self, cvae: ConditionalVAE) -> LatentActionDecoder:
        space = self.action_space
        if not isinstance(space, spaces.Box) or not np.allclose(space.low, -space.high):
            raise ValueError(f"expected the symmetric latent box of LatentActionWrapper, got {space}")
        if space.shape != (latent_action_dim(cvae.latent_dim, cvae.action_dim, self.phi),):
            raise ValueError(
                f"action space {space} does not match the CVAE (latent_dim={cvae.latent_dim}, "
                f"action_dim={cvae.action_dim}) with phi={self.phi}"
            )
        return LatentActionDecoder(cvae, max_latent_action=float(space.high[0]), phi=self.phi)

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        # The first statement of SB3's TD3.train() (and PLAS.train()): the one place stock TD3's
        # update lets the policy log what it does in the latent box (plas/diagnostics.py).
        if mode and self.train_start_hook is not None:
            self.train_start_hook()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["train_start_hook"] = None  # holds the model by weak reference: not picklable, not saved
        return state

    def make_critic(self, features_extractor: Any = None) -> ContinuousCritic:
        if self.latent_decoder is None:
            return super().make_critic(features_extractor)
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return DecodingCritic(**critic_kwargs, decoder=self.latent_decoder).to(self.device)

    def decode(self, obs: th.Tensor, scaled_action: th.Tensor) -> th.Tensor:
        """Scaled latent action (B, action_space dim) -> decoded env action (B, action_dim), in [-1, 1]."""
        if self.latent_decoder is None:
            raise RuntimeError("this policy has no decoder (critic_input='latent')")
        return self.latent_decoder.from_scaled(obs, scaled_action)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            cvae=self.cvae_path,
            phi=self.phi,
            critic_input=self.critic_input,
            actor_lr_scale=self.actor_lr_scale,
        )
        return data
