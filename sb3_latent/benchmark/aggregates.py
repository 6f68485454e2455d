"""Aggregate statistics across datasets and seeds, from rliable (Agarwal et al., NeurIPS 2021).

"Deep RL at the Edge of the Statistical Precipice" (https://arxiv.org/abs/2108.13264) recommends,
over a few seeds per task, and rliable (``pip install 'sb3-latent[stats]'``) computes:

- the **interquartile mean** (IQM) of all runs' scores pooled over tasks (``metrics.aggregate_iqm``:
  ``trim_mean(x, 0.25)``), robust to outlier runs yet using half the runs, unlike the median;
- the **mean** and the **median** of the per-task mean scores, and the **optimality gap**: how far
  the runs fall short of an expert score (100 normalized), scores above it counting as 100;
- **stratified bootstrap** confidence intervals (``library.StratifiedBootstrap``): each task's runs
  resampled with replacement, independently per task, percentile intervals;
- the **probability of improvement** P(X > Y): per task the Mann-Whitney U statistic over the
  n x m pairs of runs (ties a half), averaged over tasks.

Scores come as a ``{task: runs}`` mapping per algorithm (a task = a dataset, runs = its seeds'
normalized scores) and go to rliable as its (runs x tasks) matrix (:func:`score_matrix`). Every
algorithm compared must have every task; its seed count may differ between tasks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

#: task -> the normalized scores of its runs (seeds)
TaskScores = Mapping[str, Sequence[float]]
#: the optimality gap's threshold: a normalized score of 100 is the expert's
OPTIMAL_SCORE = 100.0
#: what the aggregates need, where rliable is missing
STATS_HINT = "the suite aggregates need rliable: pip install 'sb3-latent[stats]' (or rliable)"
#: the metrics of :func:`aggregate_algos`, in the order of :class:`AlgoAggregate`'s fields
METRICS = ("iqm", "mean", "median", "optimality_gap")


def _rliable() -> tuple[Any, Any]:
    """rliable's ``library`` and ``metrics`` modules; ImportError with :data:`STATS_HINT` without it."""
    try:
        from rliable import library, metrics
    except ImportError as exc:
        raise ImportError(STATS_HINT) from exc
    return library, metrics


