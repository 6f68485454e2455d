"""The ``--algo`` registry: every accepted name -> its :class:`~sb3_latent.zoo.algos.Algo` entry.

Our algorithms by name (``plas``, ``dqs``, ``td3bc``, ``iql``...), and any other SB3 / sb3-contrib
off-policy algorithm by its lower-case class name (``sac``, ``ddpg``, ``tqc``, ``crossq``).

Adding an algorithm is one package and one entry in :data:`ALGOS` (CONTRIBUTING.md): ``--algo``
(:func:`get_algo`, :func:`algo_help`), the value checks (``Algo.check``: the shared rules, the
entry's ``own_rules``, the class's ``choices`` and ``check_arguments``), the config check
(:func:`entry_problems`) and the contract tests (``Algo.contract_settings``) read it.
"""

from __future__ import annotations

import importlib

from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_latent.zoo.algos import Algo, PackageAlgo, PLASAlgo, SB3Algo
from sb3_latent.zoo.config import ConfigError

#: small networks and batches, for the contract tests (``Algo.small``)
_SMALL_MLP = {"batch_size": 32, "policy_kwargs": {"net_arch": [32, 32]}}
_SMALL_DIFFUSION = {
    "batch_size": 32,
    "policy_kwargs": {"net_arch": [32, 32], "critic_net_arch": [32, 32]},
    "n_action_candidates": 4,
}
_SMALL_PLAS = {**_SMALL_MLP, "cvae_n_timesteps": 100, "cvae_hidden_sizes": [32, 32], "cvae_batch_size": 32}

#: our algorithms and the SB3 ones with a bundled config, in ``--help`` order. One entry per
#: algorithm: the CLI, the config checks, the validation rules and the contract tests read it.
ALGOS: dict[str, Algo] = {
    "plas": PLASAlgo("plas", False, "PLAS: CVAE, then TD3 in its latent action space (Zhou et al. 2020)", _SMALL_PLAS),
    "plas_p": PLASAlgo(
        "plas_p", True, "PLAS with the perturbation layer (|delta| <= phi on the decoded action)", _SMALL_PLAS
    ),
    "dqs": PackageAlgo(
        "dqs", "sb3_latent.dqs", "DQS", "Diffusion-Q Synergy (Li et al. 2025)", "DiffusionPolicy", True,
        small=_SMALL_DIFFUSION,
    ),
    "diffusion_ql": PackageAlgo(
        "diffusion_ql", "sb3_latent.dqs", "DiffusionQL", "Diffusion-QL (Wang et al. 2023)", "DiffusionPolicy", True,
        small=_SMALL_DIFFUSION,
    ),
    "diffusion_bc": PackageAlgo(
        "diffusion_bc", "sb3_latent.dqs", "DiffusionBC", "Diffusion-BC (DQS without Q guidance)", "DiffusionPolicy",
        True, small=_SMALL_DIFFUSION,
    ),
    "bc": PackageAlgo("bc", "sb3_latent.bc", "BC", "behaviour cloning", small=_SMALL_MLP),
    "td3": SB3Algo("td3", "stable_baselines3", "TD3", "plain stock TD3 trained offline (the failure baseline)"),
    "td3bc": PackageAlgo(
        "td3bc", "sb3_latent.td3bc", "TD3BC", "TD3+BC: TD3 plus a behaviour-cloning term (Fujimoto & Gu 2021)",
        small=_SMALL_MLP,
    ),
    "iql": PackageAlgo(
        "iql", "sb3_latent.iql", "IQL", "Implicit Q-Learning (Kostrikov, Nair & Levine 2022)", small=_SMALL_MLP
    ),
}  # fmt: skip
#: SB3 / sb3-contrib names accepted besides ALGOS (off-policy, Box actions)
SB3_MODULES = ("stable_baselines3", "sb3_contrib")


def _sb3_off_policy() -> dict[str, tuple[str, str]]:
    found: dict[str, tuple[str, str]] = {}
    for module_name in SB3_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            continue
        for class_name in getattr(module, "__all__", []):
            cls = getattr(module, class_name, None)
            if isinstance(cls, type) and issubclass(cls, OffPolicyAlgorithm):
                found.setdefault(class_name.lower(), (module_name, class_name))
    return found


#: off-policy algorithms for discrete actions: sb3-latent's data layer needs Box actions
DISCRETE_ONLY = {"dqn", "qrdqn"}


def algo_names() -> list[str]:
    """Every accepted ``--algo`` value."""
    extra = [n for n in _sb3_off_policy() if n not in ALGOS and n not in DISCRETE_ONLY]
    return [*ALGOS, *sorted(extra)]


def algo_help() -> str:
    """``--algo``'s help: every registered name with its summary, then the SB3 names accepted."""
    ours = "; ".join(f"{name} ({algo.summary})" for name, algo in ALGOS.items())
    return f"{ours}; or any other SB3 / sb3-contrib off-policy algorithm by its SB3 name (sac, ddpg, tqc, crossq)"


def get_algo(name: str) -> Algo:
    """The registry entry of ``name``; a clear error naming the accepted ones otherwise."""
    key = name.lower()
    if key in ALGOS:
        return ALGOS[key]
    sb3 = _sb3_off_policy()
    if key in sb3 and key not in DISCRETE_ONLY:
        module, class_name = sb3[key]
        return SB3Algo(key, module, class_name)
    if key in DISCRETE_ONLY:
        raise ConfigError(
            f"--algo {name}: {name} needs Discrete actions, and sb3-latent's datasets have Box actions. "
            f"Accepted: {', '.join(algo_names())}."
        )
    on_policy = {"ppo", "a2c", "trpo", "ars", "ppo_lstm", "recurrentppo", "maskableppo"}
    why = " (an on-policy algorithm: it cannot learn from a fixed dataset)" if key in on_policy else ""
    raise ConfigError(f"--algo {name}: unknown algorithm{why}. Accepted: {', '.join(algo_names())}.")


def entry_problems(name: str) -> list[str]:
    """What the registry entry ``name`` lacks, one line each (none: complete).

    A complete entry has a bundled ``zoo_configs/<name>.yml`` whose every entry passes
    ``Algo.check``, and a rule for every key it accepts (the shared ``RULES``, its own
    ``own_rules`` or its class's ``choices``), for every setting of its selecting keys.
    """
    from sb3_latent.zoo.config import default_config_path, load_config_file
    from sb3_latent.zoo.validation import ALGORITHM_CHOICE, FREE_FORM

    algo, problems = get_algo(name), []
    for setting in algo.contract_settings().values():
        selecting = {k: setting[k] for k in algo.selecting_keys if k in setting}
        rules = algo.rules(selecting)
        for key in sorted(algo.valid_keys(selecting)):
            if key not in rules and key not in FREE_FORM:
                problems.append(f"{name}: key {key} has no rule (RULES, the entry's own_rules or the class's choices)")
            elif rules.get(key) is ALGORITHM_CHOICE:
                problems.append(f"{name}: key {key} is a choice its class does not list in its choices")
    path = default_config_path(name)
    if path is None:
        problems.append(f"{name}: no bundled zoo_configs/{name}.yml")
    else:
        for entry, values in load_config_file(path).items():
            try:
                algo.check(dict(values), {k: f"{path.name} [{entry}]" for k in values})
            except ConfigError as exc:
                problems.append(str(exc))
    return list(dict.fromkeys(problems))
