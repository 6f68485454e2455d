"""PLAS's reference update: TD3 in a CVAE's latent action space, its critic on the dataset's own actions."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import polyak_update
from torch.nn import functional as F

from sb3_latent.data import OfflineData
from sb3_latent.offline import OfflineAlgorithm
from sb3_latent.plas.buffers import LatentReplayBuffer
from sb3_latent.plas.policies import DecodingCritic, LatentTD3Policy
from sb3_latent.plas.wrapper import LatentActionWrapper, find_latent_wrapper


class PLAS(OfflineAlgorithm, TD3):
    """Policy in the Latent Action Space (PLAS), the reference algorithm.

    Paper: Zhou, Bajracharya, Held, CoRL 2020, https://arxiv.org/abs/2011.07213
    Reference code: https://github.com/Wenxuan-Zhou/PLAS

    A TD3 on :class:`LatentActionWrapper`'s latent space with :class:`LatentTD3Policy`, whose
    ``train()`` differs from TD3's only where the reference does:

    - the critic is trained on the dataset's real actions, ``Q(s, a)`` (the ``env_actions`` that
      ``env.latent_buffer(data)`` keeps next to the latents), while the actor's latents are
      decoded before the critic (actor loss ``-Q1(s, D(s, pi(s)))``, next action
      ``D(s', pi_target(s'))``). A stock TD3 instead judges ``D(s, mu(s, a))``;
    - the twin target mixes min and max: ``lmbda * min(Q1', Q2') + (1 - lmbda) * max(Q1', Q2')``.

    Usage: ``env = LatentActionWrapper(eval_env, cvae_path)``,
    ``model = PLAS(LatentTD3Policy, env, dataset=data, policy_kwargs=env.policy_kwargs())``,
    ``model.learn(n_gradient_steps)`` (or ``train_offline(model, env.latent_buffer(data), n)``).

    Defaults are the reference's: no target policy noise, policy delay 1, batch 100, tau 0.005,
    critic lr 1e-3 (``learning_rate``) and actor lr 1e-4 (``policy_kwargs["actor_lr_scale"]=0.1``).

    :param policy: The policy model (:class:`LatentTD3Policy` with its decoding critic).
    :param env: The environment, a :class:`LatentActionWrapper` (its spaces define the model).
    :param dataset: The :class:`~sb3_latent.data.OfflineData` ``learn()`` trains on, encoded by
        ``env.latent_buffer``. Not saved.
    :param learning_rate: Critic learning rate (the actor's is ``actor_lr_scale`` times it).
    :param batch_size: Minibatch size for each gradient update.
    :param tau: The soft update coefficient ("Polyak update", between 0 and 1).
    :param gamma: The discount factor.
    :param lmbda: Weight of the min in the twin target (lambda in the paper; 0.75, 1.0 is TD3's min).
    :param policy_delay: Actor and target updates every ``policy_delay`` critic updates (1: every step).
    :param target_policy_noise: Std of the noise on the target latent action (0: none, as in the reference).
    :param target_noise_clip: Limit for the absolute value of that noise.
    :param policy_kwargs: Arguments for the policy: at least ``{"cvae": path}`` (``env.policy_kwargs()``).
    :param tensorboard_log: The log location for tensorboard (if None, no logging).
    :param verbose: Verbosity level: 0 none, 1 info, 2 debug.
    :param seed: Seed for the pseudo random generators.
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance.
    :param kwargs: TD3's other arguments (``stats_window_size``; ``buffer_size``, ``learning_starts``,
        ``train_freq``, ``action_noise``... for online use), over :data:`~sb3_latent.offline.OFFLINE_DEFAULTS`.
    """

    default_tb_log_name: ClassVar[str] = "PLAS"
    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": LatentTD3Policy,
        "LatentTD3Policy": LatentTD3Policy,
    }
    policy: LatentTD3Policy
    critic: DecodingCritic
    critic_target: DecodingCritic

    def __init__(
        self,
        policy: str | type[LatentTD3Policy] = "LatentTD3Policy",
        env: GymEnv | str | None = None,
        dataset: OfflineData | None = None,
        learning_rate: float | Schedule = 1e-3,
        batch_size: int = 100,
        tau: float = 0.005,
        gamma: float = 0.99,
        lmbda: float = 0.75,
        policy_delay: int = 1,
        target_policy_noise: float = 0.0,
        target_noise_clip: float = 0.5,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
        **kwargs: Any,
    ):
        super().__init__(
            policy,
            env,
            learning_rate,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            policy_delay=policy_delay,
            target_policy_noise=target_policy_noise,
            target_noise_clip=target_noise_clip,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            **kwargs,
        )
        self.lmbda = lmbda
        if _init_setup_model:
            self._setup_model()
            self.set_dataset(dataset)

    def set_dataset(self, dataset: OfflineData | None) -> None:
        """Attach the data ``learn()`` trains on; its actions are the env's, the model's are latents."""
        if dataset is not None:
            dataset.check_spaces(self.observation_space, self._latent_wrapper().env.action_space, what="model")
        self.dataset = dataset

    def _latent_wrapper(self) -> LatentActionWrapper:
        wrapper = find_latent_wrapper(self.env)
        if wrapper is None:
            raise ValueError(
                "PLAS acts in a LatentActionWrapper: build or load it with env=LatentActionWrapper(env, cvae)."
            )
        return wrapper

    def _training_data(self) -> LatentReplayBuffer:
        assert self.dataset is not None
        return LatentReplayBuffer.encode(self.dataset, self._latent_wrapper().decoder, device=self.device)

    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.critic, DecodingCritic):
            raise TypeError(
                "PLAS needs LatentTD3Policy with critic_input='decoded' (the critic judges D(s, z))"
            )

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        buffer = self.replay_buffer
        if not isinstance(buffer, LatentReplayBuffer) or buffer.env_actions is None:
            raise TypeError(
                "PLAS trains its critic on the dataset's real actions: train it on env.latent_buffer(data) "
                f"(a LatentReplayBuffer, which keeps them), not on {type(buffer).__name__}"
            )
        actor_losses, critic_losses = [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            replay_data = buffer.sample(batch_size, env=self._vec_normalize_env)
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma

            with th.no_grad():
                next_latents = self.actor_target(replay_data.next_observations)
                if self.target_policy_noise > 0:
                    noise = th.randn_like(next_latents) * self.target_policy_noise
                    next_latents = (
                        next_latents + noise.clamp(-self.target_noise_clip, self.target_noise_clip)
                    ).clamp(-1, 1)
                # critic_target decodes: Q'(s', D(s', pi_target(s')))
                next_q_values = th.cat(self.critic_target(replay_data.next_observations, next_latents), dim=1)
                # Soft clipped double Q (BCQ, PLAS): lmbda * min + (1 - lmbda) * max over the critics
                next_q_values = (
                    self.lmbda * next_q_values.min(dim=1, keepdim=True).values
                    + (1 - self.lmbda) * next_q_values.max(dim=1, keepdim=True).values
                )
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values

            # The reference judges the dataset's action a itself, not its reconstruction D(s, mu(s, a))
            current_q_values = self.critic.forward_env_actions(
                replay_data.observations, replay_data.env_actions
            )

            critic_loss = sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
            assert isinstance(critic_loss, th.Tensor)
            critic_losses.append(critic_loss.item())

            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            if self._n_updates % self.policy_delay == 0:
                # q1_forward decodes: -Q1(s, D(s, pi(s)))
                actor_loss = -self.critic.q1_forward(
                    replay_data.observations, self.actor(replay_data.observations)
                ).mean()
                actor_losses.append(actor_loss.item())

                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()

                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
                polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
                polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if len(actor_losses) > 0:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
