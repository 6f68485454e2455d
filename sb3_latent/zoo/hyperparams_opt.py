"""The search space of ``sb3-latent train --optimize``, one sampler per algorithm (as rl-zoo3's ``hyperparams_opt.py``).

A sampler takes the Optuna trial and the run's config entry (``zoo_configs/ALGO.yml`` merged with
``--hyperparams`` and ``--n-timesteps``) and returns the keys it sets, as ``--hyperparams`` would give them:
each key is one of the algorithm's own (``zoo_configs/ALGO.yml``), so the best trial's values paste into
that file. Trial parameters that are not config values map to one: ``cvae_hidden_sizes`` is drawn by name
(``"256-256"``), ``cvae_n_timesteps`` as a factor of the run's ``n_timesteps`` (the CVAE stage scales with
the budget being tuned), ``actor_lr_scale`` goes into ``policy_kwargs``.

    from sb3_latent.zoo.hyperparams_opt import HYPERPARAMS_SAMPLER
    HYPERPARAMS_SAMPLER["iql"](trial, config)   # {"expectile": 0.83, "temperature": 4.2, "learning_rate": ...}
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sb3_latent.zoo.config import ConfigError

#: ``cvae_hidden_sizes`` choices: d3rlpy's medium-replay VAE, a middle one, the reference code's
CVAE_SIZES = {"128-128": [128, 128], "256-256": [256, 256], "750-750": [750, 750]}

Sampler = Callable[[Any, dict[str, Any]], dict[str, Any]]


def _policy_kwargs(config: dict[str, Any], **updates: Any) -> dict[str, Any]:
    """The entry's ``policy_kwargs`` (a ``dict(...)`` string or a mapping) with ``updates`` set."""
    from sb3_latent.zoo.config import parse_value

    base = config.get("policy_kwargs") or {}
    base = parse_value("policy_kwargs", base) if isinstance(base, str) else dict(base)
    return {**base, **updates}


def sample_plas_params(trial: Any, config: dict[str, Any]) -> dict[str, Any]:
    """PLAS: the CVAE's size, stage length and learning rate, the latent box, the TD3 stage's learning rates."""
    n_timesteps = int(float(config.get("n_timesteps", 0)))
    size = trial.suggest_categorical("cvae_hidden_sizes", list(CVAE_SIZES))
    factor = trial.suggest_categorical("cvae_n_timesteps_factor", [0.25, 0.5, 1.0, 2.0])
    return {
        "cvae_hidden_sizes": CVAE_SIZES[size],
        "cvae_n_timesteps": max(1, round(factor * n_timesteps)),
        "cvae_learning_rate": trial.suggest_float("cvae_learning_rate", 3e-5, 1e-3, log=True),
        "max_latent_action": trial.suggest_float("max_latent_action", 0.5, 3.0),
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 3e-3, log=True),  # the critic's
        "policy_kwargs": _policy_kwargs(
            config, actor_lr_scale=trial.suggest_categorical("actor_lr_scale", [0.03, 0.1, 0.3, 1.0])
        ),
    }


def sample_plas_p_params(trial: Any, config: dict[str, Any]) -> dict[str, Any]:
    """PLAS+P: PLAS's space and the perturbation bound ``phi``."""
    return {**sample_plas_params(trial, config), "phi": trial.suggest_float("phi", 0.01, 0.5, log=True)}


def sample_dqs_params(trial: Any, config: dict[str, Any]) -> dict[str, Any]:
    """DQS and Diffusion-QL: the Q weight ``eta``, the denoising steps T, the action candidates N, the learning rate."""
    return {
        "eta": trial.suggest_float("eta", 0.05, 5.0, log=True),
        "n_diffusion_steps": trial.suggest_categorical("n_diffusion_steps", [2, 5, 10]),
        "n_action_candidates": trial.suggest_categorical("n_action_candidates", [10, 25, 50]),
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True),
    }


def sample_diffusion_bc_params(trial: Any, config: dict[str, Any]) -> dict[str, Any]:
    """Diffusion-BC (no Q term): the denoising steps T and the learning rate."""
    return {
        "n_diffusion_steps": trial.suggest_categorical("n_diffusion_steps", [2, 5, 10]),
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True),
    }


def sample_td3bc_params(trial: Any, config: dict[str, Any]) -> dict[str, Any]:
    """TD3+BC: ``alpha`` (the paper's 2.5 inside the range) and the learning rate."""
    return {
        "alpha": trial.suggest_float("alpha", 0.5, 10.0, log=True),
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True),
    }


def sample_iql_params(trial: Any, config: dict[str, Any]) -> dict[str, Any]:
    """IQL: the ``expectile`` of V, the AWR ``temperature`` and the learning rate."""
    return {
        "expectile": trial.suggest_float("expectile", 0.5, 0.95),
        "temperature": trial.suggest_float("temperature", 0.5, 10.0, log=True),
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True),
    }


def sample_learning_rate(trial: Any, config: dict[str, Any]) -> dict[str, Any]:
    """BC and offline TD3: the learning rate and the batch size."""
    return {
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 3e-3, log=True),
        "batch_size": trial.suggest_categorical("batch_size", [64, 128, 256]),
    }


HYPERPARAMS_SAMPLER: dict[str, Sampler] = {
    "plas": sample_plas_params,
    "plas_p": sample_plas_p_params,
    "dqs": sample_dqs_params,
    "diffusion_ql": sample_dqs_params,
    "diffusion_bc": sample_diffusion_bc_params,
    "td3bc": sample_td3bc_params,
    "iql": sample_iql_params,
    "bc": sample_learning_rate,
    "td3": sample_learning_rate,
}


def get_sampler(algo: str) -> Sampler:
    """The sampler of ``algo``; a :class:`ConfigError` naming those there are otherwise."""
    try:
        return HYPERPARAMS_SAMPLER[algo]
    except KeyError:
        raise ConfigError(
            f"--optimize: no search space for {algo} (there is one for {', '.join(HYPERPARAMS_SAMPLER)}); "
            "add a sampler to sb3_latent/zoo/hyperparams_opt.py."
        ) from None
