"""``sb3-latent collect``: record a Minari dataset with behaviour policies (:mod:`sb3_latent.collect`)."""

from __future__ import annotations

import argparse

from sb3_latent.cli_utils import HelpFormatter


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``collect`` sub-command to ``sub``."""
    p = sub.add_parser(
        "collect",
        help="record a Minari dataset from a Gymnasium env with behaviour policies",
        formatter_class=HelpFormatter,
        description=(
            "Record a Minari dataset into MINARI_DATASETS_PATH.\n\n"
            "  sb3-latent collect --env Pendulum-v1 --dataset me/pendulum/mixed-v0 \\\n"
            "      --policy random:5000 --policy sac_pendulum.zip:5000:noise_std=0.1 --ref-min-score -1200 --ref-max-score -150"
        ),
    )
    p.add_argument("--env", required=True, help="Gymnasium env id to record from")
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
    p.set_defaults(func=run_collect)


def run_collect(args: argparse.Namespace) -> int:
    """Run ``sb3-latent collect`` with the parsed ``args``."""
    from sb3_latent.collect import BehaviourPolicy, collect

    try:
        policies = [BehaviourPolicy.parse(text) for text in args.policy]
    except ValueError as exc:
        raise SystemExit(f"sb3-latent collect: {exc}") from None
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
    )
    print(f"recorded {args.dataset}: {dataset.total_episodes} episodes, {dataset.total_steps} steps")
    return 0
