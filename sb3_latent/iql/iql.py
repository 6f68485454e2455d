"""IQL: Implicit Q-Learning, the algorithm and its update (the networks are in :mod:`sb3_latent.iql.policies`)."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import polyak_update, update_learning_rate

from sb3_latent.data import OfflineData
from sb3_latent.iql.policies import GaussianActor, IQLPolicy, ValueNet
from sb3_latent.offline import OfflineAlgorithm
from sb3_latent.schedules import LR_DECAYS, make_lr_schedule


def expectile_loss(diff: th.Tensor, expectile: float) -> th.Tensor:
    """The asymmetric squared loss ``L2^tau(u) = |tau - 1(u < 0)| u^2``, averaged (IQL eq. 5).

    :param diff: Residuals ``u = Q(s, a) - V(s)``, any shape.
    :param expectile: tau in (0, 1): residuals > 0 weigh tau, the others 1 - tau; its minimiser
        over V is the tau-expectile of Q (0.5: the mean).
    :return: A scalar.
    """
    weight = th.where(diff > 0, expectile, 1.0 - expectile)
    return (weight * diff.pow(2)).mean()


def advantage_weights(advantage: th.Tensor, temperature: float, max_weight: float = 100.0) -> th.Tensor:
    """AWR's weights ``min(exp(beta * (Q - V)), max_weight)`` (IQL eq. 7; 100 in the IQL code), same shape."""
    return th.exp(temperature * advantage).clamp(max=max_weight)


