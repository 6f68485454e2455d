"""The kinds of ``--algo`` registry entry: how each algorithm name becomes a model, its training data and its env.

The entries themselves are in :data:`sb3_latent.zoo.registry.ALGOS`. Three kinds:

- :class:`SB3Algo`, SB3 off-policy algorithms by their SB3 name (``td3``, ``sac``, ``ddpg``; sb3-contrib's ``tqc``,
  ``crossq`` when installed), trained offline as they are: observations z-scored by a features
  extractor carrying the dataset's statistics (``data.normalization_policy_kwargs``), no replay
  buffer allocated (the dataset replaces it).
- :class:`PackageAlgo`, an algorithm package of ours: ``bc``, ``td3bc``, ``iql``
  (:class:`sb3_latent.bc.BC`, :class:`sb3_latent.td3bc.TD3BC`, :class:`sb3_latent.iql.IQL`),
  observations z-scored as for the SB3 algorithms; ``dqs``, ``diffusion_ql``, ``diffusion_bc``
  (:class:`sb3_latent.dqs.DQS` and its presets), which normalise observations and rewards
  themselves from the dataset (``set_dataset``).
- :class:`PLASAlgo`, ``plas`` and ``plas_p``: two stages from one config. A CVAE (``cvae_*`` keys), reused from
  ``<cache_dir>/<hash>/`` when one was trained for the same dataset and CVAE settings, then a TD3
  acting in its latent space (:class:`~sb3_latent.plas.LatentActionWrapper`) on
  ``env.latent_buffer(data)``. ``variant`` picks the TD3: ``reference`` (the paper's update,
  :class:`~sb3_latent.plas.PLAS`), ``stock`` (stock TD3, critic on decoded actions) or
  ``latent_critic`` (stock TD3, critic on latents).
"""

from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_latent.data import OfflineData
from sb3_latent.offline import OFFLINE_DEFAULTS
from sb3_latent.plas.agent import CVAE_FILE
from sb3_latent.zoo.keys import COMMON_KEYS, DATA_KEYS, HARMLESS_VALUES, PLAS_KEYS, REJECTED_KEYS
from sb3_latent.zoo.rules import choice
from sb3_latent.zoo.validation import (
    AUTO_REWARD_SCALE,
    RULES,
    Rule,
    building,
    check_combinations,
    check_values,
    check_with_algorithm,
    policy_rule,
)

#: constructor arguments the runner passes itself
_RUNNER_ARGS = {"self", "policy", "env", "dataset", "_init_setup_model", "args", "kwargs"}


@dataclass
class Built:
    """A model ready for :func:`sb3_latent.train_offline`: the model, what it trains on, the env it is evaluated in."""

    model: OffPolicyAlgorithm
    train_data: Any
    eval_env: gym.Env
    info: dict[str, Any] = field(default_factory=dict)


def constructor_keys(cls: type) -> dict[str, Any]:
    """Constructor arguments of ``cls`` (following ``**kwargs`` up the MRO) -> default value."""
    keys: dict[str, Any] = {}
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(klass.__init__).parameters
        for name, param in params.items():
            if param.kind in (param.VAR_KEYWORD, param.VAR_POSITIONAL) or name in _RUNNER_ARGS:
                continue
            keys.setdefault(name, None if param.default is param.empty else param.default)
        if not any(p.kind == p.VAR_KEYWORD for p in params.values()):
            break
    return keys


@dataclass
class BuildOptions:
    """How the runner builds a model: SB3's ``seed`` / ``device`` / ``verbose``, and where PLAS keeps its CVAE."""

    device: str = "auto"
    seed: int | None = None
    verbose: int = 0
    run_dir: Path | None = None
    cache_dir: Path | None = None
    progress_bar: bool = False

    def model_kwargs(self) -> dict[str, Any]:
        return {"seed": self.seed, "device": self.device, "verbose": self.verbose}


