"""d3rlpy's algorithm config for one peer run beside ours (:func:`peer_settings`), and where each setting came from.

Settings (:data:`PEERS`): d3rlpy's defaults for each algorithm, except

- ``batch_size``: ``--hyperparams batch_size:N``, else our counterpart's zoo config for the dataset
  (``td3bc``, ``iql``, ``plas``: 256, 256, 100, d3rlpy's defaults too), else d3rlpy's (CQL: 256);
- the gradient-step budget ``--n-timesteps``. PLAS: d3rlpy trains its VAE alone for
  ``warmup_steps`` steps, inside ``fit``'s ``n_steps``; here the warm-up is our ``plas``'s CVAE
  stage, ``cvae_n_timesteps`` (its zoo config, or ``--hyperparams cvae_n_timesteps:N`` /
  ``warmup_steps:N``), and the budget counts the steps after it, as our ``plas``'s does;
- preprocessing as the paper, which is also what d3rlpy's reproduction scripts
  (``reproductions/offline/*.py``) and our zoo configs use: TD3+BC z-scores observations
  (``StandardObservationScaler``); IQL does not, but scales rewards so episode returns span 1000
  (``ReturnBasedRewardScaler(1000)``) and decays the actor's learning rate by a cosine over the
  budget; PLAS and CQL use neither. ``--hyperparams observation_scaler:standard|none`` and
  ``reward_scaler:return_based|none`` change that;
- actions in a box other than [-1, 1] are scaled to it (``MinMaxActionScaler`` to the env's bounds),
  as d3rlpy's tanh actors need.

Any other field of d3rlpy's config is ``--hyperparams FIELD:VALUE`` (``conservative_weight:10``,
``lam:1.0``); an encoder is ``actor_encoder_factory:[400,300]`` (a ``VectorEncoderFactory``). Where
d3rlpy's reproductions of the D4RL tasks differ from its defaults: PLAS ``lam:1.0`` and 400-300
actor/critic, 750-750 VAE (128-128 on medium-replay); CQL ``initial_alpha`` e, ``alpha_learning_rate:3e-4``,
``conservative_weight:10`` on the medium datasets.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from sb3_latent.data import OfflineData
from sb3_latent.peers import D3RLPY_ALGOS, D3RLPY_PREFIX
from sb3_latent.peers.d3rlpy_data import (
    import_d3rlpy,
    min_max_action_scaler,
    return_based_reward_scaler,
    standard_observation_scaler,
)
from sb3_latent.zoo.config import ConfigError, default_config_path, load_config_file, select_entry, to_yaml_value


@dataclass(frozen=True)
class PeerAlgo:
    """How one d3rlpy algorithm is set up beside ours.

    :param config_class: its config in ``d3rlpy.algos``.
    :param ours: our counterpart, whose zoo config gives the batch size (PLAS: and the VAE's steps).
    :param observation_scaler: ``standard`` or ``none``, as the paper.
    :param reward_scaler: ``return_based`` (returns spanning 1000) or ``none``, as the paper.
    :param actor_cosine: the actor's learning rate decays by a cosine over the budget (IQL's paper).
    """

    config_class: str
    ours: str | None
    observation_scaler: str = "none"
    reward_scaler: str = "none"
    actor_cosine: bool = False


PEERS: dict[str, PeerAlgo] = {
    "td3plusbc": PeerAlgo("TD3PlusBCConfig", "td3bc", observation_scaler="standard"),
    "iql": PeerAlgo("IQLConfig", "iql", reward_scaler="return_based", actor_cosine=True),
    "plas": PeerAlgo("PLASConfig", "plas"),
    "cql": PeerAlgo("CQLConfig", None),
}
assert tuple(PEERS) == D3RLPY_ALGOS

_SCALERS = {"observation_scaler": ("standard", "none"), "reward_scaler": ("return_based", "none")}


def peer_name(algo: str) -> str:
    """``d3rlpy:td3plusbc`` -> ``td3plusbc``; a :class:`ConfigError` for a name d3rlpy peers do not have."""
    name = algo.removeprefix(D3RLPY_PREFIX)
    if not algo.startswith(D3RLPY_PREFIX) or name not in PEERS:
        choices = ", ".join(D3RLPY_PREFIX + n for n in PEERS)
        raise ConfigError(f"--algo {algo}: not a d3rlpy peer; use one of {choices}.")
    return name


@dataclass
class PeerSettings:
    """A d3rlpy algorithm's config for one run, and the run's budget.

    :param n_timesteps: gradient steps evaluated and reported (PLAS: after the VAE warm-up).
    :param warmup_steps: PLAS's VAE-only steps before them (0 for the others).
    :param sources: each setting that differs from d3rlpy's default or is the budget -> its value
        and where it came from (``config.yml``).
    """

    name: str
    config: Any
    n_timesteps: int
    warmup_steps: int = 0
    sources: dict[str, str] = field(default_factory=dict)

    @property
    def total_steps(self) -> int:
        """All of d3rlpy's gradient steps: warm-up and budget."""
        return self.warmup_steps + self.n_timesteps


