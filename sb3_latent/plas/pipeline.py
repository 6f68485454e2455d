"""PLAS on a dataset in one call: the CVAE (trained or reused), the latent env, the TD3 and its buffer.

    setup = make_plas(data, variant="stock")
    sb3_latent.train_offline(setup.model, setup.buffer, 100_000, eval_env=setup.env)

``variant`` picks the TD3 that acts in the CVAE's latent space:

- ``"stock"``: SB3's own ``TD3`` with :class:`LatentTD3Policy`, whose critic judges the decoded
  action ``Q(s, D(s, z))`` (the default; benchmarks/README.md compares the two on the suite);
- ``"reference"``: :class:`~sb3_latent.plas.PLAS`, the paper's update exactly;
- ``"latent_critic"``: stock ``TD3`` with a plain latent critic ``Q(s, z)``.

``phi > 0`` is PLAS+P (a residual of at most ``phi`` on the decoded action).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
from stable_baselines3 import TD3
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.utils import get_device

from sb3_latent.atomic import atomic_copy
from sb3_latent.data import OfflineData
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.offline import OFFLINE_DEFAULTS
from sb3_latent.plas.agent import CVAE_FILE
from sb3_latent.plas.buffers import LatentReplayBuffer
from sb3_latent.plas.cache import cached_cvae, cvae_settings, default_cache_dir
from sb3_latent.plas.diagnostics import attach_latent_diagnostics
from sb3_latent.plas.plas import PLAS
from sb3_latent.plas.policies import LatentTD3Policy
from sb3_latent.plas.wrapper import LatentActionWrapper

VARIANTS = ("reference", "stock", "latent_critic")
#: the TD3 stage's settings in the reference code (Wenxuan-Zhou/PLAS, ``algos.py``), also for stock TD3;
#: LatentTD3Policy's actor learns at 0.1 times learning_rate (critic 1e-3, actor 1e-4)
TD3_DEFAULTS: dict[str, Any] = {"learning_rate": 1e-3, "batch_size": 100, "policy_delay": 1, "target_policy_noise": 0.0}


class PLASSetup(NamedTuple):
    """What :func:`make_plas` builds; ``info`` says where the CVAE came from (``cvae_cached``, ``cvae_path``...)."""

    model: OffPolicyAlgorithm
    env: LatentActionWrapper
    buffer: LatentReplayBuffer
    info: dict[str, Any]


def plas_class(variant: str) -> type[OffPolicyAlgorithm]:
    """The SB3 algorithm class of a PLAS ``variant``."""
    if variant not in VARIANTS:
        raise ValueError(f"PLAS variant must be one of {', '.join(VARIANTS)}, got {variant!r}.")
    return PLAS if variant == "reference" else TD3


def make_plas(
    data: OfflineData,
    variant: str = "stock",
    phi: float = 0.0,
    cvae: str | Path | ConditionalVAE | None = None,
    cache_dir: str | Path | None = None,
    cvae_kwargs: dict[str, Any] | None = None,
    max_latent_action: float = 2.0,
    normalize_observations: bool = True,
    env: gym.Env | None = None,
    cvae_dir: str | Path | None = None,
    seed: int | None = None,
    device: str = "auto",
    verbose: int = 0,
    progress_bar: bool = False,
    **td3_kwargs: Any,
) -> PLASSetup:
    """Build PLAS for ``data``, untrained: train it with ``train_offline(setup.model, setup.buffer, n)``.

    :param data: The dataset (its rewards as the critic should see them: scale them first with
        ``data.with_rewards``).
    :param variant: ``"stock"``, ``"reference"`` or ``"latent_critic"`` (module docstring).
    :param phi: PLAS+P residual bound in scaled action units; 0 is plain PLAS.
    :param cvae: A trained CVAE (file or module) to use; None trains one with ``cvae_kwargs``
        (``train_cvae``'s arguments) or reuses the one cached for the same data and settings.
    :param cache_dir: Folder of the CVAE cache (default ``$SB3_LATENT_CVAE_CACHE`` or
        ``~/.cache/sb3-latent/cvae``).
    :param cvae_kwargs: ``n_steps``, ``batch_size``, ``learning_rate``, ``hidden_sizes``,
        ``latent_dim``, ``kl_weight``, ``seed`` (defaults: the reference code's, 500k steps).
        ``normalize_observations`` comes from this function's argument.
    :param max_latent_action: Bound of the latent box (2.0 in the reference code).
    :param normalize_observations: z-score observations with the dataset's statistics, in the CVAE
        and in the TD3's networks (saved with both).
    :param env: The raw env the agent acts in (default ``data.make_env()``); only its spaces are
        used while training.
    :param cvae_dir: When given, the CVAE file is copied to ``cvae_dir/cvae.safetensors`` and the
        model refers to that copy (a run folder that survives clearing the cache).
    :param td3_kwargs: Arguments of ``TD3`` / ``PLAS`` (``batch_size``, ``learning_rate``,
        ``policy_kwargs`` such as ``net_arch``...); unset ones take :data:`TD3_DEFAULTS` (the
        reference code's), then SB3's.
    """
    cls = plas_class(variant)
    info: dict[str, Any] = {}
    if cvae is None:
        settings = cvae_settings(**(cvae_kwargs or {}), normalize_observations=normalize_observations)
        cvae, info = cached_cvae(
            data, settings, cache_dir or default_cache_dir(), get_device(device), progress_bar, verbose
        )
    elif cvae_kwargs:
        raise ValueError("cvae_kwargs configure a CVAE to train; a trained cvae was given as well.")
    if cvae_dir is not None:
        if isinstance(cvae, ConditionalVAE):
            raise ValueError("cvae_dir copies a CVAE file: pass cvae as a path (or None).")
        cvae = atomic_copy(cvae, Path(cvae_dir) / CVAE_FILE)
    wrapped = LatentActionWrapper(
        data.make_env() if env is None else env, cvae, max_latent_action=max_latent_action, phi=phi
    )
    warn_on_cvae(wrapped.cvae, data, max_latent_action)

    policy_kwargs = wrapped.policy_kwargs(**dict(td3_kwargs.pop("policy_kwargs", None) or {}))
    if variant == "latent_critic":
        policy_kwargs["critic_input"] = "latent"
    if normalize_observations:
        policy_kwargs = data.normalization_policy_kwargs(**policy_kwargs)
    policy = td3_kwargs.pop("policy", LatentTD3Policy)
    if policy in ("LatentTD3Policy", "MlpPolicy"):
        policy = LatentTD3Policy  # stock TD3 knows no alias for it
    # nothing dataset-sized is allocated (buffer_size 1): the latent buffer replaces it
    td3_kwargs = {**TD3_DEFAULTS, **OFFLINE_DEFAULTS, **td3_kwargs}
    model = cls(
        policy, wrapped, seed=seed, device=device, verbose=verbose, policy_kwargs=policy_kwargs, **td3_kwargs
    )
    attach_latent_diagnostics(model)
    return PLASSetup(model, wrapped, wrapped.latent_buffer(data, device=model.device), info)


def warn_on_cvae(cvae: ConditionalVAE, data: OfflineData, max_latent_action: float) -> str | None:
    """Print one line to stderr when ``cvae`` fails the CVAE report's thresholds (``cvae_warning``)."""
    from sb3_latent.analysis.cvae_report import cvae_warning, data_report

    if len(data) < 4:
        return None
    # a quick report (about 0.1 s): the thresholds read medians and shares, stable at this size
    report = data_report(cvae, data, max_latent_action, n_samples=5_000, n_states=256, n_draws=16)
    message = cvae_warning(report)
    if message is not None:
        print(f"Warning: {message}", file=sys.stderr)
    return message


def load_plas(
    path: str | Path,
    env: gym.Env,
    cvae: str | Path,
    variant: str = "stock",
    max_latent_action: float = 2.0,
    phi: float = 0.0,
    device: str = "auto",
) -> tuple[OffPolicyAlgorithm, LatentActionWrapper]:
    """A saved PLAS model (zip) back in its latent env: ``env`` wrapped with the CVAE file ``cvae``."""
    from sb3_latent.plas.agent import load_latent_model

    wrapped = LatentActionWrapper(env, cvae, max_latent_action=max_latent_action, phi=phi)
    model = load_latent_model(plas_class(variant), path, cvae, env=wrapped, device=device)
    return attach_latent_diagnostics(model), wrapped
