"""Off-policy evaluation (OPE): judge and select offline-trained models without a single rollout.

- :func:`split_episodes`: a seeded training / validation split by whole episodes, whose ``info``
  (``validation_episodes``, ``fraction``, ``seed``) is recorded in a run folder (:func:`write_split`,
  ``ope_split.json``) and read back (:func:`read_split`).
- :func:`fqe` / :func:`fqe_batched` / :class:`FQE`: Fitted Q Evaluation (Le, Voloshin and Yue 2019)
  of policies on logged transitions, many at once in one batched network, with a budget set by
  gamma and an early stop; the discounted value of the held-out episodes' initial states with a
  95% interval (episode bootstrap), in env reward units, and its convergence curve.
- :func:`policy_fn_of`: a model (SB3, PLAS in its latent wrapper, ``PLASAgent``) as a function of
  observation batches returning env actions (``stochastic`` ones are averaged over draws).
- :class:`OffPolicyEvaluator`: FQE plus the cheap signals (the model critic's TD error and initial
  Q on the validation split, the distance of its actions to the dataset's), every FQE fit from the same start.
- :func:`critic_values` / :func:`reward_units`: a model's own critic, Q(s, a) in the units it learned.
- :class:`OffPolicyEvalCallback`: the same during training (``ope/*`` in the SB3 logger,
  ``ope.npz`` / ``ope.json``, the OPE-best model). ``sb3-latent analyze ope`` judges finished runs.
- :mod:`~sb3_latent.ope.validation`: selection checked against the truth (Spearman, regret@k, exact
  uniform regret, bootstrap intervals, seeded rollouts), what ``benchmarks/bench_ope.py`` reports.

    train, validation, info = split_episodes(data, fraction=0.1, seed=0)
    result = fqe(policy_fn_of(model), data, gamma=0.99, eval_data=validation)
    print(result.value, result.value_low, result.value_high, result.converged)
"""

from __future__ import annotations

from sb3_latent._lazy import lazy_getattr

_MODULES = {
    "split": ["SPLIT_FILE", "episode_subset", "read_split", "split_episodes", "write_split"],
    "fitted_q": [
        "AGGREGATES", "FQE", "BatchedLinear", "FQECritic", "FQEResult", "default_n_target_updates", "fqe", "fqe_batched",
        "measure_batched_speedup",
    ],
    "policies": ["ModelPolicy", "PolicyFn", "is_stochastic", "policy_fn_of"],
    "signals": [
        "SIGNALS", "OffPolicyEvaluator", "action_distance", "critic_reward_units", "critic_signals",
        "initial_observations",
    ],
    "callback": ["LOGGED", "OPE_BEST_MODEL", "OPE_JSON", "OPE_NPZ", "OffPolicyEvalCallback"],
    "critics": ["NoCriticError", "critic_values", "require_critic", "reward_units"],
    "validation": [
        "average_ranks", "bootstrap_indices", "interval", "mean_abs_error", "pearson", "regret_at_k", "seeded_rollouts",
        "spearman", "uniform_regret_at_k",
    ],
}  # fmt: skip

_LAZY = {name: module for module, names in _MODULES.items() for name in names}

__all__ = sorted(_LAZY)

__getattr__ = lazy_getattr(__name__, _LAZY)
