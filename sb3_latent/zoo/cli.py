"""``sb3-latent train``, ``enjoy`` and ``plot``: rl-baselines3-zoo's command line, for offline training."""

from __future__ import annotations

import argparse
import sys

from sb3_latent.cli_utils import (
    HelpFormatter,
    RunWatch,
    add_num_threads_argument,
    int_at_least,
    known_errors,
    print_error,
    set_num_threads,
)
from sb3_latent.registration import add_gym_packages_argument
from sb3_latent.zoo.optimize import add_optimize_arguments
from sb3_latent.zoo.registry import algo_help
from sb3_latent.zoo.tracking import add_track_arguments

#: ``--algo``'s help, read from the registry: a registered algorithm appears here with nothing else to edit
ALGO_HELP = algo_help()


class ZooHelpFormatter(HelpFormatter):
    """Shows every default; a flag whose default is computed says so in its own help text."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if "default:" in text or action.required:
            return text
        return super()._get_help_string(action)


def _algo(value: str) -> str:
    from sb3_latent.zoo.config import ConfigError
    from sb3_latent.zoo.registry import get_algo

    try:
        return get_algo(value).name
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix(f"--algo {value}: ")) from None


def _run_algo(value: str) -> str:
    """ALGO, or ``finetune-ALGO``: the folder of the fine-tuning runs of ALGO."""
    from sb3_latent.zoo.runs import FINETUNE_PREFIX

    if value.startswith(FINETUNE_PREFIX):
        return FINETUNE_PREFIX + _algo(value.removeprefix(FINETUNE_PREFIX))
    return _algo(value)


def _hyperparam(value: str) -> str:
    if ":" not in value or not value.partition(":")[0].strip():
        raise argparse.ArgumentTypeError(f"expected key:value (e.g. learning_rate:3e-4), got {value!r}")
    return value


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add the ``train``, ``enjoy`` and ``plot`` sub-commands to ``sub``."""
    _train_parser(sub)
    _enjoy_parser(sub)
    _plot_parser(sub)


def _add_run_selection(p: argparse.ArgumentParser, finetune_runs: bool = False) -> None:
    algo_help = (
        f"{ALGO_HELP}; finetune-ALGO: a fine-tuning run of ALGO (LOG_DIR/finetune-ALGO/)"
        if finetune_runs
        else ALGO_HELP
    )
    p.add_argument(
        "--algo",
        required=True,
        type=_run_algo if finetune_runs else _algo,
        metavar="ALGO",
        help=f"{algo_help} (required)",
    )
    p.add_argument(
        "--dataset",
        required=True,
        metavar="DATASET_ID",
        help="Minari dataset id, e.g. sb3-latent/hopper/mixed-v0 or mujoco/hopper/medium-v0 (required)",
    )
    p.add_argument(
        "-f",
        "--log-folder",
        default="logs",
        metavar="LOG_DIR",
        help="runs live in LOG_DIR/ALGO/<dataset slug>_<N>/",
    )


def _train_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train an agent offline on a dataset, rl-zoo style (zoo_configs/ALGO.yml, run folders)",
        formatter_class=ZooHelpFormatter,
        description=(
            "Train offline with the hyperparameters of zoo_configs/ALGO.yml for the dataset (or its 'default'\n"
            "entry), into LOG_DIR/ALGO/<dataset slug>_<N>/. Timesteps are gradient steps.\n\n"
            "  sb3-latent train --algo plas --dataset sb3-latent/hopper/mixed-v0\n"
            "  sb3-latent train --algo dqs --dataset mujoco/hopper/medium-v0 --hyperparams eta:0.5 --n-timesteps 200000\n"
            "  sb3-latent train --algo plas --dataset sb3-latent/hopper/mixed-v0 --resume   # after a Ctrl-C"
        ),
    )
    _add_run_selection(p)
    p.add_argument(
        "--env",
        default=None,
        metavar="ENV_ID",
        help="Gymnasium env id to evaluate in, MODULE:ENV_ID or an id registered by --gym-packages "
        "(default: the dataset's own eval env)",
    )
    add_gym_packages_argument(p)
    p.add_argument(
        "--no-env",
        action="store_true",
        help="train from the dataset's spaces alone, without its env (no evaluation rollouts); "
        "automatic for a dataset that records no env",
    )
    p.add_argument(
        "--ope",
        action="store_true",
        help="off-policy evaluation too: hold out --ope-fraction of the episodes, evaluate by FQE and the "
        "critic's own signals every --eval-freq steps (always on with --no-env)",
    )
    p.add_argument("--ope-fraction", type=float, default=0.1, metavar="F", help="fraction of whole episodes held out")
    p.add_argument(
        "--ope-fqe-steps", type=int_at_least(1), default=2_000, metavar="N",
        help="cap on FQE's gradient steps per evaluation; the default value stands for FQE's own budget, "
        "10 x ceil(5 / (1 - gamma)) with the early stop, as in `analyze ope`",
    )
    p.add_argument(
        "--select-by",
        choices=("eval", "ope"),
        default="eval",
        help="what picks best_model.zip: evaluation rollouts, or OPE (FQE's value; the default with --no-env)",
    )
    p.add_argument(
        "-conf",
        "--conf-file",
        default=None,
        metavar="FILE",
        help="YAML file of hyperparameters keyed by dataset id (default: the bundled zoo_configs/ALGO.yml)",
    )
    p.add_argument(
        "--n-timesteps",
        type=int_at_least(0),
        default=None,
        metavar="N",
        help="gradient steps, overriding the config's n_timesteps (default: the config's n_timesteps)",
    )
    p.add_argument("--seed", type=int_at_least(0), default=0, metavar="S", help="random seed")
    p.add_argument(
        "--eval-freq",
        type=int_at_least(0),
        default=5_000,
        metavar="N",
        help="evaluate (and checkpoint) every N gradient steps; 0: only at the end",
    )
    add_run_flags(
        p,
        hyperparams_help="override config keys, values as Python (learning_rate:1e-4 "
        'policy_kwargs:"dict(net_arch=[256, 256])" learning_rate:lin_3e-4) (default: none)',
        tensorboard_help="also write tensorboard events to TENSORBOARD_DIR/ALGO/<run> (default: off)",
        resume_help="continue a run of ALGO on DATASET_ID (the latest, or --exp-id) from its last valid checkpoint",
    )
    add_track_arguments(p)
    add_optimize_arguments(p)
    p.set_defaults(func=_run_train)


