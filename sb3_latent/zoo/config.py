"""Hyperparameter files in rl-zoo's format: loading, merging, value parsing and validation.

A config file (``zoo_configs/<algo>.yml``) maps dataset ids to hyperparameters, with a
``default`` entry for any dataset without its own, exactly as rl-baselines3-zoo maps env ids::

    mujoco/hopper/medium-v0:
      n_timesteps: !!float 1e6
      learning_rate: lin_3e-4
      policy_kwargs: "dict(net_arch=[400, 300])"

Values are written as rl-zoo writes them: ``!!float`` numbers, ``lin_<x>`` linear schedules,
and Python expressions in strings for ``*_kwargs`` / ``*_class`` keys. Those strings are
evaluated in :func:`eval_namespace`, which has ``sb3_latent``, ``torch``/``th``, ``nn`` and
``np`` in scope (rl-zoo evaluates them with neither our package nor its submodules in scope).
"""

from __future__ import annotations

import copy
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

from sb3_latent.errors import ConfigError  # defined below the zoo (ope raises it too); imported from here too

DEFAULT_KEY = "default"
#: ``lin_<float>``: a learning rate decaying linearly to 0 over the run (rl-zoo's schedule syntax)
_SCHEDULE = re.compile(r"^lin_(?P<value>[-+0-9.eE]+)$")


# ----------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------
def config_dirs() -> list[Path]:
    """Where the bundled ``<algo>.yml`` files are looked up: the source checkout's ``zoo_configs/``,
    then a ``zoo_configs/`` folder shipped inside the package."""
    package = Path(__file__).resolve().parent.parent
    return [package.parent / "zoo_configs", package / "zoo_configs"]


def default_config_path(algo: str) -> Path | None:
    """The bundled config file of ``algo`` (``zoo_configs/<algo>.yml``), or None if there is none."""
    for folder in config_dirs():
        for suffix in (".yml", ".yaml"):
            path = folder / f"{algo}{suffix}"
            if path.is_file():
                return path
    return None


def load_config_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read a config file: a mapping of dataset id (or ``default``) to a mapping of hyperparameters."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"Config file {path} does not exist.")
    try:
        content = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path} is not valid YAML: {exc}") from None
    if content is None:
        content = {}
    if not isinstance(content, Mapping):
        raise ConfigError(
            f"{path} must map dataset ids (and 'default') to hyperparameters, got a {type(content).__name__}."
        )
    entries: dict[str, dict[str, Any]] = {}
    for key, entry in content.items():
        if entry is None:
            entry = {}
        if not isinstance(entry, Mapping):
            raise ConfigError(
                f"{path}: the entry {key!r} must be a mapping of hyperparameters, got {entry!r}."
            )
        for name in entry:
            if not isinstance(name, str):
                raise ConfigError(f"{path}: entry {key!r} has a non-string key {name!r}.")
        entries[str(key)] = dict(entry)
    return entries


def select_entry(
    entries: Mapping[str, Mapping[str, Any]], dataset_id: str, source: str
) -> tuple[str, dict[str, Any]]:
    """The entry for ``dataset_id``, else ``default``: ``(key used, a copy of its hyperparameters)``."""
    if dataset_id in entries:
        return dataset_id, copy.deepcopy(dict(entries[dataset_id]))
    if DEFAULT_KEY in entries:
        return DEFAULT_KEY, copy.deepcopy(dict(entries[DEFAULT_KEY]))
    known = ", ".join(sorted(entries)) or "none"
    raise ConfigError(
        f"{source} has no entry for {dataset_id!r} and no {DEFAULT_KEY!r} entry (entries: {known}). "
        f"Add one, or pass the hyperparameters with --hyperparams."
    )


# ----------------------------------------------------------------------------------------------
# Values
# ----------------------------------------------------------------------------------------------
def eval_namespace() -> dict[str, Any]:
    """Names in scope when a string value is evaluated: our package (its algorithm subpackages
    imported), ``torch``/``th``, ``nn``, ``np``."""
    import importlib

    import numpy as np
    import torch
    from torch import nn

    import sb3_latent

    for module in ("sb3_latent.bc", "sb3_latent.plas", "sb3_latent.dqs", "sb3_latent.models.cvae"):
        try:
            importlib.import_module(module)
        except ImportError:
            pass
    return {"sb3_latent": sb3_latent, "torch": torch, "th": torch, "nn": nn, "np": np}


def _evaluate(key: str, text: str) -> Any:
    try:
        return eval(text, eval_namespace())
    except Exception as exc:  # noqa: BLE001 -- any error of the user's expression, reported with its key
        raise ConfigError(f"{key}: cannot evaluate {text!r}: {type(exc).__name__}: {exc}") from None


