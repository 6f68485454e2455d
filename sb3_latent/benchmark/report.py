"""The grid's report: one row per (dataset, algorithm) over seeds, as Markdown and CSV, curves and bars,
and across datasets the suite table with rliable's aggregates and figures (:mod:`sb3_latent.benchmark.aggregates`).

The tables are pandas frames (one row per cell, grouped by dataset and algorithm); Markdown is
written by :func:`markdown_table`.

A fine-tune grid's rows and table are :mod:`sb3_latent.benchmark.online`'s; its curves are against env steps.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

if TYPE_CHECKING:
    from sb3_latent.benchmark.grid import CellResult


#: the statuses of a cell whose run finished (``skipped``: finished by an earlier grid)
FINISHED = ("done", "skipped")
KEYS = ["dataset", "algo"]


def group_cells(
    results: Sequence[CellResult],
) -> dict[tuple[str, str], tuple[list[CellResult], list[dict[str, Any]]]]:
    """(dataset, algo) -> (its cells, the summaries of those that finished), in the grid's order."""
    groups: dict[tuple[str, str], list[CellResult]] = {}
    for r in results:
        groups.setdefault((r.cell.dataset, r.cell.algo), []).append(r)
    return {key: (group, [r.summary for r in group if r.status in FINISHED]) for key, group in groups.items()}


def cells_frame(results: Sequence[CellResult]) -> pd.DataFrame:
    """One row per cell, in the grid's order: ``dataset``, ``algo``, ``status`` and a finished cell's summary values."""
    rows = [{**(r.summary if r.status in FINISHED else {}), "dataset": r.cell.dataset, "algo": r.cell.algo,
             "status": r.status} for r in results]  # fmt: skip
    return pd.DataFrame(rows, columns=None if rows else [*KEYS, "status"])


def grouped_stats(frame: pd.DataFrame, columns: dict[str, str], among: pd.Series | None = None) -> pd.DataFrame:
    """Per (dataset, algo) of ``frame`` (every group, in order) the mean and population std over its finished cells.

    :param columns: output name -> summary key: columns ``<name>_mean`` and ``<name>_std`` (NaN where no
        finished cell has a value; a key no cell has is all NaN).
    :param among: a mask of ``frame``'s rows to take the values from (default: the finished cells).
    """
    index = pd.MultiIndex.from_frame(frame[KEYS].drop_duplicates())
    ok = frame[frame["status"].isin(FINISHED) if among is None else among]
    values = ok.reindex(columns=[*KEYS, *columns.values()]).set_index(KEYS).astype(np.float64)
    groups = values.groupby(level=KEYS, sort=False)
    # numpy's mean and population std (as papers report) of each group's values: pandas' own grouped
    # reductions sum otherwise, and the committed tables' last digits would change
    mean = groups.agg(lambda v: np.mean(v.dropna().to_numpy()) if v.notna().any() else np.nan)
    std = groups.agg(lambda v: np.std(v.dropna().to_numpy()) if v.notna().any() else np.nan)
    out = pd.DataFrame(index=index)
    for name, key in columns.items():
        out[f"{name}_mean"], out[f"{name}_std"] = mean[key].reindex(index), std[key].reindex(index)
    return out


def group_counts(frame: pd.DataFrame, mask: pd.Series) -> pd.Series:
    """Per (dataset, algo) of ``frame`` (every group, in order) how many of its cells ``mask`` marks."""
    return mask.groupby([frame["dataset"], frame["algo"]], sort=False).sum().astype(int)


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
    if not results:
        return []
    frame = cells_frame(results)
    finished = frame["status"].isin(FINISHED)
    rates = {name: key for key, name in SUCCESS_KEYS.items()} if has_success_rates(results) else {}
    scores = grouped_stats(
        frame, {"final_score": "final_normalized_score", "best_score": "best_normalized_score", "final_return": "final_return", **rates}
    )
    speed = grouped_stats(frame, {"gradient_steps_per_s": "gradient_steps_per_s", "wall_s": "wall_s"})
    memory = frame[finished].reindex(columns=[*KEYS, "peak_memory_mb"]).set_index(KEYS).astype(np.float64).fillna(0.0)
    table = pd.DataFrame(
        {
            "seeds": group_counts(frame, finished),
            "failed": group_counts(frame, frame["status"] == "failed"),
            "missing": group_counts(frame, frame["status"] == "missing"),
            **scores,
            "gradient_steps_per_s": speed["gradient_steps_per_s_mean"],
            "wall_s": speed["wall_s_mean"],
            "peak_memory_mb": memory.groupby(level=KEYS, sort=False)["peak_memory_mb"].max(),
        },
        index=scores.index,
    )
    return table.reset_index().to_dict("records")


