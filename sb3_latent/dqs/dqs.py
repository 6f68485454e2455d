"""DQS: Diffusion-Q Synergy, the algorithm and its update; Diffusion-QL and Diffusion-BC as its presets.

Each preset only changes default arguments. Its positional arguments are :class:`DQS`'s
(``policy``, ``env``, ``dataset``); every other :class:`DQS` argument can still be passed by
keyword. The changed defaults stay in the ``__init__`` signature, where the zoo's
``constructor_keys`` reads them (it follows ``**kwargs`` up the MRO to :class:`DQS`'s).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import update_learning_rate
from torch import nn

from sb3_latent.data import OfflineData
from sb3_latent.dqs.policies import CANDIDATE_SELECTIONS, DiffusionPolicy, MlpPolicy
from sb3_latent.dqs.utils import (
    Q_GUIDANCES,
    TARGET_UPDATES,
    CriticDivergenceError,
    check_critic,
    check_late_level,
    default_q_bound,
    late_chain,
    record_train_means,
    resolve_target_update,
)
from sb3_latent.models.diffusion import SCHEDULES, GaussianDiffusion, NoisePredictor
from sb3_latent.offline import OfflineAlgorithm
from sb3_latent.schedules import LR_DECAYS, make_lr_schedule

__all__ = ["DQS", "CriticDivergenceError", "DiffusionBC", "DiffusionQL"]


def normalized_q_loss(q: th.Tensor, swap: bool) -> th.Tensor:
    """``L_q = -Q_i.mean() / |Q_j|.mean().detach()`` of twin-critic values ``q`` (shape ``(2, batch, 1)``):
    (i, j) = (0, 1), or (1, 0) when ``swap``. The denominator only scales: no gradient flows through it."""
    i, j = (1, 0) if swap else (0, 1)
    return -q[i].mean() / q[j].abs().mean().detach()


def dqs_actor_loss(bc_loss: th.Tensor, q: th.Tensor, eta: float, swap: bool) -> tuple[th.Tensor, th.Tensor]:
    """The actor loss ``L_bc + eta * L_q`` and ``L_q`` (:func:`normalized_q_loss`)."""
    q_loss = normalized_q_loss(q, swap)
    return bc_loss + eta * q_loss, q_loss


def _default_env(env: GymEnv | str | None, dataset: OfflineData | None, setup_model: bool) -> GymEnv | str | None:
    """The env, else the dataset's; SB3's load (``setup_model`` False) passes neither."""
    if env is not None or not setup_model:
        return env
    if dataset is None:
        raise ValueError("DQS needs an env with the dataset's spaces (or a dataset to make it from).")
    return dataset.make_env()


def _diffusion_policy_kwargs(policy_kwargs: dict[str, Any], weight_decay: float, **settings: Any) -> dict[str, Any]:
    """A copy of ``policy_kwargs`` (the caller's dict is not changed) with the policy's construction arguments,
    so that save/load rebuilds the same nets, and AdamW's ``weight_decay`` unless its optimizer_kwargs set one."""
    out = {**policy_kwargs, **settings}
    optimizer_kwargs = dict(out.get("optimizer_kwargs") or {})
    optimizer_kwargs.setdefault("weight_decay", weight_decay)
    out["optimizer_kwargs"] = optimizer_kwargs
    return out


class DQS(OfflineAlgorithm):
    """Diffusion-Q Synergy (DQS): a DDPM policy trained with L = L_bc + eta * L_q, offline.

    Paper: Li, Zhu, Que, "Diffusion-Q Synergy (DQS): A Generative Approach to Policy Optimization
    via Denoised Action Spaces", Applied Sciences 15(18) 10141, 2025,
    https://doi.org/10.3390/app151810141 (code: AOLIGOOD/Diffusion_Q_Synergy). It builds on
    Diffusion-QL (Wang, Hunt, Zhou, ICLR 2023, https://arxiv.org/abs/2208.06193), which the
    ``q_guidance="full"`` setting reproduces (preset :class:`~sb3_latent.dqs.DiffusionQL`); ``"none"`` is
    Diffusion-BC (preset :class:`~sb3_latent.dqs.DiffusionBC`).

    One gradient step (:meth:`train`), in the paper's order:

    1. critic target ``y = r + gamma (1 - d) min_i Q'_i(s', a')`` with ``a'`` drawn by the EMA
       denoiser (full chain, no gradient); with ``max_q_backup``: ``n_backup_samples`` draws per s',
       max over draws per critic, then min over critics;
    2. critic loss ``sum_i ||Q_i(s, a) - y||^2``, Adam step (grad-norm clipped);
    3. ``L_bc = ||eps - eps_theta(alpha_t a + sigma_t eps, t, s)||^2``, t ~ U{0..T-1};
    4. ``L_q = -Q_i(s, x0).mean() / |Q_j(s, x0)|.mean().detach()`` with (i, j) a random order of
       the twin critics, x0 from ``q_guidance``:
       ``"late"`` (DQS, the paper's intent): the dataset action noised to level
       n = int(late_fraction * T), denoised n -> ... -> 0 with gradients: n denoiser calls where
       level 0 is already clean (cosine schedule, sigma_0 = 0.0064: the paper's count of 8 calls
       per step, 3 with gradient), n + 1 with the 0 -> clean step otherwise (``late_final_step``);
       ``"late_as_published"`` (DQS code): the same noised action, but one denoising step labelled
       n - 1 (one level too low); ``"full"`` (Diffusion-QL): the whole chain from noise with
       gradients; ``"none"`` (Diffusion-BC): no Q term;
    5. actor loss ``L_bc + eta * L_q``, AdamW step (grad-norm clipped);
    6. EMA denoiser update, critic target update.

    Learning rates follow ``lr_decay`` per gradient step (not per ``train()`` call). Rewards are
    ``r * reward_scale + reward_shift`` inside the update; observations are z-scored inside the
    policy. Both come from the dataset (:meth:`set_dataset`) and are saved with the model.

    :param policy: ``"DiffusionPolicy"`` (or a subclass of :class:`DiffusionPolicy`).
    :param env: Env with the dataset's spaces (evaluation only; never stepped for data). Default:
        ``dataset.make_env()``.
    :param dataset: The :class:`~sb3_latent.data.OfflineData` to learn from (or later via
        :meth:`set_dataset` / ``learn(dataset=...)``). Not saved with the model.
    :param learning_rate: Denoiser learning rate (3e-4), or an SB3 schedule (then used as given).
    :param critic_learning_rate: Critic learning rate; default ``learning_rate``.
    :param lr_decay: ``"cosine"`` (to 0 over the run, both papers) or None (constant).
    :param n_diffusion_steps: Denoising steps T (5).
    :param schedule: Noise schedule, ``"cosine"`` (DQS) or ``"vp"`` (Diffusion-QL).
    :param n_action_candidates: Actions drawn per observation when acting (50).
    :param candidate_selection: ``"softmax"`` (draw from softmax(min Q / T)) or ``"argmax"``.
    :param selection_temperature: Softmax temperature for ``candidate_selection="softmax"``.
    :param action_noise_scale: Scale of the initial noise when acting (0.5 as the DQS code).
    :param act_with_ema: Act with the EMA denoiser (DQS code) or the online one (Diffusion-QL code).
    :param eta: Weight of L_q (the paper's alpha; 1.0 locomotion, 0.005 kitchen).
    :param q_guidance: ``"late"``, ``"late_as_published"``, ``"full"`` or ``"none"`` (see above).
    :param late_fraction: n = int(late_fraction * T) for the late variants (0.4: n = 2 of 5).
    :param late_final_step: Whether ``"late"``'s chain ends with the step from level 0 to the
        clean action. None: only where it matters, i.e. when level 0 is not already clean
        (``"vp"`` schedule, sigma_0 = 0.44) or n = 0; with the cosine schedule the step moves x0
        by sigma_0 * eps_theta (about 0.006) and costs a denoiser call with gradient.
    :param max_q_backup: Max-Q backup in the critic target (Diffusion-QL, antmaze).
    :param n_backup_samples: Draws per s' for the max-Q backup (10).
    :param critic_layer_norm: LayerNorm critics (DQS code) or plain Mish critics (Diffusion-QL).
    :param grad_norm: Max gradient norm for denoiser and critic (DQS Table A1: 1-10 per task);
        None or <= 0: no clipping.
    :param ema_decay: Decay of the EMA denoiser (0.995).
    :param ema_start: First gradient step that updates the EMA (1000); before it, the EMA keeps
        the initial weights (as both reference codes).
    :param ema_interval: The EMA is updated every ``ema_interval`` steps (5).
    :param target_update: ``"polyak"``: ``Q' <- (1 - tau) Q' + tau Q`` every step (Diffusion-QL);
        ``"as_published"``: ``Q' <- 0.005 Q' + 0.995 Q`` every ``ema_interval`` steps (DQS code).
        Default: ``"as_published"`` with ``q_guidance="late_as_published"``, else ``"polyak"``.
    :param tau: Polyak coefficient (0.005).
    :param weight_decay: AdamW weight decay of the denoiser (0.01; 0 makes it Adam).
    :param batch_size: Minibatch size (256).
    :param gamma: Discount factor (0.99).
    :param normalize_observations: z-score observations with the dataset's mean/std.
    :param reward_scale: ``"auto"``: 1000 / (max - min episode return) of the dataset (DQS and
        Diffusion-QL locomotion); or a float.
    :param reward_shift: Added after scaling (e.g. antmaze ``(r - 0.5) * 4``: scale 4, shift -2).
    :param q_divergence_bound: Raise :class:`CriticDivergenceError` when any |Q| exceeds it.
        Default: 10 * max|r| / (1 - gamma) of the scaled dataset rewards (no Q can exceed
        max|r| / (1 - gamma)); NaN or inf always raise.
    :param policy_kwargs: Extra :class:`DiffusionPolicy` arguments (net_arch, critic_net_arch...).
    :param tensorboard_log: Log folder for tensorboard.
    :param verbose: Verbosity level.
    :param seed: Random seed.
    :param device: ``"auto"``, ``"cpu"`` or ``"cuda"``.
    :param _init_setup_model: Build the networks at construction (SB3's load passes False).
    """

    default_tb_log_name: ClassVar[str] = "DQS"
    choices: ClassVar[dict[str, tuple[Any, ...]]] = {
        "q_guidance": Q_GUIDANCES,
        "target_update": (*TARGET_UPDATES, None),
        "lr_decay": LR_DECAYS,
        "schedule": SCHEDULES,
        "candidate_selection": CANDIDATE_SELECTIONS,
    }
    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"DiffusionPolicy": DiffusionPolicy, "MlpPolicy": MlpPolicy}
    policy: DiffusionPolicy
    actor: NoisePredictor
    ema_actor: NoisePredictor
    critic: Any
    critic_target: Any
    diffusion: GaussianDiffusion

    def __init__(
        self,
        policy: str | type[DiffusionPolicy] = "DiffusionPolicy",
        env: GymEnv | str | None = None,
        dataset: OfflineData | None = None,
        *,
        learning_rate: float | Schedule = 3e-4,
        critic_learning_rate: float | Schedule | None = None,
        lr_decay: str | None = "cosine",
        n_diffusion_steps: int = 5,
        schedule: str = "cosine",
        n_action_candidates: int = 50,
        candidate_selection: str = "softmax",
        selection_temperature: float = 1.0,
        action_noise_scale: float = 0.5,
        act_with_ema: bool = True,
        eta: float = 1.0,
        q_guidance: str = "late",
        late_fraction: float = 0.4,
        late_final_step: bool | None = None,
        max_q_backup: bool = False,
        n_backup_samples: int = 10,
        critic_layer_norm: bool = True,
        grad_norm: float | None = 9.0,
        ema_decay: float = 0.995,
        ema_start: int = 1000,
        ema_interval: int = 5,
        target_update: str | None = None,
        tau: float = 0.005,
        weight_decay: float = 0.01,
        batch_size: int = 256,
        gamma: float = 0.99,
        normalize_observations: bool = True,
        reward_scale: float | str = "auto",
        reward_shift: float = 0.0,
        q_divergence_bound: float | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        env = _default_env(env, dataset, _init_setup_model)
        super().__init__(
            policy, env, learning_rate, batch_size=batch_size, tau=tau, gamma=gamma, policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log, verbose=verbose, device=device, seed=seed, support_multi_env=True,
        )  # fmt: skip
        self.check_arguments(
            q_guidance=q_guidance, target_update=target_update, lr_decay=lr_decay, schedule=schedule,
            candidate_selection=candidate_selection, reward_scale=reward_scale, late_fraction=late_fraction,
            n_diffusion_steps=n_diffusion_steps,
        )  # fmt: skip
        self.critic_learning_rate, self.lr_decay, self.eta = critic_learning_rate, lr_decay, eta
        self.q_guidance, self.late_fraction, self.late_final_step = q_guidance, late_fraction, late_final_step
        self.max_q_backup, self.n_backup_samples, self.grad_norm = max_q_backup, n_backup_samples, grad_norm
        self.ema_decay, self.ema_start, self.ema_interval = ema_decay, ema_start, ema_interval
        self.target_update = resolve_target_update(q_guidance, target_update)
        self.normalize_observations = normalize_observations
        self.reward_scale, self.reward_shift, self.q_divergence_bound = reward_scale, reward_shift, q_divergence_bound
        self.policy_kwargs = _diffusion_policy_kwargs(
            self.policy_kwargs, weight_decay, n_diffusion_steps=n_diffusion_steps, schedule=schedule,
            n_action_candidates=n_action_candidates, candidate_selection=candidate_selection,
            selection_temperature=selection_temperature, action_noise_scale=action_noise_scale,
            act_with_ema=act_with_ema, critic_layer_norm=critic_layer_norm,
        )  # fmt: skip
        # Resolved from the dataset by set_dataset(); saved with the model.
        self.reward_scale_: float = float(reward_scale) if reward_scale != "auto" else 1.0
        self.q_bound_: float = float(q_divergence_bound) if q_divergence_bound is not None else math.inf
        self.data_stats_set_ = False
        self.dataset: OfflineData | None = None

        if _init_setup_model:
            self._setup_model()
            if dataset is not None:
                self.set_dataset(dataset)

    @classmethod
    def check_arguments(cls, **values: Any) -> None:
        """:attr:`choices`, ``reward_scale`` (``"auto"`` or a number) and the late variants' noise level."""
        super().check_arguments(**values)
        reward_scale = values.get("reward_scale", "auto")
        if not (reward_scale == "auto" or (isinstance(reward_scale, (int, float)) and not isinstance(reward_scale, bool))):
            raise ValueError(f"reward_scale must be 'auto' or a number, got {reward_scale!r}")
        if {"q_guidance", "late_fraction", "n_diffusion_steps"} <= set(values):
            check_late_level(values["q_guidance"], values["late_fraction"], values["n_diffusion_steps"])

    # -- setup ----------------------------------------------------------------------------------
    def _setup_lr_schedule(self) -> None:
        self.lr_schedule = make_lr_schedule(self.learning_rate, self.lr_decay)
        critic_lr = self.learning_rate if self.critic_learning_rate is None else self.critic_learning_rate
        self.critic_lr_schedule = make_lr_schedule(critic_lr, self.lr_decay)

    def _setup_model(self) -> None:
        # Not OffPolicyAlgorithm._setup_model: it allocates a replay buffer; ours is the dataset's.
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            critic_lr_schedule=self.critic_lr_schedule,
            **self.policy_kwargs,
        )
        self.policy = self.policy.to(self.device)
        self._convert_train_freq()
        self._create_aliases()
        n_steps, level0_is_clean = self.policy.n_diffusion_steps, self.diffusion.level0_is_clean
        self.late_level, self.late_stop_at_level0 = late_chain(
            self.late_fraction, n_steps, self.late_final_step, level0_is_clean
        )
        #: whether train() trains the critics: for the Q term, or to pick among candidate actions
        self.trains_critic = self.q_guidance != "none" or self.policy.n_action_candidates > 1

    @property
    def train_critic(self) -> bool:
        """Deprecated name of :attr:`trains_critic` (beside the method ``train()``)."""
        return self.trains_critic

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.ema_actor = self.policy.ema_actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target
        self.diffusion = self.policy.diffusion

    def set_dataset(self, dataset: OfflineData | None) -> None:
        """Attach the data to learn from; set the observation statistics and the reward scale from it."""
        super().set_dataset(dataset)
        if dataset is None:
            return
        if self.normalize_observations:
            self.policy.set_obs_stats(dataset.obs_mean, dataset.obs_std)
        if self.reward_scale == "auto":
            self.reward_scale_ = dataset.return_span_scale(1000.0)
        if self.q_divergence_bound is None:
            self.q_bound_ = default_q_bound(dataset.rewards, self.reward_scale_, self.reward_shift, self.gamma)
        self.data_stats_set_ = True

    # -- one gradient step, in the paper's order --------------------------------------------------
    def _q_guided_action(self, s: th.Tensor, a: th.Tensor) -> th.Tensor:
        """x0 for L_q, with gradients through the denoiser (see the class docstring)."""
        if self.q_guidance == "full":
            return self.diffusion.sample(self.actor, s)
        n = self.late_level
        x_n = self.diffusion.q_sample(a, n, th.randn_like(a))
        if self.q_guidance == "late":
            return self.diffusion.denoise_from(self.actor, x_n, n, s, stop_at_level0=self.late_stop_at_level0)
        # late_as_published: the DQS code's warm start runs its sampler on levels [0, 0, .., n - 1]:
        # the one real step takes x_n with label n - 1; the step from level 0 to 0 is a no-op.
        return self.diffusion.p_step(self.actor, x_n, n - 1, s).clamp(-1.0, 1.0)

    def _progress_remaining(self, step_in_call: int) -> float:
        if self._total_timesteps > 0:
            return 1.0 - (self.num_timesteps + step_in_call) / self._total_timesteps
        return self._current_progress_remaining

    def _set_learning_rates(self, step_in_call: int) -> None:
        # SB3 updates learning rates once per train() call; the cosine decay is per gradient step.
        progress = self._progress_remaining(step_in_call)
        update_learning_rate(self.actor.optimizer, self.lr_schedule(progress))
        update_learning_rate(self.critic.optimizer, self.critic_lr_schedule(progress))

    def _next_q(self, s_next: th.Tensor, action_dim: int) -> th.Tensor:
        """min_i Q'_i(s', a') with a' drawn by the EMA denoiser (full chain); with ``max_q_backup``, the max over
        ``n_backup_samples`` draws per critic before the min over critics."""
        if not self.max_q_backup:
            return self.critic_target.q_min(s_next, self.diffusion.sample(self.ema_actor, s_next))
        k = self.n_backup_samples
        a_next = self.diffusion.sample(self.ema_actor, s_next, n_candidates=k).reshape(-1, action_dim)
        q_next = self.critic_target(s_next.repeat_interleave(k, dim=0), a_next)
        return q_next.view(-1, s_next.shape[0], k).amax(dim=2).amin(dim=0)[:, None]

    def _critic_step(
        self, s: th.Tensor, a: th.Tensor, r: th.Tensor, s_next: th.Tensor, dones: th.Tensor,
        params: list[nn.Parameter], max_norm: float,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:  # fmt: skip
        """Steps 1-2: the target y, the loss sum_i ||Q_i(s, a) - y||^2 and its Adam step; (loss, grad norm, Q(s, a))."""
        with th.no_grad():
            y = r + (1.0 - dones) * self.gamma * self._next_q(s_next, a.shape[1])
        q = self.critic(s, a)
        critic_loss = (q - y).pow(2).mean(dim=(1, 2)).sum()
        self.critic.optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(params, max_norm)
        self.critic.optimizer.step()
        return critic_loss, grad_norm, q.detach()

    def _actor_step(
        self, s: th.Tensor, a: th.Tensor, params: list[nn.Parameter], max_norm: float
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Steps 3-5: L_bc, L_q and the AdamW step on L_bc + eta * L_q; (L_bc, L_q (0 without a Q term), grad norm)."""
        # 3. Behaviour cloning: the noise-prediction loss on dataset actions.
        bc_loss = self.diffusion.bc_loss(self.actor, a, s)
        actor_loss, q_loss = bc_loss, th.zeros_like(bc_loss.detach())
        if self.q_guidance != "none":
            # 4. Q-guided term, normalised by the other critic's |Q| (random order each step).
            x0 = self._q_guided_action(s, a)
            self.critic.requires_grad_(False)  # gradients to x0 only, not to the critic weights
            q_new = self.critic(s, x0)
            self.critic.requires_grad_(True)
            swap = np.random.random() >= 0.5  # the critic order (i, j) of L_q, random each step
            # 5. Actor loss.
            actor_loss, q_loss = dqs_actor_loss(bc_loss, q_new, self.eta, swap)
        self.actor.optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(params, max_norm)
        self.actor.optimizer.step()
        return bc_loss, q_loss, grad_norm

    def _update_copies(self, step: int, actor_params: list[nn.Parameter], critic_params: list[nn.Parameter]) -> None:
        """Step 6: the EMA denoiser, then the critic targets."""
        if step % self.ema_interval == 0 and step >= self.ema_start:
            th._foreach_lerp_(list(self.ema_actor.parameters()), actor_params, 1.0 - self.ema_decay)
        if not self.trains_critic:
            return
        if self.target_update == "polyak":
            th._foreach_lerp_(list(self.critic_target.parameters()), critic_params, self.tau)
        elif step % self.ema_interval == 0:
            # The DQS code's update, as written: Q' <- 0.995 Q + 0.005 Q'.
            th._foreach_lerp_(list(self.critic_target.parameters()), critic_params, 0.995)

    def _check_ready(self) -> None:
        if not self.data_stats_set_ and (self.normalize_observations or self.reward_scale == "auto"):
            raise RuntimeError(
                "DQS needs the dataset's observation statistics and reward scale: pass dataset= to the "
                "constructor, call model.set_dataset(data), or use model.learn(...)."
            )
        assert self.replay_buffer is not None, "No data: call model.learn() or sb3_latent.train_offline()"

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """``gradient_steps`` updates 1-6 of the class docstring, each on ``batch_size`` sampled transitions."""
        self._check_ready()
        self.policy.set_training_mode(True)
        normalize = self.policy.obs_normalizer
        max_norm = self.grad_norm if self.grad_norm is not None and self.grad_norm > 0 else math.inf
        critic_params, actor_params = list(self.critic.parameters()), list(self.actor.parameters())
        # Sums over the call, kept on the device: one host sync per train() call, not per step.
        sums = th.zeros(6, device=self.device)
        zero = max_abs_q = th.zeros((), device=self.device)

        for step_in_call in range(gradient_steps):
            self._set_learning_rates(step_in_call)
            batch = self.replay_buffer.sample(batch_size)
            s, s_next = normalize(batch.observations), normalize(batch.next_observations)
            a = batch.actions
            r = batch.rewards * self.reward_scale_ + self.reward_shift

            critic_loss = critic_grad_norm = q_mean = zero
            if self.trains_critic:
                dones = batch.dones
                critic_loss, critic_grad_norm, q = self._critic_step(s, a, r, s_next, dones, critic_params, max_norm)
                q_mean, max_abs_q = q.mean(), th.maximum(max_abs_q, q.abs().amax())
            bc_loss, q_loss, actor_grad_norm = self._actor_step(s, a, actor_params, max_norm)
            self._update_copies(self._n_updates, actor_params, critic_params)

            with th.no_grad():
                sums += th.stack([bc_loss, critic_loss, q_loss, q_mean, actor_grad_norm, critic_grad_norm])
            self._n_updates += 1

        means = (sums / max(gradient_steps, 1)).tolist()
        max_q = float(max_abs_q)
        lr = self.actor.optimizer.param_groups[0]["lr"]
        record_train_means(self.logger, means, max_q, self.trains_critic, self.q_guidance, lr, self._n_updates)
        if self.trains_critic:
            check_critic(means[1], max_q, self.q_bound_, self._n_updates)

    # -- saving -----------------------------------------------------------------------------------
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "actor", "ema_actor", "critic", "critic_target", "diffusion"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "actor.optimizer", "critic.optimizer"], []


class DiffusionQL(DQS):
    """Diffusion-QL (Wang, Hunt, Zhou, ICLR 2023, https://arxiv.org/abs/2208.06193) as a :class:`DQS` preset.

    Differs from DQS's defaults in: ``q_guidance="full"`` (backprop through the whole chain
    from noise), ``schedule="vp"``, plain Mish critics (``critic_layer_norm=False``), Polyak
    targets, Adam for the denoiser (``weight_decay=0``), initial acting noise 1, and, as its
    reference code runs: a constant learning rate (``lr_decay=None``: its ``--lr_decay`` is off by
    default, and when on it stepped a no-op schedule) and acting with the online denoiser
    (``act_with_ema=False``: its EMA copy only draws the critic target's a'). Every :class:`DQS`
    argument can still be passed.
    """

    def __init__(
        self,
        *args: Any,
        q_guidance: str = "full",
        schedule: str = "vp",
        critic_layer_norm: bool = False,
        target_update: str | None = "polyak",
        weight_decay: float = 0.0,
        action_noise_scale: float = 1.0,
        lr_decay: str | None = None,
        act_with_ema: bool = False,
        **kwargs: Any,
    ):
        super().__init__(
            *args,
            q_guidance=q_guidance,
            schedule=schedule,
            critic_layer_norm=critic_layer_norm,
            target_update=target_update,
            weight_decay=weight_decay,
            action_noise_scale=action_noise_scale,
            lr_decay=lr_decay,
            act_with_ema=act_with_ema,
            **kwargs,
        )


class DiffusionBC(DQS):
    """Diffusion-BC (DQS Table 3 ablation, eta = 0) as a :class:`DQS` preset: only the noise-prediction loss.

    ``q_guidance="none"`` and one action per observation (``n_action_candidates=1``), so no critic
    is trained. With ``n_action_candidates > 1`` the critics are trained (on the behaviour
    policy's samples) and pick among the candidates.
    """

    def __init__(self, *args: Any, q_guidance: str = "none", n_action_candidates: int = 1, **kwargs: Any):
        super().__init__(*args, q_guidance=q_guidance, n_action_candidates=n_action_candidates, **kwargs)
