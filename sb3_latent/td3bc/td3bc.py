"""TD3+BC: TD3 whose actor loss adds behaviour cloning, ``-lambda Q(s, pi(s)) + (pi(s) - a)^2``."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
import torch.nn.functional as F
from stable_baselines3 import TD3
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_latent.data import OfflineData
from sb3_latent.offline import OfflineAlgorithm
from sb3_latent.td3bc.policies import TD3BCPolicy


class TD3BC(OfflineAlgorithm, TD3):
    """TD3+BC, offline: SB3's TD3 with a behaviour-cloning term in the actor loss.

    Paper: Fujimoto, Gu, "A Minimalist Approach to Offline Reinforcement Learning", NeurIPS 2021,
    https://arxiv.org/abs/2106.06860 (code: https://github.com/sfujim/TD3_BC).

    One gradient step (:meth:`train`), in the paper's order:

    1. critic target ``y = r + gamma (1 - d) min_i Q'_i(s', clip(pi'(s') + eps, -1, 1))``,
       ``eps = clip(N(0, target_policy_noise^2), -target_noise_clip, target_noise_clip)``;
    2. critic loss ``sum_i MSE(Q_i(s, a), y)``;
    3. every ``policy_delay`` steps, the actor loss ``-lambda * Q1(s, pi(s)).mean() + MSE(pi(s), a)``
       with ``lambda = alpha / |Q1(s, pi(s))|.mean()`` (no gradient through lambda), then the Polyak
       update of the actor and critic targets.

    Everything but step 3's loss is SB3's TD3. Actions are in SB3's [-1, 1] units, so the noise
    (0.2, clip 0.5) is in units of half the action range, as the paper's on [-1, 1] MuJoCo actions.
    Observations are z-scored by the policy's features extractor when
    ``policy_kwargs=data.normalization_policy_kwargs(...)`` (the zoo's ``normalize_observations``):
    the dataset's mean and std, the std floored at 1e-3 (the paper adds 1e-3 to it instead).
    Rewards are used as they are (the paper does not rescale them).

    :param policy: ``"MlpPolicy"`` (:class:`TD3BCPolicy`, 256-256) or a ``TD3Policy`` subclass.
    :param env: Env with the dataset's spaces (evaluation only; never stepped for data).
    :param dataset: The :class:`~sb3_latent.data.OfflineData` ``learn()`` trains on. Not saved.
    :param learning_rate: Adam learning rate of actor and critics (3e-4), or an SB3 schedule.
    :param batch_size: Transitions per gradient step (256).
    :param tau: Polyak coefficient of the target networks (0.005).
    :param gamma: Discount factor (0.99).
    :param policy_delay: Critic updates per actor and target update (2).
    :param target_policy_noise: Std of the target policy smoothing noise, scaled action units (0.2).
    :param target_noise_clip: Bound of that noise, scaled action units (0.5).
    :param alpha: Weight of the Q term relative to the BC term (2.5; 0 is behaviour cloning).
    :param policy_kwargs: Extra policy arguments (``net_arch``, the features extractor...).
    :param tensorboard_log: Log folder for tensorboard.
    :param verbose: Verbosity level.
    :param seed: Random seed.
    :param device: ``"auto"``, ``"cpu"`` or ``"cuda"``.
    :param _init_setup_model: Build the networks at construction (SB3's load passes False).
    """

    default_tb_log_name: ClassVar[str] = "TD3BC"
    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": TD3BCPolicy, "TD3BCPolicy": TD3BCPolicy}

    def __init__(
        self,
        policy: str | type[TD3BCPolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        dataset: OfflineData | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        policy_delay: int = 2,
        target_policy_noise: float = 0.2,
        target_noise_clip: float = 0.5,
        alpha: float = 2.5,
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
        )
        self.alpha = alpha
        if _init_setup_model:
            self._setup_model()
            self.set_dataset(dataset)

    def actor_loss(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """TD3+BC's actor loss on one batch (step 3).

        :param obs: Observations, (batch, obs_dim), as the buffer holds them (the policy z-scores them).
        :param actions: The dataset's actions in [-1, 1], (batch, act_dim).
        :return: (``-lambda * Q1(s, pi(s)).mean() + MSE(pi(s), a)``, lambda, the MSE), each a scalar.
        """
        pi = self.actor(obs)
        q = self.critic.q1_forward(obs, pi)
        lmbda = self.alpha / q.abs().mean().detach()
        bc_loss = F.mse_loss(pi, actions)
        return -lmbda * q.mean() + bc_loss, lmbda, bc_loss

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """``gradient_steps`` updates 1-3 of the class docstring, each on ``batch_size`` sampled transitions."""
        assert self.replay_buffer is not None, "No data: call model.learn() or sb3_latent.train_offline()"
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        critic_losses, actor_logs = [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            batch = self.replay_buffer.sample(batch_size)
            s, a, r, s_next = batch.observations, batch.actions, batch.rewards, batch.next_observations

            # 1. Critic target: clipped double Q at the smoothed target action.
            with th.no_grad():
                clip = self.target_noise_clip
                noise = (th.randn_like(a) * self.target_policy_noise).clamp(-clip, clip)
                a_next = (self.actor_target(s_next) + noise).clamp(-1.0, 1.0)
                q_next = th.cat(self.critic_target(s_next, a_next), dim=1).min(dim=1, keepdim=True).values
                y = r + (1.0 - batch.dones) * self.gamma * q_next
            # 2. Critic loss.
            critic_loss = sum(F.mse_loss(q, y) for q in self.critic(s, a))
            assert isinstance(critic_loss, th.Tensor)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            critic_losses.append(critic_loss.detach())

            # 3. Delayed actor update with the BC term, then the targets.
            if self._n_updates % self.policy_delay == 0:
                actor_loss, lmbda, bc_loss = self.actor_loss(s, a)
                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()
                actor_logs.append(th.stack([actor_loss.detach(), lmbda, bc_loss.detach()]))
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
                polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
                polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if critic_losses:
            self.logger.record("train/critic_loss", th.stack(critic_losses).mean().item())
        if actor_logs:
            actor_loss_mean, lmbda_mean, bc_mean = th.stack(actor_logs).mean(dim=0).tolist()
            self.logger.record("train/actor_loss", actor_loss_mean)
            self.logger.record("train/lambda", lmbda_mean)
            self.logger.record("train/bc_loss", bc_mean)
