"""Fitting PLAS's :class:`~sb3_latent.models.ConditionalVAE` to a dataset: the CVAE stage of the pipeline.

The model and its loss live in :mod:`sb3_latent.models.cvae` (plain torch); this is the loop around
them, with SB3's logger and seeding, so ``models/`` stays free of SB3.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import get_device, set_random_seed
from tqdm import tqdm  # tqdm.auto wants ipywidgets in notebooks

from sb3_latent.models.cvae import ActionData, ConditionalVAE


def train_cvae(
    data: ActionData,
    n_steps: int = 500_000,
    batch_size: int = 100,
    learning_rate: float = 1e-4,
    latent_dim: int | None = None,
    hidden_sizes: Sequence[int] = (750, 750),
    kl_weight: float = 0.5,
    normalize_observations: bool = False,
    device: th.device | str = "auto",
    seed: int | None = None,
    progress_bar: bool = True,
    logger: Logger | None = None,
    log_interval: int = 1000,
) -> ConditionalVAE:
    """Fit a :class:`ConditionalVAE` to a dataset's (observation, scaled action) pairs with Adam.

    Defaults are the reference code's: 500k steps, batch 100, lr 1e-4, KL weight 0.5, 750-750.

    :param data: Dataset with ``observations`` (N, obs_dim), ``actions`` (N, act_dim) in env
        units, ``action_space`` and ``scaled_actions()`` (e.g. ``sb3_latent.data.OfflineData``).
    :param n_steps: Number of gradient steps.
    :param batch_size: Minibatch size (sampled uniformly with replacement).
    :param learning_rate: Adam learning rate.
    :param latent_dim: Latent size; ``2 * action_dim`` when None.
    :param hidden_sizes: Hidden layer sizes of encoder and decoder.
    :param kl_weight: Weight of the KL term.
    :param normalize_observations: Store the dataset's observation mean/std in the model, which
        then normalises raw observations itself.
    :param device: Torch device ("auto": CUDA when available).
    :param seed: Seed for initialisation and batch sampling.
    :param progress_bar: Show a progress bar.
    :param logger: SB3 logger; records ``cvae/recon_loss`` and ``cvae/kl_loss`` (means over the
        last ``log_interval`` steps) and dumps at step ``k * log_interval``.
    :param log_interval: Steps between logger records.
    :return: The trained model, frozen (eval mode, ``requires_grad=False``).
    :raises FloatingPointError: as soon as a loss is NaN or infinite.
    """
    device = get_device(device)
    if seed is not None:
        set_random_seed(seed, using_cuda=device.type == "cuda")
    obs, actions = _pairs(data, device)
    model = ConditionalVAE(obs.shape[1], actions.shape[1], latent_dim=latent_dim, hidden_sizes=hidden_sizes)
    if normalize_observations:
        model.set_observation_stats(*_observation_stats(data))
    model.to(device).train()
    optimizer = th.optim.Adam(model.parameters(), lr=learning_rate)

    # Loss sums kept on the device: one host sync per log_interval, not per step.
    sums, n_logged = th.zeros(2, device=device), 0
    with tqdm(total=n_steps, desc="CVAE", unit="step", disable=not progress_bar, mininterval=0.5) as bar:
        for step in range(1, n_steps + 1):
            idx = th.randint(obs.shape[0], (batch_size,), device=device)
            loss, recon_loss, kl_loss = model.loss(obs[idx], actions[idx], kl_weight=kl_weight)
            _check_finite(loss, recon_loss, kl_loss, step, learning_rate)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

            sums[0] += recon_loss.detach()
            sums[1] += kl_loss.detach()
            n_logged += 1
            if step % log_interval == 0 or step == n_steps:
                _log_means(sums, n_logged, step, logger, bar)
                n_logged = 0
            bar.update(1)
    return model.freeze()


def _pairs(data: ActionData, device: th.device) -> tuple[th.Tensor, th.Tensor]:
    """The observations (N, obs_dim) and scaled actions (N, act_dim) as float32 tensors on ``device``."""
    obs = th.as_tensor(np.asarray(data.observations, dtype=np.float32), device=device)
    actions = th.as_tensor(np.asarray(data.scaled_actions(), dtype=np.float32), device=device)
    if obs.ndim != 2 or actions.ndim != 2 or actions.shape[0] != obs.shape[0] or obs.shape[0] == 0:
        raise ValueError(
            f"expected observations (N, obs_dim) and actions (N, act_dim), got {obs.shape}, {actions.shape}"
        )
    return obs, actions


def _observation_stats(data: ActionData) -> tuple[np.ndarray, np.ndarray]:
    """The dataset's own observation mean and std, else computed here (the std floored at 1e-3)."""
    mean, std = getattr(data, "obs_mean", None), getattr(data, "obs_std", None)
    if mean is None or std is None:
        mean, std = data.observations.mean(0), np.maximum(data.observations.std(0), 1e-3)
    return mean, std


def _check_finite(loss: th.Tensor, recon_loss: th.Tensor, kl_loss: th.Tensor, step: int, learning_rate: float) -> None:
    """Stop at the first NaN or infinite loss, with the usual remedies."""
    if not math.isfinite(loss.item()):
        raise FloatingPointError(
            f"CVAE loss became {loss.item()} at step {step} (recon={recon_loss.item()}, "
            f"kl={kl_loss.item()}); try a lower learning_rate (now {learning_rate:g}) "
            "or normalize_observations=True."
        )


def _log_means(sums: th.Tensor, n_logged: int, step: int, logger: Logger | None, bar: tqdm) -> None:
    """Record and show the mean reconstruction and KL losses since the last record, then reset the sums."""
    recon_mean, kl_mean = sums[0].item() / n_logged, sums[1].item() / n_logged
    if logger is not None:
        logger.record("cvae/recon_loss", recon_mean)
        logger.record("cvae/kl_loss", kl_mean)
        logger.dump(step)
    bar.set_postfix(recon=f"{recon_mean:.4g}", kl=f"{kl_mean:.4g}", refresh=False)
    sums.zero_()
