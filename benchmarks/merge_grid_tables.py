"""Merge a later grid report's rows into a committed one: ``table.csv`` and ``table.md``.

    python benchmarks/merge_grid_tables.py benchmarks/results/grid_suite benchmarks/results/grid_suite/later

A grid that runs across sessions whose run folders did not survive (a fresh machine) reports its
new cells into a folder of their own (``sb3-latent benchmark --report-only ... --out LATER``).
This replaces each (dataset, algorithm) row of ``BASE/table.csv`` by the row of ``LATER/table.csv``
with the same key when that row has finished seeds, appends rows the base lacks, and rewrites
``BASE/table.md`` from the merged rows with the report's own Markdown writer. Rows merge whole:
a base row's seeds are not combined with a later row's (their per-seed scores are in neither
file), so a later report should hold every seed of the rows it replaces. ``suite.md`` is not
touched: its aggregates need every run's score, which only the run folders hold.
"""

from __future__ import annotations

import argparse
import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_latent.benchmark.report import to_csv, to_markdown

#: table.csv columns that are counts; every other column but the two keys is a float
INT_COLUMNS = ("seeds", "failed", "missing")
KEY_COLUMNS = ("dataset", "algo")


def read_rows(path: Path) -> list[dict[str, Any]]:
    """``table.csv``'s rows with numbers as numbers (as :func:`sb3_latent.benchmark.report.aggregate` made them)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        for key, value in row.items():
            if key not in KEY_COLUMNS:
                row[key] = int(value) if key in INT_COLUMNS else float(value)
    return rows


def merge_rows(base: Sequence[dict[str, Any]], later: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """``base`` in its order, each row replaced by ``later``'s with the same key if it has a finished seed; new keys last."""
    key = lambda r: (r["dataset"], r["algo"])  # noqa: E731
    finished = {key(r): r for r in later if r["seeds"] > 0}
    merged = [finished.get(key(r), r) for r in base]
    known = {key(r) for r in base}
    return merged + [r for r in finished.values() if key(r) not in known]


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "base", type=Path, help="the committed report folder (its table.csv and table.md are rewritten)"
    )
    parser.add_argument("later", type=Path, help="a later report folder with the rows that replace the base's")
    args = parser.parse_args(argv)
    for folder in (args.base, args.later):
        if not (folder / "table.csv").is_file():
            parser.error(f"{folder / 'table.csv'} does not exist: pass a folder written by `sb3-latent benchmark`")
    rows = merge_rows(read_rows(args.base / "table.csv"), read_rows(args.later / "table.csv"))
    to_csv(rows, args.base / "table.csv")
    (args.base / "table.md").write_text(to_markdown(rows) + "\n")
    print(f"{args.base / 'table.csv'}: {len(rows)} rows")
    return rows


if __name__ == "__main__":
    main()