class Algo:
    """One ``--algo`` name: its valid keys, how to build, wrap, train and load its model."""

    name: str = ""
    summary: str = ""
    default_policy: str = "MlpPolicy"
    #: the algorithm z-scores observations (and scales rewards) from the dataset itself
    normalizes_itself: bool = False
    #: keys that pick the model class, so are checked before its keys are known
    selecting_keys: tuple[str, ...] = ()
    #: rules of keys new to this algorithm, beside the shared :data:`~sb3_latent.zoo.validation.RULES`
    own_rules: dict[str, Rule] = {}
    #: hyperparameters that make the model small and quick: what the contract tests build it with
    small: dict[str, Any] = {}

    def model_class(self, hyperparams: dict[str, Any]) -> type[OffPolicyAlgorithm]:
        raise NotImplementedError

    def own_keys(self) -> dict[str, Any]:
        keys = dict(COMMON_KEYS, policy=self.default_policy)
        if not self.normalizes_itself:
            keys.update(DATA_KEYS)
        return keys

    def valid_keys(self, hyperparams: dict[str, Any]) -> dict[str, Any]:
        """Every accepted key -> its default (the model's constructor arguments and the runner's keys)."""
        keys = {
            k: v for k, v in constructor_keys(self.model_class(hyperparams)).items() if k not in REJECTED_KEYS
        }
        keys.update(self.own_keys())
        return keys

    def policy_names(self, hyperparams: dict[str, Any]) -> tuple[str, ...]:
        """The accepted ``policy`` names (the model class's SB3 aliases)."""
        return tuple(getattr(self.model_class(hyperparams), "policy_aliases", {}))

    def rules(self, hyperparams: dict[str, Any]) -> dict[str, Rule]:
        """Key -> what it accepts: :data:`~sb3_latent.zoo.validation.RULES` and :attr:`own_rules`, ``policy``
        narrowed to this algorithm, each of the model class's ``choices`` as the class lists them."""
        cls = self.model_class(hyperparams)
        rules = dict(RULES, **self.own_rules, policy=policy_rule(self.policy_names(hyperparams)))
        rules.update({key: choice(*options) for key, options in getattr(cls, "choices", {}).items()})
        if self.normalizes_itself:
            rules["reward_scale"] = AUTO_REWARD_SCALE
        return rules

    def contract_settings(self) -> dict[str, dict[str, Any]]:
        """Contract-test row name -> the hyperparameters of that row (one row per setting of :attr:`selecting_keys`)."""
        return {self.name: dict(self.small)}

    def check(self, hyperparams: dict[str, Any], source: dict[str, str] | None = None) -> dict[str, Any]:
        """Validate raw hyperparameters (keys and values, before anything is built or trained).

        :return: them with harmless rejected keys dropped and integral floats of integer keys made ints.
        :raises ConfigError: for a rejected or unknown key, or a value out of range / of the wrong type,
            naming the key, the value, what it must be and where it came from (``source``).
        """
        from sb3_latent.zoo.config import check_keys

        hp = {k: v for k, v in hyperparams.items() if not (k in HARMLESS_VALUES and v in HARMLESS_VALUES[k])}
        selecting = {k: hp[k] for k in self.selecting_keys if k in hp}
        check_values(self.name, selecting, {**RULES, **self.own_rules}, source=source)
        valid = self.valid_keys(hp)
        check_keys(hp, valid, REJECTED_KEYS, self.name, source)
        hp, parsed = check_values(self.name, hp, self.rules(hp), valid, source)
        check_combinations(self.name, parsed, valid, source)
        check_with_algorithm(self.name, self.model_class(hp), parsed, valid, source)
        return hp

    # -- building ---------------------------------------------------------------------------------
    def split(self, hyperparams: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        """Parsed hyperparameters -> (constructor kwargs, the runner's own keys with defaults filled)."""
        own = self.own_keys()
        ctor = {k: v for k, v in hyperparams.items() if k not in own}
        mine = {k: hyperparams.get(k, default) for k, default in own.items()}
        return ctor, mine

    def prepare_data(self, data: OfflineData, own: dict[str, Any]) -> OfflineData:
        scale, shift = own.get("reward_scale", 1.0), own.get("reward_shift", 0.0)
        if scale != 1.0 or shift != 0.0:
            data = data.with_rewards(scale=float(scale), shift=float(shift))
        return data

    def policy_kwargs(
        self, data: OfflineData, ctor: dict[str, Any], own: dict[str, Any]
    ) -> dict[str, Any] | None:
        kwargs = dict(ctor.get("policy_kwargs") or {})
        if own.get("normalize_observations", False):
            return data.normalization_policy_kwargs(**kwargs)
        return kwargs or None

    def build(self, hyperparams: dict[str, Any], data: OfflineData, env: gym.Env, **options: Any) -> Built:
        """Build the model (no training) on ``env`` (the dataset's spaces) from parsed hyperparameters.

        :param options: :class:`BuildOptions` fields (``device``, ``seed``, ``verbose``, ``run_dir``...).
        """
        ctor, own = self.split(hyperparams)
        with building(self.name, hyperparams):
            return self._build(hyperparams, ctor, own, data, env, BuildOptions(**options))

    def _build(
        self, hyperparams: dict[str, Any], ctor: dict[str, Any], own: dict[str, Any], data: OfflineData, env: gym.Env,
        opts: BuildOptions,
    ) -> Built:  # fmt: skip
        data = self.prepare_data(data, own)
        ctor["policy_kwargs"] = self.policy_kwargs(data, ctor, own)
        model = self.model_class(hyperparams)(own["policy"], env, **opts.model_kwargs(), **self.fixed_kwargs(), **ctor)
        return Built(model, self.train_data(model, data), env)

    def fixed_kwargs(self) -> dict[str, Any]:
        return {}

    def train_data(self, model: OffPolicyAlgorithm, data: OfflineData) -> Any:
        return data

    def wrap_env(
        self, env: gym.Env, run_dir: Path, hyperparams: dict[str, Any], device: str = "cpu"
    ) -> gym.Env:
        """The env the trained model acts in, from the dataset's env (PLAS: the latent wrapper)."""
        return env

    def load(
        self, path: str | Path, env: gym.Env, run_dir: Path, hyperparams: dict[str, Any], device: str = "auto"
    ) -> tuple[OffPolicyAlgorithm, gym.Env]:
        """A saved model (zip) of this algorithm and the env it acts in, built from the dataset's ``env``."""
        env = self.wrap_env(env, run_dir, hyperparams)
        return self.model_class(hyperparams).load(path, env=env, device=device), env

    def resume_data(
        self, model: OffPolicyAlgorithm, data: OfflineData, env: gym.Env, hyperparams: dict[str, Any]
    ) -> Any:
        """The training data of a model loaded from a checkpoint."""
        _, own = self.split(hyperparams)
        return self.train_data(model, self.prepare_data(data, own))

    def save_artifacts(self, model: OffPolicyAlgorithm, env: gym.Env, run_dir: Path) -> dict[str, str]:
        """Extra files next to the final model; returns name -> relative path for the summary."""
        return {}


class SB3Algo(Algo):
    """A stock SB3 / sb3-contrib off-policy algorithm, trained offline as it is."""

    small = {"batch_size": 32, "policy_kwargs": {"net_arch": [32, 32]}}

    def __init__(self, name: str, module: str, class_name: str, summary: str = ""):
        self.name, self.module, self.class_name = name, module, class_name
        self.summary = summary or f"{module}.{class_name} trained offline as it is"

    def model_class(self, hyperparams: dict[str, Any]) -> type[OffPolicyAlgorithm]:
        return getattr(importlib.import_module(self.module), self.class_name)

    def fixed_kwargs(self) -> dict[str, Any]:
        return dict(OFFLINE_DEFAULTS)


class PackageAlgo(Algo):
    """An algorithm package of ours (``sb3_latent.bc``, ``sb3_latent.dqs``...): its class, an
    :class:`~sb3_latent.offline.OfflineAlgorithm`, gets the dataset with ``set_dataset``.

    :param name: the ``--algo`` name (and ``zoo_configs/<name>.yml``).
    :param module: the package, imported when the algorithm is used.
    :param class_name: the algorithm class in it.
    :param summary: one line for ``--help`` and the docs.
    :param default_policy: the ``policy`` key's default (one of the class's ``policy_aliases``).
    :param normalizes_itself: the class z-scores observations and scales rewards from the dataset
        itself (no ``normalize_observations`` / ``reward_shift`` keys of the runner's).
    :param own_rules: rules of the keys no other algorithm has (see :attr:`Algo.own_rules`).
    :param small: hyperparameters of a small, quick model (the contract tests').
    """

    def __init__(
        self,
        name: str,
        module: str,
        class_name: str,
        summary: str,
        default_policy: str = "MlpPolicy",
        normalizes_itself: bool = False,
        own_rules: dict[str, Rule] | None = None,
        small: dict[str, Any] | None = None,
    ):
        self.name, self.module, self.class_name, self.summary = name, module, class_name, summary
        self.default_policy, self.normalizes_itself = default_policy, normalizes_itself
        self.own_rules, self.small = dict(own_rules or {}), dict(small or {})

    def model_class(self, hyperparams: dict[str, Any]) -> type[OffPolicyAlgorithm]:
        return getattr(importlib.import_module(self.module), self.class_name)

    def policy_kwargs(
        self, data: OfflineData, ctor: dict[str, Any], own: dict[str, Any]
    ) -> dict[str, Any] | None:
        if self.normalizes_itself:
            return ctor.get("policy_kwargs")
        return super().policy_kwargs(data, ctor, own)

    def train_data(self, model: OffPolicyAlgorithm, data: OfflineData) -> Any:
        model.set_dataset(data)  # type: ignore[attr-defined]
        return data


#: the former name of :class:`PackageAlgo`, easy to confuse with the base class ``OfflineAlgorithm``
OfflineAlgo = PackageAlgo


class PLASAlgo(Algo):
    """PLAS: the zoo's keys mapped to :func:`sb3_latent.plas.make_plas` (the CVAE cached per dataset and settings)."""

    default_policy = "LatentTD3Policy"
    selecting_keys = ("variant",)

    def __init__(self, name: str, perturbation: bool, summary: str, small: dict[str, Any] | None = None):
        from sb3_latent.plas.pipeline import VARIANTS

        self.name, self.perturbation, self.summary = name, perturbation, summary
        self.variants = VARIANTS
        self.own_rules = {"variant": choice(*VARIANTS)}
        self.small = dict(small or {})

    def model_class(self, hyperparams: dict[str, Any]) -> type[OffPolicyAlgorithm]:
        from sb3_latent.plas.pipeline import plas_class

        return plas_class(hyperparams.get("variant", PLAS_KEYS["variant"]))

    def contract_settings(self) -> dict[str, dict[str, Any]]:
        if self.perturbation:
            return {self.name: dict(self.small)}
        return {f"{self.name}_{variant}": {**self.small, "variant": variant} for variant in self.variants}

    def policy_names(self, hyperparams: dict[str, Any]) -> tuple[str, ...]:
        return ("LatentTD3Policy", "MlpPolicy")  # make_plas maps both to LatentTD3Policy

    def own_keys(self) -> dict[str, Any]:
        keys = {**super().own_keys(), **PLAS_KEYS}
        if self.perturbation:
            keys["phi"] = 0.05
        return keys

    def cvae_kwargs(self, own: dict[str, Any], run_seed: int | None = None) -> dict[str, Any]:
        """``cvae_*`` keys -> ``make_plas``'s ``cvae_kwargs`` (``train_cvae``'s arguments).

        ``cvae_seed: null`` trains the CVAE with the run's own seed: one CVAE per seed, as the reference code
        (a CVAE shared by every seed makes one bad CVAE fail them all alike).
        """
        kwargs = {k[len("cvae_") :]: v for k, v in own.items() if k.startswith("cvae_") and k != "cvae_n_timesteps"}
        if kwargs.get("seed") is None:
            kwargs["seed"] = 0 if run_seed is None else int(run_seed)
        return {**kwargs, "n_steps": own["cvae_n_timesteps"]}

    def _latent(self, hyperparams: dict[str, Any], run_dir: Path | None = None) -> dict[str, Any]:
        """The latent box's settings; ``max_latent_action: auto`` is resolved at build time, and read back
        from ``run_dir`` (its ``latent_box.json``) when a trained run is wrapped or loaded."""
        from sb3_latent.plas.latent_box import AUTO, is_auto, read_latent_box

        phi = float(hyperparams.get("phi", 0.05)) if self.perturbation else 0.0
        bound = hyperparams.get("max_latent_action", PLAS_KEYS["max_latent_action"])
        if is_auto(bound):
            bound = AUTO if run_dir is None else read_latent_box(run_dir)
        return {"max_latent_action": bound if bound == AUTO else float(bound), "phi": phi}

    def _build(
        self, hyperparams: dict[str, Any], ctor: dict[str, Any], own: dict[str, Any], data: OfflineData, env: gym.Env,
        opts: BuildOptions,
    ) -> Built:  # fmt: skip
        from sb3_latent.plas import make_plas

        if opts.run_dir is None:
            raise ValueError("PLAS needs a run folder to keep its CVAE in")
        setup = make_plas(
            self.prepare_data(data, own),  # the CVAE's cache key ignores rewards: scaled ones reuse it
            variant=own["variant"],
            cvae_kwargs=self.cvae_kwargs(own, opts.seed),
            cache_dir=opts.cache_dir or Path(opts.run_dir) / "cvae_cache",
            normalize_observations=own["normalize_observations"],
            env=env,
            cvae_dir=opts.run_dir,
            policy=own["policy"],
            progress_bar=opts.progress_bar,
            **opts.model_kwargs(),
            **self._latent(hyperparams),
            **ctor,
        )
        return Built(setup.model, setup.buffer, setup.env, setup.info)

    def wrap_env(
        self, env: gym.Env, run_dir: Path, hyperparams: dict[str, Any], device: str = "cpu"
    ) -> gym.Env:
        from sb3_latent.plas.pipeline import latent_env

        return latent_env(env, Path(run_dir) / CVAE_FILE, device=device, **self._latent(hyperparams, Path(run_dir)))

    def load(
        self, path: str | Path, env: gym.Env, run_dir: Path, hyperparams: dict[str, Any], device: str = "auto"
    ) -> tuple[OffPolicyAlgorithm, gym.Env]:
        from sb3_latent.plas import load_plas

        variant = hyperparams.get("variant", PLAS_KEYS["variant"])
        latent = self._latent(hyperparams, Path(run_dir))
        return load_plas(path, env, Path(run_dir) / CVAE_FILE, variant, device=device, **latent)

    def resume_data(
        self, model: OffPolicyAlgorithm, data: OfflineData, env: gym.Env, hyperparams: dict[str, Any]
    ) -> Any:
        from sb3_latent.plas import LatentReplayBuffer, find_latent_wrapper

        _, own = self.split(hyperparams)
        wrapper = find_latent_wrapper(env)
        assert wrapper is not None
        return LatentReplayBuffer.encode(self.prepare_data(data, own), wrapper.decoder, device=model.device)

    def save_artifacts(self, model: OffPolicyAlgorithm, env: gym.Env, run_dir: Path) -> dict[str, str]:
        from sb3_latent.plas.agent import save_env_agent

        save_env_agent(Path(run_dir) / "agent", model, env)
        return {"agent": "agent", "cvae": CVAE_FILE}
