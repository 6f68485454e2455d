"""``sb3-latent finetune``: continue a trained run online in its env (flags as ``sb3-latent train``'s)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from sb3_latent.cli_utils import RunWatch, int_at_least, known_errors, print_error, set_num_threads
from sb3_latent.zoo.cli import ZooHelpFormatter, add_run_flags
from sb3_latent.zoo.tracking import add_track_arguments

SETTINGS_HELP = (
    "learning_starts, train_freq, gradient_steps, batch_size, offline_fraction (e.g. 0.5: half of every batch from "
    "the dataset), noise_std, learning_rate, critic_warmup_steps, n_action_candidates, selection_temperature, "
    "buffer_size, cvae_update_freq (PLAS: env steps between CVAE updates on the buffer; 0, the default: frozen), "
    "cvae_gradient_steps, cvae_batch_size, cvae_learning_rate"
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``finetune`` sub-command to ``sub``."""
    p = sub.add_parser(
        "finetune",
        help="fine-tune a trained run online in its env (offline to online), PLAS in its latent space",
        formatter_class=ZooHelpFormatter,
        description=(
            "Load a run of `sb3-latent train` and keep training it with SB3's own learn() in its env, its replay\n"
            "buffer starting with the dataset. Timesteps are env steps. The run goes to\n"
            "LOG_DIR/finetune-ALGO/<dataset slug>_<N>/, with the online transitions as a Minari dataset.\n\n"
            "  sb3-latent finetune --run logs/plas/sb3-latent-hopper-mixed-v0_1 --n-timesteps 50000\n"
            "  sb3-latent finetune --run logs/td3bc/sb3-latent-hopper-mixed-v0_1 --n-timesteps 50000 "
            "--hyperparams offline_fraction:0.5\n"
            "  sb3-latent finetune --run logs/plas/sb3-latent-hopper-mixed-v0_1 --resume   # after a crash or Ctrl-C"
        ),
    )
    p.add_argument("--run", required=True, metavar="RUN_DIR", help="a run folder of `sb3-latent train` (required)")
    p.add_argument(
        "--n-timesteps",
        type=int_at_least(0),
        default=None,
        metavar="N",
        help="env steps to fine-tune for (default: none, it is required; with --resume: the run's own)",
    )
    p.add_argument(
        "-f",
        "--log-folder",
        default=None,
        metavar="LOG_DIR",
        help="runs live in LOG_DIR/finetune-ALGO/<dataset slug>_<N>/ (default: the LOG_DIR of RUN_DIR)",
    )
    p.add_argument(
        "--seed", type=int_at_least(0), default=None, metavar="S", help="random seed (default: RUN_DIR's)"
    )
    p.add_argument(
        "--eval-freq",
        type=int_at_least(0),
        default=5_000,
        metavar="N",
        help="evaluate (and checkpoint) every N env steps; 0: only before the first and after the last",
    )
    add_run_flags(
        p,
        hyperparams_help=f"fine-tuning settings: {SETTINGS_HELP} (default: the algorithm's, see the README)",
        tensorboard_help="also write tensorboard events to TENSORBOARD_DIR/finetune-ALGO/<run> (default: off)",
        resume_help="continue the latest fine-tune of RUN_DIR (or --exp-id) from its last valid checkpoint",
    )
    add_track_arguments(p)
    p.set_defaults(func=_run_finetune)


def _run_finetune(args: argparse.Namespace) -> int:
    from sb3_latent.finetune.run import FinetuneArgs, finetune_run
    from sb3_latent.finetune.settings import FinetuneError
    from sb3_latent.zoo.config import parse_hyperparams_arg
    from sb3_latent.zoo.tracking import TrackSettings, run_name, tracked
    from sb3_latent.zoo.validation import check_device

    watch = None
    try:
        check_device(args.device)
        values = {f.name: getattr(args, f.name) for f in dataclasses.fields(FinetuneArgs) if f.name in vars(args)}
        watch = _watch(args)
        set_num_threads(args.num_threads)  # before the model is loaded (rl-zoo's --num-threads)
        finetune_args = FinetuneArgs(**{**values, "hyperparams": parse_hyperparams_arg(args.hyperparams)})
        name = run_name(f"finetune-{Path(args.run).parent.name}", Path(args.run).name, args.seed)
        with tracked(TrackSettings.from_args(args), name, "finetune") as tracker:
            summary = finetune_run(finetune_args)
            if tracker is not None:  # the logger streamed its scalars; the curve and the summary go at the end
                tracker.finish(summary)
    except KeyboardInterrupt:
        folder = f" -f {args.log_folder}" if args.log_folder else ""
        exp_id = watch.exp_id_flag() if watch is not None else ""
        print(f"\nInterrupted. Continue this run with:\n  sb3-latent finetune --run {args.run}{folder} --resume{exp_id}",
              file=sys.stderr)  # fmt: skip
        return 130
    except (*known_errors(), FinetuneError) as exc:
        return print_error("finetune", exc)
    except RuntimeError as exc:
        if type(exc).__name__ == "CriticDivergenceError":
            print(f"sb3-latent finetune: {exc}", file=sys.stderr)
            return 1
        raise
    return 0


def _watch(args: argparse.Namespace) -> RunWatch | None:
    """The :class:`~sb3_latent.cli_utils.RunWatch` of the fine-tune's folder ``LOG_DIR/finetune-ALGO/``, read from
    RUN_DIR's ``args.yml``; None when RUN_DIR is no run folder (``finetune_run`` says so)."""
    from sb3_latent.zoo.runs import read_yaml

    source = Path(args.run)
    try:
        saved = read_yaml(source / "args.yml")
        algo, dataset = str(saved.get("finetune_of") or saved["algo"]), str(saved["dataset"])
    except Exception:  # noqa: BLE001 - not a run folder: finetune_run raises the error that says so
        return None
    seed = args.seed if args.seed is not None else saved.get("seed")  # the fine-tune's seed: --seed, else RUN_DIR's
    return RunWatch(args.log_folder or source.parent.parent, f"finetune-{algo}", dataset, args.resume, args.exp_id, seed)
