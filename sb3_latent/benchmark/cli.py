"""``sb3-latent benchmark``, and the flags every grid command shares (:func:`add_grid_flags`, :func:`grid_call`)."""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from sb3_latent import benchmark
from sb3_latent.cli_utils import HelpFormatter, add_num_threads_argument, int_at_least, print_error
from sb3_latent.zoo.tracking import add_track_arguments, track_argv


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``benchmark`` sub-command to ``sub``."""
    p = sub.add_parser(
        "benchmark",
        help="run an algorithms x datasets x seeds grid on Ray and write score tables and plots",
        formatter_class=HelpFormatter,
        description=benchmark.__doc__,
    )
    p.add_argument(
        "--algos", nargs="+", required=True,
        help="algorithm names as for `sb3-latent train --algo`, or labelled variants LABEL=ALGO:key=value,... "
        "(e.g. plas_latent=plas:variant=latent_critic); d3rlpy:td3plusbc, d3rlpy:iql, d3rlpy:plas, d3rlpy:cql are "
        "d3rlpy's algorithms on the same data, budget and evaluation (the peers extra: see sb3_latent.peers)",
    )
    p.add_argument("--datasets", nargs="+", required=True, help="Minari dataset ids")
    add_grid_flags(p, "logs/benchmark", "benchmarks/results/grid")
    p.add_argument(
        "--finetune", type=int_at_least(1), default=None, metavar="N",
        help="fine-tune grid: after its offline training every cell fine-tunes online for N env steps "
        "(sb3-latent finetune); unset: offline training only",
    )  # fmt: skip
    p.add_argument(
        "--finetune-eval-freq", type=int_at_least(1), default=None, metavar="N",
        help="with --finetune: evaluate every N env steps; unset: a tenth of the budget, so the first quarter "
        "(where the dip is measured) has two evaluations",
    )  # fmt: skip
    p.add_argument(
        "--finetune-hyperparams", nargs="*", default=[], metavar="KEY:VALUE",
        help="with --finetune: fine-tuning settings of every cell (sb3-latent finetune --hyperparams); a variant's "
        "own finetune.KEY=VALUE win",
    )  # fmt: skip
    p.add_argument(
        "--report-only", action="store_true",
        help="run nothing: write the tables from the cell records under --out (OUT/cells/ALGO/DATASET/SEED, each "
        "matching the dataset's and the cell's hash; the rest are counted as not run)",
    )  # fmt: skip
    p.add_argument(
        "--baseline", default="td3bc", metavar="LABEL",
        help="the algorithm suite.md gives every other algorithm's probability of improvement over",
    )  # fmt: skip
    add_track_arguments(p)  # passed on to every cell's train and finetune: one W&B run per run folder
    p.set_defaults(func=_run_benchmark)


def add_grid_flags(p: argparse.ArgumentParser, log_default: str, out_default: str) -> None:
    """The flags every grid command shares (seeds, budget, folders, train options, Ray resources)."""
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--n-timesteps", type=int, required=True, help="gradient steps per run (offline)")
    p.add_argument("-f", "--log-folder", default=log_default, help="where the run folders go")
    p.add_argument("--out", default=out_default, help="where the tables and PNGs go")
    p.add_argument("--eval-freq", type=int, default=None, help="passed to train (gradient steps)")
    p.add_argument("--eval-episodes", type=int, default=None, help="passed to train")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--hyperparams", nargs="*", default=[], metavar="KEY:VALUE", help="passed to every run")
    p.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS, else a local Ray)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    p.add_argument("--cpus-per-run", type=int, default=1, help="CPUs per run (and its OMP_NUM_THREADS)")
    add_num_threads_argument(
        p, default=None,
        help_="torch threads of each run (its train and finetune --num-threads; unset: --cpus-per-run); -1 or 0: "
        "torch's default, which follows the run's OMP_NUM_THREADS (--cpus-per-run)",
    )  # fmt: skip
    p.add_argument("--gpus-per-run", type=float, default=0.0, help="GPUs per run")


def grid_call(args: argparse.Namespace) -> tuple[list[str], dict[str, Any]]:
    """From :func:`add_grid_flags`' values: the extra ``train`` arguments and ``run_grid``'s Ray keywords."""
    extra = ["--device", args.device, "--num-threads", str(num_threads(args))]
    if args.eval_freq is not None:
        extra += ["--eval-freq", str(args.eval_freq)]
    if args.eval_episodes is not None:
        extra += ["--eval-episodes", str(args.eval_episodes)]
    if args.hyperparams:
        extra += ["--hyperparams", *args.hyperparams]
    ray_kwargs = {
        "address": args.address,
        "num_cpus": args.num_cpus,
        "cpus_per_run": args.cpus_per_run,
        "gpus_per_run": args.gpus_per_run,
    }
    return extra, ray_kwargs


def num_threads(args: argparse.Namespace) -> int:
    """Each run's ``--num-threads``: the grid's ``--num-threads``, else ``--cpus-per-run``."""
    return args.cpus_per_run if args.num_threads is None else args.num_threads


def finetune_plan(args: argparse.Namespace, specs: Sequence[Any]) -> Any:
    """The grid's :class:`~sb3_latent.benchmark.grid.FinetunePlan` from the ``--finetune*`` flags (None without ``--finetune``).

    :param specs: the grid's :class:`~sb3_latent.benchmark.grid.AlgoSpec`, whose ``finetune.*`` settings are checked too.
    :raises ValueError: a ``--finetune-*`` flag or a variant's ``finetune.*`` key without ``--finetune``,
        or a fine-tuning setting that ``sb3-latent finetune`` would refuse (checked before any cell runs).
    """
    from sb3_latent.benchmark.grid import FinetunePlan
    from sb3_latent.finetune.settings import FinetuneSettings
    from sb3_latent.zoo.config import parse_hyperparams_arg

    with_settings = [s.label for s in specs if s.finetune_hyperparams]
    if args.finetune is None:
        given = ["--finetune-eval-freq"] * (args.finetune_eval_freq is not None)
        given += ["--finetune-hyperparams"] * bool(args.finetune_hyperparams)
        given += [f"the finetune.* keys of {', '.join(with_settings)}"] * bool(with_settings)
        if given:
            raise ValueError(f"{' and '.join(given)} set how cells fine-tune: add --finetune N (env steps).")
        return None
    try:
        grid_settings = parse_hyperparams_arg(args.finetune_hyperparams)
    except ValueError as exc:
        raise ValueError(str(exc).replace("--hyperparams", "--finetune-hyperparams", 1)) from None
    for spec in specs:  # an unknown key or a bad value: one line now, not a failed cell per seed later
        own = parse_hyperparams_arg([f"{k}:{v}" for k, v in spec.finetune_hyperparams])
        FinetuneSettings.from_dict({**grid_settings, **own})
    eval_freq = args.finetune_eval_freq or max(1, args.finetune // 10)
    extra = ["--eval-freq", str(eval_freq), "--device", args.device]
    if args.eval_episodes is not None:
        extra += ["--eval-episodes", str(args.eval_episodes)]
    if args.finetune_hyperparams:
        extra += ["--hyperparams", *args.finetune_hyperparams]
    extra += ["--num-threads", str(num_threads(args))]
    return FinetunePlan(args.finetune, tuple(extra))


def _run_benchmark(args: argparse.Namespace) -> int:
    """Run ``sb3-latent benchmark``: the grid, then its report; exit code 1 when a cell failed, 2 on bad input."""
    from sb3_latent.benchmark.grid import AlgoSpec, collect_results, run_grid
    from sb3_latent.benchmark.records import RecordMismatch
    from sb3_latent.benchmark.report import write_report
    from sb3_latent.finetune.settings import FinetuneError
    from sb3_latent.zoo.config import ConfigError

    extra, ray_kwargs = grid_call(args)
    extra += track_argv(args)
    try:
        specs = [AlgoSpec.parse(a) for a in args.algos]
        finetune = finetune_plan(args, specs)
        if finetune is not None and args.track:
            finetune = replace(finetune, args=(*finetune.args, *track_argv(args)))
        if args.report_only and finetune is not None:
            raise ValueError("--report-only reads offline grids: drop --finetune, or rerun the fine-tune grid (it skips finished cells).")
    except (ValueError, ConfigError, FinetuneError) as exc:
        return print_error("benchmark", exc)
    t0 = time.perf_counter()
    try:
        if args.report_only:
            results = collect_results(specs, args.datasets, args.seeds, args.n_timesteps, args.out, extra)
        else:
            results = run_grid(specs, args.datasets, args.seeds, args.n_timesteps, args.log_folder, extra,
                               finetune=finetune, records=args.out, **ray_kwargs)  # fmt: skip
    except RecordMismatch as exc:
        return print_error("benchmark", exc)
    files = write_report(results, args.out, baseline=args.baseline)
    kind = "fine-tune grid" if finetune is not None else "grid"
    return print_outcome(results, files, "table_md", f"{kind} of {len(results)} cells", t0)


def print_outcome(results: Sequence[Any], files: Mapping[str, Path], table_key: str, counted: str, t0: float) -> int:
    """Print a grid command's table (``files[table_key]``), its failed cells and the files written.

    :param counted: how the last line counts the cells, e.g. ``grid of 6 cells``.
    :param t0: the ``time.perf_counter()`` of the command's start.
    :return: the exit code, 1 when a cell failed, else 0.
    """
    print(files[table_key].read_text())
    failed = [r for r in results if r.status == "failed"]
    for r in failed:
        print(f"FAILED {r.cell.name}: see {r.log_path}")
    print(f"{counted} in {time.perf_counter() - t0:.0f} s; wrote {', '.join(str(p) for p in files.values())}")
    return 1 if failed else 0
