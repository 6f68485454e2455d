"""TD3+BC's networks: SB3's TD3 actor and twin critics, 256-256 as in the paper."""

from __future__ import annotations

from typing import Any

from stable_baselines3.td3.policies import TD3Policy


class TD3BCPolicy(TD3Policy):
    """SB3's :class:`~stable_baselines3.td3.policies.TD3Policy` with TD3+BC's default ``net_arch=[256, 256]``.

    The actor is ``tanh(MLP(s))`` in SB3's [-1, 1] action units; observations are z-scored when
    ``policy_kwargs`` come from ``data.normalization_policy_kwargs(...)`` (the dataset's mean/std in
    the features extractor, saved with the model).
    """

    def __init__(self, *args: Any, net_arch: list[int] | dict[str, list[int]] | None = None, **kwargs: Any):
        super().__init__(*args, net_arch=[256, 256] if net_arch is None else net_arch, **kwargs)