def _ours(name: str, dataset_id: str | None) -> tuple[dict[str, Any], str]:
    """Our counterpart's zoo config entry for the dataset (empty when there is none), and where it is."""
    ours = PEERS[name].ours
    path = None if ours is None else default_config_path(ours)
    if path is None or dataset_id is None:
        return {}, ""
    try:
        key, raw = select_entry(load_config_file(path), dataset_id, str(path))
    except ConfigError:
        return {}, ""
    return raw, f"{path.name} [{key}]"


def _steps(key: str, value: Any) -> int:
    try:
        steps = int(float(value))
    except (TypeError, ValueError):
        steps = -1
    if steps < 0 or steps != float(value):
        raise ConfigError(f"--hyperparams {key}: expected a whole number of gradient steps >= 0, got {value!r}.")
    return steps


def peer_settings(
    name: str, data: OfflineData, n_timesteps: int, hyperparams: dict[str, Any] | None = None
) -> PeerSettings:
    """d3rlpy's config for ``name`` (``td3plusbc``, ``iql``, ``plas``, ``cql``) on ``data`` with ``n_timesteps`` steps.

    :param hyperparams: ``--hyperparams`` values (parsed): d3rlpy config fields, ``observation_scaler``,
        ``reward_scaler``, PLAS's ``cvae_n_timesteps`` / ``warmup_steps`` (see the module docstring).
    :raises ConfigError: an unknown key, or a value d3rlpy's config rejects.
    """
    d3rlpy = import_d3rlpy()
    peer = PEERS[name]
    config_class = getattr(d3rlpy.algos, peer.config_class)
    fields = {f.name for f in dataclasses.fields(config_class)}
    given = dict(hyperparams or {})
    ours, ours_source = _ours(name, data.dataset_id)
    kwargs: dict[str, Any] = {}
    sources: dict[str, str] = {"n_timesteps": f"{n_timesteps} (--n-timesteps)"}

    def choose(key: str, default: Any, default_source: str) -> Any:
        if key in given:
            value, source = given.pop(key), "--hyperparams"
        else:
            value, source = default, default_source
        sources[key] = f"{to_yaml_value(value)} ({source})"
        return value

    if "batch_size" in given or "batch_size" in ours:
        kwargs["batch_size"] = int(choose("batch_size", ours.get("batch_size"), ours_source))
    else:
        sources["batch_size"] = f"{config_class.batch_size} (d3rlpy)"
    warmup = 0
    if name == "plas":
        if "warmup_steps" in given and "cvae_n_timesteps" in given:
            raise ConfigError("--hyperparams: give warmup_steps or cvae_n_timesteps (the same thing), not both.")
        if "cvae_n_timesteps" in given:
            given["warmup_steps"] = given.pop("cvae_n_timesteps")
        in_ours = "cvae_n_timesteps" in ours
        default = ours["cvae_n_timesteps"] if in_ours else config_class.warmup_steps
        warmup = _steps("warmup_steps", choose("warmup_steps", default, f"cvae_n_timesteps of {ours_source}" if in_ours else "d3rlpy"))
        kwargs["warmup_steps"] = warmup
    scalers = {}
    for key, choices in _SCALERS.items():
        value = choose(key, getattr(peer, key), "the paper")
        value = "none" if value is None else str(value)
        if value not in choices:
            raise ConfigError(f"--hyperparams {key}:{value}: use one of {', '.join(choices)}.")
        scalers[key] = value
    if scalers["observation_scaler"] == "standard":
        kwargs["observation_scaler"] = standard_observation_scaler(data)
    if scalers["reward_scaler"] == "return_based":
        kwargs["reward_scaler"] = return_based_reward_scaler(data)
    action_scaler = min_max_action_scaler(data)
    if action_scaler is not None:
        kwargs["action_scaler"] = action_scaler
        sources["action_scaler"] = f"min_max to the action space {data.action_space} (d3rlpy's actors output [-1, 1])"
    if peer.actor_cosine and "actor_optim_factory" not in given:
        kwargs["actor_optim_factory"] = d3rlpy.optimizers.AdamFactory(
            lr_scheduler_factory=d3rlpy.optimizers.CosineAnnealingLRFactory(T_max=max(1, n_timesteps))
        )
        sources["actor_optim_factory"] = f"Adam, cosine decay over {max(1, n_timesteps)} steps (the paper)"
    for key, value in given.items():
        if key not in fields:
            known = ", ".join(sorted(fields | set(_SCALERS) | ({"cvae_n_timesteps"} if name == "plas" else set())))
            raise ConfigError(f"--hyperparams {key}: d3rlpy's {peer.config_class} has no such field; its fields: {known}.")
        if key.endswith("_encoder_factory") and isinstance(value, list | tuple):
            value = d3rlpy.models.VectorEncoderFactory(hidden_units=[int(v) for v in value])
        kwargs[key] = value
        sources[key] = f"{to_yaml_value(value) if not hasattr(value, 'serialize') else value} (--hyperparams)"
    try:
        config = config_class(**kwargs)
    except (TypeError, ValueError, AssertionError) as exc:
        raise ConfigError(f"--hyperparams: d3rlpy's {peer.config_class} rejects the settings: {exc}") from None
    return PeerSettings(name, config, int(n_timesteps), warmup, sources)
