"""PLAS+P's perturbation range phi (PLAS, Figure 10): one labelled ``plas_p`` variant of the grid per phi."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_latent.analysis.tables import SweepReport, errorbar, fmt_mean_std, write_sweep_report
from sb3_latent.benchmark.report import pyplot, save_figure
from sb3_latent.zoo.config import ConfigError


def phi_label(phi: float) -> str:
    """The grid label of PLAS+P with perturbation range ``phi``: ``plas_p_phi0.05``."""
    return f"plas_p_phi{float(phi):g}"


def phi_specs(phis: Sequence[float]) -> list:
    """One labelled ``plas_p`` variant per phi (``phi=0``: no residual, i.e. PLAS on plas_p's settings)."""
    from sb3_latent.benchmark.grid import AlgoSpec

    bad = [p for p in phis if not (np.isfinite(p) and p >= 0)]
    if bad:
        raise ConfigError(f"phi must be >= 0 (the residual bound in [-1, 1] action units), got {bad}.")
    if len({phi_label(p) for p in phis}) != len(phis):
        raise ConfigError(f"phi values repeat: {list(phis)}.")
    return [AlgoSpec(phi_label(p), "plas_p", (("phi", f"{float(p):g}"),)) for p in phis]


def phi_table(results: Sequence[Any], phis: Sequence[float]) -> list[dict[str, Any]]:
    """One row per (dataset, phi), in the order of ``phis``: final and best score, mean ± std over seeds."""
    from sb3_latent.benchmark.report import aggregate

    by_label = {phi_label(p): float(p) for p in phis}
    rows = []
    for row in aggregate(results):
        if row["algo"] in by_label:
            rows.append({"phi": by_label[row["algo"]], **row})
    order = {label: i for i, label in enumerate(by_label)}
    return sorted(rows, key=lambda r: (r["dataset"], order[r["algo"]]))


def phi_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The rows of :func:`phi_table` as a Markdown table (phi 0 marked as PLAS)."""
    lines = ["| dataset | phi | final score | best score | final return | seeds |", "|---|---|---|---|---|---|"]
    for r in rows:
        seeds = f"{r['seeds']}" + (f" ({r['failed']} failed)" if r["failed"] else "")
        note = " (PLAS)" if r["phi"] == 0 else ""
        lines.append(
            f"| {r['dataset']} | {r['phi']:g}{note} | {fmt_mean_std(r['final_score_mean'], r['final_score_std'])} "
            f"| {fmt_mean_std(r['best_score_mean'], r['best_score_std'])} | {fmt_mean_std(r['final_return_mean'], r['final_return_std'], 0)} "
            f"| {seeds} |"
        )
    return "\n".join(lines)


def plot_phi(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Final and best normalized score (mean ± std over seeds) against phi, one panel per dataset."""
    plt = pyplot()
    datasets = sorted({r["dataset"] for r in rows}) or ["(no runs)"]
    fig, axes = plt.subplots(1, len(datasets), figsize=(5 * len(datasets), 4), squeeze=False)
    for ax, dataset in zip(axes[0], datasets, strict=True):
        ds_rows = [r for r in rows if r["dataset"] == dataset]
        phis = [r["phi"] for r in ds_rows]
        for key in ("final", "best"):
            errorbar(ax, phis, ds_rows, f"{key}_score", f"{key} score")
        ax.set(title=dataset, xlabel="phi (PLAS+P perturbation range; 0 = PLAS)", ylabel="normalized score")
        ax.grid(alpha=0.3)
        ax.legend()
    return save_figure(fig, path)


def write_phi_report(results: Sequence[Any], phis: Sequence[float], out_dir: str | Path) -> SweepReport:
    """The benchmark's report (table, curves, failures) plus ``phi_sweep.md``/``.csv``/``.png`` in ``out_dir``."""
    return write_sweep_report(results, phi_table(results, phis), out_dir, "phi", "phi_sweep", phi_markdown, plot_phi)


def phi_sweep(
    dataset: str,
    phis: Sequence[float],
    seeds: Sequence[int],
    n_timesteps: int,
    log_dir: str | Path,
    out_dir: str | Path,
    extra_args: Sequence[str] = (),
    **grid_kwargs: Any,
) -> SweepReport:
    """PLAS+P for every phi and seed on ``dataset`` (a :func:`~sb3_latent.benchmark.run_grid`), then the report.

    Every variant shares the dataset's CVAE (the grid's CVAE cache); ``grid_kwargs`` go to run_grid
    (``address``, ``num_cpus``, ``cpus_per_run``, ``gpus_per_run``).
    """
    from sb3_latent.benchmark.grid import run_grid

    results = run_grid(phi_specs(phis), [dataset], seeds, n_timesteps, log_dir, extra_args, **grid_kwargs)
    return write_phi_report(results, phis, out_dir)