def markdown_table(frame: pd.DataFrame, align: Sequence[str] | None = None) -> str:
    """``frame`` (cells as text) as a Markdown table: its columns as the header, one unpadded line per row.

    Not ``DataFrame.to_markdown``: that needs tabulate and pads every cell to its column's width, so a
    changed value would rewrite every line of a committed table; here a row's diff is that row.
    :param align: the separator cell per column (``---``, ``---:``); default ``---``.
    """
    def line(cells: Sequence[Any]) -> str:
        return "| " + " | ".join(str(c) for c in cells) + " |"

    separator = "|" + "|".join(align or ["---"] * len(frame.columns)) + "|"
    return "\n".join([line(frame.columns), separator, *(line(row) for row in frame.itertuples(index=False))])


def plus_minus(frame: pd.DataFrame, name: str, digits: int = 1) -> list[str]:
    """``frame``'s ``<name>_mean`` and ``<name>_std`` columns as ``mean ± std`` texts."""
    return [f"{m:.{digits}f} ± {s:.{digits}f}" for m, s in zip(frame[f"{name}_mean"], frame[f"{name}_std"], strict=True)]


def seeds_text(frame: pd.DataFrame) -> list[str]:
    """The seed count of each row, with its failed and not-yet-run cells when it has any."""
    counts = frame[["seeds", "failed", "missing"]].fillna(0).astype(int)
    return [f"{n}" + (f" ({f} failed)" if f else "") + (f" ({m} not run yet)" if m else "")
            for n, f, m in counts.itertuples(index=False)]  # fmt: skip


#: the columns of :func:`aggregate`'s rows that :func:`to_markdown` reads
_TABLE_COLUMNS = ["dataset", "algo", "seeds", "failed", "missing", "final_score_mean", "final_score_std", "best_score_mean",
                  "best_score_std", "final_return_mean", "final_return_std", "gradient_steps_per_s", "wall_s", "peak_memory_mb"]  # fmt: skip


