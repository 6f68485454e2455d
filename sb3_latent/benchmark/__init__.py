"""Paper-style benchmark grids: algorithms x datasets x seeds, run on Ray, gathered into tables and plots.

Each cell is an ordinary ``sb3-latent train`` run in its own process (so a crash, a NaN or an
out-of-memory kill stays in its cell) with the usual run folder. Ray schedules the cells: locally
with the machine's cores by default, on a cluster when given an address. Every finished cell of an
offline grid leaves a small record under ``OUT/cells/ALGO/DATASET/SEED/`` (summary, evaluations,
progress, config; no models) with the dataset's and the cell's config hash; a cell whose record
matches both is not run again, so a grid goes on where the last machine stopped once its records are
committed, and ``--report-only`` builds the tables from the records alone. A record made on other
data is an error that names both hashes.

    sb3-latent benchmark --algos plas bc td3 --datasets sb3-latent/hopper/mixed-v0 --seeds 0 1 2 \\
        --n-timesteps 20000 -f logs/bench --out benchmarks/results/grid

With ``--finetune N`` every cell trains offline, then fine-tunes online for N env steps
(``sb3-latent finetune``); the table has the offline score, the dip (the lowest evaluation in the
first quarter of the N steps minus the offline score) and the final score, the curves are against
env steps. ``n_timesteps=0`` gives a variant no offline training, so SAC from scratch is a cell
too; ``finetune.KEY=VALUE`` is a variant's own fine-tuning setting:

    sb3-latent benchmark --algos plas td3 sac_data=sac:n_timesteps=0 \\
        sac_scratch=sac:n_timesteps=0,normalize_observations=False,finetune.learning_starts=1000,finetune.offline_fraction=0 \\
        --datasets sb3-latent/hopper/mixed-v0 --n-timesteps 3000 --finetune 10000
"""

from __future__ import annotations

from sb3_latent._lazy import lazy_getattr

# - :mod:`~sb3_latent.benchmark.grid`: the cells and running them on Ray;
# - :mod:`~sb3_latent.benchmark.records`: the committed record of each finished cell, and its hashes;
# - :mod:`~sb3_latent.benchmark.report`: tables (pandas), CSV and plots of the results;
# - :mod:`~sb3_latent.benchmark.aggregates`: IQM, bootstrap CIs, probability of improvement, profiles (rliable);
# - :mod:`~sb3_latent.benchmark.cli`: ``sb3-latent benchmark`` and the flags every grid command shares.

#: public name -> module holding it; loaded on first use, so `sb3-latent --help` stays quick (no torch)
_LAZY = {
    "AlgoSpec": "grid",
    "Cell": "grid",
    "CellResult": "grid",
    "FinetunePlan": "grid",
    "collect_results": "grid",
    "find_done": "grid",
    "find_finetune_done": "grid",
    "run_cell": "grid",
    "run_grid": "grid",
    "aggregate": "report",
    "aggregate_online": "online",
    "online_markdown": "online",
    "suite_markdown": "report",
    "task_scores": "report",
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
