"""Off-policy selection checked against the truth: ranks, regret@k, their bootstrap intervals, seeded rollouts.

A pool holds n candidate policies, each with a true score (the mean of seeded rollouts) and the
value a selector gives it (an OPE estimate, higher = better; NaN where the selector has none).

- :func:`spearman` / :func:`pearson` / :func:`mean_abs_error`: row-wise over the last axis of
  (..., n) arrays, entries NaN on either side left out, NaN with fewer than 3 left or a constant side.
- :func:`regret_at_k`: the truth's best minus the best true score among the k candidates the
  selector ranks first, as a share of the truth's range (max - min), in [0, 1].
- :func:`uniform_regret_at_k`: the same of k distinct candidates drawn uniformly at random, exactly
  (``E[max of k]`` over all subsets), not by sampling.
- :func:`bootstrap_indices`: resamples of the candidates (with replacement), the same for every
  selector so that differences between selectors are paired; :func:`interval`: their 95% range.
- :func:`seeded_rollouts`: one episode per reset seed, every env stepped together with one
  policy call per step, undiscounted and discounted returns.

Ties in a selector's value are broken by candidate order (the first one wins).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_latent.ope.policies import PolicyFn


def _rows(x: np.ndarray) -> np.ndarray:
    """``x`` as float64 (rows, n)."""
    x = np.asarray(x, dtype=np.float64)
    return x.reshape(-1, x.shape[-1]) if x.ndim != 2 else x


def average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks along the last axis, ties sharing the mean of their positions (``scipy.stats.rankdata``).

    NaN ranks after every number (they tie with each other), so mask them out afterwards.
    """
    shape = np.shape(x)
    rows = _rows(np.where(np.isnan(x), np.inf, x))
    n_rows, n = rows.shape
    order = np.argsort(rows, axis=1, kind="mergesort")
    ordered = np.take_along_axis(rows, order, axis=1)
    starts = np.ones(rows.shape, bool)
    starts[:, 1:] = ordered[:, 1:] != ordered[:, :-1]
    group = np.cumsum(starts, axis=1) - 1 + n * np.arange(n_rows)[:, None]  # a run of equal values, unique per row
    position = np.broadcast_to(np.arange(1, n + 1, dtype=np.float64), rows.shape)
    sums = np.bincount(group.ravel(), weights=position.ravel(), minlength=n_rows * n)
    counts = np.bincount(group.ravel(), minlength=n_rows * n)
    ranked = (sums / np.maximum(counts, 1))[group]
    out = np.empty_like(ranked)
    np.put_along_axis(out, order, ranked, axis=1)
    return out.reshape(shape)


def _masked_pearson(x: np.ndarray, y: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Pearson's r of each row over the entries in ``keep``; NaN with fewer than 3 or a constant side."""
    w = keep.astype(np.float64)
    m = w.sum(axis=1)
    safe = np.maximum(m, 1)
    dx = np.where(keep, x - (np.where(keep, x, 0).sum(axis=1) / safe)[:, None], 0.0)
    dy = np.where(keep, y - (np.where(keep, y, 0).sum(axis=1) / safe)[:, None], 0.0)
    sxx, syy = (dx**2).sum(axis=1), (dy**2).sum(axis=1)
    ok = (m >= 3) & _varies(x, keep) & _varies(y, keep)
    return np.where(ok, (dx * dy).sum(axis=1) / np.where(ok, np.sqrt(sxx * syy), 1.0), np.nan)


def _varies(x: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Whether each row takes more than one value among the entries in ``keep``."""
    return np.where(keep, x, -np.inf).max(axis=1) > np.where(keep, x, np.inf).min(axis=1)


def pearson(x: np.ndarray, y: np.ndarray) -> np.ndarray | float:
    """Pearson's r along the last axis of (..., n) arrays, NaN entries left out; a float for 1-d inputs."""
    xr, yr = np.broadcast_arrays(_rows(x), _rows(y))
    r = _masked_pearson(xr, yr, np.isfinite(xr) & np.isfinite(yr))
    return float(r[0]) if np.ndim(x) == 1 and np.ndim(y) == 1 else r


def spearman(x: np.ndarray, y: np.ndarray) -> np.ndarray | float:
    """Spearman's rho (Pearson's r of average ranks) along the last axis, among the entries finite on both sides."""
    xr, yr = np.broadcast_arrays(_rows(x), _rows(y))
    keep = np.isfinite(xr) & np.isfinite(yr)
    rx, ry = average_ranks(np.where(keep, xr, np.nan)), average_ranks(np.where(keep, yr, np.nan))
    r = _masked_pearson(rx, ry, keep)
    return float(r[0]) if np.ndim(x) == 1 and np.ndim(y) == 1 else r


def mean_abs_error(x: np.ndarray, y: np.ndarray) -> np.ndarray | float:
    """Mean ``|x - y|`` along the last axis, NaN entries left out (NaN when none is left)."""
    xr, yr = np.broadcast_arrays(_rows(x), _rows(y))
    err = np.abs(xr - yr)
    keep = np.isfinite(err)
    m = keep.sum(axis=1)
    out = np.where(m > 0, np.where(keep, err, 0).sum(axis=1) / np.maximum(m, 1), np.nan)
    return float(out[0]) if np.ndim(x) == 1 and np.ndim(y) == 1 else out


def regret_at_k(values: np.ndarray, truth: np.ndarray, k: int = 1) -> np.ndarray | float:
    """``(max truth - max truth of the k candidates with the highest values) / (max truth - min truth)``.

    Shapes (..., n); a NaN value is never picked (ranked last); NaN where the truth's range is 0 or no value is finite.
    """
    v, t = np.broadcast_arrays(_rows(values), _rows(truth))
    order = np.argsort(-np.where(np.isnan(v), -np.inf, v), axis=1, kind="stable")[:, :k]
    picked = np.take_along_axis(t, order, axis=1).max(axis=1)
    span = t.max(axis=1) - t.min(axis=1)
    ok = (span > 0) & np.isfinite(v).any(axis=1)
    out = np.where(ok, (t.max(axis=1) - picked) / np.where(ok, span, 1.0), np.nan)
    return float(out[0]) if np.ndim(values) == 1 and np.ndim(truth) == 1 else out


def uniform_regret_at_k(truth: np.ndarray, k: int = 1) -> np.ndarray | float:
    """:func:`regret_at_k` of k distinct candidates drawn uniformly at random, in expectation, exactly.

    With the truth sorted ascending, ``t_(i)`` is the best of the k drawn with probability
    ``C(i - 1, k - 1) / C(n, k)``; k = 1 gives ``(max - mean) / (max - min)``.
    """
    t = np.sort(_rows(truth), axis=1)
    n = t.shape[1]
    k = min(k, n)
    weights = np.array([math.comb(i - 1, k - 1) for i in range(1, n + 1)], dtype=np.float64) / math.comb(n, k)
    expected = (t * weights).sum(axis=1)
    span = t[:, -1] - t[:, 0]
    out = np.where(span > 0, (t[:, -1] - expected) / np.where(span > 0, span, 1.0), np.nan)
    return float(out[0]) if np.ndim(truth) == 1 else out


def bootstrap_indices(n: int, n_resamples: int, seed: int = 0) -> np.ndarray:
    """(n_resamples, n) resamples with replacement of n candidates, seeded."""
    return np.random.default_rng(seed).integers(0, n, (n_resamples, n))


def interval(samples: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """The central ``level`` range of bootstrap ``samples`` (percentiles, NaN samples left out)."""
    finite = np.asarray(samples, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return float("nan"), float("nan")
    low, high = np.percentile(finite, [50 * (1 - level), 50 * (1 + level)])
    return float(low), float(high)


def seeded_rollouts(policy_fn: PolicyFn, envs: Sequence[Any], seeds: Sequence[int], gamma: float) -> dict[str, np.ndarray]:
    """One episode in ``envs[i]`` from ``reset(seed=seeds[i])`` for every i, acting ``policy_fn`` until each ends.

    Every step calls ``policy_fn`` once, on the observations (B, obs_dim) float32 of the episodes
    still running, and steps their envs with its env actions (B, act_dim).

    :return: ``returns`` (n,) the sums of rewards, ``discounted`` (n,) ``sum_t gamma^t r_t``,
        ``lengths`` (n,) the steps, ``terminated`` (n,) whether each ended by termination.
    """
    if len(envs) < len(seeds):
        raise ValueError(f"{len(seeds)} seeds need as many envs, got {len(envs)}.")
    n = len(seeds)
    obs = [np.asarray(envs[i].reset(seed=int(seeds[i]))[0], dtype=np.float32).reshape(-1) for i in range(n)]
    returns, discounted = np.zeros(n), np.zeros(n)
    lengths, terminated = np.zeros(n, np.int64), np.zeros(n, bool)
    running = list(range(n))
    while running:
        actions = np.asarray(policy_fn(np.stack([obs[i] for i in running])))
        still = []
        for i, action in zip(running, actions, strict=True):
            o, reward, term, trunc, _ = envs[i].step(action)
            returns[i] += float(reward)
            discounted[i] += gamma ** lengths[i] * float(reward)
            lengths[i] += 1
            obs[i] = np.asarray(o, dtype=np.float32).reshape(-1)
            if term or trunc:
                terminated[i] = bool(term)
            else:
                still.append(i)
        running = still
    return {"returns": returns, "discounted": discounted, "lengths": lengths, "terminated": terminated}