def to_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The rows of :func:`aggregate` as a Markdown table, scores as mean ± std over seeds.

    Rows with success rates (goal envs) add ``final success %`` and ``best success %`` after the
    final return (``-`` for a row without); without any, the table is as before.
    """
    success = any("final_success_mean" in r for r in rows)
    rates = [f"{name}_{stat}" for name in SUCCESS_KEYS.values() for stat in ("mean", "std")] if success else []
    frame = pd.DataFrame(list(rows)).reindex(columns=[*_TABLE_COLUMNS, *rates])
    table = pd.DataFrame({
        "dataset": frame["dataset"],
        "algorithm": frame["algo"],
        "final score": plus_minus(frame, "final_score"),
        "best score": plus_minus(frame, "best_score"),
        "final return": plus_minus(frame, "final_return", 0),
    })  # fmt: skip
    for name in SUCCESS_KEYS.values() if success else ():
        table[f"{name.replace('_', ' ')} %"] = [
            "-" if not np.isfinite(m) else f"{100 * m:.0f} ± {100 * s:.0f}"
            for m, s in zip(frame[f"{name}_mean"], frame[f"{name}_std"], strict=True)
        ]
    table["grad steps/s"] = frame["gradient_steps_per_s"].map("{:.1f}".format)
    table["wall s"] = frame["wall_s"].map("{:.0f}".format)
    table["peak MB"] = frame["peak_memory_mb"].map("{:.0f}".format)
    table["seeds"] = seeds_text(frame)
    return markdown_table(table)


def task_scores(results: Sequence[CellResult], key: str = "final_normalized_score") -> dict[str, dict[str, list[float]]]:
    """algo -> dataset -> the finished cells' ``key`` scores (one per seed), in the grid's order; Nones left out."""
    scores: dict[str, dict[str, list[float]]] = {}
    for (dataset, algo), (_, ok) in group_cells(results).items():
        scores.setdefault(algo, {})[dataset] = [float(s[key]) for s in ok if s.get(key) is not None]
    return scores


def _ci(estimate: Sequence[float]) -> str:
    return f"{estimate[0]:.1f} [{estimate[1]:.1f}, {estimate[2]:.1f}]"


def suite_markdown(
    results: Sequence[CellResult], baseline: str | None = "td3bc", reps: int = 2000, aggregates: Any = None
) -> str:
    """The suite's tables: final score per algorithm and dataset, aggregates with 95 % CIs, P(improvement) over ``baseline``.

    Aggregates (rliable's IQM, mean, median and optimality gap) pool every seed of every dataset, each
    dataset weighing the same (an algorithm missing a dataset is left out of them, and said so); CIs
    are percentile stratified-bootstrap intervals over ``reps`` replicates, seeded, so the same runs
    give the same table. ``aggregates``: :func:`aggregate_algos` of the final scores when the caller
    has them already (``write_report`` plots them too).
    """
    from sb3_latent.benchmark.aggregates import aggregate_algos, complete_algos, probability_of_improvement

    final, best = task_scores(results), task_scores(results, "best_normalized_score")
    frame = cells_frame(results)
    per_dataset = grouped_stats(frame, {"final_score": "final_normalized_score"}).reset_index()
    per_dataset["planned"] = group_counts(frame, frame["status"].notna()).to_numpy()
    per_dataset["runs"] = [len(final.get(a, {}).get(d, [])) for d, a in zip(per_dataset["dataset"], per_dataset["algo"], strict=True)]
    per_dataset["text"] = [
        "-" if not runs else text + (f" ({runs} of {planned} seeds)" if runs < planned else "")
        for text, runs, planned in zip(plus_minus(per_dataset, "final_score"), per_dataset["runs"], per_dataset["planned"], strict=True)
    ]
    datasets, algos = list(dict.fromkeys(per_dataset["dataset"])), list(final)
    by_dataset = per_dataset.pivot(index="algo", columns="dataset", values="text").reindex(index=algos, columns=datasets)
    lines = [
        "Final normalized score, mean ± std over seeds (a cell with fewer finished seeds than planned says so):",
        "",
        markdown_table(by_dataset.fillna("-").reset_index().rename(columns={"algo": "algorithm"})),
    ]
    rows, left_out = aggregates if aggregates is not None else aggregate_algos(final, reps=reps)
    best_rows = {r.algo: r for r in aggregate_algos(best, reps=reps)[0]}
    table = pd.DataFrame({
        "algorithm": [r.algo for r in rows],
        "runs": [r.n_runs for r in rows],
        "IQM final": [_ci(r.iqm) for r in rows],
        "mean final": [_ci(r.mean) for r in rows],
        "median final": [_ci(r.median) for r in rows],
        "optimality gap final": [_ci(r.optimality_gap) for r in rows],
        "IQM best": [_ci(best_rows[r.algo].iqm) if r.algo in best_rows else "-" for r in rows],
    })  # fmt: skip
    lines += [
        "",
        "Across datasets and seeds (rliable: IQM of every run's score pooled, mean and median of the per-dataset means, "
        "optimality gap below 100; each dataset weighing the same; 95 % stratified-bootstrap CIs):",
        "",
        markdown_table(table, ["---", "---:", "---", "---", "---", "---", "---"]),
    ]
    if left_out:
        lines += ["", f"Not aggregated (a dataset without a finished run): {', '.join(left_out)}."]
    complete = complete_algos(final)[0]
    if baseline in complete and len(complete) > 1:
        others = [a for a in complete if a != baseline]
        improvement = pd.DataFrame({
            "algorithm": others,
            f"P(algorithm > {baseline})": [
                _ci([100 * v for v in probability_of_improvement(complete[a], complete[baseline], reps=reps)]) + " %"
                for a in others
            ],
        })  # fmt: skip
        lines += ["", f"Probability of improvement over {baseline} (final scores; 0.5 = no difference):", "",
                  markdown_table(improvement)]  # fmt: skip
    return "\n".join(lines) + "\n"


def to_csv(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Write ``rows`` (dicts with the same keys) as a CSV file with a header (NaN as ``nan``); returns ``path``."""
    frame = pd.DataFrame(list(rows)) if rows else pd.DataFrame(columns=["dataset"])
    frame.to_csv(path, index=False, na_rep="nan")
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
    """rliable's interval-estimate figure: IQM, mean, median and optimality gap of the final scores, 95 % CIs.

    :param rows: the :class:`~sb3_latent.benchmark.aggregates.AlgoAggregate` s of the final scores.
    """
    pyplot()
    from rliable import plot_utils

    from sb3_latent.benchmark.aggregates import METRICS

    points = {r.algo: np.array([getattr(r, m)[0] for m in METRICS]) for r in rows}
    cis = {r.algo: np.array([[getattr(r, m)[i] for m in METRICS] for i in (1, 2)]) for r in rows}
    fig, _ = plot_utils.plot_interval_estimates(
        points, cis, metric_names=["IQM", "Mean", "Median", "Optimality gap"], algorithms=[r.algo for r in rows][::-1],
        xlabel="final normalized score", subfigure_width=3.4, row_height=0.5,
        xlabel_y_coordinate=-0.45 / (0.5 * max(1, len(rows))),  # in figure heights: 0.45 in below the axes
    )  # fmt: skip  # reversed: rliable draws the first algorithm at the bottom; the suite table's order, top down
    # rliable lays the figure out itself (its x label sits below the axes): no tight_layout, a tight box
    fig.savefig(path, dpi=100, bbox_inches="tight")
    pyplot().close(fig)
    return Path(path)


def plot_profiles(scores: dict[str, dict[str, list[float]]], path: Path, reps: int = 2000) -> Path:
    """rliable's performance profiles of the final scores: per algorithm the fraction of runs scoring above tau, 95 % CIs."""
    plt = pyplot()
    from rliable import plot_utils

    from sb3_latent.benchmark.aggregates import OPTIMAL_SCORE, performance_profiles

    runs = [v for by_task in scores.values() for r in by_task.values() for v in r]
    taus = np.linspace(min(0.0, *runs), max(OPTIMAL_SCORE, *runs), 101)
    profiles, cis = performance_profiles(scores, taus, reps=reps)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    plot_utils.plot_performance_profiles(
        profiles, taus, performance_profile_cis=cis, ax=ax, xlabel=r"final normalized score ($\tau$)",
        ylabel=r"fraction of runs with score $> \tau$", labelsize="medium", ticklabelsize="medium",
    )  # fmt: skip
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def write_report(results: Sequence[CellResult], out_dir: str | Path, baseline: str | None = "td3bc") -> dict[str, Path]:
    """Write ``table.md``, ``table.csv``, ``failures.md``, the curves and the bar chart into ``out_dir``.

    An offline grid with normalized scores also gets ``suite.md`` (:func:`suite_markdown`, with
    ``baseline`` for the probability of improvement) and rliable's figures, ``aggregates.png`` (interval
    estimates) and ``profiles.png`` (performance profiles); without rliable those are skipped, said so. A fine-tune grid's results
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
        try:
            from sb3_latent.benchmark.aggregates import aggregate_algos

            aggregates = aggregate_algos(task_scores(results))  # the bootstrap once, for the table and the plot
        except ImportError as exc:  # rliable is an extra: the tables above still stand
            print(f"{out}: suite.md and its figures skipped, {exc}; then rerun with --report-only", file=sys.stderr)
        else:
            files["suite_md"] = out / "suite.md"
            files["suite_md"].write_text(suite_markdown(results, baseline, aggregates=aggregates))
            files["aggregates"] = plot_aggregates(aggregates[0], out / "aggregates.png")
            files["profiles"] = plot_profiles(task_scores(results), out / "profiles.png")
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
