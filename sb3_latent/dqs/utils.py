"""What DQS's training uses besides the update itself: argument checks, the divergence check and the logged means."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

# Saved DQS models pickle their learning-rate schedule by this path.
from sb3_latent.schedules import CosineSchedule  # noqa: F401

#: DQS's ``q_guidance`` values (see :class:`~sb3_latent.dqs.DQS`)
Q_GUIDANCES = ("late", "late_as_published", "full", "none")
#: DQS's ``target_update`` values
TARGET_UPDATES = ("polyak", "as_published")


def resolve_target_update(q_guidance: str, target_update: str | None) -> str:
    """``target_update`` itself, or for None: ``"as_published"`` with ``q_guidance="late_as_published"``, else ``"polyak"``."""
    if target_update is not None:
        return target_update
    return "as_published" if q_guidance == "late_as_published" else "polyak"


def late_level(late_fraction: float, n_steps: int) -> int:
    """The late variants' noise level n = int(late_fraction * T), at most T - 1 (level T does not exist)."""
    return min(int(late_fraction * n_steps), n_steps - 1)


def check_late_level(q_guidance: str, late_fraction: float, n_steps: int) -> None:
    """Raise :class:`ValueError` for ``q_guidance="late_as_published"`` with a noise level n < 1: its one
    denoising step is labelled n - 1."""
    n = late_level(late_fraction, n_steps)
    if q_guidance == "late_as_published" and n < 1:
        raise ValueError(
            f"q_guidance='late_as_published' needs a noise level min(int(late_fraction * n_diffusion_steps), "
            f"n_diffusion_steps - 1) >= 1, got min(int({late_fraction:g} * {n_steps}), {n_steps - 1}) = {n}: "
            "raise late_fraction or n_diffusion_steps"
        )


def late_chain(late_fraction: float, n_steps: int, late_final_step: bool | None, level0_is_clean: bool) -> tuple[int, bool]:
    """The late variants' noise level (:func:`late_level`), and whether ``"late"``'s chain stops at level 0
    (``late_final_step`` False, or None where level 0 is already clean, and n >= 1)."""
    level = late_level(late_fraction, n_steps)
    final_step = not level0_is_clean if late_final_step is None else late_final_step
    # From level 0 the final step is the only one, so it always stays there.
    return level, not final_step and level >= 1


def record_train_means(
    logger: Any, means: Sequence[float], max_abs_q: float, trains_critic: bool, q_guidance: str, learning_rate: float, n_updates: int
) -> None:
    """Record one ``train()`` call's means (``bc_loss``, ``q_loss``, ``actor_q_loss``, ``mean_q``, ``actor_grad_norm``,
    ``critic_grad_norm``, in that order), max |Q|, the learning rate and the update count as ``train/*``, leaving out
    what the call did not train."""
    names = ["bc_loss", "q_loss", "actor_q_loss", "mean_q", "actor_grad_norm", "critic_grad_norm"]
    for name, value in zip(names, means, strict=False):
        if name in ("q_loss", "mean_q", "critic_grad_norm") and not trains_critic:
            continue
        if name == "actor_q_loss" and q_guidance == "none":
            continue
        logger.record(f"train/{name}", value)
    if trains_critic:
        logger.record("train/max_abs_q", max_abs_q)
    logger.record("train/learning_rate", learning_rate)
    logger.record("train/n_updates", n_updates, exclude="tensorboard")


class CriticDivergenceError(RuntimeError):
    """The critic diverged: its loss or Q values are not finite, or |Q| exceeds ``q_divergence_bound``.

    Raised from ``train()`` before the diverged weights reach any checkpoint or callback, so the
    last checkpoint saved is the last good one.
    """


def check_critic(mean_critic_loss: float, max_abs_q: float, q_bound: float, n_updates: int) -> None:
    """Raise :class:`CriticDivergenceError` unless the loss and max |Q| are finite and max |Q| <= ``q_bound``.

    :param mean_critic_loss: Mean critic loss over the ``train()`` call (scaled reward units squared).
    :param max_abs_q: Largest |Q| seen in the call (scaled reward units).
    :param q_bound: The bound on |Q| (``DQS.q_bound_``).
    :param n_updates: Gradient steps so far, for the message.
    """
    if math.isfinite(mean_critic_loss) and math.isfinite(max_abs_q) and max_abs_q <= q_bound:
        return
    raise CriticDivergenceError(
        f"Critic diverged by gradient step {n_updates}: mean critic loss {mean_critic_loss:.4g}, "
        f"max |Q| {max_abs_q:.4g} (bound {q_bound:.4g}). The weights in memory are not usable; "
        "the last checkpoint is the last good model. Lower eta or the learning rate, enable "
        "grad_norm clipping, or check the reward scale."
    )


def default_q_bound(rewards: np.ndarray, reward_scale: float, reward_shift: float, gamma: float) -> float:
    """DQS's default ``q_divergence_bound``: 10 * max|r| / (1 - gamma) of the scaled rewards (no Q can exceed
    max|r| / (1 - gamma)); max|r| is 1 for no rewards and at least 1e-3."""
    scaled = rewards.astype(np.float64) * reward_scale + reward_shift
    r_max = float(np.abs(scaled).max()) if len(scaled) else 1.0
    return 10.0 * max(r_max, 1e-3) / (1.0 - gamma)
