"""``sb3-latent collect``: record a Minari dataset with behaviour policies (:mod:`sb3_latent.collect`)."""

from __future__ import annotations

import argparse

from sb3_latent.cli_utils import HelpFormatter, print_error
from sb3_latent.registration import add_gym_packages_argument


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``collect`` sub-command to ``sub``."""
    p = sub.add_parser(
        "collect",
        help="record a Minari dataset from a Gymnasium env with behaviour policies",
        formatter_class=HelpFormatter,
        description=(
            "Record a Minari dataset into MINARI_DATASETS_PATH.\n\n"
            "  sb3-latent collect --env Pendulum-v1 --dataset me/pendulum/mixed-v0 \\\n"
            "      --policy random:5000 --policy sac_pendulum.zip:5000:noise_std=0.1 --ref-min-score -1200 --ref-max-score -150\n"
            "  sb3-latent collect --env PointMaze_UMaze-v3 --dataset me/pointmaze/umaze-random-v0 --policy random:100000\n\n"
            "Episodes are written to disk as they are recorded; the dataset appears under its id once complete.\n"
            "A crash or Ctrl-C keeps the episodes finished so far (marked incomplete), and says so."
        ),
    )
    p.add_argument(
        "--env",
        required=True,
        help="Gymnasium env id to record from: PointMaze_UMaze-v3 (gymnasium-robotics is imported when installed), "
        "MODULE:ENV_ID, or an id registered by --gym-packages",
    )
    p.add_argument("--dataset", required=True, help="id of the new dataset, e.g. me/pendulum/mixed-v0")
    p.add_argument(
        "--policy",
        action="append",
        required=True,
        metavar="NAME:N_STEPS[:key=value,...]",
        help="a behaviour component, repeatable: 'random' or an SB3 .zip, its env steps, options "
        "algo=sac|td3|..., deterministic=true|false, noise_std=F (fraction of half the action range), epsilon=F",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ref-min-score", type=float, default=None, help="return of a random policy (measured if omitted and a max is given)")
    p.add_argument("--ref-max-score", type=float, default=None, help="return of an expert policy")
    p.add_argument("--ref-policy", default=None, help="SB3 .zip whose deterministic return is measured as ref_max_score")
    p.add_argument("--ref-episodes", type=int, default=100, help="episodes to measure reference scores over")
    p.add_argument("--description", default=None)
    p.add_argument("--author", default=None)
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset of that id")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--flush-steps", type=int, default=20_000, metavar="N", help="write the finished episodes to disk every N steps"
    )
    add_gym_packages_argument(p)
    p.set_defaults(func=run_collect)


def run_collect(args: argparse.Namespace) -> int:
    """Run ``sb3-latent collect`` with the parsed ``args``; bad input: one line on stderr, exit code 2."""
    from sb3_latent.collect import BehaviourPolicy, collect
    from sb3_latent.recording import CollectError
    from sb3_latent.registration import EnvIdError

    try:
        policies = [BehaviourPolicy.parse(text) for text in args.policy]
        dataset = collect(
            args.env,
            args.dataset,
            policies,
            seed=args.seed,
            ref_min_score=args.ref_min_score,
            ref_max_score=args.ref_max_score,
            ref_policy=args.ref_policy,
            ref_episodes=args.ref_episodes,
            description=args.description,
            author=args.author,
            overwrite=args.overwrite,
            progress_bar=not args.no_progress,
            gym_packages=args.gym_packages,
            flush_steps=args.flush_steps,
        )
    except KeyboardInterrupt:  # collect() said on stderr what it kept
        return 130
    except (CollectError, EnvIdError, FileExistsError, FileNotFoundError) as exc:
        return print_error("collect", exc)
    print(f"recorded {args.dataset}: {dataset.total_episodes} episodes, {dataset.total_steps} steps")
    return 0
