"""Every off-policy signal of a model on a validation split: FQE, and the cheap ones beside it.

- ``fqe_value`` / ``fqe_return`` / ``fqe_normalized_score``: :mod:`sb3_latent.ope.fitted_q` at the
  held-out episodes' initial states, env reward units (discounted value, undiscounted return over
  the time limit, its normalized score).
- ``td_error``: root mean squared TD error of the algorithm's own critic on the held-out
  transitions, ``Q_j(s, a) - (r + gamma * (1 - terminated) * min_j Q'_j(s', pi(s')))`` over every
  critic j, in the critic's reward units (rewards as the critic learned them).
- ``q_initial``: the critic's mean ``min_j Q_j(s0, pi(s0))`` over the held-out initial states, in
  the critic's units; ``q_initial_env`` is it in env units by the infinite-horizon rule
  ``(Q - shift / (1 - gamma)) / scale`` (exact without a reward shift or without terminations).
- ``action_distance``: mean L2 distance between ``pi(s)`` and the dataset's action, both scaled to
  [-1, 1], over the held-out transitions.

A model without a critic (BC, Diffusion-BC) has NaN critic signals. Critic values come from
:func:`sb3_latent.ope.critics.critic_values`, which knows every algorithm's critic (PLAS's
takes latents and decodes them inside).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_latent.data import OfflineData
from sb3_latent.ope.critics import NoCriticError, critic_values, require_critic, reward_units
from sb3_latent.ope.fitted_q import FQE
from sb3_latent.ope.policies import ModelPolicy, PolicyFn, policy_fn_of

#: signal -> whether higher is better (for picking the OPE-best model)
SIGNALS: dict[str, bool] = {
    "fqe_value": True,
    "fqe_return": True,
    "fqe_normalized_score": True,
    "td_error": False,
    "q_initial": True,
    "q_initial_env": True,
    "action_distance": False,
}


def initial_observations(data: OfflineData) -> np.ndarray:
    """The first observation of every episode, (n_episodes, obs_dim)."""
    return data.observations[data.episode_starts]


def critic_reward_units(model: Any, data: OfflineData) -> tuple[float, float]:
    """(scale, shift) with critic rewards ``= r_env * scale + shift`` for a model trained on ``data``'s rewards.

    ``data`` records its own change of units (``with_rewards``); DQS and its presets rescale the
    rewards they are given once more inside their update (:func:`reward_units`).
    """
    inner_scale, inner_shift = reward_units(model)
    return inner_scale * data.reward_scale, inner_scale * data.reward_shift + inner_shift


def action_distance(policy_fn: PolicyFn, data: OfflineData) -> float:
    """Mean ``||scale(pi(s)) - scale(a)||_2`` over ``data``'s transitions, actions scaled to [-1, 1]."""
    from sb3_latent.data.spaces import scale_action

    pi = scale_action(data.action_space, np.asarray(policy_fn(data.observations), dtype=np.float64))
    return float(np.linalg.norm(pi - data.scaled_actions(), axis=1).mean())


def critic_signals(model: Any, policy: ModelPolicy, data: OfflineData) -> dict[str, float]:
    """``td_error``, ``q_initial`` and ``q_initial_env`` of the model's own critic on ``data`` (NaN without a critic)."""
    try:
        require_critic(model)
    except NoCriticError:
        return dict.fromkeys(("td_error", "q_initial", "q_initial_env"), float("nan"))
    gamma = float(model.gamma)
    inner_scale, inner_shift = reward_units(model)
    rewards = data.rewards.astype(np.float64) * inner_scale + inner_shift  # the critic's units
    q = critic_values(model, data.observations, policy.dataset_actions(data))  # (n_critics, N)
    next_actions = policy.model_actions(data.next_observations)
    q_next = critic_values(model, data.next_observations, next_actions, target=True).min(axis=0)
    y = rewards + gamma * (1.0 - data.terminations) * q_next
    obs0 = initial_observations(data)
    q0 = float(critic_values(model, obs0, policy.model_actions(obs0)).min(axis=0).mean())
    scale, shift = critic_reward_units(model, data)
    return {
        "td_error": float(np.sqrt(np.mean((q - y) ** 2))),
        "q_initial": q0,
        "q_initial_env": (q0 - shift / (1.0 - gamma)) / scale,
    }


class OffPolicyEvaluator:
    """All signals of models on one validation split; FQE's critic is kept between calls (warm start).

    :param validation: held-out episodes (rewards in the units the evaluated models trained on).
    :param fqe_data: transitions FQE fits on (the training split or the whole dataset); default ``validation``.
    :param fqe_steps: FQE gradient steps per evaluation.
    :param fqe_initial_steps: FQE steps of the first evaluation, which starts from scratch (default ``fqe_steps``).
    :param warm_start: keep FQE's critic from one evaluation to the next (the previous policy's Q
        is close to the next one's when the policies are successive checkpoints); False refits each time.
    :param gamma: FQE's discount; default the model's ``gamma``.
    :param fqe_kwargs: other :class:`~sb3_latent.ope.FQE` arguments (``net_arch``, ``batch_size``, ``seed``...).
    :param device: FQE's device; ``"auto"``: the model's.
    """

    def __init__(
        self,
        validation: OfflineData,
        fqe_data: OfflineData | None = None,
        fqe_steps: int = 2_000,
        fqe_initial_steps: int | None = None,
        warm_start: bool = True,
        gamma: float | None = None,
        fqe_kwargs: dict[str, Any] | None = None,
        device: str = "auto",
    ):
        if fqe_steps < 0 or (fqe_initial_steps is not None and fqe_initial_steps < 0):
            raise ValueError(f"FQE steps must be >= 0, got {fqe_steps} / {fqe_initial_steps}.")
        self.validation, self.fqe_data = validation, fqe_data if fqe_data is not None else validation
        self.fqe_steps, self.warm_start, self.gamma, self.device = int(fqe_steps), warm_start, gamma, device
        self.fqe_initial_steps = self.fqe_steps if fqe_initial_steps is None else int(fqe_initial_steps)
        self.fqe_kwargs = dict(fqe_kwargs or {})
        self.fqe: FQE | None = None

    def evaluate(self, model: Any, env: Any = None, policy_fn: PolicyFn | None = None) -> dict[str, float]:
        """Every signal of ``model`` (see the module docstring), plus ``fqe_loss`` and ``fqe_steps`` (FQE's total).

        :param env: the env the model acts in (PLAS: its ``LatentActionWrapper``); default the model's.
        :param policy_fn: the policy FQE and the action distance judge; default ``policy_fn_of(model, env)``.
        """
        policy = policy_fn_of(model, env)
        fn = policy if policy_fn is None else policy_fn
        steps = self.fqe_steps
        if self.fqe is None or not self.warm_start:
            device = getattr(model, "device", "auto") if self.device == "auto" else self.device
            gamma = float(self.gamma if self.gamma is not None else getattr(model, "gamma", 0.99))
            self.fqe = FQE(self.fqe_data, gamma=gamma, device=device, **self.fqe_kwargs)
            steps = self.fqe_initial_steps
        self.fqe.set_policy(fn, initial_observations(self.validation))
        self.fqe.train(steps)
        result = self.fqe.estimate()
        return {
            "fqe_value": result.value,
            "fqe_return": result.episode_return,
            "fqe_normalized_score": float("nan") if result.normalized_score is None else result.normalized_score,
            **critic_signals(model, policy, self.validation),
            "action_distance": action_distance(fn, self.validation),
            "fqe_loss": result.loss,
            "fqe_steps": float(result.n_steps),
        }