def add_run_flags(p: argparse.ArgumentParser, hyperparams_help: str, tensorboard_help: str, resume_help: str) -> None:
    """The flags ``train`` shares with ``finetune``: --eval-episodes, --device, --num-threads, --hyperparams, -tb,
    --no-progress, --resume, --exp-id and --keep-checkpoints (the help texts that differ are given)."""
    p.add_argument("--eval-episodes", type=int_at_least(1), default=10, metavar="N", help="episodes per evaluation")
    p.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda", "mps"),
        default="auto",
        help="torch device; cuda or mps must be available (auto: cuda when it is, else cpu)",
    )
    add_num_threads_argument(p)
    p.add_argument("--hyperparams", nargs="+", type=_hyperparam, default=[], metavar="KEY:VALUE", help=hyperparams_help)
    p.add_argument("-tb", "--tensorboard-log", default=None, metavar="TENSORBOARD_DIR", help=tensorboard_help)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--resume", action="store_true", help=resume_help)
    _add_exp_id(p)
    p.add_argument(
        "--keep-checkpoints",
        type=int_at_least(1),
        default=3,
        metavar="K",
        help="keep the newest K checkpoints (and the one of the best evaluation); older ones are deleted",
    )


def _add_exp_id(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--exp-id",
        type=int_at_least(0),
        default=0,
        metavar="N",
        help="run number N of <dataset slug>_<N>; 0: the latest",
    )


def _run_train(args: argparse.Namespace) -> int:
    from sb3_latent.zoo.config import parse_hyperparams_arg, to_yaml_value
    from sb3_latent.zoo.optimize import optimize, optimize_args
    from sb3_latent.zoo.tracking import TrackSettings, run_name, tracked
    from sb3_latent.zoo.training import TrainArgs, train
    from sb3_latent.zoo.validation import check_device

    watch = None
    try:
        check_device(args.device)
        hyperparams = parse_hyperparams_arg(args.hyperparams)
        watch = RunWatch(args.log_folder, args.algo, args.dataset, args.resume, args.exp_id, args.seed)
        set_num_threads(args.num_threads)  # before the model is built (rl-zoo's --num-threads)
        train_args = TrainArgs(
            algo=args.algo,
            dataset=args.dataset,
            env=args.env,
            conf_file=args.conf_file,
            n_timesteps=args.n_timesteps,
            seed=args.seed,
            log_folder=args.log_folder,
            eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes,
            device=args.device,
            hyperparams=hyperparams,
            tensorboard_log=args.tensorboard_log,
            no_progress=args.no_progress,
            resume=args.resume,
            exp_id=args.exp_id,
            keep_checkpoints=args.keep_checkpoints,
            gym_packages=list(args.gym_packages),
            no_env=args.no_env,
            ope=args.ope,
            ope_fraction=args.ope_fraction,
            ope_fqe_steps=args.ope_fqe_steps,
            select_by=args.select_by,
        )
        if args.optimize:
            optimize(train_args, optimize_args(args), TrackSettings.from_args(args))
            return 0
        with tracked(TrackSettings.from_args(args), run_name(args.algo, args.dataset, args.seed), "train",
                     {"args": {k: to_yaml_value(v) for k, v in vars(train_args).items()}}) as tracker:  # fmt: skip
            summary = train(train_args)
            if tracker is not None:
                tracker.finish(summary)
    except KeyboardInterrupt:
        if args.optimize:
            print("\nInterrupted: the study keeps its finished trials. Continue it with the same command (the same "
                  "--study-name and --storage).", file=sys.stderr)  # fmt: skip
            return 130
        exp_id = watch.exp_id_flag() if watch is not None else ""
        print(
            "\nInterrupted. Continue this run with:\n"
            f"  sb3-latent train --algo {args.algo} --dataset {args.dataset} -f {args.log_folder} --resume{exp_id}",
            file=sys.stderr,
        )
        return 130
    except known_errors() as exc:
        return print_error("train", exc)
    except RuntimeError as exc:
        if type(exc).__name__ == "CriticDivergenceError":
            print(f"sb3-latent train: {exc}", file=sys.stderr)
            return 1
        raise
    return 0


