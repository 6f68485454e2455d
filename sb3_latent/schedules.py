"""Learning-rate schedules shared by the algorithms (SB3 schedules: progress remaining in [0, 1] -> rate)."""

from __future__ import annotations

import math

from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.utils import FloatSchedule

#: the accepted ``lr_decay`` values (IQL's actor, DQS)
LR_DECAYS = ("cosine", None)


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
    """The SB3 schedule for ``value`` and ``lr_decay``.

    :param value: A constant learning rate, or a schedule (then used as given).
    :param lr_decay: ``"cosine"`` (:class:`CosineSchedule`) or None (constant).
    """
    if callable(value):
        return value
    if lr_decay == "cosine":
        return CosineSchedule(value)
    if lr_decay is None:
        return FloatSchedule(value)
    raise ValueError(f"lr_decay must be one of cosine, None, got {lr_decay!r}")
