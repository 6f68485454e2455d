"""The one learning-curve plot: evaluation score against gradient (or env) steps, mean over seeds +/- one std.

``sb3-latent plot`` (:func:`plot_runs`) and the benchmark's per-dataset curves
(:mod:`sb3_latent.benchmark`) both draw with :func:`plot_curves`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from sb3_latent.zoo.runs import EVALUATIONS, find_runs, read_yaml


def read_curve(run_dir: str | Path, normalized: bool = True) -> tuple[np.ndarray, np.ndarray] | None:
    """``(timesteps, mean score per evaluation)`` of a run's ``evaluations.npz``.

    The normalized score when ``normalized`` and the run has one, else the mean return; None when
    ``normalized`` is asked for a run without reference scores, or the run has no evaluations.
    """
    path = Path(run_dir) / EVALUATIONS
    if not path.is_file():
        return None
    with np.load(path) as ev:
        if normalized:
            if "normalized_scores" not in ev:
                return None
            return np.asarray(ev["timesteps"]), np.asarray(ev["normalized_scores"]).mean(axis=1)
        return np.asarray(ev["timesteps"]), np.asarray(ev["results"]).mean(axis=1)


def plot_curves(
    groups: Mapping[str, Sequence[tuple[np.ndarray, np.ndarray]]],
    path: str | Path,
    title: str = "Evaluation during offline training",
    ylabel: str = "normalized score",
    xlabel: str = "gradient steps",
) -> Path:
    """One line per group (its runs' mean, cut to the shortest run), band +/- one std over runs."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, curves in groups.items():
        if not curves:
            continue
        n = min(len(steps) for steps, _ in curves)
        steps = curves[0][0][:n]
        values = np.stack([v[:n] for _, v in curves])
        mean = values.mean(axis=0)
        line = ax.plot(steps, mean, label=f"{label} ({len(curves)} run{'s' if len(curves) > 1 else ''})")[0]
        if len(curves) > 1:
            std = values.std(axis=0)
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_runs(paths: Sequence[str | Path], output: str | Path | None = None) -> Path:
    """Learning curves of the run folders at or below ``paths``, as a PNG.

    Runs of the same algorithm and dataset (different seeds) are one line; the normalized score
    is plotted when every run has one, else the return.
    """
    runs = find_runs(paths)
    labels = []
    for run in runs:
        args = read_yaml(run / "args.yml") if (run / "args.yml").is_file() else {}
        labels.append(f"{args.get('algo', run.parent.name)} on {args.get('dataset', run.name)}")
    normalized = all(read_curve(run, normalized=True) is not None for run in runs)
    groups: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for label, run in zip(labels, runs, strict=True):
        curve = read_curve(run, normalized=normalized)
        assert curve is not None  # find_runs only returns folders with evaluations.npz
        groups.setdefault(label, []).append(curve)
    out = Path(output) if output else Path(paths[0]) / "learning_curves.png"
    return plot_curves(groups, out, ylabel="normalized score" if normalized else "mean return")