def score_matrix(scores: TaskScores) -> np.ndarray:
    """rliable's (runs x tasks) matrix of ``scores``, tasks in sorted order, each task weighing the same.

    rliable wants as many runs on every task; a grid in progress has 3 seeds on one dataset and 1 on
    another. Each task's runs are repeated ``lcm(counts) / count`` times (``[a, a, a, b, b, b]`` beside
    ``[c, d, e]``), so a task with 1 seed counts as much as one with 3 in every pooled statistic
    (otherwise the tasks with more finished seeds would dominate the IQM). With equal counts this is
    the plain matrix of the runs.
    """
    runs = [np.asarray(scores[t], dtype=np.float64) for t in sorted(scores)]
    if not runs or any(r.size == 0 for r in runs):
        raise ValueError("aggregates need at least one run on every task")
    rows = math.lcm(*(r.size for r in runs))
    return np.stack([np.repeat(r, rows // r.size) for r in runs], axis=1)


def _counts(scores: TaskScores) -> np.ndarray:
    return np.array([len(scores[t]) for t in sorted(scores)])


def _draw(counts: np.ndarray, rows: int) -> np.ndarray:
    """Row indices (rows x tasks) of one stratified replicate of a :func:`score_matrix`: each task's own
    ``count`` runs drawn with replacement, each draw repeated as the matrix repeats that task's runs."""
    columns = []
    for n in counts:
        k = rows // n
        columns.append(np.repeat(np.random.choice(n, n, replace=True) * k, k))
    return np.stack(columns, axis=1)


def _equal_weight_bootstrap(library: Any) -> tuple[type, type]:
    """rliable's two stratified bootstraps, resampling a task's real runs where :func:`score_matrix` repeats them.

    Kept here because rliable resamples the matrix as it is: a task with 1 of 2 seeds repeated to 2
    rows would draw 2 runs from 2 rows, one seed's spread read as two seeds'. Here it draws from its
    own runs, as many as it has, then repeats them, so the CI is that of the runs that exist. With
    equal seed counts this is never used: :func:`interval_estimates` calls rliable's own function.
    """

    class EqualWeightBootstrap(library.StratifiedBootstrap):
        def __init__(self, matrix: np.ndarray, counts: np.ndarray) -> None:
            super().__init__(matrix)
            self._counts = counts

        def update_indices(self) -> tuple[np.ndarray, ...]:
            return (_draw(self._counts, self._args_shape[0]), *self._strata_indices)

    class EqualWeightIndependentBootstrap(library.StratifiedIndependentBootstrap):
        def __init__(self, *matrices: np.ndarray, counts: Sequence[np.ndarray]) -> None:
            super().__init__(*matrices)
            self._counts = list(counts)

        def update_indices(self) -> tuple[list[tuple[np.ndarray, ...]], dict[str, Any]]:
            return [
                (_draw(c, shape[0]), *strata)
                for c, shape, strata in zip(self._counts, self._args_shapes, self._args_strata_indices, strict=True)
            ], {}

    return EqualWeightBootstrap, EqualWeightIndependentBootstrap


@contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """numpy's global generator seeded, and restored after: rliable's bootstraps draw their indices from
    ``np.random`` (its ``random_state`` argument does not reach them), so this makes a table reproducible."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def interval_estimates(
    scores: TaskScores | Sequence[TaskScores],
    func: Callable[..., np.ndarray],
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """(point estimates, (2, k) percentile CIs) of ``func`` on the :func:`score_matrix` of ``scores``.

    rliable's ``library.get_interval_estimates`` with its stratified bootstrap, seeded with ``seed``;
    a sequence of several ``scores`` (P(X > Y): X's and Y's) gives ``func`` one matrix each, resampled
    independently. Seed counts that differ between tasks use :func:`_equal_weight_bootstrap`.
    """
    library, _ = _rliable()
    several = not isinstance(scores, Mapping)
    group = list(scores) if several else [scores]
    if several and len({tuple(sorted(s)) for s in group}) > 1:
        raise ValueError(f"the scores compared need the same tasks, got {[sorted(s) for s in group]}")
    matrices = [score_matrix(s) for s in group]
    counts = [_counts(s) for s in group]
    with _seeded(seed):
        if all((c == m.shape[0]).all() for c, m in zip(counts, matrices, strict=True)):
            points, cis = library.get_interval_estimates(
                {"x": matrices if several else matrices[0]}, func, reps=reps, confidence_interval_size=confidence
            )
            return np.asarray(points["x"]), np.asarray(cis["x"])
        single, independent = _equal_weight_bootstrap(library)
        boot = independent(*matrices, counts=counts) if several else single(matrices[0], counts[0])
        return np.asarray(func(*matrices)), np.asarray(boot.conf_int(func, reps=reps, size=confidence, method="percentile"))


def interquartile_mean(scores: Sequence[float] | np.ndarray) -> float:
    """IQM: rliable's ``aggregate_iqm``, the mean after dropping ``int(0.25 n)`` scores at each end."""
    x = np.asarray(scores, dtype=np.float64)
    if x.size == 0:
        raise ValueError("the interquartile mean of no scores is undefined")
    return float(_rliable()[1].aggregate_iqm(x))


def stratified_bootstrap_ci(
    scores: TaskScores,
    statistic: Callable[[np.ndarray], float],
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(point estimate, CI low, CI high) of ``statistic`` of the (runs x tasks) :func:`score_matrix`."""
    point, ci = interval_estimates(scores, lambda m: np.array([statistic(m)]), reps, confidence, seed)
    return float(point[0]), float(ci[0, 0]), float(ci[1, 0])


def probability_of_improvement_point(x: TaskScores, y: TaskScores) -> float:
    """P(X > Y): rliable's ``probability_of_improvement`` (per task the U statistic over n x m pairs, ties 1/2,
    averaged over tasks); repeating a task's runs (:func:`score_matrix`) leaves its pair fractions as they are."""
    if set(x) != set(y):
        raise ValueError(f"probability of improvement needs the same tasks, got {sorted(x)} and {sorted(y)}")
    return float(_rliable()[1].probability_of_improvement(score_matrix(x), score_matrix(y)))


def probability_of_improvement(
    x: TaskScores, y: TaskScores, reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """(P(X > Y), CI low, CI high): the CI from resampling X's and Y's runs per task, independently."""
    if set(x) != set(y):
        raise ValueError(f"probability of improvement needs the same tasks, got {sorted(x)} and {sorted(y)}")
    metrics = _rliable()[1]
    point, ci = interval_estimates(
        [x, y], lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps, confidence, seed
    )
    return float(point[0]), float(ci[0, 0]), float(ci[1, 0])


@dataclass(frozen=True)
class AlgoAggregate:
    """An algorithm's aggregates over the tasks: (point estimate, CI low, CI high) of each, its run count."""

    algo: str
    n_runs: int
    iqm: tuple[float, float, float]
    mean: tuple[float, float, float]
    median: tuple[float, float, float]
    optimality_gap: tuple[float, float, float]


def aggregate_metrics(matrix: np.ndarray) -> np.ndarray:
    """rliable's IQM, mean, median and optimality gap (threshold :data:`OPTIMAL_SCORE`) of one score matrix."""
    metrics = _rliable()[1]
    return np.array([
        metrics.aggregate_iqm(matrix),
        metrics.aggregate_mean(matrix),
        metrics.aggregate_median(matrix),
        metrics.aggregate_optimality_gap(matrix, OPTIMAL_SCORE),
    ])  # fmt: skip


def complete_algos(scores: Mapping[str, TaskScores]) -> tuple[dict[str, dict[str, list[float]]], list[str]]:
    """(algo -> its runs per task, for the algorithms with runs on every task of the grid; the others)."""
    tasks = set().union(*(set(t for t, runs in s.items() if len(runs)) for s in scores.values())) if scores else set()
    complete, left_out = {}, []
    for algo, by_task in scores.items():
        runs = {t: list(r) for t, r in by_task.items() if len(r)}
        if set(runs) == tasks:
            complete[algo] = runs
        else:
            left_out.append(algo)
    return complete, left_out


def aggregate_algos(
    scores: Mapping[str, TaskScores], reps: int = 2000, seed: int = 0
) -> tuple[list[AlgoAggregate], list[str]]:
    """IQM, mean, median and optimality gap with CIs of every algorithm that has every task of the grid.

    One bootstrap per algorithm for the four metrics (rliable's way), seeded with ``seed``.

    :param scores: algo -> task -> runs' scores.
    :return: (the aggregates, in ``scores``' order; the algorithms left out for a missing task).
    """
    complete, left_out = complete_algos(scores)
    rows = []
    for algo, by_task in complete.items():
        point, ci = interval_estimates(by_task, aggregate_metrics, reps=reps, seed=seed)
        estimates = {name: (float(point[i]), float(ci[0, i]), float(ci[1, i])) for i, name in enumerate(METRICS)}
        rows.append(AlgoAggregate(algo, sum(len(r) for r in by_task.values()), **estimates))
    return rows, left_out


def performance_profiles(
    scores: Mapping[str, TaskScores], taus: np.ndarray, reps: int = 2000, seed: int = 0
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """rliable's score distributions: per algorithm the fraction of runs scoring above each ``tau``, with CIs.

    As ``library.create_performance_profile`` computes them, on the :func:`score_matrix` (so each task
    weighs the same), for the algorithms with every task.
    """
    library, _ = _rliable()
    profiles, cis = {}, {}
    for algo, by_task in complete_algos(scores)[0].items():
        profiles[algo], cis[algo] = interval_estimates(
            by_task, lambda m: library.score_distributions(m, taus), reps=reps, seed=seed
        )
    return profiles, cis
