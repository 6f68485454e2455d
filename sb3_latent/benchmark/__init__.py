"""Paper-style benchmark grids: algorithms x datasets x seeds, run on Ray, gathered into tables and plots.

Each cell is an ordinary ``sb3-latent train`` run in its own process (so a crash, a NaN or an
out-of-memory kill stays in its cell) with the usual run folder. Ray schedules the cells: locally
with the machine's cores by default, on a cluster when given an address. A cell whose
``summary.json`` already exists is skipped, so an interrupted grid resumes where it stopped.

    sb3-latent benchmark --algos plas bc td3 --datasets sb3-latent/hopper/mixed-v0 --seeds 0 1 2 \\
        --n-timesteps 20000 -f logs/bench --out benchmarks/results/grid
"""

from __future__ import annotations

from sb3_latent._lazy import lazy_getattr

# - :mod:`~sb3_latent.benchmark.grid`: the cells and running them on Ray;
# - :mod:`~sb3_latent.benchmark.report`: tables, CSV and plots of the results;
# - :mod:`~sb3_latent.benchmark.cli`: ``sb3-latent benchmark`` and the flags every grid command shares.

#: public name -> module holding it; loaded on first use, so `sb3-latent --help` stays quick (no torch)
_LAZY = {
    "AlgoSpec": "grid",
    "Cell": "grid",
    "CellResult": "grid",
    "find_done": "grid",
    "run_cell": "grid",
    "run_grid": "grid",
    "aggregate": "report",
    "to_markdown": "report",
    "to_csv": "report",
    "plot_learning_curves": "report",
    "plot_bars": "report",
    "write_report": "report",
    "add_grid_flags": "cli",
    "grid_call": "cli",
}

__all__ = sorted(_LAZY)

__getattr__ = lazy_getattr(__name__, _LAZY)
