"""Aggregate statistics across datasets and seeds, in the style of rliable (Agarwal et al., NeurIPS 2021).

"Deep RL at the Edge of the Statistical Precipice" recommends, over a few seeds per task:

- the **interquartile mean** (IQM) of all runs' scores pooled over tasks: the mean of the middle
  50 % (the lowest and highest quarter dropped, as ``scipy.stats.trim_mean(x, 0.25)``), robust to
  outlier runs yet using half the runs, unlike the median;
- **stratified bootstrap** confidence intervals: resample the runs of each task with replacement,
  independently per task, recompute the statistic, take the percentile interval;
- the **probability of improvement** P(X > Y): for each task, the chance that a run of X scores
  above a run of Y (ties count a half: the Mann-Whitney U statistic over n x m pairs), averaged
  over tasks.

Scores come as a ``{task: runs}`` mapping per algorithm (a task = a dataset, runs = its seeds'
normalized scores); every algorithm compared must have every task, its seed count may differ.
Every task weighs the same in the pooled statistics whatever its seed count (a grid in progress
has 3 seeds on one dataset and 1 on another): before pooling, each task's runs are repeated up to
the least common multiple of the counts. With equal counts that is rliable's pooling exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

#: task -> the normalized scores of its runs (seeds)
TaskScores = Mapping[str, Sequence[float]]


def interquartile_mean(scores: Sequence[float] | np.ndarray) -> float:
    """IQM: the mean after dropping ``int(0.25 n)`` scores at each end of the sorted scores (``trim_mean(x, 0.25)``)."""
    x = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    if x.size == 0:
        raise ValueError("the interquartile mean of no scores is undefined")
    cut = int(0.25 * x.size)
    return float(x[cut : x.size - cut].mean())


def pooled(scores: TaskScores) -> np.ndarray:
    """All runs' scores of all tasks, one flat array (tasks in sorted order), each task weighing the same.

    A task's runs are repeated ``lcm(counts) / count`` times, so a task with 1 seed counts as much as
    one with 3 (otherwise the tasks with more finished seeds would dominate the IQM).
    """
    runs = [np.asarray(scores[t], dtype=np.float64) for t in sorted(scores)]
    common = math.lcm(*(r.size for r in runs))
    return np.concatenate([np.repeat(r, common // r.size) for r in runs])


def _resample(scores: TaskScores, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One stratified bootstrap replicate: each task's runs drawn with replacement, as many as it has."""
    out = {}
    for task in sorted(scores):
        runs = np.asarray(scores[task], dtype=np.float64)
        out[task] = runs[rng.integers(0, runs.size, runs.size)]
    return out


def stratified_bootstrap_ci(
    scores: TaskScores,
    statistic: Callable[[np.ndarray], float],
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(point estimate, CI low, CI high) of ``statistic`` of the pooled scores, percentile stratified bootstrap."""
    rng = np.random.default_rng(seed)
    point = statistic(pooled(scores))
    draws = np.array([statistic(pooled(_resample(scores, rng))) for _ in range(reps)])
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(draws, [tail, 100 - tail])
    return float(point), float(low), float(high)


def probability_of_improvement_point(x: TaskScores, y: TaskScores) -> float:
    """P(X > Y): per task the fraction of (run of X, run of Y) pairs where X scores higher (ties 1/2), averaged over tasks."""
    if set(x) != set(y):
        raise ValueError(f"probability of improvement needs the same tasks, got {sorted(x)} and {sorted(y)}")
    per_task = []
    for task in sorted(x):
        a = np.asarray(x[task], dtype=np.float64)[:, None]
        b = np.asarray(y[task], dtype=np.float64)[None, :]
        per_task.append(float(np.mean((a > b) + 0.5 * (a == b))))
    return float(np.mean(per_task))


def probability_of_improvement(
    x: TaskScores, y: TaskScores, reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """(P(X > Y), CI low, CI high): the CI from resampling X's and Y's runs per task, independently."""
    rng = np.random.default_rng(seed)
    point = probability_of_improvement_point(x, y)
    draws = np.array([probability_of_improvement_point(_resample(x, rng), _resample(y, rng)) for _ in range(reps)])
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(draws, [tail, 100 - tail])
    return point, float(low), float(high)


@dataclass(frozen=True)
class AlgoAggregate:
    """An algorithm's aggregates over the tasks: point estimate and CI of each, its run count."""

    algo: str
    n_runs: int
    iqm: tuple[float, float, float]
    mean: tuple[float, float, float]
    median: tuple[float, float, float]


def aggregate_algos(
    scores: Mapping[str, TaskScores], reps: int = 2000, seed: int = 0
) -> tuple[list[AlgoAggregate], list[str]]:
    """IQM, mean and median with CIs of every algorithm that has every task of the grid.

    :param scores: algo -> task -> runs' scores.
    :return: (the aggregates, in ``scores``' order; the algorithms left out for a missing task).
    """
    tasks = set().union(*(set(t for t, runs in s.items() if len(runs)) for s in scores.values())) if scores else set()
    rows, left_out = [], []
    for algo, by_task in scores.items():
        complete = {t: r for t, r in by_task.items() if len(r)}
        if set(complete) != tasks:
            left_out.append(algo)
            continue
        iqm, mean, median = (
            stratified_bootstrap_ci(complete, stat, reps=reps, seed=seed)
            for stat in (interquartile_mean, np.mean, np.median)
        )
        rows.append(AlgoAggregate(algo, sum(len(r) for r in complete.values()), iqm, mean, median))
    return rows, left_out
