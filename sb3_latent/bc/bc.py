"""Behaviour cloning: regress the dataset's actions, the baseline every offline method must beat."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_latent.bc.policies import BCPolicy
from sb3_latent.data import OfflineData
from sb3_latent.offline import OfflineAlgorithm


class BC(OfflineAlgorithm):
    """Deterministic behaviour cloning, ``min E ||pi(s) - a||^2`` over the dataset (actions in [-1, 1]).

    :param policy: ``"MlpPolicy"`` or a :class:`BCPolicy` subclass.
    :param env: the eval env (spaces of the data); never stepped for data.
    :param dataset: the :class:`OfflineData` ``learn()`` trains on.
    :param learning_rate: Adam learning rate (or an SB3 schedule).
    :param batch_size: transitions per gradient step.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": BCPolicy}
    policy: BCPolicy

    def __init__(
        self,
        policy: str | type[BCPolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        dataset: OfflineData | None = None,
        learning_rate: float | Schedule = 1e-3,
        batch_size: int = 256,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        super().__init__(
            policy,
            env,
            learning_rate,
            batch_size=batch_size,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
        )
        if _init_setup_model:
            self._setup_model()
            self.set_dataset(dataset)

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        losses = []
        for _ in range(gradient_steps):
            batch = self.replay_buffer.sample(batch_size)  # type: ignore[union-attr]
            loss = F.mse_loss(self.policy.actor(batch.observations), batch.actions)
            self.policy.optimizer.zero_grad()
            loss.backward()
            self.policy.optimizer.step()
            losses.append(loss.detach())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/bc_loss", th.stack(losses).mean().item())

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []
