"""Every hyperparameter value checked before a run starts: one table of rules, one line per bad value.

:data:`RULES` maps each key any ``--algo`` accepts to what it accepts (type, range, choices);
:data:`FREE_FORM` lists the few keys whose values are checked elsewhere. ``Algo.check``
(:mod:`sb3_latent.zoo.algos`) runs :func:`check_values` and :func:`check_combinations` on the
merged config + ``--hyperparams`` values, before a run folder is made, so a bad value stops the
command with a :class:`~sb3_latent.zoo.config.ConfigError` like::

    dqs: n_diffusion_steps must be a positive integer, got -1 (from --hyperparams; default 5).

Our algorithms check their own choices and values wrong together (their class's ``choices`` and
``check_arguments``, the constructor's checks): :func:`check_with_algorithm` asks them, so the
command line and the constructor say the same. What a rule cannot see (an unknown
``policy_kwargs`` entry, a value a constructor rejects for its own reasons) is caught by :func:`building`, which turns the constructor's ``ValueError`` /
``TypeError`` / ``AssertionError`` into a ``ConfigError`` naming the keys the error mentions.
:mod:`sb3_latent.zoo.rules` holds the rule types. :func:`check_device` is ``--device``'s check: a device torch cannot use on this machine is an error,
not a silent fall-back to the CPU.
"""

from __future__ import annotations

import numbers
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_latent.data.errors import DatasetError
from sb3_latent.zoo.config import ConfigError, parse_value
from sb3_latent.zoo.rules import (
    FLAG,
    LEARNING_RATE,
    MAPPING,
    NET_ARCH,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    UNIT,
    AnyOf,
    EntCoef,
    Invalid,
    Keyed,
    Number,
    Predicate,
    Rule,
    Sizes,
    choice,
    nullable,
    show,
    subclass,
)

#: entries of ``policy_kwargs`` checked here (any policy: SB3's, LatentTD3Policy, DiffusionPolicy, BC's)
POLICY_KWARGS_RULES: dict[str, Rule] = {
    "net_arch": NET_ARCH,
    "critic_net_arch": Sizes(),
    "n_critics": POSITIVE_INT,
    "n_quantiles": POSITIVE_INT,
    "actor_lr_scale": POSITIVE,
    "time_dim": POSITIVE_INT,
    "time_hidden_dim": POSITIVE_INT,
    "share_features_extractor": FLAG,
    "activation_fn": subclass(nn.Module, "nn.Module (e.g. nn.ReLU)"),
    "optimizer_class": subclass(th.optim.Optimizer, "th.optim.Optimizer (e.g. th.optim.Adam)"),
    "optimizer_kwargs": nullable(MAPPING),
    "features_extractor_class": subclass(BaseFeaturesExtractor),
    "features_extractor_kwargs": nullable(MAPPING),
    "dropout_rate": nullable(Number(low=0, high=1, high_open=True)),
}

#: a key whose values the algorithm lists itself (its class's ``choices``, or its registry entry's
#: ``rules``): ``Algo.rules`` puts that list in; the constructor raises for anything else
ALGORITHM_CHOICE = Predicate("one of the values the algorithm accepts", lambda v: True)

#: key -> what it accepts, for every key of every ``--algo`` (``policy`` is narrowed per algorithm)
RULES: dict[str, Rule] = {
    # the runner's keys (zoo/keys.py)
    "n_timesteps": NON_NEGATIVE_INT,
    "env_kwargs": nullable(MAPPING),
    "policy": subclass(BasePolicy),  # or one of the algorithm's policy names: policy_rule, Algo.rules
    "normalize_observations": FLAG,
    "reward_scale": POSITIVE,
    "reward_shift": Number(),
    # SB3 / sb3-contrib off-policy algorithms
    "learning_rate": LEARNING_RATE,
    "batch_size": POSITIVE_INT,
    "tau": Number(low=0, high=1, low_open=True),
    "gamma": UNIT,
    "policy_delay": POSITIVE_INT,
    "target_policy_noise": NON_NEGATIVE,
    "target_noise_clip": NON_NEGATIVE,
    "stats_window_size": POSITIVE_INT,
    "policy_kwargs": nullable(Keyed(POLICY_KWARGS_RULES)),
    "ent_coef": EntCoef(),
    "target_entropy": AnyOf((choice("auto"), Number())),
    "target_update_interval": POSITIVE_INT,
    "top_quantiles_to_drop_per_net": NON_NEGATIVE_INT,
    # PLAS, PLAS+P (zoo/keys.py PLAS_KEYS, phi) and the reference update (lmbda)
    "variant": ALGORITHM_CHOICE,
    "cvae_n_timesteps": NON_NEGATIVE_INT,
    "cvae_batch_size": POSITIVE_INT,
    "cvae_learning_rate": POSITIVE,
    "cvae_hidden_sizes": Sizes(min_len=1),
    "cvae_latent_dim": nullable(POSITIVE_INT),
    "cvae_kl_weight": NON_NEGATIVE,
    "cvae_seed": nullable(NON_NEGATIVE_INT),  # null: the run's seed
    "max_latent_action": AnyOf((choice("auto"), POSITIVE)),  # auto: read off the data (plas/latent_box.py)
    "phi": NON_NEGATIVE,
    "lmbda": UNIT,
    # DQS, Diffusion-QL, Diffusion-BC
    "critic_learning_rate": nullable(LEARNING_RATE),
    "lr_decay": ALGORITHM_CHOICE,
    "n_diffusion_steps": POSITIVE_INT,
    "schedule": ALGORITHM_CHOICE,
    "n_action_candidates": POSITIVE_INT,
    "candidate_selection": ALGORITHM_CHOICE,
    "selection_temperature": POSITIVE,
    "action_noise_scale": NON_NEGATIVE,
    "act_with_ema": FLAG,
    "eta": NON_NEGATIVE,
    "q_guidance": ALGORITHM_CHOICE,
    "late_fraction": UNIT,
    "late_final_step": nullable(FLAG),
    "max_q_backup": FLAG,
    "n_backup_samples": POSITIVE_INT,
    "critic_layer_norm": FLAG,
    "grad_norm": nullable(Number()),  # None or <= 0: no clipping
    "ema_decay": UNIT,
    "ema_start": NON_NEGATIVE_INT,
    "ema_interval": POSITIVE_INT,
    "target_update": ALGORITHM_CHOICE,
    "weight_decay": NON_NEGATIVE,
    "q_divergence_bound": nullable(POSITIVE),
    # TD3+BC, IQL
    "alpha": NON_NEGATIVE,
    "expectile": Number(low=0, high=1, low_open=True, high_open=True),
    "temperature": NON_NEGATIVE,
    "max_weight": POSITIVE,
    "normalize_reward": FLAG,
}
#: keys whose values no rule here checks, and who checks them instead
FREE_FORM: dict[str, str] = {
    "callback": "rl_zoo3's callback syntax, read by rl_zoo3.utils.get_callback_list",
}
#: ``reward_scale`` of the algorithms that scale rewards from the dataset themselves (DQS and presets)
AUTO_REWARD_SCALE = AnyOf((choice("auto"), POSITIVE))


def policy_rule(names: Sequence[str]) -> Rule:
    """``policy``: one of the algorithm's policy names, or a policy class."""
    return AnyOf((choice(*names), subclass(BasePolicy)))


# ----------------------------------------------------------------------------------------------
# Checking
# ----------------------------------------------------------------------------------------------
def _where(keys: Sequence[str], source: Mapping[str, str] | None) -> list[str]:
    return list(dict.fromkeys(source[k] for k in keys if source and k in source))


