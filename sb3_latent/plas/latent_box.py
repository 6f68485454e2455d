"""The latent box read off the data: ``max_latent_action: auto``.

TD3's actor ends in ``tanh`` and, on our Walker2d suite, pins 74-91 % of its latent components at
the box's edge (the ``plas/latent_edge_share`` log). So the box's corners are where the policy acts,
and a box wider than the encoder's reach asks the decoder for latents it never saw. How far the
encoder reaches differs by dataset: a CVAE that hardly uses its latent (Walker2d medium-expert:
KL 0.1 nats, 2 of 12 dimensions in use) puts 99 % of the data's means within 1.2-1.3, one that uses
six dimensions (HalfCheetah, Walker2d medium-replay) within 2.1-2.2.

``auto`` takes the bound that holds :data:`AUTO_QUANTILE` of the data's encoder means in every
dimension at once: the quantile of ``max_j |mu_j(s, a)|`` over the dataset's transitions. On the
committed suite it lost to the fixed default of 1.0 (Walker2d medium-expert 35.3 against 86.7 over
3 seeds; benchmarks/README.md, "PLAS on the suite"): an option, not the default.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_latent.models.cvae import ConditionalVAE

#: ``max_latent_action`` value that reads the bound off the data
AUTO = "auto"
#: share of the data's encoder means inside the ``auto`` box (``max_j |mu_j|`` at or below the bound)
AUTO_QUANTILE = 0.99
#: file in a PLAS run folder recording the bound ``auto`` resolved to
LATENT_BOX_FILE = "latent_box.json"


def data_latent_bound(
    cvae: ConditionalVAE,
    observations: np.ndarray,
    scaled_actions: np.ndarray,
    quantile: float = AUTO_QUANTILE,
    n_samples: int = 50_000,
    seed: int = 0,
) -> float:
    """The bound holding ``quantile`` of the encoder means ``mu(s, a)`` in every latent dimension.

    :param observations: (N, obs_dim) raw observations of the dataset.
    :param scaled_actions: (N, action_dim) the dataset's actions scaled to [-1, 1], as the CVAE saw them.
    :param quantile: Share of transitions whose ``max_j |mu_j(s, a)|`` lies at or below the bound, in (0, 1].
    :param n_samples: Transitions measured (a seeded random subset when the dataset is larger).
    :return: The bound, > 0, rounded to 3 decimals (a stable key for the box).
    """
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"quantile must be in (0, 1], got {quantile}")
    n = len(observations)
    if n == 0:
        raise ValueError("the dataset has no transitions to read the latent box off")
    idx = np.random.default_rng(seed).choice(n, n_samples, replace=False) if n > n_samples else np.arange(n)
    device = next(cvae.parameters()).device
    with th.no_grad():
        obs = th.as_tensor(observations[idx], dtype=th.float32, device=device)
        actions = th.as_tensor(scaled_actions[idx], dtype=th.float32, device=device)
        reach = cvae.encode_mean(obs, actions).abs().amax(dim=1)
    bound = float(th.quantile(reach.float().cpu(), quantile))
    return max(round(bound, 3), 1e-3)


def is_auto(max_latent_action: Any) -> bool:
    """Whether a ``max_latent_action`` setting asks for the bound read off the data."""
    return isinstance(max_latent_action, str) and max_latent_action.strip().lower() == AUTO


def write_latent_box(run_dir: str | Path, bound: float) -> Path:
    """Record the bound ``auto`` resolved to in ``run_dir/latent_box.json`` (read back when the run is loaded)."""
    path = Path(run_dir) / LATENT_BOX_FILE
    record = {"max_latent_action": float(bound), "rule": "quantile of max_j |mu_j(s, a)| over the data",
              "quantile": AUTO_QUANTILE}  # fmt: skip
    path.write_text(json.dumps(record, indent=2) + "\n")
    return path


def read_latent_box(run_dir: str | Path) -> float:
    """The bound a run's ``auto`` resolved to.

    :raises FileNotFoundError: the run folder has no ``latent_box.json`` (a run made before ``auto``).
    """
    path = Path(run_dir) / LATENT_BOX_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: this run's max_latent_action is 'auto' but its bound was not recorded; "
                                "pass the bound it trained with (--hyperparams max_latent_action:B)")  # fmt: skip
    return float(json.loads(path.read_text())["max_latent_action"])
