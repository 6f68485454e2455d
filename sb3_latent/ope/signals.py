"""Every off-policy signal of a model on a validation split: FQE, and the cheap ones beside it.

- ``fqe_value`` and its 95% interval ``fqe_value_low`` / ``fqe_value_high``: :mod:`sb3_latent.ope.fitted_q`'s
  discounted value at the held-out episodes' initial states, env reward units; ``fqe_converged``
  (1 or 0), ``fqe_steps`` and ``fqe_target_updates`` say how the fit ended.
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

from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_latent.data import OfflineData
from sb3_latent.ope.critics import NoCriticError, critic_values, require_critic, reward_units
from sb3_latent.ope.fitted_q import FQE, FQEResult
from sb3_latent.ope.policies import ModelPolicy, PolicyFn, policy_fn_of

#: signal -> whether higher is better (for picking the OPE-best model)
SIGNALS: dict[str, bool] = {
    "fqe_value": True,
    "fqe_value_low": True,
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
    """All signals of models on one validation split; every FQE fit starts from the same state.

    One :class:`~sb3_latent.ope.FQE` holds the fitted data and the shared start (the behaviour's
    Monte-Carlo fit, computed once); each model, or each batch of models (:meth:`evaluate_many`,
    one batched network), gets the same budget from it: no warm start from an earlier model.

    :param validation: held-out episodes (rewards in the units the evaluated models trained on).
    :param fqe_data: transitions FQE fits on (the training split or the whole dataset); default ``validation``.
    :param fqe_steps: FQE's budget in gradient steps (a cap); None: its default from gamma
        (:func:`~sb3_latent.ope.fitted_q.default_n_target_updates`), with the early stop.
    :param gamma: FQE's discount; default the model's ``gamma``.
    :param fqe_kwargs: other :class:`~sb3_latent.ope.FQE` arguments (``net_arch``, ``n_critics``, ``seed``...).
    :param device: FQE's device; ``"auto"``: the model's.
    """

    def __init__(
        self,
        validation: OfflineData,
        fqe_data: OfflineData | None = None,
        fqe_steps: int | None = None,
        gamma: float | None = None,
        fqe_kwargs: dict[str, Any] | None = None,
        device: str = "auto",
    ):
        if fqe_steps is not None and fqe_steps < 0:
            raise ValueError(f"FQE steps must be >= 0, got {fqe_steps}.")
        self.validation, self.fqe_data = validation, fqe_data if fqe_data is not None else validation
        self.fqe_steps, self.gamma, self.device = fqe_steps, gamma, device
        self.fqe_kwargs = dict(fqe_kwargs or {})
        self.fqe: FQE | None = None
        #: the FQE results of the last call, one per model (their convergence curves)
        self.last_fqe: list[FQEResult] = []

    def _estimator(self, model: Any) -> FQE:
        device = getattr(model, "device", "auto") if self.device == "auto" else self.device
        gamma = float(self.gamma if self.gamma is not None else getattr(model, "gamma", 0.99))
        if self.fqe is None or self.fqe.gamma != gamma:
            self.fqe = FQE(self.fqe_data, gamma=gamma, n_steps=self.fqe_steps, device=device, **self.fqe_kwargs)
        return self.fqe

    def evaluate(self, model: Any, env: Any = None, policy_fn: PolicyFn | None = None) -> dict[str, float]:
        """Every signal of ``model`` (see the module docstring), plus ``fqe_loss``.

        :param env: the env the model acts in (PLAS: its ``LatentActionWrapper``); default the model's.
        :param policy_fn: the policy FQE and the action distance judge; default ``policy_fn_of(model, env)``.
        """
        return self.evaluate_many([(model, env)], None if policy_fn is None else [policy_fn])[0]

    def evaluate_many(
        self, models: Sequence[tuple[Any, Any]], policy_fns: Sequence[PolicyFn] | None = None
    ) -> list[dict[str, float]]:
        """:meth:`evaluate` of ``(model, env)`` pairs with one batched FQE fit (models of one gamma)."""
        if not models:
            return []
        policies = [policy_fn_of(model, env) for model, env in models]
        fns = list(policies if policy_fns is None else policy_fns)
        self.last_fqe = self._estimator(models[0][0]).fit(fns, initial_observations(self.validation))
        return [
            {
                "fqe_value": result.value,
                "fqe_value_low": result.value_low,
                "fqe_value_high": result.value_high,
                **critic_signals(model, policy, self.validation),
                "action_distance": action_distance(fn, self.validation),
                "fqe_loss": result.loss,
                "fqe_steps": float(result.n_steps),
                "fqe_target_updates": float(result.n_target_updates),
                "fqe_converged": float(result.converged),
            }
            for (model, _), policy, fn, result in zip(models, policies, fns, self.last_fqe, strict=True)
        ]
