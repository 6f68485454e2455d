"""The grid's report: one row per (dataset, algorithm) over seeds, as Markdown and CSV, curves and bars,
and across datasets the suite table with rliable-style aggregates (:mod:`sb3_latent.benchmark.aggregates`).

A fine-tune grid's rows and table are :mod:`sb3_latent.benchmark.online`'s; its curves are against env steps.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from sb3_latent.benchmark.grid import CellResult


def mean_std(values: list[float | None]) -> tuple[float, float]:
    """Mean and population std of the values that are not None (NaN, NaN when none is)."""
    arr = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if arr.size == 0:
        return float("nan"), float("nan")
    return float(arr.mean()), float(arr.std())


def group_cells(
    results: Sequence[CellResult],
) -> dict[tuple[str, str], tuple[list[CellResult], list[dict[str, Any]]]]:
    """(dataset, algo) -> (its cells, the summaries of those that finished), in the grid's order."""
    groups: dict[tuple[str, str], list[CellResult]] = {}
    for r in results:
        groups.setdefault((r.cell.dataset, r.cell.algo), []).append(r)
    return {key: (group, [r.summary for r in group if r.status in ("done", "skipped")]) for key, group in groups.items()}


#: summary.json's success rates (goal envs: fractions of evaluation episodes) -> the row keys they aggregate to
SUCCESS_KEYS = {"final_success_rate": "final_success", "best_success_rate": "best_success"}


def has_success_rates(results: Sequence[CellResult]) -> bool:
    """Whether any finished cell's summary reports a success rate (the tables then get success columns)."""
    return any(s.get(key) is not None for _, ok in group_cells(results).values() for s in ok for key in SUCCESS_KEYS)


def aggregate(results: Sequence[CellResult]) -> list[dict[str, Any]]:
    """One row per (dataset, algo): scores as mean and std over seeds (population std, as papers report).

    When any cell reports a success rate (goal envs), every row also has ``final_success_mean``,
    ``final_success_std``, ``best_success_mean`` and ``best_success_std`` (fractions, as in
    ``summary.json``; NaN for a row whose cells report none); otherwise those keys are absent.
    """
    success = has_success_rates(results)
    rows = []
    for (dataset, algo), (group, ok) in group_cells(results).items():
        final = mean_std([s.get("final_normalized_score") for s in ok])
        best = mean_std([s.get("best_normalized_score") for s in ok])
        ret = mean_std([s.get("final_return") for s in ok])
        rates: dict[str, float] = {}
        for key, name in SUCCESS_KEYS.items() if success else ():
            rates[f"{name}_mean"], rates[f"{name}_std"] = mean_std([s.get(key) for s in ok])
        rows.append(
            {
                "dataset": dataset,
                "algo": algo,
                "seeds": len(ok),
                "failed": sum(r.status == "failed" for r in group),
                "missing": sum(r.status == "missing" for r in group),
                "final_score_mean": final[0],
                "final_score_std": final[1],
                "best_score_mean": best[0],
                "best_score_std": best[1],
                "final_return_mean": ret[0],
                "final_return_std": ret[1],
                **rates,
                "gradient_steps_per_s": mean_std([s.get("gradient_steps_per_s") for s in ok])[0],
                "wall_s": mean_std([s.get("wall_s") for s in ok])[0],
                "peak_memory_mb": max([s.get("peak_memory_mb") or 0.0 for s in ok], default=float("nan")),
            }
        )
    return rows


def _percent(mean: float, std: float) -> str:
    """A success rate (fraction) as ``80 ± 10`` percent; ``-`` when no cell of the row reports one."""
    return "-" if not np.isfinite(mean) else f"{100 * mean:.0f} ± {100 * std:.0f}"