class IQL(OfflineAlgorithm):
    """Implicit Q-Learning (IQL), offline: no action outside the dataset is ever evaluated.

    Paper: Kostrikov, Nair, Levine, "Offline Reinforcement Learning with Implicit Q-Learning",
    ICLR 2022, https://arxiv.org/abs/2110.06169 (code: https://github.com/ikostrikov/implicit_q_learning).

    One gradient step (:meth:`train`), in the IQL code's order:

    1. value: ``V(s)`` regresses ``min_i Q'_i(s, a)`` (target critics, dataset actions) with the
       expectile loss ``L2^tau`` (``expectile``);
    2. actor: advantage-weighted regression, ``-(w * log pi(a | s)).mean()`` with
       ``w = min(exp(temperature * (min_i Q'_i(s, a) - V(s))), max_weight)``, V after step 1;
    3. critics: ``sum_i MSE(Q_i(s, a), r + gamma (1 - d) V(s'))``, V after step 1;
    4. target critics: Polyak ``Q' <- (1 - tau) Q' + tau Q``.

    Adam for all three; the actor's learning rate follows ``lr_decay`` (cosine to 0 over the run,
    as the IQL code's ``opt_decay_schedule``; updated every ``train()`` call, i.e. every 100
    gradient steps of :func:`~sb3_latent.train_offline`), the critics' and V's stay constant.
    With ``normalize_reward``, rewards are multiplied inside the update by
    ``1000 / (max - min episode return)`` of the dataset (the IQL code on MuJoCo), set by
    :meth:`set_dataset` and saved with the model. Observations are z-scored when
    ``policy_kwargs=data.normalization_policy_kwargs(...)`` (the zoo's ``normalize_observations``;
    the IQL code does not).

    :param policy: ``"MlpPolicy"`` (:class:`IQLPolicy`) or a subclass.
    :param env: Env with the dataset's spaces (evaluation only; never stepped for data).
    :param dataset: The :class:`~sb3_latent.data.OfflineData` to learn from (or later via
        :meth:`set_dataset` / ``learn(dataset=...)``). Not saved with the model.
    :param learning_rate: Adam learning rate of actor, critics and V (3e-4), or an SB3 schedule.
    :param lr_decay: The actor's decay: ``"cosine"`` (the IQL code) or None (constant).
    :param expectile: The expectile tau of V (0.7 locomotion, 0.9 antmaze).
    :param temperature: The inverse temperature beta of the advantage weights (3.0 locomotion,
        10.0 antmaze, 0.5 kitchen; 0 is behaviour cloning).
    :param max_weight: Upper clip of the advantage weights (100).
    :param normalize_reward: Scale rewards by ``1000 / (max - min episode return)`` of the dataset.
    :param batch_size: Transitions per gradient step (256).
    :param tau: Polyak coefficient of the target critics (0.005).
    :param gamma: Discount factor (0.99).
    :param policy_kwargs: Extra :class:`IQLPolicy` arguments (``net_arch``, ``dropout_rate``...).
    :param tensorboard_log: Log folder for tensorboard.
    :param verbose: Verbosity level.
    :param seed: Random seed.
    :param device: ``"auto"``, ``"cpu"`` or ``"cuda"``.
    :param _init_setup_model: Build the networks at construction (SB3's load passes False).
    """

    default_tb_log_name: ClassVar[str] = "IQL"
    choices: ClassVar[dict[str, tuple[Any, ...]]] = {"lr_decay": LR_DECAYS}
    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": IQLPolicy, "IQLPolicy": IQLPolicy}
    policy: IQLPolicy
    actor: GaussianActor
    critic: ContinuousCritic
    critic_target: ContinuousCritic
    value: ValueNet

    def __init__(
        self,
        policy: str | type[IQLPolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        dataset: OfflineData | None = None,
        learning_rate: float | Schedule = 3e-4,
        lr_decay: str | None = "cosine",
        expectile: float = 0.7,
        temperature: float = 3.0,
        max_weight: float = 100.0,
        normalize_reward: bool = True,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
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
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
        )
        self.check_arguments(lr_decay=lr_decay, expectile=expectile)
        self.lr_decay = lr_decay
        self.expectile, self.temperature, self.max_weight = expectile, temperature, max_weight
        self.normalize_reward = normalize_reward
        #: the reward multiplier of the update; None until set_dataset() measures it
        self.reward_scale_: float | None = None if normalize_reward else 1.0
        if _init_setup_model:
            self._setup_model()
            self.set_dataset(dataset)

    @classmethod
    def check_arguments(cls, **values: Any) -> None:
        """:attr:`choices`, and ``expectile`` strictly inside (0, 1) (the expectile loss needs both sides)."""
        super().check_arguments(**values)
        expectile = values.get("expectile", 0.7)
        if not 0.0 < expectile < 1.0:
            raise ValueError(f"expectile must be a number in (0, 1), got {expectile}")

    def _setup_lr_schedule(self) -> None:
        self.lr_schedule = make_lr_schedule(self.learning_rate, self.lr_decay)  # the actor's
        self.q_lr_schedule = make_lr_schedule(self.learning_rate, None)  # critics and V

    def _setup_model(self) -> None:
        super()._setup_model()
        self._create_aliases()

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target
        self.value = self.policy.value

    def set_dataset(self, dataset: OfflineData | None) -> None:
        """Attach the data to learn from; with ``normalize_reward``, measure the reward scale on it."""
        super().set_dataset(dataset)
        if dataset is not None and self.normalize_reward:
            self.reward_scale_ = dataset.return_span_scale(1000.0)

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """``gradient_steps`` updates 1-4 of the class docstring, each on ``batch_size`` sampled transitions."""
        if self.reward_scale_ is None:
            raise RuntimeError(
                "IQL(normalize_reward=True) scales rewards by the dataset's episode returns: pass dataset= to "
                "the constructor, call model.set_dataset(data), or use model.learn(...)."
            )
        assert self.replay_buffer is not None, "No data: call model.learn() or sb3_latent.train_offline()"
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.actor.optimizer)
        for optimizer in (self.critic.optimizer, self.value.optimizer):
            update_learning_rate(optimizer, self.q_lr_schedule(self._current_progress_remaining))
        logs = []
        for _ in range(gradient_steps):
            batch = self.replay_buffer.sample(batch_size)
            s, a, s_next = batch.observations, batch.actions, batch.next_observations
            r = batch.rewards * self.reward_scale_

            # 1. V(s): expectile regression on the target critics' min at the dataset action.
            with th.no_grad():
                q_target = th.cat(self.critic_target(s, a), dim=1).min(dim=1, keepdim=True).values
            value_loss = expectile_loss(q_target - self.value(s), self.expectile)
            self.value.optimizer.zero_grad()
            value_loss.backward()
            self.value.optimizer.step()

            # 2. Actor: advantage-weighted regression on the dataset's actions.
            with th.no_grad():
                advantage = q_target - self.value(s)
                weights = advantage_weights(advantage, self.temperature, self.max_weight)
            actor_loss = -(weights * self.actor.log_prob(s, a)).mean()
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            # 3. Critics: one-step targets through V(s'), never through an action of the policy.
            with th.no_grad():
                y = r + (1.0 - batch.dones) * self.gamma * self.value(s_next)
            current_q = self.critic(s, a)
            critic_loss = sum(F.mse_loss(q, y) for q in current_q)
            assert isinstance(critic_loss, th.Tensor)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            # 4. Target critics.
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)

            logs.append(th.stack([value_loss, actor_loss, critic_loss, advantage.mean(), weights.mean(),
                                  current_q[0].mean()]).detach())  # fmt: skip
            self._n_updates += 1

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if logs:
            names = ("value_loss", "actor_loss", "critic_loss", "advantage", "advantage_weight", "mean_q")
            for name, value in zip(names, th.stack(logs).mean(dim=0).tolist(), strict=True):
                self.logger.record(f"train/{name}", value)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "actor", "critic", "critic_target", "value"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "actor.optimizer", "critic.optimizer", "value.optimizer"], []
