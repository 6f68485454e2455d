"""IQL's networks: a Gaussian actor, twin critics Q(s, a) with targets, a value net V(s)."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel, BasePolicy, ContinuousCritic
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    FlattenExtractor,
    create_mlp,
    get_actor_critic_arch,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn
from torch.distributions import Normal


class GaussianActor(BasePolicy):
    """``pi(a | s) = N(tanh(MLP(s)), diag(exp(log_std))^2)``, the IQL code's MuJoCo policy.

    The mean lies in SB3's [-1, 1] action units; ``log_std`` (act_dim,) is one learned vector, not
    a function of s (``state_dependent_std=False``), clipped to ``[log_std_min, log_std_max]``
    ([-5, 2] in the IQL code); the distribution itself is not squashed. Acting deterministically
    gives the mean.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        dropout_rate: float | None = None,
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
    ):
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
            squash_output=True,
        )
        action_dim = get_action_dim(action_space)
        # Dropout after each hidden layer (the IQL code's kitchen/adroit policy; None on MuJoCo).
        dropout = [lambda _: nn.Dropout(dropout_rate)] if dropout_rate else None
        self.mu = nn.Sequential(
            *create_mlp(
                features_dim, action_dim, net_arch, activation_fn, squash_output=True, post_linear_modules=dropout
            )
        )
        self.log_std = nn.Parameter(th.zeros(action_dim))
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def distribution(self, obs: PyTorchObs) -> Normal:
        """The action distribution at ``obs`` (batch, obs_dim): mean and std (batch, act_dim)."""
        mean = self.mu(self.extract_features(obs, self.features_extractor))
        std = self.log_std.clamp(self.log_std_min, self.log_std_max).exp()
        return Normal(mean, std.expand_as(mean))

    def log_prob(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """``log pi(a | s)`` of actions (batch, act_dim) in [-1, 1], summed over action dims: (batch, 1)."""
        return self.distribution(obs).log_prob(actions).sum(dim=-1, keepdim=True)

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        """The mean action, (batch, act_dim) in [-1, 1]."""
        return self.mu(self.extract_features(obs, self.features_extractor))

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        if deterministic:
            return self(observation)
        return self.distribution(observation).sample().clamp(-1.0, 1.0)


class ValueNet(BaseModel):
    """``V(s)``: an MLP on the features of s, (batch, obs_dim) -> (batch, 1), in (scaled) reward units."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
    ):
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        self.v_net = nn.Sequential(*create_mlp(features_dim, 1, net_arch, activation_fn))

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        return self.v_net(self.extract_features(obs, self.features_extractor))


class IQLPolicy(BasePolicy):
    """The actor (:class:`GaussianActor`), ``n_critics`` critics ``Q_i(s, a)`` and their targets, and ``V(s)``.

    Each network has its own features extractor (``features_extractor_class``: pass
    ``data.normalization_policy_kwargs(...)`` to z-score observations with the dataset's statistics)
    and its own optimizer (``actor.optimizer``, ``critic.optimizer``, ``value.optimizer``), all at
    ``lr_schedule(1)``; the algorithm updates their learning rates.

    :param net_arch: Hidden sizes of every network (default [256, 256]), or ``dict(pi=[...], qf=[...])``
        (``qf`` for the critics and V).
    :param n_critics: Number of critics (2: the minimum of the twin targets).
    :param dropout_rate: Dropout of the actor's hidden layers (None: none, as the IQL code on MuJoCo).
    :param log_std_min: Lower clip of the actor's log std (-5).
    :param log_std_max: Upper clip of the actor's log std (2).
    """

    actor: GaussianActor
    critic: ContinuousCritic
    critic_target: ContinuousCritic
    value: ValueNet

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        dropout_rate: float | None = None,
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
    ):
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=normalize_images,
        )
        self.net_arch = [256, 256] if net_arch is None else net_arch
        self.activation_fn = activation_fn
        self.n_critics, self.dropout_rate = n_critics, dropout_rate
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        actor_arch, critic_arch = get_actor_critic_arch(self.net_arch)

        def extractor() -> tuple[BaseFeaturesExtractor, int]:
            features_extractor = self.make_features_extractor()
            return features_extractor, features_extractor.features_dim

        common = {"activation_fn": activation_fn, "normalize_images": normalize_images}
        spaces_ = (observation_space, action_space)
        self.actor = GaussianActor(
            *spaces_, actor_arch, *extractor(), **common, dropout_rate=dropout_rate,
            log_std_min=log_std_min, log_std_max=log_std_max,
        )  # fmt: skip
        critic_kwargs = {**common, "n_critics": n_critics, "share_features_extractor": False}
        self.critic = ContinuousCritic(*spaces_, critic_arch, *extractor(), **critic_kwargs)
        self.critic_target = ContinuousCritic(*spaces_, critic_arch, *extractor(), **critic_kwargs)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.set_training_mode(False)
        self.value = ValueNet(*spaces_, critic_arch, *extractor(), **common)
        for net in (self.actor, self.critic, self.value):
            net.optimizer = self.optimizer_class(net.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            n_critics=self.n_critics,
            dropout_rate=self.dropout_rate,
            log_std_min=self.log_std_min,
            log_std_max=self.log_std_max,
        )
        return data

    def set_training_mode(self, mode: bool) -> None:
        """Train or eval mode for actor, critics and V (the target critics stay in eval mode)."""
        for net in (self.actor, self.critic, self.value):
            net.set_training_mode(mode)
        self.training = mode

    def forward(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self.actor._predict(observation, deterministic)