def check_values(
    algo: str,
    hyperparams: Mapping[str, Any],
    rules: Mapping[str, Rule],
    defaults: Mapping[str, Any] | None = None,
    source: Mapping[str, str] | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Check every value that has a rule (values parsed first, as the model will get them).

    :return: (the raw values, integral floats of integer keys made ints: what ``config.yml`` keeps;
        the parsed values, for :func:`check_combinations`)
    :raises ConfigError: naming the key, the bad value, what it must be, where it came from and
        the default.
    """
    raw_out, parsed_out = dict(hyperparams), {}
    for key, raw in hyperparams.items():
        try:
            parsed = parse_value(key, raw)
        except ConfigError as exc:
            note = "".join(f" (from {where})" for where in _where([key], source))
            raise ConfigError(f"{algo}: {str(exc).rstrip('.')}{note}.") from None
        rule = rules.get(key)
        if rule is None:
            parsed_out[key] = parsed
            continue
        try:
            parsed_out[key] = rule.accept(parsed)
        except Invalid as exc:
            shown = raw if not exc.path and isinstance(raw, str) else exc.value
            notes = [f"from {where}" for where in _where([key], source)]
            if not exc.path and defaults is not None and defaults.get(key) is not None:
                notes.append(f"default {show(defaults[key])}")
            note = f" ({'; '.join(notes)})" if notes else ""
            raise ConfigError(f"{algo}: {key}{exc.path} must be {exc.expected}, got {show(shown)}{note}.") from None
        if isinstance(raw, numbers.Real) and not isinstance(raw, bool):
            raw_out[key] = parsed_out[key]
    return raw_out, parsed_out


Combination = Callable[[Mapping[str, Any]], "tuple[tuple[str, ...], str] | None"]


def _quantiles_left(v: Mapping[str, Any]) -> tuple[tuple[str, ...], str] | None:
    if "top_quantiles_to_drop_per_net" not in v:
        return None
    n_quantiles = (v.get("policy_kwargs") or {}).get("n_quantiles", 25)  # TQCPolicy's default
    drop = v["top_quantiles_to_drop_per_net"]
    if drop < n_quantiles:
        return None
    return ("top_quantiles_to_drop_per_net", "policy_kwargs"), (
        f"top_quantiles_to_drop_per_net must be < policy_kwargs n_quantiles ({n_quantiles}), got {drop}: "
        "no quantile would be left for the target"
    )


#: checks of values that are only wrong together, for SB3's algorithms: values (defaults filled) ->
#: (keys, message) or None. Ours check theirs in ``check_arguments`` (:func:`check_with_algorithm`).
COMBINATIONS: tuple[Combination, ...] = (_quantiles_left,)


def check_combinations(
    algo: str, parsed: Mapping[str, Any], defaults: Mapping[str, Any], source: Mapping[str, str] | None = None
) -> None:
    """Raise :class:`ConfigError` for values each valid but wrong together (:data:`COMBINATIONS`)."""
    values = {**defaults, **parsed}
    for combination in COMBINATIONS:
        found = combination(values)
        if found is not None:
            keys, message = found
            where = _where(keys, source)
            note = f" (from {', '.join(where)})" if where else ""
            raise ConfigError(f"{algo}: {message}{note}.")


def check_with_algorithm(
    algo: str,
    model_class: type,
    parsed: Mapping[str, Any],
    defaults: Mapping[str, Any],
    source: Mapping[str, str] | None = None,
) -> None:
    """Ask the algorithm: its ``check_arguments`` (every constructor argument, defaults filled) raises
    ``ValueError`` with the message its constructor would; that message becomes a :class:`ConfigError`
    saying where the keys it names came from. SB3's classes have no ``check_arguments``: nothing to ask."""
    check = getattr(model_class, "check_arguments", None)
    if check is None:
        return
    try:
        check(**{**defaults, **parsed})
    except ValueError as exc:
        text = " ".join(str(exc).split())
        where = _where(_named_keys(text, parsed), source)
        note = f" (from {', '.join(where)})" if where else ""
        raise ConfigError(f"{algo}: {text}{note}.") from None


def _named_keys(text: str, hyperparams: Mapping[str, Any]) -> list[str]:
    """The keys (and ``key['entry']`` of mapping values) that ``text`` mentions."""

    def said(name: str) -> bool:
        return re.search(rf"(?<![\w.]){re.escape(name)}(?!\w)", text) is not None

    named = []
    for key, value in hyperparams.items():
        entries = [f"{key}[{k!r}]" for k in value if said(str(k))] if isinstance(value, Mapping) else []
        named += entries or ([key] if said(key) else [])
    return named


class ConfigTypeError(ConfigError, TypeError):
    """A constructor's ``TypeError`` as a :class:`ConfigError` (still caught by ``except TypeError``)."""


class ConfigAssertionError(ConfigError, AssertionError):
    """A constructor's ``AssertionError`` as a :class:`ConfigError` (still caught by ``except AssertionError``)."""


_KINDS: tuple[tuple[type[Exception], type[ConfigError]], ...] = (
    (TypeError, ConfigTypeError),
    (AssertionError, ConfigAssertionError),
)


@contextmanager
def building(algo: str, hyperparams: Mapping[str, Any]) -> Iterator[None]:
    """The backstop of the rules: a ``ValueError`` / ``TypeError`` / ``AssertionError`` raised while the
    model is built from ``hyperparams`` becomes a one-line :class:`ConfigError` naming the keys it mentions
    (of the original kind too, so code catching that still does; the original is its ``__cause__``)."""
    try:
        yield
    except (ConfigError, DatasetError):
        raise
    except (ValueError, TypeError, AssertionError) as exc:
        text = " ".join(str(exc).split()) or "(no message)"
        keys = _named_keys(text, hyperparams)
        hint = f"check {', '.join(keys)}" if keys else "the error names no hyperparameter: check the values given"
        kind = next((k for base, k in _KINDS if isinstance(exc, base)), ConfigError)
        raise kind(
            f"{algo}: building the model from the hyperparameters failed: {type(exc).__name__}: {text} ({hint})."
        ) from exc


# ----------------------------------------------------------------------------------------------
# --device
# ----------------------------------------------------------------------------------------------
_BACKEND_NAMES = {"cuda": "CUDA", "mps": "MPS"}


def check_device(device: str) -> str:
    """``device`` when torch can use it on this machine (``auto``, ``cpu`` always).

    :raises ConfigError: ``CUDA is not available on this machine: use --device cpu or auto`` (and
        the same for MPS or any other backend), or the device string is not a torch device.
    """
    if device in ("auto", "cpu"):
        return device
    try:
        kind = th.device(device)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ConfigError(f"--device {device}: not a torch device ({exc}); use cpu, cuda, mps or auto.") from None
    if kind.type == "mps":
        available, count = th.backends.mps.is_available(), 1
    else:
        backend = getattr(th, kind.type, None)
        is_available = getattr(backend, "is_available", None)
        available = bool(callable(is_available) and is_available())
        count = backend.device_count() if available and hasattr(backend, "device_count") else 1
    name = _BACKEND_NAMES.get(kind.type, kind.type)
    if not available:
        raise ConfigError(f"--device {device}: {name} is not available on this machine: use --device cpu or auto.")
    if kind.index is not None and kind.index >= count:
        raise ConfigError(
            f"--device {device}: this machine has {count} {name} device(s) (0 to {count - 1}): use one of them, cpu or auto."
        )
    return device
