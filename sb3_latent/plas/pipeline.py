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

import inspect
import os
import sys
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
from stable_baselines3 import TD3
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.utils import get_device

from sb3_latent.atomic import atomic_copy
from sb3_latent.data import OfflineData
from sb3_latent.data.spaces import flatten_env
from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.offline import OFFLINE_DEFAULTS
from sb3_latent.plas.agent import CVAE_FILE
from sb3_latent.plas.buffers import LatentReplayBuffer
from sb3_latent.plas.cache import cached_cvae, cvae_settings, default_cache_dir
from sb3_latent.plas.decoding import MAX_LATENT_ACTION
from sb3_latent.plas.diagnostics import attach_latent_diagnostics
from sb3_latent.plas.latent_box import data_latent_bound, is_auto, write_latent_box
from sb3_latent.plas.plas import PLAS
from sb3_latent.plas.policies import LatentTD3Policy
from sb3_latent.plas.wrapper import LatentActionWrapper, find_latent_wrapper

VARIANTS = ("reference", "stock", "latent_critic")
#: the TD3 stage's settings in the reference code (Wenxuan-Zhou/PLAS, ``algos.py``), read from
#: :class:`PLAS`'s signature, also for stock TD3; LatentTD3Policy's actor learns at 0.1 times
#: learning_rate (critic 1e-3, actor 1e-4)
TD3_DEFAULTS: dict[str, Any] = {
    name: inspect.signature(PLAS.__init__).parameters[name].default
    for name in ("learning_rate", "batch_size", "policy_delay", "target_policy_noise")
}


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


def latent_env(
    env: gym.Env,
    cvae: str | os.PathLike | ConditionalVAE,
    max_latent_action: float = MAX_LATENT_ACTION,
    phi: float = 0.0,
    device: str = "cpu",
) -> LatentActionWrapper:
    """``env`` acting in ``cvae``'s latent space: flattened (Dict observations, as the data layer
    stores them) then wrapped in :class:`LatentActionWrapper`."""
    return LatentActionWrapper(flatten_env(env), cvae, max_latent_action=max_latent_action, phi=phi, device=device)


def latent_policy_kwargs(env: LatentActionWrapper, **kwargs: Any) -> dict[str, Any]:
    """``policy_kwargs`` for :class:`LatentTD3Policy` acting in ``env`` (its CVAE file and ``phi``), then ``kwargs``."""
    if env.cvae_path is None:
        raise ValueError("the CVAE has no file: save it (ConditionalVAE.save) before building the policy")
    return {"cvae": env.cvae_path, "phi": env.phi, **kwargs}


def make_plas(
    data: OfflineData,
    variant: str = "stock",
    phi: float = 0.0,
    cvae: str | Path | ConditionalVAE | None = None,
    cache_dir: str | Path | None = None,
    cvae_kwargs: dict[str, Any] | None = None,
    max_latent_action: float | str = MAX_LATENT_ACTION,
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
    :param max_latent_action: Bound of the latent box (default 1.0; 2.0 in the reference code), or ``"auto"``: the
        bound holding 99 % of the data's encoder means (:func:`~sb3_latent.plas.latent_box.data_latent_bound`;
        recorded in ``cvae_dir/latent_box.json`` and in ``setup.info``).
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
    info["max_latent_action"] = max_latent_action = _resolve_box(max_latent_action, cvae, data, cvae_dir)
    wrapped = latent_env(data.make_env() if env is None else env, cvae, max_latent_action=max_latent_action, phi=phi)
    warn_on_cvae(wrapped.cvae, data, max_latent_action)

    policy_kwargs = latent_policy_kwargs(wrapped, **dict(td3_kwargs.pop("policy_kwargs", None) or {}))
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
    return PLASSetup(model, wrapped, LatentReplayBuffer.encode(data, wrapped.decoder, device=model.device), info)


def _resolve_box(
    max_latent_action: float | str, cvae: str | Path | ConditionalVAE, data: OfflineData, run_dir: str | Path | None
) -> float:
    """The latent box's bound: a number as given, ``"auto"`` read off the data (recorded in ``run_dir``)."""
    if not is_auto(max_latent_action):
        return float(max_latent_action)
    module = cvae if isinstance(cvae, ConditionalVAE) else ConditionalVAE.load(cvae)
    bound = data_latent_bound(module, data.observations, data.scaled_actions())
    if run_dir is not None:
        write_latent_box(run_dir, bound)
    return bound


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
    env: gym.Env | None,
    cvae: str | Path,
    variant: str = "stock",
    max_latent_action: float = MAX_LATENT_ACTION,
    phi: float = 0.0,
    device: str = "auto",
    algorithm: type[OffPolicyAlgorithm] | None = None,
) -> tuple[OffPolicyAlgorithm, LatentActionWrapper | None]:
    """Load a saved PLAS model (zip): the one loader, which the others call.

    ``zoo.runs.load_run(run_dir)`` loads a run folder and :func:`~sb3_latent.plas.load_plas_agent` a
    deployable ``agent/`` folder, both through this function.

    A :class:`LatentTD3Policy` records the CVAE file it was built with by absolute path; a copied or
    moved run folder has its own copy, so the saved ``policy_kwargs["cvae"]`` is pointed at ``cvae``.

    :param path: The model zip (``final_model.zip``, a checkpoint, ``agent/model.zip``).
    :param env: The raw env, wrapped here (:func:`latent_env`) unless it holds a
        :class:`LatentActionWrapper` already; None loads the model without an env.
    :param cvae: The CVAE file the model acts with (the run's ``cvae.safetensors``).
    :param variant: The variant trained (:data:`VARIANTS`), which picks the class.
    :param max_latent_action: Bound of the latent box, as trained.
    :param phi: PLAS+P residual bound, as trained.
    :param device: Device of the model.
    :param algorithm: The SB3 class to load, instead of the variant's.
    :return: The model (logging the ``plas/`` diagnostics when trained on) and its latent env
        (None without ``env``).
    """
    wrapped = find_latent_wrapper(env) if env is not None else None
    if env is not None and wrapped is None:
        env = wrapped = latent_env(env, cvae, max_latent_action=max_latent_action, phi=phi)
    saved, _, _ = load_from_zip_file(path, device="cpu", print_system_info=False)
    policy_kwargs = dict((saved or {}).get("policy_kwargs") or {})
    custom_objects = {}
    if "cvae" in policy_kwargs:
        policy_kwargs["cvae"] = os.path.abspath(os.fspath(cvae))
        custom_objects["policy_kwargs"] = policy_kwargs
    cls = algorithm if algorithm is not None else plas_class(variant)
    model = cls.load(path, env=env, device=device, custom_objects=custom_objects)
    return attach_latent_diagnostics(model), wrapped
