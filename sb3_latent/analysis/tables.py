"""What the analyses' reports share: ``mean ± std`` cells and error bars, CSV files, the sweeps' report."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class SweepReport:
    """A sweep on the benchmark grid: its training runs, its table's rows and the files written."""

    results: list  # CellResult per training run
    rows: list[dict[str, Any]]
    files: dict[str, Path]


def fmt_mean_std(mean: float, std: float, digits: int = 1) -> str:
    """``mean ± std`` with ``digits`` decimals; ``-`` when the mean is not finite."""
    return "-" if not np.isfinite(mean) else f"{mean:.{digits}f} ± {std:.{digits}f}"


def errorbar(ax: Any, xs: Sequence[float], rows: Sequence[dict[str, Any]], key: str, label: str) -> None:
    """A line of the rows' ``KEY_mean`` against ``xs``, with ``KEY_std`` error bars, on the axes ``ax``."""
    means, stds = [r[f"{key}_mean"] for r in rows], [r[f"{key}_std"] for r in rows]
    ax.errorbar(xs, means, yerr=stds, marker="o", capsize=3, label=label)


def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """``rows`` as a CSV file with a header (the benchmark's :func:`~sb3_latent.benchmark.report.to_csv`)."""
    from sb3_latent.benchmark.report import to_csv

    return to_csv(rows, path)


def write_sweep_report(
    results: Sequence[Any],
    rows: list[dict[str, Any]],
    out_dir: str | Path,
    key: str,
    stem: str,
    markdown: Callable[[Sequence[dict[str, Any]]], str],
    plot: Callable[[Sequence[dict[str, Any]], Path], Path],
) -> SweepReport:
    """The benchmark's report of the training runs (tables, curves, failures) plus the sweep's own table.

    Writes ``STEM.md`` (``markdown(rows)``), ``STEM.csv`` and ``STEM.png`` (``plot``) into ``out_dir``,
    listed in the report's files as ``KEY_md``, ``KEY_csv`` and ``KEY_png``.
    """
    from sb3_latent.benchmark.report import write_report

    out = Path(out_dir)
    files = write_report(results, out)
    files[f"{key}_md"] = out / f"{stem}.md"
    files[f"{key}_md"].write_text(markdown(rows) + "\n")
    files[f"{key}_csv"] = write_csv(rows, out / f"{stem}.csv")
    files[f"{key}_png"] = plot(rows, out / f"{stem}.png")
    return SweepReport(list(results), rows, files)
