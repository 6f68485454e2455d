"""rl-zoo style training: per-dataset YAML hyperparameters, run folders, ``train`` / ``enjoy`` / ``plot``.

- :mod:`~sb3_latent.zoo.config`: YAML files and values; :mod:`~sb3_latent.zoo.algos`: the ``--algo`` registry;
- :mod:`~sb3_latent.zoo.runs`: run folders (names, files, loading one back);
- :mod:`~sb3_latent.zoo.training`, :mod:`~sb3_latent.zoo.rollout`, :mod:`~sb3_latent.zoo.plotting`: the commands' functions.
"""

from __future__ import annotations

from sb3_latent._lazy import lazy_getattr
from sb3_latent.zoo.config import ConfigError

__all__ = ["ConfigError", "TrainArgs", "enjoy", "get_algo", "load_run", "plot_runs", "train"]

#: public name -> module holding it; loaded on first use, so `sb3-latent --help` stays quick (no torch)
_LAZY = {
    "TrainArgs": "training",
    "train": "training",
    "enjoy": "rollout",
    "plot_runs": "plotting",
    "load_run": "runs",
    "get_algo": "registry",
}

__getattr__ = lazy_getattr(__name__, _LAZY)
