"""The PLAS ablation table from committed cell records: final / best scores and the critic's peak Q.

    python benchmarks/plas_table.py "default=benchmarks/results/plas_ablation/cells/plas" \
        "bound 1.0=benchmarks/results/plas_ablation/cells/plas_lat1_cvs" \
        "auto=benchmarks/results/plas_auto/cells/plas" "TD3+BC=benchmarks/results/suite/cells/td3bc"

Each ``LABEL=DIR`` is a records folder of one algorithm (``DIR/<dataset slug>/<seed>/summary.json``,
as ``sb3-latent benchmark`` writes them). Per dataset: the mean ± std of the final normalized score
over the seeds found (population std, as the grid's report; their count in brackets), the mean best score, and the largest ``plas/q_mean``
(the critic's mean Q on the batch) logged by any seed, against ``plas/q_bound`` = r_max / (1 - gamma)
of the dataset (a seed above it has diverged). Prints a markdown table; ``--seeds`` restricts the seeds.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np


def _peak(progress: Path, column: str) -> float:
    """The largest value of ``column`` in a progress.csv (NaN when it was not logged)."""
    if not progress.is_file():
        return math.nan
    with progress.open() as f:
        values = [float(row[column]) for row in csv.DictReader(f) if row.get(column)]
    return max(values) if values else math.nan


def read_cells(root: Path, seeds: set[int] | None = None) -> dict[str, list[dict[str, Any]]]:
    """``{dataset slug: [{seed, final, best, peak_q, q_bound}, ...]}`` of one records folder."""
    out: dict[str, list[dict[str, Any]]] = {}
    for summary in sorted(root.glob("*/*/summary.json")):
        seed = int(summary.parent.name)
        if seeds is not None and seed not in seeds:
            continue
        s = json.loads(summary.read_text())
        progress = summary.parent / "progress.csv"
        out.setdefault(summary.parent.parent.name, []).append({
            "seed": seed, "final": s["final_normalized_score"], "best": s["best_normalized_score"],
            "peak_q": _peak(progress, "plas/q_mean"), "q_bound": _peak(progress, "plas/q_bound"),
            "bound": s.get("max_latent_action"),
        })  # fmt: skip
    return out


def cell_text(runs: list[dict[str, Any]]) -> str:
    """``final mean ± std (best mean) [n]``, with the peak Q where logged."""
    final = np.array([r["final"] for r in runs], dtype=float)
    best = np.mean([r["best"] for r in runs])
    std = final.std()  # population std over the seeds, as the grid's report
    text = f"{final.mean():.1f} ± {std:.1f} ({best:.1f}) [{len(runs)}]"
    peak = max((r["peak_q"] for r in runs), default=math.nan)
    if not math.isnan(peak):
        text += f"; Q {peak:.0f}"
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("columns", nargs="+", help="LABEL=DIR: a records folder of one algorithm")
    parser.add_argument("--seeds", type=int, nargs="*", default=None, help="only these seeds")
    args = parser.parse_args(argv)
    seeds = None if args.seeds is None else set(args.seeds)
    rows = {}
    for item in args.columns:
        label, sep, folder = item.partition("=")
        if not sep or not Path(folder).is_dir():
            parser.error(f"{item!r}: expected LABEL=DIR with DIR a records folder (<dataset>/<seed>/summary.json)")
        rows[label] = read_cells(Path(folder), seeds)
    datasets = sorted({d for cells in rows.values() for d in cells})
    print("| variant | " + " | ".join(datasets) + " |")
    print("|---|" + "---|" * len(datasets))
    for label, cells in rows.items():
        print(f"| {label} | " + " | ".join(cell_text(cells[d]) if d in cells else "-" for d in datasets) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
