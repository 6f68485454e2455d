"""What DQS's training uses besides the update itself: learning-rate schedules and the divergence check."""

from __future__ import annotations

import math

from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.utils import FloatSchedule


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


class CosineSchedule:
    """SB3 learning-rate schedule ``lr(p) = lr0 * (1 + cos(pi * (1 - p))) / 2`` of progress remaining p.

    At gradient step k of K this is ``torch.optim.lr_scheduler.CosineAnnealingLR(T_max=K)`` after k
    steps: lr0 at the start, 0 at the end. A class, not a lambda, so it pickles with the model.
    """

    def __init__(self, initial_value: float):
        self.initial_value = float(initial_value)

    def __call__(self, progress_remaining: float) -> float:
        return self.initial_value * 0.5 * (1.0 + math.cos(math.pi * (1.0 - progress_remaining)))

    def __repr__(self) -> str:
        return f"CosineSchedule({self.initial_value})"


def make_lr_schedule(value: float | Schedule, lr_decay: str | None) -> Schedule:
    """The SB3 schedule (progress remaining in [0, 1] -> learning rate) for ``value`` and ``lr_decay``.

    :param value: A constant learning rate, or a schedule (then used as given).
    :param lr_decay: ``"cosine"`` (:class:`CosineSchedule`) or None (constant).
    """
    if callable(value):
        return value  # a user schedule is used as given
    if lr_decay == "cosine":
        return CosineSchedule(value)
    if lr_decay is None:
        return FloatSchedule(value)
    raise ValueError(f"lr_decay must be 'cosine' or None, got {lr_decay!r}")