def is_expression_key(key: str) -> bool:
    """Keys whose string values are Python expressions (``policy_kwargs: "dict(net_arch=[64])"``)."""
    return key.endswith(("_kwargs", "_class", "_fn"))


def parse_schedule(key: str, text: str) -> Any:
    """``lin_3e-4`` -> SB3's ``LinearSchedule(3e-4 -> 0)``: saved with the model, needs only SB3 to load."""
    from stable_baselines3.common.utils import LinearSchedule

    match = _SCHEDULE.match(text.strip())
    try:
        value = float(match.group("value")) if match else None
    except ValueError:
        value = None
    if value is None:
        raise ConfigError(
            f"{key}: cannot parse the schedule {text!r}; write lin_<initial value>, e.g. lin_3e-4."
        )
    return LinearSchedule(value, 0.0, 1.0)


def parse_value(key: str, value: Any) -> Any:
    """The Python value of a raw config value (schedules built, expression strings evaluated)."""
    if isinstance(value, str):
        if value.strip().startswith("lin_"):
            return parse_schedule(key, value)
        if is_expression_key(key):
            value = _evaluate(key, value)
    if isinstance(value, dict) and is_expression_key(key):
        # a kwargs mapping written in YAML: evaluate its class / function names ("activation_fn: nn.ReLU")
        return {
            k: (_evaluate(f"{key}.{k}", v) if isinstance(v, str) and is_expression_key(str(k)) else v)
            for k, v in value.items()
        }
    return value


def parse_hyperparams_arg(items: Iterable[str]) -> dict[str, Any]:
    """``--hyperparams key:value ...`` as rl-zoo reads it: each value is a Python expression
    (``learning_rate:1e-4``, ``policy_kwargs:"dict(net_arch=[64, 64])"``); a value that does not
    evaluate (``policy:MlpPolicy``, ``learning_rate:lin_3e-4``) is kept as a string."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition(":")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--hyperparams: {item!r} is not key:value (e.g. learning_rate:3e-4).")
        if text.strip().startswith("lin_"):
            out[key] = text.strip()
            continue
        try:
            out[key] = eval(text, eval_namespace())
        except Exception:  # noqa: BLE001 -- not a Python expression: a plain word, as rl-zoo users write them
            out[key] = _yaml_scalar(text)
    return out


def _yaml_scalar(text: str) -> Any:
    """``true``/``false``/``null`` and plain words as YAML reads them; anything else as the string."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    return value if isinstance(value, (bool, str, int, float)) or value is None else text


def to_yaml_value(value: Any) -> Any:
    """A raw value as it can be written to (and read back from) ``config.yml`` with safe_load."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [to_yaml_value(v) for v in value]
    if isinstance(value, Mapping):
        if all(isinstance(k, str) for k in value) and all(_is_plain(v) for v in value.values()):
            return {k: to_yaml_value(v) for k, v in value.items()}
        return "dict(" + ", ".join(f"{k}={_python_repr(v)}" for k, v in value.items()) + ")"
    return _python_repr(value)


def _is_plain(value: Any) -> bool:
    if value is None or isinstance(value, (bool, int, float, str)):
        return True
    if isinstance(value, (list, tuple)):
        return all(_is_plain(v) for v in value)
    if isinstance(value, Mapping):
        return all(isinstance(k, str) and _is_plain(v) for k, v in value.items())
    return False


def _python_repr(value: Any) -> str:
    """Source text that :func:`eval_namespace` evaluates back to ``value`` (classes by dotted name)."""
    if isinstance(value, type):
        module = value.__module__
        if module.startswith("torch.nn"):
            return f"nn.{value.__qualname__}"
        if module.startswith("torch"):
            return f"th.{value.__qualname__}"
        return f"{module}.{value.__qualname__}"
    if isinstance(value, Mapping):
        return "dict(" + ", ".join(f"{k}={_python_repr(v)}" for k, v in value.items()) + ")"
    if isinstance(value, (list, tuple)):
        inner = ", ".join(_python_repr(v) for v in value)
        return f"[{inner}]" if isinstance(value, list) else f"({inner}{',' if len(value) == 1 else ''})"
    return repr(value)


def check_keys(
    hyperparams: Mapping[str, Any],
    valid: Iterable[str],
    rejected: Mapping[str, str],
    algo: str,
    source: Mapping[str, str] | None = None,
) -> None:
    """Raise :class:`ConfigError` for a rejected key (with the reason) or an unknown key (with the valid ones)."""
    valid = sorted(set(valid))
    source = source or {}
    for key in hyperparams:
        where = f" (from {source[key]})" if key in source else ""
        if key in rejected:
            raise ConfigError(f"{algo}: the hyperparameter {key!r}{where} is not accepted: {rejected[key]}")
        if key not in valid:
            raise ConfigError(
                f"{algo}: unknown hyperparameter {key!r}{where}. Valid keys: {', '.join(valid)}."
            )