def to_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The rows of :func:`aggregate` as a Markdown table, scores as mean ± std over seeds.

    Rows with success rates (goal envs) add ``final success %`` and ``best success %`` after the
    final return (``-`` for a row without); without any, the table is as before.
    """
    success = any("final_success_mean" in r for r in rows)
    extra = " final success % | best success % |" if success else ""
    head = f"| dataset | algorithm | final score | best score | final return |{extra} grad steps/s | wall s | peak MB | seeds |"
    lines = [head, "|---|---|---|---|---|" + ("---|---|" if success else "") + "---|---|---|---|"]
    for r in rows:
        seeds = f"{r['seeds']}" + (f" ({r['failed']} failed)" if r["failed"] else "")
        seeds += f" ({r['missing']} not run yet)" if r.get("missing") else ""
        rates = ""
        if success:
            rates = " | ".join(
                _percent(r.get(f"{name}_mean", float("nan")), r.get(f"{name}_std", float("nan")))
                for name in SUCCESS_KEYS.values()
            ) + " |"  # fmt: skip
        lines.append(
            f"| {r['dataset']} | {r['algo']} | {r['final_score_mean']:.1f} ± {r['final_score_std']:.1f} "
            f"| {r['best_score_mean']:.1f} ± {r['best_score_std']:.1f} | {r['final_return_mean']:.0f} ± {r['final_return_std']:.0f} |"
            + (f" {rates}" if success else "")
            + f" {r['gradient_steps_per_s']:.1f} | {r['wall_s']:.0f} | {r['peak_memory_mb']:.0f} | {seeds} |"
        )
    return "\n".join(lines)


def task_scores(results: Sequence[CellResult], key: str = "final_normalized_score") -> dict[str, dict[str, list[float]]]:
    """algo -> dataset -> the finished cells' ``key`` scores (one per seed), in the grid's order; Nones left out."""
    scores: dict[str, dict[str, list[float]]] = {}
    for (dataset, algo), (_, ok) in group_cells(results).items():
        scores.setdefault(algo, {})[dataset] = [float(s[key]) for s in ok if s.get(key) is not None]
    return scores


def _ci(estimate: tuple[float, float, float]) -> str:
    return f"{estimate[0]:.1f} [{estimate[1]:.1f}, {estimate[2]:.1f}]"


def suite_markdown(
    results: Sequence[CellResult], baseline: str | None = "td3bc", reps: int = 2000, aggregates: Any = None
) -> str:
    """The suite's tables: final score per algorithm and dataset, aggregates with 95 % CIs, P(improvement) over ``baseline``.

    Aggregates pool every seed of every dataset (an algorithm missing a dataset is left out of
    them, and said so); CIs are percentile stratified-bootstrap intervals over ``reps`` replicates,
    seeded, so the same runs give the same table. ``aggregates``: :func:`aggregate_algos` of the
    final scores when the caller has them already (``write_report`` plots them too).
    """
    from sb3_latent.benchmark.aggregates import aggregate_algos, probability_of_improvement

    final, best = task_scores(results), task_scores(results, "best_normalized_score")
    datasets = list(dict.fromkeys(r.cell.dataset for r in results))
    planned = {key: len(group) for key, (group, _) in group_cells(results).items()}
    lines = [
        "Final normalized score, mean ± std over seeds (a cell with fewer finished seeds than planned says so):",
        "",
        "| algorithm | " + " | ".join(datasets) + " |",
        "|---|" + "---|" * len(datasets),
    ]
    for algo, by_task in final.items():
        cells = []
        for dataset in datasets:
            runs = by_task.get(dataset, [])
            mean, std = mean_std(list(runs))
            text = "-" if not runs else f"{mean:.1f} ± {std:.1f}"
            expected = planned.get((dataset, algo), 0)
            cells.append(text + (f" ({len(runs)} of {expected} seeds)" if runs and len(runs) < expected else ""))
        lines.append(f"| {algo} | " + " | ".join(cells) + " |")
    rows, left_out = aggregates if aggregates is not None else aggregate_algos(final, reps=reps)
    best_rows = {r.algo: r for r in aggregate_algos(best, reps=reps)[0]}
    lines += [
        "",
        "Across datasets and seeds (every run's score pooled, each dataset weighing the same; 95 % stratified-bootstrap CIs, rliable style):",
        "",
        "| algorithm | runs | IQM final | mean final | median final | IQM best |",
        "|---|---:|---|---|---|---|",
    ]
    for r in rows:
        iqm_best = _ci(best_rows[r.algo].iqm) if r.algo in best_rows else "-"
        lines.append(f"| {r.algo} | {r.n_runs} | {_ci(r.iqm)} | {_ci(r.mean)} | {_ci(r.median)} | {iqm_best} |")
    if left_out:
        lines += ["", f"Not aggregated (a dataset without a finished run): {', '.join(left_out)}."]
    complete = {r.algo for r in rows}
    final = {algo: {t: runs for t, runs in by_task.items() if runs} for algo, by_task in final.items()}  # run tasks
    if baseline in complete and len(complete) > 1:
        lines += ["", f"Probability of improvement over {baseline} (final scores; 0.5 = no difference):", "",
                  "| algorithm | P(algorithm > " + baseline + ") |", "|---|---|"]  # fmt: skip
        for algo in (a for a in final if a in complete and a != baseline):
            lines.append(f"| {algo} | {_ci(tuple(100 * v for v in probability_of_improvement(final[algo], final[baseline], reps=reps)))} % |")
    return "\n".join(lines) + "\n"


def to_csv(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Write ``rows`` (dicts with the same keys) as a CSV file with a header; returns ``path``."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["dataset"])
        writer.writeheader()
        writer.writerows(rows)
    return path


def plot_learning_curves(results: Sequence[CellResult], out_dir: Path) -> list[Path]:
    """One PNG per dataset, ``curves_<dataset slug>.png``: evaluation score per algorithm, mean +/- std over seeds.

    The normalized score when every run on the dataset has one, else the mean return; against
    gradient steps, or env steps for a fine-tune grid (whose first evaluation, at step 0, is the offline score).
    """
    online = any(r.online for r in results)
    from sb3_latent.zoo.plotting import plot_curves, read_curve
    from sb3_latent.zoo.runs import dataset_slug

    paths = []
    for dataset in sorted({r.cell.dataset for r in results}):
        on_dataset = [r for r in results if r.cell.dataset == dataset]
        runs = {
            algo: [r.run_dir for r in on_dataset if r.cell.algo == algo and r.run_dir and read_curve(r.run_dir, False)]
            for algo in sorted({r.cell.algo for r in on_dataset})
        }
        normalized = all(read_curve(run) is not None for group in runs.values() for run in group)
        curves = {algo: [read_curve(run, normalized) for run in group] for algo, group in runs.items()}
        ylabel = "normalized score" if normalized else "mean return"
        title, xlabel = (f"{dataset}: fine-tuning online", "env steps") if online else (dataset, "gradient steps")
        path = out_dir / f"curves_{dataset_slug(dataset)}.png"
        paths.append(plot_curves(curves, path, title=title, ylabel=ylabel, xlabel=xlabel))
    return paths


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path) -> Path:
    """Lay ``fig`` out, write it to ``path`` (100 dpi) and close it; returns the path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_bars(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """A bar chart of the final normalized score (mean ± std) per dataset and algorithm."""
    plt = pyplot()
    datasets = sorted({r["dataset"] for r in rows})
    algos = sorted({r["algo"] for r in rows})
    width = 0.8 / max(1, len(algos))
    fig, ax = plt.subplots(figsize=(max(6, 2 * len(datasets)), 4))
    for i, algo in enumerate(algos):
        by_ds = {r["dataset"]: r for r in rows if r["algo"] == algo}
        means = [by_ds[d]["final_score_mean"] if d in by_ds else np.nan for d in datasets]
        stds = [by_ds[d]["final_score_std"] if d in by_ds else 0.0 for d in datasets]
        ax.bar(np.arange(len(datasets)) + i * width, means, width, yerr=stds, label=algo, capsize=2)
    ax.set_xticks(np.arange(len(datasets)) + width * (len(algos) - 1) / 2, datasets, rotation=15, fontsize=8)
    ax.set(ylabel="final normalized score")
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_aggregates(rows: Sequence[Any], path: Path) -> Path:
    """rliable's interval-estimate plot: IQM and mean of the final scores per algorithm, 95 % bootstrap CIs as bars.

    :param rows: the :class:`~sb3_latent.benchmark.aggregates.AlgoAggregate` s of the final scores.
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(8, 0.4 * max(3, len(rows)) + 1), sharey=True)
    y = np.arange(len(rows))
    for ax, name in zip(axes, ("iqm", "mean"), strict=True):
        est = np.array([getattr(r, name) for r in rows]).reshape(-1, 3)
        ax.barh(y, est[:, 2] - est[:, 1], left=est[:, 1], height=0.6, alpha=0.5)
        ax.plot(est[:, 0], y, "k|", markersize=12)
        ax.set(xlabel=f"{'IQM' if name == 'iqm' else 'mean'} final normalized score")
    axes[0].set_yticks(y, [r.algo for r in rows])
    axes[0].invert_yaxis()  # the suite table's order, top down
    return save_figure(fig, path)


def write_report(results: Sequence[CellResult], out_dir: str | Path, baseline: str | None = "td3bc") -> dict[str, Path]:
    """Write ``table.md``, ``table.csv``, ``failures.md``, the curves and the bar chart into ``out_dir``.

    An offline grid with normalized scores also gets ``suite.md`` (:func:`suite_markdown`, with
    ``baseline`` for the probability of improvement). A fine-tune grid's results
    (``CellResult.online``) get its own table (:mod:`sb3_latent.benchmark.online`).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if any(r.online for r in results):
        from sb3_latent.benchmark.online import aggregate_online, online_markdown

        rows, table = aggregate_online(results), online_markdown
    else:
        rows, table = aggregate(results), to_markdown
    files = {"table_md": out / "table.md", "table_csv": out / "table.csv", "bars": out / "scores.png"}
    files["table_md"].write_text(table(rows) + "\n")
    to_csv(rows, files["table_csv"])
    plot_bars(rows, files["bars"])
    if not any(r.online for r in results) and any(runs for by in task_scores(results).values() for runs in by.values()):
        files["suite_md"] = out / "suite.md"
        from sb3_latent.benchmark.aggregates import aggregate_algos

        aggregates = aggregate_algos(task_scores(results))  # the bootstrap once, for the table and the plot
        files["suite_md"].write_text(suite_markdown(results, baseline, aggregates=aggregates))
        files["aggregates"] = plot_aggregates(aggregates[0], out / "aggregates.png")
    for path in plot_learning_curves(results, out):
        files[path.stem] = path
    failed = [r for r in results if r.status == "failed"]
    if failed:
        files["failures"] = out / "failures.md"
        files["failures"].write_text(
            "\n".join(f"- {r.cell.name}: log {r.log_path}\n\n```\n{(r.error or '')[-800:]}\n```" for r in failed) + "\n"
        )
    cells = [{"algo": r.cell.algo, **asdict(r.cell), "status": r.status, "run_dir": r.run_dir} for r in results]
    (out / "cells.json").write_text(json.dumps(cells, indent=1))
    return files