def _enjoy_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "enjoy",
        help="roll out a trained agent in its env, print returns and normalized score",
        formatter_class=ZooHelpFormatter,
        description=(
            "Load the final model of a run (or its last checkpoint) and roll it out, deterministically as training\n"
            "evaluates. By default the episodes are those of the run's evaluation at the model's step, seeded as\n"
            "training seeded them: the final model scores summary.json's final_return, --load-best its best_return.\n\n"
            "  sb3-latent enjoy --algo plas --dataset sb3-latent/hopper/mixed-v0\n"
            "  sb3-latent enjoy --algo iql --dataset sb3-latent/hopper/mixed-v0 --load-best --seed 0 --n-episodes 5\n"
            "  sb3-latent enjoy --algo finetune-iql --dataset sb3-latent/hopper/mixed-v0 --load-checkpoint 20000"
        ),
    )
    _add_run_selection(p, finetune_runs=True)
    _add_exp_id(p)
    p.add_argument(
        "--n-episodes",
        type=int_at_least(1),
        default=None,
        metavar="K",
        help="episodes to roll out (default: the run's --eval-episodes)",
    )
    acting = p.add_mutually_exclusive_group()
    acting.add_argument("--stochastic", action="store_true", help="sample actions (default: deterministic)")
    acting.add_argument(
        "--deterministic",
        action="store_true",
        help="deterministic actions (default: on; the flag is kept for rl-zoo's command lines)",
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument("--load-best", action="store_true", help="the run's best model (best_model.zip)")
    which.add_argument(
        "--load-checkpoint",
        type=int_at_least(0),
        default=None,
        metavar="STEP",
        help="the run's checkpoint at STEP (checkpoints/rl_model_STEP_steps.zip) (default: the final model)",
    )
    which.add_argument("--load-last-checkpoint", action="store_true", help="the run's latest checkpoint")
    p.add_argument(
        "--seed",
        type=int_at_least(0),
        default=None,
        metavar="S",
        help="fresh episodes, the env seeded S (default: replay the run's evaluation at the model's step)",
    )
    p.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda", "mps"),
        default="auto",
        help="torch device; cuda or mps must be available (auto: cuda when it is, else cpu)",
    )
    p.add_argument("--render", action="store_true", help="render the env on screen (render_mode='human')")
    p.add_argument(
        "--record-video",
        default=None,
        metavar="DIR",
        help="record every episode to DIR as mp4 (default: off)",
    )
    add_gym_packages_argument(p)
    p.set_defaults(func=_run_enjoy)


def _run_enjoy(args: argparse.Namespace) -> int:
    from sb3_latent.zoo.rollout import enjoy
    from sb3_latent.zoo.validation import check_device

    try:
        check_device(args.device)
        enjoy(
            args.algo,
            args.dataset,
            log_folder=args.log_folder,
            exp_id=args.exp_id,
            n_episodes=args.n_episodes,
            deterministic=not args.stochastic,
            render=args.render,
            record_video=args.record_video,
            device=args.device,
            gym_packages=args.gym_packages,
            load_best=args.load_best,
            load_checkpoint=args.load_checkpoint,
            load_last_checkpoint=args.load_last_checkpoint,
            seed=args.seed,
        )
    except known_errors() as exc:
        return print_error("enjoy", exc)
    return 0


def _plot_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plot",
        help="learning curves (PNG) from one or more run folders' evaluations.npz",
        formatter_class=ZooHelpFormatter,
        description=(
            "Plot evaluation score against gradient steps for every run folder at or below LOG_DIR.\n"
            "Runs of one algorithm on one dataset (seeds) are averaged, with a +/- std band.\n\n"
            "  sb3-latent plot logs/plas logs/bc -o curves.png"
        ),
    )
    p.add_argument("log_dirs", nargs="+", metavar="LOG_DIR", help="run folders, or folders holding them")
    p.add_argument(
        "-o",
        "--output",
        default=None,
        metavar="PNG",
        help="output file (default: LOG_DIR/learning_curves.png of the first LOG_DIR)",
    )
    p.set_defaults(func=_run_plot)


def _run_plot(args: argparse.Namespace) -> int:
    from sb3_latent.zoo.plotting import plot_runs

    try:
        out = plot_runs(args.log_dirs, args.output)
    except known_errors() as exc:
        return print_error("plot", exc)
    print(f"Wrote {out}")
    return 0
