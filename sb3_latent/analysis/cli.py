"""``sb3-latent analyze q-error | phi-sweep | dqs-tn | ope | cvae``: the parsers and the functions running them."""

from __future__ import annotations

import argparse
import time

from sb3_latent import analysis
from sb3_latent.analysis.cvae_report import CVAE_REPORT_JSON, CVAE_REPORT_PNG
from sb3_latent.analysis.ope import add_ope_parser
from sb3_latent.analysis.phi import phi_sweep
from sb3_latent.analysis.q_estimation import (
    Q_ERROR_JSON,
    Q_ERROR_NPZ,
    Q_ERROR_PNG,
    TRUNCATIONS,
    q_error,
    q_error_markdown,
    q_error_summary,
    q_error_summary_markdown,
    write_q_error_report,
)
from sb3_latent.analysis.tn import TN_ALGOS, dqs_tn
from sb3_latent.benchmark.cli import add_grid_flags, grid_call, print_outcome
from sb3_latent.cli_utils import ERROR_EXIT_CODE, HelpFormatter, print_error
from sb3_latent.plas.decoding import MAX_LATENT_ACTION
from sb3_latent.zoo.config import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``analyze`` sub-command, with its analyses, to ``sub``."""
    p = sub.add_parser(
        "analyze",
        help="the papers' analyses: Q-estimation error, PLAS+P's phi, DQS's T and N; off-policy evaluation",
        formatter_class=HelpFormatter,
        description=analysis.__doc__,
    )
    analyses = p.add_subparsers(dest="analysis", required=True, metavar="{q-error,phi-sweep,dqs-tn,ope,cvae}")

    q = analyses.add_parser(
        "q-error",
        help="critics' Q(s, a) against Monte-Carlo returns along evaluation rollouts (PLAS Figure 9)",
        formatter_class=HelpFormatter,
        description=(
            "Roll a trained agent out, compare its critics' Q(s_t, a_t) with the discounted returns G_t\n"
            "(in the reward units the critic learned), print MSE, bias and the fraction overestimated;\n"
            f"write {Q_ERROR_JSON}, {Q_ERROR_NPZ} and {Q_ERROR_PNG} into each run folder.\n\n"
            "  sb3-latent analyze q-error logs/plas/sb3-latent-hopper-mixed-v0_1 logs/td3/sb3-latent-hopper-mixed-v0_1"
        ),
    )
    q.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folders (LOG_DIR/ALGO/<dataset slug>_<N>)")
    q.add_argument("--n-episodes", type=int, default=10, metavar="K", help="evaluation episodes")
    q.add_argument("--gamma", type=float, default=None, metavar="G", help="discount of G_t (default: the model's)")
    q.add_argument("--target-critic", action="store_true", help="use the target critics instead of the online ones")
    q.add_argument("--stochastic", action="store_true", help="stochastic actions (default: deterministic)")
    q.add_argument(
        "--truncation",
        choices=TRUNCATIONS,
        default="drop",
        help="time-limit cuts: drop the steps whose missing tail weighs more than --tail-weight, or ignore the cut",
    )
    q.add_argument("--tail-weight", type=float, default=0.01, help="largest gamma^(T-t) kept with --truncation drop")
    q.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    q.add_argument("--no-plot", action="store_true", help="no scatter PNG")
    q.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="also write the runs' table and per-folder summary: DIR/q_error.md, q_error.csv, q_error_summary.csv",
    )
    q.set_defaults(func=_run_q_error)

    phi = analyses.add_parser(
        "phi-sweep",
        help="PLAS+P's perturbation range phi: a grid of plas_p variants, score against phi (PLAS Figure 10)",
        formatter_class=HelpFormatter,
        description=(
            "Train plas_p with each phi (labelled variants plas_p_phi<phi>=plas_p:phi=<phi>; phi 0 is PLAS)\n"
            "on Ray, then write phi_sweep.md/.csv/.png next to the benchmark's tables.\n\n"
            "  sb3-latent analyze phi-sweep --dataset sb3-latent/hopper/mixed-v0 --phis 0 0.05 0.1 0.2 0.5 --n-timesteps 20000"
        ),
    )
    phi.add_argument("--phis", nargs="+", type=float, default=[0.0, 0.05, 0.1, 0.2, 0.5], help="phi values")
    phi.add_argument("--dataset", required=True, help="Minari dataset id")
    add_grid_flags(phi, "logs/phi_sweep", "benchmarks/results/phi_sweep")
    phi.set_defaults(func=_run_phi_sweep)

    tn = analyses.add_parser(
        "dqs-tn",
        help="DQS's denoising steps T (trained) x action candidates N (inference): score and latency (DQS Figures 2-3)",
        formatter_class=HelpFormatter,
        description=(
            "Train one DQS variant per T (n_diffusion_steps) on Ray, evaluate each trained model with each N\n"
            "(n_action_candidates, set on the loaded policy), write dqs_tn.md/.csv/.png: normalized score and\n"
            "median latency of one predict on one observation.\n\n"
            "  sb3-latent analyze dqs-tn --dataset sb3-latent/hopper/mixed-v0 --T 2 5 10 --N 1 10 50 --n-timesteps 20000"
        ),
    )
    tn.add_argument("--T", nargs="+", type=int, default=[2, 5, 10], help="denoising steps (one training run each)")
    tn.add_argument("--N", nargs="+", type=int, default=[1, 10, 50], help="action candidates (evaluated on each model)")
    tn.add_argument("--algo", default="dqs", choices=TN_ALGOS)
    tn.add_argument("--n-episodes", type=int, default=10, help="evaluation episodes per (model, N)")
    tn.add_argument("--latency-repeats", type=int, default=100, help="predict calls timed per (model, N)")
    tn.add_argument("--dataset", required=True, help="Minari dataset id")
    add_grid_flags(tn, "logs/dqs_tn", "benchmarks/results/dqs_tn")
    tn.set_defaults(func=_run_dqs_tn)
    add_ope_parser(analyses)

    cv = analyses.add_parser(
        "cvae",
        help="PLAS's CVAE on its dataset: reconstruction, KL, latent dims in use, where the latent box decodes",
        formatter_class=HelpFormatter,
        description=(
            "Measure a PLAS run's CVAE (RUN_DIR/cvae.safetensors on the run's dataset), or any CVAE file on a\n"
            "dataset (--cvae PATH --dataset ID, e.g. a cached one: CACHE/<key>/cvae.safetensors, its\n"
            "cvae.json names the dataset): per-dimension reconstruction error against the action's std,\n"
            "KL per latent dimension, dimensions in use, encoder means beyond the latent bound, and the\n"
            "distance of box decodes (uniform draws, corners, re-encoded) to the actions of nearby data\n"
            f"states, in action stds. Prints the tables, writes {CVAE_REPORT_JSON} and {CVAE_REPORT_PNG}.\n\n"
            "  sb3-latent analyze cvae logs/plas/sb3-latent-hopper-mixed-v0_1\n"
            "  sb3-latent analyze cvae --cvae ~/.cache/sb3-latent/cvae/<key>/cvae.safetensors --dataset sb3-latent/hopper/mixed-v0"
        ),
    )
    cv.add_argument("run_dir", nargs="?", metavar="RUN_DIR", help="a PLAS run folder (LOG_DIR/plas/<dataset slug>_<N>)")
    cv.add_argument("--cvae", default=None, metavar="PATH", help="a CVAE file instead of a run folder's")
    cv.add_argument("--dataset", default=None, metavar="ID", help="the dataset of --cvae (default: its cvae.json's)")
    cv.add_argument("--max-latent-action", type=float, default=None, metavar="B",
                    help=f"the latent box's bound (default: the run's, else PLAS's default {MAX_LATENT_ACTION:g})")  # fmt: skip
    cv.add_argument("--n-samples", type=int, default=20_000, help="data points measured (a random subset)")
    cv.add_argument("--n-states", type=int, default=1_000, help="held-out states at which the box is decoded")
    cv.add_argument("--n-draws", type=int, default=32, help="uniform draws, and corners, per state")
    cv.add_argument("--seed", type=int, default=0)
    cv.add_argument(
        "--out", default=None, metavar="DIR", help="folder of the JSON and PNG (default: RUN_DIR, or the CVAE's)"
    )
    cv.set_defaults(func=_run_cvae)


def _run_q_error(args: argparse.Namespace) -> int:
    """Run ``analyze q-error`` on every run folder; exit code 2 when one of them failed."""
    from sb3_latent.data import DatasetError

    results, failed = [], 0
    for run_dir in args.run_dirs:
        try:
            results.append(
                q_error(
                    run_dir,
                    n_episodes=args.n_episodes,
                    gamma=args.gamma,
                    deterministic=not args.stochastic,
                    target_critic=args.target_critic,
                    truncation=args.truncation,
                    tail_weight=args.tail_weight,
                    device=args.device,
                    plot=not args.no_plot,
                )
            )
        except (ConfigError, DatasetError, FileNotFoundError) as exc:
            print_error("analyze q-error", exc)
            failed += 1
    if results:
        print(q_error_markdown(results))
        print()
        print(q_error_summary_markdown(q_error_summary(results)))
        if args.out:
            for path in write_q_error_report(results, args.out).values():
                print(f"wrote {path}")
        for r in results:
            print(
                f"{r.run_dir}: reward scale {r.reward_scale:.4g}, shift {r.reward_shift:g}, gamma {r.gamma:g}; wrote {', '.join(r.files.values())}"
            )
    return ERROR_EXIT_CODE if failed else 0


def _run_cvae(args: argparse.Namespace) -> int:
    """Run ``analyze cvae`` on a run folder or a CVAE file."""
    import json
    from pathlib import Path

    from sb3_latent.analysis.cvae_report import cvae_table, cvae_warning, data_report, run_dir_report, write_cvae_report
    from sb3_latent.data import DatasetError

    kwargs = {"n_samples": args.n_samples, "n_states": args.n_states, "n_draws": args.n_draws, "seed": args.seed}
    try:
        if (args.run_dir is None) == (args.cvae is None):
            raise ConfigError("give a PLAS run folder, or --cvae PATH (with --dataset ID), not both")
        if args.run_dir is not None:
            if args.max_latent_action is not None:
                kwargs["max_latent_action"] = args.max_latent_action
            report, meta = run_dir_report(args.run_dir, **kwargs)
            out = args.out or args.run_dir
        else:
            import sb3_latent.data as sd
            from sb3_latent.models.cvae import ConditionalVAE

            path = Path(args.cvae)
            dataset = args.dataset
            if dataset is None and (path.parent / "cvae.json").is_file():
                dataset = json.loads((path.parent / "cvae.json").read_text()).get("dataset")
            if dataset is None:
                raise ConfigError(f"which dataset was {path} trained on? Give --dataset ID.")
            bound = MAX_LATENT_ACTION if args.max_latent_action is None else args.max_latent_action
            report = data_report(ConditionalVAE.load(path), sd.load(dataset), bound, **kwargs)
            meta = {"dataset": dataset, "cvae": str(path), "max_latent_action": bound}
            out = args.out or path.parent
    except (ConfigError, DatasetError, FileNotFoundError, ValueError) as exc:
        return print_error("analyze cvae", exc)
    print(f"CVAE {meta['cvae']} on {meta['dataset']} (latent bound {meta['max_latent_action']:g})\n")
    print(cvae_table(report))
    warning = cvae_warning(report)
    if warning is not None:
        print(f"\nWarning: {warning}")
    files = write_cvae_report(report, out, title=f"{meta['dataset']}: {meta['cvae']}", **meta)
    print(f"\nwrote {files['json']}, {files['png']}")
    return 0


def _run_phi_sweep(args: argparse.Namespace) -> int:
    """Run ``analyze phi-sweep``: the grid of phi variants, then its report."""
    extra, grid = grid_call(args)
    t0 = time.perf_counter()
    try:
        report = phi_sweep(
            args.dataset, args.phis, args.seeds, args.n_timesteps, args.log_folder, args.out, extra, **grid
        )
    except ConfigError as exc:
        return print_error("analyze phi-sweep", exc)
    return print_outcome(report.results, report.files, "phi_md", f"{len(report.results)} runs", t0)


def _run_dqs_tn(args: argparse.Namespace) -> int:
    """Run ``analyze dqs-tn``: the grid of T variants, every model evaluated with every N, then the report."""
    extra, grid = grid_call(args)
    t0 = time.perf_counter()
    try:
        report = dqs_tn(
            args.dataset,
            args.T,
            args.N,
            args.seeds,
            args.n_timesteps,
            args.log_folder,
            args.out,
            algo=args.algo,
            n_episodes=args.n_episodes,
            latency_repeats=args.latency_repeats,
            device=args.device,
            extra_args=extra,
            **grid,
        )
    except ConfigError as exc:
        return print_error("analyze dqs-tn", exc)
    return print_outcome(report.results, report.files, "tn_md", f"{len(report.results)} runs", t0)
