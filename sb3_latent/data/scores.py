"""D4RL's normalized score, the one place it is computed."""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np


def normalized_score(returns: float | np.ndarray, ref_min_score: float, ref_max_score: float) -> np.ndarray:
    """``100 * (R - ref_min) / (ref_max - ref_min)`` of raw env returns, float64, same shape as ``returns``.

    0 is the reference poor (random) policy, 100 the reference expert.
    """
    lo, hi = float(ref_min_score), float(ref_max_score)
    return 100.0 * (np.asarray(returns, dtype=np.float64) - lo) / (hi - lo)


def make_score_fn(
    ref_min_score: float | None, ref_max_score: float | None
) -> Callable[[float | np.ndarray], np.ndarray] | None:
    """:func:`normalized_score` with these references bound (picklable), or None when either is missing."""
    if ref_min_score is None or ref_max_score is None:
        return None
    return functools.partial(normalized_score, ref_min_score=float(ref_min_score), ref_max_score=float(ref_max_score))
